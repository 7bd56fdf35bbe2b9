//! From a measurement folder and a model choice to the numerical scene of `recon`: the
//! mapping every reconstruction uses (the `recon` command, run reports, the live
//! reconstruction, the bench studies), as plain types that know no command line.

use allphotons_config::{Illumination, Irf as ConfigIrf, MaskOutsideFov, ScatterScene};
use allphotons_files::folder::Measurement;
use allphotons_recon::scatter::{
    Grid, Illumination as RecIllumination, ImageTerms, Irf, KernelKind, Lateral, ModelKind,
    Outside, SlabScene,
};
use ndarray::Array3;

/// Why a scene and a model choice do not make a numerical scene.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SceneError {
    /// `tsub` outside 1..=64.
    #[error("the model's fine time samples per bin (tsub) must be between 1 and 64, got {tsub}")]
    Tsub {
        /// The value asked for.
        tsub: usize,
    },
    /// An image-pair count with the thesis kernel, which has its own four image terms.
    #[error(
        "an image-pair count applies to the extrapolated kernel; the thesis kernel is \
         defined by its four image terms (m = 0, -1)"
    )]
    PairsWithThesisKernel,
    /// An image-pair count of zero.
    #[error("the image-pair count must be at least 1, got 0")]
    NoPairs,
    /// scene.toml names an illumination image the caller did not load.
    #[error("scene.toml names illumination.file = {file} but it was not loaded")]
    IlluminationNotLoaded {
        /// The file, as scene.toml gives it (quoted).
        file: String,
    },
    /// An illumination this build cannot model.
    #[error("scene.toml [illumination] {what} is not supported")]
    IlluminationUnsupported {
        /// The illumination, as parsed.
        what: String,
    },
    /// scene.toml names an IRF file the caller did not load.
    #[error("scene.toml names sensor.irf = {file} but it was not loaded")]
    IrfNotLoaded {
        /// The file, as scene.toml gives it (quoted).
        file: String,
    },
    /// An IRF this build cannot model.
    #[error("scene.toml sensor irf {what} is not supported")]
    IrfUnsupported {
        /// The IRF, as parsed.
        what: String,
    },
}

/// How the sample is modelled: the forward model, the slab kernel's boundary condition, the
/// lateral boundary, the fine time sampling and the image sum.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReconModel {
    /// The forward model.
    pub model: ModelKind,
    /// The slab kernel's boundary condition.
    pub kernel: KernelKind,
    /// Periodic or zero-padded lateral convolutions.
    pub lateral: Lateral,
    /// Fine time samples per bin, 1 to 64.
    pub tsub: usize,
    /// Image-source pairs of the extrapolated kernel; `None`: as many as converge.
    pub image_pairs: Option<usize>,
}

impl Default for ReconModel {
    /// The full slab with the extrapolated kernel, periodic, 4 samples per bin, converged.
    fn default() -> Self {
        ReconModel {
            model: ModelKind::FullSlab,
            kernel: KernelKind::Extrapolated,
            lateral: Lateral::Periodic,
            tsub: 4,
            image_pairs: None,
        }
    }
}

impl ReconModel {
    /// The live reconstruction's model from rig.toml's `[recon]` (periodic, 4 samples per bin,
    /// a converged image sum: what the live path can afford at every update).
    pub fn live(recon: &allphotons_config::rig::ReconSettings) -> Self {
        use allphotons_config::rig::{KernelName, ModelName};
        ReconModel {
            model: match recon.model {
                ModelName::Thesis => ModelKind::Thesis,
                ModelName::PerforatedSheet => ModelKind::PerforatedSheet,
                _ => ModelKind::FullSlab,
            },
            kernel: match recon.kernel {
                KernelName::Thesis => KernelKind::Thesis,
                _ => KernelKind::Extrapolated,
            },
            ..ReconModel::default()
        }
    }

    /// The image-sum setting, checked against the kernel.
    pub fn images(&self) -> Result<ImageTerms, SceneError> {
        match (self.image_pairs, self.kernel) {
            (None, _) => Ok(ImageTerms::Converged),
            (Some(_), KernelKind::Thesis) => Err(SceneError::PairsWithThesisKernel),
            (Some(0), _) => Err(SceneError::NoPairs),
            (Some(p), _) => Ok(ImageTerms::Pairs(p)),
        }
    }

    /// The model's and the kernel's names, for reports.
    pub fn names(&self) -> (&'static str, &'static str) {
        (self.model.name(), self.kernel.name())
    }
}

/// Builds the numerical scene for a histogram of `(ny, nx, nt)`.
pub fn slab_scene(
    scene: &ScatterScene,
    irf: Option<&[f64]>,
    illumination_image: Option<&[f64]>,
    shape: (usize, usize, usize),
    model: &ReconModel,
) -> Result<SlabScene, SceneError> {
    if model.tsub == 0 || model.tsub > 64 {
        return Err(SceneError::Tsub { tsub: model.tsub });
    }
    let (ny, nx, nt) = shape;
    let p = scene.sensor.pixel_pitch_mm;
    let illumination = match &scene.illumination {
        Illumination::Uniform => RecIllumination::Uniform,
        Illumination::Gaussian {
            sigma_mm,
            center_mm,
        } => RecIllumination::Gaussian {
            sigma_mm: *sigma_mm,
            center_mm: center_mm.unwrap_or([0.5 * nx as f64 * p, 0.5 * ny as f64 * p]),
        },
        Illumination::Image { file } => match illumination_image {
            Some(img) => RecIllumination::Image(img.to_vec()),
            None => {
                return Err(SceneError::IlluminationNotLoaded {
                    file: format!("{file:?}"),
                })
            }
        },
        other => {
            return Err(SceneError::IlluminationUnsupported {
                what: format!("{other:?}"),
            })
        }
    };
    let s = &scene.sensor;
    let irf = match (&s.irf, irf) {
        (ConfigIrf::None, _) => Irf::None,
        (ConfigIrf::Gaussian { fwhm_ps }, _) => Irf::Gaussian { fwhm_ps: *fwhm_ps },
        (ConfigIrf::File(_), Some(v)) => Irf::Sampled(v.to_vec()),
        (ConfigIrf::File(p), None) => {
            return Err(SceneError::IrfNotLoaded {
                file: format!("{p:?}"),
            })
        }
        (other, _) => {
            return Err(SceneError::IrfUnsupported {
                what: format!("{other:?}"),
            })
        }
    };
    Ok(SlabScene {
        grid: Grid {
            ny,
            nx,
            nt,
            pitch_mm: s.pixel_pitch_mm,
            bin_ps: s.bin_width_ps,
            t0_ps: s.t0_ps,
            tsub: model.tsub,
            lateral: model.lateral,
            irf,
        },
        n: scene.medium.n,
        n_outside: scene.medium.n_outside,
        d1_mm: scene.medium.d1_mm,
        d2_mm: scene.medium.d2_mm,
        outside: match scene.medium.mask_outside_fov {
            MaskOutsideFov::Clear => Outside::Clear,
            _ => Outside::Opaque,
        },
        kernel: model.kernel,
        images: model.images()?,
        model: model.model,
        illumination,
    })
}

/// The scene of a loaded measurement folder.
pub fn measurement_scene(m: &Measurement, model: &ReconModel) -> Result<SlabScene, SceneError> {
    let irf = m.irf.as_ref().map(|a| a.to_vec());
    let img = m
        .illumination_image
        .as_ref()
        .map(|a| a.iter().cloned().collect::<Vec<f64>>());
    slab_scene(
        &m.scene,
        irf.as_deref(),
        img.as_deref(),
        m.histogram.dim(),
        model,
    )
}

/// (y, x, t) array to the `[t][y][x]` layout of `recon`.
pub fn to_tyx(h: &Array3<f64>) -> Vec<f64> {
    let (ny, nx, nt) = h.dim();
    let mut out = vec![0.0; ny * nx * nt];
    for ((y, x, t), v) in h.indexed_iter() {
        out[(t * ny + y) * nx + x] = *v;
    }
    out
}

/// `[t][y][x]` back to a (y, x, t) array.
pub fn from_tyx(v: &[f64], ny: usize, nx: usize, nt: usize) -> Array3<f64> {
    Array3::from_shape_fn((ny, nx, nt), |(y, x, t)| v[(t * ny + y) * nx + x])
}
