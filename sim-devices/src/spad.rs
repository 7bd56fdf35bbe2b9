//! A simulated SPAD camera (PF32-like), laser and AOTF, drawing photons from replay data.
//!
//! These are plain structs (nothing here does I/O); [`crate::rig`] wraps them behind the
//! `drivers` crate's `SpadCamera`, `Laser`, `Aotf` and `Instrument` traits.
//!
//! Camera model, per pixel and frame (time-correlated single-photon counting):
//! - the frame integrates `pulses_per_frame` laser pulses; a pixel records at most one photon per
//!   frame (it is then dead until read-out), so the recorded fraction saturates as
//!   `1 - exp(-lambda)` with `lambda` the mean number of detections per frame (pile-up);
//! - within a pulse the recorded photon is the earliest of all detections in it (classic
//!   TCSPC pile-up: O'Connor and Phillips, "Time-correlated single photon counting", 1984);
//! - signal detections per pulse are Poisson with mean `power x AOTF transmission x
//!   detected_per_pulse_per_mw x` the pixel's share from the replay cube; dark counts are
//!   Poisson at `dark_count_rate_hz`, uniform in time;
//! - the recorded time gets Gaussian jitter (IRF) and is digitised in reverse start-stop as in
//!   the PF32: the TDC starts on the photon and stops on the next laser pulse, so
//!   `code = bins - 1 - floor(t / bin_width)`;
//! - photon-counting mode returns detections per pixel per frame with a non-paralysable dead
//!   time, rate `r / (1 + r tau)`;
//! - every frame carries a counter that increases by one per frame read out, so a consumer sees
//!   a gap where frames were dropped ([`SimSpad::drop_frames`] simulates that).

use ndarray::Array3;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Exp1, Normal};
use thiserror::Error;

/// TDC code of a pixel that recorded nothing in a frame.
pub const NO_PHOTON: u16 = u16::MAX;

/// Problems with a camera configuration or its photon source.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum SpadError {
    /// A number is out of range.
    #[error("{name}: {expected}, got {value}")]
    BadParameter {
        /// Which parameter.
        name: &'static str,
        /// The value.
        value: f64,
        /// What is allowed.
        expected: &'static str,
    },
}

/// The simulated laser's optical state (behind the drivers' laser trait in [`crate::rig`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Laser {
    /// Emission on.
    pub emission: bool,
    /// Average power, mW.
    pub power_mw: f64,
}

/// The simulated AOTF: a Gaussian pass band (behind the drivers' trait in [`crate::rig`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aotf {
    /// Centre wavelength, nm.
    pub wavelength_nm: f64,
    /// Peak transmission in [0, 1].
    pub peak: f64,
    /// Full width at half maximum of the pass band, nm.
    pub fwhm_nm: f64,
}

impl Aotf {
    /// Transmission at `wavelength_nm`.
    pub fn transmission(&self, wavelength_nm: f64) -> f64 {
        let s = self.fwhm_nm / (2.0 * (2.0 * std::f64::consts::LN_2).sqrt());
        self.peak * (-0.5 * ((wavelength_nm - self.wavelength_nm) / s).powi(2)).exp()
    }
}

/// How the camera reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum Mode {
    /// One TDC code per pixel per frame.
    Tcspc,
    /// Detections per pixel per frame (intensity image).
    PhotonCounting,
}

/// Camera parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct SpadConfig {
    /// TDC bin width, ps (PF32: about 55 ps).
    pub bin_width_ps: f64,
    /// TDC codes per period (PF32: 10 bits, 1024).
    pub bins: usize,
    /// Laser pulses integrated per frame.
    pub pulses_per_frame: u64,
    /// Laser repetition rate, Hz.
    pub rep_rate_hz: f64,
    /// Dark count rate per pixel, Hz.
    pub dark_count_rate_hz: f64,
    /// Timing jitter FWHM, ps (Gaussian).
    pub jitter_fwhm_ps: f64,
    /// Dead time after a detection in photon-counting mode, ns.
    pub dead_time_ns: f64,
    /// Detected signal photons per pulse per mW at full AOTF transmission, per unit of the
    /// replay cube (launch photons per pulse per mW times collection and detection efficiency).
    pub detected_per_pulse_per_mw: f64,
    /// Laser wavelength, nm.
    pub wavelength_nm: f64,
}

/// One frame read out.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Increases by one per frame read out; gaps mean dropped frames.
    pub counter: u64,
    /// How `data` is to be read.
    pub mode: Mode,
    /// Rows.
    pub rows: usize,
    /// Columns.
    pub cols: usize,
    /// Row-major: TDC codes ([`NO_PHOTON`] = none) or counts.
    pub data: Vec<u16>,
}

/// The simulated camera.
#[derive(Debug, Clone)]
pub struct SimSpad {
    config: SpadConfig,
    rows: usize,
    cols: usize,
    /// Per pixel: signal share per pulse at 1 mW and full transmission.
    share: Vec<f64>,
    /// Per pixel, `bins` entries: the alias table (Walker 1977) of its distribution over the
    /// cube's time bins, so an arrival time costs one table entry, not a search.
    time_bins: Vec<AliasEntry>,
    /// Time bins of the cube.
    bins: usize,
    cube_bin_ps: f64,
    counter: u64,
    rng: rand_pcg::Pcg64Mcg,
    /// Per-pixel rates for the last (signal scale, pulses per frame): recomputed only when the
    /// laser, the AOTF or the exposure change, so a frame costs one draw per pixel.
    rates: Option<Rates>,
}

/// Per-pixel rates under one optical state.
#[derive(Debug, Clone)]
struct Rates {
    key: (u64, u64),
    /// Signal detections per pulse.
    mu: Vec<f64>,
    /// Probability that a frame records a photon (TCSPC).
    p_frame: Vec<f64>,
    /// The largest of `p_frame`.
    p_max: f64,
    /// 1 / -ln(1 - p_max): Exp(1) draws times this are the geometric gaps of the candidates.
    per_exp: f64,
    /// Probability of exactly one detection in a pulse that has at least one:
    /// m e^-m / (1 - e^-m) with m the pulse's mean detections (signal + dark).
    p_one: Vec<f64>,
    /// The timing jitter (None when its width is zero or invalid).
    jitter: Option<Normal<f64>>,
}

/// How [`SimSpad::frame_into`] writes TCSPC codes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    /// Codes `0..bins`, [`NO_PHOTON`] for none (as in [`Frame`]).
    Sim,
    /// Codes `1..=bins`, 0 for none (the camera's frame format).
    Camera,
}

/// One column of an alias table, 4 bytes so a 32 x 32 x 400-bin camera's tables (1.6 MB) stay
/// in a core's cache: keep the column's own bin when a 16-bit uniform is below `keep`, else
/// take bin `alias`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct AliasEntry {
    keep: u16,
    alias: u16,
}

/// Most time bins an alias table can index.
const ALIAS_MAX_BINS: usize = 1 << 16;

/// The alias table of non-negative `weights` (Vose's construction of Walker's method): a
/// uniform column j keeps bin j with probability `keep[j] / 2^16` and gives bin `alias[j]`
/// otherwise, so bin b is drawn with probability weights[b] / sum, each column's split rounded
/// to 2^-16 (a bin's probability is off by at most 2^-17 per column that can give it, over
/// the number of columns). All-zero weights give a uniform table (never drawn: such a pixel
/// has no signal). At most [`ALIAS_MAX_BINS`] weights.
fn alias_table(weights: &[f64]) -> Vec<AliasEntry> {
    let n = weights.len();
    assert!(
        n <= ALIAS_MAX_BINS,
        "{n} bins exceed the alias table's 16-bit index"
    );
    let whole = |j: usize| AliasEntry {
        keep: u16::MAX,
        alias: j as u16,
    };
    let mut table: Vec<AliasEntry> = (0..n).map(whole).collect();
    let total: f64 = weights.iter().sum();
    if total.is_nan() || total <= 0.0 {
        return table;
    }
    let mut scaled: Vec<f64> = weights.iter().map(|w| w * n as f64 / total).collect();
    let (mut small, mut large): (Vec<usize>, Vec<usize>) = (0..n).partition(|&j| scaled[j] < 1.0);
    while let (Some(&s), Some(&l)) = (small.last(), large.last()) {
        small.pop();
        table[s] = AliasEntry {
            keep: (scaled[s] * 65536.0).round().min(65535.0) as u16,
            alias: l as u16,
        };
        scaled[l] -= 1.0 - scaled[s];
        if scaled[l] < 1.0 {
            large.pop();
            small.push(l);
        }
    }
    // What is left is 1 up to rounding: the column gives its own bin either way.
    for j in small.into_iter().chain(large) {
        table[j] = whole(j);
    }
    table
}

impl SimSpad {
    /// A camera seeing `cube` (rows, cols, bins of `cube_bin_ps`, expected detections per
    /// launched photon, e.g. [`crate::replay::Replay::histogram`] without noise or IRF).
    pub fn new(
        config: SpadConfig,
        cube: &Array3<f64>,
        cube_bin_ps: f64,
        seed: u64,
    ) -> Result<Self, SpadError> {
        let bad = |name, value: f64, expected| {
            Err(SpadError::BadParameter {
                name,
                value,
                expected,
            })
        };
        if !(config.bin_width_ps > 0.0 && config.bin_width_ps.is_finite()) {
            return bad("bin_width_ps", config.bin_width_ps, "must be > 0 ps");
        }
        if config.bins == 0 || config.bins >= NO_PHOTON as usize {
            return bad("bins", config.bins as f64, "must be in 1..65535");
        }
        if config.pulses_per_frame == 0 {
            return bad("pulses_per_frame", 0.0, "must be > 0");
        }
        if !(config.rep_rate_hz > 0.0 && config.rep_rate_hz.is_finite()) {
            return bad("rep_rate_hz", config.rep_rate_hz, "must be > 0 Hz");
        }
        for (name, v) in [
            ("dark_count_rate_hz", config.dark_count_rate_hz),
            ("jitter_fwhm_ps", config.jitter_fwhm_ps),
            ("dead_time_ns", config.dead_time_ns),
            (
                "detected_per_pulse_per_mw",
                config.detected_per_pulse_per_mw,
            ),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return bad(name, v, "must be >= 0 and finite");
            }
        }
        if !(cube_bin_ps > 0.0 && cube_bin_ps.is_finite()) {
            return bad("cube_bin_ps", cube_bin_ps, "must be > 0 ps");
        }
        let (rows, cols, bins) = cube.dim();
        if bins == 0 || bins > ALIAS_MAX_BINS {
            return bad("cube time bins", bins as f64, "must be in 1..=65536");
        }
        let mut share = Vec::with_capacity(rows * cols);
        let mut time_bins = Vec::with_capacity(rows * cols * bins);
        let mut weights = Vec::with_capacity(bins);
        for r in 0..rows {
            for c in 0..cols {
                weights.clear();
                weights.extend((0..bins).map(|b| cube[[r, c, b]].max(0.0)));
                share.push(weights.iter().sum());
                time_bins.extend(alias_table(&weights));
            }
        }
        Ok(SimSpad {
            config,
            rows,
            cols,
            share,
            time_bins,
            bins,
            cube_bin_ps,
            counter: 0,
            rng: rand_pcg::Pcg64Mcg::seed_from_u64(seed),
            rates: None,
        })
    }

    /// The configuration in use.
    pub fn config(&self) -> &SpadConfig {
        &self.config
    }

    /// Rows and columns of the sensor (those of the cube).
    pub fn shape(&self) -> (usize, usize) {
        (self.rows, self.cols)
    }

    /// Sets the laser pulses integrated per frame (the exposure); at least 1.
    pub fn set_pulses_per_frame(&mut self, pulses: u64) {
        self.config.pulses_per_frame = pulses.max(1);
    }

    /// Sets the wavelength of the light reaching the camera, nm (what the AOTF selects).
    pub fn set_wavelength_nm(&mut self, nm: f64) {
        self.config.wavelength_nm = nm;
    }

    /// The largest per-pixel signal share of the cube (per pulse at 1 mW, full transmission,
    /// `detected_per_pulse_per_mw` = 1), for scaling a configuration to a wanted fill.
    pub fn max_share(&self) -> f64 {
        self.share.iter().cloned().fold(0.0, f64::max)
    }

    /// The frame counter of the next frame.
    pub fn counter(&self) -> u64 {
        self.counter
    }

    fn rates(&mut self, laser: &Laser, aotf: &Aotf) -> &Rates {
        let scale = if laser.emission {
            laser.power_mw
                * aotf.transmission(self.config.wavelength_nm)
                * self.config.detected_per_pulse_per_mw
        } else {
            0.0
        };
        let key = (scale.to_bits(), self.config.pulses_per_frame);
        if self.rates.as_ref().map(|r| r.key) != Some(key) {
            let dark = self.dark_per_pulse();
            let pulses = self.config.pulses_per_frame as f64;
            let mu: Vec<f64> = self.share.iter().map(|s| scale * s).collect();
            let p_frame: Vec<f64> = mu
                .iter()
                .map(|m| -(-(m + dark) * pulses).exp_m1())
                .collect();
            let p_max = p_frame.iter().copied().fold(0.0, f64::max);
            let p_one = mu
                .iter()
                .map(|m| {
                    let m = m + dark;
                    if m > 0.0 {
                        m * (-m).exp() / -(-m).exp_m1()
                    } else {
                        1.0
                    }
                })
                .collect();
            let sigma = self.config.jitter_fwhm_ps / (2.0 * (2.0 * std::f64::consts::LN_2).sqrt());
            let jitter = Normal::new(0.0, sigma.max(0.0)).ok();
            self.rates = Some(Rates {
                key,
                mu,
                p_frame,
                p_max,
                per_exp: -1.0 / (-p_max).ln_1p(),
                p_one,
                jitter,
            });
        }
        self.rates.as_ref().expect("just computed")
    }

    /// Mean signal detections per pulse in pixel `i` under `laser` and `aotf`.
    pub fn signal_per_pulse(&self, i: usize, laser: &Laser, aotf: &Aotf) -> f64 {
        if !laser.emission {
            return 0.0;
        }
        laser.power_mw
            * aotf.transmission(self.config.wavelength_nm)
            * self.config.detected_per_pulse_per_mw
            * self.share[i]
    }

    /// Mean dark counts per pulse period.
    pub fn dark_per_pulse(&self) -> f64 {
        self.config.dark_count_rate_hz / self.config.rep_rate_hz
    }

    /// Expected fraction of frames in which pixel `i` records a photon (TCSPC mode).
    pub fn expected_fill(&self, i: usize, laser: &Laser, aotf: &Aotf) -> f64 {
        let lambda = self.config.pulses_per_frame as f64
            * (self.signal_per_pulse(i, laser, aotf) + self.dark_per_pulse());
        1.0 - (-lambda).exp()
    }

    /// Skips `n` frame counter values, as a camera does when frames are lost on the link.
    pub fn drop_frames(&mut self, n: u64) {
        self.counter += n;
    }

    /// Reads out the next frame.
    pub fn frame(&mut self, mode: Mode, laser: &Laser, aotf: &Aotf) -> Frame {
        let mut data = vec![0; self.rows * self.cols];
        let counter = self.frame_into(mode, laser, aotf, &mut data, Encoding::Sim);
        Frame {
            counter,
            mode,
            rows: self.rows,
            cols: self.cols,
            data,
        }
    }

    /// Reads out the next frame into `out` (rows x cols values, row-major, overwritten: TDC
    /// codes in `encoding`, or counts) and returns its frame counter. The allocation-free form
    /// of [`SimSpad::frame`], for cameras that reuse their buffers.
    ///
    /// # Panics
    /// If `out` is shorter than rows x cols.
    pub fn frame_into(
        &mut self,
        mode: Mode,
        laser: &Laser,
        aotf: &Aotf,
        out: &mut [u16],
        encoding: Encoding,
    ) -> u64 {
        let n = self.rows * self.cols;
        let out = &mut out[..n];
        // Taken out of `self` for the loop (the draws below borrow the generator).
        self.rates(laser, aotf);
        let rates = self.rates.take().expect("computed above");
        match mode {
            Mode::PhotonCounting => {
                out.fill(0);
                let dark = self.dark_per_pulse();
                let pulses = self.config.pulses_per_frame as f64;
                for (i, out) in out.iter_mut().enumerate() {
                    let per_pulse = rates.mu[i] + dark;
                    if per_pulse <= 0.0 {
                        continue;
                    }
                    let r = per_pulse * self.config.rep_rate_hz;
                    let tau = self.config.dead_time_ns * 1e-9;
                    let mean = pulses / self.config.rep_rate_hz * r / (1.0 + r * tau);
                    let k = allphotons_recon::stats::poisson(mean, &mut self.rng);
                    *out = k.min(u16::MAX as f64) as u16;
                }
            }
            Mode::Tcspc => {
                let (empty, offset) = match encoding {
                    Encoding::Sim => (NO_PHOTON, 0),
                    Encoding::Camera => (0, 1),
                };
                out.fill(empty);
                self.tcspc_frame(&rates, out, empty, offset);
            }
        }
        self.rates = Some(rates);
        self.counter += 1;
        self.counter - 1
    }

    /// Fills one TCSPC frame: which pixels record a photon, then each one's TDC code.
    ///
    /// Pixel i records a photon with probability `p_frame[i]`, independently. Drawing one
    /// uniform per pixel costs ~2 us per frame; instead candidates are drawn as a Bernoulli
    /// process of the largest probability `p_max` (geometric gaps between candidates) and each
    /// candidate is kept with probability `p_frame[i] / p_max` (thinning): the kept pixels are
    /// exactly independent Bernoulli(p_frame[i]) draws, at a cost proportional to
    /// `p_max x pixels` (a few candidates per frame at the low fill TCSPC works at). This is
    /// thinning (Lewis & Shedler 1979) applied to a Bernoulli sequence.
    fn tcspc_frame(&mut self, rates: &Rates, out: &mut [u16], empty: u16, offset: u16) {
        let encode = |c: u16| if c == NO_PHOTON { empty } else { c + offset };
        let n = out.len();
        let p_max = rates.p_max;
        if p_max <= 0.0 {
            return;
        }
        if p_max > 0.5 {
            // Dense frames: geometric gaps would be short; one draw per pixel is cheaper.
            for i in 0..n {
                if self.rng.gen::<f64>() < rates.p_frame[i] {
                    out[i] = encode(self.tcspc_code(rates, i));
                }
            }
            return;
        }
        // Failures before the next candidate: floor(E / -ln(1 - p_max)) with E ~ Exp(1) (the
        // geometric law, as -ln U is Exp(1); the ziggurat draw is cheaper than a logarithm).
        let mut i = 0usize;
        loop {
            let e: f64 = Exp1.sample(&mut self.rng);
            let gap = e * rates.per_exp;
            if gap >= (n - i) as f64 {
                break;
            }
            // Truncation is the floor: the gap is >= 0.
            i += gap as usize;
            if self.rng.gen::<f64>() * p_max < rates.p_frame[i] {
                out[i] = encode(self.tcspc_code(rates, i));
            }
            i += 1;
            if i >= n {
                break;
            }
        }
    }

    /// The TDC code of pixel `i` in a frame known to record a photon there ([`NO_PHOTON`] if
    /// the photon falls outside the TDC range).
    fn tcspc_code(&mut self, rates: &Rates, i: usize) -> u16 {
        let period_ps = 1e12 / self.config.rep_rate_hz;
        let mu = rates.mu[i];
        let per_pulse = mu + self.dark_per_pulse();
        // Detections in that pulse: Poisson conditioned on >= 1, by inversion
        // (rejection would need ~1 / per_pulse draws at low rates).
        let k = {
            let u = self.rng.gen::<f64>();
            let mut k = 1u64;
            let mut p = rates.p_one[i];
            let mut cum = p;
            while u > cum && k < 10_000 {
                k += 1;
                p *= per_pulse / k as f64;
                cum += p;
            }
            k
        };
        let mut t_min = f64::INFINITY;
        for _ in 0..k {
            let t = if self.rng.gen::<f64>() * per_pulse < mu {
                self.signal_time(i)
            } else {
                self.rng.gen::<f64>() * period_ps
            };
            t_min = t_min.min(t);
        }
        let t = t_min + rates.jitter.map_or(0.0, |j| j.sample(&mut self.rng));
        let t = if (0.0..period_ps).contains(&t) {
            t
        } else {
            t.rem_euclid(period_ps)
        };
        // Truncation is the floor: t >= 0.
        let b = (t / self.config.bin_width_ps) as usize;
        if b < self.config.bins {
            // Reverse start-stop (PF32): the TDC runs from the photon to the next pulse.
            (self.config.bins - 1 - b) as u16
        } else {
            NO_PHOTON
        }
    }

    fn signal_time(&mut self, i: usize) -> f64 {
        let table = &self.time_bins[i * self.bins..(i + 1) * self.bins];
        // One 64-bit draw: the high half picks the column (multiply-shift), the low 16 bits
        // choose between its own bin and its alias; a second draw places the time in the bin.
        let r: u64 = self.rng.gen();
        let col = (((r >> 32) * self.bins as u64) >> 32) as usize;
        let e = table[col];
        let b = if (r & 0xFFFF) < u64::from(e.keep) {
            col
        } else {
            e.alias as usize
        };
        (b as f64 + self.rng.gen::<f64>()) * self.cube_bin_ps
    }

    /// The TDC code's arrival time, ps after the pulse (the centre of its bin).
    pub fn code_to_time_ps(&self, code: u16) -> f64 {
        (self.config.bins as f64 - 1.0 - code as f64 + 0.5) * self.config.bin_width_ps
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 4 x 4 camera seeing a Gaussian pulse at 2 ns (sigma 200 ps) in every pixel, with
    /// per-launch expectation 1e-3 per pixel.
    fn camera(dark_hz: f64) -> SimSpad {
        let mut cube = Array3::zeros((4, 4, 100));
        for r in 0..4 {
            for c in 0..4 {
                for b in 0..100 {
                    let t = (b as f64 + 0.5) * 50.0;
                    cube[[r, c, b]] = (-0.5 * ((t - 2000.0) / 200.0f64).powi(2)).exp();
                }
                let s: f64 = (0..100).map(|b| cube[[r, c, b]]).sum();
                for b in 0..100 {
                    cube[[r, c, b]] *= 1e-3 / s;
                }
            }
        }
        let config = SpadConfig {
            bin_width_ps: 55.0,
            bins: 1024,
            pulses_per_frame: 1000,
            rep_rate_hz: 20e6,
            dark_count_rate_hz: dark_hz,
            jitter_fwhm_ps: 150.0,
            dead_time_ns: 50.0,
            detected_per_pulse_per_mw: 1.0,
            wavelength_nm: 700.0,
        };
        SimSpad::new(config, &cube, 50.0, 7).unwrap()
    }

    const AOTF: Aotf = Aotf {
        wavelength_nm: 700.0,
        peak: 0.8,
        fwhm_nm: 4.0,
    };

    fn fill_and_mean_time(cam: &mut SimSpad, laser: &Laser, frames: usize) -> (f64, f64) {
        let (mut hits, mut t, mut n) = (0usize, 0.0, 0usize);
        for _ in 0..frames {
            let f = cam.frame(Mode::Tcspc, laser, &AOTF);
            for &code in &f.data {
                n += 1;
                if code != NO_PHOTON {
                    hits += 1;
                    t += cam.code_to_time_ps(code);
                }
            }
        }
        (hits as f64 / n as f64, t / hits.max(1) as f64)
    }

    #[test]
    fn alias_tables_give_each_bin_its_weight() {
        // P(bin b) = (keep[b] + sum over columns j aliased to b of (1 - keep[j])) / n, exactly;
        // it must equal w_b / sum(w) to f32 rounding (the keep values are stored as f32).
        let cases: Vec<Vec<f64>> = vec![
            vec![1.0, 2.0, 3.0, 4.0],
            vec![0.0, 0.0, 5.0, 0.0, 1e-9],
            (0..400)
                .map(|b| (-0.5 * ((b as f64 - 120.0) / 15.0).powi(2)).exp())
                .collect(),
            vec![7.0],
        ];
        for w in cases {
            let table = alias_table(&w);
            let n = w.len() as f64;
            let total: f64 = w.iter().sum();
            let (mut p, mut givers) = (vec![0.0; w.len()], vec![1.0; w.len()]);
            for (j, e) in table.iter().enumerate() {
                let keep = f64::from(e.keep) / 65536.0;
                p[j] += keep / n;
                p[e.alias as usize] += (1.0 - keep) / n;
                givers[e.alias as usize] += 1.0;
            }
            for (b, (&pb, &wb)) in p.iter().zip(&w).enumerate() {
                // Each column that can give bin b rounds its split by at most 2^-17.
                let bound = givers[b] * 0.5 / 65536.0 / n + 1e-12;
                assert!(
                    (pb - wb / total).abs() <= bound,
                    "bin {b}: {pb} vs {}",
                    wb / total
                );
            }
        }
    }

    #[test]
    fn thinned_candidates_give_each_pixel_its_own_fill() {
        // Pixel 0 gets 25x the light of the others: the candidate process runs at pixel 0's
        // probability and the others are kept with 1/25 of the candidates, so a wrong
        // acceptance ratio (or a correlation between neighbours from the geometric gaps)
        // would show as a fill off its expectation 1 - exp(-pulses x mu) per pixel.
        let mut cam = camera(0.0);
        cam.share[0] *= 25.0;
        // 0.02 mW: pixel 0 fills 1 - e^-0.4 = 0.33 of the frames (below the dense-path
        // threshold 0.5, so the candidates are thinned), the others 0.016.
        let laser = Laser {
            emission: true,
            power_mw: 0.02,
        };
        assert!(cam.expected_fill(0, &laser, &AOTF) < 0.5);
        let frames = 40_000;
        let (mut hits, mut pairs) = (vec![0usize; 16], 0usize);
        for _ in 0..frames {
            let f = cam.frame(Mode::Tcspc, &laser, &AOTF);
            for (h, &c) in hits.iter_mut().zip(&f.data) {
                *h += usize::from(c != NO_PHOTON);
            }
            pairs += usize::from(f.data[1] != NO_PHOTON && f.data[2] != NO_PHOTON);
        }
        for (i, &h) in hits.iter().enumerate() {
            let want = cam.expected_fill(i, &laser, &AOTF);
            let got = h as f64 / frames as f64;
            let se = (want * (1.0 - want) / frames as f64).sqrt();
            // 16 pixels at 4 sigma: family-wise false alarm ~1e-3.
            assert!(
                (got - want).abs() < 4.0 * se,
                "pixel {i}: fill {got} vs {want}"
            );
        }
        // Neighbours are independent: P(both) = p1 p2 within 4 sigma.
        let (p1, p2) = (
            cam.expected_fill(1, &laser, &AOTF),
            cam.expected_fill(2, &laser, &AOTF),
        );
        let both = pairs as f64 / frames as f64;
        let se = (p1 * p2 * (1.0 - p1 * p2) / frames as f64).sqrt();
        assert!(
            (both - p1 * p2).abs() < 4.0 * se,
            "P(both) {both} vs {}",
            p1 * p2
        );
    }

    #[test]
    fn counts_follow_the_laser_power_and_pile_up_at_high_rates() {
        let mut cam = camera(0.0);
        // 0.5 mW x 0.8 x 1e-3 x 1000 pulses = 0.4 detections per frame: fill 1 - e^-0.4 = 0.33.
        let low = Laser {
            emission: true,
            power_mw: 0.5,
        };
        let want = cam.expected_fill(0, &low, &AOTF);
        assert!((want - (1.0 - (-0.4f64).exp())).abs() < 1e-12);
        let (fill, t_low) = fill_and_mean_time(&mut cam, &low, 2000);
        let se = (want * (1.0 - want) / 32000.0).sqrt();
        assert!((fill - want).abs() < 4.0 * se, "fill {fill} vs {want}");
        // At low rate the recorded times are the pulse's: mean 2000 ps (+ half a 50 ps sample bin).
        assert!((t_low - 2000.0).abs() < 30.0, "mean time {t_low}");
        // 20 W: 16 detections per pulse, every frame fills and the earliest photon of the pulse
        // wins: the minimum of 16 normal samples lies about 1.77 sigma (350 ps) early (expected
        // order statistics of the normal distribution), so the mean moves early (pile-up).
        let high = Laser {
            emission: true,
            power_mw: 20_000.0,
        };
        let (fill, t_high) = fill_and_mean_time(&mut cam, &high, 200);
        assert!(fill > 0.999, "fill {fill}");
        assert!(
            t_high < t_low - 250.0,
            "pile-up should shift early: {t_high} vs {t_low}"
        );
    }

    #[test]
    fn emission_off_gives_only_dark_counts() {
        let mut cam = camera(2000.0);
        let off = Laser {
            emission: false,
            power_mw: 5.0,
        };
        // 2 kHz x 1000 pulses / 20 MHz = 0.1 dark counts per frame: fill 1 - e^-0.1.
        let want = 1.0 - (-0.1f64).exp();
        assert!((cam.expected_fill(3, &off, &AOTF) - want).abs() < 1e-12);
        let (fill, t) = fill_and_mean_time(&mut cam, &off, 3000);
        let se = (want * (1.0 - want) / 48000.0).sqrt();
        assert!((fill - want).abs() < 4.0 * se, "dark fill {fill} vs {want}");
        // Dark counts are uniform over the 50 ns period; codes cover 1024 x 55 ps = 56.3 ns, so
        // the recorded mean is 25 ns.
        assert!((t - 25_000.0).abs() < 1000.0, "dark mean time {t}");
    }

    #[test]
    fn frame_counter_reveals_dropped_frames_and_counting_mode_has_dead_time() {
        let mut cam = camera(0.0);
        let on = Laser {
            emission: true,
            power_mw: 0.5,
        };
        let a = cam.frame(Mode::Tcspc, &on, &AOTF).counter;
        let b = cam.frame(Mode::Tcspc, &on, &AOTF).counter;
        assert_eq!(b, a + 1);
        cam.drop_frames(2);
        let c = cam.frame(Mode::PhotonCounting, &on, &AOTF);
        assert_eq!(c.counter - b - 1, 2, "two frames missing");
        // Photon counting at 2000 mW: r = 1.6 x 20 MHz = 32 MHz, dead time 50 ns:
        // r / (1 + r tau) = 12.3 MHz x 50 us = 615 counts per pixel per frame.
        let hot = Laser {
            emission: true,
            power_mw: 2000.0,
        };
        let f = cam.frame(Mode::PhotonCounting, &hot, &AOTF);
        let mean = f.data.iter().map(|&k| k as f64).sum::<f64>() / f.data.len() as f64;
        let want = 32e6 / (1.0 + 32e6 * 50e-9) * 1000.0 / 20e6;
        assert!(
            (mean - want).abs() < 4.0 * (want / 16.0).sqrt(),
            "{mean} vs {want}"
        );
    }
}
