//! Imaging through a scattering slab with a hidden mask (thesis chapter 2, docs/design.md 4.1).
//!
//! Data flow: [`grid::Grid`] fixes the sampling; [`kernel`] evaluates slab Green's functions;
//! [`transfer`] turns them into per-frequency time responses; [`model`] assembles the thesis
//! forward model and the full-slab model as affine maps of the mask T; [`estimate`] fits mu_a and
//! mu_s'; [`target`] solves for T; [`pipeline`] runs the alternating schedule and the
//! streaming reconstructor.

pub mod kernel;
pub mod optics;

pub use kernel::{Grad3, SlabGreen, SourceDepth};
pub use optics::{boundary_factor_a, ImageTerms, KernelKind, Optics, C0_MM_PER_PS};
mod black_sheet;
pub mod fft2;
pub mod grid;
pub mod model;
pub mod sheet;

pub mod transfer;

pub use grid::{Grid, Irf, Lateral, Outside};
pub use illum::Illumination;
pub use model::{Forward, ModelKind, Pieces, SheetDefect, SlabScene};
pub use transfer::{Component, Need};
pub mod baseline;
pub mod estimate;
pub mod metrics;
pub mod misfit;
pub mod pipeline;
pub mod recrossing;
pub mod target;
pub mod uncertainty;

pub use misfit::{misfit_test, MisfitTest};
pub use pipeline::{
    reconstruct, Background, Curves, MediumSolver, MuAMode, RecError, Reconstruction, Settings,
    StreamEstimate, StreamState, Streaming, TargetSolver,
};
pub use recrossing::{
    recrossing_test, sheet_contrast, FittedMedium, RecrossingTest, RECROSSING_TOLERANCE,
    SHEET_CONTRAST_LIMIT,
};
pub use target::{NoiseCheck, WeightChoice, Weights};
pub use uncertainty::{medium_sigmas, MuASource};
pub mod illum;
pub mod synth;
