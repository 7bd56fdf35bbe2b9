//! Case folders shared by the command line and the bench studies: synthetic through-scattering
//! folders (`synth scatter`), synthetic tag folders (`synth tags`), and a tag folder read and
//! checked for localization (`localize`, `bench localize`). Plain types that know no command
//! line; the messages name the flags because the values checked are the flags' values.

use std::path::{Path, PathBuf};

use allphotons_config::{
    parse_tag_scene, ConfigErrors, Illumination, Irf, MaskOutsideFov, Medium, NoiseName,
    ScatterScene, Sensor, TagScene, Truth, WallGeometry,
};
use allphotons_files::{folder, npy, IoError};
use allphotons_recon::localize::omp::{nnls_localize, omp_localize, VoxelDictionary, VoxelGrid};
use allphotons_recon::localize::synth::{render, FloorClutter, ReflectorClutter, Scene, Tag};
use allphotons_recon::localize::{
    select, Background, Brightness, FloorPlane, HiddenVolume, Localization, LocalizeError,
    LocalizeOptions, NoiseModel, Normals, Reflector, Vec3, Wall,
};
use allphotons_recon::scatter::synth::{expected_counts, mask, poisson_draw, MaskShape, SynthSpec};
use allphotons_recon::scatter::Forward;
use ndarray::{Array2, Array3};
use rand::SeedableRng;
use serde_json::json;

use crate::scatter_setup::{from_tyx, slab_scene, ReconModel, SceneError};

/// Why a case folder could not be written or read. Each message names the flag (for the
/// values of [`SynthScatter`] and [`SynthTags`], which are the flags' values), the file or the
/// `scene.toml` key at fault; a cause is part of the message (not a `source`).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CaseError {
    /// A parameter is out of range; the message names its flag and the value.
    #[error("{message}")]
    Flag {
        /// The flag, without its dashes (`photons`, `positions`, `side-wall-x`).
        flag: &'static str,
        /// What is wrong, as the operator reads it.
        message: String,
    },
    /// The mask file does not have the folder's pixel grid.
    #[error("mask {path} has shape {shape:?}, expected {expected:?} to match --pixels")]
    MaskShape {
        /// The mask file, as given.
        path: String,
        /// Its shape.
        shape: (usize, usize),
        /// The shape `--pixels` asks for.
        expected: (usize, usize),
    },
    /// A scene (the one synthesised, or a tag folder's `scene.toml`) does not validate; each
    /// problem names the file and key.
    #[error("{0}")]
    Scene(ConfigErrors),
    /// The scene and model do not make a numerical scene.
    #[error("{0}")]
    Model(#[from] SceneError),
    /// A file could not be read or written (the files crate's error names it).
    #[error("{0}")]
    File(#[from] IoError),
    /// The localization model refused the wall, tags or image.
    #[error("{0}")]
    Localize(#[from] LocalizeError),
    /// The parametric localization failed on a case that loaded.
    #[error("localization failed: {0}")]
    Localization(LocalizeError),
    /// An array does not have the shape it was built for.
    #[error("{0}")]
    Shape(#[from] ndarray::ShapeError),
    /// A tag folder's `scene.toml` could not be read.
    #[error(
        "{}: cannot read the scene file; a tag folder needs image.npy and scene.toml: {error}",
        path.display()
    )]
    SceneFile {
        /// `scene.toml`.
        path: PathBuf,
        /// The operating system's error.
        error: std::io::Error,
    },
    /// A file of a tag folder does not fit the others.
    #[error("{}: {message}", path.display())]
    Folder {
        /// The file at fault.
        path: PathBuf,
        /// What does not fit.
        message: String,
    },
    /// A `scene.toml` table the localization model refuses.
    #[error("{}: {key}: {error}", path.display())]
    SceneKey {
        /// `scene.toml`.
        path: PathBuf,
        /// The table or keys: `[wall]`, `[localize] hidden_volume_min_m / ...`.
        key: &'static str,
        /// The model's error.
        error: LocalizeError,
    },
    /// The gain file the model refuses.
    #[error("{}: {error}", path.display())]
    Gain {
        /// The gain file.
        path: PathBuf,
        /// The model's error.
        error: LocalizeError,
    },
    /// No hidden volume is given and none follows from the wall.
    #[error(
        "the wall normal {normal:?} is not along a coordinate axis; give [localize] \
         hidden_volume_min_m and hidden_volume_max_m in scene.toml"
    )]
    NoDefaultVolume {
        /// The wall's mean normal.
        normal: Vec3,
    },
    /// The output folder could not be created.
    #[error("{}: cannot create: {error}", path.display())]
    Create {
        /// The folder.
        path: PathBuf,
        /// The operating system's error.
        error: std::io::Error,
    },
    /// A file of the output folder could not be written.
    #[error("{0}")]
    Write(#[from] std::io::Error),
    /// A JSON document could not be encoded.
    #[error("{0}")]
    Json(#[from] serde_json::Error),
}

/// What the functions of this module return.
pub type CaseResult<T> = Result<T, CaseError>;

fn flag(flag: &'static str, message: String) -> CaseError {
    CaseError::Flag { flag, message }
}

#[derive(Debug, Clone, PartialEq)]
pub struct SynthScatter {
    /// Output folder.
    pub out: PathBuf,
    /// Mask: "a", "wedge", "slits", or a path to a .npy / .png (0 = opaque, 1 = clear).
    pub mask: String,
    /// Stroke width of the "a" and "wedge" masks, mm.
    pub stroke_mm: f64,
    /// Centre spacing of the "slits" mask, mm (slits are 2 mm x 10 mm as in the thesis).
    pub slit_spacing_mm: f64,
    /// Expected signal photons in the whole histogram.
    pub photons: f64,
    /// Expected dark counts per pixel per bin.
    pub dark_per_bin: f64,
    /// True mu_a, 1/mm.
    pub mu_a: f64,
    /// True mu_s', 1/mm.
    pub mu_s_prime: f64,
    /// Refractive index of the slab.
    pub n: f64,
    /// Refractive index outside.
    pub n_outside: f64,
    /// Entry face to mask, mm.
    pub d1_mm: f64,
    /// Mask to exit face, mm.
    pub d2_mm: f64,
    /// Pixels per side.
    pub pixels: usize,
    /// Pixel pitch, mm.
    pub pitch_mm: f64,
    /// Time bins.
    pub bins: usize,
    /// Bin width, ps.
    pub bin_ps: f64,
    /// Leading edge of bin 0, ps.
    pub t0_ps: f64,
    /// Gaussian IRF FWHM, ps (0 = none).
    pub irf_fwhm_ps: f64,
    /// Gaussian spot illumination of this standard deviation (mm), centred on the field of
    /// view; uniform illumination when absent.
    pub spot_sigma_mm: Option<f64>,
    /// Random seed of the Poisson draw.
    pub seed: u64,
    /// The forward model the data are drawn from (on a finer time grid).
    pub model: ReconModel,
}

impl SynthScatter {
    /// The defaults of `synth scatter` (a 2 x 8 mm slab, mu_s' = 1/mm, an "A" mask, 1e7
    /// photons, the full-slab model with the extrapolated kernel) writing to `out`.
    pub fn defaults(out: &Path) -> Self {
        SynthScatter {
            out: out.to_owned(),
            mask: "a".into(),
            stroke_mm: 6.0,
            slit_spacing_mm: 10.0,
            photons: 1e7,
            dark_per_bin: 0.0,
            mu_a: 0.01,
            mu_s_prime: 1.0,
            n: 1.4,
            n_outside: 1.0,
            d1_mm: 8.0,
            d2_mm: 8.0,
            pixels: 32,
            pitch_mm: 1.5,
            bins: 64,
            bin_ps: 50.0,
            t0_ps: 0.0,
            irf_fwhm_ps: 150.0,
            spot_sigma_mm: None,
            seed: 1,
            model: ReconModel::default(),
        }
    }
}

fn check(name: &'static str, v: f64, ok: bool, what: &str) -> CaseResult<()> {
    if !v.is_finite() || !ok {
        return Err(flag(name, format!("--{name} {what}, got {v}")));
    }
    Ok(())
}

/// Writes a synthetic scatter folder; returns the mask.
pub fn write_scatter(a: &SynthScatter) -> CaseResult<Vec<f64>> {
    check("photons", a.photons, a.photons >= 0.0, "must be >= 0")?;
    check(
        "dark-per-bin",
        a.dark_per_bin,
        a.dark_per_bin >= 0.0,
        "must be >= 0",
    )?;
    check("mu-a", a.mu_a, a.mu_a >= 0.0, "must be >= 0 /mm")?;
    check(
        "mu-s-prime",
        a.mu_s_prime,
        a.mu_s_prime > 0.0,
        "must be > 0 /mm",
    )?;
    if a.pixels < 2 || a.bins < 4 {
        return Err(flag(
            "pixels",
            "--pixels must be >= 2 and --bins >= 4".to_owned(),
        ));
    }
    let scene = ScatterScene {
        sensor: Sensor {
            pixel_pitch_mm: a.pitch_mm,
            bin_width_ps: a.bin_ps,
            t0_ps: a.t0_ps,
            irf: if a.irf_fwhm_ps > 0.0 {
                Irf::Gaussian {
                    fwhm_ps: a.irf_fwhm_ps,
                }
            } else {
                Irf::None
            },
            // drawn from the model itself: Poisson counts about the exact expectation
            replay_effective_photons: None,
            replay_variance_coefficients: None,
        },
        medium: Medium {
            n: a.n,
            n_outside: a.n_outside,
            d1_mm: a.d1_mm,
            d2_mm: a.d2_mm,
            mask_outside_fov: MaskOutsideFov::Opaque,
        },
        illumination: match a.spot_sigma_mm {
            None => Illumination::Uniform,
            Some(sigma_mm) => Illumination::Gaussian {
                sigma_mm,
                center_mm: None,
            },
        },
        truth: Some(Truth {
            mu_a_per_mm: Some(a.mu_a),
            mu_s_prime_per_mm: Some(a.mu_s_prime),
            mask: Some(PathBuf::from("mask.npy")),
        }),
    };
    // Validate through the same parser the reconstruction uses.
    allphotons_config::parse_scatter_scene(&scene.to_toml_string(), Path::new("synth scene"))
        .map_err(CaseError::Scene)?;
    let (ny, nx) = (a.pixels, a.pixels);
    let m: Vec<f64> = match a.mask.as_str() {
        "a" | "A" => mask(
            MaskShape::LetterA {
                stroke_mm: a.stroke_mm,
            },
            ny,
            nx,
            a.pitch_mm,
        ),
        "wedge" => mask(
            MaskShape::Wedge {
                stroke_mm: a.stroke_mm,
            },
            ny,
            nx,
            a.pitch_mm,
        ),
        "slits" => mask(
            MaskShape::TwoSlits {
                spacing_mm: a.slit_spacing_mm,
                width_mm: 2.0,
                length_mm: 10.0,
            },
            ny,
            nx,
            a.pitch_mm,
        ),
        path => {
            let arr = folder::load_mask(Path::new(path))?;
            if arr.dim() != (ny, nx) {
                return Err(CaseError::MaskShape {
                    path: path.to_owned(),
                    shape: arr.dim(),
                    expected: (ny, nx),
                });
            }
            arr.iter().cloned().collect()
        }
    };
    // Synthesise on a finer time grid than reconstruction uses, to avoid the inverse crime.
    let model = a.model;
    let fine = ReconModel {
        tsub: model.tsub.max(8),
        ..model
    };
    let slab = slab_scene(&scene, None, None, (ny, nx, a.bins), &fine)?;
    let forward = Forward::new(slab);
    let spec = SynthSpec {
        mu_a: a.mu_a,
        mu_s_prime: a.mu_s_prime,
        photons: a.photons,
        dark_per_bin: a.dark_per_bin,
    };
    let expected = expected_counts(&forward, &m, &spec);
    let mut rng = rand::rngs::StdRng::seed_from_u64(a.seed);
    let counts = poisson_draw(&expected, &mut rng);
    let hist = from_tyx(&counts, ny, nx, a.bins);
    let mask_arr = Array2::from_shape_vec((ny, nx), m.clone())?;
    folder::write_measurement(
        &a.out,
        &scene,
        hist.view(),
        &[("mask.npy", mask_arr.view())],
    )?;
    Ok(m)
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
    /// Every file read, in the order read (for the result's provenance).
    pub files: Vec<PathBuf>,
}

/// Reads `wall_points.npy`: rows x columns x 3 float64, metres (may be negative).
fn read_wall_points(path: &Path) -> CaseResult<Array3<f64>> {
    let a = npy::read_signed_array3(path, "wall points")?;
    if a.dim().2 != 3 {
        return Err(CaseError::Folder {
            path: path.to_owned(),
            message: format!(
                "last axis has {} entries; wall points need 3 (x, y, z in metres)",
                a.dim().2
            ),
        });
    }
    Ok(a)
}

/// A default hidden volume: the wall's extent plus half of it on every side laterally, and from
/// 5 mm to max(1 m, 2 x extent) in front, when the wall normal is along a coordinate axis.
fn default_volume(wall: &Wall) -> CaseResult<HiddenVolume> {
    let n = wall.mean_normal();
    let axis = (0..3)
        .max_by(|&a, &b| n[a].abs().total_cmp(&n[b].abs()))
        .unwrap_or(2);
    if n[axis].abs() < 0.99 {
        return Err(CaseError::NoDefaultVolume { normal: n });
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
pub fn load_case(folder: &Path) -> CaseResult<TagCase> {
    let scene_path = folder.join("scene.toml");
    let text = match std::fs::read_to_string(&scene_path) {
        Ok(text) => text,
        Err(error) => {
            return Err(CaseError::SceneFile {
                path: scene_path,
                error,
            })
        }
    };
    let scene = parse_tag_scene(&text, &scene_path).map_err(CaseError::Scene)?;
    let image_path = folder.join("image.npy");
    let image = npy::read_array2(&image_path, "image")?;
    let files = vec![scene_path.clone(), image_path.clone()];
    complete_case(folder, scene, scene_path, image, &image_path, files)
}

/// A tag case given in memory (the Python package's `localize`): the scene's text, with
/// `scene_path` naming it in messages (the file it came from, or a stand-in), and the image
/// (rows x columns) named `image_name` in messages, checked as a folder's `image.npy` is;
/// files the scene names (wall points, gain) are read relative to `dir`. `files` lists what was
/// read from disk (the scene's file first, when it came from one).
pub fn case_from_parts(
    dir: &Path,
    scene_text: &str,
    scene_path: &Path,
    image: Array2<f64>,
    image_name: &Path,
    files: Vec<PathBuf>,
) -> CaseResult<TagCase> {
    let scene = parse_tag_scene(scene_text, scene_path).map_err(CaseError::Scene)?;
    npy::check_array2(image_name, "image", &image)?;
    complete_case(dir, scene, scene_path.to_owned(), image, image_name, files)
}

/// The wall, gain and hidden volume of a tag case whose scene and image are read.
fn complete_case(
    folder: &Path,
    scene: TagScene,
    scene_path: PathBuf,
    image: Array2<f64>,
    image_path: &Path,
    mut files: Vec<PathBuf>,
) -> CaseResult<TagCase> {
    let (rows, cols) = image.dim();
    let normal = scene.normal;
    let wall = match &scene.geometry {
        WallGeometry::Points(p) => {
            let path = folder.join(p);
            files.push(path.clone());
            let pts = read_wall_points(&path)?;
            let (r, c, _) = pts.dim();
            if (r, c) != (rows, cols) {
                return Err(CaseError::Folder {
                    message: format!(
                        "wall points are {r} x {c} pixels but {} is {rows} x {cols}; they must \
                         match pixel for pixel",
                        image_path.display()
                    ),
                    path,
                });
            }
            let points: Vec<Vec3> = pts
                .outer_iter()
                .flat_map(|row| {
                    row.outer_iter()
                        .map(|p| [p[0], p[1], p[2]])
                        .collect::<Vec<_>>()
                })
                .collect();
            Wall::new(rows, cols, points, Normals::Uniform(normal))
        }
        WallGeometry::Grid {
            origin_m,
            u_step_m,
            v_step_m,
        } => Wall::planar(rows, cols, *origin_m, *u_step_m, *v_step_m, normal),
        _ => {
            return Err(CaseError::Folder {
                path: scene_path,
                message: "unsupported wall geometry".to_owned(),
            })
        }
    }
    .map_err(|error| CaseError::SceneKey {
        path: scene_path.clone(),
        key: "[wall]",
        error,
    })?;
    let wall = match &scene.gain {
        Some(g) => {
            let path = folder.join(g);
            files.push(path.clone());
            let gain = npy::read_array2(&path, "gain")?;
            if gain.dim() != (rows, cols) {
                return Err(CaseError::Folder {
                    message: format!("gain is {:?} but the image is {rows} x {cols}", gain.dim()),
                    path,
                });
            }
            wall.with_gain(gain.iter().copied().collect())
                .map_err(|error| CaseError::Gain { path, error })?
        }
        None => wall,
    };
    let volume = match scene.hidden_volume {
        Some((min, max)) => HiddenVolume { min, max },
        None => default_volume(&wall)?,
    };
    if let Err(error) = volume.validate(&wall) {
        return Err(CaseError::SceneKey {
            path: scene_path,
            key: "[localize] hidden_volume_min_m / hidden_volume_max_m",
            error,
        });
    }
    Ok(TagCase {
        scene,
        wall,
        image: image.iter().copied().collect(),
        volume,
        files,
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
    // The room search: as asked for, or, where scene.toml neither asks nor describes a
    // reflector, as the room gate decides.
    match case.scene.learned_reflectors {
        Some(n) => o.learned_reflectors = n,
        None => {
            o.room_gate = case.scene.floor.is_none() && case.scene.reflectors.is_empty();
        }
    }
    o.floor = case.scene.floor.map(|f| FloorPlane {
        centre: f.centre_m,
        normal: f.normal,
        half_size: f.half_size_m,
        patches: f.patches,
    });
    o.reflectors = case
        .scene
        .reflectors
        .iter()
        .map(|r| Reflector {
            name: r.name.clone(),
            centre: r.centre_m,
            normal: r.normal,
            half_size: r.half_size_m,
            patches: r.patches,
        })
        .collect();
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

/// One tag of a result.json.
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
        // Every reflector of scene.toml ([localize.floor] first, named "floor"), its albedo
        // null when the chosen model has no second-bounce terms.
        "reflector_albedos": r.reflector_albedos.iter().map(|a| json!({
            "name": a.name, "albedo": a.albedo,
        })).collect::<Vec<_>>(),
        // Reflectors of unknown pose the room search learned (`[localize] learned_reflectors`):
        // which edge of the wall, how far beyond its outermost pixel centres, the albedo.
        "learned_reflectors": r.learned_reflectors.iter().map(|l| json!({
            "side": l.side.name(), "offset_m": l.offset_m, "albedo": l.albedo,
            "centre_m": l.reflector.centre, "normal": l.reflector.normal,
            "half_size_m": l.reflector.half_size,
        })).collect::<Vec<_>>(),
        // The room gate (scene.toml without reflectors or `learned_reflectors`): whether it
        // ran, its statistics against their thresholds, whether it fired (the room search
        // then ran) and the plane that gained most.
        "room_gate": match &r.room_gate {
            Some(g) => json!({
                "ran": true, "fired": g.fired,
                "statistic": g.statistic, "threshold": g.threshold,
                "added": g.added, "added_threshold": g.added_threshold,
                "side": g.side.map(|s| s.name()), "offset_m": g.offset_m,
            }),
            None => json!({ "ran": false }),
        },
        "criterion": "bic",
        "criteria": r.candidates.iter().map(|c| json!({
            "k": c.k, "background": c.background.name(), "floor": c.floor,
            "learned_reflectors": c.learned_reflectors, "n_params": c.n_params,
            "bic": c.criterion, "misfit": c.misfit, "converged": c.converged,
        })).collect::<Vec<_>>(),
        "best_per_k": r.best_per_k().iter().map(|c| json!({"k": c.k, "background": c.background.name(), "bic": c.criterion})).collect::<Vec<_>>(),
        "fits": r.fits,
        "iterations": r.iterations,
        "wall_time_s": wall_time_s,
    })
}

/// Which method localizes (`localize --method`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LocalizeMethod {
    /// Continuous Poisson maximum likelihood (Levenberg-Marquardt), K by BIC.
    Parametric,
    /// Voxel dictionary with orthogonal matching pursuit (the linear baseline).
    Omp,
    /// Voxel dictionary with non-negative least squares, neighbouring voxels merged into tags
    /// and their number chosen by BIC (a second linear baseline).
    Nnls,
}

impl LocalizeMethod {
    /// Every method, in the order the command line lists them.
    pub const ALL: [LocalizeMethod; 3] = [
        LocalizeMethod::Parametric,
        LocalizeMethod::Omp,
        LocalizeMethod::Nnls,
    ];

    /// The name result.json's `method` and `localize --method` use.
    pub fn name(self) -> &'static str {
        match self {
            LocalizeMethod::Parametric => "parametric",
            LocalizeMethod::Omp => "omp",
            LocalizeMethod::Nnls => "nnls",
        }
    }

    /// The method of a name given by [`LocalizeMethod::name`].
    pub fn from_name(name: &str) -> Option<LocalizeMethod> {
        Self::ALL.into_iter().find(|m| m.name() == name)
    }
}

/// A localization of a case: the result document (result.json less its `provenance`) and the
/// model image (row-major, the image's pixels).
#[derive(Debug, Clone)]
pub struct Localized {
    /// The result document.
    pub result: serde_json::Value,
    /// The fitted model's image, row-major.
    pub model: Vec<f64>,
}

/// Localizes the tags of `case` with `method`, trying at most `max_tags` tags, random starts
/// from `seed`: what `allphotons localize` writes as result.json (and the Python package's
/// `localize` returns), with `wall_time_s` counted from `started`.
pub fn localize_case(
    case: &TagCase,
    method: LocalizeMethod,
    max_tags: usize,
    seed: u64,
    started: std::time::Instant,
) -> CaseResult<Localized> {
    localize_case_beside(case, method, max_tags, seed, started, |_| ()).map(|(l, ())| l)
}

/// [`localize_case`], and `beside` called with the model image as soon as it is known: for the
/// parametric method on a second thread while the per-tag estimates (uncertainties and
/// resolution figures, a few refits per tag) are computed, so that drawing the model costs
/// no wall time of its own where a second core is free. Returns what `beside` returned.
pub fn localize_case_beside<R: Send>(
    case: &TagCase,
    method: LocalizeMethod,
    max_tags: usize,
    seed: u64,
    started: std::time::Instant,
    beside: impl FnOnce(&[f64]) -> R + Send,
) -> CaseResult<(Localized, R)> {
    match method {
        LocalizeMethod::Parametric => {
            let opts = options_for(case, max_tags, seed);
            let selected =
                select(&case.wall, &case.image, &opts).map_err(CaseError::Localization)?;
            let model = selected.model_image().to_vec();
            let (r, beside) = std::thread::scope(|s| {
                let drawn = s.spawn(|| beside(&model));
                let r = selected.finish();
                // A panic in `beside` is the caller's own; pass it on.
                let drawn = drawn
                    .join()
                    .unwrap_or_else(|panic| std::panic::resume_unwind(panic));
                (r, drawn)
            });
            let r = r.map_err(CaseError::Localization)?;
            Ok((
                Localized {
                    result: parametric_json(&r, started.elapsed().as_secs_f64()),
                    model,
                },
                beside,
            ))
        }
        LocalizeMethod::Omp | LocalizeMethod::Nnls => {
            let grid = omp_grid(case);
            let dict = VoxelDictionary::new(&case.wall, &grid, Background::Constant, 1)?;
            let noise = options_for(case, max_tags, seed).noise;
            let r = match method {
                LocalizeMethod::Omp => omp_localize(&dict, &case.image, max_tags, noise)?,
                _ => nnls_localize(&dict, &case.image, max_tags, noise)?,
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
                    reflectors: Vec::new(),
                    subpixel: 1,
                },
            )?;
            let counted = match method {
                LocalizeMethod::Omp => "atoms",
                _ => "tags",
            };
            let result = json!({
                "method": method.name(),
                "k": r.tags.len(),
                "atoms": r.atoms,
                "voxel_pitch_m": grid.pitch,
                "tags": r.tags.iter().map(|t| json!({"position_m": t.position, "intensity": t.intensity, "atoms": t.atoms, "uncertainty_m": grid.pitch.map(|p| p / 12f64.sqrt()), "low_confidence": false})).collect::<Vec<_>>(),
                "criterion": "bic",
                "criteria": r.criteria.iter().map(|(k, b)| json!({counted: k, "bic": b})).collect::<Vec<_>>(),
                "background": { "model": "constant", "coefficients": r.background_coefficients },
                "wall_time_s": started.elapsed().as_secs_f64(),
            });
            let beside = beside(&model);
            Ok((Localized { result, model }, beside))
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct SynthTags {
    /// Output folder.
    pub out: PathBuf,
    /// Number of tags (placed at random, at least 0.15 m apart) unless --positions is given.
    pub tags: usize,
    /// Tag positions "x,y,z;x,y,z" in metres (overrides --tags).
    pub positions: Option<String>,
    /// Expected photons in the whole image.
    pub photons: f64,
    /// Seed of the tag placement and of the Poisson draw.
    pub seed: u64,
    /// Constant background as a fraction of the mean tag signal per pixel.
    pub background: f64,
    /// Add light that reaches the wall after a bounce off a floor plane.
    pub clutter: bool,
    /// Floor albedo of the clutter term.
    pub clutter_albedo: f64,
    /// Floor height (y of the floor plane), metres.
    pub floor_y: f64,
    /// Add light that reaches the wall after a bounce off a side wall at this x (metres; its
    /// normal points into the room, its albedo is `clutter_albedo`), described in scene.toml as
    /// a `[[localize.reflector]]` named "side wall".
    pub side_wall_x: Option<f64>,
    /// Pixels per side.
    pub pixels: usize,
    /// Side of the square wall patch, metres.
    pub wall_size: f64,
    /// Write a planar grid into scene.toml instead of wall_points.npy.
    pub grid: bool,
}

impl SynthTags {
    /// A small case: 16 x 16 pixels over a 0.6 m wall, 1e6 photons, 1 % background, no
    /// clutter, seed 2, the tags at `positions` ("x,y,z;x,y,z", metres), written to `out`
    /// (`grid`: a planar grid in scene.toml instead of wall_points.npy). What the command's
    /// tests and the studies' small checks start from.
    pub fn small(out: PathBuf, positions: &str, grid: bool) -> Self {
        Self {
            out,
            tags: 1,
            positions: Some(positions.into()),
            photons: 1e6,
            seed: 2,
            background: 0.01,
            clutter: false,
            clutter_albedo: 0.5,
            floor_y: -0.35,
            side_wall_x: None,
            pixels: 16,
            wall_size: 0.6,
            grid,
        }
    }
}

fn parse_positions(s: &str) -> CaseResult<Vec<Vec3>> {
    s.split(';')
        .filter(|p| !p.trim().is_empty())
        .map(|p| {
            let v: Vec<f64> = p
                .split(',')
                .map(|x| x.trim().parse::<f64>())
                .collect::<Result<_, _>>()
                .map_err(|e| flag("positions", format!("--positions: {p:?} is not x,y,z: {e}")))?;
            if v.len() != 3 || v.iter().any(|x| !x.is_finite()) {
                return Err(flag(
                    "positions",
                    format!("--positions: {p:?} needs three finite numbers x,y,z"),
                ));
            }
            Ok([v[0], v[1], v[2]])
        })
        .collect()
}

/// Writes a synthetic tag folder; returns the true tags (intensities at the photon budget).
pub fn write_synth_tags(a: &SynthTags) -> CaseResult<Vec<Tag>> {
    use rand::{Rng, SeedableRng};
    if !(a.photons.is_finite() && a.photons > 0.0) {
        return Err(flag(
            "photons",
            format!("--photons must be > 0, got {}", a.photons),
        ));
    }
    if a.pixels < 4 || a.pixels > 512 {
        return Err(flag(
            "pixels",
            format!("--pixels must be 4 to 512, got {}", a.pixels),
        ));
    }
    if !(a.background >= 0.0 && a.background.is_finite()) {
        return Err(flag(
            "background",
            format!("--background must be >= 0, got {}", a.background),
        ));
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(a.seed);
    let half = 0.5 * a.wall_size;
    let positions = match &a.positions {
        Some(s) => parse_positions(s)?,
        None => {
            if a.tags == 0 || a.tags > 8 {
                return Err(flag(
                    "tags",
                    format!("--tags must be 1 to 8, got {}", a.tags),
                ));
            }
            let mut v: Vec<Vec3> = Vec::new();
            let mut tries = 0;
            while v.len() < a.tags {
                tries += 1;
                if tries > 100_000 {
                    return Err(flag(
                        "tags",
                        format!(
                            "cannot place {} tags 0.15 m apart on a {} m wall",
                            a.tags, a.wall_size
                        ),
                    ));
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
    if let Some(x) = a.side_wall_x {
        if !(x.is_finite() && x.abs() > half) {
            return Err(flag(
                "side-wall-x",
                format!("--side-wall-x must be outside the wall (|x| > {half} m), got {x}"),
            ));
        }
    }
    let side_wall = a.side_wall_x.map(|x| ReflectorClutter {
        reflector: Reflector {
            name: "side wall".into(),
            centre: [x, 0.0, 0.5],
            normal: [-x.signum(), 0.0, 0.0],
            half_size: [0.5, 0.5],
            patches: [32, 32],
        },
        albedo: a.clutter_albedo,
    });
    let signal = render(
        &wall,
        &Scene {
            tags: tags.clone(),
            background: Background::None,
            background_coefficients: vec![],
            clutter,
            reflectors: side_wall.iter().cloned().collect(),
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
    std::fs::create_dir_all(&a.out).map_err(|error| CaseError::Create {
        path: a.out.clone(),
        error,
    })?;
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
            reflectors: side_wall
                .iter()
                .map(|s| allphotons_config::ReflectorFile {
                    name: Some(s.reflector.name.clone()),
                    centre_m: Some(s.reflector.centre),
                    normal: Some(s.reflector.normal),
                    half_size_m: Some(allphotons_config::PerAxis::Each(s.reflector.half_size)),
                    patches: Some(allphotons_config::PerAxis::Each(s.reflector.patches)),
                })
                .collect(),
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
            clutter: Some(a.clutter || side_wall.is_some()),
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

#[cfg(test)]
mod tests {
    use super::*;

    fn synth(dir: &Path, positions: &str, grid: bool) -> Vec<Tag> {
        write_synth_tags(&SynthTags::small(dir.to_owned(), positions, grid)).unwrap()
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

    /// The room search's three settings: `learned_reflectors` unset with no reflector described
    /// turns the room gate on; `= 0` turns the search off; `= N` runs it always; unset beside
    /// a described reflector neither.
    #[test]
    fn learned_reflectors_unset_with_no_reflector_is_the_room_gate() {
        let tmp = tempfile::tempdir().unwrap();
        let case = tmp.path().join("case");
        synth(&case, "0.05,-0.02,0.3", false);
        let text = std::fs::read_to_string(case.join("scene.toml")).unwrap();
        let with = |extra: &str| {
            let edited = text.replace(
                "hidden_volume_max_m = [0.4, 0.4, 1.5]",
                &format!("hidden_volume_max_m = [0.4, 0.4, 1.5]\n{extra}"),
            );
            assert_ne!(edited, text, "the key is added");
            std::fs::write(case.join("scene.toml"), edited).unwrap();
            let o = options_for(&load_case(&case).unwrap(), 5, 0);
            (o.learned_reflectors, o.room_gate)
        };
        assert_eq!(with(""), (0, true));
        assert_eq!(with("learned_reflectors = 0"), (0, false));
        assert_eq!(with("learned_reflectors = 2"), (2, false));
        let floor = "[localize.floor]\ncentre_m = [0.0, -0.35, 0.5]\nnormal = [0, 1, 0]\nhalf_size_m = 0.5\npatches = 8";
        assert_eq!(with(floor), (0, false));
    }
}
