//! The ground-truth sidecar of a virtual take (`TAKE.truth.json`): everything the renderer knew.
//!
//! Schema `pokenet.sim.truth`, version [`TRUTH_VERSION`]. All poses are typed transforms
//! serialised as `{"translation_m": [x, y, z], "rotation_xyzw": [x, y, z, w]}`; the world frame
//! has z up and the floor at z = 0. Joint axes and anchors are given in the parent link's frame
//! at rest and in the world at rest; per-sample link poses give them at any time.

use std::path::Path;

use pokenet_geom::frame::{Link, Marker, Rig as RigFrame, World};
use pokenet_geom::{Rig, Transform};
use serde::{Deserialize, Serialize};

use crate::SimError;
use crate::motion::Profile;
use crate::object::{Category, JointKind, Support};

/// Schema name of the sidecar.
pub const TRUTH_SCHEMA: &str = "pokenet.sim.truth";
/// Schema version this build writes and reads.
pub const TRUTH_VERSION: u32 = 1;

/// The whole sidecar.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GroundTruth {
    /// Always [`TRUTH_SCHEMA`].
    pub schema: String,
    /// [`TRUTH_VERSION`].
    pub version: u32,
    /// The program that wrote it.
    pub software: String,
    /// The file name of the recording it belongs to.
    pub recording: String,
    /// The simulation settings, as given (replaying them gives the same take).
    pub config: serde_json::Value,
    /// The true calibration of the rig.
    pub rig: Rig,
    /// Camera 0 (the rig frame) in the world.
    pub world_from_rig: Transform<World, RigFrame>,
    /// The articulated object (absent for board takes).
    pub object: Option<ObjectTruth>,
    /// The calibration board (board takes only).
    pub board: Option<BoardTruth>,
    /// What every stream wrote and dropped.
    pub streams: Vec<StreamTruth>,
    /// The scene state at every capture instant, sorted by time.
    pub samples: Vec<Sample>,
}

/// The object.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectTruth {
    /// Category.
    pub category: Category,
    /// Object id (category and instance).
    pub object_id: String,
    /// Instance id.
    pub instance: String,
    /// Overall size `(width, depth, height)`, metres.
    pub size_m: [f64; 3],
    /// What it stands on.
    pub support: Support,
    /// Base frame in the world.
    pub world_from_base: Transform<World, Link>,
    /// ArUco dictionary of its markers.
    pub dictionary: String,
    /// Link names; index 0 is the base.
    pub links: Vec<String>,
    /// Joints, parents first.
    pub joints: Vec<JointTruth>,
    /// Markers.
    pub markers: Vec<MarkerTruth>,
    /// Every operation in time order.
    pub operations: Vec<OperationTruth>,
    /// Joint indices in the order they were first operated.
    pub first_operation_order: Vec<usize>,
}

/// One joint.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointTruth {
    /// Name.
    pub name: String,
    /// Revolute or prismatic.
    pub kind: JointKind,
    /// Parent link index.
    pub parent_link: usize,
    /// Child link index.
    pub child_link: usize,
    /// Unit axis, parent frame at rest; positive states open.
    pub axis_in_parent: [f64; 3],
    /// A point on the axis (revolute) or the handle (prismatic), parent frame at rest.
    pub anchor_in_parent: [f64; 3],
    /// Unit axis in the world with every joint closed.
    pub axis_in_world: [f64; 3],
    /// The anchor in the world with every joint closed.
    pub anchor_in_world: [f64; 3],
    /// Mechanical lower limit (closed = 0).
    pub lower: f64,
    /// Mechanical upper limit.
    pub upper: f64,
    /// State range actually reached in this take `[min, max]`.
    pub observed_range: [f64; 2],
    /// Joint that must be open before this one moves, and how far (fraction of its range).
    pub requires: Option<(usize, f64)>,
}

/// One marker.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MarkerTruth {
    /// Id in the dictionary.
    pub id: u32,
    /// Link index.
    pub link: usize,
    /// Side of the black border, metres.
    pub side_m: f64,
    /// The marker frame (OpenCV's marker convention) in its link's frame at rest.
    pub link_from_marker: Transform<Link, Marker>,
}

/// One operation.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OperationTruth {
    /// Joint index.
    pub joint: usize,
    /// Start (capture clock, ns).
    pub start_ns: u64,
    /// End.
    pub end_ns: u64,
    /// State at the start.
    pub from: f64,
    /// State at the end.
    pub to: f64,
    /// Speed profile.
    pub profile: Profile,
}

/// A calibration board of a board take.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoardTruth {
    /// The board description (as in `board.yaml`).
    pub board: pokenet_calibration::Board,
}

/// One stream of the recording.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StreamTruth {
    /// Stream name.
    pub name: String,
    /// Timestamps of the frames written.
    pub timestamps_ns: Vec<u64>,
    /// Device frame counters of the frames dropped.
    pub dropped_sequences: Vec<u32>,
}

/// The scene at one capture instant.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sample {
    /// Capture time (ns).
    pub time_ns: u64,
    /// Joint states (object takes).
    pub joint_states: Vec<f64>,
    /// `world_from_link` of every link (object takes).
    pub world_from_link: Vec<Transform<World, Link>>,
    /// `world_from_marker` of every marker, in `object.markers` order (object takes).
    pub world_from_marker: Vec<Transform<World, Marker>>,
    /// Whether the hand is in the scene.
    pub hand_present: bool,
    /// The board (board takes).
    pub world_from_board: Option<Transform<World, pokenet_geom::frame::Board>>,
}

impl GroundTruth {
    /// Writes the sidecar atomically (temporary file, then rename).
    pub fn save(&self, path: &Path) -> Result<(), SimError> {
        let io = |source| SimError::Io {
            action: "writing",
            path: path.to_owned(),
            source,
        };
        let dir = path
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or_else(|| Path::new("."));
        let mut tmp = tempfile::NamedTempFile::new_in(dir).map_err(io)?;
        serde_json::to_writer(std::io::BufWriter::new(&mut tmp), self).map_err(|e| {
            SimError::Truth {
                path: path.to_owned(),
                reason: e.to_string(),
            }
        })?;
        tmp.persist(path).map_err(|e| io(e.error))?;
        Ok(())
    }

    /// Reads and checks a sidecar.
    pub fn load(path: &Path) -> Result<Self, SimError> {
        let file = std::fs::File::open(path).map_err(|source| SimError::Io {
            action: "reading",
            path: path.to_owned(),
            source,
        })?;
        let truth: Self = serde_json::from_reader(std::io::BufReader::new(file)).map_err(|e| {
            SimError::Truth {
                path: path.to_owned(),
                reason: e.to_string(),
            }
        })?;
        if truth.schema != TRUTH_SCHEMA || truth.version != TRUTH_VERSION {
            return Err(SimError::Truth {
                path: path.to_owned(),
                reason: format!(
                    "schema {:?} version {} is not {TRUTH_SCHEMA:?} version {TRUTH_VERSION}",
                    truth.schema, truth.version
                ),
            });
        }
        Ok(truth)
    }

    /// The sample nearest in time to `time_ns`.
    #[must_use]
    pub fn sample_at(&self, time_ns: u64) -> Option<&Sample> {
        let i = self.samples.partition_point(|s| s.time_ns < time_ns);
        let after = self.samples.get(i);
        let before = i.checked_sub(1).and_then(|j| self.samples.get(j));
        match (before, after) {
            (Some(b), Some(a)) => Some(if time_ns - b.time_ns <= a.time_ns - time_ns {
                b
            } else {
                a
            }),
            (b, a) => b.or(a),
        }
    }
}
