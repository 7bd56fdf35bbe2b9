//! Monte Carlo photon transport through a homogeneous slab with an embedded thin mask.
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
//! - time of flight is the path inside the slab divided by `c0 / n` (physics.md B.3).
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
//! (physics.md C, "similarity principle").
//!
//! Determinism and parallelism: photons are split into chunks of [`CHUNK_PHOTONS`]; chunk `k`
//! draws from its own PCG-64 MCG generator whose 128-bit state mixes the seed and `k`
//! (SplitMix64); chunks are handed to worker threads in any order and their tallies summed in
//! chunk order. The result is therefore the same, bit for bit, for any number of threads.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

use rand_core_shim::next_u64;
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

    /// Speed of light inside, mm/ps (physics.md B.3: v = c0 / n).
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
    /// Keep the exit directions too (only with `record_transmitted`).
    pub record_directions: bool,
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
            max_path_mm: None,
        }
    }
}

/// One photon that left through the exit face.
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
    /// The medium the walk actually used (after the similarity relation; mu_a as given).
    pub transport: Slab,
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
    if let Some(m) = mask {
        m.validate(slab)?;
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

    let mut transport = *slab;
    if settings.similarity {
        transport.mu_s = slab.mu_s_prime();
        transport.g = 0.0;
    }
    let walker = Walker::new(&transport, mask, source, settings);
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
    let mut total = Tally::default();
    for t in results
        .into_inner()
        .unwrap_or_else(|e| e.into_inner())
        .into_iter()
        .flatten()
    {
        total.merge(t);
    }
    let n = settings.photons as f64;
    let estimate = |i: usize| {
        let mean = total.sums[i] / n;
        let var = (total.squares[i] / n - mean * mean).max(0.0);
        Estimate {
            value: mean,
            stderr: (var / (n - 1.0).max(1.0)).sqrt(),
        }
    };
    Ok(Outcome {
        photons: settings.photons,
        transport,
        specular: walker.specular,
        reflectance: estimate(R),
        transmittance: estimate(T),
        mask_absorbed: estimate(M),
        absorbed: estimate(A),
        truncated: estimate(X),
        scattering_events: total.events,
        detected: total.detected,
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

/// Everything a worker needs, read-only.
struct Walker<'a> {
    thickness: f64,
    mu_a: f64,
    mu_s: f64,
    mu_t: f64,
    inv_mu_t: f64,
    albedo: f64,
    g: f64,
    n: f64,
    n_out: f64,
    white: bool,
    mask: Option<&'a Mask>,
    source: Source,
    seed: u64,
    specular: f64,
    record: bool,
    record_dir: bool,
    max_path: f64,
}

/// SplitMix64 finaliser: decorrelates seeds before they become PCG states.
fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The generator of one chunk: PCG-64 MCG (O'Neill 2014), 128-bit state.
type Rng = rand_pcg::Pcg64Mcg;

/// A uniform double in [0, 1) from the top 53 bits.
#[inline(always)]
fn uniform(rng: &mut Rng) -> f64 {
    (next_u64(rng) >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

impl<'a> Walker<'a> {
    fn new(slab: &Slab, mask: Option<&'a Mask>, source: Source, settings: &Settings) -> Self {
        let white = settings.absorption == Absorption::White;
        let mu_a_walk = if white { 0.0 } else { slab.mu_a };
        let mu_t = mu_a_walk + slab.mu_s;
        let r = (slab.n - slab.n_outside) / (slab.n + slab.n_outside);
        Walker {
            thickness: slab.thickness_mm,
            mu_a: slab.mu_a,
            mu_s: slab.mu_s,
            mu_t,
            inv_mu_t: if mu_t > 0.0 { 1.0 / mu_t } else { f64::MAX },
            albedo: if mu_t > 0.0 { slab.mu_s / mu_t } else { 1.0 },
            g: slab.g,
            n: slab.n,
            n_out: slab.n_outside,
            white,
            mask,
            source,
            seed: settings.seed,
            specular: r * r,
            record: settings.record_transmitted,
            record_dir: settings.record_directions,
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
        let state = ((splitmix(self.seed) as u128) << 64)
            | splitmix(self.seed ^ 0x5DEE_CE66_D1CE_4E5B) as u128;
        let mut rng = rand_pcg::Pcg64Mcg::new(
            state ^ ((splitmix(k) as u128) << 64 | splitmix(!k) as u128) | 1,
        );
        let mut tally = Tally::default();
        for _ in 0..photons {
            let per = self.photon(&mut rng, &mut tally);
            tally.add_photon(per);
        }
        tally
    }

    /// Follows one photon; returns its [R, T, mask, absorbed, truncated] contributions.
    fn photon(&self, rng: &mut Rng, tally: &mut Tally) -> [f64; 5] {
        let w0 = 1.0 - self.specular;
        let (mut x, mut y) = self.launch(rng);
        let mut z = 0.0f64;
        let (mut ux, mut uy, mut uz) = (0.0f64, 0.0f64, 1.0f64);
        let mut w = w0;
        let mut path = 0.0f64;
        let mut events = 0u64;
        let mut out = [0.0; 5];
        let mask_z = self.mask.map_or(f64::NAN, |m| m.depth_mm);
        let absorb = |path: f64| {
            if self.white {
                (-self.mu_a * path).exp()
            } else {
                1.0
            }
        };
        'photon: loop {
            // Optical depth to the next interaction.
            let mut tau: f64 = rand_distr::Exp1.sample(rng);
            loop {
                let s = tau * self.inv_mu_t;
                // Fast path: the flight ends strictly inside and does not reach the mask plane
                // (no divisions; NaN mask depth compares false).
                let zn = z + s * uz;
                if zn > 0.0
                    && zn < self.thickness
                    && !((z < mask_z) != (zn < mask_z) || zn == mask_z)
                    && path + s <= self.max_path
                {
                    x += s * ux;
                    y += s * uy;
                    z = zn;
                    path += s;
                    break;
                }
                let d_face = if uz > 0.0 {
                    (self.thickness - z) / uz
                } else if uz < 0.0 {
                    -z / uz
                } else {
                    f64::INFINITY
                };
                // Distance to the mask plane if this flight crosses it (NaN compares false).
                let d_mask = if (uz > 0.0 && z < mask_z) || (uz < 0.0 && z > mask_z) {
                    (mask_z - z) / uz
                } else {
                    f64::INFINITY
                };
                if s < d_face && s < d_mask {
                    if path + s > self.max_path {
                        out[X] = w * absorb(path);
                        break 'photon;
                    }
                    x += s * ux;
                    y += s * uy;
                    z += s * uz;
                    path += s;
                    break;
                }
                let d = d_face.min(d_mask);
                if path + d > self.max_path {
                    out[X] = w * absorb(path);
                    break 'photon;
                }
                x += d * ux;
                y += d * uy;
                path += d;
                tau -= d * self.mu_t;
                if d_mask <= d_face {
                    z = mask_z;
                    let m = self.mask.map_or(1.0, |m| m.at(x, y));
                    if m < 1.0 && (m <= 0.0 || uniform(rng) >= m) {
                        out[M] = w * absorb(path);
                        break 'photon;
                    }
                    continue;
                }
                let exit_face = uz > 0.0;
                z = if exit_face { self.thickness } else { 0.0 };
                let (r, _) = fresnel(self.n, self.n_out, uz.abs());
                if r > 0.0 && (r >= 1.0 || uniform(rng) < r) {
                    uz = -uz;
                    continue;
                }
                let wf = w * absorb(path);
                if exit_face {
                    out[T] = wf;
                    if self.record {
                        let ratio = self.n / self.n_out;
                        let (dx, dy) = if self.record_dir {
                            (ux * ratio, uy * ratio)
                        } else {
                            (0.0, 0.0)
                        };
                        tally.detected.push(Detected {
                            x: x as f32,
                            y: y as f32,
                            path_mm: path as f32,
                            weight: w as f32,
                            ux: dx as f32,
                            uy: dy as f32,
                        });
                    }
                } else {
                    out[R] = wf;
                }
                break 'photon;
            }
            // Interaction.
            events += 1;
            if !self.white {
                w *= self.albedo;
                if w < ROULETTE_THRESHOLD {
                    if uniform(rng) < ROULETTE_CHANCE {
                        w /= ROULETTE_CHANCE;
                    } else {
                        break 'photon;
                    }
                }
            }
            if self.mu_s == 0.0 {
                continue;
            }
            let g = self.g;
            if g == 0.0 {
                // Isotropic: a uniform direction by Marsaglia's disc method (Ann. Math. Stat.
                // 43, 645, 1972); it does not depend on the old direction.
                let (a, b, r2) = disc(rng);
                let f = 2.0 * (1.0 - r2).sqrt();
                ux = a * f;
                uy = b * f;
                uz = 1.0 - 2.0 * r2;
                continue;
            }
            // Azimuth from a point in the unit disc: no trigonometric calls.
            let (a, b, r2) = disc(rng);
            let (cos_p, sin_p) = ((a * a - b * b) / r2, 2.0 * a * b / r2);
            // Henyey-Greenstein inverse CDF (MCML eq. 3.28).
            let xi = uniform(rng);
            let f = (1.0 - g * g) / (1.0 - g + 2.0 * g * xi);
            let cos_t = ((1.0 + g * g - f * f) / (2.0 * g)).clamp(-1.0, 1.0);
            let sin_t = (1.0 - cos_t * cos_t).max(0.0).sqrt();
            if uz.abs() > 0.99999 {
                // Near the pole (MCML eq. 3.31).
                ux = sin_t * cos_p;
                uy = sin_t * sin_p;
                uz = cos_t * uz.signum();
            } else {
                // MCML eq. 3.30.
                let tmp = (1.0 - uz * uz).sqrt();
                let nux = sin_t * (ux * uz * cos_p - uy * sin_p) / tmp + ux * cos_t;
                let nuy = sin_t * (uy * uz * cos_p + ux * sin_p) / tmp + uy * cos_t;
                let nuz = -sin_t * cos_p * tmp + uz * cos_t;
                ux = nux;
                uy = nuy;
                uz = nuz;
            }
        }
        tally.events += events;
        out[A] = w0 - out[R] - out[T] - out[M] - out[X];
        out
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

/// `next_u64` without importing the rand traits into every caller.
mod rand_core_shim {
    use rand::RngCore;

    #[inline(always)]
    pub fn next_u64(rng: &mut super::Rng) -> u64 {
        rng.next_u64()
    }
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
