//! The reconstruction schedule of thesis section 2.3.1 and the streaming reconstructor.
//!
//! Schedule: T starts as the time-averaged frame; then `alternations` rounds (thesis: 3) of
//! (1) mu_s' (and optionally mu_a) with T fixed, (2) mu_a from the late slope, (3) T with the
//! optical properties fixed.

use super::baseline::{closed_form, early_photons, time_averaged, ClosedForm, EarlyPhotons};
use super::estimate::{
    evidence_sigma, fit_medium_lm_with_floor, fit_mu_s_rmsprop_with_floor, late_slope,
    linear_sigmas, mu_a_model_corrected, pixel_sum, varpro, Lm, MediumFit, RmsProp, SlopeFit,
};
use super::grid::{Lateral, Outside};
use super::metrics::normalise;
use super::misfit::{misfit_test, MisfitTest};
use super::model::{Forward, ModelKind};
use super::recrossing::{
    recrossing_test, sheet_contrast, FittedMedium, RecrossingTest, RECROSSING_TOLERANCE,
    SHEET_CONTRAST_LIMIT,
};
use super::target::{
    admm, admm_checked, admm_weights, tikhonov, tikhonov_checked, AdmmState, LinearProblem,
    WeightChoice, Weights,
};
use super::transfer::Need;
use super::uncertainty::{medium_sigmas, MuASource};

/// Errors of the reconstruction.
#[derive(Debug, thiserror::Error, PartialEq)]
#[non_exhaustive]
pub enum RecError {
    /// The histogram does not have the grid's shape.
    #[error("histogram has {got} values, the grid needs {expected} (rows x columns x time bins)")]
    ShapeMismatch {
        /// Values expected.
        expected: usize,
        /// Values given.
        got: usize,
    },
    /// A value is NaN, infinite or negative.
    #[error("histogram value {index} is {value}: counts must be finite and non-negative")]
    BadValue {
        /// Flat index in the `[t][y][x]` layout.
        index: usize,
        /// The value.
        value: f64,
    },
    /// No photons at all.
    #[error("histogram holds no photons: nothing to reconstruct")]
    Empty,
    /// A known mask ([`Settings::known_mask`]) does not have the field's shape.
    #[error("known mask has {got} values, the field needs {expected} (rows x columns)")]
    KnownMaskShape {
        /// Values expected.
        expected: usize,
        /// Values given.
        got: usize,
    },
    /// A known mask's value is not a fraction clear.
    #[error("known mask value {index} is {value}: a fraction clear must lie in [0, 1]")]
    KnownMaskValue {
        /// Flat index in the `[y][x]` layout.
        index: usize,
        /// The value.
        value: f64,
    },
    /// The exactly solved sheet on a zero-padded domain with the sheet clear beyond the field:
    /// every pixel of the domain passes light and couples to its neighbours across the
    /// domain's edges, a system per time step too large to factor.
    #[error(
        "the exactly solved perforated sheet, zero-padded, needs the mask opaque beyond the field \
         (scene.toml's medium.mask_outside_fov = \"opaque\"); clear beyond it, use periodic \
         lateral convolutions"
    )]
    ExactSheetClearOutside,
}

/// Which solver estimates mu_s'.
#[derive(Clone, Copy, Debug, PartialEq)]
#[non_exhaustive]
pub enum MediumSolver {
    /// The thesis's RMSProp on mu_s' alone.
    RmsProp(RmsProp),
    /// Levenberg-Marquardt on mu_s' (and mu_a if asked) with the amplitude eliminated.
    Lm(Lm),
}

/// Which estimate of mu_a the schedule uses between rounds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[non_exhaustive]
pub enum MuAMode {
    /// Thesis eq. 2.16: -slope/c (biased high by 20-30 % in finite slabs).
    Naive,
    /// -slope/c - pi^2 D/(d1 + d2 + 2 z_e)^2 (docs/physics-references.md B.4).
    ClosedFormCorrected,
    /// Data slope minus the model's own slope at mu_a = 0 over the same bins.
    ModelCorrected,
}

impl MuAMode {
    /// Name for reports.
    pub fn name(self) -> &'static str {
        match self {
            MuAMode::Naive => "naive",
            MuAMode::ClosedFormCorrected => "closed-form-corrected",
            MuAMode::ModelCorrected => "model-corrected",
        }
    }
}

/// Which solver estimates T.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[non_exhaustive]
pub enum TargetSolver {
    /// ADMM with L1 + TV (Algorithm 1).
    Admm {
        /// Iterations per update (thesis: 50).
        iterations: usize,
    },
    /// Tikhonov (eq. 2.24).
    Tikhonov,
}

/// Whether the model carries a constant floor (dark counts, ambient light) beside the
/// scattered light.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[non_exhaustive]
pub enum Background {
    /// No floor: the counts are the scattered light alone.
    Off,
    /// One non-negative floor, the same in every pixel and bin, fitted jointly with the
    /// amplitude (a second linear parameter of the variable projection), mu_s', mu_a and T.
    Uniform,
}

impl Background {
    /// The name used in settings and reports.
    pub fn name(self) -> &'static str {
        match self {
            Background::Off => "off",
            Background::Uniform => "uniform",
        }
    }

    /// The setting of a name given by [`Background::name`].
    pub fn from_name(name: &str) -> Option<Background> {
        [Background::Off, Background::Uniform]
            .into_iter()
            .find(|b| b.name() == name)
    }

    fn on(self) -> bool {
        self == Background::Uniform
    }
}

/// Every parameter of the reconstruction.
#[derive(Clone, Debug, PartialEq)]
pub struct Settings {
    /// mu_s' solver.
    pub medium: MediumSolver,
    /// mu_a estimate between rounds (with a joint LM, the fit refines it further).
    pub mu_a_mode: MuAMode,
    /// T solver.
    pub target: TargetSolver,
    /// Regularisation weights.
    pub weights: Weights,
    /// Rounds of the alternation (thesis: 3); with a tolerance, the most rounds.
    pub alternations: usize,
    /// Stop the alternation once mu_s' changes by less than this fraction between rounds
    /// (0: always run `alternations` rounds, as the thesis does).
    pub alternation_tolerance: f64,
    /// Initial mu_s', 1/mm.
    pub mu_s_initial: f64,
    /// Late-slope window, fractions of the peak.
    pub slope_window: (f64, f64),
    /// Early-photon gate: fraction of the peak of the pixel-summed curve.
    pub early_fraction: f64,
    /// Below this many photons a result is flagged low-confidence.
    pub min_photons: f64,
    /// Variance over mean of the counts about their exact expectation: 1 for a photon-counting
    /// camera (Poisson), `1 + counts / N_eff` for counts redrawn from Monte Carlo replay data
    /// that hold `N_eff` effective photons. A property of the data, not a tuning knob: the
    /// caller takes it from the measurement (scene.toml `sensor.replay_effective_photons`).
    pub count_dispersion: f64,
    /// Variance coefficients `[a1, a2]` of the counts' excess noise ([`misfit_test`]): counts
    /// redrawn from replay data carry unequal photon weights shared between neighbouring bins
    /// by the IRF, which widens the misfit's spread (scene.toml
    /// `sensor.replay_variance_coefficients`). `[1, 1]` for a camera.
    pub count_variance_coefficients: [f64; 2],
    /// False-alarm rate of the model-bias flag ([`misfit_test`]): the chance that a right
    /// model is flagged because of counting noise alone.
    pub misfit_false_alarm: f64,
    /// The constant floor beside the scattered light (off in the thesis's algorithm and, for
    /// now, by default).
    pub background: Background,
    /// A parameter whose 1-sigma interval is wider than this fraction of its value is named
    /// in the low-confidence reasons (0.5: an interval wider than 50 %).
    pub max_relative_sigma: f64,
    /// Relative moves `[mu_s', mu_a]` below which the re-crossing test
    /// ([`recrossing_test`]) names no parameter.
    pub recrossing_tolerance: [f64; 2],
    /// The perforated sheet solved exactly (its first-order model corrected each round by
    /// [`Forward::sheet_defect`] at the current mask and medium) rather than to first order in
    /// the mask's departure from its mean sheet.
    pub exact_sheet: bool,
    /// A mask known beforehand (a phantom built to a design), fraction clear per camera pixel
    /// in `[y][x]` order: held as T in every round instead of being reconstructed, so only the
    /// medium is fitted (`None`: T is reconstructed). With the mask known, what is left between
    /// the fitted medium and the truth is the model's own error. Read by [`reconstruct`]; the
    /// live [`Streaming`] fit always reconstructs T.
    pub known_mask: Option<Vec<f64>>,
}

impl Settings {
    /// The thesis's algorithm as printed: RMSProp, naive mu_a, ADMM with the thesis weights.
    pub fn thesis() -> Self {
        Settings {
            medium: MediumSolver::RmsProp(RmsProp::default()),
            mu_a_mode: MuAMode::Naive,
            target: TargetSolver::Admm { iterations: 50 },
            weights: Weights::Thesis,
            alternations: 3,
            alternation_tolerance: 0.0,
            mu_s_initial: 1.0,
            slope_window: (0.01, 0.3),
            early_fraction: 0.1,
            min_photons: 1e4,
            count_dispersion: 1.0,
            count_variance_coefficients: [1.0, 1.0],
            misfit_false_alarm: 1e-3,
            background: Background::Off,
            max_relative_sigma: 0.5,
            recrossing_tolerance: RECROSSING_TOLERANCE,
            exact_sheet: true,
            known_mask: None,
        }
    }
}

/// Whether mu_s' moved from `prev` to `now` by less than the schedule's tolerance: the
/// alternation's stopping rule.
fn moved_within_tolerance(prev: f64, now: f64, settings: &Settings) -> bool {
    (now - prev).abs() < settings.alternation_tolerance * prev
}

/// The relative move of mu_s' in the schedule's last round where the schedule asks to settle
/// (a tolerance), ran more than one round and that round did not settle; `None` otherwise.
/// `starts` holds where each round began (the last round's result, or where the alternation
/// jumped to: [`secant_jump`]).
fn unsettled_step(history: &[f64], starts: &[f64], settings: &Settings) -> Option<f64> {
    match (history, starts) {
        ([_, .., last], [.., start])
            if settings.alternation_tolerance > 0.0
                && !moved_within_tolerance(*start, *last, settings) =>
        {
            Some(last / start - 1.0)
        }
        _ => None,
    }
}

/// Whether the medium solver fits mu_a jointly with mu_s' (rather than by the late slope).
fn joint_mu_a(settings: &Settings) -> bool {
    matches!(settings.medium, MediumSolver::Lm(Lm { fit_mu_a: true, .. }))
}

/// Largest relative jump of [`secant_jump`].
const SECANT_MAX_JUMP: f64 = 0.05;

/// Where the alternation jumps to from its last two rounds, or `None` to go on from the last
/// result. Each round maps the mu_s' it starts at to the one its fit ends at, `x = Phi(s)`;
/// held fixed across a round, the exact sheet's defect (and the target) follow mu_s' one
/// round late, so the rounds close on the fixed point `Phi(s) = s` only linearly (on the
/// masked-slab Monte Carlo with the mask known, a-16-matched, each move was 0.82x the one
/// before and the tenth round still moved mu_s' by 0.24 %; with the jump it settled in 5
/// rounds). The secant step on the residual `f(s) = Phi(s) - s` is taken
/// when the last two residuals have the same sign, the last is the smaller, and the secant's
/// contraction `1 + f'` is in (0, 0.95): the jump at most 20x the last move and never more
/// than [`SECANT_MAX_JUMP`] of mu_s' from the last result.
fn secant_jump(starts: &[f64], history: &[f64]) -> Option<f64> {
    let ([.., s0, s1], [.., x0, x1]) = (starts, history) else {
        return None;
    };
    let (f0, f1) = (x0 - s0, x1 - s1);
    if f0 * f1 <= 0.0 || f1.abs() >= f0.abs() || s1 == s0 {
        return None;
    }
    let slope = (f1 - f0) / (s1 - s0);
    let contraction = 1.0 + slope;
    if !(contraction > 0.0 && contraction < 0.95) {
        return None;
    }
    let root = s1 - f1 / slope;
    Some(x1 + (root - x1).clamp(-SECANT_MAX_JUMP * x1, SECANT_MAX_JUMP * x1))
}

impl Default for Settings {
    /// allphotons' choice: LM on mu_s' with the model-corrected mu_a, ADMM with relative weights,
    /// alternating until mu_s' moves by less than 0.1 % (at most 10 rounds).
    fn default() -> Self {
        Settings {
            medium: MediumSolver::Lm(Lm::default()),
            mu_a_mode: MuAMode::ModelCorrected,
            weights: Weights::relative_default(),
            alternations: 10,
            alternation_tolerance: 1e-3,
            ..Settings::thesis()
        }
    }
}

/// The pixel-summed curves of a reconstruction, per time bin.
#[derive(Clone, Debug, PartialEq)]
pub struct Curves {
    /// The data.
    pub data: Vec<f64>,
    /// The model at the estimate (plus the floor, when fitted).
    pub model: Vec<f64>,
}

/// Everything a reconstruction reports.
#[derive(Clone, Debug, PartialEq)]
pub struct Reconstruction {
    /// mu_a used by the final model, 1/mm.
    pub mu_a: f64,
    /// Thesis eq. 2.16 estimate, 1/mm.
    pub mu_a_naive: f64,
    /// Closed-form finite-slab correction of the naive estimate, 1/mm.
    pub mu_a_closed_form_corrected: f64,
    /// Model-corrected late-slope estimate, 1/mm.
    pub mu_a_model_corrected: Option<f64>,
    /// mu_s', 1/mm.
    pub mu_s_prime: f64,
    /// 1-sigma uncertainty of `mu_s_prime` from the counting noise, 1/mm (see
    /// [`medium_sigmas`]).
    pub mu_s_prime_sigma_per_mm: f64,
    /// 1-sigma uncertainty of `mu_a` from the counting noise, 1/mm (see [`medium_sigmas`]).
    pub mu_a_sigma_per_mm: f64,
    /// mu_s' after each round.
    pub mu_s_history: Vec<f64>,
    /// Source amplitude.
    pub amplitude: f64,
    /// The fitted floor, counts per pixel per bin (0 with [`Background::Off`]).
    pub background_per_bin: f64,
    /// Its 1-sigma uncertainty from the counting noise (least-squares sandwich at the counts'
    /// dispersion, the medium and mask held; 0 with [`Background::Off`]).
    pub background_sigma_per_bin: f64,
    /// ||b - m||^2/||b||^2 at the end.
    pub relative_misfit: f64,
    /// The same misfit expected from Poisson noise alone, sum(b)/sum(b^2).
    pub poisson_misfit: f64,
    /// The model-bias test of the final fit (forward model, coefficients and mask as
    /// reconstructed, see [`misfit_test`]) against the counts, at the settings' dispersion:
    /// `biased` puts a reason in `low_confidence`. The mask's prior is part of the fit: with
    /// the default relative weights it alone leaves ~6 % excess misfit on 1e7 Poisson counts
    /// drawn from the very model fitted (z ~ 4.6; 0.6 % at 1e6, since that excess grows like
    /// the counts while the noise grows like their square root), so above ~5e6 camera counts
    /// the flag also fires when the prior, not the physics, limits the fit.
    pub misfit_test: MisfitTest,
    /// The re-crossing test ([`recrossing_test`]): the medium refitted with every crossing of
    /// the mask plane counted; a parameter it moves beyond the noise is named in
    /// `low_confidence`. `None` for the perforated-sheet model (it counts them already).
    pub recrossing_test: Option<RecrossingTest>,
    /// The perforated-sheet model's mask contrast ([`sheet_contrast`]); above
    /// [`SHEET_CONTRAST_LIMIT`] with the first-order sheet (`Settings::exact_sheet` off) a
    /// reason in `low_confidence`. `None` for the other models.
    pub sheet_contrast: Option<f64>,
    /// The most image pairs any of the final model's slab Green's functions summed
    /// ([`Forward::image_pairs`]).
    pub image_pairs: usize,
    /// Solver iterations per round.
    pub iterations: Vec<usize>,
    /// Reconstructed T normalised to [0, 1] (1st/99th percentiles).
    pub target: Vec<f64>,
    /// T in model units before normalisation.
    pub target_raw: Vec<f64>,
    /// Time-averaged frame, normalised.
    pub time_averaged: Vec<f64>,
    /// Early-photon frame, normalised (`frame`), and its gate bin (`gate`).
    pub early: EarlyPhotons,
    /// Closed-form (Patterson) optical properties.
    pub closed_form: Option<ClosedForm>,
    /// Pixel-summed data and model curves.
    pub curves: Curves,
    /// Total photons in the histogram.
    pub photons: f64,
    /// How the mask's regularisation weights were chosen in the last T update, with the
    /// noise check of that solve (see [`WeightChoice`]); `None` if the solve had none.
    pub weights_chosen: Option<WeightChoice>,
    /// Why the result should not be trusted (empty when it can be).
    pub low_confidence: Vec<String>,
}

/// Checks a known mask against the field: `[y][x]`, every value a fraction clear.
fn check_known_mask<'m>(forward: &Forward, mask: &'m [f64]) -> Result<&'m [f64], RecError> {
    let expected = forward.grid().pixels();
    if mask.len() != expected {
        return Err(RecError::KnownMaskShape {
            expected,
            got: mask.len(),
        });
    }
    match mask
        .iter()
        .enumerate()
        .find(|(_, v)| !(0.0..=1.0).contains(*v))
    {
        Some((index, &value)) => Err(RecError::KnownMaskValue { index, value }),
        None => Ok(mask),
    }
}

/// Checks a `[t][y][x]` histogram against the grid.
pub fn check_histogram(forward: &Forward, b: &[f64]) -> Result<f64, RecError> {
    let g = forward.grid();
    let expected = g.pixels() * g.nt;
    if b.len() != expected {
        return Err(RecError::ShapeMismatch {
            expected,
            got: b.len(),
        });
    }
    if let Some((index, &value)) = b
        .iter()
        .enumerate()
        .find(|(_, v)| !v.is_finite() || **v < 0.0)
    {
        return Err(RecError::BadValue { index, value });
    }
    let total: f64 = b.iter().sum();
    if total <= 0.0 {
        return Err(RecError::Empty);
    }
    Ok(total)
}

fn normalised_max(v: &[f64]) -> Vec<f64> {
    let m = v.iter().cloned().fold(0.0, f64::max);
    if m > 0.0 {
        v.iter().map(|x| x / m).collect()
    } else {
        v.to_vec()
    }
}

/// The naive and closed-form corrected mu_a of a slope fit (cheap: no model evaluation).
fn slope_mu_a(forward: &Forward, fit: &SlopeFit, mu_s: f64) -> (f64, f64) {
    let s = &forward.scene;
    let o = forward.optics(0.0, mu_s);
    let naive = (-fit.slope_per_ps / o.c).max(0.0);
    let o2 = forward.optics(naive, mu_s);
    let closed = (naive - o2.slab_decay_rate(s.d1_mm + s.d2_mm) / o.c).max(0.0);
    (naive, closed)
}

/// The mu_a estimates from a slope fit, all three reported: (naive, closed-form corrected,
/// model-corrected, the one `mode` chooses). The model-corrected one runs from `start` where
/// `mode` chooses it, from 0 where it is only reported.
pub(super) fn mu_a_estimates(
    forward: &Forward,
    fit: &SlopeFit,
    mu_s: f64,
    t: &[f64],
    mode: MuAMode,
    start: Option<f64>,
) -> (f64, f64, Option<f64>, f64) {
    let (naive, closed) = slope_mu_a(forward, fit, mu_s);
    let model = match mode {
        MuAMode::ModelCorrected => mu_a_model_corrected(forward, t, mu_s, fit, start),
        _ => mu_a_model_corrected(forward, t, mu_s, fit, None),
    };
    let chosen = match mode {
        MuAMode::Naive => naive,
        MuAMode::ClosedFormCorrected => closed,
        MuAMode::ModelCorrected => model.unwrap_or(closed),
    };
    (naive, closed, model, chosen)
}

/// The mu_a that `mode` chooses from a slope fit, where only it is wanted (the re-crossing
/// refit, the uncertainty's differences, the live fit): the model is evaluated only when
/// `mode` is the model-corrected estimate, from `start`.
pub(super) fn chosen_mu_a(
    forward: &Forward,
    fit: &SlopeFit,
    mu_s: f64,
    t: &[f64],
    mode: MuAMode,
    start: Option<f64>,
) -> f64 {
    let (naive, closed) = slope_mu_a(forward, fit, mu_s);
    match mode {
        MuAMode::Naive => naive,
        MuAMode::ClosedFormCorrected => closed,
        MuAMode::ModelCorrected => {
            mu_a_model_corrected(forward, t, mu_s, fit, start).unwrap_or(closed)
        }
    }
}

/// The T update for fixed optical properties. `u` is the model response at the current T
/// (for the counting noise's variance, `phi (a u + floor)`); `check`: whether fixed weights
/// get a [`WeightChoice`] with their noise check too (a discrepancy rule always does, starting
/// its search at `start`).
#[allow(clippy::too_many_arguments)]
fn update_target(
    forward: &Forward,
    b: &[f64],
    fit: &MediumFit,
    t: &[f64],
    settings: &Settings,
    state: Option<AdmmState>,
    iterations: Option<usize>,
    u: &[f64],
    check: bool,
    start: Option<f64>,
) -> (Vec<f64>, Option<AdmmState>, Option<WeightChoice>) {
    let p = forward.pieces_for(fit.mu_a, fit.mu_s_prime, Need::VALUE);
    let offset = forward.offset(&p);
    let a = if fit.amplitude.abs() > 0.0 {
        fit.amplitude
    } else {
        1.0
    };
    let floor = fit.background_per_bin;
    let rhs: Vec<f64> = b
        .iter()
        .zip(&offset)
        .map(|(bi, oi)| (bi - floor) / a - oi)
        .collect();
    let mut problem = LinearProblem::new(forward, &p, &rhs);
    let phi = dispersion(settings.count_dispersion);
    let checked = check || settings.weights.from_data();
    if checked {
        // the counts' variance about the current model, in the rhs's units
        let var: Vec<f64> = if u.len() == b.len() {
            u.iter()
                .map(|ui| phi * (fit.amplitude * ui + floor).max(0.0) / (a * a))
                .collect()
        } else {
            b.iter().map(|bi| phi * bi / (a * a)).collect()
        };
        problem = problem.with_variance(&var);
    }
    match settings.target {
        TargetSolver::Tikhonov if checked => {
            let (v, c) = tikhonov_checked(&problem, settings.weights, start);
            (v, None, c)
        }
        TargetSolver::Tikhonov => (tikhonov(&problem, settings.weights), None, None),
        TargetSolver::Admm { iterations: it } if checked => {
            let (v, st, c) = admm_checked(
                &problem,
                settings.weights,
                t,
                state,
                iterations.unwrap_or(it),
                start,
            );
            (v, Some(st), c)
        }
        TargetSolver::Admm { iterations: it } => {
            let w = admm_weights(&problem, settings.weights);
            let (v, st) = admm(&problem, w, t, state, iterations.unwrap_or(it));
            (v, Some(st), None)
        }
    }
}

/// A dispersion as the noise models take it: at least 1, 1 if not finite.
pub(super) fn dispersion(phi: f64) -> f64 {
    if phi.is_finite() {
        phi.max(1.0)
    } else {
        1.0
    }
}

/// The late slope of the pixel-summed curve with the floor taken off.
fn floor_slope(
    curve: &[f64],
    floor: f64,
    npix: usize,
    bin_ps: f64,
    settings: &Settings,
) -> Option<SlopeFit> {
    let c: Vec<f64> = curve.iter().map(|v| v - floor * npix as f64).collect();
    late_slope(&c, bin_ps, settings.slope_window.0, settings.slope_window.1)
}

/// Models expanded about a mean mask (the perforated sheet) see T as "fraction clear": T is
/// rescaled so that its 99th percentile is 1 (the amplitude is refitted, so the linear models
/// would not notice; the ADMM warm start is dropped since its variables are in the old scale)
/// and the model takes the mean of T clamped to [0, 1] as its reference.
/// T rescaled so that its 99th percentile is 1, as the perforated-sheet model reads it
/// (fraction of light let through); `None` if it has no positive finite values.
pub(super) fn fraction_clear(t: &[f64]) -> Option<Vec<f64>> {
    let mut s: Vec<f64> = t.iter().cloned().filter(|v| v.is_finite()).collect();
    if s.is_empty() {
        return None;
    }
    s.sort_by(|a, b| a.total_cmp(b));
    let hi = s[((s.len() - 1) as f64 * 0.99).round() as usize];
    (hi > 0.0).then(|| t.iter().map(|v| v / hi).collect())
}

/// Before a round: a known mask is held as it is (already fraction clear); a reconstructed one
/// is rescaled to fraction clear ([`fraction_clear`]); either sets the model's mean sheet.
fn follow_the_mask(forward: &Forward, t: &mut [f64], state: &mut Option<AdmmState>, known: bool) {
    if forward.scene.model != ModelKind::PerforatedSheet {
        return;
    }
    if let Some(clear) = fraction_clear(t).filter(|_| !known) {
        t.copy_from_slice(&clear);
        *state = None;
    }
    let clamped: Vec<f64> = t.iter().map(|v| v.clamp(0.0, 1.0)).collect();
    forward.set_sheet_reference(forward.mean_sheet(&clamped));
}

/// Runs the full schedule on a `[t][y][x]` histogram.
pub fn reconstruct(
    forward: &Forward,
    b: &[f64],
    settings: &Settings,
) -> Result<Reconstruction, RecError> {
    let photons = check_histogram(forward, b)?;
    if settings.exact_sheet
        && forward.scene.model == ModelKind::PerforatedSheet
        && forward.grid().lateral == Lateral::ZeroPadded
        && forward.scene.outside == Outside::Clear
    {
        return Err(RecError::ExactSheetClearOutside);
    }
    let g = forward.grid().clone();
    let npix = g.pixels();
    let mut low = Vec::new();
    let curve = pixel_sum(b, npix);
    let tavg = normalised_max(&time_averaged(b, npix));
    let EarlyPhotons { frame: early, gate } = early_photons(b, npix, settings.early_fraction);
    let early = normalised_max(&early);
    let scene = &forward.scene;
    let closed = closed_form(
        &curve,
        g.bin_ps,
        g.t0_ps,
        scene.d1_mm + scene.d2_mm,
        &forward.optics(0.0, 1.0),
    );
    let bg = settings.background.on();
    // the floor before any fit: the lowest bin of the pixel-summed curve (a bin before the
    // first arrivals where t0 leaves one, else the late tail); the joint fits refine it
    let mut floor = if bg {
        (curve.iter().cloned().fold(f64::MAX, f64::min) / npix as f64).max(0.0)
    } else {
        0.0
    };
    let mut slope = floor_slope(&curve, floor, npix, g.bin_ps, settings);
    if slope.as_ref().is_none_or(|s| s.bins_used < 4) {
        low.push("too few late bins above the noise for the mu_a slope".to_string());
    }
    // T starts as the time-averaged frame of the light (the floor's first estimate taken off)
    let known = settings.known_mask.is_some();
    let mut t = match &settings.known_mask {
        Some(m) => check_known_mask(forward, m)?.to_vec(),
        None if bg => {
            let light: Vec<f64> = b.iter().map(|v| (v - floor).max(0.0)).collect();
            normalised_max(&time_averaged(&light, npix))
        }
        None => tavg.clone(),
    };
    let mut mu_s = settings.mu_s_initial;
    let (mut naive, mut closed_corr, mut model_corr, mut mu_a) = match &slope {
        Some(s) => mu_a_estimates(forward, s, mu_s, &t, settings.mu_a_mode, None),
        None => (0.0, 0.0, None, 0.0),
    };
    let mut history = Vec::new();
    let mut starts = Vec::new();
    let mut iterations = Vec::new();
    let mut fit = MediumFit {
        mu_a,
        mu_s_prime: mu_s,
        amplitude: 0.0,
        background_per_bin: floor,
        relative_misfit: 1.0,
        iterations: 0,
        converged: false,
    };
    let mut state = None;
    let mut choice: Option<WeightChoice> = None;
    let rounds = settings.alternations.max(1);
    for round in 0..rounds {
        follow_the_mask(forward, &mut t, &mut state, known);
        starts.push(mu_s);
        if settings.exact_sheet {
            forward.set_sheet_defect(forward.sheet_defect(mu_a, mu_s, &t));
        }
        fit = match settings.medium {
            MediumSolver::RmsProp(o) => {
                fit_mu_s_rmsprop_with_floor(forward, &t, b, mu_a, mu_s, &o, bg)
            }
            MediumSolver::Lm(o) => {
                let mut fit = fit_medium_lm_with_floor(
                    forward,
                    &t,
                    b,
                    mu_a,
                    mu_s,
                    &Lm {
                        fit_mu_a: false,
                        ..o
                    },
                    bg,
                );
                if o.fit_mu_a {
                    fit = fit_medium_lm_with_floor(forward, &t, b, mu_a, fit.mu_s_prime, &o, bg);
                }
                fit
            }
        };
        mu_s = fit.mu_s_prime;
        if bg {
            floor = fit.background_per_bin;
            slope = floor_slope(&curve, floor, npix, g.bin_ps, settings);
        }
        if let Some(s) = &slope {
            (naive, closed_corr, model_corr, mu_a) =
                mu_a_estimates(forward, s, mu_s, &t, settings.mu_a_mode, Some(mu_a));
        }
        if joint_mu_a(settings) {
            mu_a = fit.mu_a;
        }
        fit.mu_a = mu_a;
        let settled = round > 0 && moved_within_tolerance(starts[round], mu_s, settings);
        let vp = varpro(forward, &t, b, mu_a, mu_s, Need::VALUE, bg);
        fit.amplitude = vp.amplitude;
        fit.background_per_bin = vp.background;
        history.push(mu_s);
        iterations.push(fit.iterations);
        let last = settled || round + 1 == rounds;
        // a known mask is held: only the medium is fitted
        if !known {
            // a data-driven rule searches its scale in the first and the last round and keeps
            // it in between (T changes little there)
            let round_settings = match choice {
                Some(c) if settings.weights.from_data() && !last => Settings {
                    weights: settings.weights.at_scale(c.scale),
                    ..settings.clone()
                },
                _ => settings.clone(),
            };
            let (nt, st, c) = update_target(
                forward,
                b,
                &fit,
                &t,
                &round_settings,
                state,
                None,
                &vp.u,
                last,
                choice.map(|c| c.scale),
            );
            t = nt;
            state = st;
            choice = c.or(choice);
        }
        if settled {
            break;
        }
        // the exact sheet's defect lags the rounds: the next round starts at the secant's fixed
        // point, mu_a following by its slope (a schedule of fixed rounds, the thesis's, runs
        // as printed)
        let holds_sheet = settings.exact_sheet && forward.scene.model == ModelKind::PerforatedSheet;
        let settles = settings.alternation_tolerance > 0.0;
        if let (true, Some(jump)) = (holds_sheet && settles, secant_jump(&starts, &history)) {
            mu_s = jump;
            if let (Some(s), false) = (&slope, joint_mu_a(settings)) {
                (naive, closed_corr, model_corr, mu_a) =
                    mu_a_estimates(forward, s, mu_s, &t, settings.mu_a_mode, Some(mu_a));
            }
        }
    }
    follow_the_mask(forward, &mut t, &mut state, known);
    if settings.exact_sheet {
        forward.set_sheet_defect(forward.sheet_defect(mu_a, mu_s, &t));
    }
    let vp = varpro(forward, &t, b, mu_a, mu_s, Need::VALUE, bg);
    // the curve the result shows is the model plus the floor
    let model_curve: Vec<f64> = pixel_sum(&vp.u, npix)
        .iter()
        .map(|v| v * vp.amplitude + vp.background * npix as f64)
        .collect();
    let background_sigma = match (bg, vp.evidence) {
        (false, _) => 0.0,
        // the mean of the samples before the arrivals; a floor's counts are Poisson (dark counts
        // and ambient photons are not replayed Monte Carlo photons)
        (true, n) if n > 0 => evidence_sigma(vp.background, n, 1.0),
        (true, _) => {
            linear_sigmas(
                &vp.u,
                vp.amplitude,
                vp.background,
                settings.count_dispersion,
            )
            .1
        }
    };
    let b2: f64 = b.iter().map(|v| v * v).sum();
    let poisson_misfit = photons / b2.max(1e-300);
    let m: Vec<f64> =
        vp.u.iter()
            .map(|v| v * vp.amplitude + vp.background)
            .collect();
    let test = misfit_test(
        b,
        &m,
        settings.count_dispersion,
        settings.count_variance_coefficients,
        settings.misfit_false_alarm,
    );
    if test.biased {
        low.push(format!(
            "model bias: misfit {:.3} x the counting noise (dispersion {:.2}), {:.1} sigma above \
             a right model (false-alarm rate {:.0e}); the model or the mask prior misses \
             structure the counts show",
            test.statistic, test.dispersion, test.z, test.false_alarm
        ));
    }
    let joint = matches!(settings.medium, MediumSolver::Lm(Lm { fit_mu_a: true, .. }));
    let mu_a_source = match (&slope, joint) {
        (Some(s), false) => MuASource::Slope {
            fit: s,
            mode: settings.mu_a_mode,
        },
        _ => MuASource::Joint,
    };
    let (sigma_s, sigma_a) = medium_sigmas(
        forward,
        &t,
        b,
        mu_a,
        mu_s,
        bg,
        settings.count_dispersion,
        mu_a_source,
    );
    let lm = match settings.medium {
        MediumSolver::Lm(o) => o,
        MediumSolver::RmsProp(_) => Lm::default(),
    };
    let recrossing = recrossing_test(
        forward,
        &t,
        b,
        FittedMedium {
            mu_s_prime: mu_s,
            mu_a,
            mu_s_prime_sigma: sigma_s,
            mu_a_sigma: sigma_a,
            source: mu_a_source,
        },
        bg,
        settings.count_dispersion,
        &lm,
        settings.misfit_false_alarm,
        settings.recrossing_tolerance,
    );
    if let Some(r) = recrossing.as_ref().filter(|r| r.biased()) {
        low.push(format!(
            "model bias in {}: counting the light that re-crosses the mask (mean sheet {:.2} \
             clear) moves mu_s' to {:.4}/mm ({:+.1} sigma) and mu_a to {:.4}/mm ({:+.1} sigma); \
             this model lets light cross the mask once, so its value rests on physics it lacks",
            r.moved.join(" and "),
            r.mean_sheet,
            r.mu_s_prime_per_mm,
            r.z_mu_s_prime,
            r.mu_a_per_mm,
            r.z_mu_a
        ));
    }
    let contrast =
        (forward.scene.model == ModelKind::PerforatedSheet).then(|| sheet_contrast(forward, &t));
    if let Some(c) =
        contrast.filter(|c| !settings.exact_sheet && (c.is_nan() || *c > SHEET_CONTRAST_LIMIT))
    {
        low.push(format!(
            "model validity in mu_s' and mu_a: the mask departs from its mean sheet ({:.2} clear) \
             by {c:.1} x that mean (rms), beyond the {SHEET_CONTRAST_LIMIT} up to which the \
             perforated-sheet model (first order in that departure) is accurate; on masked-slab \
             Monte Carlo of this contrast its mu_s' came out 10-19 % high",
            forward.sheet_reference()
        ));
    }
    for (name, value, sigma) in [("mu_s'", mu_s, sigma_s), ("mu_a", mu_a, sigma_a)] {
        if !(sigma.is_finite() && sigma <= settings.max_relative_sigma * value.abs()) {
            low.push(format!(
                "{name} = {value:.4} +- {sigma:.4}/mm: the counting noise leaves it uncertain by \
                 more than {:.0} % of its value",
                100.0 * settings.max_relative_sigma
            ));
        }
    }
    if bg && vp.evidence == 0 {
        low.push(
            "background: the window has no bins before the first arrivals, so the floor rests \
             on the late tail, where a model that misses the curve's shape also biases it"
                .to_string(),
        );
    }
    if photons < settings.min_photons {
        low.push(format!(
            "only {photons:.0} photons (< {:.0})",
            settings.min_photons
        ));
    }
    if !fit.converged {
        low.push("the mu_s' solver stopped at its iteration cap".to_string());
    }
    if let Some(step) = unsettled_step(&history, &starts, settings) {
        low.push(format!(
            "mu_s' did not settle: it still moved {:+.2} % in the last of {} rounds (the \
             schedule stops below {:.2} %), so the value depends on where the alternation \
             stopped",
            100.0 * step,
            history.len(),
            100.0 * settings.alternation_tolerance
        ));
    }
    if !(0.03..=90.0).contains(&mu_s) {
        low.push(format!(
            "mu_s' = {mu_s:.3}/mm is at the edge of the search range"
        ));
    }
    let target: Vec<f64> = if t.iter().all(|v| v.is_finite()) {
        normalise(&t)
    } else {
        low.push(
            "the target solve produced non-finite values; showing the time-averaged frame"
                .to_string(),
        );
        t = tavg.clone();
        tavg.clone()
    };
    Ok(Reconstruction {
        mu_a,
        mu_a_naive: naive,
        mu_a_closed_form_corrected: closed_corr,
        mu_a_model_corrected: model_corr,
        mu_s_prime: mu_s,
        mu_s_prime_sigma_per_mm: sigma_s,
        mu_a_sigma_per_mm: sigma_a,
        mu_s_history: history,
        amplitude: vp.amplitude,
        background_per_bin: vp.background,
        background_sigma_per_bin: background_sigma,
        relative_misfit: vp.misfit,
        poisson_misfit,
        misfit_test: test,
        recrossing_test: recrossing,
        sheet_contrast: contrast,
        image_pairs: forward.image_pairs(mu_a, mu_s),
        iterations,
        target,
        target_raw: t,
        time_averaged: tavg,
        early: EarlyPhotons { frame: early, gate },
        closed_form: closed,
        curves: Curves {
            data: curve,
            model: model_curve,
        },
        photons,
        weights_chosen: choice,
        low_confidence: low,
    })
}

/// State of the streaming reconstructor between photon batches.
#[derive(Clone, Debug, PartialEq)]
pub struct StreamState {
    /// Accumulated histogram, `[t][y][x]`.
    pub histogram: Vec<f64>,
    /// Current estimate of the medium (None before the first estimate).
    pub fit: Option<MediumFit>,
    /// Current T (physical units).
    pub target: Vec<f64>,
    /// ADMM state for warm starts.
    admm: Option<AdmmState>,
    /// Updates done.
    pub updates: usize,
}

/// One published estimate.
#[derive(Clone, Debug, PartialEq)]
pub struct StreamEstimate {
    /// mu_a, 1/mm.
    pub mu_a: f64,
    /// mu_s', 1/mm.
    pub mu_s_prime: f64,
    /// 1-sigma uncertainty of `mu_s_prime` from the counting noise, 1/mm ([`medium_sigmas`]
    /// at this estimate; NaN where the equations are singular).
    pub mu_s_prime_sigma: f64,
    /// 1-sigma uncertainty of `mu_a`, 1/mm, likewise.
    pub mu_a_sigma: f64,
    /// Normalised target.
    pub target: Vec<f64>,
    /// Photons so far.
    pub photons: f64,
    /// Relative misfit.
    pub relative_misfit: f64,
    /// Reasons for low confidence.
    pub low_confidence: Vec<String>,
    /// Pixel-summed data per time bin (photons).
    pub curve: Vec<f64>,
    /// The fitted model plus the floor, summed over the pixels per time bin, on the data's
    /// scale.
    pub model_curve: Vec<f64>,
    /// The fitted floor, counts per pixel per bin (0 with [`Background::Off`]).
    pub background_per_bin: f64,
}

/// A reconstructor fed by a growing histogram: each [`Streaming::step`] adds new counts and
/// refines the previous estimate by one LM step on the medium and a few warm-started ADMM
/// iterations. The caller owns the loop (and can stop between steps).
#[derive(Debug)]
pub struct Streaming<'a> {
    forward: &'a Forward,
    settings: Settings,
    /// ADMM iterations per step.
    pub admm_per_step: usize,
}

impl<'a> Streaming<'a> {
    /// A streaming reconstructor with the given settings.
    pub fn new(forward: &'a Forward, settings: Settings) -> Self {
        Streaming {
            forward,
            settings,
            admm_per_step: 10,
        }
    }

    /// The empty state.
    pub fn start(&self) -> StreamState {
        let g = self.forward.grid();
        StreamState {
            histogram: vec![0.0; g.pixels() * g.nt],
            fit: None,
            target: vec![],
            admm: None,
            updates: 0,
        }
    }

    /// Adds `counts` (`[t][y][x]`, the photons since the last step) and refines the estimate.
    /// Returns `None` for the estimate while there are too few photons to say anything.
    pub fn step(
        &self,
        mut state: StreamState,
        counts: &[f64],
    ) -> Result<(StreamState, Option<StreamEstimate>), RecError> {
        let f = self.forward;
        check_histogram(f, counts).or_else(|e| {
            if e == RecError::Empty {
                Ok(0.0)
            } else {
                Err(e)
            }
        })?;
        state
            .histogram
            .iter_mut()
            .zip(counts)
            .for_each(|(h, c)| *h += c);
        let photons: f64 = state.histogram.iter().sum();
        if photons < 1.0 {
            return Ok((state, None));
        }
        let npix = f.grid().pixels();
        let b = &state.histogram;
        let curve = pixel_sum(b, npix);
        let bg = self.settings.background.on();
        let prev = state.fit.clone();
        let floor0 = match (&prev, bg) {
            (_, false) => 0.0,
            (Some(p), true) => p.background_per_bin,
            (None, true) => (curve.iter().cloned().fold(f64::MAX, f64::min) / npix as f64).max(0.0),
        };
        if state.target.is_empty() {
            let light: Vec<f64> = b.iter().map(|v| (v - floor0).max(0.0)).collect();
            state.target = normalised_max(&time_averaged(&light, npix));
        }
        follow_the_mask(f, &mut state.target, &mut state.admm, false);
        let bin_ps = f.grid().bin_ps;
        let slope = floor_slope(&curve, floor0, npix, bin_ps, &self.settings);
        let (mu_a0, mu_s0) = match &prev {
            Some(p) => (p.mu_a, p.mu_s_prime),
            None => {
                let mu_s = self.settings.mu_s_initial;
                let mu_a = slope
                    .as_ref()
                    .map(|s| chosen_mu_a(f, s, mu_s, &state.target, MuAMode::ModelCorrected, None))
                    .unwrap_or(0.005);
                (mu_a, mu_s)
            }
        };
        let iters = if prev.is_none() { 3 } else { 1 };
        let mut fit = fit_medium_lm_with_floor(
            f,
            &state.target,
            b,
            mu_a0,
            mu_s0,
            &Lm {
                max_iterations: iters,
                ..Lm::default()
            },
            bg,
        );
        let slope = if bg {
            floor_slope(&curve, fit.background_per_bin, npix, bin_ps, &self.settings)
        } else {
            slope
        };
        // mu_a follows the current mu_s' and T through the model-corrected slope
        if let Some(s) = &slope {
            let mode = self.settings.mu_a_mode;
            fit.mu_a = chosen_mu_a(f, s, fit.mu_s_prime, &state.target, mode, Some(fit.mu_a));
        }
        let vp = varpro(
            f,
            &state.target,
            b,
            fit.mu_a,
            fit.mu_s_prime,
            Need::VALUE,
            bg,
        );
        fit.amplitude = vp.amplitude;
        fit.background_per_bin = vp.background;
        let settings = Settings {
            target: TargetSolver::Admm {
                iterations: self.admm_per_step,
            },
            ..self.settings.clone()
        };
        let (t, st, _) = update_target(
            f,
            b,
            &fit,
            &state.target,
            &settings,
            state.admm.take(),
            Some(self.admm_per_step),
            &vp.u,
            false,
            None,
        );
        let mut low = Vec::new();
        if photons < self.settings.min_photons {
            low.push(format!("only {photons:.0} photons"));
        }
        if !t.iter().all(|v| v.is_finite()) {
            low.push("target solve diverged; kept the previous target".to_string());
        } else {
            state.target = t;
            state.admm = st;
        }
        state.updates += 1;
        let vp = varpro(
            f,
            &state.target,
            b,
            fit.mu_a,
            fit.mu_s_prime,
            Need::VALUE,
            bg,
        );
        let model_curve = pixel_sum(&vp.u, npix)
            .iter()
            .map(|v| v * vp.amplitude + vp.background * npix as f64)
            .collect();
        // The counting-noise intervals of the offline result, at the current estimate: what a
        // precision stop (`acquire --until`) compares with its target.
        let joint = matches!(
            self.settings.medium,
            MediumSolver::Lm(Lm { fit_mu_a: true, .. })
        );
        let source = match (&slope, joint) {
            (Some(s), false) => MuASource::Slope {
                fit: s,
                mode: self.settings.mu_a_mode,
            },
            _ => MuASource::Joint,
        };
        let (mu_s_prime_sigma, mu_a_sigma) = medium_sigmas(
            f,
            &state.target,
            b,
            fit.mu_a,
            fit.mu_s_prime,
            bg,
            self.settings.count_dispersion,
            source,
        );
        let est = StreamEstimate {
            mu_a: fit.mu_a,
            mu_s_prime: fit.mu_s_prime,
            mu_s_prime_sigma,
            mu_a_sigma,
            target: normalise(&state.target),
            photons,
            relative_misfit: vp.misfit,
            low_confidence: low,
            curve,
            model_curve,
            background_per_bin: vp.background,
        };
        state.fit = Some(fit);
        Ok((state, Some(est)))
    }
}

#[cfg(test)]
mod tests {
    use super::secant_jump;

    /// A round that contracts linearly onto its fixed point: one secant step lands on it; a
    /// residual that changes sign or grows, or a contraction near 1, takes no jump, and the
    /// jump is capped.
    #[test]
    fn the_secant_jump_lands_on_a_linear_fixed_point_and_keeps_its_guards() {
        let (fixed, r) = (1.02, 0.8);
        let phi = |s: f64| fixed + r * (s - fixed);
        let starts = [0.95, phi(0.95)];
        let history = [phi(starts[0]), phi(starts[1])];
        let jump = secant_jump(&starts, &history).expect("a jump");
        assert!((jump - fixed).abs() < 1e-12, "{jump}");
        // oscillating (the residual changes sign), growing, and too slow to trust
        let osc = |s: f64| fixed - 0.5 * (s - fixed);
        assert_eq!(
            secant_jump(&[0.95, osc(0.95)], &[osc(0.95), osc(osc(0.95))]),
            None
        );
        let grow = |s: f64| fixed + 1.2 * (s - fixed);
        assert_eq!(
            secant_jump(&[0.95, grow(0.95)], &[grow(0.95), grow(grow(0.95))]),
            None
        );
        let slow = |s: f64| fixed + 0.97 * (s - fixed);
        assert_eq!(
            secant_jump(&[0.95, slow(0.95)], &[slow(0.95), slow(slow(0.95))]),
            None
        );
        // far from the fixed point the jump stops at 5 % of mu_s'
        let far = |s: f64| 2.0 + 0.9 * (s - 2.0);
        let capped = secant_jump(&[1.0, far(1.0)], &[far(1.0), far(far(1.0))]).expect("a jump");
        assert!((capped / far(far(1.0)) - 1.05).abs() < 1e-12, "{capped}");
        assert_eq!(secant_jump(&[1.0], &[1.01]), None);
    }
}
