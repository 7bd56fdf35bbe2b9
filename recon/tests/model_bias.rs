//! The model-bias flag on replay-like counts, and the image-pair count a reconstruction
//! reports.
//!
//! Replay-like counts are made the way `simulate replay` makes them from Monte Carlo photons:
//! a finite sample of photons drawn from the exact expectation (here the full-slab model
//! itself, so the right model is known exactly), then Poisson counts about that sample scaled
//! to the budget. 1e7 counts from 1e6 photons reuse each photon f = 10 times: the counts'
//! dispersion about the exact expectation is 1 + f = 11, the shipped "A" mask's value
//! (`sim-devices/data/slab2x8-a`: 1e7 counts, 1.0e6 effective photons).

use allphotons_recon::scatter::synth::{expected_counts, mask, MaskShape, SynthSpec};
use allphotons_recon::scatter::*;
use rand::{Rng, SeedableRng};

const COUNTS: f64 = 1e7;
const PHOTONS: usize = 1_000_000;

fn scene(kernel: KernelKind, images: ImageTerms) -> SlabScene {
    SlabScene {
        grid: Grid {
            ny: 32,
            nx: 32,
            nt: 64,
            pitch_mm: 1.5,
            bin_ps: 50.0,
            t0_ps: 0.0,
            tsub: 4,
            lateral: Lateral::Periodic,
            irf: Irf::Gaussian { fwhm_ps: 150.0 },
        },
        n: 1.4,
        n_outside: 1.0,
        d1_mm: 8.0,
        d2_mm: 8.0,
        outside: Outside::Opaque,
        kernel,
        images,
        model: ModelKind::FullSlab,
        illumination: Illumination::Uniform,
    }
}

/// `photons` Monte Carlo photons drawn from the expectation `m` (multinomial, as a run fills
/// its bins), then Poisson counts about that sample scaled to `counts` in all.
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
        sample[cdf.partition_point(|&c| c < u).min(m.len() - 1)] += 1.0;
    }
    let s = counts / photons as f64;
    sample
        .iter()
        .map(|&k| allphotons_recon::stats::poisson(s * k, rng))
        .collect()
}

/// Counts from the right model (extrapolated kernel, converged image sum, mu_a = 0.01,
/// mu_s' = 1/mm, "A" mask), replay-like with f = 10.
fn data(seed: u64) -> Vec<f64> {
    let truth = Forward::new(scene(KernelKind::Extrapolated, ImageTerms::Converged));
    let m = mask(MaskShape::LetterA { stroke_mm: 6.0 }, 32, 32, 1.5);
    let spec = SynthSpec {
        mu_a: 0.01,
        mu_s_prime: 1.0,
        photons: COUNTS,
        dark_per_bin: 0.0,
    };
    let e = expected_counts(&truth, &m, &spec);
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    replay_like(&e, PHOTONS, COUNTS, &mut rng)
}

/// On replay-like counts the Poisson test (dispersion 1) flags the right model, the test at
/// the replay's dispersion does not, and wrong models are still flagged at that dispersion.
///
/// False-alarm rate: the default 1e-3 (its calibration over 2000 draws is checked in
/// `misfit::tests`). Expected statistics, derived:
/// - right model, dispersion 11: sum (b - m)^2 / (11 sum m) has mean 1, less what the fitted
///   parameters absorb (chiefly the 1024 mask values: at most ~1024 / 65536 = 1.6 % of the
///   noise), plus the mask prior's pull (~6 % of the Poisson noise at 1e7 counts, so ~0.5 %
///   of noise 11 times larger); its null sd here is sqrt(2 sum m^2 + ...) / sum m = 0.014. So
///   it lies within 1 +- (0.016 + 4 sd), inside [0.93, 1.06], and is not flagged;
/// - the same fit tested as Poisson: the same misfit over 1 x sum m, i.e. 11 x that, ~10.8,
///   hundreds of sd above 1: flagged;
/// - wrong models must exceed the scaled noise by more than z(1e-3) = 3.09 sd.
#[test]
fn model_bias_flag_scales_with_the_replay_dispersion() {
    let b = data(3);
    let phi = 1.0 + COUNTS / PHOTONS as f64;
    let right = Forward::new(scene(KernelKind::Extrapolated, ImageTerms::Converged));
    let at = |d: f64, s: Settings| Settings {
        count_dispersion: d,
        ..s
    };
    let r = reconstruct(&right, &b, &at(phi, Settings::default())).unwrap();
    let t = &r.misfit_test;
    println!(
        "right model, dispersion {phi}: statistic {:.4} (sd {:.4}, z {:.2})",
        t.statistic, t.sigma, t.z
    );
    assert!((0.93..=1.06).contains(&t.statistic), "{t:?}");
    assert!(!t.biased && t.p_value > 1e-3, "{t:?}");
    // The misfit test's own reason (these counts come from the full slab with a mostly opaque
    // mask, a mask light crosses once, so the re-crossing test names mu_a here by design:
    // `recon/tests/accuracy.rs` asserts that).
    assert!(
        !r.low_confidence
            .iter()
            .any(|l| l.starts_with("model bias: misfit")),
        "{:?}",
        r.low_confidence
    );
    let u = reconstruct(&right, &b, &at(1.0, Settings::default())).unwrap();
    let tu = &u.misfit_test;
    println!(
        "right model tested as Poisson: statistic {:.3} (z {:.0})",
        tu.statistic, tu.z
    );
    assert!(tu.biased && tu.z > 100.0, "{tu:?}");
    assert!((tu.statistic / phi - t.statistic).abs() < 1e-9 * t.statistic);
    assert!(u
        .low_confidence
        .iter()
        .any(|l| l.starts_with("model bias: misfit")));
    // Wrong models at the replay's dispersion: the thesis kernel (zero fluence on the physical
    // faces) on index-mismatched data, and mu_a fixed at the naive late slope (eq. 2.16,
    // 20-30 % high in a finite slab, docs/physics-references.md B.4).
    let thesis_kernel = Forward::new(scene(KernelKind::Thesis, ImageTerms::Converged));
    let naive = Settings {
        mu_a_mode: MuAMode::Naive,
        ..Settings::default()
    };
    for (name, f, s) in [
        ("thesis kernel", &thesis_kernel, Settings::default()),
        ("naive mu_a", &right, naive),
    ] {
        let w = reconstruct(f, &b, &at(phi, s)).unwrap();
        let tw = &w.misfit_test;
        println!(
            "{name}: statistic {:.3} (z {:.1}), mu_s' {:.4}, mu_a {:.5}",
            tw.statistic, tw.z, w.mu_s_prime, w.mu_a
        );
        assert!(tw.biased && tw.z > 3.09, "{name}: {tw:?}");
        assert!(w
            .low_confidence
            .iter()
            .any(|l| l.starts_with("model bias: misfit")));
    }
}

/// The reported image-pair count is the one the model summed: a truncated sum reports its
/// count and fits differently; the converged sum reports the largest count among its slab
/// Green's functions (d1, d2 and the full slab d1 + d2), rebuilt here independently at the
/// fitted coefficients.
#[test]
fn reconstruction_reports_the_image_pairs_it_summed() {
    let b = data(4);
    let phi = 1.0 + COUNTS / PHOTONS as f64;
    let settings = Settings {
        count_dispersion: phi,
        ..Settings::default()
    };
    let conv = Forward::new(scene(KernelKind::Extrapolated, ImageTerms::Converged));
    let rc = reconstruct(&conv, &b, &settings).unwrap();
    let o = conv.optics(rc.mu_a, rc.mu_s_prime);
    let g = conv.grid();
    let t_end = g.fine_time(g.n_fine() - 1) + g.fine_step();
    let expected = [8.0, 8.0, 16.0]
        .iter()
        .map(|&s| SlabGreen::new(o, s, SourceDepth::Z0, t_end).image_pairs())
        .max()
        .unwrap();
    assert_eq!(rc.image_pairs, expected);
    // The 8 mm slabs need the most: for 3.2 ns, q = 4 D c t = 904 mm^2, the images must
    // reach sqrt(s^2 + q ln 1e12) = 158 mm at a period of s + 2 z_e = 11.9 mm: m = -9..9.
    assert_eq!(rc.image_pairs, 19);
    for p in [2, 6] {
        let f = Forward::new(scene(KernelKind::Extrapolated, ImageTerms::Pairs(p)));
        let r = reconstruct(&f, &b, &settings).unwrap();
        println!(
            "{p} pairs: mu_s' {:.4} mu_a {:.5} statistic {:.4} (converged: {:.4}, {:.4}, {:.4})",
            r.mu_s_prime,
            r.mu_a,
            r.misfit_test.statistic,
            rc.mu_s_prime,
            rc.mu_a,
            rc.misfit_test.statistic
        );
        assert_eq!(r.image_pairs, p);
        if p == 2 {
            // m = 0, 1 only: the next images (m = -1, 2) sit 3 s + 4 z_e = 56 mm from the exit
            // face, e^(-56^2 / 904) = 3 % of the leading term by the end of the window: far
            // more than the noise allows.
            assert!(r.misfit_test.biased, "{:?}", r.misfit_test);
        } else {
            // m = -2 ..= 3: in the full slab, which sets the model's temporal envelope, the
            // first omitted images sit 5 s + 8 z_e = 96 mm away, e^(-96^2 / 904) = 4e-5 of the
            // leading term (the 8 mm kernels enter only through the lateral shape
            // H(k, t) / H(0, t), where their truncation largely cancels): the converged fit.
            assert!((r.mu_s_prime - rc.mu_s_prime).abs() < 1e-3 * rc.mu_s_prime);
            assert!(!r.misfit_test.biased, "{:?}", r.misfit_test);
        }
    }
}
