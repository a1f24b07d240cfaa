//! Levenberg–Marquardt over the model parameters and the per-sample states, with the states
//! eliminated per iteration by the Schur complement (each state touches one sample only).

// Dense index arithmetic over small fixed-size blocks reads best with explicit indices.
#![allow(clippy::needless_range_loop)]

use nalgebra::{DMatrix, DVector};

use crate::model::{Model, Sample};

const MAX_P: usize = 9;
const H_PARAM: f64 = 1e-7;
const H_STATE: f64 = 1e-7;

/// Noise scales that make residuals unit-less.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Noise {
    pub sigma_p: f64,
    pub sigma_r: f64,
}

/// The linearisation at one point.
struct Linear {
    /// `JᵀJ` of the parameters.
    a: DMatrix<f64>,
    /// `Jᵀr` of the parameters.
    g: DVector<f64>,
    /// Per sample: `J_βᵀ j_q`, `j_qᵀ j_q`, `j_qᵀ r` (zero for outliers and rigid models).
    b: Vec<[f64; MAX_P]>,
    d: Vec<f64>,
    gq: Vec<f64>,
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

fn linearize(
    model: &Model,
    samples: &[Sample],
    states: &[f64],
    inliers: &[bool],
    noise: Noise,
) -> Linear {
    let p = model.n_params();
    // Forward differences: one perturbed model per parameter.
    let mut plus = Vec::with_capacity(p);
    let mut delta = vec![0.0; p];
    for k in 0..p {
        delta[k] = H_PARAM;
        plus.push(model.perturb(&delta));
        delta[k] = 0.0;
    }
    let n = samples.len();
    let mut lin = Linear {
        a: DMatrix::zeros(p, p),
        g: DVector::zeros(p),
        b: vec![[0.0; MAX_P]; n],
        d: vec![0.0; n],
        gq: vec![0.0; n],
    };
    let (sp, sr) = (noise.sigma_p, noise.sigma_r);
    let mut r = [0.0; 6];
    let mut rp = [0.0; 6];
    let mut jac = [[0.0; 6]; MAX_P];
    for i in 0..n {
        if !inliers[i] {
            continue;
        }
        let s = &samples[i];
        let q = states[i];
        let m = model.residual(s, q, sp, sr, &mut r);
        for k in 0..p {
            plus[k].residual(s, q, sp, sr, &mut rp);
            for c in 0..m {
                jac[k][c] = (rp[c] - r[c]) / H_PARAM;
            }
        }
        for k in 0..p {
            for l in k..p {
                let v: f64 = (0..m).map(|c| jac[k][c] * jac[l][c]).sum();
                lin.a[(k, l)] += v;
            }
            lin.g[k] += (0..m).map(|c| jac[k][c] * r[c]).sum::<f64>();
        }
        if model.has_state() {
            model.residual(s, q + H_STATE, sp, sr, &mut rp);
            let mut jq = [0.0; 6];
            for c in 0..m {
                jq[c] = (rp[c] - r[c]) / H_STATE;
            }
            lin.d[i] = (0..m).map(|c| jq[c] * jq[c]).sum();
            lin.gq[i] = (0..m).map(|c| jq[c] * r[c]).sum();
            for k in 0..p {
                lin.b[i][k] = (0..m).map(|c| jac[k][c] * jq[c]).sum();
            }
        }
    }
    for k in 0..p {
        for l in 0..k {
            lin.a[(k, l)] = lin.a[(l, k)];
        }
    }
    lin
}

/// The reduced normal matrix and right-hand side for damping `lambda`.
fn reduced(lin: &Linear, p: usize, lambda: f64) -> (DMatrix<f64>, DVector<f64>) {
    let mut s = lin.a.clone();
    for k in 0..p {
        s[(k, k)] += lambda * lin.a[(k, k)].max(1e-12);
    }
    let mut rhs = -lin.g.clone();
    for ((b, &d), &gq) in lin.b.iter().zip(&lin.d).zip(&lin.gq) {
        if d <= 1e-300 {
            continue;
        }
        let dl = d * (1.0 + lambda);
        for k in 0..p {
            rhs[k] += b[k] * gq / dl;
            for l in 0..p {
                s[(k, l)] -= b[k] * b[l] / dl;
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
    let p = model.n_params();
    let mut lambda = 1e-4;
    let mut current = cost(model, samples, states, inliers, noise);
    let mut trial_states = states.to_vec();
    for _ in 0..max_iterations {
        let lin = linearize(model, samples, states, inliers, noise);
        let mut improved = false;
        let mut converged = false;
        while lambda < 1e12 {
            let (s, rhs) = reduced(&lin, p, lambda);
            let Some(chol) = s.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let step = chol.solve(&rhs);
            let trial = model.perturb(step.as_slice());
            for i in 0..states.len() {
                trial_states[i] = states[i];
                if inliers[i] && lin.d[i] > 1e-300 {
                    let bd: f64 = (0..p).map(|k| lin.b[i][k] * step[k]).sum();
                    trial_states[i] -= (lin.gq[i] + bd) / (lin.d[i] * (1.0 + lambda));
                }
            }
            let trial_cost = cost(&trial, samples, &trial_states, inliers, noise);
            if trial_cost.is_finite() && trial_cost <= current {
                let decrease = current - trial_cost;
                *model = trial;
                states.copy_from_slice(&trial_states);
                converged = decrease <= 1e-6 * current.max(1e-300) || step.norm() < 1e-12;
                current = trial_cost;
                lambda = (lambda / 4.0).max(1e-12);
                improved = true;
                break;
            }
            lambda *= 8.0;
        }
        model.slide_anchor_to(centroid);
        if !improved || converged {
            break;
        }
    }
    let lin = linearize(model, samples, states, inliers, noise);
    let (schur, _) = reduced(&lin, p, 0.0);
    let n_in = inliers.iter().filter(|v| **v).count();
    let comps = if model.with_rot { 6 } else { 3 };
    let latent = if model.has_state() { n_in } else { 0 };
    #[allow(clippy::cast_precision_loss)]
    let dof = (comps * n_in) as f64 - latent as f64 - p as f64;
    Refined {
        cost: current,
        dof,
        schur,
        autocorrelation: autocorrelation(model, samples, states, inliers, noise),
    }
}

fn autocorrelation(
    model: &Model,
    samples: &[Sample],
    states: &[f64],
    inliers: &[bool],
    noise: Noise,
) -> f64 {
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
    if den > 0.0 { num / den } else { 0.0 }
}
