//! Fits every real pose log of `../shared/data/articulation-logs/` (position-only tracks of a
//! real drawer, two cabinet doors and a dishwasher door, from the `tum-vision/articulation`
//! stack): the drawer must come out prismatic, the doors and the dishwasher revolute, every
//! file.

use std::path::PathBuf;

use pokenet_annotate::{FitOptions, JointKind, PoseTrack, fit_joint};

fn logs_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/data/articulation-logs/mechanisms_iros_2010")
}

#[test]
fn every_real_log_gets_its_joint_type() {
    let dir = logs_dir();
    if !dir.is_dir() {
        println!("skipped: no articulation logs at {}", dir.display());
        return;
    }
    let mut failures = Vec::new();
    let mut count = 0;
    for (folder, expected) in [
        ("drawer", JointKind::Prismatic),
        ("dishwasher", JointKind::Revolute),
        ("left_door", JointKind::Revolute),
        ("right_door", JointKind::Revolute),
    ] {
        let mut files: Vec<PathBuf> = std::fs::read_dir(dir.join(folder))
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|e| e == "log"))
            .collect();
        files.sort();
        assert!(!files.is_empty(), "no logs in {folder}");
        for path in files {
            let track = PoseTrack::load(&path).unwrap();
            let start = std::time::Instant::now();
            let fit = fit_joint(&track, &FitOptions::default()).unwrap();
            let ms = start.elapsed().as_secs_f64() * 1e3;
            count += 1;
            let axis = fit.axis.as_ref();
            let (lo, hi) = (fit.observed_range[0], fit.observed_range[1]);
            let (range, unit) = if fit.kind == JointKind::Revolute {
                (
                    format!("[{:.1}, {:.1}]", lo.to_degrees(), hi.to_degrees()),
                    "°",
                )
            } else {
                (format!("[{:.1}, {:.1}]", lo * 1e3, hi * 1e3), " mm")
            };
            println!(
                "{folder}/{}: {} samples → {} in {ms:.1} ms; axis {} ± {:.2}°, anchor {} ± {:.1} mm, \
                 range {range}{unit}, rms {:.2} mm, outliers {:.1}%, BIC margin {}, onset {:?}",
                path.file_name().unwrap().to_string_lossy(),
                track.len(),
                fit.kind,
                axis.map_or("-".into(), |a| format!(
                    "[{:.3}, {:.3}, {:.3}]",
                    a.direction.x, a.direction.y, a.direction.z
                )),
                axis.map_or(0.0, |a| a.axis_sigma_deg),
                axis.map_or("-".into(), |a| format!(
                    "[{:.3}, {:.3}, {:.3}] m",
                    a.anchor_m.x, a.anchor_m.y, a.anchor_m.z
                )),
                axis.map_or(0.0, |a| a.anchor_sigma_mm),
                fit.residual_rms_mm,
                fit.outlier_fraction * 100.0,
                fit.bic_margin.map_or("-".into(), |m| format!("{m:.0}")),
                fit.first_onset().map(|o| o.onset_sample),
            );
            if fit.kind != expected {
                failures.push(format!(
                    "{}: {} (expected {expected})",
                    path.display(),
                    fit.kind
                ));
            }
        }
    }
    println!("{count} real logs fitted");
    assert!(failures.is_empty(), "{failures:#?}");
}
