//! Fits of simulated tracks with known joints: accuracy, honesty of the uncertainties, sign
//! convention, onsets, speed.

use std::f64::consts::PI;

use nalgebra::{Point3, Unit, UnitQuaternion, Vector3};
use pokenet_geom::Transform;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::{ChildLink, FitOptions, JointFit, JointKind, ParentLink, PoseTrack, fit_joint};

fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.random::<f64>().max(1e-300);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (2.0 * PI * u2).cos()
}

fn random_unit(rng: &mut ChaCha8Rng) -> Vector3<f64> {
    loop {
        let v = Vector3::new(gauss(rng), gauss(rng), gauss(rng));
        if let Some(u) = v.try_normalize(1e-6) {
            return u;
        }
    }
}

fn smoothstep(x: f64) -> f64 {
    let x = x.clamp(0.0, 1.0);
    x * x * (3.0 - 2.0 * x)
}

/// A door's pose at state `q` about `axis` through `anchor` (its markers' centroid at `p0`
/// when closed), with Gaussian noise of `sigma_p_m` and `sigma_r_rad` per component.
fn noisy_door_pose(
    rng: &mut ChaCha8Rng,
    (axis, anchor, p0): (&Unit<Vector3<f64>>, Vector3<f64>, Vector3<f64>),
    q: f64,
    sigma_p_m: f64,
    sigma_r_rad: f64,
) -> Transform<ParentLink, ChildLink> {
    let rot = UnitQuaternion::from_axis_angle(axis, q);
    let dp = Vector3::new(gauss(rng), gauss(rng), gauss(rng)) * sigma_p_m;
    let dr = Vector3::new(gauss(rng), gauss(rng), gauss(rng)) * sigma_r_rad;
    Transform::from_parts(
        anchor + rot * (p0 - anchor) + dp,
        UnitQuaternion::from_scaled_axis(dr) * rot,
    )
}

/// A simulated demonstration and what it should give.
struct Sim {
    track: PoseTrack,
    kind: JointKind,
    /// The axis the fit should report (sign by the convention).
    axis: Vector3<f64>,
    /// A point of the true axis line (revolute) or of the tracked point's path (prismatic).
    line_point: Vector3<f64>,
    /// True states relative to the first sample, signed by the convention.
    states: Vec<f64>,
    /// Indices of samples replaced by outliers.
    outliers: Vec<bool>,
}

struct SimSettings {
    kind: JointKind,
    with_rot: bool,
    samples: usize,
    sigma_p: f64,
    sigma_r: f64,
    outlier_fraction: f64,
    /// Open in the negative direction of the generating axis.
    open_negative: bool,
    /// From the middle sample on, the child's poses are off by this fixed offset in the child
    /// frame (metres, and a rotation vector in radians): another marker, placed on the link with
    /// a small error, takes over.
    switch_bias: Option<(Vector3<f64>, Vector3<f64>)>,
}

impl SimSettings {
    fn new(kind: JointKind, with_rot: bool) -> Self {
        Self {
            kind,
            with_rot,
            samples: 300,
            sigma_p: 0.001,
            sigma_r: 0.3_f64.to_radians(),
            outlier_fraction: 0.1,
            open_negative: false,
            switch_bias: None,
        }
    }
}

/// State profile in units of the full range: rest, open, rest, partly close, rest.
fn profile(n: usize) -> Vec<f64> {
    #[allow(clippy::cast_precision_loss)]
    (0..n)
        .map(|i| {
            let t = i as f64 / n as f64;
            if t < 0.1 {
                0.0
            } else if t < 0.5 {
                smoothstep((t - 0.1) / 0.4)
            } else if t < 0.65 {
                1.0
            } else if t < 0.85 {
                1.0 - 0.4 * smoothstep((t - 0.65) / 0.2)
            } else {
                0.6
            }
        })
        .collect()
}

fn simulate(settings: &SimSettings, seed: u64) -> Sim {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let axis = random_unit(&mut rng);
    let anchor = Vector3::new(
        rng.random_range(-0.5..0.5),
        rng.random_range(-0.5..0.5),
        rng.random_range(0.5..1.5),
    );
    let r0 = UnitQuaternion::from_scaled_axis(random_unit(&mut rng) * rng.random_range(0.0..PI));
    // Child origin: off the axis by 0.2–0.6 m.
    let (e1, _) = crate::model::tangent_basis(&axis);
    let radial = UnitQuaternion::from_axis_angle(
        &Unit::new_unchecked(axis),
        rng.random_range(0.0..2.0 * PI),
    ) * e1;
    let p0 = anchor + radial * rng.random_range(0.2..0.6) + axis * rng.random_range(-0.2..0.2);
    let full = match settings.kind {
        JointKind::Revolute => rng.random_range(40.0_f64..100.0).to_radians(),
        JointKind::Prismatic => rng.random_range(0.15..0.4),
        JointKind::Rigid => 0.0,
    };
    let sign = if settings.open_negative { -1.0 } else { 1.0 };
    let unit = Unit::new_unchecked(axis);
    let prof = profile(settings.samples);
    let mut poses = Vec::new();
    let mut outliers = Vec::new();
    let mut states = Vec::new();
    let half = prof.len() / 2;
    for (i, &f) in prof.iter().enumerate() {
        let q = sign * full * f;
        states.push(full * f);
        let (p, r) = match settings.kind {
            JointKind::Rigid => (p0, r0),
            JointKind::Prismatic => (p0 + axis * q, r0),
            JointKind::Revolute => {
                let rot = UnitQuaternion::from_axis_angle(&unit, q);
                (anchor + rot * (p0 - anchor), rot * r0)
            }
        };
        let is_outlier = rng.random::<f64>() < settings.outlier_fraction;
        let (p, r) = if is_outlier {
            let jump = random_unit(&mut rng) * rng.random_range(0.03..0.3);
            let turn =
                UnitQuaternion::from_scaled_axis(random_unit(&mut rng) * rng.random_range(0.1..PI));
            (p + jump, turn * r)
        } else {
            let dp =
                Vector3::new(gauss(&mut rng), gauss(&mut rng), gauss(&mut rng)) * settings.sigma_p;
            let dr =
                Vector3::new(gauss(&mut rng), gauss(&mut rng), gauss(&mut rng)) * settings.sigma_r;
            (p + dp, UnitQuaternion::from_scaled_axis(dr) * r)
        };
        let (p, r) = match settings.switch_bias {
            Some((offset_m, turn_rad)) if i >= half => (
                p + r * offset_m,
                r * UnitQuaternion::from_scaled_axis(turn_rad),
            ),
            _ => (p, r),
        };
        outliers.push(is_outlier);
        poses.push(Transform::<ParentLink, ChildLink>::from_parts(p, r));
    }
    let track = if settings.with_rot {
        PoseTrack::from_poses(&poses).unwrap()
    } else {
        PoseTrack::from_positions(
            poses
                .iter()
                .map(|t| Point3::from(t.translation_m()))
                .collect(),
        )
        .unwrap()
    };
    let line_point = match settings.kind {
        JointKind::Prismatic => p0,
        _ => anchor,
    };
    Sim {
        track,
        kind: settings.kind,
        axis: axis * sign,
        line_point,
        states,
        outliers,
    }
}

/// Errors of one fit against its truth.
struct Errors {
    kind_ok: bool,
    axis_deg: f64,
    axis_sigma_deg: f64,
    anchor_mm: f64,
    anchor_sigma_mm: f64,
    state_err: f64,
    sign_ok: bool,
    outliers_found: f64,
    inliers_kept: f64,
}

fn evaluate(sim: &Sim, fit: &JointFit) -> Errors {
    let mut e = Errors {
        kind_ok: fit.kind == sim.kind,
        axis_deg: 0.0,
        axis_sigma_deg: 0.0,
        anchor_mm: 0.0,
        anchor_sigma_mm: 0.0,
        state_err: 0.0,
        sign_ok: true,
        outliers_found: 0.0,
        inliers_kept: 0.0,
    };
    let (mut found, mut true_out, mut kept, mut true_in) = (0.0, 0.0, 0.0, 0.0);
    for (flag, &out) in fit.inliers.iter().zip(&sim.outliers) {
        if out {
            true_out += 1.0;
            if !flag {
                found += 1.0;
            }
        } else {
            true_in += 1.0;
            if *flag {
                kept += 1.0;
            }
        }
    }
    e.outliers_found = if true_out > 0.0 {
        found / true_out
    } else {
        1.0
    };
    e.inliers_kept = kept / true_in;
    if let Some(axis) = &fit.axis {
        let d = axis.direction.into_inner();
        e.sign_ok = d.dot(&sim.axis) > 0.0;
        e.axis_deg = pokenet_geom::angle_between(&d, &sim.axis)
            .min(PI - pokenet_geom::angle_between(&d, &sim.axis))
            .to_degrees();
        e.axis_sigma_deg = axis.axis_sigma_deg;
        let w = axis.anchor_m.coords - sim.line_point;
        e.anchor_mm = (w - sim.axis * w.dot(&sim.axis)).norm() * 1e3;
        e.anchor_sigma_mm = axis.anchor_sigma_mm;
        let mut errors: Vec<f64> = (0..sim.states.len())
            .filter(|&i| !sim.outliers[i] && fit.inliers[i])
            .map(|i| (fit.states[i] - sim.states[i]).abs())
            .collect();
        e.state_err = percentile(&errors, 0.5);
        errors.clear();
    }
    e
}

fn percentile(values: &[f64], p: f64) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    #[allow(
        clippy::cast_possible_truncation,
        clippy::cast_sign_loss,
        clippy::cast_precision_loss
    )]
    let k = ((v.len() - 1) as f64 * p).round() as usize;
    v[k]
}

/// Fits `trials` simulated tracks; checks and prints the figures.
fn run_trials(settings: &SimSettings, trials: u64, seed: u64) -> Vec<Errors> {
    let options = FitOptions::default();
    let mut all = Vec::new();
    let start = std::time::Instant::now();
    for t in 0..trials {
        let sim = simulate(settings, seed + t);
        let fit = fit_joint(&sim.track, &options).unwrap();
        all.push(evaluate(&sim, &fit));
    }
    let elapsed = start.elapsed();
    let col = |f: &dyn Fn(&Errors) -> f64| all.iter().map(f).collect::<Vec<f64>>();
    let axis = col(&|e| e.axis_deg);
    let anchor = col(&|e| e.anchor_mm);
    let state = col(&|e| e.state_err);
    #[allow(clippy::cast_precision_loss)]
    let frac =
        |f: &dyn Fn(&Errors) -> bool| all.iter().filter(|e| f(e)).count() as f64 / all.len() as f64;
    let unit = if settings.kind == JointKind::Revolute {
        ("°", 180.0 / PI)
    } else {
        (" mm", 1e3)
    };
    println!(
        "{} {}: {} trials of {} samples (σ {:.1} mm{}, {:.0}% outliers), {:.1} ms/fit\n  \
         type {:.0}%, sign {:.0}%, axis median {:.3}° p95 {:.3}°, anchor median {:.2} mm p95 {:.2} mm, \
         state |error| median (per track) median {:.3}{} p95 {:.3}{}\n  \
         within 2σ: axis {:.0}%, anchor {:.0}%; median σ axis {:.3}°, anchor {:.2} mm; \
         outliers found {:.1}%, inliers kept {:.1}%",
        settings.kind,
        if settings.with_rot {
            "full poses"
        } else {
            "positions"
        },
        trials,
        settings.samples,
        settings.sigma_p * 1e3,
        if settings.with_rot {
            format!(", {:.2}°", settings.sigma_r.to_degrees())
        } else {
            String::new()
        },
        settings.outlier_fraction * 100.0,
        elapsed.as_secs_f64() * 1e3 / trials as f64,
        frac(&|e| e.kind_ok) * 100.0,
        frac(&|e| e.sign_ok) * 100.0,
        percentile(&axis, 0.5),
        percentile(&axis, 0.95),
        percentile(&anchor, 0.5),
        percentile(&anchor, 0.95),
        percentile(&state, 0.5) * unit.1,
        unit.0,
        percentile(&state, 0.95) * unit.1,
        unit.0,
        frac(&|e| e.axis_deg <= 2.0 * e.axis_sigma_deg) * 100.0,
        frac(&|e| e.anchor_mm <= 2.0 * e.anchor_sigma_mm) * 100.0,
        percentile(&col(&|e| e.axis_sigma_deg), 0.5),
        percentile(&col(&|e| e.anchor_sigma_mm), 0.5),
        percentile(&col(&|e| e.outliers_found), 0.5) * 100.0,
        percentile(&col(&|e| e.inliers_kept), 0.5) * 100.0,
    );
    all
}

fn check_moving(settings: &SimSettings, trials: u64, seed: u64, state_tol: f64) {
    let all = run_trials(settings, trials, seed);
    let col = |f: &dyn Fn(&Errors) -> f64| all.iter().map(f).collect::<Vec<f64>>();
    #[allow(clippy::cast_precision_loss)]
    let frac =
        |f: &dyn Fn(&Errors) -> bool| all.iter().filter(|e| f(e)).count() as f64 / all.len() as f64;
    assert!(all.iter().all(|e| e.kind_ok), "joint type wrong");
    assert!(all.iter().all(|e| e.sign_ok), "axis sign wrong");
    assert!(percentile(&col(&|e| e.axis_deg), 0.5) < 0.3);
    assert!(percentile(&col(&|e| e.axis_deg), 0.95) < 1.0);
    assert!(percentile(&col(&|e| e.anchor_mm), 0.5) < 2.0);
    assert!(percentile(&col(&|e| e.state_err), 0.5) < state_tol);
    assert!(
        frac(&|e| e.axis_deg <= 2.0 * e.axis_sigma_deg) >= 0.9,
        "axis σ not honest"
    );
    assert!(
        frac(&|e| e.anchor_mm <= 2.0 * e.anchor_sigma_mm) >= 0.9,
        "anchor σ not honest"
    );
    assert!(percentile(&col(&|e| e.outliers_found), 0.5) > 0.95);
}

#[test]
fn revolute_full_poses() {
    check_moving(
        &SimSettings::new(JointKind::Revolute, true),
        100,
        1000,
        0.3_f64.to_radians(),
    );
}

#[test]
fn revolute_positions_only() {
    check_moving(
        &SimSettings::new(JointKind::Revolute, false),
        100,
        2000,
        0.3_f64.to_radians(),
    );
}

#[test]
fn prismatic_full_poses() {
    check_moving(
        &SimSettings::new(JointKind::Prismatic, true),
        100,
        3000,
        0.001,
    );
}

#[test]
fn prismatic_positions_only() {
    check_moving(
        &SimSettings::new(JointKind::Prismatic, false),
        100,
        4000,
        0.001,
    );
}

#[test]
fn rigid_tracks_are_rigid() {
    for with_rot in [true, false] {
        let all = run_trials(&SimSettings::new(JointKind::Rigid, with_rot), 50, 5000);
        assert!(all.iter().all(|e| e.kind_ok), "with_rot={with_rot}");
    }
}

#[test]
fn fitting_is_fast() {
    for (kind, with_rot) in [
        (JointKind::Revolute, true),
        (JointKind::Revolute, false),
        (JointKind::Prismatic, true),
        (JointKind::Prismatic, false),
        (JointKind::Rigid, true),
    ] {
        let mut settings = SimSettings::new(kind, with_rot);
        settings.samples = 3000;
        let sim = simulate(&settings, 77);
        let start = std::time::Instant::now();
        let fit = fit_joint(&sim.track, &FitOptions::default()).unwrap();
        let ms = start.elapsed().as_secs_f64() * 1e3;
        println!("{kind} with_rot={with_rot}: 3000 samples in {ms:.1} ms");
        assert_eq!(fit.kind, kind);
    }
}

#[test]
fn first_operation_moves_positive() {
    // The door opens in the negative sense of the generating axis: the fit must report the
    // opposite axis and positive states (right-hand rule).
    for kind in [JointKind::Revolute, JointKind::Prismatic] {
        for with_rot in [true, false] {
            let mut settings = SimSettings::new(kind, with_rot);
            settings.open_negative = true;
            for seed in 0..10 {
                let sim = simulate(&settings, 9000 + seed);
                let fit = fit_joint(&sim.track, &FitOptions::default()).unwrap();
                let e = evaluate(&sim, &fit);
                assert!(
                    e.kind_ok && e.sign_ok,
                    "{kind} with_rot={with_rot} seed {seed}: {:?} {:?} {:?} {:?}",
                    fit.kind,
                    fit.axis,
                    sim.axis,
                    fit.operations
                );
                assert!(fit.observed_range[1] > 0.5 * fit.observed_range[1].abs().max(1e-9));
                let first = fit.inliers.iter().position(|v| *v).unwrap();
                let q0 = fit.states[first];
                assert!(q0.abs() < 5.0 * fit.state_sigma + 1e-9, "{q0}");
                let op = fit.first_onset().unwrap();
                assert!(op.to_state > op.from_state, "{op:?}");
            }
        }
    }
}

#[test]
fn onsets_and_later_operations_are_found() {
    let settings = SimSettings::new(JointKind::Revolute, true);
    let sim = simulate(&settings, 4242);
    let times: Vec<i64> = (0..settings.samples as i64)
        .map(|i| 1_000_000_000 + i * 33_333_333)
        .collect();
    let track = sim.track.clone().with_timestamps_ns(times.clone()).unwrap();
    let fit = fit_joint(&track, &FitOptions::default()).unwrap();
    // The profile: rest to 10%, open to 50%, rest to 65%, close 40% to 85%, rest.
    assert_eq!(fit.operations.len(), 2, "{:?}", fit.operations);
    let (a, b) = (fit.operations[0], fit.operations[1]);
    println!("operations: {a:?}\n            {b:?}");
    assert!((30..=42).contains(&a.onset_sample), "{a:?}");
    assert_eq!(a.onset_time_ns, Some(times[a.onset_sample]));
    assert!((135..=160).contains(&a.end_sample.unwrap()), "{a:?}");
    assert!((195..=210).contains(&b.onset_sample), "{b:?}");
    assert!(b.to_state < a.to_state);
    let full = sim.states[160];
    assert!(
        (a.to_state - full).abs() < 0.3_f64.to_radians(),
        "{a:?} vs {full}"
    );
}

#[test]
fn bad_tracks_and_options_are_errors() {
    let short = PoseTrack::from_positions(vec![Point3::origin(); 3]).unwrap();
    let err = fit_joint(&short, &FitOptions::default()).unwrap_err();
    assert!(
        matches!(err, crate::AnnotateError::TooFewSamples { found: 3, .. }),
        "{err}"
    );
    let track = PoseTrack::from_positions(vec![Point3::origin(); 20]).unwrap();
    let options = FitOptions {
        reference_point_in_child_m: Some(Point3::new(0.1, 0.0, 0.0)),
        ..FitOptions::default()
    };
    assert!(matches!(
        fit_joint(&track, &options),
        Err(crate::AnnotateError::InvalidOptions(_))
    ));
    let options = FitOptions {
        min_travel_m: f64::NAN,
        ..FitOptions::default()
    };
    assert!(matches!(
        fit_joint(&track, &options),
        Err(crate::AnnotateError::InvalidOptions(_))
    ));
    // A track that never moves (exactly) is rigid, not an error.
    let fit = fit_joint(&track, &FitOptions::default()).unwrap();
    assert_eq!(fit.kind, JointKind::Rigid);
}

#[test]
fn reference_point_sets_the_anchor() {
    let settings = SimSettings::new(JointKind::Revolute, true);
    let sim = simulate(&settings, 31);
    let reference = Point3::new(0.05, -0.1, 0.2);
    let options = FitOptions {
        reference_point_in_child_m: Some(reference),
        ..FitOptions::default()
    };
    let fit = fit_joint(&sim.track, &options).unwrap();
    let axis = fit.axis.unwrap();
    // The anchor is the foot of the reference point on the axis, at every state.
    let pose = sim.track.pose(0).unwrap();
    let p = (pose * reference).coords - axis.anchor_m.coords;
    assert!(
        p.dot(&axis.direction).abs() < 0.002,
        "{}",
        p.dot(&axis.direction)
    );
}

/// Regression: a bias that switches on halfway (another marker taking over) is not white noise,
/// and the LM covariance alone reported an axis σ far below the error it causes; the
/// delete-a-block jackknife keeps the reported 1σ honest.
#[test]
fn uncertainty_stays_honest_when_a_biased_marker_takes_over_midway() {
    let mut settings = SimSettings::new(JointKind::Revolute, true);
    settings.outlier_fraction = 0.0;
    let mut rng = ChaCha8Rng::seed_from_u64(41);
    let mut within = (0, 0);
    let trials = 24;
    for t in 0..trials {
        settings.switch_bias = Some((
            random_unit(&mut rng) * 0.003,
            random_unit(&mut rng) * 0.5_f64.to_radians(),
        ));
        let sim = simulate(&settings, 900 + t);
        let fit = fit_joint(&sim.track, &FitOptions::default()).unwrap();
        let e = evaluate(&sim, &fit);
        assert!(e.kind_ok, "trial {t}: wrong type");
        within.0 += usize::from(e.axis_deg <= 2.0 * e.axis_sigma_deg);
        within.1 += usize::from(e.anchor_mm <= 2.0 * e.anchor_sigma_mm);
        println!(
            "trial {t}: axis {:.3}° (σ {:.3}°), anchor {:.2} mm (σ {:.2} mm)",
            e.axis_deg, e.axis_sigma_deg, e.anchor_mm, e.anchor_sigma_mm
        );
    }
    println!(
        "within 2σ: axis {}/{trials}, anchor {}/{trials}",
        within.0, within.1
    );
    assert!(
        within.0 * 10 >= trials as usize * 8,
        "axis σ not honest: {within:?}"
    );
    assert!(
        within.1 * 10 >= trials as usize * 8,
        "anchor σ not honest: {within:?}"
    );
}

/// A door on `axis` through `anchor`, its markers' centroid at `p0` when closed: still until
/// sample `rest`, opened by `open_rad` over `swing` samples, held open for `hold`, closed over
/// `swing`, still for the rest of `n`; Gaussian noise of (position m, rotation rad) `still`
/// and `moving` per component.
struct DoorOpenedOnce {
    axis: Unit<Vector3<f64>>,
    anchor: Vector3<f64>,
    p0: Vector3<f64>,
    open_rad: f64,
    n: usize,
    rest: usize,
    swing: usize,
    hold: usize,
    still: (f64, f64),
    moving: (f64, f64),
}

impl DoorOpenedOnce {
    fn fit(&self, seed: u64) -> JointFit {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (opened, closing) = (self.rest + self.swing, self.rest + self.swing + self.hold);
        let poses: Vec<_> = (0..self.n)
            .map(|i| {
                let (f, moving) = if i < self.rest {
                    (0.0, false)
                } else if i < opened {
                    (smoothstep((i - self.rest) as f64 / self.swing as f64), true)
                } else if i < closing {
                    (1.0, false)
                } else if i < closing + self.swing {
                    (
                        1.0 - smoothstep((i - closing) as f64 / self.swing as f64),
                        true,
                    )
                } else {
                    (0.0, false)
                };
                let (sigma_p, sigma_r) = if moving { self.moving } else { self.still };
                noisy_door_pose(
                    &mut rng,
                    (&self.axis, self.anchor, self.p0),
                    f * self.open_rad,
                    sigma_p,
                    sigma_r,
                )
            })
            .collect();
        fit_joint(
            &PoseTrack::from_poses(&poses).unwrap(),
            &FitOptions::default(),
        )
        .unwrap()
    }
}

/// A door still for most of the take, opened once, briefly, its moving samples forty times
/// noisier than its still ones (motion blur, the cameras' time offset; the virtual lab's
/// fridge-0013 door: 0.05 mm still, about 1 mm and spikes of centimetres moving). With a
/// fresh state drawn from the whole range for every still sample too, the still link with the
/// motion as outliers won (fails so before the still samples' prior).
#[test]
fn a_door_opened_briefly_is_revolute_not_a_still_link_with_its_motion_as_outliers() {
    let anchor = Vector3::new(0.3, -0.4, 1.9);
    let door = DoorOpenedOnce {
        axis: Unit::new_normalize(Vector3::new(0.02, 1.0, -0.01)),
        anchor,
        p0: anchor + Vector3::new(-0.35, 0.1, 0.05),
        open_rad: PI / 2.0,
        n: 250,
        rest: 85,
        swing: 45,
        hold: 10,
        still: (0.00005, 0.03_f64.to_radians()),
        moving: (0.002, 1.0_f64.to_radians()),
    };
    let fit = door.fit(13);
    assert_eq!(fit.kind, JointKind::Revolute, "{:#?}", fit.candidates);
    let found = fit.axis.unwrap().direction.into_inner();
    let axis_deg = pokenet_geom::safe_acos(found.dot(&door.axis).abs()).to_degrees();
    assert!(axis_deg < 0.5, "axis {axis_deg:.3}°");
    let span = fit.observed_range[1] - fit.observed_range[0];
    assert!((span.to_degrees() - 90.0).abs() < 2.0, "range {span}");
}

/// A door opened for a few seconds of a long take moves in under 15 % of its samples, so the
/// 85th percentile of its travel from the start is zero; the minimum-motion gate must still
/// see the motion the revolute model's inliers span (the virtual lab's storage_furniture-0053
/// left door: 33° in 44 of 309 frame sets, labelled "never moved" before).
#[test]
fn a_door_moved_in_under_a_seventh_of_the_take_passes_the_minimum_motion_gate() {
    let anchor = Vector3::new(-0.2, 0.1, 1.6);
    let fit = DoorOpenedOnce {
        axis: Unit::new_normalize(Vector3::new(0.01, -1.0, 0.02)),
        anchor,
        p0: anchor + Vector3::new(0.45, 0.0, 0.1),
        open_rad: 33.0_f64.to_radians(),
        n: 309,
        rest: 150,
        swing: 20,
        hold: 4,
        still: (0.0001, 0.05_f64.to_radians()),
        moving: (0.0005, 0.2_f64.to_radians()),
    }
    .fit(53);
    assert_eq!(fit.kind, JointKind::Revolute, "{:#?}", fit.candidates);
    let span = fit.observed_range[1] - fit.observed_range[0];
    assert!(
        (span.to_degrees() - 33.0).abs() < 1.0,
        "range {:.2}°",
        span.to_degrees()
    );
}

/// A door still for most of a long take and opened once: the 1σ's jackknife cut its samples
/// into runs of equal counts, so one run held the whole swing, and the refit without it had
/// nothing left to turn (the virtual lab's storage_furniture-0031 doors: axis 1σ 23° for a
/// 0.1° error, anchor 1σ 154 mm for 2 mm). With runs that each hold a share of the motion, the
/// 1σ stays the size of the errors: over 12 noise draws, the RMS of the errors is within
/// 0.3–3 times the median 1σ for the axis and the anchor.
#[test]
fn a_door_opened_once_in_a_long_still_take_gets_a_sigma_the_size_of_its_errors() {
    let anchor = Vector3::new(-0.2, 0.1, 1.6);
    let door = DoorOpenedOnce {
        axis: Unit::new_normalize(Vector3::new(0.01, -1.0, 0.02)),
        anchor,
        p0: anchor + Vector3::new(0.45, 0.0, 0.1),
        open_rad: 80.0_f64.to_radians(),
        n: 300,
        rest: 200,
        swing: 25,
        hold: 10,
        still: (0.0003, 0.1_f64.to_radians()),
        moving: (0.0003, 0.1_f64.to_radians()),
    };
    let (mut axis_err, mut anchor_err) = (Vec::new(), Vec::new());
    let (mut axis_sigma, mut anchor_sigma) = (Vec::new(), Vec::new());
    for seed in 0..12 {
        let fit = door.fit(100 + seed);
        assert_eq!(fit.kind, JointKind::Revolute, "{:#?}", fit.candidates);
        let a = fit.axis.unwrap();
        let found = a.direction.into_inner();
        axis_err.push(pokenet_geom::safe_acos(found.dot(&door.axis).abs()).to_degrees());
        let v = a.anchor_m.coords - door.anchor;
        anchor_err.push((v - door.axis.into_inner() * v.dot(&door.axis)).norm() * 1e3);
        axis_sigma.push(a.axis_sigma_deg);
        anchor_sigma.push(a.anchor_sigma_mm);
    }
    let rms = |v: &[f64]| (v.iter().map(|e| e * e).sum::<f64>() / v.len() as f64).sqrt();
    let (axis_rms, anchor_rms) = (rms(&axis_err), rms(&anchor_err));
    let (axis_med, anchor_med) = (
        crate::fit::median(&mut axis_sigma),
        crate::fit::median(&mut anchor_sigma),
    );
    assert!(
        (0.3..3.0).contains(&(axis_rms / axis_med)),
        "axis: RMS error {axis_rms:.4}°, median 1σ {axis_med:.4}°"
    );
    assert!(
        (0.3..3.0).contains(&(anchor_rms / anchor_med)),
        "anchor: RMS error {anchor_rms:.3} mm, median 1σ {anchor_med:.3} mm"
    );
}

/// A lid first seen mid-swing, through the demonstrator's fingers: its first three views are
/// turned 1.5° too far about the hinge (fingers over a marker's border; the virtual lab's
/// laptop-0016, box-0019 and trash_can-0029) and their pose sigmas say they were measured
/// five times worse. Zeroed at the first inlier, every state is off by 1.5°; zeroed at the
/// first view measured as well as the median, they are right.
#[test]
fn a_first_view_measured_poorly_is_not_the_states_zero() {
    use crate::PoseSigma;
    let axis = Unit::new_normalize(Vector3::new(1.0, 0.02, -0.03));
    let anchor = Vector3::new(0.1, -0.05, 1.5);
    let p0 = anchor + Vector3::new(0.0, -0.05, 0.25);
    let mut rng = ChaCha8Rng::seed_from_u64(16);
    let n = 90;
    // Seen from 10° open, opening to 80°, held, closing to 10°.
    let truth: Vec<f64> = (0..n)
        .map(|i| {
            let f = if i < 30 {
                smoothstep(i as f64 / 30.0 + 0.2)
            } else if i < 60 {
                1.0
            } else {
                1.0 - smoothstep((i - 60) as f64 / 30.0)
            };
            (10.0 + 70.0 * f).to_radians()
        })
        .collect();
    let bias = 1.5_f64.to_radians();
    let poses: Vec<_> = truth
        .iter()
        .enumerate()
        .map(|(i, &q)| {
            let q = q + if i < 3 { bias } else { 0.0 };
            noisy_door_pose(
                &mut rng,
                (&axis, anchor, p0),
                q,
                0.0002,
                0.05_f64.to_radians(),
            )
        })
        .collect();
    let sigmas: Vec<PoseSigma> = (0..n)
        .map(|i| {
            let worse = if i < 3 {
                5.0
            } else {
                1.0 + 0.01 * (i % 7) as f64
            };
            PoseSigma::new(0.1_f64.to_radians() * worse, 0.0003 * worse)
        })
        .collect();
    let track = PoseTrack::from_poses(&poses).unwrap();
    // Mean |state error| relative to the truth at the fit's zero sample, degrees.
    let state_error_deg = |fit: &JointFit| {
        let z = fit.zero_sample;
        let sign = if fit.states[n - 31] > 0.0 { 1.0 } else { -1.0 };
        (3..n)
            .map(|i| (fit.states[i] - sign * (truth[i] - truth[z])).abs())
            .sum::<f64>()
            .to_degrees()
            / (n - 3) as f64
    };
    let plain = fit_joint(&track, &FitOptions::default()).unwrap();
    assert_eq!(plain.kind, JointKind::Revolute);
    assert_eq!(plain.zero_sample, 0);
    let plain_deg = state_error_deg(&plain);
    assert!(plain_deg > 1.2, "{plain_deg:.3}°");
    let measured = fit_joint(
        &track.with_pose_sigmas(sigmas).unwrap(),
        &FitOptions::default(),
    )
    .unwrap();
    assert_eq!(measured.kind, JointKind::Revolute);
    assert_eq!(measured.zero_sample, 3);
    let measured_deg = state_error_deg(&measured);
    assert!(measured_deg < 0.1, "{measured_deg:.3}°");
}

/// Pose sigmas must be one per sample, finite and non-negative.
#[test]
fn pose_sigmas_that_do_not_fit_the_track_are_errors() {
    use crate::PoseSigma;
    let poses = vec![Transform::<ParentLink, ChildLink>::identity(); 3];
    let good = PoseSigma::new(0.001, 0.0001);
    let track = PoseTrack::from_poses(&poses).unwrap();
    assert!(track.clone().with_pose_sigmas(vec![good; 2]).is_err());
    let mut bad = vec![good; 3];
    bad[1].rotation_rad = f64::NAN;
    let e = track.clone().with_pose_sigmas(bad).unwrap_err().to_string();
    assert!(e.contains("pose sigma 1"), "{e}");
    assert!(track.with_pose_sigmas(vec![good; 3]).is_ok());
}

/// A door still for 100 samples, 60 of them seen only through one far, small marker whose
/// pose sigmas say it was measured 25 times worse and whose states scatter by 1.5°, then
/// opened: its first operation is the opening, not the scatter (the virtual lab's
/// storage_furniture-0042 right door, whose spurious first operation put it first in the
/// order).
#[test]
fn poorly_measured_samples_do_not_start_an_operation() {
    use crate::PoseSigma;
    let axis = Unit::new_normalize(Vector3::new(0.01, -1.0, 0.02));
    let anchor = Vector3::new(0.3, 0.1, 2.6);
    let p0 = anchor + Vector3::new(-0.35, 0.0, -0.02);
    let mut rng = ChaCha8Rng::seed_from_u64(42);
    let n = 160;
    let poor = |i: usize| (20..80).contains(&i);
    let truth: Vec<f64> = (0..n)
        .map(|i| {
            if i < 100 {
                0.0
            } else {
                smoothstep((i - 100) as f64 / 30.0) * 1.4
            }
        })
        .collect();
    let poses: Vec<_> = truth
        .iter()
        .enumerate()
        .map(|(i, &q)| {
            // The poor views scatter about the hinge, where the fit's residuals cannot see it.
            let q = if poor(i) {
                q + 1.5_f64.to_radians() * gauss(&mut rng)
            } else {
                q
            };
            noisy_door_pose(
                &mut rng,
                (&axis, anchor, p0),
                q,
                0.0002,
                0.1_f64.to_radians(),
            )
        })
        .collect();
    let sigmas: Vec<PoseSigma> = (0..n)
        .map(|i| {
            let worse = if poor(i) { 25.0 } else { 1.0 };
            PoseSigma::new(0.1_f64.to_radians() * worse, 0.0002 * worse)
        })
        .collect();
    let times: Vec<i64> = (0..n as i64).map(|i| i * 66_666_667).collect();
    let track = PoseTrack::from_poses(&poses)
        .unwrap()
        .with_timestamps_ns(times)
        .unwrap();
    let plain = fit_joint(&track, &FitOptions::default()).unwrap();
    assert_eq!(plain.kind, JointKind::Revolute);
    let plain_onset = plain.operations[0].onset_sample;
    assert!(
        plain_onset < 80,
        "without sigmas the scatter starts it: {plain_onset}"
    );
    let measured = fit_joint(
        &track.with_pose_sigmas(sigmas).unwrap(),
        &FitOptions::default(),
    )
    .unwrap();
    assert_eq!(measured.kind, JointKind::Revolute);
    let onset = measured.operations[0].onset_sample;
    assert!((100..=104).contains(&onset), "onset {onset}");
}

/// The virtual lab's washing_machine-0017 door: closed and opened 84° while two cameras see
/// its markers, then left open where one small marker seen at a slant is all that pins it, its
/// position off by centimetres along that camera's ray and scattered along it. A prismatic
/// joint along the ray explained the open stretch tightly and called the closed pose and the
/// opening (a third of the take) outliers, and BIC preferred it over the revolute fit that
/// explains every sample, loosely (fails so before the explained-turn gate).
#[test]
fn a_door_left_open_where_one_slanted_marker_sees_it_is_revolute_not_a_slide_along_the_ray() {
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    let axis = Unit::new_normalize(Vector3::new(0.0, 0.0, -1.0));
    let anchor = Vector3::new(-0.21, -0.32, 0.0);
    let p0 = Vector3::new(-0.16, -0.32, 0.35);
    let ray = Vector3::new(0.55, -0.47, -0.69).normalize();
    let open_rad = 84.0_f64.to_radians();
    let poses: Vec<_> = (0..138)
        .map(|i| {
            let f = smoothstep((f64::from(i) - 22.0) / 25.0);
            let pose = noisy_door_pose(
                &mut rng,
                (&axis, anchor, p0),
                f * open_rad,
                0.0008,
                1.0_f64.to_radians(),
            );
            if i < 47 {
                return pose;
            }
            let along_m = 0.05 + 0.02 * gauss(&mut rng);
            let turn = Vector3::new(gauss(&mut rng), gauss(&mut rng), gauss(&mut rng))
                * 2.0_f64.to_radians();
            Transform::from_parts(
                pose.translation_m() + ray * along_m,
                UnitQuaternion::from_scaled_axis(turn) * pose.rotation(),
            )
        })
        .collect();
    let fit = fit_joint(
        &PoseTrack::from_poses(&poses).unwrap(),
        &FitOptions::default(),
    )
    .unwrap();
    assert_eq!(fit.kind, JointKind::Revolute, "{:#?}", fit.candidates);
    let found = fit.axis.unwrap().direction.into_inner();
    let axis_deg = pokenet_geom::safe_acos(found.dot(&axis).abs()).to_degrees();
    assert!(axis_deg < 5.0, "axis {axis_deg:.2}°");
}

/// A door seen by one camera at a time, as a marker seen alone is: each pose is off by 8 mm
/// along that camera's ray and by 0.3 mm across it, and its pose covariance says so. Weighted
/// alike in every direction, the ray errors tilt the axis; weighted by the covariance's shape,
/// the fit follows the well-measured directions and its axis is several times closer.
#[test]
fn poses_pinned_weakly_along_their_rays_are_weighted_by_their_covariance() {
    use crate::PoseSigma;
    use nalgebra::{Matrix3, Matrix6};
    let axis = Unit::new_normalize(Vector3::new(0.05, -1.0, 0.08));
    let anchor = Vector3::new(0.2, 0.0, 1.6);
    let p0 = anchor + Vector3::new(0.35, 0.0, -0.05);
    let cameras = [Vector3::new(-0.4, -0.3, 0.0), Vector3::new(0.5, -0.2, 0.1)];
    let (along_m, across_m, rotation_rad) = (0.008, 0.0003, 1.0_f64.to_radians());
    let mut rng = ChaCha8Rng::seed_from_u64(23);
    let n = 160;
    let mut poses = Vec::with_capacity(n);
    let mut sigmas = Vec::with_capacity(n);
    for i in 0..n {
        let f = if i < n / 2 {
            smoothstep(i as f64 / (n / 2) as f64)
        } else {
            1.0 - smoothstep((i - n / 2) as f64 / (n / 2) as f64)
        };
        let q = (5.0 + 80.0 * f).to_radians();
        let rot = UnitQuaternion::from_axis_angle(&axis, q);
        let at = anchor + rot * (p0 - anchor);
        // Cameras take turns in runs of 20 samples.
        let ray = (at - cameras[(i / 20) % 2]).normalize();
        let across = random_unit(&mut rng).cross(&ray).normalize();
        let error = ray * (along_m * gauss(&mut rng)) + across * (across_m * gauss(&mut rng));
        let dr = Vector3::new(gauss(&mut rng), gauss(&mut rng), gauss(&mut rng)) * rotation_rad;
        let parent_from_child = UnitQuaternion::from_scaled_axis(dr) * rot;
        poses.push(Transform::<ParentLink, ChildLink>::from_parts(
            at + error,
            parent_from_child,
        ));
        // The covariance in the child frame, `[ω, v]`.
        let r = parent_from_child.to_rotation_matrix().into_inner();
        let position = ray * ray.transpose() * along_m.powi(2)
            + (Matrix3::identity() - ray * ray.transpose()) * across_m.powi(2);
        let mut covariance = Matrix6::zeros();
        covariance
            .fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&(Matrix3::identity() * rotation_rad.powi(2)));
        covariance
            .fixed_view_mut::<3, 3>(3, 3)
            .copy_from(&(r.transpose() * position * r));
        sigmas.push(PoseSigma {
            rotation_rad: rotation_rad * 3f64.sqrt(),
            translation_m: covariance.fixed_view::<3, 3>(3, 3).trace().sqrt(),
            covariance: Some(covariance),
        });
    }
    let track = PoseTrack::from_poses(&poses)
        .unwrap()
        .with_pose_sigmas(sigmas)
        .unwrap();
    let axis_deg = |fit: &JointFit| {
        assert_eq!(fit.kind, JointKind::Revolute);
        let a = fit.axis.as_ref().unwrap();
        pokenet_geom::safe_acos(a.direction.dot(&axis).abs()).to_degrees()
    };
    let alike = fit_joint(
        &track,
        &FitOptions {
            anisotropic_weights: false,
            ..FitOptions::default()
        },
    )
    .unwrap();
    let weighted = fit_joint(&track, &FitOptions::default()).unwrap();
    let (alike_deg, weighted_deg) = (axis_deg(&alike), axis_deg(&weighted));
    assert!(
        weighted_deg < 0.3 * alike_deg && weighted_deg < 0.3,
        "alike {alike_deg:.3}°, weighted {weighted_deg:.3}°"
    );
}
