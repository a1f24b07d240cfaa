//! Calibration-board takes: a printed ChArUco or chessboard target waved in front of both
//! cameras, held still at a series of poses that cover the images and tilt the board, as a
//! person calibrating a rig does.

use std::sync::Arc;

use nalgebra::{
    Isometry3, Matrix3, Point2, Point3, Rotation3, Translation3, Unit, UnitQuaternion, Vector3,
};
use pokenet_calibration::Board;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::SimError;
use crate::mesh::{Material, Mesh, Texture};
use crate::motion::Profile;
use crate::render::{LABEL_BOARD, SceneItem};
use crate::rig::SimRig;

/// How the board is waved.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BoardMotionConfig {
    /// Number of poses the board is held at.
    pub poses: usize,
    /// How long each pose is held, seconds.
    pub hold_s: [f64; 2],
    /// How long moving between poses takes, seconds.
    pub move_s: [f64; 2],
    /// Distance of the board from the camera it is shown to, metres.
    pub distance_m: [f64; 2],
    /// Largest tilt of the board away from facing the camera, degrees.
    pub max_tilt_deg: f64,
    /// Fraction of poses placed near the centre of a camera, where both cameras see it.
    pub shared_fraction: f64,
    /// Hand tremor while holding still (1σ), millimetres.
    pub tremor_mm: f64,
}

impl Default for BoardMotionConfig {
    fn default() -> Self {
        Self {
            poses: 16,
            hold_s: [0.5, 1.0],
            move_s: [0.7, 1.3],
            distance_m: [0.6, 1.5],
            max_tilt_deg: 55.0,
            shared_fraction: 0.5,
            tremor_mm: 0.2,
        }
    }
}

impl BoardMotionConfig {
    /// Checks the figures; errors name the field.
    pub fn validate(&self) -> Result<(), SimError> {
        let bad =
            |f: &str, why: &str| Err(SimError::InvalidConfig(format!("board_motion.{f}: {why}")));
        if self.poses == 0 || self.poses > 1000 {
            return bad("poses", "must be 1 to 1000");
        }
        for (f, r) in [
            ("hold_s", self.hold_s),
            ("move_s", self.move_s),
            ("distance_m", self.distance_m),
        ] {
            if !(r[0] > 0.0 && r[0] <= r[1] && r[1].is_finite()) {
                return bad(f, "must be a positive range");
            }
        }
        if !(0.0..=80.0).contains(&self.max_tilt_deg) {
            return bad("max_tilt_deg", "must be 0 to 80 degrees");
        }
        Ok(())
    }
}

#[derive(Debug, Clone, Copy)]
struct Key {
    hold_from_s: f64,
    hold_to_s: f64,
    world_from_board: Isometry3<f64>,
}

/// A scripted board path with the board's meshes.
#[derive(Debug, Clone)]
pub struct BoardMotion {
    keys: Vec<Key>,
    meshes: Vec<Arc<Mesh>>,
    tremor_m: f64,
    end_s: f64,
}

fn range(rng: &mut ChaCha8Rng, r: [f64; 2]) -> f64 {
    if r[1] > r[0] {
        rng.random_range(r[0]..r[1])
    } else {
        r[0]
    }
}

impl BoardMotion {
    /// Plans the poses for `board` in front of `rig`.
    pub fn generate(
        board: &Board,
        config: &BoardMotionConfig,
        rig: &SimRig,
        rng: &mut ChaCha8Rng,
    ) -> Result<Self, SimError> {
        let (w, h) = board.size_m();
        let colour: Vec<_> = rig
            .rig
            .cameras
            .iter()
            .filter(|c| c.kind == pokenet_geom::StreamKind::Color)
            .collect();
        let world_from: Vec<Isometry3<f64>> = colour
            .iter()
            .map(|c| *(rig.world_from_rig * c.camera_from_rig.inverse()).isometry())
            .collect();
        // Where the cameras' views overlap: the point nearest to all optical axes.
        let overlap = nearest_to_axes(&world_from);
        let cameras_mid = Point3::from(
            world_from
                .iter()
                .map(|p| p.translation.vector)
                .sum::<Vector3<f64>>()
                / world_from.len() as f64,
        );
        let fits = |pose: &Isometry3<f64>, cams: &[usize]| {
            cams.iter().all(|&c| {
                visible(
                    &colour[c].intrinsics,
                    &(world_from[c].inverse() * pose),
                    w,
                    h,
                )
            })
        };
        let mut keys = Vec::with_capacity(config.poses);
        let mut t = 0.5;
        for i in 0..config.poses {
            let shared =
                colour.len() > 1 && rng.random_bool(config.shared_fraction.clamp(0.0, 1.0));
            let mut pose = None;
            for attempt in 0..60 {
                let candidate = if shared {
                    // Near the overlap, pulled towards the cameras so its markers read well from
                    // both, facing between them and tilted less so both see its face.
                    let pull = rng.random_range(0.0..0.4);
                    let centre = overlap
                        + (cameras_mid - overlap) * pull
                        + Vector3::new(
                            rng.random_range(-0.2..0.2),
                            rng.random_range(-0.2..0.2),
                            rng.random_range(-0.15..0.15),
                        );
                    let towards_cameras: Vector3<f64> = world_from
                        .iter()
                        .map(|p| (p.translation.vector - centre.coords).normalize())
                        .sum::<Vector3<f64>>()
                        .normalize();
                    board_pose(
                        &centre,
                        &(-towards_cameras),
                        (w, h),
                        config.max_tilt_deg.min(15.0),
                        rng,
                    )
                } else {
                    let c = (i + attempt) % colour.len();
                    let k = &colour[c].intrinsics;
                    let pixel = Point2::new(
                        rng.random_range(0.15..0.85) * f64::from(k.width_px),
                        rng.random_range(0.15..0.85) * f64::from(k.height_px),
                    );
                    let z = range(rng, config.distance_m);
                    let Some(centre_in_camera) = k.backproject(&pixel, z) else {
                        continue;
                    };
                    let centre = world_from[c] * centre_in_camera;
                    let away =
                        (centre - Point3::from(world_from[c].translation.vector)).normalize();
                    board_pose(&centre, &away, (w, h), config.max_tilt_deg, rng)
                };
                let cams: Vec<usize> = if shared {
                    (0..colour.len()).collect()
                } else {
                    vec![(i + attempt) % colour.len()]
                };
                if fits(&candidate, &cams) {
                    pose = Some(candidate);
                    break;
                }
            }
            let Some(world_from_board) = pose else {
                continue;
            };
            let hold = range(rng, config.hold_s);
            keys.push(Key {
                hold_from_s: t,
                hold_to_s: t + hold,
                world_from_board,
            });
            t += hold + range(rng, config.move_s);
        }
        if keys.is_empty() {
            return Err(SimError::InvalidConfig(
                "board_motion: no board pose fits in the cameras' views; use a smaller board or larger distance_m".into(),
            ));
        }
        let end_s = keys.last().map_or(1.0, |k| k.hold_to_s + 0.3);
        let pattern = Arc::new(board.pattern()?);
        let margin = board.square_m;
        let print = Mesh::rectangle(
            -margin,
            w + margin,
            -margin,
            h + margin,
            false,
            Material {
                albedo: [1.0, 1.0, 1.0],
                texture: Some(Texture::Board(pattern)),
            },
        );
        let backing = Mesh::cuboid(
            Point3::new(w / 2.0, h / 2.0, 0.0035),
            Vector3::new(w + 2.0 * margin + 0.004, h + 2.0 * margin + 0.004, 0.006),
            Material::diffuse([0.7, 0.7, 0.68]),
        );
        Ok(Self {
            keys,
            meshes: vec![Arc::new(print), Arc::new(backing)],
            tremor_m: config.tremor_mm / 1000.0,
            end_s,
        })
    }

    /// Length of the path, seconds.
    #[must_use]
    pub fn duration_s(&self) -> f64 {
        self.end_s
    }

    /// `world_from_board` at time `t_s`.
    #[must_use]
    pub fn pose_at(&self, t_s: f64) -> Isometry3<f64> {
        let Some(first) = self.keys.first() else {
            return Isometry3::identity();
        };
        if t_s <= first.hold_to_s {
            return self.tremble(first.world_from_board, t_s);
        }
        for pair in self.keys.windows(2) {
            let (a, b) = (pair[0], pair[1]);
            if t_s <= a.hold_to_s {
                return self.tremble(a.world_from_board, t_s);
            }
            if t_s < b.hold_from_s {
                let s = Profile::MinimumJerk
                    .progress((t_s - a.hold_to_s) / (b.hold_from_s - a.hold_to_s));
                return a.world_from_board.lerp_slerp(&b.world_from_board, s);
            }
        }
        let last = self.keys[self.keys.len() - 1];
        self.tremble(last.world_from_board, t_s)
    }

    /// A held board is never perfectly still: a slow sub-millimetre wobble.
    fn tremble(&self, pose: Isometry3<f64>, t_s: f64) -> Isometry3<f64> {
        let a = self.tremor_m;
        let wobble = Vector3::new(
            (t_s * 5.3).sin(),
            (t_s * 4.1 + 1.0).sin(),
            (t_s * 3.7 + 2.0).sin(),
        ) * a;
        // Turning: the same displacement at a metre's lever.
        let turn = Vector3::new((t_s * 4.7).sin(), (t_s * 3.3).cos(), 0.0) * a;
        Isometry3::from_parts(
            Translation3::from(wobble),
            UnitQuaternion::from_scaled_axis(turn),
        ) * pose
    }

    /// Appends the board's items for the renderer.
    pub fn push_items<'a>(
        &'a self,
        world_from_board: &Isometry3<f64>,
        out: &mut Vec<SceneItem<'a>>,
    ) {
        for mesh in &self.meshes {
            out.push(SceneItem {
                mesh,
                world_from_local: *world_from_board,
                label: LABEL_BOARD,
            });
        }
    }
}

/// The board pose with its centre at `centre` and its normal (into the board) along `away`,
/// tilted by up to `max_tilt_deg` and rolled freely.
fn board_pose(
    centre: &Point3<f64>,
    away: &Vector3<f64>,
    (w, h): (f64, f64),
    max_tilt_deg: f64,
    rng: &mut ChaCha8Rng,
) -> Isometry3<f64> {
    let z_axis = away.normalize();
    let mut x_axis = Vector3::z().cross(&z_axis);
    if x_axis.norm() < 1e-6 {
        x_axis = Vector3::x();
    }
    let x_axis = x_axis.normalize();
    let y_axis = z_axis.cross(&x_axis);
    let facing = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(
        Matrix3::from_columns(&[x_axis, y_axis, z_axis]),
    ));
    let tilt_axis = Unit::new_normalize(z_axis.cross(&Vector3::new(
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
    )));
    let tilt = UnitQuaternion::from_axis_angle(
        &tilt_axis,
        rng.random_range(0.0..max_tilt_deg.max(1e-3)).to_radians(),
    );
    let roll = UnitQuaternion::from_axis_angle(
        &Unit::new_normalize(z_axis),
        rng.random_range(-std::f64::consts::PI..std::f64::consts::PI),
    );
    let rotation = tilt * roll * facing;
    let origin = centre.coords - rotation * Vector3::new(w / 2.0, h / 2.0, 0.0);
    Isometry3::from_parts(Translation3::from(origin), rotation)
}

/// Whether the whole board is in the image (5 % margin) and shows its printed face.
fn visible(
    k: &pokenet_geom::CameraIntrinsics,
    camera_from_board: &Isometry3<f64>,
    w: f64,
    h: f64,
) -> bool {
    // The printed face looks along −z of the board: towards the camera means the board's z
    // points away from it.
    let normal = camera_from_board.rotation * Vector3::z();
    let centre = camera_from_board * Point3::new(w / 2.0, h / 2.0, 0.0);
    if normal.dot(&centre.coords.normalize()) < 0.35 {
        return false;
    }
    let (mx, my) = (0.05 * f64::from(k.width_px), 0.05 * f64::from(k.height_px));
    [(0.0, 0.0), (w, 0.0), (w, h), (0.0, h)]
        .iter()
        .all(|(x, y)| {
            k.project(&(camera_from_board * Point3::new(*x, *y, 0.0)))
                .is_some_and(|p| {
                    p.x > mx
                        && p.y > my
                        && p.x < f64::from(k.width_px) - mx
                        && p.y < f64::from(k.height_px) - my
                })
        })
}

/// The point nearest (least squares) to the optical axes of the cameras at `world_from_camera`.
fn nearest_to_axes(world_from_camera: &[Isometry3<f64>]) -> Point3<f64> {
    let mut a = Matrix3::zeros();
    let mut b = Vector3::zeros();
    for pose in world_from_camera {
        let d = pose.rotation * Vector3::z();
        let p = pose.translation.vector;
        let proj = Matrix3::identity() - d * d.transpose();
        a += proj;
        b += proj * p;
    }
    a.try_inverse().map_or_else(
        || {
            Point3::from(
                world_from_camera[0].translation.vector
                    + world_from_camera[0].rotation * Vector3::new(0.0, 0.0, 1.0),
            )
        },
        |inv| Point3::from(inv * b),
    )
}
