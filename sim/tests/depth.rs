//! Back-projected depth of a known plane lies on it within the noise model: the renderer's
//! depth is exact, and the sensor adds the modelled error (`σ_z = z² σ_d / (f b)`) without bias.

use nalgebra::{Isometry3, Point2, Vector3};
use pokenet_geom::{BrownConrady, CameraIntrinsics};
use pokenet_sim::{
    CameraRenderer, DepthSensorConfig, Lighting, Material, Mesh, RenderOptions, RenderedView,
    SceneItem, depth_image,
};

struct PlaneFit {
    valid_fraction: f64,
    mean_distance_m: f64,
    normalised_rms: f64,
}

/// Renders a wall at `distance_m`, tilted by `tilt_rad`, through a depth sensor and measures the
/// back-projected points' signed distances to the true plane.
fn measure(
    intrinsics: &CameraIntrinsics,
    sensor: &DepthSensorConfig,
    distance_m: f64,
    tilt_rad: f64,
    seed: u64,
) -> PlaneFit {
    let mut renderer = CameraRenderer::new(intrinsics).unwrap();
    let wall = Mesh::rectangle(-8.0, 8.0, -8.0, 8.0, false, Material::diffuse([0.6; 3]));
    let camera_from_wall = Isometry3::new(
        Vector3::new(0.05, -0.02, distance_m),
        Vector3::new(tilt_rad, 0.4 * tilt_rad, 0.0),
    );
    let items = [SceneItem {
        mesh: &wall,
        world_from_local: camera_from_wall,
        label: 10,
    }];
    let mut view = RenderedView::default();
    let options = RenderOptions {
        radiance: false,
        depth: true,
        supersample: 1,
    };
    renderer.render(
        &items,
        &Isometry3::identity(),
        &Lighting::default(),
        &options,
        &mut view,
    );
    let mut depth_mm = Vec::new();
    depth_image(&view, sensor, intrinsics.fx, (seed, 0, 0), &mut depth_mm);
    // Plane n·p = d in the camera frame.
    let n = camera_from_wall.rotation * Vector3::z();
    let d = n.dot(&camera_from_wall.translation.vector);
    let (w, h) = (intrinsics.width_px as usize, intrinsics.height_px as usize);
    let (mut valid, mut sum, mut sum_sq_norm) = (0usize, 0.0, 0.0);
    for y in 0..h {
        for x in 0..w {
            let mm = depth_mm[y * w + x];
            if mm == 0 {
                continue;
            }
            let z = f64::from(mm) / 1000.0;
            let p = intrinsics
                .backproject(&Point2::new(x as f64, y as f64), z)
                .unwrap();
            let dist = n.dot(&p.coords) - d;
            // The error is along the ray's depth; its component across the plane is scaled by
            // |n · ray| / ray_z, and σ is taken at the true depth.
            let ray = p.coords / z;
            let z_true = d / n.dot(&ray);
            let sigma_along_normal = sensor.sigma_z_m(z_true, intrinsics.fx) * n.dot(&ray).abs();
            // Millimetre rounding adds a uniform error of 1/√12 mm.
            let sigma =
                (sigma_along_normal.powi(2) + (0.001f64 * n.dot(&ray).abs()).powi(2) / 12.0).sqrt();
            valid += 1;
            sum += dist;
            sum_sq_norm += (dist / sigma).powi(2);
        }
    }
    PlaneFit {
        valid_fraction: valid as f64 / (w * h) as f64,
        mean_distance_m: sum / valid as f64,
        normalised_rms: (sum_sq_norm / valid as f64).sqrt(),
    }
}

fn depth_camera() -> CameraIntrinsics {
    CameraIntrinsics::new(424, 240, 213.0, 213.0, 211.8, 119.6, BrownConrady::none()).unwrap()
}

#[test]
fn noise_free_depth_lies_on_the_plane_to_the_millimetre() {
    let intrinsics = depth_camera();
    let fit = measure(&intrinsics, &DepthSensorConfig::ideal(), 1.5, 0.35, 1);
    assert!(fit.valid_fraction > 0.999, "valid {}", fit.valid_fraction);
    assert!(
        fit.mean_distance_m.abs() < 0.0002,
        "bias {} m",
        fit.mean_distance_m
    );
    // Only millimetre rounding remains: rms/σ_rounding ≈ 1 (σ_z of the ideal sensor is 0).
    assert!(
        fit.normalised_rms < 1.2,
        "normalised rms {}",
        fit.normalised_rms
    );
}

#[test]
fn noisy_depth_lies_on_the_plane_within_the_noise_model() {
    let intrinsics = depth_camera();
    let sensor = DepthSensorConfig {
        random_dropout: 0.0,
        ..DepthSensorConfig::default()
    };
    for (distance, tilt) in [(0.8, 0.2), (1.5, 0.4), (2.5, 0.3)] {
        let fit = measure(&intrinsics, &sensor, distance, tilt, 7);
        let sigma = sensor.sigma_z_m(distance, intrinsics.fx);
        assert!(
            fit.valid_fraction > 0.97,
            "{distance} m: valid {}",
            fit.valid_fraction
        );
        assert!(
            fit.mean_distance_m.abs() < 0.1 * sigma + 0.0003,
            "{distance} m: bias {} m against σ {sigma} m",
            fit.mean_distance_m
        );
        // Disparity quantisation adds a little to the modelled noise; never less than it.
        assert!(
            (0.9..1.3).contains(&fit.normalised_rms),
            "{distance} m: rms is {} σ of the model",
            fit.normalised_rms
        );
    }
}

/// A lens-distorted depth camera: the renderer's per-pixel rays follow the distortion, so
/// back-projecting through the same model lands on the plane.
#[test]
fn distorted_depth_camera_back_projects_onto_the_plane() {
    let intrinsics = CameraIntrinsics::new(
        424,
        240,
        213.0,
        212.0,
        210.3,
        121.1,
        BrownConrady {
            k1: 0.05,
            k2: -0.02,
            p1: 0.001,
            p2: -0.0008,
            k3: 0.0,
        },
    )
    .unwrap();
    let fit = measure(&intrinsics, &DepthSensorConfig::ideal(), 1.2, 0.3, 2);
    assert!(
        fit.mean_distance_m.abs() < 0.0002,
        "bias {} m",
        fit.mean_distance_m
    );
    assert!(
        fit.normalised_rms < 1.2,
        "normalised rms {}",
        fit.normalised_rms
    );
}
