//! Validation of the transport against published slab values and against its own savings.

use allphotons_sim_devices::mc::{run, Absorption, Estimate, Outcome, Settings, Slab, Source};

/// docs/physics-references.md B.5 item 1 (van de Hulst values quoted in MCML, Wang, Jacques, Zheng
/// 1995): n = 1, mu_a = 10/cm, mu_s = 90/cm, g = 0.75, 0.02 cm, i.e. in mm:
const MCML_SLAB: Slab = Slab {
    thickness_mm: 0.2,
    mu_a: 1.0,
    mu_s: 9.0,
    g: 0.75,
    n: 1.0,
    n_outside: 1.0,
};
/// Total diffuse reflectance (docs/physics-references.md B.5 item 1).
const MCML_R_D: f64 = 0.09739;
/// Total transmittance, ballistic included (docs/physics-references.md B.5 item 1).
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
    // Five white-vs-direct comparisons: at 3 standard errors each, one in ~75 seeds fails one
    // of them by chance; 3.5 keeps the family-wise false alarm near 0.2 % (two-sided
    // p = 4.7e-4 each). At 1e7 photons the two methods agree to 1e-4 (T_t at mu_a = 3/mm:
    // 0.41115 +- 0.00006 white, 0.41121 +- 0.00010 direct).
    let family = 3.5;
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
            family,
        );
    }
    let direct = mcml(Absorption::ImplicitCapture, &MCML_SLAB, 1_000_000, 99);
    agree(
        "R_d white vs direct",
        white.reflectance,
        direct.reflectance,
        family,
    );
    agree(
        "absorbed white vs direct",
        white.absorbed,
        direct.absorbed,
        family,
    );
}

/// Weighted least-squares slope of ln(y) against t over the bins with y > 0 (weights y, the
/// inverse variance of ln y for Poisson counts).
fn log_slope(t: &[f64], y: &[f64]) -> f64 {
    let (mut sw, mut st, mut sl, mut stt, mut stl) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for (&t, &y) in t.iter().zip(y) {
        if y > 0.0 {
            let l = y.ln();
            sw += y;
            st += y * t;
            sl += y * l;
            stt += y * t * t;
            stl += y * t * l;
        }
    }
    (sw * stl - st * sl) / (sw * stt - st * st)
}

#[test]
fn thick_slab_time_resolved_transmittance_follows_extrapolated_diffusion() {
    use allphotons_recon::scatter::{KernelKind, Optics, SlabGreen, SourceDepth};
    use allphotons_sim_devices::replay::{HistogramSpec, Replay};
    // 15 mm slab, mu_s' = 1/mm (15 transport mean free paths), index-matched, run white with
    // the similarity relation (mu_s = 5/mm, g = 0.8 -> mu_s = 1/mm, g = 0); mu_a applied after.
    let slab = Slab {
        thickness_mm: 15.0,
        mu_a: 0.0,
        mu_s: 5.0,
        g: 0.8,
        n: 1.0,
        n_outside: 1.0,
    };
    let mu_a = 0.002;
    let mut s = Settings::new(400_000, 5);
    s.absorption = Absorption::White;
    s.similarity = true;
    s.record_transmitted = true;
    let o = run(&slab, None, Source::Pencil, &s).unwrap();
    let replay = Replay::from_run(&slab, None, Source::Pencil, &s, o);
    let (bins, width) = (80usize, 50.0);
    let spec = HistogramSpec {
        rows: 1,
        cols: 1,
        pitch_mm: 1e6,
        bins,
        bin_width_ps: width,
        t0_ps: 0.0,
        mu_a,
        irf_fwhm_ps: 0.0,
        counts: None,
        seed: 0,
    };
    let mc: Vec<f64> = replay.histogram(&spec).unwrap().iter().copied().collect();
    let green = SlabGreen::new(
        Optics::new(
            mu_a,
            slab.mu_s_prime(),
            slab.n,
            slab.n_outside,
            KernelKind::Extrapolated,
        ),
        slab.thickness_mm,
        SourceDepth::Z0,
        bins as f64 * width,
    );
    // Kernel per bin: laterally integrated exit flux per ps, integrated over the bin (midpoints).
    let sub = 20;
    let kernel: Vec<f64> = (0..bins)
        .map(|b| {
            (0..sub)
                .map(|k| {
                    green
                        .exit_flux((b as f64 + (k as f64 + 0.5) / sub as f64) * width)
                        .v
                })
                .sum::<f64>()
                * width
                / sub as f64
        })
        .collect();
    let centres: Vec<f64> = (0..bins).map(|b| (b as f64 + 0.5) * width).collect();
    // Peak: kernel on a 1 ps grid; MC from a parabola through ln(counts) of the 5 bins around
    // the largest one.
    let t_kernel = (1..(bins * width as usize))
        .map(|t| t as f64)
        .max_by(|a, b| green.exit_flux(*a).v.total_cmp(&green.exit_flux(*b).v))
        .unwrap();
    let imax = (0..bins).max_by(|a, b| mc[*a].total_cmp(&mc[*b])).unwrap();
    let (ts, ls): (Vec<f64>, Vec<f64>) = (imax - 2..=imax + 2)
        .map(|i| (centres[i], mc[i].ln()))
        .unzip();
    let tm = ts.iter().sum::<f64>() / 5.0;
    let (mut a, mut b, mut c) = (0.0, 0.0, 0.0);
    // Least-squares parabola l = p0 + p1 u + p2 u^2 with u = t - tm on symmetric points.
    let u: Vec<f64> = ts.iter().map(|t| t - tm).collect();
    let (s2, s4) = (
        u.iter().map(|u| u * u).sum::<f64>(),
        u.iter().map(|u| u.powi(4)).sum::<f64>(),
    );
    for (u, l) in u.iter().zip(&ls) {
        a += l;
        b += u * l;
        c += u * u * l;
    }
    let p1 = b / s2;
    let p2 = (5.0 * c - s2 * a) / (5.0 * s4 - s2 * s2);
    let t_mc = tm - p1 / (2.0 * p2);
    // Late slope: from twice the peak time to where the kernel falls below 1 % of its peak.
    let kmax = kernel.iter().cloned().fold(0.0, f64::max);
    let late: Vec<usize> = (0..bins)
        .filter(|&i| centres[i] >= 2.0 * t_kernel && kernel[i] >= 0.01 * kmax)
        .collect();
    let pick = |v: &[f64]| late.iter().map(|&i| v[i]).collect::<Vec<f64>>();
    let slope_mc = log_slope(&pick(&centres), &pick(&mc));
    let slope_kernel = log_slope(&pick(&centres), &pick(&kernel));
    let total_mc: f64 = mc.iter().sum();
    let total_kernel: f64 = kernel.iter().sum();
    println!(
        "15 mm slab, mu_s' = 1/mm, mu_a = {mu_a}/mm, n = 1, {} photons ({} detected)",
        s.photons,
        replay.detected.len()
    );
    println!("peak: MC {t_mc:.1} ps, diffusion (extrapolated boundary) {t_kernel:.1} ps");
    println!(
        "late slope over {:.0}-{:.0} ps: MC {slope_mc:.5e} /ps, diffusion {slope_kernel:.5e} /ps ({:+.2} %)",
        centres[late[0]] - 0.5 * width,
        centres[*late.last().unwrap()] + 0.5 * width,
        100.0 * (slope_mc / slope_kernel - 1.0)
    );
    println!(
        "transmittance in the {} ps window: MC {total_mc:.5}, diffusion {total_kernel:.5}",
        bins as f64 * width
    );
    println!("bin  t_ps  MC  diffusion");
    for i in (0..bins).step_by(4) {
        println!("{i:3} {:6.0} {:.4e} {:.4e}", centres[i], mc[i], kernel[i]);
    }
    // Issue 4 bounds: peak within one 50 ps bin, late slope within 5 %.
    assert!(
        (t_mc - t_kernel).abs() < width,
        "peak {t_mc} ps vs {t_kernel} ps"
    );
    assert!(
        late.len() >= 8,
        "late window too short: {} bins",
        late.len()
    );
    assert!(
        (slope_mc / slope_kernel - 1.0).abs() < 0.05,
        "late slope {slope_mc} vs {slope_kernel}"
    );
}

#[test]
fn similarity_relation_matches_the_anisotropic_run_on_a_thick_slab() {
    use allphotons_sim_devices::replay::Replay;
    // 10 mm slab, mu_s = 5/mm, g = 0.8 (mu_s' = 1/mm, 10 transport mean free paths), n = 1.4 in
    // air, pencil beam; the similarity relation (docs/physics-references.md C) runs mu_s = 1/mm,
    // g = 0.
    let slab = Slab {
        thickness_mm: 10.0,
        mu_a: 0.01,
        mu_s: 5.0,
        g: 0.8,
        n: 1.4,
        n_outside: 1.0,
    };
    let go = |similarity: bool| {
        let mut s = Settings::new(150_000, 21);
        s.absorption = Absorption::White;
        s.similarity = similarity;
        s.record_transmitted = true;
        let o = run(&slab, None, Source::Pencil, &s).unwrap();
        let events = o.scattering_events;
        (
            o.reflectance,
            Replay::from_run(&slab, None, Source::Pencil, &s, o),
            events,
        )
    };
    let (r_full, full, e_full) = go(false);
    let (r_sim, sim, e_sim) = go(true);
    let mean_time = |r: &Replay| {
        let (mut s, mut sw) = (0.0, 0.0);
        for p in &r.detected {
            let w = p.weight as f64 * (-slab.mu_a * p.path_mm as f64).exp();
            s += w * r.time_ps(p.path_mm as f64);
            sw += w;
        }
        s / sw
    };
    let (t_full, t_sim) = (
        full.transmittance(slab.mu_a).unwrap(),
        sim.transmittance(slab.mu_a).unwrap(),
    );
    let (m_full, m_sim) = (mean_time(&full), mean_time(&sim));
    println!(
        "events: g = 0.8 {e_full}, similarity {e_sim} ({:.1}x fewer)",
        e_full as f64 / e_sim as f64
    );
    println!("mean time of flight: {m_full:.1} ps vs {m_sim:.1} ps");
    // The relation is itself approximate: on this slab 4e5-photon runs put the similarity
    // transmittance 0.6-1.5 % above the g = 0.8 one (0.1008-0.1016 vs 0.1001), so the bound
    // is 3 standard errors plus 2 % of the value (docs/physics-references.md B.5 item 2:
    // "a few %").
    let gap = (t_full.value - t_sim.value).abs();
    let allowed = 3.0 * t_full.stderr.hypot(t_sim.stderr) + 0.02 * t_full.value;
    println!(
        "T (g = 0.8 vs similarity): {:.5} +- {:.5} vs {:.5} +- {:.5}, gap {gap:.5}, allowed {allowed:.5}",
        t_full.value, t_full.stderr, t_sim.value, t_sim.stderr
    );
    assert!(gap <= allowed, "T gap {gap} > {allowed}");
    agree("R_d (g = 0.8 vs similarity)", r_full, r_sim, 4.0);
    // At 10 transport mean free paths the similarity relation holds to a few % in the mean
    // arrival time (docs/physics-references.md B.5 item 2: a few % in shape after the first
    // ~100 ps).
    assert!(
        (m_sim / m_full - 1.0).abs() < 0.03,
        "mean time {m_full} vs {m_sim}"
    );
    assert!(e_full as f64 > 3.0 * e_sim as f64);
}
