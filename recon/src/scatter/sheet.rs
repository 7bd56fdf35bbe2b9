//! The perforated-sheet model: a thin absorbing sheet of transmission T(x, y) at depth d1 inside
//! the full slab, with the light that crosses the sheet plane any number of times.
//!
//! **The sheet.** The sheet removes photons where it is opaque: a sink `sigma(x, y, t)` on the
//! plane z = d1 of the full slab (thickness s = d1 + d2, extrapolated faces). With `G` the
//! full-slab Green's function, the fluence rate on the plane is
//! `phi_p = phi_inc - S (*) sigma` and the exit flux `u = F - K (*) sigma`, where `phi_inc` and
//! `F` are the full slab's plane fluence and exit flux for the beam (source at z0), and `S`, `K`
//! the plane fluence and exit flux for a source on the plane (`(*)` is convolution in x, y and
//! causal convolution in t). Every photon that reaches the plane, however often, meets the sink
//! there, so all crossings are counted. The sheet's law is
//! `T sigma = kappa0 (1 - T) phi_p`: clear (T = 1) means no sink, opaque (T = 0) means zero
//! fluence on the plane (a Dirichlet sheet; the slab behind it then receives nothing), and a
//! grey T a sink `kappa0 (1 - T)/T` times the fluence. `kappa0 = 1 / int S dt` (the window's
//! integral of the laterally integrated plane kernel), so that a uniform sheet of transmission
//! T passes the fraction T of the time-integrated light: T keeps its meaning of "fraction clear".
//!
//! **Mean sheet plus first order.** For a laterally uniform sheet T = Tm the problem is
//! shift-invariant and solved exactly per spatial frequency: the exit flux `u_m` solves the
//! Volterra equation `(Tm + kappa0 (1 - Tm) S_0 (*)) u_m = Tm F` (k = 0; it follows from the
//! separability of the slab's 1-D Green's function, `F S = K phi_inc` for every lateral and
//! temporal frequency, so the sink need not be formed). For a mask `T = Tm + dT` the model is
//! the mean sheet plus the first-order response to `dT` about it:
//!
//! `u(T) = u_m + H [T - Tm]`, `H_k = kappa0 K_k (*) y_k`, `(Tm + kappa0 (1 - Tm) S_k (*)) y_k = g`,
//! `(Tm + kappa0 (1 - Tm) S_0 (*)) g = phi_inc`,
//!
//! where `S_k(t) = S(t) W_k(q(t))` and `K_k(t) = K(t) W_k(q(t))` carry the lateral Gaussian of the
//! slab kernels integrated over the pixels (the other models' [`super::transfer::axis_spectra`]),
//! and `y_k` resums every return of the light to the (mean) sheet. Tm is the mean of the
//! lateral-domain image z(T) (the sheet beyond the field of view included), held by the
//! [`super::model::Forward`] as its reference and updated by the reconstruction between rounds.
//! Exact for every uniform sheet: T = 1 gives `u_m = F` (the full-slab exit flux, the same numbers
//! the full-slab model bins) and T = 0 gives `u_m = 0` exactly (the Volterra equation's right-hand
//! side vanishes). For a fixed Tm it is affine in T with a real, even spectrum per bin, so it has
//! the other models' adjoint and their exact Fourier solves.
//!
//! **Discretisation.** Fine time samples at the grid's fine times; `S` has a t^(-1/2)
//! singularity at zero lag, so its convolution weights are its integrals over each lag cell
//! `[(j - 1/2) dt, (j + 1/2) dt]` (the first cell from 0), by 4-point Gauss-Legendre in
//! sqrt(t), which makes the integrand smooth. `K` vanishes at zero lag like `exp(-d2^2/q)` and is
//! sampled at the lags, as the other models sample their kernels. The Volterra equations are
//! solved by forward substitution, with derivatives in mu_s' and mu_a by differentiating the
//! substitution (forward mode), so they are exact for the discrete model.

use super::grid::Grid;
use super::kernel::{Grad3, SlabGreen, SourceDepth};
use super::optics::Optics;
use super::transfer::{axis_spectra, Need, Spectrum, TimeFft};

/// 4-point Gauss-Legendre nodes and weights on [-1, 1].
const GL4: [(f64, f64); 4] = [
    (-0.861_136_311_594_052_6, 0.347_854_845_137_453_9),
    (-0.339_981_043_584_856_3, 0.652_145_154_862_546_1),
    (0.339_981_043_584_856_3, 0.652_145_154_862_546_1),
    (0.861_136_311_594_052_6, 0.347_854_845_137_453_9),
];

/// Quadrature of the lag cells `[(j - 1/2) dt, (j + 1/2) dt]` (the first from 0), `j < nf`,
/// for kernels with a `t^(-1/2)` singularity at zero lag: 4-point Gauss-Legendre in sqrt(t),
/// which makes the integrand smooth. The node times and weights (`dt = 2 s ds`), four a cell.
pub(super) fn lag_cell_nodes(nf: usize, dt: f64) -> (Vec<f64>, Vec<f64>) {
    let (mut node_t, mut node_w) = (Vec::with_capacity(4 * nf), Vec::with_capacity(4 * nf));
    for j in 0..nf {
        let a = ((j as f64 - 0.5) * dt).max(0.0).sqrt();
        let b = ((j as f64 + 0.5) * dt).sqrt();
        let (mid, half) = (0.5 * (a + b), 0.5 * (b - a));
        for (x, w) in GL4 {
            let sq = mid + half * x;
            node_t.push(sq * sq);
            node_w.push(w * half * 2.0 * sq);
        }
    }
    (node_t, node_w)
}

fn mul(a: Grad3, b: Grad3) -> Grad3 {
    Grad3 {
        v: a.v * b.v,
        d_musp: a.d_musp * b.v + a.v * b.d_musp,
        d_mua: a.d_mua * b.v + a.v * b.d_mua,
    }
}

fn scale(a: Grad3, s: f64) -> Grad3 {
    Grad3 {
        v: a.v * s,
        d_musp: a.d_musp * s,
        d_mua: a.d_mua * s,
    }
}

/// The pieces of the sheet model that do not depend on the lateral frequency.
struct Common {
    /// Quadrature weights of the S cell integrals, four nodes per lag cell.
    node_w: Vec<f64>,
    /// S and q at the nodes.
    node_s: Vec<Grad3>,
    node_q: Vec<Grad3>,
    /// K and q at the lags j dt.
    lag_k: Vec<Grad3>,
    lag_q: Vec<Grad3>,
    /// kappa0 (1 - Tm) with derivatives.
    c: Grad3,
    /// Tm.
    tm: f64,
}

/// A series of [`Grad3`] split into its three components, each as a contiguous slice: the
/// convolutions below are dot products of such slices, which the compiler keeps in vector
/// registers (an array of `Grad3` interleaves them and serialises the sums).
struct Columns {
    v: Vec<f64>,
    d_musp: Vec<f64>,
    d_mua: Vec<f64>,
}

impl Columns {
    fn zeros(n: usize) -> Self {
        Columns {
            v: vec![0.0; n],
            d_musp: vec![0.0; n],
            d_mua: vec![0.0; n],
        }
    }

    fn of<'a>(a: impl Iterator<Item = &'a Grad3> + Clone) -> Self {
        Columns {
            v: a.clone().map(|g| g.v).collect(),
            d_musp: a.clone().map(|g| g.d_musp).collect(),
            d_mua: a.map(|g| g.d_mua).collect(),
        }
    }

    /// The series reversed: element `j` of the result is `a[a.len() - 1 - j]`, so that the
    /// lags `i - m` of a convolution run forward with `m`.
    fn reversed(a: &[Grad3]) -> Self {
        Self::of(a.iter().rev())
    }
}

/// `sum_j a_j b_j` over the common length, in eight independent partial sums.
pub(super) fn dot(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    let tail: f64 = ra.iter().zip(rb).map(|(x, y)| x * y).sum();
    acc.iter().sum::<f64>() + tail
}

/// The sums `sum_j k_j x_j` of a series and its derivatives (product rule) over slices of a
/// reversed kernel `k` and the series `x`, of equal length; derivatives only where `need` asks.
fn dot3(k: (&[f64], &[f64], &[f64]), x: (&[f64], &[f64], &[f64]), need: Need) -> Grad3 {
    Grad3 {
        v: dot(k.0, x.0),
        d_musp: if need.mu_s_prime {
            dot(k.1, x.0) + dot(k.0, x.1)
        } else {
            0.0
        },
        d_mua: if need.mu_a {
            dot(k.2, x.0) + dot(k.0, x.2)
        } else {
            0.0
        },
    }
}

/// Solves `tm x_n + c sum_{m <= n} w_{n-m} x_m = b_n` by forward substitution, with the
/// derivatives of `x` from those of `c`, `w` and `b` (only those in `need`).
fn volterra(tm: f64, c: Grad3, w: &[Grad3], b: &[Grad3], need: Need) -> Vec<Grad3> {
    let n = b.len();
    let mut x = vec![Grad3::default(); n];
    let diag = tm + c.v * w[0].v;
    if diag == 0.0 {
        return x;
    }
    // the lags 1..n of w reversed: wr[j] = w[n - j] for j in 1..=n (wr[0] unused), so the
    // history of step i, sum_{m < i} w_{i-m} x_m, is wr[n - i..n] against x[..i]
    let mut padded = w[..n].to_vec();
    padded.push(Grad3::default());
    let wr = Columns::reversed(&padded);
    let mut xs = Columns::zeros(n);
    for i in 0..n {
        let lo = n - i;
        let h = dot3(
            (&wr.v[lo..n], &wr.d_musp[lo..n], &wr.d_mua[lo..n]),
            (&xs.v[..i], &xs.d_musp[..i], &xs.d_mua[..i]),
            need,
        );
        let v = (b[i].v - c.v * h.v) / diag;
        // d/dp of tm x_i + c (w0 x_i + s) = b_i
        let mut g = Grad3 {
            v,
            ..Grad3::default()
        };
        let full = h.v + w[0].v * v;
        if need.mu_s_prime {
            g.d_musp = (b[i].d_musp - c.d_musp * full - c.v * (h.d_musp + w[0].d_musp * v)) / diag;
        }
        if need.mu_a {
            g.d_mua = (b[i].d_mua - c.d_mua * full - c.v * (h.d_mua + w[0].d_mua * v)) / diag;
        }
        x[i] = g;
        xs.v[i] = g.v;
        xs.d_musp[i] = g.d_musp;
        xs.d_mua[i] = g.d_mua;
    }
    x
}

/// `dt sum_{m <= n} k_{n-m} y_m` (kernel at lags, y at absolute times).
fn causal_conv(k: &[Grad3], y: &[Grad3], dt: f64, need: Need) -> Vec<Grad3> {
    let n = y.len();
    // kr[j] = k[n - 1 - j]: the sum of step i is kr[n - 1 - i..n] against y[..=i]
    let kr = Columns::reversed(&k[..n]);
    let ys = Columns::of(y.iter());
    (0..n)
        .map(|i| {
            let lo = n - 1 - i;
            let s = dot3(
                (&kr.v[lo..n], &kr.d_musp[lo..n], &kr.d_mua[lo..n]),
                (&ys.v[..=i], &ys.d_musp[..=i], &ys.d_mua[..=i]),
                need,
            );
            scale(s, dt)
        })
        .collect()
}

/// The lateral weights W_k(q) = W_x(kx; q) W_y(ky; q) of the samples `q`, with derivatives.
fn lateral_weights(
    q: &[Grad3],
    wx: &[(f64, f64)],
    wy: &[(f64, f64)],
    (ky, kx): (usize, usize),
    (ky_n, kx_n): (usize, usize),
) -> Vec<Grad3> {
    q.iter()
        .enumerate()
        .map(|(j, qj)| {
            let (ax, dax) = wx[j * kx_n + kx];
            let (ay, day) = wy[j * ky_n + ky];
            let dw = dax * ay + ax * day;
            Grad3 {
                v: ax * ay,
                d_musp: dw * qj.d_musp,
                d_mua: dw * qj.d_mua,
            }
        })
        .collect()
}

/// The kernels every sheet computation starts from.
struct Kernels {
    common: Common,
    /// kappa0 = 1 / int S dt.
    kappa0: Grad3,
    /// The full slab's exit flux for the beam at the fine times.
    f: Vec<Grad3>,
    /// The full slab's fluence on the sheet plane for the beam at the fine times.
    phi_inc: Vec<Grad3>,
    /// The laterally integrated S cell weights (k = 0).
    w0: Vec<Grad3>,
}

/// [`Kernels`] for the mean sheet `tm` (in [0, 1]).
fn kernels(grid: &Grid, o: Optics, d1: f64, d2: f64, tm: f64, t_end: f64) -> Kernels {
    let s = d1 + d2;
    let nf = grid.n_fine();
    let dt = grid.fine_step();
    let abs_t: Vec<f64> = (0..nf).map(|j| grid.fine_time(j)).collect();
    let beam = SlabGreen::new(o, s, SourceDepth::Z0, t_end);
    let plane = SlabGreen::new(o, s, SourceDepth::Fixed(d1), t_end);
    let f: Vec<Grad3> = abs_t.iter().map(|&t| beam.exit_flux(t)).collect();
    let phi_inc: Vec<Grad3> = abs_t.iter().map(|&t| beam.fluence(d1, t)).collect();
    // S cell integrals: nodes in sqrt(t)
    let (node_t, node_w) = lag_cell_nodes(nf, dt);
    let node_s: Vec<Grad3> = node_t.iter().map(|&t| plane.fluence(d1, t)).collect();
    let node_q: Vec<Grad3> = node_t.iter().map(|&t| plane.q(t)).collect();
    let lag_t: Vec<f64> = (0..nf).map(|j| j as f64 * dt).collect();
    let lag_k: Vec<Grad3> = lag_t.iter().map(|&t| plane.exit_flux(t)).collect();
    let lag_q: Vec<Grad3> = lag_t.iter().map(|&t| plane.q(t)).collect();
    // kappa0 = 1 / sum of the k = 0 weights
    let w0: Vec<Grad3> = cell_weights(&node_s, &node_w, None, nf);
    let total = w0.iter().fold(Grad3::default(), |a, w| Grad3 {
        v: a.v + w.v,
        d_musp: a.d_musp + w.d_musp,
        d_mua: a.d_mua + w.d_mua,
    });
    let kappa0 = Grad3 {
        v: 1.0 / total.v,
        d_musp: -total.d_musp / (total.v * total.v),
        d_mua: -total.d_mua / (total.v * total.v),
    };
    let c = scale(kappa0, 1.0 - tm);
    Kernels {
        common: Common {
            node_w,
            node_s,
            node_q,
            lag_k,
            lag_q,
            c,
            tm,
        },
        kappa0,
        f,
        phi_inc,
        w0,
    }
}

/// The model's pieces: the laterally uniform part per bin and the transfer spectrum of H, for
/// the mean sheet `tm` (clamped to [0, 1]).
pub(crate) fn pieces(
    grid: &Grid,
    time: &TimeFft,
    o: Optics,
    d1: f64,
    d2: f64,
    tm: f64,
    t_end: f64,
    need: Need,
) -> (Vec<Grad3>, Spectrum) {
    let tm = tm.clamp(0.0, 1.0);
    let Kernels {
        common,
        kappa0,
        f,
        phi_inc,
        w0,
    } = kernels(grid, o, d1, d2, tm, t_end);
    let c = common.c;
    // mean sheet and the plane source g
    let tf: Vec<Grad3> = f.iter().map(|v| scale(*v, tm)).collect();
    let um = volterra(tm, c, &w0, &tf, need);
    let g = volterra(tm, c, &w0, &phi_inc, need);
    let um_bins = time.temporal(None, &um);
    let spectrum = spectrum(grid, time, &common, kappa0, &g, need);
    let n = spectrum.ly * spectrum.lx;
    let base: Vec<Grad3> = um_bins
        .iter()
        .enumerate()
        .map(|(t, u)| Grad3 {
            v: u.v - tm * spectrum.h[t * n],
            d_musp: u.d_musp - tm * spectrum.d_musp[t * n],
            d_mua: u.d_mua - tm * spectrum.d_mua[t * n],
        })
        .collect();
    (base, spectrum)
}

/// Cell integrals of S (times the lateral weights at the nodes, if given), per lag cell.
fn cell_weights(
    node_s: &[Grad3],
    node_w: &[f64],
    lateral: Option<&[Grad3]>,
    nf: usize,
) -> Vec<Grad3> {
    (0..nf)
        .map(|j| {
            let mut acc = Grad3::default();
            for i in 4 * j..4 * j + 4 {
                let v = match lateral {
                    Some(w) => mul(node_s[i], w[i]),
                    None => node_s[i],
                };
                acc.v += node_w[i] * v.v;
                acc.d_musp += node_w[i] * v.d_musp;
                acc.d_mua += node_w[i] * v.d_mua;
            }
            acc
        })
        .collect()
}

/// The binned spectrum of H over the lateral domain, one column (ky, kx) per worker item.
fn spectrum(
    grid: &Grid,
    time: &TimeFft,
    cm: &Common,
    kappa0: Grad3,
    g: &[Grad3],
    need: Need,
) -> Spectrum {
    let (ly, lx) = grid.lateral_size();
    let nf = g.len();
    let dt = grid.fine_step();
    let (kx_n, ky_n) = (lx / 2 + 1, ly / 2 + 1);
    let wx_s = axis_spectra(grid.lateral, grid.nx, lx, grid.pitch_mm, &cm.node_q);
    let wy_s = axis_spectra(grid.lateral, grid.ny, ly, grid.pitch_mm, &cm.node_q);
    let wx_k = axis_spectra(grid.lateral, grid.nx, lx, grid.pitch_mm, &cm.lag_q);
    let wy_k = axis_spectra(grid.lateral, grid.ny, ly, grid.pitch_mm, &cm.lag_q);
    let columns: Vec<(usize, usize)> = (0..ky_n)
        .flat_map(|ky| (0..kx_n).map(move |kx| (ky, kx)))
        .collect();
    let work = |cols: &[(usize, usize)]| -> Vec<Vec<Grad3>> {
        cols.iter()
            .map(|&col| {
                let ws = lateral_weights(&cm.node_q, &wx_s, &wy_s, col, (ky_n, kx_n));
                let w = cell_weights(&cm.node_s, &cm.node_w, Some(&ws), nf);
                let y = volterra(cm.tm, cm.c, &w, g, need);
                let wk = lateral_weights(&cm.lag_q, &wx_k, &wy_k, col, (ky_n, kx_n));
                let kk: Vec<Grad3> = cm
                    .lag_k
                    .iter()
                    .zip(&wk)
                    .map(|(k, w)| mul(mul(*k, *w), kappa0))
                    .collect();
                let h = causal_conv(&kk, &y, dt, need);
                time.temporal(None, &h)
            })
            .collect()
    };
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
        .clamp(1, 8);
    let results: Vec<Vec<Grad3>> = if threads == 1 {
        work(&columns)
    } else {
        let chunk = columns.len().div_ceil(threads);
        std::thread::scope(|sc| {
            let handles: Vec<_> = columns
                .chunks(chunk)
                .map(|c| sc.spawn(move || work(c)))
                .collect();
            handles
                .into_iter()
                .flat_map(|h| h.join().expect("sheet worker panicked"))
                .collect()
        })
    };
    let n = ly * lx;
    let nt = grid.nt;
    let mut spec = Spectrum {
        ly,
        lx,
        nt,
        h: vec![0.0; n * nt],
        d_musp: vec![0.0; n * nt],
        d_mua: vec![0.0; n * nt],
    };
    for (&(ky, kx), binned) in columns.iter().zip(&results) {
        let ys = [ky, (ly - ky) % ly];
        let xs = [kx, (lx - kx) % lx];
        for (t, b) in binned.iter().enumerate().take(nt) {
            for &y in &ys {
                for &x in &xs {
                    let i = t * n + y * lx + x;
                    spec.h[i] = b.v;
                    spec.d_musp[i] = b.d_musp;
                    spec.d_mua[i] = b.d_mua;
                }
            }
        }
    }
    spec
}

#[cfg(test)]
mod tests {
    use crate::scatter::grid::{Lateral, Outside};
    use crate::scatter::model::tests::small_scene;
    use crate::scatter::model::{Forward, ModelKind};
    use crate::scatter::optics::KernelKind;
    use crate::scatter::transfer::Component;

    fn lcg(seed: &mut u64) -> f64 {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((*seed >> 11) as f64) / ((1u64 << 53) as f64)
    }

    fn sheet(lateral: Lateral, outside: Outside) -> Forward {
        let mut s = small_scene(
            ModelKind::PerforatedSheet,
            KernelKind::Extrapolated,
            lateral,
        );
        s.outside = outside;
        Forward::new(s)
    }

    fn peak(v: &[f64]) -> f64 {
        v.iter().fold(0.0f64, |m, x| m.max(x.abs()))
    }

    /// T = 1 is the full slab (the full-slab model's own numbers), T = 0 is dark.
    #[test]
    fn clear_sheet_is_the_full_slab_and_opaque_sheet_is_dark() {
        for (lateral, outside) in [
            (Lateral::Periodic, Outside::Clear),
            (Lateral::ZeroPadded, Outside::Clear),
        ] {
            let f = sheet(lateral, outside);
            let mut full_scene = f.scene.clone();
            full_scene.model = ModelKind::FullSlab;
            let full = Forward::new(full_scene);
            let ones = vec![1.0; f.grid().pixels()];
            f.set_sheet_reference(f.mean_sheet(&ones));
            assert_eq!(f.sheet_reference(), 1.0);
            for (mua, musp) in [(0.01, 1.0), (0.0, 1.3)] {
                for which in [Component::Value, Component::DMuSp, Component::DMuA] {
                    let u = f.response(&f.pieces(mua, musp), which, &ones);
                    let v = full.response(&full.pieces(mua, musp), which, &ones);
                    let p = peak(&v);
                    let err = u
                        .iter()
                        .zip(&v)
                        .map(|(a, b)| (a - b).abs())
                        .fold(0.0, f64::max);
                    println!(
                        "{lateral:?} {which:?} mu_a {mua}: T = 1 off by {:.1e}",
                        err / p
                    );
                    assert!(err < 1e-6 * p, "{lateral:?} {which:?}: {err} of {p}");
                }
            }
        }
        for lateral in [Lateral::Periodic, Lateral::ZeroPadded] {
            let f = sheet(lateral, Outside::Opaque);
            let (ones, zeros) = (vec![1.0; f.grid().pixels()], vec![0.0; f.grid().pixels()]);
            f.set_sheet_reference(1.0);
            let bright = peak(&f.response(&f.pieces(0.01, 1.0), Component::Value, &ones));
            f.set_sheet_reference(f.mean_sheet(&zeros));
            assert_eq!(f.sheet_reference(), 0.0);
            let p = f.pieces(0.01, 1.0);
            for which in [Component::Value, Component::DMuSp, Component::DMuA] {
                let dark = peak(&f.response(&p, which, &zeros));
                println!(
                    "{lateral:?} {which:?}: T = 0 at {:.1e} of the clear peak",
                    dark / bright
                );
                assert!(
                    dark < 1e-6 * bright,
                    "{lateral:?} {which:?}: {dark} vs {bright}"
                );
            }
        }
    }

    #[test]
    fn adjoint_identity_holds_to_1e10() {
        for lateral in [Lateral::Periodic, Lateral::ZeroPadded] {
            let f = sheet(lateral, Outside::Opaque);
            f.set_sheet_reference(0.35);
            let p = f.pieces(0.01, 1.0);
            let g = f.grid().clone();
            let mut seed = 7;
            let x: Vec<f64> = (0..g.pixels()).map(|_| lcg(&mut seed)).collect();
            let y: Vec<f64> = (0..g.pixels() * g.nt)
                .map(|_| lcg(&mut seed) - 0.3)
                .collect();
            let ax = f.apply_mask(&p, &x);
            let aty = f.adjoint_mask(&p, &y);
            let lhs: f64 = ax.iter().zip(&y).map(|(a, b)| a * b).sum();
            let rhs: f64 = x.iter().zip(&aty).map(|(a, b)| a * b).sum();
            let rel = (lhs - rhs).abs() / lhs.abs().max(rhs.abs());
            println!("{lateral:?}: adjoint identity {rel:.1e}");
            assert!(rel < 1e-10, "{lateral:?}: {rel}");
        }
    }

    #[test]
    fn derivatives_match_finite_differences() {
        for lateral in [Lateral::Periodic, Lateral::ZeroPadded] {
            for tm in [0.0, 0.3, 1.0] {
                let f = sheet(lateral, Outside::Opaque);
                f.set_sheet_reference(tm);
                let g = f.grid().clone();
                let mut seed = 11;
                let t: Vec<f64> = (0..g.pixels()).map(|_| lcg(&mut seed)).collect();
                let (mua, musp) = (0.01, 1.0);
                let p = f.pieces(mua, musp);
                let ds = f.response(&p, Component::DMuSp, &t);
                let da = f.response(&p, Component::DMuA, &t);
                let (hs, ha) = (1e-5, 1e-6);
                let fd = |a: f64, s: f64| f.response(&f.pieces(a, s), Component::Value, &t);
                let (sp, sm) = (fd(mua, musp + hs), fd(mua, musp - hs));
                let (ap, am) = (fd(mua + ha, musp), fd(mua - ha, musp));
                let scale = peak(&sp);
                let (mut es, mut ea) = (0.0f64, 0.0f64);
                for i in 0..ds.len() {
                    es = es.max((ds[i] - (sp[i] - sm[i]) / (2.0 * hs)).abs());
                    ea = ea.max((da[i] - (ap[i] - am[i]) / (2.0 * ha)).abs());
                }
                println!(
                    "{lateral:?} Tm {tm}: d/dmu_s' off by {:.1e}, d/dmu_a by {:.1e} of the peak",
                    es / scale,
                    ea / scale
                );
                assert!(es < 1e-5 * scale, "{lateral:?} Tm {tm}: dmusp {es}");
                assert!(ea < 1e-4 * scale, "{lateral:?} Tm {tm}: dmua {ea}");
            }
        }
    }
}

#[cfg(test)]
mod consistency {
    use crate::scatter::grid::{Lateral, Outside};
    use crate::scatter::model::tests::small_scene;
    use crate::scatter::model::{Forward, ModelKind};
    use crate::scatter::optics::KernelKind;
    use crate::scatter::transfer::Component;

    /// The first-order term at k = 0 is the derivative of the uniform sheet's exact response
    /// in its transmission (the two are built from different kernels, `K phi_inc` against
    /// `F S`, so this checks the separability identity of the discrete kernels), and a uniform
    /// grey sheet passes its transmission's share of the time-integrated light.
    #[test]
    fn first_order_term_is_the_derivative_of_the_uniform_sheet() {
        let mut s = small_scene(
            ModelKind::PerforatedSheet,
            KernelKind::Extrapolated,
            Lateral::Periodic,
        );
        s.outside = Outside::Clear;
        s.grid.nt = 80; // a long window: the time integral converges
        let f = Forward::new(s);
        let n = f.grid().pixels();
        let uniform = |tm: f64| {
            f.set_sheet_reference(tm);
            let u = f.response(&f.pieces(0.01, 1.0), Component::Value, &vec![tm; n]);
            u.chunks(n).map(|c| c[0]).collect::<Vec<f64>>()
        };
        let clear: f64 = uniform(1.0).iter().sum();
        for tm in [0.2, 0.5, 0.8] {
            let h = 1e-5;
            let (up, um) = (uniform(tm + h), uniform(tm - h));
            f.set_sheet_reference(tm);
            let p = f.pieces(0.01, 1.0);
            let h0: Vec<f64> = (0..f.grid().nt)
                .map(|t| p.spectrum.bin(Component::Value, t)[0])
                .collect();
            let peak = h0.iter().cloned().fold(0.0, f64::max);
            let err = (0..h0.len())
                .map(|t| ((up[t] - um[t]) / (2.0 * h) - h0[t]).abs())
                .fold(0.0, f64::max);
            let share = uniform(tm).iter().sum::<f64>() / clear;
            println!(
                "Tm {tm}: H_0 vs d u_m / d Tm off by {:.1e} of its peak; light passed {share:.4}",
                err / peak
            );
            assert!(err < 1e-2 * peak, "Tm {tm}: {err} of {peak}");
            assert!((share - tm).abs() < 0.03 * tm, "Tm {tm}: passes {share}");
        }
    }
}
