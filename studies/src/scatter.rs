//! `allphotons bench scatter-pareto | scatter-photons | scatter-models | all-scatter`: the
//! scattering half of the speed / accuracy / model-choice study (issue 8). Each study writes a
//! CSV, PNG charts and a markdown summary into `--out`.
//!
//! - `scatter-pareto`: error in mu_s', mu_a and the target (IoU at half maximum, correlation
//!   against the mask) against wall time for each method and setting, on a synthetic case drawn
//!   from the full-slab model and on the shipped Monte Carlo folder.
//! - `scatter-photons`: accuracy against photon budget, drawn from the Monte Carlo replay data
//!   (not from any reconstruction model), with the low-confidence flags the code reports.
//! - `scatter-models`: kernel, forward model, lateral treatment and mu_a fitted or fixed, on
//!   Monte Carlo data (the "A" mask and the clear slab), and which is the simplest model whose
//!   misfit is within the noise.
//!
//! Times are wall times of in-process `reconstruct` calls (median of `--repeat`); the numbers
//! are figures, never asserted in tests.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use allphotons_recon::scatter::baseline::{closed_form, early_photons, time_averaged};
use allphotons_recon::scatter::estimate::{pixel_sum, Lm, RmsProp};
use allphotons_recon::scatter::metrics::{correlation, iou_half_max};
use allphotons_recon::scatter::{
    reconstruct, Background, Forward, MediumSolver, Reconstruction, Settings, TargetSolver,
};
use allphotons_sim_devices::replay::{Face, HistogramSpec, Replay};
use anyhow::Context;

use allphotons_engine::cases::{write_scatter, SynthScatter};
use allphotons_engine::report::{fit_measurement_auto, Sources};
use allphotons_engine::scatter_setup::ReconModel;
use allphotons_engine::scatter_setup::{from_tyx, measurement_scene, to_tyx};
use allphotons_files::chart::{Axis, Chart, Marker, Series};
use allphotons_files::folder::{self, Measurement};
use allphotons_recon::scatter::{KernelKind, Lateral, ModelKind};

use crate::table::{Cell, Row as TableRow, StudyTable};

const BLUE: [u8; 3] = [30, 70, 200];
const RED: [u8; 3] = [210, 40, 40];
const GREEN: [u8; 3] = [20, 150, 60];
const ORANGE: [u8; 3] = [230, 130, 0];
const PURPLE: [u8; 3] = [140, 50, 170];
const GREY: [u8; 3] = [110, 110, 110];

/// The lab's count rate used to turn photon budgets into acquisition times (1e7 counts =
/// 100 s, 5e3 counts = 50 ms).
const COUNTS_PER_S: f64 = 1e5;

/// Options of `bench scatter-pareto` (the flags of the same names).
#[derive(Debug, Clone, PartialEq)]
pub struct ParetoOptions {
    /// Output folder (CSV, PNG, markdown; the synthetic case goes to `case/` inside it).
    pub out: PathBuf,
    /// Repetitions per timing (the median is reported).
    pub repeat: usize,
    /// Photons of the synthetic case.
    pub photons: f64,
    /// Pixels per side of the synthetic case.
    pub pixels: usize,
    /// Time bins of the synthetic case.
    pub bins: usize,
    /// Monte Carlo measurement folder (with mask.npy and a [truth] table).
    pub mc_folder: PathBuf,
    /// Leave out the Monte Carlo folder.
    pub no_mc: bool,
    /// Only these methods (comma-separated names from the table; default all).
    pub only: Vec<String>,
}

/// Options of `bench scatter-photons` (the flags of the same names).
#[derive(Debug, Clone, PartialEq)]
pub struct PhotonsOptions {
    /// Output folder.
    pub out: PathBuf,
    /// Monte Carlo replay data.
    pub replay: PathBuf,
    /// Measurement folder whose scene.toml and mask.npy describe the replay data.
    pub folder: PathBuf,
    /// Expected counts in the whole cube (comma-separated).
    pub budgets: Vec<f64>,
    /// Poisson draws per budget (seeds 1..=N).
    pub draws: u64,
    /// Only these methods (comma-separated; default all).
    pub only: Vec<String>,
}

/// Options of `bench scatter-models` (the flags of the same names).
#[derive(Debug, Clone, PartialEq)]
pub struct ModelsOptions {
    /// Output folder.
    pub out: PathBuf,
    /// Monte Carlo folder with the "A" mask.
    pub mask_folder: PathBuf,
    /// Monte Carlo folder of the clear slab (no mask).
    pub clear_folder: PathBuf,
}

/// Options of `bench all-scatter` (the flags of the same names).
#[derive(Debug, Clone, PartialEq)]
pub struct AllScatterOptions {
    /// Output folder (docs/bench in the repository).
    pub out: PathBuf,
    /// Repetitions per timing in the Pareto study.
    pub repeat: usize,
}

/// What a method computes.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Kind {
    Recon,
    /// `--model auto`: the candidates from the simplest up, the first that passes kept (the
    /// method's model is the base the candidates take their kernel and lateral from).
    Auto,
    TimeAveraged,
    Early,
}

#[derive(Clone, Debug)]
struct Method {
    name: &'static str,
    what: &'static str,
    kind: Kind,
    model: ReconModel,
    settings: Settings,
    thesis: bool,
}

fn flags(model: ModelKind, kernel: KernelKind, lateral: Lateral) -> ReconModel {
    ReconModel {
        model,
        kernel,
        lateral,
        tsub: 4,
        image_pairs: None,
    }
}

/// The default model with the extrapolated kernel's image sum cut to `pairs` pairs.
fn pairs_flags(pairs: usize) -> ReconModel {
    ReconModel {
        image_pairs: Some(pairs),
        ..default_flags()
    }
}

fn default_flags() -> ReconModel {
    flags(
        ModelKind::FullSlab,
        KernelKind::Extrapolated,
        Lateral::Periodic,
    )
}

fn thesis_flags() -> ReconModel {
    flags(ModelKind::Thesis, KernelKind::Thesis, Lateral::Periodic)
}

fn with_admm(iterations: usize) -> Settings {
    Settings {
        target: TargetSolver::Admm { iterations },
        ..Settings::default()
    }
}

fn method(
    name: &'static str,
    what: &'static str,
    model: ReconModel,
    settings: Settings,
    thesis: bool,
) -> Method {
    Method {
        name,
        what,
        kind: Kind::Recon,
        model,
        settings,
        thesis,
    }
}

fn pareto_methods() -> Vec<Method> {
    use KernelKind as K;
    use Lateral as L;
    use ModelKind as M;
    let d = Settings::default;
    vec![
        method("thesis", "thesis as printed: RMSProp, naive mu_a, thesis weights, ADMM 50, 3 rounds; thesis model + kernel", thesis_flags(), Settings::thesis(), true),
        method("thesis-settings-default-model", "thesis preset on the default full-slab model, extrapolated kernel", default_flags(), Settings::thesis(), true),
        method("default", "LM, model-corrected mu_a, relative weights, ADMM 50 until mu_s' settles; full-slab, extrapolated, periodic", default_flags(), d(), false),
        method("default-rmsprop", "default with the thesis's RMSProp for mu_s'", default_flags(), Settings { medium: MediumSolver::RmsProp(RmsProp::default()), ..d() }, false),
        method("default-fit-mu-a", "default with LM fitting mu_a jointly", default_flags(), Settings { medium: MediumSolver::Lm(Lm { fit_mu_a: true, ..Lm::default() }), ..d() }, false),
        method("kernel-thesis", "default with the thesis kernel (zero boundary, 4 image terms)", flags(M::FullSlab, K::Thesis, L::Periodic), d(), false),
        method("model-thesis", "default with the thesis two-half-slab model", flags(M::Thesis, K::Extrapolated, L::Periodic), d(), false),
        method("model-thesis-padded", "default, thesis model, zero-padded lateral", flags(M::Thesis, K::Extrapolated, L::ZeroPadded), d(), false),
        method("padded", "default, zero-padded lateral convolutions", flags(M::FullSlab, K::Extrapolated, L::ZeroPadded), d(), false),
        method("pairs-1", "default with the extrapolated kernel's image sum cut to 1 pair (m = 0)", pairs_flags(1), d(), false),
        method("pairs-2", "default, 2 image pairs (m = 0, 1)", pairs_flags(2), d(), false),
        method("pairs-3", "default, 3 image pairs (m = -1..1)", pairs_flags(3), d(), false),
        method("pairs-4", "default, 4 image pairs (m = -1..2; the thesis kernel's count, here with the extrapolated boundary)", pairs_flags(4), d(), false),
        method("pairs-6", "default, 6 image pairs (m = -2..3)", pairs_flags(6), d(), false),
        method("admm-10", "default with 10 ADMM iterations per update", default_flags(), with_admm(10), false),
        method("admm-200", "default with 200 ADMM iterations per update", default_flags(), with_admm(200), false),
        method("tikhonov", "default with Tikhonov for T", default_flags(), Settings { target: TargetSolver::Tikhonov, ..d() }, false),
        method("background", "default with a uniform floor fitted jointly (`--background uniform`)", default_flags(), Settings { background: Background::Uniform, ..d() }, false),
        method("perforated-sheet", "the perforated sheet solved exactly as a black sheet (every crossing of the mask), zero-padded (the cases' masks are opaque beyond the field)", flags(M::PerforatedSheet, K::Extrapolated, L::ZeroPadded), d(), false),
        Method { kind: Kind::Auto, ..method("auto", "`--model auto`: full slab, then with a floor, the perforated sheet (without and with), the thesis model padded; the first whose model-bias tests pass kept", default_flags(), d(), false) },
        method("thesis-tikhonov", "thesis as printed, Tikhonov for T", thesis_flags(), Settings { target: TargetSolver::Tikhonov, ..Settings::thesis() }, true),
        Method { kind: Kind::TimeAveraged, ..method("time-averaged", "time-averaged frame; mu_s', mu_a from the closed form (Patterson)", default_flags(), d(), false) },
        Method { kind: Kind::Early, ..method("early-photons", "early-photon gate at 10 % of the peak; mu_s', mu_a from the closed form", default_flags(), d(), false) },
    ]
}

/// A measurement with its truth.
struct Case {
    name: String,
    m: Measurement,
    b: Vec<f64>,
    mask: Option<Vec<f64>>,
    mu_s: f64,
    mu_a: f64,
    /// Detected Monte Carlo photons behind the histogram (`mc.json`), when it came from a replay.
    mc_detected: Option<f64>,
    /// Effective independent photons behind the histogram (scene.toml
    /// `sensor.replay_effective_photons`), when it came from a replay.
    effective_photons: Option<f64>,
    /// Variance over mean of the counts about their exact expectation (1 + counts / N_eff for
    /// replay data, 1 for Poisson draws from a model).
    dispersion: f64,
    /// Variance coefficients of the replay noise (scene.toml
    /// `sensor.replay_variance_coefficients`; [1, 1] for Poisson draws).
    coefficients: [f64; 2],
}

fn load_case(name: &str, dir: &Path) -> anyhow::Result<Case> {
    let m = folder::load_measurement(dir)?;
    let truth = m
        .scene
        .truth
        .clone()
        .with_context(|| format!("{}: scene.toml has no [truth] table", dir.display()))?;
    let mask = match &truth.mask {
        Some(p) => Some(folder::load_mask(&dir.join(p))?.iter().cloned().collect()),
        None => None,
    };
    let b = to_tyx(&m.histogram);
    let mc_detected = std::fs::read_to_string(dir.join("mc.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|v| v["detected"].as_f64());
    let dispersion = m.scene.sensor.count_dispersion(b.iter().sum());
    Ok(Case {
        mc_detected,
        effective_photons: m.scene.sensor.replay_effective_photons,
        dispersion,
        coefficients: m
            .scene
            .sensor
            .replay_variance_coefficients
            .unwrap_or([1.0, 1.0]),
        name: name.to_string(),
        b,
        mask,
        mu_s: truth.mu_s_prime_per_mm.unwrap_or(f64::NAN),
        mu_a: truth.mu_a_per_mm.unwrap_or(f64::NAN),
        m,
    })
}

/// One evaluated method on one case.
#[derive(Clone, Debug)]
struct Row {
    case: String,
    method: String,
    photons: f64,
    wall_s: f64,
    mu_s: f64,
    mu_a: f64,
    mu_s_err: f64,
    mu_a_err: f64,
    iou: f64,
    corr: f64,
    misfit_ratio: f64,
    misfit_noise: f64,
    flags: String,
    /// Image pairs the model summed (0 for the baselines).
    image_pairs: usize,
    /// The counts' dispersion the model-bias test assumed.
    dispersion: f64,
    /// The model-bias statistic, sum (b - m)^2 / (dispersion sum m): 1 for a right model.
    bias_statistic: f64,
    /// Its standard deviation under a right model.
    bias_sigma: f64,
    /// Its normal score.
    bias_z: f64,
    /// Whether the reconstruction flagged model bias.
    biased: bool,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn rel(est: f64, truth: f64) -> f64 {
    ((est - truth) / truth).abs()
}

/// Relative spread of the misfit ratio expected from Poisson noise alone: for Poisson counts
/// var((b - m)^2) = 2 m^2 + m, so the misfit / Poisson-misfit ratio scatters by
/// sqrt(sum(2 b^2 + b)) / sum(b).
fn misfit_noise(b: &[f64]) -> f64 {
    let s: f64 = b.iter().sum();
    b.iter().map(|v| 2.0 * v * v + v).sum::<f64>().sqrt() / s.max(1e-300)
}

fn evaluate(case: &Case, b: &[f64], m: &Method, repeat: usize) -> anyhow::Result<Row> {
    let scene = measurement_scene(&case.m, &m.model)?;
    let npix = scene.grid.ny * scene.grid.nx;
    let (bin_ps, t0_ps) = (scene.grid.bin_ps, scene.grid.t0_ps);
    let thick = scene.d1_mm + scene.d2_mm;
    let photons: f64 = b.iter().sum();
    let mut times = Vec::new();
    let mut row = Row {
        case: case.name.clone(),
        method: m.name.to_string(),
        photons,
        wall_s: 0.0,
        mu_s: f64::NAN,
        mu_a: f64::NAN,
        mu_s_err: f64::NAN,
        mu_a_err: f64::NAN,
        iou: f64::NAN,
        corr: f64::NAN,
        misfit_ratio: f64::NAN,
        misfit_noise: misfit_noise(b),
        flags: String::new(),
        image_pairs: 0,
        dispersion: case.dispersion,
        bias_statistic: f64::NAN,
        bias_sigma: f64::NAN,
        bias_z: f64::NAN,
        biased: false,
    };
    let settings = Settings {
        count_dispersion: case.dispersion,
        count_variance_coefficients: case.coefficients,
        ..m.settings.clone()
    };
    let mut image = Vec::new();
    // the row's figures from a reconstruction; its target is the image
    let take = |row: &mut Row, r: Reconstruction| -> Vec<f64> {
        row.mu_s = r.mu_s_prime;
        row.mu_a = r.mu_a;
        row.misfit_ratio = r.relative_misfit / r.poisson_misfit;
        row.flags = r.low_confidence.join("; ");
        row.image_pairs = r.image_pairs;
        row.bias_statistic = r.misfit_test.statistic;
        row.bias_sigma = r.misfit_test.sigma;
        row.bias_z = r.misfit_test.z;
        row.biased = r.misfit_test.biased;
        r.target
    };
    for _ in 0..repeat.max(1) {
        let t = Instant::now();
        match m.kind {
            Kind::Recon => {
                // The forward model is built inside the timing: its kernel cache is part of the cost.
                let forward = Forward::new(scene.clone());
                let r = reconstruct(&forward, b, &settings)?;
                times.push(t.elapsed().as_secs_f64());
                image = take(&mut row, r);
            }
            Kind::Auto => {
                // the measurement with these counts (a budget's draw in the photons study)
                let mut measured = case.m.clone();
                let (ny, nx, nt) = case.m.histogram.dim();
                measured.histogram = from_tyx(b, ny, nx, nt);
                let dir = &case.m.dir;
                let (scene_file, histogram_file) = (
                    dir.join(folder::SCENE_FILE),
                    dir.join(folder::HISTOGRAM_FILE),
                );
                let sources = Sources {
                    scene: &scene_file,
                    histogram: &histogram_file,
                };
                let fitted = fit_measurement_auto(&measured, sources, &m.model, &settings)?;
                times.push(t.elapsed().as_secs_f64());
                image = take(&mut row, fitted.rec);
            }
            Kind::TimeAveraged | Kind::Early => {
                let forward = Forward::new(scene.clone());
                let img = if m.kind == Kind::TimeAveraged {
                    time_averaged(b, npix)
                } else {
                    early_photons(b, npix, m.settings.early_fraction).frame
                };
                let cf = closed_form(
                    &pixel_sum(b, npix),
                    bin_ps,
                    t0_ps,
                    thick,
                    &forward.optics(0.0, 1.0),
                );
                times.push(t.elapsed().as_secs_f64());
                if let Some(cf) = cf {
                    row.mu_s = cf.mu_s_prime;
                    row.mu_a = cf.mu_a;
                } else {
                    row.flags = "closed form found no peak".to_string();
                }
                image = img;
            }
        }
    }
    row.wall_s = median(times);
    row.mu_s_err = rel(row.mu_s, case.mu_s);
    row.mu_a_err = rel(row.mu_a, case.mu_a);
    if let Some(mask) = &case.mask {
        row.iou = iou_half_max(&image, mask);
        row.corr = correlation(&image, mask);
    }
    Ok(row)
}

/// The columns of the scatter studies' CSVs (`pareto.csv`, `photons.csv`, `models.csv`) and
/// the units of their values.
const COLUMNS: [(&str, &str); 19] = [
    ("case", ""),
    ("method", ""),
    ("photons", "counts"),
    ("wall_s", "s"),
    ("mu_s_prime", "1/mm"),
    ("mu_a", "1/mm"),
    ("mu_s_prime_rel_err", ""),
    ("mu_a_rel_err", ""),
    ("iou", ""),
    ("correlation", ""),
    ("misfit_over_poisson", ""),
    ("misfit_noise", ""),
    ("low_confidence", ""),
    ("image_pairs", ""),
    ("count_dispersion", ""),
    ("bias_statistic", ""),
    ("bias_sigma", ""),
    ("bias_z", ""),
    ("model_bias", ""),
];

/// The rows as the study table behind the CSV, the markdown tables and the charts.
fn table(rows: &[Row]) -> StudyTable {
    let mut t = StudyTable::new(&COLUMNS);
    let num = |v: f64, digits: usize| Cell::num(v, format!("{v:.digits$}"));
    for r in rows {
        t.push(vec![
            Cell::text(&r.case),
            Cell::text(&r.method),
            num(r.photons, 0),
            num(r.wall_s, 4),
            num(r.mu_s, 5),
            num(r.mu_a, 6),
            num(r.mu_s_err, 4),
            num(r.mu_a_err, 4),
            num(r.iou, 4),
            num(r.corr, 4),
            num(r.misfit_ratio, 4),
            num(r.misfit_noise, 4),
            Cell::quoted(&r.flags),
            Cell::num(r.image_pairs as f64, r.image_pairs.to_string()),
            num(r.dispersion, 3),
            num(r.bias_statistic, 5),
            num(r.bias_sigma, 5),
            num(r.bias_z, 2),
            Cell::text(r.biased.to_string()),
        ]);
    }
    t
}

/// "statistic (z)" of the model-bias test of a table row, or "-" for the baselines.
fn bias_of(r: &TableRow<'_>) -> String {
    let (s, z) = (r.value("bias_statistic"), r.value("bias_z"));
    if s.is_finite() {
        format!("{s:.3} ({z:.1})")
    } else {
        "-".to_string()
    }
}

/// The names of the thesis-settings methods of the Pareto study.
fn thesis_methods() -> Vec<&'static str> {
    pareto_methods()
        .into_iter()
        .filter(|m| m.thesis)
        .map(|m| m.name)
        .collect()
}

/// The distinct values of a text column, in order of first appearance.
fn distinct(t: &StudyTable, column: &str) -> Vec<String> {
    let mut v: Vec<String> = Vec::new();
    for r in t.rows() {
        if !v.iter().any(|x| x == r.text(column)) {
            v.push(r.text(column).to_owned());
        }
    }
    v
}

/// `pareto_mu_s.png` and `pareto_target.png` (with their SVGs) from the Pareto table: error
/// against wall time per case, thesis settings apart.
pub(crate) fn pareto_charts(t: &StudyTable, out: &Path) -> anyhow::Result<()> {
    let thesis = thesis_methods();
    let cases = distinct(t, "case");
    let chart = |file: &str, metric: &dyn Fn(&TableRow<'_>) -> f64, title: &str| {
        let mut c = Chart::new(Axis::log("wall time (s)"), Axis::log(title), 800, 440);
        // Other methods as crosses (x synthetic, + Monte Carlo), thesis settings as squares
        // (filled synthetic, open Monte Carlo).
        let markers = [
            [Marker::Cross, Marker::FilledSquare],
            [Marker::Plus, Marker::OpenSquare],
        ];
        for ((case, colour), shapes) in cases.iter().zip([BLUE, RED]).zip(markers) {
            for (is_thesis, marker) in [false, true].into_iter().zip(shapes) {
                let pts: Vec<(f64, f64)> = t
                    .rows()
                    .filter(|r| {
                        r.text("case") == case && thesis.contains(&r.text("method")) == is_thesis
                    })
                    .map(|r| (r.value("wall_s"), metric(&r)))
                    .collect();
                let name = format!("{case}{}", if is_thesis { " thesis" } else { "" });
                let colour = if is_thesis { darker(colour) } else { colour };
                c = c.with(Series::points(name, pts, colour, marker));
            }
        }
        c.write(&out.join(file))
    };
    chart(
        "pareto_mu_s.png",
        &|r| r.value("mu_s_prime_rel_err").max(1e-4),
        "mu_s' relative error",
    )?;
    chart(
        "pareto_target.png",
        &|r| (1.0 - r.value("iou")).max(1e-3),
        "1 - IoU (target)",
    )?;
    Ok(())
}

/// `photons_mu_s.png` and `photons_iou.png` from the photon-budget table: the median over
/// draws per method against log10 of the acquisition time.
pub(crate) fn photons_charts(t: &StudyTable, out: &Path) -> anyhow::Result<()> {
    let mut budgets: Vec<f64> = Vec::new();
    for r in t.rows() {
        let p = r.value("photons");
        if !budgets.contains(&p) {
            budgets.push(p);
        }
    }
    let methods = distinct(t, "method");
    let colours = [BLUE, GREEN, RED, GREY, ORANGE, PURPLE];
    let draw = |file: &str, metric: &dyn Fn(&TableRow<'_>) -> f64, y: Axis| {
        let mut c = Chart::new(
            Axis::linear(format!(
                "log10 acquisition time at {COUNTS_PER_S:.0e} counts/s (log10 s)"
            )),
            y,
            800,
            400,
        );
        for (k, (m, colour)) in methods.iter().zip(colours.iter().cycle()).enumerate() {
            let pts = budgets
                .iter()
                .map(|&bud| {
                    let v: Vec<f64> = t
                        .rows()
                        .filter(|r| r.text("method") == m && r.value("photons") == bud)
                        .map(|r| metric(&r))
                        .collect();
                    let y = if v.is_empty() { f64::NAN } else { median(v) };
                    ((bud / COUNTS_PER_S).log10(), y)
                })
                .collect();
            c = c.with(Series::line(m.as_str(), pts, *colour, Marker::nth(k)));
        }
        c.write(&out.join(file))
    };
    draw(
        "photons_mu_s.png",
        &|r| r.value("mu_s_prime_rel_err").max(1e-4),
        Axis::log("mu_s' relative error"),
    )?;
    draw(
        "photons_iou.png",
        &|r| r.value("iou"),
        Axis::linear("IoU at half maximum (against the mask)"),
    )?;
    Ok(())
}

/// `models.png` from the model-choice table: each variant's mu_s' error against its misfit,
/// one series per case, numbered by the variant's row in its case's table (the image-pair
/// sweep left out).
pub(crate) fn models_chart(t: &StudyTable, out: &Path) -> anyhow::Result<()> {
    let variant = |r: &TableRow<'_>| !r.text("method").contains("/pairs-");
    let mut c = Chart::new(
        Axis::log("misfit / counting noise (1 = a right model)"),
        Axis::log("mu_s' relative error"),
        800,
        440,
    );
    for (k, (case, colour)) in distinct(t, "case").iter().zip([BLUE, RED]).enumerate() {
        let pts = t
            .rows()
            .filter(|r| r.text("case") == case && variant(r))
            .map(|r| {
                (
                    r.value("bias_statistic"),
                    r.value("mu_s_prime_rel_err").max(1e-4),
                )
            })
            .collect();
        c = c.with(Series::points(case.as_str(), pts, colour, Marker::nth(k)));
    }
    c.numbered = true;
    c.write(&out.join("models.png"))?;
    Ok(())
}

/// "statistic (z)" of the model-bias test, or "-" for the baselines.
fn bias(r: &Row) -> String {
    if r.bias_statistic.is_finite() {
        format!("{:.3} ({:.1})", r.bias_statistic, r.bias_z)
    } else {
        "-".to_string()
    }
}

fn f(v: f64, digits: usize) -> String {
    if v.is_finite() {
        format!("{v:.digits$}")
    } else {
        "-".to_string()
    }
}

fn pct(v: f64) -> String {
    if v.is_finite() {
        format!("{:.1} %", 100.0 * v)
    } else {
        "-".to_string()
    }
}

fn write(path: &Path, text: &str) -> anyhow::Result<()> {
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

fn machine_note() -> String {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    format!(
        "Wall times of in-process reconstructions on this machine ({cores} cores, shared with \
         other work while the study ran, so times are indicative to perhaps +-30 %)."
    )
}

fn keep(only: &[String], name: &str) -> bool {
    only.is_empty() || only.iter().any(|o| o == name)
}

/// `bench scatter-pareto`.
pub fn pareto(a: ParetoOptions) -> anyhow::Result<()> {
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let case_dir = a.out.join("case");
    let mut synth = SynthScatter::defaults(&case_dir);
    synth.photons = a.photons;
    synth.pixels = a.pixels;
    synth.bins = a.bins;
    write_scatter(&synth)?;
    let mut cases = vec![load_case("synthetic", &case_dir)?];
    if !a.no_mc {
        cases.push(load_case("monte-carlo", &a.mc_folder)?);
    }
    let methods: Vec<Method> = pareto_methods()
        .into_iter()
        .filter(|m| keep(&a.only, m.name))
        .collect();
    let mut rows = Vec::new();
    for c in &cases {
        for m in &methods {
            let r = evaluate(c, &c.b, m, a.repeat)?;
            eprintln!(
                "{:<12} {:<30} {:>8.3} s  mu_s' err {:>6}  IoU {}",
                r.case,
                r.method,
                r.wall_s,
                pct(r.mu_s_err),
                f(r.iou, 3)
            );
            rows.push(r);
        }
    }
    std::fs::remove_dir_all(&case_dir).ok();
    let t = table(&rows);
    t.write_csv(&a.out.join("pareto.csv"))?;
    pareto_charts(&t, &a.out)?;
    // Markdown.
    let mut md = String::from(
        "# Speed against accuracy, scattering (`allphotons bench scatter-pareto`)\n\n",
    );
    let _ = writeln!(
        md,
        "Cases: **synthetic** = {}x{}x{} cube drawn from the full-slab model (2 x 8 mm slab, mu_s' = 1/mm, mu_a = 0.01/mm, n = 1.4, \"A\" mask, {:.0e} photons, Poisson); \
         **monte-carlo** = `{}` (Monte Carlo photons through the same slab and mask, 1e7 counts). {} Median of {} runs.\n",
        a.pixels, a.pixels, a.bins, a.photons, a.mc_folder.display(), machine_note(), a.repeat.max(1)
    );
    md.push_str("![mu_s' error against time](pareto_mu_s.png)\n![target error against time](pareto_target.png)\n\n");
    md.push_str("Charts: log-log, x = wall time (s); blue = synthetic, red = Monte Carlo; squares = thesis settings (filled: synthetic, open: Monte Carlo), crosses = the others (x: synthetic, +: Monte Carlo). ");
    md.push_str("Bottom left is better; a point is on the Pareto front when no other point on the same case is both faster and more accurate.\n\n");
    md.push_str("Model-bias test: each reconstruction's misfit sum (b - m)^2 over what counting noise gives a right model, dispersion x sum m, with the counts' dispersion 1 for the synthetic Poisson draw and 1 + counts / N_eff for the Monte Carlo replay data (N_eff, the effective photons behind the histogram, and the variance coefficients of its noise are recorded in its scene.toml); z is its normal score and the flag (in \"flags\") is raised at z > 3.09 (false-alarm rate 1e-3). \"pairs\" = image-source pairs the model's slab Green's functions summed (the most over d1, d2 and d1 + d2; converged to 1e-12 unless the method cuts it).\n\n");
    // On the Pareto front: no other method on the same case is faster with both a smaller
    // (or equal) mu_s' error and a larger (or equal) IoU.
    let front = |r: &TableRow<'_>| {
        let err = r.value("mu_s_prime_rel_err");
        !t.rows().any(|o| {
            o.text("case") == r.text("case")
                && o.value("wall_s") < r.value("wall_s")
                && (o.value("mu_s_prime_rel_err") <= err || !err.is_finite())
                && o.value("iou") >= r.value("iou")
        })
    };
    let text = |c: &'static str| move |r: &TableRow<'_>| r.text(c).to_owned();
    let fixed = |c: &'static str, d: usize| move |r: &TableRow<'_>| f(r.value(c), d);
    let percent = |c: &'static str| move |r: &TableRow<'_>| pct(r.value(c));
    md.push_str(&t.markdown(
        &[
            ("case", &text("case")),
            ("method", &text("method")),
            ("time s", &fixed("wall_s", 3)),
            ("mu_s'", &fixed("mu_s_prime", 3)),
            ("mu_s' err", &percent("mu_s_prime_rel_err")),
            ("mu_a", &fixed("mu_a", 4)),
            ("mu_a err", &percent("mu_a_rel_err")),
            ("IoU", &fixed("iou", 3)),
            ("corr", &fixed("correlation", 3)),
            ("front", &|r| if front(r) { "yes" } else { "" }.to_owned()),
            ("pairs", &|r| match r.value("image_pairs") {
                p if p > 0.0 => r.text("image_pairs").to_owned(),
                _ => "-".to_string(),
            }),
            ("misfit / noise (z)", &bias_of),
            ("flags", &text("low_confidence")),
        ],
        |_| true,
    ));
    md.push_str("\nMethods:\n\n");
    for m in &methods {
        let _ = writeln!(
            md,
            "- `{}`{}: {}",
            m.name,
            if m.thesis { " (thesis)" } else { "" },
            m.what
        );
    }
    md.push_str("\n\"front\": no other method on the same case is faster with both a smaller (or equal) mu_s' error and a larger (or equal) IoU.\n");
    write(&a.out.join("pareto.md"), &md)?;
    println!(
        "wrote {} (pareto.csv, pareto_mu_s.png, pareto_target.png, pareto.md)",
        a.out.display()
    );
    Ok(())
}

fn darker(c: [u8; 3]) -> [u8; 3] {
    [c[0] / 2, c[1] / 2, c[2] / 2]
}

fn photon_methods() -> Vec<Method> {
    let all = pareto_methods();
    let pick = |n: &str| {
        all.iter()
            .find(|m| m.name == n)
            .cloned()
            .expect("known method")
    };
    vec![
        pick("default"),
        pick("auto"),
        pick("model-thesis-padded"),
        pick("thesis"),
        pick("time-averaged"),
        pick("early-photons"),
    ]
}

/// `bench scatter-photons`.
pub fn photons(a: PhotonsOptions) -> anyhow::Result<()> {
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let file = std::fs::File::open(&a.replay)
        .with_context(|| format!("opening {}", a.replay.display()))?;
    let replay = Replay::read_from(std::io::BufReader::new(file))
        .with_context(|| format!("reading {}", a.replay.display()))?;
    let mut case = load_case("monte-carlo", &a.folder)?;
    let s = &case.m.scene.sensor;
    let irf_fwhm_ps = match s.irf {
        allphotons_config::Irf::Gaussian { fwhm_ps } => fwhm_ps,
        _ => 0.0,
    };
    let (ny, nx, nt) = case.m.histogram.dim();
    let spec_at = |counts: Option<f64>, seed: u64| HistogramSpec {
        rows: ny,
        cols: nx,
        pitch_mm: s.pixel_pitch_mm,
        bins: nt,
        bin_width_ps: s.bin_width_ps,
        t0_ps: s.t0_ps,
        mu_a: case.mu_a,
        irf_fwhm_ps,
        counts,
        seed,
    };
    // The cube's expectation is a Monte Carlo sample of this many effective photons: N counts
    // drawn from it have dispersion 1 + N / N_eff about the exact expectation.
    let noise = replay.noise(&spec_at(None, 0), Face::Exit, &[case.mu_a])?;
    let effective = noise.effective_photons;
    case.coefficients = noise.variance_coefficients;
    let methods: Vec<Method> = photon_methods()
        .into_iter()
        .filter(|m| keep(&a.only, m.name))
        .collect();
    let mut rows = Vec::new();
    for &budget in &a.budgets {
        for seed in 1..=a.draws.max(1) {
            let cube = replay.histogram(&spec_at(Some(budget), seed))?;
            let b = to_tyx(&cube);
            case.name = format!("mc-seed{seed}");
            case.dispersion = 1.0 + b.iter().sum::<f64>() / effective;
            for m in &methods {
                let mut r = evaluate(&case, &b, m, 1)?;
                r.photons = budget;
                eprintln!(
                    "{:>9.0e} {:<22} mu_s' err {:>7}  IoU {}  {}",
                    budget,
                    r.method,
                    pct(r.mu_s_err),
                    f(r.iou, 3),
                    r.flags
                );
                rows.push(r);
            }
        }
    }
    let t = table(&rows);
    t.write_csv(&a.out.join("photons.csv"))?;
    photons_charts(&t, &a.out)?;
    let mut md =
        String::from("# Accuracy against photons (`allphotons bench scatter-photons`)\n\n");
    let _ = writeln!(
        md,
        "Monte Carlo replay data `{}` (3e7 launched photons through the 2 x 8 mm slab with the \"A\" mask; \
         not drawn from any reconstruction model), redrawn at mu_a = {} /mm with Poisson noise at each budget, {} draw(s) each. \
         Acquisition time equivalent at {:.0e} counts/s: 1e7 counts = 100 s, 5e3 = 50 ms. \
         Note: the replay file holds {} detected photons, worth {:.3e} effective independent photons in this cube \
         (the IRF shares each photon between neighbouring bins, and absorption weights them unequally), so a budget of N counts \
         reuses each N / N_eff times and the counts vary about the exact expectation with dispersion 1 + N / N_eff \
         ({:.2} at 1e7 counts, {:.3} at 5e3): above ~1e6 counts the Monte Carlo's own noise dominates the Poisson noise of the draw. \
         The model-bias flag is tested at that dispersion.\n",
        a.replay.display(),
        case.mu_a,
        a.draws.max(1),
        COUNTS_PER_S,
        replay.detected.len(),
        effective,
        1.0 + 1e7 / effective,
        1.0 + 5e3 / effective
    );
    md.push_str("![mu_s' error against photons](photons_mu_s.png)\n![IoU against photons](photons_iou.png)\n\n");
    md.push_str("Charts: x = log10 of the acquisition time in seconds (-1.3 = 50 ms, 2 = 100 s); top: mu_s' relative error (log), bottom: IoU at half maximum against the mask. ");
    md.push_str("Baselines get mu_s' from the closed form (Patterson peak time).\n\n");
    let fixed = |c: &'static str, d: usize| move |r: &TableRow<'_>| f(r.value(c), d);
    let percent = |c: &'static str| move |r: &TableRow<'_>| pct(r.value(c));
    md.push_str(&t.markdown(
        &[
            ("counts", &|r| format!("{:.0e}", r.value("photons"))),
            ("time", &|r| secs(r.value("photons") / COUNTS_PER_S)),
            ("method", &|r| r.text("method").to_owned()),
            ("mu_s'", &fixed("mu_s_prime", 3)),
            ("mu_s' err", &percent("mu_s_prime_rel_err")),
            ("mu_a err", &percent("mu_a_rel_err")),
            ("IoU", &fixed("iou", 3)),
            ("corr", &fixed("correlation", 3)),
            ("dispersion", &|r| {
                format!("{:.3}", r.value("count_dispersion"))
            }),
            ("misfit / noise (z)", &bias_of),
            ("low-confidence flags", &|r| {
                r.text("low_confidence").to_owned()
            }),
        ],
        |_| true,
    ));
    write(&a.out.join("photons.md"), &md)?;
    println!(
        "wrote {} (photons.csv, photons_mu_s.png, photons_iou.png, photons.md)",
        a.out.display()
    );
    Ok(())
}

fn secs(s: f64) -> String {
    if s < 1.0 {
        format!("{:.0} ms", s * 1e3)
    } else {
        format!("{s:.0} s")
    }
}

/// One model variant of the model-choice study, with its complexity (departures from the
/// simplest: the thesis model and kernel, periodic lateral, mu_a fixed).
fn model_variants() -> Vec<(String, ReconModel, bool, usize)> {
    use KernelKind as K;
    use Lateral as L;
    use ModelKind as M;
    let mut v = Vec::new();
    for (model, kernel, lateral) in [
        (M::Thesis, K::Thesis, L::Periodic),
        (M::Thesis, K::Extrapolated, L::Periodic),
        (M::FullSlab, K::Thesis, L::Periodic),
        (M::FullSlab, K::Extrapolated, L::Periodic),
        (M::Thesis, K::Extrapolated, L::ZeroPadded),
        (M::FullSlab, K::Extrapolated, L::ZeroPadded),
    ] {
        for fit_mu_a in [false, true] {
            let complexity = usize::from(model == M::FullSlab)
                + usize::from(kernel == K::Extrapolated)
                + usize::from(lateral == L::ZeroPadded)
                + usize::from(fit_mu_a);
            let name = format!(
                "{}/{}/{}/{}",
                match model {
                    M::Thesis => "thesis-model",
                    M::FullSlab => "full-slab",
                    M::PerforatedSheet => "perforated-sheet",
                    _ => model.name(),
                },
                match kernel {
                    K::Thesis => "thesis-kernel",
                    K::Extrapolated => "extrapolated",
                    _ => kernel.name(),
                },
                match lateral {
                    L::Periodic => "periodic",
                    L::ZeroPadded => "padded",
                    _ => "other-lateral",
                },
                if fit_mu_a {
                    "mu_a-fitted"
                } else {
                    "mu_a-fixed"
                }
            );
            v.push((name, flags(model, kernel, lateral), fit_mu_a, complexity));
        }
    }
    v
}

/// Image-pair counts swept in the model-choice study (plus the converged sum).
const PAIR_SWEEP: [usize; 8] = [1, 2, 3, 4, 5, 6, 8, 10];

/// The model-choice settings of one variant: the default schedule, mu_a fitted by LM or not.
fn variant_method(fl: &ReconModel, fit_mu_a: bool) -> Method {
    Method {
        name: "x",
        what: "",
        kind: Kind::Recon,
        model: *fl,
        settings: Settings {
            medium: MediumSolver::Lm(Lm {
                fit_mu_a,
                ..Lm::default()
            }),
            ..Settings::default()
        },
        thesis: false,
    }
}

/// `bench scatter-models`.
pub fn models(a: ModelsOptions) -> anyhow::Result<()> {
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let cases = [
        load_case("mc-a-mask", &a.mask_folder)?,
        load_case("mc-clear", &a.clear_folder)?,
    ];
    let variants = model_variants();
    let mut rows = Vec::new();
    let mut complexity = Vec::new();
    for c in &cases {
        for (name, fl, fit_mu_a, cx) in &variants {
            let mut r = evaluate(c, &c.b, &variant_method(fl, *fit_mu_a), 1)?;
            r.method = name.clone();
            eprintln!(
                "{:<10} {:<50} mu_s' err {:>7} mu_a err {:>7} misfit/noise {}",
                r.case,
                r.method,
                pct(r.mu_s_err),
                pct(r.mu_a_err),
                bias(&r)
            );
            rows.push(r);
            complexity.push(*cx);
        }
    }
    // Image-pair sweep on the default model (full slab, extrapolated, periodic, mu_a fixed).
    let mut sweep = Vec::new();
    for c in &cases {
        for pairs in PAIR_SWEEP.iter().map(|&p| Some(p)).chain([None]) {
            let fl = ReconModel {
                image_pairs: pairs,
                ..default_flags()
            };
            let mut r = evaluate(c, &c.b, &variant_method(&fl, false), 1)?;
            r.method = format!(
                "full-slab/extrapolated/periodic/mu_a-fixed/pairs-{}",
                pairs.map_or("converged".to_string(), |p| p.to_string())
            );
            eprintln!(
                "{:<10} {:<60} mu_s' err {:>7} misfit/noise {}",
                r.case,
                r.method,
                pct(r.mu_s_err),
                bias(&r)
            );
            sweep.push(r);
        }
    }
    let all: Vec<Row> = rows.iter().chain(&sweep).cloned().collect();
    let t = table(&all);
    t.write_csv(&a.out.join("models.csv"))?;
    let mut md =
        String::from("# Model choice on Monte Carlo data (`allphotons bench scatter-models`)\n\n");
    md.push_str("Cases: **mc-a-mask** = `sim-devices/data/slab2x8-a` (\"A\" mask, 25 % clear), **mc-clear** = `sim-devices/data/slab2x8-clear` (no mask); both 2 x 8 mm, mu_s' = 1/mm, mu_a = 0.01/mm, n = 1.4 in air (index mismatch), 1e7 counts. ");
    md.push_str("Every variant uses the default schedule (LM, relative weights, ADMM); \"mu_a-fixed\" takes mu_a from the model-corrected late slope, \"mu_a-fitted\" lets LM fit it jointly.\n\n");
    md.push_str("**Within the noise** = the reconstruction's own model-bias flag is not raised. The flag compares the fit's misfit sum (b - m)^2 with what counting noise gives a right model, dispersion x sum m, ");
    md.push_str("and raises at z > 3.09 (false-alarm rate 1e-3; Satterthwaite chi-square, Wilson-Hilferty tail). ");
    md.push_str("The noise is what the replay data say: both histograms were redrawn from Monte Carlo photons, so they vary about the exact expectation with dispersion 1 + x, x = counts / N_eff, N_eff the effective independent photons behind the histogram, and the misfit's null variance is 2 sum m^2 (1 + 2 a1 x + a2 x^2) (plus a fourth-cumulant term), where a1, a2 > 1 because the photons carry unequal absorption weights and the IRF shares each between neighbouring bins; all three are recorded in the folder's scene.toml (`sensor.replay_effective_photons`, `sensor.replay_variance_coefficients`). ");
    md.push_str("A Poisson test (dispersion 1) would flag every model here, the exact expectation included. ");
    md.push_str("The chosen model is the simplest (fewest departures from thesis model, thesis kernel, periodic lateral, mu_a fixed) that is not flagged; ties go to the smaller misfit. ");
    md.push_str("The statistic judges the fit as made, mask prior included: on 1e7 Poisson counts drawn from the fitted model itself the default L1/TV weights leave about 5 % excess (0.5 % of the noise here, dispersion 5-11).\n\n");
    let mut verdicts = Vec::new();
    let fixed = |c: &'static str, d: usize| move |r: &TableRow<'_>| f(r.value(c), d);
    let percent = |c: &'static str| move |r: &TableRow<'_>| pct(r.value(c));
    for c in &cases {
        let idx: Vec<usize> = (0..rows.len())
            .filter(|&i| rows[i].case == c.name)
            .collect();
        let within: Vec<usize> = idx
            .iter()
            .copied()
            .filter(|&i| rows[i].bias_statistic.is_finite() && !rows[i].biased)
            .collect();
        let simplest = within.iter().copied().min_by(|&i, &j| {
            (complexity[i], rows[i].bias_statistic)
                .partial_cmp(&(complexity[j], rows[j].bias_statistic))
                .unwrap_or(std::cmp::Ordering::Equal)
        });
        let best = idx.iter().copied().min_by(|&i, &j| {
            rows[i]
                .bias_statistic
                .partial_cmp(&rows[j].bias_statistic)
                .unwrap_or(std::cmp::Ordering::Equal)
        });
        let photons: f64 = c.b.iter().sum();
        let _ = writeln!(
            md,
            "## {}\n\n{:.3e} counts from {} effective photons: dispersion {:.2}, variance coefficients a1 = {:.3}, a2 = {:.3} (the earlier estimate 1 + counts / detected photons = {} ignored the IRF's sharing of each photon between bins and the unequal weights); sd of the statistic under a right model {:.4}.\n",
            c.name,
            photons,
            c.effective_photons.map_or("-".to_string(), |n| format!("{n:.3e}")),
            c.dispersion,
            c.coefficients[0],
            c.coefficients[1],
            c.mc_detected.map_or("-".to_string(), |d| format!("{:.1}", 1.0 + photons / d)),
            rows[idx[0]].bias_sigma,
        );
        md.push_str(&t.markdown(
            &[
                ("variant", &|r| r.text("method").to_owned()),
                ("complexity", &|r| complexity[r.index].to_string()),
                ("mu_s'", &fixed("mu_s_prime", 3)),
                ("mu_s' err", &percent("mu_s_prime_rel_err")),
                ("mu_a", &fixed("mu_a", 4)),
                ("mu_a err", &percent("mu_a_rel_err")),
                ("IoU", &fixed("iou", 3)),
                ("misfit / noise (z)", &bias_of),
                ("within noise", &|r| {
                    if within.contains(&r.index) { "yes" } else { "" }.to_owned()
                }),
            ],
            |r| idx.contains(&r.index),
        ));
        let verdict = match (simplest, best) {
            (Some(i), _) => format!(
                "Simplest variant within the noise: **{}** (misfit / noise {}, mu_s' error {}, mu_a error {}).",
                rows[i].method,
                bias(&rows[i]),
                pct(rows[i].mu_s_err),
                pct(rows[i].mu_a_err)
            ),
            (None, Some(i)) => format!(
                "No variant is within the noise (all flagged at z > 3.09). Closest: **{}** (misfit / noise {}, mu_s' error {}, mu_a error {}).",
                rows[i].method,
                bias(&rows[i]),
                pct(rows[i].mu_s_err),
                pct(rows[i].mu_a_err)
            ),
            (None, None) => "No variant produced a misfit.".to_string(),
        };
        let _ = writeln!(md, "\n{verdict}\n");
        verdicts.push(format!("{}: {verdict}", c.name));
    }
    // The image-pair table.
    md.push_str("## Number of image pairs\n\n");
    md.push_str("The default model (full slab, extrapolated kernel, periodic, mu_a fixed) with its slab Green's functions cut to P image pairs, taken nearest image first (m = 0, 1, -1, 2, ...), against the converged sum (pairs added until they fall below 1e-12 of the leading term over the 3.2 ns window; its row shows the largest count among the d1, d2 and d1 + d2 Green's functions). ");
    md.push_str("P pairs are enough when the fit no longer moves by more than the noise: the misfit statistic within one null sd of the converged one (|delta| <= sd), and so for every larger P in the sweep.\n\n");
    for c in &cases {
        let idx: Vec<usize> = (0..sweep.len())
            .filter(|&i| sweep[i].case == c.name)
            .collect();
        let conv = &sweep[*idx.last().expect("the converged row")];
        let close = |r: &Row| (r.bias_statistic - conv.bias_statistic).abs() <= conv.bias_sigma;
        // the first P from which every larger P in the sweep stays within the noise
        let enough = (0..idx.len())
            .find(|&k| idx[k..].iter().all(|&j| close(&sweep[j])))
            .map(|k| &sweep[idx[k]]);
        let _ = writeln!(md, "### {}\n", c.name);
        // The sweep's rows follow the variants' in the table.
        let in_sweep: Vec<usize> = idx.iter().map(|i| rows.len() + i).collect();
        md.push_str(&t.markdown(
            &[
                ("image pairs", &|r| r.text("image_pairs").to_owned()),
                ("mu_s'", &fixed("mu_s_prime", 3)),
                ("mu_s' err", &percent("mu_s_prime_rel_err")),
                ("mu_a", &fixed("mu_a", 4)),
                ("mu_a err", &percent("mu_a_rel_err")),
                ("IoU", &fixed("iou", 3)),
                ("misfit / noise (z)", &bias_of),
                ("delta vs converged", &|r| {
                    format!("{:+.4}", r.value("bias_statistic") - conv.bias_statistic)
                }),
                ("within noise", &|r| {
                    if r.text("model_bias") == "true" {
                        ""
                    } else {
                        "yes"
                    }
                    .to_owned()
                }),
            ],
            |r| in_sweep.contains(&r.index),
        ));
        let line = match enough {
            Some(r) if r.image_pairs < conv.image_pairs => format!(
                "{} image pairs are enough here (sd of the statistic {:.4}); fewer move the fit by more than the noise.",
                r.image_pairs, conv.bias_sigma
            ),
            _ => "Only the converged sum is within the noise of itself here.".to_string(),
        };
        let _ = writeln!(md, "\n{line}\n");
        verdicts.push(format!("{}: {line}", c.name));
    }
    models_chart(&t, &a.out)?;
    md.push_str("![mu_s' error against misfit](models.png)\n\nChart: each point is one variant (number = its row in the case's table, counting from 0); x = misfit over the counting noise (1 = a right model), y = mu_s' relative error; blue = A mask, red = clear slab. ");
    md.push_str("A model within the noise but with mu_s' far off means the data cannot tell the models apart at this photon count; a model far from 1 is missing physics.\n\n");
    md.push_str("## Summary\n\n");
    for v in &verdicts {
        let _ = writeln!(md, "- {v}");
    }
    write(&a.out.join("models.md"), &md)?;
    println!(
        "wrote {} (models.csv, models.png, models.md)",
        a.out.display()
    );
    Ok(())
}

/// `bench all-scatter`: the three studies into one folder.
pub fn all(a: AllScatterOptions) -> anyhow::Result<()> {
    let t = Instant::now();
    pareto(ParetoOptions {
        out: a.out.clone(),
        repeat: a.repeat,
        photons: 1e7,
        pixels: 32,
        bins: 64,
        mc_folder: PathBuf::from("sim-devices/data/slab2x8-a"),
        no_mc: false,
        only: vec![],
    })?;
    photons(PhotonsOptions {
        out: a.out.clone(),
        replay: PathBuf::from("sim-devices/data/slab2x8-a/photons.replay"),
        folder: PathBuf::from("sim-devices/data/slab2x8-a"),
        budgets: vec![1e7, 3e6, 1e6, 3e5, 1e5, 3e4, 1e4, 5e3],
        draws: 1,
        only: vec![],
    })?;
    models(ModelsOptions {
        out: a.out.clone(),
        mask_folder: PathBuf::from("sim-devices/data/slab2x8-a"),
        clear_folder: PathBuf::from("sim-devices/data/slab2x8-clear"),
    })?;
    println!("all-scatter took {:.0} s", t.elapsed().as_secs_f64());
    Ok(())
}
