//! Tests of tag localization against physics bounds (Cramer-Rao, docs/physics-references.md D.4)
//! and direct evaluation of the forward model (docs/physics-references.md D.1).

use allphotons_recon::localize::crb::{
    cramer_rao, cramer_rao_with_reflectors, cramer_rao_with_unknown_reflectors,
};
use allphotons_recon::localize::merge::{unresolved_within, Z_MERGED};
use allphotons_recon::localize::model::TagModel;
use allphotons_recon::localize::omp::{nnls_localize, omp_localize, VoxelDictionary, VoxelGrid};
use allphotons_recon::localize::synth::{
    reflector_bounce, render, scale_to_photons, second_bounce, FloorClutter, ReflectorClutter,
    Scene, Tag,
};
use allphotons_recon::localize::{
    localize, Background, Brightness, ConfidenceIssue, FloorPlane, HiddenVolume, LocalizeError,
    LocalizeOptions, NoiseModel, Normals, Reflector, RoomSide, Vec3, Wall,
};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Poisson};

/// A 0.6 m square planar wall patch at z = 0 seen by an `n x n` camera, normal +z.
fn wall(n: usize) -> Wall {
    let pitch = 0.6 / n as f64;
    let o = -0.3 + 0.5 * pitch;
    Wall::planar(
        n,
        n,
        [o, o, 0.0],
        [pitch, 0.0, 0.0],
        [0.0, pitch, 0.0],
        [0.0, 0.0, 1.0],
    )
    .unwrap()
}

fn volume() -> HiddenVolume {
    HiddenVolume {
        min: [-0.4, -0.4, 0.01],
        max: [0.4, 0.4, 1.5],
    }
}

fn poisson(mean: &[f64], rng: &mut StdRng) -> Vec<f64> {
    mean.iter()
        .map(|&m| {
            if m > 0.0 {
                Poisson::new(m).unwrap().sample(rng)
            } else {
                0.0
            }
        })
        .collect()
}

fn dist(a: Vec3, b: Vec3) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Mean image of `tags` plus a constant background that is `bg_fraction` of the mean signal,
/// scaled to `photons` in total; returns the image and the tags and background at that scale.
fn scene_at_budget(
    w: &Wall,
    tags: &[Tag],
    bg_fraction: f64,
    clutter: Option<FloorClutter>,
    photons: f64,
) -> (Vec<f64>, Vec<Tag>, f64) {
    let signal = render(
        w,
        &Scene {
            tags: tags.to_vec(),
            background: Background::None,
            background_coefficients: vec![],
            clutter,
            reflectors: Vec::new(),
            subpixel: 2,
        },
    )
    .unwrap();
    let mean_signal = signal.iter().sum::<f64>() / signal.len() as f64;
    let bg = bg_fraction * mean_signal;
    let mut img: Vec<f64> = signal.iter().map(|s| s + bg).collect();
    let f = scale_to_photons(&mut img, photons).unwrap();
    let tags = tags
        .iter()
        .map(|t| Tag {
            position: t.position,
            intensity: t.intensity * f,
        })
        .collect();
    (img, tags, bg * f)
}

#[test]
fn crb_single_tag_rms_error_within_twice_the_bound() {
    let w = wall(32);
    let photons = 1e6;
    let mut rng = StdRng::seed_from_u64(7);
    let mut opts = LocalizeOptions::new(volume());
    opts.max_tags = 1;
    opts.backgrounds = vec![Background::Constant];
    for (i, pos) in [[0.05, -0.03, 0.1], [-0.08, 0.04, 0.3], [0.02, 0.06, 0.6]]
        .iter()
        .enumerate()
    {
        let truth = [Tag {
            position: *pos,
            intensity: 1.0,
        }];
        let (mean, tags, bg) = scene_at_budget(&w, &truth, 0.01, None, photons);
        let crb = cramer_rao(&w, &tags, Background::Constant, &[bg], 2).unwrap();
        let bound = crb.rms_3d[0];
        let mut sq = 0.0;
        let draws = 100;
        let t0 = std::time::Instant::now();
        for _ in 0..draws {
            let y = poisson(&mean, &mut rng);
            let r = localize(&w, &y, &opts).unwrap();
            sq += dist(r.tags[0].position, *pos).powi(2);
        }
        let rms = (sq / draws as f64).sqrt();
        println!(
            "tag {i} at z = {} m, {photons:e} photons: RMS 3-D error {rms:.5} m, sqrt(CRB) {bound:.5} m, ratio {:.3}, {:.1} ms per fit",
            pos[2],
            rms / bound,
            t0.elapsed().as_secs_f64() * 1e3 / draws as f64
        );
        assert!(rms <= 2.0 * bound, "RMS {rms} > 2 x sqrt(CRB) {bound}");
    }
}

/// Random well-separated scene: `k` tags at least 0.2 m apart, depths 0.15-0.45 m, lateral
/// within +-0.22 m, intensities within a factor 2.
fn random_scene(k: usize, rng: &mut StdRng) -> Vec<Tag> {
    let mut tags: Vec<Tag> = Vec::new();
    while tags.len() < k {
        let p = [
            rng.gen_range(-0.22..0.22),
            rng.gen_range(-0.22..0.22),
            rng.gen_range(0.15..0.45),
        ];
        if tags.iter().all(|t| dist(t.position, p) >= 0.2) {
            tags.push(Tag {
                position: p,
                intensity: rng.gen_range(1.0..2.0) * p[2] * p[2],
            });
        }
    }
    tags
}

#[test]
fn model_order_is_chosen_correctly_in_95_percent_of_scenes() {
    let w = wall(24);
    let mut rng = StdRng::seed_from_u64(11);
    let opts = LocalizeOptions::new(volume());
    let scenes = 100;
    let mut correct = 0;
    let mut confusion = [[0usize; 6]; 6];
    let t0 = std::time::Instant::now();
    for s in 0..scenes {
        let k = 1 + s % 5;
        let truth = random_scene(k, &mut rng);
        let (mean, _, _) = scene_at_budget(&w, &truth, 0.01, None, 1e8);
        let y = poisson(&mean, &mut rng);
        let r = localize(&w, &y, &opts).unwrap();
        confusion[k][r.k().min(5)] += 1;
        if r.k() == k {
            correct += 1;
        } else {
            let crit: Vec<String> = r
                .best_per_k()
                .iter()
                .map(|c| format!("K={} {}: {:.1}", c.k, c.background.name(), c.criterion))
                .collect();
            println!(
                "scene {s}: true K = {k}, chosen {}: {}",
                r.k(),
                crit.join(", ")
            );
            for c in &r.candidates {
                println!(
                    "    K={} {} crit {:.1} misfit {:.1} conv {}",
                    c.k,
                    c.background.name(),
                    c.criterion,
                    c.misfit,
                    c.converged
                );
            }
            println!(
                "  truth {:?}\n  est {:?}",
                truth.iter().map(|t| t.position).collect::<Vec<_>>(),
                r.tags.iter().map(|t| t.position).collect::<Vec<_>>()
            );
        }
    }
    println!(
        "K chosen correctly in {correct}/{scenes} scenes at 1e8 photons ({:.2} s in all); rows true K, columns chosen K: {confusion:?}",
        t0.elapsed().as_secs_f64()
    );
    assert!(correct >= 95, "{correct}/{scenes}");
}

fn kernel_direct(o: Vec3, d: Vec3, n: Vec3) -> f64 {
    let v = [o[0] - d[0], o[1] - d[1], o[2] - d[2]];
    let c = n[0] * v[0] + n[1] * v[1] + n[2] * v[2];
    if c <= 0.0 {
        return 0.0;
    }
    c / (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).powf(1.5)
}

/// A slightly curved wall (points bulge along z) with per-pixel normals and a non-uniform gain.
fn curved_wall(rows: usize, cols: usize) -> Wall {
    let mut pts = Vec::new();
    let mut normals = Vec::new();
    for r in 0..rows {
        for c in 0..cols {
            let x = -0.3 + 0.6 * c as f64 / (cols - 1) as f64;
            let y = -0.25 + 0.5 * r as f64 / (rows - 1) as f64;
            let z = 0.05 * x * x;
            pts.push([x, y, z]);
            normals.push([-0.1 * x, 0.0, 1.0]);
        }
    }
    let gain = (0..rows * cols)
        .map(|i| 0.5 + (i % 7) as f64 * 0.1)
        .collect();
    Wall::new(rows, cols, pts, Normals::PerPixel(normals))
        .unwrap()
        .with_gain(gain)
        .unwrap()
}

#[test]
fn forward_model_matches_direct_sum() {
    let (rows, cols) = (9, 11);
    let w = curved_wall(rows, cols);
    let tags = [[0.05, -0.02, 0.2], [-0.1, 0.07, 0.35]];
    let amps = [2.0, 0.7];
    let bg = [3.0, 0.5, -0.2, 0.1, 0.05, -0.3];
    let model = TagModel::new(&w, 2, Background::Quadratic, Brightness::Free, 2).unwrap();
    let mut theta: Vec<f64> = tags.iter().flatten().copied().collect();
    theta.extend_from_slice(&amps);
    theta.extend_from_slice(&bg);
    let mut mu = vec![0.0; w.len()];
    model.evaluate(&theta, &mut mu);
    // Direct sum: 2x2 Gauss-Legendre points at +-1/(2 sqrt 3) of the footprint steps, weight 1/4.
    let g = 0.5 / 3f64.sqrt();
    let mut worst = 0.0f64;
    for r in 0..rows {
        for c in 0..cols {
            let p = r * cols + c;
            let d = w.points()[p];
            let (du, dv) = w.footprint(p);
            let mut m = 0.0;
            for (j, o) in tags.iter().enumerate() {
                for a in [-g, g] {
                    for b in [-g, g] {
                        let q = [
                            d[0] + a * du[0] + b * dv[0],
                            d[1] + a * du[1] + b * dv[1],
                            d[2] + a * du[2] + b * dv[2],
                        ];
                        m += 0.25 * amps[j] * w.gain()[p] * kernel_direct(*o, q, w.normals()[p]);
                    }
                }
            }
            let u = 2.0 * c as f64 / (cols - 1) as f64 - 1.0;
            let v = 2.0 * r as f64 / (rows - 1) as f64 - 1.0;
            m += bg[0] + bg[1] * u + bg[2] * v + bg[3] * u * u + bg[4] * u * v + bg[5] * v * v;
            worst = worst.max((m - mu[p]).abs() / m.abs());
        }
    }
    println!("forward model vs direct sum: worst relative difference {worst:.2e}");
    assert!(worst < 1e-12, "{worst}");
}

#[test]
fn jacobian_matches_finite_differences() {
    let w = curved_wall(7, 8);
    let spot = Brightness::LaserSpot {
        position: [0.1, 0.0, 0.0],
        normal: [0.0, 0.0, 1.0],
    };
    for (brightness, n_b) in [(Brightness::Free, 2), (spot, 1)] {
        let model = TagModel::new(&w, 2, Background::Quadratic, brightness, 2).unwrap();
        let mut theta = vec![0.05, -0.02, 0.12, -0.1, 0.07, 0.35];
        theta.extend_from_slice(&[2.0, 0.7][..n_b]);
        theta.extend_from_slice(&[3.0, 0.5, -0.2, 0.1, 0.05, -0.3]);
        let np = model.n_params();
        assert_eq!(theta.len(), np);
        let n = w.len();
        let mut mu = vec![0.0; n];
        let mut jac = vec![0.0; n * np];
        model.evaluate_with_jacobian(&theta, &mut mu, &mut jac);
        let (mut plus, mut minus) = (vec![0.0; n], vec![0.0; n]);
        let mut worst = 0.0f64;
        for a in 0..np {
            // Positions: 1 um; brightness and background enter linearly, so a large step only
            // limits round-off.
            let h = if a < 6 {
                1e-6
            } else {
                1e-3 * theta[a].abs().max(1.0)
            };
            let mut t = theta.clone();
            t[a] += h;
            model.evaluate(&t, &mut plus);
            t[a] -= 2.0 * h;
            model.evaluate(&t, &mut minus);
            let scale = (0..n).map(|p| jac[a * n + p].abs()).fold(0.0, f64::max);
            let mut wa = 0.0f64;
            for p in 0..n {
                let fd = (plus[p] - minus[p]) / (2.0 * h);
                wa = wa.max((fd - jac[a * n + p]).abs() / scale);
            }
            worst = worst.max(wa);
        }
        println!(
            "{brightness:?}: Jacobian vs central differences, worst relative error {worst:.2e}"
        );
        assert!(worst < 1e-6, "{worst}");
    }
}

/// Largest matching error between estimates and the truth (best assignment of two), or
/// infinity when the counts differ.
fn match_error(est: &[Vec3], truth: &[Vec3]) -> f64 {
    if est.len() != truth.len() {
        return f64::INFINITY;
    }
    match truth.len() {
        2 => {
            let a = dist(est[0], truth[0]).max(dist(est[1], truth[1]));
            let b = dist(est[0], truth[1]).max(dist(est[1], truth[0]));
            a.min(b)
        }
        1 => dist(est[0], truth[0]),
        _ => unreachable!("only 1 or 2 tags here"),
    }
}

/// Thesis fig. 3-6: two equal tags 0.3 m deep, moved closer laterally. A method resolves a
/// spacing when it reports exactly two tags, each within a quarter of the spacing of a true tag,
/// in at least 2 of 3 Poisson draws.
#[test]
fn parametric_resolves_closer_tags_than_omp() {
    let w = wall(24);
    let photons = 1e6;
    let depth = 0.3;
    let opts = LocalizeOptions::new(volume());
    let grid = VoxelGrid {
        volume: HiddenVolume {
            min: [-0.3, -0.3, 0.05],
            max: [0.3, 0.3, 0.6],
        },
        pitch: [0.03, 0.03, 0.05],
    };
    let dict = VoxelDictionary::new(&w, &grid, Background::Constant, 2).unwrap();
    let spacings = [
        0.5, 0.4, 0.3, 0.24, 0.18, 0.15, 0.12, 0.1, 0.08, 0.06, 0.05, 0.04, 0.03,
    ];
    let mut rng = StdRng::seed_from_u64(3);
    // Per method: the smallest spacing of the unbroken run from the widest one that it
    // resolves, and whether that run has ended (then the method is no longer run).
    let mut min = [f64::INFINITY; 3];
    let mut done = [false; 3];
    for &s in &spacings {
        let truth = [
            Tag {
                position: [-s / 2.0, 0.0, depth],
                intensity: 1.0,
            },
            Tag {
                position: [s / 2.0, 0.0, depth],
                intensity: 1.0,
            },
        ];
        let tp: Vec<Vec3> = truth.iter().map(|t| t.position).collect();
        let (mean, _, _) = scene_at_budget(&w, &truth, 0.01, None, photons);
        let mut ok = [0; 3];
        let mut ks = Vec::new();
        for _ in 0..3 {
            let y = poisson(&mean, &mut rng);
            let mut k = [0; 3];
            for (m, ok) in ok.iter_mut().enumerate() {
                if done[m] {
                    continue;
                }
                let est: Vec<Vec3> = match m {
                    0 => localize(&w, &y, &opts)
                        .unwrap()
                        .tags
                        .iter()
                        .map(|t| t.position)
                        .collect(),
                    1 => omp_localize(&dict, &y, 5, NoiseModel::Poisson)
                        .unwrap()
                        .tags
                        .iter()
                        .map(|t| t.position)
                        .collect(),
                    _ => nnls_localize(&dict, &y, 5, NoiseModel::Poisson)
                        .unwrap()
                        .tags
                        .iter()
                        .map(|t| t.position)
                        .collect(),
                };
                k[m] = est.len();
                *ok += usize::from(match_error(&est, &tp) < s / 4.0);
            }
            ks.push(k);
        }
        println!(
            "spacing {s:.3} m: parametric {}/3, OMP {}/3, NNLS {}/3 (tags found per draw, 0 = not run: {ks:?})",
            ok[0], ok[1], ok[2]
        );
        for m in 0..3 {
            if !done[m] && ok[m] >= 2 {
                min[m] = s;
            } else {
                done[m] = true;
            }
        }
    }
    let [par_min, omp_min, nnls_min] = min;
    println!(
        "smallest spacing resolved at {photons:e} photons, depth {depth} m: parametric {par_min} m, OMP {omp_min} m, NNLS {nnls_min} m (voxel pitch 0.03 m)"
    );
    assert!(
        par_min < omp_min,
        "parametric {par_min} m vs OMP {omp_min} m"
    );
    assert!(
        par_min < nnls_min,
        "parametric {par_min} m vs NNLS {nnls_min} m"
    );
    // The parametric method resolves tags a third of their depth apart at this budget.
    assert!(par_min <= 0.12, "parametric resolves only {par_min} m");
}

#[test]
fn stability_near_far_dim_and_cluttered_scenes_stay_finite_and_flagged() {
    let w = wall(24);
    let opts = LocalizeOptions::new(volume());
    let mut rng = StdRng::seed_from_u64(99);
    let floor = FloorClutter {
        centre: [0.0, -0.35, 0.5],
        normal: [0.0, 1.0, 0.0],
        half_size: 0.5,
        albedo: 0.5,
        patches: 24,
    };
    // (position, photons, clutter, must be flagged low-confidence)
    let cases: [(Vec3, f64, bool, Option<bool>); 6] = [
        ([0.03, -0.02, 0.02], 1e6, false, Some(false)),
        ([0.03, -0.02, 0.02], 1e3, false, None),
        ([0.05, 0.0, 1.0], 1e3, false, Some(true)),
        ([0.05, 0.0, 1.0], 1e6, true, None),
        ([0.0, 0.05, 0.3], 1e3, true, None),
        ([0.0, 0.05, 0.3], 1e7, true, Some(false)),
    ];
    for (pos, photons, clutter, flag) in cases {
        let truth = [Tag {
            position: pos,
            intensity: 1.0,
        }];
        let (mean, _, _) = scene_at_budget(&w, &truth, 0.01, clutter.then_some(floor), photons);
        let y = poisson(&mean, &mut rng);
        let r = localize(&w, &y, &opts).unwrap();
        let finite = r.tags.iter().all(|t| {
            t.position.iter().chain(&t.sigma).all(|v| v.is_finite())
                && t.intensity.is_finite()
                && t.intensity_sigma.is_finite()
        }) && r.candidates.iter().all(|c| c.criterion.is_finite())
            && r.model_image.iter().all(|v| v.is_finite());
        let t = &r.tags[0];
        println!(
            "tag {pos:?}, {photons:e} photons, clutter {clutter}: K = {}, background {}, first tag {:?} sigma {:?} error {:.4} m, low confidence {} {:?}",
            r.k(),
            r.background.name(),
            t.position,
            t.sigma,
            dist(t.position, pos),
            t.low_confidence,
            t.issues
        );
        for t in &r.tags[1..] {
            println!(
                "    also {:?} sigma {:?} {:?}",
                t.position, t.sigma, t.issues
            );
        }
        assert!(finite, "non-finite output");
        if let Some(flag) = flag {
            assert_eq!(
                t.low_confidence, flag,
                "low-confidence flag for {pos:?} at {photons:e}"
            );
        }
    }
}

#[test]
fn stage_calibration_recovers_rigid_transform() {
    use allphotons_recon::localize::calibration::fit_rigid;
    let mut rng = StdRng::seed_from_u64(5);
    let (a, b) = (0.05f64, -0.03f64); // rotations about y and x, radians
    let ry = [
        [a.cos(), 0.0, a.sin()],
        [0.0, 1.0, 0.0],
        [-a.sin(), 0.0, a.cos()],
    ];
    let rx = [
        [1.0, 0.0, 0.0],
        [0.0, b.cos(), -b.sin()],
        [0.0, b.sin(), b.cos()],
    ];
    let mut r = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            r[i][j] = (0..3).map(|k| rx[i][k] * ry[k][j]).sum();
        }
    }
    let t = [0.02, -0.01, 0.25];
    let noise = 1e-3;
    let normal = rand_distr::Normal::new(0.0, noise).unwrap();
    let mut stage = Vec::new();
    let mut est = Vec::new();
    for i in 0..5 {
        for k in 0..5 {
            let p = [-0.1 + 0.05 * i as f64, 0.0, -0.1 + 0.05 * k as f64];
            let mut q = t;
            for x in 0..3 {
                q[x] += (0..3).map(|j| r[x][j] * p[j]).sum::<f64>() + normal.sample(&mut rng);
            }
            stage.push(p);
            est.push(q);
        }
    }
    let cal = fit_rigid(&stage, &est).unwrap();
    let rot_err = (0..3)
        .flat_map(|i| (0..3).map(move |j| (i, j)))
        .map(|(i, j)| (cal.transform.rotation[i][j] - r[i][j]).abs())
        .fold(0.0, f64::max);
    let t_err = dist(cal.transform.translation, t);
    println!(
        "calibration: RMS {:.5} m (noise {noise} m per axis), rotation error {rot_err:.2e}, translation error {t_err:.2e} m",
        cal.rms
    );
    // RMS of 3-D noise is sqrt(3) * noise, less the 6 fitted degrees of freedom.
    assert!(cal.rms > 1.2 * noise && cal.rms < 2.2 * noise);
    assert!(rot_err < 0.02 && t_err < 1e-3);
    assert_eq!(cal.errors.len(), 25);
    let collinear: Vec<Vec3> = (0..4).map(|i| [0.1 * i as f64, 0.0, 0.0]).collect();
    assert!(matches!(
        fit_rigid(&collinear, &collinear),
        Err(LocalizeError::DegenerateCalibration { .. })
    ));
}

#[test]
fn bad_inputs_give_clear_errors() {
    let w = wall(8);
    let opts = LocalizeOptions::new(volume());
    let good: Vec<f64> = (0..64).map(|i| 10.0 + i as f64).collect();
    let e = localize(&w, &good[..63], &opts).unwrap_err();
    assert!(
        matches!(
            e,
            LocalizeError::ShapeMismatch {
                expected: 64,
                found: 63,
                ..
            }
        ),
        "{e}"
    );
    let mut nan = good.clone();
    nan[5] = f64::NAN;
    assert!(matches!(
        localize(&w, &nan, &opts),
        Err(LocalizeError::NonFinite { index: 5, .. })
    ));
    let mut neg = good.clone();
    neg[7] = -1.0;
    let e = localize(&w, &neg, &opts).unwrap_err();
    assert!(matches!(e, LocalizeError::NegativeCounts { index: 7, .. }));
    assert!(e.to_string().contains("pixel 7"));
    let mut gauss = opts.clone();
    gauss.noise = NoiseModel::Gaussian;
    assert!(
        localize(&w, &neg, &gauss).is_ok(),
        "float images may be negative"
    );
    assert!(matches!(
        localize(&w, &[3.0; 64], &opts),
        Err(LocalizeError::EmptyImage)
    ));
    let mut normals = vec![[0.0, 0.0, 1.0]; 64];
    normals[9] = [0.0, 0.0, 0.0];
    let pts = w.points().to_vec();
    assert!(matches!(
        Wall::new(8, 8, pts.clone(), Normals::PerPixel(normals)),
        Err(LocalizeError::InvalidNormal { index: Some(9) })
    ));
    assert!(matches!(
        Wall::new(8, 8, pts[..60].to_vec(), Normals::Uniform([0.0, 0.0, 1.0])),
        Err(LocalizeError::ShapeMismatch { .. })
    ));
    let mut behind = opts.clone();
    behind.volume = HiddenVolume {
        min: [-0.3, -0.3, -0.6],
        max: [0.3, 0.3, -0.05],
    };
    let e = localize(&w, &good, &behind).unwrap_err();
    assert!(
        matches!(e, LocalizeError::HiddenVolumeWrongSide { .. }),
        "{e}"
    );
    println!("{e}");
}

#[test]
fn public_types_are_send_and_sync() {
    fn check<T: Send + Sync>() {}
    check::<Wall>();
    check::<TagModel>();
    check::<LocalizeOptions>();
    check::<allphotons_recon::localize::Localization>();
    check::<allphotons_recon::localize::Selected<'static>>();
    check::<VoxelDictionary>();
    check::<LocalizeError>();
}

/// `localize` is `select` then `finish`: the selected model's image is the result's, before
/// its per-tag estimates are computed, and finishing gives the same result.
#[test]
fn select_then_finish_is_localize() {
    let w = wall(16);
    let opts = LocalizeOptions::new(volume());
    let mut rng = StdRng::seed_from_u64(5);
    for k in 1..=2 {
        let truth = random_scene(k, &mut rng);
        let (mean, _, _) = scene_at_budget(&w, &truth, 0.01, None, 1e6);
        let y = poisson(&mean, &mut rng);
        let whole = localize(&w, &y, &opts).unwrap();
        let selected = allphotons_recon::localize::select(&w, &y, &opts).unwrap();
        assert_eq!(selected.model_image(), whole.model_image.as_slice());
        let finished = selected.finish().unwrap();
        assert_eq!(finished, whole, "K = {k}");
        assert!(finished.tags.iter().all(|t| t.unresolved_within.is_some()));
    }
}

/// Images of 48 x 48 pixels or more run their multi-starts on the 2x2-binned image; the
/// full-resolution polish must still find the right K and land within the Fisher uncertainty.
#[test]
fn large_images_with_binned_starts_find_k_and_stay_within_fisher_sigma() {
    let w = wall(64);
    let opts = LocalizeOptions::new(volume());
    let mut rng = StdRng::seed_from_u64(21);
    for k in 1..=3 {
        for _ in 0..2 {
            let truth = random_scene(k, &mut rng);
            let (mean, _, _) = scene_at_budget(&w, &truth, 0.01, None, 1e7);
            let y = poisson(&mean, &mut rng);
            let r = localize(&w, &y, &opts).unwrap();
            assert_eq!(r.k(), k, "64x64, true K = {k}");
            for t in &truth {
                let e = r
                    .tags
                    .iter()
                    .min_by(|a, b| {
                        dist(a.position, t.position).total_cmp(&dist(b.position, t.position))
                    })
                    .unwrap();
                let s3 = (e.sigma[0].powi(2) + e.sigma[1].powi(2) + e.sigma[2].powi(2)).sqrt();
                let err = dist(e.position, t.position);
                println!("64x64 K = {k}: error {err:.2e} m, Fisher sigma {s3:.2e} m");
                assert!(err < 5.0 * s3, "error {err} vs sigma {s3}");
            }
        }
    }
}

/// The floor of the clutter scenes: 0.35 m below the wall centre, 1 m square.
fn floor_clutter() -> FloorClutter {
    FloorClutter {
        centre: [0.0, -0.35, 0.5],
        normal: [0.0, 1.0, 0.0],
        half_size: 0.5,
        albedo: 0.5,
        patches: 24,
    }
}

fn floor_plane(patches: usize) -> FloorPlane {
    let c = floor_clutter();
    FloorPlane {
        centre: c.centre,
        normal: c.normal,
        half_size: c.half_size,
        patches,
    }
}

#[test]
fn floor_term_matches_the_rendered_second_bounce_and_its_jacobian_finite_differences() {
    let w = curved_wall(7, 8);
    let tags = [
        Tag {
            position: [0.05, -0.02, 0.12],
            intensity: 2.0,
        },
        Tag {
            position: [-0.1, 0.07, 0.35],
            intensity: 0.7,
        },
    ];
    // The floor term alone (no direct light: subtract the floorless model) equals the renderer's
    // second bounce for the same floor discretisation.
    let albedo = 0.4;
    let with = TagModel::new(&w, 2, Background::None, Brightness::Free, 1)
        .unwrap()
        .with_floor(&w, &floor_plane(24))
        .unwrap();
    let without = TagModel::new(&w, 2, Background::None, Brightness::Free, 1).unwrap();
    let mut theta: Vec<f64> = tags.iter().flat_map(|t| t.position).collect();
    theta.extend(tags.iter().map(|t| t.intensity));
    let mut direct = vec![0.0; w.len()];
    without.evaluate(&theta, &mut direct);
    theta.push(albedo);
    let mut total = vec![0.0; w.len()];
    with.evaluate(&theta, &mut total);
    let mut clutter = floor_clutter();
    clutter.albedo = albedo;
    let rendered = second_bounce(&w, &tags, &clutter).unwrap();
    let scale = rendered.iter().copied().fold(0.0, f64::max);
    assert!(scale > 0.0);
    let worst = (0..w.len())
        .map(|p| (total[p] - direct[p] - rendered[p]).abs() / scale)
        .fold(0.0, f64::max);
    println!("floor term vs rendered second bounce: worst relative difference {worst:.2e}");
    assert!(worst < 1e-12, "{worst}");

    let spot = Brightness::LaserSpot {
        position: [0.1, 0.0, 0.0],
        normal: [0.0, 0.0, 1.0],
    };
    for (brightness, n_b) in [(Brightness::Free, 2), (spot, 1)] {
        let model = TagModel::new(&w, 2, Background::Linear, brightness, 2)
            .unwrap()
            .with_floor(&w, &floor_plane(6))
            .unwrap();
        let mut theta = vec![0.05, -0.02, 0.12, -0.1, 0.07, 0.35];
        theta.extend_from_slice(&[2.0, 0.7][..n_b]);
        theta.push(0.4);
        theta.extend_from_slice(&[3.0, 0.5, -0.2]);
        let np = model.n_params();
        assert_eq!(theta.len(), np);
        assert_eq!(model.floor_offset(), Some(6 + n_b));
        let n = w.len();
        let mut mu = vec![0.0; n];
        let mut jac = vec![0.0; n * np];
        model.evaluate_with_jacobian(&theta, &mut mu, &mut jac);
        let mut check = vec![0.0; n];
        model.evaluate(&theta, &mut check);
        for p in 0..n {
            assert!(
                (mu[p] - check[p]).abs() <= 1e-13 * mu[p].abs(),
                "evaluate and evaluate_with_jacobian agree"
            );
        }
        let (mut plus, mut minus) = (vec![0.0; n], vec![0.0; n]);
        let mut worst = 0.0f64;
        for a in 0..np {
            let h = if a < 6 {
                1e-6
            } else {
                1e-3 * theta[a].abs().max(1.0)
            };
            let mut t = theta.clone();
            t[a] += h;
            model.evaluate(&t, &mut plus);
            t[a] -= 2.0 * h;
            model.evaluate(&t, &mut minus);
            let scale = (0..n).map(|p| jac[a * n + p].abs()).fold(0.0, f64::max);
            assert!(scale > 0.0, "parameter {a} has an all-zero Jacobian column");
            for p in 0..n {
                let fd = (plus[p] - minus[p]) / (2.0 * h);
                worst = worst.max((fd - jac[a * n + p]).abs() / scale);
            }
        }
        println!("{brightness:?} with floor: Jacobian vs central differences, worst relative error {worst:.2e}");
        assert!(worst < 1e-6, "{worst}");
    }
}

/// The cluttered scene of the stability test at 1e7 photons: without the floor term the second
/// bounce is explained by a phantom tag next to the floor; with the floor geometry known (its
/// albedo is fitted) the criterion picks one tag plus the floor term.
///
/// The fit discretises the floor as the renderer does (24 x 24 cells). With 12 x 12 cells the
/// discretisation error next to the wall-floor edge is itself visible at this photon budget and
/// the phantom still wins, by about 0.5 in BIC: the floor must be discretised finely where it
/// comes close to the wall.
#[test]
fn floor_term_explains_second_bounce_instead_of_a_phantom_tag() {
    let w = wall(24);
    let mut rng = StdRng::seed_from_u64(99);
    let pos = [0.0, 0.05, 0.3];
    let truth = [Tag {
        position: pos,
        intensity: 1.0,
    }];
    let opts = LocalizeOptions::new(volume());
    let mut with_floor = opts.clone();
    with_floor.floor = Some(floor_plane(24));
    let mut phantom_free = 0;
    let draws = 2;
    for _ in 0..draws {
        let (mean, _, _) = scene_at_budget(&w, &truth, 0.01, Some(floor_clutter()), 1e7);
        let y = poisson(&mean, &mut rng);
        let plain = localize(&w, &y, &opts).unwrap();
        let r = localize(&w, &y, &with_floor).unwrap();
        let t = &r.tags[0];
        let s3 = (t.sigma[0].powi(2) + t.sigma[1].powi(2) + t.sigma[2].powi(2)).sqrt();
        println!(
            "clutter 1e7: without floor term K = {} ({:?}); with it K = {}, floor {:?} (albedo {:?}), tag error {:.2e} m, sigma {s3:.2e} m, issues {:?}",
            plain.k(),
            plain.tags.iter().map(|t| t.position).collect::<Vec<_>>(),
            r.k(),
            r.candidates
                .iter()
                .filter(|c| c.k == r.k() && c.background == r.background)
                .map(|c| (c.floor, c.criterion))
                .collect::<Vec<_>>(),
            r.floor_albedo,
            dist(t.position, pos),
            t.issues
        );
        for c in &r.candidates {
            println!(
                "    K={} {} floor {} crit {:.1} conv {}",
                c.k,
                c.background.name(),
                c.floor,
                c.criterion,
                c.converged
            );
        }
        assert_eq!(r.k(), 1);
        assert!(r.floor_albedo.is_some_and(|a| a > 0.0));
        assert!(dist(t.position, pos) < 5.0 * s3);
        phantom_free += usize::from(r.k() == 1);
    }
    assert_eq!(phantom_free, draws);
}

/// The resolution figure (`recon::localize::merge`) of what a fit sees of two equal tags 0.3 m
/// deep when it cannot separate them: one tag of their total intensity at their centroid, with
/// the scene's constant background of 1 % of the signal, at `photons`, split along
/// `direction`; the defaults of `localize` otherwise.
fn merged_figure(w: &Wall, photons: f64, direction: Vec3) -> f64 {
    let merged = [Tag {
        position: [0.0, 0.0, 0.3],
        intensity: 2.0,
    }];
    let (_, tags, bg) = scene_at_budget(w, &merged, 0.01, None, photons);
    unresolved_within(
        w,
        &tags,
        Background::Constant,
        &[bg],
        &LocalizeOptions::new(volume()),
        Some(direction),
    )
    .unwrap()[0]
        .expect("a tag of 1e6 photons has a figure")
}

/// Two equal tags (intensity 1 each, like the scene of the figure) around [0, 0, 0.3] m,
/// `s` apart along `direction`.
fn pair(direction: Vec3, s: f64) -> [Tag; 2] {
    let at = |f: f64| Tag {
        position: [
            f * s * direction[0],
            f * s * direction[1],
            0.3 + f * s * direction[2],
        ],
        intensity: 1.0,
    };
    [at(-0.5), at(0.5)]
}

const X: Vec3 = [1.0, 0.0, 0.0];
const Z: Vec3 = [0.0, 0.0, 1.0];

/// Issue 8 (tags), test (a): a pair half its figure apart stays one tag, and that tag reports a
/// figure above the pair's spacing.
///
/// Bound: the figure `d_f` is where the split's expected deviance gain `D` reaches the BIC
/// penalty of the extra tag, `P = 4 ln 576 = 25.4`. `D ~ d^4`, so at `d_f / 2` the expected gain
/// is `P / 16 = 1.6`; the noise adds about one unit per extra parameter (4), so K = 2 needs a
/// fluctuation of ~20 deviance units (`P(chi2_4 > 20) ~ 5e-4` per draw). Both the lateral
/// direction (x) and the line of sight (z, the direction the data constrain least) are tried.
/// The reported figure is along the weakest direction, at least the x figure (about twice the
/// spacing by construction) and about the z figure; it must exceed the spacing.
#[test]
fn a_pair_half_its_figure_apart_stays_one_tag_whose_figure_covers_it() {
    let w = wall(24);
    let photons = 1e6;
    let opts = LocalizeOptions::new(volume());
    let mut rng = StdRng::seed_from_u64(21);
    for direction in [X, Z] {
        let figure = merged_figure(&w, photons, direction);
        let s = 0.5 * figure;
        let (mean, _, _) = scene_at_budget(&w, &pair(direction, s), 0.01, None, photons);
        for _ in 0..3 {
            let y = poisson(&mean, &mut rng);
            let r = localize(&w, &y, &opts).unwrap();
            let reported = r.tags.first().and_then(|t| t.unresolved_within);
            println!(
                "pair along {direction:?} {s:.4} m apart (figure {figure:.4} m): K = {}, reported unresolved_within {reported:?} along {:?}, merge z {:?}",
                r.k(),
                r.tags.first().and_then(|t| t.unresolved_direction),
                r.tags.first().and_then(|t| t.merge_z)
            );
            assert_eq!(r.k(), 1, "a pair {s} m apart along {direction:?}");
            let reported = reported.expect("one tag at 1e6 photons has a figure");
            assert!(reported > s, "reported {reported} m vs spacing {s} m");
        }
    }
}

/// Issue 8 (tags), test (b): a pair twice its figure apart is resolved: K = 2 and each true tag
/// has its own estimate within a quarter of the spacing (the criterion of
/// `parametric_resolves_closer_tags_than_omp`).
///
/// Bound: at `2 d_f` the expected gain is `2^n P` with `n` the local exponent of `D(d)`, 4 for a
/// lateral split and 3.6 along the line of sight (from the figures at 1e6 and 4e6 photons,
/// 0.1856 and 0.1270 m: `n = ln 4 / ln(0.1856 / 0.1270)`), so at least `12 P = 300` deviance
/// units against the penalty `P = 25.4`; the statistic's noise is `sqrt(2 (4 + 2 D)) ~ 35`, so
/// K = 2 wins by about 8 standard deviations.
#[test]
fn a_pair_twice_its_figure_apart_is_resolved() {
    let w = wall(24);
    let photons = 1e6;
    let opts = LocalizeOptions::new(volume());
    let mut rng = StdRng::seed_from_u64(22);
    for direction in [X, Z] {
        let figure = merged_figure(&w, photons, direction);
        let s = 2.0 * figure;
        let truth = pair(direction, s);
        let tp: Vec<Vec3> = truth.iter().map(|t| t.position).collect();
        let (mean, _, _) = scene_at_budget(&w, &truth, 0.01, None, photons);
        for _ in 0..3 {
            let y = poisson(&mean, &mut rng);
            let r = localize(&w, &y, &opts).unwrap();
            let est: Vec<Vec3> = r.tags.iter().map(|t| t.position).collect();
            let err = match_error(&est, &tp);
            println!(
                "pair along {direction:?} {s:.4} m apart (figure {figure:.4} m): K = {}, {est:?}, worst error {err:.4} m",
                r.k()
            );
            assert_eq!(r.k(), 2, "a pair {s} m apart along {direction:?}");
            assert!(err < s / 4.0, "error {err} m at spacing {s} m");
        }
    }
}

/// Issue 8 (tags), test (c): quadrupling the photons shrinks the figure by `4^(1/4)`.
///
/// Bound: at a fixed image shape `D` is proportional to the photon count, and the penalty is
/// fixed, so `D(d) = c d^4` would give a ratio of exactly `4^(1/4) = 1.414`. The split is even
/// in `d`, so the first correction is the `d^6` term: `D = c d^4 (1 + b d^2)`, and with
/// `d_2^2 = d_1^2 / 2` the ratio becomes `4^(1/4) (1 - b d_1^2 / 8)`. For the kernel's on-axis
/// profile `(1 + x^2/h^2)^(-3/2)` the even expansion gives `b h^2 = 2 (45/384)/(3/8) = 0.625`;
/// allowing `|b| h^2 <= 2` for the projection and the off-axis pixels, the ratio is within
/// `(d_1/h)^2 / 4` of `4^(1/4)`, plus twice the root search's relative precision (1e-3). The
/// lateral split (x) is in the `d^4` regime (`d/h = 0.2`); along the line of sight (z) the
/// figure is 0.6 of the depth and the correction is larger, but still within its bound. A law
/// of `d^2` or `d^8` would give 2 or 1.19.
#[test]
fn the_figure_shrinks_as_the_fourth_root_of_the_photons() {
    let w = wall(24);
    let depth = 0.3;
    for direction in [X, Z] {
        let d1 = merged_figure(&w, 1e6, direction);
        let d2 = merged_figure(&w, 4e6, direction);
        let ratio = d1 / d2;
        let law = 4f64.powf(0.25);
        let tol = (d1 / depth).powi(2) / 4.0 + 2e-3;
        println!(
            "figure along {direction:?}: {d1:.5} m at 1e6 photons, {d2:.5} m at 4e6: ratio {ratio:.4} (d^4 law {law:.4}, tolerance {:.2} %)",
            tol * 100.0
        );
        assert!(
            (ratio / law - 1.0).abs() <= tol,
            "ratio {ratio} vs {law} +- {tol}"
        );
    }
}

/// Issue 8 (tags): the `possibly_merged` flag. With K capped at one tag, a lateral pair twice
/// its figure apart is flagged in every draw; single tags are not flagged.
///
/// Bounds: the merge statistic is a standard normal for a single tag (module docs of
/// `recon::localize::merge`), so with the family-wise false-alarm rate of [`Z_MERGED`]
/// (1.35e-3 per tag) 20 single tags give 0.03 false alarms on average. For the pair the
/// matched filter's mean is `(s / d_u)^2 sqrt(P)` with `d_u` the leading-order figure of the
/// check's template (projected off the richest background, quadratic, which absorbs part of a
/// lateral split): measured 8-9 at `s = 2 d_f`, against the threshold 3.64.
#[test]
fn possibly_merged_flags_a_capped_pair_and_no_single_tag() {
    let w = wall(24);
    let photons = 1e6;
    let mut rng = StdRng::seed_from_u64(23);
    let mut capped = LocalizeOptions::new(volume());
    capped.max_tags = 1;
    let s = 2.0 * merged_figure(&w, photons, X);
    let (mean, _, _) = scene_at_budget(&w, &pair(X, s), 0.01, None, photons);
    for _ in 0..3 {
        let y = poisson(&mean, &mut rng);
        let t = localize(&w, &y, &capped).unwrap().tags[0].clone();
        println!(
            "pair {s:.4} m apart, K <= 1: merge z {:?}, issues {:?}",
            t.merge_z, t.issues
        );
        assert!(t.merge_z.is_some_and(|z| z > Z_MERGED));
        assert!(t.issues.contains(&ConfidenceIssue::PossiblyMerged));
        assert!(t.low_confidence);
    }
    let single = [Tag {
        position: [0.05, -0.03, 0.3],
        intensity: 1.0,
    }];
    let (mean, _, _) = scene_at_budget(&w, &single, 0.01, None, photons);
    let opts = LocalizeOptions::new(volume());
    let mut largest = f64::NEG_INFINITY;
    for _ in 0..20 {
        let y = poisson(&mean, &mut rng);
        let r = localize(&w, &y, &opts).unwrap();
        assert_eq!(r.k(), 1);
        let t = &r.tags[0];
        largest = largest.max(t.merge_z.unwrap_or(f64::NEG_INFINITY));
        assert!(
            !t.issues.contains(&ConfidenceIssue::PossiblyMerged),
            "single tag flagged: z {:?}",
            t.merge_z
        );
    }
    println!("single tag, 20 draws: largest merge z {largest:.2}");
}

/// Early stopping: the forward pass stops at the first K that does not improve the criterion,
/// so a K-free fit of a one-tag scene (max_tags 5) tries K = 1 and 2 only: at most 16
/// Levenberg-Marquardt runs where all five K took 44, with K still right. (That every K of
/// 1..5 is still found is `model_order_is_chosen_correctly_in_95_percent_of_scenes`.)
#[test]
fn a_k_free_fit_of_one_tag_stops_after_the_first_k_that_does_not_help() {
    let w = wall(32);
    let mut rng = StdRng::seed_from_u64(5);
    let opts = LocalizeOptions::new(volume());
    for _ in 0..10 {
        let truth = random_scene(1, &mut rng);
        let (mean, _, _) = scene_at_budget(&w, &truth, 0.01, None, 1e6);
        let y = poisson(&mean, &mut rng);
        let r = localize(&w, &y, &opts).unwrap();
        assert_eq!(r.k(), 1);
        assert!(r.fits <= 16, "{} fits", r.fits);
        assert!(r.candidates.iter().all(|c| c.k <= 2), "{:?}", r.candidates);
    }
}

/// The room of the reflector tests: the floor of the clutter scenes and a side wall 0.35 m to
/// the left of the wall centre (normal +x), both 1 m square, albedo 0.5, 16 x 16 cells (the
/// fits discretise them as the renderer does, see `floor_term_explains_second_bounce_...`).
fn room() -> Vec<ReflectorClutter> {
    let mut floor = ReflectorClutter::from(floor_clutter());
    floor.reflector.patches = [16, 16];
    let side = ReflectorClutter {
        reflector: Reflector {
            name: "left wall".into(),
            centre: [-0.35, 0.0, 0.5],
            normal: [1.0, 0.0, 0.0],
            half_size: [0.5, 0.5],
            patches: [16, 16],
        },
        albedo: 0.5,
    };
    vec![floor, side]
}

/// A room whose floor and left wall (0.35 m from the wall's centre: 0.069 m beyond its outermost
/// pixel centres) extend 2 m deep and 1 m to each side, beyond where the tags' light reaches, as
/// a room's do.
fn big_room() -> Vec<ReflectorClutter> {
    // 5 cm cells, rendered at their centres.
    let patches = 40;
    let floor = ReflectorClutter {
        reflector: Reflector {
            name: "floor".into(),
            centre: [0.0, -0.35, 1.0],
            normal: [0.0, 1.0, 0.0],
            half_size: [1.0, 1.0],
            patches: [patches, patches],
        },
        albedo: 0.5,
    };
    let side = ReflectorClutter {
        reflector: Reflector {
            name: "left wall".into(),
            centre: [-0.35, 0.0, 1.0],
            normal: [1.0, 0.0, 0.0],
            half_size: [1.0, 1.0],
            patches: [patches, patches],
        },
        albedo: 0.5,
    };
    vec![floor, side]
}

/// Mean image of `tags` with second bounces off `reflectors` plus a constant background of
/// `bg_fraction` of the mean signal, at `photons`; returns the image, the tags at that scale and
/// the background.
fn room_at_budget(
    w: &Wall,
    tags: &[Tag],
    reflectors: &[ReflectorClutter],
    bg_fraction: f64,
    photons: f64,
) -> (Vec<f64>, Vec<Tag>, f64) {
    let signal = render(
        w,
        &Scene {
            tags: tags.to_vec(),
            background: Background::None,
            background_coefficients: vec![],
            clutter: None,
            reflectors: reflectors.to_vec(),
            subpixel: 2,
        },
    )
    .unwrap();
    let mean_signal = signal.iter().sum::<f64>() / signal.len() as f64;
    let bg = bg_fraction * mean_signal;
    let mut img: Vec<f64> = signal.iter().map(|s| s + bg).collect();
    let f = scale_to_photons(&mut img, photons).unwrap();
    let tags = tags
        .iter()
        .map(|t| Tag {
            position: t.position,
            intensity: t.intensity * f,
        })
        .collect();
    (img, tags, bg * f)
}

/// Two reflectors in one model: the model less its reflector-free self is the sum of the
/// renderer's second bounces of each (same discretisation), and the Jacobian (both albedo
/// columns included) matches central differences.
#[test]
fn reflector_terms_match_the_rendered_bounces_and_their_jacobian() {
    let w = curved_wall(7, 8);
    let tags = [
        Tag {
            position: [0.05, -0.02, 0.12],
            intensity: 2.0,
        },
        Tag {
            position: [-0.1, 0.07, 0.35],
            intensity: 0.7,
        },
    ];
    let mut room = room();
    room[1].albedo = 0.3;
    room[1].reflector.half_size = [0.5, 0.3];
    room[1].reflector.patches = [20, 12];
    let geometry: Vec<Reflector> = room.iter().map(|r| r.reflector.clone()).collect();
    let with = TagModel::new(&w, 2, Background::None, Brightness::Free, 1)
        .unwrap()
        .with_reflectors(&w, &geometry)
        .unwrap();
    assert_eq!(with.n_reflectors(), 2);
    let without = TagModel::new(&w, 2, Background::None, Brightness::Free, 1).unwrap();
    let mut theta: Vec<f64> = tags.iter().flat_map(|t| t.position).collect();
    theta.extend(tags.iter().map(|t| t.intensity));
    let mut direct = vec![0.0; w.len()];
    without.evaluate(&theta, &mut direct);
    theta.extend(room.iter().map(|r| r.albedo));
    let mut total = vec![0.0; w.len()];
    with.evaluate(&theta, &mut total);
    let rendered: Vec<Vec<f64>> = room
        .iter()
        .map(|r| reflector_bounce(&w, &tags, r).unwrap())
        .collect();
    let scale = rendered[1].iter().copied().fold(0.0, f64::max);
    assert!(scale > 0.0);
    let worst = (0..w.len())
        .map(|p| (total[p] - direct[p] - rendered[0][p] - rendered[1][p]).abs() / scale)
        .fold(0.0, f64::max);
    println!("two reflector terms vs rendered bounces: worst relative difference {worst:.2e}");
    assert!(worst < 1e-12, "{worst}");

    let model = TagModel::new(&w, 2, Background::Linear, Brightness::Free, 2)
        .unwrap()
        .with_reflectors(&w, &geometry)
        .unwrap();
    let mut theta = vec![0.05, -0.02, 0.12, -0.1, 0.07, 0.35, 2.0, 0.7, 0.4, 0.3];
    theta.extend_from_slice(&[3.0, 0.5, -0.2]);
    let np = model.n_params();
    assert_eq!(theta.len(), np);
    assert_eq!(model.floor_offset(), Some(8));
    assert_eq!(model.background_offset(), 10);
    let n = w.len();
    let mut mu = vec![0.0; n];
    let mut jac = vec![0.0; n * np];
    model.evaluate_with_jacobian(&theta, &mut mu, &mut jac);
    let (mut plus, mut minus) = (vec![0.0; n], vec![0.0; n]);
    let mut worst = 0.0f64;
    for a in 0..np {
        let h = if a < 6 {
            1e-6
        } else {
            1e-3 * theta[a].abs().max(1.0)
        };
        let mut t = theta.clone();
        t[a] += h;
        model.evaluate(&t, &mut plus);
        t[a] -= 2.0 * h;
        model.evaluate(&t, &mut minus);
        let scale = (0..n).map(|p| jac[a * n + p].abs()).fold(0.0, f64::max);
        assert!(scale > 0.0, "parameter {a} has an all-zero Jacobian column");
        for p in 0..n {
            let fd = (plus[p] - minus[p]) / (2.0 * h);
            worst = worst.max((fd - jac[a * n + p]).abs() / scale);
        }
    }
    println!("two reflectors: Jacobian vs central differences, worst relative error {worst:.2e}");
    assert!(worst < 1e-6, "{worst}");
}

/// Issue 17: a room with a floor and a side wall, both described as reflectors (their albedos
/// fitted). At 1e6 photons, for 1 and 2 tags, K is right in at least 80 % of draws and the
/// position errors stay within 1.5 sqrt(CRB).
///
/// Bound: the Cramer-Rao bound of the model the fit uses (the tags, both albedos and the
/// constant background free; `cramer_rao_with_reflectors`). The error statistic is the RMS over
/// draws and tags of `|error| / sqrt(CRB)` (the 3-D bound of that tag in that scene), which is 1
/// for an efficient estimator; with 3 degrees of freedom per tag and 12 or more tags its
/// sampling spread is about `sqrt(2/30)/2 = 13 %`, so 1.5 leaves about four standard
/// deviations. On 16 x 16 pixels (the reflector terms cost `P x Q` per tag and evaluation).
#[test]
fn floor_and_side_wall_reflectors_keep_k_and_the_crb() {
    let w = wall(16);
    let room = room();
    let mut opts = LocalizeOptions::new(volume());
    opts.reflectors = room.iter().map(|r| r.reflector.clone()).collect();
    let mut rng = StdRng::seed_from_u64(17);
    let draws = 10;
    for k in [1, 2] {
        let (mut right, mut sq, mut n_tags) = (0, 0.0, 0);
        let t0 = std::time::Instant::now();
        for _ in 0..draws {
            let truth = random_scene(k, &mut rng);
            let (mean, tags, bg) = room_at_budget(&w, &truth, &room, 0.01, 1e6);
            let crb = cramer_rao_with_reflectors(&w, &tags, Background::Constant, &[bg], &room, 2)
                .unwrap();
            let y = poisson(&mean, &mut rng);
            let r = localize(&w, &y, &opts).unwrap();
            let albedos: Vec<Option<f64>> = r.reflector_albedos.iter().map(|a| a.albedo).collect();
            if r.k() != k {
                println!(
                    "K = {k}: chose {} ({:?}), albedos {albedos:?}",
                    r.k(),
                    r.tags.iter().map(|t| t.position).collect::<Vec<_>>()
                );
                continue;
            }
            right += 1;
            for (t, b) in truth.iter().zip(&crb.rms_3d) {
                let e = r
                    .tags
                    .iter()
                    .map(|est| dist(est.position, t.position))
                    .fold(f64::INFINITY, f64::min);
                sq += (e / b).powi(2);
                n_tags += 1;
            }
        }
        let ratio = (sq / n_tags.max(1) as f64).sqrt();
        println!(
            "floor + side wall, {k} tag(s) at 1e6 photons: K right in {right}/{draws}, RMS error / sqrt(CRB) {ratio:.3} over {n_tags} tags, {:.0} ms per fit",
            t0.elapsed().as_secs_f64() * 1e3 / draws as f64
        );
        assert!(5 * right >= 4 * draws, "K right in {right}/{draws}");
        assert!(ratio <= 1.5, "RMS error / sqrt(CRB) = {ratio}");
    }
}

/// The planes a fit learned, for the studies' printouts.
fn learned_planes(r: &allphotons_recon::localize::Localization) -> Vec<String> {
    r.learned_reflectors
        .iter()
        .map(|l| {
            format!(
                "{} {:.3} m albedo {:.3}",
                l.side.name(),
                l.offset_m,
                l.albedo
            )
        })
        .collect()
}

/// The undescribed-room study: `draws` scenes of `k` random tags in a room whose floor and
/// left wall the options do not describe, localized with the room search on. Returns how many
/// chose K right and the RMS over those tags of `|error| / sqrt(CRB)`, the bound of the problem
/// as posed: tags, the room's albedos and offsets all unknown
/// (`cramer_rao_with_unknown_reflectors`; the bound with the room known is printed beside it).
fn undescribed_room_study(k: usize, draws: usize, seed: u64) -> (usize, f64) {
    undescribed_room_study_with(
        k,
        draws,
        seed,
        &LocalizeOptions {
            learned_reflectors: 2,
            ..LocalizeOptions::new(volume())
        },
    )
}

/// [`undescribed_room_study`] with the options `opts`.
fn undescribed_room_study_with(
    k: usize,
    draws: usize,
    seed: u64,
    opts: &LocalizeOptions,
) -> (usize, f64) {
    let w = wall(16);
    let room = big_room();
    let mut rng = StdRng::seed_from_u64(seed);
    let (mut right, mut sq, mut n_tags) = (0, 0.0, 0);
    let t0 = std::time::Instant::now();
    let mut localizing = std::time::Duration::ZERO;
    for _ in 0..draws {
        let truth = random_scene(k, &mut rng);
        let (mean, tags, bg) = room_at_budget(&w, &truth, &room, 0.01, 1e6);
        let crb =
            cramer_rao_with_unknown_reflectors(&w, &tags, Background::Constant, &[bg], &room, 2)
                .unwrap();
        let known =
            cramer_rao_with_reflectors(&w, &tags, Background::Constant, &[bg], &room, 2).unwrap();
        let y = poisson(&mean, &mut rng);
        let t = std::time::Instant::now();
        let r = localize(&w, &y, opts).unwrap();
        localizing += t.elapsed();
        let rooms = learned_planes(&r);
        let gate = r
            .room_gate
            .as_ref()
            .map(|g| (g.statistic, g.added, g.fired));
        if r.k() != k {
            println!(
                "K = {k}: chose {}, learned {rooms:?}, gate {gate:.1?}",
                r.k()
            );
            continue;
        }
        right += 1;
        let mut ratios = Vec::new();
        for (t, b) in truth.iter().zip(&crb.rms_3d) {
            let e = r
                .tags
                .iter()
                .map(|est| dist(est.position, t.position))
                .fold(f64::INFINITY, f64::min);
            ratios.push(e / b);
            sq += (e / b).powi(2);
            n_tags += 1;
        }
        println!(
            "K = {k}: right, error / sqrt(CRB) {ratios:.2?} (sqrt(CRB) {:.2?} mm; {:.2?} mm with the room known), learned {rooms:?}, gate {gate:.1?}",
            crb.rms_3d.iter().map(|b| b * 1e3).collect::<Vec<_>>(),
            known.rms_3d.iter().map(|b| b * 1e3).collect::<Vec<_>>()
        );
    }
    let ratio = (sq / n_tags.max(1) as f64).sqrt();
    println!(
        "undescribed floor + side wall, {k} tag(s) at 1e6 photons: K right in {right}/{draws}, RMS error / sqrt(CRB) {ratio:.3} over {n_tags} tags, {:.0} ms per scene ({:.0} ms of it in `localize`; the rest renders the scene and its bounds)",
        t0.elapsed().as_secs_f64() * 1e3 / draws as f64,
        localizing.as_secs_f64() * 1e3 / draws as f64
    );
    (right, ratio)
}

/// Issue 17, the room search's mechanism (`recon::localize::room`): a floor nobody described
/// (0.069 m beyond the edge pixels' centres, 2 m deep, albedo 0.5) under one tag at 1e6
/// photons. Without the search the floor's light is taken for more tags; with it
/// (`learned_reflectors = 1`) the floor is learned on the right edge, its offset within 3 of its
/// Cramer-Rao standard deviations, and
/// K is 1 with the error within 2 sqrt(CRB) of the problem as posed (the floor's albedo and
/// offset unknown: `cramer_rao_with_unknown_reflectors`). And on the same tag without a room
/// the search learns nothing (the criterion's penalty, an albedo and an offset per plane).
#[test]
fn a_floor_nobody_described_is_learned_and_a_bare_room_learns_none() {
    let w = wall(16);
    let floor: Vec<ReflectorClutter> = big_room().into_iter().take(1).collect();
    let truth = vec![Tag {
        position: [0.05, -0.02, 0.3],
        intensity: 0.09,
    }];
    let (mean, tags, bg) = room_at_budget(&w, &truth, &floor, 0.01, 1e6);
    let mut rng = StdRng::seed_from_u64(2017);
    let y = poisson(&mean, &mut rng);
    let plain = localize(&w, &y, &LocalizeOptions::new(volume())).unwrap();
    let opts = LocalizeOptions {
        learned_reflectors: 1,
        ..LocalizeOptions::new(volume())
    };
    let r = localize(&w, &y, &opts).unwrap();
    let crb = cramer_rao_with_unknown_reflectors(&w, &tags, Background::Constant, &[bg], &floor, 2)
        .unwrap();
    // Not knowing where the floor is can only lose information.
    let known =
        cramer_rao_with_reflectors(&w, &tags, Background::Constant, &[bg], &floor, 2).unwrap();
    assert!(
        crb.rms_3d[0] >= known.rms_3d[0],
        "{:?} {:?}",
        crb.rms_3d,
        known.rms_3d
    );
    let e = dist(r.tags[0].position, truth[0].position);
    println!(
        "floor only: without the search K = {}; with it K = {}, learned {:?}, error {:.2} mm = {:.2} sqrt(CRB)",
        plain.k(),
        r.k(),
        r.learned_reflectors.iter().map(|l| (l.side, l.offset_m, l.albedo)).collect::<Vec<_>>(),
        e * 1e3,
        e / crb.rms_3d[0]
    );
    assert!(
        plain.k() > 1,
        "without the room search the floor reads as tags"
    );
    assert_eq!(r.k(), 1);
    assert_eq!(r.learned_reflectors.len(), 1);
    let l = &r.learned_reflectors[0];
    assert_eq!(l.side, RoomSide::Floor);
    // The offset within 3 standard deviations of its bound (the last parameter of the bound's
    // covariance).
    let np = (crb.covariance.len() as f64).sqrt().round() as usize;
    let sigma_offset = crb.covariance[np * np - 1].sqrt();
    assert!(
        (l.offset_m - 0.06875).abs() < 3.0 * sigma_offset,
        "offset {} against 0.069 +- {sigma_offset}",
        l.offset_m
    );
    assert!(
        e <= 2.0 * crb.rms_3d[0],
        "error {e} against sqrt(CRB) {}",
        crb.rms_3d[0]
    );
    // No room: the same tag, no floor.
    let (mean, _, _) = room_at_budget(&w, &truth, &[], 0.01, 1e6);
    let y = poisson(&mean, &mut rng);
    let bare = localize(&w, &y, &opts).unwrap();
    assert_eq!(bare.k(), 1);
    assert!(
        bare.learned_reflectors.is_empty(),
        "{:?}",
        bare.learned_reflectors
    );
}

/// The issue's undescribed-room study: a floor and a left wall nobody described, 10 scenes each
/// of 1 and 2 tags at 1e6 photons, the room search on (`learned_reflectors = 2`); the issue's
/// bound is K right in 80 % and errors within 2 sqrt(CRB) (the bound of the problem as posed).
/// About 15-20 s on 2 loaded cores (it also renders each scene and computes its bounds), so not
/// in the suite: `cargo test -p allphotons-recon --release --test localize -- --ignored --nocapture`.
/// Measured: 1 tag K right 9/10, RMS error 1.80 sqrt(CRB); 2 tags K right 10/10, 1.49
/// sqrt(CRB) (both bounds met), 0.53 and 0.73 s of `localize` per scene at load 4-4.4, 0.85-1.16
/// s at load 5.5 (2.1-2.4 s before the transfer rows and the warm line search, same
/// conditions). The one miss chooses a second, phantom tag.
#[test]
#[ignore = "the undescribed-room study (20 localizations with the room search, ~20 s): run with --ignored"]
fn undescribed_room_study_of_one_and_two_tags() {
    let (one, r1) = undescribed_room_study(1, 10, 1718);
    let (two, r2) = undescribed_room_study(2, 10, 1719);
    assert!(one >= 8 && r1 <= 2.0, "1 tag: K right {one}/10, {r1}");
    assert!(two >= 8 && r2 <= 2.0, "2 tags: K right {two}/10, {r2}");
}

/// The undescribed-room study with the command line's default for a scene.toml that describes
/// no reflector: the room gate on (`room_gate`), the search run only where it fires. Measured:
/// the gate fired in 9/10 one-tag and 7/10 two-tag scenes; K right 8/10, RMS error 1.89
/// sqrt(CRB); 10/10, 1.31 (both bounds met; the one-tag scenes are at the K bound). Of the two
/// one-tag misses, one is a phantom the gate missed (its `statistic` -82 against -60), one a
/// phantom the search it started did not remove.
#[test]
#[ignore = "the undescribed-room study with the room gate (~20 s): run with --ignored"]
fn undescribed_room_study_with_the_room_gate() {
    let opts = LocalizeOptions {
        room_gate: true,
        ..LocalizeOptions::new(volume())
    };
    let (one, r1) = undescribed_room_study_with(1, 10, 1718, &opts);
    let (two, r2) = undescribed_room_study_with(2, 10, 1719, &opts);
    assert!(one >= 8 && r1 <= 2.0, "1 tag: K right {one}/10, {r1}");
    assert!(two >= 8 && r2 <= 2.0, "2 tags: K right {two}/10, {r2}");
}

/// Issue 17, the spacing study: pairs of equal tags 0.3 m deep along the wall (x) and along the
/// line of sight (z), at 0.5 to 2 times the pair's figure (`merged_figure`: the pair merged at
/// its centroid), three seeded draws each at 1e6 photons with K free. A draw is consistent when
/// the reported figure (`unresolved_within`) is above the spacing of a pair the fit merged
/// (K = 1) and, for a pair it resolved (K = 2), below the spacing it reports for them:
/// required in at least 90 % of draws. (A resolved pair is judged by the fitted spacing, the
/// one the result shows next to the figure: near the threshold the fit that splits a pair often
/// places the tags further apart than they are. How often the figure is also below the true
/// spacing is printed.)
///
/// Bound: the figure is where the expected deviance gain of telling the pair apart, `D(d)`,
/// reaches the BIC penalty `P = 4 ln 576 = 25.4`, with `D ~ d^4` (3.6 along z; the tests
/// above). For a resolved pair it is computed from the K = 2 fit (the pair merged at its
/// centroid, every other parameter of the model free), for a merged one from the K = 1 fit (its
/// weakest split direction, at least the pair's). At 0.5-0.8 of the figure the expected gain is
/// 0.06-0.41 P, so selecting K = 2 needs a fluctuation of 15-24 deviance units (2-4 standard
/// deviations of the statistic); at 1.25-2 times it the gain is 2.4-16 P (K = 2 by 3-8
/// standard deviations). Known miss: a line-of-sight pair at 0.8 of its figure is merged but
/// the K = 1 fit sits about 0.05 m nearer the wall than the pair's centroid (the near tag's
/// spot dominates), and the figure there is 0.128 m against a spacing of 0.148 m: 3 of the 42
/// draws; one more is a line-of-sight pair at 0.7 of its figure split by the noise (figure 0.147
/// m, fitted spacing 0.145 m). 38 of 42 are consistent, at the bound.
#[test]
fn the_figure_is_above_merged_and_below_resolved_spacings() {
    let w = wall(24);
    let photons = 1e6;
    let opts = LocalizeOptions::new(volume());
    let mut rng = StdRng::seed_from_u64(1717);
    let (mut consistent, mut draws, mut below_true) = (0, 0, 0);
    let mut resolved = 0;
    let t0 = std::time::Instant::now();
    for direction in [X, Z] {
        let figure = merged_figure(&w, photons, direction);
        for factor in [0.5, 0.6, 0.7, 0.8, 1.25, 1.5, 2.0] {
            let s = factor * figure;
            let (mean, _, _) = scene_at_budget(&w, &pair(direction, s), 0.01, None, photons);
            for _ in 0..3 {
                let y = poisson(&mean, &mut rng);
                let r = localize(&w, &y, &opts).unwrap();
                let reported: Vec<Option<f64>> =
                    r.tags.iter().map(|t| t.unresolved_within).collect();
                let fitted = (r.k() == 2).then(|| dist(r.tags[0].position, r.tags[1].position));
                let ok = match (r.k(), fitted) {
                    (1, _) => reported[0].is_none_or(|f| f > s),
                    (2, Some(fitted)) => {
                        resolved += 1;
                        below_true +=
                            usize::from(reported.iter().all(|f| f.is_some_and(|f| f < s)));
                        reported.iter().all(|f| f.is_some_and(|f| f < fitted))
                    }
                    _ => false,
                };
                println!(
                    "pair along {direction:?} {s:.4} m apart ({factor} x figure {figure:.4} m): K = {}, fitted spacing {fitted:.4?}, figures {reported:.4?}: {}",
                    r.k(),
                    if ok { "consistent" } else { "INCONSISTENT" }
                );
                consistent += usize::from(ok);
                draws += 1;
            }
        }
    }
    println!(
        "spacing study: figure consistent with the fit's K in {consistent}/{draws} draws; for {resolved} resolved pairs also below the true spacing in {below_true} ({:.1} s)",
        t0.elapsed().as_secs_f64()
    );
    assert!(10 * consistent >= 9 * draws, "{consistent}/{draws}");
}

/// Issue 17: K selection's false-alarm rate, calibrated by simulation: on null scenes of K = 1
/// and K = 2 random tags (24 x 24 pixels, 1e6 photons, 1 % background, K free up to 5), how
/// often K + 1 or more tags are chosen. Measured: 0 of 200 fits for each K (so below 1.5 % per
/// fit at 95 % confidence; the statement in the `order` module docs and README); this test runs
/// 100 per K.
///
/// Bound: BIC adds a tag when the deviance drops by more than its penalty `4 ln 576 = 25.4`.
/// Under the null the drop of the best extra tag is the largest of chi-square(4) statistics over
/// the positions the extra tag can take, `P(chi2_4 > 25.4) = 4.2e-5` each; they are correlated
/// over a spot width (about 1.5 times the depth, most of the 0.6 m wall), so there are at most
/// some 50 independent positions and the rate is about 2e-3 per fit: 0.2 expected in 100
/// fits, and 3 or more has probability 1e-3.
#[test]
fn k_selection_false_alarms_on_null_scenes_are_rare() {
    let w = wall(24);
    let opts = LocalizeOptions {
        resolution: false,
        ..LocalizeOptions::new(volume())
    };
    let draws = 100;
    let mut rng = StdRng::seed_from_u64(4242);
    for k in [1, 2] {
        let (mut over, mut under) = (0, 0);
        for _ in 0..draws {
            let truth = random_scene(k, &mut rng);
            let (mean, _, _) = scene_at_budget(&w, &truth, 0.01, None, 1e6);
            let y = poisson(&mean, &mut rng);
            let r = localize(&w, &y, &opts).unwrap();
            over += usize::from(r.k() > k);
            under += usize::from(r.k() < k);
        }
        println!(
            "null scenes of {k} tag(s): K + 1 or more chosen in {over}/{draws} fits (fewer in {under})"
        );
        assert!(over <= 2, "{over}/{draws} false alarms");
    }
}

/// The room search's false alarms: 20 scenes of one random tag in a bare room (no reflector
/// rendered, a 1 % floor of light), 1e6 photons, the search on (`learned_reflectors = 2`): how
/// often it learns a plane that is not there or miscounts the tags. Measured 0 of 20 (below
/// 14 % per image at 95 % confidence); the bound allows one.
#[test]
fn room_search_false_alarms_in_bare_rooms() {
    let w = wall(16);
    let opts = LocalizeOptions {
        learned_reflectors: 2,
        ..LocalizeOptions::new(volume())
    };
    let mut rng = StdRng::seed_from_u64(4242);
    let draws = 20;
    let mut alarms = 0;
    for _ in 0..draws {
        let truth = random_scene(1, &mut rng);
        let (mean, _, _) = room_at_budget(&w, &truth, &[], 0.01, 1e6);
        let y = poisson(&mean, &mut rng);
        let r = localize(&w, &y, &opts).unwrap();
        let learned = learned_planes(&r);
        println!("K = {}, learned {learned:?}", r.k());
        if !learned.is_empty() || r.k() != 1 {
            alarms += 1;
        }
    }
    println!("bare rooms: {alarms}/{draws} learned a plane or chose K != 1");
    assert!(alarms <= 1, "{alarms}/{draws}");
}

/// The room gate's statistic on `draws` scenes of `k` random tags, `pixels` a side, 1e6
/// photons, with `reflectors` rendered (none: a clear scene), localized with the default options
/// and the gate on (`room_gate`). Returns per scene the gate's `statistic`, its `added`, whether
/// it fired and the localization's K.
fn gate_statistics(
    pixels: usize,
    k: usize,
    reflectors: &[ReflectorClutter],
    draws: usize,
    seed: u64,
) -> Vec<(Option<f64>, Option<f64>, bool, usize)> {
    let w = wall(pixels);
    let opts = LocalizeOptions {
        room_gate: true,
        resolution: false,
        ..LocalizeOptions::new(volume())
    };
    let mut rng = StdRng::seed_from_u64(seed);
    (0..draws)
        .map(|_| {
            let truth = random_scene(k, &mut rng);
            let (mean, _, _) = room_at_budget(&w, &truth, reflectors, 0.01, 1e6);
            let y = poisson(&mean, &mut rng);
            let r = localize(&w, &y, &opts).unwrap();
            let g = r.room_gate.clone().expect("the gate runs when asked for");
            (g.statistic, g.added, g.fired, r.k())
        })
        .collect()
}

/// The room gate's calibration printout: its statistics on clear scenes of 1 and 2 tags
/// (16 x 16 and 64 x 64 pixels) and on the undescribed room (`big_room`), at 1e6 photons. Not
/// in the suite (it prints, the bounds are held by the tests below):
/// `cargo test -p allphotons-recon --release --test localize room_gate_statistics -- --ignored --nocapture`.
/// Measured (the seeds below): `added` at most 10.1 (1 tag, 16 px), 11.9 (2 tags, 16 px), 5.0
/// (1 tag, 64 px); replacing a tag of a clear two-tag scene cost 76.5 or more except where the
/// plain fit chose a phantom third tag (23.1); in the rooms, 10-50 where the plain fit had a
/// phantom.
#[test]
#[ignore = "the room gate's calibration printout (~15 s): run with --ignored"]
fn room_gate_statistics_on_clear_scenes_and_rooms() {
    for (pixels, k, room, draws) in [
        (16, 1, false, 100),
        (16, 2, false, 100),
        (64, 1, false, 30),
        (16, 1, true, 10),
        (16, 2, true, 10),
    ] {
        let reflectors = if room { big_room() } else { Vec::new() };
        let all = gate_statistics(pixels, k, &reflectors, draws, 1718 + k as u64);
        let mut added: Vec<f64> = all.iter().filter_map(|g| g.1).collect();
        added.sort_by(f64::total_cmp);
        let mut replaced: Vec<f64> = all.iter().filter_map(|g| g.0).collect();
        replaced.sort_by(f64::total_cmp);
        let fired = all.iter().filter(|g| g.2).count();
        println!(
            "{pixels} px, {k} tag(s), room {room}: fired {fired}/{draws}; largest added {:.1?}; largest replaced {:.1?}",
            &added[added.len().saturating_sub(5)..],
            &replaced[replaced.len().saturating_sub(5)..]
        );
    }
}

/// Issue 17, the room gate's false alarms: on clear scenes (no reflector rendered, 1 % floor of
/// light) of 1 and 2 random tags, 16 x 16 pixels, 1e6 photons, 100 each, how often it fires
/// (the full room search then runs, at 20-30 plain fits' cost). The stated rate is 2 % per
/// scene (module `order`, "The room gate"); the bound allows 5 of 100 (`P(X >= 6) = 1.6 %` at
/// 2 %). Measured: 0/100 for one tag, 1/100 for two (a plain fit that chose a phantom third
/// tag).
#[test]
fn the_room_gate_rarely_fires_on_clear_scenes() {
    for k in [1, 2] {
        let gates = gate_statistics(16, k, &[], 100, 1718 + k as u64);
        let fired = gates.iter().filter(|g| g.2).count();
        println!("clear scenes of {k} tag(s): the room gate fired in {fired}/100");
        assert!(fired <= 5, "{fired}/100");
    }
}

/// The room gate on the floor nobody described (the scene of
/// `a_floor_nobody_described_is_learned_and_a_bare_room_learns_none`): it fires, the search it
/// starts learns the floor and K is 1, with the error within 2 sqrt(CRB) of the problem as posed.
#[test]
fn the_room_gate_fires_on_a_floor_nobody_described() {
    let w = wall(16);
    let floor: Vec<ReflectorClutter> = big_room().into_iter().take(1).collect();
    let truth = vec![Tag {
        position: [0.05, -0.02, 0.3],
        intensity: 0.09,
    }];
    let (mean, tags, bg) = room_at_budget(&w, &truth, &floor, 0.01, 1e6);
    let mut rng = StdRng::seed_from_u64(2017);
    let y = poisson(&mean, &mut rng);
    let opts = LocalizeOptions {
        room_gate: true,
        ..LocalizeOptions::new(volume())
    };
    let r = localize(&w, &y, &opts).unwrap();
    let gate = r.room_gate.clone().unwrap();
    let crb = cramer_rao_with_unknown_reflectors(&w, &tags, Background::Constant, &[bg], &floor, 2)
        .unwrap();
    let e = dist(r.tags[0].position, truth[0].position);
    println!(
        "floor only, the gate: {gate:?}; K = {}, learned {:?}, error {:.2} sqrt(CRB)",
        r.k(),
        learned_planes(&r),
        e / crb.rms_3d[0]
    );
    assert!(gate.fired);
    assert_eq!(r.k(), 1);
    assert_eq!(r.learned_reflectors.len(), 1);
    assert_eq!(r.learned_reflectors[0].side, RoomSide::Floor);
    assert!(
        e <= 2.0 * crb.rms_3d[0],
        "error {e} against {}",
        crb.rms_3d[0]
    );
}
