//! `allphotons synth ...`: synthetic measurement folders for tests and demos.

use std::path::{Path, PathBuf};

use allphotons_config::{Illumination, Irf, MaskOutsideFov, Medium, ScatterScene, Sensor, Truth};
use allphotons_recon::scatter::synth::{expected_counts, mask, poisson_draw, MaskShape, SynthSpec};
use allphotons_recon::scatter::Forward;
use clap::{Args, Subcommand};
use ndarray::Array2;
use rand::SeedableRng;

use super::scatter_setup::ModelFlags;
use allphotons_engine::scatter_setup::{from_tyx, slab_scene, ReconModel};
use allphotons_files::folder;

/// What to synthesise.
#[derive(Debug, Subcommand)]
pub enum SynthCommand {
    /// A through-scattering measurement folder (histogram.npy, scene.toml, mask.npy).
    Scatter(ScatterArgs),
    /// A tag-localization folder (image.npy, wall_points.npy or a planar grid, scene.toml with
    /// the truth), Poisson noise at a photon budget, optional background and floor clutter.
    Tags(super::localize::SynthTagsArgs),
}

/// Arguments of `synth scatter`.
#[derive(Debug, Clone, Args)]
pub struct ScatterArgs {
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Mask: "a", "wedge", "slits", or a path to a .npy / .png (0 = opaque, 1 = clear).
    #[arg(long, default_value = "a")]
    pub mask: String,
    /// Stroke width of the "a" and "wedge" masks, mm.
    #[arg(long, default_value_t = 6.0)]
    pub stroke_mm: f64,
    /// Centre spacing of the "slits" mask, mm (slits are 2 mm x 10 mm as in the thesis).
    #[arg(long, default_value_t = 10.0)]
    pub slit_spacing_mm: f64,
    /// Expected signal photons in the whole histogram.
    #[arg(long, default_value_t = 1e7)]
    pub photons: f64,
    /// Expected dark counts per pixel per bin.
    #[arg(long, default_value_t = 0.0)]
    pub dark_per_bin: f64,
    /// True mu_a, 1/mm.
    #[arg(long, default_value_t = 0.01)]
    pub mu_a: f64,
    /// True mu_s', 1/mm.
    #[arg(long, default_value_t = 1.0)]
    pub mu_s_prime: f64,
    /// Refractive index of the slab.
    #[arg(long, default_value_t = 1.4)]
    pub n: f64,
    /// Refractive index outside.
    #[arg(long, default_value_t = 1.0)]
    pub n_outside: f64,
    /// Entry face to mask, mm.
    #[arg(long, default_value_t = 8.0)]
    pub d1_mm: f64,
    /// Mask to exit face, mm.
    #[arg(long, default_value_t = 8.0)]
    pub d2_mm: f64,
    /// Pixels per side.
    #[arg(long, default_value_t = 32)]
    pub pixels: usize,
    /// Pixel pitch, mm.
    #[arg(long, default_value_t = 1.5)]
    pub pitch_mm: f64,
    /// Time bins.
    #[arg(long, default_value_t = 64)]
    pub bins: usize,
    /// Bin width, ps.
    #[arg(long, default_value_t = 50.0)]
    pub bin_ps: f64,
    /// Leading edge of bin 0, ps.
    #[arg(long, default_value_t = 0.0)]
    pub t0_ps: f64,
    /// Gaussian IRF FWHM, ps (0 = none).
    #[arg(long, default_value_t = 150.0)]
    pub irf_fwhm_ps: f64,
    /// Gaussian spot illumination of this standard deviation (mm), centred on the field of
    /// view; uniform illumination when absent.
    #[arg(long)]
    pub spot_sigma_mm: Option<f64>,
    /// Random seed of the Poisson draw.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    #[command(flatten)]
    pub model: ModelFlags,
}

impl ScatterArgs {
    /// The defaults (a 2 x 8 mm slab, mu_s' = 1/mm, an "A" mask, 1e7 photons) writing to `out`.
    pub fn defaults(out: &Path) -> Self {
        use clap::Parser;
        #[derive(Parser)]
        struct Wrap {
            #[command(flatten)]
            a: ScatterArgs,
        }
        Wrap::parse_from(["synth", "--out", &out.display().to_string()]).a
    }
}

fn check(name: &str, v: f64, ok: bool, what: &str) -> anyhow::Result<()> {
    if !v.is_finite() || !ok {
        anyhow::bail!("--{name} {what}, got {v}");
    }
    Ok(())
}

/// Writes a synthetic scatter folder; returns the mask.
pub fn write_scatter(a: &ScatterArgs) -> anyhow::Result<Vec<f64>> {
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
        anyhow::bail!("--pixels must be >= 2 and --bins >= 4");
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
    allphotons_config::parse_scatter_scene(&scene.to_toml_string(), Path::new("synth scene"))?;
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
                anyhow::bail!(
                    "mask {path} has shape {:?}, expected ({ny}, {nx}) to match --pixels",
                    arr.dim()
                );
            }
            arr.iter().cloned().collect()
        }
    };
    // Synthesise on a finer time grid than reconstruction uses, to avoid the inverse crime.
    let model = a.model.to_model()?;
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

/// Runs a `synth` subcommand.
pub fn run(command: SynthCommand) -> anyhow::Result<()> {
    match command {
        SynthCommand::Scatter(a) => {
            write_scatter(&a)?;
            println!("wrote {}", a.out.display());
            Ok(())
        }
        SynthCommand::Tags(a) => {
            let truth = super::localize::write_synth_tags(&a)?;
            for t in &truth {
                println!("tag at {:?} m, intensity {:.4e}", t.position, t.intensity);
            }
            println!("wrote {}", a.out.display());
            Ok(())
        }
    }
}
