//! Time responses per lateral spatial frequency: `H(k, t) = [a *_t K(k, .) *_t irf](t)`
//! averaged into bins, with derivatives in mu_s' and mu_a.
//!
//! A kernel `K(x, y, t) = F(t) w_x(x; q) w_y(y; q)` is separable laterally into 1-D pixel
//! weights (the Gaussian integrated over each exit pixel, [`pixel_weight`]) whose discrete
//! spectra are real and even. Time convolutions run by real FFTs, zero-padded so nothing wraps.

use std::sync::Arc;

use realfft::num_complex::Complex64;
use realfft::{ComplexToReal, RealFftPlanner, RealToComplex};

use super::grid::{Grid, IrfTaps, Lateral};
use super::kernel::{pixel_weight, Grad3};

/// Real FFT plans and the IRF spectrum for one grid.
pub struct TimeFft {
    len: usize,
    r2c: Arc<dyn RealToComplex<f64>>,
    c2r: Arc<dyn ComplexToReal<f64>>,
    irf_spec: Vec<Complex64>,
    n_fine: usize,
    pre: usize,
    tsub: usize,
    nt: usize,
    dt: f64,
}

impl std::fmt::Debug for TimeFft {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TimeFft").field("len", &self.len).finish()
    }
}

fn fast_len(n: usize) -> usize {
    (n..)
        .find(|&m| {
            let mut m = m;
            for p in [2, 3, 5] {
                while m % p == 0 {
                    m /= p;
                }
            }
            m == 1
        })
        .unwrap_or(n)
}

/// One kernel sampled on the fine grid: the temporal factor F and the lateral width q, each with
/// derivatives.
#[derive(Clone, Debug)]
pub struct SampledKernel {
    /// Laterally integrated temporal factor per fine sample.
    pub f: Vec<Grad3>,
    /// q = 4 D c t per fine sample (absent for a laterally uniform response).
    pub q: Option<Vec<Grad3>>,
}

/// Per-frequency binned response on the full lateral frequency grid, layout `[t][ky][kx]`.
#[derive(Clone, Debug)]
pub struct Spectrum {
    /// Lateral domain rows.
    pub ly: usize,
    /// Lateral domain columns.
    pub lx: usize,
    /// Time bins.
    pub nt: usize,
    /// Value.
    pub h: Vec<f64>,
    /// Derivative in mu_s'.
    pub d_musp: Vec<f64>,
    /// Derivative in mu_a.
    pub d_mua: Vec<f64>,
}

impl Spectrum {
    /// The slice for bin `t` of the chosen component.
    pub fn bin(&self, which: Component, t: usize) -> &[f64] {
        let n = self.ly * self.lx;
        let v = match which {
            Component::Value => &self.h,
            Component::DMuSp => &self.d_musp,
            Component::DMuA => &self.d_mua,
        };
        &v[t * n..(t + 1) * n]
    }
}

/// Which part of a response an operator applies.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Component {
    /// The response itself.
    Value,
    /// Its derivative in mu_s'.
    DMuSp,
    /// Its derivative in mu_a.
    DMuA,
}

impl TimeFft {
    /// Plans for `grid`.
    pub fn new(grid: &Grid) -> Self {
        let n_fine = grid.n_fine();
        let IrfTaps { half, taps } = grid.irf_taps();
        let len = fast_len(2 * n_fine + 2 * half + 1);
        let mut planner = RealFftPlanner::<f64>::new();
        let r2c = planner.plan_fft_forward(len);
        let c2r = planner.plan_fft_inverse(len);
        let mut buf = vec![0.0; len];
        for (i, v) in taps.iter().enumerate() {
            // lag i - half, stored circularly
            let lag = i as isize - half as isize;
            buf[lag.rem_euclid(len as isize) as usize] = *v;
        }
        let mut irf_spec = r2c.make_output_vec();
        r2c.process(&mut buf, &mut irf_spec)
            .expect("planned length");
        let (pre, _) = grid.padding_samples();
        TimeFft {
            len,
            r2c,
            c2r,
            irf_spec,
            n_fine,
            pre,
            tsub: grid.tsub,
            nt: grid.nt,
            dt: grid.fine_step(),
        }
    }

    /// Length of the time FFTs.
    pub fn fft_len(&self) -> usize {
        self.len
    }

    fn spectrum_of(&self, x: &[f64], scratch: &mut Vec<f64>) -> Vec<Complex64> {
        scratch.clear();
        scratch.extend_from_slice(x);
        scratch.resize(self.len, 0.0);
        let mut out = self.r2c.make_output_vec();
        self.r2c.process(scratch, &mut out).expect("planned length");
        out
    }

    /// Inverse transform and average into bins.
    fn binned(&self, spec: &mut [Complex64], scratch: &mut Vec<f64>, out: &mut [f64]) {
        scratch.resize(self.len, 0.0);
        // the imaginary parts of DC and Nyquist must be zero for a real signal
        spec[0].im = 0.0;
        if let Some(last) = spec.last_mut() {
            last.im = 0.0;
        }
        self.c2r.process(spec, scratch).expect("planned length");
        let norm = 1.0 / (self.len as f64 * self.tsub as f64);
        for (b, o) in out.iter_mut().enumerate().take(self.nt) {
            let s = self.pre + b * self.tsub;
            *o = scratch[s..s + self.tsub].iter().sum::<f64>() * norm;
        }
    }

    /// Source spectra (value, d mu_s', d mu_a) including the IRF and the dt of the convolution.
    fn source_spectra(&self, source: Option<&[Grad3]>) -> [Vec<Complex64>; 3] {
        let mut scratch = Vec::new();
        match source {
            None => [
                self.irf_spec.clone(),
                vec![Complex64::new(0.0, 0.0); self.irf_spec.len()],
                vec![Complex64::new(0.0, 0.0); self.irf_spec.len()],
            ],
            Some(a) => {
                let parts: [Vec<f64>; 3] = [
                    a.iter().map(|g| g.v * self.dt).collect(),
                    a.iter().map(|g| g.d_musp * self.dt).collect(),
                    a.iter().map(|g| g.d_mua * self.dt).collect(),
                ];
                parts.map(|p| {
                    let mut s = self.spectrum_of(&p, &mut scratch);
                    s.iter_mut().zip(&self.irf_spec).for_each(|(x, r)| *x *= r);
                    s
                })
            }
        }
    }

    /// Binned response `kernel * irf` of one real series sampled at absolute times (the value
    /// of [`TimeFft::temporal`] without a source, one transform each way), written into `out`
    /// (`nt` bins); `scratch` is kept by the caller.
    pub fn temporal_value(&self, kernel: &[f64], scratch: &mut Vec<f64>, out: &mut [f64]) {
        let mut s = self.spectrum_of(kernel, scratch);
        s.iter_mut().zip(&self.irf_spec).for_each(|(x, r)| *x *= r);
        self.binned(&mut s, scratch, out);
    }

    /// Binned response of a laterally integrated chain `[source *] kernel * irf`.
    ///
    /// With a source, `kernel` is sampled at lags `j dt` and `source` at absolute times; without
    /// one, `kernel` is sampled at absolute times.
    pub fn temporal(&self, source: Option<&[Grad3]>, kernel: &[Grad3]) -> Vec<Grad3> {
        let src = self.source_spectra(source);
        let mut scratch = Vec::new();
        let k: [Vec<f64>; 3] = [
            kernel.iter().map(|g| g.v).collect(),
            kernel.iter().map(|g| g.d_musp).collect(),
            kernel.iter().map(|g| g.d_mua).collect(),
        ];
        let ks = k.map(|x| self.spectrum_of(&x, &mut scratch));
        let mut out = [vec![0.0; self.nt], vec![0.0; self.nt], vec![0.0; self.nt]];
        let combos: [Vec<Complex64>; 3] = [
            ks[0].iter().zip(&src[0]).map(|(a, b)| a * b).collect(),
            (0..ks[0].len())
                .map(|i| ks[1][i] * src[0][i] + ks[0][i] * src[1][i])
                .collect(),
            (0..ks[0].len())
                .map(|i| ks[2][i] * src[0][i] + ks[0][i] * src[2][i])
                .collect(),
        ];
        for (mut c, o) in combos.into_iter().zip(out.iter_mut()) {
            self.binned(&mut c, &mut scratch, o);
        }
        (0..self.nt)
            .map(|b| Grad3 {
                v: out[0][b],
                d_musp: out[1][b],
                d_mua: out[2][b],
            })
            .collect()
    }

    /// Full lateral spectrum of `[source *] kernel * irf` for a laterally Gaussian kernel.
    /// Derivatives are computed only for the parameters in `need` (zeros otherwise). The
    /// frequency columns are shared between the available cores.
    ///
    /// # Panics
    /// If `kernel.q` is `None`.
    pub fn lateral(
        &self,
        grid: &Grid,
        source: Option<&[Grad3]>,
        kernel: &SampledKernel,
        need: Need,
    ) -> Spectrum {
        let q = kernel.q.as_ref().expect("lateral kernel needs q");
        let (ly, lx) = grid.lateral_size();
        let wx = axis_spectra(grid.lateral, grid.nx, lx, grid.pitch_mm, q);
        let wy = axis_spectra(grid.lateral, grid.ny, ly, grid.pitch_mm, q);
        let src = self.source_spectra(source);
        let (kx_n, ky_n) = (lx / 2 + 1, ly / 2 + 1);
        let columns: Vec<(usize, usize)> = (0..ky_n)
            .flat_map(|ky| (0..kx_n).map(move |kx| (ky, kx)))
            .collect();
        let threads = std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
            .clamp(1, 8);
        let chunk = columns.len().div_ceil(threads);
        let work = |cols: &[(usize, usize)]| -> Vec<[Vec<f64>; 3]> {
            let nf = self.n_fine;
            let mut scratch = Vec::new();
            let mut col = [vec![0.0; nf], vec![0.0; nf], vec![0.0; nf]];
            cols.iter()
                .map(|&(ky, kx)| {
                    for j in 0..nf {
                        let (ax, dax) = wx[j * kx_n + kx];
                        let (ay, day) = wy[j * ky_n + ky];
                        let f = kernel.f[j];
                        let w = ax * ay;
                        let dw_dq = dax * ay + ax * day;
                        col[0][j] = f.v * w;
                        col[1][j] = f.d_musp * w + f.v * dw_dq * q[j].d_musp;
                        col[2][j] = f.d_mua * w + f.v * dw_dq * q[j].d_mua;
                    }
                    let s0 = self.spectrum_of(&col[0], &mut scratch);
                    let mut out = [vec![0.0; self.nt], vec![0.0; self.nt], vec![0.0; self.nt]];
                    let mut c0: Vec<Complex64> =
                        s0.iter().zip(&src[0]).map(|(a, b)| a * b).collect();
                    self.binned(&mut c0, &mut scratch, &mut out[0]);
                    for (p, wanted) in [(1usize, need.mu_s_prime), (2, need.mu_a)] {
                        if wanted {
                            let sp = self.spectrum_of(&col[p], &mut scratch);
                            let mut c: Vec<Complex64> = (0..s0.len())
                                .map(|i| sp[i] * src[0][i] + s0[i] * src[p][i])
                                .collect();
                            self.binned(&mut c, &mut scratch, &mut out[p]);
                        }
                    }
                    out
                })
                .collect()
        };
        let results: Vec<[Vec<f64>; 3]> = if threads == 1 {
            work(&columns)
        } else {
            std::thread::scope(|sc| {
                let handles: Vec<_> = columns
                    .chunks(chunk)
                    .map(|c| sc.spawn(move || work(c)))
                    .collect();
                handles
                    .into_iter()
                    .flat_map(|h| h.join().expect("transfer worker panicked"))
                    .collect()
            })
        };
        let n = ly * lx;
        let mut spec = Spectrum {
            ly,
            lx,
            nt: self.nt,
            h: vec![0.0; n * self.nt],
            d_musp: vec![0.0; n * self.nt],
            d_mua: vec![0.0; n * self.nt],
        };
        for (&(ky, kx), binned) in columns.iter().zip(&results) {
            let ys = [ky, (ly - ky) % ly];
            let xs = [kx, (lx - kx) % lx];
            for t in 0..self.nt {
                for &y in &ys {
                    for &x in &xs {
                        let i = t * n + y * lx + x;
                        spec.h[i] = binned[0][t];
                        spec.d_musp[i] = binned[1][t];
                        spec.d_mua[i] = binned[2][t];
                    }
                }
            }
        }
        spec
    }
}

/// Which derivatives a computation needs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Need {
    /// d/d mu_s'.
    pub mu_s_prime: bool,
    /// d/d mu_a.
    pub mu_a: bool,
}

impl Need {
    /// Both derivatives.
    pub const ALL: Need = Need {
        mu_s_prime: true,
        mu_a: true,
    };
    /// Values only.
    pub const VALUE: Need = Need {
        mu_s_prime: false,
        mu_a: false,
    };
    /// Value and d/d mu_s'.
    pub const MU_S: Need = Need {
        mu_s_prime: true,
        mu_a: false,
    };
}

/// Real, even spectra of the 1-D pixel weights along one axis, `[j][k]` for k in 0..=L/2, with
/// their derivatives in q.
///
/// Periodic mode uses, for wide kernels (q >= p^2 / 2), the Poisson-summed closed form
/// `W(k) = sum_m sinc(pi (k + mL)/L) exp(-pi^2 (k + mL)^2 q / (L p)^2)` (the continuous Fourier
/// transform of a pixel box times the Gaussian, aliased onto the DFT grid), and for narrow ones
/// the direct sum of pixel-integrated weights over the few lags they reach; both are exact to
/// rounding and a test checks them against the brute-force sum over periodic images.
pub(crate) fn axis_spectra(
    mode: Lateral,
    n: usize,
    l: usize,
    pitch: f64,
    q: &[Grad3],
) -> Vec<(f64, f64)> {
    let kn = l / 2 + 1;
    let mut out = vec![(0.0, 0.0); q.len() * kn];
    for (j, qj) in q.iter().enumerate() {
        if qj.v <= 0.0 {
            continue; // no light yet: K = 0 there, its weights do not matter
        }
        let row = &mut out[j * kn..(j + 1) * kn];
        axis_spectrum(mode, n, l, pitch, qj.v, row);
    }
    out
}

/// One sample of [`axis_spectra`].
pub(crate) fn axis_spectrum(
    mode: Lateral,
    n: usize,
    l: usize,
    pitch: f64,
    q: f64,
    row: &mut [(f64, f64)],
) {
    let pi = std::f64::consts::PI;
    let reach = ((40.0 * q).sqrt() / pitch).ceil() as usize + 2;
    match mode {
        Lateral::Periodic if q >= 0.5 * pitch * pitch => {
            let m_max = (0.5 + (36.8 * pitch * pitch / (pi * pi * q)).sqrt()).ceil() as i64;
            let c = pi * pi * q / (l as f64 * pitch).powi(2);
            for (k, r) in row.iter_mut().enumerate() {
                let mut acc = (0.0, 0.0);
                for m in -m_max..=m_max {
                    let kk = k as f64 + (m * l as i64) as f64;
                    let x = pi * kk / l as f64;
                    let sinc = if x == 0.0 { 1.0 } else { x.sin() / x };
                    let e = sinc * (-c * kk * kk).exp();
                    acc.0 += e;
                    acc.1 -= c * kk * kk / q * e;
                }
                *r = acc;
            }
        }
        Lateral::Periodic if 2 * reach < l => direct_spectrum(reach, l, pitch, q, row),
        Lateral::Periodic => periodic_images_spectrum(l, pitch, q, row),
        Lateral::ZeroPadded => direct_spectrum(reach.min(n - 1), l, pitch, q, row),
    }
}

/// Spectrum of the pixel weights at lags |lag| <= `reach` (zero beyond), by symmetry and shared
/// pixel edges.
fn direct_spectrum(reach: usize, l: usize, pitch: f64, q: f64, row: &mut [(f64, f64)]) {
    let w: Vec<(f64, f64)> = (0..=reach)
        .map(|lag| {
            let p = pixel_weight(lag as f64, pitch, q);
            (p.weight, p.d_dq)
        })
        .collect();
    let cos = cos_table(l);
    for (k, r) in row.iter_mut().enumerate() {
        let mut acc = w[0];
        for (lag, wl) in w.iter().enumerate().skip(1) {
            let c = 2.0 * cos[(k * lag) % l];
            acc.0 += c * wl.0;
            acc.1 += c * wl.1;
        }
        *r = acc;
    }
}

/// `cos(2 pi m / l)` for `m` in `0..l`: the DFT's phases, which only depend on `k lag mod l`.
fn cos_table(l: usize) -> Vec<f64> {
    (0..l)
        .map(|m| (2.0 * std::f64::consts::PI * m as f64 / l as f64).cos())
        .collect()
}

/// Brute force: pixel weights summed over periodic images, then the DFT (reference and
/// fallback for tiny grids).
pub(crate) fn periodic_images_spectrum(l: usize, pitch: f64, q: f64, row: &mut [(f64, f64)]) {
    let reach = ((q * 40.0).sqrt() / (pitch * l as f64)).ceil() as i64 + 1;
    let w: Vec<(f64, f64)> = (0..l)
        .map(|x| {
            let lag = if x <= l / 2 {
                x as f64
            } else {
                x as f64 - l as f64
            };
            let mut acc = (0.0, 0.0);
            for p in -reach..=reach {
                let w = pixel_weight(lag + (p * l as i64) as f64, pitch, q);
                acc.0 += w.weight;
                acc.1 += w.d_dq;
            }
            acc
        })
        .collect();
    let cos = cos_table(l);
    for (k, r) in row.iter_mut().enumerate() {
        let mut acc = (0.0, 0.0);
        for (x, wx) in w.iter().enumerate() {
            let c = cos[(k * x) % l];
            acc.0 += c * wx.0;
            acc.1 += c * wx.1;
        }
        *r = acc;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_lateral_spectra_equal_the_sum_over_periodic_images() {
        let (l, p) = (32, 1.5);
        for q in [0.3, 1.0, 1.2, 5.0, 40.0, 900.0] {
            let mut fast = vec![(0.0, 0.0); l / 2 + 1];
            let mut slow = fast.clone();
            axis_spectrum(Lateral::Periodic, l, l, p, q, &mut fast);
            periodic_images_spectrum(l, p, q, &mut slow);
            for (a, b) in fast.iter().zip(&slow) {
                assert!((a.0 - b.0).abs() < 1e-12, "q={q}: {} vs {}", a.0, b.0);
                assert!(
                    (a.1 - b.1).abs() < 1e-12 * (1.0 + b.1.abs()),
                    "q={q}: d {} vs {}",
                    a.1,
                    b.1
                );
            }
        }
    }
}
