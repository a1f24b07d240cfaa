//! End-to-end tests of `pokenet train | eval | predict` on the committed virtual-lab corpus
//! `samples/model/corpus16` (16 clips × 12 frames × 512 points; `samples/model/README.md` says
//! how it was made), running the real binary.
//!
//! Covered:
//! - overfitting the 16 clips drives the training axis error below 2° (the whole chain learns:
//!   corpus reading, normalisation, sampling, network, matching, loss, optimiser, checkpoints,
//!   evaluation with the official metrics);
//! - the run folder: `config.json`, best and last checkpoints, `metrics.jsonl`, `loss.png`;
//!   resuming continues from the last epoch and a folder holding a run is not overwritten;
//! - `predict` writes JSON and URDF;
//! - bad input: a corpus of another format version, a checkpoint of another configuration (asked
//!   for, or its weights swapped in), clips with fewer points than the network takes.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use serde_json::Value;

fn corpus() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("samples/model/corpus16")
}

fn pokenet(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_pokenet"))
        .args(args)
        .output()
        .expect("running pokenet")
}

fn ok(out: &Output) -> String {
    assert!(
        out.status.success(),
        "pokenet failed: {}\n{}",
        String::from_utf8_lossy(&out.stderr),
        String::from_utf8_lossy(&out.stdout)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn fails(out: &Output) -> String {
    assert!(
        !out.status.success(),
        "pokenet should have failed: {}",
        String::from_utf8_lossy(&out.stdout)
    );
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!err.contains("panicked"), "a panic, not an error: {err}");
    err
}

/// `pokenet eval` of a run on the fixture's training split, with more arguments.
fn eval(run: &Path, extra: &[&str]) -> Output {
    let c = corpus();
    let mut args = vec![
        "eval",
        "--checkpoint",
        s(run),
        "--corpus",
        s(&c),
        "--split",
        "train",
    ];
    args.extend_from_slice(extra);
    pokenet(&args)
}

fn s(p: &Path) -> &str {
    p.to_str().expect("UTF-8 path")
}

/// A short run (one epoch of 2 steps) for the tests that need some checkpoint.
fn short_run(dir: &Path, name: &str, extra: &[&str]) -> PathBuf {
    let run = dir.join(name);
    let c = corpus();
    let mut args = vec![
        "train",
        "--corpus",
        s(&c),
        "--out",
        s(&run),
        "--epochs",
        "1",
        "--json",
    ];
    args.extend_from_slice(extra);
    ok(&pokenet(&args));
    run
}

#[test]
fn overfitting_sixteen_virtual_lab_clips_drives_axis_error_below_2_degrees() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("overfit");
    // All 512 points of each clip, no augmentation: the same input every epoch.
    let summary: Value = serde_json::from_str(&ok(&pokenet(&[
        "train",
        "--corpus",
        s(&corpus()),
        "--out",
        s(&run),
        "--config",
        "small",
        "--points",
        "512",
        "--epochs",
        "250",
        "--lr",
        "2e-3",
        "--no-augment",
        "--json",
    ])))
    .unwrap();
    assert_eq!(summary["state"]["epochs_done"], 250);
    for f in [
        "config.json",
        "model-best.mpk",
        "model-last.mpk",
        "optimizer-last.mpk",
        "metrics.jsonl",
        "loss.png",
        "state.json",
    ] {
        assert!(run.join(f).exists(), "{f} missing");
    }
    let report: Value = serde_json::from_str(&ok(&eval(&run, &["--json"]))).unwrap();
    let all = report["metrics"]
        .as_array()
        .unwrap()
        .iter()
        .find(|m| m["category"] == "all")
        .unwrap();
    let axis = all["axis_deg"]["mean"].as_f64().unwrap();
    eprintln!("training axis error {axis:.3}°, report {all}");
    assert_eq!(all["sequences"], 16);
    assert!(axis < 2.0, "training axis error {axis}° ≥ 2°");
}

#[test]
fn run_folder_resume_and_refusal() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let c = corpus();
    let train = |extra: &[&str]| {
        let mut a = vec![
            "train",
            "--corpus",
            s(&c),
            "--out",
            s(&run),
            "--epochs",
            "2",
            "--json",
        ];
        a.extend_from_slice(extra);
        pokenet(&a)
    };
    // Stop after one epoch (2 steps), then resume to the end.
    ok(&train(&["--max-steps", "2"]));
    let lines = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    assert_eq!(lines.lines().count(), 1);
    let err = fails(&train(&[]));
    assert!(err.contains("already holds a training run"), "{err}");
    let summary: Value = serde_json::from_str(&ok(&train(&["--resume"]))).unwrap();
    assert_eq!(summary["state"]["epochs_done"], 2);
    assert_eq!(summary["state"]["steps_done"], 4);
    let lines: Vec<Value> = std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(
        lines
            .iter()
            .map(|l| l["epoch"].as_u64().unwrap())
            .collect::<Vec<_>>(),
        vec![1, 2]
    );
    // Resuming gives the run an uninterrupted one would have had.
    let straight = dir.path().join("straight");
    ok(&pokenet(&[
        "train",
        "--corpus",
        s(&c),
        "--out",
        s(&straight),
        "--epochs",
        "2",
        "--json",
    ]));
    let loss = |p: &Path| -> f64 {
        let l = std::fs::read_to_string(p.join("metrics.jsonl")).unwrap();
        let last: Value = serde_json::from_str(l.lines().last().unwrap()).unwrap();
        last["train"]["total"].as_f64().unwrap()
    };
    let (a, b) = (loss(&run), loss(&straight));
    assert!(
        (a - b).abs() < 1e-4 * b.abs().max(1.0),
        "resumed {a} vs straight {b}"
    );
}

#[test]
fn predict_writes_json_and_urdf() {
    let dir = tempfile::tempdir().unwrap();
    let run = short_run(dir.path(), "run", &[]);
    let clip = std::fs::read_dir(corpus().join("clips"))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    let (json, urdf) = (
        dir.path().join("joints.json"),
        dir.path().join("joints.urdf"),
    );
    let table = ok(&pokenet(&[
        "predict",
        "--checkpoint",
        s(&run),
        "--clip",
        s(&clip),
        "--out",
        s(&json),
        "--urdf",
        s(&urdf),
    ]));
    assert!(table.contains("confidence"), "{table}");
    let p: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(p["format"], "pokenet.prediction");
    assert_eq!(p["slots"].as_array().unwrap().len(), 6);
    let kept = p["joints"].as_array().unwrap();
    let orders: Vec<f64> = kept
        .iter()
        .map(|j| j["order_score"].as_f64().unwrap())
        .collect();
    assert!(
        orders.windows(2).all(|w| w[0] <= w[1]),
        "joints sorted by order: {orders:?}"
    );
    for j in kept {
        assert_eq!(j["states"].as_array().unwrap().len(), 12);
    }
    let urdf = std::fs::read_to_string(&urdf).unwrap();
    assert!(urdf.starts_with("<?xml") && urdf.contains("<robot"));
    assert_eq!(urdf.matches("<joint ").count(), kept.len());
}

#[test]
fn corpus_of_another_version_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let copy = dir.path().join("corpus");
    std::fs::create_dir_all(copy.join("clips")).unwrap();
    for e in std::fs::read_dir(corpus().join("clips")).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, copy.join("clips").join(p.file_name().unwrap())).unwrap();
    }
    let mut manifest: Value =
        serde_json::from_str(&std::fs::read_to_string(corpus().join("manifest.json")).unwrap())
            .unwrap();
    manifest["format_version"] = Value::from(99);
    std::fs::write(copy.join("manifest.json"), manifest.to_string()).unwrap();
    let err = fails(&pokenet(&[
        "train",
        "--corpus",
        s(&copy),
        "--out",
        s(&dir.path().join("run")),
        "--epochs",
        "1",
    ]));
    assert!(
        err.contains("format_version") && err.contains("manifest.json"),
        "{err}"
    );
}

#[test]
fn checkpoint_of_another_configuration_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let run = short_run(dir.path(), "run", &[]);
    // Asked for another configuration than the run's.
    let err = fails(&eval(&run, &["--config", "official"]));
    assert!(
        err.contains("another configuration") && err.contains("d_model"),
        "{err}"
    );
    // Weights of a run with another width swapped into this run.
    let wide = dir.path().join("wide.json");
    let mut config: Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("config.json")).unwrap()).unwrap();
    config["model"]["d_model"] = Value::from(32);
    config["model"]["heads"] = Value::from(4);
    std::fs::write(&wide, config["model"].to_string()).unwrap();
    let other = short_run(dir.path(), "other", &["--config", s(&wide)]);
    std::fs::copy(other.join("model-best.mpk"), run.join("model-best.mpk")).unwrap();
    let err = fails(&eval(&run, &[]));
    assert!(
        err.contains("model-best.mpk") && err.contains("shape"),
        "{err}"
    );
}

#[test]
fn clips_with_fewer_points_than_the_network_takes_are_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let err = fails(&pokenet(&[
        "train",
        "--corpus",
        s(&corpus()),
        "--out",
        s(&dir.path().join("run")),
        "--points",
        "1024",
        "--epochs",
        "1",
    ]));
    assert!(
        err.contains("512 points per frame")
            && err.contains("1024")
            && err.contains(".safetensors"),
        "{err}"
    );
}

#[test]
fn predict_on_an_annotated_take() {
    let dir = tempfile::tempdir().unwrap();
    let takes = dir.path().join("takes");
    let take = takes.join("microwave.mcap");
    std::fs::create_dir_all(&takes).unwrap();
    ok(&pokenet(&[
        "sim",
        "--category",
        "microwave",
        "--seed",
        "3",
        "--fps",
        "10",
        "--color-size",
        "320x180",
        "--out",
        s(&take),
    ]));
    let labels = dir.path().join("labels");
    ok(&pokenet(&[
        "corpus",
        "truth-labels",
        "--takes",
        s(&takes),
        "--out",
        s(&labels),
    ]));
    let run = short_run(dir.path(), "run", &[]);
    let json = dir.path().join("joints.json");
    ok(&pokenet(&[
        "predict",
        "--checkpoint",
        s(&run),
        "--recording",
        s(&take),
        "--labels",
        s(&labels.join("microwave/labels.json")),
        "--out",
        s(&json),
    ]));
    let p: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(p["clip_id"], "microwave");
    assert_eq!(p["slots"][0]["states"].as_array().unwrap().len(), 12);
    // A clip and a take at once is refused.
    let clip = std::fs::read_dir(corpus().join("clips"))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    fails(&pokenet(&[
        "predict",
        "--checkpoint",
        s(&run),
        "--clip",
        s(&clip),
        "--recording",
        s(&take),
        "--out",
        s(&json),
    ]));
}
