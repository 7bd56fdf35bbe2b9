//! The simulated tag rig (docs/design.md 4.2): camera counts against the closed-form solid angle of
//! the wall, and stage moves against the Cramer-Rao bound of the fitted displacement.

use std::time::Duration;

use allphotons_drivers::codec::spad::{Frame, Mode};
use allphotons_drivers::device::Instrument;
use allphotons_recon::localize::crb::cramer_rao;
use allphotons_recon::localize::{localize, Background, HiddenVolume, LocalizeOptions};
use allphotons_sim_devices::rig::{hidden_tag_rig, SourceConfig, TagRig};
use allphotons_sim_devices::scene::{TagScene, TagSceneConfig};
use allphotons_sim_devices::stage::AxisConfig;

/// Laser at `percent` of 100 mW through the AOTF at full amplitude (peak 0.9): the excitation
/// reaching the tags, mW.
fn switch_on(rig: &mut TagRig, percent: f64) -> f64 {
    let l = rig.source.as_laser().unwrap();
    l.set_power(percent).unwrap();
    l.set_emission(true).unwrap();
    let a = rig.source.as_aotf().unwrap();
    a.set_wavelength(0, 628.0).unwrap();
    a.set_amplitude(0, 100.0).unwrap();
    a.set_rf(true).unwrap();
    percent * 0.9
}

fn fast_axis() -> AxisConfig {
    AxisConfig {
        velocity_mm_s: 500.0,
        acceleration_mm_s2: 10_000.0,
        ..AxisConfig::travel_50mm()
    }
}

fn rig(config: TagSceneConfig, seed: u64) -> TagRig {
    let scene = TagScene::new(config).unwrap();
    let mut rig =
        hidden_tag_rig(scene, vec![fast_axis(); 2], SourceConfig::default(), seed).unwrap();
    let st = rig.stage.as_stage().unwrap();
    for axis in 0..2 {
        st.home(axis, Duration::from_secs(1)).unwrap();
        st.move_absolute(axis, 25.0).unwrap();
        st.wait_move_complete(axis, Duration::from_secs(1)).unwrap();
    }
    rig
}

/// Sums `n` frames read in real time: the image of `n` exposures.
fn image(rig: &mut TagRig, n: usize) -> Vec<f64> {
    let cam = rig.camera.as_spad_camera().unwrap();
    cam.start().unwrap();
    let mut frames: Vec<Frame> = Vec::new();
    while frames.len() < n {
        frames.extend(
            cam.next_frames(n - frames.len(), Duration::from_secs(2))
                .unwrap(),
        );
    }
    cam.stop().unwrap();
    let mut sum = vec![0.0; 1024];
    for f in &frames {
        for (s, &p) in sum.iter_mut().zip(&f.pixels) {
            *s += p as f64;
        }
    }
    sum
}

/// Solid angle of the rectangle [x1, x2] x [y1, y2] of the plane z = 0 seen from (x0, y0, h):
/// the integral of h / (x^2 + y^2 + h^2)^(3/2) over it, from the corner form
/// F(a, b) = atan(a b / (h sqrt(a^2 + b^2 + h^2))) of a rectangle with one corner under the point.
fn solid_angle(x0: f64, y0: f64, h: f64, x: (f64, f64), y: (f64, f64)) -> f64 {
    let f = |a: f64, b: f64| (a * b / (h * (a * a + b * b + h * h).sqrt())).atan();
    f(x.1 - x0, y.1 - y0) - f(x.0 - x0, y.1 - y0) - f(x.1 - x0, y.0 - y0) + f(x.0 - x0, y.0 - y0)
}

#[test]
fn total_counts_match_the_rate_from_the_solid_angle_of_the_wall() {
    let mut config = TagSceneConfig::example();
    // No dead time here, so that the whole expectation is closed-form (dead time is checked in
    // the camera model's own tests).
    config.dead_time_ns = 0.0;
    let mut rig = rig(config.clone(), 3);
    let cam = rig.camera.as_spad_camera().unwrap();
    assert!(
        cam.set_mode(Mode::Timing).is_err(),
        "the tag scene is intensity-only"
    );
    cam.set_mode(Mode::Counting).unwrap();
    let exposure = 0.01;
    cam.set_exposure(Duration::from_secs_f64(exposure)).unwrap();
    let frames = 20;
    let background = frames as f64 * exposure * 1024.0 * (20.0 + 100.0);

    // Emission off: background and dark counts only.
    let dark: f64 = image(&mut rig, frames).iter().sum();
    println!("laser off: {dark} counts, expected {background}");
    assert!((dark - background).abs() < 4.0 * background.sqrt());

    // Tag at (0, 0.02, 0.3) m in front of the wall [-0.3, 0.3]^2.
    let excitation = switch_on(&mut rig, 50.0);
    let omega = solid_angle(0.0, 0.02, 0.3, (-0.3, 0.3), (-0.3, 0.3));
    let signal = frames as f64 * exposure * 0.05 * 2e6 * excitation * omega;
    let want = signal + background;
    let scene = TagScene::new(config).unwrap();
    let model: f64 = scene
        .expected_counts(&[25.0, 25.0], excitation, frames as f64 * exposure)
        .unwrap()
        .iter()
        .sum();
    // The footprint quadrature (4 x 4 Gauss-Legendre points per pixel) against the closed form.
    assert!(
        (model - want).abs() < 1e-4 * want,
        "model {model} vs closed form {want}"
    );
    let got: f64 = image(&mut rig, frames).iter().sum();
    let z = (got - want) / want.sqrt();
    println!(
        "laser on ({excitation} mW at the tag, solid angle {omega:.5} sr): {got} counts, expected {want:.0} ({z:+.2} sigma)"
    );
    assert!(z.abs() < 4.0, "{got} vs {want}");
    assert!(rig.optics.emission());
}

#[test]
fn stage_moves_move_the_fitted_tag_by_the_commanded_displacement() {
    let mut config = TagSceneConfig::example();
    // 2.5e6 photons/s/sr per mW x 54 mW: peak pixel ~3e4 /s (J / h^2 x pixel area x
    // efficiency), dead-time loss r tau < 2e-3 at 50 ns; ~1.6e7 counts/s on the whole wall.
    config.tags[0].intensity = 2.5e6;
    let mut rig = rig(config.clone(), 5);
    let cam = rig.camera.as_spad_camera().unwrap();
    let exposure = 0.05;
    cam.set_exposure(Duration::from_secs_f64(exposure)).unwrap();
    let excitation = switch_on(&mut rig, 60.0);
    let frames = 4;
    let scene = TagScene::new(config).unwrap();
    let mut opts = LocalizeOptions::new(HiddenVolume {
        min: [-0.3, -0.3, 0.05],
        max: [0.3, 0.3, 0.8],
    });
    opts.max_tags = 1;
    opts.backgrounds = vec![Background::Constant];
    opts.subpixel = 4;
    let t = frames as f64 * exposure;
    let fit = |rig: &mut TagRig| {
        let stage = rig.stage_state.positions();
        let y = image(rig, frames);
        let r = localize(scene.wall(), &y, &opts).unwrap();
        let tags = scene.tags_at(&stage, excitation * t);
        let crb = cramer_rao(
            scene.wall(),
            &tags,
            Background::Constant,
            &[scene.background_rate() * t],
            4,
        )
        .unwrap();
        println!(
            "stage {stage:?}: {:.0} counts, tag fitted at {:.5?} (truth {:.5?}), sqrt(CRB) {:.2e} {:.2e} {:.2e} m",
            y.iter().sum::<f64>(),
            r.tags[0].position,
            tags[0].position,
            crb.sigma[0][0], crb.sigma[0][1], crb.sigma[0][2]
        );
        (r.tags[0].position, crb.sigma[0])
    };
    let (a, sa) = fit(&mut rig);
    // 8 mm along x (axis 0) and 10 mm towards the wall (axis 1), in one go.
    let st = rig.stage.as_stage().unwrap();
    st.move_relative(0, 8.0).unwrap();
    st.move_relative(1, -10.0).unwrap();
    assert_eq!(
        st.wait_move_complete(0, Duration::from_secs(1)).unwrap(),
        33.0
    );
    assert_eq!(
        st.wait_move_complete(1, Duration::from_secs(1)).unwrap(),
        15.0
    );
    let (b, sb) = fit(&mut rig);
    let commanded = [0.008, 0.0, -0.010];
    for axis in 0..3 {
        let moved = b[axis] - a[axis];
        // Two independent fits: the displacement's bound is the root sum of their variances.
        let bound = (sa[axis].powi(2) + sb[axis].powi(2)).sqrt();
        let z = (moved - commanded[axis]) / bound;
        println!(
            "axis {axis}: fitted displacement {moved:+.5} m, commanded {:+.5} m ({z:+.2} sqrt(CRB))",
            commanded[axis]
        );
        assert!(z.abs() < 4.0, "axis {axis}: {moved} vs {}", commanded[axis]);
    }
}
