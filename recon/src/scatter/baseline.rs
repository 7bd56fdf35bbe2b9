//! Baselines kept for comparison (thesis section 2.4): the time-averaged frame, the
//! early-arriving (time-gated) photons, and closed-form optical properties after Patterson,
//! Chance & Wilson (Appl. Opt. 28, 2331, 1989).

use super::estimate::{late_slope, pixel_sum};
use super::optics::Optics;

/// Sum over time of a `[t][y][x]` array: the time-averaged frame (up to a factor).
pub fn time_averaged(data: &[f64], pixels: usize) -> Vec<f64> {
    let mut out = vec![0.0; pixels];
    for frame in data.chunks(pixels) {
        out.iter_mut().zip(frame).for_each(|(o, v)| *o += v);
    }
    out
}

/// The early-photon frame and the gate that made it.
#[derive(Clone, Debug, PartialEq)]
pub struct EarlyPhotons {
    /// Counts per pixel summed over the bins up to and including `gate`.
    pub frame: Vec<f64>,
    /// The first bin at which the pixel-summed curve reaches the fraction of its maximum.
    pub gate: usize,
}

/// Sum of the bins up to and including the first bin at which the pixel-summed curve reaches
/// `fraction` of its maximum. Returns the frame and that bin.
pub fn early_photons(data: &[f64], pixels: usize, fraction: f64) -> EarlyPhotons {
    let curve = pixel_sum(data, pixels);
    let peak = curve.iter().cloned().fold(0.0, f64::max);
    let gate = curve
        .iter()
        .position(|&v| v >= fraction * peak)
        .unwrap_or(0);
    let mut out = vec![0.0; pixels];
    for frame in data.chunks(pixels).take(gate + 1) {
        out.iter_mut().zip(frame).for_each(|(o, v)| *o += v);
    }
    EarlyPhotons { frame: out, gate }
}

/// Closed-form optical properties from the pixel-summed transmittance curve.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ClosedForm {
    /// mu_a from the naive late slope, 1/mm.
    pub mu_a: f64,
    /// mu_s' from the peak time, 1/mm.
    pub mu_s_prime: f64,
    /// Peak time used, ps.
    pub t_max_ps: f64,
}

/// Patterson-style estimates: mu_a = -slope/c; the laterally integrated single-term
/// transmittance F ~ t^(-3/2) exp(-mu_a c t - (s - z0)^2/(4 D c t)) peaks where
/// D = (s - z0)^2 / (c t_max (6 + 4 mu_a c t_max)), so mu_s' = 1/(3D) - mu_a (iterated for z0).
pub fn closed_form(
    curve: &[f64],
    bin_ps: f64,
    t0_ps: f64,
    thickness: f64,
    optics: &Optics,
) -> Option<ClosedForm> {
    let fit = late_slope(curve, bin_ps, 0.01, 0.3)?;
    let c = optics.c;
    let mu_a = (-fit.slope_per_ps / c).max(0.0);
    let (i, _) = curve
        .iter()
        .enumerate()
        .fold((0, f64::MIN), |a, (i, &v)| if v > a.1 { (i, v) } else { a });
    // parabolic refinement of the peak
    let frac = if i > 0 && i + 1 < curve.len() {
        let (a, b, d) = (curve[i - 1], curve[i], curve[i + 1]);
        let den = a - 2.0 * b + d;
        if den < 0.0 {
            0.5 * (a - d) / den
        } else {
            0.0
        }
    } else {
        0.0
    };
    let t_max = t0_ps + (i as f64 + 0.5 + frac) * bin_ps;
    if t_max <= 0.0 {
        return None;
    }
    let mut musp = 1.0;
    for _ in 0..20 {
        let z0 = 1.0 / musp;
        let l = (thickness - z0).max(0.1 * thickness);
        let d = l * l / (c * t_max * (6.0 + 4.0 * mu_a * c * t_max));
        musp = (1.0 / (3.0 * d) - mu_a).max(1e-3);
    }
    Some(ClosedForm {
        mu_a,
        mu_s_prime: musp,
        t_max_ps: t_max,
    })
}
