//! The model and method flags shared by `recon`, `synth scatter`, `demo`, `runs report` and
//! `bench`: clap's view of a reconstruction, turned into the engine's plain
//! [`ReconModel`] and `recon`'s [`Settings`].

use allphotons_engine::scatter_setup::ReconModel;
use allphotons_recon::scatter::estimate::{Lm, RmsProp};
use allphotons_recon::scatter::{
    Background, KernelKind, Lateral, MediumSolver, ModelKind, MuAMode, Settings, TargetSolver,
    Weights,
};
use clap::{Args, ValueEnum};

/// Forward model choice on the command line.
#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub enum ModelArg {
    /// The thesis's two-half-slab model (eq. 2.8).
    Thesis,
    /// Thesis lateral transfer with the full-slab temporal envelope (equals the full slab at T = 1).
    FullSlab,
    /// A thin absorbing sheet with holes inside the full slab, every re-crossing of the sheet
    /// plane counted (solved exactly in `recon`: the first-order model about the mean sheet
    /// corrected each round; the live view keeps the first order).
    PerforatedSheet,
    /// Fit the full slab, then with a floor, the perforated sheet (with and without a floor)
    /// and last the thesis model padded, and keep the first whose model-bias tests pass
    /// (`recon` only; result.json lists every candidate in `model_choice`).
    Auto,
}

/// Kernel boundary condition on the command line.
#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub enum KernelArg {
    /// Zero boundary on the faces, four image terms (thesis eq. 2.7, lateral term corrected).
    Thesis,
    /// Extrapolated boundary (Contini 1997).
    Extrapolated,
}

/// Lateral boundary treatment.
#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub enum LateralArg {
    /// Periodic convolutions (exact Fourier solves).
    Periodic,
    /// Zero-padded (linear) convolutions.
    Padded,
}

/// The histogram's time axis and IRF (scene.toml's `[sensor]` bin width, t0 and IRF, and the
/// bin count): the one group of these flags, shared by `synth scatter` and `simulate replay`.
/// (`simulate mc` keeps its own, whose help says what each means for a Monte Carlo run.)
#[derive(Clone, Debug, Args)]
pub struct SensorFlags {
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
}

/// How the sample is modelled: shared by `recon` and `synth scatter`.
#[derive(Clone, Debug, Args)]
pub struct ModelFlags {
    /// Forward model.
    #[arg(long, value_enum, default_value_t = ModelArg::FullSlab)]
    pub model: ModelArg,
    /// Slab kernel boundary condition.
    #[arg(long, value_enum, default_value_t = KernelArg::Extrapolated)]
    pub kernel: KernelArg,
    /// Lateral boundary treatment.
    #[arg(long, value_enum, default_value_t = LateralArg::Periodic)]
    pub lateral: LateralArg,
    /// Fine time samples per bin in the model.
    #[arg(long, default_value_t = 4)]
    pub tsub: usize,
    /// Image-source pairs the extrapolated kernel sums (taken in the order m = 0, 1, -1, 2,
    /// ...); default: as many as converge to 1e-12 over the time window. The thesis kernel has
    /// its printed two pairs (four image terms) and takes no count.
    #[arg(long)]
    pub image_pairs: Option<usize>,
}

impl ModelFlags {
    /// Whether `--model auto` asks for the automatic choice.
    pub fn auto(&self) -> bool {
        self.model == ModelArg::Auto
    }

    /// The kernel, lateral boundary and sampling these flags give the candidates of
    /// `--model auto` (the model itself is each candidate's).
    pub fn auto_base(&self) -> anyhow::Result<ReconModel> {
        ModelFlags {
            model: ModelArg::FullSlab,
            ..self.clone()
        }
        .to_model()
    }

    /// The model these flags choose, checked with the flags' names in the messages.
    pub fn to_model(&self) -> anyhow::Result<ReconModel> {
        if self.auto() {
            anyhow::bail!(
                "--model auto chooses among fitted models and applies to `recon` only; name one \
                 model here (full-slab, thesis or perforated-sheet)"
            );
        }
        match (self.image_pairs, self.kernel) {
            (Some(_), KernelArg::Thesis) => anyhow::bail!(
                "--image-pairs applies to the extrapolated kernel; the thesis kernel is defined \
                 by its four image terms (m = 0, -1): leave --image-pairs out or use \
                 --kernel extrapolated"
            ),
            (Some(0), _) => anyhow::bail!("--image-pairs must be at least 1, got 0"),
            _ => {}
        }
        if self.tsub == 0 || self.tsub > 64 {
            anyhow::bail!("--tsub must be between 1 and 64, got {}", self.tsub);
        }
        Ok(ReconModel {
            model: model_kind(self.model),
            kernel: kernel_kind(self.kernel),
            lateral: match self.lateral {
                LateralArg::Periodic => Lateral::Periodic,
                LateralArg::Padded => Lateral::ZeroPadded,
            },
            tsub: self.tsub,
            image_pairs: self.image_pairs,
        })
    }
}

fn model_kind(m: ModelArg) -> ModelKind {
    match m {
        ModelArg::Thesis => ModelKind::Thesis,
        ModelArg::FullSlab => ModelKind::FullSlab,
        ModelArg::PerforatedSheet => ModelKind::PerforatedSheet,
        // Refused by `to_model` before this is reached; `auto_base` asks for the full slab.
        ModelArg::Auto => ModelKind::FullSlab,
    }
}

fn kernel_kind(k: KernelArg) -> KernelKind {
    match k {
        KernelArg::Thesis => KernelKind::Thesis,
        KernelArg::Extrapolated => KernelKind::Extrapolated,
    }
}

/// Which parts of the method to use.
#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub enum PresetArg {
    /// allphotons' defaults: joint LM, model-corrected mu_a, ADMM with relative weights.
    Default,
    /// The thesis as printed: RMSProp, naive mu_a, ADMM with lambda1 = 8e-4, lambda2 = 1e-3 lambda1, rho = 1.
    Thesis,
}

/// mu_s' solver.
#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub enum MediumArg {
    /// Levenberg-Marquardt on (mu_s', mu_a) with the amplitude eliminated.
    Lm,
    /// The thesis's RMSProp on mu_s' (step 5e-2, <= 300 iterations, 0.01 % stop).
    Rmsprop,
}

/// Target solver.
#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub enum TargetArg {
    /// ADMM with L1 + TV priors (Algorithm 1).
    Admm,
    /// Tikhonov (eq. 2.24).
    Tikhonov,
}

/// mu_a estimate between rounds.
#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub enum MuAArg {
    /// -slope/c (eq. 2.16).
    Naive,
    /// -slope/c - pi^2 D/(d + 2 z_e)^2.
    ClosedForm,
    /// Data slope minus the model's own slope at mu_a = 0.
    Model,
}

/// Weight rule.
#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub enum WeightsArg {
    /// Fractions of ||P^T b||_inf and ||P^T P|| (scale-free).
    Relative,
    /// The thesis's absolute values in the JAX reference's normalisation.
    Thesis,
    /// The relative fractions times one scale chosen so that the misfit matches the expected
    /// counting noise (the discrepancy principle).
    Discrepancy,
    /// The relative fractions times one scale chosen by the least estimated risk (SURE).
    Sure,
}

/// Method settings on the command line; unset flags come from the preset.
#[derive(Clone, Debug, Args)]
pub struct MethodFlags {
    /// Starting point for every other method flag.
    #[arg(long, value_enum, default_value_t = PresetArg::Default)]
    pub preset: PresetArg,
    /// mu_s' solver.
    #[arg(long, value_enum)]
    pub medium_solver: Option<MediumArg>,
    /// Target solver.
    #[arg(long, value_enum)]
    pub solver: Option<TargetArg>,
    /// mu_a estimate.
    #[arg(long, value_enum)]
    pub mu_a: Option<MuAArg>,
    /// Weight rule.
    #[arg(long, value_enum)]
    pub weights: Option<WeightsArg>,
    /// L1 weight as a fraction of ||P^T b||_inf (relative weights).
    #[arg(long)]
    pub l1: Option<f64>,
    /// TV weight as a fraction of ||P^T b||_inf (relative weights).
    #[arg(long)]
    pub tv: Option<f64>,
    /// Tikhonov weight as a fraction of ||P^T P|| (relative weights).
    #[arg(long)]
    pub tikhonov: Option<f64>,
    /// ADMM iterations per update.
    #[arg(long)]
    pub admm_iterations: Option<usize>,
    /// Rounds of the mu_s' / T alternation.
    #[arg(long)]
    pub alternations: Option<usize>,
    /// Initial mu_s', 1/mm.
    #[arg(long)]
    pub mu_s_initial: Option<f64>,
    /// A constant floor beside the scattered light (dark counts, ambient light), fitted with
    /// the medium and the target: `off` or `uniform` (one floor for every pixel and bin).
    #[arg(long, value_enum)]
    pub background: Option<BackgroundArg>,
}

/// The background floor on the command line.
#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub enum BackgroundArg {
    /// No floor: the counts are the scattered light alone.
    Off,
    /// One non-negative floor in every pixel and bin, fitted jointly.
    Uniform,
}

impl MethodFlags {
    /// Resolves the flags into settings.
    pub fn settings(&self) -> anyhow::Result<Settings> {
        let mut s = match self.preset {
            PresetArg::Default => Settings::default(),
            PresetArg::Thesis => Settings::thesis(),
        };
        if let Some(m) = self.medium_solver {
            s.medium = match m {
                MediumArg::Lm => MediumSolver::Lm(Lm::default()),
                MediumArg::Rmsprop => MediumSolver::RmsProp(RmsProp::default()),
            };
        }
        let admm_it = match s.target {
            TargetSolver::Admm { iterations } => iterations,
            _ => 50,
        };
        let admm_it = self.admm_iterations.unwrap_or(admm_it);
        if let Some(t) = self.solver {
            s.target = match t {
                TargetArg::Admm => TargetSolver::Admm {
                    iterations: admm_it,
                },
                TargetArg::Tikhonov => TargetSolver::Tikhonov,
            };
        } else if let TargetSolver::Admm { .. } = s.target {
            s.target = TargetSolver::Admm {
                iterations: admm_it,
            };
        }
        if let Some(m) = self.mu_a {
            s.mu_a_mode = match m {
                MuAArg::Naive => MuAMode::Naive,
                MuAArg::ClosedForm => MuAMode::ClosedFormCorrected,
                MuAArg::Model => MuAMode::ModelCorrected,
            };
        }
        if let Some(w) = self.weights {
            s.weights = match w {
                WeightsArg::Thesis => Weights::Thesis,
                WeightsArg::Relative => Weights::relative_default(),
                WeightsArg::Discrepancy => Weights::discrepancy_default(),
                WeightsArg::Sure => Weights::sure_default(),
            };
        }
        if self.l1.is_some() || self.tv.is_some() || self.tikhonov.is_some() {
            // The fractions of the relative weights, or of the rule that scales them.
            let pick = |l1: f64, tv: f64, tikhonov: f64| {
                (
                    self.l1.unwrap_or(l1),
                    self.tv.unwrap_or(tv),
                    self.tikhonov.unwrap_or(tikhonov),
                )
            };
            s.weights = match s.weights {
                Weights::Thesis => match Weights::relative_default() {
                    Weights::Relative { l1, tv, tikhonov } => {
                        let (l1, tv, tikhonov) = pick(l1, tv, tikhonov);
                        Weights::Relative { l1, tv, tikhonov }
                    }
                    _ => unreachable!("relative_default is relative"),
                },
                Weights::Relative { l1, tv, tikhonov } => {
                    let (l1, tv, tikhonov) = pick(l1, tv, tikhonov);
                    Weights::Relative { l1, tv, tikhonov }
                }
                Weights::Discrepancy { l1, tv, tikhonov } => {
                    let (l1, tv, tikhonov) = pick(l1, tv, tikhonov);
                    Weights::Discrepancy { l1, tv, tikhonov }
                }
                Weights::Sure { l1, tv, tikhonov } => {
                    let (l1, tv, tikhonov) = pick(l1, tv, tikhonov);
                    Weights::Sure { l1, tv, tikhonov }
                }
                other => anyhow::bail!(
                    "--l1/--tv/--tikhonov do not apply to {} weights",
                    other.name()
                ),
            };
        }
        for (name, v) in [
            ("--l1", self.l1),
            ("--tv", self.tv),
            ("--tikhonov", self.tikhonov),
        ] {
            if let Some(v) = v {
                if !(v.is_finite() && v >= 0.0) {
                    anyhow::bail!("{name} must be a finite number >= 0, got {v}");
                }
            }
        }
        if let Some(a) = self.alternations {
            if a == 0 {
                anyhow::bail!("--alternations must be at least 1");
            }
            s.alternations = a;
        }
        if let Some(m) = self.mu_s_initial {
            if !(m.is_finite() && m > 0.0) {
                anyhow::bail!("--mu-s-initial must be > 0 /mm, got {m}");
            }
            s.mu_s_initial = m;
        }
        if let Some(b) = self.background {
            s.background = match b {
                BackgroundArg::Off => Background::Off,
                BackgroundArg::Uniform => Background::Uniform,
            };
        }
        Ok(s)
    }
}
