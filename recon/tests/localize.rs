//! Tests of tag localization against physics bounds (Cramer-Rao, physics.md D.4) and direct
//! evaluation of the forward model (physics.md D.1).

use allphotons_recon::localize::crb::cramer_rao;
use allphotons_recon::localize::model::TagModel;
use allphotons_recon::localize::omp::{omp_localize, VoxelDictionary, VoxelGrid};
use allphotons_recon::localize::synth::{render, scale_to_photons, FloorClutter, Scene, Tag};
use allphotons_recon::localize::{
    localize, Background, Brightness, HiddenVolume, LocalizeError, LocalizeOptions, NoiseModel,
    Normals, Vec3, Wall,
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
