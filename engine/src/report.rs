//! Reconstructions written to disk: a measurement folder to `result.json`, `target.npy` and
//! the PNGs (what `allphotons recon` prints), and a run's report (export the run, then
//! reconstruct it; `runs report ID` and `GET /api/runs/{id}/report/{file}`).

use std::path::{Path, PathBuf};
use std::time::Instant;

use allphotons_config::MaskOutsideFov;
use allphotons_files::chart::{self, Axis, Chart, Marker, Panel, Series};
use allphotons_files::provenance::Provenance;
use allphotons_files::{folder, npy, IoError};
use allphotons_recon::scatter::misfit::normal_upper_quantile;
use allphotons_recon::scatter::{
    reconstruct, Background, Forward, Lateral, MediumSolver, MisfitTest, ModelKind, RecError,
    Reconstruction, RecrossingTest, Settings, TargetSolver, Weights, RECROSSING_TOLERANCE,
};
use allphotons_runstore::{RunStore, RunStoreError};
use ndarray::Array2;
use serde_json::json;

use crate::chain::Chain;
use crate::scatter_setup::{measurement_scene, to_tyx, ReconModel, SceneError};

/// Why a reconstruction or a run's report could not be made. Each message names the folder,
/// file or run at fault; a cause is part of the message (not a `source`).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ReportError {
    /// A file could not be read or written (the files crate's error names it).
    #[error("{0}")]
    File(#[from] IoError),
    /// The folder's scene and the model do not make a numerical scene.
    #[error("{}: {error}", path.display())]
    Scene {
        /// The folder's `scene.toml`.
        path: PathBuf,
        /// Why.
        error: SceneError,
    },
    /// The model's settings are inconsistent.
    #[error("{0}")]
    Model(#[from] SceneError),
    /// The reconstruction refused the histogram.
    #[error("{}: {error}", path.display())]
    Reconstruct {
        /// The folder's `histogram.npy`.
        path: PathBuf,
        /// Why.
        error: RecError,
    },
    /// A known mask does not have the measurement's pixels.
    #[error(
        "{}: the known mask is {} x {}, the measurement has {rows} x {cols} pixels",
        path.display(),
        found.0,
        found.1
    )]
    KnownMaskShape {
        /// The mask's file.
        path: PathBuf,
        /// Its rows and columns.
        found: (usize, usize),
        /// The histogram's rows.
        rows: usize,
        /// Its columns.
        cols: usize,
    },
    /// A result array does not have the histogram's pixels (an internal fault, reported rather
    /// than written wrong).
    #[error("the reconstructed {what} has {found} values, not {rows} x {cols}")]
    ResultShape {
        /// Which array.
        what: &'static str,
        /// Its length.
        found: usize,
        /// The histogram's rows.
        rows: usize,
        /// Its columns.
        cols: usize,
    },
    /// The output folder could not be created.
    #[error("cannot create the output folder {}: {error}", path.display())]
    CreateOutput {
        /// The folder.
        path: PathBuf,
        /// The operating system's error.
        error: std::io::Error,
    },
    /// `result.json` could not be written.
    #[error("cannot write {}: {error}", path.display())]
    Write {
        /// The file.
        path: PathBuf,
        /// The operating system's error.
        error: std::io::Error,
    },
    /// The result document could not be encoded.
    #[error("{0}")]
    Encode(#[from] serde_json::Error),
    /// The run could not be exported from the store.
    #[error("{}", Chain(.0))]
    Store(#[from] RunStoreError),
    /// The exported run could not be reconstructed.
    #[error("reconstructing run {id} for its report: {error}")]
    Run {
        /// The run.
        id: String,
        /// Why.
        error: Box<ReportError>,
    },
}

/// What the functions of this module return.
pub type ReportResult<T> = Result<T, ReportError>;

/// What a finished reconstruction wrote.
#[derive(Debug)]
pub struct ReconOutput {
    /// The result document.
    pub result: serde_json::Value,
    /// The reconstruction itself.
    pub rec: Reconstruction,
}

fn describe_settings(s: &Settings) -> serde_json::Value {
    json!({
        "medium_solver": match s.medium { MediumSolver::Lm(_) => "lm", MediumSolver::RmsProp(_) => "rmsprop", _ => "other" },
        "target_solver": match s.target { TargetSolver::Admm { .. } => "admm", TargetSolver::Tikhonov => "tikhonov", _ => "other" },
        "admm_iterations": match s.target { TargetSolver::Admm { iterations } => Some(iterations), _ => None },
        "mu_a_estimate": s.mu_a_mode.name(),
        "weights": s.weights.name(),
        "weights_detail": weights_detail(&s.weights),
        "alternations": s.alternations,
        "mu_s_initial_per_mm": s.mu_s_initial,
        "misfit_false_alarm": s.misfit_false_alarm,
    })
}

/// The weights' fractions as numbers: `rule` and, for the relative rules, `l1`, `tv`,
/// `tikhonov` (the thesis's absolute values have no fractions).
fn weights_detail(w: &Weights) -> serde_json::Value {
    match *w {
        Weights::Relative { l1, tv, tikhonov }
        | Weights::Discrepancy { l1, tv, tikhonov }
        | Weights::Sure { l1, tv, tikhonov } => {
            json!({"rule": w.name(), "l1": l1, "tv": tv, "tikhonov": tikhonov})
        }
        _ => json!({"rule": w.name()}),
    }
}

/// The model-bias test for result.json.
pub fn describe_misfit_test(t: &MisfitTest) -> serde_json::Value {
    let finite = |v: f64| v.is_finite().then_some(v);
    json!({
        "statistic": finite(t.statistic),
        "sigma": finite(t.sigma),
        "dof": t.dof,
        "z": finite(t.z),
        "p_value": t.p_value,
        "false_alarm": t.false_alarm,
        "dispersion": t.dispersion,
        "variance_coefficients": t.coefficients,
        "biased": t.biased,
    })
}

/// The re-crossing test as result.json shows it.
pub fn describe_recrossing_test(t: &RecrossingTest) -> serde_json::Value {
    let finite = |v: f64| v.is_finite().then_some(v);
    json!({
        "mean_sheet": t.mean_sheet,
        "mu_s_prime_per_mm": t.mu_s_prime_per_mm,
        "mu_a_per_mm": t.mu_a_per_mm,
        "z_mu_s_prime": finite(t.z_mu_s_prime),
        "z_mu_a": finite(t.z_mu_a),
        "false_alarm": t.false_alarm,
        "tolerance": t.tolerance,
        "moved": t.moved,
        "biased": t.biased(),
    })
}

/// Whether a reconstruction fails either model-bias test (the misfit against the counting
/// noise, or the re-crossing test).
fn model_biased(rec: &Reconstruction) -> bool {
    rec.misfit_test.biased || rec.recrossing_test.as_ref().is_some_and(|r| r.biased())
}

/// How far a reconstruction is from passing: the largest of its tests' normal scores.
fn bias_score(rec: &Reconstruction) -> f64 {
    let recrossing = rec.recrossing_test.as_ref().map_or(f64::NEG_INFINITY, |r| {
        r.z_mu_s_prime.abs().max(r.z_mu_a.abs())
    });
    rec.misfit_test.z.max(recrossing)
}

/// Where a measurement's scene and histogram came from: named in the errors of a fit (a
/// folder's `scene.toml` and `histogram.npy`, or the stand-ins of an in-memory measurement).
#[derive(Debug, Clone, Copy)]
pub struct Sources<'a> {
    /// The scene's file (or what stands for it).
    pub scene: &'a Path,
    /// The histogram's file (or what stands for it).
    pub histogram: &'a Path,
}

/// A measurement folder's sources: its `scene.toml` and `histogram.npy`.
fn folder_sources(folder_path: &Path) -> (PathBuf, PathBuf) {
    (
        folder_path.join(folder::SCENE_FILE),
        folder_path.join(folder::HISTOGRAM_FILE),
    )
}

/// Loads, reconstructs and writes the outputs.
pub fn run_recon(
    folder_path: &Path,
    out: &Path,
    model: &ReconModel,
    settings: &Settings,
    known_mask: Option<&Path>,
) -> ReportResult<ReconOutput> {
    let m = folder::load_measurement(folder_path)?;
    let settings = with_known_mask(&m, settings, known_mask)?;
    let (scene, histogram) = folder_sources(folder_path);
    let f = fit_measurement(
        &m,
        Sources {
            scene: &scene,
            histogram: &histogram,
        },
        model,
        &settings,
    )?;
    write_outputs(&m, folder_path, out, f, known_mask)
}

/// `settings` with the mask in `known_mask` (a `.npy` or PNG of fraction clear, the
/// measurement's rows x columns) held in place of the reconstructed target
/// ([`Settings::known_mask`]); `settings` as they are without one.
fn with_known_mask(
    m: &folder::Measurement,
    settings: &Settings,
    known_mask: Option<&Path>,
) -> ReportResult<Settings> {
    let mut settings = settings.clone();
    if let Some(path) = known_mask {
        let mask = folder::load_mask(path)?;
        let (rows, cols, _) = m.histogram.dim();
        if mask.dim() != (rows, cols) {
            return Err(ReportError::KnownMaskShape {
                path: path.to_owned(),
                found: mask.dim(),
                rows,
                cols,
            });
        }
        settings.known_mask = Some(mask.iter().copied().collect());
    }
    Ok(settings)
}

/// The candidates of `--model auto`, in the order of the physics they leave out: the full
/// slab (exact without a mask; light crosses a mask once), then with a floor; the perforated
/// sheet (every crossing of the mask counted, solved exactly), then with a floor, zero-padded
/// where scene.toml says the mask is opaque beyond the field (`outside_opaque`: periodic, the
/// mask would repeat there, and light would come back round through its clear parts); last the
/// thesis model zero-padded, whose half slabs absorb every photon that returns to the mask
/// plane and which does not reduce to the full slab for a clear mask (mu_s' 15 % low on the
/// clear Monte Carlo slab): kept only where nothing better passes.
pub fn auto_candidates(base: &ReconModel, outside_opaque: bool) -> Vec<(ReconModel, Background)> {
    let with = |model: ModelKind, lateral: Lateral| ReconModel {
        model,
        lateral,
        ..*base
    };
    let sheet = if outside_opaque {
        Lateral::ZeroPadded
    } else {
        base.lateral
    };
    vec![
        (with(ModelKind::FullSlab, base.lateral), Background::Off),
        (with(ModelKind::FullSlab, base.lateral), Background::Uniform),
        (with(ModelKind::PerforatedSheet, sheet), Background::Off),
        (with(ModelKind::PerforatedSheet, sheet), Background::Uniform),
        (
            with(ModelKind::Thesis, Lateral::ZeroPadded),
            Background::Off,
        ),
    ]
}

/// `--model auto` on a measurement folder: [`fit_measurement_auto`], then the outputs written
/// as [`run_recon`] writes them.
pub fn run_recon_auto(
    folder_path: &Path,
    out: &Path,
    base: &ReconModel,
    settings: &Settings,
    known_mask: Option<&Path>,
) -> ReportResult<ReconOutput> {
    let m = folder::load_measurement(folder_path)?;
    let settings = with_known_mask(&m, settings, known_mask)?;
    let (scene, histogram) = folder_sources(folder_path);
    let f = fit_measurement_auto(
        &m,
        Sources {
            scene: &scene,
            histogram: &histogram,
        },
        base,
        &settings,
    )?;
    write_outputs(&m, folder_path, out, f, known_mask)
}

/// `--model auto`: fits [`auto_candidates`] from the simplest up and keeps the first whose
/// model-bias test passes (none flagged); when every one is flagged it keeps the one closest
/// to passing (lowest z) and says so in `low_confidence_reasons`. The result document gets
/// `model_choice`: every candidate fitted with its statistic, z, verdict and time, the one kept
/// and why.
pub fn fit_measurement_auto(
    m: &folder::Measurement,
    src: Sources<'_>,
    base: &ReconModel,
    settings: &Settings,
) -> ReportResult<Fitted> {
    let mut tried = Vec::new();
    let mut fits = Vec::new();
    let outside_opaque = m.scene.medium.mask_outside_fov != MaskOutsideFov::Clear;
    for (model, background) in auto_candidates(base, outside_opaque) {
        let s = Settings {
            background,
            ..settings.clone()
        };
        let f = fit_measurement(m, src, &model, &s)?;
        let t = &f.rec.misfit_test;
        let r = f.rec.recrossing_test.as_ref();
        let biased = model_biased(&f.rec);
        tried.push(json!({
            "model": model.model.name(),
            "lateral": model.lateral.name(),
            "background": background.name(),
            "statistic": t.statistic.is_finite().then_some(t.statistic),
            "z": t.z.is_finite().then_some(t.z),
            "recrossing_moved": r.map(|r| r.moved.clone()),
            "mu_s_prime_per_mm": f.rec.mu_s_prime,
            "mu_a_per_mm": f.rec.mu_a,
            "biased": biased,
            "wall_time_s": f.wall,
        }));
        let passed = !biased;
        tracing::info!(
            message = "Model candidate fitted.",
            model = model.model.name(),
            background = background.name(),
            z = t.z,
            recrossing_moved = ?r.map(|r| &r.moved),
            biased,
            wall_time_s = f.wall
        );
        fits.push((model, f));
        if passed {
            break;
        }
    }
    let passing = fits.iter().position(|(_, f)| !model_biased(&f.rec));
    let kept = passing.unwrap_or_else(|| {
        (0..fits.len())
            .min_by(|&a, &b| {
                let z = |i: usize| bias_score(&fits[i].1.rec);
                z(a).total_cmp(&z(b))
            })
            .expect("at least one candidate")
    });
    let dependence = model_dependence(&fits, kept);
    let (model, mut f) = fits.swap_remove(kept);
    let name = format!("{}/{}", model.model.name(), f.settings.background.name());
    f.rec.low_confidence.extend(dependence);
    let why = match passing {
        Some(_) => format!(
            "the simplest candidate whose model-bias test passes ({} tried)",
            tried.len()
        ),
        None => {
            let reason = format!(
                "model choice: every candidate failed the model-bias test; kept {name}, the \
                 closest to passing"
            );
            f.rec.low_confidence.push(reason);
            "no candidate passed; the one with the lowest z".to_owned()
        }
    };
    f.model_choice = Some(json!({ "candidates": tried, "kept": name, "why": why }));
    Ok(f)
}

/// Where candidates that the counts do not reject (their misfit test passed) disagree with the
/// one kept on a parameter, by more than its counting noise and the re-crossing test's
/// tolerance: the counts cannot decide between them, so the kept value rests on the choice of
/// model. One reason per parameter, naming every disagreeing candidate.
/// A parameter of a reconstruction with its 1-sigma, 1/mm.
type ValueAndSigma = fn(&Reconstruction) -> (f64, f64);

fn model_dependence(fits: &[(ReconModel, Fitted)], kept: usize) -> Vec<String> {
    let k = &fits[kept].1.rec;
    let critical = normal_upper_quantile(k.misfit_test.false_alarm / 4.0);
    let params: [(&str, ValueAndSigma, f64); 2] = [
        (
            "mu_s'",
            |r| (r.mu_s_prime, r.mu_s_prime_sigma_per_mm),
            RECROSSING_TOLERANCE[0],
        ),
        (
            "mu_a",
            |r| (r.mu_a, r.mu_a_sigma_per_mm),
            RECROSSING_TOLERANCE[1],
        ),
    ];
    let mut reasons = Vec::new();
    for (param, value, tolerance) in params {
        let (v, sv) = value(k);
        let others: Vec<String> = fits
            .iter()
            .enumerate()
            .filter(|&(i, (_, f))| i != kept && !f.rec.misfit_test.biased)
            .filter_map(|(_, (m, f))| {
                let (o, so) = value(&f.rec);
                let apart = (v - o).abs() > critical * sv.hypot(so)
                    && (v - o).abs() > tolerance * v.abs().max(o.abs());
                apart.then(|| {
                    format!(
                        "{}/{} {o:.4}/mm",
                        m.model.name(),
                        f.settings.background.name()
                    )
                })
            })
            .collect();
        if !others.is_empty() {
            reasons.push(format!(
                "model dependence in {param}: the counts fit equally well with {} as with the \
                 kept {v:.4}/mm, beyond the noise; which model the scene needs decides it",
                others.join(", ")
            ));
        }
    }
    reasons
}

/// One reconstruction of a loaded measurement, before anything is written: what result.json
/// is made from ([`result_document`], [`result_images`]), by `recon` and by the Python package
/// alike.
#[derive(Debug)]
pub struct Fitted {
    forward: Forward,
    /// The reconstruction.
    pub rec: Reconstruction,
    settings: Settings,
    wall: f64,
    model: ReconModel,
    model_choice: Option<serde_json::Value>,
}

/// Reconstructs a loaded measurement with one model; `src` names its scene and histogram in
/// the errors.
pub fn fit_measurement(
    m: &folder::Measurement,
    src: Sources<'_>,
    model: &ReconModel,
    settings: &Settings,
) -> ReportResult<Fitted> {
    let started = Instant::now();
    let scene = measurement_scene(m, model).map_err(|error| ReportError::Scene {
        path: src.scene.to_owned(),
        error,
    })?;
    let mut settings = settings.clone();
    let b = to_tyx(&m.histogram);
    // The counts' dispersion is a property of the data: 1 for a camera, 1 + counts / N_eff for
    // a histogram redrawn from replay data (scene.toml sensor.replay_effective_photons).
    settings.count_dispersion = m.scene.sensor.count_dispersion(b.iter().sum());
    settings.count_variance_coefficients = m
        .scene
        .sensor
        .replay_variance_coefficients
        .unwrap_or([1.0, 1.0]);
    let forward = Forward::new(scene);
    let rec = reconstruct(&forward, &b, &settings).map_err(|error| ReportError::Reconstruct {
        path: src.histogram.to_owned(),
        error,
    })?;
    let wall = started.elapsed().as_secs_f64();
    Ok(Fitted {
        forward,
        rec,
        settings,
        wall,
        model: *model,
        model_choice: None,
    })
}

/// The images of a reconstruction as result.json's `files` hold them (rows x columns):
/// `target`, `target_raw`, `time_averaged` and `early`.
#[derive(Debug, Clone)]
pub struct ResultImages {
    /// The reconstructed target (`target.npy`).
    pub target: Array2<f64>,
    /// The target before its last projection (`target_raw.npy`).
    pub target_raw: Array2<f64>,
    /// Photons per pixel over every bin (`time_averaged.npy`).
    pub time_averaged: Array2<f64>,
    /// Photons per pixel in the early gate (`early.npy`).
    pub early: Array2<f64>,
}

/// The images of `f` on `m`'s pixel grid.
pub fn result_images(m: &folder::Measurement, f: &Fitted) -> ReportResult<ResultImages> {
    let (ny, nx, _) = m.histogram.dim();
    let img = |what: &'static str, v: &[f64]| {
        Array2::from_shape_vec((ny, nx), v.to_vec()).map_err(|_| ReportError::ResultShape {
            what,
            found: v.len(),
            rows: ny,
            cols: nx,
        })
    };
    Ok(ResultImages {
        target: img("target", &f.rec.target)?,
        target_raw: img("raw target", &f.rec.target_raw)?,
        time_averaged: img("time-averaged image", &f.rec.time_averaged)?,
        early: img("early-photon image", &f.rec.early.frame)?,
    })
}

/// The files [`run_recon`] writes beside result.json (its `files`).
pub const RESULT_FILES: [&str; 12] = [
    "target.npy",
    "target_raw.npy",
    "time_averaged.npy",
    "early.npy",
    "target.png",
    "comparison.png",
    "curve.png",
    "convergence.png",
    "target.svg",
    "comparison.svg",
    "curve.svg",
    "convergence.svg",
];

/// The result document (result.json) of `f` on `m`: `extra_low_confidence` joins the fit's own
/// reasons (a run's export note), `files` lists what was written beside it.
pub fn result_document(
    m: &folder::Measurement,
    f: &Fitted,
    extra_low_confidence: &[String],
    provenance: &Provenance,
    files: &[&str],
) -> ReportResult<serde_json::Value> {
    let Fitted {
        forward,
        rec,
        settings,
        wall,
        model,
        model_choice,
    } = f;
    let wall = *wall;
    let mut low_confidence = rec.low_confidence.clone();
    low_confidence.extend(extra_low_confidence.iter().cloned());
    let (model_name, kernel_name) = model.names();
    let finite = |v: f64| v.is_finite().then_some(v);
    let result = json!({
        "provenance": provenance.to_json(),
        "folder": m.dir.display().to_string(),
        "mu_a_per_mm": rec.mu_a,
        "mu_s_prime_per_mm": rec.mu_s_prime,
        "mu_s_prime_sigma_per_mm": finite(rec.mu_s_prime_sigma_per_mm),
        "mu_a_sigma_per_mm": finite(rec.mu_a_sigma_per_mm),
        "weights_chosen": rec.weights_chosen.as_ref().map(|w| json!({
            "rule": settings.weights.name(),
            "scale": w.scale,
            "met": w.met,
            "evaluations": w.evaluations,
        })),
        "kernel": kernel_name,
        "model": model_name,
        "image_pairs": rec.image_pairs,
        "image_pairs_setting": model.images()?.describe(),
        "lateral": forward.grid().lateral.name(),
        "iterations": rec.iterations,
        "misfit": rec.relative_misfit,
        "misfit_poisson_expected": rec.poisson_misfit,
        "count_dispersion": rec.misfit_test.dispersion,
        "replay_effective_photons": m.scene.sensor.replay_effective_photons,
        "replay_variance_coefficients": m.scene.sensor.replay_variance_coefficients,
        "model_bias_test": describe_misfit_test(&rec.misfit_test),
        "recrossing_test": rec.recrossing_test.as_ref().map(describe_recrossing_test),
        "sheet_contrast": rec.sheet_contrast,
        // The file of a mask held in place of the target (`recon --known-mask`; the writer of
        // the result folder names it), `null` where the target was reconstructed.
        "known_mask": null,
        "wall_time_s": wall,
        "mu_a_estimates_per_mm": {
            "naive_slope": rec.mu_a_naive,
            "closed_form_corrected": rec.mu_a_closed_form_corrected,
            "model_corrected": rec.mu_a_model_corrected,
        },
        "mu_s_prime_history_per_mm": rec.mu_s_history,
        "closed_form_patterson": rec.closed_form.map(|c| json!({"mu_a_per_mm": c.mu_a, "mu_s_prime_per_mm": c.mu_s_prime, "t_max_ps": c.t_max_ps})),
        "amplitude": rec.amplitude,
        "background": settings.background.name(),
        "background_per_bin": rec.background_per_bin,
        "background_sigma_per_bin": rec.background_sigma_per_bin,
        "photons": rec.photons,
        "early_gate_last_bin": rec.early.gate,
        "low_confidence": !low_confidence.is_empty(),
        "low_confidence_reasons": low_confidence,
        "settings": describe_settings(settings),
        "warnings": m.warnings,
        "files": files,
    });
    let mut result = result;
    if let Some(choice) = model_choice {
        result["model_choice"] = choice.clone();
    }
    Ok(result)
}

/// Writes result.json (with the model choice of `--model auto` when there was one), the arrays
/// and the PNGs.
fn write_outputs(
    m: &folder::Measurement,
    folder_path: &Path,
    out: &Path,
    f: Fitted,
    known_mask: Option<&Path>,
) -> ReportResult<ReconOutput> {
    let nt = m.histogram.dim().2;
    // A folder exported from a run carries export.json: a damaged run log makes the result
    // low-confidence, whatever the fit says.
    let mut export_reasons = Vec::new();
    match allphotons_runstore::ExportNote::read(folder_path) {
        Ok(Some(note)) => export_reasons.extend(note.low_confidence_reasons),
        Ok(None) => {}
        Err(why) => export_reasons.push(format!("the run's export note is unusable: {why}")),
    }
    std::fs::create_dir_all(out).map_err(|error| ReportError::CreateOutput {
        path: out.to_owned(),
        error,
    })?;
    let images = result_images(m, &f)?;
    npy::write_npy(&out.join("target.npy"), &images.target)?;
    npy::write_npy(&out.join("target_raw.npy"), &images.target_raw)?;
    npy::write_npy(&out.join("time_averaged.npy"), &images.time_averaged)?;
    npy::write_npy(&out.join("early.npy"), &images.early)?;
    let (t, ta, e) = (&images.target, &images.time_averaged, &images.early);
    let target = Panel {
        title: "target",
        image: t.view(),
        unit: "T (relative)",
    };
    chart::write_panels(&out.join("target.png"), std::slice::from_ref(&target), 8)?;
    chart::write_panels(
        &out.join("comparison.png"),
        &[
            target.clone(),
            Panel {
                title: "time-averaged",
                image: ta.view(),
                unit: "counts / max (all bins)",
            },
            Panel {
                title: "early photons",
                image: e.view(),
                unit: "counts / max (early gate)",
            },
        ],
        8,
    )?;
    let (forward, rec) = (&f.forward, &f.rec);
    let times: Vec<f64> = (0..nt)
        .map(|i| forward.grid().bin_centre(i) / 1000.0)
        .collect();
    let curve = |ys: &[f64]| times.iter().copied().zip(ys.iter().copied()).collect();
    Chart::new(
        Axis::linear("time (ns)"),
        Axis::log("counts per bin (all pixels)"),
        720,
        400,
    )
    .with(Series {
        marker: None,
        ..Series::line(
            "data",
            curve(&rec.curves.data),
            [30, 30, 30],
            Marker::nth(0),
        )
    })
    .with(Series::line(
        "model fit",
        curve(&rec.curves.model),
        [200, 40, 40],
        Marker::nth(1),
    ))
    .write(&out.join("curve.png"))?;
    // mu_s' convergence: the estimate after each mu_s' / T alternation round.
    let rounds = (1..=rec.mu_s_history.len()).map(|r| r as f64);
    Chart::new(
        Axis::count("alternation round"),
        Axis::linear("mu_s' (1/mm)"),
        720,
        400,
    )
    .with(Series::line(
        "mu_s' after the round",
        rounds.zip(rec.mu_s_history.iter().copied()).collect(),
        [40, 80, 190],
        Marker::nth(0),
    ))
    .write(&out.join("convergence.png"))?;
    let mut provenance = Provenance::capture();
    for file in &m.files {
        provenance.add_input(file)?;
    }
    // The truth mask of a simulated folder is not read by the fit but scores it (IoU).
    provenance.add_inputs_present(&[&m.dir.join("mask.npy")])?;
    if let Some(path) = known_mask {
        provenance.add_input(path)?;
    }
    let mut result = result_document(m, &f, &export_reasons, &provenance, &RESULT_FILES)?;
    if let Some(path) = known_mask {
        result["known_mask"] = json!(path.display().to_string());
    }
    let text = serde_json::to_string_pretty(&result)?;
    std::fs::write(out.join("result.json"), text + "\n").map_err(|error| ReportError::Write {
        path: out.join("result.json"),
        error,
    })?;
    tracing::info!(
        message = "Reconstruction written.",
        folder = %m.dir.display(),
        out = %out.display(),
        model = f.model.names().0,
        mu_s_prime_per_mm = f.rec.mu_s_prime,
        mu_a_per_mm = f.rec.mu_a,
        low_confidence = result["low_confidence"].as_bool().unwrap_or(false),
        wall_time_s = f.wall
    );
    Ok(ReconOutput { result, rec: f.rec })
}

/// The report folder inside a run's folder.
pub const REPORT_DIR: &str = "report";

/// Exports run `id` into `out` and reconstructs it there (result.json, PNGs); returns the
/// result document with the run id added.
pub fn write_report(
    store: &RunStore,
    id: &str,
    out: &Path,
    model: &ReconModel,
    settings: &Settings,
) -> ReportResult<serde_json::Value> {
    store.export(id, out, None)?;
    let o = run_recon(out, out, model, settings, None).map_err(|error| ReportError::Run {
        id: id.to_owned(),
        error: Box::new(error),
    })?;
    let mut result = o.result;
    result["run_id"] = json!(id);
    let path = out.join("result.json");
    if let Err(error) = std::fs::write(&path, serde_json::to_string_pretty(&result)? + "\n") {
        return Err(ReportError::Write { path, error });
    }
    Ok(result)
}

/// What a run's report uses when nothing else is asked: the default model and method (as
/// `runs report ID` with no flags and the service's report endpoint).
pub fn default_report() -> (ReconModel, Settings) {
    (ReconModel::default(), Settings::default())
}

/// `recon --format nexus`: the measurement in `folder` and its reconstruction `o` as one
/// NeXus/HDF5 file `path` (`allphotons_files::nexus`; `/entry/result` holds mu_s' and mu_a in
/// 1/m with their one-sigma `_errors`, the background, the target image and the model), next
/// to result.json. The rig is unknown to a measurement folder; a run's own export
/// (`runs export ID --format nexus`) carries it.
pub fn write_result_nexus(
    folder_path: &Path,
    path: &Path,
    o: &ReconOutput,
) -> Result<(), ReportError> {
    use allphotons_files::nexus::{write_nexus, Instrument, NexusFile, ReconResult};
    let m = folder::load_measurement(folder_path)?;
    let (ny, nx, _) = m.histogram.dim();
    let rec = &o.rec;
    let target = Array2::from_shape_vec((ny, nx), rec.target.clone()).map_err(|_| {
        ReportError::ResultShape {
            what: "target",
            found: rec.target.len(),
            rows: ny,
            cols: nx,
        }
    })?;
    let finite = |v: f64| v.is_finite().then_some(v);
    let reasons = o.result["low_confidence_reasons"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|v| v.as_str().map(str::to_owned))
                .collect()
        })
        .unwrap_or_default();
    let background = o.result["background"].as_str().unwrap_or("off").to_owned();
    let file = NexusFile {
        title: format!("reconstruction of {}", folder_path.display()),
        counts: m.histogram.view(),
        scene: &m.scene,
        instrument: Instrument::default(),
        increments: None,
        result: Some(ReconResult {
            mu_s_prime_per_mm: rec.mu_s_prime,
            mu_s_prime_sigma_per_mm: finite(rec.mu_s_prime_sigma_per_mm),
            mu_a_per_mm: rec.mu_a,
            mu_a_sigma_per_mm: finite(rec.mu_a_sigma_per_mm),
            background_per_bin: (background != "off")
                .then(|| (rec.background_per_bin, finite(rec.background_sigma_per_bin))),
            background,
            target: target.view(),
            model: o.result["model"].as_str().unwrap_or("").to_owned(),
            low_confidence_reasons: reasons,
        }),
        start_time: None,
        end_time: None,
        provenance: o.result["provenance"].clone(),
        export_note: None,
    };
    write_nexus(path, &file)?;
    Ok(())
}
