//! Two stacked layers against independent references: the same medium cut in two must be the
//! one slab, and an internal interface to a clear layer must act as the slab's own face.

use allphotons_sim_devices::mc::{
    run, run_stack, Absorption, Estimate, Layer, Outcome, Settings, Slab, Source,
};
use allphotons_sim_devices::replay::{Face, HistogramSpec, Replay};

fn agree(name: &str, a: Estimate, b: Estimate, sigmas: f64) {
    let s = (a.stderr * a.stderr + b.stderr * b.stderr).sqrt();
    let z = (a.value - b.value) / s;
    println!(
        "{name}: {:.5} +- {:.5} vs {:.5} +- {:.5} ({z:+.2} sigma)",
        a.value, a.stderr, b.value, b.stderr
    );
    assert!(
        z.abs() <= sigmas,
        "{name}: {} vs {} differ by {z:.2} combined standard errors",
        a.value,
        b.value
    );
}

/// The MCML slab of docs/physics-references.md B.5 item 1 with a mismatched index (n = 1.4 in air),
/// so that both faces reflect: 0.2 mm, mu_a = 1/mm, mu_s = 9/mm, g = 0.75.
const SLAB: Slab = Slab {
    thickness_mm: 0.2,
    mu_a: 1.0,
    mu_s: 9.0,
    g: 0.75,
    n: 1.4,
    n_outside: 1.0,
};

fn settings(photons: u64, seed: u64) -> Settings {
    let mut s = Settings::new(photons, seed);
    s.absorption = Absorption::ImplicitCapture;
    s
}

/// Combined standard errors allowed per comparison: this file makes twelve (R, T, A for four
/// pairs), so 3.5 (two-sided p = 4.7e-4 each) keeps the chance of a false alarm somewhere near
/// 0.5 %, where 3 would fail about one seed in thirty.
const SIGMAS: f64 = 3.5;

fn compare(name: &str, stack: &Outcome, slab: &Outcome) {
    agree(
        &format!("{name}: R_d"),
        stack.reflectance,
        slab.reflectance,
        SIGMAS,
    );
    agree(
        &format!("{name}: T_t"),
        stack.transmittance,
        slab.transmittance,
        SIGMAS,
    );
    agree(&format!("{name}: A"), stack.absorbed, slab.absorbed, SIGMAS);
    assert!((stack.specular - slab.specular).abs() < 1e-15);
}

#[test]
fn two_identical_layers_equal_one_slab_of_double_thickness() {
    let half = Layer {
        thickness_mm: 0.1,
        ..SLAB.layer()
    };
    let stack = run_stack(
        &[half, half],
        1.0,
        None,
        Source::Pencil,
        &settings(600_000, 1),
    )
    .unwrap();
    let slab = run(&SLAB, None, Source::Pencil, &settings(600_000, 2)).unwrap();
    compare("0.1 + 0.1 mm vs 0.2 mm", &stack, &slab);
    // Same for a white run (absorption by path per layer).
    let mut w = settings(600_000, 3);
    w.absorption = Absorption::White;
    let white = run_stack(&[half, half], 1.0, None, Source::Pencil, &w).unwrap();
    compare("white 0.1 + 0.1 mm vs 0.2 mm", &white, &slab);
}

#[test]
fn a_clear_layer_behind_an_internal_interface_acts_as_the_exit_face() {
    // Scattering layer n = 1.4, then 0.5 mm of clear medium with the outside index: the
    // internal interface (1.4 -> 1.0, Fresnel and refraction) is then the slab's exit face, and
    // the clear layer only lengthens the paths of the transmitted photons.
    let clear = Layer {
        thickness_mm: 0.5,
        mu_a: 0.0,
        mu_s: 0.0,
        g: 0.0,
        n: 1.0,
    };
    let mut s = settings(600_000, 4);
    s.record_transmitted = true;
    s.record_directions = true;
    let stack = run_stack(&[SLAB.layer(), clear], 1.0, None, Source::Pencil, &s).unwrap();
    let slab = run(&SLAB, None, Source::Pencil, &settings(600_000, 5)).unwrap();
    compare("slab + clear n = 1 layer vs slab", &stack, &slab);
    // Snell's law at the interface, photon by photon: in the clear layer a photon crosses
    // 0.5 mm along the refracted direction, which is also its exit direction (same index as
    // outside), so path2 cos(theta) = 0.5 mm.
    let mut worst = 0.0f64;
    for p in stack.detected.iter().filter(|p| p.weight > 0.0) {
        let sin2 = (p.ux as f64).powi(2) + (p.uy as f64).powi(2);
        let cos = (1.0 - sin2).max(0.0).sqrt();
        if cos > 0.05 {
            worst = worst.max((p.path2_mm as f64 * cos - 0.5).abs());
        }
    }
    println!("largest |path2 cos(theta) - 0.5 mm| = {worst:.2e} mm");
    assert!(worst < 1e-4, "{worst}");

    // A clear layer in front with the slab's own index: photons cross it straight, both ways,
    // so the stack reflects and transmits as the slab alone.
    let glass = Layer { n: 1.4, ..clear };
    let front = run_stack(
        &[glass, SLAB.layer()],
        1.0,
        None,
        Source::Pencil,
        &settings(600_000, 6),
    )
    .unwrap();
    compare("clear n = 1.4 layer + slab vs slab", &front, &slab);
}

#[test]
fn reflected_photons_are_kept_and_drawn_as_a_reflectance_histogram() {
    let layers = [
        SLAB.layer(),
        Layer {
            thickness_mm: 1.0,
            mu_a: 0.1,
            mu_s: 5.0,
            g: 0.5,
            n: 1.33,
        },
    ];
    let mut s = Settings::new(100_000, 7);
    s.absorption = Absorption::White;
    s.record_transmitted = true;
    s.record_reflected = true;
    let o = run_stack(&layers, 1.0, None, Source::Pencil, &s).unwrap();
    let r = Replay::from_stack_run(&layers, 1.0, None, Source::Pencil, &s, o.clone());
    let mut bytes = Vec::new();
    r.write_to(&mut bytes).unwrap();
    let back = Replay::decode(&bytes).unwrap();
    assert_eq!(back, r);
    assert!(back.stacked() && back.reflected_recorded && !back.reflected.is_empty());
    // The stored photons give back the run's own tallies at the run's mu_a per layer.
    let mu_a = back.run_mu_a();
    assert_eq!(mu_a, vec![1.0, 0.1]);
    let rd = back.total(Face::Entry, &mu_a).unwrap();
    let tt = back.total(Face::Exit, &mu_a).unwrap();
    assert!((rd.value - o.reflectance.value).abs() < 1e-6 * o.reflectance.value);
    assert!((tt.value - o.transmittance.value).abs() < 1e-6 * o.transmittance.value);
    // A reflectance-geometry cube over a field and window that hold every photon sums to R_d.
    let spec = HistogramSpec {
        rows: 64,
        cols: 64,
        pitch_mm: 1.0,
        bins: 200,
        bin_width_ps: 50.0,
        t0_ps: -500.0,
        mu_a: 0.0,
        irf_fwhm_ps: 100.0,
        counts: None,
        seed: 1,
    };
    let cube = back.histogram_of(&spec, Face::Entry, &mu_a).unwrap();
    assert!(
        (cube.sum() - rd.value).abs() < 1e-6 * rd.value,
        "{} vs {}",
        cube.sum(),
        rd.value
    );
    // Reflected photons exit near the source: the centre pixel of a 1 mm grid holds most.
    let centre: f64 = (0..200).map(|b| cube[[32, 32, b]]).sum::<f64>()
        + (0..200).map(|b| cube[[31, 31, b]]).sum::<f64>()
        + (0..200).map(|b| cube[[31, 32, b]]).sum::<f64>()
        + (0..200).map(|b| cube[[32, 31, b]]).sum::<f64>();
    assert!(centre > 0.5 * rd.value, "{centre} of {}", rd.value);
    // Without recorded reflected photons the entry face is refused, naming the fix.
    let mut plain = back.clone();
    plain.reflected_recorded = false;
    plain.reflected.clear();
    assert!(plain.total(Face::Entry, &mu_a).is_err());
}
