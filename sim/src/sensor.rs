//! Sensor models: what a consumer colour sensor and an active-stereo depth sensor do to the
//! ideal image.
//!
//! **Colour**: exposure and vignetting scale the linear radiance, a Gaussian blur stands for
//! defocus and motion, then signal-dependent noise (read noise plus shot noise, variance
//! `read² + gain·signal` in linear digital numbers), an sRGB-like gamma and 8-bit quantisation.
//!
//! **Depth** (active stereo, like RealSense D4xx): depth is converted to disparity
//! `d = f·b / z`, disturbed by Gaussian noise of `σ_d` pixels and quantised to sub-pixel steps,
//! so the depth error grows with `z²` (`σ_z ≈ z² σ_d / (f b)`). Readings drop out at depth edges
//! (more on the far side, where the projector's shadow falls), at grazing angles, at random, and
//! outside the working range; what remains is rounded to millimetres (`16UC1`, 0 = no reading).
//!
//! Randomness is drawn per image row from `ChaCha8` seeded by `(seed, stream, frame, row)`, so
//! output does not depend on thread scheduling.

use std::sync::LazyLock;

use opencv::core::{Mat, Size};
use opencv::prelude::*;
use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::SimError;
use crate::render::RenderedView;

/// The colour sensor.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ColorSensorConfig {
    /// Read noise, linear digital numbers (of 255).
    pub read_noise_dn: f32,
    /// Shot-noise gain: variance added per linear DN of signal.
    pub shot_gain: f32,
    /// Blur (Gaussian σ, pixels) range per take.
    pub blur_sigma_px: [f32; 2],
    /// Vignetting: relative fall-off at the image corners.
    pub vignetting: f32,
    /// Exposure range per take (linear gain).
    pub exposure: [f32; 2],
    /// Whether the output is sRGB-encoded, as consumer cameras deliver it (else linear).
    pub srgb: bool,
}

impl Default for ColorSensorConfig {
    fn default() -> Self {
        Self {
            read_noise_dn: 1.5,
            shot_gain: 0.25,
            blur_sigma_px: [0.5, 1.0],
            vignetting: 0.25,
            exposure: [0.85, 1.2],
            srgb: true,
        }
    }
}

impl ColorSensorConfig {
    /// A sensor with no noise, blur or vignetting and a linear response, so a pixel's value is
    /// exactly its mean radiance (for exact tests: sRGB encoding moves the 50 % level of
    /// anti-aliased edges).
    #[must_use]
    pub fn ideal() -> Self {
        Self {
            read_noise_dn: 0.0,
            shot_gain: 0.0,
            blur_sigma_px: [0.0, 0.0],
            vignetting: 0.0,
            exposure: [1.0, 1.0],
            srgb: false,
        }
    }
}

/// The depth sensor.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DepthSensorConfig {
    /// Stereo baseline, metres.
    pub baseline_m: f64,
    /// Disparity noise (1σ), pixels.
    pub disparity_noise_px: f64,
    /// Disparity quantisation step, pixels (0 = none).
    pub disparity_step_px: f64,
    /// Nearest reading, metres.
    pub min_range_m: f64,
    /// Farthest reading, metres.
    pub max_range_m: f64,
    /// Relative depth jump that makes an edge.
    pub edge_jump: f64,
    /// Dropout probability on the far side of an edge.
    pub edge_dropout_far: f64,
    /// Dropout probability on the near side of an edge.
    pub edge_dropout_near: f64,
    /// Incidence angle where grazing dropouts start, degrees.
    pub grazing_start_deg: f64,
    /// Incidence angle beyond which nothing is read, degrees.
    pub grazing_full_deg: f64,
    /// Random dropout probability per pixel.
    pub random_dropout: f64,
}

impl Default for DepthSensorConfig {
    fn default() -> Self {
        Self {
            baseline_m: 0.05,
            disparity_noise_px: 0.06,
            disparity_step_px: 1.0 / 32.0,
            min_range_m: 0.2,
            max_range_m: 6.0,
            edge_jump: 0.03,
            edge_dropout_far: 0.7,
            edge_dropout_near: 0.25,
            grazing_start_deg: 72.0,
            grazing_full_deg: 84.0,
            random_dropout: 0.002,
        }
    }
}

impl DepthSensorConfig {
    /// A depth sensor without noise, quantisation beyond millimetres, or dropouts.
    #[must_use]
    pub fn ideal() -> Self {
        Self {
            disparity_noise_px: 0.0,
            disparity_step_px: 0.0,
            edge_dropout_far: 0.0,
            edge_dropout_near: 0.0,
            grazing_start_deg: 90.0,
            grazing_full_deg: 90.0,
            random_dropout: 0.0,
            min_range_m: 0.05,
            max_range_m: 60.0,
            ..Self::default()
        }
    }

    /// The modelled 1σ depth error at `z_m` for a camera of focal length `focal_px`.
    #[must_use]
    pub fn sigma_z_m(&self, z_m: f64, focal_px: f64) -> f64 {
        z_m * z_m * self.disparity_noise_px / (focal_px * self.baseline_m)
    }

    /// Checks the figures; errors name the field.
    pub fn validate(&self) -> Result<(), SimError> {
        let bad =
            |f: &str, why: &str| Err(SimError::InvalidConfig(format!("depth_sensor.{f}: {why}")));
        if !(self.baseline_m > 0.001 && self.baseline_m < 1.0) {
            return bad("baseline_m", "must be between 1 mm and 1 m");
        }
        if !(self.min_range_m > 0.0
            && self.max_range_m > self.min_range_m
            && self.max_range_m <= 65.0)
        {
            return bad(
                "max_range_m",
                "the range must satisfy 0 < min < max ≤ 65 m (16-bit millimetres)",
            );
        }
        for (f, p) in [
            ("edge_dropout_far", self.edge_dropout_far),
            ("edge_dropout_near", self.edge_dropout_near),
            ("random_dropout", self.random_dropout),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return bad(f, "is a probability in [0, 1]");
            }
        }
        if self.disparity_noise_px < 0.0 || self.disparity_step_px < 0.0 {
            return bad("disparity_noise_px", "noise and step must not be negative");
        }
        Ok(())
    }
}

/// Length of the pool of Gaussian samples (a power of two).
const POOL_LEN: usize = 1 << 23;

/// Steps per standard deviation of the pooled noise samples.
const POOL_STEPS_PER_SIGMA: f32 = 16.0;

/// A fixed pool of standard-normal samples (Box–Muller on `ChaCha8`), stored as `i8` in steps of
/// σ/16 (±7.9σ). Each image reads its noise from the pool at a random offset drawn from
/// `(seed, stream, frame)`: a contiguous read per row, a quarter of the memory traffic of `f32`,
/// instead of a random draw per pixel (the noise pass is memory-bound). Two frames see the same
/// samples only at unrelated pixel positions, so no pattern is visible.
static NOISE_POOL: LazyLock<Vec<i8>> = LazyLock::new(|| {
    let mut rng = ChaCha8Rng::seed_from_u64(0x006e_6f69_7365);
    let mut pool = Vec::with_capacity(POOL_LEN);
    while pool.len() < POOL_LEN {
        let u1 = (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
        let u2 = (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
        let r = (-2.0 * (u1.max(f64::MIN_POSITIVE)).ln()).sqrt();
        let (s, c) = (std::f64::consts::TAU * u2).sin_cos();
        for v in [r * c, r * s] {
            pool.push(
                (v * f64::from(POOL_STEPS_PER_SIGMA))
                    .round()
                    .clamp(-127.0, 127.0) as i8,
            );
        }
    }
    pool
});

/// The pool offset of one image: where its `len` samples start.
fn pool_offset(seed: (u64, u64, u64), len: usize) -> usize {
    let mut rng = row_rng(seed.0, seed.1, seed.2, u64::MAX);
    let span = POOL_LEN.saturating_sub(len).max(1);
    (rng.next_u64() % span as u64) as usize
}

fn row_rng(seed: u64, stream: u64, frame: u64, row: u64) -> ChaCha8Rng {
    let mut key = [0u8; 32];
    key[..8].copy_from_slice(&seed.to_le_bytes());
    key[8..16].copy_from_slice(&stream.to_le_bytes());
    key[16..24].copy_from_slice(&frame.to_le_bytes());
    key[24..].copy_from_slice(&row.to_le_bytes());
    ChaCha8Rng::from_seed(key)
}

/// Entries of the gamma table: linear values `0 .. 2` in steps of `1 / LUT_SCALE`.
const GAMMA_STEPS: usize = 4096;
const LUT_SCALE: f32 = 2048.0;

/// Linear value to 8-bit sRGB code.
static GAMMA_LUT: LazyLock<Vec<u8>> = LazyLock::new(|| {
    (0..GAMMA_STEPS)
        .map(|i| {
            let v = (i as f64 + 0.5) / f64::from(LUT_SCALE);
            let s = if v <= 0.003_130_8 {
                12.92 * v
            } else {
                1.055 * v.powf(1.0 / 2.4) - 0.055
            };
            (s * 255.0).round().clamp(0.0, 255.0) as u8
        })
        .collect()
});

/// Linear value to 8-bit linear code.
static LINEAR_LUT: LazyLock<Vec<u8>> = LazyLock::new(|| {
    (0..GAMMA_STEPS)
        .map(|i| {
            ((i as f64 + 0.5) / f64::from(LUT_SCALE) * 255.0)
                .round()
                .clamp(0.0, 255.0) as u8
        })
        .collect()
});

/// Per-take choices of the colour sensor.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct ColorTakeSettings {
    /// Gaussian blur σ in pixels (0 = none).
    pub blur_sigma_px: f32,
    /// Linear exposure gain.
    pub exposure: f32,
}

/// Turns a rendered radiance image into the 8-bit RGB a colour camera delivers.
pub fn color_image(
    view: &RenderedView,
    config: &ColorSensorConfig,
    settings: &ColorTakeSettings,
    flicker: f32,
    seed: (u64, u64, u64),
    out: &mut Vec<u8>,
) -> Result<(), SimError> {
    let (w, h) = (view.width, view.height);
    let gain = settings.exposure * flicker;
    if view.radiance.len() != w * h {
        return Err(SimError::InvalidConfig(
            "colour sensor given a view without radiance".into(),
        ));
    }
    let blurred = if settings.blur_sigma_px > 0.05 {
        let src =
            Mat::new_rows_cols_with_data(h as i32, (w * 3) as i32, view.radiance.as_flattened())
                .map_err(|e| SimError::OpenCv(format!("Mat from radiance: {e}")))?;
        let src = src
            .reshape(3, h as i32)
            .map_err(|e| SimError::OpenCv(format!("Mat::reshape: {e}")))?;
        let mut dst = Mat::default();
        let s = f64::from(settings.blur_sigma_px);
        // A kernel of ±2.5σ holds 98.8% of the weight; OpenCV's default (±4σ) costs 60% more.
        let k = 2 * (2.5 * s).ceil() as i32 + 1;
        opencv::imgproc::gaussian_blur(
            &src,
            &mut dst,
            Size::new(k, k),
            s,
            s,
            opencv::core::BORDER_REFLECT_101,
        )
        .map_err(|e| SimError::OpenCv(format!("GaussianBlur: {e}")))?;
        Some(dst)
    } else {
        None
    };
    let flat;
    let radiance: &[f32] = match &blurred {
        Some(m) => {
            flat = m
                .reshape(1, h as i32)
                .map_err(|e| SimError::OpenCv(format!("Mat::reshape: {e}")))?;
            flat.data_typed::<f32>()
                .map_err(|e| SimError::OpenCv(format!("Mat data: {e}")))?
        }
        None => view.radiance.as_flattened(),
    };
    let n = w * h * 3;
    if n > POOL_LEN {
        return Err(SimError::InvalidConfig(format!(
            "colour image {w}x{h} is larger than the noise pool"
        )));
    }
    let pool = &NOISE_POOL[pool_offset(seed, n)..];
    let ctx = ColorRow {
        gamma: if config.srgb { &GAMMA_LUT } else { &LINEAR_LUT },
        width: w,
        cx: (w as f32 - 1.0) / 2.0,
        cy: (h as f32 - 1.0) / 2.0,
        vignetting: config.vignetting,
        gain: gain * LUT_SCALE,
        // Variance in LUT units²: read² + gain · signal, with signal in LUT units.
        // σ² in LUT units², scaled so that σ multiplies pool samples in steps of σ/16.
        var0: (config.read_noise_dn / 255.0 * LUT_SCALE / POOL_STEPS_PER_SIGMA).powi(2),
        var1: config.shot_gain / 255.0 * LUT_SCALE / POOL_STEPS_PER_SIGMA.powi(2),
    };
    out.resize(n, 0);
    out.par_chunks_mut(w * 3)
        .zip(radiance.par_chunks(w * 3))
        .zip(pool.par_chunks(w * 3))
        .enumerate()
        .for_each(|(y, ((row, src), noise))| ctx.row(y, src, noise, row));
    Ok(())
}

struct ColorRow<'a> {
    gamma: &'a [u8],
    width: usize,
    cx: f32,
    cy: f32,
    vignetting: f32,
    gain: f32,
    var0: f32,
    var1: f32,
}

impl ColorRow<'_> {
    fn row(&self, y: usize, src: &[f32], noise: &[i8], row: &mut [u8]) {
        let r2max = self.cx * self.cx + self.cy * self.cy;
        let dy = y as f32 - self.cy;
        let max = (GAMMA_STEPS - 1) as f32;
        // Per-pixel gain (exposure × vignetting), then the noisy linear signal in LUT units in
        // one flat pass that vectorises, then the gamma table.
        let mut scale = vec![0.0f32; self.width];
        for (x, s) in scale.iter_mut().enumerate() {
            let dx = x as f32 - self.cx;
            *s = self.gain * (1.0 - self.vignetting * (dx * dx + dy * dy) / r2max);
        }
        let mut lin = vec![0.0f32; self.width * 3];
        for (((l, s), n), k) in lin
            .chunks_exact_mut(3)
            .zip(src.chunks_exact(3))
            .zip(noise.chunks_exact(3))
            .zip(&scale)
        {
            for c in 0..3 {
                let v = (s[c] * k).max(0.0);
                l[c] = (v + f32::from(n[c]) * (self.var0 + self.var1 * v).sqrt()).clamp(0.0, max);
            }
        }
        for (o, l) in row.iter_mut().zip(&lin) {
            *o = self.gamma[*l as u32 as usize];
        }
    }
}

/// Turns a rendered depth image into the `16UC1` millimetres a depth camera delivers.
pub fn depth_image(
    view: &RenderedView,
    config: &DepthSensorConfig,
    focal_px: f64,
    seed: (u64, u64, u64),
    out: &mut Vec<u16>,
) {
    let (w, h) = (view.width, view.height);
    let pool = &NOISE_POOL[pool_offset(seed, w * h)..];
    let fb = (focal_px * config.baseline_m) as f32;
    let noise_px = config.disparity_noise_px as f32 / POOL_STEPS_PER_SIGMA;
    let step = config.disparity_step_px as f32;
    let (min_z, max_z) = (config.min_range_m as f32, config.max_range_m as f32);
    let jump = config.edge_jump as f32;
    let cos_start = config.grazing_start_deg.to_radians().cos() as f32;
    let cos_full = config.grazing_full_deg.to_radians().cos() as f32;
    let depth = &view.depth_m;
    let incidence = &view.incidence_cos;
    out.resize(w * h, 0);
    out.par_chunks_mut(w)
        .zip(pool.par_chunks(w))
        .enumerate()
        .for_each(|(y, (row, noise))| {
            let mut rng = row_rng(seed.0, seed.1, seed.2, y as u64);
            let zrow = &depth[y * w..(y + 1) * w];
            let up = (y > 0).then(|| &depth[(y - 1) * w..y * w]);
            let down = (y + 1 < h).then(|| &depth[(y + 1) * w..(y + 2) * w]);
            for x in 0..w {
                let z = zrow[x];
                let u = (rng.next_u32() as f32) * (1.0 / 4_294_967_296.0);
                if !(z >= min_z && z <= max_z) {
                    row[x] = 0;
                    continue;
                }
                // Depth edges: a jump to a 4-neighbour; a neighbour without reading counts as far.
                let left = if x > 0 { zrow[x - 1] } else { z };
                let right = if x + 1 < w { zrow[x + 1] } else { z };
                let above = up.map_or(z, |r| r[x]);
                let below = down.map_or(z, |r| r[x]);
                let (lo, hi) = (z * (1.0 - jump), z * (1.0 + jump));
                let is_far = |zn: f32| zn > 0.0 && zn < lo;
                let is_near = |zn: f32| zn <= 0.0 || zn > hi;
                let far_side = is_far(left) || is_far(right) || is_far(above) || is_far(below);
                let near_side = is_near(left) || is_near(right) || is_near(above) || is_near(below);
                let mut p_drop = config.random_dropout as f32;
                if far_side {
                    p_drop = p_drop.max(config.edge_dropout_far as f32);
                } else if near_side {
                    p_drop = p_drop.max(config.edge_dropout_near as f32);
                }
                let c = incidence[y * w + x];
                if c < cos_start {
                    let t = if cos_start > cos_full {
                        (cos_start - c) / (cos_start - cos_full)
                    } else {
                        1.0
                    };
                    p_drop = p_drop.max(t.clamp(0.0, 1.0));
                }
                if u < p_drop {
                    row[x] = 0;
                    continue;
                }
                let mut d = fb / z + f32::from(noise[x]) * noise_px;
                if step > 0.0 {
                    // d > 0 here, so truncation is rounding down.
                    d = ((d / step + 0.5).max(0.0) as u32) as f32 * step;
                }
                let zn = fb / d;
                row[x] = if d > 0.0 && zn <= max_z && zn >= min_z {
                    (zn * 1000.0 + 0.5) as u16
                } else {
                    0
                };
            }
        });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_pool_is_standard_normal() {
        let pool = &*NOISE_POOL;
        let n = pool.len() as f64;
        let sigma = f64::from(POOL_STEPS_PER_SIGMA);
        let mean: f64 = pool.iter().map(|&v| f64::from(v) / sigma).sum::<f64>() / n;
        let var: f64 = pool
            .iter()
            .map(|&v| (f64::from(v) / sigma).powi(2))
            .sum::<f64>()
            / n;
        let beyond3: f64 = pool
            .iter()
            .filter(|&&v| f64::from(v).abs() > 3.0 * sigma)
            .count() as f64
            / n;
        assert!(mean.abs() < 1e-3, "mean {mean}");
        // Rounding to σ/16 adds 1/(12·16²) of variance.
        assert!((var - 1.0 - 1.0 / 3072.0).abs() < 2e-3, "variance {var}");
        assert!((beyond3 - 0.0027).abs() < 0.0003, "tail mass {beyond3}");
    }

    #[test]
    fn depth_noise_grows_with_z_squared() {
        let config = DepthSensorConfig {
            random_dropout: 0.0,
            ..DepthSensorConfig::default()
        };
        let f = 430.0;
        for z in [0.8f32, 1.6, 3.2] {
            let view = RenderedView {
                width: 200,
                height: 200,
                depth_m: vec![z; 40_000],
                incidence_cos: vec![1.0; 40_000],
                labels: vec![10; 40_000],
                radiance: Vec::new(),
            };
            let mut out = Vec::new();
            depth_image(&view, &config, f, (1, 2, 3), &mut out);
            let errs: Vec<f64> = out
                .iter()
                .map(|&mm| f64::from(mm) / 1000.0 - f64::from(z))
                .collect();
            let rms = (errs.iter().map(|e| e * e).sum::<f64>() / errs.len() as f64).sqrt();
            let expected = config.sigma_z_m(f64::from(z), f);
            // Quantisation adds a little on top of the disparity noise.
            assert!(
                rms > 0.85 * expected && rms < 1.35 * expected + 0.0005,
                "z {z}: rms {rms}, model {expected}"
            );
        }
    }

    #[test]
    fn grazing_surfaces_and_far_edges_drop_out() {
        let config = DepthSensorConfig::default();
        let w = 100;
        let mut depth = vec![1.0f32; w * w];
        let mut incidence = vec![1.0f32; w * w];
        for y in 0..w {
            for x in 50..w {
                depth[y * w + x] = 2.0;
            }
            for x in 0..10 {
                incidence[y * w + x] = 0.05;
            }
        }
        let view = RenderedView {
            width: w,
            height: w,
            depth_m: depth,
            incidence_cos: incidence,
            labels: vec![10; w * w],
            radiance: Vec::new(),
        };
        let mut out = Vec::new();
        depth_image(&view, &config, 430.0, (9, 9, 9), &mut out);
        let column_valid = |x: usize| (0..w).filter(|&y| out[y * w + x] > 0).count();
        assert_eq!(column_valid(5), 0, "grazing");
        assert!(
            column_valid(50) < 50,
            "far side of the edge: {}",
            column_valid(50)
        );
        assert!(column_valid(30) > 95);
    }
}
