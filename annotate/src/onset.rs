//! Motion onsets: when a joint starts moving, and every later operation after a rest.

use serde::{Deserialize, Serialize};

/// How operations are found in a joint's state signal.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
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

/// Finds operations in `states` (only inlier samples count). The first rest state is zero
/// (the states' zero is the first sample).
pub(crate) fn detect(
    states: &[f64],
    inliers: &[bool],
    timestamps_ns: Option<&[i64]>,
    threshold: f64,
    options: &OnsetOptions,
) -> Vec<Operation> {
    let index: Vec<usize> = (0..states.len()).filter(|&i| inliers[i]).collect();
    if index.is_empty() {
        return Vec::new();
    }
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
                let (lo, hi) = window
                    .iter()
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |a, &j| {
                        (a.0.min(states[j]), a.1.max(states[j]))
                    });
                let onset = operations.last().map_or(0, |o: &Operation| o.onset_sample);
                if hi - lo <= threshold && window[0] > onset {
                    #[allow(clippy::cast_precision_loss)]
                    let mean = window.iter().map(|&j| states[j]).sum::<f64>() / rest as f64;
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
        if (states[i] - reference).abs() > threshold {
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

    #[test]
    fn a_single_spike_is_not_an_onset() {
        let mut states = vec![0.0; 50];
        states[10] = 1.0;
        states[11] = 1.0;
        let ops = detect(&states, &[true; 50], None, 0.1, &OnsetOptions::default());
        assert!(ops.is_empty(), "{ops:?}");
    }
}
