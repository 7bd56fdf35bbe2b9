//! The model-bias test: is a fitted model's misfit larger than the counting noise allows?
//!
//! Statistic: `X = sum_i (b_i - m_i)^2 / phi`, the least-squares misfit of the counts `b` against
//! the fitted model `m` (on the data's scale), divided by the counts' dispersion `phi` = variance
//! over mean. For a camera the counts are Poisson about their expectation, `phi = 1`. Counts
//! redrawn from Monte Carlo replay data reuse each Monte Carlo photon `f` times on average, so
//! about the exact expectation they vary by `phi = 1 + f` (the replay source knows `f`; see
//! `Replay::effective_photons` in the simulators). Testing replay data with `phi = 1` flags any
//! model, the right one included, as biased.
//!
//! Null distribution (the model is the expectation): each residual has variance `phi m_i`, so
//! `E[X] = sum m`. For compound-Poisson counts (a Poisson number of photons, each worth a
//! Poisson(f) number of counts) the residual's fourth cumulant is
//! `kappa4 = m (phi^3 + 3 phi^2 - 2 phi - 1)` (1 x m for Poisson). With the counts'
//! covariance `C = diag(m) + E` (E the excess, `sum E_ii = (phi - 1) sum m`),
//! `Var[sum r^2] = 2 tr(C^2) + sum kappa4 = 2 sum m^2 (1 + 2 a1 x + a2 x^2) + sum kappa4`,
//! `x = phi - 1`, where `a1 = sum m_i E_ii / (x sum m^2)` and `a2 = sum_ij E_ij^2 / (x^2 sum m^2)`
//! are 1 for independent bins of one dispersion; replay data, whose photons carry unequal
//! weights and are shared between neighbouring bins by the IRF, have larger ones, which the
//! replay source computes (`Replay::noise`). So
//! `Var[X] = (2 sum m^2 (1 + 2 a1 x + a2 x^2) + sum kappa4) / phi^2`.
//! X is a weighted sum of many chi-square(1)
//! variables; it is taken as a scaled chi-square `a chi2_nu` with the same mean and variance
//! (Satterthwaite, 1946): `nu = 2 (sum m)^2 / Var[X]`, and its upper tail is evaluated with the
//! Wilson-Hilferty cube-root normal approximation, accurate to well under 1 % in the tail for
//! `nu` above a few tens. Fitted parameters only absorb residual, so a right model's X is
//! smaller than this null says: the false-alarm rate is at most the stated one.
//!
//! Not modelled: the fourth-order cross terms of bin-correlated counts (they scale like
//! `1 / photons per bin` against the terms kept).

/// The outcome of [`misfit_test`].
#[derive(Clone, Debug, PartialEq)]
pub struct MisfitTest {
    /// Dispersion phi the counts were assumed to have (1 = Poisson).
    pub dispersion: f64,
    /// Variance coefficients `[a1, a2]` of the excess noise assumed (`[1, 1]` = independent
    /// bins of one dispersion).
    pub coefficients: [f64; 2],
    /// `sum (b - m)^2 / (phi sum m)`: 1 expected for a right model.
    pub statistic: f64,
    /// Standard deviation of `statistic` under the null, `sqrt(Var[X]) / sum m`.
    pub sigma: f64,
    /// Effective degrees of freedom nu of the scaled chi-square.
    pub dof: f64,
    /// Normal score of the statistic (Wilson-Hilferty).
    pub z: f64,
    /// Probability of a statistic at least this large from a right model.
    pub p_value: f64,
    /// The false-alarm rate the flag is set at.
    pub false_alarm: f64,
    /// `p_value < false_alarm`: the misfit is larger than the noise allows.
    pub biased: bool,
}

/// Upper-tail probability of the standard normal, `P(Z > z)`.
pub fn normal_upper_tail(z: f64) -> f64 {
    0.5 * libm::erfc(z / std::f64::consts::SQRT_2)
}

/// The z with `P(Z > z) = p` (bisection on [`normal_upper_tail`]; `p` clamped to
/// [1e-300, 1 - 1e-16]).
pub fn normal_upper_quantile(p: f64) -> f64 {
    let p = p.clamp(1e-300, 1.0 - 1e-16);
    let (mut lo, mut hi) = (-40.0, 40.0);
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if normal_upper_tail(mid) > p {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// Tests the counts `b` against the model `m` (same layout and scale) for counts of dispersion
/// `dispersion` (values below 1 count as 1) whose excess noise has the variance coefficients
/// `coefficients = [a1, a2]` (see the module docs; `[1, 1]` for independent bins of one
/// dispersion), flagging at the false-alarm rate `false_alarm`.
///
/// # Panics
/// If `b` and `m` differ in length.
pub fn misfit_test(
    b: &[f64],
    m: &[f64],
    dispersion: f64,
    coefficients: [f64; 2],
    false_alarm: f64,
) -> MisfitTest {
    assert_eq!(
        b.len(),
        m.len(),
        "counts and model must have one value per bin"
    );
    let phi = if dispersion.is_finite() {
        dispersion.max(1.0)
    } else {
        1.0
    };
    let (mut s, mut sum_m, mut sum_m2) = (0.0, 0.0, 0.0);
    for (&bi, &mi) in b.iter().zip(m) {
        let r = bi - mi;
        s += r * r;
        let mi = mi.max(0.0);
        sum_m += mi;
        sum_m2 += mi * mi;
    }
    let [a1, a2] = coefficients.map(|a| if a.is_finite() { a.max(0.0) } else { 1.0 });
    let x = phi - 1.0;
    let kappa4 = (phi.powi(3) + 3.0 * phi * phi - 2.0 * phi - 1.0) * sum_m;
    let var = (2.0 * sum_m2 * (1.0 + 2.0 * a1 * x + a2 * x * x) + kappa4) / (phi * phi);
    let x = s / phi;
    let (statistic, sigma, dof, z) = if sum_m > 0.0 && var > 0.0 {
        let nu = 2.0 * sum_m * sum_m / var;
        let ratio = x / sum_m;
        let h = 2.0 / (9.0 * nu);
        let z = (ratio.cbrt() - (1.0 - h)) / h.sqrt();
        (ratio, var.sqrt() / sum_m, nu, z)
    } else {
        (f64::NAN, f64::NAN, 0.0, f64::NAN)
    };
    let p_value = if z.is_finite() {
        normal_upper_tail(z)
    } else {
        1.0
    };
    MisfitTest {
        dispersion: phi,
        coefficients: [a1, a2],
        statistic,
        sigma,
        dof,
        z,
        p_value,
        false_alarm,
        biased: p_value < false_alarm,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn normal_quantile_inverts_the_tail() {
        // Reference values of the standard normal: P(Z > 1.959964) = 0.025,
        // P(Z > 3.090232) = 1e-3.
        assert!((normal_upper_quantile(0.025) - 1.959964).abs() < 1e-6);
        assert!((normal_upper_quantile(1e-3) - 3.090232).abs() < 1e-6);
        assert!((normal_upper_tail(0.0) - 0.5).abs() < 1e-15);
    }

    /// A smooth positive "expectation" over `n` bins spanning 0.05 to ~200 counts.
    fn expectation(n: usize, scale: f64) -> Vec<f64> {
        (0..n)
            .map(|i| {
                let x = i as f64 / n as f64;
                scale * (0.05 + 200.0 * (-(x - 0.3).powi(2) / 0.02).exp())
            })
            .collect()
    }

    /// Replay-like counts: `photons` Monte Carlo photons drawn from `m` (multinomial, as a
    /// Monte Carlo run fills bins), then `counts` Poisson counts about that sample scaled to the
    /// budget. Each photon is reused counts / photons times on average.
    fn replay_like(m: &[f64], photons: usize, counts: f64, rng: &mut impl Rng) -> Vec<f64> {
        let total: f64 = m.iter().sum();
        let cdf: Vec<f64> = m
            .iter()
            .scan(0.0, |acc, v| {
                *acc += v / total;
                Some(*acc)
            })
            .collect();
        let mut sample = vec![0.0; m.len()];
        for _ in 0..photons {
            let u: f64 = rng.gen();
            let i = cdf.partition_point(|&c| c < u).min(m.len() - 1);
            sample[i] += 1.0;
        }
        let s = counts / photons as f64;
        sample
            .iter()
            .map(|&k| crate::stats::poisson(s * k, rng))
            .collect()
    }

    /// The false-alarm rate is what it says, for Poisson counts and for replay-like counts with
    /// the replay's dispersion, and replay-like counts tested as Poisson are always flagged.
    ///
    /// 2000 draws at a nominal rate of 5 %: the number of flags is binomial, sd =
    /// sqrt(2000 x 0.05 x 0.95) = 9.7, so 100 +- 4 sd = [61, 139] holds at a 6e-5 chance of a
    /// spurious failure. The model here is the exact expectation (nothing fitted).
    #[test]
    fn false_alarm_rate_holds_for_poisson_and_replay_counts() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let n = 4000;
        let alpha = 0.05;
        // Poisson counts about m.
        let m = expectation(n, 1.0);
        let mut flags = 0;
        for _ in 0..2000 {
            let b: Vec<f64> = m
                .iter()
                .map(|&v| crate::stats::poisson(v, &mut rng))
                .collect();
            flags += usize::from(misfit_test(&b, &m, 1.0, [1.0, 1.0], alpha).biased);
        }
        assert!(
            (61..=139).contains(&flags),
            "Poisson: {flags} of 2000 flagged"
        );
        // Replay-like: 2e4 photons reused f = 10 times (phi = 11).
        let counts: f64 = m.iter().sum::<f64>() * 10.0;
        let photons = 20_000;
        let f = counts / photons as f64;
        let m10: Vec<f64> = m.iter().map(|v| v * 10.0).collect();
        let (mut scaled, mut unscaled) = (0, 0);
        let mut stats = Vec::new();
        for _ in 0..2000 {
            let b = replay_like(&m10, photons, counts, &mut rng);
            let t = misfit_test(&b, &m10, 1.0 + f, [1.0, 1.0], alpha);
            scaled += usize::from(t.biased);
            stats.push(t.statistic);
            unscaled += usize::from(misfit_test(&b, &m10, 1.0, [1.0, 1.0], alpha).biased);
        }
        assert!(
            (61..=139).contains(&scaled),
            "replay, scaled: {scaled} of 2000 flagged"
        );
        assert_eq!(unscaled, 2000, "replay tested as Poisson");
        // The statistic's mean is 1 within its standard error (sd / sqrt(2000)).
        let mean = stats.iter().sum::<f64>() / stats.len() as f64;
        let sd = (stats.iter().map(|s| (s - mean).powi(2)).sum::<f64>() / 1999.0).sqrt();
        assert!(
            (mean - 1.0).abs() < 4.0 * sd / 2000f64.sqrt(),
            "mean {mean} sd {sd}"
        );
    }

    /// Replay photons shared between neighbouring bins (an IRF of shares 1/4, 1/2, 1/4)
    /// correlate the excess noise. With the dispersion and variance coefficients the replay
    /// source reports (computed here as `Replay::noise` computes them, from the sample
    /// covariance's expectation `S_ij = sum_o n_o s_(i-o) s_(j-o)`), the false-alarm rate is
    /// what it says. Taken as independent bins (a1 = a2 = 1) the spread is underestimated by
    /// about sqrt(1 + rho) = 1.4, rho = sum_(k != 0) (autocorrelation of the shares)^2 =
    /// 2 ((1/2 / 3/4)^2 + (1/8 / 3/4)^2) = 0.94, and a nominal 5 % becomes ~10 %. Same binomial
    /// band as above: [61, 139] of 2000.
    #[test]
    fn false_alarm_rate_holds_for_bin_correlated_replay_counts() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(11);
        let alpha = 0.05;
        let share = [0.25, 0.5, 0.25];
        // Photon origins: a smooth density over 4000 bins; bins i = o - 1, o, o + 1.
        let origin = expectation(4000, 1.0);
        let n = origin.len();
        let photons = 20_000usize;
        let counts = 4e5;
        let s = counts / photons as f64;
        let total: f64 = origin.iter().sum();
        let p: Vec<f64> = origin.iter().map(|v| v / total).collect();
        let mut m = vec![0.0; n];
        let mut band = vec![[0.0; 3]; n]; // band[i][k] = E S_(i, i + k)
        for o in 0..n {
            for (a, sa) in share.iter().enumerate() {
                let Some(i) = (o + a).checked_sub(1).filter(|&i| i < n) else {
                    continue;
                };
                m[i] += s * photons as f64 * p[o] * sa;
                for (b2, sb) in share.iter().enumerate().skip(a) {
                    if let Some(j) = (o + b2).checked_sub(1).filter(|&j| j < n) {
                        band[i][j - i] += photons as f64 * p[o] * sa * sb;
                    }
                }
            }
        }
        let sum_m: f64 = m.iter().sum();
        let diag: f64 = band.iter().map(|b| b[0] * b[0]).sum();
        let off: f64 = band.iter().map(|b| 2.0 * (b[1] * b[1] + b[2] * b[2])).sum();
        let sum_s: f64 = band.iter().map(|b| b[0]).sum();
        let phi = 1.0 + s * s * sum_s / sum_m;
        let rho = off / diag;
        assert!((0.9..1.0).contains(&rho), "rho {rho}");
        // a1, a2 as Replay::noise defines them, with l = m / s the sample cube's expectation.
        let l: Vec<f64> = m.iter().map(|v| v / s).collect();
        let (sum_l, sum_l2) = (l.iter().sum::<f64>(), l.iter().map(|v| v * v).sum::<f64>());
        let sum_ls: f64 = l.iter().zip(&band).map(|(li, b)| li * b[0]).sum();
        let a1 = sum_ls * sum_l / (sum_l2 * sum_s);
        let a2 = (diag + off) * sum_l * sum_l / (sum_s * sum_s * sum_l2);
        let cdf: Vec<f64> = p
            .iter()
            .scan(0.0, |acc, v| {
                *acc += v;
                Some(*acc)
            })
            .collect();
        let (mut with, mut without) = (0, 0);
        for _ in 0..2000 {
            let mut lambda = vec![0.0; n];
            for _ in 0..photons {
                let u: f64 = rng.gen();
                let o = cdf.partition_point(|&c| c < u).min(n - 1);
                for (a, sa) in share.iter().enumerate() {
                    if let Some(i) = (o + a).checked_sub(1).filter(|&i| i < n) {
                        lambda[i] += sa;
                    }
                }
            }
            let b: Vec<f64> = lambda
                .iter()
                .map(|&l| crate::stats::poisson(s * l, &mut rng))
                .collect();
            with += usize::from(misfit_test(&b, &m, phi, [a1, a2], alpha).biased);
            without += usize::from(misfit_test(&b, &m, phi, [1.0, 1.0], alpha).biased);
        }
        assert!((61..=139).contains(&with), "with rho: {with} of 2000");
        assert!(without > 139, "without rho: {without} of 2000");
    }
}
