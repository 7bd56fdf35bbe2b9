//! The thesis transfer for non-uniform illumination (a Gaussian spot or an image on the entry
//! face): `m = [(I * K1) . T] * K2 * irf` with the arrival pattern at the mask plane
//! `a(x', t') = (I * K1)(x', t')` no longer uniform, so the operator is no longer a lateral
//! convolution per bin. It is applied exactly, by a 2-D FFT of `a(., t') . T` per fine time
//! sample, a time convolution per lateral frequency (FFT along t) and an inverse 2-D FFT per
//! bin, with analytic derivatives by the product rule. The full-slab model multiplies each bin
//! by the same envelope ratio as for a plane wave (full-slab exit flux over the thesis chain).
//! Costs about ten times a plane-wave application; the mask solve uses conjugate gradients.

use std::sync::Arc;

use rustfft::num_complex::Complex64;
use rustfft::{Fft, FftPlanner};

use super::fft2::Fft2;
use super::grid::{Grid, IrfTaps, Lateral};
use super::kernel::{Grad3, SlabGreen, SourceDepth};
use super::optics::Optics;
use super::transfer::{axis_spectra, Component, Need, TimeFft};

/// Light on the entry face.
#[derive(Clone, Debug, PartialEq)]
#[non_exhaustive]
pub enum Illumination {
    /// A plane wave.
    Uniform,
    /// A Gaussian spot of standard deviation `sigma_mm` centred at `center_mm` = [x, y]
    /// (x along columns, y along rows, from the corner of pixel (0, 0)).
    Gaussian {
        /// Standard deviation, mm.
        sigma_mm: f64,
        /// Centre [x, y], mm.
        center_mm: [f64; 2],
    },
    /// A measured pattern on the field of view (rows x columns, row-major); dark outside.
    Image(Vec<f64>),
}

impl Illumination {
    /// The pattern on the lateral domain, normalised to a maximum of 1.
    pub fn on_domain(&self, grid: &Grid) -> Vec<f64> {
        let (ly, lx) = grid.lateral_size();
        let p = grid.pitch_mm;
        let mut v = vec![0.0; ly * lx];
        match self {
            Illumination::Uniform => v.iter_mut().for_each(|x| *x = 1.0),
            Illumination::Gaussian {
                sigma_mm,
                center_mm,
            } => {
                for y in 0..ly {
                    for x in 0..lx {
                        // periodic domain: nearest image of the centre
                        let (mut dx, mut dy) = (
                            (x as f64 + 0.5) * p - center_mm[0],
                            (y as f64 + 0.5) * p - center_mm[1],
                        );
                        if grid.lateral == Lateral::Periodic {
                            let (wx, wy) = (lx as f64 * p, ly as f64 * p);
                            dx -= (dx / wx).round() * wx;
                            dy -= (dy / wy).round() * wy;
                        }
                        v[y * lx + x] = (-(dx * dx + dy * dy) / (2.0 * sigma_mm * sigma_mm)).exp();
                    }
                }
            }
            Illumination::Image(img) => {
                for y in 0..grid.ny {
                    for x in 0..grid.nx {
                        v[y * lx + x] = img.get(y * grid.nx + x).copied().unwrap_or(0.0).max(0.0);
                    }
                }
            }
        }
        let m = v.iter().cloned().fold(0.0, f64::max);
        if m > 0.0 {
            v.iter_mut().for_each(|x| *x /= m);
        }
        v
    }
}

/// Evaluated pieces of the illuminated operator at one (mu_a, mu_s').
#[derive(Clone)]
pub struct IllumPieces {
    ly: usize,
    lx: usize,
    /// Arrival patterns a(x', t_j) on the domain, `[j][y][x]`: value, d mu_s', d mu_a.
    a: [Vec<f64>; 3],
    /// Time spectra of K2 (with the IRF and dt) per unique lateral column, `[col][omega]`.
    k2: [Vec<Complex64>; 3],
    /// Per-bin envelope (full-slab model), with derivatives.
    envelope: Option<Vec<Grad3>>,
    /// ||L^T L|| of the plane-wave operator, sum_t H(0, t)^2: a bound for patterns <= 1.
    pub norm_bound: f64,
    fft_t: Arc<dyn Fft<f64>>,
    ifft_t: Arc<dyn Fft<f64>>,
    lt: usize,
    n_fine: usize,
    pre: usize,
    tsub: usize,
    nt: usize,
}

impl std::fmt::Debug for IllumPieces {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "IllumPieces({}x{}, {} fine samples)",
            self.ly, self.lx, self.n_fine
        )
    }
}

fn component_index(c: Component) -> usize {
    match c {
        Component::Value => 0,
        Component::DMuSp => 1,
        Component::DMuA => 2,
    }
}

/// Builds the illuminated thesis operator (with the full-slab envelope if `envelope_full`).
pub fn build(
    grid: &Grid,
    time: &TimeFft,
    fft2: &Fft2,
    o: Optics,
    d1: f64,
    d2: f64,
    illum: &Illumination,
    envelope_full: bool,
    need: Need,
) -> IllumPieces {
    let (ly, lx) = grid.lateral_size();
    let n = ly * lx;
    let nf = grid.n_fine();
    let dt = grid.fine_step();
    let t_end = grid.fine_time(nf - 1) + dt;
    let k1 = SlabGreen::new(o, d1, SourceDepth::Z0, t_end);
    let k2 = SlabGreen::new(o, d2, SourceDepth::Z0, t_end);
    let abs_t: Vec<f64> = (0..nf).map(|j| grid.fine_time(j)).collect();
    let lag_t: Vec<f64> = (0..nf).map(|j| j as f64 * dt).collect();
    let f1: Vec<Grad3> = abs_t.iter().map(|&t| k1.exit_flux(t)).collect();
    let q1: Vec<Grad3> = abs_t.iter().map(|&t| k1.q(t)).collect();
    let f2: Vec<Grad3> = lag_t.iter().map(|&t| k2.exit_flux(t)).collect();
    let q2: Vec<Grad3> = lag_t.iter().map(|&t| k2.q(t)).collect();
    let (kxn, kyn) = (lx / 2 + 1, ly / 2 + 1);
    let fold = |k: usize, l: usize| if k <= l / 2 { k } else { l - k };
    let want = [true, need.mu_s_prime, need.mu_a];
    let mut tmp = Vec::new();

    // 1. Arrival patterns a_j = I * K1(t_j), through the lateral Fourier domain.
    let mut ih: Vec<Complex64> = illum
        .on_domain(grid)
        .iter()
        .map(|&v| Complex64::new(v, 0.0))
        .collect();
    fft2.forward(&mut ih, &mut tmp);
    let w1x = axis_spectra(grid.lateral, grid.nx, lx, grid.pitch_mm, &q1);
    let w1y = axis_spectra(grid.lateral, grid.ny, ly, grid.pitch_mm, &q1);
    let mut a = [vec![0.0; nf * n], Vec::new(), Vec::new()];
    for (c, &w) in want.iter().enumerate().skip(1) {
        if w {
            a[c] = vec![0.0; nf * n];
        }
    }
    let mut buf = vec![Complex64::new(0.0, 0.0); n];
    for j in 0..nf {
        for (c, &w) in want.iter().enumerate() {
            if !w {
                continue;
            }
            for y in 0..ly {
                let (ay, day) = w1y[j * kyn + fold(y, ly)];
                for x in 0..lx {
                    let (ax, dax) = w1x[j * kxn + fold(x, lx)];
                    let (wv, dwq) = (ax * ay, dax * ay + ax * day);
                    let k = match c {
                        0 => f1[j].v * wv,
                        1 => f1[j].d_musp * wv + f1[j].v * dwq * q1[j].d_musp,
                        _ => f1[j].d_mua * wv + f1[j].v * dwq * q1[j].d_mua,
                    };
                    buf[y * lx + x] = ih[y * lx + x] * k;
                }
            }
            fft2.inverse(&mut buf, &mut tmp);
            for (dst, src) in a[c][j * n..(j + 1) * n].iter_mut().zip(&buf) {
                *dst = src.re;
            }
        }
    }

    // 2. Time spectra of K2 per unique lateral column, times the IRF spectrum and dt.
    let lt = time.fft_len();
    let mut planner = FftPlanner::new();
    let fft_t = planner.plan_fft_forward(lt);
    let ifft_t = planner.plan_fft_inverse(lt);
    let IrfTaps { half, taps } = grid.irf_taps();
    let mut irf = vec![Complex64::new(0.0, 0.0); lt];
    for (i, v) in taps.iter().enumerate() {
        let lag = i as isize - half as isize;
        irf[lag.rem_euclid(lt as isize) as usize] = Complex64::new(*v * dt, 0.0);
    }
    fft_t.process(&mut irf);
    let w2x = axis_spectra(grid.lateral, grid.nx, lx, grid.pitch_mm, &q2);
    let w2y = axis_spectra(grid.lateral, grid.ny, ly, grid.pitch_mm, &q2);
    let mut k2s = [Vec::new(), Vec::new(), Vec::new()];
    for (c, &w) in want.iter().enumerate() {
        if w {
            k2s[c] = vec![Complex64::new(0.0, 0.0); kxn * kyn * lt];
        }
    }
    let mut col = vec![Complex64::new(0.0, 0.0); lt];
    for ky in 0..kyn {
        for kx in 0..kxn {
            let ci = ky * kxn + kx;
            for (c, &w) in want.iter().enumerate() {
                if !w {
                    continue;
                }
                col.iter_mut().for_each(|v| *v = Complex64::new(0.0, 0.0));
                for j in 0..nf {
                    let (ax, dax) = w2x[j * kxn + kx];
                    let (ay, day) = w2y[j * kyn + ky];
                    let (wv, dwq) = (ax * ay, dax * ay + ax * day);
                    let v = match c {
                        0 => f2[j].v * wv,
                        1 => f2[j].d_musp * wv + f2[j].v * dwq * q2[j].d_musp,
                        _ => f2[j].d_mua * wv + f2[j].v * dwq * q2[j].d_mua,
                    };
                    col[j] = Complex64::new(v, 0.0);
                }
                fft_t.process(&mut col);
                for (dst, (s, r)) in k2s[c][ci * lt..(ci + 1) * lt]
                    .iter_mut()
                    .zip(col.iter().zip(&irf))
                {
                    *dst = s * r;
                }
            }
        }
    }

    // 3. The plane-wave thesis chain: the norm bound and, for the full slab, the envelope.
    let s = time.temporal(Some(&f1), &f2);
    let norm_bound = s.iter().map(|v| v.v * v.v).sum::<f64>();
    let envelope: Option<Vec<Grad3>> = envelope_full.then(|| {
        let full = SlabGreen::new(o, d1 + d2, SourceDepth::Z0, t_end);
        let fk: Vec<Grad3> = abs_t.iter().map(|&t| full.exit_flux(t)).collect();
        let m0 = time.temporal(None, &fk);
        let smax = s.iter().map(|v| v.v).fold(0.0, f64::max);
        m0.iter()
            .zip(&s)
            .map(|(m, s)| {
                if s.v.is_nan() || s.v <= 1e-30 * smax {
                    return Grad3::default();
                }
                Grad3 {
                    v: m.v / s.v,
                    d_musp: (m.d_musp * s.v - m.v * s.d_musp) / (s.v * s.v),
                    d_mua: (m.d_mua * s.v - m.v * s.d_mua) / (s.v * s.v),
                }
            })
            .collect()
    });
    let (pre, _) = grid.padding_samples();
    let norm_bound = match &envelope {
        // the enveloped chain r(t) S(t) is the full-slab flux M_s(t)
        Some(e) => s
            .iter()
            .zip(e.iter())
            .map(|(s, r): (&Grad3, &Grad3)| (s.v * r.v).powi(2))
            .sum(),
        None => norm_bound,
    };
    IllumPieces {
        ly,
        lx,
        a,
        k2: k2s,
        envelope,
        norm_bound,
        fft_t,
        ifft_t,
        lt,
        n_fine: nf,
        pre,
        tsub: grid.tsub,
        nt: grid.nt,
    }
}

impl IllumPieces {
    fn col_index(&self, y: usize, x: usize) -> usize {
        let fy = if y <= self.ly / 2 { y } else { self.ly - y };
        let fx = if x <= self.lx / 2 { x } else { self.lx - x };
        fy * (self.lx / 2 + 1) + fx
    }

    /// Thesis-chain output per bin on the domain for a sum of (arrival, kernel) pairs.
    fn chain(&self, fft2: &Fft2, pairs: &[(usize, usize)], z: &[f64]) -> Vec<Vec<Complex64>> {
        let n = self.ly * self.lx;
        let (lt, nf) = (self.lt, self.n_fine);
        let mut tmp = Vec::new();
        // per arrival component: X[k][omega]
        let mut spectra: Vec<Option<Vec<Complex64>>> = vec![None, None, None];
        for &(ai, _) in pairs {
            if spectra[ai].is_some() {
                continue;
            }
            let mut x = vec![Complex64::new(0.0, 0.0); n * lt];
            let mut buf = vec![Complex64::new(0.0, 0.0); n];
            for j in 0..nf {
                let aj = &self.a[ai][j * n..(j + 1) * n];
                for i in 0..n {
                    buf[i] = Complex64::new(aj[i] * z[i], 0.0);
                }
                fft2.forward(&mut buf, &mut tmp);
                for i in 0..n {
                    x[i * lt + j] = buf[i];
                }
            }
            for i in 0..n {
                self.fft_t.process(&mut x[i * lt..(i + 1) * lt]);
            }
            spectra[ai] = Some(x);
        }
        let mut out = vec![vec![Complex64::new(0.0, 0.0); n]; self.nt];
        let mut col = vec![Complex64::new(0.0, 0.0); lt];
        let norm = 1.0 / (lt as f64 * self.tsub as f64);
        for y in 0..self.ly {
            for x in 0..self.lx {
                let i = y * self.lx + x;
                let ci = self.col_index(y, x);
                col.iter_mut().for_each(|v| *v = Complex64::new(0.0, 0.0));
                for &(ai, ki) in pairs {
                    let xs = &spectra[ai].as_ref().expect("computed above")[i * lt..(i + 1) * lt];
                    let ks = &self.k2[ki][ci * lt..(ci + 1) * lt];
                    for w in 0..lt {
                        col[w] += xs[w] * ks[w];
                    }
                }
                self.ifft_t.process(&mut col);
                for (b, o) in out.iter_mut().enumerate() {
                    let s = self.pre + b * self.tsub;
                    o[i] = col[s..s + self.tsub].iter().sum::<Complex64>() * norm;
                }
            }
        }
        for o in out.iter_mut() {
            fft2.inverse(o, &mut tmp);
        }
        out
    }

    /// `L[z]` for one component on the field of view, `[t][y][x]` (overwrites `out`).
    pub fn apply(&self, fft2: &Fft2, grid: &Grid, which: Component, z: &[f64], out: &mut [f64]) {
        let c = component_index(which);
        let value = || self.chain(fft2, &[(0, 0)], z);
        let (m, m0) = match c {
            0 => (value(), None),
            _ => {
                let d = self.chain(fft2, &[(c, 0), (0, c)], z);
                let m0 = self.envelope.as_ref().map(|_| value());
                (d, m0)
            }
        };
        let npix = grid.pixels();
        for t in 0..self.nt {
            let (r, dr) = match &self.envelope {
                None => (1.0, 0.0),
                Some(e) => (e[t].v, [0.0, e[t].d_musp, e[t].d_mua][c]),
            };
            let o = &mut out[t * npix..(t + 1) * npix];
            for y in 0..grid.ny {
                for x in 0..grid.nx {
                    let i = y * self.lx + x;
                    let base = m0.as_ref().map_or(0.0, |m0| m0[t][i].re);
                    o[y * grid.nx + x] = r * m[t][i].re + dr * base;
                }
            }
        }
    }

    /// Adjoint of `T -> L[embed T]` (value component), on the field of view.
    pub fn adjoint(&self, fft2: &Fft2, grid: &Grid, b: &[f64]) -> Vec<f64> {
        let n = self.ly * self.lx;
        let (lt, nf) = (self.lt, self.n_fine);
        let npix = grid.pixels();
        let mut tmp = Vec::new();
        // adjoint of the inverse 2-D FFT per bin: (1/N) forward
        let mut bins = vec![vec![Complex64::new(0.0, 0.0); n]; self.nt];
        for (t, bt) in bins.iter_mut().enumerate() {
            let r = self.envelope.as_ref().map_or(1.0, |e| e[t].v);
            for y in 0..grid.ny {
                for x in 0..grid.nx {
                    bt[y * self.lx + x] = Complex64::new(r * b[t * npix + y * grid.nx + x], 0.0);
                }
            }
            fft2.forward(bt, &mut tmp);
            bt.iter_mut().for_each(|v| *v /= n as f64);
        }
        // per frequency: adjoint of bin averaging, then correlation with K2 * irf
        let norm = 1.0 / (lt as f64 * self.tsub as f64);
        let mut g = vec![Complex64::new(0.0, 0.0); n * nf];
        let mut col = vec![Complex64::new(0.0, 0.0); lt];
        for y in 0..self.ly {
            for x in 0..self.lx {
                let i = y * self.lx + x;
                let ci = self.col_index(y, x);
                col.iter_mut().for_each(|v| *v = Complex64::new(0.0, 0.0));
                for (bi, bt) in bins.iter().enumerate() {
                    let s = self.pre + bi * self.tsub;
                    for v in &mut col[s..s + self.tsub] {
                        *v = bt[i] * norm;
                    }
                }
                // adjoint of ifft (unnormalised) is fft; of multiply is multiply by conj
                self.fft_t.process(&mut col);
                let ks = &self.k2[0][ci * lt..(ci + 1) * lt];
                for w in 0..lt {
                    col[w] *= ks[w].conj();
                }
                // adjoint of the forward fft is the unnormalised inverse
                self.ifft_t.process(&mut col);
                for j in 0..nf {
                    g[j * n + i] = col[j];
                }
            }
        }
        // adjoint of the forward 2-D FFT per fine sample (N * inverse), times a_j, summed
        let mut acc = vec![0.0; n];
        let mut buf = vec![Complex64::new(0.0, 0.0); n];
        for j in 0..nf {
            buf.copy_from_slice(&g[j * n..(j + 1) * n]);
            fft2.inverse(&mut buf, &mut tmp);
            let aj = &self.a[0][j * n..(j + 1) * n];
            for k in 0..n {
                acc[k] += aj[k] * buf[k].re * n as f64;
            }
        }
        let mut out = vec![0.0; npix];
        for y in 0..grid.ny {
            for x in 0..grid.nx {
                out[y * grid.nx + x] = acc[y * self.lx + x];
            }
        }
        out
    }
}
