//! Motion onsets: when a joint starts moving, and every later operation after a rest.

use serde::{Deserialize, Serialize};

/// How operations are found in a joint's state signal.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OnsetOptions {
    /// A sample has moved when its state is more than this many state σ from the rest state.
    pub sigmas: f64,
    /// Motion starts when that many consecutive inlier samples have moved; the onset is the
    /// first of them.
    pub hold_samples: usize,
    /// Motion ends (the joint rests) when that many consecutive inlier samples stay within
    /// the threshold of each other.
    pub rest_samples: usize,
    /// Least threshold for a prismatic joint, metres (guards against an over-optimistic σ).
    pub min_threshold_m: f64,
    /// Least threshold for a revolute joint, radians.
    pub min_threshold_rad: f64,
}

impl Default for OnsetOptions {
    fn default() -> Self {
        Self {
            sigmas: 5.0,
            hold_samples: 5,
            rest_samples: 15,
            min_threshold_m: 0.002,
            min_threshold_rad: 0.25_f64.to_radians(),
        }
    }
}

/// One operation of a joint: from the rest it left to the rest it reached.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Operation {
    /// Index of the first sample of the motion.
    pub onset_sample: usize,
    /// Its timestamp, where the track has timestamps.
    pub onset_time_ns: Option<i64>,
    /// Index of the first sample of the rest that ended the motion; `None` when the track
    /// ends while moving.
    pub end_sample: Option<usize>,
    /// Mean state of the rest before the motion (radians or metres).
    pub from_state: f64,
    /// Mean state of the rest after the motion, or the last inlier state when the track ends
    /// while moving.
    pub to_state: f64,
}

/// A sample whose state σ is over this many times the typical one's takes no part in a rest.
pub(crate) const REST_MAX_SCALE: f64 = 3.0;

/// Finds operations in `states` (only inlier samples count). The first rest state is zero
/// (the states' zero is the first sample). `scales` (empty: all 1) say how many times the
/// typical state σ each sample's is: a sample has moved when it is more than `threshold` times
/// its scale from the rest; one over [`REST_MAX_SCALE`] that is off the rest by less than that
/// neither counts nor breaks a run, and rests are judged by samples within it (a far, small
/// marker alone in view scatters by degrees).
pub(crate) fn detect(
    states: &[f64],
    inliers: &[bool],
    scales: &[f64],
    timestamps_ns: Option<&[i64]>,
    threshold: f64,
    options: &OnsetOptions,
) -> Vec<Operation> {
    let index: Vec<usize> = (0..states.len()).filter(|&i| inliers[i]).collect();
    if index.is_empty() {
        return Vec::new();
    }
    let scale = |i: usize| scales.get(i).copied().unwrap_or(1.0).max(1.0);
    let hold = options.hold_samples.max(1);
    let rest = options.rest_samples.max(2);
    let mut operations = Vec::new();
    let mut reference = 0.0;
    let mut moving = false;
    let mut run_start: Option<usize> = None; // position in `index`
    let mut run = 0usize;
    for (k, &i) in index.iter().enumerate() {
        if moving {
            if k + 1 >= rest {
                let window = &index[k + 1 - rest..=k];
                let measured: Vec<f64> = window
                    .iter()
                    .filter(|&&j| scale(j) <= REST_MAX_SCALE)
                    .map(|&j| states[j])
                    .collect();
                let (lo, hi) = measured
                    .iter()
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |a, &q| {
                        (a.0.min(q), a.1.max(q))
                    });
                let onset = operations.last().map_or(0, |o: &Operation| o.onset_sample);
                if 2 * measured.len() >= rest && hi - lo <= threshold && window[0] > onset {
                    #[allow(clippy::cast_precision_loss)]
                    let mean = measured.iter().sum::<f64>() / measured.len() as f64;
                    if let Some(op) = operations.last_mut() {
                        op.end_sample = Some(window[0]);
                        op.to_state = mean;
                    }
                    reference = mean;
                    moving = false;
                    run = 0;
                    run_start = None;
                }
            }
            continue;
        }
        let off = (states[i] - reference).abs();
        if scale(i) > REST_MAX_SCALE && off > threshold && off <= threshold * scale(i) {
            // Off the rest, but within what so poor a view scatters by: neither a move nor a
            // sign of rest, so it neither counts nor breaks a run.
            continue;
        }
        if off > threshold * scale(i) {
            if run == 0 {
                run_start = Some(k);
            }
            run += 1;
            if run >= hold {
                let onset = index[run_start.unwrap_or(k)];
                operations.push(Operation {
                    onset_sample: onset,
                    onset_time_ns: timestamps_ns.map(|t| t[onset]),
                    end_sample: None,
                    from_state: reference,
                    to_state: states[*index.last().unwrap_or(&onset)],
                });
                moving = true;
            }
        } else {
            run = 0;
            run_start = None;
        }
    }
    operations
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_two_operations_separated_by_rest() {
        // rest 0..20, open 20..40 to 1.0, rest 40..70, close 70..90 to 0, rest to 120.
        let mut states = Vec::new();
        for i in 0..120 {
            let f = f64::from(i);
            let q: f64 = match i {
                0..20 => 0.0,
                20..40 => (f - 20.0) / 20.0,
                40..70 => 1.0,
                70..90 => 1.0 - (f - 70.0) / 20.0,
                _ => 0.0,
            };
            // deterministic "noise"
            states.push(q + 0.002 * (f * 1.7).sin());
        }
        let inliers = vec![true; states.len()];
        let times: Vec<i64> = (0..120).map(|i| i * 1000).collect();
        let ops = detect(
            &states,
            &inliers,
            &[],
            Some(&times),
            0.02,
            &OnsetOptions::default(),
        );
        assert_eq!(ops.len(), 2, "{ops:?}");
        assert!((20..=22).contains(&ops[0].onset_sample), "{ops:?}");
        assert_eq!(ops[0].onset_time_ns, Some(times[ops[0].onset_sample]));
        assert!((ops[0].to_state - 1.0).abs() < 0.01, "{ops:?}");
        assert!(ops[0].end_sample.unwrap() <= 41, "{ops:?}");
        assert!((70..=72).contains(&ops[1].onset_sample), "{ops:?}");
        assert!(ops[1].to_state.abs() < 0.01, "{ops:?}");
    }

    /// A still stretch measured ten times worse, scattering by 0.3 (three times the
    /// threshold), starts no operation when its scales say so, and does without them; the
    /// opening after it is found either way, and its rest is judged by the well-measured
    /// samples.
    #[test]
    fn a_stretch_measured_poorly_starts_no_operation() {
        let n = 120;
        let mut states = vec![0.0; n];
        let mut scales = vec![1.0; n];
        for i in 10..50 {
            states[i] = if i % 2 == 0 { 0.3 } else { -0.3 };
            scales[i] = 10.0;
        }
        for (i, q) in states.iter_mut().enumerate().skip(70) {
            *q = (((i - 70) as f64) / 10.0).min(1.0);
        }
        // A poorly measured sample in the final rest, far off.
        states[85] = 1.5;
        scales[85] = 10.0;
        let inliers = vec![true; n];
        let options = OnsetOptions::default();
        let plain = detect(&states, &inliers, &[], None, 0.1, &options);
        assert_eq!(plain[0].onset_sample, 10, "{plain:?}");
        let ops = detect(&states, &inliers, &scales, None, 0.1, &options);
        assert_eq!(ops.len(), 1, "{ops:?}");
        assert_eq!(ops[0].onset_sample, 72, "{ops:?}");
        assert!((ops[0].to_state - 1.0).abs() < 0.01, "{ops:?}");
        assert_eq!(ops[0].end_sample, Some(79), "{ops:?}");
        let unscaled_rest = detect(&states, &inliers, &[], None, 0.1, &options);
        assert!(
            unscaled_rest.iter().any(|o| o.end_sample == Some(86)),
            "{unscaled_rest:?}"
        );
    }

    /// A pull whose every other view is measured forty times worse (a hand over the drawer's
    /// only marker): those views neither count as moved nor break the run of the ones that
    /// did, so the onset is where the pull starts, not where it ends (the virtual lab's
    /// washing_machine-0006 detergent drawer, whose rest then took in half the pull).
    #[test]
    fn poorly_measured_views_in_a_motion_do_not_delay_its_onset() {
        let n = 100;
        let states: Vec<f64> = (0..n)
            .map(|i: usize| (i.saturating_sub(20) as f64 * 0.05).min(2.0))
            .collect();
        let scales: Vec<f64> = (0..n)
            .map(|i| {
                if (20..60).contains(&i) && i % 2 == 1 {
                    40.0
                } else {
                    1.0
                }
            })
            .collect();
        let ops = detect(
            &states,
            &vec![true; n],
            &scales,
            None,
            0.1,
            &OnsetOptions::default(),
        );
        assert_eq!(ops.len(), 1, "{ops:?}");
        assert!((22..=26).contains(&ops[0].onset_sample), "{ops:?}");
        assert!((ops[0].to_state - 2.0).abs() < 0.01, "{ops:?}");
    }

    #[test]
    fn a_single_spike_is_not_an_onset() {
        let mut states = vec![0.0; 50];
        states[10] = 1.0;
        states[11] = 1.0;
        let ops = detect(
            &states,
            &[true; 50],
            &[],
            None,
            0.1,
            &OnsetOptions::default(),
        );
        assert!(ops.is_empty(), "{ops:?}");
    }
}
