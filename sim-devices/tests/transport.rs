//! Validation of the transport against published slab values and against its own savings.

use allphotons_sim_devices::mc::{run, Absorption, Estimate, Outcome, Settings, Slab, Source};

/// physics.md B.5 item 1 (van de Hulst values quoted in MCML, Wang, Jacques, Zheng 1995):
/// n = 1, mu_a = 10/cm, mu_s = 90/cm, g = 0.75, 0.02 cm, i.e. in mm:
const MCML_SLAB: Slab = Slab {
    thickness_mm: 0.2,
    mu_a: 1.0,
    mu_s: 9.0,
    g: 0.75,
    n: 1.0,
    n_outside: 1.0,
};
/// Total diffuse reflectance (physics.md B.5 item 1).
const MCML_R_D: f64 = 0.09739;
/// Total transmittance, ballistic included (physics.md B.5 item 1).
const MCML_T_T: f64 = 0.66096;

fn within(name: &str, got: Estimate, want: f64, sigmas: f64) {
    let z = (got.value - want) / got.stderr;
    println!(
        "{name}: {:.5} +- {:.5} vs {want:.5} ({z:+.2} sigma)",
        got.value, got.stderr
    );
    assert!(
        z.abs() <= sigmas,
        "{name}: {} +- {} is {z:.2} standard errors from {want}",
        got.value,
        got.stderr
    );
}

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

fn mcml(absorption: Absorption, slab: &Slab, photons: u64, seed: u64) -> Outcome {
    let mut s = Settings::new(photons, seed);
    s.absorption = absorption;
    run(slab, None, Source::Pencil, &s).unwrap()
}

#[test]
fn mcml_slab_matches_van_de_hulst() {
    let o = mcml(Absorption::ImplicitCapture, &MCML_SLAB, 6_000_000, 1);
    assert!(
        o.reflectance.stderr / o.reflectance.value < 1.1e-3,
        "R_d relative error {}",
        o.reflectance.stderr / o.reflectance.value
    );
    within("R_d", o.reflectance, MCML_R_D, 3.0);
    within("T_t", o.transmittance, MCML_T_T, 3.0);
    println!(
        "absorbed {:.5} +- {:.5}, {} events",
        o.absorbed.value, o.absorbed.stderr, o.scattering_events
    );
}

#[test]
fn white_run_reweighted_equals_direct_absorption_for_several_mu_a() {
    use allphotons_sim_devices::replay::Replay;
    // One white run of the MCML slab (mu_a = 0 walk) serves every mu_a.
    let mut s = Settings::new(2_000_000, 11);
    s.absorption = Absorption::White;
    s.record_transmitted = true;
    let white = run(&MCML_SLAB, None, Source::Pencil, &s).unwrap();
    // Its own tallies carry exp(-mu_a L) at the slab's mu_a = 1/mm: the MCML reference holds.
    within("white R_d", white.reflectance, MCML_R_D, 3.0);
    within("white T_t", white.transmittance, MCML_T_T, 3.0);
    let replay = Replay::from_run(&MCML_SLAB, None, Source::Pencil, &s, white.clone());
    for mu_a in [0.3, 1.0, 3.0] {
        let slab = Slab { mu_a, ..MCML_SLAB };
        let direct = mcml(
            Absorption::ImplicitCapture,
            &slab,
            1_000_000,
            12 + mu_a as u64,
        );
        agree(
            &format!("T_t at mu_a = {mu_a}: white vs direct"),
            replay.transmittance(mu_a).unwrap(),
            direct.transmittance,
            3.0,
        );
    }
    let direct = mcml(Absorption::ImplicitCapture, &MCML_SLAB, 1_000_000, 99);
    agree(
        "R_d white vs direct",
        white.reflectance,
        direct.reflectance,
        3.0,
    );
    agree(
        "absorbed white vs direct",
        white.absorbed,
        direct.absorbed,
        3.0,
    );
}
