//! Levenberg-Marquardt for the tag model: Poisson maximum likelihood or least squares.
//!
//! Poisson: the cost is half the deviance, `sum_p mu_p - y_p + y_p ln(y_p / mu_p)`, minimised by
//! Fisher scoring with Marquardt damping: gradient `J^T (1 - y/mu)`, curvature
//! `F = J^T diag(1/mu) J` (the Poisson Fisher information, docs/physics-references.md D.4). Least
//! squares: cost `1/2 sum (mu - y)^2`, Gauss-Newton curvature `J^T J`. Box bounds (tag positions
//! inside the hidden volume, intensities non-negative) are kept by projecting each trial point.

use super::linalg::solve_spd;
use super::model::TagModel;

/// The noise model of the image.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum NoiseModel {
    /// Photon counts: Poisson maximum likelihood.
    Poisson,
    /// Calibrated float images: least squares (Gaussian noise of unknown, uniform variance).
    Gaussian,
}

impl NoiseModel {
    /// Name used in reports.
    pub fn name(self) -> &'static str {
        match self {
            NoiseModel::Poisson => "poisson",
            NoiseModel::Gaussian => "gaussian",
        }
    }
}

/// Below `eps = MU_FLOOR_REL * mean(y)` the Poisson cost of a pixel is continued by its
/// second-order Taylor expansion at `eps` with curvature `max(y, 1)/eps^2`: convex, finite for
/// any mean (also negative ones a background polynomial may produce during a fit), and with a
/// gradient that pulls the mean back into the physical range.
pub(crate) const MU_FLOOR_REL: f64 = 1e-6;

/// The floor `eps` for an image.
pub(crate) fn floor(y: &[f64]) -> f64 {
    let mean = y.iter().sum::<f64>() / y.len().max(1) as f64;
    (MU_FLOOR_REL * mean).max(f64::MIN_POSITIVE)
}

/// Poisson cost of one pixel (half deviance), its derivative and curvature weight in `mu`.
#[inline]
fn poisson_terms(y: f64, m: f64, eps: f64) -> (f64, f64, f64) {
    let f = |m: f64| if y > 0.0 { m - y + y * (y / m).ln() } else { m };
    if m >= eps {
        (f(m), 1.0 - y / m, 1.0 / m)
    } else {
        let c = y.max(1.0) / (eps * eps);
        let d = m - eps;
        let g0 = 1.0 - y / eps;
        (f(eps) + g0 * d + 0.5 * c * d * d, g0 + c * d, c)
    }
}

/// Stopping rules for one fit.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct LmSettings {
    pub max_iterations: usize,
    /// Stop when an accepted step lowers the cost by less than this (absolute, in
    /// log-likelihood units for Poisson) ...
    pub abs_tol: f64,
    /// ... or by less than this fraction of the cost.
    pub rel_tol: f64,
    /// Stop when the last `window` accepted steps together lowered the cost by less than
    /// `window_tol` (absolute) plus `window_rel` times the cost: the fit only crawls along a flat
    /// valley (e.g. a tag the data do not support fading out).
    pub window: usize,
    /// See `window`.
    pub window_tol: f64,
    /// See `window`.
    pub window_rel: f64,
    /// Give up on a fit that cannot get below this cost: after a few accepted steps, stop when
    /// the gap `cost - give_up` exceeds both [`GIVE_UP_DECREMENTS`] times the Newton decrement
    /// (the decrease the undamped quadratic model still predicts) and [`GIVE_UP_STEPS`] times the
    /// last step's decrease. Used to cut short starts and candidates that already lose to a
    /// better fit (their outcome is known long before they converge); `INFINITY` never gives up.
    pub give_up: f64,
    /// Stop a start that has fallen into the basin of an earlier start's minimum: it would only
    /// find that minimum again. See [`SameBasin`].
    pub same_basin: Option<SameBasin>,
}

/// An earlier start's minimum. A fit is in its basin once its cost is within `cost_tol` of
/// `cost` and every tag position is within [`SAME_BASIN_M`] of a tag position of that minimum;
/// it then stops with `gave_up` set (its cost is not lower, so it never replaces the minimum).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct SameBasin {
    /// Tag positions of the minimum, `[x, y, z]` per tag (the first `3 K` parameters).
    pub positions: Vec<f64>,
    /// Its cost.
    pub cost: f64,
    /// See the type.
    pub cost_tol: f64,
}

/// See [`SameBasin`]: far below the spacing of two distinct minima of a tag image, which are
/// separated by at least the size of a tag's footprint on the wall.
pub(crate) const SAME_BASIN_M: f64 = 2e-3;

impl SameBasin {
    fn contains(&self, theta: &[f64], k: usize, cost: f64) -> bool {
        if cost - self.cost > self.cost_tol || self.positions.len() != 3 * k {
            return false;
        }
        (0..k).all(|j| {
            let o = &theta[3 * j..3 * j + 3];
            self.positions.chunks_exact(3).any(|q| {
                let d2: f64 = o.iter().zip(q).map(|(a, b)| (a - b) * (a - b)).sum();
                d2 <= SAME_BASIN_M * SAME_BASIN_M
            })
        })
    }
}

/// See [`LmSettings::give_up`].
pub(crate) const GIVE_UP_DECREMENTS: f64 = 10.0;
/// See [`LmSettings::give_up`].
pub(crate) const GIVE_UP_STEPS: f64 = 20.0;

/// The outcome of one fit.
#[derive(Debug, Clone)]
pub(crate) struct Fit {
    pub theta: Vec<f64>,
    pub mu: Vec<f64>,
    /// Half deviance (Poisson) or half the residual sum of squares (Gaussian).
    pub cost: f64,
    pub iterations: usize,
    pub converged: bool,
    /// Stopped by [`LmSettings::give_up`]: the cost is an upper bound, not a minimum.
    pub gave_up: bool,
}

/// The cost of a mean image against the data.
pub(crate) fn cost(noise: NoiseModel, y: &[f64], mu: &[f64]) -> f64 {
    match noise {
        NoiseModel::Poisson => {
            let eps = floor(y);
            y.iter()
                .zip(mu)
                .map(|(&y, &m)| poisson_terms(y, m, eps).0)
                .sum()
        }
        NoiseModel::Gaussian => {
            0.5 * y
                .iter()
                .zip(mu)
                .map(|(y, m)| (m - y) * (m - y))
                .sum::<f64>()
        }
    }
}

/// Gradient `g` and curvature `H` (upper and lower triangle) of the cost at `mu`, Jacobian `jac`
/// (parameter-major, see [`TagModel::evaluate_with_jacobian`]).
pub(crate) fn normal_equations(
    noise: NoiseModel,
    y: &[f64],
    mu: &[f64],
    jac: &[f64],
    np: usize,
    g: &mut [f64],
    h: &mut [f64],
) {
    let n = y.len();
    let eps = floor(y);
    let mut r = vec![0.0; n];
    let mut w = vec![0.0; n];
    match noise {
        NoiseModel::Poisson => {
            for (((r, w), &y), &m) in r.iter_mut().zip(&mut w).zip(y).zip(&mu[..n]) {
                (_, *r, *w) = poisson_terms(y, m, eps);
            }
        }
        NoiseModel::Gaussian => {
            for (((r, w), &y), &m) in r.iter_mut().zip(&mut w).zip(y).zip(&mu[..n]) {
                (*r, *w) = (m - y, 1.0);
            }
        }
    }
    weighted_gram(jac, n, np, &w, h);
    for a in 0..np {
        g[a] = dot(&jac[a * n..(a + 1) * n], &r);
    }
}

/// `H = J^T diag(w) J` for a parameter-major Jacobian (`np` columns of length `n`), both
/// triangles filled.
pub(crate) fn weighted_gram(jac: &[f64], n: usize, np: usize, w: &[f64], h: &mut [f64]) {
    let mut wcol = vec![0.0; n];
    for a in 0..np {
        let ca = &jac[a * n..(a + 1) * n];
        for ((o, c), w) in wcol.iter_mut().zip(ca).zip(w) {
            *o = c * w;
        }
        for b in a..np {
            let v = dot(&wcol, &jac[b * n..(b + 1) * n]);
            h[a * np + b] = v;
            h[b * np + a] = v;
        }
    }
}

/// Dot product with eight partial sums, so that it vectorises.
#[inline]
pub(crate) fn dot(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0; 8];
    let mut ca = a.chunks_exact(8);
    let mut cb = b.chunks_exact(8);
    for (x, y) in (&mut ca).zip(&mut cb) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    let tail: f64 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    acc.iter().sum::<f64>() + tail
}

/// Minimises the cost from `theta0` inside `[lower, upper]`.
pub(crate) fn fit(
    model: &TagModel,
    y: &[f64],
    noise: NoiseModel,
    theta0: &[f64],
    lower: &[f64],
    upper: &[f64],
    settings: LmSettings,
) -> Fit {
    let np = model.n_params();
    let n = y.len();
    let project = |t: &mut [f64]| {
        for a in 0..np {
            t[a] = t[a].clamp(lower[a], upper[a]);
        }
    };
    let mut theta = theta0.to_vec();
    project(&mut theta);
    let mut mu = vec![0.0; n];
    let mut jac = vec![0.0; n * np];
    model.evaluate_with_jacobian(&theta, &mut mu, &mut jac);
    let mut c = cost(noise, y, &mu);
    let mut g = vec![0.0; np];
    let mut h = vec![0.0; np * np];
    normal_equations(noise, y, &mu, &jac, np, &mut g, &mut h);
    let mut trial = vec![0.0; np];
    let mut mu_trial = vec![0.0; n];
    // The trial is evaluated with its Jacobian: most steps are accepted, and an accepted trial
    // then needs no second evaluation.
    let mut jac_trial = vec![0.0; n * np];
    let mut damped = vec![0.0; np * np];
    let mut lambda = 1e-3;
    let mut nu = 2.0;
    let mut converged = false;
    let mut gave_up = false;
    let mut iterations = 0;
    let mut history: Vec<f64> = vec![c];
    while iterations < settings.max_iterations && c.is_finite() {
        iterations += 1;
        damped.copy_from_slice(&h);
        // Active set: a parameter on a bound whose gradient pushes it outwards is held fixed
        // for this step (projected Newton), so steps along the free directions are not cut.
        let mut free = vec![true; np];
        for a in 0..np {
            if (theta[a] <= lower[a] && g[a] > 0.0) || (theta[a] >= upper[a] && g[a] < 0.0) {
                free[a] = false;
            }
        }
        let dmax = (0..np).map(|a| h[a * np + a]).fold(0.0, f64::max);
        for a in 0..np {
            if !free[a] {
                for b in 0..np {
                    damped[a * np + b] = 0.0;
                    damped[b * np + a] = 0.0;
                }
                damped[a * np + a] = 1.0;
                continue;
            }
            // Marquardt's scale-invariant damping, floored for parameters the data ignores.
            let d = h[a * np + a].max(1e-12 * dmax).max(f64::MIN_POSITIVE);
            damped[a * np + a] = h[a * np + a].max(0.0) + lambda * d;
        }
        let neg_g: Vec<f64> = (0..np).map(|a| if free[a] { -g[a] } else { 0.0 }).collect();
        let Some(step) = solve_spd(&damped, np, &neg_g) else {
            lambda *= nu;
            nu *= 2.0;
            if lambda > 1e16 {
                break;
            }
            continue;
        };
        for a in 0..np {
            trial[a] = theta[a] + step[a];
        }
        project(&mut trial);
        let delta: Vec<f64> = (0..np).map(|a| trial[a] - theta[a]).collect();
        if delta.iter().all(|d| *d == 0.0) {
            // The step is blocked by the bounds or vanishingly small.
            converged = true;
            break;
        }
        model.evaluate_with_jacobian(&trial, &mut mu_trial, &mut jac_trial);
        let c_trial = cost(noise, y, &mu_trial);
        let mut hd = 0.0;
        for a in 0..np {
            let mut s = 0.0;
            for b in 0..np {
                s += h[a * np + b] * delta[b];
            }
            hd += delta[a] * s;
        }
        let predicted = -(g.iter().zip(&delta).map(|(g, d)| g * d).sum::<f64>() + 0.5 * hd);
        let actual = c - c_trial;
        if c_trial.is_finite() && actual > 0.0 {
            let rho = if predicted > 0.0 {
                actual / predicted
            } else {
                0.5
            };
            lambda *= (1.0 - (2.0 * rho - 1.0).powi(3)).max(1.0 / 3.0);
            lambda = lambda.max(1e-12);
            nu = 2.0;
            theta.copy_from_slice(&trial);
            std::mem::swap(&mut mu, &mut mu_trial);
            std::mem::swap(&mut jac, &mut jac_trial);
            c = c_trial;
            normal_equations(noise, y, &mu, &jac, np, &mut g, &mut h);
            history.push(c);
            let tol = settings.abs_tol.max(settings.rel_tol * c.abs());
            if actual <= tol {
                converged = true;
                break;
            }
            // Converged when the undamped quadratic model predicts no gain worth a further
            // evaluation: the Newton decrement `g^T H^-1 g / 2` bounds the gain of the next step
            // (inside the bounds it can only be smaller). The same decrement decides give-up.
            let neg: Vec<f64> = g.iter().map(|v| -v).collect();
            let decrement = solve_spd(&h, np, &neg).map_or(f64::INFINITY, |x| {
                0.5 * x.iter().zip(&neg).map(|(a, b)| a * b).sum::<f64>()
            });
            if decrement <= tol {
                converged = true;
                break;
            }
            let gap = c - settings.give_up;
            if gap > 0.0
                && history.len() > 3
                && gap > GIVE_UP_STEPS * actual
                && gap > GIVE_UP_DECREMENTS * decrement
            {
                gave_up = true;
                break;
            }
            if settings
                .same_basin
                .as_ref()
                .is_some_and(|b| b.contains(&theta, model.k(), c))
            {
                gave_up = true;
                break;
            }
            let w = settings.window;
            if w > 0 && history.len() > w {
                let gain = history[history.len() - 1 - w] - c;
                if gain <= settings.window_tol + settings.window_rel * c.abs() {
                    converged = true;
                    break;
                }
            }
        } else {
            if predicted.abs() <= settings.abs_tol * 1e-3 && lambda < 1.0 {
                // Even the undamped model predicts no gain: at a minimum.
                converged = true;
                break;
            }
            lambda *= nu;
            nu *= 2.0;
            if lambda > 1e16 {
                converged = predicted.abs() <= settings.abs_tol;
                break;
            }
        }
    }
    Fit {
        theta,
        mu,
        cost: c,
        iterations,
        converged,
        gave_up,
    }
}
