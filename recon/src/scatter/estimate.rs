//! Estimators of the optical properties: mu_a from the late-time slope (thesis eq. 2.16 and two
//! corrections), and mu_s' (optionally jointly with mu_a) by fitting the forward model with the
//! unknown source amplitude eliminated in closed form (variable projection).

use super::model::{Forward, Pieces};
use super::transfer::{Component, Need};

/// A weighted least-squares fit of log(curve) against time over its late part.
#[derive(Clone, Debug, PartialEq)]
pub struct SlopeFit {
    /// d ln s / dt, 1/ps.
    pub slope_per_ps: f64,
    /// Weights of the bins used (zero elsewhere).
    pub weights: Vec<f64>,
    /// Number of bins used.
    pub bins_used: usize,
}

/// Late-time slope of the pixel-summed curve: bins after the peak with
/// `lo_frac * peak < s < hi_frac * peak`, weights proportional to the counts (the Poisson
/// variance of ln s is 1/s). Falls back to all positive bins below `hi_frac * peak` when fewer
/// than 3 qualify. `None` if no slope can be fitted.
pub fn late_slope(curve: &[f64], bin_ps: f64, lo_frac: f64, hi_frac: f64) -> Option<SlopeFit> {
    let (peak_i, peak) =
        curve.iter().enumerate().fold(
            (0, f64::MIN),
            |acc, (i, &v)| if v > acc.1 { (i, v) } else { acc },
        );
    if peak.is_nan() || peak <= 0.0 {
        return None;
    }
    let select = |lo: f64| -> Vec<f64> {
        curve
            .iter()
            .enumerate()
            .map(|(i, &v)| {
                if i > peak_i && v < hi_frac * peak && v > lo * peak && v > 0.0 {
                    v
                } else {
                    0.0
                }
            })
            .collect()
    };
    let mut w = select(lo_frac);
    if w.iter().filter(|&&v| v > 0.0).count() < 3 {
        w = select(0.0);
    }
    let used = w.iter().filter(|&&v| v > 0.0).count();
    if used < 2 {
        return None;
    }
    let slope = weighted_slope(curve, &w, bin_ps)?;
    Some(SlopeFit {
        slope_per_ps: slope,
        weights: w,
        bins_used: used,
    })
}

/// Weighted least-squares slope of ln(curve) per ps with the given weights.
pub fn weighted_slope(curve: &[f64], w: &[f64], bin_ps: f64) -> Option<f64> {
    let ws: f64 = w.iter().sum();
    if ws <= 0.0 {
        return None;
    }
    let (mut km, mut ym) = (0.0, 0.0);
    for (i, (&c, &wi)) in curve.iter().zip(w).enumerate() {
        if wi > 0.0 {
            km += wi * i as f64;
            ym += wi * c.max(1e-300).ln();
        }
    }
    km /= ws;
    ym /= ws;
    let (mut sxy, mut sxx) = (0.0, 0.0);
    for (i, (&c, &wi)) in curve.iter().zip(w).enumerate() {
        if wi > 0.0 {
            let dk = i as f64 - km;
            sxy += wi * dk * (c.max(1e-300).ln() - ym);
            sxx += wi * dk * dk;
        }
    }
    if sxx <= 0.0 {
        return None;
    }
    let s = sxy / sxx / bin_ps;
    s.is_finite().then_some(s)
}

/// Sum over pixels of a `[t][y][x]` array, per bin.
pub fn pixel_sum(data: &[f64], pixels: usize) -> Vec<f64> {
    data.chunks(pixels).map(|c| c.iter().sum()).collect()
}

/// Result of fitting the optical properties with T fixed.
#[derive(Clone, Debug, PartialEq)]
pub struct MediumFit {
    /// mu_a, 1/mm.
    pub mu_a: f64,
    /// mu_s', 1/mm.
    pub mu_s_prime: f64,
    /// Source amplitude multiplying the model response.
    pub amplitude: f64,
    /// ||b - A u||^2 / ||b||^2 at the estimate.
    pub relative_misfit: f64,
    /// Iterations used.
    pub iterations: usize,
    /// Whether the stopping rule was met (as opposed to the iteration cap).
    pub converged: bool,
}

/// Value, amplitude and exact gradient of the variable-projection misfit, plus the model pieces.
pub(crate) struct VarPro {
    pub pieces: Pieces,
    pub amplitude: f64,
    pub misfit: f64,
    pub residual: Vec<f64>,
    pub u: Vec<f64>,
    pub b_norm2: f64,
}

pub(crate) fn varpro(
    forward: &Forward,
    t: &[f64],
    b: &[f64],
    mu_a: f64,
    mu_s_prime: f64,
    need: Need,
) -> VarPro {
    let pieces = forward.pieces_for(mu_a, mu_s_prime, need);
    let u = forward.response(&pieces, Component::Value, t);
    let ub: f64 = u.iter().zip(b).map(|(a, c)| a * c).sum();
    let uu: f64 = u.iter().map(|a| a * a).sum();
    let amplitude = if uu > 0.0 { ub / uu } else { 0.0 };
    let residual: Vec<f64> = b.iter().zip(&u).map(|(c, a)| c - amplitude * a).collect();
    let b_norm2: f64 = b.iter().map(|v| v * v).sum::<f64>().max(1e-300);
    let misfit = residual.iter().map(|r| r * r).sum::<f64>() / b_norm2;
    VarPro {
        pieces,
        amplitude,
        misfit,
        residual,
        u,
        b_norm2,
    }
}

/// d misfit / d p for the component `which` (exact for variable projection).
pub(crate) fn varpro_gradient(
    forward: &Forward,
    vp: &VarPro,
    t: &[f64],
    which: Component,
) -> (f64, Vec<f64>) {
    let du = forward.response(&vp.pieces, which, t);
    let g = -2.0 * vp.amplitude * vp.residual.iter().zip(&du).map(|(r, d)| r * d).sum::<f64>()
        / vp.b_norm2;
    (g, du)
}

/// Settings of the thesis's RMSProp on mu_s'.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RmsProp {
    /// Step size (thesis: 5e-2).
    pub step: f64,
    /// Iteration cap (thesis: 300).
    pub max_iterations: usize,
    /// Stop when |delta mu_s'| / mu_s' falls below this (thesis: 1e-4 = 0.01 %).
    pub tolerance: f64,
    /// Decay of the squared-gradient average.
    pub decay: f64,
}

impl Default for RmsProp {
    fn default() -> Self {
        RmsProp {
            step: 5e-2,
            max_iterations: 300,
            tolerance: 1e-4,
            decay: 0.9,
        }
    }
}

/// mu_s' by RMSProp on the L2 misfit with mu_a held (thesis section 2.2.2).
pub fn fit_mu_s_rmsprop(
    forward: &Forward,
    t: &[f64],
    b: &[f64],
    mu_a: f64,
    mu_s0: f64,
    opts: &RmsProp,
) -> MediumFit {
    let mut p = mu_s0;
    let mut e = 0.0;
    let mut converged = false;
    let mut it = 0;
    while it < opts.max_iterations {
        it += 1;
        let vp = varpro(forward, t, b, mu_a, p, Need::MU_S);
        let (g, _) = varpro_gradient(forward, &vp, t, Component::DMuSp);
        if !g.is_finite() {
            break;
        }
        e = opts.decay * e + (1.0 - opts.decay) * g * g;
        let next = (p - opts.step * g / (e.sqrt() + 1e-8)).clamp(0.05, 50.0);
        let rel = (next - p).abs() / p;
        p = next;
        if rel < opts.tolerance {
            converged = true;
            break;
        }
    }
    let vp = varpro(forward, t, b, mu_a, p, Need::VALUE);
    MediumFit {
        mu_a,
        mu_s_prime: p,
        amplitude: vp.amplitude,
        relative_misfit: vp.misfit,
        iterations: it,
        converged,
    }
}

/// Settings of the Levenberg-Marquardt fit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Lm {
    /// Iteration cap.
    pub max_iterations: usize,
    /// Stop when the largest relative parameter change falls below this.
    pub tolerance: f64,
    /// Fit mu_a jointly (otherwise only mu_s').
    pub fit_mu_a: bool,
}

impl Default for Lm {
    fn default() -> Self {
        Lm {
            max_iterations: 30,
            tolerance: 1e-5,
            fit_mu_a: false,
        }
    }
}

/// Gauss-Newton / Levenberg-Marquardt on (ln mu_s', ln mu_a) with the amplitude eliminated
/// (Kaufman's Jacobian of the projected residual).
pub fn fit_medium_lm(
    forward: &Forward,
    t: &[f64],
    b: &[f64],
    mu_a0: f64,
    mu_s0: f64,
    opts: &Lm,
) -> MediumFit {
    let (mut mua, mut musp) = (mu_a0.max(1e-5), mu_s0);
    let need = if opts.fit_mu_a { Need::ALL } else { Need::MU_S };
    let mut vp = varpro(forward, t, b, mua, musp, need);
    let mut lambda = 1e-3;
    let mut converged = false;
    let mut it = 0;
    while it < opts.max_iterations {
        it += 1;
        let uu: f64 = vp.u.iter().map(|x| x * x).sum::<f64>().max(1e-300);
        let project = |du: Vec<f64>, scale: f64| -> Vec<f64> {
            // J = -(I - u u^T/|u|^2) A du * scale
            let c: f64 = vp.u.iter().zip(&du).map(|(a, d)| a * d).sum::<f64>() / uu;
            du.iter()
                .zip(&vp.u)
                .map(|(d, a)| -vp.amplitude * (d - c * a) * scale)
                .collect()
        };
        let (_, ds) = varpro_gradient(forward, &vp, t, Component::DMuSp);
        let js = project(ds, musp);
        let ja = if opts.fit_mu_a {
            let (_, da) = varpro_gradient(forward, &vp, t, Component::DMuA);
            Some(project(da, mua))
        } else {
            None
        };
        let dot = |a: &[f64], c: &[f64]| a.iter().zip(c).map(|(x, y)| x * y).sum::<f64>();
        let (mut step_s, mut step_a);
        let mut accepted = false;
        for _ in 0..12 {
            let a11 = dot(&js, &js);
            let g1 = -dot(&js, &vp.residual);
            if let Some(ja) = &ja {
                let a22 = dot(ja, ja);
                let a12 = dot(&js, ja);
                let g2 = -dot(ja, &vp.residual);
                let (m11, m22) = (a11 * (1.0 + lambda), a22 * (1.0 + lambda));
                let det = m11 * m22 - a12 * a12;
                if det.abs() < 1e-300 {
                    break;
                }
                step_s = (m22 * g1 - a12 * g2) / det;
                step_a = (m11 * g2 - a12 * g1) / det;
            } else {
                step_s = g1 / (a11 * (1.0 + lambda)).max(1e-300);
                step_a = 0.0;
            }
            // keep each step within a factor e
            step_s = step_s.clamp(-1.0, 1.0);
            step_a = step_a.clamp(-1.0, 1.0);
            let (ns, na) = (
                (musp * step_s.exp()).clamp(0.02, 100.0),
                (mua * step_a.exp()).clamp(1e-6, 10.0),
            );
            let trial = varpro(forward, t, b, na, ns, need);
            if trial.misfit.is_finite() && trial.misfit <= vp.misfit {
                let rel = ((ns - musp) / musp).abs().max(((na - mua) / mua).abs());
                musp = ns;
                mua = na;
                vp = trial;
                lambda = (lambda * 0.3).max(1e-9);
                accepted = true;
                if rel < opts.tolerance {
                    converged = true;
                }
                break;
            }
            lambda *= 10.0;
        }
        if !accepted {
            converged = true; // no downhill step left: at a (local) minimum
        }
        if converged {
            break;
        }
    }
    MediumFit {
        mu_a: mua,
        mu_s_prime: musp,
        amplitude: vp.amplitude,
        relative_misfit: vp.misfit,
        iterations: it,
        converged,
    }
}

/// mu_a corrected by the model's own decay: the data slope minus the slope of the model at
/// mu_a = 0 over the same bins and weights (exact for these kernels, whose mu_a dependence is
/// exp(-mu_a c t) up to the weak dependence of D on mu_a).
pub fn mu_a_model_corrected(
    forward: &Forward,
    t: &[f64],
    mu_s_prime: f64,
    fit: &SlopeFit,
) -> Option<f64> {
    let p = forward.pieces_for(0.0, mu_s_prime, Need::VALUE);
    let u = forward.response(&p, Component::Value, t);
    let s = pixel_sum(&u, forward.grid().pixels());
    let model_slope = weighted_slope(&s, &fit.weights, forward.grid().bin_ps)?;
    let c = forward.optics(0.0, mu_s_prime).c;
    Some(((model_slope - fit.slope_per_ps) / c).max(0.0))
}
