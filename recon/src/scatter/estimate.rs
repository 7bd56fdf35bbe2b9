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
    /// Constant floor fitted beside the amplitude, counts per pixel per bin (0 when the fit
    /// has no background term).
    pub background_per_bin: f64,
    /// ||b - A u||^2 / ||b||^2 at the estimate.
    pub relative_misfit: f64,
    /// Iterations used.
    pub iterations: usize,
    /// Whether the stopping rule was met (as opposed to the iteration cap).
    pub converged: bool,
}

/// Value, amplitude and exact gradient of the variable-projection misfit, plus the model pieces.
pub(crate) struct VarPro {
    pub pieces: std::sync::Arc<Pieces>,
    pub amplitude: f64,
    /// The floor (0 without a background term or where non-negativity holds it at 0).
    pub background: f64,
    /// Whether the floor is a least-squares parameter at this solution.
    pub floor_free: bool,
    /// Samples before the first arrivals that gave the floor.
    pub evidence: usize,
    pub misfit: f64,
    pub residual: Vec<f64>,
    pub u: Vec<f64>,
    pub b_norm2: f64,
}

/// Below this fraction of its peak the pixel-summed model counts as "before the first
/// arrivals": those bins hold the floor alone.
pub const ARRIVAL_FRACTION: f64 = 1e-4;

/// The linear parameters of a fit: amplitude and floor.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LinearFit {
    /// Source amplitude.
    pub amplitude: f64,
    /// Floor, counts per pixel per bin.
    pub floor: f64,
    /// Whether the floor is a least-squares parameter beside the amplitude (no bins before the
    /// first arrivals, so the tail decides it jointly).
    pub floor_free: bool,
    /// Samples (pixel x bin) before the first arrivals that gave the floor (0: least squares).
    pub evidence: usize,
}

/// The linear parameters for a model response `u` (`[t][y][x]`, `pixels` per bin): the
/// amplitude alone, or with `background` the amplitude and a non-negative floor. Where the
/// window starts before the light arrives (bins whose pixel-summed model is below
/// [`ARRIVAL_FRACTION`] of its peak, counted from the first bin), the floor is the mean count
/// of those bins, which hold nothing else, and the amplitude is the least-squares one for the
/// rest; otherwise both come from least squares with non-negativity (the active-set solution
/// of the 2 x 2 problem), where the late tail decides the floor.
pub fn linear_parameters(u: &[f64], b: &[f64], pixels: usize, background: bool) -> LinearFit {
    let amplitude_for = |floor: f64| {
        let ub: f64 = u.iter().zip(b).map(|(a, c)| a * (c - floor)).sum();
        let uu: f64 = u.iter().map(|a| a * a).sum();
        if uu > 0.0 {
            ub / uu
        } else {
            0.0
        }
    };
    let plain = LinearFit {
        amplitude: amplitude_for(0.0),
        floor: 0.0,
        floor_free: false,
        evidence: 0,
    };
    if !background || pixels == 0 || u.len() != b.len() {
        return plain;
    }
    let curve: Vec<f64> = u.chunks(pixels).map(|c| c.iter().sum()).collect();
    let peak = curve.iter().cloned().fold(0.0, f64::max);
    let early = curve
        .iter()
        .take_while(|&&c| c <= ARRIVAL_FRACTION * peak)
        .count();
    if early > 0 && early < curve.len() {
        let n = early * pixels;
        let floor = (b[..n].iter().sum::<f64>() / n as f64).max(0.0);
        return LinearFit {
            amplitude: amplitude_for(floor),
            floor,
            floor_free: false,
            evidence: n,
        };
    }
    let ub: f64 = u.iter().zip(b).map(|(a, c)| a * c).sum();
    let uu: f64 = u.iter().map(|a| a * a).sum();
    let n = b.len() as f64;
    let u1: f64 = u.iter().sum();
    let b1: f64 = b.iter().sum();
    let det = uu * n - u1 * u1;
    if det > 1e-12 * uu * n {
        let a = (n * ub - u1 * b1) / det;
        let beta = (uu * b1 - u1 * ub) / det;
        if a >= 0.0 && beta > 0.0 {
            return LinearFit {
                amplitude: a,
                floor: beta,
                floor_free: true,
                evidence: 0,
            };
        }
    }
    LinearFit {
        amplitude: plain.amplitude.max(0.0),
        ..plain
    }
}

pub(crate) fn varpro(
    forward: &Forward,
    t: &[f64],
    b: &[f64],
    mu_a: f64,
    mu_s_prime: f64,
    need: Need,
    background: bool,
) -> VarPro {
    let pieces = forward.pieces_for(mu_a, mu_s_prime, need);
    let u = forward.response(&pieces, Component::Value, t);
    let lin = linear_parameters(&u, b, forward.grid().pixels(), background);
    let (amplitude, floor, floor_free) = (lin.amplitude, lin.floor, lin.floor_free);
    let residual: Vec<f64> = b
        .iter()
        .zip(&u)
        .map(|(c, a)| c - amplitude * a - floor)
        .collect();
    let b_norm2: f64 = b.iter().map(|v| v * v).sum::<f64>().max(1e-300);
    let misfit = residual.iter().map(|r| r * r).sum::<f64>() / b_norm2;
    VarPro {
        pieces,
        amplitude,
        background: floor,
        floor_free,
        evidence: lin.evidence,
        misfit,
        residual,
        u,
        b_norm2,
    }
}

/// 1-sigma uncertainty of a floor taken as the mean of `evidence` samples before the first
/// arrivals, counts of dispersion `dispersion`: `sqrt(phi floor / evidence)`.
pub fn evidence_sigma(floor: f64, evidence: usize, dispersion: f64) -> f64 {
    let phi = if dispersion.is_finite() {
        dispersion.max(1.0)
    } else {
        1.0
    };
    (phi * floor.max(0.0) / evidence.max(1) as f64).sqrt()
}

/// 1-sigma uncertainties of the amplitude and the floor of [`linear_parameters`] (both free),
/// for counts of dispersion `dispersion` about the fitted model: the least-squares sandwich
/// `G^-1 X^T diag(phi m) X G^-1` with `X = [u, 1]`, `G = X^T X`, `m = a u + floor`. The
/// medium and the mask are held at their estimates.
pub fn linear_sigmas(u: &[f64], amplitude: f64, floor: f64, dispersion: f64) -> (f64, f64) {
    let phi = if dispersion.is_finite() {
        dispersion.max(1.0)
    } else {
        1.0
    };
    let (mut g11, mut g12, mut g22) = (0.0, 0.0, 0.0);
    let (mut m11, mut m12, mut m22) = (0.0, 0.0, 0.0);
    for &ui in u {
        let var = phi * (amplitude * ui + floor).max(0.0);
        g11 += ui * ui;
        g12 += ui;
        g22 += 1.0;
        m11 += var * ui * ui;
        m12 += var * ui;
        m22 += var;
    }
    let det = g11 * g22 - g12 * g12;
    if det <= 0.0 {
        return (f64::NAN, f64::NAN);
    }
    // G^-1 = [g22 -g12; -g12 g11] / det
    let (i11, i12, i22) = (g22 / det, -g12 / det, g11 / det);
    // C = Gi M Gi
    let c11 = i11 * (m11 * i11 + m12 * i12) + i12 * (m12 * i11 + m22 * i12);
    let c22 = i12 * (m11 * i12 + m12 * i22) + i22 * (m12 * i12 + m22 * i22);
    (c11.max(0.0).sqrt(), c22.max(0.0).sqrt())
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
    fit_mu_s_rmsprop_with_floor(forward, t, b, mu_a, mu_s0, opts, false)
}

/// [`fit_mu_s_rmsprop`] with, if `background`, a non-negative constant floor eliminated
/// beside the amplitude.
pub fn fit_mu_s_rmsprop_with_floor(
    forward: &Forward,
    t: &[f64],
    b: &[f64],
    mu_a: f64,
    mu_s0: f64,
    opts: &RmsProp,
    background: bool,
) -> MediumFit {
    let mut p = mu_s0;
    let mut e = 0.0;
    let mut converged = false;
    let mut it = 0;
    while it < opts.max_iterations {
        it += 1;
        let vp = varpro(forward, t, b, mu_a, p, Need::MU_S, background);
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
    let vp = varpro(forward, t, b, mu_a, p, Need::VALUE, background);
    MediumFit {
        mu_a,
        mu_s_prime: p,
        amplitude: vp.amplitude,
        background_per_bin: vp.background,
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

/// `a (I - P) du`: a derivative of the model response `u` with the linear parameters projected
/// out (P the projector onto `u`, and onto the constant where the floor is free), times the
/// amplitude `a`: the Jacobian column of the variable-projection residual (up to its sign).
pub(crate) fn project_out_linear(vp: &VarPro, du: &[f64]) -> Vec<f64> {
    let uu: f64 = vp.u.iter().map(|x| x * x).sum::<f64>().max(1e-300);
    let (u1, nb) = (vp.u.iter().sum::<f64>(), vp.u.len() as f64);
    let ud: f64 = vp.u.iter().zip(du).map(|(a, d)| a * d).sum();
    let (c, c1) = if vp.floor_free {
        let d1: f64 = du.iter().sum();
        let det = (uu * nb - u1 * u1).max(1e-300);
        ((nb * ud - u1 * d1) / det, (uu * d1 - u1 * ud) / det)
    } else {
        (ud / uu, 0.0)
    };
    du.iter()
        .zip(&vp.u)
        .map(|(d, u)| vp.amplitude * (d - c * u - c1))
        .collect()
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
    fit_medium_lm_with_floor(forward, t, b, mu_a0, mu_s0, opts, false)
}

/// [`fit_medium_lm`] with, if `background`, a non-negative constant floor per pixel and bin
/// eliminated beside the amplitude (the projection is then onto the model response and the
/// constant; bins before the first arrivals, where the model is ~0, pin the floor).
pub fn fit_medium_lm_with_floor(
    forward: &Forward,
    t: &[f64],
    b: &[f64],
    mu_a0: f64,
    mu_s0: f64,
    opts: &Lm,
    background: bool,
) -> MediumFit {
    let (mut mua, mut musp) = (mu_a0.max(1e-5), mu_s0);
    let need = if opts.fit_mu_a { Need::ALL } else { Need::MU_S };
    let mut vp = varpro(forward, t, b, mua, musp, need, background);
    let mut lambda = 1e-3;
    let mut converged = false;
    let mut it = 0;
    while it < opts.max_iterations {
        it += 1;
        // J = -(I - P) A du * scale, P the projector onto u (and the constant, if free)
        let project = |du: Vec<f64>, scale: f64| -> Vec<f64> {
            let mut j = project_out_linear(&vp, &du);
            j.iter_mut().for_each(|x| *x *= -scale);
            j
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
            let trial = varpro(forward, t, b, na, ns, need, background);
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
        background_per_bin: vp.background,
        relative_misfit: vp.misfit,
        iterations: it,
        converged,
    }
}

/// mu_a corrected by the model's own decay: the mu_a at which the model's late slope over the
/// data's bins and weights equals the data's, by Newton steps (derivative `-c`: the kernels
/// carry mu_a as `exp(-mu_a c t)`). Without a `start`, from 0, at most [`MU_A_SLOPE_STEPS`]
/// until a step is below 1e-4 of mu_a: the first step is the data slope less the model's at
/// mu_a = 0, and as the kernels' D = 1/(3 (mu_s' + mu_a)) depends on mu_a too the model's slope
/// is not that at 0 less `mu_a c`, which the steps after take up (with the masked Monte Carlo
/// case a-16-matched's own mask and medium held in the exact sheet, the first step read
/// 0.0090/mm and the model's own value is 0.0094/mm, the truth 0.01/mm). From a `start` (the
/// last round's mu_a), one step: the caller's rounds iterate it, and each evaluation of the
/// exact sheet's model away from the mu_a it was solved at costs two first-order evaluations.
pub fn mu_a_model_corrected(
    forward: &Forward,
    t: &[f64],
    mu_s_prime: f64,
    fit: &SlopeFit,
    start: Option<f64>,
) -> Option<f64> {
    let bin = forward.grid().bin_ps;
    let slope_at = |mu_a: f64| {
        let s = forward.pixel_sum_curve(mu_a, mu_s_prime, t);
        weighted_slope(&s, &fit.weights, bin)
    };
    let c = forward.optics(0.0, mu_s_prime).c;
    let (mut mu_a, steps) = match start {
        Some(s) => (s.max(0.0), 1),
        None => (0.0, MU_A_SLOPE_STEPS),
    };
    for _ in 0..steps {
        let next = (mu_a + (slope_at(mu_a)? - fit.slope_per_ps) / c).max(0.0);
        let step = (next - mu_a).abs();
        mu_a = next;
        if mu_a <= 0.0 || step <= 1e-4 * mu_a {
            break;
        }
    }
    Some(mu_a)
}

/// Newton steps of [`mu_a_model_corrected`] from 0 at most.
pub const MU_A_SLOPE_STEPS: usize = 4;

#[cfg(test)]
mod tests {
    use super::{late_slope, mu_a_model_corrected, pixel_sum, weighted_slope};
    use crate::scatter::grid::Lateral;
    use crate::scatter::model::tests::small_scene;
    use crate::scatter::model::{Forward, ModelKind};
    use crate::scatter::optics::KernelKind;

    /// On the model's own noiseless curve the model-corrected mu_a is the mu_a that made it:
    /// the Newton steps take up D's dependence on mu_a, which leaves the first step (the data
    /// slope less the model's at mu_a = 0) measurably low (here the first step reads 0.009926
    /// for 0.01, the converged estimate 0.010000).
    #[test]
    fn the_model_corrected_mu_a_is_the_models_own() {
        let f = Forward::new(small_scene(
            ModelKind::FullSlab,
            KernelKind::Extrapolated,
            Lateral::Periodic,
        ));
        let (mu_a, mu_s) = (0.01, 1.0);
        let t = vec![1.0; f.grid().pixels()];
        let b = f.response(&f.pieces(mu_a, mu_s), crate::scatter::Component::Value, &t);
        let curve = pixel_sum(&b, f.grid().pixels());
        let fit = late_slope(&curve, f.grid().bin_ps, 0.01, 0.3).expect("a late slope");
        let got = mu_a_model_corrected(&f, &t, mu_s, &fit, None).expect("an estimate");
        let at_zero = f.pixel_sum_curve(0.0, mu_s, &t);
        let c = f.optics(0.0, mu_s).c;
        let first = (weighted_slope(&at_zero, &fit.weights, f.grid().bin_ps).unwrap()
            - fit.slope_per_ps)
            / c;
        println!("converged {got:.6}, first step {first:.6}");
        assert!(
            (got / mu_a - 1.0).abs() < 1e-3 && (first / mu_a - 1.0).abs() > 5e-3,
            "converged {got:.6}, first step {first:.6}"
        );
    }
}
