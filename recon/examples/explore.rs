//! Exploration: synthetic 2 x 8 mm case, reconstruct with both models, print accuracy and time.
use allphotons_recon::scatter::*;
use rand::SeedableRng;
use std::time::Instant;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let photons: f64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(1e7);
    for model in [ModelKind::Thesis, ModelKind::FullSlab] {
        let scene = |tsub| SlabScene {
            grid: Grid { ny: 32, nx: 32, nt: 64, pitch_mm: 1.5, bin_ps: 50.0, t0_ps: 0.0, tsub, lateral: Lateral::Periodic, irf: Irf::Gaussian { fwhm_ps: 150.0 } },
            n: 1.4, n_outside: 1.0, d1_mm: 8.0, d2_mm: 8.0, outside: Outside::Opaque,
            kernel: KernelKind::Extrapolated, model
        };
        let truth_f = Forward::new(scene(8));
        let m = synth::mask(synth::MaskShape::LetterA { stroke_mm: 6.0 }, 32, 32, 1.5);
        let spec = synth::SynthSpec { mu_a: 0.01, mu_s_prime: 1.0, photons, dark_per_bin: 0.0 };
        let e = synth::expected_counts(&truth_f, &m, &spec);
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        let b = synth::poisson_draw(&e, &mut rng);
        let f = Forward::new(scene(4));
        for (name, s) in [("default", Settings::default()), ("thesis", Settings::thesis())] {
            let t0 = Instant::now();
            let r = reconstruct(&f, &b, &s).unwrap();
            let dt = t0.elapsed().as_secs_f64();
            let iou = metrics::iou_half_max(&r.target, &m);
            let iou_t = metrics::iou_half_max(&r.time_averaged, &m);
            let iou_e = metrics::iou_half_max(&r.early.0, &m);
            println!("{:?} {name}: musp {:.4} mua {:.5} (naive {:.5} cf {:.5} model {:?}) iou {:.3} (tavg {:.3} early {:.3}) corr {:.3} misfit {:.3e} poisson {:.3e} its {:?} time {:.3}s low {:?}",
              model, r.mu_s_prime, r.mu_a, r.mu_a_naive, r.mu_a_closed_form_corrected, r.mu_a_model_corrected, iou, iou_t, iou_e, metrics::correlation(&r.target, &m), r.relative_misfit, r.poisson_misfit, r.iterations, dt, r.low_confidence);
        }
    }
}
