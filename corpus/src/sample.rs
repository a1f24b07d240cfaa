//! Temporal sampling (which frames of a take make the clip) and point sampling (which points
//! of a frame).

use pokenet_annotate::Labels;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Time kept before the first operation and after the last one, ns.
pub const LEAD_NS: u64 = 500_000_000;

/// Every joint's states with the gaps (frames where a link was unseen) filled by linear
/// interpolation between the nearest known states before and after; frames before the first
/// or after the last known state stay unknown. Also returns how many states were filled.
#[must_use]
pub fn filled_states(labels: &Labels) -> (Vec<Vec<Option<f64>>>, usize) {
    let ts = &labels.timestamps_ns;
    let mut filled = 0;
    let states = labels
        .joints
        .iter()
        .map(|j| {
            let known: Vec<usize> = (0..j.states.len())
                .filter(|&f| j.states[f].is_some())
                .collect();
            let mut out = j.states.clone();
            for w in known.windows(2) {
                let (a, b) = (w[0], w[1]);
                let (sa, sb) = (j.states[a].unwrap_or(0.0), j.states[b].unwrap_or(0.0));
                for (f, slot) in out.iter_mut().enumerate().take(b).skip(a + 1) {
                    let u = (ts[f] - ts[a]) as f64 / (ts[b] - ts[a]).max(1) as f64;
                    *slot = Some(sa + (sb - sa) * u);
                    filled += 1;
                }
            }
            out
        })
        .collect();
    (states, filled)
}

/// The frames of a clip, as indices into the labels' frames, increasing.
///
/// The window runs from [`LEAD_NS`] before the first operation's onset to [`LEAD_NS`] after
/// the last operation's end (the take's end for one still moving), clamped to the take. Only
/// frames where every joint's state is known (or filled, see [`filled_states`]) are used. The first clip frame is the last usable
/// frame at or before the window's start, the last the first usable at or after its end, so
/// every operation lies inside the clip; the `T − 2` between are the usable frames nearest to
/// evenly spaced times (each used once). Deterministic: no randomness.
pub fn sample_frames(labels: &Labels, t: usize) -> Result<Vec<usize>, String> {
    let ts = &labels.timestamps_ns;
    let (states, _) = filled_states(labels);
    let usable: Vec<usize> = (0..ts.len())
        .filter(|&f| states.iter().all(|s| s[f].is_some()))
        .collect();
    if usable.len() < t {
        return Err(format!(
            "{} frames have every joint's state ({} frames in all); a clip needs {t}",
            usable.len(),
            ts.len()
        ));
    }
    let (first, last) = (ts[usable[0]], ts[*usable.last().unwrap_or(&0)]);
    let onsets = labels
        .joints
        .iter()
        .flat_map(|j| j.operations.iter().map(|o| o.onset_ns));
    let ends = labels
        .joints
        .iter()
        .flat_map(|j| j.operations.iter().map(|o| o.end_ns.unwrap_or(u64::MAX)));
    let start = onsets
        .min()
        .map_or(first, |o| o.saturating_sub(LEAD_NS).max(first));
    let end = ends
        .max()
        .map_or(last, |e| e.saturating_add(LEAD_NS).min(last));
    let a = usable.iter().rposition(|&f| ts[f] <= start).unwrap_or(0);
    let b = usable
        .iter()
        .position(|&f| ts[f] >= end)
        .unwrap_or(usable.len() - 1);
    let inner = &usable[a..=b];
    if inner.len() < t {
        // Too few inside the window: the `t` consecutive usable frames around it.
        let need = t - inner.len();
        let b2 = (b + need.div_ceil(2)).min(usable.len() - 1);
        let a2 = (b2 + 1).saturating_sub(t);
        return Ok(usable[a2..a2 + t].to_vec());
    }
    let (t0, t1) = (ts[inner[0]] as f64, ts[*inner.last().unwrap_or(&0)] as f64);
    let mut chosen = vec![0usize];
    for k in 1..t - 1 {
        let target = t0 + (t1 - t0) * k as f64 / (t - 1) as f64;
        let lo = chosen[k - 1] + 1;
        // Leave room for the frames still to choose.
        let hi = inner.len() - 1 - (t - 1 - k);
        let best = (lo..=hi)
            .min_by(|&x, &y| {
                (ts[inner[x]] as f64 - target)
                    .abs()
                    .total_cmp(&(ts[inner[y]] as f64 - target).abs())
            })
            .unwrap_or(lo);
        chosen.push(best);
    }
    chosen.push(inner.len() - 1);
    Ok(chosen.into_iter().map(|i| inner[i]).collect())
}

/// `n` indices into `0..m` for frame `frame` of clip `clip_id`: a uniform sample without
/// replacement when `m ≥ n` (in increasing order), else every index once and `n − m` more
/// drawn uniformly with replacement. `ChaCha8` seeded by SHA-256 of the seed, clip id and frame.
#[must_use]
pub fn sample_points(m: usize, n: usize, seed: u64, clip_id: &str, frame: usize) -> Vec<usize> {
    use rand::Rng;
    use sha2::{Digest, Sha256};
    let h = Sha256::digest(format!("{seed}:{clip_id}:{frame}").as_bytes());
    let mut s = [0u8; 32];
    s.copy_from_slice(&h);
    let mut rng = ChaCha8Rng::from_seed(s);
    if m == 0 {
        return Vec::new();
    }
    if m >= n {
        let mut v = rand::seq::index::sample(&mut rng, m, n).into_vec();
        v.sort_unstable();
        v
    } else {
        let mut v: Vec<usize> = (0..m).collect();
        v.extend((0..n - m).map(|_| rng.random_range(0..m)));
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn labels(states: Vec<Option<f64>>, onset_ns: u64, end_ns: u64) -> Labels {
        use pokenet_annotate::{JointKind, JointLabel, OperationLabel, Qa, TakeInfo};
        let n = states.len();
        Labels {
            schema: pokenet_annotate::LABELS_SCHEMA.into(),
            schema_version: pokenet_annotate::LABELS_VERSION,
            software: "test".into(),
            inputs: vec![],
            take: TakeInfo {
                object_id: "o".into(),
                category: "c".into(),
                instance: "i".into(),
                take: 1,
                rig_id: "r".into(),
            },
            frame: "cam0_depth".into(),
            timestamps_ns: (0..n as u64).map(|f| 1_000 + f * 100_000_000).collect(),
            links: vec![],
            joints: vec![JointLabel {
                name: "j".into(),
                parent: "base".into(),
                child: "door".into(),
                kind: JointKind::Revolute,
                axis: [0.0, 1.0, 0.0],
                anchor_m: [0.0, 0.0, 1.0],
                axis_sigma_deg: 0.1,
                anchor_sigma_mm: 1.0,
                state_unit: "rad".into(),
                inlier: vec![true; n],
                zero_frame: Some(0),
                states,
                state_sigma: 0.01,
                observed_range: [0.0, 1.0],
                residual_rms_mm: 0.0,
                residual_rms_deg: None,
                outlier_fraction: 0.0,
                bic_margin: None,
                corner_rms_px: None,
                operations: vec![OperationLabel {
                    onset_ns,
                    end_ns: Some(end_ns),
                    from_state: 0.0,
                    to_state: 1.0,
                }],
            }],
            order: vec!["j".into()],
            qa: Qa::default(),
        }
    }

    #[test]
    fn frames_keep_the_operation_inside_and_fill_short_gaps() {
        // 100 frames at 10 Hz, the joint moves from 4.0 s to 6.0 s, unseen at frames 50..=52.
        let mut states: Vec<Option<f64>> = (0..100)
            .map(|f| Some((f64::from(f) / 10.0 - 4.0).clamp(0.0, 2.0) / 2.0))
            .collect();
        for s in &mut states[50..=52] {
            *s = None;
        }
        let l = labels(states, 1_000 + 4_000_000_000, 1_000 + 6_000_000_000);
        let (filled, n) = filled_states(&l);
        assert_eq!(n, 3);
        assert!((filled[0][51].unwrap() - 0.55).abs() < 1e-9);
        let frames = sample_frames(&l, 12).unwrap();
        assert_eq!(frames.len(), 12);
        assert!(frames.windows(2).all(|w| w[0] < w[1]));
        let ts = &l.timestamps_ns;
        assert!(
            ts[frames[0]] <= 1_000 + 3_500_000_000,
            "starts before the onset with the lead"
        );
        assert!(
            ts[frames[11]] >= 1_000 + 6_500_000_000,
            "ends after the operation with the lead"
        );
        // Too few frames with states: a clear reason.
        let short = labels(vec![Some(0.0); 5], 1_000, 2_000);
        assert!(
            sample_frames(&short, 12)
                .unwrap_err()
                .contains("a clip needs 12")
        );
    }

    #[test]
    fn point_sampling_is_seeded_and_covers_small_frames() {
        let a = sample_points(1000, 100, 3, "c", 0);
        assert_eq!(a, sample_points(1000, 100, 3, "c", 0));
        assert_ne!(a, sample_points(1000, 100, 3, "c", 1));
        assert!(a.windows(2).all(|w| w[0] < w[1]));
        let b = sample_points(10, 25, 3, "c", 0);
        assert_eq!(b.len(), 25);
        assert!((0..10).all(|i| b.contains(&i)));
    }
}
