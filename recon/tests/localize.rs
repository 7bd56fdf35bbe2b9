//! Tests of tag localization against physics bounds (Cramer-Rao, physics.md D.4) and direct
//! evaluation of the forward model (physics.md D.1).

use allphotons_recon::localize::crb::cramer_rao;
use allphotons_recon::localize::model::TagModel;
use allphotons_recon::localize::omp::{nnls_localize, omp_localize, VoxelDictionary, VoxelGrid};
use allphotons_recon::localize::synth::{
    render, scale_to_photons, second_bounce, FloorClutter, Scene, Tag,
};
use allphotons_recon::localize::{
    localize, Background, Brightness, FloorPlane, HiddenVolume, LocalizeError, LocalizeOptions,
    NoiseModel, Normals, Vec3, Wall,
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
    check::<VoxelDictionary>();
    check::<LocalizeError>();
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
