//! Accuracy of the scattering reconstruction on synthetic data from each forward model
//! (issue: "On synthetic data from each forward model at 1e7 photons ..."). Data are drawn on a
//! finer time grid (8 samples per bin) than the reconstruction uses (4), with a fixed seed.

use allphotons_recon::scatter::metrics::{correlation, iou_half_max};
use allphotons_recon::scatter::synth::{expected_counts, mask, poisson_draw, MaskShape, SynthSpec};
use allphotons_recon::scatter::*;
use rand::SeedableRng;

const MU_A: f64 = 0.01;
const MU_S: f64 = 1.0;

fn scene(model: ModelKind, d: f64, tsub: usize) -> SlabScene {
    SlabScene {
        grid: Grid {
            ny: 32,
            nx: 32,
            nt: 64,
            pitch_mm: 1.5,
            bin_ps: 50.0,
            t0_ps: 0.0,
            tsub,
            lateral: Lateral::Periodic,
            irf: Irf::Gaussian { fwhm_ps: 150.0 },
        },
        n: 1.4,
        n_outside: 1.0,
        d1_mm: d,
        d2_mm: d,
        outside: Outside::Opaque,
        kernel: KernelKind::Extrapolated,
        images: ImageTerms::Converged,
        model,
        illumination: Illumination::Uniform,
    }
}

fn case(model: ModelKind, d: f64, photons: f64, seed: u64) -> (Vec<f64>, Vec<f64>) {
    let truth = Forward::new(scene(model, d, 8));
    let m = mask(MaskShape::LetterA { stroke_mm: 6.0 }, 32, 32, 1.5);
    let spec = SynthSpec {
        mu_a: MU_A,
        mu_s_prime: MU_S,
        photons,
        dark_per_bin: 0.0,
    };
    let e = expected_counts(&truth, &m, &spec);
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    (poisson_draw(&e, &mut rng), m)
}

#[test]
fn each_model_recovers_medium_and_mask_at_1e7_photons() {
    for model in [ModelKind::Thesis, ModelKind::FullSlab] {
        let (b, m) = case(model, 8.0, 1e7, 1);
        let f = Forward::new(scene(model, 8.0, 4));
        let r = reconstruct(&f, &b, &Settings::default()).unwrap();
        let iou = iou_half_max(&r.target, &m);
        let (iou_t, iou_e) = (
            iou_half_max(&r.time_averaged, &m),
            iou_half_max(&r.early.frame, &m),
        );
        let mua = r.mu_a_model_corrected.unwrap();
        println!(
            "{model:?}: mu_s' {:.4} mu_a(corrected) {:.5} (naive {:.5}) IoU {iou:.3} vs time-averaged {iou_t:.3}, early {iou_e:.3}; corr {:.3}/{:.3}/{:.3}",
            r.mu_s_prime,
            mua,
            r.mu_a_naive,
            correlation(&r.target, &m),
            correlation(&r.time_averaged, &m),
            correlation(&r.early.frame, &m)
        );
        // Issue bounds: mu_s' within 2 %, corrected mu_a within 5 %, IoU >= 0.8, beats baselines.
        assert!(
            (r.mu_s_prime - MU_S).abs() < 0.02 * MU_S,
            "{model:?} mu_s' {}",
            r.mu_s_prime
        );
        assert!((mua - MU_A).abs() < 0.05 * MU_A, "{model:?} mu_a {mua}");
        assert!(iou >= 0.8, "{model:?} IoU {iou}");
        assert!(
            iou > iou_t && iou > iou_e,
            "{model:?} IoU {iou} not above baselines {iou_t}, {iou_e}"
        );
        // The naive slope is biased high in a finite slab (docs/physics-references.md B.4): the
        // correction matters.
        assert!(r.mu_a_naive > 1.2 * MU_A, "naive {}", r.mu_a_naive);
    }
}

#[test]
fn thesis_slab_2x15_mm_iou_is_stated() {
    let (b, m) = case(ModelKind::FullSlab, 15.0, 1e7, 2);
    let f = Forward::new(scene(ModelKind::FullSlab, 15.0, 4));
    let r = reconstruct(&f, &b, &Settings::default()).unwrap();
    let iou = iou_half_max(&r.target, &m);
    let iou_t = iou_half_max(&r.time_averaged, &m);
    println!(
        "2 x 15 mm: IoU {iou:.3} (time-averaged {iou_t:.3}), mu_s' {:.4}",
        r.mu_s_prime
    );
    assert!(r.target.iter().all(|v| v.is_finite()));
    assert!(
        (r.mu_s_prime - MU_S).abs() < 0.05 * MU_S,
        "mu_s' {}",
        r.mu_s_prime
    );
    assert!(iou > iou_t, "IoU {iou} vs time-averaged {iou_t}");
}

/// Thesis fig. 2-4e: the alternation converges to the same mu_s' from 1.0 ... 3.0 /mm.
#[test]
fn converges_from_every_initial_mu_s() {
    let (b, _) = case(ModelKind::FullSlab, 8.0, 1e7, 3);
    let f = Forward::new(scene(ModelKind::FullSlab, 8.0, 4));
    let ends: Vec<f64> = [1.0, 1.5, 2.5, 3.0]
        .iter()
        .map(|&m0| {
            let s = Settings {
                mu_s_initial: m0,
                ..Settings::default()
            };
            reconstruct(&f, &b, &s).unwrap().mu_s_prime
        })
        .collect();
    println!("final mu_s' from 1.0/1.5/2.5/3.0: {ends:?}");
    let (lo, hi) = ends
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), &v| (a.min(v), b.max(v)));
    assert!((hi - lo) / lo < 0.01, "spread {lo}..{hi}");
}

/// An alternation cut before mu_s' settles says so; one that settles does not.
#[test]
fn an_alternation_cut_before_it_settles_is_named() {
    let (b, _) = case(ModelKind::FullSlab, 8.0, 1e7, 3);
    let f = Forward::new(scene(ModelKind::FullSlab, 8.0, 4));
    let unsettled = |r: &Reconstruction| {
        r.low_confidence
            .iter()
            .any(|m| m.starts_with("mu_s' did not settle"))
    };
    let cut = reconstruct(
        &f,
        &b,
        &Settings {
            mu_s_initial: 3.0,
            alternations: 2,
            ..Settings::default()
        },
    )
    .unwrap();
    let h = &cut.mu_s_history;
    println!(
        "cut after 2 rounds from 3.0/mm: {h:?}; {:?}",
        cut.low_confidence
    );
    assert_eq!(h.len(), 2);
    assert!(
        (h[1] / h[0] - 1.0).abs() > 1e-3,
        "the case must move in round 2: {h:?}"
    );
    assert!(unsettled(&cut), "{:?}", cut.low_confidence);
    let full = reconstruct(&f, &b, &Settings::default()).unwrap();
    let h = &full.mu_s_history;
    println!("default schedule: {h:?}; {:?}", full.low_confidence);
    assert!(h.len() < Settings::default().alternations, "{h:?}");
    assert!(!unsettled(&full), "{:?}", full.low_confidence);
}

/// Photon budgets spanning the thesis's 100 s to 50 ms (factor 2000).
#[test]
fn quality_degrades_smoothly_with_photon_budget() {
    let f = Forward::new(scene(ModelKind::FullSlab, 8.0, 4));
    let mut prev_err: f64 = 0.0;
    for (i, photons) in [1e7, 1e7 / 200.0, 1e7 / 667.0, 1e7 / 2000.0]
        .into_iter()
        .enumerate()
    {
        let (b, m) = case(ModelKind::FullSlab, 8.0, photons, 10 + i as u64);
        let r = reconstruct(&f, &b, &Settings::default()).unwrap();
        let err = (r.mu_s_prime - MU_S).abs() / MU_S;
        let iou = iou_half_max(&r.target, &m);
        println!(
            "{photons:.0} photons: mu_s' {:.4} (err {:.3}), IoU {iou:.3}, low confidence {:?}",
            r.mu_s_prime, err, r.low_confidence
        );
        assert!(
            r.mu_s_prime.is_finite()
                && r.mu_a.is_finite()
                && r.target.iter().all(|v| v.is_finite())
        );
        assert!(r.relative_misfit.is_finite());
        if photons < 1e4 {
            assert!(
                !r.low_confidence.is_empty(),
                "{photons} photons not flagged"
            );
        } else {
            // At 1e7 Poisson counts the misfit test also fires: the mask prior's own pull (the
            // default relative L1/TV weights) leaves ~5 % excess misfit there, ~4 sigma. The
            // excess grows like the counts and the noise like their square root, so at 5e4
            // counts and below (the other budgets here) it is far inside the noise.
            // The re-crossing test fires at every budget here, and must: these counts are drawn
            // from the full slab itself, a mask that light crosses once, which no real mask is;
            // counting the re-crossings of this mostly opaque mask would move mu_a far.
            let recrossing = |l: &String| l.contains("re-crosses the mask");
            assert!(
                r.recrossing_test
                    .as_ref()
                    .is_some_and(|t| t.moved.contains(&"mu_a"))
                    && r.low_confidence.iter().any(recrossing),
                "{photons} photons: the re-crossing test did not name mu_a: {:?}",
                r.recrossing_test
            );
            let other: Vec<&String> = r
                .low_confidence
                .iter()
                .filter(|l| !recrossing(l))
                .filter(|l| !(photons >= 5e6 && l.starts_with("model bias")))
                .collect();
            assert!(
                other.is_empty(),
                "{photons} photons flagged: {:?}",
                r.low_confidence
            );
        }
        // The error is the model's bias at full counts (the 2 % bound of the accuracy tests)
        // plus counting noise: within 4 of the fit's own 1-sigma intervals of it at every budget.
        let sigma = r.mu_s_prime_sigma_per_mm;
        assert!(
            sigma.is_finite() && (r.mu_s_prime - MU_S).abs() <= 0.02 * MU_S + 4.0 * sigma,
            "{photons} photons: mu_s' {} +- {sigma} against {MU_S}",
            r.mu_s_prime
        );
        // and it may fluctuate but must not jump by more than an order of magnitude per step
        assert!(
            err <= (10.0 * prev_err).max(0.05),
            "error jumped to {err} from {prev_err}"
        );
        prev_err = err;
    }
}

/// Relative weights make the normalised target independent of the data scale.
#[test]
fn relative_weights_survive_rescaling() {
    let (b, _) = case(ModelKind::Thesis, 8.0, 1e6, 4);
    let f = Forward::new(scene(ModelKind::Thesis, 8.0, 2));
    let s = Settings {
        alternations: 1,
        ..Settings::default()
    };
    let r1 = reconstruct(&f, &b, &s).unwrap();
    let b10: Vec<f64> = b.iter().map(|v| v * 10.0).collect();
    let r2 = reconstruct(&f, &b10, &s).unwrap();
    let d = r1
        .target
        .iter()
        .zip(&r2.target)
        .map(|(a, c)| (a - c).abs())
        .fold(0.0, f64::max);
    assert!(d < 1e-6, "targets differ by {d}");
    assert!((r1.mu_s_prime - r2.mu_s_prime).abs() < 1e-6);
}

#[test]
fn streaming_refines_towards_the_batch_result() {
    let (b, m) = case(ModelKind::FullSlab, 8.0, 1e7, 5);
    let f = Forward::new(scene(ModelKind::FullSlab, 8.0, 4));
    let s = Streaming::new(&f, Settings::default());
    let mut st = s.start();
    let parts = 8;
    let mut last = None;
    for k in 0..parts {
        // split the counts into batches as a photon stream would deliver them
        let batch: Vec<f64> = b
            .iter()
            .map(|v| {
                ((v * (k + 1) as f64 / parts as f64).floor()
                    - (v * k as f64 / parts as f64).floor())
                .max(0.0)
            })
            .collect();
        let (next, est) = s.step(st, &batch).unwrap();
        st = next;
        let est = est.expect("photons present");
        assert!(est.mu_s_prime.is_finite() && est.target.iter().all(|v| v.is_finite()));
        last = Some(est);
    }
    // no new photons: the daemon keeps refining between batches
    for _ in 0..6 {
        let (next, est) = s.step(st, &vec![0.0; b.len()]).unwrap();
        st = next;
        last = est;
    }
    let est = last.unwrap();
    let iou = iou_half_max(&est.target, &m);
    println!(
        "streaming after {parts} steps: mu_s' {:.4}, mu_a {:.5}, IoU {iou:.3}",
        est.mu_s_prime, est.mu_a
    );
    assert!(
        (est.mu_s_prime - MU_S).abs() < 0.02,
        "mu_s' {}",
        est.mu_s_prime
    );
    assert!(iou >= 0.8, "IoU {iou}");
    assert_eq!(st.updates, parts + 6);
}

#[test]
fn bad_histograms_are_rejected_with_values_not_panics() {
    let f = Forward::new(scene(ModelKind::Thesis, 8.0, 2));
    let n = 32 * 32 * 64;
    assert_eq!(
        reconstruct(&f, &vec![1.0; n - 1], &Settings::default()).unwrap_err(),
        RecError::ShapeMismatch {
            expected: n,
            got: n - 1
        }
    );
    let mut b = vec![1.0; n];
    b[17] = f64::NAN;
    assert!(matches!(
        reconstruct(&f, &b, &Settings::default()),
        Err(RecError::BadValue { index: 17, .. })
    ));
    b[17] = -1.0;
    assert!(matches!(
        reconstruct(&f, &b, &Settings::default()),
        Err(RecError::BadValue { index: 17, .. })
    ));
    assert_eq!(
        reconstruct(&f, &vec![0.0; n], &Settings::default()).unwrap_err(),
        RecError::Empty
    );
    // a known mask must be the field's shape and a fraction clear everywhere
    let known = |mask: Vec<f64>| Settings {
        known_mask: Some(mask),
        ..Settings::default()
    };
    assert_eq!(
        reconstruct(&f, &vec![1.0; n], &known(vec![1.0; 31 * 32])).unwrap_err(),
        RecError::KnownMaskShape {
            expected: 32 * 32,
            got: 31 * 32
        }
    );
    let mut mask = vec![1.0; 32 * 32];
    mask[40] = f64::NAN;
    assert!(matches!(
        reconstruct(&f, &vec![1.0; n], &known(mask.clone())),
        Err(RecError::KnownMaskValue { index: 40, .. })
    ));
    mask[40] = 1.5;
    assert!(matches!(
        reconstruct(&f, &vec![1.0; n], &known(mask)),
        Err(RecError::KnownMaskValue { index: 40, .. })
    ));
}

#[test]
fn public_types_are_send_and_sync() {
    fn check<T: Send + Sync>() {}
    check::<Forward>();
    check::<Reconstruction>();
    check::<Settings>();
    check::<StreamState>();
}

/// A Gaussian spot on the entry face (the exact non-uniform operator, solved by CG).
#[test]
fn gaussian_spot_illumination_recovers_medium_and_mask() {
    let mk = |tsub| SlabScene {
        grid: Grid {
            ny: 20,
            nx: 20,
            nt: 48,
            pitch_mm: 2.0,
            bin_ps: 50.0,
            t0_ps: 0.0,
            tsub,
            lateral: Lateral::Periodic,
            irf: Irf::Gaussian { fwhm_ps: 150.0 },
        },
        illumination: Illumination::Gaussian {
            sigma_mm: 12.0,
            center_mm: [20.0, 20.0],
        },
        ..scene(ModelKind::FullSlab, 8.0, tsub)
    };
    let m = mask(MaskShape::LetterA { stroke_mm: 7.0 }, 20, 20, 2.0);
    let spec = SynthSpec {
        mu_a: MU_A,
        mu_s_prime: MU_S,
        photons: 1e7,
        dark_per_bin: 0.0,
    };
    let e = expected_counts(&Forward::new(mk(4)), &m, &spec);
    let b = poisson_draw(&e, &mut rand::rngs::StdRng::seed_from_u64(21));
    let f = Forward::new(mk(2));
    let r = reconstruct(&f, &b, &Settings::default()).unwrap();
    let iou = iou_half_max(&r.target, &m);
    let (iou_t, iou_e) = (
        iou_half_max(&r.time_averaged, &m),
        iou_half_max(&r.early.frame, &m),
    );
    println!(
        "Gaussian spot: mu_s' {:.4}, IoU {iou:.3} (time-averaged {iou_t:.3}, early {iou_e:.3})",
        r.mu_s_prime
    );
    assert!(
        (r.mu_s_prime - MU_S).abs() < 0.02 * MU_S,
        "mu_s' {}",
        r.mu_s_prime
    );
    assert!(iou > iou_t && iou > iou_e, "IoU {iou} vs {iou_t}, {iou_e}");
}
