//! A whole virtual take: settings, the capture loop (render, sensor models, timestamps, dropped
//! frames) and the files it writes: the recording, its ground truth and the object description.

use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use nalgebra::{Point3, UnitQuaternion, Vector3};
use pokenet_calibration::{ArucoDictionary, Board, BoardKind};
use pokenet_capture::{
    ColorImageRef, LinkMarkers, MarkerSpec, OBJECT_FORMAT_VERSION, ObjectDescription,
    SessionMetadata, TakeWriter, WriteSummary, WriterOptions,
};
use pokenet_geom::{StreamKind, Transform};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::board::{BoardMotion, BoardMotionConfig};
use crate::categories;
use crate::markers::{MarkerConfig, PlacementCamera, place_markers, sticker_meshes};
use crate::motion::{MotionConfig, MotionScript};
use crate::object::{ArticulatedObject, Category, Support};
use crate::render::{CameraRenderer, Lighting, RenderOptions, RenderedView, SceneItem};
use crate::rig::{RigConfig, SimRig};

/// Bounding radius a shared rig is sized for (`SimConfig::rig_seed`), metres.
const SHARED_RIG_RADIUS_M: f64 = 0.6;
use crate::scene::{Environment, HandModel, SceneModel};
use crate::sensor::{
    ColorSensorConfig, ColorTakeSettings, DepthSensorConfig, color_image, depth_image,
};
use crate::truth::{
    BoardTruth, GroundTruth, JointTruth, MarkerTruth, ObjectTruth, OperationTruth, Sample,
    StreamTruth, TRUTH_SCHEMA, TRUTH_VERSION,
};
use crate::{SimError, rig};

/// What the cameras film.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum Subject {
    /// A person operating an articulated object.
    Object {
        /// Category.
        category: Category,
        /// Seed of the object instance (sizes, colours, markers); defaults to the take seed, so
        /// several takes of one object share it.
        object_seed: Option<u64>,
    },
    /// A calibration board waved in front of the cameras.
    Board {
        /// The board.
        board: Board,
    },
}

/// Timing and file settings of the virtual capture.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CaptureConfig {
    /// Frames per second of every stream.
    pub fps: f64,
    /// Capture clock at the start of the take (ns since the Unix epoch).
    pub start_time_ns: u64,
    /// Range of camera 1's clock offset from camera 0 (the cameras are not synchronised), ms.
    pub camera1_offset_ms: [f64; 2],
    /// Timestamp jitter (1σ), ms.
    pub jitter_ms: f64,
    /// Chance that a stream drops a frame.
    pub drop_probability: f64,
    /// Supersampling per side on printed patterns.
    pub supersample: u32,
    /// How the recording is written.
    pub writer: WriterOptions,
    /// Cut the take after this many seconds (0 = no limit).
    pub max_duration_s: f64,
}

impl Default for CaptureConfig {
    fn default() -> Self {
        Self {
            fps: 30.0,
            start_time_ns: 1_767_225_600_000_000_000,
            camera1_offset_ms: [0.0, 16.0],
            jitter_ms: 0.3,
            drop_probability: 0.003,
            supersample: 3,
            writer: WriterOptions::default(),
            max_duration_s: 0.0,
        }
    }
}

/// Lighting ranges per take.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LightingConfig {
    /// Key light strength range.
    pub key: [f32; 2],
    /// Ambient light range.
    pub ambient: [f32; 2],
    /// Frame-to-frame brightness flicker (1σ, relative).
    pub flicker: f32,
}

impl Default for LightingConfig {
    fn default() -> Self {
        Self {
            key: [0.45, 0.9],
            ambient: [0.25, 0.45],
            flicker: 0.01,
        }
    }
}

/// Everything that defines a virtual take. The same settings give the same files.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimConfig {
    /// Seed of the take: rig, room, demonstration, noise.
    pub seed: u64,
    /// Take number (session metadata).
    pub take: u32,
    /// Operator name (session metadata).
    #[serde(default = "default_operator")]
    pub operator: String,
    /// What is filmed.
    pub subject: Subject,
    /// Seed of the rig placement and lens; defaults to the object's seed (the takes of one
    /// object share its rig, and its markers are placed where that rig sees them). Given
    /// explicitly, the rig is a *shared* rig, as in a lab where one rig films a board and then
    /// many objects: its geometry (the cameras relative to each other, the lenses) depends on
    /// this seed alone, sized for objects of up to 0.6 m bounding radius (larger ones are seen
    /// in part), and the whole rig is moved across the floor to face whatever is filmed. So a
    /// board take and object takes with the same `rig_seed` share one calibration.
    #[serde(default)]
    pub rig_seed: Option<u64>,
    /// Capture timing and files.
    #[serde(default)]
    pub capture: CaptureConfig,
    /// The rig.
    #[serde(default)]
    pub rig: RigConfig,
    /// Colour sensors.
    #[serde(default)]
    pub color_sensor: ColorSensorConfig,
    /// The depth sensor.
    #[serde(default)]
    pub depth_sensor: DepthSensorConfig,
    /// Lighting.
    #[serde(default)]
    pub lighting: LightingConfig,
    /// Markers on objects.
    #[serde(default)]
    pub markers: MarkerConfig,
    /// Demonstrations.
    #[serde(default)]
    pub motion: MotionConfig,
    /// Board waving (board takes).
    #[serde(default)]
    pub board_motion: BoardMotionConfig,
    /// Whether the demonstrator's hand and forearm are rendered.
    #[serde(default = "default_true")]
    pub hand: bool,
}

fn default_operator() -> String {
    "virtual-operator".into()
}

fn default_true() -> bool {
    true
}

impl SimConfig {
    /// Settings for a take of one object category.
    #[must_use]
    pub fn object(category: Category, seed: u64) -> Self {
        Self {
            seed,
            take: 1,
            operator: default_operator(),
            subject: Subject::Object {
                category,
                object_seed: None,
            },
            rig_seed: None,
            capture: CaptureConfig::default(),
            rig: RigConfig::default(),
            color_sensor: ColorSensorConfig::default(),
            depth_sensor: DepthSensorConfig::default(),
            lighting: LightingConfig::default(),
            markers: MarkerConfig::default(),
            motion: MotionConfig::default(),
            board_motion: BoardMotionConfig::default(),
            hand: true,
        }
    }

    /// Settings for a calibration-board take.
    #[must_use]
    pub fn board(board: Board, seed: u64) -> Self {
        Self {
            subject: Subject::Board { board },
            ..Self::object(Category::Microwave, seed)
        }
    }

    /// Checks every figure; the error names the field.
    pub fn validate(&self) -> Result<(), SimError> {
        let bad = |f: &str, why: String| Err(SimError::InvalidConfig(format!("{f}: {why}")));
        let c = &self.capture;
        if !(c.fps.is_finite() && c.fps > 0.0 && c.fps <= 240.0) {
            return bad(
                "capture.fps",
                format!("{} frames per second is outside (0, 240]", c.fps),
            );
        }
        if !(0.0..1.0).contains(&c.drop_probability) {
            return bad(
                "capture.drop_probability",
                format!("{} is not a probability below 1", c.drop_probability),
            );
        }
        if !(c.jitter_ms >= 0.0 && c.jitter_ms < 1000.0 / c.fps / 4.0) {
            return bad(
                "capture.jitter_ms",
                format!(
                    "{} ms must be below a quarter of the frame period",
                    c.jitter_ms
                ),
            );
        }
        if !(c.camera1_offset_ms[0] <= c.camera1_offset_ms[1]
            && c.camera1_offset_ms[0].abs() < 1000.0
            && c.camera1_offset_ms[1].abs() < 1000.0)
        {
            return bad(
                "capture.camera1_offset_ms",
                "must be a range within ±1 s".into(),
            );
        }
        if !(1..=8).contains(&c.supersample) {
            return bad(
                "capture.supersample",
                format!("{} must be 1 to 8", c.supersample),
            );
        }
        if c.max_duration_s < 0.0 || !c.max_duration_s.is_finite() {
            return bad(
                "capture.max_duration_s",
                "must be 0 (no limit) or positive".into(),
            );
        }
        self.rig.validate()?;
        self.depth_sensor.validate()?;
        let m = &self.markers;
        if !(m.side_m > 0.005
            && m.side_m < 0.5
            && m.min_side_m > 0.0
            && m.min_side_m <= m.side_m
            && m.side_m <= m.max_side_m
            && m.max_side_m < 0.5
            && m.target_side_px >= 0.0)
        {
            return bad(
                "markers.side_m",
                format!(
                    "{} m (min {} m, max {} m, target {} px) is not a printable marker size",
                    m.side_m, m.min_side_m, m.max_side_m, m.target_side_px
                ),
            );
        }
        ArucoDictionary::from_name(&m.dictionary)
            .map_err(|e| SimError::InvalidConfig(format!("markers.dictionary: {e}")))?;
        let cs = &self.color_sensor;
        if !(cs.exposure[0] > 0.0 && cs.exposure[0] <= cs.exposure[1]) {
            return bad("color_sensor.exposure", "must be a positive range".into());
        }
        if cs.blur_sigma_px[0] < 0.0
            || cs.blur_sigma_px[0] > cs.blur_sigma_px[1]
            || cs.blur_sigma_px[1] > 10.0
        {
            return bad(
                "color_sensor.blur_sigma_px",
                "must be a range within [0, 10] pixels".into(),
            );
        }
        if let Subject::Board { board } = &self.subject {
            board.validate()?;
            self.board_motion.validate()?;
        }
        Ok(())
    }

    /// The seed of the rig: `rig_seed`, else the object's seed.
    #[must_use]
    pub fn rig_seed_or_default(&self) -> u64 {
        self.rig_seed.unwrap_or_else(|| self.object_seed())
    }

    /// The seed of the object instance.
    #[must_use]
    pub fn object_seed(&self) -> u64 {
        match self.subject {
            Subject::Object { object_seed, .. } => object_seed.unwrap_or(self.seed),
            Subject::Board { .. } => self.seed,
        }
    }
}

/// The ground-truth path that belongs to a recording: `take.mcap` → `take.truth.json`.
#[must_use]
pub fn truth_path(recording: &Path) -> PathBuf {
    recording.with_extension("truth.json")
}

/// Where a take's files went and what it took.
#[derive(Debug, Clone, Serialize)]
pub struct SimReport {
    /// The recording.
    pub recording: PathBuf,
    /// Its ground truth.
    pub truth: PathBuf,
    /// The object description (object takes) or board file (board takes).
    pub description: PathBuf,
    /// What the writer wrote (nothing with [`FrameSink::Discard`]).
    pub written: Option<WriteSummary>,
    /// Frames dropped per stream.
    pub dropped: Vec<(String, u64)>,
    /// Frame sets simulated.
    pub frame_sets: u64,
    /// Time spent, by stage.
    pub timing: StageTiming,
}

/// Seconds spent per stage (summed over threads for rendering stages).
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct StageTiming {
    /// Scene assembly.
    pub scene_s: f64,
    /// Rasterisation and shading.
    pub render_s: f64,
    /// Sensor models (blur, noise, depth dropouts).
    pub sensor_s: f64,
    /// Encoding and writing (the writer thread).
    pub write_s: f64,
    /// Wall time of the whole take.
    pub wall_s: f64,
}

/// Progress of a running take.
#[derive(Debug, Clone, Copy)]
pub struct Progress {
    /// Frame sets done.
    pub done: u64,
    /// Frame sets in the take.
    pub total: u64,
}

/// The object of an object take, built deterministically from its seed.
///
/// Its markers are placed for a fan of views in front of it ([`crate::placement_views`]); a take
/// places them for its own rig's cameras instead.
pub fn build_object(
    category: Category,
    object_seed: u64,
    markers: &MarkerConfig,
) -> Result<ArticulatedObject, SimError> {
    let (mut object, mut rng) = object_geometry(category, object_seed);
    stick_markers(&mut object, markers, &[], None, &mut rng)?;
    Ok(object)
}

/// The object's links and joints, placed on its support, and the random stream that goes on
/// to place its markers.
fn object_geometry(category: Category, object_seed: u64) -> (ArticulatedObject, ChaCha8Rng) {
    let mut rng = ChaCha8Rng::seed_from_u64(object_seed ^ 0x6f62_6a65_6374);
    let instance = format!("{object_seed:04}");
    let mut object = categories::build(category, &mut rng, instance);
    object.world_from_base = match object.support {
        Support::Table { height_m } => nalgebra::Isometry3::translation(0.0, 0.0, height_m),
        Support::Floor | Support::Wall => nalgebra::Isometry3::identity(),
    };
    (object, rng)
}

/// Sticks the markers (for `cameras`, or the fan of views when there are none; with `hand` on
/// the part being moved) and checks the object.
fn stick_markers(
    object: &mut ArticulatedObject,
    markers: &MarkerConfig,
    cameras: &[PlacementCamera],
    hand: Option<&HandModel>,
    rng: &mut ChaCha8Rng,
) -> Result<(), SimError> {
    let dictionary = ArucoDictionary::from_name(&markers.dictionary)?;
    place_markers(object, markers, &dictionary, cameras, hand, rng)?;
    object
        .validate()
        .map_err(|e| SimError::InvalidConfig(format!("{}: {e}", object.category)))
}

/// The marker layout staff would write for this object.
#[must_use]
pub fn object_description(object: &ArticulatedObject, dictionary: &str) -> ObjectDescription {
    ObjectDescription {
        format_version: OBJECT_FORMAT_VERSION,
        object_id: object.object_id(),
        category: object.category.name().into(),
        instance: object.instance.clone(),
        dictionary: dictionary.into(),
        links: object
            .links
            .iter()
            .enumerate()
            .map(|(i, link)| LinkMarkers {
                name: link.name.clone(),
                markers: object
                    .markers
                    .iter()
                    .filter(|m| m.link == i)
                    .map(|m| MarkerSpec {
                        id: m.id,
                        side_m: m.side_m,
                    })
                    .collect(),
            })
            .collect(),
        size_m: Some(object.size_m),
    }
}

/// What the capture loop renders at one instant, with its truth.
type SceneFn<'a> = dyn Fn(f64, &mut Vec<SceneItem<'a>>) -> Sample + Sync + 'a;

enum WriteJob {
    Color {
        stream: String,
        timestamp_ns: u64,
        sequence: u32,
        width: u32,
        height: u32,
        rgb: Vec<u8>,
    },
    Depth {
        stream: String,
        timestamp_ns: u64,
        sequence: u32,
        width: u32,
        height: u32,
        depth_mm: Vec<u16>,
    },
}

/// Settings shared by every stream's frame.
struct FrameOptions<'a> {
    color_sensor: &'a ColorSensorConfig,
    depth_sensor: &'a DepthSensorConfig,
    lighting: &'a Lighting,
    supersample: u32,
    seed: u64,
}

/// Renders and senses one stream; each has its own renderer and buffers so streams run in
/// parallel.
struct StreamWorker {
    index: usize,
    name: String,
    kind: StreamKind,
    focal_px: f64,
    width: u32,
    height: u32,
    world_from_camera: nalgebra::Isometry3<f64>,
    renderer: CameraRenderer,
    view: RenderedView,
    settings: ColorTakeSettings,
    render_s: f64,
    sensor_s: f64,
}

impl StreamWorker {
    fn frame(
        &mut self,
        items: &[SceneItem<'_>],
        timestamp_ns: u64,
        k: u64,
        flicker: f32,
        options: &FrameOptions<'_>,
    ) -> Result<WriteJob, SimError> {
        let is_depth = self.kind == StreamKind::Depth;
        let r0 = Instant::now();
        self.renderer.render(
            items,
            &self.world_from_camera,
            options.lighting,
            &RenderOptions {
                radiance: !is_depth,
                depth: is_depth,
                supersample: options.supersample,
            },
            &mut self.view,
        );
        self.render_s += r0.elapsed().as_secs_f64();
        let n0 = Instant::now();
        let seed = (options.seed, self.index as u64, k);
        let sequence = k as u32;
        let job = if is_depth {
            let mut depth_mm = Vec::new();
            depth_image(
                &self.view,
                options.depth_sensor,
                self.focal_px,
                seed,
                &mut depth_mm,
            );
            WriteJob::Depth {
                stream: self.name.clone(),
                timestamp_ns,
                sequence,
                width: self.width,
                height: self.height,
                depth_mm,
            }
        } else {
            let mut rgb = Vec::new();
            color_image(
                &self.view,
                options.color_sensor,
                &self.settings,
                flicker,
                seed,
                &mut rgb,
            )?;
            WriteJob::Color {
                stream: self.name.clone(),
                timestamp_ns,
                sequence,
                width: self.width,
                height: self.height,
                rgb,
            }
        };
        self.sensor_s += n0.elapsed().as_secs_f64();
        Ok(job)
    }
}

/// Where the frames of a simulated take go.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameSink {
    /// Into the recording file.
    Recording,
    /// Nowhere: frames are simulated and dropped (to measure the simulation alone).
    Discard,
}

/// Camera placements an object's own rig is chosen from (see [`scene_of`]).
const RIG_TRIES: usize = 4;

/// The colour cameras of a rig, where staff check the markers with.
fn placement_cameras(sim_rig: &SimRig) -> Vec<PlacementCamera> {
    sim_rig
        .rig
        .cameras
        .iter()
        .filter(|c| c.kind == StreamKind::Color)
        .map(|c| PlacementCamera {
            world_from_camera: *(sim_rig.world_from_rig * c.camera_from_rig.inverse()).isometry(),
            intrinsics: c.intrinsics,
        })
        .collect()
}

/// The rig of a take: the shared rig moved to face the subject, or one placed around it,
/// drawn from `rig_rng` (seeded by `rig_seed`, else the object's seed, so that it can be made
/// again for [`object_scene`] and before the markers are stuck: staff place them where the
/// rig's cameras see them).
fn rig_for(
    config: &SimConfig,
    object: Option<&ArticulatedObject>,
    rig_rng: &mut ChaCha8Rng,
) -> Result<SimRig, SimError> {
    let (center, radius, front) = match object {
        Some(object) => {
            let [w, d, h] = object.size_m;
            let c = object.world_from_base * Point3::new(0.0, 0.0, h / 2.0);
            let c = if object.support == Support::Wall {
                object.world_from_base * Point3::new(0.0, 0.0, (h + sill_of(object)) / 2.0)
            } else {
                c
            };
            let r = if object.support == Support::Wall {
                0.5 * (w * w + (h - sill_of(object)).powi(2)).sqrt()
            } else {
                0.5 * (w * w + d * d + h * h).sqrt()
            };
            (c, r, -Vector3::y())
        }
        None => (Point3::new(0.0, 0.0, 1.1), 0.6, -Vector3::y()),
    };
    Ok(if config.rig_seed.is_some() {
        // A shared rig: generated around a canonical workspace (aimed at 0.8 m, a typical
        // object's middle), then moved across the floor to the subject; a translation keeps
        // every camera's pose relative to the others, and the cameras keep their height.
        let canonical = Point3::new(0.0, 0.0, 0.8);
        let mut shared = rig::generate(
            &config.rig,
            &canonical,
            SHARED_RIG_RADIUS_M,
            &front,
            rig_rng,
        )?;
        let shift: Transform<pokenet_geom::frame::World, pokenet_geom::frame::World> =
            Transform::from_parts(
                Vector3::new(center.x - canonical.x, center.y - canonical.y, 0.0),
                UnitQuaternion::identity(),
            );
        shared.world_from_rig = shift * shared.world_from_rig;
        shared
    } else {
        rig::generate(&config.rig, &center, radius, &front, rig_rng)?
    })
}

/// The object, room, hand and demonstration of an object take, drawn from the take's random
/// stream in the order [`simulate`] draws them.
fn scene_of(
    config: &SimConfig,
    category: Category,
    rng: &mut ChaCha8Rng,
) -> Result<(SceneModel, MotionScript, SimRig), SimError> {
    let (bare, object_rng) = object_geometry(category, config.object_seed());
    let mut rig_rng = ChaCha8Rng::seed_from_u64(config.rig_seed_or_default() ^ 0x0072_6967);
    // The room and the demonstrator come first: staff stick the markers while they move the
    // parts themselves.
    let environment = Environment::around(&bare, rng);
    let hand = config.hand.then(|| HandModel::random(&bare, rng));
    let dictionary = ArucoDictionary::from_name(&config.markers.dictionary)?;
    // A shared rig stays where it was calibrated; a rig of the object's own is set up the way
    // staff do it: they try a few camera placements, stick the markers for each and keep the
    // one that sees the parts best over their motion.
    let tries = if config.rig_seed.is_some() {
        1
    } else {
        RIG_TRIES
    };
    let mut best: Option<(f64, ArticulatedObject, SimRig)> = None;
    for _ in 0..tries {
        let sim_rig = rig_for(config, Some(&bare), &mut rig_rng)?;
        let cameras = placement_cameras(&sim_rig);
        let mut object = bare.clone();
        stick_markers(
            &mut object,
            &config.markers,
            &cameras,
            hand.as_ref(),
            &mut object_rng.clone(),
        )?;
        let score = if tries > 1 {
            crate::markers::link_coverage(&object, &dictionary, &cameras, hand.as_ref())
                .iter()
                .map(|c| c.seen_one + 0.5 * c.seen_two + c.chained)
                .sum()
        } else {
            0.0
        };
        if best.as_ref().is_none_or(|(b, _, _)| score > *b) {
            best = Some((score, object, sim_rig));
        }
    }
    let Some((_, object, sim_rig)) = best else {
        return Err(SimError::InvalidConfig("no rig was placed".into()));
    };
    let stickers = sticker_meshes(&object, &dictionary)?;
    let script = MotionScript::generate(&object, &config.motion, rng);
    Ok((
        SceneModel {
            object,
            environment,
            hand,
            stickers,
        },
        script,
        sim_rig,
    ))
}

/// The scene and demonstration of an object take, rebuilt from its settings (the truth
/// sidecar's `config`) exactly as [`simulate`] built them: with
/// [`SceneModel::state_at`] and a [`CameraRenderer`](crate::CameraRenderer) it gives the
/// renderer's per-pixel labels of any frame, for checks against the truth.
pub fn object_scene(config: &SimConfig) -> Result<(SceneModel, MotionScript), SimError> {
    let Subject::Object { category, .. } = &config.subject else {
        return Err(SimError::InvalidConfig("not an object take".into()));
    };
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    scene_of(config, *category, &mut rng).map(|(scene, script, _)| (scene, script))
}

/// Simulates one take and writes `recording`, `recording.truth.json` and the description file.
pub fn simulate(
    config: &SimConfig,
    recording: &Path,
    progress: &(dyn Fn(Progress) + Sync),
) -> Result<SimReport, SimError> {
    simulate_into(config, recording, FrameSink::Recording, progress)
}

/// [`simulate`], with a choice of where the frames go; with [`FrameSink::Discard`] no recording
/// is written (the truth and description files still are).
pub fn simulate_into(
    config: &SimConfig,
    recording: &Path,
    sink: FrameSink,
    progress: &(dyn Fn(Progress) + Sync),
) -> Result<SimReport, SimError> {
    config.validate()?;
    let wall = Instant::now();
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let dir = recording
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .map_or_else(|| PathBuf::from("."), Path::to_owned);
    std::fs::create_dir_all(&dir).map_err(|source| SimError::Io {
        action: "creating folder",
        path: dir.clone(),
        source,
    })?;
    let file_name = recording
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();

    // The subject and its motion.
    let (scene_model, script, board_motion, description_path, session, object_rig) =
        match &config.subject {
            Subject::Object { category, .. } => {
                let (model, script, object_rig) = scene_of(config, *category, &mut rng)?;
                let object = &model.object;
                let id = object.object_id();
                let description = object_description(object, &config.markers.dictionary);
                let description_path = dir.join(format!("{id}.object.yaml"));
                description.save(&description_path)?;
                let mut session = SessionMetadata::new(
                    id,
                    category.name(),
                    object.instance.clone(),
                    config.take,
                    config.rig.rig_id.clone(),
                );
                session.marker_layout = format!("{}.object.yaml", description.object_id);
                (
                    Some(model),
                    Some(script),
                    None,
                    description_path,
                    session,
                    Some(object_rig),
                )
            }
            Subject::Board { board } => {
                let stem = recording
                    .file_stem()
                    .map(|s| s.to_string_lossy().into_owned())
                    .unwrap_or_default();
                let description_path = dir.join(format!("{stem}.board.yaml"));
                board.save(&description_path)?;
                let kind = match board.kind {
                    BoardKind::Charuco => "charuco",
                    BoardKind::Chessboard => "chessboard",
                };
                let session = SessionMetadata::new(
                    format!("board-{kind}-{}x{}", board.squares_x, board.squares_y),
                    "calibration_board",
                    kind,
                    config.take,
                    config.rig.rig_id.clone(),
                );
                (
                    None,
                    None,
                    Some(board.clone()),
                    description_path,
                    session,
                    None,
                )
            }
        };
    let mut session = session;
    session.operator.clone_from(&config.operator);
    session
        .extra
        .insert("sim.seed".into(), config.seed.to_string());
    session.extra.insert(
        "sim.truth".into(),
        truth_path(Path::new(&file_name))
            .to_string_lossy()
            .into_owned(),
    );

    // The rig around the subject.
    let sim_rig = match object_rig {
        Some(r) => r,
        None => rig_for(
            config,
            None,
            &mut ChaCha8Rng::seed_from_u64(config.rig_seed_or_default() ^ 0x0072_6967),
        )?,
    };

    // The board's path needs the rig; boards are filmed in an empty room.
    let board_path = match &board_motion {
        Some(board) => Some(BoardMotion::generate(
            board,
            &config.board_motion,
            &sim_rig,
            &mut rng,
        )?),
        None => None,
    };
    let empty_room = Environment::empty_room(&mut rng);
    let lighting_base = Lighting {
        to_light_in_world: Vector3::new(
            rng.random_range(-0.6..0.6),
            rng.random_range(-0.9..-0.2),
            rng.random_range(0.6..1.0),
        )
        .normalize(),
        key: range_f32(&mut rng, config.lighting.key),
        ambient: range_f32(&mut rng, config.lighting.ambient),
    };
    let color_settings = |rng: &mut ChaCha8Rng| ColorTakeSettings {
        blur_sigma_px: range_f32(rng, config.color_sensor.blur_sigma_px),
        exposure: range_f32(rng, config.color_sensor.exposure),
    };
    let offset1_s = if config.capture.camera1_offset_ms[1] > config.capture.camera1_offset_ms[0] {
        rng.random_range(config.capture.camera1_offset_ms[0]..config.capture.camera1_offset_ms[1])
    } else {
        config.capture.camera1_offset_ms[0]
    } / 1000.0;

    let mut duration_s = match (&script, &board_path) {
        (Some(s), _) => s.duration_s,
        (None, Some(b)) => b.duration_s(),
        (None, None) => 0.0,
    };
    if config.capture.max_duration_s > 0.0 {
        duration_s = duration_s.min(config.capture.max_duration_s);
    }
    let frames = ((duration_s * config.capture.fps).floor() as u64).max(1);

    // What is in view at time t, and its truth.
    let scene_fn: Box<SceneFn<'_>> = match (&scene_model, &script, &board_path) {
        (Some(model), Some(script), _) => {
            Box::new(move |t: f64, items: &mut Vec<SceneItem<'_>>| {
                let state = model.state_at(script, t);
                model.items(&state, items);
                Sample {
                    time_ns: 0,
                    joint_states: state.joint_states.clone(),
                    world_from_link: state
                        .world_from_link
                        .iter()
                        .map(|p| Transform::from_isometry(*p))
                        .collect(),
                    world_from_marker: model
                        .marker_poses(&state)
                        .into_iter()
                        .map(Transform::from_isometry)
                        .collect(),
                    hand_present: state.world_from_hand.is_some(),
                    world_from_board: None,
                }
            })
        }
        (_, _, Some(path)) => {
            let room = &empty_room;
            Box::new(move |t: f64, items: &mut Vec<SceneItem<'_>>| {
                items.clear();
                room.push_items(items);
                let pose = path.pose_at(t);
                path.push_items(&pose, items);
                Sample {
                    time_ns: 0,
                    joint_states: Vec::new(),
                    world_from_link: Vec::new(),
                    world_from_marker: Vec::new(),
                    hand_present: false,
                    world_from_board: Some(Transform::from_isometry(pose)),
                }
            })
        }
        _ => return Err(SimError::InvalidConfig("nothing to film".into())),
    };

    // The writer runs on its own thread so encoding overlaps rendering.
    let mut writer = match sink {
        FrameSink::Recording => Some(TakeWriter::create(
            recording,
            &config.capture.writer,
            &session,
            &sim_rig.rig,
        )?),
        FrameSink::Discard => None,
    };
    let description_bytes = std::fs::read(&description_path).map_err(|source| SimError::Io {
        action: "reading",
        path: description_path.clone(),
        source,
    })?;
    let attach_name = description_path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    if let Some(writer) = &mut writer {
        writer.attach(
            &attach_name,
            "application/yaml",
            &description_bytes,
            config.capture.start_time_ns,
        )?;
    }
    let (tx, rx) = mpsc::sync_channel::<WriteJob>(4);
    let writer_thread = std::thread::spawn(
        move || -> Result<(Option<TakeWriter>, Duration), pokenet_capture::CaptureError> {
            let mut busy = Duration::ZERO;
            for job in rx {
                let Some(writer) = &mut writer else {
                    continue;
                };
                let t0 = Instant::now();
                match job {
                    WriteJob::Color {
                        stream,
                        timestamp_ns,
                        sequence,
                        width,
                        height,
                        rgb,
                    } => {
                        writer.write_color(
                            &stream,
                            timestamp_ns,
                            sequence,
                            ColorImageRef::rgb8(width, height, &rgb),
                        )?;
                    }
                    WriteJob::Depth {
                        stream,
                        timestamp_ns,
                        sequence,
                        width,
                        height,
                        depth_mm,
                    } => {
                        writer.write_depth(
                            &stream,
                            timestamp_ns,
                            sequence,
                            width,
                            height,
                            &depth_mm,
                        )?;
                    }
                }
                busy += t0.elapsed();
            }
            Ok((writer, busy))
        },
    );

    // One worker per stream; streams of one device share its clock.
    let cameras = &sim_rig.rig.cameras;
    let clock_of: Vec<usize> = cameras
        .iter()
        .map(|c| {
            let device = c.device_of.as_deref().unwrap_or(&c.name);
            cameras.iter().position(|d| d.name == device).unwrap_or(0)
        })
        .collect();
    let mut workers = Vec::with_capacity(cameras.len());
    for (index, cam) in cameras.iter().enumerate() {
        let renderer = CameraRenderer::new(&cam.intrinsics)
            .map_err(|e| SimError::InvalidConfig(format!("rig camera {}: {e}", cam.name)))?;
        let settings = color_settings(&mut rng);
        workers.push(StreamWorker {
            index,
            name: cam.name.clone(),
            kind: cam.kind,
            focal_px: cam.intrinsics.fx,
            width: cam.intrinsics.width_px,
            height: cam.intrinsics.height_px,
            world_from_camera: *(sim_rig.world_from_rig * cam.camera_from_rig.inverse()).isometry(),
            renderer,
            view: RenderedView::default(),
            settings,
            render_s: 0.0,
            sensor_s: 0.0,
        });
    }
    let mut timing = StageTiming::default();
    let mut samples: Vec<Sample> = Vec::new();
    let mut streams: Vec<StreamTruth> = cameras
        .iter()
        .map(|c| StreamTruth {
            name: c.name.clone(),
            timestamps_ns: Vec::new(),
            dropped_sequences: Vec::new(),
        })
        .collect();
    let clocks: Vec<usize> = (0..cameras.len()).filter(|&i| clock_of[i] == i).collect();
    let mut items: Vec<Vec<SceneItem<'_>>> = vec![Vec::new(); cameras.len()];
    let period = 1.0 / config.capture.fps;
    let mut send_result = Ok(());
    let options = FrameOptions {
        color_sensor: &config.color_sensor,
        depth_sensor: &config.depth_sensor,
        lighting: &lighting_base,
        supersample: config.capture.supersample,
        seed: config.seed,
    };
    'frames: for k in 0..frames {
        let t_k = k as f64 * period;
        let flicker = 1.0 + gaussian(&mut rng) as f32 * config.lighting.flicker;
        // Each device's clock: camera 0 on time, the others with their offset; all jitter.
        let mut time_ns = vec![0u64; cameras.len()];
        for &c in &clocks {
            let offset = if c == 0 { 0.0 } else { offset1_s };
            let t =
                (t_k + offset + gaussian(&mut rng) * config.capture.jitter_ms / 1000.0).max(0.0);
            time_ns[c] = config.capture.start_time_ns + (t * 1e9).round() as u64;
            let s0 = Instant::now();
            let mut sample = scene_fn(t, &mut items[c]);
            sample.time_ns = time_ns[c];
            samples.push(sample);
            timing.scene_s += s0.elapsed().as_secs_f64();
        }
        let dropped: Vec<bool> = (0..cameras.len())
            .map(|_| rng.random_bool(config.capture.drop_probability))
            .collect();
        let items = &items;
        let jobs: Vec<Option<Result<WriteJob, SimError>>> = workers
            .par_iter_mut()
            .map(|w| {
                if dropped[w.index] {
                    return None;
                }
                let clock = clock_of[w.index];
                Some(w.frame(&items[clock], time_ns[clock], k, flicker, &options))
            })
            .collect();
        for (stream, job) in jobs.into_iter().enumerate() {
            let Some(job) = job else {
                streams[stream].dropped_sequences.push(k as u32);
                continue;
            };
            streams[stream]
                .timestamps_ns
                .push(time_ns[clock_of[stream]]);
            if let Err(e) = tx.send(job?) {
                send_result = Err(e);
                break 'frames;
            }
        }
        progress(Progress {
            done: k + 1,
            total: frames,
        });
    }
    for w in &workers {
        timing.render_s += w.render_s;
        timing.sensor_s += w.sensor_s;
    }
    drop(tx);
    let (writer, write_busy) = writer_thread
        .join()
        .map_err(|_| SimError::InvalidConfig("the recording writer panicked".into()))??;
    send_result.map_err(|_| SimError::InvalidConfig("the recording writer stopped".into()))?;
    timing.write_s = write_busy.as_secs_f64();
    let written = writer.map(TakeWriter::finish).transpose()?;
    samples.sort_by_key(|s| s.time_ns);
    samples.dedup_by_key(|s| s.time_ns);

    let object_truth = match (&scene_model, &script) {
        (Some(model), Some(script)) => Some(object_truth(model, script, config, &samples)),
        _ => None,
    };
    let truth = GroundTruth {
        schema: TRUTH_SCHEMA.into(),
        version: TRUTH_VERSION,
        software: pokenet_capture::SOFTWARE.into(),
        recording: file_name,
        config: serde_json::to_value(config).map_err(|e| SimError::InvalidConfig(e.to_string()))?,
        rig: sim_rig.rig.clone(),
        world_from_rig: sim_rig.world_from_rig,
        object: object_truth,
        board: board_motion.map(|board| BoardTruth { board }),
        streams: streams.clone(),
        samples,
    };
    let truth_file = truth_path(recording);
    truth.save(&truth_file)?;
    timing.wall_s = wall.elapsed().as_secs_f64();
    Ok(SimReport {
        recording: written
            .as_ref()
            .map_or_else(|| recording.to_owned(), |w| w.path.clone()),
        truth: truth_file,
        description: description_path,
        written,
        dropped: streams
            .iter()
            .map(|s| (s.name.clone(), s.dropped_sequences.len() as u64))
            .collect(),
        frame_sets: frames,
        timing,
    })
}

fn sill_of(object: &ArticulatedObject) -> f64 {
    object.links[0]
        .meshes
        .iter()
        .filter_map(|m| m.bounds())
        .map(|b| f64::from(b.0.z))
        .fold(f64::INFINITY, f64::min)
        .min(object.size_m[2])
}

fn object_truth(
    model: &SceneModel,
    script: &MotionScript,
    config: &SimConfig,
    samples: &[Sample],
) -> ObjectTruth {
    let object = &model.object;
    let start = config.capture.start_time_ns;
    let to_ns = |t: f64| start + (t.max(0.0) * 1e9).round() as u64;
    let rest = object.link_poses(&vec![0.0; object.joints.len()]);
    let joints = object
        .joints
        .iter()
        .enumerate()
        .map(|(j, joint)| {
            let world_from_parent = rest[joint.parent];
            let states = samples.iter().map(|s| s.joint_states[j]);
            let (lo, hi) = states.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), q| {
                (lo.min(q), hi.max(q))
            });
            JointTruth {
                name: joint.name.clone(),
                kind: joint.kind,
                parent_link: joint.parent,
                child_link: joint.child,
                axis_in_parent: joint.axis.into_inner().into(),
                anchor_in_parent: joint.anchor.coords.into(),
                axis_in_world: (world_from_parent * joint.axis.into_inner()).into(),
                anchor_in_world: (world_from_parent * joint.anchor).coords.into(),
                lower: joint.lower,
                upper: joint.upper,
                observed_range: [lo, hi],
                requires: joint.requires.map(|r| (r.joint, r.min_fraction)),
            }
        })
        .collect();
    ObjectTruth {
        category: object.category,
        object_id: object.object_id(),
        instance: object.instance.clone(),
        size_m: object.size_m,
        support: object.support,
        world_from_base: Transform::from_isometry(object.world_from_base),
        dictionary: config.markers.dictionary.clone(),
        links: object.links.iter().map(|l| l.name.clone()).collect(),
        joints,
        markers: object
            .markers
            .iter()
            .map(|m| MarkerTruth {
                id: m.id,
                link: m.link,
                side_m: m.side_m,
                link_from_marker: Transform::from_isometry(m.link_from_marker),
            })
            .collect(),
        operations: script
            .operations
            .iter()
            .map(|op| OperationTruth {
                joint: op.joint,
                start_ns: to_ns(op.start_s),
                end_ns: to_ns(op.end_s),
                from: op.from,
                to: op.to,
                profile: op.profile,
            })
            .collect(),
        first_operation_order: script.first_operation_order(),
    }
}

fn range_f32(rng: &mut ChaCha8Rng, r: [f32; 2]) -> f32 {
    if r[1] > r[0] {
        rng.random_range(r[0]..r[1])
    } else {
        r[0]
    }
}

/// A standard normal sample (Box–Muller) for per-frame quantities.
fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.random_range(f64::EPSILON..1.0);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// With the markers placed for the take's own cameras, the movable parts keep a marker in
    /// a camera's view over most of their range (at least 80 % of the sampled states over
    /// all parts), and no part drops out of view for most of its range (lids, flaps and a rack
    /// inside the machine turn or hide their faces part of the way; a drawer pulled all the way
    /// out may leave the image).
    #[test]
    fn markers_are_placed_where_the_takes_cameras_see_them() {
        let mut short = Vec::new();
        let mut rows = Vec::new();
        let mut shares = Vec::new();
        for category in Category::ALL {
            for seed in 0..2 {
                let config = SimConfig::object(category, 100 + seed);
                let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
                let (scene, _, sim_rig) = scene_of(&config, category, &mut rng).unwrap();
                let cameras = placement_cameras(&sim_rig);
                let object = &scene.object;
                let dictionary = ArucoDictionary::from_name(&config.markers.dictionary).unwrap();
                for (link, c) in crate::markers::link_coverage(
                    object,
                    &dictionary,
                    &cameras,
                    scene.hand.as_ref(),
                )
                .into_iter()
                .enumerate()
                .skip(1)
                {
                    let (name, one, two) = (c.name, c.seen_one, c.seen_two);
                    let joint = object.joints.iter().find(|j| j.child == link).unwrap();
                    let always = match joint.kind {
                        crate::JointKind::Prismatic => joint.requires.is_none(),
                        crate::JointKind::Revolute => joint.axis.z.abs() > 0.9,
                    };
                    rows.push(format!("{category}-{seed} {name}: {one:.2} / {two:.2}"));
                    shares.push(one);
                    let need = if always { 7.0 / 13.0 } else { 5.0 / 13.0 } - 1e-9;
                    if one < need {
                        short.push(format!("{category}-{seed} {name}: {one:.2} (≥2: {two:.2})"));
                    }
                }
            }
        }
        eprintln!("{}", rows.join("\n"));
        let mean = shares.iter().sum::<f64>() / shares.len() as f64;
        eprintln!("mean share of states with a marker in view: {mean:.3}");
        assert!(mean >= 0.8, "parts in view in {mean:.3} of their states");
        assert!(
            short.is_empty(),
            "links out of the cameras' view too often: {short:?}"
        );
    }

    /// Each link's marker coverage ([`crate::markers::link_coverage`]) as the take of
    /// `category` and `seed` places its markers: its own cameras, with the hand.
    fn coverage_in_the_takes_cameras(
        category: Category,
        seed: u64,
    ) -> Vec<crate::markers::LinkCoverage> {
        let config = SimConfig::object(category, seed);
        let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
        let (scene, _, sim_rig) = scene_of(&config, category, &mut rng).unwrap();
        let cameras = placement_cameras(&sim_rig);
        let dictionary = ArucoDictionary::from_name(&config.markers.dictionary).unwrap();
        crate::markers::link_coverage(&scene.object, &dictionary, &cameras, scene.hand.as_ref())
    }

    /// Washing machines 17, 28 and 39 of the accuracy benchmark: the demonstrator's hand on
    /// the detergent drawer's handle and the forearm hid all of the drawer's front from both
    /// cameras, so its one marker there was never seen while it moved and no joint could be
    /// labelled. The tray's sides, in view once it slides out, now carry markers too: a marker
    /// is in view over at least the outer part of its travel (5 of the 13 sampled states;
    /// washing machine 17's drawer was in view in none before).
    #[test]
    fn a_detergent_drawer_whose_front_the_hand_hides_keeps_a_marker_in_view() {
        for seed in [17, 28, 39] {
            let category = Category::WashingMachine;
            let coverage = coverage_in_the_takes_cameras(category, seed);
            let drawer = coverage
                .iter()
                .find(|c| c.name == "detergent_drawer")
                .unwrap();
            assert!(
                drawer.seen_one >= 5.0 / 13.0 - 1e-9,
                "washing machine {seed}: the drawer is in view in {:.2} of its states",
                drawer.seen_one
            );
        }
    }

    /// Fridges 2, 35 and 46 of the accuracy benchmark: staff checked the door-in-door's markers
    /// with the door open only, so they went where the open door shows them, and the
    /// demonstrator, who opens the door-in-door with the door shut, hid them all until it
    /// was nearly open. Its own turn went almost unseen, the track showed the door's swing
    /// instead, and the joint was labelled on the base with the door's motion in its states.
    /// The markers are now checked over the door-in-door's sweep with the door shut as well as
    /// open, and are in view in most of both (placed and checked with the door open only,
    /// fridge 2's were in view in 0.54 of those states).
    #[test]
    fn a_door_in_doors_markers_are_in_view_with_the_door_shut_too() {
        for seed in [2, 35, 46] {
            let category = Category::Fridge;
            let coverage = coverage_in_the_takes_cameras(category, seed);
            let panel = coverage.iter().find(|c| c.name == "door_in_door").unwrap();
            assert!(
                panel.seen_one >= 0.75,
                "fridge {seed}: the door-in-door is in view in {:.2} of its states, door shut \
                 and open",
                panel.seen_one
            );
        }
    }
}
