//! Packs every take of a folder in memory and prints its crop's precision and recall against
//! the virtual lab's truth (what `pokenet corpus pack` reports, without writing a corpus).
//!
//! `cargo run --release -p pokenet-corpus --example crop_check -- TAKES LABELS`
//! (`LABELS/<take stem>/labels.json`).

use std::path::PathBuf;

use pokenet_corpus::{
    CropQuality, PackOptions, SplitOptions, TakeSource, check_against_truth, pack_take,
};

fn main() {
    let args: Vec<PathBuf> = std::env::args_os().skip(1).map(PathBuf::from).collect();
    let [takes, labels] = &args[..] else {
        eprintln!("usage: crop_check TAKES LABELS");
        std::process::exit(2);
    };
    let mut files: Vec<PathBuf> = std::fs::read_dir(takes)
        .expect("the takes folder")
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    files.sort();
    let mut all = CropQuality::default();
    let mut by_category: std::collections::BTreeMap<String, CropQuality> = Default::default();
    for recording in files {
        let stem = recording.file_stem().unwrap_or_default().to_owned();
        let source = TakeSource {
            labels: labels.join(&stem).join("labels.json"),
            recording,
        };
        match pack_take(&source, &SplitOptions::default(), &PackOptions::default())
            .and_then(|mut p| check_against_truth(&mut p, &source.labels).map(|q| (p, q)))
        {
            Ok((p, Some(q))) => {
                all.add(&q);
                by_category
                    .entry(p.clip.meta.category.clone())
                    .or_default()
                    .add(&q);
                if std::env::var_os("CROP_CHECK_FRAMES").is_some() {
                    let truth =
                        pokenet_sim::GroundTruth::load(&pokenet_sim::truth_path(&source.recording))
                            .unwrap();
                    for (k, d) in p.detail.iter().enumerate() {
                        let f = pokenet_corpus::crop_quality(
                            &truth,
                            "cam0_depth",
                            std::slice::from_ref(d),
                        )
                        .unwrap();
                        println!(
                            "  frame {k}: kept {} precision {:.3} recall {:.3} counts {:?}",
                            f.kept,
                            f.precision(),
                            f.recall(),
                            p.report.counts[k]
                        );
                    }
                }
                let kept_min = p.report.counts.iter().map(|c| c.kept).min().unwrap_or(0);
                // Recorded gravity against the truth's (the world's −z in the depth camera).
                let gravity = p
                    .clip
                    .meta
                    .extra
                    .get(pokenet_corpus::GRAVITY_KEY)
                    .and_then(|g| serde_json::from_str::<[f64; 3]>(g).ok())
                    .map_or_else(
                        || "gravity -".to_owned(),
                        |g| {
                            let truth = pokenet_sim::GroundTruth::load(&pokenet_sim::truth_path(
                                &source.recording,
                            ))
                            .unwrap();
                            let cam = truth.rig.camera("cam0_depth").unwrap();
                            let world_from_camera =
                                *(truth.world_from_rig * cam.camera_from_rig.inverse()).isometry();
                            let t = world_from_camera.inverse() * -nalgebra::Vector3::z();
                            format!(
                                "gravity {:.2}°",
                                nalgebra::Vector3::from(g).angle(&t).to_degrees()
                            )
                        },
                    );
                println!(
                    "{:28} precision {:5.1} %  recall {:5.1} %  hand {:6}  kept_min {kept_min:6}  planes {}  {gravity}  {:.2} s",
                    stem.to_string_lossy(),
                    q.precision() * 100.0,
                    q.recall() * 100.0,
                    q.kept_on_hand,
                    p.report.planes,
                    p.report.timing.total_s()
                );
            }
            Ok((_, None)) => println!("{:28} no truth", stem.to_string_lossy()),
            Err(e) => println!("{:28} FAILED {e}", stem.to_string_lossy()),
        }
    }
    for (category, q) in &by_category {
        println!(
            "category {category:18} precision {:5.1} %  recall {:5.1} %{}",
            q.precision() * 100.0,
            q.recall() * 100.0,
            if q.precision() < 0.95 || q.recall() < 0.9 {
                "  FAILS"
            } else {
                ""
            }
        );
    }
    println!(
        "all: precision {:.2} %  recall {:.2} %  ({} frames)",
        all.precision() * 100.0,
        all.recall() * 100.0,
        all.frames
    );
}
