//! What the counting noise leaves of the medium estimates: their 1-sigma intervals
//! ([`medium_sigmas`]).
//!
//! They rest on one linearisation: each estimate of (mu_s', mu_a) solves estimating equations
//! `psi(theta, b) = 0`, so near the estimate `d theta = I d b` with the influence
//! `I = M^-1 G^T` (`M = -d psi / d theta`, `G = d psi / d b`). Its rows are the estimates'
//! sensitivities to every count; with the counts' covariance `C` about the model, the
//! covariance of any linear combination `w . d theta` is `(w I) C (w I)^T`.

use super::estimate::{project_out_linear, varpro, varpro_gradient, SlopeFit};
use super::model::Forward;
use super::pipeline::{self, chosen_mu_a, MuAMode};
use super::transfer::{Component, Need};

/// Where the schedule's mu_a comes from, for [`medium_sigmas`].
#[derive(Clone, Copy, Debug)]
#[non_exhaustive]
pub enum MuASource<'a> {
    /// Fitted jointly with mu_s' by least squares (LM with `fit_mu_a`).
    Joint,
    /// From the late slope of the pixel-summed curve (the slope fit's bins and weights), by
    /// the given estimate.
    Slope {
        /// The slope fit the estimate used.
        fit: &'a SlopeFit,
        /// The estimate.
        mode: MuAMode,
    },
}

/// The model linearised about an estimate: the projected derivatives in mu_s' and mu_a (the
/// amplitude, and a free floor, eliminated as in the variable-projection fit) and the counts'
/// variance `phi m` per bin.
struct Linearised<'a> {
    forward: &'a Forward,
    t: &'a [f64],
    mu_a: f64,
    mu_s_prime: f64,
    js: Vec<f64>,
    ja: Vec<f64>,
    var: Vec<f64>,
}

fn dot(x: &[f64], y: &[f64]) -> f64 {
    x.iter().zip(y).map(|(a, b)| a * b).sum()
}

impl<'a> Linearised<'a> {
    #[allow(clippy::too_many_arguments)]
    fn new(
        forward: &'a Forward,
        t: &'a [f64],
        b: &[f64],
        mu_a: f64,
        mu_s_prime: f64,
        background: bool,
        dispersion: f64,
    ) -> Self {
        let phi = pipeline::dispersion(dispersion);
        let vp = varpro(forward, t, b, mu_a, mu_s_prime, Need::ALL, background);
        let (_, du_s) = varpro_gradient(forward, &vp, t, Component::DMuSp);
        let (_, du_a) = varpro_gradient(forward, &vp, t, Component::DMuA);
        let project = |du: &[f64]| project_out_linear(&vp, du);
        let js = project(&du_s);
        let ja = project(&du_a);
        let var =
            vp.u.iter()
                .map(|u| phi * (vp.amplitude * u + vp.background).max(0.0))
                .collect();
        Linearised {
            forward,
            t,
            mu_a,
            mu_s_prime,
            js,
            ja,
            var,
        }
    }

    /// `sum_i var_i x_i y_i`.
    fn cdot(&self, x: &[f64], y: &[f64]) -> f64 {
        x.iter()
            .zip(y)
            .zip(&self.var)
            .map(|((a, b), v)| a * b * v)
            .sum()
    }

    /// The influence rows `[d mu_s' / d b, d mu_a / d b]` of the estimator that takes mu_a
    /// from `source`; `None` where its equations are singular.
    fn influence(&self, source: MuASource<'_>) -> Option<[Vec<f64>; 2]> {
        let (js, ja) = (&self.js, &self.ja);
        // rows of G (d psi / d b) and M (-d psi / d theta), theta = (mu_s', mu_a)
        let (g2, m): (Vec<f64>, [[f64; 2]; 2]) = match source {
            MuASource::Joint => (
                ja.clone(),
                [[dot(js, js), dot(js, ja)], [dot(ja, js), dot(ja, ja)]],
            ),
            MuASource::Slope { fit, mode } => {
                let (forward, t, mu_s_prime) = (self.forward, self.t, self.mu_s_prime);
                let mu_a = self.mu_a;
                let npix = forward.grid().pixels();
                let bin_ps = forward.grid().bin_ps;
                let w = &fit.weights;
                let ws: f64 = w.iter().sum();
                let tm = w
                    .iter()
                    .enumerate()
                    .map(|(i, wi)| wi * i as f64)
                    .sum::<f64>()
                    / ws;
                let sxx: f64 = w
                    .iter()
                    .enumerate()
                    .map(|(i, wi)| wi * (i as f64 - tm).powi(2))
                    .sum();
                // mu_a = h(mu_s', slope): d h / d slope = -1 / c; d h / d mu_s' by differences
                let c = forward.optics(0.0, mu_s_prime).c;
                let h = |s: f64| chosen_mu_a(forward, fit, s, t, mode, Some(mu_a));
                let ds = 1e-3 * mu_s_prime;
                let h_s = (h(mu_s_prime + ds) - h(mu_s_prime - ds)) / (2.0 * ds);
                // d slope / d c_t = (t - tm) / (sxx bin_ps) in the fit's bins (weights = counts)
                let mut k = vec![0.0; js.len()];
                for (tb, wi) in w.iter().enumerate() {
                    if *wi > 0.0 && sxx > 0.0 {
                        let v = -(tb as f64 - tm) / (sxx * bin_ps * c);
                        k[tb * npix..(tb + 1) * npix]
                            .iter_mut()
                            .for_each(|x| *x = v);
                    }
                }
                (k, [[dot(js, js), dot(js, ja)], [-h_s, 1.0]])
            }
        };
        let det = m[0][0] * m[1][1] - m[0][1] * m[1][0];
        if !(det.is_finite() && det.abs() > 0.0) {
            return None;
        }
        let mi = [
            [m[1][1] / det, -m[0][1] / det],
            [-m[1][0] / det, m[0][0] / det],
        ];
        let row = |r: [f64; 2]| -> Vec<f64> {
            js.iter()
                .zip(&g2)
                .map(|(a, b)| r[0] * a + r[1] * b)
                .collect()
        };
        Some([row(mi[0]), row(mi[1])])
    }
}

/// 1-sigma uncertainties of (mu_s', mu_a) from the counting noise, the mask T held at its
/// estimate, the amplitude (and a free floor) profiled.
///
/// The estimates solve estimating equations: mu_s' the least-squares equation
/// `psi_s = J_s^T (b - m) = 0` (J the derivatives of the model with the linear parameters
/// projected out, as in the variable-projection fit), mu_a either the same equation in mu_a
/// (`Joint`) or `psi_a = mu_a - h(mu_s', slope(b)) = 0` (`Slope`: the late-slope estimate,
/// whose slope is a weighted least-squares fit of ln of the pixel-summed counts). Linearised,
/// `M d theta = G^T d b` with `M = -d psi / d theta` and `G = d psi / d b`, so the covariance is
/// the sandwich `M^-1 G^T C G M^-T` with `C = diag(phi m)` the counts' covariance about the
/// model (phi the dispersion; 1 for a camera). For the Poisson maximum-likelihood estimate the
/// sandwich would reduce to the inverse Fisher information; here the estimators are least
/// squares, so it is the sandwich that describes them. Correlations between bins of replayed
/// counts are not included (their dispersion is). NaN where the equations are singular.
#[allow(clippy::too_many_arguments)]
pub fn medium_sigmas(
    forward: &Forward,
    t: &[f64],
    b: &[f64],
    mu_a: f64,
    mu_s_prime: f64,
    background: bool,
    dispersion: f64,
    source: MuASource<'_>,
) -> (f64, f64) {
    let lin = Linearised::new(forward, t, b, mu_a, mu_s_prime, background, dispersion);
    match lin.influence(source) {
        Some([s, a]) => (lin.cdot(&s, &s).sqrt(), lin.cdot(&a, &a).sqrt()),
        None => (f64::NAN, f64::NAN),
    }
}
