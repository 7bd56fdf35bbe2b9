//! Replay data: the photons of one Monte Carlo run that left through the exit face, with
//! everything needed to redraw measurements from them.
//!
//! A white run ([`Absorption::White`]) stores absorption-free weights, so a histogram cube for
//! any mu_a is `sum weight * exp(-mu_a * path)` over the photons in each pixel and time bin
//! (microscopic Beer-Lambert law, see [`crate::mc`]), then convolved with a Gaussian IRF and,
//! if asked, scaled to a photon budget and drawn with Poisson noise.
//!
//! Photons that left through the entry face (reflectance geometry) are kept too when the run
//! recorded them ([`Settings::record_reflected`]); [`Replay::histogram_of`] draws either face.
//! For a stack of two layers every photon also carries its path inside the second layer, so
//! that time of flight and absorption can be split by layer.
//!
//! File layout (all little-endian), version 2 (version 1, written before reflected photons
//! and layers existed, is still read: flags bit 0 only, no reflected block):
//!
//! | bytes | content |
//! |---|---|
//! | 8 | magic `APREPLAY` |
//! | 4 | format version (u32) |
//! | 4 | header length `h` (u32) |
//! | h | header, UTF-8 JSON ([`Header`]: geometry, medium, source, seed, photon count) |
//! | 8 | number of transmitted photons `k` (u64) |
//! | 4 | flags (u32): bit 0 = exit directions stored, bit 1 = path in layer 2 stored, bit 2 = reflected photons stored |
//! | k x p | per photon f32: x mm, y mm, path mm, weight (, path in layer 2 mm) (, ux, uy); p = 16, 20, 24 or 28 |
//! | 8 | (bit 2 only) number of reflected photons `j` (u64) |
//! | j x p | (bit 2 only) the reflected photons, same record |
//! | 4 | CRC-32 (IEEE) of every byte before it |

use std::io::{Read, Write};

use ndarray::Array3;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::mc::{
    Absorption, Detected, Estimate, Layer, Mask, Outcome, Settings, Slab, Source, C0_MM_PER_PS,
};

/// First bytes of every replay file.
pub const MAGIC: [u8; 8] = *b"APREPLAY";
/// The format version written.
pub const VERSION: u32 = 2;
const FLAG_DIRECTIONS: u32 = 1;
const FLAG_PATH2: u32 = 2;
const FLAG_REFLECTED: u32 = 4;
/// Largest header accepted, bytes (a 256 x 256 mask in JSON is well below this).
const MAX_HEADER: usize = 64 << 20;

/// Problems reading replay data or drawing from it.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum ReplayError {
    /// Reading or writing failed.
    #[error("{action} replay data: {source}")]
    Io {
        /// "reading" or "writing".
        action: &'static str,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// Not a replay file.
    #[error("not allphotons replay data (the file does not start with APREPLAY)")]
    BadMagic,
    /// Written by a newer version.
    #[error("replay format version {0} is not supported (this build reads versions 1 and 2); regenerate it with `allphotons simulate mc --out`")]
    Version(u32),
    /// The file ends early.
    #[error("replay data is truncated: {0}")]
    Truncated(&'static str),
    /// The checksum does not match.
    #[error("replay data is corrupt: CRC-32 {stored:08x} stored, {computed:08x} computed")]
    Checksum {
        /// In the file.
        stored: u32,
        /// Of the bytes read.
        computed: u32,
    },
    /// The header is not valid.
    #[error("replay header: {0}")]
    Header(String),
    /// mu_a can only be changed after a white run.
    #[error("mu_a = {asked} /mm asked, but the run absorbed with mu_a = {run} /mm by implicit capture; only a white run (mu_a = 0 walk) can be reweighted to another mu_a")]
    NotWhite {
        /// Requested.
        asked: f64,
        /// Of the run.
        run: f64,
    },
    /// Entry-face photons asked of replay data that did not keep them.
    #[error("these replay data kept no photons leaving through the entry face (written by an older version, or not with `allphotons simulate mc --out`); rerun the Monte Carlo with --out to draw reflectance histograms")]
    NoReflected,
    /// A histogram parameter is out of range.
    #[error("{name}: {expected}, got {value}")]
    BadSpec {
        /// Which parameter.
        name: &'static str,
        /// The value.
        value: f64,
        /// What is allowed.
        expected: &'static str,
    },
}

/// What produced the photons.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Header {
    /// Producer and version.
    pub generator: String,
    /// The medium as given (mu_a is the run's "truth").
    pub slab: Slab,
    /// The medium the walk used (similarity relation applied; mu_a as given).
    pub transport: Slab,
    /// How absorption was treated.
    pub absorption: Absorption,
    /// Whether the similarity relation was applied.
    pub similarity: bool,
    /// The mask, if any.
    pub mask: Option<Mask>,
    /// The source.
    pub source: Source,
    /// Seed of the run.
    pub seed: u64,
    /// Photons launched.
    pub photons: u64,
    /// Path cut-off of the run, mm.
    pub max_path_mm: Option<f64>,
    /// Specular reflectance at entry (already taken off every weight).
    pub specular: f64,
    /// For a stack of two layers: the layers as given, entry side first (`slab` is then the
    /// first layer with the stack's thickness). Empty for one slab.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub layers: Vec<Layer>,
    /// For a stack: the layers the walk used (similarity relation applied).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub transport_layers: Vec<Layer>,
}

/// Which face photons left through.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum Face {
    /// The exit face (transmittance geometry).
    Exit,
    /// The entry face, where the light came in (reflectance geometry).
    Entry,
}

/// The detected photons of one run and its header.
#[derive(Debug, Clone, PartialEq)]
pub struct Replay {
    /// What produced them.
    pub header: Header,
    /// Whether exit directions are stored.
    pub directions: bool,
    /// The photons that left through the exit face, in the run's chunk order.
    pub detected: Vec<Detected>,
    /// Whether the run kept the photons that left through the entry face.
    pub reflected_recorded: bool,
    /// Those photons, in the run's chunk order (empty unless recorded).
    pub reflected: Vec<Detected>,
}

/// How to draw a histogram cube.
#[derive(Debug, Clone, PartialEq)]
pub struct HistogramSpec {
    /// Pixel rows (y), centred on y = 0.
    pub rows: usize,
    /// Pixel columns (x), centred on x = 0.
    pub cols: usize,
    /// Pixel pitch on the exit face, mm.
    pub pitch_mm: f64,
    /// Time bins.
    pub bins: usize,
    /// Bin width, ps.
    pub bin_width_ps: f64,
    /// Leading edge of bin 0, relative to the pulse entering the slab, ps.
    pub t0_ps: f64,
    /// Absorption coefficient to apply, 1/mm.
    pub mu_a: f64,
    /// Gaussian IRF full width at half maximum, ps (0 = none).
    pub irf_fwhm_ps: f64,
    /// Expected counts in the whole cube, drawn with Poisson noise; `None` gives the
    /// noise-free expectation as a fraction of the launched photons per pixel and bin.
    pub counts: Option<f64>,
    /// Seed of the Poisson draw.
    pub seed: u64,
}

/// How a cube drawn from replay data scatters about the exact expectation
/// ([`Replay::noise`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReplayNoise {
    /// Kish's effective number of independent photons behind the cube: N counts drawn from it
    /// are over-dispersed by `1 + N / effective_photons`.
    pub effective_photons: f64,
    /// `sum_{i != j} S_ij^2 / sum_i S_ii^2` of the sample covariance S (bins of one pixel
    /// share photons through the IRF); 0 without an IRF. About
    /// `sum_{k != 0} exp(-k^2 / (2 sigma^2))` for a Gaussian IRF of sigma bins (2.2 for
    /// 150 ps FWHM on 50 ps bins).
    pub bin_correlation: f64,
    /// `[a1, a2]`: the variance of a misfit sum is `2 sum m^2 (1 + 2 a1 x + a2 x^2)` with
    /// `x = N / effective_photons` (see [`Replay::noise`]).
    pub variance_coefficients: [f64; 2],
}

impl Replay {
    /// Collects a run's photons (the run must have had `record_transmitted`, and
    /// `record_reflected` for the reflected ones).
    pub fn from_run(
        slab: &Slab,
        mask: Option<&Mask>,
        source: Source,
        settings: &Settings,
        outcome: Outcome,
    ) -> Self {
        Self::from_stack_run(
            &[slab.layer()],
            slab.n_outside,
            mask,
            source,
            settings,
            outcome,
        )
    }

    /// Collects the photons of a run through a stack ([`crate::mc::run_stack`]).
    pub fn from_stack_run(
        layers: &[Layer],
        n_outside: f64,
        mask: Option<&Mask>,
        source: Source,
        settings: &Settings,
        outcome: Outcome,
    ) -> Self {
        let stacked = layers.len() > 1;
        let slab = Slab {
            thickness_mm: layers.iter().map(|l| l.thickness_mm).sum(),
            ..layers[0].slab(n_outside)
        };
        Replay {
            header: Header {
                generator: concat!("allphotons-sim-devices ", env!("CARGO_PKG_VERSION")).to_owned(),
                slab,
                layers: if stacked { layers.to_vec() } else { Vec::new() },
                transport_layers: if stacked {
                    outcome.layers.clone()
                } else {
                    Vec::new()
                },
                transport: outcome.transport,
                absorption: settings.absorption,
                similarity: settings.similarity,
                mask: mask.cloned(),
                source,
                seed: settings.seed,
                photons: outcome.photons,
                max_path_mm: settings.max_path_mm,
                specular: outcome.specular,
            },
            directions: settings.record_directions,
            detected: outcome.detected,
            reflected_recorded: settings.record_reflected,
            reflected: outcome.reflected,
        }
    }

    /// Whether the run was through a stack of two layers.
    pub fn stacked(&self) -> bool {
        self.header.transport_layers.len() > 1
    }

    /// The run's absorption coefficient per layer, 1/mm (one entry for one slab).
    pub fn run_mu_a(&self) -> Vec<f64> {
        if self.stacked() {
            self.header.layers.iter().map(|l| l.mu_a).collect()
        } else {
            vec![self.header.slab.mu_a]
        }
    }

    /// Encodes the replay data (see the module docs for the layout).
    pub fn write_to<W: Write>(&self, mut w: W) -> Result<(), ReplayError> {
        let header =
            serde_json::to_vec(&self.header).map_err(|e| ReplayError::Header(e.to_string()))?;
        let path2 = self.stacked();
        let per = 16 + if path2 { 4 } else { 0 } + if self.directions { 8 } else { 0 };
        let n = self.detected.len() + self.reflected.len();
        let mut buf = Vec::with_capacity(40 + header.len() + per * n);
        buf.extend_from_slice(&MAGIC);
        buf.extend_from_slice(&VERSION.to_le_bytes());
        buf.extend_from_slice(&(header.len() as u32).to_le_bytes());
        buf.extend_from_slice(&header);
        buf.extend_from_slice(&(self.detected.len() as u64).to_le_bytes());
        let flags = if self.directions { FLAG_DIRECTIONS } else { 0 }
            | if path2 { FLAG_PATH2 } else { 0 }
            | if self.reflected_recorded {
                FLAG_REFLECTED
            } else {
                0
            };
        buf.extend_from_slice(&flags.to_le_bytes());
        let put = |buf: &mut Vec<u8>, photons: &[Detected]| {
            for p in photons {
                let mut fields = vec![p.x, p.y, p.path_mm, p.weight];
                if path2 {
                    fields.push(p.path2_mm);
                }
                if self.directions {
                    fields.extend([p.ux, p.uy]);
                }
                for f in fields {
                    buf.extend_from_slice(&f.to_le_bytes());
                }
            }
        };
        put(&mut buf, &self.detected);
        if self.reflected_recorded {
            buf.extend_from_slice(&(self.reflected.len() as u64).to_le_bytes());
            put(&mut buf, &self.reflected);
        }
        let crc = crc32fast::hash(&buf);
        buf.extend_from_slice(&crc.to_le_bytes());
        w.write_all(&buf)
            .and_then(|()| w.flush())
            .map_err(|source| ReplayError::Io {
                action: "writing",
                source,
            })
    }

    /// Decodes replay data, checking magic, version and checksum.
    pub fn read_from<R: Read>(mut r: R) -> Result<Self, ReplayError> {
        let mut bytes = Vec::new();
        r.read_to_end(&mut bytes)
            .map_err(|source| ReplayError::Io {
                action: "reading",
                source,
            })?;
        Self::decode(&bytes)
    }

    /// Decodes replay data from bytes.
    pub fn decode(bytes: &[u8]) -> Result<Self, ReplayError> {
        if bytes.len() < 8 || bytes[..8] != MAGIC {
            return Err(ReplayError::BadMagic);
        }
        let mut at = 8;
        let mut take = |n: usize, what: &'static str| -> Result<&[u8], ReplayError> {
            let s = bytes.get(at..at + n).ok_or(ReplayError::Truncated(what))?;
            at += n;
            Ok(s)
        };
        let version = u32::from_le_bytes(take(4, "no version")?.try_into().unwrap_or_default());
        if version != 1 && version != VERSION {
            return Err(ReplayError::Version(version));
        }
        let h = u32::from_le_bytes(take(4, "no header length")?.try_into().unwrap_or_default())
            as usize;
        if h > MAX_HEADER {
            return Err(ReplayError::Header(format!(
                "header length {h} bytes is implausible"
            )));
        }
        let header_bytes = take(h, "header cut short")?;
        let header: Header =
            serde_json::from_slice(header_bytes).map_err(|e| ReplayError::Header(e.to_string()))?;
        let k = u64::from_le_bytes(take(8, "no photon count")?.try_into().unwrap_or_default());
        let flags = u32::from_le_bytes(take(4, "no flags")?.try_into().unwrap_or_default());
        let known = if version == 1 {
            FLAG_DIRECTIONS
        } else {
            FLAG_DIRECTIONS | FLAG_PATH2 | FLAG_REFLECTED
        };
        if flags & !known != 0 {
            return Err(ReplayError::Header(format!("unknown flags {flags:#x}")));
        }
        let directions = flags & FLAG_DIRECTIONS != 0;
        let path2 = flags & FLAG_PATH2 != 0;
        if path2 != (header.transport_layers.len() > 1) {
            return Err(ReplayError::Header(
                "the layer-2 path flag does not match the header's layers".into(),
            ));
        }
        let per = 16 + if path2 { 4 } else { 0 } + if directions { 8 } else { 0 };
        let records = |body: &[u8]| -> Vec<Detected> {
            let f = |c: &[u8], i: usize| {
                f32::from_le_bytes([c[4 * i], c[4 * i + 1], c[4 * i + 2], c[4 * i + 3]])
            };
            let d = if path2 { 5 } else { 4 };
            body.chunks_exact(per)
                .map(|c| Detected {
                    x: f(c, 0),
                    y: f(c, 1),
                    path_mm: f(c, 2),
                    weight: f(c, 3),
                    path2_mm: if path2 { f(c, 4) } else { 0.0 },
                    ux: if directions { f(c, d) } else { 0.0 },
                    uy: if directions { f(c, d + 1) } else { 0.0 },
                })
                .collect()
        };
        let body_len = (k as usize)
            .checked_mul(per)
            .ok_or(ReplayError::Truncated("photon count too large"))?;
        let detected = records(take(body_len, "photon records cut short")?);
        let reflected_recorded = flags & FLAG_REFLECTED != 0;
        let reflected = if reflected_recorded {
            let j = u64::from_le_bytes(
                take(8, "no reflected photon count")?
                    .try_into()
                    .unwrap_or_default(),
            );
            let len = (j as usize)
                .checked_mul(per)
                .ok_or(ReplayError::Truncated("reflected photon count too large"))?;
            records(take(len, "reflected photon records cut short")?)
        } else {
            Vec::new()
        };
        let crc_bytes = take(4, "no checksum")?;
        let stored = u32::from_le_bytes(crc_bytes.try_into().unwrap_or_default());
        let computed = crc32fast::hash(&bytes[..bytes.len() - 4]);
        if at != bytes.len() {
            return Err(ReplayError::Header(format!(
                "{} bytes after the checksum",
                bytes.len() - at
            )));
        }
        if stored != computed {
            return Err(ReplayError::Checksum { stored, computed });
        }
        Ok(Replay {
            header,
            directions,
            detected,
            reflected_recorded,
            reflected,
        })
    }

    /// The factor that turns a stored weight into the weight at `mu_a` (one value per layer,
    /// or one value for every layer).
    fn absorber(&self, mu_a: &[f64]) -> Result<impl Fn(&Detected) -> f64, ReplayError> {
        let run = self.run_mu_a();
        let layers = run.len();
        if mu_a.len() != 1 && mu_a.len() != layers {
            return Err(ReplayError::BadSpec {
                name: "mu_a per layer",
                value: mu_a.len() as f64,
                expected: "one value, or one per layer of the run",
            });
        }
        let want: Vec<f64> = (0..layers).map(|i| mu_a[i.min(mu_a.len() - 1)]).collect();
        if let Some(&m) = want.iter().find(|m| !(**m >= 0.0 && m.is_finite())) {
            return Err(ReplayError::BadSpec {
                name: "mu_a",
                value: m,
                expected: "must be >= 0 /mm and finite",
            });
        }
        let white = self.header.absorption == Absorption::White;
        if !white {
            if let Some(i) = (0..layers).find(|&i| want[i] != run[i]) {
                return Err(ReplayError::NotWhite {
                    asked: want[i],
                    run: run[i],
                });
            }
        }
        let (a1, a2) = (want[0], want[layers - 1]);
        Ok(move |p: &Detected| {
            if white {
                let (l, l2) = (p.path_mm as f64, p.path2_mm as f64);
                (-(a1 * (l - l2) + a2 * l2)).exp()
            } else {
                1.0
            }
        })
    }

    /// The photons that left through `face`.
    pub fn photons(&self, face: Face) -> &[Detected] {
        match face {
            Face::Exit => &self.detected,
            Face::Entry => &self.reflected,
        }
    }

    /// Total transmittance at `mu_a` with its standard error (per launched photon).
    pub fn transmittance(&self, mu_a: f64) -> Result<Estimate, ReplayError> {
        self.total(Face::Exit, &[mu_a])
    }

    /// Weight leaving through `face` at `mu_a` (one value, or one per layer) with its standard
    /// error (per launched photon). For the entry face the run must have kept reflected
    /// photons.
    pub fn total(&self, face: Face, mu_a: &[f64]) -> Result<Estimate, ReplayError> {
        self.check_face(face)?;
        let f = self.absorber(mu_a)?;
        let n = self.header.photons as f64;
        let (mut s, mut s2) = (0.0, 0.0);
        for p in self.photons(face) {
            let w = p.weight as f64 * f(p);
            s += w;
            s2 += w * w;
        }
        let mean = s / n;
        let var = (s2 / n - mean * mean).max(0.0);
        Ok(Estimate {
            value: mean,
            stderr: (var / (n - 1.0).max(1.0)).sqrt(),
        })
    }

    fn check_face(&self, face: Face) -> Result<(), ReplayError> {
        if face == Face::Entry && !self.reflected_recorded {
            return Err(ReplayError::NoReflected);
        }
        Ok(())
    }

    /// Time of flight of a stored path through one slab, ps (docs/physics-references.md B.3:
    /// v = c0 / n).
    pub fn time_ps(&self, path_mm: f64) -> f64 {
        path_mm * self.header.transport.n / C0_MM_PER_PS
    }

    /// Time of flight of a stored photon, ps: each layer's path at its own speed c0 / n.
    pub fn photon_time_ps(&self, p: &Detected) -> f64 {
        if self.stacked() {
            let l = &self.header.transport_layers;
            let (path, path2) = (p.path_mm as f64, p.path2_mm as f64);
            ((path - path2) * l[0].n + path2 * l[1].n) / C0_MM_PER_PS
        } else {
            self.time_ps(p.path_mm as f64)
        }
    }

    /// Draws a histogram cube of the transmitted photons at `spec.mu_a` (in every layer),
    /// shape (rows, cols, bins) = (y, x, t) as in docs/design.md 5.
    pub fn histogram(&self, spec: &HistogramSpec) -> Result<Array3<f64>, ReplayError> {
        self.histogram_of(spec, Face::Exit, &[spec.mu_a])
    }

    /// Draws a histogram cube of the photons that left through `face` (pixels on that face,
    /// centred on the source axis), with `mu_a` per layer (or one value for every layer;
    /// `spec.mu_a` is not used).
    pub fn histogram_of(
        &self,
        spec: &HistogramSpec,
        face: Face,
        mu_a: &[f64],
    ) -> Result<Array3<f64>, ReplayError> {
        let mut cube = Array3::<f64>::zeros((spec.rows, spec.cols, spec.bins));
        self.deposit(spec, face, mu_a, |_, r, c, b, w| cube[[r, c, b]] += w)?;
        if let Some(counts) = spec.counts {
            let total: f64 = cube.sum();
            let scale = if total > 0.0 { counts / total } else { 0.0 };
            let mut rng = rand_pcg::Pcg64::seed_from_u64(spec.seed);
            for v in cube.iter_mut() {
                let mean = *v * scale;
                *v = allphotons_recon::stats::poisson(mean, &mut rng);
            }
        }
        Ok(cube)
    }

    /// The effective number of independent photons behind the cube that
    /// [`Replay::histogram_of`] draws with the same `spec`, `face` and `mu_a`; see
    /// [`Replay::noise`].
    pub fn effective_photons(
        &self,
        spec: &HistogramSpec,
        face: Face,
        mu_a: &[f64],
    ) -> Result<f64, ReplayError> {
        Ok(self.noise(spec, face, mu_a)?.effective_photons)
    }

    /// How the cube that [`Replay::histogram_of`] draws with the same `spec`, `face` and
    /// `mu_a` (`spec.counts` and `spec.seed` do not matter) scatters about the exact
    /// expectation, as a Monte Carlo sample of the photons that made it.
    ///
    /// With the detected photons a Poisson process and `d_pi` = weight x absorption x IRF share
    /// of photon p in voxel i, the sample cube is `l_i = sum_p d_pi` and its covariance
    /// `S_ij = sum_p d_pi d_pj` (nonzero only for bins of one pixel, which share photons through
    /// the IRF). A draw of N counts scales the cube by `s = N / sum l`, so about the exact
    /// expectation `m = s l` the counts have covariance `C = diag(m) + s^2 S`. Hence:
    /// - summed variance over summed mean is `1 + N / N_eff`,
    ///   `N_eff = (sum l)^2 / sum_pi d_pi^2` (Kish's effective sample size): the dispersion a
    ///   misfit test must allow for; `N / N_eff` is how often the draw reuses each photon;
    /// - a least-squares misfit `sum (b - m)^2` has variance `2 tr(C^2)` (Gaussian part)
    ///   `= 2 sum m^2 (1 + 2 a1 x + a2 x^2)`, `x = N / N_eff`, with the scale-free
    ///   `a1 = sum l_i S_ii sum l / (sum l^2 sum S_ii)` and
    ///   `a2 = sum_ij S_ij^2 (sum l)^2 / ((sum S_ii)^2 sum l^2)`. Independent bins of one
    ///   dispersion give a1 = a2 = 1; unequal weights (absorption) raise both, and the IRF's
    ///   sharing of photons between bins raises a2 by the factor `1 + bin_correlation`.
    pub fn noise(
        &self,
        spec: &HistogramSpec,
        face: Face,
        mu_a: &[f64],
    ) -> Result<ReplayNoise, ReplayError> {
        let n = spec.rows * spec.cols * spec.bins;
        let mut l = vec![0.0; n];
        // Banded per-pixel S: band[(pixel * bins + b) * width + k] = S_{b, b + k}.
        let width = 2 * self.irf_reach(spec) as usize + 1;
        let mut band = vec![0.0; n * width];
        let mut photon: Vec<(usize, f64)> = Vec::new();
        let mut current = (usize::MAX, 0usize);
        let mut flush = |pixel: usize, photon: &mut Vec<(usize, f64)>| {
            for (x, &(b, d)) in photon.iter().enumerate() {
                for &(b2, d2) in &photon[x..] {
                    let k = b2 - b;
                    if k < width {
                        band[(pixel * spec.bins + b) * width + k] += d * d2;
                    }
                }
            }
            photon.clear();
        };
        self.deposit(spec, face, mu_a, |p, r, c, b, w| {
            let pixel = r * spec.cols + c;
            l[pixel * spec.bins + b] += w;
            if current.0 != p {
                flush(current.1, &mut photon);
                current = (p, pixel);
            }
            photon.push((b, w));
        })?;
        flush(current.1, &mut photon);
        let (mut sum_l, mut sum_l2, mut sum_ls, mut sum_s) = (0.0, 0.0, 0.0, 0.0);
        let (mut diag2, mut off2) = (0.0, 0.0);
        for (i, &li) in l.iter().enumerate() {
            let sii = band[i * width];
            sum_l += li;
            sum_l2 += li * li;
            sum_ls += li * sii;
            sum_s += sii;
            diag2 += sii * sii;
            off2 += 2.0
                * band[i * width + 1..(i + 1) * width]
                    .iter()
                    .map(|v| v * v)
                    .sum::<f64>();
        }
        if sum_s <= 0.0 || sum_l2 <= 0.0 {
            return Ok(ReplayNoise {
                effective_photons: 0.0,
                bin_correlation: 0.0,
                variance_coefficients: [1.0, 1.0],
            });
        }
        Ok(ReplayNoise {
            effective_photons: sum_l * sum_l / sum_s,
            bin_correlation: off2 / diag2,
            variance_coefficients: [
                sum_ls * sum_l / (sum_l2 * sum_s),
                (diag2 + off2) * sum_l * sum_l / (sum_s * sum_s * sum_l2),
            ],
        })
    }

    /// Bins an IRF share reaches on either side of a photon's bin.
    fn irf_reach(&self, spec: &HistogramSpec) -> i64 {
        let sigma = spec.irf_fwhm_ps / (2.0 * (2.0 * std::f64::consts::LN_2).sqrt());
        if sigma > 0.0 {
            (5.0 * sigma / spec.bin_width_ps).ceil() as i64 + 1
        } else {
            0
        }
    }

    /// Checks `spec` and hands every (photon index, row, column, bin, weight) deposit of the
    /// photons that left through `face` to `each`, photon by photon: weight x absorption at
    /// `mu_a` / launched photons, spread over the bins by the Gaussian IRF.
    fn deposit(
        &self,
        spec: &HistogramSpec,
        face: Face,
        mu_a: &[f64],
        mut each: impl FnMut(usize, usize, usize, usize, f64),
    ) -> Result<(), ReplayError> {
        let bad = |name, value: f64, expected| {
            Err(ReplayError::BadSpec {
                name,
                value,
                expected,
            })
        };
        self.check_face(face)?;
        if spec.rows == 0 || spec.cols == 0 || spec.bins == 0 {
            return bad("rows/cols/bins", 0.0, "must all be > 0");
        }
        if !(spec.pitch_mm > 0.0 && spec.pitch_mm.is_finite()) {
            return bad("pitch_mm", spec.pitch_mm, "must be > 0 mm and finite");
        }
        if !(spec.bin_width_ps > 0.0 && spec.bin_width_ps.is_finite()) {
            return bad(
                "bin_width_ps",
                spec.bin_width_ps,
                "must be > 0 ps and finite",
            );
        }
        if !spec.t0_ps.is_finite() {
            return bad("t0_ps", spec.t0_ps, "must be finite");
        }
        if !(spec.irf_fwhm_ps >= 0.0 && spec.irf_fwhm_ps.is_finite()) {
            return bad(
                "irf_fwhm_ps",
                spec.irf_fwhm_ps,
                "must be >= 0 ps and finite (0 = none)",
            );
        }
        if let Some(c) = spec.counts {
            if !(c >= 0.0 && c.is_finite()) {
                return bad("counts", c, "must be >= 0 and finite");
            }
        }
        let absorb = self.absorber(mu_a)?;
        let norm = 1.0 / self.header.photons as f64;
        // Gaussian sigma = FWHM / (2 sqrt(2 ln 2)).
        let sigma = spec.irf_fwhm_ps / (2.0 * (2.0 * std::f64::consts::LN_2).sqrt());
        let reach = self.irf_reach(spec);
        for (i, p) in self.photons(face).iter().enumerate() {
            let c = (p.x as f64 / spec.pitch_mm + 0.5 * spec.cols as f64).floor();
            let r = (p.y as f64 / spec.pitch_mm + 0.5 * spec.rows as f64).floor();
            if c < 0.0 || r < 0.0 || c >= spec.cols as f64 || r >= spec.rows as f64 {
                continue;
            }
            let (r, c) = (r as usize, c as usize);
            let w = p.weight as f64 * absorb(p) * norm;
            let t = (self.photon_time_ps(p) - spec.t0_ps) / spec.bin_width_ps;
            if sigma == 0.0 {
                if t >= 0.0 && t < spec.bins as f64 {
                    each(i, r, c, t as usize, w);
                }
                continue;
            }
            let centre = t.floor() as i64;
            let cdf = |edge: f64| {
                0.5 * (1.0
                    + libm::erf(
                        (edge - t) * spec.bin_width_ps / (sigma * std::f64::consts::SQRT_2),
                    ))
            };
            for b in (centre - reach).max(0)..=(centre + reach).min(spec.bins as i64 - 1) {
                let share = cdf(b as f64 + 1.0) - cdf(b as f64);
                each(i, r, c, b as usize, w * share);
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mc::run;

    fn small() -> Replay {
        white_run(5000, 3)
    }

    /// A white run of `photons` through a 2 mm slab (mu_s = 2/mm, n = 1.4), uniform 6 mm field.
    fn white_run(photons: u64, seed: u64) -> Replay {
        let slab = Slab {
            thickness_mm: 2.0,
            mu_a: 0.0,
            mu_s: 2.0,
            g: 0.0,
            n: 1.4,
            n_outside: 1.0,
        };
        let mut s = Settings::new(photons, seed);
        s.absorption = Absorption::White;
        s.record_transmitted = true;
        s.record_directions = true;
        let o = run(&slab, None, Source::Uniform { half_width_mm: 3.0 }, &s).unwrap();
        Replay::from_run(&slab, None, Source::Uniform { half_width_mm: 3.0 }, &s, o)
    }

    #[test]
    fn round_trip_and_corruption_detected() {
        let r = small();
        assert!(!r.detected.is_empty());
        let mut bytes = Vec::new();
        r.write_to(&mut bytes).unwrap();
        let back = Replay::decode(&bytes).unwrap();
        assert_eq!(back.header, r.header);
        assert!(back.detected == r.detected && back.directions);
        let mut bad = bytes.clone();
        let mid = bad.len() / 2;
        bad[mid] ^= 1;
        assert!(matches!(
            Replay::decode(&bad),
            Err(ReplayError::Checksum { .. })
        ));
        assert!(matches!(
            Replay::decode(&bytes[..bytes.len() - 5]),
            Err(ReplayError::Truncated(_))
        ));
        assert!(matches!(
            Replay::decode(b"NOTREPLAYDATA"),
            Err(ReplayError::BadMagic)
        ));
    }

    #[test]
    fn histogram_sums_to_transmittance_in_window() {
        let r = small();
        let spec = HistogramSpec {
            rows: 64,
            cols: 64,
            pitch_mm: 1.0,
            bins: 400,
            bin_width_ps: 50.0,
            t0_ps: -1000.0,
            mu_a: 0.05,
            irf_fwhm_ps: 150.0,
            counts: None,
            seed: 1,
        };
        let cube = r.histogram(&spec).unwrap();
        let t = r.transmittance(0.05).unwrap().value;
        // Every photon lands inside the 64 mm field of view and the 20 ns window: the IRF
        // spreads weight but keeps it (Gaussian CDF differences sum to 1).
        assert!((cube.sum() - t).abs() < 1e-6 * t, "{} vs {t}", cube.sum());
        let noisy = r
            .histogram(&HistogramSpec {
                counts: Some(1e4),
                ..spec
            })
            .unwrap();
        assert!(
            (noisy.sum() - 1e4).abs() < 5.0 * 100.0,
            "Poisson total {}",
            noisy.sum()
        );
    }

    /// The dispersion and the spread that `noise` predicts are the ones the counts show against
    /// an independent, 40x larger run of the same slab (the best available "exact"
    /// expectation).
    ///
    /// For counts N drawn from a sample with N_eff effective photons, scored against a reference
    /// with N_ref effective photons scaled to the same N, `sum (b - m_ref)^2 / N` has mean
    /// `1 + N / N_eff + N / N_ref` (Poisson, the sample's and the reference's Monte Carlo
    /// variance). The IRF (20 ps FWHM on 10 ps bins) shares every photon between two or three
    /// bins, and mu_a = 0.1/mm spreads the weights, so the naive reuse factor N / (photons in
    /// the window) overstates the dispersion 2-3 fold; the test checks it is off. 64 samples;
    /// the band is 4 standard errors of their mean plus 2 % for what scaling both cubes to N
    /// counts removes (the total's fluctuation: about one of the cube's ~100 effective bins).
    ///
    /// Spread: across samples, `Var[sum r^2] = 2 sum m^2 (1 + 2 a1 x + a2 x^2)`, x = N / N_eff
    /// (the reference is the same for every sample; fourth-cumulant terms, ~1 / photons per
    /// bin, left out). The sd of 64 samples' S is known to sqrt(1 / 126) = 9 %, so the
    /// observed sd must be 0.75-1.3 times the prediction; independent bins of one dispersion
    /// (a1 = a2 = 1) predict a spread well below the observed one, which the test checks too.
    #[test]
    fn effective_photons_predict_the_dispersion_of_redrawn_counts() {
        let spec = HistogramSpec {
            rows: 6,
            cols: 6,
            pitch_mm: 1.0,
            bins: 16,
            bin_width_ps: 10.0,
            t0_ps: 0.0,
            mu_a: 0.1,
            irf_fwhm_ps: 20.0,
            counts: None,
            seed: 0,
        };
        let mu_a = [spec.mu_a];
        let reference = white_run(400_000, 100);
        let n_ref = reference
            .effective_photons(&spec, Face::Exit, &mu_a)
            .unwrap();
        let expected_ref = reference.histogram(&spec).unwrap();
        let counts = 2e5;
        let m_ref = &expected_ref * (counts / expected_ref.sum());
        let mut ratios = Vec::new();
        let mut naive = Vec::new();
        let mut samples = Vec::new();
        let mut predicted_var = Vec::new();
        let mut predicted_var_independent = Vec::new();
        let sum_m2: f64 = m_ref.iter().map(|m| m * m).sum();
        for seed in 1..=64 {
            let r = white_run(10_000, seed);
            let noise = r.noise(&spec, Face::Exit, &mu_a).unwrap();
            let n_eff = noise.effective_photons;
            let b = r
                .histogram(&HistogramSpec {
                    counts: Some(counts),
                    seed,
                    ..spec.clone()
                })
                .unwrap();
            let s: f64 = b
                .iter()
                .zip(m_ref.iter())
                .map(|(b, m)| (b - m).powi(2))
                .sum::<f64>()
                / counts;
            let predicted = 1.0 + counts / n_eff + counts / n_ref;
            ratios.push(s / predicted);
            samples.push(s);
            let x = counts / n_eff;
            let [a1, a2] = noise.variance_coefficients;
            predicted_var.push(2.0 * sum_m2 * (1.0 + 2.0 * a1 * x + a2 * x * x));
            predicted_var_independent.push(2.0 * sum_m2 * (1.0 + x).powi(2));
            let in_window = r
                .detected
                .iter()
                .filter(|p| {
                    let t = r.photon_time_ps(p) / spec.bin_width_ps;
                    p.x.abs() < 3.0 && p.y.abs() < 3.0 && (0.0..16.0).contains(&t)
                })
                .count();
            naive.push(s / (1.0 + counts / in_window as f64 + counts / n_ref));
        }
        let k = ratios.len() as f64;
        let mean = ratios.iter().sum::<f64>() / k;
        let se =
            (ratios.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / (k - 1.0)).sqrt() / k.sqrt();
        let naive_mean = naive.iter().sum::<f64>() / k;
        assert!(
            (mean - 1.0).abs() < 4.0 * se + 0.02,
            "observed / predicted dispersion {mean} +- {se}"
        );
        assert!(
            naive_mean < 0.6,
            "the naive reuse factor fits too: {naive_mean}"
        );
        let s_mean = samples.iter().sum::<f64>() / k;
        let sd = (samples.iter().map(|s| (s - s_mean).powi(2)).sum::<f64>() / (k - 1.0)).sqrt();
        let pred = |v: &[f64]| (v.iter().sum::<f64>() / k).sqrt() / counts;
        let (with, without) = (
            sd / pred(&predicted_var),
            sd / pred(&predicted_var_independent),
        );
        assert!(
            (0.75..=1.3).contains(&with),
            "observed / predicted sd {with}"
        );
        assert!(without > 1.3, "observed / independent-bin sd {without}");
    }
}
