//! End-to-end tests of `pokenet capture`: each test runs the real binary on video files that it
//! makes with `OpenCV` (320x240 MJPG `.avi`, 30 fps, a frame counter drawn in), since this
//! machine has no cameras; file sources are paced like live cameras, so the recorder runs as it
//! does in the lab.
//!
//! Covered:
//!
//! - two cameras, one stalling for 0.8 s: every frame of the steady one (no gap during the
//!   stall), the stalled one's lost frames as sequence gaps and in the report, increasing
//!   timestamps, a take that `Take` and `pokenet inspect` read;
//! - `kill -9` in the middle of a take, then `recover`: the recovered take holds every frame
//!   older than 2 s before the kill (the recorder flushes every second);
//! - Ctrl-C (SIGINT) and SIGTERM finish the take: summary, index, no `.partial`;
//! - a camera failing mid-take (as unplugged): the others go on, the take is finished, exit 2;
//! - a write failure mid-take (a file size limit, as a full disk): a clear error naming the
//!   `.partial` file, which stays readable and recovers;
//! - session metadata from `--object`, `--session` and flags, take numbers counting up, the
//!   object description attached, markers of its links found;
//! - bad input: cameras that do not open (named), a bad rig, a folder that cannot be written, a
//!   stale `.partial`, `recover` on what is not a take;
//! - the live view: a Foxglove WebSocket server that advertises the previews and sends JPEGs;
//! - `capture list` and `bench capture`.

use std::ffi::OsStr;
use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use opencv::core::{Mat, Point, Scalar, Size};
use opencv::prelude::*;
use pokenet_capture::{Take, count_dropped};
use serde_json::Value;

const PERIOD_NS: u64 = 33_333_333;

struct Run {
    code: Option<i32>,
    stdout: String,
    stderr: String,
    command: String,
}

impl Run {
    fn success(self) -> String {
        assert_eq!(
            self.code,
            Some(0),
            "`{}` failed\nstdout:\n{}\nstderr:\n{}",
            self.command,
            self.stdout,
            self.stderr
        );
        assert!(!self.stderr.contains("panicked"), "{}", self.stderr);
        self.stdout
    }

    fn failure(self) -> String {
        assert!(
            self.code.is_some_and(|c| c != 0 && c != 101),
            "`{}` should have failed cleanly, exited with {:?}\nstdout:\n{}\nstderr:\n{}",
            self.command,
            self.code,
            self.stdout,
            self.stderr
        );
        assert!(!self.stderr.contains("panicked"), "{}", self.stderr);
        assert!(self.stderr.contains("Error: "), "{}", self.stderr);
        self.stderr
    }

    fn json(self) -> Value {
        let command = self.command.clone();
        let out = self.success();
        serde_json::from_str(&out).unwrap_or_else(|e| panic!("`{command}`: no JSON ({e}):\n{out}"))
    }
}

fn command<I, S>(args: I) -> (Command, String)
where
    I: IntoIterator<Item = S>,
    S: AsRef<OsStr>,
{
    let args: Vec<_> = args.into_iter().map(|a| a.as_ref().to_owned()).collect();
    let text = format!(
        "pokenet {}",
        args.iter()
            .map(|a| a.to_string_lossy())
            .collect::<Vec<_>>()
            .join(" ")
    );
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_pokenet"));
    cmd.args(&args)
        .env_remove("RUST_LOG")
        .env_remove("RUST_BACKTRACE");
    (cmd, text)
}

fn pokenet<I, S>(args: I) -> Run
where
    I: IntoIterator<Item = S>,
    S: AsRef<OsStr>,
{
    let (mut cmd, text) = command(args);
    let Output {
        status,
        stdout,
        stderr,
    } = cmd
        .output()
        .unwrap_or_else(|e| panic!("cannot run `{text}`: {e}"));
    Run {
        code: status.code(),
        stdout: String::from_utf8_lossy(&stdout).into_owned(),
        stderr: String::from_utf8_lossy(&stderr).into_owned(),
        command: text,
    }
}

fn wait_output(child: Child, text: String) -> Run {
    let out = child.wait_with_output().expect("waiting for pokenet");
    Run {
        code: out.status.code(),
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
        command: text,
    }
}

fn signal(child: &Child, sig: &str) {
    let ok = Command::new("kill")
        .args([sig, &child.id().to_string()])
        .status()
        .expect("running kill")
        .success();
    assert!(ok, "kill {sig} failed");
}

/// A 320x240 MJPG video at 30 fps with `frames` frames, the frame number drawn in each.
fn make_video(path: &Path, frames: u32) {
    let fourcc = opencv::videoio::VideoWriter::fourcc('M', 'J', 'P', 'G').unwrap();
    let mut w = opencv::videoio::VideoWriter::new(
        path.to_str().unwrap(),
        fourcc,
        30.0,
        Size::new(320, 240),
        true,
    )
    .unwrap();
    assert!(w.is_opened().unwrap(), "OpenCV cannot write MJPG videos");
    for i in 0..frames {
        let shade = f64::from(i % 200);
        let mut m = Mat::new_rows_cols_with_default(
            240,
            320,
            opencv::core::CV_8UC3,
            Scalar::new(shade, 80.0, 160.0, 0.0),
        )
        .unwrap();
        opencv::imgproc::put_text(
            &mut m,
            &format!("{i}"),
            Point::new(40, 150),
            opencv::imgproc::FONT_HERSHEY_SIMPLEX,
            3.0,
            Scalar::all(255.0),
            5,
            opencv::imgproc::LINE_8,
            false,
        )
        .unwrap();
        w.write(&m).unwrap();
    }
    w.release().unwrap();
}

fn videos(dir: &Path, frames: u32) -> (PathBuf, PathBuf) {
    let a = dir.join("a.avi");
    let b = dir.join("b.avi");
    make_video(&a, frames);
    std::fs::copy(&a, &b).unwrap();
    (a, b)
}

const IDS: [&str; 6] = [
    "--object-id",
    "cabinet-017",
    "--category",
    "cabinet",
    "--instance",
    "alex",
];

fn record_args(out: &Path, cameras: &[String], extra: &[&str]) -> Vec<String> {
    let mut args = vec!["capture".to_owned(), "record".to_owned()];
    for c in cameras {
        args.push("--camera".into());
        args.push(c.clone());
    }
    args.push("--out".into());
    args.push(out.display().to_string());
    args.extend(IDS.iter().map(|s| (*s).to_owned()));
    args.extend(extra.iter().map(|s| (*s).to_owned()));
    args
}

/// `(timestamp, sequence)` of a stream's frames, in file order.
fn headers(take: &Take, stream: &str) -> Vec<(u64, u32)> {
    take.frames()
        .map(|f| f.unwrap())
        .filter(|f| f.stream == stream)
        .map(|f| (f.timestamp_ns, f.sequence))
        .collect()
}

fn stream<'a>(report: &'a Value, name: &str) -> &'a Value {
    report["report"]["streams"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["name"] == name)
        .unwrap_or_else(|| panic!("no stream {name} in {report}"))
}

#[test]
fn two_cameras_one_stalling() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = videos(dir.path(), 90);
    let out = dir.path().join("take.mcap");
    let cams = [
        format!("file:{}", a.display()),
        format!("file:{}?stall_after=30&stall_ms=800", b.display()),
    ];
    let t0 = Instant::now();
    let report = pokenet(record_args(&out, &cams, &["--json"])).json();
    let wall = t0.elapsed();
    // Paced like live cameras: 90 frames at 30 fps take 3 s.
    assert!(wall >= Duration::from_millis(2900), "{wall:?}");
    assert!(out.exists() && !dir.path().join("take.mcap.partial").exists());

    let steady = stream(&report, "cam0");
    assert_eq!(steady["frames"], 90);
    assert_eq!(steady["dropped_queue"], 0);
    assert_eq!(steady["dropped_source"], 0);
    assert_eq!(steady["state"]["state"], "ended");
    let stalled = stream(&report, "cam1");
    let lost = stalled["dropped_source"].as_u64().unwrap();
    // 0.8 s at 30 fps, less the 4 frames a live camera's driver queue would keep: about 20
    // frames never delivered.
    assert!((16..=24).contains(&lost), "{stalled}");
    assert_eq!(stalled["frames"].as_u64().unwrap() + lost, 90, "{stalled}");

    let take = Take::open(&out).unwrap();
    assert_eq!(take.session().extra["calibrated"], "false");
    assert_eq!(take.rig().cameras.len(), 2);
    let h0 = headers(&take, "cam0");
    let h1 = headers(&take, "cam1");
    // The steady camera: every frame, its number in the file as its sequence, 30 fps spacing,
    // nothing held up by the other camera's stall.
    assert_eq!(
        h0.iter().map(|h| h.1).collect::<Vec<_>>(),
        (0..90).collect::<Vec<_>>()
    );
    for w in h0.windows(2) {
        assert!(w[1].0 > w[0].0);
        assert!((w[1].0 - w[0].0).abs_diff(PERIOD_NS) < 1_000_000, "{w:?}");
    }
    // The stalled camera: increasing timestamps, the loss as one sequence gap.
    for w in h1.windows(2) {
        assert!(w[1].0 > w[0].0 && w[1].1 > w[0].1, "{w:?}");
    }
    assert_eq!(count_dropped(&h1), lost);
    // The two cameras share one clock: frame k of each has the same timestamp.
    assert!(h1.iter().all(|(t, s)| h0[*s as usize].0 == *t));

    let inspected = pokenet(["inspect".as_ref(), "--json".as_ref(), out.as_os_str()]).json();
    let dropped: Vec<u64> = inspected["streams"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["dropped"].as_u64().unwrap())
        .collect();
    assert_eq!(dropped, [0, lost]);
}

#[test]
fn a_camera_failing_mid_take_leaves_a_finished_take() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = videos(dir.path(), 45);
    let out = dir.path().join("take.mcap");
    let cams = [
        format!("file:{}", a.display()),
        format!("file:{}?fail_after=20", b.display()),
    ];
    let run = pokenet(record_args(&out, &cams, &[]));
    // Exit status 2: the take was finished, but a camera failed.
    assert_eq!(run.code, Some(2), "{}\n{}", run.stdout, run.stderr);
    assert!(
        run.stdout.contains("FAILED") && run.stdout.contains("fail_after=20"),
        "{}",
        run.stdout
    );
    assert!(run.stderr.contains("1 camera failed"), "{}", run.stderr);
    let take = Take::open(&out).unwrap();
    assert_eq!(take.stream("cam0").unwrap().frame_count, 45);
    assert_eq!(take.stream("cam1").unwrap().frame_count, 20);
}

#[test]
fn kill_9_then_recover_keeps_all_but_the_last_second() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = videos(dir.path(), 240);
    let out = dir.path().join("take.mcap");
    let partial = dir.path().join("take.mcap.partial");
    let cams = [
        format!("file:{}", a.display()),
        format!("file:{}", b.display()),
    ];
    let (mut cmd, _) = command(record_args(&out, &cams, &[]));
    let mut child = cmd
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(10);
    while !partial.exists() {
        assert!(Instant::now() < deadline, "the recording did not start");
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(3200));
    child.kill().unwrap(); // SIGKILL
    let killed_ns = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64;
    child.wait().unwrap();
    assert!(!out.exists() && partial.exists());

    // The unfinished file reads up to its last flush, and says it is unfinished.
    let stderr = pokenet(["inspect".as_ref(), partial.as_os_str()]).failure();
    assert!(
        stderr.contains("truncated") || stderr.contains("frames readable"),
        "{stderr}"
    );

    let fixed = dir.path().join("fixed.mcap");
    let report = pokenet([
        "capture".as_ref(),
        "recover".as_ref(),
        partial.as_os_str(),
        "--out".as_ref(),
        fixed.as_os_str(),
        "--json".as_ref(),
    ])
    .json();
    assert_eq!(report["warnings"].as_array().unwrap().len(), 0, "{report}");
    let take = Take::open(&fixed).unwrap();
    assert!(take.has_summary());
    for name in ["cam0", "cam1"] {
        let h = headers(&take, name);
        let first = h[0].0;
        assert_eq!(h[0].1, 0);
        // Every frame older than 2 s before the kill is there, in order, without gaps.
        let due = h
            .iter()
            .filter(|(t, _)| *t + 2_000_000_000 < killed_ns)
            .count();
        let expected = ((killed_ns - 2_000_000_000 - first) / PERIOD_NS + 1) as usize;
        assert!(
            due + 1 >= expected,
            "{name}: {due} of {expected} frames older than 2 s"
        );
        assert!(due >= 30, "{name}: {due}");
        assert_eq!(count_dropped(&h), 0, "{name}");
        let recovered = report["streams"]
            .as_array()
            .unwrap()
            .iter()
            .find(|s| s["name"] == name)
            .unwrap();
        assert_eq!(recovered["frames"].as_u64().unwrap(), h.len() as u64);
    }
    // The recovered take is finished: `inspect` is happy with it.
    pokenet(["inspect".as_ref(), fixed.as_os_str()]).success();
}

#[test]
fn sigint_and_sigterm_finish_the_take() {
    let dir = tempfile::tempdir().unwrap();
    let (a, _) = videos(dir.path(), 300);
    for (sig, name) in [("-INT", "int.mcap"), ("-TERM", "term.mcap")] {
        let out = dir.path().join(name);
        let partial = dir.path().join(format!("{name}.partial"));
        let (mut cmd, text) = command(record_args(&out, &[format!("file:{}", a.display())], &[]));
        let child = cmd
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let deadline = Instant::now() + Duration::from_secs(10);
        while !partial.exists() {
            assert!(Instant::now() < deadline, "the recording did not start");
            std::thread::sleep(Duration::from_millis(20));
        }
        std::thread::sleep(Duration::from_millis(1200));
        signal(&child, sig);
        let stdout = wait_output(child, text).success();
        assert!(
            stdout.contains("FRAMES") && stdout.contains("stopped"),
            "{stdout}"
        );
        assert!(out.exists() && !partial.exists(), "{sig}");
        let take = Take::open(&out).unwrap();
        assert!(take.has_summary());
        let n = take.stream("cam0").unwrap().frame_count;
        assert!((25..=60).contains(&n), "{sig}: {n} frames");
    }
}

#[test]
fn a_write_failure_leaves_a_readable_partial_file() {
    let dir = tempfile::tempdir().unwrap();
    let (a, _) = videos(dir.path(), 150);
    let out = dir.path().join("full.mcap");
    let partial = dir.path().join("full.mcap.partial");
    // A 12 MiB file size limit stands in for a full disk: writes past it fail (about 50 frames
    // in, uncompressed).
    let args = record_args(
        &out,
        &[format!("file:{}", a.display())],
        &["--compression", "none"],
    );
    let script = format!(
        "ulimit -f 12288; exec \"$0\" {}",
        args.iter()
            .map(|a| format!("'{a}'"))
            .collect::<Vec<_>>()
            .join(" ")
    );
    let output = Command::new("bash")
        .args(["-c", &script, env!("CARGO_BIN_EXE_pokenet")])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr).into_owned();
    assert_eq!(output.status.code(), Some(1), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(
        stderr.contains("recording stopped after") && stderr.contains("File too large"),
        "{stderr}"
    );
    assert!(stderr.contains("full.mcap.partial"), "{stderr}");
    assert!(stderr.contains("pokenet capture recover"), "{stderr}");
    assert!(!out.exists());
    let size = std::fs::metadata(&partial).unwrap().len();
    assert!(size <= 12 * 1024 * 1024, "{size}");
    // What was written before the failure reads, and recovers into a finished take.
    let take = Take::open(&partial).unwrap();
    let readable = take.frames().filter(Result::is_ok).count();
    assert!(readable >= 5, "{readable}");
    pokenet(["capture".as_ref(), "recover".as_ref(), partial.as_os_str()]).success();
    let fixed = Take::open(&out).unwrap();
    assert!(fixed.stream("cam0").unwrap().frame_count >= readable as u64);
}

const OBJECT: &str = "format_version: 1
object_id: cabinet-017
category: cabinet
instance: alex
dictionary: DICT_4X4_50
links:
- name: base
  markers:
  - id: 3
    side_m: 0.05
- name: door
  markers:
  - id: 7
    side_m: 0.05
";

#[test]
fn session_object_and_take_numbers() {
    let dir = tempfile::tempdir().unwrap();
    // Frames showing marker 7 (the door) and not marker 3 (the base).
    let frames = dir.path().join("frames");
    std::fs::create_dir(&frames).unwrap();
    let dict = opencv::aruco::get_predefined_dictionary_i32(0).unwrap();
    let mut marker = Mat::default();
    opencv::aruco::draw_marker(&dict, 7, 160, &mut marker, 1).unwrap();
    let mut canvas =
        Mat::new_rows_cols_with_default(240, 320, opencv::core::CV_8UC1, Scalar::all(255.0))
            .unwrap();
    let mut roi = Mat::roi_mut(&mut canvas, opencv::core::Rect::new(80, 40, 160, 160)).unwrap();
    marker.copy_to(&mut roi).unwrap();
    for i in 0..15 {
        let p = frames.join(format!("{i:04}.png"));
        opencv::imgcodecs::imwrite(p.to_str().unwrap(), &canvas, &opencv::core::Vector::new())
            .unwrap();
    }
    let object = dir.path().join("cabinet-017.object.yaml");
    std::fs::write(&object, OBJECT).unwrap();
    let session = dir.path().join("session.yaml");
    std::fs::write(&session, "operator: ana\nextra:\n  lighting: window\n").unwrap();
    let takes = dir.path().join("takes");
    let record = |extra: &[&str]| {
        let mut args: Vec<String> = [
            "capture",
            "record",
            "--camera",
            &format!("images:{}?fps=15", frames.display()),
            "--out-dir",
            takes.to_str().unwrap(),
            "--object",
            object.to_str().unwrap(),
            "--session",
            session.to_str().unwrap(),
            "--json",
        ]
        .iter()
        .map(|s| (*s).to_owned())
        .collect();
        args.extend(extra.iter().map(|s| (*s).to_owned()));
        pokenet(args)
    };
    let first = record(&[]).json();
    let path = takes.join("cabinet-017_take001.mcap");
    assert_eq!(first["take"], path.display().to_string());
    let second = record(&["--operator", "ben"]).json();
    assert_eq!(second["session"]["take"], 2);
    let take = Take::open(takes.join("cabinet-017_take002.mcap")).unwrap();
    let s = take.session();
    assert_eq!(
        (
            s.object_id.as_str(),
            s.category.as_str(),
            s.instance.as_str()
        ),
        ("cabinet-017", "cabinet", "alex")
    );
    assert_eq!(s.operator, "ben");
    assert_eq!(s.take, 2);
    assert_eq!(s.marker_layout, "cabinet-017.object.yaml");
    assert_eq!(s.extra["lighting"], "window");
    assert_eq!(s.extra["capture.cam0.backend"], "images");
    assert_eq!(
        take.attachment("cabinet-017.object.yaml").unwrap(),
        OBJECT.as_bytes()
    );
    // Marker feedback: the door was seen in every check, the base in none.
    let cam0 = stream(&first, "cam0");
    let checks = cam0["detections"].as_u64().unwrap();
    assert!(checks >= 2, "{cam0}");
    assert_eq!(
        cam0["link_sightings"],
        serde_json::json!([["base", 0], ["door", checks]])
    );
    // Contradicting the object description is refused.
    let stderr = record(&["--object-id", "fridge-2"]).failure();
    assert!(
        stderr.contains("fridge-2") && stderr.contains("cabinet-017"),
        "{stderr}"
    );
    // So is a take number that exists.
    let stderr = record(&["--take", "1"]).failure();
    assert!(
        stderr.contains("cabinet-017_take001.mcap exists"),
        "{stderr}"
    );
}

#[test]
fn bad_input_is_refused_with_a_clear_message() {
    let dir = tempfile::tempdir().unwrap();
    let (a, _) = videos(dir.path(), 10);
    let out = dir.path().join("x.mcap");
    let fail = |cams: &[String], extra: &[&str]| pokenet(record_args(&out, cams, extra)).failure();
    let missing = dir.path().join("missing.avi");
    let e = fail(&[format!("file:{}", missing.display())], &[]);
    assert!(
        e.contains("no such video file") && e.contains("missing.avi"),
        "{e}"
    );
    let e = fail(&["7".into()], &[]);
    assert!(e.contains("/dev/video7") && e.contains("(camera 7)"), "{e}");
    let e = fail(&["openni2:0".into()], &[]);
    assert!(e.contains("without OpenNI2"), "{e}");
    let e = fail(&["left.mp4".into()], &[]);
    assert!(e.contains("file:VIDEO") && e.contains("left.mp4"), "{e}");
    let e = fail(&[format!("file:{}?size=640x480", a.display())], &[]);
    assert!(e.contains("320x240") && e.contains("640x480"), "{e}");
    // A rig whose camera is calibrated at another size.
    let rig = dir.path().join("rig.json");
    let info = pokenet_capture::CameraInfo {
        source: "left".into(),
        backend: "V4L2".into(),
        live: true,
        color_size: Some((640, 480)),
        depth_size: None,
        fps: Some(30.0),
        frame_count: None,
        fourcc: None,
    };
    let (lab_rig, _) = pokenet_capture::nominal_rig(&[info]).unwrap();
    std::fs::write(&rig, serde_json::to_string(&lab_rig).unwrap()).unwrap();
    let e = fail(
        &[format!("file:{}", a.display())],
        &["--rig", rig.to_str().unwrap()],
    );
    assert!(
        e.contains("320x240") && e.contains("640x480") && e.contains("rig.json"),
        "{e}"
    );
    std::fs::write(&rig, "{ not json").unwrap();
    let e = fail(
        &[format!("file:{}", a.display())],
        &["--rig", rig.to_str().unwrap()],
    );
    assert!(e.contains("rig.json"), "{e}");
    // Nothing was written for any of these.
    assert!(!out.exists() && !dir.path().join("x.mcap.partial").exists());
    // An output folder that cannot be made (a file is in the way).
    let blocker = dir.path().join("blocker");
    std::fs::write(&blocker, b"").unwrap();
    let inside = blocker.join("take.mcap");
    let e = pokenet(record_args(
        &inside,
        &[format!("file:{}", a.display())],
        &[],
    ))
    .failure();
    assert!(e.contains("blocker"), "{e}");
    // A stale `.partial` from a crash is never overwritten.
    std::fs::write(dir.path().join("x.mcap.partial"), b"crashed").unwrap();
    let e = fail(&[format!("file:{}", a.display())], &[]);
    assert!(e.contains("x.mcap.partial") && e.contains("recover"), "{e}");
    // `recover` on what is not a take, and over an existing file.
    let not_mcap = dir.path().join("notes.txt");
    std::fs::write(&not_mcap, b"hello").unwrap();
    let e = pokenet([
        "capture".as_ref(),
        "recover".as_ref(),
        not_mcap.as_os_str(),
        "--out".as_ref(),
        dir.path().join("y.mcap").as_os_str(),
    ])
    .failure();
    assert!(e.contains("notes.txt") && e.contains("not an MCAP"), "{e}");
    let e = pokenet(["capture".as_ref(), "recover".as_ref(), not_mcap.as_os_str()]).failure();
    assert!(e.contains("--out"), "{e}");
    let e = pokenet([
        "capture".as_ref(),
        "recover".as_ref(),
        dir.path().join("x.mcap.partial").as_os_str(),
        "--out".as_ref(),
        not_mcap.as_os_str(),
    ])
    .failure();
    assert!(e.contains("exists"), "{e}");
}

/// Reads one WebSocket frame (the server's frames are unmasked): opcode and payload.
fn ws_frame(stream: &mut impl Read) -> (u8, Vec<u8>) {
    let mut head = [0u8; 2];
    stream.read_exact(&mut head).unwrap();
    let mut len = u64::from(head[1] & 0x7f);
    if len == 126 {
        let mut b = [0u8; 2];
        stream.read_exact(&mut b).unwrap();
        len = u64::from(u16::from_be_bytes(b));
    } else if len == 127 {
        let mut b = [0u8; 8];
        stream.read_exact(&mut b).unwrap();
        len = u64::from_be_bytes(b);
    }
    let mut payload = vec![0u8; len as usize];
    stream.read_exact(&mut payload).unwrap();
    (head[0] & 0x0f, payload)
}

/// Sends a masked text frame.
fn ws_send(stream: &mut impl Write, text: &str) {
    let bytes = text.as_bytes();
    let mut frame = vec![0x81u8];
    assert!(bytes.len() < 126);
    frame.push(0x80 | bytes.len() as u8);
    let mask = [1u8, 2, 3, 4];
    frame.extend_from_slice(&mask);
    frame.extend(bytes.iter().enumerate().map(|(i, b)| b ^ mask[i % 4]));
    stream.write_all(&frame).unwrap();
}

#[test]
fn live_view_serves_previews_to_foxglove() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("live.mcap");
    let (mut cmd, text) = command(record_args(
        &out,
        &["synthetic:640x480".into()],
        &["--live", "0", "--duration", "4"],
    ));
    let mut child = cmd
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stderr = BufReader::new(child.stderr.take().unwrap());
    let mut url = String::new();
    let mut seen = String::new();
    for _ in 0..10 {
        let mut line = String::new();
        if stderr.read_line(&mut line).unwrap() == 0 {
            break;
        }
        seen.push_str(&line);
        if let Some(rest) = line.strip_prefix("live view: ") {
            url = rest.split_whitespace().next().unwrap().to_owned();
            break;
        }
    }
    let addr = url
        .strip_prefix("ws://")
        .unwrap_or_else(|| panic!("no live view address in:\n{seen}"))
        .to_owned();
    let mut ws = std::net::TcpStream::connect(&addr).unwrap();
    ws.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    write!(
        ws,
        "GET / HTTP/1.1\r\nHost: {addr}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
         Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\
         Sec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n"
    )
    .unwrap();
    let mut reader = BufReader::new(ws.try_clone().unwrap());
    let mut status = String::new();
    reader.read_line(&mut status).unwrap();
    assert!(status.contains("101"), "{status}");
    loop {
        let mut line = String::new();
        reader.read_line(&mut line).unwrap();
        if line == "\r\n" {
            break;
        }
    }
    // The server introduces itself and advertises the preview channel; subscribe to it.
    let mut channel = None;
    for _ in 0..10 {
        let (opcode, payload) = ws_frame(&mut reader);
        if opcode != 1 {
            continue;
        }
        let msg: Value = serde_json::from_slice(&payload).unwrap();
        if msg["op"] == "advertise" {
            for ch in msg["channels"].as_array().unwrap() {
                if ch["topic"] == "/cam0/preview" {
                    channel = ch["id"].as_u64();
                }
            }
        }
        if channel.is_some() {
            break;
        }
    }
    let channel = channel.expect("the preview channel is advertised");
    ws_send(
        &mut ws,
        &format!(r#"{{"op":"subscribe","subscriptions":[{{"id":1,"channelId":{channel}}}]}}"#),
    );
    // A message on the subscription: a foxglove.CompressedImage holding a JPEG.
    let deadline = Instant::now() + Duration::from_secs(4);
    let mut got_jpeg = false;
    while Instant::now() < deadline && !got_jpeg {
        let (opcode, payload) = ws_frame(&mut reader);
        if opcode == 2 && payload.first() == Some(&1) {
            got_jpeg = payload.windows(3).any(|w| w == [0xFF, 0xD8, 0xFF]);
        }
    }
    assert!(got_jpeg, "no JPEG preview arrived");
    drop(ws);
    let mut rest = String::new();
    stderr.read_to_string(&mut rest).unwrap();
    let run = wait_output(child, text);
    assert_eq!(run.code, Some(0), "{seen}{rest}");
    assert!(out.exists());
}

#[test]
fn list_says_what_is_there() {
    let out = pokenet(["capture", "list"]).success();
    assert!(
        out.contains("OpenCV video backends") && out.contains("FFMPEG"),
        "{out}"
    );
    assert!(out.contains("OpenNI2"), "{out}");
    let has_nodes = std::fs::read_dir("/dev")
        .unwrap()
        .filter_map(Result::ok)
        .any(|e| e.file_name().to_string_lossy().starts_with("video"));
    if !has_nodes {
        assert!(out.contains("No cameras"), "{out}");
    }
    let json = pokenet(["capture", "list", "--json"]).json();
    assert!(json["backends"]["writer"].as_array().is_some(), "{json}");
}

#[test]
fn bench_capture_reports_every_run() {
    let report = pokenet([
        "bench",
        "capture",
        "--seconds",
        "0.4",
        "--color-size",
        "320x240",
        "--depth-size",
        "160x120",
        "--json",
    ])
    .json();
    let runs = report["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 6);
    for r in runs {
        assert!(r["frame_sets_per_s"].as_f64().unwrap() > 0.0, "{r}");
        assert!(r["bytes"].as_u64().unwrap() > 0, "{r}");
        assert!(r["writer_cpu_s"].as_f64().is_some(), "{r}");
    }
}

/// `--camera NAME=SOURCE` names the streams; with a calibrated rig (the file `pokenet calib rig`
/// writes) the names pick the rig's streams whatever the order of the flags.
#[test]
fn named_cameras_feed_the_rig_streams_of_their_names() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("named.mcap");
    let args = |cameras: &[&str], rig: Option<&Path>, out: &Path| {
        let mut a: Vec<String> = vec!["capture".into(), "record".into()];
        for c in cameras {
            a.extend(["--camera".into(), (*c).to_owned()]);
        }
        if let Some(r) = rig {
            a.extend(["--rig".into(), r.to_str().unwrap().to_owned()]);
        }
        a.extend(
            [
                "--out",
                out.to_str().unwrap(),
                "--duration",
                "0.3",
                "--object-id",
                "o",
                "--category",
                "c",
                "--instance",
                "i",
                "--json",
            ]
            .map(str::to_owned),
        );
        a
    };
    pokenet(args(
        &["left=synthetic:64x48", "right=synthetic:32x24"],
        None,
        &out,
    ))
    .success();
    let take = Take::open(&out).unwrap();
    let names: Vec<&str> = take.streams().iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, ["left", "right"]);
    // A calibrated rig with `right` the reference: flags in the other order still map by name.
    let k = |w, h| {
        pokenet_geom::CameraIntrinsics::new(
            w,
            h,
            50.0,
            50.0,
            30.0,
            20.0,
            pokenet_geom::BrownConrady::none(),
        )
        .unwrap()
    };
    let rig = pokenet_geom::Rig {
        id: "bench-rig".into(),
        cameras: vec![
            pokenet_geom::RigCamera {
                name: "right".into(),
                kind: pokenet_geom::StreamKind::Color,
                device_of: None,
                intrinsics: k(32, 24),
                camera_from_rig: pokenet_geom::Transform::identity(),
            },
            pokenet_geom::RigCamera {
                name: "left".into(),
                kind: pokenet_geom::StreamKind::Color,
                device_of: None,
                intrinsics: k(64, 48),
                camera_from_rig: pokenet_geom::Transform::from_parts(
                    nalgebra_vector(0.1),
                    pokenet_geom::nalgebra::UnitQuaternion::identity(),
                ),
            },
        ],
    };
    let rig_file = dir.path().join("rig.yaml");
    pokenet_calibration::save_rig(&rig_file, &rig, None).unwrap();
    let out2 = dir.path().join("calibrated.mcap");
    pokenet(args(
        &["left=synthetic:64x48", "right=synthetic:32x24"],
        Some(&rig_file),
        &out2,
    ))
    .success();
    let take = Take::open(&out2).unwrap();
    assert_eq!(take.rig().id, "bench-rig");
    assert_eq!(take.stream("left").unwrap().width, 64);
    assert_eq!(take.stream("right").unwrap().width, 32);
    // A name the rig does not have, or half the cameras named: refused.
    let e = pokenet(args(
        &["top=synthetic:64x48", "right=synthetic:32x24"],
        Some(&rig_file),
        &dir.path().join("x.mcap"),
    ))
    .failure();
    assert!(
        e.contains("\"top\" is not a colour stream") && e.contains("rig.yaml"),
        "{e}"
    );
    let e = pokenet(args(
        &["left=synthetic:64x48", "synthetic:32x24"],
        None,
        &dir.path().join("y.mcap"),
    ))
    .failure();
    assert!(e.contains("name every camera"), "{e}");
}

fn nalgebra_vector(x: f64) -> pokenet_geom::nalgebra::Vector3<f64> {
    pokenet_geom::nalgebra::Vector3::new(x, 0.0, 0.0)
}
