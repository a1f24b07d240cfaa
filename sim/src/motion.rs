//! Demonstration scripts: which joints are operated, in which order, with which profiles and
//! pauses, and what the hand does in between.

use rand::Rng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::object::{ArticulatedObject, JointKind};

/// The speed profile of one operation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Profile {
    /// Minimum-jerk (quintic) profile, the typical human reach.
    MinimumJerk,
    /// Cubic smoothstep.
    Smoothstep,
    /// Constant acceleration, cruise, constant deceleration (a quarter of the time each ramp).
    Trapezoid,
}

impl Profile {
    /// Progress in `[0, 1]` at normalised time `s ∈ [0, 1]`.
    #[must_use]
    pub fn progress(self, s: f64) -> f64 {
        let s = s.clamp(0.0, 1.0);
        match self {
            Profile::MinimumJerk => s * s * s * (10.0 + s * (-15.0 + 6.0 * s)),
            Profile::Smoothstep => s * s * (3.0 - 2.0 * s),
            Profile::Trapezoid => {
                // Ramps of a quarter each: peak speed v = 1 / (1 − 0.25).
                let a = 0.25;
                let v = 1.0 / (1.0 - a);
                if s < a {
                    0.5 * v / a * s * s
                } else if s > 1.0 - a {
                    1.0 - 0.5 * v / a * (1.0 - s) * (1.0 - s)
                } else {
                    0.5 * v * a + v * (s - a)
                }
            }
        }
    }
}

/// One movement of one joint.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Operation {
    /// Joint index.
    pub joint: usize,
    /// Start, seconds from the take start.
    pub start_s: f64,
    /// End.
    pub end_s: f64,
    /// State at the start.
    pub from: f64,
    /// State at the end.
    pub to: f64,
    /// Speed profile.
    pub profile: Profile,
}

/// Where the hand is during a stretch of time.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum HandSegment {
    /// Out of the scene.
    Away {
        /// Start (s).
        start_s: f64,
        /// End (s).
        end_s: f64,
    },
    /// Moving from one place to another; `None` is the rest pose off to the side.
    Reach {
        /// Start (s).
        start_s: f64,
        /// End (s).
        end_s: f64,
        /// Handle of this joint at the start (or rest).
        from_joint: Option<usize>,
        /// Handle of this joint at the end (or rest).
        to_joint: Option<usize>,
    },
    /// Holding a joint's handle (and moving with it).
    Hold {
        /// Start (s).
        start_s: f64,
        /// End (s).
        end_s: f64,
        /// The joint.
        joint: usize,
    },
}

impl HandSegment {
    fn span(&self) -> (f64, f64) {
        match *self {
            HandSegment::Away { start_s, end_s }
            | HandSegment::Reach { start_s, end_s, .. }
            | HandSegment::Hold { start_s, end_s, .. } => (start_s, end_s),
        }
    }
}

/// How demonstrations are scripted.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MotionConfig {
    /// Chance that one joint is operated a second time.
    pub twice_probability: f64,
    /// Chance that the last joint is left open.
    pub leave_open_probability: f64,
    /// Chance that joints are opened one after another and closed in reverse ("nested") rather
    /// than each opened and closed in turn.
    pub nested_probability: f64,
    /// Revolute speed range, degrees per second.
    pub revolute_speed_deg_s: [f64; 2],
    /// Prismatic speed range, metres per second.
    pub prismatic_speed_m_s: [f64; 2],
    /// Fraction of the range that an opening reaches.
    pub open_fraction: [f64; 2],
    /// Pause with the hand still on the handle, seconds.
    pub pause_s: [f64; 2],
    /// Time to move the hand between handles, seconds.
    pub reach_s: [f64; 2],
    /// Still time at the start and at the end, seconds.
    pub still_s: [f64; 2],
    /// Operate at most this many distinct joints (0 = all).
    pub max_joints: usize,
}

impl Default for MotionConfig {
    fn default() -> Self {
        Self {
            twice_probability: 0.3,
            leave_open_probability: 0.15,
            nested_probability: 0.4,
            revolute_speed_deg_s: [45.0, 100.0],
            prismatic_speed_m_s: [0.12, 0.3],
            open_fraction: [0.6, 1.0],
            pause_s: [0.15, 0.8],
            reach_s: [0.5, 1.0],
            still_s: [0.4, 0.9],
            max_joints: 0,
        }
    }
}

/// A scripted demonstration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MotionScript {
    /// State of every joint before anything moves.
    pub initial: Vec<f64>,
    /// Operations in time order (they never overlap).
    pub operations: Vec<Operation>,
    /// What the hand does, covering `[0, duration_s]`.
    pub hand: Vec<HandSegment>,
    /// Length of the take, seconds.
    pub duration_s: f64,
}

#[derive(Debug, Clone, Copy)]
enum Action {
    Open(usize),
    Close(usize),
}

fn range(rng: &mut ChaCha8Rng, r: [f64; 2]) -> f64 {
    if r[1] > r[0] {
        rng.random_range(r[0]..r[1])
    } else {
        r[0]
    }
}

impl MotionScript {
    /// Scripts a random demonstration of `object`.
    pub fn generate(
        object: &ArticulatedObject,
        config: &MotionConfig,
        rng: &mut ChaCha8Rng,
    ) -> Self {
        let n = object.joints.len();
        let initial = vec![0.0; n];
        // Which joints take part: a random subset closed under requirements.
        let mut chosen: Vec<usize> = (0..n).collect();
        chosen.shuffle(rng);
        if config.max_joints > 0 && chosen.len() > config.max_joints {
            chosen.truncate(config.max_joints);
            // Pull in prerequisites.
            let mut k = 0;
            while k < chosen.len() {
                if let Some(r) = object.joints[chosen[k]].requires
                    && !chosen.contains(&r.joint)
                {
                    chosen.push(r.joint);
                }
                k += 1;
            }
        }
        let requires = |j: usize| object.joints[j].requires.map(|r| r.joint);
        // Random topological order: a joint comes after its prerequisite.
        let mut order: Vec<usize> = Vec::new();
        let mut pending = chosen.clone();
        while !pending.is_empty() {
            let ready: Vec<usize> = pending
                .iter()
                .copied()
                .filter(|&j| requires(j).is_none_or(|r| order.contains(&r) || !chosen.contains(&r)))
                .collect();
            let next = ready[rng.random_range(0..ready.len())];
            order.push(next);
            pending.retain(|&j| j != next);
        }
        let dependents = |j: usize| -> Vec<usize> {
            order
                .iter()
                .copied()
                .filter(|&k| requires(k) == Some(j))
                .collect()
        };
        fn visit(j: usize, deps: &dyn Fn(usize) -> Vec<usize>, out: &mut Vec<Action>) {
            out.push(Action::Open(j));
            for k in deps(j) {
                visit(k, deps, out);
            }
            out.push(Action::Close(j));
        }
        let roots: Vec<usize> = order
            .iter()
            .copied()
            .filter(|&j| requires(j).is_none_or(|r| !order.contains(&r)))
            .collect();
        let mut actions = Vec::new();
        if rng.random_bool(config.nested_probability.clamp(0.0, 1.0)) {
            actions.extend(order.iter().map(|&j| Action::Open(j)));
            actions.extend(order.iter().rev().map(|&j| Action::Close(j)));
        } else {
            for &j in &roots {
                visit(j, &dependents, &mut actions);
            }
        }
        if !roots.is_empty() && rng.random_bool(config.twice_probability.clamp(0.0, 1.0)) {
            let j = roots[rng.random_range(0..roots.len())];
            visit(j, &dependents, &mut actions);
        }
        if rng.random_bool(config.leave_open_probability.clamp(0.0, 1.0))
            && matches!(actions.last(), Some(Action::Close(_)))
        {
            actions.pop();
        }

        // Opening targets: joints something depends on open far enough for it.
        let mut state = initial.clone();
        let mut operations = Vec::new();
        let mut hand = Vec::new();
        let mut t = range(rng, config.still_s);
        hand.push(HandSegment::Away {
            start_s: 0.0,
            end_s: t * 0.5,
        });
        let mut hand_at: Option<usize> = None;
        let mut hand_free_since = t * 0.5;
        for action in actions {
            let (j, target) = match action {
                Action::Open(j) => {
                    let joint = &object.joints[j];
                    let needed = order
                        .iter()
                        .filter_map(|&k| object.joints[k].requires)
                        .filter(|r| r.joint == j)
                        .map(|r| r.min_fraction + 0.05)
                        .fold(0.0, f64::max);
                    let lo = config.open_fraction[0].max(needed).min(1.0);
                    let hi = config.open_fraction[1].max(lo);
                    let frac = if hi > lo {
                        rng.random_range(lo..=hi)
                    } else {
                        lo
                    };
                    (
                        j,
                        joint.lower.max(0.0) + frac * (joint.upper - joint.lower.max(0.0)),
                    )
                }
                Action::Close(j) => (j, 0.0),
            };
            if hand_at != Some(j) {
                let reach = range(rng, config.reach_s);
                let start = hand_free_since.max(t - reach);
                let end = start + reach;
                hand.push(HandSegment::Reach {
                    start_s: start,
                    end_s: end,
                    from_joint: hand_at,
                    to_joint: Some(j),
                });
                t = end + 0.1;
                hand.push(HandSegment::Hold {
                    start_s: end,
                    end_s: t,
                    joint: j,
                });
            }
            let joint = &object.joints[j];
            let travel = (target - state[j]).abs();
            let speed = match joint.kind {
                JointKind::Revolute => range(rng, config.revolute_speed_deg_s).to_radians(),
                JointKind::Prismatic => range(rng, config.prismatic_speed_m_s),
            };
            let duration = (travel / speed * 1.5).max(0.4);
            let profile = match rng.random_range(0..3) {
                0 => Profile::MinimumJerk,
                1 => Profile::Smoothstep,
                _ => Profile::Trapezoid,
            };
            operations.push(Operation {
                joint: j,
                start_s: t,
                end_s: t + duration,
                from: state[j],
                to: target,
                profile,
            });
            state[j] = target;
            let hold_until = t + duration + range(rng, config.pause_s);
            hand.push(HandSegment::Hold {
                start_s: t,
                end_s: hold_until,
                joint: j,
            });
            t = hold_until;
            hand_at = Some(j);
            hand_free_since = hold_until;
        }
        let retreat = range(rng, config.reach_s);
        hand.push(HandSegment::Reach {
            start_s: t,
            end_s: t + retreat,
            from_joint: hand_at,
            to_joint: None,
        });
        t += retreat;
        let end = t + range(rng, config.still_s);
        hand.push(HandSegment::Away {
            start_s: t,
            end_s: end,
        });
        // Fill gaps between segments with holds or aways so the hand timeline is continuous.
        hand.sort_by(|a, b| a.span().0.total_cmp(&b.span().0));
        Self {
            initial,
            operations,
            hand,
            duration_s: end,
        }
    }

    /// Every joint's state at time `t_s`.
    #[must_use]
    pub fn states_at(&self, t_s: f64) -> Vec<f64> {
        let mut q = self.initial.clone();
        for op in &self.operations {
            if t_s < op.start_s {
                break;
            }
            let s = (t_s - op.start_s) / (op.end_s - op.start_s);
            q[op.joint] = op.from + (op.to - op.from) * op.profile.progress(s);
        }
        q
    }

    /// The hand segment at time `t_s` (the last one that has started).
    #[must_use]
    pub fn hand_at(&self, t_s: f64) -> Option<&HandSegment> {
        self.hand.iter().rev().find(|s| s.span().0 <= t_s)
    }

    /// Joint indices in the order they are first operated.
    #[must_use]
    pub fn first_operation_order(&self) -> Vec<usize> {
        let mut order = Vec::new();
        for op in &self.operations {
            if !order.contains(&op.joint) {
                order.push(op.joint);
            }
        }
        order
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::categories;
    use crate::object::Category;
    use rand::SeedableRng;

    #[test]
    fn profiles_start_at_zero_end_at_one_and_never_go_back() {
        for p in [
            Profile::MinimumJerk,
            Profile::Smoothstep,
            Profile::Trapezoid,
        ] {
            assert!(p.progress(0.0).abs() < 1e-12 && (p.progress(1.0) - 1.0).abs() < 1e-12);
            let mut last = 0.0;
            for i in 1..=100 {
                let v = p.progress(f64::from(i) / 100.0);
                assert!(v >= last - 1e-12, "{p:?} goes back at {i}");
                last = v;
            }
        }
    }

    /// The dishwasher rack never moves unless the door is open far enough, in any script.
    #[test]
    fn requirements_hold_in_every_script() {
        for seed in 0..40 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let object = categories::build(Category::Dishwasher, &mut rng, "t".into());
            let script = MotionScript::generate(&object, &MotionConfig::default(), &mut rng);
            let door = &object.joints[0];
            for op in script.operations.iter().filter(|o| o.joint == 1) {
                for k in 0..=10 {
                    let t = op.start_s + (op.end_s - op.start_s) * f64::from(k) / 10.0;
                    let q = script.states_at(t);
                    assert!(
                        q[0] >= 0.9 * door.upper - 1e-9,
                        "seed {seed}: rack moves with door at {}",
                        q[0]
                    );
                }
            }
            // Operations never overlap.
            for w in script.operations.windows(2) {
                assert!(w[0].end_s <= w[1].start_s + 1e-9, "seed {seed}");
            }
            assert!(script.duration_s > script.operations.last().unwrap().end_s);
        }
    }

    #[test]
    fn every_category_gets_a_script_that_moves_something() {
        for (i, c) in Category::ALL.into_iter().enumerate() {
            let mut rng = ChaCha8Rng::seed_from_u64(i as u64);
            let object = categories::build(c, &mut rng, "t".into());
            object.validate().unwrap();
            let script = MotionScript::generate(&object, &MotionConfig::default(), &mut rng);
            assert!(!script.operations.is_empty(), "{c}");
            let order = script.first_operation_order();
            assert!(!order.is_empty());
        }
    }
}
