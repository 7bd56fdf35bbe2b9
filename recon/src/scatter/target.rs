//! Solvers for the mask T given the optical properties: Tikhonov (thesis eq. 2.24) and ADMM
//! with L1 + TV priors (thesis Algorithm 1).
//!
//! Normalisation (fixed here, the thesis leaves it unstated): the data are divided by their
//! maximum and the operator by the maximum of its response to a clear mask, both as in the JAX
//! reference, so T is in units of "fraction clear". Weights are either the thesis's absolute
//! values in that normalisation ([`Weights::Thesis`]) or relative to scale-free quantities
//! ([`Weights::Relative`]): lambda_1, lambda_2 as fractions of ||P^T b||_inf (the smallest
//! lambda_1 at which T = 0 solves the L1 problem), the Tikhonov lambda as a fraction of
//! ||P^T P||_2, and rho balancing rho G^T G against P^T P. Rescaling the data or the operator
//! leaves the relative solution unchanged.

use rustfft::num_complex::Complex64;

use super::model::{Forward, Pieces};

/// How regularisation weights are chosen.
#[derive(Clone, Copy, Debug, PartialEq)]
#[non_exhaustive]
pub enum Weights {
    /// The thesis's values: lambda_1 = 8e-4, lambda_2 = 1e-3 lambda_1, rho = 1, Tikhonov 0.1.
    Thesis,
    /// Fractions of scale-free quantities (see the module docs).
    Relative {
        /// lambda_1 / ||P^T b||_inf.
        l1: f64,
        /// lambda_2 / ||P^T b||_inf.
        tv: f64,
        /// Tikhonov lambda / ||P^T P||_2.
        tikhonov: f64,
    },
}

impl Weights {
    /// The default relative weights.
    pub fn relative_default() -> Self {
        Weights::Relative {
            l1: 1e-3,
            tv: 1e-3,
            tikhonov: 1e-3,
        }
    }
}

/// A linear problem `s L T ~ rhs` in the normalised variables.
#[derive(Debug)]
pub struct LinearProblem<'a> {
    forward: &'a Forward,
    pieces: &'a Pieces,
    /// Right-hand side, normalised.
    rhs: Vec<f64>,
    /// Operator scale: normalised operator = operator / op_scale.
    op_scale: f64,
    /// Data scale: normalised rhs = rhs / data_scale.
    data_scale: f64,
    symbol: Option<Vec<f64>>,
}

impl<'a> LinearProblem<'a> {
    /// `rhs` is the data minus the model's constant part, divided by the source amplitude.
    pub fn new(forward: &'a Forward, pieces: &'a Pieces, rhs: &[f64]) -> Self {
        let ones = vec![1.0; forward.grid().pixels()];
        let resp = forward.apply_mask(pieces, &ones);
        let op_scale = resp.iter().fold(0.0f64, |m, v| m.max(v.abs())).max(1e-300);
        let data_scale = rhs.iter().fold(0.0f64, |m, v| m.max(v.abs())).max(1e-300);
        let symbol = forward
            .normal_symbol(pieces)
            .map(|s| s.into_iter().map(|v| v / (op_scale * op_scale)).collect());
        LinearProblem {
            forward,
            pieces,
            rhs: rhs.iter().map(|v| v / data_scale).collect(),
            op_scale,
            data_scale,
            symbol,
        }
    }

    fn apply(&self, t: &[f64]) -> Vec<f64> {
        let mut v = self.forward.apply_mask(self.pieces, t);
        v.iter_mut().for_each(|x| *x /= self.op_scale);
        v
    }

    fn adjoint(&self, b: &[f64]) -> Vec<f64> {
        let mut v = self.forward.adjoint_mask(self.pieces, b);
        v.iter_mut().for_each(|x| *x /= self.op_scale);
        v
    }

    /// From normalised T back to physical T.
    fn unscale(&self, t: Vec<f64>) -> Vec<f64> {
        let f = self.data_scale / self.op_scale;
        t.into_iter().map(|v| v * f).collect()
    }

    /// To normalised T from physical T.
    fn scale(&self, t: &[f64]) -> Vec<f64> {
        let f = self.op_scale / self.data_scale;
        t.iter().map(|v| v * f).collect()
    }

    /// ||P^T b||_inf and ||P^T P||_2 in the normalised variables.
    pub fn scales(&self) -> (f64, f64) {
        let ptb = self.adjoint(&self.rhs);
        let inf = ptb.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let norm = self.forward.normal_norm(self.pieces) / (self.op_scale * self.op_scale);
        (inf, norm)
    }

    fn grid_dims(&self) -> (usize, usize) {
        let g = self.forward.grid();
        (g.ny, g.nx)
    }

    /// Solves `(P^T P + diag_extra) v = r` where `diag_extra` is a Fourier symbol on the field
    /// of view: exactly when P is circulant, by conjugate gradients otherwise.
    fn solve_normal(&self, r: &[f64], extra: &[f64], warm: &[f64], cg_iters: usize) -> Vec<f64> {
        let (ny, nx) = self.grid_dims();
        if let Some(sym) = &self.symbol {
            let fft = self.forward.fft2();
            let mut buf: Vec<Complex64> = r.iter().map(|&v| Complex64::new(v, 0.0)).collect();
            let mut tmp = Vec::new();
            fft.forward(&mut buf, &mut tmp);
            for i in 0..buf.len() {
                buf[i] /= (sym[i] + extra[i]).max(1e-300);
            }
            fft.inverse(&mut buf, &mut tmp);
            return buf.iter().map(|c| c.re).collect();
        }
        // CG: operator x -> P^T P x + F^-1 (extra . F x)
        let fft = Fft2Small::new(ny, nx);
        let op = |x: &[f64]| -> Vec<f64> {
            let mut y = self.adjoint(&self.apply(x));
            let e = fft.filter(x, extra);
            y.iter_mut().zip(e).for_each(|(a, b)| *a += b);
            y
        };
        let mut x = warm.to_vec();
        let ax = op(&x);
        let mut res: Vec<f64> = r.iter().zip(&ax).map(|(a, b)| a - b).collect();
        let mut p = res.clone();
        let mut rr: f64 = res.iter().map(|v| v * v).sum();
        let r0 = r.iter().map(|v| v * v).sum::<f64>().max(1e-300);
        for _ in 0..cg_iters {
            if rr < 1e-20 * r0 {
                break;
            }
            let ap = op(&p);
            let pap: f64 = p.iter().zip(&ap).map(|(a, b)| a * b).sum();
            if pap <= 0.0 {
                break;
            }
            let alpha = rr / pap;
            x.iter_mut().zip(&p).for_each(|(xi, pi)| *xi += alpha * pi);
            res.iter_mut()
                .zip(&ap)
                .for_each(|(ri, ai)| *ri -= alpha * ai);
            let rr_new: f64 = res.iter().map(|v| v * v).sum();
            let beta = rr_new / rr;
            rr = rr_new;
            p.iter_mut()
                .zip(&res)
                .for_each(|(pi, ri)| *pi = ri + beta * *pi);
        }
        x
    }
}

/// A small helper for Fourier filtering on the field of view.
struct Fft2Small {
    fft: super::fft2::Fft2,
}

impl Fft2Small {
    fn new(ny: usize, nx: usize) -> Self {
        Fft2Small {
            fft: super::fft2::Fft2::new(ny, nx),
        }
    }

    fn filter(&self, x: &[f64], sym: &[f64]) -> Vec<f64> {
        let mut buf: Vec<Complex64> = x.iter().map(|&v| Complex64::new(v, 0.0)).collect();
        let mut tmp = Vec::new();
        self.fft.forward(&mut buf, &mut tmp);
        buf.iter_mut().zip(sym).for_each(|(b, s)| *b *= s);
        self.fft.inverse(&mut buf, &mut tmp);
        buf.iter().map(|c| c.re).collect()
    }
}

/// Fourier symbol of D_x^T D_x + D_y^T D_y for periodic forward differences on ny x nx.
fn laplacian_symbol(ny: usize, nx: usize) -> Vec<f64> {
    let mut s = vec![0.0; ny * nx];
    for y in 0..ny {
        let wy = 2.0 - 2.0 * (2.0 * std::f64::consts::PI * y as f64 / ny as f64).cos();
        for x in 0..nx {
            let wx = 2.0 - 2.0 * (2.0 * std::f64::consts::PI * x as f64 / nx as f64).cos();
            s[y * nx + x] = wx + wy;
        }
    }
    s
}

/// Tikhonov solution T = (P^T P + lambda I)^-1 P^T b (eq. 2.24), physical units.
pub fn tikhonov(problem: &LinearProblem<'_>, weights: Weights) -> Vec<f64> {
    let (_, norm) = problem.scales();
    let lambda = match weights {
        Weights::Thesis => 0.1,
        Weights::Relative { tikhonov, .. } => tikhonov * norm,
    };
    let (ny, nx) = problem.grid_dims();
    let extra = vec![lambda; ny * nx];
    let r = problem.adjoint(&problem.rhs);
    let zero = vec![0.0; ny * nx];
    problem.unscale(problem.solve_normal(&r, &extra, &zero, 60))
}

/// ADMM state kept between calls (warm starts in streaming), in normalised variables.
#[derive(Clone, Debug, PartialEq)]
pub struct AdmmState {
    /// Current iterate v (normalised).
    pub v: Vec<f64>,
    /// Split variable z = G v.
    pub z: Vec<f64>,
    /// Scaled dual u.
    pub u: Vec<f64>,
}

/// ADMM weights resolved to numbers.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdmmWeights {
    /// L1 weight.
    pub lambda1: f64,
    /// TV weight.
    pub lambda2: f64,
    /// Penalty.
    pub rho: f64,
}

/// Resolves the weights for `problem`.
pub fn admm_weights(problem: &LinearProblem<'_>, weights: Weights) -> AdmmWeights {
    match weights {
        Weights::Thesis => AdmmWeights {
            lambda1: 8e-4,
            lambda2: 8e-7,
            rho: 1.0,
        },
        Weights::Relative { l1, tv, .. } => {
            let (inf, norm) = problem.scales();
            let (lambda1, lambda2) = (l1 * inf, tv * inf);
            let g2 = lambda1 * lambda1 + 8.0 * lambda2 * lambda2;
            AdmmWeights {
                lambda1,
                lambda2,
                rho: (0.1 * norm / g2.max(1e-300)).max(1e-12),
            }
        }
    }
}

/// Conjugate-gradient steps per ADMM v-update when the normal operator is not circulant
/// (warm-started from the previous v, so a few suffice).
const ADMM_CG_ITERATIONS: usize = 3;

fn soft(x: f64, k: f64) -> f64 {
    x.signum() * (x.abs() - k).max(0.0)
}

/// Runs `iterations` of Algorithm 1 from `init` (physical T) or from a previous state.
/// Returns T in physical units and the state.
pub fn admm(
    problem: &LinearProblem<'_>,
    w: AdmmWeights,
    init: &[f64],
    state: Option<AdmmState>,
    iterations: usize,
) -> (Vec<f64>, AdmmState) {
    let (ny, nx) = problem.grid_dims();
    let n = ny * nx;
    let lap = laplacian_symbol(ny, nx);
    let gtg: Vec<f64> = lap
        .iter()
        .map(|l| w.rho * (w.lambda1 * w.lambda1 + w.lambda2 * w.lambda2 * l))
        .collect();
    let g_apply = |v: &[f64]| -> Vec<f64> {
        let mut out = vec![0.0; 3 * n];
        for y in 0..ny {
            for x in 0..nx {
                let i = y * nx + x;
                out[i] = w.lambda1 * v[i];
                out[n + i] = w.lambda2 * (v[y * nx + (x + 1) % nx] - v[i]);
                out[2 * n + i] = w.lambda2 * (v[((y + 1) % ny) * nx + x] - v[i]);
            }
        }
        out
    };
    let gt_apply = |z: &[f64]| -> Vec<f64> {
        let mut out = vec![0.0; n];
        for y in 0..ny {
            for x in 0..nx {
                let i = y * nx + x;
                let xm = y * nx + (x + nx - 1) % nx;
                let ym = ((y + ny - 1) % ny) * nx + x;
                out[i] = w.lambda1 * z[i]
                    + w.lambda2 * (z[n + xm] - z[n + i])
                    + w.lambda2 * (z[2 * n + ym] - z[2 * n + i]);
            }
        }
        out
    };
    let ptb = problem.adjoint(&problem.rhs);
    let mut st = state.unwrap_or_else(|| {
        let v = problem.scale(init);
        let z = g_apply(&v);
        AdmmState {
            v,
            z,
            u: vec![0.0; 3 * n],
        }
    });
    for _ in 0..iterations {
        let zu: Vec<f64> = st.z.iter().zip(&st.u).map(|(a, b)| a - b).collect();
        let gtzu = gt_apply(&zu);
        let rhs: Vec<f64> = ptb.iter().zip(&gtzu).map(|(a, b)| a + w.rho * b).collect();
        st.v = problem.solve_normal(&rhs, &gtg, &st.v, ADMM_CG_ITERATIONS);
        let gv = g_apply(&st.v);
        for i in 0..3 * n {
            let x = gv[i] + st.u[i];
            st.z[i] = soft(x, 1.0 / w.rho);
            st.u[i] = x - st.z[i];
        }
    }
    (problem.unscale(st.v.clone()), st)
}
