//! Replay data: the photons of one Monte Carlo run that left through the exit face, with
//! everything needed to redraw measurements from them.
//!
//! A white run ([`Absorption::White`]) stores absorption-free weights, so a histogram cube for
//! any mu_a is `sum weight * exp(-mu_a * path)` over the photons in each pixel and time bin
//! (microscopic Beer-Lambert law, see [`crate::mc`]), then convolved with a Gaussian IRF and,
//! if asked, scaled to a photon budget and drawn with Poisson noise.
//!
//! File layout (all little-endian), version 1:
//!
//! | bytes | content |
//! |---|---|
//! | 8 | magic `APREPLAY` |
//! | 4 | format version (u32) |
//! | 4 | header length `h` (u32) |
//! | h | header, UTF-8 JSON ([`Header`]: geometry, medium, source, seed, photon count) |
//! | 8 | number of photons `k` (u64) |
//! | 4 | flags (u32): bit 0 = exit directions stored |
//! | k x 16 (or 24) | per photon f32: x mm, y mm, path mm, weight (, ux, uy) |
//! | 4 | CRC-32 (IEEE) of every byte before it |

use std::io::{Read, Write};

use ndarray::Array3;
use rand::SeedableRng;
use rand_distr::{Distribution, Poisson};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::mc::{
    Absorption, Detected, Estimate, Mask, Outcome, Settings, Slab, Source, C0_MM_PER_PS,
};

/// First bytes of every replay file.
pub const MAGIC: [u8; 8] = *b"APREPLAY";
/// The format version written.
pub const VERSION: u32 = 1;
const FLAG_DIRECTIONS: u32 = 1;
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
    #[error("replay format version {0} is not supported (this build reads version 1); regenerate it with `allphotons simulate mc --out`")]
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
}

/// The detected photons of one run and its header.
#[derive(Debug, Clone, PartialEq)]
pub struct Replay {
    /// What produced them.
    pub header: Header,
    /// Whether exit directions are stored.
    pub directions: bool,
    /// The photons, in the run's chunk order.
    pub detected: Vec<Detected>,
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

impl Replay {
    /// Collects a run's photons (the run must have had `record_transmitted`).
    pub fn from_run(
        slab: &Slab,
        mask: Option<&Mask>,
        source: Source,
        settings: &Settings,
        outcome: Outcome,
    ) -> Self {
        Replay {
            header: Header {
                generator: concat!("allphotons-sim-devices ", env!("CARGO_PKG_VERSION")).to_owned(),
                slab: *slab,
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
        }
    }

    /// Encodes the replay data (see the module docs for the layout).
    pub fn write_to<W: Write>(&self, mut w: W) -> Result<(), ReplayError> {
        let header =
            serde_json::to_vec(&self.header).map_err(|e| ReplayError::Header(e.to_string()))?;
        let per = if self.directions { 24 } else { 16 };
        let mut buf = Vec::with_capacity(32 + header.len() + per * self.detected.len());
        buf.extend_from_slice(&MAGIC);
        buf.extend_from_slice(&VERSION.to_le_bytes());
        buf.extend_from_slice(&(header.len() as u32).to_le_bytes());
        buf.extend_from_slice(&header);
        buf.extend_from_slice(&(self.detected.len() as u64).to_le_bytes());
        buf.extend_from_slice(&(if self.directions { FLAG_DIRECTIONS } else { 0 }).to_le_bytes());
        for p in &self.detected {
            let mut fields = vec![p.x, p.y, p.path_mm, p.weight];
            if self.directions {
                fields.extend([p.ux, p.uy]);
            }
            for f in fields {
                buf.extend_from_slice(&f.to_le_bytes());
            }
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
        if version != VERSION {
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
        if flags & !FLAG_DIRECTIONS != 0 {
            return Err(ReplayError::Header(format!("unknown flags {flags:#x}")));
        }
        let directions = flags & FLAG_DIRECTIONS != 0;
        let per = if directions { 24 } else { 16 };
        let body_len = (k as usize)
            .checked_mul(per)
            .ok_or(ReplayError::Truncated("photon count too large"))?;
        let body = take(body_len, "photon records cut short")?;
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
        let f = |c: &[u8], i: usize| {
            f32::from_le_bytes([c[4 * i], c[4 * i + 1], c[4 * i + 2], c[4 * i + 3]])
        };
        let detected = body
            .chunks_exact(per)
            .map(|c| Detected {
                x: f(c, 0),
                y: f(c, 1),
                path_mm: f(c, 2),
                weight: f(c, 3),
                ux: if directions { f(c, 4) } else { 0.0 },
                uy: if directions { f(c, 5) } else { 0.0 },
            })
            .collect();
        Ok(Replay {
            header,
            directions,
            detected,
        })
    }

    /// The factor that turns stored weights into weights at `mu_a`, as a function of path.
    fn absorber(&self, mu_a: f64) -> Result<impl Fn(f64) -> f64, ReplayError> {
        if !(mu_a >= 0.0 && mu_a.is_finite()) {
            return Err(ReplayError::BadSpec {
                name: "mu_a",
                value: mu_a,
                expected: "must be >= 0 /mm and finite",
            });
        }
        let white = self.header.absorption == Absorption::White;
        if !white && mu_a != self.header.slab.mu_a {
            return Err(ReplayError::NotWhite {
                asked: mu_a,
                run: self.header.slab.mu_a,
            });
        }
        Ok(move |path: f64| if white { (-mu_a * path).exp() } else { 1.0 })
    }

    /// Total transmittance at `mu_a` with its standard error (per launched photon).
    pub fn transmittance(&self, mu_a: f64) -> Result<Estimate, ReplayError> {
        let f = self.absorber(mu_a)?;
        let n = self.header.photons as f64;
        let (mut s, mut s2) = (0.0, 0.0);
        for p in &self.detected {
            let w = p.weight as f64 * f(p.path_mm as f64);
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

    /// Time of flight of a stored path, ps (physics.md B.3: v = c0 / n).
    pub fn time_ps(&self, path_mm: f64) -> f64 {
        path_mm * self.header.transport.n / C0_MM_PER_PS
    }

    /// Draws a histogram cube, shape (rows, cols, bins) = (y, x, t) as in DESIGN.md 5.
    pub fn histogram(&self, spec: &HistogramSpec) -> Result<Array3<f64>, ReplayError> {
        let bad = |name, value: f64, expected| {
            Err(ReplayError::BadSpec {
                name,
                value,
                expected,
            })
        };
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
        let absorb = self.absorber(spec.mu_a)?;
        let mut cube = Array3::<f64>::zeros((spec.rows, spec.cols, spec.bins));
        let norm = 1.0 / self.header.photons as f64;
        // Gaussian sigma = FWHM / (2 sqrt(2 ln 2)).
        let sigma = spec.irf_fwhm_ps / (2.0 * (2.0 * std::f64::consts::LN_2).sqrt());
        let reach = (5.0 * sigma / spec.bin_width_ps).ceil() as i64 + 1;
        for p in &self.detected {
            let c = (p.x as f64 / spec.pitch_mm + 0.5 * spec.cols as f64).floor();
            let r = (p.y as f64 / spec.pitch_mm + 0.5 * spec.rows as f64).floor();
            if c < 0.0 || r < 0.0 || c >= spec.cols as f64 || r >= spec.rows as f64 {
                continue;
            }
            let (r, c) = (r as usize, c as usize);
            let path = p.path_mm as f64;
            let w = p.weight as f64 * absorb(path) * norm;
            let t = (self.time_ps(path) - spec.t0_ps) / spec.bin_width_ps;
            if sigma == 0.0 {
                if t >= 0.0 && t < spec.bins as f64 {
                    cube[[r, c, t as usize]] += w;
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
                cube[[r, c, b as usize]] += w * share;
            }
        }
        if let Some(counts) = spec.counts {
            let total: f64 = cube.sum();
            let scale = if total > 0.0 { counts / total } else { 0.0 };
            let mut rng = rand_pcg::Pcg64::seed_from_u64(spec.seed);
            for v in cube.iter_mut() {
                let mean = *v * scale;
                *v = if mean > 0.0 {
                    Poisson::new(mean).map_or(0.0, |d| d.sample(&mut rng))
                } else {
                    0.0
                };
            }
        }
        Ok(cube)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mc::run;

    fn small() -> Replay {
        let slab = Slab {
            thickness_mm: 2.0,
            mu_a: 0.0,
            mu_s: 2.0,
            g: 0.0,
            n: 1.4,
            n_outside: 1.0,
        };
        let mut s = Settings::new(5000, 3);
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
}
