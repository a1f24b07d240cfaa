//! End-to-end tests of `pokenet corpus …` on real files: virtual-lab takes (small depth images,
//! 4 s at 10 fps) with labels made from the lab's truth by `pokenet corpus truth-labels` (the
//! point here is the corpus's mechanics; `pokenet demo` packs labels from the annotation chain).
//!
//! - pack → read: the clip files hold what `pack_take` made, labels moved to the clip's zero;
//! - export `--format official` → an independent reader of PCD and `meta.json` → the same values;
//! - `Open3D`, where installed, reads every exported PCD file to the same points
//!   (`corpus/python/check_pcd_open3d.py`);
//! - the Python reader (numpy alone, `corpus/python/load_clip.py`) sees the same sums;
//! - `verify` catches one flipped byte in a clip and a missing file;
//! - a killed pack resumes to a corpus identical to one uninterrupted run, and shards merged
//!   give it too; adding a take changes no other clip;
//! - takes without labels, labels of a newer schema and an empty crop give named errors.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use pokenet_corpus::{Clip, Corpus, PackOptions, SplitOptions, TakeSource, pack_take};
use serde_json::Value;

fn pokenet(args: &[&str], extra: &[&Path]) -> Output {
    let out = Command::new(env!("CARGO_BIN_EXE_pokenet"))
        .args(args)
        .args(extra)
        .output()
        .unwrap();
    assert!(
        !String::from_utf8_lossy(&out.stderr).contains("panicked"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn ok(out: &Output) -> String {
    assert!(
        out.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// A virtual-lab take of `category` into `dir` (depth 424×240, or the rig's 848×480 with
/// `full_depth`; tiny colour: no annotation).
fn sim_take(dir: &Path, category: &str, seed: u32, full_depth: bool) -> PathBuf {
    let out = dir.join(format!("{category}-{seed}.mcap"));
    ok(&pokenet(
        &[
            "sim",
            "--category",
            category,
            "--seed",
            &seed.to_string(),
            "--fps",
            "10",
            "--duration",
            "4",
            "--color-size",
            "160x90",
            "--depth-size",
            if full_depth { "848x480" } else { "424x240" },
            "--color-encoding",
            "mono8",
            "--out",
        ],
        &[&out],
    ));
    out
}

/// Takes and their truth labels: `DIR/takes`, `DIR/labels`.
fn fixture(dir: &Path, takes: &[(&str, u32)], full_depth: bool) -> (PathBuf, PathBuf) {
    let t = dir.join("takes");
    std::fs::create_dir_all(&t).unwrap();
    for (c, s) in takes {
        sim_take(&t, c, *s, full_depth);
    }
    let l = dir.join("labels");
    ok(&pokenet(
        &["corpus", "truth-labels", "--takes"],
        &[&t, Path::new("--out"), &l],
    ));
    (t, l)
}

const SMALL: [&str; 4] = ["--points", "512", "--frames", "8"];

fn pack(takes: &Path, labels: &Path, out: &Path, extra: &[&str]) -> Output {
    let mut args = vec!["corpus", "pack", "--json", "--jobs", "2"];
    args.extend(SMALL);
    args.extend(extra);
    pokenet(
        &args,
        &[
            Path::new("--takes"),
            takes,
            Path::new("--labels"),
            labels,
            Path::new("--out"),
            out,
        ],
    )
}

fn small_options() -> PackOptions {
    PackOptions {
        points: 512,
        frames: 8,
        ..PackOptions::default()
    }
}

/// Every file under `dir`, relative path → bytes.
fn files(dir: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    let mut out = std::collections::BTreeMap::new();
    let mut stack = vec![dir.to_owned()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p.strip_prefix(dir).unwrap().to_string_lossy().into_owned();
                out.insert(rel, std::fs::read(&p).unwrap());
            }
        }
    }
    out
}

/// An independent reader of the official layout's PCD files: header lines, then binary
/// little-endian x y z float32.
fn read_pcd(path: &Path) -> Vec<[f32; 3]> {
    let bytes = std::fs::read(path).unwrap();
    let mut pos = 0;
    let mut header = std::collections::HashMap::new();
    loop {
        let end = pos + bytes[pos..].iter().position(|&b| b == b'\n').unwrap();
        let line = std::str::from_utf8(&bytes[pos..end]).unwrap().to_owned();
        pos = end + 1;
        if line.starts_with('#') {
            continue;
        }
        let (key, value) = line.split_once(' ').unwrap();
        header.insert(key.to_owned(), value.to_owned());
        if key == "DATA" {
            break;
        }
    }
    assert_eq!(header["VERSION"], "0.7");
    assert_eq!(header["FIELDS"], "x y z");
    assert_eq!(header["SIZE"], "4 4 4");
    assert_eq!(header["TYPE"], "F F F");
    assert_eq!(header["COUNT"], "1 1 1");
    assert_eq!(header["HEIGHT"], "1");
    assert_eq!(header["DATA"], "binary");
    let n: usize = header["POINTS"].parse().unwrap();
    assert_eq!(header["WIDTH"].parse::<usize>().unwrap(), n);
    assert_eq!(bytes.len() - pos, n * 12, "{}", path.display());
    bytes[pos..]
        .chunks_exact(12)
        .map(|c| {
            let f = |i: usize| f32::from_le_bytes(c[i..i + 4].try_into().unwrap());
            [f(0), f(4), f(8)]
        })
        .collect()
}

#[test]
fn pack_read_export_and_python_agree() {
    let dir = tempfile::tempdir().unwrap();
    let (takes, labels) = fixture(dir.path(), &[("trash_can", 7), ("drawer_cabinet", 4)], true);
    let corpus = dir.path().join("corpus");
    let summary: Value = serde_json::from_str(&ok(&pack(
        &takes,
        &labels,
        &corpus,
        &["--licence", "CC-BY-4.0"],
    )))
    .unwrap();
    assert_eq!(summary["packed"], 2, "{summary}");
    ok(&pokenet(&["corpus", "verify"], &[&corpus]));
    let opened = Corpus::open(&corpus).unwrap();
    assert_eq!(opened.manifest.clips.len(), 2);
    assert_eq!(opened.manifest.licence, "CC-BY-4.0");
    let card = std::fs::read_to_string(corpus.join("DATASET_CARD.md")).unwrap();
    assert!(
        card.contains("CC-BY-4.0") && card.contains("| trash_can | 1 | 1 |"),
        "{card}"
    );
    // The virtual lab's truth was beside the takes: the crop was measured, and at the rig's
    // depth resolution it meets the corpus's targets (95 % of kept points on the object or the
    // hand, 90 % of the object's visible points kept).
    let q = &opened.manifest.quality;
    assert_eq!(q.clips_checked, 2);
    assert!(q.crop_precision.unwrap() > 0.95, "{q:?}");
    assert!(q.crop_recall.unwrap() > 0.9, "{q:?}");

    for entry in opened.clips(None) {
        let clip = opened.read_clip(entry).unwrap();
        // The same clip as packing it again in memory, bit for bit.
        let source = TakeSource {
            recording: takes.join(&entry.take),
            labels: labels.join(&entry.id).join("labels.json"),
        };
        let packed = pack_take(&source, &SplitOptions::default(), &small_options()).unwrap();
        assert_eq!(packed.clip.points, clip.points, "{}", entry.id);
        assert_eq!(packed.clip.states, clip.states, "{}", entry.id);
        // Labels moved to the clip's zero, in operation order.
        let l: Value = serde_json::from_slice(&std::fs::read(&source.labels).unwrap()).unwrap();
        let frames: Vec<usize> = serde_json::from_str(&clip.meta.extra["source.frames"]).unwrap();
        assert_eq!(frames.len(), 8);
        let order: Vec<&str> = l["order"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap())
            .collect();
        let names: Vec<&str> = clip.joints.iter().map(|j| j.name.as_str()).collect();
        assert_eq!(names, order);
        for (k, j) in clip.joints.iter().enumerate() {
            let lj = l["joints"]
                .as_array()
                .unwrap()
                .iter()
                .find(|x| x["name"] == j.name.as_str())
                .unwrap();
            for a in 0..3 {
                assert!((f64::from(j.axis[a]) - lj["axis"][a].as_f64().unwrap()).abs() < 1e-6);
                assert!(
                    (f64::from(j.anchor_m[a]) - lj["anchor_m"][a].as_f64().unwrap()).abs() < 1e-6
                );
            }
            let s0 = lj["states"][frames[0]].as_f64().unwrap();
            for (t, &f) in frames.iter().enumerate() {
                let want = lj["states"][f].as_f64().unwrap() - s0;
                assert!(
                    (f64::from(clip.state(t, k)) - want).abs() < 1e-5,
                    "{} frame {t}",
                    j.name
                );
            }
            // Every operation inside the clip: it starts at rest and the joint moves after.
            assert!(j.onset_frame > 0, "{}: onset {}", j.name, j.onset_frame);
            let t0 = l["timestamps_ns"][frames[0]].as_u64().unwrap();
            let onset = lj["operations"][0]["onset_ns"].as_u64().unwrap();
            assert!(t0 <= onset);
        }
        // Points in the depth camera's frame, in front of it.
        assert!(clip.points.iter().all(|p| p[2] > 0.1 && p[2] < 5.0));
    }

    // Export, read back independently.
    let official = dir.path().join("official");
    ok(&pokenet(
        &["corpus", "export", "--format", "official", "--out"],
        &[&official, &corpus],
    ));
    let folders: Value =
        serde_json::from_slice(&std::fs::read(official.join("clips.json")).unwrap()).unwrap();
    for (folder, id) in folders.as_object().unwrap() {
        let prefix = folder.rsplit_once('_').unwrap().0;
        let entry = opened
            .clips(None)
            .find(|e| e.id == id.as_str().unwrap())
            .unwrap();
        assert_eq!(
            prefix, entry.category,
            "the folder's prefix is the category"
        );
        let clip = opened.read_clip(entry).unwrap();
        for t in 0..clip.frames {
            let pts = read_pcd(
                &official
                    .join(folder)
                    .join(format!("point_cloud_{t:06}.pcd")),
            );
            assert_eq!(pts, clip.frame_points(t));
        }
        let meta: Value = serde_json::from_slice(
            &std::fs::read(official.join(folder).join("meta.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(meta["joint_count"], clip.joints.len());
        let params = meta["joint_params"].as_array().unwrap();
        assert_eq!(params.len(), 6);
        for (k, row) in params.iter().enumerate() {
            let row: Vec<f32> = row
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap() as f32)
                .collect();
            if let Some(j) = clip.joints.get(k) {
                assert_eq!(&row[..3], &j.axis[..]);
                assert_eq!(&row[3..6], &j.anchor_m[..]);
                assert_eq!(row[6].to_bits(), j.kind.code().to_bits());
            } else {
                assert!(row.iter().all(|&v| v.to_bits() == (-1.0f32).to_bits()));
            }
        }
        let deltas = meta["joint_deltas"].as_array().unwrap();
        assert_eq!(deltas.len(), clip.frames);
        for (t, row) in deltas.iter().enumerate() {
            for k in 0..clip.joints.len() {
                assert_eq!(
                    (row[k].as_f64().unwrap() as f32).to_bits(),
                    clip.state(t, k).to_bits()
                );
            }
        }
    }

    // A third-party PCD reader, Open3D, where installed (`pip install open3d`; not in CI:
    // about 0.9 GB): every exported frame read back bit for bit.
    let open3d = Path::new(env!("CARGO_MANIFEST_DIR")).join("corpus/python/check_pcd_open3d.py");
    let out = Command::new("python3")
        .arg(&open3d)
        .arg(&official)
        .arg(&corpus)
        .output()
        .expect("python3 runs");
    if out.status.code() == Some(2) {
        println!("skipped the Open3D check of the PCD files: open3d is not installed");
    } else {
        assert!(
            out.status.success(),
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        let o3d: Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(o3d["files"], 16, "{o3d}");
        assert_eq!(o3d["points"], 16 * 512, "{o3d}");
        println!("Open3D read the PCD files: {o3d}");
    }

    // Python with numpy alone (and the safetensors package where installed).
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("corpus/python/load_clip.py");
    let out = Command::new("python3")
        .arg(&script)
        .arg(&corpus)
        .output()
        .expect("python3 runs (install it and numpy with scripts/install-system-deps.sh)");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let py: Value = serde_json::from_slice(&out.stdout).unwrap();
    for row in py.as_array().unwrap() {
        let entry = opened
            .clips(None)
            .find(|e| e.id == row["clip_id"].as_str().unwrap())
            .unwrap();
        let clip = opened.read_clip(entry).unwrap();
        let sum: f64 = clip.points.iter().flatten().map(|&v| f64::from(v)).sum();
        assert!((row["points_sum"].as_f64().unwrap() - sum).abs() < 1e-6 * sum.abs().max(1.0));
        let s: f64 = clip.states.iter().map(|&v| f64::from(v)).sum();
        assert!((row["states_sum"].as_f64().unwrap() - s).abs() < 1e-6);
        assert_eq!(row["frames"], 8);
        assert_eq!(row["points_per_frame"], 512);
    }

    // Stats.
    let stats: Value =
        serde_json::from_str(&ok(&pokenet(&["corpus", "stats", "--json"], &[&corpus]))).unwrap();
    assert_eq!(stats["clips"], 2);
    assert_eq!(stats["frames"], 16);
}

#[test]
fn verify_catches_a_flipped_byte_and_a_missing_file() {
    let dir = tempfile::tempdir().unwrap();
    let (takes, labels) = fixture(dir.path(), &[("box", 5)], false);
    let corpus = dir.path().join("corpus");
    ok(&pack(&takes, &labels, &corpus, &[]));
    ok(&pokenet(&["corpus", "verify"], &[&corpus]));
    let clip = Corpus::open(&corpus).unwrap().manifest.clips[0]
        .path
        .clone();
    let file = corpus.join(&clip);
    let good = std::fs::read(&file).unwrap();
    // One flipped bit in the header, in the middle of the points, in the last byte.
    for at in [20, good.len() / 2, good.len() - 1] {
        let mut bad = good.clone();
        bad[at] ^= 0x01;
        std::fs::write(&file, &bad).unwrap();
        let out = pokenet(&["corpus", "verify", "--json"], &[&corpus]);
        assert!(!out.status.success(), "byte {at}");
        let report: Value = serde_json::from_slice(&out.stdout).unwrap();
        let problems = report["problems"].as_array().unwrap();
        assert!(
            problems
                .iter()
                .any(|p| p["file"] == clip.as_str() && p["field"] == "sha256"),
            "byte {at}: {report}"
        );
    }
    std::fs::remove_file(&file).unwrap();
    let out = pokenet(&["corpus", "verify"], &[&corpus]);
    assert!(!out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains(&clip) && text.contains("missing"), "{text}");
}

#[test]
fn a_killed_pack_resumes_to_the_corpus_of_one_run_and_shards_merge_to_it() {
    let dir = tempfile::tempdir().unwrap();
    let (takes, labels) = fixture(
        dir.path(),
        &[
            ("microwave", 6),
            ("trash_can", 7),
            ("washing_machine", 8),
            ("box", 9),
        ],
        false,
    );
    let whole = dir.path().join("whole");
    ok(&pack(&takes, &labels, &whole, &[]));
    let reference = files(&whole);
    assert_eq!(
        reference.keys().filter(|k| k.starts_with("clips/")).count(),
        4
    );

    // Killed as soon as its first clip is written, then run again.
    let resumed = dir.path().join("resumed");
    let mut child = Command::new(env!("CARGO_BIN_EXE_pokenet"))
        .args(["corpus", "pack", "--jobs", "1"])
        .args(SMALL)
        .arg("--takes")
        .arg(&takes)
        .arg("--labels")
        .arg(&labels)
        .arg("--out")
        .arg(&resumed)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let clips = resumed.join("clips");
    let start = std::time::Instant::now();
    loop {
        let n = std::fs::read_dir(&clips)
            .map(|d| {
                d.filter_map(Result::ok)
                    .filter(|e| e.file_name().to_string_lossy().ends_with(".safetensors"))
                    .count()
            })
            .unwrap_or(0);
        if n >= 1 || start.elapsed().as_secs() > 120 {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.kill().unwrap();
    let _ = child.wait();
    let partial = files(&resumed);
    assert!(
        !partial.contains_key("manifest.json"),
        "killed before the end"
    );
    let summary: Value = serde_json::from_str(&ok(&pack(&takes, &labels, &resumed, &[]))).unwrap();
    assert!(summary["kept"].as_u64().unwrap() >= 1, "{summary}");
    let mut after = files(&resumed);
    // Temporary files of the killed run may remain; nothing else differs.
    after.retain(|k, _| !k.contains(".tmp-"));
    assert_eq!(
        after.keys().collect::<Vec<_>>(),
        reference.keys().collect::<Vec<_>>()
    );
    for (k, v) in &reference {
        assert!(after[k] == *v, "{k} differs after resuming");
    }

    // Two shards into one shared folder, merged.
    let shared = dir.path().join("shared");
    for shard in ["0/2", "1/2"] {
        ok(&pack(&takes, &labels, &shared, &["--shard", shard]));
    }
    assert!(!shared.join("manifest.json").exists());
    ok(&pokenet(&["corpus", "merge", "--out"], &[&shared, &shared]));
    let mut merged = files(&shared);
    merged.retain(|k, _| !k.starts_with("manifest.shard-"));
    assert_eq!(merged, reference);

    // A corpus of fewer takes has the same clips, split included.
    let fewer = dir.path().join("fewer");
    let one = dir.path().join("one-take");
    std::fs::create_dir_all(&one).unwrap();
    for f in std::fs::read_dir(&takes).unwrap() {
        let p = f.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        if name.starts_with("box-9") || name.starts_with("box-0009") {
            std::fs::copy(&p, one.join(&name)).unwrap();
        }
    }
    ok(&pack(&one, &labels, &fewer, &[]));
    let clip = "clips/box-9.safetensors";
    assert_eq!(files(&fewer)[clip], reference[clip]);
}

#[test]
fn bad_input_gives_named_errors_and_the_other_takes_are_packed() {
    let dir = tempfile::tempdir().unwrap();
    let (takes, labels) = fixture(
        dir.path(),
        &[("microwave", 10), ("trash_can", 11), ("box", 12)],
        false,
    );
    // No labels for the microwave; a newer schema for the trash can.
    std::fs::remove_dir_all(labels.join("microwave-10")).unwrap();
    let file = labels.join("trash_can-11/labels.json");
    let text = std::fs::read_to_string(&file).unwrap();
    std::fs::write(
        &file,
        text.replace("\"schema_version\": 1", "\"schema_version\": 2"),
    )
    .unwrap();
    let corpus = dir.path().join("corpus");
    let out = pack(&takes, &labels, &corpus, &[]);
    assert!(!out.status.success(), "failed takes give a non-zero exit");
    let summary: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(summary["packed"], 1, "{summary}");
    let reason = |stem: &str| {
        summary["rows"]
            .as_array()
            .unwrap()
            .iter()
            .find(|r| r["clip_id"] == stem)
            .unwrap()["reason"]
            .as_str()
            .unwrap()
            .to_owned()
    };
    let r = reason("microwave-10");
    assert!(
        r.contains("microwave-10/labels.json") && r.contains("no labels"),
        "{r}"
    );
    let r = reason("trash_can-11");
    assert!(
        r.contains("trash_can-11/labels.json")
            && r.contains("schema_version")
            && r.contains("version 2"),
        "{r}"
    );
    ok(&pokenet(&["corpus", "verify"], &[&corpus]));

    // Labels whose joints are nowhere near the object: an empty crop, named.
    let file = labels.join("box-12/labels.json");
    let mut l: Value = serde_json::from_slice(&std::fs::read(&file).unwrap()).unwrap();
    for j in l["joints"].as_array_mut().unwrap() {
        j["anchor_m"] = serde_json::json!([30.0, 0.0, 1.0]);
    }
    std::fs::write(&file, serde_json::to_vec(&l).unwrap()).unwrap();
    let out = pack(&takes, &labels, &dir.path().join("c2"), &["--overwrite"]);
    let summary: Value = serde_json::from_slice(&out.stdout).unwrap();
    let r = summary["rows"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["clip_id"] == "box-12")
        .unwrap()["reason"]
        .as_str()
        .unwrap()
        .to_owned();
    assert!(r.contains("box-12.mcap") && r.contains("empty crop"), "{r}");

    // A corpus of a newer version is refused, naming the file and the field.
    let m = corpus.join("manifest.json");
    let text = std::fs::read_to_string(&m).unwrap();
    std::fs::write(
        &m,
        text.replace("\"format_version\": 1", "\"format_version\": 2"),
    )
    .unwrap();
    let out = pokenet(&["corpus", "verify"], &[&corpus]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("manifest.json") && err.contains("format_version"),
        "{err}"
    );
    let clip = Clip::read(&corpus.join("clips/box-12.safetensors"));
    assert!(clip.is_ok());
}
