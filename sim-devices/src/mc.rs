//! Monte Carlo photon transport through a homogeneous slab, or a stack of two layers, with an
//! embedded thin mask.
//!
//! Stacks ([`run_stack`]): layer 1 fills `0 <= z <= t1`, layer 2 `t1 <= z <= t1 + t2`, each with
//! its own `mu_a`, `mu_s`, `g` and `n`; at the interface the photon is reflected or refracted
//! exactly as at a face (Fresnel draw, Snell's law, MCML section 3.7), and the optical depth of
//! a flight carries over into the next layer at its `mu_t` (MCML section 3.6). The mask depth
//! counts from the entry face; everything below about "the slab" applies to the stack.
//!
//! Geometry: the slab fills `0 <= z <= thickness` (mm) and is laterally infinite; light enters
//! at `z = 0` travelling along +z. An optional thin mask lies in the plane `z = d1` inside the
//! slab: a grid of `rows x cols` square pixels of `pitch` centred on `x = y = 0` (row `r`
//! covers `y` in `[(r - rows/2) pitch, (r + 1 - rows/2) pitch)`, column `c` likewise in `x`).
//! Each pixel holds a transmission in `[0, 1]`; a photon reaching the plane passes with that
//! probability and is otherwise absorbed by the mask. Photons may cross the plane any number
//! of times. The mask does not refract (it is in the same medium on both sides).
//!
//! Physics (Wang, Jacques, Zheng, "MCML", Comput. Methods Programs Biomed. 47, 131 (1995)):
//! - free paths are exponential with the total attenuation `mu_t`, directions after scattering
//!   follow Henyey-Greenstein with anisotropy `g` (MCML eq. 3.28), the direction update is
//!   MCML eqs. 3.30-3.31;
//! - at a face with `n != n_outside` the unpolarised Fresnel reflectance (MCML eq. 3.36) decides
//!   by a random draw whether the photon is reflected internally or leaves, refracted by Snell's
//!   law (no splitting); the specular reflection at normal incidence on entry,
//!   `((n - n_outside) / (n + n_outside))^2`, is taken off the launch weight deterministically;
//! - time of flight is the path inside the slab divided by `c0 / n` (docs/physics-references.md
//!   B.3), per layer for a stack.
//!
//! Absorption, selected by [`Absorption`]:
//! - [`Absorption::ImplicitCapture`] (the MCML scheme): every interaction deposits the fraction
//!   `mu_a / mu_t` of the weight and the photon goes on with the rest; when the weight falls
//!   below 1e-4 it plays Russian roulette with survival chance 1/10 (MCML section 3.8);
//! - [`Absorption::White`]: photons travel a scattering-only medium (`mu_a = 0` for the walk) and
//!   every tally carries the weight `exp(-mu_a L)` of its path length `L` (the "microscopic
//!   Beer-Lambert law"; MonteCarloRender does the same). The detected photons keep their
//!   absorption-free weight, so one white run serves every `mu_a` ([`crate::replay`]).
//!
//! The similarity relation ([`Settings::similarity`]) replaces `(mu_s, g)` by
//! `(mu_s (1 - g), 0)` before the run: the same reduced scattering coefficient, isotropic
//! scattering, `1 / (1 - g)` times fewer events; valid deep in the diffusive regime
//! (docs/physics-references.md C, "similarity principle").
//!
//! Photons leaving through the exit face are kept with [`Settings::record_transmitted`], those
//! leaving through the entry face with [`Settings::record_reflected`].
//!
//! Determinism and parallelism: photons are split into chunks of [`CHUNK_PHOTONS`]; chunk `k`
//! draws from its own xoshiro256++ generator seeded by SplitMix64 from the seed and `k`; a
//! worker follows four photons of its chunk at once, one scattering event of each in turn, in an
//! order fixed by the code; chunks are handed to worker threads in any order and their tallies
//! summed in chunk order. The result is therefore the same, bit for bit, for any number of
//! threads.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

use rand_distr::Distribution;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Photons per independently seeded chunk; fixed, so that results do not depend on threads.
pub const CHUNK_PHOTONS: u64 = 4096;

/// Speed of light in vacuum, mm/ps (exact by the SI definition of the metre).
pub const C0_MM_PER_PS: f64 = 0.299_792_458;

/// Weight below which implicit capture plays Russian roulette (MCML section 3.8).
const ROULETTE_THRESHOLD: f64 = 1e-4;
/// Survival chance of the roulette (MCML section 3.8).
const ROULETTE_CHANCE: f64 = 0.1;

/// Problems with the inputs of a run.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum McError {
    /// A number is out of its allowed range.
    #[error("{name}: {expected}, got {value}")]
    BadParameter {
        /// Which parameter.
        name: &'static str,
        /// The value given.
        value: f64,
        /// What is allowed.
        expected: &'static str,
    },
    /// The mask's transmission array does not match its grid.
    #[error("mask: {rows} x {cols} pixels need {needed} transmission values, got {got}")]
    MaskShape {
        /// Rows of the grid.
        rows: usize,
        /// Columns of the grid.
        cols: usize,
        /// rows * cols.
        needed: usize,
        /// Values given.
        got: usize,
    },
    /// A mask pixel is outside [0, 1] or not finite.
    #[error("mask pixel (row {row}, column {col}): transmission must be in [0, 1], got {value}")]
    MaskValue {
        /// Row of the pixel.
        row: usize,
        /// Column of the pixel.
        col: usize,
        /// The value.
        value: f64,
    },
}

/// The homogeneous slab. Lengths in mm, coefficients in 1/mm.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Slab {
    /// Thickness, mm (> 0).
    pub thickness_mm: f64,
    /// Absorption coefficient, 1/mm (>= 0).
    pub mu_a: f64,
    /// Scattering coefficient, 1/mm (>= 0).
    pub mu_s: f64,
    /// Henyey-Greenstein anisotropy (-1 < g < 1).
    pub g: f64,
    /// Refractive index inside (>= 1).
    pub n: f64,
    /// Refractive index outside both faces (>= 1).
    pub n_outside: f64,
}

impl Slab {
    /// Reduced scattering coefficient mu_s (1 - g), 1/mm.
    pub fn mu_s_prime(&self) -> f64 {
        self.mu_s * (1.0 - self.g)
    }

    /// Speed of light inside, mm/ps (docs/physics-references.md B.3: v = c0 / n).
    pub fn speed_mm_per_ps(&self) -> f64 {
        C0_MM_PER_PS / self.n
    }

    /// Checks every field.
    pub fn validate(&self) -> Result<(), McError> {
        check(
            "slab thickness_mm",
            self.thickness_mm,
            self.thickness_mm > 0.0 && self.thickness_mm.is_finite(),
            "must be > 0 mm and finite",
        )?;
        check(
            "mu_a",
            self.mu_a,
            self.mu_a >= 0.0 && self.mu_a.is_finite(),
            "must be >= 0 /mm and finite",
        )?;
        check(
            "mu_s",
            self.mu_s,
            self.mu_s >= 0.0 && self.mu_s.is_finite(),
            "must be >= 0 /mm and finite",
        )?;
        check(
            "g",
            self.g,
            self.g > -1.0 && self.g < 1.0,
            "must be in (-1, 1)",
        )?;
        check(
            "n",
            self.n,
            self.n >= 1.0 && self.n.is_finite(),
            "must be >= 1 and finite",
        )?;
        check(
            "n_outside",
            self.n_outside,
            self.n_outside >= 1.0 && self.n_outside.is_finite(),
            "must be >= 1 and finite",
        )?;
        Ok(())
    }
}

impl Slab {
    /// The slab as the single layer of a stack (its `n_outside` goes to the stack).
    pub fn layer(&self) -> Layer {
        Layer {
            thickness_mm: self.thickness_mm,
            mu_a: self.mu_a,
            mu_s: self.mu_s,
            g: self.g,
            n: self.n,
        }
    }
}

/// One layer of a stack (see [`run_stack`]). Lengths in mm, coefficients in 1/mm.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Layer {
    /// Thickness, mm (> 0).
    pub thickness_mm: f64,
    /// Absorption coefficient, 1/mm (>= 0).
    pub mu_a: f64,
    /// Scattering coefficient, 1/mm (>= 0).
    pub mu_s: f64,
    /// Henyey-Greenstein anisotropy (-1 < g < 1).
    pub g: f64,
    /// Refractive index (>= 1).
    pub n: f64,
}

impl Layer {
    /// This layer as a slab with `n_outside` on both faces.
    pub fn slab(&self, n_outside: f64) -> Slab {
        Slab {
            thickness_mm: self.thickness_mm,
            mu_a: self.mu_a,
            mu_s: self.mu_s,
            g: self.g,
            n: self.n,
            n_outside,
        }
    }

    /// Checks every field (as [`Slab::validate`]).
    pub fn validate(&self) -> Result<(), McError> {
        self.slab(1.0).validate()
    }
}

fn check(name: &'static str, value: f64, ok: bool, expected: &'static str) -> Result<(), McError> {
    if ok {
        Ok(())
    } else {
        Err(McError::BadParameter {
            name,
            value,
            expected,
        })
    }
}

/// What the mask sheet is beyond its pixel grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[non_exhaustive]
pub enum Outside {
    /// Absorbs every photon that reaches it.
    Opaque,
    /// Lets every photon through.
    Clear,
}

/// A thin mask in the plane `z = depth_mm`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Mask {
    /// Entry face to mask plane, mm (0 < depth < thickness).
    pub depth_mm: f64,
    /// Pixel pitch, mm (> 0).
    pub pitch_mm: f64,
    /// Rows (y).
    pub rows: usize,
    /// Columns (x).
    pub cols: usize,
    /// Transmission per pixel in [0, 1], row-major (rows x cols): 0 = opaque, 1 = clear.
    pub transmission: Vec<f64>,
    /// Beyond the grid.
    pub outside: Outside,
}

impl Mask {
    /// Checks the grid against the slab.
    pub fn validate(&self, slab: &Slab) -> Result<(), McError> {
        check(
            "mask depth_mm",
            self.depth_mm,
            self.depth_mm > 0.0 && self.depth_mm < slab.thickness_mm,
            "must lie strictly inside the slab (0 < depth < thickness)",
        )?;
        check(
            "mask pitch_mm",
            self.pitch_mm,
            self.pitch_mm > 0.0 && self.pitch_mm.is_finite(),
            "must be > 0 mm and finite",
        )?;
        let needed = self.rows * self.cols;
        if needed == 0 || self.transmission.len() != needed {
            return Err(McError::MaskShape {
                rows: self.rows,
                cols: self.cols,
                needed,
                got: self.transmission.len(),
            });
        }
        if let Some((i, &value)) = self
            .transmission
            .iter()
            .enumerate()
            .find(|(_, v)| !(0.0..=1.0).contains(*v))
        {
            return Err(McError::MaskValue {
                row: i / self.cols,
                col: i % self.cols,
                value,
            });
        }
        Ok(())
    }

    /// Transmission at lateral position (x, y), mm.
    #[inline]
    fn at(&self, x: f64, y: f64) -> f64 {
        let c = (x / self.pitch_mm + 0.5 * self.cols as f64).floor();
        let r = (y / self.pitch_mm + 0.5 * self.rows as f64).floor();
        if c >= 0.0 && r >= 0.0 && (c as usize) < self.cols && (r as usize) < self.rows {
            self.transmission[r as usize * self.cols + c as usize]
        } else {
            match self.outside {
                Outside::Opaque => 0.0,
                Outside::Clear => 1.0,
            }
        }
    }
}

/// Where photons enter (all at normal incidence, at `z = 0`, at t = 0).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[non_exhaustive]
pub enum Source {
    /// A pencil beam at x = y = 0.
    Pencil,
    /// A Gaussian spot centred at x = y = 0: x and y are each normal with `sigma_mm`.
    Gaussian {
        /// Standard deviation per axis, mm (> 0).
        sigma_mm: f64,
    },
    /// A wide uniform field over the square |x|, |y| <= `half_width_mm`.
    Uniform {
        /// Half the side of the square, mm (> 0).
        half_width_mm: f64,
    },
}

/// How absorption is treated; see the module docs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[non_exhaustive]
pub enum Absorption {
    /// MCML: weight loss mu_a / mu_t at each interaction, Russian roulette below 1e-4.
    ImplicitCapture,
    /// Scattering-only walk, tallies weighted by exp(-mu_a L).
    White,
}

/// How to run.
#[derive(Debug, Clone, PartialEq)]
pub struct Settings {
    /// Photons to launch (> 0).
    pub photons: u64,
    /// Seed of the random streams.
    pub seed: u64,
    /// Worker threads; 0 = all cores. The result does not depend on it.
    pub threads: usize,
    /// How absorption is treated.
    pub absorption: Absorption,
    /// Run with (mu_s (1 - g), g = 0) instead of (mu_s, g).
    pub similarity: bool,
    /// Keep every photon leaving through the exit face (for replay data).
    pub record_transmitted: bool,
    /// Keep the exit directions too (with `record_transmitted` or `record_reflected`).
    pub record_directions: bool,
    /// Keep every photon leaving through the entry face (reflectance geometry).
    pub record_reflected: bool,
    /// Stop following a photon once its path exceeds this length, mm: it is counted as
    /// truncated (lost weight). Photons beyond a time window are of no use to replay data.
    pub max_path_mm: Option<f64>,
}

impl Settings {
    /// Defaults: implicit capture, no similarity, nothing recorded, all cores.
    pub fn new(photons: u64, seed: u64) -> Self {
        Settings {
            photons,
            seed,
            threads: 0,
            absorption: Absorption::ImplicitCapture,
            similarity: false,
            record_transmitted: false,
            record_directions: false,
            record_reflected: false,
            max_path_mm: None,
        }
    }
}

/// One photon that left the stack (through the exit face, or the entry face for reflected
/// photons).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detected {
    /// Exit position x, mm.
    pub x: f32,
    /// Exit position y, mm.
    pub y: f32,
    /// Path length inside the slab, mm (time of flight = path / (c0 / n)).
    pub path_mm: f32,
    /// Weight on exit. In a white run this excludes absorption: multiply by exp(-mu_a path).
    pub weight: f32,
    /// Exit direction cosine along x (outside, after refraction); 0 when not recorded.
    pub ux: f32,
    /// Exit direction cosine along y (outside, after refraction); 0 when not recorded.
    pub uy: f32,
    /// The part of `path_mm` inside the second layer of a stack, mm (0 for one layer): time of
    /// flight is `((path - path2) n_1 + path2 n_2) / c0`, a white run's absorption
    /// `exp(-mu_a1 (path - path2) - mu_a2 path2)`.
    pub path2_mm: f32,
}

/// A mean over photons with its standard error.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Estimate {
    /// Fraction of the launched photons.
    pub value: f64,
    /// Standard error of the mean, from the per-photon spread of this run.
    pub stderr: f64,
}

/// Totals and detected photons of a run.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome {
    /// Photons launched.
    pub photons: u64,
    /// The medium the walk actually used (after the similarity relation; mu_a as given); for
    /// a stack, the first layer with the stack's total thickness.
    pub transport: Slab,
    /// Every layer the walk used (after the similarity relation).
    pub layers: Vec<Layer>,
    /// Specular reflectance at the entry face (deterministic).
    pub specular: f64,
    /// Diffuse reflectance: weight leaving through the entry face.
    pub reflectance: Estimate,
    /// Total transmittance (ballistic and diffuse) through the exit face.
    pub transmittance: Estimate,
    /// Weight absorbed by the mask.
    pub mask_absorbed: Estimate,
    /// Weight absorbed in the medium (launch weight minus every other tally).
    pub absorbed: Estimate,
    /// Weight of photons stopped at `max_path_mm`.
    pub truncated: Estimate,
    /// Scattering events simulated.
    pub scattering_events: u64,
    /// Photons that left through the exit face, in chunk order (if recorded).
    pub detected: Vec<Detected>,
    /// Photons that left through the entry face, in chunk order (if recorded).
    pub reflected: Vec<Detected>,
}

/// Progress callback argument.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Progress {
    /// Photons finished.
    pub photons_done: u64,
    /// Photons in the run.
    pub photons_total: u64,
    /// Scattering events so far.
    pub scattering_events: u64,
}

#[derive(Debug, Default, Clone)]
struct Tally {
    sums: [f64; 5],
    squares: [f64; 5],
    events: u64,
    detected: Vec<Detected>,
    reflected: Vec<Detected>,
}

const R: usize = 0;
const T: usize = 1;
const M: usize = 2;
const A: usize = 3;
const X: usize = 4;

impl Tally {
    fn add_photon(&mut self, per: [f64; 5]) {
        for i in 0..5 {
            self.sums[i] += per[i];
            self.squares[i] += per[i] * per[i];
        }
    }
    fn merge(&mut self, other: Tally) {
        for i in 0..5 {
            self.sums[i] += other.sums[i];
            self.squares[i] += other.squares[i];
        }
        self.events += other.events;
        self.detected.extend(other.detected);
        self.reflected.extend(other.reflected);
    }
}

/// Runs the Monte Carlo; see [`run_with_progress`].
pub fn run(
    slab: &Slab,
    mask: Option<&Mask>,
    source: Source,
    settings: &Settings,
) -> Result<Outcome, McError> {
    run_with_progress(slab, mask, source, settings, &|_| {})
}

/// Runs the Monte Carlo, calling `progress` after every chunk (from worker threads).
pub fn run_with_progress(
    slab: &Slab,
    mask: Option<&Mask>,
    source: Source,
    settings: &Settings,
    progress: &(dyn Fn(Progress) + Sync),
) -> Result<Outcome, McError> {
    slab.validate()?;
    run_stack_with_progress(
        &[slab.layer()],
        slab.n_outside,
        mask,
        source,
        settings,
        progress,
    )
}

/// Runs the Monte Carlo through a stack of one or two layers (the first is entered first);
/// see [`run_stack_with_progress`].
pub fn run_stack(
    layers: &[Layer],
    n_outside: f64,
    mask: Option<&Mask>,
    source: Source,
    settings: &Settings,
) -> Result<Outcome, McError> {
    run_stack_with_progress(layers, n_outside, mask, source, settings, &|_| {})
}

/// Runs the Monte Carlo through a stack of one or two layers, calling `progress` after every
/// chunk (from worker threads). The mask depth counts from the entry face of the stack.
pub fn run_stack_with_progress(
    layers: &[Layer],
    n_outside: f64,
    mask: Option<&Mask>,
    source: Source,
    settings: &Settings,
    progress: &(dyn Fn(Progress) + Sync),
) -> Result<Outcome, McError> {
    if layers.is_empty() || layers.len() > MAX_LAYERS {
        return Err(McError::BadParameter {
            name: "layers",
            value: layers.len() as f64,
            expected: "one or two layers",
        });
    }
    for l in layers {
        l.validate()?;
    }
    let total = Slab {
        thickness_mm: layers.iter().map(|l| l.thickness_mm).sum(),
        n_outside,
        ..layers[0].slab(n_outside)
    };
    total.validate()?;
    if let Some(m) = mask {
        m.validate(&total)?;
    }
    match source {
        Source::Pencil => {}
        Source::Gaussian { sigma_mm } => check(
            "source sigma_mm",
            sigma_mm,
            sigma_mm > 0.0 && sigma_mm.is_finite(),
            "must be > 0 mm and finite",
        )?,
        Source::Uniform { half_width_mm } => check(
            "source half_width_mm",
            half_width_mm,
            half_width_mm > 0.0 && half_width_mm.is_finite(),
            "must be > 0 mm and finite",
        )?,
    }
    check(
        "photons",
        settings.photons as f64,
        settings.photons > 0,
        "must be > 0",
    )?;
    if let Some(l) = settings.max_path_mm {
        check("max_path_mm", l, l > 0.0, "must be > 0 mm")?;
    }

    let transport: Vec<Layer> = layers
        .iter()
        .map(|l| {
            if settings.similarity {
                Layer {
                    mu_s: l.mu_s * (1.0 - l.g),
                    g: 0.0,
                    ..*l
                }
            } else {
                *l
            }
        })
        .collect();
    let walker = Walker::new(&transport, n_outside, mask, source, settings);
    let chunks = settings.photons.div_ceil(CHUNK_PHOTONS);
    let threads = if settings.threads == 0 {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    } else {
        settings.threads
    }
    .min(chunks as usize)
    .max(1);

    let next = AtomicU64::new(0);
    let done = AtomicU64::new(0);
    let events = AtomicU64::new(0);
    let results: Mutex<Vec<Option<Tally>>> = Mutex::new(vec![None; chunks as usize]);
    std::thread::scope(|scope| {
        for _ in 0..threads {
            scope.spawn(|| loop {
                let k = next.fetch_add(1, Ordering::Relaxed);
                if k >= chunks {
                    break;
                }
                let n = CHUNK_PHOTONS.min(settings.photons - k * CHUNK_PHOTONS);
                let tally = walker.chunk(k, n);
                let p = Progress {
                    photons_done: done.fetch_add(n, Ordering::Relaxed) + n,
                    photons_total: settings.photons,
                    scattering_events: events.fetch_add(tally.events, Ordering::Relaxed)
                        + tally.events,
                };
                results.lock().unwrap_or_else(|e| e.into_inner())[k as usize] = Some(tally);
                progress(p);
            });
        }
    });
    let mut total_tally = Tally::default();
    for t in results
        .into_inner()
        .unwrap_or_else(|e| e.into_inner())
        .into_iter()
        .flatten()
    {
        total_tally.merge(t);
    }
    let n = settings.photons as f64;
    let estimate = |i: usize| {
        let mean = total_tally.sums[i] / n;
        let var = (total_tally.squares[i] / n - mean * mean).max(0.0);
        Estimate {
            value: mean,
            stderr: (var / (n - 1.0).max(1.0)).sqrt(),
        }
    };
    Ok(Outcome {
        photons: settings.photons,
        transport: Slab {
            thickness_mm: total.thickness_mm,
            ..transport[0].slab(n_outside)
        },
        layers: transport,
        specular: walker.specular,
        reflectance: estimate(R),
        transmittance: estimate(T),
        mask_absorbed: estimate(M),
        absorbed: estimate(A),
        truncated: estimate(X),
        scattering_events: total_tally.events,
        detected: total_tally.detected,
        reflected: total_tally.reflected,
    })
}

/// Fresnel reflectance for unpolarised light from a medium `n1` into `n2` at incidence cosine
/// `cos_i` (MCML eq. 3.36); returns (R, cos of the refracted angle).
#[inline]
pub fn fresnel(n1: f64, n2: f64, cos_i: f64) -> (f64, f64) {
    if n1 == n2 {
        return (0.0, cos_i);
    }
    let cos_i = cos_i.min(1.0);
    if cos_i > 1.0 - 1e-12 {
        let r = (n1 - n2) / (n1 + n2);
        return (r * r, 1.0);
    }
    let sin_i = (1.0 - cos_i * cos_i).sqrt();
    let sin_t = n1 / n2 * sin_i;
    if sin_t >= 1.0 {
        return (1.0, 0.0);
    }
    let cos_t = (1.0 - sin_t * sin_t).sqrt();
    // sin(i +- t), cos(i +- t) from the sines and cosines.
    let cap = cos_i * cos_t - sin_i * sin_t; // cos(i + t)
    let cam = cos_i * cos_t + sin_i * sin_t; // cos(i - t)
    let sap = sin_i * cos_t + cos_i * sin_t; // sin(i + t)
    let sam = sin_i * cos_t - cos_i * sin_t; // sin(i - t)
    let r = 0.5 * sam * sam * (cam * cam + cap * cap) / (sap * sap * cam * cam);
    (r, cos_t)
}

/// At most this many layers: replay data keep the path in the second layer.
pub const MAX_LAYERS: usize = 2;

/// One layer as the walk needs it, with the Henyey-Greenstein constants precomputed.
#[derive(Debug, Clone, Copy, Default)]
struct Lw {
    top: f64,
    bottom: f64,
    mu_a: f64,
    mu_t: f64,
    inv_mu_t: f64,
    albedo: f64,
    n: f64,
    /// g (0 = isotropic).
    g: f64,
    /// 1 + g^2.
    hg_a: f64,
    /// 1 - g^2.
    hg_b: f64,
    /// 1 - g.
    hg_c: f64,
    /// 2 g.
    hg_d: f64,
    /// 1 / (2 g).
    hg_e: f64,
    scatters: bool,
}

/// Everything a worker needs, read-only.
struct Walker<'a> {
    layers: [Lw; MAX_LAYERS],
    count: usize,
    n_out: f64,
    white: bool,
    mask: Option<&'a Mask>,
    source: Source,
    seed: u64,
    specular: f64,
    record: bool,
    record_dir: bool,
    record_reflected: bool,
    max_path: f64,
}

/// SplitMix64 finaliser: decorrelates seeds before they become PCG states.
fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The generator of one chunk: xoshiro256++ (Blackman and Vigna, "Scrambled linear
/// pseudorandom number generators", ACM TOMS 47, 36, 2021), 256-bit state seeded by SplitMix64
/// from the run's seed and the chunk index. Its state update is shifts, rotations and xors, a
/// shorter dependency chain between draws than PCG-64's 128-bit multiply; every draw of a
/// chunk goes through it, so it is on the walk's critical path.
#[derive(Debug, Clone)]
struct Rng {
    s: [u64; 4],
}

impl Rng {
    fn for_chunk(seed: u64, k: u64) -> Self {
        // Four SplitMix64 outputs of a stream keyed by (seed, k); never all zero.
        let mut z = splitmix(seed) ^ splitmix(k ^ 0x5DEE_CE66_D1CE_4E5B).rotate_left(17);
        let mut next = || {
            z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
            splitmix(z)
        };
        let s = [next(), next(), next(), next()];
        Rng {
            s: if s == [0; 4] { [1, 2, 3, 4] } else { s },
        }
    }

    #[inline(always)]
    fn next(&mut self) -> u64 {
        let s = &mut self.s;
        let out = s[0].wrapping_add(s[3]).rotate_left(23).wrapping_add(s[0]);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        out
    }
}

impl rand::RngCore for Rng {
    #[inline(always)]
    fn next_u32(&mut self) -> u32 {
        (self.next() >> 32) as u32
    }
    #[inline(always)]
    fn next_u64(&mut self) -> u64 {
        self.next()
    }
    fn fill_bytes(&mut self, dest: &mut [u8]) {
        for c in dest.chunks_mut(8) {
            let v = self.next().to_le_bytes();
            c.copy_from_slice(&v[..c.len()]);
        }
    }
    fn try_fill_bytes(&mut self, dest: &mut [u8]) -> Result<(), rand::Error> {
        self.fill_bytes(dest);
        Ok(())
    }
}

/// A uniform double in [0, 1) from the top 53 bits.
#[inline(always)]
fn uniform(rng: &mut Rng) -> f64 {
    (next_u64(rng) >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// The photon being followed.
#[derive(Debug, Clone, Copy)]
struct State {
    x: f64,
    y: f64,
    z: f64,
    ux: f64,
    uy: f64,
    uz: f64,
    w: f64,
    /// Total path, mm.
    path: f64,
    /// Path inside the second layer, mm.
    path2: f64,
    /// Current layer.
    layer: usize,
}

impl<'a> Walker<'a> {
    fn new(
        layers: &[Layer],
        n_outside: f64,
        mask: Option<&'a Mask>,
        source: Source,
        settings: &Settings,
    ) -> Self {
        let white = settings.absorption == Absorption::White;
        let mut lw = [Lw::default(); MAX_LAYERS];
        let mut top = 0.0;
        for (i, l) in layers.iter().enumerate() {
            let mu_a_walk = if white { 0.0 } else { l.mu_a };
            let mu_t = mu_a_walk + l.mu_s;
            let g = l.g;
            lw[i] = Lw {
                top,
                bottom: top + l.thickness_mm,
                mu_a: l.mu_a,
                mu_t,
                inv_mu_t: if mu_t > 0.0 { 1.0 / mu_t } else { f64::MAX },
                albedo: if mu_t > 0.0 { l.mu_s / mu_t } else { 1.0 },
                n: l.n,
                g,
                hg_a: 1.0 + g * g,
                hg_b: 1.0 - g * g,
                hg_c: 1.0 - g,
                hg_d: 2.0 * g,
                hg_e: if g != 0.0 { 0.5 / g } else { 0.0 },
                scatters: l.mu_s > 0.0,
            };
            top += l.thickness_mm;
        }
        let r = (layers[0].n - n_outside) / (layers[0].n + n_outside);
        Walker {
            layers: lw,
            count: layers.len(),
            n_out: n_outside,
            white,
            mask,
            source,
            seed: settings.seed,
            specular: r * r,
            record: settings.record_transmitted,
            record_dir: settings.record_directions,
            record_reflected: settings.record_reflected,
            max_path: settings.max_path_mm.unwrap_or(f64::INFINITY),
        }
    }

    fn launch(&self, rng: &mut Rng) -> (f64, f64) {
        match self.source {
            Source::Pencil => (0.0, 0.0),
            Source::Gaussian { sigma_mm } => {
                // Box-Muller: two independent normals.
                let u1 = 1.0 - uniform(rng);
                let u2 = uniform(rng);
                let r = sigma_mm * (-2.0 * u1.ln()).sqrt();
                let (s, c) = (std::f64::consts::TAU * u2).sin_cos();
                (r * c, r * s)
            }
            Source::Uniform { half_width_mm } => {
                let x = (2.0 * uniform(rng) - 1.0) * half_width_mm;
                let y = (2.0 * uniform(rng) - 1.0) * half_width_mm;
                (x, y)
            }
        }
    }

    fn chunk(&self, k: u64, photons: u64) -> Tally {
        let mut rng = Rng::for_chunk(self.seed, k);
        let mut tally = Tally::default();
        // LANES photons are followed at once, one scattering event of each in turn: their
        // dependency chains (the direction update is a chain of a division and a square root
        // per event) overlap in the processor. The order of the draws is fixed by the code,
        // so the result is still the same for any thread count.
        let mut lanes: [Option<Lane>; LANES] = [None; LANES];
        let mut launched = 0u64;
        for lane in lanes.iter_mut() {
            if launched < photons {
                *lane = Some(self.launch_lane(&mut rng));
                launched += 1;
            }
        }
        loop {
            let mut active = false;
            for slot in lanes.iter_mut() {
                let Some(lane) = slot else { continue };
                active = true;
                if self.step(lane, &mut rng, &mut tally) {
                    let out = lane.finish();
                    tally.events += lane.events;
                    tally.add_photon(out);
                    *slot = if launched < photons {
                        launched += 1;
                        Some(self.launch_lane(&mut rng))
                    } else {
                        None
                    };
                }
            }
            if !active {
                break;
            }
        }
        tally
    }

    /// exp(-sum mu_a L) of the path so far in a white run, else 1.
    #[inline]
    fn absorb(&self, p: &State) -> f64 {
        if self.white {
            let l0 = &self.layers[0];
            let l1 = &self.layers[1];
            (-(l0.mu_a * (p.path - p.path2) + l1.mu_a * p.path2)).exp()
        } else {
            1.0
        }
    }

    fn record(&self, p: &State, n_inside: f64) -> Detected {
        let ratio = n_inside / self.n_out;
        let (dx, dy) = if self.record_dir {
            (p.ux * ratio, p.uy * ratio)
        } else {
            (0.0, 0.0)
        };
        Detected {
            x: p.x as f32,
            y: p.y as f32,
            path_mm: p.path as f32,
            weight: p.w as f32,
            ux: dx as f32,
            uy: dy as f32,
            path2_mm: p.path2 as f32,
        }
    }

    /// A photon entering at z = 0 along +z with the launch weight.
    #[inline]
    fn launch_lane(&self, rng: &mut Rng) -> Lane {
        let (x, y) = self.launch(rng);
        Lane {
            p: State {
                x,
                y,
                z: 0.0,
                ux: 0.0,
                uy: 0.0,
                uz: 1.0,
                w: 1.0 - self.specular,
                path: 0.0,
                path2: 0.0,
                layer: 0,
            },
            w0: 1.0 - self.specular,
            events: 0,
            out: [0.0; 5],
        }
    }

    /// Follows a photon to its next scattering event (and scatters it), or to its end; returns
    /// true when the photon is finished (its tallies are then in `lane.out`).
    #[inline(always)]
    fn step(&self, lane: &mut Lane, rng: &mut Rng, tally: &mut Tally) -> bool {
        let p = &mut lane.p;
        let out = &mut lane.out;
        let mask_z = self.mask.map_or(f64::NAN, |m| m.depth_mm);
        let last = self.count - 1;
        // A reference, not a copy: this runs once per scattering event.
        let mut l = &self.layers[p.layer];
        // Optical depth to the next interaction.
        let mut tau: f64 = rand_distr::Exp1.sample(rng);
        loop {
            let s = tau * l.inv_mu_t;
            // Fast path: the flight ends strictly inside the layer and does not reach the
            // mask plane (no divisions; NaN mask depth compares false).
            let zn = p.z + s * p.uz;
            if zn > l.top
                && zn < l.bottom
                && !((p.z < mask_z) != (zn < mask_z) || zn == mask_z)
                && p.path + s <= self.max_path
            {
                p.x += s * p.ux;
                p.y += s * p.uy;
                p.z = zn;
                p.path += s;
                if p.layer == 1 {
                    p.path2 += s;
                }
                break;
            }
            let d_face = if p.uz > 0.0 {
                (l.bottom - p.z) / p.uz
            } else if p.uz < 0.0 {
                (l.top - p.z) / p.uz
            } else {
                f64::INFINITY
            };
            // Distance to the mask plane if this flight crosses it (NaN compares false).
            let d_mask = if (p.uz > 0.0 && p.z < mask_z) || (p.uz < 0.0 && p.z > mask_z) {
                (mask_z - p.z) / p.uz
            } else {
                f64::INFINITY
            };
            if s < d_face && s < d_mask {
                if p.path + s > self.max_path {
                    out[X] = p.w * self.absorb(p);
                    return true;
                }
                p.x += s * p.ux;
                p.y += s * p.uy;
                p.z += s * p.uz;
                p.path += s;
                if p.layer == 1 {
                    p.path2 += s;
                }
                break;
            }
            let d = d_face.min(d_mask);
            if p.path + d > self.max_path {
                out[X] = p.w * self.absorb(p);
                return true;
            }
            p.x += d * p.ux;
            p.y += d * p.uy;
            p.path += d;
            if p.layer == 1 {
                p.path2 += d;
            }
            tau -= d * l.mu_t;
            if d_mask <= d_face {
                p.z = mask_z;
                let m = self.mask.map_or(1.0, |m| m.at(p.x, p.y));
                if m < 1.0 && (m <= 0.0 || uniform(rng) >= m) {
                    out[M] = p.w * self.absorb(p);
                    return true;
                }
                continue;
            }
            // A boundary of the layer: a face of the stack or the internal interface.
            let down = p.uz > 0.0;
            p.z = if down { l.bottom } else { l.top };
            let leaves = if down { p.layer == last } else { p.layer == 0 };
            let n_next = if leaves {
                self.n_out
            } else if down {
                self.layers[p.layer + 1].n
            } else {
                self.layers[p.layer - 1].n
            };
            let (r, cos_t) = fresnel(l.n, n_next, p.uz.abs());
            if r > 0.0 && (r >= 1.0 || uniform(rng) < r) {
                p.uz = -p.uz;
                continue;
            }
            if !leaves {
                // Refraction into the next layer (Snell's law, MCML section 3.7).
                if l.n != n_next {
                    let ratio = l.n / n_next;
                    p.ux *= ratio;
                    p.uy *= ratio;
                    p.uz = if down { cos_t } else { -cos_t };
                }
                p.layer = if down { p.layer + 1 } else { p.layer - 1 };
                l = &self.layers[p.layer];
                continue;
            }
            let wf = p.w * self.absorb(p);
            if down {
                out[T] = wf;
                if self.record {
                    tally.detected.push(self.record(p, l.n));
                }
            } else {
                out[R] = wf;
                if self.record_reflected {
                    tally.reflected.push(self.record(p, l.n));
                }
            }
            return true;
        }
        // Interaction.
        lane.events += 1;
        if !self.white {
            p.w *= l.albedo;
            if p.w < ROULETTE_THRESHOLD {
                if uniform(rng) < ROULETTE_CHANCE {
                    p.w /= ROULETTE_CHANCE;
                } else {
                    return true;
                }
            }
        }
        if l.scatters {
            scatter(l, rng, p);
        }
        false
    }
}

/// Photons followed at once by one worker (see [`Walker::chunk`]).
const LANES: usize = 4;

/// One photon in flight and its tallies so far.
#[derive(Debug, Clone, Copy)]
struct Lane {
    p: State,
    w0: f64,
    events: u64,
    out: [f64; 5],
}

impl Lane {
    /// The [R, T, mask, absorbed, truncated] contributions of the finished photon.
    fn finish(&self) -> [f64; 5] {
        let mut out = self.out;
        out[A] = self.w0 - out[R] - out[T] - out[M] - out[X];
        out
    }
}

/// A new direction after a scattering event in layer `l`.
#[inline(always)]
fn scatter(l: &Lw, rng: &mut Rng, p: &mut State) {
    if l.g == 0.0 {
        // Isotropic: a uniform direction by Marsaglia's disc method (Ann. Math. Stat. 43, 645,
        // 1972); it does not depend on the old direction.
        let (a, b, r2) = disc(rng);
        let f = 2.0 * (1.0 - r2).sqrt();
        p.ux = a * f;
        p.uy = b * f;
        p.uz = 1.0 - 2.0 * r2;
        return;
    }
    // Azimuth from a point in the unit disc: cos(phi) = (a^2 - b^2) / r2, sin(phi) = 2ab / r2
    // (the double angle of the point's polar angle): no trigonometric calls.
    let (a, b, r2) = disc(rng);
    // Henyey-Greenstein inverse CDF (MCML eq. 3.28). The uniform variate is the point's r2:
    // for a uniform point in the unit disc r^2 is uniform on (0, 1) and independent of its
    // angle (as in Marsaglia's polar method), so one draw serves both. This part does not
    // depend on the old direction, so it runs beside the previous event's update.
    let f = l.hg_b / (l.hg_c + l.hg_d * r2);
    let cos_t = ((l.hg_a - f * f) * l.hg_e).clamp(-1.0, 1.0);
    let sin2_t = (1.0 - cos_t * cos_t).max(0.0);
    let (ux, uy, uz) = (p.ux, p.uy, p.uz);
    let tmp2 = 1.0 - uz * uz;
    if tmp2 < 1e-10 {
        // Near the pole (MCML eq. 3.31).
        let sin_t = sin2_t.sqrt() / r2;
        p.ux = sin_t * (a * a - b * b);
        p.uy = sin_t * (2.0 * a * b);
        p.uz = cos_t * uz.signum();
    } else {
        // MCML eq. 3.30 with sin(theta) cos(phi) / sqrt(1 - uz^2) = q (a^2 - b^2) and
        // q = sqrt(sin^2(theta) / (tmp2 r2^2)): one division and one square root on the
        // direction's dependency chain, and the azimuth needs no division of its own.
        let q = (sin2_t / (tmp2 * (r2 * r2))).sqrt();
        let c = q * (a * a - b * b);
        let s = q * (2.0 * a * b);
        p.ux = c * ux * uz - s * uy + ux * cos_t;
        p.uy = c * uy * uz + s * ux + uy * cos_t;
        p.uz = -c * tmp2 + uz * cos_t;
    }
}

/// A uniform point (a, b) in the unit disc (r2 = a^2 + b^2 in (0, 1)) by rejection from the
/// square, both coordinates from one 64-bit draw (32 bits each).
#[inline(always)]
fn disc(rng: &mut Rng) -> (f64, f64, f64) {
    loop {
        let u = next_u64(rng);
        let a = (u >> 32) as f64 * (2.0 / 4_294_967_296.0) - 1.0;
        let b = (u & 0xFFFF_FFFF) as f64 * (2.0 / 4_294_967_296.0) - 1.0;
        let r2 = a * a + b * b;
        if r2 < 1.0 && r2 > 0.0 {
            return (a, b, r2);
        }
    }
}

#[inline(always)]
fn next_u64(rng: &mut Rng) -> u64 {
    rng.next()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fresnel_normal_incidence_and_total_internal_reflection() {
        // ((1.4 - 1) / (1.4 + 1))^2 = 0.027778 (normal incidence, Hecht "Optics" eq. 4.47).
        let (r, c) = fresnel(1.4, 1.0, 1.0);
        assert!((r - 0.027_777_8).abs() < 1e-6 && c == 1.0);
        // Critical angle asin(1 / 1.4) = 45.58 deg: beyond it R = 1.
        let (r, _) = fresnel(1.4, 1.0, (50f64).to_radians().cos());
        assert_eq!(r, 1.0);
        // Just off normal the oblique formula meets the normal one.
        let (r2, _) = fresnel(1.4, 1.0, (1e-3f64).cos());
        assert!((r2 - 0.027_777_8).abs() < 1e-5);
    }

    #[test]
    fn same_result_for_any_thread_count() {
        let slab = Slab {
            thickness_mm: 1.0,
            mu_a: 0.5,
            mu_s: 5.0,
            g: 0.8,
            n: 1.4,
            n_outside: 1.0,
        };
        let mut s = Settings::new(3 * CHUNK_PHOTONS + 17, 7);
        s.record_transmitted = true;
        s.threads = 1;
        let a = run(&slab, None, Source::Pencil, &s).unwrap();
        s.threads = 3;
        let b = run(&slab, None, Source::Pencil, &s).unwrap();
        assert_eq!(a, b);
        let sum = a.specular + a.reflectance.value + a.transmittance.value + a.absorbed.value;
        assert!((sum - 1.0).abs() < 1e-12, "energy balance {sum}");
    }

    #[test]
    fn bad_input_is_named() {
        let slab = Slab {
            thickness_mm: -1.0,
            mu_a: 0.0,
            mu_s: 1.0,
            g: 0.0,
            n: 1.0,
            n_outside: 1.0,
        };
        let e = run(&slab, None, Source::Pencil, &Settings::new(10, 1)).unwrap_err();
        assert_eq!(
            e.to_string(),
            "slab thickness_mm: must be > 0 mm and finite, got -1"
        );
    }
}
