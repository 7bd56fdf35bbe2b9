//! Reconstruction on the project's own Monte Carlo data (`sim-devices/data`, made by the slab
//! Monte Carlo of `sim-devices`, which shares nothing with these diffusion models): data that no
//! fitted model generated. The measurement folders are read here as plain `.npy` bytes (the
//! recon crate itself does no I/O and does not depend on sim-devices).

use allphotons_recon::scatter::metrics::iou_half_max;
use allphotons_recon::scatter::*;

/// A little-endian float64 `.npy` of shape (32, 32, 64) = (y, x, t), as `[t][y][x]`.
fn cube(bytes: &[u8]) -> Vec<f64> {
    let (ny, nx, nt) = (32, 32, 64);
    let header = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    let data = &bytes[10 + header..];
    assert_eq!(data.len(), ny * nx * nt * 8);
    let v: Vec<f64> = data
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
        .collect();
    let mut out = vec![0.0; v.len()];
    for y in 0..ny {
        for x in 0..nx {
            for t in 0..nt {
                out[t * ny * nx + y * nx + x] = v[(y * nx + x) * nt + t];
            }
        }
    }
    out
}

fn plane(bytes: &[u8]) -> Vec<f64> {
    let header = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    bytes[10 + header..]
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

const A_HIST: &[u8] = include_bytes!("../../sim-devices/data/slab2x8-a/histogram.npy");
const A_MASK: &[u8] = include_bytes!("../../sim-devices/data/slab2x8-a/mask.npy");
const CLEAR_HIST: &[u8] = include_bytes!("../../sim-devices/data/slab2x8-clear/histogram.npy");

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
