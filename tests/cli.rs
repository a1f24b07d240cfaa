//! End-to-end tests of the `pokenet` command-line tool: each test runs the real binary
//! (`CARGO_BIN_EXE_pokenet`) on real files in a temporary folder and checks its exit status,
//! what it prints and the files it writes.
//!
//! Covered:
//!
//! - `sim`, one take: the recording, its `.truth.json` and the `OBJECTID.object.yaml` next to it,
//!   no `.partial` left behind, `--json` naming the files; `inspect --json` on the take agrees
//!   with what `sim` says it wrote (streams, frame counts, session metadata, the attachment);
//! - determinism through the command line: the same seed gives the same recording and truth, a
//!   different seed a different one (see `same_seed_gives_byte_identical_recording` for the
//!   one known difference);
//! - `sim --board`: the board file next to the take and a board truth;
//! - `sim --out-dir` batches: file names, skipping finished takes, redoing a missing one (and a
//!   stale `.partial`);
//! - bad input to `sim`: a non-zero exit, a message that names what is wrong, no panic and no
//!   files written;
//! - `inspect` on missing, empty, non-MCAP, truncated and corrupt files: a non-zero exit naming
//!   the file (and, for damaged takes, how many frames were readable), never a panic;
//! - `inspect --png`: one PNG per stream, depth as 16-bit grey;
//! - `demo`, `bench sim`, `--version` and `sim --list`.
//!
//! Every take is small (0.5 s, 320x180 colour, 212x120 depth) so the whole file runs in seconds.

use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use serde_json::Value;

/// Flags that keep a take small and fast.
const SMALL: [&str; 6] = [
    "--duration",
    "0.5",
    "--color-size",
    "320x180",
    "--depth-size",
    "212x120",
];

/// Every category `sim --list` must show.
const CATEGORIES: [&str; 11] = [
    "microwave",
    "fridge",
    "drawer_cabinet",
    "dishwasher",
    "laptop",
    "washing_machine",
    "trash_can",
    "box",
    "storage_furniture",
    "toilet",
    "sliding_window",
];

/// The stream names of the virtual rig, in channel order.
const STREAMS: [&str; 3] = ["cam0", "cam0_depth", "cam1"];

/// What one run of the binary did.
struct Run {
    code: Option<i32>,
    stdout: String,
    stderr: String,
    command: String,
}

impl Run {
    /// Panics with the whole story unless the command succeeded; returns its standard output.
    fn success(self) -> String {
        assert_eq!(
            self.code,
            Some(0),
            "`{}` failed\nstdout:\n{}\nstderr:\n{}",
            self.command,
            self.stdout,
            self.stderr
        );
        self.assert_no_panic();
        self.stdout
    }

    /// Panics unless the command failed cleanly (non-zero exit, a message, no panic); returns
    /// its standard error.
    fn failure(self) -> String {
        assert!(
            self.code.is_some_and(|c| c != 0),
            "`{}` should have failed but exited with {:?}\nstdout:\n{}\nstderr:\n{}",
            self.command,
            self.code,
            self.stdout,
            self.stderr
        );
        // 101 is the exit status of a Rust panic.
        assert_ne!(self.code, Some(101), "`{}` panicked", self.command);
        self.assert_no_panic();
        assert!(
            !self.stderr.trim().is_empty(),
            "`{}` failed without a message",
            self.command
        );
        self.stderr
    }

    fn assert_no_panic(&self) {
        assert!(
            !self.stderr.contains("panicked"),
            "`{}` panicked:\n{}",
            self.command,
            self.stderr
        );
    }

    /// Standard output parsed as JSON.
    fn json(self) -> Value {
        let command = self.command.clone();
        let stdout = self.success();
        serde_json::from_str(&stdout)
            .unwrap_or_else(|e| panic!("`{command}` printed no JSON ({e}):\n{stdout}"))
    }
}

/// Runs `pokenet ARGS…` and collects what it did.
fn pokenet<I, S>(args: I) -> Run
where
    I: IntoIterator<Item = S>,
    S: AsRef<OsStr>,
{
    let args: Vec<_> = args.into_iter().map(|a| a.as_ref().to_owned()).collect();
    let command = format!(
        "pokenet {}",
        args.iter()
            .map(|a| a.to_string_lossy())
            .collect::<Vec<_>>()
            .join(" ")
    );
    let Output {
        status,
        stdout,
        stderr,
    } = Command::new(env!("CARGO_BIN_EXE_pokenet"))
        .args(&args)
        .env_remove("RUST_LOG")
        .env_remove("RUST_BACKTRACE")
        .output()
        .unwrap_or_else(|e| panic!("cannot run `{command}`: {e}"));
    Run {
        code: status.code(),
        stdout: String::from_utf8_lossy(&stdout).into_owned(),
        stderr: String::from_utf8_lossy(&stderr).into_owned(),
        command,
    }
}

/// `pokenet sim --category CATEGORY --seed SEED --out OUT --json` with the small flags and
/// `extra`; returns its JSON report.
fn sim_take(category: &str, seed: u64, out: &Path, extra: &[&str]) -> Value {
    let seed = seed.to_string();
    let mut args: Vec<&OsStr> = vec![
        "sim".as_ref(),
        "--category".as_ref(),
        category.as_ref(),
        "--seed".as_ref(),
        seed.as_ref(),
        "--out".as_ref(),
        out.as_os_str(),
        "--json".as_ref(),
    ];
    for pair in SMALL.chunks(2) {
        if !extra.contains(&pair[0]) {
            args.extend(pair.iter().map(OsStr::new));
        }
    }
    args.extend(extra.iter().map(OsStr::new));
    pokenet(args).json()
}

/// `pokenet sim` with an output in `dir`, `args` and the small flags `args` does not set,
/// expected to fail; returns standard error after checking that nothing was written.
fn sim_rejects(dir: &Path, args: &[&str]) -> String {
    let folder = dir.join("rejected");
    let out = folder.join("take.mcap");
    let mut all: Vec<&OsStr> = vec!["sim".as_ref(), "--out".as_ref(), out.as_os_str()];
    for pair in SMALL.chunks(2) {
        if !args.contains(&pair[0]) {
            all.extend(pair.iter().map(OsStr::new));
        }
    }
    all.extend(args.iter().map(OsStr::new));
    let stderr = pokenet(all).failure();
    assert!(
        !folder.exists(),
        "rejected settings still wrote into {}",
        folder.display()
    );
    stderr
}

fn inspect_json(path: &Path) -> Value {
    pokenet([
        OsStr::new("inspect"),
        OsStr::new("--json"),
        path.as_os_str(),
    ])
    .json()
}

/// Names of the files in `dir`, sorted.
fn file_names(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("reading {}: {e}", dir.display()))
        .map(|e| {
            e.expect("directory entry")
                .file_name()
                .to_string_lossy()
                .into_owned()
        })
        .collect();
    names.sort();
    names
}

/// The frames per stream a `sim --json` report says were written.
fn written_frames(report: &Value) -> Vec<(String, u64)> {
    let frames = report["written"]["frames"]
        .as_object()
        .unwrap_or_else(|| panic!("no written.frames in {report}"));
    frames
        .iter()
        .map(|(k, v)| (k.clone(), v.as_u64().expect("frame count")))
        .collect()
}

/// The frames per stream an `inspect --json` report lists.
fn inspected_frames(report: &Value) -> Vec<(String, u64)> {
    report["streams"]
        .as_array()
        .unwrap_or_else(|| panic!("no streams in {report}"))
        .iter()
        .map(|s| {
            (
                s["name"].as_str().expect("stream name").to_owned(),
                s["frames"].as_u64().expect("frame count"),
            )
        })
        .collect()
}

fn total_frames(frames: &[(String, u64)]) -> u64 {
    frames.iter().map(|(_, n)| n).sum()
}

/// A small take of `category` in `dir`; returns its path and `sim --json` report.
fn small_take(dir: &Path, category: &str) -> (PathBuf, Value) {
    let take = dir.join("take.mcap");
    let report = sim_take(category, 1, &take, &[]);
    (take, report)
}

/// The number in "… N frames readable" of an `inspect` error.
fn readable_frames_in(stderr: &str) -> u64 {
    let before = stderr
        .split(" frames readable")
        .next()
        .filter(|_| stderr.contains(" frames readable"))
        .unwrap_or_else(|| panic!("no \"N frames readable\" in:\n{stderr}"));
    before
        .rsplit(' ')
        .next()
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no frame count before \"frames readable\" in:\n{stderr}"))
}

/// One record of an MCAP file: a description of its fields and its payload.
type RecordText = (String, Vec<u8>);

/// Every record of an MCAP file, chunks flattened, with the fields that hold the wall-clock
/// time of writing blanked: the attachments' `create_time`, and the checksums that cover it
/// (attachment CRC, data-section CRC, summary CRC).
fn records_modulo_create_time(path: &Path) -> Vec<RecordText> {
    use mcap::records::Record;
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
    mcap::read::ChunkFlattener::new(&bytes)
        .unwrap_or_else(|e| panic!("{} is not an MCAP file: {e}", path.display()))
        .map(
            |record| match record.unwrap_or_else(|e| panic!("reading {}: {e}", path.display())) {
                Record::Attachment {
                    mut header, data, ..
                } => {
                    header.create_time = 0;
                    (format!("{header:?}"), data.into_owned())
                }
                Record::AttachmentIndex(mut index) => {
                    index.create_time = 0;
                    (format!("{index:?}"), Vec::new())
                }
                Record::DataEnd(_) => ("DataEnd".to_owned(), Vec::new()),
                Record::Footer(mut footer) => {
                    footer.summary_crc = 0;
                    (format!("{footer:?}"), Vec::new())
                }
                Record::Message { header, data } => (format!("{header:?}"), data.into_owned()),
                Record::Schema { header, data } => (format!("{header:?}"), data.into_owned()),
                Record::Chunk { header, data } => (format!("{header:?}"), data.into_owned()),
                Record::Unknown { opcode, data } => (format!("opcode {opcode}"), data.into_owned()),
                other => (format!("{other:?}"), Vec::new()),
            },
        )
        .collect()
}

/// Where two record lists first differ, in words (`None` when they are the same).
fn first_difference(a: &[RecordText], b: &[RecordText]) -> Option<String> {
    for (i, (ra, rb)) in a.iter().zip(b).enumerate() {
        if ra.0 != rb.0 {
            return Some(format!("record {i}: {} vs {}", ra.0, rb.0));
        }
        if ra.1 != rb.1 {
            return Some(format!("record {i} ({}): payloads differ", ra.0));
        }
    }
    (a.len() != b.len()).then(|| format!("{} records vs {}", a.len(), b.len()))
}

// ---------------------------------------------------------------------------------------------
// sim: one take

#[test]
fn sim_writes_recording_truth_and_object_description_that_inspect_agrees_with() {
    let dir = tempfile::tempdir().unwrap();
    let take = dir.path().join("take.mcap");
    let report = sim_take("dishwasher", 1, &take, &[]);

    // The files, under their final names.
    assert_eq!(
        file_names(dir.path()),
        [
            "dishwasher-0001.object.yaml",
            "take.mcap",
            "take.truth.json"
        ],
        "sim wrote other files (a .partial left behind?)"
    );
    assert_eq!(report["recording"].as_str(), take.to_str());
    assert_eq!(
        report["truth"].as_str(),
        dir.path().join("take.truth.json").to_str()
    );
    assert_eq!(
        report["description"].as_str(),
        dir.path().join("dishwasher-0001.object.yaml").to_str()
    );
    let bytes = std::fs::metadata(&take).unwrap().len();
    assert_eq!(report["written"]["bytes"].as_u64(), Some(bytes));

    // 0.5 s at the default 30 fps: 15 frame sets, every stream written.
    let written = written_frames(&report);
    assert_eq!(
        written.iter().map(|(n, _)| n.as_str()).collect::<Vec<_>>(),
        STREAMS
    );
    assert_eq!(report["frame_sets"].as_u64(), Some(15));
    let dropped: u64 = report["dropped"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| d[1].as_u64().unwrap())
        .sum();
    assert_eq!(total_frames(&written) + dropped, 3 * 15);

    // `inspect` reads back exactly that.
    let inspected = inspect_json(&take);
    assert_eq!(inspected_frames(&inspected), written);
    assert_eq!(inspected["file_size_bytes"].as_u64(), Some(bytes));
    assert!(
        inspected["truncated"].is_null(),
        "{}",
        inspected["truncated"]
    );
    let sizes: Vec<_> = inspected["streams"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| (s["width"].as_u64().unwrap(), s["height"].as_u64().unwrap()))
        .collect();
    assert_eq!(sizes, [(320, 180), (212, 120), (320, 180)]);

    let session = &inspected["metadata"]["pokenet.session"];
    assert_eq!(session["category"], "dishwasher");
    assert_eq!(session["object_id"], "dishwasher-0001");
    assert_eq!(session["marker_layout"], "dishwasher-0001.object.yaml");
    assert_eq!(session["sim.seed"], "1");
    assert_eq!(session["take"], "1");

    let attachments = inspected["attachments"].as_array().unwrap();
    assert_eq!(attachments.len(), 1, "{attachments:?}");
    assert_eq!(attachments[0]["name"], "dishwasher-0001.object.yaml");
    assert_eq!(attachments[0]["media_type"], "application/yaml");
    let yaml = std::fs::read(dir.path().join("dishwasher-0001.object.yaml")).unwrap();
    assert_eq!(
        attachments[0]["size_bytes"].as_u64(),
        Some(yaml.len() as u64)
    );
    assert!(
        String::from_utf8_lossy(&yaml).contains("dishwasher-0001"),
        "the object description does not name its object"
    );

    // The ground truth belongs to this recording.
    let truth: Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("take.truth.json")).unwrap())
            .unwrap();
    assert_eq!(truth["recording"], "take.mcap");
    assert_eq!(truth["object"]["object_id"], "dishwasher-0001");
    assert!(truth["board"].is_null());
}

// ---------------------------------------------------------------------------------------------
// Determinism

/// Two takes with seed 1 and one with seed 2, each in its own folder under the same name.
fn takes_by_seed(dir: &Path, seeds: &[u64]) -> Vec<PathBuf> {
    seeds
        .iter()
        .enumerate()
        .map(|(i, &seed)| {
            let take = dir.join(format!("run{i}")).join("take.mcap");
            sim_take("dishwasher", seed, &take, &[]);
            take
        })
        .collect()
}

#[test]
fn same_seed_gives_same_recording_content_and_truth() {
    let dir = tempfile::tempdir().unwrap();
    let takes = takes_by_seed(dir.path(), &[1, 1]);
    let (a, b) = (&takes[0], &takes[1]);
    assert_eq!(
        std::fs::metadata(a).unwrap().len(),
        std::fs::metadata(b).unwrap().len()
    );
    let (ra, rb) = (records_modulo_create_time(a), records_modulo_create_time(b));
    assert!(ra.len() > 45, "only {} records", ra.len());
    if let Some(d) = first_difference(&ra, &rb) {
        panic!("the same seed gave different recordings: {d}");
    }
    let truth = |t: &Path| std::fs::read(pokenet_sim::truth_path(t)).unwrap();
    assert!(
        truth(a) == truth(b),
        "the same seed gave different ground truth"
    );
}

/// Regression: the attachment's `create_time` once came from the wall clock, so two runs of one
/// seed differed in 18 bytes. It now comes from the take's start time.
#[test]
fn same_seed_gives_byte_identical_recording() {
    let dir = tempfile::tempdir().unwrap();
    let takes = takes_by_seed(dir.path(), &[1, 1]);
    let (a, b) = (
        std::fs::read(&takes[0]).unwrap(),
        std::fs::read(&takes[1]).unwrap(),
    );
    let first = a.iter().zip(&b).position(|(x, y)| x != y);
    assert!(
        a.len() == b.len() && first.is_none(),
        "the same seed gave different bytes: sizes {} and {}, first difference at byte {first:?}",
        a.len(),
        b.len()
    );
}

#[test]
fn different_seed_gives_different_recording() {
    let dir = tempfile::tempdir().unwrap();
    let takes = takes_by_seed(dir.path(), &[1, 2]);
    let (a, b) = (&takes[0], &takes[1]);
    assert!(std::fs::read(a).unwrap() != std::fs::read(b).unwrap());
    // Not just the wall-clock fields: the content differs.
    assert!(
        first_difference(
            &records_modulo_create_time(a),
            &records_modulo_create_time(b)
        )
        .is_some()
    );
    assert!(
        dir.path()
            .join("run1")
            .join("dishwasher-0002.object.yaml")
            .exists()
    );
}

// ---------------------------------------------------------------------------------------------
// sim --board

#[test]
fn board_take_writes_board_file_and_board_truth() {
    let dir = tempfile::tempdir().unwrap();
    let take = dir.path().join("b.mcap");
    let report = pokenet(
        [
            "sim",
            "--board",
            "charuco",
            "--out",
            take.to_str().unwrap(),
            "--duration",
            "1",
            "--poses",
            "2",
            "--color-size",
            "320x180",
            "--depth-size",
            "212x120",
            "--json",
        ]
        .map(OsStr::new),
    )
    .json();
    assert_eq!(
        file_names(dir.path()),
        ["b.board.yaml", "b.mcap", "b.truth.json"]
    );
    assert_eq!(
        report["description"].as_str(),
        dir.path().join("b.board.yaml").to_str()
    );
    let truth: Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("b.truth.json")).unwrap()).unwrap();
    assert!(
        truth["board"].is_object(),
        "board truth: {}",
        truth["board"]
    );
    assert!(
        truth["object"].is_null(),
        "object truth: {}",
        truth["object"]
    );
    assert!(
        truth["samples"]
            .as_array()
            .unwrap()
            .iter()
            .all(|s| s["world_from_board"].is_object()),
        "a board sample without the board pose"
    );

    let inspected = inspect_json(&take);
    assert_eq!(inspected_frames(&inspected), written_frames(&report));
    assert_eq!(
        inspected["metadata"]["pokenet.session"]["category"],
        "calibration_board"
    );
    assert_eq!(inspected["attachments"][0]["name"], "b.board.yaml");
}

// ---------------------------------------------------------------------------------------------
// sim --out-dir

fn batch(dir: &Path) -> Vec<(String, String, String)> {
    let mut args: Vec<&OsStr> = [
        "sim",
        "--count",
        "3",
        "--categories",
        "microwave,box",
        "--takes-per-object",
        "2",
        "--fps",
        "10",
        "--json",
    ]
    .map(OsStr::new)
    .to_vec();
    args.extend([OsStr::new("--out-dir"), dir.as_os_str()]);
    args.extend(SMALL.iter().map(OsStr::new));
    let entries = pokenet(args).json();
    entries
        .as_array()
        .unwrap_or_else(|| panic!("a batch prints a list: {entries}"))
        .iter()
        .map(|e| {
            let recording = PathBuf::from(e["recording"].as_str().unwrap());
            assert_eq!(recording.parent(), Some(dir), "{recording:?}");
            let status = e["status"].as_str().unwrap().to_owned();
            assert_eq!(
                e["report"].is_null(),
                status != "ok",
                "report of a {status} take: {e}"
            );
            (
                recording
                    .file_name()
                    .unwrap()
                    .to_string_lossy()
                    .into_owned(),
                e["category"].as_str().unwrap().to_owned(),
                status,
            )
        })
        .collect()
}

fn entry(name: &str, category: &str, status: &str) -> (String, String, String) {
    (name.to_owned(), category.to_owned(), status.to_owned())
}

#[test]
fn batch_names_takes_skips_finished_ones_and_redoes_a_missing_one() {
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("takes");
    let names = [
        "microwave-0001_take001.mcap",
        "microwave-0001_take002.mcap",
        "box-0002_take001.mcap",
    ];
    let categories = ["microwave", "microwave", "box"];
    let expect = |statuses: [&str; 3]| -> Vec<_> {
        (0..3)
            .map(|i| entry(names[i], categories[i], statuses[i]))
            .collect()
    };

    assert_eq!(batch(&dir), expect(["ok", "ok", "ok"]));
    assert_eq!(
        file_names(&dir),
        [
            "box-0002.object.yaml",
            "box-0002_take001.mcap",
            "box-0002_take001.truth.json",
            "microwave-0001.object.yaml",
            "microwave-0001_take001.mcap",
            "microwave-0001_take001.truth.json",
            "microwave-0001_take002.mcap",
            "microwave-0001_take002.truth.json",
        ]
    );
    // Two takes of one object share it; the session says which take each is.
    let session = |name: &str| inspect_json(&dir.join(name))["metadata"]["pokenet.session"].clone();
    assert_eq!(session(names[0])["object_id"], "microwave-0001");
    assert_eq!(session(names[1])["object_id"], "microwave-0001");
    assert_eq!(session(names[1])["take"], "2");
    assert_eq!(session(names[2])["object_id"], "box-0002");
    let modified = |name: &str| {
        std::fs::metadata(dir.join(name))
            .unwrap()
            .modified()
            .unwrap()
    };
    let before: Vec<_> = names.iter().map(|n| modified(n)).collect();

    // Everything finished: nothing to do.
    assert_eq!(batch(&dir), expect(["skipped", "skipped", "skipped"]));
    assert_eq!(
        names.iter().map(|n| modified(n)).collect::<Vec<_>>(),
        before,
        "skipped takes were rewritten"
    );

    // One take lost, with a stale unfinished file in its place: only that one is simulated.
    std::fs::remove_file(dir.join(names[1])).unwrap();
    let partial = dir.join(format!("{}.partial", names[1]));
    std::fs::write(&partial, b"an interrupted take").unwrap();
    assert_eq!(batch(&dir), expect(["skipped", "ok", "skipped"]));
    assert!(!partial.exists(), "the stale .partial is still there");
    let redone = total_frames(&inspected_frames(&inspect_json(&dir.join(names[1]))));
    assert!(redone > 0, "the redone take has no frames");
    assert_eq!(modified(names[0]), before[0]);
    assert_eq!(modified(names[2]), before[2]);

    // A recording without its ground truth is not finished either.
    std::fs::remove_file(dir.join("box-0002_take001.truth.json")).unwrap();
    assert_eq!(batch(&dir), expect(["skipped", "skipped", "ok"]));
    assert!(dir.join("box-0002_take001.truth.json").exists());
}

// ---------------------------------------------------------------------------------------------
// sim: bad input

#[test]
fn unknown_category_is_rejected_listing_the_valid_ones() {
    let dir = tempfile::tempdir().unwrap();
    let stderr = sim_rejects(dir.path(), &["--category", "spaceship"]);
    assert!(stderr.contains("spaceship"), "{stderr}");
    for c in CATEGORIES {
        assert!(stderr.contains(c), "{c} missing from:\n{stderr}");
    }
}

#[test]
fn unknown_category_in_a_batch_is_rejected_before_any_take() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("batch");
    let mut args: Vec<&OsStr> = ["sim", "--count", "2", "--categories", "box,nope"]
        .map(OsStr::new)
        .to_vec();
    args.extend([OsStr::new("--out-dir"), out.as_os_str()]);
    args.extend(SMALL.iter().map(OsStr::new));
    let stderr = pokenet(args).failure();
    assert!(stderr.contains("\"nope\""), "{stderr}");
    assert!(!out.exists(), "a batch with a bad category wrote files");
}

#[test]
fn zero_fps_is_rejected_naming_capture_fps() {
    let dir = tempfile::tempdir().unwrap();
    let stderr = sim_rejects(dir.path(), &["--category", "box", "--fps", "0"]);
    assert!(stderr.contains("capture.fps"), "{stderr}");
}

#[test]
fn zero_width_color_size_is_rejected_naming_rig_color_size() {
    let dir = tempfile::tempdir().unwrap();
    let stderr = sim_rejects(dir.path(), &["--category", "box", "--color-size", "0x10"]);
    assert!(stderr.contains("rig.color_size"), "{stderr}");
    assert!(stderr.contains("0x10"), "{stderr}");
}

#[test]
fn drop_probability_above_one_is_rejected_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let stderr = sim_rejects(
        dir.path(),
        &["--category", "box", "--drop-probability", "1.5"],
    );
    assert!(stderr.contains("capture.drop_probability"), "{stderr}");
    assert!(stderr.contains("1.5"), "{stderr}");
}

/// Negative numbers used to be taken for flags by the argument parser ("unexpected argument
/// '-1' found"), which does not say what is wrong with the marker size.
#[test]
fn negative_marker_size_is_rejected_naming_markers_side_m() {
    let dir = tempfile::tempdir().unwrap();
    let stderr = sim_rejects(dir.path(), &["--category", "box", "--marker-size", "-1"]);
    assert!(stderr.contains("markers.side_m"), "{stderr}");
}

#[test]
fn negative_duration_is_rejected_naming_capture_max_duration() {
    let dir = tempfile::tempdir().unwrap();
    let stderr = sim_rejects(dir.path(), &["--category", "box", "--duration", "-2"]);
    assert!(stderr.contains("capture.max_duration_s"), "{stderr}");
}

/// The message used to repeat itself: "invalid simulation settings: invalid simulation
/// settings: capture.fps: …".
#[test]
fn invalid_settings_message_says_invalid_simulation_settings_once() {
    let dir = tempfile::tempdir().unwrap();
    let stderr = sim_rejects(dir.path(), &["--category", "box", "--fps", "0"]);
    assert_eq!(
        stderr.matches("invalid simulation settings").count(),
        1,
        "{stderr}"
    );
}

#[test]
fn config_file_with_unknown_field_is_rejected_naming_field_and_file() {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("settings.yaml");
    std::fs::write(&config, "capture:\n  fpz: 10\n").unwrap();
    let stderr = sim_rejects(
        dir.path(),
        &["--category", "box", "--config", config.to_str().unwrap()],
    );
    assert!(stderr.contains("fpz"), "{stderr}");
    assert!(stderr.contains(config.to_str().unwrap()), "{stderr}");
}

#[test]
fn config_file_that_does_not_parse_is_rejected_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("settings.json");
    std::fs::write(&config, "{\"capture\": {\"fps\": \"fast\"}}").unwrap();
    let stderr = sim_rejects(
        dir.path(),
        &["--category", "box", "--config", config.to_str().unwrap()],
    );
    assert!(stderr.contains(config.to_str().unwrap()), "{stderr}");
    assert!(stderr.contains("fast"), "{stderr}");
}

#[test]
fn sim_without_category_or_board_says_to_give_one() {
    let dir = tempfile::tempdir().unwrap();
    let stderr = sim_rejects(dir.path(), &[]);
    assert!(stderr.contains("--category"), "{stderr}");
    assert!(stderr.contains("--board"), "{stderr}");
}

// ---------------------------------------------------------------------------------------------
// inspect: damaged and wrong files

#[test]
fn inspect_missing_file_fails_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("nowhere.mcap");
    let stderr = pokenet([OsStr::new("inspect"), path.as_os_str()]).failure();
    assert!(stderr.contains(path.to_str().unwrap()), "{stderr}");
}

#[test]
fn inspect_empty_file_fails_saying_it_is_empty() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("empty.mcap");
    std::fs::write(&path, b"").unwrap();
    let stderr = pokenet([OsStr::new("inspect"), path.as_os_str()]).failure();
    assert!(stderr.contains(path.to_str().unwrap()), "{stderr}");
    assert!(stderr.contains("empty"), "{stderr}");
}

#[test]
fn inspect_text_file_fails_saying_it_is_not_mcap() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("notes.mcap");
    std::fs::write(&path, "these are notes, not a recording\n".repeat(10)).unwrap();
    let stderr = pokenet([OsStr::new("inspect"), path.as_os_str()]).failure();
    assert!(stderr.contains(path.to_str().unwrap()), "{stderr}");
    assert!(stderr.contains("not an MCAP"), "{stderr}");
}

#[test]
fn inspect_truncated_take_fails_saying_how_many_frames_were_readable() {
    let dir = tempfile::tempdir().unwrap();
    // Frames big enough that the take spans many 4 MiB chunks: only frames of intact chunks
    // count as readable.
    let take = dir.path().join("take.mcap");
    let report = sim_take(
        "dishwasher",
        1,
        &take,
        &["--color-size", "640x360", "--compression", "none"],
    );
    let full = total_frames(&written_frames(&report));
    let bytes = std::fs::read(&take).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();

    let run = pokenet([OsStr::new("inspect"), OsStr::new("--json"), cut.as_os_str()]);
    let stdout = run.stdout.clone();
    let stderr = run.failure();
    assert!(stderr.contains(cut.to_str().unwrap()), "{stderr}");
    assert!(stderr.contains("truncated"), "{stderr}");
    let readable = readable_frames_in(&stderr);
    assert!(
        readable > 0 && readable < full,
        "{readable} of {full} frames readable in half a take:\n{stderr}"
    );
    // The report still comes out, and agrees with the message.
    let partial: Value = serde_json::from_str(&stdout)
        .unwrap_or_else(|e| panic!("no JSON report for a truncated take ({e}):\n{stdout}"));
    assert_eq!(
        partial["truncated"]["readable_frames"].as_u64(),
        Some(readable)
    );
    assert_eq!(partial["truncated"]["corrupt"], false);
    assert_eq!(total_frames(&inspected_frames(&partial)), readable);
    assert_eq!(partial["summary_present"], false);
}

#[test]
fn inspect_take_with_a_flipped_byte_fails_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let (take, report) = small_take(dir.path(), "dishwasher");
    let full = total_frames(&written_frames(&report));
    let mut bytes = std::fs::read(&take).unwrap();
    let middle = bytes.len() / 2;
    bytes[middle] ^= 0xff;
    let damaged = dir.path().join("flipped.mcap");
    std::fs::write(&damaged, &bytes).unwrap();

    let stderr = pokenet([OsStr::new("inspect"), damaged.as_os_str()]).failure();
    assert!(stderr.contains(damaged.to_str().unwrap()), "{stderr}");
    assert!(stderr.contains("corrupt"), "{stderr}");
    assert!(readable_frames_in(&stderr) < full, "{stderr}");
}

/// Damage anywhere (magic, header, chunks, attachment, summary, footer) is an error, not a
/// panic and not a clean report.
#[test]
fn inspect_never_panics_or_succeeds_on_a_flipped_byte_anywhere() {
    let dir = tempfile::tempdir().unwrap();
    let (take, _) = small_take(dir.path(), "box");
    let bytes = std::fs::read(&take).unwrap();
    let n = bytes.len();
    let mut positions: Vec<usize> = (0..24).map(|i| i * n / 24 + 7).collect();
    positions.extend([0, 8, 20, 100, 1000, n - 100, n - 30, n - 10, n - 1]);
    let damaged = dir.path().join("damaged.mcap");
    for at in positions {
        let mut copy = bytes.clone();
        copy[at] ^= 0x5a;
        std::fs::write(&damaged, &copy).unwrap();
        let run = pokenet([OsStr::new("inspect"), damaged.as_os_str()]);
        let command = format!("{} (byte {at} of {n} flipped)", run.command);
        let stderr = Run { command, ..run }.failure();
        assert!(
            stderr.contains(damaged.to_str().unwrap()),
            "byte {at}: {stderr}"
        );
    }
}

// ---------------------------------------------------------------------------------------------
// inspect --png

/// PNG signature, then the IHDR chunk: width, height (big-endian), bit depth, colour type.
fn png_header(path: &Path) -> (u32, u32, u8, u8) {
    let png = std::fs::read(path).unwrap();
    assert!(png.len() > 33, "{} is too short for a PNG", path.display());
    assert_eq!(
        &png[..8],
        b"\x89PNG\r\n\x1a\n",
        "{} is not a PNG",
        path.display()
    );
    assert_eq!(&png[12..16], b"IHDR", "{}", path.display());
    let be = |i: usize| u32::from_be_bytes(png[i..i + 4].try_into().unwrap());
    (be(16), be(20), png[24], png[25])
}

#[test]
fn inspect_png_writes_one_png_per_stream_with_16_bit_depth() {
    let dir = tempfile::tempdir().unwrap();
    let (take, _) = small_take(dir.path(), "dishwasher");
    let pngs = dir.path().join("pngs");
    let mut args: Vec<&OsStr> = ["inspect", "--frame", "1", "--png"]
        .map(OsStr::new)
        .to_vec();
    args.extend([pngs.as_os_str(), take.as_os_str()]);
    let run = pokenet(args);
    let stderr = run.stderr.clone();
    run.success();
    assert_eq!(
        file_names(&pngs),
        [
            "cam0_000001.png",
            "cam0_depth_000001.png",
            "cam1_000001.png"
        ]
    );
    for name in file_names(&pngs) {
        assert!(stderr.contains(&name), "no \"wrote …{name}\" in:\n{stderr}");
    }
    // Colour: 8-bit RGB (colour type 2); depth: 16-bit grey (colour type 0) millimetres.
    assert_eq!(png_header(&pngs.join("cam0_000001.png")), (320, 180, 8, 2));
    assert_eq!(png_header(&pngs.join("cam1_000001.png")), (320, 180, 8, 2));
    assert_eq!(
        png_header(&pngs.join("cam0_depth_000001.png")),
        (212, 120, 16, 0)
    );
}

#[test]
fn inspect_png_of_a_frame_set_past_the_end_fails_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let (take, _) = small_take(dir.path(), "box");
    let pngs = dir.path().join("pngs");
    let mut args: Vec<&OsStr> = ["inspect", "--frame", "999", "--png"]
        .map(OsStr::new)
        .to_vec();
    args.extend([pngs.as_os_str(), take.as_os_str()]);
    let stderr = pokenet(args).failure();
    assert!(stderr.contains("no frame set 999"), "{stderr}");
    assert!(
        !pngs.exists(),
        "PNG folder made for a frame set that does not exist"
    );
}

// ---------------------------------------------------------------------------------------------
// demo, bench, --version, --list

#[test]
fn demo_records_a_take_and_prints_its_row() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let mut args: Vec<&OsStr> = ["demo", "--takes", "1", "--fps", "2", "--board-poses", "12"]
        .map(OsStr::new)
        .to_vec();
    args.extend([OsStr::new("--out"), out.as_os_str()]);
    let stdout = pokenet(args).success();
    let row = stdout
        .lines()
        .find(|l| l.contains("microwave-0001_take001.mcap"))
        .unwrap_or_else(|| panic!("no row for the take in:\n{stdout}"));
    assert!(stdout.contains("TAKE"), "{stdout}");
    // The rig is calibrated from a board take first, and the file loads.
    assert!(stdout.contains("cam1_from_cam0"), "{stdout}");
    let rig = pokenet_calibration::load_rig(&out.join("calibration/rig.yaml")).unwrap();
    assert_eq!(rig.cameras.len(), 3);
    let takes = out.join("takes");
    assert_eq!(
        file_names(&takes),
        [
            "microwave-0001.object.yaml",
            "microwave-0001_take001.mcap",
            "microwave-0001_take001.truth.json"
        ]
    );
    // The row's FRAMES column (per stream, `a/b/c`) matches the file.
    let frames = inspected_frames(&inspect_json(&takes.join("microwave-0001_take001.mcap")));
    let column = frames
        .iter()
        .map(|(_, n)| n.to_string())
        .collect::<Vec<_>>()
        .join("/");
    assert!(
        row.split_whitespace().any(|c| c == column),
        "row {row:?} lacks frames {column}"
    );
}

#[test]
fn bench_sim_without_writing_reports_a_positive_rate() {
    let report = pokenet(["bench", "sim", "--seconds", "0.3", "--no-write", "--json"]).json();
    let runs = report["runs"].as_array().unwrap();
    assert_eq!(
        runs.len(),
        1,
        "--no-write runs only the simulation: {runs:?}"
    );
    let run = &runs[0];
    let sets = run["frame_sets"].as_f64().unwrap();
    let wall = run["wall_s"].as_f64().unwrap();
    let rate = run["frame_sets_per_s"].as_f64().unwrap();
    assert!(sets >= 1.0 && wall > 0.0, "{run}");
    assert!(rate > 0.0, "{run}");
    assert!((rate - sets / wall).abs() <= 1e-9 * rate, "{run}");
    assert!(run["bytes_per_frame_set"].is_null(), "{run}");
}

#[test]
fn version_names_the_tool_and_its_version() {
    let stdout = pokenet(["--version"]).success();
    assert_eq!(
        stdout.trim(),
        format!("pokenet {}", env!("CARGO_PKG_VERSION"))
    );
}

#[test]
fn sim_list_shows_every_category() {
    let stdout = pokenet(["sim", "--list"]).success();
    let listed: Vec<&str> = stdout.lines().map(str::trim).skip(1).collect();
    assert_eq!(stdout.lines().next().map(str::trim), Some("CATEGORY"));
    assert_eq!(listed, CATEGORIES);
}
