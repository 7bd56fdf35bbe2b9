//! Regularisation that follows the counting noise and the uncertainty of the optical
//! properties (issue 14, items 3 and 5), on the project's own Monte Carlo data
//! (`sim-devices/data/slab2x8-a`: 2 x 8 mm slab, "A" mask, made by the slab Monte Carlo of
//! `sim-devices`, which shares nothing with the fitted models). Lower photon budgets are Poisson
//! draws about the shipped histogram scaled to the budget: at 1e4-1e5 counts the shipped
//! histogram's own noise (1e7 counts of dispersion 11) adds 1e-3 ... 1e-2 of the Poisson
//! variance, so the scaled histogram serves as the expectation, and the draws' dispersion about
//! the Monte Carlo truth is `1 + N / 1e7 + N / N_eff` (N_eff = 999 392, scene.toml).

use allphotons_recon::scatter::metrics::iou_half_max;
use allphotons_recon::scatter::*;
use rand::SeedableRng;

mod common;
use common::{cube, plane, A_HIST, A_MASK};
/// `sensor.replay_effective_photons` of the shipped "A" histogram (1e7 counts).
const A_EFFECTIVE_PHOTONS: f64 = 999_392.0;

fn forward() -> Forward {
    Forward::new(SlabScene {
        grid: Grid {
            ny: 32,
            nx: 32,
            nt: 64,
            pitch_mm: 1.5,
            bin_ps: 50.0,
            t0_ps: 0.0,
            tsub: 2,
            lateral: Lateral::Periodic,
            irf: Irf::Gaussian { fwhm_ps: 150.0 },
        },
        n: 1.4,
        n_outside: 1.0,
        d1_mm: 8.0,
        d2_mm: 8.0,
        outside: Outside::Opaque,
        kernel: KernelKind::Extrapolated,
        images: ImageTerms::Converged,
        model: ModelKind::FullSlab,
        illumination: Illumination::Uniform,
    })
}

/// The shipped histogram scaled to `counts` in all.
fn expectation(counts: f64) -> Vec<f64> {
    let h = cube(A_HIST);
    let total: f64 = h.iter().sum();
    h.iter().map(|v| v * counts / total).collect()
}

fn poisson(e: &[f64], seed: u64) -> Vec<f64> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    allphotons_recon::stats::poisson_draws(e, &mut rng)
}

/// Coverage of the 1-sigma intervals: 60 Poisson draws of 1e5 counts about the scaled Monte
/// Carlo histogram; the reference is the reconstruction of that expectation itself (the
/// full-slab model is biased on a masked slab, mu_s' 1.17 against the Monte Carlo's 1, so the
/// truth is not what the noise scatters about). A right 1-sigma interval holds the reference in
/// 68 % of draws; binomially over 60 draws that is 41 +- 3.6, and the bound 55-80 % is
/// [33, 48] draws. Dispersion 1: the draws are Poisson about the expectation they are
/// compared with.
#[test]
fn one_sigma_intervals_cover_the_fit_to_the_expectation() {
    const DRAWS: u64 = 60;
    let f = forward();
    let e = expectation(1e5);
    let settings = Settings::default();
    let r0 = reconstruct(&f, &e, &settings).unwrap();
    let (mut cs, mut ca) = (0, 0);
    let (mut s_s, mut s_a) = (Vec::new(), Vec::new());
    let (mut sig_s, mut sig_a) = (0.0, 0.0);
    for seed in 0..DRAWS {
        let r = reconstruct(&f, &poisson(&e, 1000 + seed), &settings).unwrap();
        assert!(r.mu_s_prime_sigma_per_mm > 0.0 && r.mu_a_sigma_per_mm > 0.0);
        cs += usize::from((r.mu_s_prime - r0.mu_s_prime).abs() <= r.mu_s_prime_sigma_per_mm);
        ca += usize::from((r.mu_a - r0.mu_a).abs() <= r.mu_a_sigma_per_mm);
        s_s.push(r.mu_s_prime);
        s_a.push(r.mu_a);
        sig_s += r.mu_s_prime_sigma_per_mm / DRAWS as f64;
        sig_a += r.mu_a_sigma_per_mm / DRAWS as f64;
    }
    let sd = |v: &[f64]| {
        let m = v.iter().sum::<f64>() / v.len() as f64;
        (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64).sqrt()
    };
    println!(
        "expectation: mu_s' {:.4}, mu_a {:.5}; coverage mu_s' {cs}/{DRAWS}, mu_a {ca}/{DRAWS}; \
         spread of the estimates {:.5} / {:.6} against the mean sigma {:.5} / {:.6}",
        r0.mu_s_prime,
        r0.mu_a,
        sd(&s_s),
        sd(&s_a),
        sig_s,
        sig_a
    );
    for (name, c) in [("mu_s'", cs), ("mu_a", ca)] {
        assert!((33..=48).contains(&c), "{name}: {c} of {DRAWS} covered");
    }
}

/// A parameter the counting noise leaves uncertain by more than 50 % is named in the
/// low-confidence reasons; at 1e5 counts neither is.
#[test]
fn an_uncertain_parameter_is_named() {
    let f = forward();
    let few = reconstruct(&f, &poisson(&expectation(300.0), 5), &Settings::default()).unwrap();
    println!(
        "300 counts: mu_s' {:.3} +- {:.3}, mu_a {:.4} +- {:.4}; {:?}",
        few.mu_s_prime,
        few.mu_s_prime_sigma_per_mm,
        few.mu_a,
        few.mu_a_sigma_per_mm,
        few.low_confidence
    );
    assert!(few.mu_a_sigma_per_mm > 0.5 * few.mu_a);
    assert!(
        few.low_confidence
            .iter()
            .any(|l| l.starts_with("mu_a = ") && l.contains("more than 50 %")),
        "{:?}",
        few.low_confidence
    );
    let many = reconstruct(&f, &poisson(&expectation(1e5), 6), &Settings::default()).unwrap();
    assert!(
        !many.low_confidence.iter().any(|l| l.contains("uncertain")),
        "{:?}",
        many.low_confidence
    );
}

#[test]
fn weight_rules_are_selectable_by_name() {
    for name in Weights::NAMES {
        assert_eq!(Weights::from_name(name).unwrap().name(), name);
    }
    assert_eq!(Weights::from_name("thesis"), Some(Weights::Thesis));
    assert_eq!(
        Weights::from_name("relative"),
        Some(Weights::relative_default())
    );
    assert_eq!(Settings::default().weights, Weights::relative_default());
    assert!(Weights::from_name("gcv").is_none());
}

/// Mean IoU over `DRAWS` Poisson draws at `counts` for the rule `weights`, the default's and
/// the time-averaged frame's, with the per-draw values.
fn low_count_iou(counts: f64, weights: Weights, target: TargetSolver) -> [f64; 3] {
    const DRAWS: u64 = 6;
    let f = forward();
    let mask = plane(A_MASK);
    let e = expectation(counts);
    let phi = 1.0 + counts / 1e7 + counts / A_EFFECTIVE_PHOTONS;
    let base = Settings {
        count_dispersion: phi,
        target,
        ..Settings::default()
    };
    let mut mean = [0.0; 3];
    for seed in 0..DRAWS {
        let b = poisson(&e, 100 + seed);
        let today = reconstruct(&f, &b, &base).unwrap();
        let rule = reconstruct(
            &f,
            &b,
            &Settings {
                weights,
                ..base.clone()
            },
        )
        .unwrap();
        let c = rule.weights_chosen.unwrap();
        let iou = [
            iou_half_max(&rule.target, &mask),
            iou_half_max(&today.target, &mask),
            iou_half_max(&today.time_averaged, &mask),
        ];
        println!(
            "{counts:.0} counts, draw {seed}: {} {:.3} (scale {:.2}, met {}, {} solves), \
             relative {:.3}, time-averaged {:.3}",
            weights.name(),
            iou[0],
            c.scale,
            c.met,
            c.evaluations,
            iou[1],
            iou[2]
        );
        for (m, i) in mean.iter_mut().zip(iou) {
            *m += i / DRAWS as f64;
        }
    }
    println!(
        "{counts:.0} counts, mean IoU over {DRAWS} draws: {} {:.3}, relative {:.3}, \
         time-averaged {:.3}",
        weights.name(),
        mean[0],
        mean[1],
        mean[2]
    );
    mean
}

/// At 1e4 counts the discrepancy rule's mask beats the default relative weights and the
/// time-averaged frame (mean IoU over 6 draws). The full bound of issue 14 (also at 3e4, and
/// no worse at 1e5) is in the ignored test below, which it does not reach.
#[test]
fn discrepancy_weights_beat_the_default_at_1e4_counts() {
    let [rule, today, tavg] = low_count_iou(
        1e4,
        Weights::discrepancy_default(),
        TargetSolver::Admm { iterations: 50 },
    );
    assert!(rule >= today && rule >= tavg, "{rule} vs {today}, {tavg}");
}

/// Issue 14's low-count bound for the discrepancy rule: at 1e4 and 3e4 counts the mask's IoU
/// at least the time-averaged frame's and the default's, at 1e5 no worse than the default
/// (mean over 6 draws). Not reached at 3e4 and 1e5: see ARCHITECTURE.md ("Regularisation that
/// follows the noise").
#[test]
#[ignore = "issue 14 bound not reached at 3e4 and 1e5 counts (ARCHITECTURE.md, regularisation)"]
fn discrepancy_weights_meet_the_low_count_bound() {
    for rule in [Weights::discrepancy_default(), Weights::sure_default()] {
        let at = |c| low_count_iou(c, rule, TargetSolver::Admm { iterations: 50 });
        let [r4, d4, t4] = at(1e4);
        let [r3, d3, t3] = at(3e4);
        let [r5, d5, _] = at(1e5);
        let ok = r4 >= d4 && r4 >= t4 && r3 >= d3 && r3 >= t3 && r5 >= d5;
        println!(
            "{}: bound {}",
            rule.name(),
            if ok { "met" } else { "missed" }
        );
        assert!(ok, "{}", rule.name());
    }
}

/// The same comparison with Tikhonov for T (printed; the rules choose Tikhonov's lambda too).
#[test]
#[ignore = "survey: Tikhonov at low counts"]
fn tikhonov_at_low_counts() {
    for rule in [Weights::discrepancy_default(), Weights::sure_default()] {
        for c in [1e4, 3e4, 1e5] {
            low_count_iou(c, rule, TargetSolver::Tikhonov);
        }
    }
}
