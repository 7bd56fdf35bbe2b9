//! The perforated sheet solved exactly: a thin sheet whose opaque parts absorb what reaches
//! either face, with the boundary condition of a black surface on each side.
//!
//! **Why two sides.** A black surface inside a diffusing medium is not a zero of the fluence on
//! the surface itself: diffusion theory puts the zero an extrapolation distance beyond it (2D in
//! the P1 approximation, for a surface that sends nothing back; Haskell et al., JOSA A 11, 2727
//! (1994)), and the fluence on either face of an opaque part is set by its own side. A sink on
//! the plane with zero fluence there (the first-order model's opaque limit, module `sheet`)
//! absorbs too much near the sheet and couples the two sides through the sheet's opaque parts;
//! on the project's masked-slab Monte Carlo it left mu_s' 4-13 % high with the true mask known.
//!
//! **The model.** Two half slabs, `[0, d1]` (the beam's side, L) and `[d1, s]` (the exit side,
//! U), each closed at the sheet plane by the partial-current (Robin) condition of a black
//! surface, `phi = 2D dphi/dn`. They exchange light through the holes by partial currents
//! (P1: `J = phi/4 -/+ (D/2) dphi/dz`): `a` is the current entering L downwards through the
//! plane, `b` the current entering U upwards. On an opaque part nothing enters (`a = b = 0`);
//! through a hole of transmission T each side receives T times what the other sends out,
//! `J_out = phi/2 - J_in`. With `G` each half slab's Green's function for a source on the plane
//! (Green's identity with the Robin condition gives `phi = phi_src + 2 G (*) J_in` on the plane),
//! per pixel and fine time
//!
//! `b = T (phi_beam/2 + G_L (*) a - a)`, `a = T (G_U (*) b - b)`,
//!
//! and the exit flux is `2 F_U (*) b`, `F_U` the flux through the exit face for a source on the
//! plane. For T = 1 these are continuity of the fluence and of its flux across the plane, so the
//! clear sheet is the full slab; T = 0 gives `a = b = 0`, dark exactly.
//!
//! **Green's functions.** Each half slab's 1-D kernel is the image series of the full slab's
//! kernel (zeros at the extrapolated outer face and 2D beyond the plane, the lateral Gaussian
//! unchanged), except that the reflection of the direct term at the plane is the exact one for
//! the Robin condition (Carslaw and Jaeger, Conduction of Heat in Solids, 2nd ed. (1959),
//! section 14.2): `g(x) - 2h int_0^inf exp(-h eta) g(x + eta) d eta` with `h = 1/(2D)`, `x` the
//! observer's and the source's summed distance from the plane, in closed form with erfc. The
//! extrapolated zero alone in that place leaves the clear sheet 4-5 % of the peak from the full
//! slab (the plane-to-plane kernel at short lags is where the two conditions differ); the exact
//! reflection brings it to 3.0, 1.5 and 0.8 % at 2, 4 and 8 samples per bin (halving with the
//! step: the time discretisation). The extrapolation distance is not a free parameter: only 2D
//! makes a half slab send back at zero lateral frequency exactly what enters it (an albedo of 1
//! without absorption); 2.13D (the transport value of a black surface) puts the clear sheet 80 %
//! above the full slab.
//!
//! **Discretisation.** As the first-order sheet's (module `sheet`): fine time samples, the
//! plane kernels' t^(-1/2) singularity integrated over each lag cell by 4-point Gauss-Legendre
//! in sqrt(t), the same pixel-integrated lateral weights; histories summed per lateral
//! frequency; at each step the zero-lag part couples the pixels, a dense system on the pixels
//! with T > 0 factored once per call and solved per step. What is left of the clear sheet's
//! discretisation error is divided out per bin by [`clear_ratio`] so that T = 1 is the full slab
//! to rounding.

use super::fft2::Fft2;
use super::grid::Grid;
use super::kernel::{Grad3, SlabGreen, SourceDepth, IMAGE_TOLERANCE};
use super::optics::Optics;
use super::sheet::{dot, lag_cell_nodes};
use super::transfer::{axis_spectra, Component, TimeFft};
use rustfft::num_complex::Complex64;

/// The laterally integrated 1-D kernel of a half slab `[0, len]` with its sheet-plane face at
/// `len` (`plane_at_len`) or at 0, and an extrapolated outer face `ze` beyond the other face.
struct HalfSlab {
    len: f64,
    ze: f64,
    plane_at_len: bool,
    /// Source depth in the half slab's coordinates.
    zs: f64,
    d: f64,
    c: f64,
    mu_a: f64,
    /// Image pairs `-m..=m`.
    m: i32,
}

impl HalfSlab {
    fn new(o: &Optics, len: f64, plane_at_len: bool, zs: f64, t_end: f64) -> Self {
        let d = o.diffusion();
        let period = 2.0 * (len + o.z_e() + 2.0 * d);
        let q_max = 4.0 * d * o.c * t_end.max(1.0);
        let reach = (len * len + q_max * (1.0 / IMAGE_TOLERANCE).ln()).sqrt();
        HalfSlab {
            len,
            ze: o.z_e(),
            plane_at_len,
            zs,
            d,
            c: o.c,
            mu_a: o.mu_a,
            m: (reach / period).ceil() as i32 + 1,
        }
    }

    /// Distance of depth `z` from the sheet plane.
    fn distance_from_plane(&self, z: f64) -> f64 {
        if self.plane_at_len {
            self.len - z
        } else {
            z
        }
    }

    /// The image sources (position, sign) of the extrapolated series with zeros at the outer
    /// face's `ze` and 2D beyond the plane, less the plane's first reflection of the direct
    /// term (which [`HalfSlab::robin_reflection`] replaces).
    fn images(&self) -> impl Iterator<Item = (f64, f64)> + '_ {
        let (za, zb) = if self.plane_at_len {
            (self.ze, 2.0 * self.d)
        } else {
            (2.0 * self.d, self.ze)
        };
        let p = 2.0 * (self.len + za + zb);
        // the reflection of the source about the plane's zero: z -> 2 (len + zb) - z is the
        // minus image m = 1, z -> -2 za - z the minus image m = 0
        let plane_image = if self.plane_at_len { 1 } else { 0 };
        (-self.m..=self.m).flat_map(move |m| {
            let mf = m as f64;
            let plus = (mf * p + self.zs, 1.0);
            let minus = (m != plane_image).then_some((mf * p - 2.0 * za - self.zs, -1.0));
            std::iter::once(plus).chain(minus)
        })
    }

    /// The exact reflection of the direct term at a Robin face (`dphi/dn = h phi`, h = 1/(2D))
    /// and its derivative in `x`, the observer's and the source's summed distance from the
    /// face, for `q = 4 D c t`, without the factor `c exp(-mu_a c t)`:
    /// `g(x) - 2h int_0^inf exp(-h eta) g(x + eta) d eta`, `g(x) = exp(-x^2/q) / sqrt(pi q)`,
    /// the integral `exp(h x + h^2 q/4) erfc(x/sqrt(q) + h sqrt(q)/2) / 2`.
    fn robin_reflection(&self, x: f64, q: f64) -> (f64, f64) {
        let h = 0.5 / self.d;
        let sq = q.sqrt();
        let e = (-x * x / q).exp();
        let g = e / (std::f64::consts::PI * q).sqrt();
        let v = x / sq + 0.5 * h * sq;
        let integral = if v < 25.0 {
            0.5 * (h * x + 0.25 * h * h * q).exp() * libm::erfc(v)
        } else {
            // exp(h x + h^2 q/4 - v^2) = exp(-x^2/q); erfc(v) exp(v^2) by its asymptotic series
            // (Abramowitz and Stegun, Handbook of Mathematical Functions, 7.1.23), three terms:
            // relative error below 15/(8 v^6) < 1e-8 at v >= 25
            let r = 1.0 / (v * v);
            0.5 * e * (1.0 - 0.5 * r + 0.75 * r * r) / (v * std::f64::consts::PI.sqrt())
        };
        let f = g - 2.0 * h * integral;
        // d/dx: g' - 2h (-g + h integral)
        let df = -2.0 * x / q * g + 2.0 * h * g - 2.0 * h * h * integral;
        (f, df)
    }

    /// Fluence rate at depth `z` (laterally integrated, per source photon).
    fn fluence(&self, z: f64, t: f64) -> f64 {
        if t <= 0.0 {
            return 0.0;
        }
        let q = 4.0 * self.d * self.c * t;
        let images: f64 = self
            .images()
            .map(|(p, sign)| sign * (-(z - p) * (z - p) / q).exp())
            .sum::<f64>()
            / (std::f64::consts::PI * q).sqrt();
        let x = self.distance_from_plane(z) + self.distance_from_plane(self.zs);
        let reflection = self.robin_reflection(x, q).0;
        self.c * (-self.mu_a * self.c * t).exp() * (images + reflection)
    }

    /// The flux `-D dphi/dz` through the face at `len` (laterally integrated), the exit face
    /// of the half slab whose plane is at 0.
    fn exit_flux(&self, t: f64) -> f64 {
        if t <= 0.0 {
            return 0.0;
        }
        let q = 4.0 * self.d * self.c * t;
        let z = self.len;
        let images: f64 = self
            .images()
            .map(|(p, sign)| sign * 2.0 * (z - p) / q * (-(z - p) * (z - p) / q).exp())
            .sum::<f64>()
            / (std::f64::consts::PI * q).sqrt();
        // x = z + zs grows with z when the plane is at 0
        let x = self.distance_from_plane(z) + self.distance_from_plane(self.zs);
        let dx_dz = if self.plane_at_len { -1.0 } else { 1.0 };
        let reflection = -self.robin_reflection(x, q).1 * dx_dz;
        self.d * self.c * (-self.mu_a * self.c * t).exp() * (images + reflection)
    }
}

/// The three half-slab kernels of the sheet at depth `d1` of a slab `d1 + d2`.
struct Kernels {
    /// The beam's fluence on the plane (L), at the fine times.
    beam: Vec<f64>,
    /// Cell integrals of L's and U's plane-to-plane kernels, four nodes per lag cell: node
    /// times' `q`, quadrature weight times kernel.
    node_q: Vec<Grad3>,
    node_l: Vec<f64>,
    node_u: Vec<f64>,
    /// U's exit flux for a source on the plane at the lags, times the step.
    lag_q: Vec<Grad3>,
    lag_f: Vec<f64>,
}

fn kernels(grid: &Grid, o: &Optics, d1: f64, d2: f64, t_end: f64) -> Kernels {
    let nf = grid.n_fine();
    let dt = grid.fine_step();
    let lower_beam = HalfSlab::new(o, d1, true, o.z0(), t_end);
    let lower = HalfSlab::new(o, d1, true, d1, t_end);
    let upper = HalfSlab::new(o, d2, false, 0.0, t_end);
    let q = |t: f64| Grad3::constant(4.0 * o.diffusion() * o.c * t);
    let (node_t, node_w) = lag_cell_nodes(nf, dt);
    let node_q = node_t.iter().map(|&t| q(t)).collect();
    let node_l = node_t
        .iter()
        .zip(&node_w)
        .map(|(&t, w)| w * lower.fluence(d1, t))
        .collect();
    let node_u = node_t
        .iter()
        .zip(&node_w)
        .map(|(&t, w)| w * upper.fluence(0.0, t))
        .collect();
    Kernels {
        beam: (0..nf)
            .map(|j| lower_beam.fluence(d1, grid.fine_time(j)))
            .collect(),
        node_q,
        node_l,
        node_u,
        lag_q: (0..nf).map(|j| q(j as f64 * dt)).collect(),
        lag_f: (0..nf)
            .map(|j| upper.exit_flux(j as f64 * dt) * dt)
            .collect(),
    }
}

/// The zero-lag system of one time step, `M x = rhs` with the currents of the pixels that pass
/// light interleaved (`x[2r]` = a, `x[2r + 1]` = b of the r-th such pixel in row-major order),
/// factored once per solve of the sheet by LU with partial pivoting: banded where the pixels'
/// coupling (the zero-lag kernels, truncated where they fall below 1e-13 of their centre) keeps
/// to a band (a zero-padded domain whose sheet is opaque beyond the field), dense otherwise.
/// The system is not diagonally dominant (at high lateral frequencies its two laws nearly
/// coincide), hence the pivoting.
struct StepSystem {
    n: usize,
    /// Lower bandwidth (`n - 1` when dense); the factor's upper bandwidth is twice it.
    kl: usize,
    /// Rows of `U`, each its columns `i - kl ..= i + 2 kl` (clipped to `0..n` by the loops).
    u: Vec<f64>,
    /// Multipliers of `L`, `kl` per row.
    l: Vec<f64>,
    piv: Vec<usize>,
}

impl StepSystem {
    fn width(&self) -> usize {
        3 * self.kl + 1
    }

    fn at(&mut self, i: usize, j: usize) -> &mut f64 {
        let w = self.width();
        &mut self.u[i * w + j + self.kl - i]
    }

    fn get(&self, i: usize, j: usize) -> f64 {
        self.u[i * self.width() + j + self.kl - i]
    }

    /// Builds and factors the system for the transmissions `tz` of the pixels `active`, with
    /// the zero-lag kernels `cl`, `cu` (real space, `ly x lx` periodic offsets).
    fn new(active: &[usize], tz: &[f64], cl: &[f64], cu: &[f64], (ly, lx): (usize, usize)) -> Self {
        let peak = cl.iter().chain(cu).fold(0.0f64, |m, v| m.max(v.abs()));
        let wrap = |d: usize, n: usize| d.min(n - d);
        let (mut ry, mut rx) = (0, 0);
        for (o, (a, b)) in cl.iter().zip(cu).enumerate() {
            if a.abs().max(b.abs()) > 1e-13 * peak {
                ry = ry.max(wrap(o / lx, ly));
                rx = rx.max(wrap(o % lx, lx));
            }
        }
        let mut rank = vec![usize::MAX; ly * lx];
        for (r, &i) in active.iter().enumerate() {
            rank[i] = r;
        }
        let (ry, rx) = (ry.min(ly / 2) as isize, rx.min(lx / 2) as isize);
        // the coupled pairs: (row rank, column rank, offset of the kernels)
        let mut pairs = Vec::new();
        for (r, &i) in active.iter().enumerate() {
            let (yi, xi) = ((i / lx) as isize, (i % lx) as isize);
            for dy in -ry..=ry {
                for dx in -rx..=rx {
                    let y = (yi + dy).rem_euclid(ly as isize) as usize;
                    let x = (xi + dx).rem_euclid(lx as isize) as usize;
                    let c = rank[y * lx + x];
                    if c != usize::MAX {
                        let off = ((yi as usize + ly - y) % ly) * lx + (xi as usize + lx - x) % lx;
                        pairs.push((r, c, off));
                    }
                }
            }
        }
        let n = 2 * active.len();
        let spread = pairs
            .iter()
            .map(|&(r, c, _)| r.abs_diff(c))
            .max()
            .unwrap_or(0);
        let band = 2 * spread + 1;
        // banded LU costs about n kl (2 kl) operations, dense n^3 / 3
        let kl = if (n as f64) * 2.0 * (band as f64).powi(2) < (n as f64).powi(3) / 3.0 {
            band.min(n.saturating_sub(1))
        } else {
            n.saturating_sub(1)
        };
        let mut sys = StepSystem {
            n,
            kl,
            u: vec![0.0; n * (3 * kl + 1)],
            l: vec![0.0; n * kl],
            piv: vec![0; n],
        };
        // row 2r: b's law, T (a - C_L a) + b = T (beam/2 + history); row 2r + 1: a's law,
        // a + T (b - C_U b) = T history
        for &(r, c, off) in &pairs {
            let t = tz[active[r]];
            *sys.at(2 * r, 2 * c) -= t * cl[off];
            *sys.at(2 * r + 1, 2 * c + 1) -= t * cu[off];
        }
        for (r, &i) in active.iter().enumerate() {
            let t = tz[i];
            *sys.at(2 * r, 2 * r) += t;
            *sys.at(2 * r, 2 * r + 1) += 1.0;
            *sys.at(2 * r + 1, 2 * r) += 1.0;
            *sys.at(2 * r + 1, 2 * r + 1) += t;
        }
        sys.factor();
        sys
    }

    fn factor(&mut self) {
        let (n, kl) = (self.n, self.kl);
        for k in 0..n {
            let last = (k + kl).min(n - 1);
            let p = (k..=last)
                .max_by(|&i, &j| self.get(i, k).abs().total_cmp(&self.get(j, k).abs()))
                .unwrap_or(k);
            self.piv[k] = p;
            let right = (k + 2 * kl).min(n - 1);
            if p != k {
                for j in k..=right {
                    let (a, b) = (self.get(k, j), self.get(p, j));
                    *self.at(k, j) = b;
                    *self.at(p, j) = a;
                }
            }
            let d = self.get(k, k);
            if d == 0.0 {
                continue;
            }
            let w = self.width();
            for i in k + 1..=last {
                let f = self.get(i, k) / d;
                self.l[k * kl + i - k - 1] = f;
                if f != 0.0 {
                    // row i's columns k + 1 ..= right, from row k's
                    let (top, bottom) = self.u.split_at_mut(i * w);
                    let src = &top[k * w + kl + 1..k * w + kl + 1 + (right - k)];
                    let dst = &mut bottom[k + 1 + kl - i..k + 1 + kl - i + (right - k)];
                    for (x, y) in dst.iter_mut().zip(src) {
                        *x -= f * y;
                    }
                }
            }
        }
    }

    fn solve(&self, b: &mut [f64]) {
        let (n, kl) = (self.n, self.kl);
        for k in 0..n {
            b.swap(k, self.piv[k]);
            let bk = b[k];
            let last = (k + kl).min(n - 1);
            let l = &self.l[k * kl..k * kl + last - k];
            for (x, f) in b[k + 1..=last].iter_mut().zip(l) {
                *x -= f * bk;
            }
        }
        let w = self.width();
        for i in (0..n).rev() {
            let right = (i + 2 * kl).min(n - 1);
            let row = &self.u[i * w + kl + 1..i * w + kl + 1 + (right - i)];
            let s = dot(row, &b[i + 1..=right]);
            let d = self.get(i, i);
            b[i] = if d != 0.0 { (b[i] - s) / d } else { 0.0 };
        }
    }
}

/// The binned exit flux (`[t][y][x]`, the IRF applied) of a fine-time exit flux `[fine][y][x]`
/// ([`exit_flux_fine`]) with the absorption changed by `d_mu_a`: every kernel of the sheet
/// carries it as `exp(-mu_a c t)`, so that is the flux times `exp(-d_mu_a c t)` at each fine
/// time before the IRF (up to D's weak dependence on mu_a); or, for [`Component::DMuA`], its
/// derivative in mu_a, the flux times `-c t exp(-d_mu_a c t)`. (No mu_s' derivative: the
/// caller holds the exact sheet in mu_s'.)
pub(crate) fn binned(
    grid: &Grid,
    time: &TimeFft,
    fine: &[f64],
    d_mu_a: f64,
    c: f64,
    which: Component,
) -> Vec<f64> {
    let npix = grid.pixels();
    let nf = grid.n_fine();
    let weights: Vec<f64> = (0..nf)
        .map(|j| {
            let t = grid.fine_time(j);
            let e = (-d_mu_a * c * t).exp();
            if which == Component::DMuA {
                -c * t * e
            } else {
                e
            }
        })
        .collect();
    let mut out = vec![0.0; grid.nt * npix];
    let mut series = vec![0.0; nf];
    let mut bins = vec![0.0; grid.nt];
    let mut scratch = Vec::new();
    for i in 0..npix {
        for (j, s) in series.iter_mut().enumerate() {
            *s = fine[j * npix + i] * weights[j];
        }
        time.temporal_value(&series, &mut scratch, &mut bins);
        for (t, b) in bins.iter().enumerate() {
            out[t * npix + i] = *b;
        }
    }
    out
}

/// The exit flux of the black sheet whose lateral-domain image is `z` (values clamped to
/// [0, 1]) at the grid's fine times, before the IRF and the binning, over the field of view
/// (`[fine][y][x]`, before the source amplitude): [`binned`] bins it.
#[allow(clippy::too_many_arguments)]
pub(crate) fn exit_flux_fine(
    grid: &Grid,
    fft2: &Fft2,
    o: Optics,
    d1: f64,
    d2: f64,
    t_end: f64,
    z: &[f64],
) -> Vec<f64> {
    let (ly, lx) = grid.lateral_size();
    let nl = ly * lx;
    let nf = grid.n_fine();
    let k = kernels(grid, &o, d1, d2, t_end);
    let wx_s = axis_spectra(grid.lateral, grid.nx, lx, grid.pitch_mm, &k.node_q);
    let wy_s = axis_spectra(grid.lateral, grid.ny, ly, grid.pitch_mm, &k.node_q);
    let wx_k = axis_spectra(grid.lateral, grid.nx, lx, grid.pitch_mm, &k.lag_q);
    let wy_k = axis_spectra(grid.lateral, grid.ny, ly, grid.pitch_mm, &k.lag_q);
    let (kx_n, ky_n) = (lx / 2 + 1, ly / 2 + 1);
    // per-frequency weights, layout [lag][frequency]; the symbols are real and even
    let mut wl = vec![0.0; nf * nl];
    let mut wu = vec![0.0; nf * nl];
    let mut wf = vec![0.0; nf * nl];
    for ky in 0..ky_n {
        for kx in 0..kx_n {
            for j in 0..nf {
                let (mut l, mut u) = (0.0, 0.0);
                for n in 4 * j..4 * j + 4 {
                    let w = wx_s[n * kx_n + kx].0 * wy_s[n * ky_n + ky].0;
                    l += w * k.node_l[n];
                    u += w * k.node_u[n];
                }
                let f = k.lag_f[j] * wx_k[j * kx_n + kx].0 * wy_k[j * ky_n + ky].0;
                for y in [ky, (ly - ky) % ly] {
                    for x in [kx, (lx - kx) % lx] {
                        let i = j * nl + y * lx + x;
                        (wl[i], wu[i], wf[i]) = (l, u, f);
                    }
                }
            }
        }
    }
    let tz: Vec<f64> = z.iter().map(|v| v.clamp(0.0, 1.0)).collect();
    let active: Vec<usize> = (0..nl).filter(|&i| tz[i] > 0.0).collect();
    let na = active.len();
    let zero = Complex64::new(0.0, 0.0);
    let mut tmp = Vec::new();
    // the zero-lag cells' lateral kernels in real space
    let mut real_kernel = |w: &[f64]| -> Vec<f64> {
        let mut buf: Vec<Complex64> = w.iter().map(|&v| Complex64::new(v, 0.0)).collect();
        fft2.inverse(&mut buf, &mut tmp);
        buf.iter().map(|c| c.re).collect()
    };
    let (cl, cu) = (real_kernel(&wl[..nl]), real_kernel(&wu[..nl]));
    // A sheet uniform over the whole domain (the clear sheet, a clear slab's mask made binary)
    // is shift-invariant: its step system is solved per lateral frequency, 2 x 2 each.
    let uniform = (na == nl && tz.iter().all(|&v| v == tz[0])).then_some(tz[0]);
    let system = match uniform {
        Some(_) => None,
        None => Some(StepSystem::new(&active, &tz, &cl, &cu, (ly, lx))),
    };
    // histories are Hermitian (real currents, real even symbols): summed on rows 0..=ly/2
    let half = (ly / 2 + 1) * lx;
    let mirror = |h: &mut [Complex64]| {
        for y in ly / 2 + 1..ly {
            for x in 0..lx {
                h[y * lx + x] = h[super::fft2::conjugate_index(ly, lx, y, x)].conj();
            }
        }
    };
    let mut a_hat = vec![zero; nf * nl];
    let mut b_hat = vec![zero; nf * nl];
    let mut u_lat = vec![0.0; nf * nl];
    let mut buf = vec![zero; nl];
    let mut tmp = Vec::new();
    for n in 0..nf {
        let (mut hl, mut hu, mut hf) = (vec![zero; nl], vec![zero; nl], vec![zero; nl]);
        for mm in 0..n {
            let lag = (n - mm) * nl;
            let (am, bm) = (
                &a_hat[mm * nl..mm * nl + half],
                &b_hat[mm * nl..mm * nl + half],
            );
            for i in 0..half {
                hl[i] += am[i] * wl[lag + i];
                hu[i] += bm[i] * wu[lag + i];
                hf[i] += bm[i] * wf[lag + i];
            }
        }
        mirror(&mut hl);
        mirror(&mut hu);
        mirror(&mut hf);
        if let Some(t) = uniform {
            // t (1 - cl(k)) a + b = t (beam/2 + hl), a + t (1 - cu(k)) b = t hu, per k (the
            // forward transform is unnormalised: a constant c is c nl at k = 0)
            let a_n = &mut a_hat[n * nl..(n + 1) * nl];
            let b_n = &mut b_hat[n * nl..(n + 1) * nl];
            for i in 0..nl {
                let beam = if i == 0 {
                    0.5 * k.beam[n] * nl as f64
                } else {
                    0.0
                };
                let (e, f) = ((hl[i] + beam) * t, hu[i] * t);
                let (p, q, r, s) = (t * (1.0 - wl[i]), 1.0, 1.0, t * (1.0 - wu[i]));
                let det = p * s - q * r;
                if det != 0.0 {
                    a_n[i] = (e * s - f * q) / det;
                    b_n[i] = (f * p - e * r) / det;
                }
            }
        } else if let (Some(system), true) = (&system, na > 0) {
            fft2.inverse(&mut hl, &mut tmp);
            fft2.inverse(&mut hu, &mut tmp);
            let mut x = vec![0.0; 2 * na];
            for (r, &i) in active.iter().enumerate() {
                x[2 * r] = tz[i] * (0.5 * k.beam[n] + hl[i].re);
                x[2 * r + 1] = tz[i] * hu[i].re;
            }
            system.solve(&mut x);
            for (dest, part) in [(&mut a_hat, 0), (&mut b_hat, 1)] {
                buf.iter_mut().for_each(|v| *v = zero);
                for (r, &i) in active.iter().enumerate() {
                    buf[i] = Complex64::new(x[2 * r + part], 0.0);
                }
                fft2.forward(&mut buf, &mut tmp);
                dest[n * nl..(n + 1) * nl].copy_from_slice(&buf);
            }
        }
        // the exit flux 2 F_U (*) b, the zero-lag term included
        let bn = &b_hat[n * nl..(n + 1) * nl];
        for i in 0..nl {
            hf[i] += bn[i] * wf[i];
        }
        fft2.inverse(&mut hf, &mut tmp);
        for i in 0..nl {
            u_lat[n * nl + i] = 2.0 * hf[i].re;
        }
    }
    let npix = grid.pixels();
    let mut out = vec![0.0; nf * npix];
    for j in 0..nf {
        for y in 0..grid.ny {
            for x in 0..grid.nx {
                out[j * npix + y * grid.nx + x] = u_lat[j * nl + y * lx + x];
            }
        }
    }
    out
}

/// Per bin, the full slab's exit flux over the clear black sheet's, both laterally uniform
/// (an infinite sheet, the k = 0 recursion of [`exit_flux`] with T = 1): the coupling's
/// discretisation error, divided out so that the model at T = 1 is the full slab to
/// rounding. 1 where the clear sheet has no light yet.
pub(crate) fn clear_ratio(
    grid: &Grid,
    time: &TimeFft,
    o: Optics,
    d1: f64,
    d2: f64,
    t_end: f64,
) -> Vec<f64> {
    let nf = grid.n_fine();
    let k = kernels(grid, &o, d1, d2, t_end);
    let cell = |node: &[f64]| -> Vec<f64> {
        (0..nf)
            .map(|j| node[4 * j..4 * j + 4].iter().sum())
            .collect()
    };
    let (wl, wu) = (cell(&k.node_l), cell(&k.node_u));
    let (mut a, mut b) = (vec![0.0; nf], vec![0.0; nf]);
    let mut sheet = vec![Grad3::default(); nf];
    for n in 0..nf {
        let hl: f64 = (0..n).map(|m| wl[n - m] * a[m]).sum();
        let hu: f64 = (0..n).map(|m| wu[n - m] * b[m]).sum();
        // (1 - cl) a + b = beam/2 + hl, a + (1 - cu) b = hu
        let (p, q, r, s) = (1.0 - wl[0], 1.0, 1.0, 1.0 - wu[0]);
        let (e, f) = (0.5 * k.beam[n] + hl, hu);
        let det = p * s - q * r;
        a[n] = (e * s - q * f) / det;
        b[n] = (p * f - r * e) / det;
        sheet[n].v = 2.0 * (0..=n).map(|m| k.lag_f[n - m] * b[m]).sum::<f64>();
    }
    let full = SlabGreen::new(o, d1 + d2, SourceDepth::Z0, t_end);
    let slab: Vec<Grad3> = (0..nf)
        .map(|j| Grad3::constant(full.exit_flux(grid.fine_time(j)).v))
        .collect();
    let (sheet, slab) = (time.temporal(None, &sheet), time.temporal(None, &slab));
    let peak = sheet.iter().fold(0.0f64, |m, v| m.max(v.v.abs()));
    sheet
        .iter()
        .zip(&slab)
        .take(grid.nt)
        .map(|(s, f)| {
            if s.v.abs() > 1e-12 * peak {
                f.v / s.v
            } else {
                1.0
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::{binned, clear_ratio, exit_flux_fine};
    use crate::scatter::fft2::Fft2;
    use crate::scatter::grid::Grid;
    use crate::scatter::grid::{Lateral, Outside};
    use crate::scatter::model::tests::small_scene;
    use crate::scatter::model::{Forward, ModelKind};
    use crate::scatter::optics::KernelKind;
    use crate::scatter::optics::Optics;
    use crate::scatter::transfer::Component;
    use crate::scatter::transfer::TimeFft;

    /// The exit flux per bin over the field of view (`[t][y][x]`, before the source
    /// amplitude) of the black sheet whose lateral-domain image is `z`.
    #[allow(clippy::too_many_arguments)]
    fn exit_flux(
        grid: &Grid,
        time: &TimeFft,
        fft2: &Fft2,
        o: Optics,
        d1: f64,
        d2: f64,
        t_end: f64,
        z: &[f64],
    ) -> Vec<f64> {
        let fine = exit_flux_fine(grid, fft2, o, d1, d2, t_end, z);
        binned(grid, time, &fine, 0.0, o.c, Component::Value)
    }

    fn scene(n_outside: f64, tsub: usize) -> Forward {
        let mut s = small_scene(
            ModelKind::PerforatedSheet,
            KernelKind::Extrapolated,
            Lateral::Periodic,
        );
        s.outside = Outside::Clear;
        s.n_outside = n_outside;
        s.grid.tsub = tsub;
        Forward::new(s)
    }

    /// The full slab's exit flux (the first-order sheet at T = 1, exact there).
    fn full_slab(f: &Forward, mu_a: f64, mu_s: f64) -> Vec<f64> {
        f.set_sheet_reference(1.0);
        let ones = vec![1.0; f.grid().pixels()];
        f.response(&f.pieces(mu_a, mu_s), Component::Value, &ones)
    }

    fn peak_error(a: &[f64], b: &[f64]) -> f64 {
        let p = b.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max)
            / p
    }

    /// Two half slabs coupled through a clear sheet by partial currents are the one slab: the
    /// solve is an independent route to the full slab's exit flux, which it reaches within its
    /// time discretisation (the error falls as the step: below 4, 2 and 1.2 % of the peak at
    /// 2, 4 and 8 samples per bin, in air and index-matched); an opaque sheet is dark exactly.
    #[test]
    fn clear_sheet_converges_to_the_full_slab_and_opaque_sheet_is_dark() {
        let (mu_a, mu_s) = (0.01, 1.0);
        for n_outside in [1.0, 1.4] {
            let mut last = f64::INFINITY;
            for (tsub, bound) in [(2, 0.04), (4, 0.02), (8, 0.012)] {
                let f = scene(n_outside, tsub);
                let g = f.grid();
                let (ly, lx) = g.lateral_size();
                let o = f.optics(mu_a, mu_s);
                let (d1, d2) = (f.scene.d1_mm, f.scene.d2_mm);
                let clear = exit_flux(
                    g,
                    &f.time,
                    f.fft2(),
                    o,
                    d1,
                    d2,
                    f.t_end(),
                    &vec![1.0; ly * lx],
                );
                let err = peak_error(&clear, &full_slab(&f, mu_a, mu_s));
                assert!(
                    err < bound && err < 0.7 * last,
                    "n_outside {n_outside}, {tsub} samples per bin: {err:.4}"
                );
                last = err;
                let dark = exit_flux(
                    g,
                    &f.time,
                    f.fft2(),
                    o,
                    d1,
                    d2,
                    f.t_end(),
                    &vec![0.0; ly * lx],
                );
                assert!(dark.iter().all(|v| *v == 0.0));
            }
        }
    }

    /// The clear ratio is the lateral solve's own ratio for a uniform clear sheet (the k = 0
    /// recursion against the stepped histories, FFTs and dense solve), and with it the clear
    /// sheet is the full slab to rounding.
    #[test]
    fn clear_ratio_makes_the_clear_sheet_the_full_slab() {
        let (mu_a, mu_s) = (0.012, 0.9);
        let f = scene(1.0, 4);
        let g = f.grid();
        let (ly, lx) = g.lateral_size();
        let o = f.optics(mu_a, mu_s);
        let (d1, d2) = (f.scene.d1_mm, f.scene.d2_mm);
        let clear = exit_flux(
            g,
            &f.time,
            f.fft2(),
            o,
            d1,
            d2,
            f.t_end(),
            &vec![1.0; ly * lx],
        );
        let r = clear_ratio(g, &f.time, o, d1, d2, f.t_end());
        let npix = g.pixels();
        let corrected: Vec<f64> = clear
            .iter()
            .enumerate()
            .map(|(i, v)| v * r[i / npix])
            .collect();
        let err = peak_error(&corrected, &full_slab(&f, mu_a, mu_s));
        assert!(err < 1e-9, "{err:e}");
        assert!(r.iter().all(|v| (v - 1.0).abs() < 0.1), "{r:?}");
    }

    /// A sheet opaque over half the field lets through less than the clear sheet and more than
    /// nothing, everywhere; the pixels behind its opaque half get less than those behind the
    /// holes.
    #[test]
    fn half_opaque_sheet_lies_between_the_limits() {
        let (mu_a, mu_s) = (0.01, 1.0);
        let f = scene(1.0, 4);
        let g = f.grid();
        let (ly, lx) = g.lateral_size();
        let o = f.optics(mu_a, mu_s);
        let (d1, d2) = (f.scene.d1_mm, f.scene.d2_mm);
        let z: Vec<f64> = (0..ly * lx)
            .map(|i| if i % lx < lx / 2 { 0.0 } else { 1.0 })
            .collect();
        let half = exit_flux(g, &f.time, f.fft2(), o, d1, d2, f.t_end(), &z);
        let clear = exit_flux(
            g,
            &f.time,
            f.fft2(),
            o,
            d1,
            d2,
            f.t_end(),
            &vec![1.0; ly * lx],
        );
        let sum = |v: &[f64], x: usize| -> f64 { (0..g.nt * g.ny).map(|r| v[r * g.nx + x]).sum() };
        for x in 0..g.nx {
            assert!(
                sum(&half, x) > 0.0 && sum(&half, x) < sum(&clear, x),
                "column {x}"
            );
        }
        assert!(sum(&half, 0) < sum(&half, g.nx - 1));
    }

    /// The pixels' step system (LU) against the per-frequency solve of a uniform sheet: a
    /// clear sheet with one pixel a millionth less clear is the clear sheet within 1e-5 of the
    /// peak (the two routes share only the kernels and histories).
    #[test]
    fn the_step_system_agrees_with_the_uniform_solve() {
        let f = scene(1.0, 2);
        let g = f.grid();
        let (ly, lx) = g.lateral_size();
        let o = f.optics(0.01, 1.0);
        let (d1, d2) = (f.scene.d1_mm, f.scene.d2_mm);
        let ones = vec![1.0; ly * lx];
        let mut nearly = ones.clone();
        nearly[lx + 3] = 1.0 - 1e-6;
        let uniform = exit_flux(g, &f.time, f.fft2(), o, d1, d2, f.t_end(), &ones);
        let system = exit_flux(g, &f.time, f.fft2(), o, d1, d2, f.t_end(), &nearly);
        let err = peak_error(&system, &uniform);
        assert!(err < 1e-5, "{err:e}");
    }

    /// A held exact sheet answers at another mu_a as the sheet solved there, up to D's weak
    /// dependence on mu_a, and its mu_a derivative is its value's. From mu_a 0.005 to 0.015
    /// (D 1 % smaller) the held sheet is 2.2 % of the peak from the one solved there, which is
    /// what 1 % of D moves on the rising edge; the defect alone scaled by exp(-mu_a c t), as
    /// the sheet was held before, was 12.6 % off (the first-order sheet's kappa0 depends on
    /// mu_a through the window's integral), and the held exact sheet scaled per bin rather
    /// than per fine time before the IRF 7.7 %.
    #[test]
    fn a_held_sheet_follows_mu_a_as_the_solved_sheet() {
        let f = scene(1.4, 2);
        let g = f.grid();
        let npix = g.pixels();
        let t: Vec<f64> = (0..npix)
            .map(|i| if (i % g.nx) < g.nx / 3 { 0.0 } else { 1.0 })
            .collect();
        f.set_sheet_reference(f.mean_sheet(&t));
        let (held_mu_a, mu_a, mu_s) = (0.005, 0.015, 1.0);
        let held = f.sheet_defect(held_mu_a, mu_s, &t).expect("a sheet");
        let solved = f.sheet_defect(mu_a, mu_s, &t).expect("a sheet");
        let p = f.pieces(mu_a, mu_s);
        f.set_sheet_defect(Some(solved));
        let exact = f.response(&p, Component::Value, &t);
        f.set_sheet_defect(Some(held.clone()));
        let answered = f.response(&p, Component::Value, &t);
        let err = peak_error(&answered, &exact);
        // the defect scaled alone, as the sheet was held before
        f.set_sheet_defect(None);
        let first = f.response(&p, Component::Value, &t);
        let c = f.optics(mu_a, mu_s).c;
        let scaled: Vec<f64> = first
            .iter()
            .zip(held.defect.iter())
            .enumerate()
            .map(|(i, (u, d))| u + d * (-(mu_a - held_mu_a) * c * g.bin_centre(i / npix)).exp())
            .collect();
        let old = peak_error(&scaled, &exact);
        assert!(
            err < 0.03 && old > 5.0 * err,
            "held {err:.2e}, defect scaled {old:.2e}"
        );
        // d/d mu_a against a central difference of the held sheet's value
        f.set_sheet_defect(Some(held));
        let h = 1e-5;
        let at = |m: f64| f.response(&f.pieces(m, mu_s), Component::Value, &t);
        let (up, down) = (at(mu_a + h), at(mu_a - h));
        let fd: Vec<f64> = up
            .iter()
            .zip(&down)
            .map(|(u, d)| (u - d) / (2.0 * h))
            .collect();
        let d = f.response(&f.pieces(mu_a, mu_s), Component::DMuA, &t);
        let derr = peak_error(&d, &fd);
        assert!(derr < 1e-5, "d/d mu_a {derr:.2e}");
    }
}
