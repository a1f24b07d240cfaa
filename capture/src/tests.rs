//! Tests across the writer, the reader, the synchroniser and the inspector.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use pokenet_geom::nalgebra::Vector3;
use pokenet_geom::{BrownConrady, CameraIntrinsics, Rig, RigCamera, StreamKind, Transform};

use crate::*;

const W: u32 = 64;
const H: u32 = 48;
const DW: u32 = 32;
const DH: u32 = 24;
const PERIOD_NS: u64 = 33_333_333;
const T0: u64 = 1_700_000_000_000_000_000;

fn rig() -> Rig {
    let k0 = CameraIntrinsics::new(
        W,
        H,
        52.5,
        51.25,
        31.7,
        23.4,
        BrownConrady {
            k1: -0.12,
            k2: 0.031,
            p1: 0.0007,
            p2: -0.0011,
            k3: 0.002,
        },
    )
    .unwrap();
    let k1 = CameraIntrinsics::new(W, H, 60.1, 60.3, 32.2, 24.9, BrownConrady::none()).unwrap();
    let kd = CameraIntrinsics::new(DW, DH, 26.0, 26.0, 15.5, 11.5, BrownConrady::none()).unwrap();
    Rig {
        id: "rig-test".into(),
        cameras: vec![
            RigCamera {
                name: "cam0".into(),
                kind: StreamKind::Color,
                device_of: None,
                intrinsics: k0,
                camera_from_rig: Transform::identity(),
            },
            RigCamera {
                name: "cam1".into(),
                kind: StreamKind::Color,
                device_of: None,
                intrinsics: k1,
                camera_from_rig: Transform::from_rvec_tvec(
                    Vector3::new(0.05, -0.61, 0.02),
                    Vector3::new(0.713, -0.021, 0.134),
                ),
            },
            RigCamera {
                name: "cam0_depth".into(),
                kind: StreamKind::Depth,
                device_of: Some("cam0".into()),
                intrinsics: kd,
                camera_from_rig: Transform::from_rvec_tvec(
                    Vector3::new(0.001, 0.002, -0.0005),
                    Vector3::new(-0.015, 0.0002, 0.0001),
                ),
            },
        ],
    }
}

fn session() -> SessionMetadata {
    let mut s = SessionMetadata::new("cabinet-017", "cabinet", "alex", 3, "rig-test");
    s.operator = "sim".into();
    s.marker_layout = "cabinet-017.yaml".into();
    s.extra.insert("sim.seed".into(), "12345".into());
    s
}

/// Deterministic bytes that compress a little (smooth gradient plus noise).
fn pixels(len: usize, seed: u64) -> Vec<u8> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..len)
        .map(|i| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            let noise = (s >> 60) as u8;
            u8::try_from(i % 200).unwrap_or(0).wrapping_add(noise)
        })
        .collect()
}

/// One frame as a test writes it.
#[derive(Debug, Clone)]
struct Src {
    stream: &'static str,
    t: u64,
    seq: u32,
    image: FrameImage,
}

/// Frames in write order: per period, cam0 (rgb), cam1 (mono), depth. `drop` lists
/// `(stream, i)` frames the "device" dropped (their sequence number is skipped).
fn source_frames(n: u64, drop: &[(&str, u64)]) -> Vec<Src> {
    let mut out = Vec::new();
    for i in 0..n {
        let base = T0 + i * PERIOD_NS;
        let seq = u32::try_from(i).unwrap();
        for (stream, offset) in [
            ("cam0", 2_000_000u64),
            ("cam1", 5_000_000),
            ("cam0_depth", 0),
        ] {
            if drop.contains(&(stream, i)) {
                continue;
            }
            let image = match stream {
                "cam0" => FrameImage::Rgb8 {
                    width: W,
                    height: H,
                    data: pixels((W * H * 3) as usize, i * 3 + 1),
                },
                "cam1" => FrameImage::Mono8 {
                    width: W,
                    height: H,
                    data: pixels((W * H) as usize, i * 3 + 2),
                },
                _ => FrameImage::Depth16 {
                    width: DW,
                    height: DH,
                    data_mm: pixels((DW * DH) as usize, i * 3 + 3)
                        .into_iter()
                        .enumerate()
                        .map(|(k, b)| {
                            if k % 17 == 0 {
                                0
                            } else {
                                400 + u16::from(b) * 9
                            }
                        })
                        .collect(),
                },
            };
            out.push(Src {
                stream,
                t: base + offset,
                seq: seq + 1000,
                image,
            });
        }
    }
    out
}

const YAML: &[u8] = b"format_version: 1\nobject_id: cabinet-017\n";

fn write_take(path: &Path, options: &WriterOptions, frames: &[Src]) -> WriteSummary {
    let mut w = TakeWriter::create(path, options, &session(), &rig()).unwrap();
    assert!(w.partial_path().exists());
    assert!(!path.exists());
    for f in frames {
        match &f.image {
            FrameImage::Depth16 {
                width,
                height,
                data_mm,
            } => w
                .write_depth(f.stream, f.t, f.seq, *width, *height, data_mm)
                .unwrap(),
            img => w
                .write_color(f.stream, f.t, f.seq, img.as_color().unwrap())
                .unwrap(),
        }
    }
    w.attach(
        "cabinet-017.yaml",
        "application/yaml",
        YAML,
        1_700_000_000_000_000_000,
    )
    .unwrap();
    let summary = w.finish().unwrap();
    assert!(path.exists());
    assert!(!partial_path(path).exists());
    summary
}

/// What the reader must return for a written frame.
fn expected(src: &Src, encoding: ColorEncoding) -> Frame {
    let image = match (&src.image, encoding) {
        (
            FrameImage::Rgb8 {
                width,
                height,
                data,
            },
            ColorEncoding::Mono8,
        ) => FrameImage::Mono8 {
            width: *width,
            height: *height,
            data: rgb_to_luma(data),
        },
        (img, _) => img.clone(),
    };
    Frame {
        stream: src.stream.to_owned(),
        kind: if matches!(src.image, FrameImage::Depth16 { .. }) {
            StreamKind::Depth
        } else {
            StreamKind::Color
        },
        timestamp_ns: src.t,
        sequence: src.seq,
        image,
    }
}

fn assert_rig_eq(a: &Rig, b: &Rig) {
    assert_eq!(a.id, b.id);
    assert_eq!(a.cameras.len(), b.cameras.len());
    for (x, y) in a.cameras.iter().zip(&b.cameras) {
        assert_eq!(x.name, y.name);
        assert_eq!(x.kind, y.kind);
        assert_eq!(x.device_of, y.device_of);
        assert_eq!(x.intrinsics, y.intrinsics, "{}", x.name);
        let (angle, dist) = x.camera_from_rig.distance_to(&y.camera_from_rig);
        assert!(angle < 1e-12 && dist < 1e-12, "{}: {angle} {dist}", x.name);
        let dm = (x.camera_from_rig.to_matrix() - y.camera_from_rig.to_matrix())
            .abs()
            .max();
        assert!(dm < 1e-12, "{}: {dm}", x.name);
    }
}

fn all_options() -> Vec<WriterOptions> {
    let mut out = Vec::new();
    for color_encoding in [
        ColorEncoding::Mono8,
        ColorEncoding::Rgb8,
        ColorEncoding::Png,
    ] {
        for compression in [
            ChunkCompression::None,
            ChunkCompression::Lz4,
            ChunkCompression::Zstd { level: 3 },
        ] {
            out.push(WriterOptions {
                compression,
                chunk_size_bytes: 32 * 1024,
                color_encoding,
            });
        }
    }
    out
}

#[test]
fn round_trip_every_encoding_and_compression() {
    let dir = tempfile::tempdir().unwrap();
    let src = source_frames(8, &[]);
    for (i, options) in all_options().iter().enumerate() {
        let path = dir.path().join(format!("take{i}.mcap"));
        let summary = write_take(&path, options, &src);
        assert_eq!(summary.frames["cam0"], 8);
        assert_eq!(summary.frames["cam0_depth"], 8);
        assert_eq!(summary.bytes, std::fs::metadata(&path).unwrap().len());
        assert_eq!(summary.start_ns, T0);
        assert_eq!(summary.end_ns, T0 + 7 * PERIOD_NS + 5_000_000);

        let take = Take::open(&path).unwrap();
        assert!(take.has_summary(), "{options:?}");
        assert!(take.damage().is_none());
        assert_eq!(take.session(), &session());
        assert_rig_eq(take.rig(), &rig());
        assert_eq!(take.library(), LIBRARY);
        assert_eq!(take.profile(), "");
        let names: Vec<&str> = take.streams().iter().map(|s| s.name.as_str()).collect();
        assert_eq!(names, ["cam0", "cam1", "cam0_depth"]);
        let cam0 = take.stream("cam0").unwrap();
        assert_eq!(cam0.frame_count, 8);
        assert_eq!(cam0.first_ns, Some(T0 + 2_000_000));
        assert_eq!(cam0.last_ns, Some(T0 + 7 * PERIOD_NS + 2_000_000));
        let storage = if options.color_encoding == ColorEncoding::Png {
            FrameStorage::Compressed
        } else {
            FrameStorage::Raw
        };
        assert_eq!(cam0.storage, storage);
        assert_eq!(
            take.stream("cam0_depth").unwrap().device_of.as_deref(),
            Some("cam0")
        );
        assert!(take.stream("nope").is_err());
        assert_eq!(take.attachments().len(), 1);
        assert_eq!(take.attachments()[0].name, "cabinet-017.yaml");
        assert_eq!(take.attachment("cabinet-017.yaml").unwrap(), YAML);
        assert!(matches!(
            take.attachment("other"),
            Err(CaptureError::AttachmentNotFound { .. })
        ));

        let frames: Vec<Frame> = take.frames().collect::<Result<_>>().unwrap();
        let want: Vec<Frame> = src
            .iter()
            .map(|s| expected(s, options.color_encoding))
            .collect();
        assert_eq!(frames.len(), want.len());
        for (got, want) in frames.iter().zip(&want) {
            assert_eq!(got, want, "{options:?}");
        }
    }
}

#[test]
fn linear_scan_matches_summary_path() {
    // A `.partial` left by a writer that was never finished (a crash: the process ends with
    // data still buffered) opens by a linear scan.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("take.mcap");
    let src = source_frames(30, &[]);
    let options = WriterOptions {
        compression: ChunkCompression::Lz4,
        chunk_size_bytes: 16 * 1024,
        color_encoding: ColorEncoding::Rgb8,
    };
    let mut w = TakeWriter::create(&path, &options, &session(), &rig()).unwrap();
    for f in &src {
        w.write_frame(&expected(f, ColorEncoding::Rgb8)).unwrap();
    }
    // Simulate a crash: nothing of the writer's state is flushed or finished.
    std::mem::forget(w);
    let partial = partial_path(&path);
    assert!(!path.exists());
    let take = Take::open(&partial).unwrap();
    assert!(!take.has_summary());
    let damage = take.damage().unwrap().clone();
    assert!(!damage.corrupt, "{damage:?}");
    assert!(
        damage.readable_frames > 0 && damage.readable_frames < 90,
        "{damage:?}"
    );
    assert_eq!(take.session(), &session());
    assert_rig_eq(take.rig(), &rig());
    let items: Vec<Result<Frame>> = take.frames().collect();
    let (last, frames) = items.split_last().unwrap();
    let readable = frames.len() as u64;
    assert_eq!(readable, damage.readable_frames);
    for (got, want) in frames.iter().zip(&src) {
        assert_eq!(got.as_ref().unwrap(), &expected(want, ColorEncoding::Rgb8));
    }
    match last {
        Err(CaptureError::Truncated {
            readable_frames, ..
        }) => assert_eq!(*readable_frames, readable),
        other => panic!("expected Truncated, got {other:?}"),
    }
    let report = inspect(&partial).unwrap();
    assert!(!report.summary_present);
    assert_eq!(report.truncated.unwrap().readable_frames, readable);
}

#[test]
fn dropped_writer_closes_the_partial_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("take.mcap");
    let src = source_frames(3, &[]);
    {
        let mut w =
            TakeWriter::create(&path, &WriterOptions::default(), &session(), &rig()).unwrap();
        for f in &src {
            w.write_frame(&expected(f, ColorEncoding::Rgb8)).unwrap();
        }
    }
    assert!(!path.exists());
    let take = Take::open(partial_path(&path)).unwrap();
    assert!(take.has_summary());
    assert_eq!(take.frames().count(), 9);
}

#[test]
fn official_summary_matches_what_was_written() {
    let dir = tempfile::tempdir().unwrap();
    for (i, options) in all_options().into_iter().enumerate() {
        let path = dir.path().join(format!("take{i}.mcap"));
        write_take(&path, &options, &source_frames(5, &[("cam1", 2)]));
        let bytes = std::fs::read(&path).unwrap();
        let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
        let stats = summary.stats.as_ref().unwrap();
        assert_eq!(summary.channels.len(), 7);
        assert_eq!(stats.channel_count, 7);
        assert_eq!(stats.attachment_count, 1);
        assert_eq!(stats.metadata_count, 1);
        assert_eq!(stats.message_count, 5 + 4 + 5 + 3 + 2);
        let by_topic: BTreeMap<&str, (&mcap::Channel<'_>, u64)> = summary
            .channels
            .values()
            .map(|c| {
                (
                    c.topic.as_str(),
                    (
                        c.as_ref(),
                        stats
                            .channel_message_counts
                            .get(&c.id)
                            .copied()
                            .unwrap_or(0),
                    ),
                )
            })
            .collect();
        let image = |s: &str| {
            if options.color_encoding == ColorEncoding::Png {
                compressed_image_topic(s)
            } else {
                image_topic(s)
            }
        };
        let image_schema = if options.color_encoding == ColorEncoding::Png {
            "foxglove.CompressedImage"
        } else {
            "foxglove.RawImage"
        };
        let expect = [
            (image("cam0"), image_schema, 5, "color"),
            (image("cam1"), image_schema, 4, "color"),
            (depth_topic("cam0_depth"), "foxglove.RawImage", 5, "depth"),
            (
                calibration_topic("cam0"),
                "foxglove.CameraCalibration",
                1,
                "calibration",
            ),
            (
                calibration_topic("cam1"),
                "foxglove.CameraCalibration",
                1,
                "calibration",
            ),
            (
                calibration_topic("cam0_depth"),
                "foxglove.CameraCalibration",
                1,
                "calibration",
            ),
            ("/tf".to_owned(), "foxglove.FrameTransform", 2, "tf"),
        ];
        for (topic, schema, count, kind) in expect {
            let (ch, n) = by_topic[topic.as_str()];
            let s = ch.schema.as_ref().unwrap();
            assert_eq!(s.name, schema, "{topic}");
            assert_eq!(s.encoding, "protobuf");
            assert!(!s.data.is_empty());
            assert_eq!(ch.message_encoding, "protobuf");
            assert_eq!(n, count, "{topic}");
            assert_eq!(ch.metadata[META_KIND], kind, "{topic}");
        }
        assert_eq!(
            by_topic[depth_topic("cam0_depth").as_str()].0.metadata[META_DEVICE_OF],
            "cam0"
        );
        assert_eq!(summary.metadata_indexes.len(), 1);
        assert_eq!(summary.metadata_indexes[0].name, SESSION_METADATA_NAME);
        assert_eq!(summary.attachment_indexes[0].name, "cabinet-017.yaml");
        assert!(summary.chunk_indexes.len() > 1);
        // Every message's timestamp field equals its log time, frame ids are stream names.
        for msg in mcap::MessageStream::new(&bytes).unwrap() {
            let msg = msg.unwrap();
            assert_eq!(msg.log_time, msg.publish_time);
            let schema = msg.channel.schema.as_ref().unwrap().name.as_str();
            let (stamp, frame_id) = match schema {
                "foxglove.RawImage" => {
                    let m: foxglove::messages::RawImage =
                        prost::Message::decode(&*msg.data).unwrap();
                    if m.encoding == "16UC1" {
                        assert_eq!(m.step, m.width * 2);
                    }
                    (m.timestamp.unwrap(), m.frame_id)
                }
                "foxglove.CompressedImage" => {
                    let m: foxglove::messages::CompressedImage =
                        prost::Message::decode(&*msg.data).unwrap();
                    assert_eq!(m.format, "png");
                    (m.timestamp.unwrap(), m.frame_id)
                }
                "foxglove.CameraCalibration" => {
                    let m: foxglove::messages::CameraCalibration =
                        prost::Message::decode(&*msg.data).unwrap();
                    assert_eq!(m.distortion_model, "plumb_bob");
                    assert_eq!(m.r, [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
                    assert_eq!(m.p.len(), 12);
                    assert_eq!(
                        msg.log_time,
                        T0 + 2_000_000,
                        "statics carry the first frame's time"
                    );
                    (m.timestamp.unwrap(), m.frame_id)
                }
                "foxglove.FrameTransform" => {
                    let m: foxglove::messages::FrameTransform =
                        prost::Message::decode(&*msg.data).unwrap();
                    assert_eq!(m.parent_frame_id, "cam0");
                    (m.timestamp.unwrap(), m.child_frame_id)
                }
                other => panic!("unexpected schema {other}"),
            };
            assert_eq!(stamp.total_nanos(), msg.log_time);
            assert_eq!(
                msg.channel.metadata.get(META_STREAM).map(String::as_str),
                Some(frame_id.as_str()).filter(|_| schema != "foxglove.FrameTransform")
            );
        }
    }
}

#[test]
fn tf_is_the_child_pose_in_the_reference() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("take.mcap");
    write_take(&path, &WriterOptions::default(), &source_frames(1, &[]));
    let bytes = std::fs::read(&path).unwrap();
    let rig = rig();
    for msg in mcap::MessageStream::new(&bytes).unwrap() {
        let msg = msg.unwrap();
        if msg.channel.topic != "/tf" {
            continue;
        }
        let m: foxglove::messages::FrameTransform = prost::Message::decode(&*msg.data).unwrap();
        let child = rig.camera(&m.child_frame_id).unwrap();
        // The child's origin expressed in cam0 is the translation.
        let origin_in_cam0 =
            child.camera_from_rig.inverse() * pokenet_geom::nalgebra::Point3::origin();
        let t = m.translation.unwrap();
        assert!(
            (origin_in_cam0 - pokenet_geom::nalgebra::Point3::new(t.x, t.y, t.z)).norm() < 1e-12
        );
    }
}

#[test]
fn take_without_frames_has_statics_at_time_zero() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("empty.mcap");
    let summary = TakeWriter::create(&path, &WriterOptions::default(), &session(), &rig())
        .unwrap()
        .finish()
        .unwrap();
    assert_eq!(summary.frames.values().sum::<u64>(), 0);
    assert!(summary.duration_s.abs() < f64::EPSILON);
    let take = Take::open(&path).unwrap();
    assert_rig_eq(take.rig(), &rig());
    assert_eq!(take.frames().count(), 0);
    let bytes = std::fs::read(&path).unwrap();
    for msg in mcap::MessageStream::new(&bytes).unwrap() {
        assert_eq!(msg.unwrap().log_time, 0);
    }
    let sets = take.frame_sets(&SyncOptions::default()).unwrap();
    assert_eq!(sets.report().sets, 0);
    assert_eq!(sets.count(), 0);
}

#[test]
fn writer_rejects_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("take.mcap");
    let mut w = TakeWriter::create(&path, &WriterOptions::default(), &session(), &rig()).unwrap();
    let rgb = vec![0u8; (W * H * 3) as usize];
    let err = w
        .write_color("cam9", 0, 0, ColorImageRef::rgb8(W, H, &rgb))
        .unwrap_err();
    assert!(matches!(err, CaptureError::UnknownStream { .. }), "{err}");
    let err = w
        .write_color("cam0", 0, 0, ColorImageRef::rgb8(W / 2, H * 2, &rgb[..]))
        .unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("cam0") && msg.contains("32x96") && msg.contains("64x48"),
        "{msg}"
    );
    let err = w
        .write_color("cam0", 0, 0, ColorImageRef::rgb8(W, H, &rgb[1..]))
        .unwrap_err();
    assert!(matches!(err, CaptureError::BadImage { .. }), "{err}");
    let err = w.write_depth("cam0", 0, 0, W, H, &[0; 4]).unwrap_err();
    assert!(matches!(err, CaptureError::WrongKind { .. }), "{err}");
    let err = w
        .write_depth("cam0_depth", 0, 0, DW, DH, &[0; 4])
        .unwrap_err();
    assert!(matches!(err, CaptureError::BadImage { .. }), "{err}");
    w.attach("a", "text/plain", b"x", 0).unwrap();
    assert!(w.attach("a", "text/plain", b"y", 0).is_err());
    w.finish().unwrap();

    let mut s = session();
    s.rig_id = "other".into();
    assert!(TakeWriter::create(&path, &WriterOptions::default(), &s, &rig()).is_err());
    let mut s = session();
    s.extra.insert("object_id".into(), "x".into());
    assert!(TakeWriter::create(&path, &WriterOptions::default(), &s, &rig()).is_err());
    let mut r = rig();
    r.cameras[2].name = "cam0".into();
    assert!(matches!(
        TakeWriter::create(&path, &WriterOptions::default(), &session(), &r),
        Err(CaptureError::InvalidRig(_))
    ));
    let err = TakeWriter::create(
        dir.path().join("missing-dir/take.mcap"),
        &WriterOptions::default(),
        &session(),
        &rig(),
    )
    .unwrap_err();
    assert!(err.to_string().contains("missing-dir"), "{err}");
}

fn take_bytes(options: &WriterOptions, n: u64) -> (tempfile::TempDir, Vec<u8>, Vec<Src>) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("full.mcap");
    let src = source_frames(n, &[]);
    write_take(&path, options, &src);
    let bytes = std::fs::read(&path).unwrap();
    (dir, bytes, src)
}

fn write_file(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, bytes).unwrap();
    path
}

#[test]
fn truncated_files_yield_complete_frames_then_truncated() {
    for compression in [
        ChunkCompression::None,
        ChunkCompression::Lz4,
        ChunkCompression::Zstd { level: 1 },
    ] {
        let options = WriterOptions {
            compression,
            chunk_size_bytes: 8 * 1024,
            color_encoding: ColorEncoding::Rgb8,
        };
        let (dir, bytes, src) = take_bytes(&options, 12);
        let total = src.len() as u64;
        let len = bytes.len();
        let mut cuts: Vec<usize> = (1..20).map(|k| len * k / 20).collect();
        cuts.extend([1, 7, 8, 9, 30, 200, len - 1, len - 8, len - 9, len - 40]);
        let mut last_count = 0;
        cuts.sort_unstable();
        for cut in cuts {
            let path = write_file(dir.path(), "cut.mcap", &bytes[..cut]);
            let report = inspect(&path);
            let take = match Take::open(&path) {
                Ok(t) => t,
                Err(e) => {
                    // Cut before the session metadata: nothing to read, but a clear error.
                    assert!(
                        matches!(e, CaptureError::Truncated { .. }),
                        "cut {cut}: {e}"
                    );
                    assert!(e.to_string().ends_with("cut.mcap"), "{e}");
                    continue;
                }
            };
            let items: Vec<Result<Frame>> = take.frames().collect();
            let (last, frames) = items.split_last().unwrap();
            let count = frames.len() as u64;
            for (got, want) in frames.iter().zip(&src) {
                assert_eq!(got.as_ref().unwrap(), &expected(want, ColorEncoding::Rgb8));
            }
            match last {
                Err(CaptureError::Truncated {
                    readable_frames, ..
                }) => assert_eq!(*readable_frames, count, "cut {cut}"),
                other => panic!("cut {cut} of {len}: expected Truncated, got {other:?}"),
            }
            assert!(count >= last_count, "cut {cut}");
            last_count = count;
            let report = report.unwrap();
            let t = report.truncated.expect("inspect reports the truncation");
            assert_eq!(t.readable_frames, count, "cut {cut}");
            assert!(!t.corrupt);
            if cut >= len - 40 {
                assert_eq!(count, total, "cut {cut} is in the summary section");
            }
            // Sync over a truncated file: every readable set, then the error.
            let sets: Vec<Result<FrameSet>> =
                take.frame_sets(&SyncOptions::default()).unwrap().collect();
            assert!(sets.last().unwrap().as_ref().unwrap_err().is_truncated());
        }
        assert_eq!(last_count, total);
    }
}

#[test]
fn a_middle_cut_keeps_some_frames() {
    let options = WriterOptions {
        compression: ChunkCompression::None,
        chunk_size_bytes: 8 * 1024,
        color_encoding: ColorEncoding::Mono8,
    };
    let (dir, bytes, src) = take_bytes(&options, 12);
    let path = write_file(dir.path(), "half.mcap", &bytes[..bytes.len() / 2]);
    let take = Take::open(&path).unwrap();
    let n = take.frames().filter(Result::is_ok).count();
    assert!(n > 3 && n < src.len() - 3, "{n}");
    assert_eq!(take.damage().unwrap().readable_frames, n as u64);
}

#[test]
fn corrupt_bytes_are_errors_never_panics() {
    let options = WriterOptions {
        compression: ChunkCompression::None,
        chunk_size_bytes: 8 * 1024,
        color_encoding: ColorEncoding::Rgb8,
    };
    let (dir, bytes, _) = take_bytes(&options, 6);
    // A flipped pixel in the middle: the chunk CRC catches it.
    let mut bad = bytes.clone();
    let mid = bytes.len() / 2;
    bad[mid] ^= 0x5A;
    let path = write_file(dir.path(), "bad.mcap", &bad);
    let take = Take::open(&path).unwrap();
    let items: Vec<Result<Frame>> = take.frames().collect();
    let err = items.last().unwrap().as_ref().unwrap_err();
    assert!(matches!(err, CaptureError::Corrupt { .. }), "{err}");
    assert!(err.to_string().ends_with("bad.mcap"), "{err}");
    assert_eq!(items.iter().filter(|i| i.is_err()).count(), 1);
    let report = inspect(&path).unwrap();
    assert!(report.truncated.unwrap().corrupt);

    // Any flipped byte anywhere, for every compression: an error somewhere, no panic.
    for compression in [
        ChunkCompression::Lz4,
        ChunkCompression::Zstd { level: 1 },
        ChunkCompression::None,
    ] {
        let options = WriterOptions {
            compression,
            chunk_size_bytes: 8 * 1024,
            color_encoding: ColorEncoding::Png,
        };
        let (dir, bytes, _) = take_bytes(&options, 3);
        let step = (bytes.len() / 150).max(1);
        for pos in (0..bytes.len()).step_by(step) {
            for flip in [0x01u8, 0xFF] {
                let mut bad = bytes.clone();
                bad[pos] ^= flip;
                let path = write_file(dir.path(), "flip.mcap", &bad);
                let _ = inspect(&path);
                let Ok(take) = Take::open(&path) else {
                    continue;
                };
                let errors = take.frames().filter(Result::is_err).count();
                assert_eq!(errors, 1, "byte {pos} ^ {flip:#x} went unnoticed");
                if let Ok(sets) = take.frame_sets(&SyncOptions::default()) {
                    let _ = sets.count();
                }
                let _ = take.attachment("cabinet-017.yaml");
            }
        }
    }
}

#[test]
fn not_an_mcap_and_empty_files_are_errors_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let empty = write_file(dir.path(), "empty.mcap", b"");
    let text = write_file(
        dir.path(),
        "notes.mcap",
        b"hello, this is not an mcap file\n",
    );
    let short = write_file(dir.path(), "short.mcap", b"\x89MC");
    for path in [&empty, &text, &short] {
        let name = path.file_name().unwrap().to_str().unwrap();
        for err in [Take::open(path).unwrap_err(), inspect(path).unwrap_err()] {
            assert!(err.to_string().ends_with(name), "{err}");
        }
    }
    assert!(matches!(
        Take::open(&empty),
        Err(CaptureError::Empty { .. })
    ));
    assert!(matches!(inspect(&text), Err(CaptureError::NotMcap { .. })));
    let missing = dir.path().join("missing.mcap");
    let err = Take::open(&missing).unwrap_err();
    assert!(matches!(err, CaptureError::Io { .. }) && err.to_string().ends_with("missing.mcap"));
}

#[test]
fn missing_session_metadata_names_key_and_file() {
    // An MCAP written by another tool, with the right topics but a session without `take`.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("other.mcap");
    let mut w = mcap::Writer::new(std::io::BufWriter::new(
        std::fs::File::create(&path).unwrap(),
    ))
    .unwrap();
    let mut map = session().to_map();
    map.remove("take");
    w.write_metadata(&mcap::records::Metadata {
        name: SESSION_METADATA_NAME.into(),
        metadata: map,
    })
    .unwrap();
    w.finish().unwrap();
    drop(w);
    let err = Take::open(&path).unwrap_err();
    match &err {
        CaptureError::MissingMetadata { key, .. } => assert_eq!(key, "take"),
        other => panic!("{other}"),
    }
    assert!(err.to_string().ends_with("other.mcap"), "{err}");
}

#[test]
fn frame_sets_pair_and_report_drops() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("take.mcap");
    let options = WriterOptions {
        compression: ChunkCompression::Lz4,
        chunk_size_bytes: 16 * 1024,
        color_encoding: ColorEncoding::Rgb8,
    };
    let src = source_frames(10, &[("cam1", 4), ("cam0", 7), ("cam0", 8)]);
    write_take(&path, &options, &src);
    let take = Take::open(&path).unwrap();

    let sets = take.frame_sets(&SyncOptions::default()).unwrap();
    let report = sets.report().clone();
    assert_eq!(report.reference, "cam0_depth");
    assert_eq!(report.reference_period_ns, Some(PERIOD_NS));
    assert_eq!(report.sets, 10);
    assert_eq!(report.complete_sets, 7);
    assert_eq!(report.sets_missing, 3);
    assert_eq!(report.streams["cam0"].dropped, 2);
    assert_eq!(report.streams["cam1"].dropped, 1);
    assert_eq!(report.streams["cam0_depth"].dropped, 0);
    assert_eq!(report.streams["cam0"].paired, 8);
    assert_eq!(report.streams["cam1"].frames, 9);
    let sets: Vec<FrameSet> = sets.collect::<Result<_>>().unwrap();
    assert_eq!(sets.len(), 10);
    for (i, set) in sets.iter().enumerate() {
        assert_eq!(set.index, i);
        let i = i as u64;
        assert_eq!(set.reference_timestamp_ns, T0 + i * PERIOD_NS);
        let mut missing = Vec::new();
        if i == 4 {
            missing.push("cam1".to_owned());
        }
        if i == 7 || i == 8 {
            missing.push("cam0".to_owned());
        }
        assert_eq!(set.missing, missing, "set {i}");
        for (name, frame) in &set.frames {
            assert_eq!(frame.stream, *name);
            assert_eq!(frame.sequence, 1000 + u32::try_from(i).unwrap());
        }
        assert_eq!(set.frames.len() + set.missing.len(), 3);
    }

    let complete: Vec<FrameSet> = take
        .frame_sets(&SyncOptions {
            reference: Some("cam1".into()),
            tolerance_ns: Some(10_000_000),
            require_complete: true,
        })
        .unwrap()
        .collect::<Result<_>>()
        .unwrap();
    assert_eq!(complete.len(), 7);
    assert!(
        complete
            .iter()
            .all(|s| s.missing.is_empty() && s.frames.len() == 3)
    );
    assert!(
        take.frame_sets(&SyncOptions {
            reference: Some("nope".into()),
            ..SyncOptions::default()
        })
        .is_err()
    );
}

#[test]
fn inspect_reports_streams_channels_and_metadata() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("take.mcap");
    let options = WriterOptions {
        compression: ChunkCompression::Zstd { level: 1 },
        chunk_size_bytes: 16 * 1024,
        color_encoding: ColorEncoding::Png,
    };
    write_take(&path, &options, &source_frames(10, &[("cam1", 4)]));
    let report = inspect(&path).unwrap();
    assert!(report.summary_present);
    assert!(report.truncated.is_none());
    assert_eq!(report.library, LIBRARY);
    assert_eq!(report.compression, ["zstd"]);
    assert_eq!(report.channels.len(), 7);
    assert_eq!(
        report.file_size_bytes,
        std::fs::metadata(&path).unwrap().len()
    );
    let cam1 = report.streams.iter().find(|s| s.name == "cam1").unwrap();
    assert_eq!(cam1.frames, 9);
    assert_eq!(cam1.dropped, 1);
    assert_eq!(cam1.encoding.as_deref(), Some("png"));
    assert_eq!((cam1.width, cam1.height), (Some(W), Some(H)));
    let depth = report
        .streams
        .iter()
        .find(|s| s.name == "cam0_depth")
        .unwrap();
    assert_eq!(depth.encoding.as_deref(), Some("16UC1"));
    assert!((depth.fps - 30.0).abs() < 0.01, "{}", depth.fps);
    assert!((depth.duration_s - 0.3).abs() < 1e-6);
    assert_eq!(report.metadata[SESSION_METADATA_NAME]["sim.seed"], "12345");
    assert_eq!(report.attachments[0].size_bytes, YAML.len() as u64);
    let tf = report.channels.iter().find(|c| c.topic == "/tf").unwrap();
    assert_eq!(tf.message_count, 2);
    assert_eq!(tf.first_log_time_ns, Some(T0 + 2_000_000));
    let json = serde_json::to_string(&report).unwrap();
    assert!(json.contains("\"cam0_depth\""));
    let text = report.to_string();
    assert!(
        text.contains("cam0_depth") && text.contains("foxglove.CompressedImage"),
        "{text}"
    );
    // Columns line up: every row of the stream table has its FRAMES column at the same place.
    let lines: Vec<&str> = text.lines().collect();
    let header = lines.iter().position(|l| l.contains("STREAM")).unwrap();
    let end = lines[header..].iter().position(|l| l.is_empty()).unwrap() + header;
    let width = lines[header].len();
    for l in &lines[header..end] {
        assert_eq!(l.len(), width, "{text}");
    }
}

#[test]
fn files_from_other_tools_are_read_by_topic_names() {
    use foxglove::Encode;
    use prost::Message as _;
    // No pokenet channel metadata; a bgr8 image with row padding; calibration without P.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("foreign.mcap");
    let mut w = mcap::WriteOptions::new()
        .compression(None)
        .create(std::io::BufWriter::new(
            std::fs::File::create(&path).unwrap(),
        ))
        .unwrap();
    let schema = |s: Option<foxglove::Schema>| {
        let s = s.unwrap();
        (s.name, s.encoding, s.data)
    };
    let (n, e, d) = schema(foxglove::messages::RawImage::get_schema());
    let raw = w.add_schema(&n, &e, &d).unwrap();
    let (n, e, d) = schema(foxglove::messages::CameraCalibration::get_schema());
    let cal = w.add_schema(&n, &e, &d).unwrap();
    let none = BTreeMap::new();
    let img = w
        .add_channel(raw, "/left/image", "protobuf", &none)
        .unwrap();
    let calib = w
        .add_channel(cal, "/left/calibration", "protobuf", &none)
        .unwrap();
    w.write_metadata(&mcap::records::Metadata {
        name: SESSION_METADATA_NAME.into(),
        metadata: {
            let mut s = session();
            s.rig_id = "foreign-rig".into();
            s.to_map()
        },
    })
    .unwrap();
    let k = foxglove::messages::CameraCalibration {
        timestamp: None,
        frame_id: "left".into(),
        width: 2,
        height: 2,
        distortion_model: "plumb_bob".into(),
        d: vec![0.1, 0.0, 0.0, 0.0],
        k: vec![2.0, 0.0, 0.5, 0.0, 2.0, 0.5, 0.0, 0.0, 1.0],
        r: vec![],
        p: vec![],
    };
    let header = |channel_id, t| mcap::records::MessageHeader {
        channel_id,
        sequence: 0,
        log_time: t,
        publish_time: t,
    };
    w.write_to_known_channel(&header(calib, 5), &k.encode_to_vec())
        .unwrap();
    let frame = foxglove::messages::RawImage {
        timestamp: None,
        frame_id: "left".into(),
        width: 2,
        height: 2,
        encoding: "bgr8".into(),
        step: 8,
        data: prost::bytes::Bytes::from_static(&[
            1, 2, 3, 4, 5, 6, 0, 0, 7, 8, 9, 10, 11, 12, 0, 0,
        ]),
    };
    w.write_to_known_channel(&header(img, 10), &frame.encode_to_vec())
        .unwrap();
    w.finish().unwrap();
    drop(w);

    let take = Take::open(&path).unwrap();
    assert_eq!(take.rig().id, "foreign-rig");
    assert_eq!(take.rig().cameras.len(), 1);
    let cam = &take.rig().cameras[0];
    assert_eq!(cam.name, "left");
    assert!((cam.intrinsics.distortion.k1 - 0.1).abs() < 1e-15);
    let frames: Vec<Frame> = take.frames().collect::<Result<_>>().unwrap();
    assert_eq!(frames.len(), 1);
    assert_eq!(frames[0].timestamp_ns, 10);
    assert_eq!(
        frames[0].image,
        FrameImage::Rgb8 {
            width: 2,
            height: 2,
            data: vec![3, 2, 1, 6, 5, 4, 9, 8, 7, 12, 11, 10]
        }
    );
}

#[test]
fn png_header_is_checked_before_decoding() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("take.mcap");
    let options = WriterOptions {
        compression: ChunkCompression::None,
        chunk_size_bytes: 1 << 20,
        color_encoding: ColorEncoding::Png,
    };
    write_take(&path, &options, &source_frames(1, &[]));
    let mut bytes = std::fs::read(&path).unwrap();
    // Make the first PNG announce a 100000-pixel-wide image (width is big-endian at +16).
    let sig = b"\x89PNG\r\n\x1a\n";
    let at = bytes.windows(8).position(|w| w == sig).unwrap();
    bytes[at + 17] = 0x01;
    bytes[at + 18] = 0x86;
    bytes[at + 19] = 0xA0;
    // Clear the CRC of the chunk holding it (0 = "not computed"), so the reader gets as far as
    // the PNG: chunk CRCs are checked before any record is read.
    zero_chunk_crc(&mut bytes, at);
    let bad = write_file(dir.path(), "bad.mcap", &bytes);
    let take = Take::open(&bad).unwrap();
    let err = take.frames().find_map(Result::err).unwrap();
    assert!(err.to_string().contains("100000x48 PNG"), "{err}");
}

/// Sets the uncompressed CRC of the chunk record that contains byte `offset` to 0.
fn zero_chunk_crc(bytes: &mut [u8], offset: usize) {
    let mut pos = 8; // after the magic
    while pos + 9 <= bytes.len() {
        let op = bytes[pos];
        let len = u64::from_le_bytes(bytes[pos + 1..pos + 9].try_into().unwrap()) as usize;
        let body = pos + 9;
        if op == 0x06 && (body..body + len).contains(&offset) {
            // Chunk body: start time u64, end time u64, uncompressed size u64, then the CRC u32.
            bytes[body + 24..body + 28].fill(0);
            return;
        }
        pos = body + len;
    }
    panic!("no chunk holds byte {offset}");
}

// Recovery of unfinished and damaged takes.

fn recover_into(dir: &Path, input: &Path) -> (RecoverReport, Vec<Frame>) {
    let out = dir.join("recovered.mcap");
    let report = recover(input, &out, &RecoverOptions::default()).unwrap();
    assert!(out.exists() && !partial_path(&out).exists());
    let take = Take::open(&out).unwrap();
    assert!(take.has_summary());
    let frames: Vec<Frame> = take.frames().map(Result::unwrap).collect();
    (report, frames)
}

#[test]
fn recovering_a_finished_take_loses_nothing() {
    let options = WriterOptions {
        compression: ChunkCompression::Lz4,
        chunk_size_bytes: 16 * 1024,
        color_encoding: ColorEncoding::Rgb8,
    };
    let (dir, bytes, src) = take_bytes(&options, 10);
    let path = write_file(dir.path(), "in.mcap", &bytes);
    let (report, frames) = recover_into(dir.path(), &path);
    assert!(report.input_complete, "{report:?}");
    assert_eq!(frames.len(), src.len());
    for (got, want) in frames.iter().zip(&src) {
        assert_eq!(got, &expected(want, ColorEncoding::Rgb8));
    }
    assert_eq!(report.chunks_skipped, 0);
    assert_eq!(report.attachments, 1);
    assert!(report.warnings.is_empty(), "{:?}", report.warnings);
    let take = Take::open(dir.path().join("recovered.mcap")).unwrap();
    assert_eq!(take.session(), &session());
    assert_rig_eq(take.rig(), &rig());
    assert!(take.metadata().contains_key(RECOVERY_METADATA_NAME));
    assert_eq!(take.attachment("cabinet-017.yaml").unwrap(), YAML);
}

#[test]
fn recovering_a_cut_take_keeps_every_complete_frame_and_salvages_the_cut_chunk() {
    for compression in [
        ChunkCompression::None,
        ChunkCompression::Lz4,
        ChunkCompression::Zstd { level: 1 },
    ] {
        // Chunks of several hundred KiB hold many frames (and several zstd blocks), so a cut
        // falls inside a chunk with complete frames before it.
        let options = WriterOptions {
            compression,
            chunk_size_bytes: 400 * 1024,
            color_encoding: ColorEncoding::Rgb8,
        };
        let (dir, bytes, src) = take_bytes(&options, 90);
        let len = bytes.len();
        let mut salvaged_any = false;
        for k in 1..12 {
            let cut = len * k / 12;
            let path = write_file(dir.path(), "cut.mcap", &bytes[..cut]);
            let Ok(take) = Take::open(&path) else {
                continue;
            };
            let readable = take.frames().filter(Result::is_ok).count();
            let (report, frames) = recover_into(dir.path(), &path);
            assert!(!report.input_complete);
            assert!(
                frames.len() >= readable,
                "{compression:?} cut {cut}: {} < {readable}",
                frames.len()
            );
            // What is recovered is a prefix of what was written, exactly.
            for (got, want) in frames.iter().zip(&src) {
                assert_eq!(got, &expected(want, ColorEncoding::Rgb8), "cut {cut}");
            }
            let per_stream: u64 = report.streams.iter().map(|s| s.frames).sum();
            assert_eq!(per_stream, frames.len() as u64);
            if report.salvaged_messages > 0 {
                salvaged_any = true;
                assert!(frames.len() > readable, "{report:?}");
            }
            assert!(report.warnings.is_empty(), "{:?}", report.warnings);
        }
        assert!(salvaged_any, "{compression:?}: no cut chunk was salvaged");
    }
}

#[test]
fn recovery_skips_a_chunk_whose_crc_fails_and_keeps_the_rest() {
    let options = WriterOptions {
        compression: ChunkCompression::None,
        chunk_size_bytes: 16 * 1024,
        color_encoding: ColorEncoding::Rgb8,
    };
    let (dir, mut bytes, src) = take_bytes(&options, 12);
    // A pixel byte in the middle of the file: its chunk's CRC fails.
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x55;
    let path = write_file(dir.path(), "bad.mcap", &bytes);
    let (report, frames) = recover_into(dir.path(), &path);
    assert_eq!(report.chunks_skipped, 1, "{report:?}");
    // One chunk's frames (a chunk holds a few periods) are lost, no more.
    assert!(
        frames.len() < src.len() && frames.len() + 8 >= src.len(),
        "{}",
        frames.len()
    );
    // Frames after the bad chunk are there.
    let last = frames.last().unwrap();
    assert_eq!(last, &expected(src.last().unwrap(), ColorEncoding::Rgb8));
    // Never a frame of the damaged chunk: every recovered frame is one that was written.
    for f in &frames {
        let want = src
            .iter()
            .find(|s| s.t == f.timestamp_ns && s.stream == f.stream)
            .unwrap();
        assert_eq!(f, &expected(want, ColorEncoding::Rgb8));
    }
    assert!(!report.warnings.is_empty());
}

#[test]
fn recovery_resynchronises_after_garbage() {
    let options = WriterOptions {
        compression: ChunkCompression::Zstd { level: 1 },
        chunk_size_bytes: 16 * 1024,
        color_encoding: ColorEncoding::Mono8,
    };
    let (dir, bytes, src) = take_bytes(&options, 12);
    // Overwrite a stretch in the middle with garbage (a torn write).
    let mut damaged = bytes.clone();
    let mid = damaged.len() / 2;
    for (i, b) in damaged[mid..mid + 3000].iter_mut().enumerate() {
        *b = u8::try_from(i % 251).unwrap() ^ 0xA7;
    }
    let path = write_file(dir.path(), "torn.mcap", &damaged);
    let (report, frames) = recover_into(dir.path(), &path);
    assert!(report.unusable_bytes >= 3000, "{report:?}");
    assert!(frames.len() > src.len() / 2, "{}", frames.len());
    assert_eq!(
        frames.last().unwrap(),
        &expected(src.last().unwrap(), ColorEncoding::Mono8)
    );
}

#[test]
fn recovery_refuses_what_is_not_a_take() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_file(dir.path(), "x.mcap", b"hello world, not an mcap");
    let e = recover(&path, dir.path().join("y.mcap"), &RecoverOptions::default()).unwrap_err();
    assert!(e.to_string().ends_with("x.mcap"), "{e}");
    let path = write_file(dir.path(), "z.mcap", mcap::MAGIC);
    let e = recover(&path, &path, &RecoverOptions::default()).unwrap_err();
    assert!(e.to_string().contains("z.mcap"), "{e}");
    assert!(!dir.path().join("y.mcap").exists());
}

// Recording from (synthetic) cameras.

fn open_cameras(specs: &[&str]) -> Vec<Camera> {
    specs
        .iter()
        .map(|s| Camera::open(&s.parse().unwrap()).unwrap())
        .collect()
}

fn record_for(
    dir: &Path,
    specs: &[&str],
    options: &RecordOptions,
    object: Option<&ObjectDescription>,
) -> (RecordReport, Take) {
    let cameras = open_cameras(specs);
    let infos: Vec<CameraInfo> = cameras.iter().map(|c| c.info().clone()).collect();
    let (rig, streams) = nominal_rig(&infos).unwrap();
    let mut session = SessionMetadata::new("obj", "cabinet", "alex", 1, NOMINAL_RIG_ID);
    session
        .extra
        .insert(META_CALIBRATED.to_owned(), "false".to_owned());
    let path = dir.join("take.mcap");
    let writer = TakeWriter::create(&path, &WriterOptions::default(), &session, &rig).unwrap();
    let cams = cameras
        .into_iter()
        .zip(streams)
        .map(|(camera, s)| RecordCamera {
            camera,
            color_stream: s.color,
            depth_stream: s.depth,
        })
        .collect();
    let rec = Recorder::start(writer, cams, options, object, None).unwrap();
    while !rec.is_done() {
        std::thread::sleep(std::time::Duration::from_millis(20));
        let _ = rec.status();
    }
    let report = rec.finish().unwrap();
    assert_eq!(report.written.path, path);
    let take = Take::open(&path).unwrap();
    (report, take)
}

fn headers(take: &Take, stream: &str) -> Vec<(u64, u32)> {
    take.frames()
        .map(Result::unwrap)
        .filter(|f| f.stream == stream)
        .map(|f| (f.timestamp_ns, f.sequence))
        .collect()
}

fn seconds(s: f64) -> Option<std::time::Duration> {
    Some(std::time::Duration::from_secs_f64(s))
}

#[test]
fn paced_cameras_deliver_at_their_rate() {
    let dir = tempfile::tempdir().unwrap();
    let options = RecordOptions {
        max_duration: seconds(1.0),
        ..RecordOptions::default()
    };
    let (report, take) = record_for(
        dir.path(),
        &["synthetic:64x48?fps=30", "synthetic:32x24?depth&fps=15"],
        &options,
        None,
    );
    let names: Vec<&str> = take.streams().iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, ["cam0", "cam1_depth"]);
    assert_eq!(take.session().extra[META_CALIBRATED], "false");
    for (stream, fps) in [("cam0", 30.0), ("cam1_depth", 15.0)] {
        let h = headers(&take, stream);
        #[allow(clippy::cast_precision_loss)]
        let n = h.len() as f64;
        assert!(
            (n - fps).abs() <= 3.0,
            "{stream}: {n} frames in 1 s at {fps} fps"
        );
        for w in h.windows(2) {
            assert!(w[1].0 > w[0].0, "{stream}: timestamps increase");
            assert_eq!(w[1].1, w[0].1 + 1, "{stream}: no sequence gap");
        }
        let r = report.streams.iter().find(|s| s.name == stream).unwrap();
        assert_eq!(r.dropped_queue + r.dropped_source, 0, "{r:?}");
        assert_eq!(r.frames, h.len() as u64);
        assert!((r.fps - fps).abs() < 0.5, "{r:?}");
    }
    assert!(report.flushes >= 1);
    assert!(report.writer_cpu_s.is_some());
}

#[test]
fn a_stalled_camera_loses_frames_and_the_other_does_not() {
    let dir = tempfile::tempdir().unwrap();
    let options = RecordOptions {
        max_duration: seconds(1.4),
        ..RecordOptions::default()
    };
    let (report, take) = record_for(
        dir.path(),
        &[
            "synthetic:64x48?fps=30&stall_after=10&stall_ms=500",
            "synthetic:64x48?fps=30",
        ],
        &options,
        None,
    );
    let stalled = &report.streams[0];
    // 500 ms at 30 fps, less the 4 frames of slack: about 11 frames lost, shown as a gap in
    // the sequence.
    assert!((8..=15).contains(&stalled.dropped_source), "{stalled:?}");
    let h = headers(&take, "cam0");
    let gaps: u64 = count_dropped(&h);
    assert_eq!(gaps, stalled.dropped_source);
    let steady = headers(&take, "cam1");
    assert_eq!(count_dropped(&steady), 0);
    assert!(steady.len() >= 38, "{}", steady.len());
    // The steady camera kept delivering through the stall: no gap over 2 periods.
    for w in steady.windows(2) {
        assert!(w[1].0 - w[0].0 < 2 * PERIOD_NS, "gap {:?}", w);
    }
}

#[test]
fn a_failing_camera_leaves_a_finished_take() {
    let dir = tempfile::tempdir().unwrap();
    let options = RecordOptions {
        max_duration: seconds(0.8),
        ..RecordOptions::default()
    };
    let (report, take) = record_for(
        dir.path(),
        &["synthetic:64x48", "synthetic:64x48?fail_after=5"],
        &options,
        None,
    );
    assert_eq!(report.camera_failures, 1);
    match &report.streams[1].state {
        CameraState::Failed(reason) => assert!(reason.contains("fail_after=5"), "{reason}"),
        other => panic!("{other:?}"),
    }
    assert_eq!(report.streams[1].frames, 5);
    assert!(report.streams[0].frames >= 20, "{:?}", report.streams[0]);
    assert_eq!(report.streams[0].state, CameraState::Stopped);
    assert_eq!(take.stream("cam1").unwrap().frame_count, 5);
}

#[test]
fn a_slow_writer_drops_the_newest_frames_or_makes_cameras_wait() {
    let dir = tempfile::tempdir().unwrap();
    let slow = RecordOptions {
        max_duration: seconds(1.0),
        queue_frames: 2,
        writer_delay: std::time::Duration::from_millis(40),
        ..RecordOptions::default()
    };
    let (report, take) = record_for(
        dir.path(),
        &["synthetic:64x48", "synthetic:64x48"],
        &slow,
        None,
    );
    for s in &report.streams {
        assert!(s.dropped_queue >= 5, "{s:?}");
        assert_eq!(s.dropped_source, 0);
        // Dropped frames are sequence gaps in the take (but for drops after the last frame
        // written, which no later frame shows).
        let gaps = count_dropped(&headers(&take, &s.name));
        assert!(
            gaps <= s.dropped_queue && gaps + 3 >= s.dropped_queue,
            "{gaps} {s:?}"
        );
    }
    let blocking = RecordOptions {
        max_duration: seconds(0.5),
        overflow: Overflow::Block,
        pace: false,
        queue_frames: 2,
        writer_delay: std::time::Duration::from_millis(5),
        ..RecordOptions::default()
    };
    let (report, take) = record_for(dir.path(), &["synthetic:64x48"], &blocking, None);
    assert_eq!(report.streams[0].dropped_queue, 0);
    assert_eq!(count_dropped(&headers(&take, "cam0")), 0);
    assert!(report.streams[0].frames > 20, "{:?}", report.streams[0]);
}

#[test]
fn markers_are_reported_per_link() {
    use opencv::core::{Mat, MatTraitConst, Rect, Scalar};
    let dir = tempfile::tempdir().unwrap();
    let frames = dir.path().join("frames");
    std::fs::create_dir(&frames).unwrap();
    let dict = opencv::aruco::get_predefined_dictionary_i32(0).unwrap();
    let mut marker = Mat::default();
    opencv::aruco::draw_marker(&dict, 7, 200, &mut marker, 1).unwrap();
    let mut canvas =
        Mat::new_rows_cols_with_default(480, 640, opencv::core::CV_8UC1, Scalar::all(255.0))
            .unwrap();
    let mut roi = Mat::roi_mut(&mut canvas, Rect::new(200, 140, 200, 200)).unwrap();
    marker.copy_to(&mut roi).unwrap();
    for i in 0..20 {
        let p = frames.join(format!("f{i:03}.png"));
        opencv::imgcodecs::imwrite(p.to_str().unwrap(), &canvas, &opencv::core::Vector::new())
            .unwrap();
    }
    let object = ObjectDescription::from_yaml_str(
        "format_version: 1\nobject_id: obj\ncategory: cabinet\ninstance: alex\n\
         dictionary: DICT_4X4_50\nlinks:\n- name: base\n  markers:\n  - id: 3\n    side_m: 0.05\n\
         - name: door\n  markers:\n  - id: 7\n    side_m: 0.05\n",
    )
    .unwrap();
    let spec = format!("images:{}?fps=20", frames.display());
    let (report, take) = record_for(
        dir.path(),
        &[spec.as_str()],
        &RecordOptions::default(),
        Some(&object),
    );
    let s = &report.streams[0];
    assert_eq!(s.frames, 20);
    assert_eq!(s.state, CameraState::Ended);
    assert!(s.detections >= 3, "{s:?}");
    let seen: BTreeMap<_, _> = s.link_sightings.iter().cloned().collect();
    assert_eq!(seen["base"], 0);
    assert_eq!(seen["door"], s.detections);
    assert_eq!(take.stream("cam0").unwrap().width, 640);
}

#[test]
fn a_camera_stuck_in_a_grab_is_given_up_when_stopping() {
    let dir = tempfile::tempdir().unwrap();
    let options = RecordOptions {
        max_duration: seconds(0.5),
        stop_grace: std::time::Duration::from_millis(300),
        ..RecordOptions::default()
    };
    let t = std::time::Instant::now();
    // The second camera stops returning after 3 frames (for a minute).
    let (report, take) = record_for(
        dir.path(),
        &[
            "synthetic:64x48",
            "synthetic:64x48?stall_after=3&stall_ms=60000",
        ],
        &options,
        None,
    );
    assert!(
        t.elapsed() < std::time::Duration::from_secs(5),
        "{:?}",
        t.elapsed()
    );
    assert_eq!(report.streams[1].state, CameraState::Abandoned);
    assert_eq!(report.streams[1].frames, 3);
    assert!(report.streams[0].frames >= 12, "{:?}", report.streams[0]);
    assert!(take.has_summary());
}

#[test]
fn a_frame_set_read_through_the_chunk_index_is_the_streamed_set() {
    for compression in [
        ChunkCompression::None,
        ChunkCompression::Lz4,
        ChunkCompression::Zstd { level: 1 },
    ] {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("take.mcap");
        let options = WriterOptions {
            compression,
            chunk_size_bytes: 16 * 1024,
            color_encoding: ColorEncoding::Rgb8,
        };
        let src = source_frames(10, &[("cam1", 4), ("cam0", 7), ("cam0", 8)]);
        write_take(&path, &options, &src);
        let take = Take::open(&path).unwrap();
        assert!(take.has_summary());
        for sync in [
            SyncOptions::default(),
            SyncOptions {
                reference: Some("cam1".into()),
                tolerance_ns: Some(10_000_000),
                require_complete: true,
            },
        ] {
            // Every set, incomplete ones too.
            let streamed: Vec<FrameSet> = take
                .frame_sets(&SyncOptions {
                    require_complete: false,
                    ..sync.clone()
                })
                .unwrap()
                .collect::<Result<_>>()
                .unwrap();
            assert!(streamed.iter().any(|s| !s.missing.is_empty()));
            for want in &streamed {
                let got = take.frame_set(&sync, want.index).unwrap();
                assert_eq!(&got, want, "{compression:?}, set {}", want.index);
            }
            let err = take.frame_set(&sync, streamed.len()).unwrap_err();
            assert!(err.to_string().contains("take.mcap"), "{err}");
            let count = streamed.len();
            assert!(
                err.to_string()
                    .contains(&format!("no frame set {count}, the take has {count}")),
                "{err}"
            );
        }
        // The headers were scanned once, for the first plan; the plans after it reuse them.
        assert_eq!(
            take.frame_headers.get().unwrap(),
            &take.frame_headers().unwrap()
        );
    }
}

#[test]
fn a_frame_set_of_a_take_without_summary_is_streamed_up_to_it() {
    let options = WriterOptions {
        compression: ChunkCompression::Zstd { level: 1 },
        chunk_size_bytes: 8 * 1024,
        color_encoding: ColorEncoding::Mono8,
    };
    let (dir, bytes, _) = take_bytes(&options, 12);
    let full = write_file(dir.path(), "full.mcap", &bytes);
    let cut = write_file(dir.path(), "cut.mcap", &bytes[..bytes.len() * 3 / 4]);
    let take = Take::open(&cut).unwrap();
    assert!(!take.has_summary());
    let whole: Vec<FrameSet> = Take::open(&full)
        .unwrap()
        .frame_sets(&SyncOptions::default())
        .unwrap()
        .collect::<Result<_>>()
        .unwrap();
    let readable = take
        .frame_sets(&SyncOptions::default())
        .unwrap()
        .filter(Result::is_ok)
        .count();
    assert!(readable > 2, "{readable}");
    for want in &whole[..readable] {
        let got = take.frame_set(&SyncOptions::default(), want.index).unwrap();
        assert_eq!(&got, want, "set {}", want.index);
    }
}

#[test]
fn a_frame_set_read_through_the_chunk_index_is_checked_against_the_chunk_crc() {
    let options = WriterOptions {
        compression: ChunkCompression::None,
        chunk_size_bytes: 8 * 1024,
        color_encoding: ColorEncoding::Rgb8,
    };
    let (dir, bytes, _) = take_bytes(&options, 6);
    let path = write_file(dir.path(), "take.mcap", &bytes);
    let take = Take::open(&path).unwrap();
    let sets: Vec<FrameSet> = take
        .frame_sets(&SyncOptions::default())
        .unwrap()
        .collect::<Result<_>>()
        .unwrap();
    // A pixel flipped after the take was opened and planned: the chunk that holds it no
    // longer matches its CRC, so no set with a frame of it is returned.
    let mut bad = bytes.clone();
    bad[bytes.len() / 2] ^= 0x5A;
    std::fs::write(&path, &bad).unwrap();
    let mut corrupt = 0;
    for want in &sets {
        match take.frame_set(&SyncOptions::default(), want.index) {
            Ok(got) => assert_eq!(&got, want, "set {}", want.index),
            Err(e) => {
                assert!(matches!(e, CaptureError::Corrupt { .. }), "{e}");
                assert!(e.to_string().ends_with("take.mcap"), "{e}");
                corrupt += 1;
            }
        }
    }
    assert!(
        corrupt >= 1 && corrupt < sets.len(),
        "{corrupt} of {}",
        sets.len()
    );
}
