//! Statistics shared by the numerics, the simulators and the studies: one copy of each.

use rand::Rng;
use rand_distr::{Distribution, Poisson};

/// Means below this are drawn as a single Bernoulli trial (see [`poisson`]).
const TINY_MEAN: f64 = 1e-9;

/// One Poisson draw of mean `mean`; 0 for a mean that is not positive and finite.
///
/// `rand_distr` 0.4 draws small means by multiplying uniforms until the product falls to
/// e^-mean; when e^-mean rounds to 1 (means below about 1e-16) the loop never runs and the draw
/// is -1. Means below 1e-9 are therefore drawn as one Bernoulli trial of probability `mean`,
/// exact to O(mean^2) (the chance of two or more counts), and large means that the
/// distribution refuses fall back to the rounded mean.
pub fn poisson<R: Rng + ?Sized>(mean: f64, rng: &mut R) -> f64 {
    if !(mean.is_finite() && mean > 0.0) {
        return 0.0;
    }
    if mean < TINY_MEAN {
        return if rng.gen::<f64>() < mean { 1.0 } else { 0.0 };
    }
    Poisson::new(mean).map_or(mean.round(), |d| d.sample(rng))
}

/// Poisson draws of every mean in `means` ([`poisson`]).
pub fn poisson_draws<R: Rng + ?Sized>(means: &[f64], rng: &mut R) -> Vec<f64> {
    means.iter().map(|&m| poisson(m, rng)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn tiny_zero_and_bad_means_never_draw_a_negative_count() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        // The means that made rand_distr 0.4 return -1 (e^-mean == 1 in f64).
        for m in [
            1e-300,
            1e-20,
            1e-17,
            5e-17,
            1e-12,
            0.0,
            -1.0,
            f64::NAN,
            f64::INFINITY,
        ] {
            for _ in 0..1000 {
                let k = poisson(m, &mut rng);
                assert!(k == 0.0 || k == 1.0, "mean {m}: drew {k}");
            }
        }
        // And the draws keep their mean where the distribution is used (1e5 draws of 3:
        // standard error 0.0055).
        let n = 100_000;
        let mean = (0..n).map(|_| poisson(3.0, &mut rng)).sum::<f64>() / n as f64;
        assert!(
            (mean - 3.0).abs() < 4.0 * (3.0f64 / n as f64).sqrt(),
            "{mean}"
        );
    }
}
