//! Sequences, the official per-sequence normalisation and its inverse, seeded augmentation, and
//! the batcher that turns samples into network input and loss targets.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::ModelError;
use crate::matcher::{JointAxis, JointType};
use crate::model::PokeNetConfig;

/// One joint of a sequence, in the clip frame (metres, radians).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SequenceJoint {
    /// Revolute or prismatic.
    pub kind: JointType,
    /// Unit axis direction.
    pub axis: [f32; 3],
    /// A point on the axis, metres.
    pub anchor_m: [f32; 3],
    /// `[T]` state per frame (radians or metres), zero at the first frame.
    pub states: Vec<f32>,
}

/// A point-cloud sequence with its joints, in the clip frame (the depth camera's OpenCV frame,
/// metres), as read from a corpus clip.
#[derive(Clone, Debug, PartialEq)]
pub struct Sequence {
    /// Clip id.
    pub id: String,
    /// Object category.
    pub category: String,
    /// Split (`train`, `val`, `test`).
    pub split: String,
    /// T.
    pub frames: usize,
    /// Points per frame.
    pub points_per_frame: usize,
    /// `[T × points_per_frame]` points, frame-major, metres.
    pub points: Vec<[f32; 3]>,
    /// Joints in operation order (row 0 was operated first).
    pub joints: Vec<SequenceJoint>,
    /// Gravity's direction in the clip frame where the clip knows it (for augmentation).
    pub gravity: Option<[f32; 3]>,
}

/// The official per-sequence normalisation: the first frame's centre (mean point) moves to the
/// origin and its largest distance from the centre becomes 1.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalisation {
    /// First frame's mean point, metres.
    pub centre_m: [f32; 3],
    /// First frame's largest distance from the centre, metres.
    pub scale_m: f32,
}

impl Normalisation {
    /// From the first frame's points.
    pub fn of_frame(points: &[[f32; 3]]) -> Self {
        let n = points.len().max(1) as f64;
        let mut c = [0.0f64; 3];
        for p in points {
            for a in 0..3 {
                c[a] += f64::from(p[a]);
            }
        }
        let centre_m = c.map(|v| (v / n) as f32);
        let scale = points
            .iter()
            .map(|p| crate::matcher::norm(crate::matcher::sub(*p, centre_m)))
            .fold(0.0f32, f32::max);
        Self {
            centre_m,
            scale_m: if scale > 1e-9 { scale } else { 1.0 },
        }
    }

    /// A point in metres to normalised units.
    pub fn point(&self, p: [f32; 3]) -> [f32; 3] {
        [0, 1, 2].map(|a| (p[a] - self.centre_m[a]) / self.scale_m)
    }

    /// A normalised point back to metres.
    pub fn point_m(&self, p: [f32; 3]) -> [f32; 3] {
        [0, 1, 2].map(|a| p[a] * self.scale_m + self.centre_m[a])
    }

    /// A joint state to normalised units (prismatic states scale, angles do not).
    pub fn state(&self, kind: JointType, s: f32) -> f32 {
        match kind {
            JointType::Revolute => s,
            JointType::Prismatic => s / self.scale_m,
        }
    }

    /// A normalised joint state back to radians or metres.
    pub fn state_m(&self, kind: JointType, s: f32) -> f32 {
        match kind {
            JointType::Revolute => s,
            JointType::Prismatic => s * self.scale_m,
        }
    }
}

/// One joint target in normalised units.
#[derive(Clone, Debug, PartialEq)]
pub struct JointTarget {
    /// Type, axis and anchor.
    pub axis: JointAxis,
    /// `[T]` states (radians, or normalised units for prismatic joints).
    pub states: Vec<f32>,
}

/// A sequence ready for the network: T frames of N normalised points and its targets.
#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    /// Clip id.
    pub id: String,
    /// Category.
    pub category: String,
    /// Split.
    pub split: String,
    /// `[T][N]` normalised points.
    pub frames: Vec<Vec<[f32; 3]>>,
    /// Joints in operation order.
    pub joints: Vec<JointTarget>,
    /// How the sequence was normalised (to map predictions back to metres).
    pub normalisation: Normalisation,
    /// Gravity in the clip frame, where known.
    pub gravity: Option<[f32; 3]>,
}

/// Seeded augmentation applied to training samples (after normalisation).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AugmentConfig {
    /// Whether to augment at all.
    pub enabled: bool,
    /// Largest rotation about the gravity axis, degrees (uniform in ±this).
    pub rotate_deg: f32,
    /// Scale drawn uniformly in `[1 − scale, 1 + scale]` (the paper perturbs by ±5 %).
    pub scale: f32,
    /// Largest fraction of points dropped per frame (each replaced by a kept point).
    pub dropout: f32,
    /// Gaussian jitter σ, normalised units, clipped at 4σ.
    pub jitter: f32,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            rotate_deg: 45.0,
            scale: 0.05,
            dropout: 0.2,
            jitter: 0.005,
        }
    }
}

/// Gravity in the clip frame when the clip does not say: the camera's +y (image down, OpenCV),
/// which is gravity for a level camera and within the rig's pitch (cameras at 0.9–1.6 m looking
/// at the object, so tens of degrees) otherwise.
pub const DEFAULT_GRAVITY: [f32; 3] = [0.0, 1.0, 0.0];

/// Frame indices that pick `want` of `have` frames evenly, first and last included.
pub fn frame_indices(have: usize, want: usize) -> Vec<usize> {
    if want <= 1 || have <= 1 {
        return vec![0; want];
    }
    (0..want)
        .map(|i| ((i as f64) * (have - 1) as f64 / (want - 1) as f64).round() as usize)
        .collect()
}

impl Sequence {
    /// Checks the sequence against the network's sizes: enough frames and points.
    pub fn check_fits(&self, config: &PokeNetConfig) -> Result<(), ModelError> {
        if self.points_per_frame < config.points {
            return Err(ModelError::TooFewPoints {
                clip: self.id.clone(),
                have: self.points_per_frame,
                need: config.points,
            });
        }
        if self.frames < config.frames {
            return Err(ModelError::TooFewFrames {
                clip: self.id.clone(),
                have: self.frames,
                need: config.frames,
            });
        }
        Ok(())
    }

    /// The sample the network sees: `config.frames` frames picked evenly, `config.points`
    /// points per frame (a seeded random subset with `rng`, else evenly strided), normalised
    /// with the first picked frame.
    pub fn to_sample(
        &self,
        config: &PokeNetConfig,
        rng: Option<&mut ChaCha8Rng>,
    ) -> Result<Sample, ModelError> {
        self.check_fits(config)?;
        let n_have = self.points_per_frame;
        let picks = frame_indices(self.frames, config.frames);
        let mut rng = rng;
        let frames_m: Vec<Vec<[f32; 3]>> = picks
            .iter()
            .map(|&t| {
                let frame = &self.points[t * n_have..(t + 1) * n_have];
                let chosen: Vec<usize> = match rng.as_deref_mut() {
                    Some(r) if n_have > config.points => {
                        rand::seq::index::sample(r, n_have, config.points).into_vec()
                    }
                    _ => (0..config.points)
                        .map(|i| i * n_have / config.points)
                        .collect(),
                };
                chosen.into_iter().map(|i| frame[i]).collect()
            })
            .collect();
        let normalisation = Normalisation::of_frame(&frames_m[0]);
        let frames = frames_m
            .iter()
            .map(|f| f.iter().map(|p| normalisation.point(*p)).collect())
            .collect();
        let joints = self
            .joints
            .iter()
            .map(|j| JointTarget {
                axis: JointAxis {
                    kind: j.kind,
                    axis: unit(j.axis),
                    anchor: normalisation.point(j.anchor_m),
                },
                states: picks
                    .iter()
                    .map(|&t| normalisation.state(j.kind, j.states[t] - j.states[picks[0]]))
                    .collect(),
            })
            .collect();
        Ok(Sample {
            id: self.id.clone(),
            category: self.category.clone(),
            split: self.split.clone(),
            frames,
            joints,
            normalisation,
            gravity: self.gravity,
        })
    }
}

fn unit(v: [f32; 3]) -> [f32; 3] {
    let n = crate::matcher::norm(v).max(1e-12);
    v.map(|x| x / n)
}

/// Rodrigues rotation matrix (row-major) about the unit axis `k` by `angle_rad`.
fn rotation(k: [f32; 3], angle_rad: f32) -> [[f32; 3]; 3] {
    let (s, c) = angle_rad.sin_cos();
    let t = 1.0 - c;
    let [x, y, z] = k;
    [
        [t * x * x + c, t * x * y - s * z, t * x * z + s * y],
        [t * x * y + s * z, t * y * y + c, t * y * z - s * x],
        [t * x * z - s * y, t * y * z + s * x, t * z * z + c],
    ]
}

fn apply(r: &[[f32; 3]; 3], p: [f32; 3]) -> [f32; 3] {
    [0, 1, 2].map(|i| r[i][0] * p[0] + r[i][1] * p[1] + r[i][2] * p[2])
}

impl Sample {
    /// Augments in place: rotation about gravity through the normalised centre, scale, point
    /// dropout and jitter, all drawn from `rng`. Labels move with the points (axes rotate,
    /// anchors rotate and scale, prismatic states scale).
    pub fn augment(&mut self, a: &AugmentConfig, rng: &mut ChaCha8Rng) {
        if !a.enabled {
            return;
        }
        let gravity = unit(self.gravity.unwrap_or(DEFAULT_GRAVITY));
        let angle = rng.random_range(-1.0f32..=1.0) * a.rotate_deg.to_radians();
        let r = rotation(gravity, angle);
        let scale = 1.0 + rng.random_range(-1.0f32..=1.0) * a.scale;
        let gauss = |rng: &mut ChaCha8Rng| {
            // Box–Muller, clipped at 4σ.
            let u1: f32 = rng.random_range(f32::EPSILON..1.0);
            let u2: f32 = rng.random_range(0.0..1.0);
            ((-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()).clamp(-4.0, 4.0)
        };
        for frame in &mut self.frames {
            let n = frame.len();
            let drop = (rng.random_range(0.0..=a.dropout.max(0.0)) * n as f32) as usize;
            if drop > 0 && drop < n {
                let dropped = rand::seq::index::sample(rng, n, drop).into_vec();
                let mut is_dropped = vec![false; n];
                for &i in &dropped {
                    is_dropped[i] = true;
                }
                let kept: Vec<usize> = (0..n).filter(|&i| !is_dropped[i]).collect();
                for &i in &dropped {
                    frame[i] = frame[kept[rng.random_range(0..kept.len())]];
                }
            }
            for p in frame.iter_mut() {
                let q = apply(&r, *p);
                *p = [0, 1, 2].map(|k| q[k] * scale + a.jitter * gauss(rng));
            }
        }
        for j in &mut self.joints {
            j.axis.axis = apply(&r, j.axis.axis);
            j.axis.anchor = apply(&r, j.axis.anchor).map(|v| v * scale);
            if j.axis.kind == JointType::Prismatic {
                for s in &mut j.states {
                    *s *= scale;
                }
            }
        }
        self.normalisation.scale_m /= scale;
    }
}

/// A seeded generator for one draw: the same `(seed, stream, index)` always gives the same
/// numbers, so batches are reproducible and training resumes exactly.
pub fn rng_for(seed: u64, stream: u64, index: u64) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    r.set_stream(stream);
    r.set_word_pos(u128::from(index) << 20);
    r
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// Test sequences: the benchmark's synthetic box with a revolute and a prismatic joint.
    pub(crate) use crate::bench::synthetic_sequence as sequence;

    #[test]
    fn normalisation_round_trips_points_and_states() {
        let seq = sequence("a", 4, 100, 1);
        let n = Normalisation::of_frame(&seq.points[..100]);
        let p = [0.3, -0.2, 1.7];
        let back = n.point_m(n.point(p));
        assert!((0..3).all(|a| (back[a] - p[a]).abs() < 1e-6));
        let s = 0.123;
        assert!(
            (n.state_m(JointType::Prismatic, n.state(JointType::Prismatic, s)) - s).abs() < 1e-7
        );
        assert!((n.state(JointType::Revolute, s) - s).abs() < f32::EPSILON);
    }

    #[test]
    fn first_frame_fits_the_unit_sphere() {
        let seq = sequence("a", 4, 200, 2);
        let s = seq
            .to_sample(
                &PokeNetConfig::small().with_points(128).with_frames(4),
                None,
            )
            .unwrap();
        let r = s.frames[0]
            .iter()
            .map(|p| crate::matcher::norm(*p))
            .fold(0.0f32, f32::max);
        assert!((r - 1.0).abs() < 1e-5, "{r}");
        let mean: f32 = s.frames[0].iter().map(|p| p[0]).sum::<f32>() / 128.0;
        assert!(mean.abs() < 0.05);
    }

    #[test]
    fn too_few_points_is_an_error_naming_the_clip() {
        let seq = sequence("short-clip", 4, 50, 3);
        let err = seq
            .to_sample(&PokeNetConfig::small(), None)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("short-clip") && err.contains("50") && err.contains("256"),
            "{err}"
        );
    }

    #[test]
    fn frames_are_picked_evenly() {
        assert_eq!(frame_indices(23, 12)[0], 0);
        assert_eq!(frame_indices(23, 12)[11], 22);
        assert_eq!(frame_indices(12, 12), (0..12).collect::<Vec<_>>());
    }

    /// A sequence's sample (small configuration, 64 points, 3 frames) and the same sample
    /// augmented by rotation and scale only (no dropout or jitter, seed 7), with that setting.
    fn rotated_and_scaled(seq: &Sequence) -> (Sample, Sample, AugmentConfig) {
        let config = PokeNetConfig::small().with_points(64).with_frames(3);
        let plain = seq.to_sample(&config, None).unwrap();
        let mut aug = plain.clone();
        let a = AugmentConfig {
            dropout: 0.0,
            jitter: 0.0,
            ..AugmentConfig::default()
        };
        aug.augment(&a, &mut rng_for(7, 0, 0));
        (plain, aug, a)
    }

    #[test]
    fn augmentation_moves_labels_with_points() {
        let seq = sequence("a", 3, 64, 4);
        let (plain, aug, a) = rotated_and_scaled(&seq);
        // Distances from points to each joint's axis line are preserved up to the common scale.
        let scale = plain.normalisation.scale_m / aug.normalisation.scale_m;
        for (j0, j1) in plain.joints.iter().zip(&aug.joints) {
            for (p0, p1) in plain.frames[1].iter().zip(&aug.frames[1]).take(10) {
                let d0 = crate::matcher::point_to_line(*p0, j0.axis.anchor, j0.axis.axis);
                let d1 = crate::matcher::point_to_line(*p1, j1.axis.anchor, j1.axis.axis);
                assert!((d0 * scale - d1).abs() < 1e-4, "{d0} {d1}");
            }
        }
        // Rotation is about gravity (+y by default): y coordinates only scale.
        assert!((plain.frames[0][5][1] * scale - aug.frames[0][5][1]).abs() < 1e-5);
        // Same seed, same result.
        let mut again = plain.clone();
        again.augment(&a, &mut rng_for(7, 0, 0));
        assert_eq!(again, aug);
    }

    #[test]
    fn augmentation_rotates_about_the_clips_gravity_where_it_has_one() {
        // A camera pitched 30° down: gravity is +y turned about x.
        let (s, c) = 30f32.to_radians().sin_cos();
        let g = [0.0, c, -s];
        let mut seq = sequence("a", 3, 64, 4);
        seq.gravity = Some(g);
        let (plain, aug, _) = rotated_and_scaled(&seq);
        assert_eq!(plain.gravity, Some(g));
        let scale = plain.normalisation.scale_m / aug.normalisation.scale_m;
        let dot = |p: [f32; 3], q: [f32; 3]| p[0] * q[0] + p[1] * q[1] + p[2] * q[2];
        let mut y_moved = 0.0f32;
        for (p0, p1) in plain.frames[0].iter().zip(&aug.frames[0]) {
            // Heights along the clip's gravity only scale ...
            assert!((dot(*p0, g) * scale - dot(*p1, g)).abs() < 1e-5);
            y_moved = y_moved.max((p0[1] * scale - p1[1]).abs());
        }
        // ... and the camera's y is not the axis.
        assert!(y_moved > 1e-2, "{y_moved}");
    }
}

/// A batch of samples as network input and loss targets.
#[derive(Clone, Debug)]
pub struct Batch<B: burn::tensor::backend::Backend> {
    /// Network input.
    pub input: crate::model::PointInput<B>,
    /// Per sequence, its joints in operation order.
    pub targets: Vec<Vec<JointTarget>>,
}

/// Stacks samples into a batch, sampling every frame in parallel.
pub fn batch<B: burn::tensor::backend::Backend>(
    samples: &[Sample],
    config: &PokeNetConfig,
    device: &B::Device,
) -> Batch<B> {
    let frames: Vec<Vec<[f32; 3]>> = samples
        .iter()
        .flat_map(|s| s.frames.iter().cloned())
        .collect();
    Batch {
        input: crate::model::PointInput::new(&frames, samples.len(), config, device),
        targets: samples.iter().map(|s| s.joints.clone()).collect(),
    }
}

/// Reads gravity from a clip's metadata (`gravity_in_clip`: a JSON array of three numbers),
/// where the corpus records it.
fn gravity_of(clip: &pokenet_corpus::Clip) -> Option<[f32; 3]> {
    let v: Vec<f32> = serde_json::from_str(clip.meta.extra.get("gravity_in_clip")?).ok()?;
    (v.len() == 3 && v.iter().all(|x| x.is_finite())).then(|| [v[0], v[1], v[2]])
}

impl Sequence {
    /// From a corpus clip.
    pub fn from_clip(clip: &pokenet_corpus::Clip) -> Self {
        let joints = clip
            .joints
            .iter()
            .enumerate()
            .map(|(j, cj)| SequenceJoint {
                kind: match cj.kind {
                    pokenet_corpus::ClipJointKind::Revolute => JointType::Revolute,
                    pokenet_corpus::ClipJointKind::Prismatic => JointType::Prismatic,
                },
                axis: cj.axis,
                anchor_m: cj.anchor_m,
                states: (0..clip.frames).map(|t| clip.state(t, j)).collect(),
            })
            .collect();
        Self {
            id: clip.meta.clip_id.clone(),
            category: clip.meta.category.clone(),
            split: clip.meta.split.clone(),
            frames: clip.frames,
            points_per_frame: clip.points_per_frame,
            points: clip.points.clone(),
            joints,
            gravity: gravity_of(clip),
        }
    }
}

/// Opens a corpus (checking its format and version).
pub fn open_corpus(dir: &std::path::Path) -> Result<pokenet_corpus::Corpus, ModelError> {
    pokenet_corpus::Corpus::open(dir).map_err(|e| ModelError::Corpus(e.to_string()))
}

/// Reads the clips of one split (all with `None`) in parallel, checking each against the
/// network's sizes; the first bad clip's error names its file.
pub fn load_sequences(
    corpus: &pokenet_corpus::Corpus,
    split: Option<&str>,
    config: &PokeNetConfig,
) -> Result<Vec<Sequence>, ModelError> {
    use rayon::prelude::*;
    let entries: Vec<_> = corpus.clips(split).collect();
    entries
        .par_iter()
        .map(|entry| {
            let clip = corpus
                .read_clip(entry)
                .map_err(|e| ModelError::Corpus(e.to_string()))?;
            let seq = Sequence::from_clip(&clip);
            seq.check_fits(config).map_err(|e| {
                ModelError::Corpus(format!("{e} ({})", corpus.clip_path(entry).display()))
            })?;
            Ok(seq)
        })
        .collect()
}
