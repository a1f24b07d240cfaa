//! Levenberg–Marquardt over the model parameters and the per-sample states, with the states
//! eliminated per iteration by the Schur complement (each state touches one sample only); for
//! one model, or for several groups' models that share their axis line.

// Dense index arithmetic over small fixed-size blocks reads best with explicit indices.
#![allow(clippy::needless_range_loop)]

use nalgebra::{DMatrix, DVector};

use crate::model::{Model, Sample, shared_params};

const MAX_P: usize = 9;
const H_PARAM: f64 = 1e-7;
const H_STATE: f64 = 1e-7;

/// Noise scales that make residuals unit-less.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Noise {
    pub sigma_p: f64,
    pub sigma_r: f64,
}

/// One group's share of a refinement over several groups: a model of its own, its samples,
/// which of them are inliers, their states and the noise that scales their residuals. The
/// groups' models share their first [`shared_params`] local parameters (the axis line) and
/// each has the rest of its own (the group's pose at its zero state); one group is a plain
/// refinement of one model.
pub(crate) struct Group<'a> {
    pub model: Model,
    pub states: Vec<f64>,
    pub samples: &'a [Sample],
    pub inliers: &'a [bool],
    pub noise: Noise,
}

/// Where each group's local parameters sit among all of them: the shared ones first, then
/// every group's own in turn.
#[derive(Debug, Clone, Copy)]
struct Layout {
    shared: usize,
    own: usize,
    groups: usize,
}

impl Layout {
    fn of(groups: &[Group<'_>]) -> Self {
        let first = &groups[0].model;
        let n = first.n_params();
        debug_assert!(
            groups
                .iter()
                .all(|g| g.model.kind == first.kind && g.model.n_params() == n)
        );
        let shared = if groups.len() > 1 {
            shared_params(first.kind)
        } else {
            n
        };
        Self {
            shared,
            own: n - shared,
            groups: groups.len(),
        }
    }

    fn total(&self) -> usize {
        self.shared + self.groups * self.own
    }

    /// The index among all parameters of group `g`'s local parameter `k`.
    fn index(&self, g: usize, k: usize) -> usize {
        if k < self.shared {
            k
        } else {
            self.shared + g * self.own + (k - self.shared)
        }
    }

    /// Group `g`'s local share of a step over all parameters.
    fn local(&self, g: usize, step: &DVector<f64>, out: &mut Vec<f64>) {
        out.clear();
        out.extend((0..self.shared + self.own).map(|k| step[self.index(g, k)]));
    }
}

/// The linearisation at one point.
struct Linear {
    /// `JᵀJ` of all parameters.
    a: DMatrix<f64>,
    /// `Jᵀr` of all parameters.
    g: DVector<f64>,
    /// Per group and sample: `J_βᵀ j_q` (the group's local parameters), `j_qᵀ j_q`, `j_qᵀ r`
    /// (zero for outliers and rigid models).
    b: Vec<Vec<[f64; MAX_P]>>,
    d: Vec<Vec<f64>>,
    gq: Vec<Vec<f64>>,
}

/// What the refinement returns beside the updated model and states.
pub(crate) struct Refined {
    /// Sum of squared scaled residuals over the inliers.
    pub cost: f64,
    /// Residual degrees of freedom: components − states − parameters.
    pub dof: f64,
    /// Normal matrix of the parameters with the states eliminated, at the solution.
    pub schur: DMatrix<f64>,
    /// Lag-1 autocorrelation of the scaled residual vectors of consecutive inliers.
    pub autocorrelation: f64,
}

fn cost(model: &Model, samples: &[Sample], states: &[f64], inliers: &[bool], noise: Noise) -> f64 {
    let mut r = [0.0; 6];
    let mut total = 0.0;
    for ((s, &q), _) in samples
        .iter()
        .zip(states)
        .zip(inliers)
        .filter(|(_, inlier)| **inlier)
    {
        let m = model.residual(s, q, noise.sigma_p, noise.sigma_r, &mut r);
        total += r[..m].iter().map(|v| v * v).sum::<f64>();
    }
    total
}

fn total_cost(groups: &[Group<'_>]) -> f64 {
    groups
        .iter()
        .map(|g| cost(&g.model, g.samples, &g.states, g.inliers, g.noise))
        .sum()
}

fn linearize(groups: &[Group<'_>], layout: &Layout) -> Linear {
    let p = layout.total();
    let mut lin = Linear {
        a: DMatrix::zeros(p, p),
        g: DVector::zeros(p),
        b: Vec::with_capacity(groups.len()),
        d: Vec::with_capacity(groups.len()),
        gq: Vec::with_capacity(groups.len()),
    };
    for (gi, group) in groups.iter().enumerate() {
        let model = &group.model;
        let local = model.n_params();
        let at = |k: usize| layout.index(gi, k);
        // Forward differences: one perturbed model per parameter.
        let mut plus = Vec::with_capacity(local);
        let mut delta = vec![0.0; local];
        for k in 0..local {
            delta[k] = H_PARAM;
            plus.push(model.perturb(&delta));
            delta[k] = 0.0;
        }
        let n = group.samples.len();
        let mut b = vec![[0.0; MAX_P]; n];
        let mut d = vec![0.0; n];
        let mut gq = vec![0.0; n];
        let (sp, sr) = (group.noise.sigma_p, group.noise.sigma_r);
        let mut r = [0.0; 6];
        let mut rp = [0.0; 6];
        let mut jac = [[0.0; 6]; MAX_P];
        for i in 0..n {
            if !group.inliers[i] {
                continue;
            }
            let s = &group.samples[i];
            let q = group.states[i];
            let m = model.residual(s, q, sp, sr, &mut r);
            for k in 0..local {
                plus[k].residual(s, q, sp, sr, &mut rp);
                for c in 0..m {
                    jac[k][c] = (rp[c] - r[c]) / H_PARAM;
                }
            }
            for k in 0..local {
                for l in k..local {
                    let v: f64 = (0..m).map(|c| jac[k][c] * jac[l][c]).sum();
                    lin.a[(at(k), at(l))] += v;
                }
                lin.g[at(k)] += (0..m).map(|c| jac[k][c] * r[c]).sum::<f64>();
            }
            if model.has_state() {
                model.residual(s, q + H_STATE, sp, sr, &mut rp);
                let mut jq = [0.0; 6];
                for c in 0..m {
                    jq[c] = (rp[c] - r[c]) / H_STATE;
                }
                d[i] = (0..m).map(|c| jq[c] * jq[c]).sum();
                gq[i] = (0..m).map(|c| jq[c] * r[c]).sum();
                for k in 0..local {
                    b[i][k] = (0..m).map(|c| jac[k][c] * jq[c]).sum();
                }
            }
        }
        lin.b.push(b);
        lin.d.push(d);
        lin.gq.push(gq);
    }
    // Every group's local indices rise with its local parameters, so the sums above filled
    // the upper triangle.
    for k in 0..p {
        for l in 0..k {
            lin.a[(k, l)] = lin.a[(l, k)];
        }
    }
    lin
}

/// The reduced normal matrix and right-hand side for damping `lambda`.
fn reduced(lin: &Linear, layout: &Layout, lambda: f64) -> (DMatrix<f64>, DVector<f64>) {
    let p = layout.total();
    let local = layout.shared + layout.own;
    let mut s = lin.a.clone();
    for k in 0..p {
        s[(k, k)] += lambda * lin.a[(k, k)].max(1e-12);
    }
    let mut rhs = -lin.g.clone();
    for (g, ((bs, ds), gqs)) in lin.b.iter().zip(&lin.d).zip(&lin.gq).enumerate() {
        for ((b, &d), &gq) in bs.iter().zip(ds).zip(gqs) {
            if d <= 1e-300 {
                continue;
            }
            let dl = d * (1.0 + lambda);
            for k in 0..local {
                let ik = layout.index(g, k);
                rhs[ik] += b[k] * gq / dl;
                for l in 0..local {
                    s[(ik, layout.index(g, l))] -= b[k] * b[l] / dl;
                }
            }
        }
    }
    (s, rhs)
}

/// Refines `model` and the inliers' `states` by Levenberg–Marquardt. `centroid` fixes the
/// revolute gauge (anchor slid to its foot on the axis). Outliers' states are left alone.
pub(crate) fn refine(
    model: &mut Model,
    states: &mut [f64],
    samples: &[Sample],
    inliers: &[bool],
    noise: Noise,
    centroid: &nalgebra::Vector3<f64>,
    max_iterations: usize,
) -> Refined {
    let mut groups = [Group {
        model: *model,
        states: states.to_vec(),
        samples,
        inliers,
        noise,
    }];
    let refined = refine_groups(&mut groups, centroid, max_iterations);
    let [group] = groups;
    *model = group.model;
    states.copy_from_slice(&group.states);
    refined
}

/// Refines every group's model and its inliers' states together, their shared parameters
/// as one, by Levenberg–Marquardt (see [`refine`]); `centroid` fixes the revolute gauge of
/// all of them. The normal matrix returned is over all parameters in the order shared, then
/// each group's own.
pub(crate) fn refine_groups(
    groups: &mut [Group<'_>],
    centroid: &nalgebra::Vector3<f64>,
    max_iterations: usize,
) -> Refined {
    let layout = Layout::of(groups);
    let mut lambda = 1e-4;
    let mut current = total_cost(groups);
    let mut trial: Vec<(Model, Vec<f64>)> =
        groups.iter().map(|g| (g.model, g.states.clone())).collect();
    let mut delta = Vec::new();
    for _ in 0..max_iterations {
        let lin = linearize(groups, &layout);
        let mut improved = false;
        let mut converged = false;
        while lambda < 1e12 {
            let (s, rhs) = reduced(&lin, &layout, lambda);
            let Some(chol) = s.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let step = chol.solve(&rhs);
            let mut trial_cost = 0.0;
            for (gi, (group, (model, states))) in groups.iter().zip(&mut trial).enumerate() {
                layout.local(gi, &step, &mut delta);
                *model = group.model.perturb(&delta);
                for i in 0..states.len() {
                    states[i] = group.states[i];
                    if group.inliers[i] && lin.d[gi][i] > 1e-300 {
                        let bd: f64 = (0..delta.len()).map(|k| lin.b[gi][i][k] * delta[k]).sum();
                        states[i] -= (lin.gq[gi][i] + bd) / (lin.d[gi][i] * (1.0 + lambda));
                    }
                }
                trial_cost += cost(model, group.samples, states, group.inliers, group.noise);
            }
            if trial_cost.is_finite() && trial_cost <= current {
                let decrease = current - trial_cost;
                for (group, (model, states)) in groups.iter_mut().zip(&trial) {
                    group.model = *model;
                    group.states.copy_from_slice(states);
                }
                converged = decrease <= 1e-6 * current.max(1e-300) || step.norm() < 1e-12;
                current = trial_cost;
                lambda = (lambda / 4.0).max(1e-12);
                improved = true;
                break;
            }
            lambda *= 8.0;
        }
        for group in groups.iter_mut() {
            group.model.slide_anchor_to(centroid);
        }
        if !improved || converged {
            break;
        }
    }
    let lin = linearize(groups, &layout);
    let (schur, _) = reduced(&lin, &layout, 0.0);
    let mut components = 0;
    let mut latent = 0;
    for g in groups.iter() {
        let n_in = g.inliers.iter().filter(|v| **v).count();
        components += n_in * if g.model.with_rot { 6 } else { 3 };
        latent += if g.model.has_state() { n_in } else { 0 };
    }
    #[allow(clippy::cast_precision_loss)]
    let dof = components as f64 - latent as f64 - layout.total() as f64;
    let (num, den) = groups
        .iter()
        .map(|g| autocorrelation(&g.model, g.samples, &g.states, g.inliers, g.noise))
        .fold((0.0, 0.0), |(a, b), (n, d)| (a + n, b + d));
    Refined {
        cost: current,
        dof,
        schur,
        autocorrelation: if den > 0.0 { num / den } else { 0.0 },
    }
}

/// The lag-1 sums of one group's scaled residual vectors: `Σ rᵢ·rᵢ₋₁` over consecutive
/// inliers and `Σ |rᵢ|²`.
fn autocorrelation(
    model: &Model,
    samples: &[Sample],
    states: &[f64],
    inliers: &[bool],
    noise: Noise,
) -> (f64, f64) {
    let mut previous: Option<[f64; 6]> = None;
    let (mut num, mut den) = (0.0, 0.0);
    let mut r = [0.0; 6];
    for i in 0..samples.len() {
        if !inliers[i] {
            continue;
        }
        let m = model.residual(&samples[i], states[i], noise.sigma_p, noise.sigma_r, &mut r);
        den += r[..m].iter().map(|v| v * v).sum::<f64>();
        if let Some(prev) = previous {
            num += (0..m).map(|c| prev[c] * r[c]).sum::<f64>();
        }
        previous = Some(r);
    }
    (num, den)
}
