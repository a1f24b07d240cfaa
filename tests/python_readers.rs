//! Recordings open outside our code: the official MCAP Python reader, decoding every message with
//! the protobuf schemas embedded in the file as Foxglove does, sees the same channels, frames,
//! calibration and transforms that our reader sees.
//!
//! Needs `python3` with `tests/python/requirements.txt` installed (the install script does it).

use std::path::Path;
use std::process::Command;

use pokenet_capture::Take;

fn python_summary(take: &Path) -> serde_json::Value {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/read_take.py");
    let out = Command::new("python3")
        .arg(&script)
        .arg(take)
        .output()
        .expect("python3 runs (install it with scripts/install-system-deps.sh)");
    assert!(
        out.status.success(),
        "the official MCAP reader failed on {}:\n{}\n(install the Python packages with \
         `pip install -r tests/python/requirements.txt`)",
        take.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("the script prints JSON")
}

fn simulate(dir: &Path, extra: &[&str]) -> std::path::PathBuf {
    let path = dir.join("take.mcap");
    let status = Command::new(env!("CARGO_BIN_EXE_pokenet"))
        .args([
            "sim",
            "--category",
            "microwave",
            "--seed",
            "3",
            "--duration",
            "0.4",
        ])
        .args([
            "--color-size",
            "320x180",
            "--depth-size",
            "212x120",
            "--out",
        ])
        .arg(&path)
        .args(extra)
        .output()
        .unwrap();
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
    path
}

#[test]
fn the_official_python_reader_decodes_every_message_as_we_wrote_it() {
    for extra in [
        &[][..],
        &["--color-encoding", "png", "--compression", "lz4"][..],
    ] {
        let dir = tempfile::tempdir().unwrap();
        let path = simulate(dir.path(), extra);
        let py = python_summary(&path);
        let take = Take::open(&path).unwrap();
        let ours = pokenet_capture::inspect(&path).unwrap();

        // Same channels, schemas and message counts, in time order.
        let channels = py["channels"].as_object().unwrap();
        assert_eq!(channels.len(), ours.channels.len(), "{extra:?}");
        for c in &ours.channels {
            let theirs = &channels[&c.topic];
            assert_eq!(theirs["schema"], c.schema_name.as_str(), "{}", c.topic);
            assert_eq!(
                theirs["count"].as_u64().unwrap(),
                c.message_count,
                "{}",
                c.topic
            );
            assert_eq!(theirs["sorted"], true, "{}", c.topic);
        }
        assert_eq!(
            py["statistics"]["message_count"].as_u64().unwrap(),
            ours.channels.iter().map(|c| c.message_count).sum::<u64>()
        );

        // Raw images have our sizes and encodings.
        for s in &ours.streams {
            if let Some(size) = py["image_sizes"].get(&s.topic) {
                assert_eq!(
                    size[0].as_u64().unwrap(),
                    u64::from(s.width.unwrap()),
                    "{}",
                    s.name
                );
                assert_eq!(
                    size[1].as_u64().unwrap(),
                    u64::from(s.height.unwrap()),
                    "{}",
                    s.name
                );
                assert_eq!(size[2], s.encoding.as_deref().unwrap(), "{}", s.name);
            }
        }

        // Calibration: K and D exactly as the rig says.
        for cam in &take.rig().cameras {
            let theirs = &py["calibration"][&cam.name];
            let k: Vec<f64> = theirs["K"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            let ours_k: Vec<f64> = cam
                .intrinsics
                .k_matrix()
                .transpose()
                .iter()
                .copied()
                .collect();
            assert_eq!(k, ours_k, "{}", cam.name);
            let d: Vec<f64> = theirs["D"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            assert_eq!(
                d,
                cam.intrinsics.distortion.to_array().to_vec(),
                "{}",
                cam.name
            );
            assert_eq!(theirs["model"], "plumb_bob");
        }

        // Transforms: parent cam0, child camN, the child's pose in the parent.
        let transforms = py["transforms"].as_array().unwrap();
        assert_eq!(transforms.len(), take.rig().cameras.len() - 1);
        for t in transforms {
            assert_eq!(t["parent"], "cam0");
            let cam = take.rig().camera(t["child"].as_str().unwrap()).unwrap();
            let cam0_from_cam = cam.camera_from_rig.inverse();
            let tr: Vec<f64> = t["translation"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            let expected = cam0_from_cam.translation_m();
            for i in 0..3 {
                assert!((tr[i] - expected[i]).abs() < 1e-12, "{}", cam.name);
            }
        }

        // Session metadata and the attached object description.
        assert_eq!(py["metadata"]["pokenet.session"]["category"], "microwave");
        assert_eq!(
            py["metadata"]["pokenet.session"]["object_id"],
            take.session().object_id.as_str()
        );
        let attachments = py["attachments"].as_array().unwrap();
        assert_eq!(attachments.len(), 1);
        assert!(attachments[0].as_str().unwrap().ends_with(".object.yaml"));
    }
}
