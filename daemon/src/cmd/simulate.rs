//! `allphotons simulate ...`: Monte Carlo photon transport (`allphotons_sim_devices::mc`).
//!
//! `simulate mc` runs a slab (optionally with a mask sheet), prints the totals with their
//! standard errors, and with `--out DIR` writes the replay data (`photons.replay`) and a
//! measurement folder (`histogram.npy`, `scene.toml`, `mask.npy`) drawn from it.
//! `--json` keys: `reflectance` is the diffuse reflectance (the deterministic specular part is
//! `specular`), `transmittance` includes ballistic light, `absorbed` is the medium only (the mask
//! is `mask_absorbed`, photons stopped at the path cap `truncated`); the six sum to 1.
//! With `--layer2-mm` the slab is the first of two stacked layers (the second's coefficients
//! default to the first's); `--mask-depth-mm` then counts from the entry face of the stack.
//! `--out` keeps the photons leaving through both faces, so `simulate replay --face entry`
//! draws reflectance-geometry histograms.
//! `simulate replay` draws further measurement folders from a `photons.replay`.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Instant;

use allphotons_config::{Illumination, Irf, MaskOutsideFov, Medium, ScatterScene, Sensor, Truth};
use allphotons_recon::scatter::synth::{mask, MaskShape};
use allphotons_sim_devices::mc::{
    self, Absorption, Estimate, Layer, Mask, Outcome, Outside, Settings, Slab, Source,
};
use allphotons_sim_devices::replay::{Face, HistogramSpec, Replay, ReplayNoise};
use anyhow::Context;
use clap::{Args, Subcommand, ValueEnum};
use ndarray::Array2;
use serde_json::json;

use allphotons_files::folder;

use super::scatter_setup::SensorFlags;

/// What to simulate.
#[derive(Debug, Subcommand)]
pub enum SimulateCommand {
    /// Monte Carlo photon transport through a slab, optionally with a mask sheet inside.
    Mc(McArgs),
    /// Draw a measurement folder from replay data (any mu_a, photon budget, IRF, bins).
    Replay(ReplayArgs),
}

/// Arguments of `simulate replay`.
#[derive(Debug, Clone, Args)]
pub struct ReplayArgs {
    /// The replay data (photons.replay written by `simulate mc --out`).
    pub file: PathBuf,
    /// Output measurement folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Absorption coefficient, 1/mm, in every layer (default: the run's, per layer; any value
    /// after a white run).
    #[arg(long)]
    pub mu_a: Option<f64>,
    /// Which face's photons: "exit" (transmittance, a measurement folder) or "entry"
    /// (reflectance geometry: reflectance.npy, shape (y, x, t), pixels centred on the source
    /// axis; needs replay data written by this version's `simulate mc --out`).
    #[arg(long, value_enum, default_value_t = FaceArg::Exit)]
    pub face: FaceArg,
    /// Pixels per side (default: the mask's, else 32).
    #[arg(long)]
    pub pixels: Option<usize>,
    /// Pixel pitch, mm (default: the mask's, else 1.5).
    #[arg(long)]
    pub pitch_mm: Option<f64>,
    #[command(flatten)]
    pub sensor: SensorFlags,
    /// Expected counts in the whole histogram, Poisson (0 = noise-free expectation).
    #[arg(long, default_value_t = 1e7)]
    pub counts: f64,
    /// Seed of the Poisson draw.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

/// A face of the slab.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum FaceArg {
    /// The exit face (transmittance).
    Exit,
    /// The entry face (reflectance).
    Entry,
}

/// The light source on the entry face.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum SourceKind {
    /// A pencil beam at the centre.
    Pencil,
    /// A Gaussian spot (--sigma-mm).
    Gaussian,
    /// A wide uniform field (--field-mm).
    Plane,
}

/// Arguments of `simulate mc`. Optical coefficients in 1/mm, lengths in mm.
#[derive(Debug, Clone, Args)]
pub struct McArgs {
    /// Slab thickness, mm.
    #[arg(long)]
    pub slab_mm: f64,
    /// Absorption coefficient, 1/mm.
    #[arg(long)]
    pub mu_a: f64,
    /// Scattering coefficient, 1/mm.
    #[arg(long)]
    pub mu_s: f64,
    /// Henyey-Greenstein anisotropy g.
    #[arg(long)]
    pub g: f64,
    /// Refractive index of the slab.
    #[arg(long)]
    pub n: f64,
    /// Refractive index outside the faces.
    #[arg(long, default_value_t = 1.0)]
    pub n_outside: f64,
    /// Thickness of a second layer stacked behind the slab (the light enters the slab
    /// first), mm. Fresnel reflection and refraction at the interface where the indices differ.
    #[arg(long)]
    pub layer2_mm: Option<f64>,
    /// Absorption coefficient of the second layer, 1/mm (default: --mu-a).
    #[arg(long, requires = "layer2_mm")]
    pub layer2_mu_a: Option<f64>,
    /// Scattering coefficient of the second layer, 1/mm (default: --mu-s).
    #[arg(long, requires = "layer2_mm")]
    pub layer2_mu_s: Option<f64>,
    /// Henyey-Greenstein anisotropy of the second layer (default: --g).
    #[arg(long, requires = "layer2_mm")]
    pub layer2_g: Option<f64>,
    /// Refractive index of the second layer (default: --n).
    #[arg(long, requires = "layer2_mm")]
    pub layer2_n: Option<f64>,
    /// Mask sheet: "a", "wedge", "slits", or a .npy / .png file (0 = opaque, 1 = clear) of
    /// --pixels x --pixels.
    #[arg(long, requires = "mask_depth_mm")]
    pub mask: Option<String>,
    /// Entry face to mask plane, mm.
    #[arg(long)]
    pub mask_depth_mm: Option<f64>,
    /// Stroke width of the "a" and "wedge" masks, mm.
    #[arg(long, default_value_t = 6.0)]
    pub stroke_mm: f64,
    /// Centre spacing of the "slits" mask, mm (slits 2 mm x 10 mm as in the thesis).
    #[arg(long, default_value_t = 10.0)]
    pub slit_spacing_mm: f64,
    /// The mask sheet beyond the pixel grid is opaque (default) or clear.
    #[arg(long)]
    pub mask_outside_clear: bool,
    /// Light source.
    #[arg(long, value_enum, default_value_t = SourceKind::Pencil)]
    pub source: SourceKind,
    /// Gaussian spot standard deviation per axis, mm.
    #[arg(long, default_value_t = 2.0)]
    pub sigma_mm: f64,
    /// Half width of the square plane-wave field, mm (default: half the field of view plus
    /// twice the slab thickness).
    #[arg(long)]
    pub field_mm: Option<f64>,
    /// Photons to launch.
    #[arg(long)]
    pub photons: u64,
    /// Random seed (the result is the same for any --threads).
    #[arg(long)]
    pub seed: u64,
    /// Walk a scattering-only medium and apply mu_a afterwards as exp(-mu_a L) (white run).
    #[arg(long)]
    pub white: bool,
    /// Similarity relation: run isotropic scattering at the same mu_s' = mu_s (1 - g).
    #[arg(long)]
    pub similarity: bool,
    /// Stop photons whose path exceeds this, mm (default: the end of the time window when
    /// --out is given, else none).
    #[arg(long)]
    pub max_path_mm: Option<f64>,
    /// Worker threads (0 = all cores).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Write photons.replay and a measurement folder here.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Pixels per side of the camera (and of a named mask).
    #[arg(long, default_value_t = 32)]
    pub pixels: usize,
    /// Pixel pitch on the exit face (and of the mask), mm.
    #[arg(long, default_value_t = 1.5)]
    pub pitch_mm: f64,
    /// Time bins of the histogram.
    #[arg(long, default_value_t = 64)]
    pub bins: usize,
    /// Bin width, ps.
    #[arg(long, default_value_t = 50.0)]
    pub bin_ps: f64,
    /// Leading edge of bin 0, ps after the pulse enters the slab.
    #[arg(long, default_value_t = 0.0)]
    pub t0_ps: f64,
    /// Gaussian IRF FWHM of the histogram, ps (0 = none).
    #[arg(long, default_value_t = 150.0)]
    pub irf_fwhm_ps: f64,
    /// Expected counts in the whole histogram, drawn with Poisson noise (0 = write the
    /// noise-free expectation per launched photon).
    #[arg(long, default_value_t = 1e7)]
    pub counts: f64,
    /// No progress line on stderr.
    #[arg(long)]
    pub quiet: bool,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// The run's inputs, checked and converted.
pub struct Prepared {
    /// The medium (for a stack: the first layer with the stack's total thickness).
    pub slab: Slab,
    /// The layers, entry side first (one for a plain slab).
    pub layers: Vec<Layer>,
    /// The mask, if any.
    pub mask: Option<Mask>,
    /// The source.
    pub source: Source,
    /// How to run.
    pub settings: Settings,
}

fn named_mask(name: &str, a: &McArgs) -> anyhow::Result<Vec<f64>> {
    let (n, p) = (a.pixels, a.pitch_mm);
    Ok(match name {
        "a" | "A" => mask(
            MaskShape::LetterA {
                stroke_mm: a.stroke_mm,
            },
            n,
            n,
            p,
        ),
        "wedge" => mask(
            MaskShape::Wedge {
                stroke_mm: a.stroke_mm,
            },
            n,
            n,
            p,
        ),
        "slits" => mask(
            MaskShape::TwoSlits {
                spacing_mm: a.slit_spacing_mm,
                width_mm: 2.0,
                length_mm: 10.0,
            },
            n,
            n,
            p,
        ),
        path => {
            let arr = folder::load_mask(Path::new(path))?;
            if arr.dim() != (n, n) {
                anyhow::bail!(
                    "mask {path} has shape {:?}, expected ({n}, {n}) to match --pixels",
                    arr.dim()
                );
            }
            arr.iter().cloned().collect()
        }
    })
}

/// Checks the flags and builds the library's inputs.
pub fn prepare(a: &McArgs) -> anyhow::Result<Prepared> {
    if a.pixels == 0 || a.bins == 0 {
        anyhow::bail!("--pixels and --bins must be > 0");
    }
    if !(a.pitch_mm > 0.0 && a.pitch_mm.is_finite()) {
        anyhow::bail!("--pitch-mm must be > 0, got {}", a.pitch_mm);
    }
    let slab = Slab {
        thickness_mm: a.slab_mm,
        mu_a: a.mu_a,
        mu_s: a.mu_s,
        g: a.g,
        n: a.n,
        n_outside: a.n_outside,
    };
    slab.validate()
        .context("check --slab-mm, --mu-a, --mu-s, --g, --n, --n-outside")?;
    let mut layers = vec![slab.layer()];
    if let Some(t) = a.layer2_mm {
        let second = Layer {
            thickness_mm: t,
            mu_a: a.layer2_mu_a.unwrap_or(a.mu_a),
            mu_s: a.layer2_mu_s.unwrap_or(a.mu_s),
            g: a.layer2_g.unwrap_or(a.g),
            n: a.layer2_n.unwrap_or(a.n),
        };
        second
            .validate()
            .context("check --layer2-mm, --layer2-mu-a, --layer2-mu-s, --layer2-g, --layer2-n")?;
        layers.push(second);
    }
    let slab = Slab {
        thickness_mm: layers.iter().map(|l| l.thickness_mm).sum(),
        ..slab
    };
    let mask = match &a.mask {
        None => None,
        Some(name) => Some(Mask {
            depth_mm: a.mask_depth_mm.context("--mask needs --mask-depth-mm")?,
            pitch_mm: a.pitch_mm,
            rows: a.pixels,
            cols: a.pixels,
            transmission: named_mask(name, a)?,
            outside: if a.mask_outside_clear {
                Outside::Clear
            } else {
                Outside::Opaque
            },
        }),
    };
    let half_fov = 0.5 * a.pixels as f64 * a.pitch_mm;
    let source = match a.source {
        SourceKind::Pencil => Source::Pencil,
        SourceKind::Gaussian => Source::Gaussian {
            sigma_mm: a.sigma_mm,
        },
        SourceKind::Plane => Source::Uniform {
            half_width_mm: a.field_mm.unwrap_or(half_fov + 2.0 * a.slab_mm),
        },
    };
    let mut settings = Settings::new(a.photons, a.seed);
    settings.threads = a.threads;
    settings.absorption = if a.white {
        Absorption::White
    } else {
        Absorption::ImplicitCapture
    };
    settings.similarity = a.similarity;
    settings.record_transmitted = a.out.is_some();
    settings.record_reflected = a.out.is_some();
    // The window's end at the fastest layer's speed (lowest n): no photon inside the window
    // is cut.
    let n_min = layers.iter().map(|l| l.n).fold(f64::INFINITY, f64::min);
    settings.max_path_mm = a.max_path_mm.or_else(|| {
        a.out.as_ref().map(|_| {
            (a.t0_ps + a.bins as f64 * a.bin_ps + 3.0 * a.irf_fwhm_ps) * mc::C0_MM_PER_PS / n_min
        })
    });
    Ok(Prepared {
        slab,
        layers,
        mask,
        source,
        settings,
    })
}

/// Runs the Monte Carlo with a rate-limited progress line on stderr; returns the outcome and
/// the wall time in seconds.
pub fn run_mc(p: &Prepared, quiet: bool) -> anyhow::Result<(Outcome, f64)> {
    let start = Instant::now();
    let last = Mutex::new(Instant::now());
    let terminal = std::io::stderr().is_terminal();
    let progress = |pr: mc::Progress| {
        if quiet {
            return;
        }
        let mut last = last.lock().unwrap_or_else(|e| e.into_inner());
        if last.elapsed().as_secs_f64() < 1.0 && pr.photons_done < pr.photons_total {
            return;
        }
        *last = Instant::now();
        let s = start.elapsed().as_secs_f64().max(1e-9);
        let line = format!(
            "{:5.1} % {:.3e} photons, {:.3e} photons/s, {:.3e} scattering events/s",
            100.0 * pr.photons_done as f64 / pr.photons_total as f64,
            pr.photons_done as f64,
            pr.photons_done as f64 / s,
            pr.scattering_events as f64 / s
        );
        if terminal {
            eprint!("\r{line}");
            if pr.photons_done == pr.photons_total {
                eprintln!();
            }
        } else {
            eprintln!("{line}");
        }
    };
    let outcome = mc::run_stack_with_progress(
        &p.layers,
        p.slab.n_outside,
        p.mask.as_ref(),
        p.source,
        &p.settings,
        &progress,
    )?;
    Ok((outcome, start.elapsed().as_secs_f64()))
}

fn est(e: Estimate) -> serde_json::Value {
    json!({ "value": e.value, "stderr": e.stderr })
}

/// Writes photons.replay and the measurement folder.
fn write_out(dir: &Path, a: &McArgs, replay: &Replay) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let replay_path = dir.join("photons.replay");
    let file = std::fs::File::create(&replay_path)
        .with_context(|| format!("creating {}", replay_path.display()))?;
    replay
        .write_to(std::io::BufWriter::new(file))
        .with_context(|| format!("writing {}", replay_path.display()))?;
    let spec = HistogramSpec {
        rows: a.pixels,
        cols: a.pixels,
        pitch_mm: a.pitch_mm,
        bins: a.bins,
        bin_width_ps: a.bin_ps,
        t0_ps: a.t0_ps,
        mu_a: a.mu_a,
        irf_fwhm_ps: a.irf_fwhm_ps,
        counts: (a.counts > 0.0).then_some(a.counts),
        seed: a.seed,
    };
    write_folder(dir, replay, &spec, &replay.run_mu_a()).map(|_| ())
}

/// Draws a histogram of the exit face from `replay` at `mu_a` (per layer, or one for all) and
/// writes histogram.npy, scene.toml (and mask.npy). For a stack, scene.toml holds the first
/// layer's n and coefficients (the measurement folder describes one medium). Returns how the
/// histogram scatters as a Monte Carlo sample ([`Replay::noise`], recorded as
/// `sensor.replay_effective_photons` and `sensor.replay_variance_coefficients`).
fn write_folder(
    dir: &Path,
    replay: &Replay,
    spec: &HistogramSpec,
    mu_a: &[f64],
) -> anyhow::Result<ReplayNoise> {
    let cube = replay.histogram_of(spec, Face::Exit, mu_a)?;
    let noise = replay.noise(spec, Face::Exit, mu_a)?;
    let h = &replay.header;
    let slab_mm = h.slab.thickness_mm;
    let (d1, d2) = match &h.mask {
        Some(m) => (m.depth_mm, slab_mm - m.depth_mm),
        None => (0.5 * slab_mm, 0.5 * slab_mm),
    };
    // no mask at all: the mask plane is clear everywhere
    let outside_clear = h.mask.as_ref().is_none_or(|m| m.outside == Outside::Clear);
    let scene = ScatterScene {
        sensor: Sensor {
            pixel_pitch_mm: spec.pitch_mm,
            bin_width_ps: spec.bin_width_ps,
            t0_ps: spec.t0_ps,
            irf: if spec.irf_fwhm_ps > 0.0 {
                Irf::Gaussian {
                    fwhm_ps: spec.irf_fwhm_ps,
                }
            } else {
                Irf::None
            },
            // The cube's expectation is a Monte Carlo sample: record how many independent
            // photons stand behind it, so a reconstruction knows the counts' dispersion.
            replay_effective_photons: (noise.effective_photons > 0.0)
                .then_some(noise.effective_photons),
            replay_variance_coefficients: (noise.effective_photons > 0.0)
                .then_some(noise.variance_coefficients),
        },
        medium: Medium {
            n: h.slab.n,
            n_outside: h.slab.n_outside,
            d1_mm: d1,
            d2_mm: d2,
            mask_outside_fov: if outside_clear {
                MaskOutsideFov::Clear
            } else {
                MaskOutsideFov::Opaque
            },
        },
        illumination: match h.source {
            Source::Gaussian { sigma_mm } => Illumination::Gaussian {
                sigma_mm,
                center_mm: None,
            },
            // A pencil beam is a Gaussian spot far narrower than a pixel.
            Source::Pencil => Illumination::Gaussian {
                sigma_mm: 1e-3,
                center_mm: None,
            },
            _ => Illumination::Uniform,
        },
        truth: Some(Truth {
            mu_a_per_mm: Some(mu_a[0]),
            mu_s_prime_per_mm: Some(h.slab.mu_s_prime()),
            mask: h.mask.as_ref().map(|_| PathBuf::from("mask.npy")),
        }),
    };
    allphotons_config::parse_scatter_scene(&scene.to_toml_string(), Path::new("simulated scene"))?;
    let mask_arr = h
        .mask
        .as_ref()
        .map(|m| Array2::from_shape_vec((m.rows, m.cols), m.transmission.clone()))
        .transpose()?;
    let extra: Vec<(&str, ndarray::ArrayView2<'_, f64>)> =
        mask_arr.iter().map(|m| ("mask.npy", m.view())).collect();
    folder::write_measurement(dir, &scene, cube.view(), &extra)?;
    Ok(noise)
}

/// Runs a `simulate` subcommand.
pub fn run(command: SimulateCommand) -> anyhow::Result<()> {
    match command {
        SimulateCommand::Mc(a) => {
            let p = prepare(&a)?;
            let (outcome, wall) = run_mc(&p, a.quiet)?;
            let summary = json!({
                "reflectance": est(outcome.reflectance),
                "transmittance": est(outcome.transmittance),
                "absorbed": est(outcome.absorbed),
                "mask_absorbed": est(outcome.mask_absorbed),
                "truncated": est(outcome.truncated),
                "specular": outcome.specular,
                "photons": outcome.photons,
                "scattering_events": outcome.scattering_events,
                "scattering_events_per_s": outcome.scattering_events as f64 / wall,
                "photons_per_s": outcome.photons as f64 / wall,
                "detected": outcome.detected.len(),
                "reflected_recorded": outcome.reflected.len(),
                "layers": outcome.layers.len(),
                "wall_s": wall,
                "absorption": if a.white { "white" } else { "implicit-capture" },
                "similarity": a.similarity,
            });
            if let Some(dir) = &a.out {
                let replay = Replay::from_stack_run(
                    &p.layers,
                    p.slab.n_outside,
                    p.mask.as_ref(),
                    p.source,
                    &p.settings,
                    outcome.clone(),
                );
                write_out(dir, &a, &replay)?;
                std::fs::write(
                    dir.join("mc.json"),
                    serde_json::to_string_pretty(&summary)? + "\n",
                )
                .with_context(|| format!("writing {}", dir.join("mc.json").display()))?;
            }
            if a.json {
                println!("{}", serde_json::to_string_pretty(&summary)?);
            } else {
                let show = |name: &str, e: Estimate| {
                    println!("{name:<22} {:.6} +- {:.6}", e.value, e.stderr)
                };
                println!("specular reflectance   {:.6}", outcome.specular);
                show("diffuse reflectance", outcome.reflectance);
                show("transmittance", outcome.transmittance);
                show("absorbed (medium)", outcome.absorbed);
                show("absorbed (mask)", outcome.mask_absorbed);
                show("truncated (path cap)", outcome.truncated);
                println!(
                    "{} photons, {} scattering events in {wall:.2} s: {:.3e} photons/s, {:.3e} events/s",
                    outcome.photons,
                    outcome.scattering_events,
                    outcome.photons as f64 / wall,
                    outcome.scattering_events as f64 / wall
                );
                if let Some(dir) = &a.out {
                    println!(
                        "wrote {} (photons.replay, histogram.npy, scene.toml)",
                        dir.display()
                    );
                }
            }
            Ok(())
        }
        SimulateCommand::Replay(r) => {
            let file = std::fs::File::open(&r.file)
                .with_context(|| format!("opening {}", r.file.display()))?;
            let replay = Replay::read_from(std::io::BufReader::new(file))
                .with_context(|| format!("reading {}", r.file.display()))?;
            let h = &replay.header;
            let (pixels, pitch) = match &h.mask {
                Some(m) => (r.pixels.unwrap_or(m.rows), r.pitch_mm.unwrap_or(m.pitch_mm)),
                None => (r.pixels.unwrap_or(32), r.pitch_mm.unwrap_or(1.5)),
            };
            if let Some(m) = &h.mask {
                if (pixels, pixels) != (m.rows, m.cols) || pitch != m.pitch_mm {
                    anyhow::bail!(
                        "--pixels {pixels} --pitch-mm {pitch} differ from the run's mask grid ({} x {} of {} mm), \
                         which mask.npy and scene.toml must match; leave them out",
                        m.rows, m.cols, m.pitch_mm
                    );
                }
            }
            let mu_a = r.mu_a.map_or_else(|| replay.run_mu_a(), |m| vec![m]);
            let spec = HistogramSpec {
                rows: pixels,
                cols: pixels,
                pitch_mm: pitch,
                bins: r.sensor.bins,
                bin_width_ps: r.sensor.bin_ps,
                t0_ps: r.sensor.t0_ps,
                mu_a: mu_a[0],
                irf_fwhm_ps: r.sensor.irf_fwhm_ps,
                counts: (r.counts > 0.0).then_some(r.counts),
                seed: r.seed,
            };
            let (face, photons) = match r.face {
                FaceArg::Exit => {
                    let noise = write_folder(&r.out, &replay, &spec, &mu_a)
                        .with_context(|| format!("drawing from {}", r.file.display()))?;
                    if r.counts > 0.0 {
                        let effective = noise.effective_photons;
                        println!(
                            "{effective:.0} effective independent photons behind the histogram: \
                             {:.0} counts reuse each {:.1} times (dispersion {:.2}; bin \
                             correlation {:.3}, misfit variance coefficients {:.3?})",
                            r.counts,
                            r.counts / effective,
                            1.0 + r.counts / effective,
                            noise.bin_correlation,
                            noise.variance_coefficients
                        );
                    }
                    ("exit-face", replay.detected.len())
                }
                FaceArg::Entry => {
                    let cube = replay
                        .histogram_of(&spec, Face::Entry, &mu_a)
                        .with_context(|| format!("drawing from {}", r.file.display()))?;
                    std::fs::create_dir_all(&r.out)
                        .with_context(|| format!("creating {}", r.out.display()))?;
                    allphotons_files::npy::write_npy(&r.out.join("reflectance.npy"), &cube)?;
                    ("entry-face", replay.reflected.len())
                }
            };
            println!(
                "wrote {} from {photons} {face} of {} launched photons (mu_a = {mu_a:?} /mm)",
                r.out.display(),
                h.photons,
            );
            Ok(())
        }
    }
}
