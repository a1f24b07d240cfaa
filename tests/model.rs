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
//! - `predict` writes JSON and URDF, from a clip, an annotated take, and a raw take annotated
//!   in-process (a take without rig calibration or object description is a clear error);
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

/// `pokenet predict --recording TAKE [--labels L] --out OUT [--urdf U]` with a run.
fn predict_take(
    run: &Path,
    take: &Path,
    labels: Option<&Path>,
    out: &Path,
    urdf: Option<&Path>,
) -> Output {
    let mut args = vec![
        "predict",
        "--checkpoint",
        s(run),
        "--recording",
        s(take),
        "--out",
        s(out),
    ];
    if let Some(l) = labels {
        args.extend(["--labels", s(l)]);
    }
    if let Some(u) = urdf {
        args.extend(["--urdf", s(u)]);
    }
    pokenet(&args)
}

/// Simulates `DIR/microwave.mcap` (its truth and object description beside it) with `extra`.
fn sim_microwave(dir: &Path, extra: &[&str]) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let take = dir.join("microwave.mcap");
    let mut args = vec!["sim", "--category", "microwave", "--out", s(&take)];
    args.extend_from_slice(extra);
    ok(&pokenet(&args));
    take
}

fn read_json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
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
    let take = sim_microwave(
        &takes,
        &["--seed", "3", "--fps", "10", "--color-size", "320x180"],
    );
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
    ok(&predict_take(
        &run,
        &take,
        Some(&labels.join("microwave/labels.json")),
        &json,
        None,
    ));
    let p = read_json(&json);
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

/// `predict --recording` without labels: the raw take (rig calibration and object description,
/// no labels) is annotated in-process for the crop. Full-size colour: at 320x180 or 640x360 the
/// markers are too small for the tracker.
#[test]
fn predict_on_a_raw_take_annotates_it_in_process() {
    let dir = tempfile::tempdir().unwrap();
    let take = sim_microwave(
        &dir.path().join("takes"),
        &["--seed", "5", "--fps", "5", "--color-encoding", "mono8"],
    );
    let run = short_run(dir.path(), "run", &[]);
    let (json, urdf) = (
        dir.path().join("joints.json"),
        dir.path().join("joints.urdf"),
    );
    let predict = |recording: &Path| predict_take(&run, recording, None, &json, Some(&urdf));
    ok(&predict(&take));
    let p = read_json(&json);
    assert_eq!(p["format"], "pokenet.prediction");
    assert_eq!(p["clip_id"], "microwave");
    assert!(p["frame"].as_str().unwrap().contains("optical frame"));
    let slots = p["slots"].as_array().unwrap();
    assert_eq!(slots.len(), 6);
    for j in slots.iter().chain(p["joints"].as_array().unwrap()) {
        assert!(["revolute", "prismatic"].contains(&j["type"].as_str().unwrap()));
        let axis: Vec<f64> = j["axis"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        let norm = axis.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!((norm - 1.0).abs() < 1e-3, "unit axis: {axis:?}");
        assert_eq!(j["anchor_m"].as_array().unwrap().len(), 3);
        assert_eq!(j["states"].as_array().unwrap().len(), 12);
        assert!(j["confidence"].as_f64().unwrap() >= 0.0);
    }
    let urdf_text = std::fs::read_to_string(&urdf).unwrap();
    assert!(urdf_text.contains("<robot"));
    assert_eq!(
        urdf_text.matches("<joint ").count(),
        p["joints"].as_array().unwrap().len()
    );

    // The same as annotating to a file first and predicting with `--labels`: the in-memory
    // labels pack the same clip.
    let labels = dir.path().join("labels");
    ok(&pokenet(&[
        "annotate",
        "take",
        "--recording",
        s(&take),
        "--out",
        s(&labels),
    ]));
    let from_file = dir.path().join("from-file.json");
    ok(&predict_take(
        &run,
        &take,
        Some(&labels.join("labels.json")),
        &from_file,
        None,
    ));
    assert_eq!(
        p,
        read_json(&from_file),
        "raw take and annotated take give the same prediction"
    );

    // Without its object description: an error naming the file looked for.
    let bare = dir.path().join("bare");
    std::fs::create_dir_all(&bare).unwrap();
    let lone = bare.join("microwave.mcap");
    std::fs::copy(&take, &lone).unwrap();
    let err = fails(&predict(&lone));
    assert!(
        err.contains("no object description") && err.contains("microwave-0005.object.yaml"),
        "{err}"
    );
    // A take recorded without a rig calibration (the committed synthetic capture).
    let uncalibrated = Path::new(env!("CARGO_MANIFEST_DIR")).join("samples/capture/synthetic.mcap");
    let err = fails(&predict(&uncalibrated));
    assert!(
        err.contains("synthetic.mcap") && err.contains("without a calibration"),
        "{err}"
    );
}

/// `bench model --checkpointing balanced` runs with burn's balanced checkpointing and says so;
/// an unknown strategy is refused by name.
#[test]
fn bench_model_runs_with_balanced_checkpointing_and_refuses_unknown_strategies() {
    let bench = |extra: &[&str]| {
        let mut args = vec!["bench", "model", "--configs", "small", "--steps", "1"];
        args.extend_from_slice(extra);
        pokenet(&args)
    };
    let out = bench(&["--batch", "2", "--checkpointing", "balanced", "--json"]);
    let rows: Value = serde_json::from_str(&ok(&out)).unwrap();
    let row = &rows[0];
    assert_eq!(row["config"], "small");
    assert_eq!(row["checkpointing"], "balanced");
    assert!(row["step_s"].as_f64().unwrap() > 0.0);
    assert!(row["peak_rss_bytes"].as_u64().unwrap() > 0);
    let err = fails(&bench(&["--checkpointing", "bogus"]));
    assert!(err.contains("checkpointing \"bogus\""), "{err}");
}
