//! Reconstruction on the project's own Monte Carlo data (`sim-devices/data`, made by the slab
//! Monte Carlo of `sim-devices`, which shares nothing with these diffusion models): data that no
//! fitted model generated. The measurement folders are read here as plain `.npy` bytes (the
//! recon crate itself does no I/O and does not depend on sim-devices).

use allphotons_recon::scatter::metrics::iou_half_max;
use allphotons_recon::scatter::*;

mod common;
use common::{cube, plane, A_HIST, A_MASK, CLEAR_HIST};

fn scene(model: ModelKind, lateral: Lateral, tsub: usize) -> SlabScene {
    SlabScene {
        grid: Grid {
            ny: 32,
            nx: 32,
            nt: 64,
            pitch_mm: 1.5,
            bin_ps: 50.0,
            t0_ps: 0.0,
            tsub,
            lateral,
            irf: Irf::Gaussian { fwhm_ps: 150.0 },
        },
        n: 1.4,
        n_outside: 1.0,
        d1_mm: 8.0,
        d2_mm: 8.0,
        outside: Outside::Opaque,
        kernel: KernelKind::Extrapolated,
        images: ImageTerms::Converged,
        model,
        illumination: Illumination::Uniform,
    }
}

#[test]
#[ignore = "survey: prints each model on the shipped Monte Carlo data"]
fn survey_models_on_monte_carlo() {
    let mask = plane(A_MASK);
    for (name, bytes) in [("A", A_HIST), ("clear", CLEAR_HIST)] {
        let b = cube(bytes);
        for (model, lateral) in [
            (ModelKind::FullSlab, Lateral::Periodic),
            (ModelKind::Thesis, Lateral::ZeroPadded),
            (ModelKind::PerforatedSheet, Lateral::Periodic),
            (ModelKind::PerforatedSheet, Lateral::ZeroPadded),
        ] {
            let f = Forward::new(scene(model, lateral, 2));
            let t0 = std::time::Instant::now();
            let r = reconstruct(&f, &b, &Settings::default()).unwrap();
            println!(
                "{name} {} {lateral:?}: mu_s' {:.4} mu_a {:.5} IoU {:.3} Tm {:.3} misfit {:.2} ({:.1} s)",
                model.name(),
                r.mu_s_prime,
                r.mu_a,
                iou_half_max(&r.target, &mask),
                f.sheet_reference(),
                r.misfit_test.statistic,
                t0.elapsed().as_secs_f64()
            );
        }
    }
}

/// The shipped Monte Carlo slabs with a uniform floor of 20 % and 100 % of the signal's total
/// added (Poisson counts, as dark counts and ambient light arrive): with the background fitted
/// jointly, mu_s' stays within 3 % and mu_a within 15 % of the same reconstruction of the data
/// without the floor, and the floor is recovered within 5 %. Default model (full slab,
/// periodic).
///
/// The shipped window starts with the pulse (t0 = 0) and the light is in its first bin (2.4 %
/// of the peak, IRF included), so it has no bins before the first arrivals. Here the window is
/// opened `PRE` bins earlier: those bins are zero before the floor is added. That is what the
/// camera would have recorded there except in the last of them, where the IRF's early tail
/// would put ~0.2 % of the peak; the floor's evidence is the bins where the model is below
/// 1e-4 of its peak, which excludes that one.
#[test]
fn a_uniform_floor_is_fitted_jointly_on_monte_carlo_slabs() {
    use rand::SeedableRng;
    use rand_distr::{Distribution, Poisson};
    const PRE: usize = 4;
    let cases = [("A", A_HIST, 11.0), ("clear", CLEAR_HIST, 5.24)];
    let mut sc = scene(ModelKind::FullSlab, Lateral::Periodic, 2);
    sc.grid.nt = 64 + PRE;
    sc.grid.t0_ps = -(PRE as f64) * sc.grid.bin_ps;
    let f = Forward::new(sc);
    for (name, bytes, dispersion) in cases {
        let mut b = vec![0.0; PRE * 1024];
        b.extend(cube(bytes));
        let plain = Settings {
            count_dispersion: dispersion,
            ..Settings::default()
        };
        let with_floor = Settings {
            background: Background::Uniform,
            ..plain.clone()
        };
        let r0 = reconstruct(&f, &b, &plain).unwrap();
        let total: f64 = b.iter().sum();
        for (share, seed) in [(0.2, 1u64), (1.0, 2)] {
            let level = share * total / b.len() as f64;
            let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
            let noise = Poisson::new(level).unwrap();
            let bf: Vec<f64> = b.iter().map(|v| v + noise.sample(&mut rng)).collect();
            let r = reconstruct(&f, &bf, &with_floor).unwrap();
            let (ds, da) = (r.mu_s_prime / r0.mu_s_prime - 1.0, r.mu_a / r0.mu_a - 1.0);
            let df = r.background_per_bin / level - 1.0;
            println!(
                "{name} + floor {share}: mu_s' {:.4} ({:+.2} %), mu_a {:.5} ({:+.1} %) against \
                 {:.4} / {:.5}; floor {:.3} +- {:.3} per bin (added {level:.3}, {:+.2} %)",
                r.mu_s_prime,
                100.0 * ds,
                r.mu_a,
                100.0 * da,
                r0.mu_s_prime,
                r0.mu_a,
                r.background_per_bin,
                r.background_sigma_per_bin,
                100.0 * df
            );
            assert!(ds.abs() < 0.03, "{name} {share}: mu_s' {ds}");
            assert!(da.abs() < 0.15, "{name} {share}: mu_a {da}");
            assert!(df.abs() < 0.05, "{name} {share}: floor {df}");
            assert!(r.background_sigma_per_bin > 0.0);
            // the curve shown is the model plus the floor
            let first = r.curves.model[0];
            let floor_curve = r.background_per_bin * 1024.0;
            assert!(
                (first - floor_curve).abs() < 1e-3 * floor_curve,
                "{first} vs {floor_curve}"
            );
        }
    }
}
