//! Tests of `scene.toml` parsing, validation, defaults and round trips.

use super::*;

const MINIMAL: &str = "\
[sensor]
pixel_pitch_mm = 1.5
bin_width_ps = 50.0

[medium]
n = 1.4
d1_mm = 15.0
d2_mm = 15.0
";

const FULL: &str = r#"
[sensor]
pixel_pitch_mm = 1.5
bin_width_ps = 50.0
t0_ps = -100.0
irf_fwhm_ps = 120.0
replay_effective_photons = 2.5e5
replay_variance_coefficients = [1.2, 3.5]

[medium]
n = 1.4
n_outside = 1.33
d1_mm = 15.0
d2_mm = 10.0
mask_outside_fov = "clear"

[illumination]
kind = "gaussian"
sigma_mm = 4.0
center_mm = [1.0, -2.0]

[truth]
mu_a_per_mm = 0.01
mu_s_prime_per_mm = 2.0
mask = "mask.npy"
"#;

fn parse(text: &str) -> Result<ScatterScene, ConfigErrors> {
    parse_scatter_scene(text, Path::new("run7/scene.toml"))
}

/// `MINIMAL` with the line starting `key =` replaced by `line` (or `line` appended to
/// `section` if no such line exists).
fn with_line(key: &str, line: &str, section: &str) -> String {
    let prefix = format!("{key} =");
    if MINIMAL.lines().any(|l| l.starts_with(&prefix)) {
        MINIMAL
            .lines()
            .map(|l| if l.starts_with(&prefix) { line } else { l })
            .collect::<Vec<_>>()
            .join("\n")
    } else if MINIMAL.contains(&format!("[{section}]")) {
        MINIMAL.replace(&format!("[{section}]"), &format!("[{section}]\n{line}"))
    } else {
        format!("{MINIMAL}\n[{section}]\n{line}\n")
    }
}

fn without_line(key: &str) -> String {
    let prefix = format!("{key} =");
    MINIMAL
        .lines()
        .filter(|l| !l.starts_with(&prefix))
        .collect::<Vec<_>>()
        .join("\n")
}

#[test]
fn minimal_scene_takes_defaults() {
    let scene = parse(MINIMAL).unwrap();
    assert_eq!(
        scene,
        ScatterScene {
            sensor: Sensor {
                pixel_pitch_mm: 1.5,
                bin_width_ps: 50.0,
                t0_ps: 0.0,
                irf: Irf::Gaussian { fwhm_ps: 150.0 },
                replay_effective_photons: None,
                replay_variance_coefficients: None,
            },
            medium: Medium {
                n: 1.4,
                n_outside: 1.0,
                d1_mm: 15.0,
                d2_mm: 15.0,
                mask_outside_fov: MaskOutsideFov::Opaque,
            },
            illumination: Illumination::Uniform,
            truth: None,
        }
    );
    assert!(scene.warnings().is_empty());
    // A camera's counts are Poisson.
    assert_eq!(scene.sensor.count_dispersion(1e7), 1.0);
}

#[test]
fn full_scene_reads_every_key() {
    let scene = parse(FULL).unwrap();
    assert_eq!(scene.sensor.t0_ps, -100.0);
    assert_eq!(scene.sensor.irf, Irf::Gaussian { fwhm_ps: 120.0 });
    assert_eq!(scene.sensor.replay_effective_photons, Some(2.5e5));
    assert_eq!(scene.sensor.replay_variance_coefficients, Some([1.2, 3.5]));
    // 1e7 counts from 2.5e5 effective photons reuse each 40 times: dispersion 41.
    assert_eq!(scene.sensor.count_dispersion(1e7), 41.0);
    assert_eq!(scene.medium.n_outside, 1.33);
    assert_eq!(scene.medium.d2_mm, 10.0);
    assert_eq!(scene.medium.mask_outside_fov, MaskOutsideFov::Clear);
    assert_eq!(
        scene.illumination,
        Illumination::Gaussian {
            sigma_mm: 4.0,
            center_mm: Some([1.0, -2.0])
        }
    );
    assert_eq!(
        scene.truth,
        Some(Truth {
            mu_a_per_mm: Some(0.01),
            mu_s_prime_per_mm: Some(2.0),
            mask: Some(PathBuf::from("mask.npy")),
        })
    );
}

#[test]
fn irf_variants_and_integers_as_numbers() {
    let none = parse(&with_line("irf_fwhm_ps", "irf_fwhm_ps = 0", "sensor")).unwrap();
    assert_eq!(none.sensor.irf, Irf::None);
    let file = parse(&with_line("irf", "irf = \"irf.npy\"", "sensor")).unwrap();
    assert_eq!(file.sensor.irf, Irf::File(PathBuf::from("irf.npy")));
    let int = parse(&with_line("d1_mm", "d1_mm = 13", "medium")).unwrap();
    assert_eq!(int.medium.d1_mm, 13.0);
}

#[test]
fn illumination_variants() {
    let gauss = parse(&format!(
        "{MINIMAL}[illumination]\nkind = \"gaussian\"\nsigma_mm = 3\n"
    ))
    .unwrap();
    assert_eq!(
        gauss.illumination,
        Illumination::Gaussian {
            sigma_mm: 3.0,
            center_mm: None
        }
    );
    let image = parse(&format!(
        "{MINIMAL}[illumination]\nkind = \"image\"\nfile = \"ill.npy\"\n"
    ))
    .unwrap();
    assert_eq!(
        image.illumination,
        Illumination::Image {
            file: PathBuf::from("ill.npy")
        }
    );
    let empty_truth = parse(&format!("{MINIMAL}[truth]\n")).unwrap();
    assert_eq!(empty_truth.truth, Some(Truth::default()));
}

/// Each bad input, and the key its error must name.
#[test]
fn every_bad_input_names_its_key() {
    let cases: Vec<(String, &str, &str)> = vec![
        (
            with_line("pixel_pitch_mm", "pixel_pitch_mm = 0.0", "sensor"),
            "sensor.pixel_pitch_mm",
            "must be > 0 mm, got 0",
        ),
        (
            with_line("pixel_pitch_mm", "pixel_pitch_mm = -1.5", "sensor"),
            "sensor.pixel_pitch_mm",
            "must be > 0 mm, got -1.5",
        ),
        (
            with_line("pixel_pitch_mm", "pixel_pitch_mm = \"big\"", "sensor"),
            "sensor.pixel_pitch_mm",
            "expected a number in mm, got string \"big\"",
        ),
        (
            with_line("bin_width_ps", "bin_width_ps = 0", "sensor"),
            "sensor.bin_width_ps",
            "must be > 0 ps",
        ),
        (
            with_line("bin_width_ps", "bin_width_ps = nan", "sensor"),
            "sensor.bin_width_ps",
            "must be a finite number in ps, got NaN",
        ),
        (
            with_line("t0_ps", "t0_ps = -inf", "sensor"),
            "sensor.t0_ps",
            "finite",
        ),
        (
            with_line("irf_fwhm_ps", "irf_fwhm_ps = -1.0", "sensor"),
            "sensor.irf_fwhm_ps",
            "must be >= 0 ps, got -1",
        ),
        (
            with_line(
                "replay_effective_photons",
                "replay_effective_photons = 0",
                "sensor",
            ),
            "sensor.replay_effective_photons",
            "must be > 0 photons, got 0",
        ),
        (
            with_line(
                "replay_variance_coefficients",
                "replay_variance_coefficients = [1.0, 0.0]",
                "sensor",
            ),
            "sensor.replay_variance_coefficients",
            "must be two finite numbers > 0 [a1, a2], got [1.0, 0.0]",
        ),
        (
            with_line("irf", "irf = \"\"", "sensor"),
            "sensor.irf",
            "empty",
        ),
        (
            with_line("irf", "irf = 3", "sensor"),
            "sensor.irf",
            "expected a string, got integer 3",
        ),
        (
            with_line("n", "n = 0.9", "medium"),
            "medium.n",
            "must be >= 1 (a refractive index), got 0.9",
        ),
        (
            with_line("n_outside", "n_outside = 0.5", "medium"),
            "medium.n_outside",
            ">= 1",
        ),
        (
            with_line("d1_mm", "d1_mm = -3", "medium"),
            "medium.d1_mm",
            "must be > 0 mm, got -3",
        ),
        (
            with_line("d2_mm", "d2_mm = inf", "medium"),
            "medium.d2_mm",
            "finite",
        ),
        (
            with_line("mask_outside_fov", "mask_outside_fov = \"grey\"", "medium"),
            "medium.mask_outside_fov",
            "\"opaque\" or \"clear\"",
        ),
        (
            with_line("kind", "kind = \"laser\"", "illumination"),
            "illumination.kind",
            "got \"laser\"",
        ),
        (
            with_line("kind", "kind = \"gaussian\"\nsigma_mm = 0", "illumination"),
            "illumination.sigma_mm",
            "must be > 0 mm",
        ),
        (
            with_line("kind", "kind = \"gaussian\"", "illumination"),
            "illumination.sigma_mm",
            "missing",
        ),
        (
            with_line(
                "kind",
                "kind = \"gaussian\"\nsigma_mm = 1\ncenter_mm = [1.0]",
                "illumination",
            ),
            "illumination.center_mm",
            "[x, y]",
        ),
        (
            with_line(
                "kind",
                "kind = \"gaussian\"\nsigma_mm = 1\ncenter_mm = [1.0, nan]",
                "illumination",
            ),
            "illumination.center_mm",
            "finite",
        ),
        (
            with_line("kind", "kind = \"image\"", "illumination"),
            "illumination.file",
            "missing",
        ),
        (
            with_line("sigma_mm", "sigma_mm = 2.0", "illumination"),
            "illumination.sigma_mm",
            "only used with kind = \"gaussian\"",
        ),
        (
            with_line("mu_a_per_mm", "mu_a_per_mm = -0.1", "truth"),
            "truth.mu_a_per_mm",
            "must be >= 0 1/mm, got -0.1",
        ),
        (
            with_line("mu_s_prime_per_mm", "mu_s_prime_per_mm = -2", "truth"),
            "truth.mu_s_prime_per_mm",
            "> 0",
        ),
        (
            with_line("mask", "mask = false", "truth"),
            "truth.mask",
            "expected a string",
        ),
        (
            with_line("pixel_pich_mm", "pixel_pich_mm = 1.5", "sensor"),
            "sensor.pixel_pich_mm",
            "unknown key; expected one of `pixel_pitch_mm`",
        ),
        (
            with_line("colour", "colour = 1", "truth"),
            "truth.colour",
            "unknown key",
        ),
        (
            format!("{MINIMAL}\n[camera]\nx = 1\n"),
            "camera",
            "unknown section",
        ),
        (
            format!("{MINIMAL}\nsensor_model = \"pf32\"\n"),
            "medium.sensor_model",
            "unknown key",
        ),
        (
            "sensor = 3\n[medium]\nn = 1.4\nd1_mm = 1\nd2_mm = 1\n".to_owned(),
            "sensor",
            "expected a table [sensor]",
        ),
        (
            without_line("d1_mm"),
            "medium.d1_mm",
            "missing; add the distance",
        ),
        (
            without_line("pixel_pitch_mm"),
            "sensor.pixel_pitch_mm",
            "missing",
        ),
        (
            without_line("bin_width_ps"),
            "sensor.bin_width_ps",
            "missing",
        ),
        (without_line("n"), "medium.n", "missing"),
        (without_line("d2_mm"), "medium.d2_mm", "missing"),
        (
            with_line(
                "irf_fwhm_ps",
                "irf_fwhm_ps = 100.0\nirf = \"irf.npy\"",
                "sensor",
            ),
            "sensor.irf",
            "not both",
        ),
    ];
    for (text, key, fragment) in cases {
        let errors = parse(&text).expect_err(&text);
        let error = errors
            .errors()
            .iter()
            .find(|e| e.key == key)
            .unwrap_or_else(|| panic!("no error for {key} in {errors:?}\n--- text:\n{text}"));
        let shown = error.to_string();
        assert!(
            shown.starts_with(&format!("run7/scene.toml: {key}: ")),
            "{shown}"
        );
        assert!(shown.contains(fragment), "{shown:?} lacks {fragment:?}");
        assert!(!shown.ends_with('.'), "{shown}");
    }
}

#[test]
fn missing_sections_report_every_required_key() {
    let errors = parse("").unwrap_err();
    for key in [
        "sensor.pixel_pitch_mm",
        "sensor.bin_width_ps",
        "medium.n",
        "medium.d1_mm",
        "medium.d2_mm",
    ] {
        assert!(errors.mentions_key(key), "{key} in {errors}");
    }
    assert_eq!(errors.errors().len(), 5, "{errors}");
}

#[test]
fn multiple_errors_are_all_reported() {
    let text = r#"
[sensor]
pixel_pitch_mm = -1.0
bin_width_ps = nan
pixel_size = 2

[medium]
n = 1.4
n_outside = 0.0
d1_mm = 0
mask_outside_fov = "grey"
typo = 1
"#;
    let errors = parse(text).unwrap_err();
    let keys: Vec<&str> = errors.errors().iter().map(|e| e.key.as_str()).collect();
    for key in [
        "sensor.pixel_pitch_mm",
        "sensor.bin_width_ps",
        "sensor.pixel_size",
        "medium.n_outside",
        "medium.d1_mm",
        "medium.d2_mm",
        "medium.mask_outside_fov",
        "medium.typo",
    ] {
        assert!(keys.contains(&key), "{key} missing from {keys:?}");
    }
    assert_eq!(keys.len(), 8, "{errors}");
    let shown = errors.to_string();
    assert_eq!(shown.lines().count(), 8, "{shown}");
    assert!(shown
        .lines()
        .all(|l| l.starts_with("run7/scene.toml: ") && !l.ends_with('.')));
}

#[test]
fn syntax_error_names_file_and_line() {
    let errors = parse("[sensor]\npixel_pitch_mm = = 1\n").unwrap_err();
    assert_eq!(errors.errors().len(), 1);
    let error = &errors.errors()[0];
    assert_eq!(error.kind, ConfigErrorKind::Syntax);
    let shown = error.to_string();
    assert!(
        shown.starts_with("run7/scene.toml: line 2, column"),
        "{shown}"
    );
    assert!(!shown.ends_with('.'), "{shown}");
}

#[test]
fn warning_for_n_outside_above_n() {
    let scene = parse(&with_line("n_outside", "n_outside = 1.5", "medium")).unwrap();
    let warnings = scene.warnings();
    assert_eq!(warnings.len(), 1);
    assert_eq!(warnings[0].key, "medium.n_outside");
    assert!(warnings[0]
        .to_string()
        .contains("1.5 is larger than medium.n = 1.4"));
}

#[test]
fn round_trip_through_toml() {
    let mut scenes = vec![parse(MINIMAL).unwrap(), parse(FULL).unwrap()];
    let base = scenes[0].clone();
    for irf in [Irf::None, Irf::File(PathBuf::from("irf.npy"))] {
        let mut s = base.clone();
        s.sensor.irf = irf;
        scenes.push(s);
    }
    for illumination in [
        Illumination::Gaussian {
            sigma_mm: 2.5,
            center_mm: None,
        },
        Illumination::Image {
            file: PathBuf::from("illumination.npy"),
        },
    ] {
        let mut s = base.clone();
        s.illumination = illumination;
        scenes.push(s);
    }
    let mut s = base.clone();
    s.truth = Some(Truth {
        mu_a_per_mm: Some(0.0123456789),
        mu_s_prime_per_mm: None,
        mask: None,
    });
    s.sensor.bin_width_ps = 1e-3;
    scenes.push(s);
    for scene in scenes {
        let text = scene.to_toml_string();
        let back = parse(&text).unwrap_or_else(|e| panic!("{e}\n--- text:\n{text}"));
        assert_eq!(back, scene, "{text}");
    }
}

#[test]
fn written_toml_names_every_key() {
    let text = parse(FULL).unwrap().to_toml_string();
    for key in [
        "[sensor]",
        "pixel_pitch_mm",
        "bin_width_ps",
        "t0_ps",
        "irf_fwhm_ps",
        "replay_effective_photons",
        "replay_variance_coefficients",
        "[medium]",
        "n_outside",
        "d1_mm",
        "d2_mm",
        "mask_outside_fov = \"clear\"",
        "[illumination]",
        "kind = \"gaussian\"",
        "center_mm",
        "[truth]",
        "mask = \"mask.npy\"",
    ] {
        assert!(text.contains(key), "{key} missing from\n{text}");
    }
}

#[test]
fn default_toml_is_valid_and_holds_only_optional_keys() {
    let defaults: SceneFile = toml::from_str(DEFAULT_TOML).unwrap();
    let sensor = defaults.sensor.unwrap();
    assert!(sensor.pixel_pitch_mm.is_none() && sensor.bin_width_ps.is_none());
    assert_eq!(sensor.t0_ps, Some(Field::Value(0.0)));
    assert_eq!(sensor.irf_fwhm_ps, Some(Field::Value(150.0)));
    assert!(
        sensor.replay_effective_photons.is_none() && sensor.replay_variance_coefficients.is_none()
    );
    let medium = defaults.medium.unwrap();
    assert!(medium.n.is_none() && medium.d1_mm.is_none() && medium.d2_mm.is_none());
    assert!(defaults.truth.is_none());
}

#[test]
fn every_length_and_optical_property_is_bounded() {
    // Finite but not physical: each must be refused naming its key and the bound.
    let cases: Vec<(String, &str, &str)> = vec![
        (
            with_line("d1_mm", "d1_mm = 1e300", "medium"),
            "medium.d1_mm",
            "must be <= 1000 mm, got 1e300",
        ),
        (
            with_line("d2_mm", "d2_mm = 1000.5", "medium"),
            "medium.d2_mm",
            "<= 1000 mm",
        ),
        (
            with_line("pixel_pitch_mm", "pixel_pitch_mm = 5e3", "sensor"),
            "sensor.pixel_pitch_mm",
            "<= 1000 mm",
        ),
        (
            with_line("bin_width_ps", "bin_width_ps = 1e12", "sensor"),
            "sensor.bin_width_ps",
            "<= 1000000 ps",
        ),
        (
            with_line("t0_ps", "t0_ps = -1e9", "sensor"),
            "sensor.t0_ps",
            "between -1000000 and 1000000 ps",
        ),
        (
            with_line("irf_fwhm_ps", "irf_fwhm_ps = 1e300", "sensor"),
            "sensor.irf_fwhm_ps",
            "<= 1000000 ps",
        ),
        (
            with_line(
                "replay_effective_photons",
                "replay_effective_photons = 1e300",
                "sensor",
            ),
            "sensor.replay_effective_photons",
            "<=",
        ),
        (
            with_line(
                "replay_variance_coefficients",
                "replay_variance_coefficients = [1.0, 1e300]",
                "sensor",
            ),
            "sensor.replay_variance_coefficients",
            "at most 1000",
        ),
        (
            with_line("n", "n = 3.5", "medium"),
            "medium.n",
            "must be <= 3 (a refractive index), got 3.5",
        ),
        (
            with_line("n_outside", "n_outside = 1e300", "medium"),
            "medium.n_outside",
            "<= 3",
        ),
        (
            MINIMAL.to_owned() + "[illumination]\nkind = \"gaussian\"\nsigma_mm = 1e300\n",
            "illumination.sigma_mm",
            "<= 1000 mm",
        ),
        (
            MINIMAL.to_owned()
                + "[illumination]\nkind = \"gaussian\"\nsigma_mm = 2\ncenter_mm = [1e300, 0]\n",
            "illumination.center_mm",
            "1000",
        ),
        (
            with_line("mu_a_per_mm", "mu_a_per_mm = 11", "truth"),
            "truth.mu_a_per_mm",
            "must be <= 10 1/mm, got 11",
        ),
        (
            with_line("mu_s_prime_per_mm", "mu_s_prime_per_mm = 1e300", "truth"),
            "truth.mu_s_prime_per_mm",
            "<= 100 1/mm",
        ),
        (
            with_line("mu_s_prime_per_mm", "mu_s_prime_per_mm = 0", "truth"),
            "truth.mu_s_prime_per_mm",
            "must be > 0 1/mm, got 0",
        ),
    ];
    for (text, key, message) in cases {
        let e = parse(&text).unwrap_err();
        assert!(e.mentions_key(key), "{key} not named in: {e}");
        let s = e.to_string();
        assert!(s.contains("run7/scene.toml"), "{s}");
        assert!(
            s.contains(&format!("{key}: ")) && s.contains(message),
            "{key}: want {message:?} in: {s}"
        );
    }
    // The bounds themselves are accepted.
    let edge = MINIMAL
        .replace("d1_mm = 15.0", "d1_mm = 1000.0")
        .replace("n = 1.4", "n = 3.0")
        + "[truth]\nmu_a_per_mm = 10.0\nmu_s_prime_per_mm = 100.0\n";
    parse(&edge).unwrap();
}

#[test]
fn every_shipped_scene_stays_valid() {
    for (name, text) in [
        (
            "slab2x8-a",
            include_str!("../../../sim-devices/data/slab2x8-a/scene.toml"),
        ),
        (
            "slab2x8-clear",
            include_str!("../../../sim-devices/data/slab2x8-clear/scene.toml"),
        ),
        ("MINIMAL", MINIMAL),
        ("FULL", FULL),
    ] {
        if let Err(e) = parse_scatter_scene(text, Path::new(name)) {
            panic!("{name}: {e}");
        }
    }
}

#[test]
fn timing_from_the_data_fills_the_sensor_and_refuses_a_different_statement() {
    let geometry = "[sensor]\npixel_pitch_mm = 1.5\n[medium]\nn = 1.4\nd1_mm = 8.0\nd2_mm = 8.0\n";
    let scene =
        parse_scatter_scene_with_timing(geometry, Path::new("s.toml"), 16.0, -250.0).unwrap();
    assert_eq!(scene.sensor.bin_width_ps, 16.0);
    assert_eq!(scene.sensor.t0_ps, -250.0);
    let same = geometry.replace("[sensor]\n", "[sensor]\nbin_width_ps = 16\n");
    assert!(parse_scatter_scene_with_timing(&same, Path::new("s.toml"), 16.0, -250.0).is_ok());
    let other = geometry.replace("[sensor]\n", "[sensor]\nbin_width_ps = 50.0\n");
    let e = parse_scatter_scene_with_timing(&other, Path::new("s.toml"), 16.0, 0.0)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("sensor.bin_width_ps") && e.contains("the data set it to 16 ps"),
        "{e}"
    );
    // Geometry is still required.
    let e = parse_scatter_scene_with_timing("", Path::new("s.toml"), 16.0, 0.0)
        .unwrap_err()
        .to_string();
    assert!(e.contains("medium.d1_mm"), "{e}");
}
