//! `allphotons localize <folder> --out <dir>`: hidden tags from a relay-wall image
//! (docs/design.md 4.2 and 5), plus the tag folders of `synth tags` and the `bench localize` figures.
//!
//! Reads `image.npy` (rows x columns) and `scene.toml` (`[wall]` points file or planar grid),
//! runs the parametric method (Poisson maximum likelihood, K and background by BIC) or the OMP
//! baseline, and writes `result.json` and `localize.png` (image | model | residual).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use allphotons_config::{parse_tag_scene, NoiseName, TagScene, WallGeometry};
use allphotons_recon::localize::omp::{nnls_localize, omp_localize, VoxelDictionary, VoxelGrid};
use allphotons_recon::localize::synth::{render, FloorClutter, Scene, Tag};
use allphotons_recon::localize::{
    localize, Background, Brightness, FloorPlane, HiddenVolume, Localization, LocalizeOptions,
    NoiseModel, Normals, Vec3, Wall,
};
use anyhow::Context;
use clap::{Args, ValueEnum};
use ndarray::{Array2, Array3};
use serde_json::json;

use allphotons_engine::acquire::cpu::thread_cpu_s;
use allphotons_files::{npy, png};

/// Which method localizes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Method {
    /// Continuous Poisson maximum likelihood (Levenberg-Marquardt), K by BIC.
    Parametric,
    /// Voxel dictionary with orthogonal matching pursuit (the linear baseline).
    Omp,
    /// Voxel dictionary with non-negative least squares, neighbouring voxels merged into tags
    /// and their number chosen by BIC (a second linear baseline).
    Nnls,
}

/// Arguments of `localize`.
#[derive(Debug, Clone, Args)]
pub struct LocalizeArgs {
    /// Folder with image.npy and scene.toml.
    pub folder: PathBuf,
    /// Output folder for result.json and localize.png.
    #[arg(long)]
    pub out: PathBuf,
    /// Method.
    #[arg(long, value_enum, default_value_t = Method::Parametric)]
    pub method: Method,
    /// Largest number of tags tried.
    #[arg(long, default_value_t = 5)]
    pub max_tags: usize,
    /// Seed of the random starts.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print result.json to stdout.
    #[arg(long)]
    pub json: bool,
}

/// A loaded tag folder.
#[derive(Debug)]
pub struct TagCase {
    /// The validated scene.
    pub scene: TagScene,
    /// The wall.
    pub wall: Wall,
    /// The image, row-major.
    pub image: Vec<f64>,
    /// Where tags may be.
    pub volume: HiddenVolume,
}

/// Reads `wall_points.npy`: rows x columns x 3 float64, metres (may be negative).
fn read_wall_points(path: &Path) -> anyhow::Result<Array3<f64>> {
    let a = npy::read_signed_array3(path, "wall points")?;
    if a.dim().2 != 3 {
        anyhow::bail!(
            "{}: last axis has {} entries; wall points need 3 (x, y, z in metres)",
            path.display(),
            a.dim().2
        );
    }
    Ok(a)
}

/// A default hidden volume: the wall's extent plus half of it on every side laterally, and from
/// 5 mm to max(1 m, 2 x extent) in front, when the wall normal is along a coordinate axis.
fn default_volume(wall: &Wall) -> anyhow::Result<HiddenVolume> {
    let n = wall.mean_normal();
    let axis = (0..3)
        .max_by(|&a, &b| n[a].abs().total_cmp(&n[b].abs()))
        .unwrap_or(2);
    if n[axis].abs() < 0.99 {
        anyhow::bail!("the wall normal {n:?} is not along a coordinate axis; give [localize] hidden_volume_min_m and hidden_volume_max_m in scene.toml");
    }
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in wall.points() {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let extent = (0..3)
        .filter(|a| *a != axis)
        .map(|a| hi[a] - lo[a])
        .fold(0.0, f64::max);
    let (mut min, mut max) = ([0.0; 3], [0.0; 3]);
    for a in 0..3 {
        if a == axis {
            let s = n[axis].signum();
            let front = if s > 0.0 { hi[a] } else { lo[a] };
            let (near, far) = (
                front + s * 0.005,
                front + s * extent.mul_add(2.0, 0.0).max(1.0),
            );
            min[a] = near.min(far);
            max[a] = near.max(far);
        } else {
            let pad = 0.5 * (hi[a] - lo[a]);
            min[a] = lo[a] - pad;
            max[a] = hi[a] + pad;
        }
    }
    Ok(HiddenVolume { min, max })
}

/// Loads and checks a tag folder.
pub fn load_case(folder: &Path) -> anyhow::Result<TagCase> {
    let scene_path = folder.join("scene.toml");
    let text = std::fs::read_to_string(&scene_path).with_context(|| {
        format!(
            "{}: cannot read the scene file; a tag folder needs image.npy and scene.toml",
            scene_path.display()
        )
    })?;
    let scene = parse_tag_scene(&text, &scene_path).map_err(|e| anyhow::anyhow!("{e}"))?;
    let image_path = folder.join("image.npy");
    let image = npy::read_array2(&image_path, "image")?;
    let (rows, cols) = image.dim();
    let normal = scene.normal;
    let wall = match &scene.geometry {
        WallGeometry::Points(p) => {
            let path = folder.join(p);
            let pts = read_wall_points(&path)?;
            let (r, c, _) = pts.dim();
            if (r, c) != (rows, cols) {
                anyhow::bail!(
                    "{}: wall points are {r} x {c} pixels but {} is {rows} x {cols}; they must match pixel for pixel",
                    path.display(),
                    image_path.display()
                );
            }
            let points: Vec<Vec3> = pts
                .outer_iter()
                .flat_map(|row| row.outer_iter().map(|p| [p[0], p[1], p[2]]).collect::<Vec<_>>())
                .collect();
            Wall::new(rows, cols, points, Normals::Uniform(normal))
        }
        WallGeometry::Grid { origin_m, u_step_m, v_step_m } => {
            Wall::planar(rows, cols, *origin_m, *u_step_m, *v_step_m, normal)
        }
        _ => anyhow::bail!("{}: unsupported wall geometry", scene_path.display()),
    }
    .with_context(|| format!("{}: [wall]", scene_path.display()))?;
    let wall = match &scene.gain {
        Some(g) => {
            let path = folder.join(g);
            let gain = npy::read_array2(&path, "gain")?;
            if gain.dim() != (rows, cols) {
                anyhow::bail!(
                    "{}: gain is {:?} but the image is {rows} x {cols}",
                    path.display(),
                    gain.dim()
                );
            }
            wall.with_gain(gain.iter().copied().collect())
                .with_context(|| format!("{}", path.display()))?
        }
        None => wall,
    };
    let volume = match scene.hidden_volume {
        Some((min, max)) => HiddenVolume { min, max },
        None => default_volume(&wall)?,
    };
    volume.validate(&wall).with_context(|| {
        format!(
            "{}: [localize] hidden_volume_min_m / hidden_volume_max_m",
            scene_path.display()
        )
    })?;
    Ok(TagCase {
        scene,
        wall,
        image: image.iter().copied().collect(),
        volume,
    })
}

/// Options of the parametric method for a case.
pub fn options_for(case: &TagCase, max_tags: usize, seed: u64) -> LocalizeOptions {
    let mut o = LocalizeOptions::new(case.volume);
    o.max_tags = max_tags;
    o.seed = seed;
    o.noise = match case.scene.noise {
        Some(NoiseName::Gaussian) => NoiseModel::Gaussian,
        _ => NoiseModel::Poisson,
    };
    if let Some(s) = case.scene.subpixel {
        o.subpixel = s;
    }
    o.floor = case.scene.floor.map(|f| FloorPlane {
        centre: f.centre_m,
        normal: f.normal,
        half_size: f.half_size_m,
        patches: f.patches,
    });
    if let Some(s) = case.scene.laser_spot_m {
        o.brightness = Brightness::LaserSpot {
            position: s,
            normal: case.scene.normal,
        };
    }
    o
}

/// Default OMP grid: the hidden volume at the scene's pitch, or 0.03 m laterally and 0.05 m in
/// depth, coarsened until the dictionary fits in memory.
pub fn omp_grid(case: &TagCase) -> VoxelGrid {
    let mut pitch = case.scene.voxel_pitch_m.unwrap_or([0.03, 0.03, 0.05]);
    loop {
        let g = VoxelGrid {
            volume: case.volume,
            pitch,
        };
        let s = g.shape();
        if s[0] * s[1] * s[2] * case.wall.len() <= 40_000_000 || case.scene.voxel_pitch_m.is_some()
        {
            return g;
        }
        pitch = pitch.map(|p| p * 1.25);
    }
}

fn tag_json(t: &allphotons_recon::localize::TagEstimate) -> serde_json::Value {
    json!({
        "position_m": t.position,
        "intensity": t.intensity,
        "uncertainty_m": t.sigma,
        "intensity_uncertainty": t.intensity_sigma,
        "low_confidence": t.low_confidence,
        "issues": t.issues.iter().map(|i| i.name()).collect::<Vec<_>>(),
        // How close a second tag could hide inside this one (recon::localize::merge): null
        // when the tag is too faint to say.
        "unresolved_within_m": t.unresolved_within,
        "unresolved_direction": t.unresolved_direction,
        "merge_z": t.merge_z,
    })
}

/// The human line's account of a tag's resolution figure and issues (parametric results only).
fn unresolved_text(t: &serde_json::Value) -> String {
    let mut out = String::new();
    if t.get("unresolved_within_m").is_some() {
        match t["unresolved_within_m"].as_f64() {
            Some(d) => {
                let along: Vec<String> = t["unresolved_direction"]
                    .as_array()
                    .into_iter()
                    .flatten()
                    // Rounded first, so that -0.00004 prints as 0.00.
                    .map(|v| {
                        let r = (v.as_f64().unwrap_or(f64::NAN) * 100.0).round() / 100.0;
                        format!("{:.2}", r + 0.0)
                    })
                    .collect();
                let _ = write!(
                    out,
                    "; a second tag closer than {d:.3} m (along [{}]) would not be resolved",
                    along.join(", ")
                );
            }
            None => out.push_str("; too faint to say how close a second tag could hide"),
        }
    }
    if let Some(issues) = t["issues"].as_array().filter(|i| !i.is_empty()) {
        let names: Vec<&str> = issues.iter().filter_map(|i| i.as_str()).collect();
        let _ = write!(out, " [{}]", names.join(", "));
    }
    out
}

/// The result.json of a parametric run.
pub fn parametric_json(r: &Localization, wall_time_s: f64) -> serde_json::Value {
    json!({
        "method": "parametric",
        "noise": r.noise.name(),
        "k": r.k(),
        "tags": r.tags.iter().map(tag_json).collect::<Vec<_>>(),
        "background": { "model": r.background.name(), "coefficients": r.background_coefficients },
        "spot_efficiency": r.spot_efficiency,
        "floor_albedo": r.floor_albedo,
        "criterion": "bic",
        "criteria": r.candidates.iter().map(|c| json!({
            "k": c.k, "background": c.background.name(), "floor": c.floor, "n_params": c.n_params,
            "bic": c.criterion, "misfit": c.misfit, "converged": c.converged,
        })).collect::<Vec<_>>(),
        "best_per_k": r.best_per_k().iter().map(|c| json!({"k": c.k, "background": c.background.name(), "bic": c.criterion})).collect::<Vec<_>>(),
        "fits": r.fits,
        "iterations": r.iterations,
        "wall_time_s": wall_time_s,
    })
}

fn write_png(out: &Path, case: &TagCase, model: &[f64]) -> anyhow::Result<()> {
    let (r, c) = (case.wall.rows(), case.wall.cols());
    let img = Array2::from_shape_vec((r, c), case.image.clone())?;
    let m = Array2::from_shape_vec((r, c), model.to_vec())?;
    let res = &img - &m;
    let scale = (256 / r.max(c)).clamp(1, 8) as u32;
    png::write_panels_png(
        &out.join("localize.png"),
        &[
            ("image", img.view()),
            ("model", m.view()),
            ("residual", res.view()),
        ],
        scale,
    )?;
    Ok(())
}

/// Runs `localize`.
pub fn run(a: LocalizeArgs) -> anyhow::Result<()> {
    let t0 = Instant::now();
    let case = load_case(&a.folder)?;
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("{}: cannot create the output folder", a.out.display()))?;
    let (result, model) = match a.method {
        Method::Parametric => {
            let opts = options_for(&case, a.max_tags, a.seed);
            let r = localize(&case.wall, &case.image, &opts).context("localization failed")?;
            (
                parametric_json(&r, t0.elapsed().as_secs_f64()),
                r.model_image.clone(),
            )
        }
        Method::Omp | Method::Nnls => {
            let grid = omp_grid(&case);
            let dict = VoxelDictionary::new(&case.wall, &grid, Background::Constant, 1)?;
            let noise = options_for(&case, a.max_tags, a.seed).noise;
            let r = match a.method {
                Method::Omp => omp_localize(&dict, &case.image, a.max_tags, noise)?,
                _ => nnls_localize(&dict, &case.image, a.max_tags, noise)?,
            };
            let model = render(
                &case.wall,
                &Scene {
                    tags: r
                        .tags
                        .iter()
                        .map(|t| Tag {
                            position: t.position,
                            intensity: t.intensity,
                        })
                        .collect(),
                    background: Background::Constant,
                    background_coefficients: r.background_coefficients.clone(),
                    clutter: None,
                    subpixel: 1,
                },
            )?;
            let (method, counted) = match a.method {
                Method::Omp => ("omp", "atoms"),
                _ => ("nnls", "tags"),
            };
            let j = json!({
                "method": method,
                "k": r.tags.len(),
                "atoms": r.atoms,
                "voxel_pitch_m": grid.pitch,
                "tags": r.tags.iter().map(|t| json!({"position_m": t.position, "intensity": t.intensity, "atoms": t.atoms, "uncertainty_m": grid.pitch.map(|p| p / 12f64.sqrt()), "low_confidence": false})).collect::<Vec<_>>(),
                "criterion": "bic",
                "criteria": r.criteria.iter().map(|(k, b)| json!({counted: k, "bic": b})).collect::<Vec<_>>(),
                "background": { "model": "constant", "coefficients": r.background_coefficients },
                "wall_time_s": t0.elapsed().as_secs_f64(),
            });
            (j, model)
        }
    };
    let mut result = result;
    let mut provenance = allphotons_files::provenance::Provenance::capture();
    let folder = &a.folder;
    provenance.add_inputs_present(&[
        &folder.join("scene.toml"),
        &folder.join("image.npy"),
        &folder.join("wall_points.npy"),
    ])?;
    result["provenance"] = provenance.to_json();
    let text = serde_json::to_string_pretty(&result)?;
    let path = a.out.join("result.json");
    std::fs::write(&path, &text).with_context(|| format!("{}: cannot write", path.display()))?;
    write_png(&a.out, &case, &model)?;
    if a.json {
        println!("{text}");
    } else {
        println!(
            "K = {} ({}), wall time {:.3} s",
            result["k"],
            a.method
                .to_possible_value()
                .map(|v| v.get_name().to_string())
                .unwrap_or_default(),
            result["wall_time_s"].as_f64().unwrap_or(0.0)
        );
        for t in result["tags"].as_array().into_iter().flatten() {
            println!(
                "  tag at {} m, intensity {:.4e}, uncertainty {} m, low confidence {}{}",
                t["position_m"],
                t["intensity"].as_f64().unwrap_or(0.0),
                t["uncertainty_m"],
                t["low_confidence"],
                unresolved_text(t)
            );
        }
        if let Some(b) = result["best_per_k"].as_array() {
            for c in b {
                println!(
                    "  K = {}: BIC {:.2} (background {})",
                    c["k"],
                    c["bic"].as_f64().unwrap_or(0.0),
                    c["background"].as_str().unwrap_or("")
                );
            }
        }
        println!("wrote {}", a.out.display());
    }
    Ok(())
}

/// Arguments of `synth tags`.
#[derive(Debug, Clone, Args)]
pub struct SynthTagsArgs {
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Number of tags (placed at random, at least 0.15 m apart) unless --positions is given.
    #[arg(long, default_value_t = 1)]
    pub tags: usize,
    /// Tag positions "x,y,z;x,y,z" in metres (overrides --tags).
    #[arg(long)]
    pub positions: Option<String>,
    /// Expected photons in the whole image.
    #[arg(long, default_value_t = 1e6)]
    pub photons: f64,
    /// Seed of the tag placement and of the Poisson draw.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Constant background as a fraction of the mean tag signal per pixel.
    #[arg(long, default_value_t = 0.0)]
    pub background: f64,
    /// Add light that reaches the wall after a bounce off a floor plane.
    #[arg(long)]
    pub clutter: bool,
    /// Floor albedo of the clutter term.
    #[arg(long, default_value_t = 0.5)]
    pub clutter_albedo: f64,
    /// Floor height (y of the floor plane), metres.
    #[arg(long, default_value_t = -0.35)]
    pub floor_y: f64,
    /// Pixels per side.
    #[arg(long, default_value_t = 32)]
    pub pixels: usize,
    /// Side of the square wall patch, metres.
    #[arg(long, default_value_t = 0.6)]
    pub wall_size: f64,
    /// Write a planar grid into scene.toml instead of wall_points.npy.
    #[arg(long)]
    pub grid: bool,
}

fn parse_positions(s: &str) -> anyhow::Result<Vec<Vec3>> {
    s.split(';')
        .filter(|p| !p.trim().is_empty())
        .map(|p| {
            let v: Vec<f64> = p
                .split(',')
                .map(|x| x.trim().parse::<f64>())
                .collect::<Result<_, _>>()
                .with_context(|| format!("--positions: {p:?} is not x,y,z"))?;
            if v.len() != 3 || v.iter().any(|x| !x.is_finite()) {
                anyhow::bail!("--positions: {p:?} needs three finite numbers x,y,z");
            }
            Ok([v[0], v[1], v[2]])
        })
        .collect()
}

/// Writes a synthetic tag folder; returns the true tags (intensities at the photon budget).
pub fn write_synth_tags(a: &SynthTagsArgs) -> anyhow::Result<Vec<Tag>> {
    use rand::{Rng, SeedableRng};
    if !(a.photons.is_finite() && a.photons > 0.0) {
        anyhow::bail!("--photons must be > 0, got {}", a.photons);
    }
    if a.pixels < 4 || a.pixels > 512 {
        anyhow::bail!("--pixels must be 4 to 512, got {}", a.pixels);
    }
    if !(a.background >= 0.0 && a.background.is_finite()) {
        anyhow::bail!("--background must be >= 0, got {}", a.background);
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(a.seed);
    let half = 0.5 * a.wall_size;
    let positions = match &a.positions {
        Some(s) => parse_positions(s)?,
        None => {
            if a.tags == 0 || a.tags > 8 {
                anyhow::bail!("--tags must be 1 to 8, got {}", a.tags);
            }
            let mut v: Vec<Vec3> = Vec::new();
            let mut tries = 0;
            while v.len() < a.tags {
                tries += 1;
                if tries > 100_000 {
                    anyhow::bail!(
                        "cannot place {} tags 0.15 m apart on a {} m wall",
                        a.tags,
                        a.wall_size
                    );
                }
                let p = [
                    rng.gen_range(-0.7 * half..0.7 * half),
                    rng.gen_range(-0.7 * half..0.7 * half),
                    rng.gen_range(0.15..0.5),
                ];
                if v.iter().all(|q| {
                    ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt()
                        >= 0.15
                }) {
                    v.push(p);
                }
            }
            v
        }
    };
    let n = a.pixels;
    let pitch = a.wall_size / n as f64;
    let origin = [-half + 0.5 * pitch, -half + 0.5 * pitch, 0.0];
    let (u, v, normal) = ([pitch, 0.0, 0.0], [0.0, pitch, 0.0], [0.0, 0.0, 1.0]);
    let wall = Wall::planar(n, n, origin, u, v, normal)?;
    let tags: Vec<Tag> = positions
        .iter()
        .map(|p| Tag {
            position: *p,
            intensity: p[2] * p[2],
        })
        .collect();
    let clutter = a.clutter.then_some(FloorClutter {
        centre: [0.0, a.floor_y, 0.5],
        normal: [0.0, 1.0, 0.0],
        half_size: 0.5,
        albedo: a.clutter_albedo,
        patches: 32,
    });
    let signal = render(
        &wall,
        &Scene {
            tags: tags.clone(),
            background: Background::None,
            background_coefficients: vec![],
            clutter,
            subpixel: 4,
        },
    )?;
    let mean_signal = signal.iter().sum::<f64>() / signal.len() as f64;
    let bg = a.background * mean_signal;
    let mut mean: Vec<f64> = signal.iter().map(|s| s + bg).collect();
    let scale = allphotons_recon::localize::synth::scale_to_photons(&mut mean, a.photons)?;
    let counts: Vec<f64> = mean
        .iter()
        .map(|&m| {
            if m > 0.0 {
                allphotons_recon::stats::poisson(m, &mut rng)
            } else {
                0.0
            }
        })
        .collect();
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("{}: cannot create", a.out.display()))?;
    npy::write_npy(
        &a.out.join("image.npy"),
        &Array2::from_shape_vec((n, n), counts)?,
    )?;
    let pts: Vec<f64> = wall.points().iter().flatten().copied().collect();
    let wall_file = if a.grid {
        allphotons_config::tags::WallFile {
            origin_m: Some(origin),
            u_step_m: Some(u),
            v_step_m: Some(v),
            normal: Some(normal),
            ..Default::default()
        }
    } else {
        npy::write_npy(
            &a.out.join("wall_points.npy"),
            &Array3::from_shape_vec((n, n, 3), pts)?,
        )?;
        allphotons_config::tags::WallFile {
            points: Some("wall_points.npy".into()),
            normal: Some(normal),
            ..Default::default()
        }
    };
    let truth: Vec<Tag> = tags
        .iter()
        .map(|t| Tag {
            position: t.position,
            intensity: t.intensity * scale,
        })
        .collect();
    let volume = HiddenVolume {
        min: [-half - 0.1, -half - 0.1, 0.01],
        max: [half + 0.1, half + 0.1, 1.5],
    };
    let file = allphotons_config::TagSceneFile {
        wall: wall_file,
        localize: Some(allphotons_config::tags::LocalizeFile {
            hidden_volume_min_m: Some(volume.min),
            hidden_volume_max_m: Some(volume.max),
            // The lab knows its room: the floor that adds the clutter is described, and the
            // fit decides whether the image supports its second bounce.
            floor: clutter.map(|c| allphotons_config::FloorFile {
                centre_m: c.centre,
                normal: c.normal,
                half_size_m: c.half_size,
                patches: c.patches,
            }),
            ..Default::default()
        }),
        truth: Some(allphotons_config::tags::TruthFile {
            tags: truth
                .iter()
                .map(|t| allphotons_config::tags::TagFile {
                    position_m: t.position,
                    intensity: t.intensity,
                })
                .collect(),
            photons: Some(a.photons),
            background: Some(bg * scale),
            clutter: Some(a.clutter),
        }),
    };
    let text = allphotons_config::tags::tag_scene_to_toml(&file);
    std::fs::write(a.out.join("scene.toml"), text)?;
    // For the SciPy reference, which reads meta.json for the normal and the hidden volume.
    let meta = json!({
        "wall": {"normal": normal},
        "hidden_volume": {"x": [volume.min[0], volume.max[0]], "y": [volume.min[1], volume.max[1]], "z": [0.05, 0.6]},
    });
    std::fs::write(
        a.out.join("meta.json"),
        serde_json::to_string_pretty(&meta)?,
    )?;
    Ok(truth)
}

/// Arguments of `bench localize`.
#[derive(Debug, Clone, Args)]
pub struct BenchLocalizeArgs {
    /// Work folder for the synthetic cases.
    #[arg(long, default_value = "bench-out/localize")]
    pub out: PathBuf,
    /// Repetitions per figure (the median is reported).
    #[arg(long, default_value_t = 5)]
    pub repeat: usize,
    /// Pixels per side of the benchmark images.
    #[arg(long, default_value_t = 64)]
    pub pixels: usize,
    /// Python interpreter for the SciPy reference (env ALLPHOTONS_REF_PYTHON, else python3).
    #[arg(long)]
    pub reference_python: Option<String>,
    /// The SciPy reference script (default: `localize_scipy.py` in
    /// `$ALLPHOTONS_REFERENCE_DIR`; not shipped, so without either the reference is not run).
    #[arg(long)]
    pub reference_script: Option<PathBuf>,
    /// Run only this case.
    #[arg(long, value_parser = ["one_tag", "k_up_to_5"])]
    pub case: Option<String>,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// Median wall time and mean CPU time of `repeats` localizations of `case`, and the last result.
/// The thread's CPU time advances in scheduler ticks, so it is taken over all repetitions
/// together; on a shared machine it is the steadier of the two figures.
fn time_localize(
    case: &TagCase,
    opts: &LocalizeOptions,
    repeats: usize,
) -> anyhow::Result<(f64, Option<f64>, Localization)> {
    let mut times = Vec::new();
    let mut result = None;
    let c0 = thread_cpu_s();
    for _ in 0..repeats {
        let t = Instant::now();
        let r = localize(&case.wall, &case.image, opts)?;
        times.push(t.elapsed().as_secs_f64());
        result = Some(r);
    }
    let cpu = c0
        .zip(thread_cpu_s())
        .map(|(c0, c1)| (c1 - c0) / repeats as f64);
    times.sort_by(f64::total_cmp);
    Ok((times[times.len() / 2], cpu, result.context("no run")?))
}

/// RMS over the true tags of the distance to the nearest estimate.
fn rms_error(truth: &[Tag], est: &[Vec3]) -> f64 {
    if est.is_empty() {
        return f64::INFINITY;
    }
    let d2: f64 = truth
        .iter()
        .map(|t| {
            est.iter()
                .map(|e| (0..3).map(|a| (e[a] - t.position[a]).powi(2)).sum::<f64>())
                .fold(f64::INFINITY, f64::min)
        })
        .sum();
    (d2 / truth.len() as f64).sqrt()
}

fn run_reference(
    python: &str,
    script: Option<&Path>,
    case: &Path,
    kmax: usize,
) -> Result<(f64, Vec<Vec3>, usize), String> {
    let kmax = kmax.to_string();
    let v = super::reference::run_json(
        python,
        script,
        [
            case.as_os_str(),
            "--method".as_ref(),
            "nls".as_ref(),
            "--noise".as_ref(),
            "poisson".as_ref(),
            "--bic".as_ref(),
            "poisson".as_ref(),
            "--kmax".as_ref(),
            kmax.as_ref(),
        ],
    )?;
    let time = v["nls"]["time_s"]
        .as_f64()
        .ok_or("reference JSON lacks nls.time_s")?;
    let tags: Vec<Vec3> = v["tags"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(|t| {
            let p = t["position"].as_array()?;
            Some([
                p.first()?.as_f64()?,
                p.get(1)?.as_f64()?,
                p.get(2)?.as_f64()?,
            ])
        })
        .collect();
    let k = v["K"].as_u64().unwrap_or(0) as usize;
    Ok((time, tags, k))
}

/// Runs `bench localize`: one tag, and K selection up to 5, on the same folders for allphotons
/// and the SciPy reference.
pub fn bench(a: BenchLocalizeArgs) -> anyhow::Result<()> {
    let (report, lines) = measure_localize(&a)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        for l in lines {
            println!("{l}");
        }
    }
    Ok(())
}

/// Measures `bench localize`'s figures: the JSON report and the printed lines.
pub fn measure_localize(
    a: &BenchLocalizeArgs,
) -> anyhow::Result<(Vec<serde_json::Value>, Vec<String>)> {
    let mut lines = Vec::new();
    let python = super::reference::python(a.reference_python.as_deref());
    let script = super::reference::script(a.reference_script.as_deref(), "localize_scipy.py");
    let cases = [
        ("one_tag", 1usize, 1usize, 1e6, "0.05,-0.03,0.3"),
        (
            "k_up_to_5",
            3,
            5,
            1e7,
            "-0.15,0.1,0.25;0.12,0.12,0.35;0.05,-0.15,0.3",
        ),
    ];
    let mut report = Vec::new();
    for (name, _k, kmax, photons, positions) in cases
        .into_iter()
        .filter(|c| a.case.as_deref().is_none_or(|only| only == c.0))
    {
        let dir = a.out.join(name);
        let truth = write_synth_tags(&SynthTagsArgs {
            out: dir.clone(),
            tags: 1,
            positions: Some(positions.into()),
            photons,
            seed: 1,
            background: 0.01,
            clutter: false,
            clutter_albedo: 0.5,
            floor_y: -0.35,
            pixels: a.pixels,
            wall_size: 0.6,
            grid: false,
        })?;
        let case = load_case(&dir)?;
        // The SciPy reference fits, selects K and gives Fisher uncertainties: timed against it
        // without the resolution figure, which is timed on its own after.
        let opts = LocalizeOptions {
            resolution: false,
            ..options_for(&case, kmax, 0)
        };
        let repeats = a.repeat.max(1);
        let (ours_t, ours_cpu, r) = time_localize(&case, &opts, repeats)?;
        let with_resolution = LocalizeOptions {
            resolution: true,
            ..opts.clone()
        };
        let (res_t, res_cpu, _) = time_localize(&case, &with_resolution, repeats)?;
        let cpu_text = ours_cpu.map_or(String::new(), |c| {
            format!(
                " ({:.2} ms CPU, mean; with the per-tag resolution figure {:.2} ms, {:.2} ms CPU)",
                c * 1e3,
                res_t * 1e3,
                res_cpu.unwrap_or(f64::NAN) * 1e3
            )
        });
        let ours_err = rms_error(
            &truth,
            &r.tags.iter().map(|t| t.position).collect::<Vec<_>>(),
        );
        let reference = run_reference(&python, script.as_deref(), &dir, kmax);
        let line = match &reference {
            Ok((rt, rtags, rk)) => {
                let rerr = rms_error(&truth, rtags);
                format!(
                    "{name}: {}x{} px, {photons:e} photons, K true {} / ours {} / SciPy {rk}: allphotons {:.2} ms{cpu_text}, RMS error {:.3e} m; SciPy {:.1} ms, RMS error {:.3e} m; time ratio SciPy/allphotons {:.1}x, error ratio allphotons/SciPy {:.2}",
                    a.pixels, a.pixels, truth.len(), r.k(), ours_t * 1e3, ours_err, rt * 1e3, rerr, rt / ours_t, ours_err / rerr
                )
            }
            Err(e) => format!(
                "{name}: {}x{} px, {photons:e} photons, K true {} / ours {}: allphotons {:.2} ms{cpu_text}, RMS error {:.3e} m; SciPy reference unavailable ({e})",
                a.pixels, a.pixels, truth.len(), r.k(), ours_t * 1e3, ours_err
            ),
        };
        report.push(json!({
            "case": name, "pixels": a.pixels, "photons": photons, "k_true": truth.len(), "k": r.k(),
            "time_s": ours_t, "cpu_s": ours_cpu, "rms_error_m": ours_err,
            "with_resolution_time_s": res_t, "with_resolution_cpu_s": res_cpu, "fits": r.fits, "iterations": r.iterations,
            "reference": match &reference {
                Ok((rt, rtags, rk)) => json!({"time_s": rt, "k": rk, "rms_error_m": rms_error(&truth, rtags)}),
                Err(e) => json!({"unavailable": e}),
            },
        }));
        lines.push(line);
    }
    Ok((report, lines))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn synth(dir: &Path, positions: &str, grid: bool) -> Vec<Tag> {
        write_synth_tags(&SynthTagsArgs {
            out: dir.to_owned(),
            tags: 1,
            positions: Some(positions.into()),
            photons: 1e6,
            seed: 2,
            background: 0.01,
            clutter: false,
            clutter_albedo: 0.5,
            floor_y: -0.35,
            pixels: 16,
            wall_size: 0.6,
            grid,
        })
        .unwrap()
    }

    /// Parametric localization of `case` into `out`; the parsed `result.json`.
    fn localize_case(case: &Path, out: &Path) -> serde_json::Value {
        run(LocalizeArgs {
            folder: case.to_owned(),
            out: out.to_owned(),
            method: Method::Parametric,
            max_tags: 3,
            seed: 0,
            json: false,
        })
        .unwrap();
        serde_json::from_str(&std::fs::read_to_string(out.join("result.json")).unwrap()).unwrap()
    }

    /// 3-D distance of the first reported tag from `truth`, metres.
    fn first_tag_error(v: &serde_json::Value, truth: Vec3) -> f64 {
        let p: Vec<f64> = v["tags"][0]["position_m"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        (0..3)
            .map(|a| (p[a] - truth[a]).powi(2))
            .sum::<f64>()
            .sqrt()
    }

    #[test]
    fn clutter_case_describes_its_floor_and_the_fit_keeps_one_tag() {
        let tmp = tempfile::tempdir().unwrap();
        let case = tmp.path().join("case");
        let truth = write_synth_tags(&SynthTagsArgs {
            out: case.clone(),
            tags: 1,
            positions: Some("0.0,0.05,0.3".into()),
            photons: 1e7,
            seed: 4,
            background: 0.01,
            clutter: true,
            clutter_albedo: 0.5,
            floor_y: -0.35,
            pixels: 16,
            wall_size: 0.6,
            grid: false,
        })
        .unwrap();
        let scene = std::fs::read_to_string(case.join("scene.toml")).unwrap();
        assert!(scene.contains("[localize.floor]"), "{scene}");
        let v = localize_case(&case, &tmp.path().join("out"));
        // The second bounce is explained by the floor term, not by a phantom tag.
        assert_eq!(v["k"], 1, "{v}");
        let albedo = v["floor_albedo"].as_f64().expect("floor term chosen");
        assert!((albedo - 0.5).abs() < 0.1, "albedo {albedo}");
        assert!(v["criteria"]
            .as_array()
            .unwrap()
            .iter()
            .any(|c| c["floor"] == false));
        let err = first_tag_error(&v, truth[0].position);
        assert!(err < 0.01, "tag error {err} m");
    }

    #[test]
    fn the_human_line_names_the_figure_and_the_issues() {
        let t = json!({
            "unresolved_within_m": 0.1234,
            "unresolved_direction": [0.0, -4e-5, 1.0],
            "issues": ["possibly_merged"],
        });
        assert_eq!(
            unresolved_text(&t),
            "; a second tag closer than 0.123 m (along [0.00, 0.00, 1.00]) would not be resolved [possibly_merged]"
        );
        let faint = json!({"unresolved_within_m": null, "issues": []});
        assert_eq!(
            unresolved_text(&faint),
            "; too faint to say how close a second tag could hide"
        );
        // Voxel methods have no figure.
        assert_eq!(unresolved_text(&json!({"low_confidence": false})), "");
    }

    #[test]
    fn synth_then_localize_writes_result_json() {
        let tmp = tempfile::tempdir().unwrap();
        let case = tmp.path().join("case");
        let truth = synth(&case, "0.05,-0.02,0.3", false);
        let out = tmp.path().join("out");
        let v = localize_case(&case, &out);
        assert_eq!(v["k"], 1);
        let sigma: Vec<f64> = v["tags"][0]["uncertainty_m"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        let err = first_tag_error(&v, truth[0].position);
        let s3 = sigma.iter().map(|s| s * s).sum::<f64>().sqrt();
        // Within 5 standard deviations of the Fisher uncertainty.
        assert!(err < 5.0 * s3, "error {err} vs sigma {s3}");
        assert_eq!(v["best_per_k"].as_array().unwrap().len(), 3);
        // The resolution figure: a separation inside the hidden volume, along a unit direction;
        // a single tag is not flagged as merged (false-alarm rate 1.35e-3 per tag).
        let t = &v["tags"][0];
        let within = t["unresolved_within_m"]
            .as_f64()
            .expect("a figure at 1e6 photons");
        assert!(within > 0.0 && within < 2.0, "unresolved_within_m {within}");
        let u: Vec<f64> = t["unresolved_direction"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        assert!((u.iter().map(|x| x * x).sum::<f64>().sqrt() - 1.0).abs() < 1e-9);
        assert!(t["merge_z"].as_f64().is_some_and(f64::is_finite));
        assert!(!t["issues"]
            .as_array()
            .unwrap()
            .iter()
            .any(|i| i == "possibly_merged"));
        assert!(out.join("localize.png").exists());
        let grid_case = tmp.path().join("grid");
        synth(&grid_case, "0.0,0.0,0.2", true);
        for (method, name) in [(Method::Omp, "omp"), (Method::Nnls, "nnls")] {
            let out = tmp.path().join(name);
            run(LocalizeArgs {
                folder: grid_case.clone(),
                out: out.clone(),
                method,
                max_tags: 2,
                seed: 0,
                json: false,
            })
            .unwrap();
            let v: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(out.join("result.json")).unwrap())
                    .unwrap();
            assert_eq!(v["method"], name);
            // One tag at a voxel centre: found within half a voxel pitch.
            let p: Vec<f64> = v["tags"][0]["position_m"]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect();
            let err = (p[0].powi(2) + p[1].powi(2) + (p[2] - 0.2).powi(2)).sqrt();
            assert!(err < 0.025, "{name}: tag at {p:?}, error {err} m");
        }
    }

    #[test]
    fn bad_folders_name_the_problem() {
        let tmp = tempfile::tempdir().unwrap();
        let case = tmp.path().join("case");
        synth(&case, "0.05,-0.02,0.3", false);
        // Wall points of the wrong shape.
        npy::write_npy(
            &case.join("wall_points.npy"),
            &Array3::<f64>::zeros((8, 16, 3)),
        )
        .unwrap();
        let e = load_case(&case).unwrap_err().to_string();
        assert!(
            e.contains("wall_points.npy") && e.contains("must match"),
            "{e}"
        );
        // NaN in the wall points.
        let mut pts = Array3::<f64>::zeros((16, 16, 3));
        pts[[2, 3, 1]] = f64::NAN;
        npy::write_npy(&case.join("wall_points.npy"), &pts).unwrap();
        let e = load_case(&case).unwrap_err().to_string();
        assert!(
            e.contains("wall points: value NaN at [row 2, column 3, component 1]"),
            "{e}"
        );
        // A hidden volume behind the wall.
        synth(&case, "0.05,-0.02,0.3", false);
        let text = std::fs::read_to_string(case.join("scene.toml")).unwrap();
        let text = text
            .replace(
                "hidden_volume_min_m = [-0.4, -0.4, 0.01]",
                "hidden_volume_min_m = [-0.4, -0.4, -1.0]",
            )
            .replace(
                "hidden_volume_max_m = [0.4, 0.4, 1.5]",
                "hidden_volume_max_m = [0.4, 0.4, -0.1]",
            );
        std::fs::write(case.join("scene.toml"), text).unwrap();
        let e = format!("{:#}", load_case(&case).unwrap_err());
        assert!(e.contains("hidden side"), "{e}");
        // A zero normal.
        synth(&case, "0.05,-0.02,0.3", false);
        let text = std::fs::read_to_string(case.join("scene.toml"))
            .unwrap()
            .replace("normal = [0.0, 0.0, 1.0]", "normal = [0.0, 0.0, 0.0]");
        std::fs::write(case.join("scene.toml"), text).unwrap();
        let e = load_case(&case).unwrap_err().to_string();
        assert!(e.contains("wall.normal"), "{e}");
    }
}
