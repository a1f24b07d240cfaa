//! End-to-end tests of `pokenet annotate …` on real files.
//!
//! - `annotate track` on the real mechanism logs in `../shared/data/articulation-logs/`
//!   (position-only tracks of a real drawer, doors and a dishwasher): the drawer prismatic, the
//!   doors and the dishwasher revolute, every file; each fit file names its input's checksum;
//! - a bad track among good ones: listed with its reason (file and line), the others still
//!   fitted and written, a non-zero exit.

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;

fn logs() -> Option<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../shared/data/articulation-logs/mechanisms_iros_2010");
    dir.is_dir().then_some(dir)
}

#[test]
fn real_logs_get_their_joint_types() {
    let Some(dir) = logs() else {
        eprintln!("skipped: ../shared/data/articulation-logs is not here");
        return;
    };
    let mut files: Vec<PathBuf> = Vec::new();
    for kind in ["drawer", "dishwasher", "left_door", "right_door"] {
        let mut more: Vec<PathBuf> = std::fs::read_dir(dir.join(kind))
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|e| e == "log"))
            .collect();
        more.sort();
        files.extend(more);
    }
    assert!(files.len() >= 30, "{} logs", files.len());
    let out = tempfile::tempdir().unwrap();
    let output = Command::new(env!("CARGO_BIN_EXE_pokenet"))
        .args(["annotate", "track", "--json", "--out"])
        .arg(out.path())
        .args(&files)
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let results: Value = serde_json::from_slice(&output.stdout).unwrap();
    for r in results.as_array().unwrap() {
        let input = r["input"].as_str().unwrap();
        let expected = if input.contains("/drawer/") {
            "prismatic"
        } else {
            "revolute"
        };
        assert_eq!(r["kind"], expected, "{input}: {r}");
        let fit: Value =
            serde_json::from_slice(&std::fs::read(r["fit_file"].as_str().unwrap()).unwrap())
                .unwrap();
        assert_eq!(fit["schema"], "pokenet.track-fit");
        assert_eq!(fit["input_sha256"].as_str().unwrap().len(), 64);
    }
}

#[test]
fn a_bad_track_is_listed_and_the_others_are_still_fitted() {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("slide.log");
    let text: String = (0..200)
        .map(|i| format!("{:.5} 0.1 0.2\n", f64::from(i) * 0.002))
        .collect();
    std::fs::write(&good, text).unwrap();
    let bad = dir.path().join("broken.log");
    std::fs::write(&bad, "0 0 0\n0.1 nan 0\n").unwrap();
    let empty = dir.path().join("empty.log");
    std::fs::write(&empty, "# nothing\n").unwrap();
    let out = dir.path().join("fits");
    let output = Command::new(env!("CARGO_BIN_EXE_pokenet"))
        .args(["annotate", "track", "--out"])
        .arg(&out)
        .args([&bad, &good, &empty])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(!output.status.success(), "{stdout}");
    assert!(!String::from_utf8_lossy(&output.stderr).contains("panicked"));
    assert!(
        stdout.contains("broken.log") && stdout.contains("line 2"),
        "{stdout}"
    );
    assert!(stdout.contains("empty.log"), "{stdout}");
    assert!(stdout.contains("prismatic"), "{stdout}");
    let written: Vec<String> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(
        written.iter().any(|n| n.ends_with("slide.fit.json")),
        "{written:?}"
    );
    assert!(!written.iter().any(|n| n.contains("broken")), "{written:?}");
}

fn pokenet(args: &[&std::ffi::OsStr]) -> std::process::Output {
    let out = Command::new(env!("CARGO_BIN_EXE_pokenet"))
        .args(args)
        .output()
        .unwrap();
    assert!(
        !String::from_utf8_lossy(&out.stderr).contains("panicked"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn os(s: &str) -> &std::ffi::OsStr {
    std::ffi::OsStr::new(s)
}

/// A short virtual-lab take (3 s at 10 fps, mono8) of `category` into `dir`.
fn sim_take(dir: &Path, category: &str, seed: u32) -> PathBuf {
    let out = dir.join(format!("{category}-{seed}.mcap"));
    let seed = seed.to_string();
    let status = pokenet(&[
        os("sim"),
        os("--category"),
        os(category),
        os("--seed"),
        os(&seed),
        os("--fps"),
        os("10"),
        os("--duration"),
        os("3"),
        os("--color-encoding"),
        os("mono8"),
        os("--out"),
        out.as_os_str(),
    ]);
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
    out
}

/// `annotate batch`: labels every take, writes the label files, lists a failing take with its
/// reason without stopping, skips labelled takes on a second run, and `--shard` splits the takes.
/// (`annotate take` and `annotate eval` run on the same files.)
#[test]
fn batch_is_resumable_lists_failures_and_shards() {
    let dir = tempfile::tempdir().unwrap();
    let takes = dir.path().join("takes");
    std::fs::create_dir_all(&takes).unwrap();
    sim_take(&takes, "microwave", 1);
    sim_take(&takes, "drawer_cabinet", 3);
    // A take whose object description is missing fails, the others go on.
    let orphan = sim_take(&takes, "laptop", 4);
    for e in std::fs::read_dir(&takes).unwrap() {
        let p = e.unwrap().path();
        if p.file_name()
            .unwrap()
            .to_string_lossy()
            .starts_with("laptop")
            && p.to_string_lossy().ends_with(".object.yaml")
        {
            std::fs::remove_file(p).unwrap();
        }
    }
    let out = dir.path().join("labels");
    let run = |extra: &[&str]| {
        let mut args = vec![
            os("annotate"),
            os("batch"),
            os("--recordings"),
            takes.as_os_str(),
            os("--out"),
            out.as_os_str(),
            os("--json"),
        ];
        args.extend(extra.iter().map(|s| os(s)));
        let o = pokenet(&args);
        let rows: Value = serde_json::from_slice(&o.stdout)
            .unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&o.stdout)));
        (o.status.success(), rows)
    };
    let (ok, rows) = run(&["--shard", "0/2"]);
    assert!(ok, "{rows}");
    assert_eq!(
        rows.as_array().unwrap().len(),
        2,
        "shard 0/2 of 3 takes: {rows}"
    );
    let (ok, rows) = run(&[]);
    assert!(!ok, "a failed take makes the exit status non-zero");
    let status = |name: &str| {
        rows.as_array()
            .unwrap()
            .iter()
            .find(|r| r["recording"].as_str().unwrap().contains(name))
            .unwrap()
            .clone()
    };
    assert_eq!(status("microwave")["status"], "skipped", "{rows}");
    assert_eq!(status("laptop")["status"], "failed");
    assert!(
        status("laptop")["reason"]
            .as_str()
            .unwrap()
            .contains("object description"),
        "{rows}"
    );
    let labelled = out.join("drawer_cabinet-3");
    for f in ["labels.json", "states.csv", "object.urdf", "qa/states.png"] {
        assert!(
            labelled.join(f).exists() || out.join("microwave-1").join(f).exists(),
            "{f}"
        );
    }
    let labels: Value =
        serde_json::from_slice(&std::fs::read(out.join("microwave-1/labels.json")).unwrap())
            .unwrap();
    assert_eq!(labels["schema"], "pokenet.labels");
    assert_eq!(labels["frame"], "cam0_depth");
    assert_eq!(
        labels["inputs"].as_array().unwrap().len(),
        2,
        "recording and object (the take's own rig)"
    );
    let frames = labels["timestamps_ns"].as_array().unwrap().len();
    for j in labels["joints"].as_array().unwrap() {
        assert_eq!(j["states"].as_array().unwrap().len(), frames);
    }
    // eval reads the labels and the truth beside the takes.
    let o = pokenet(&[
        os("annotate"),
        os("eval"),
        os("--labels"),
        out.as_os_str(),
        os("--truth"),
        takes.as_os_str(),
        os("--json"),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let eval: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(eval["takes"], 2);
    // One take alone, and an uncalibrated rig refused.
    let one = dir.path().join("one");
    let o = pokenet(&[
        os("annotate"),
        os("take"),
        os("--recording"),
        orphan.as_os_str(),
        os("--out"),
        one.as_os_str(),
    ]);
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("laptop-0004.object.yaml"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(!one.join("labels.json").exists());
}

/// `bench annotate` prints both rates and their ratio over the runs asked for (the figures are
/// the benchmark's, not asserted here).
#[test]
fn bench_annotate_reports_both_rates() {
    let o = pokenet(&[
        os("bench"),
        os("annotate"),
        os("--seconds"),
        os("1"),
        os("--repeat"),
        os("2"),
        os("--json"),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(v["frame_sets"].as_u64().unwrap() > 10, "{v}");
    assert_eq!(v["cameras"], 2);
    assert_eq!(v["runs"], 2);
    assert!(v["ratio_to_detection"].as_f64().unwrap() > 0.0, "{v}");
    assert!(
        v["detect_sets_per_s"].as_f64().unwrap() > 0.0
            && v["annotate_sets_per_s"].as_f64().unwrap() > 0.0,
        "{v}"
    );
}

#[test]
fn annotation_settings_with_an_unknown_field_are_refused_naming_field_and_file() {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("settings.json");
    std::fs::write(&config, r#"{"track": {"edge_refinment": true}}"#).unwrap();
    let out = pokenet(&[
        os("annotate"),
        os("take"),
        os("--recording"),
        dir.path().join("missing.mcap").as_os_str(),
        os("--out"),
        dir.path().join("labels").as_os_str(),
        os("--config"),
        config.as_os_str(),
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("edge_refinment"), "{err}");
    assert!(err.contains(&config.display().to_string()), "{err}");
    assert!(!dir.path().join("labels").exists());
}
