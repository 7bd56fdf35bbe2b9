//! Localization of hidden tags around a corner from an intensity image of a relay wall.
//!
//! The physics is docs/design.md 4.2 and docs/physics-references.md D: a tag is an isotropic point
//! emitter, the wall is Lambertian, so each tag paints `J n.(o - d)/|o - d|^3` on the wall and the
//! images of several tags add. The pieces:
//!
//! - [`model`]: the forward model for K tags on arbitrary wall geometry (per-pixel points,
//!   normals and gain, pixel-footprint integration, smooth background, optional laser-spot
//!   brightness, one second-bounce term per known [`Reflector`] with its albedo) with its
//!   analytic Jacobian;
//! - [`localize()`]: parametric localization, Poisson maximum likelihood (or least squares for
//!   calibrated float images) by Levenberg-Marquardt, multi-start from the image, with K and the
//!   background chosen together by BIC, and per-tag uncertainty from the Fisher information;
//! - [`omp`]: the linear baseline, a voxel dictionary solved by orthogonal matching pursuit;
//! - [`crb`]: the Cramer-Rao bound for a scene and photon budget from the same model;
//! - [`merge`]: how close a second tag could hide inside each fitted one, or how close it and its
//!   nearest neighbour could come before they merge (the resolution figure every
//!   [`TagEstimate`] carries), and the `possibly_merged` check;
//! - [`calibration`]: the rigid stage-to-wall transform from a stage scan;
//! - [`synth`]: noiseless scene rendering (tags, background, second-bounce clutter off a floor
//!   and further reflectors) for tests and the `synth` command; noise is drawn by the caller.
//!
//! Nothing here does I/O or panics on bad data: problems come back as [`LocalizeError`] or as
//! flags on the result (e.g. [`TagEstimate::low_confidence`]).

#![warn(missing_docs)]

pub mod calibration;
pub mod crb;
mod linalg;
mod lm;
pub mod merge;
pub mod model;
pub mod omp;
mod order;
pub mod room;
pub mod synth;

pub use lm::NoiseModel;
pub use model::{
    Background, Brightness, FloorPlane, HiddenVolume, Normals, Reflector, ReflectorTerms, TagModel,
    Vec3, Wall,
};
pub use order::{
    fisher_information, localize, select, ConfidenceIssue, Localization, LocalizeOptions,
    OrderCandidate, ReflectorAlbedo, RoomGate, Selected, TagEstimate, ROOM_GATE_ADDED_THRESHOLD,
    ROOM_GATE_THRESHOLD,
};
pub use room::{LearnedReflector, RoomSide};

/// What can go wrong in localization, calibration or the bound.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum LocalizeError {
    /// Two inputs that must match in size do not.
    #[error("{what}: expected {expected} values, found {found}; the image and the wall must have one entry per pixel")]
    ShapeMismatch {
        /// Which input.
        what: &'static str,
        /// Expected number of entries.
        expected: usize,
        /// Number found.
        found: usize,
    },
    /// A NaN or infinity in an input.
    #[error("{what}: entry {index} is not finite (NaN or infinity); fix or mask that pixel")]
    NonFinite {
        /// Which input.
        what: &'static str,
        /// Flat index of the first bad entry.
        index: usize,
    },
    /// A negative value in a photon-count image.
    #[error("image pixel {index} is negative ({value}); photon counts must be >= 0 (use the gaussian noise model for calibrated, background-subtracted float images)")]
    NegativeCounts {
        /// Flat pixel index.
        index: usize,
        /// The value found.
        value: f64,
    },
    /// An image without any signal.
    #[error("the image holds no signal (all pixels are zero or constant)")]
    EmptyImage,
    /// A wall normal of zero length or with non-finite entries.
    #[error("wall normal{} is zero or not finite; give a unit vector pointing to the hidden side", match .index { Some(i) => format!(" of pixel {i}"), None => String::new() })]
    InvalidNormal {
        /// Pixel, or `None` for a wall-wide normal.
        index: Option<usize>,
    },
    /// The hidden volume is not entirely in front of the wall.
    #[error("hidden volume is not on the hidden side of the wall (its nearest corner is {clearance_m:.4} m in front of the wall along the wall normal; it must be > 0): flip the normal or move the volume")]
    HiddenVolumeWrongSide {
        /// Smallest distance of a corner in front of the wall, metres (<= 0).
        clearance_m: f64,
    },
    /// An option out of range.
    #[error("invalid option `{name}`: {reason}")]
    InvalidOption {
        /// The option.
        name: &'static str,
        /// What is wrong and what is allowed.
        reason: String,
    },
    /// Too few or collinear calibration points.
    #[error(
        "stage calibration needs at least 3 point pairs that are not collinear (got {points})"
    )]
    DegenerateCalibration {
        /// Number of pairs given.
        points: usize,
    },
    /// No start of the fit reached finite values.
    #[error("no fit reached finite values; check the image and the wall geometry")]
    NoFit,
}

/// Small deterministic generator (SplitMix64) for random starts, so results are reproducible
/// without an RNG dependency.
#[derive(Debug, Clone)]
pub(crate) struct SplitMix(u64);

impl SplitMix {
    pub(crate) fn new(seed: u64) -> Self {
        Self(seed)
    }

    pub(crate) fn next_f64(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// Validates an image against a wall: length, finiteness, and (for counts) non-negativity.
pub(crate) fn check_image(
    wall: &Wall,
    image: &[f64],
    noise: NoiseModel,
) -> Result<(), LocalizeError> {
    if image.len() != wall.len() {
        return Err(LocalizeError::ShapeMismatch {
            what: "image vs wall points",
            expected: wall.len(),
            found: image.len(),
        });
    }
    if let Some(index) = image.iter().position(|v| !v.is_finite()) {
        return Err(LocalizeError::NonFinite {
            what: "image",
            index,
        });
    }
    if noise == NoiseModel::Poisson {
        if let Some(index) = image.iter().position(|v| *v < 0.0) {
            return Err(LocalizeError::NegativeCounts {
                index,
                value: image[index],
            });
        }
    }
    let first = image[0];
    if image.iter().all(|v| *v == first) {
        return Err(LocalizeError::EmptyImage);
    }
    Ok(())
}
