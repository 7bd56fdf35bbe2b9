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
//!
//! The data-driven rules ([`Weights::Discrepancy`], [`Weights::Sure`]) scale the relative
//! fractions by one common factor chosen from the counting noise: for a problem that knows the
//! variance of its samples ([`LinearProblem::with_variance`]) each solve gets a [`NoiseCheck`]
//! (its residual and degrees of freedom by Hutchinson probes) and the scale is searched on
//! ln(scale) within [`SCALE_RANGE`] (ARCHITECTURE.md, "Regularisation that follows the noise",
//! has the reasons and the numbers).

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
    /// Relative weights times one common scale chosen from the data, so that the fit leaves
    /// the misfit the counting noise predicts (see the module docs and [`WeightChoice`]). The
    /// fractions fix the ratios of the weights and the scale 1 where the search starts; without
    /// a noise model ([`LinearProblem::with_variance`]) they are used as they are.
    Discrepancy {
        /// lambda_1 / ||P^T b||_inf at scale 1.
        l1: f64,
        /// lambda_2 / ||P^T b||_inf at scale 1.
        tv: f64,
        /// Tikhonov lambda / ||P^T P||_2 at scale 1.
        tikhonov: f64,
    },
    /// Relative weights times one common scale chosen from the data by the least estimated
    /// predictive risk (Stein's unbiased risk estimate for the counting noise; see the module
    /// docs and [`NoiseCheck::risk`]). Fractions as for [`Weights::Discrepancy`].
    Sure {
        /// lambda_1 / ||P^T b||_inf at scale 1.
        l1: f64,
        /// lambda_2 / ||P^T b||_inf at scale 1.
        tv: f64,
        /// Tikhonov lambda / ||P^T P||_2 at scale 1.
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

    /// The discrepancy rule about the default relative weights.
    pub fn discrepancy_default() -> Self {
        Weights::Discrepancy {
            l1: 1e-3,
            tv: 1e-3,
            tikhonov: 1e-3,
        }
    }

    /// The risk rule about the default relative weights.
    pub fn sure_default() -> Self {
        Weights::Sure {
            l1: 1e-3,
            tv: 1e-3,
            tikhonov: 1e-3,
        }
    }

    /// The names [`Weights::name`] gives (each one known to [`Weights::from_name`]).
    pub const NAMES: [&'static str; 4] = ["discrepancy", "sure", "relative", "thesis"];

    /// Whether the weights are chosen from the data (they need a noise model).
    pub fn from_data(&self) -> bool {
        self.rule().is_some()
    }

    fn rule(&self) -> Option<Rule> {
        match self {
            Weights::Discrepancy { .. } => Some(Rule::Discrepancy),
            Weights::Sure { .. } => Some(Rule::Risk),
            _ => None,
        }
    }

    /// The rule's name for settings and reports.
    pub fn name(&self) -> &'static str {
        match self {
            Weights::Thesis => "thesis",
            Weights::Relative { .. } => "relative",
            Weights::Discrepancy { .. } => "discrepancy",
            Weights::Sure { .. } => "sure",
        }
    }

    /// The rule of a name given by [`Weights::name`], with its default numbers.
    pub fn from_name(name: &str) -> Option<Weights> {
        match name {
            "thesis" => Some(Weights::Thesis),
            "relative" => Some(Weights::relative_default()),
            "discrepancy" => Some(Weights::discrepancy_default()),
            "sure" => Some(Weights::sure_default()),
            _ => None,
        }
    }

    /// The fixed weights at a common `scale` of the relative fractions: a discrepancy rule
    /// becomes the relative weights it would use at that scale; fixed weights are returned as
    /// they are.
    pub fn at_scale(self, scale: f64) -> Weights {
        match self {
            Weights::Discrepancy { l1, tv, tikhonov } | Weights::Sure { l1, tv, tikhonov } => {
                Weights::Relative {
                    l1: l1 * scale,
                    tv: tv * scale,
                    tikhonov: tikhonov * scale,
                }
            }
            w => w,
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
    /// Variance of each rhs sample from the counting noise, normalised (None: unknown).
    variance: Option<Vec<f64>>,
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
            variance: None,
        }
    }

    /// The counting noise of the right-hand side: `variance[i]` is the variance of `rhs[i]`
    /// (its physical units squared; for counts `b` of dispersion phi about a model `m` with
    /// amplitude `a`, `phi m / a^2`). Needed by [`Weights::Discrepancy`] and [`NoiseCheck`].
    ///
    /// # Panics
    /// If `variance` does not have one value per rhs sample.
    pub fn with_variance(mut self, variance: &[f64]) -> Self {
        assert_eq!(variance.len(), self.rhs.len(), "one variance per sample");
        let s2 = self.data_scale * self.data_scale;
        self.variance = Some(
            variance
                .iter()
                .map(|v| if v.is_finite() { v.max(0.0) / s2 } else { 0.0 })
                .collect(),
        );
        self
    }

    /// `||rhs - P v||^2` in the normalised variables.
    fn residual_norm2(&self, v: &[f64]) -> f64 {
        self.apply(v)
            .iter()
            .zip(&self.rhs)
            .map(|(p, r)| (r - p) * (r - p))
            .sum()
    }

    /// A fixed probe of the noise: `+- sqrt(variance)` with signs from a fixed sequence
    /// (Rademacher, so `E[delta delta^T] = C`), the same at every weight so that the noise
    /// check is a smooth function of the weights.
    fn probe(&self, k: u64) -> Option<Vec<f64>> {
        let var = self.variance.as_ref()?;
        let mut x: u64 = 0x9E37_79B9_7F4A_7C15 ^ k.wrapping_mul(0xD1B5_4A32_D192_ED03);
        Some(
            var.iter()
                .map(|v| {
                    // splitmix64
                    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
                    let mut z = x;
                    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
                    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
                    z ^= z >> 31;
                    if z & 1 == 0 {
                        v.sqrt()
                    } else {
                        -v.sqrt()
                    }
                })
                .collect(),
        )
    }

    /// The noise check of a solution `v` (normalised) of the estimator `solve` (normalised rhs
    /// to normalised v, deterministic): the residual, the noise's total and the estimator's
    /// degrees of freedom `tr(H C)` and `tr(H C H^T)` (H the map from the data to the fitted
    /// data, C the noise covariance) by one Hutchinson probe, `H delta ~ P (solve(rhs + eps
    /// delta) - v) / eps`.
    fn noise_check(&self, v: &[f64], solve: impl Fn(&[f64]) -> Vec<f64>) -> Option<NoiseCheck> {
        let noise: f64 = self.variance.as_ref()?.iter().sum();
        if noise <= 0.0 {
            return None;
        }
        let eps = 1e-3;
        let (mut trace, mut trace2) = (0.0, 0.0);
        for k in 0..NOISE_PROBES {
            let delta = self.probe(k as u64)?;
            let shifted: Vec<f64> = self
                .rhs
                .iter()
                .zip(&delta)
                .map(|(r, d)| r + eps * d)
                .collect();
            let vs = solve(&shifted);
            let dv: Vec<f64> = vs.iter().zip(v).map(|(a, b)| (a - b) / eps).collect();
            let hd = self.apply(&dv);
            trace += hd.iter().zip(&delta).map(|(h, d)| h * d).sum::<f64>();
            trace2 += hd.iter().map(|h| h * h).sum::<f64>();
        }
        let k = NOISE_PROBES as f64;
        Some(NoiseCheck {
            residual: self.residual_norm2(v) / noise,
            trace: trace / (k * noise),
            trace2: trace2 / (k * noise),
            samples: self.rhs.len(),
        })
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
    pub fn scales(&self) -> ProblemScales {
        let ptb = self.adjoint(&self.rhs);
        let adjoint_inf = ptb.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let normal_norm = self.forward.normal_norm(self.pieces) / (self.op_scale * self.op_scale);
        ProblemScales {
            adjoint_inf,
            normal_norm,
        }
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

/// What a fit of T left against what the counting noise alone would leave, all as fractions of
/// the noise's total `tr C` (C the covariance of the rhs).
///
/// For an estimator with data-to-fit map H (locally linear), the residual of a fit to data
/// `m + e` (e the noise) has `E||r||^2 = ||(I - H) m||^2 + tr C - 2 tr(H C) + tr(H C H^T)`:
/// the noise less what the fit absorbed, plus the bias the prior causes. With no bias
/// `expected()` is its value.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NoiseCheck {
    /// `||rhs - P T||^2 / tr C`.
    pub residual: f64,
    /// `tr(H C) / tr C` (Hutchinson probes).
    pub trace: f64,
    /// `tr(H C H^T) / tr C` (the same probes).
    pub trace2: f64,
    /// Samples in the data.
    pub samples: usize,
}

impl NoiseCheck {
    /// The residual a fit without bias leaves, `1 - 2 tr(HC)/tr C + tr(HCH^T)/tr C`.
    pub fn expected(&self) -> f64 {
        1.0 - 2.0 * self.trace + self.trace2
    }

    /// The residual over its expectation without bias: 1 where the prior's bias is
    /// undetectable, above 1 by the bias.
    pub fn discrepancy(&self) -> f64 {
        self.residual / self.expected().max(1e-12)
    }

    /// The unbiased estimate of the fit's predictive risk `E||H(m + e) - m||^2 / tr C`
    /// (Mallows' C_L / SURE): `residual + 2 tr(HC)/tr C - 1`.
    pub fn risk(&self) -> f64 {
        self.residual + 2.0 * self.trace - 1.0
    }
}

/// Hutchinson probes per [`NoiseCheck`] (the same at every weight).
const NOISE_PROBES: usize = 3;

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

/// The scales relative weights are taken against, in the normalised variables.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ProblemScales {
    /// ||P^T b||_inf: the L1 and TV weights are fractions of it.
    pub adjoint_inf: f64,
    /// ||P^T P||_2: the Tikhonov weight is a fraction of it.
    pub normal_norm: f64,
}

/// The Tikhonov lambda of fixed weights (a discrepancy rule at scale 1).
fn tikhonov_lambda(problem: &LinearProblem<'_>, weights: Weights) -> f64 {
    match weights.at_scale(1.0) {
        Weights::Relative { tikhonov, .. } => tikhonov * problem.scales().normal_norm,
        _ => 0.1,
    }
}

/// `(P^T P + lambda I)^-1 P^T rhs` in the normalised variables.
fn tikhonov_solve(problem: &LinearProblem<'_>, lambda: f64, rhs: &[f64]) -> Vec<f64> {
    let (ny, nx) = problem.grid_dims();
    let extra = vec![lambda; ny * nx];
    let r = problem.adjoint(rhs);
    let zero = vec![0.0; ny * nx];
    problem.solve_normal(&r, &extra, &zero, 60)
}

/// Tikhonov solution T = (P^T P + lambda I)^-1 P^T b (eq. 2.24), physical units. A
/// discrepancy rule is resolved at scale 1 here; [`tikhonov_checked`] searches the scale.
pub fn tikhonov(problem: &LinearProblem<'_>, weights: Weights) -> Vec<f64> {
    let lambda = tikhonov_lambda(problem, weights);
    problem.unscale(tikhonov_solve(problem, lambda, &problem.rhs))
}

/// [`tikhonov`] with its [`NoiseCheck`] (when the problem has a noise model) and, for
/// [`Weights::Discrepancy`], the scale chosen from the data (`start`: where the search
/// begins, 1 if `None`).
pub fn tikhonov_checked(
    problem: &LinearProblem<'_>,
    weights: Weights,
    start: Option<f64>,
) -> (Vec<f64>, Option<WeightChoice>) {
    let lambda = tikhonov_lambda(problem, weights);
    let eval = |scale: f64| {
        let l = lambda * scale;
        let v = tikhonov_solve(problem, l, &problem.rhs);
        let check = problem.noise_check(&v, |r| tikhonov_solve(problem, l, r));
        (v, check)
    };
    let (v, choice) = match weights.rule().filter(|_| problem.variance.is_some()) {
        Some(rule) => match choose_scale(rule, start.unwrap_or(1.0), eval) {
            Some((v, c)) => (v, Some(c)),
            None => (tikhonov_solve(problem, lambda, &problem.rhs), None),
        },
        None => {
            let (v, check) = eval(1.0);
            (v, check.map(WeightChoice::fixed))
        }
    };
    (problem.unscale(v), choice)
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
    /// The weights the state was made with (so a warm start at other weights can rescale it).
    weights: Option<AdmmWeights>,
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

/// Resolves the weights for `problem` (a discrepancy rule at scale 1; [`admm_checked`]
/// searches its scale).
pub fn admm_weights(problem: &LinearProblem<'_>, weights: Weights) -> AdmmWeights {
    match weights.at_scale(1.0) {
        Weights::Relative { l1, tv, .. } => {
            let ProblemScales {
                adjoint_inf: inf,
                normal_norm: norm,
            } = problem.scales();
            let (lambda1, lambda2) = (l1 * inf, tv * inf);
            let g2 = lambda1 * lambda1 + 8.0 * lambda2 * lambda2;
            AdmmWeights {
                lambda1,
                lambda2,
                rho: (0.1 * norm / g2.max(1e-300)).max(1e-12),
            }
        }
        _ => AdmmWeights {
            lambda1: 8e-4,
            lambda2: 8e-7,
            rho: 1.0,
        },
    }
}

/// Conjugate-gradient steps per ADMM v-update when the normal operator is not circulant
/// (warm-started from the previous v, so a few suffice).
const ADMM_CG_ITERATIONS: usize = 3;

fn soft(x: f64, k: f64) -> f64 {
    x.signum() * (x.abs() - k).max(0.0)
}

/// G v = [lambda1 v; lambda2 D_x v; lambda2 D_y v] (periodic forward differences).
fn g_apply(w: AdmmWeights, ny: usize, nx: usize, v: &[f64]) -> Vec<f64> {
    let n = ny * nx;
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
}

/// G^T z.
fn gt_apply(w: AdmmWeights, ny: usize, nx: usize, z: &[f64]) -> Vec<f64> {
    let n = ny * nx;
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
}

/// `iterations` of Algorithm 1 on the normalised right-hand side `rhs`, from `st`.
fn admm_iterate(
    problem: &LinearProblem<'_>,
    w: AdmmWeights,
    rhs: &[f64],
    st: &mut AdmmState,
    iterations: usize,
) {
    let (ny, nx) = problem.grid_dims();
    let n = ny * nx;
    let lap = laplacian_symbol(ny, nx);
    let gtg: Vec<f64> = lap
        .iter()
        .map(|l| w.rho * (w.lambda1 * w.lambda1 + w.lambda2 * w.lambda2 * l))
        .collect();
    let ptb = problem.adjoint(rhs);
    for _ in 0..iterations {
        let zu: Vec<f64> = st.z.iter().zip(&st.u).map(|(a, b)| a - b).collect();
        let gtzu = gt_apply(w, ny, nx, &zu);
        let r: Vec<f64> = ptb.iter().zip(&gtzu).map(|(a, b)| a + w.rho * b).collect();
        st.v = problem.solve_normal(&r, &gtg, &st.v, ADMM_CG_ITERATIONS);
        let gv = g_apply(w, ny, nx, &st.v);
        for i in 0..3 * n {
            let x = gv[i] + st.u[i];
            st.z[i] = soft(x, 1.0 / w.rho);
            st.u[i] = x - st.z[i];
        }
    }
}

/// A state for the weights `to` from one made with the weights `from`: the split variable
/// scaled with G and the multiplier `rho u` kept (at a solution it is a subgradient of
/// `||z||_1`, which does not depend on the weights' scale).
fn rescale_state(st: &AdmmState, from: AdmmWeights, to: AdmmWeights) -> AdmmState {
    let n = st.v.len();
    let ratio = |a: f64, b: f64| if b != 0.0 { a / b } else { 1.0 };
    let (k1, k2) = (
        ratio(to.lambda1, from.lambda1),
        ratio(to.lambda2, from.lambda2),
    );
    let ku = ratio(from.rho, to.rho);
    AdmmState {
        v: st.v.clone(),
        z: st
            .z
            .iter()
            .enumerate()
            .map(|(i, z)| z * if i < n { k1 } else { k2 })
            .collect(),
        u: st
            .u
            .iter()
            .enumerate()
            .map(|(i, u)| u * ku * if i < n { k1 } else { k2 })
            .collect(),
        weights: Some(to),
    }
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
    let mut st = state.unwrap_or_else(|| {
        let v = problem.scale(init);
        let z = g_apply(w, ny, nx, &v);
        AdmmState {
            u: vec![0.0; z.len()],
            v,
            z,
            weights: Some(w),
        }
    });
    st.weights = Some(w);
    admm_iterate(problem, w, &problem.rhs, &mut st, iterations);
    (problem.unscale(st.v.clone()), st)
}

/// [`admm`] for a rule of weights, with its [`NoiseCheck`] (when the problem has a noise
/// model) and, for [`Weights::Discrepancy`], the scale chosen from the data (`start`: where
/// the search begins, 1 if `None`). Each scale tried runs `iterations` from the same start,
/// the previous state rescaled to its weights; the noise check runs them once more on
/// perturbed data.
pub fn admm_checked(
    problem: &LinearProblem<'_>,
    weights: Weights,
    init: &[f64],
    state: Option<AdmmState>,
    iterations: usize,
    start: Option<f64>,
) -> (Vec<f64>, AdmmState, Option<WeightChoice>) {
    let (ny, nx) = problem.grid_dims();
    let base = admm_weights(problem, weights);
    let start_state = state.unwrap_or_else(|| {
        let v = problem.scale(init);
        let z = g_apply(base, ny, nx, &v);
        AdmmState {
            u: vec![0.0; z.len()],
            v,
            z,
            weights: Some(base),
        }
    });
    let eval = |scale: f64| {
        let w = AdmmWeights {
            lambda1: base.lambda1 * scale,
            lambda2: base.lambda2 * scale,
            rho: base.rho / (scale * scale),
        };
        let from = start_state.weights.unwrap_or(w);
        let st0 = if from == w || !weights.from_data() {
            start_state.clone()
        } else {
            rescale_state(&start_state, from, w)
        };
        let mut st = st0.clone();
        admm_iterate(problem, w, &problem.rhs, &mut st, iterations);
        let check = problem.noise_check(&st.v, |r| {
            let mut s = st0.clone();
            admm_iterate(problem, w, r, &mut s, iterations);
            s.v
        });
        (st, check)
    };
    let (st, choice) = match weights.rule().filter(|_| problem.variance.is_some()) {
        Some(rule) => match choose_scale(rule, start.unwrap_or(1.0), &eval) {
            Some((st, c)) => (st, Some(c)),
            None => (eval(1.0).0, None),
        },
        None => {
            let (st, check) = eval(1.0);
            (st, check.map(WeightChoice::fixed))
        }
    };
    (problem.unscale(st.v.clone()), st, choice)
}

/// How the weights of a T solve were chosen, with the noise check of the solution returned.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WeightChoice {
    /// The common scale on the rule's relative fractions (1 for fixed weights).
    pub scale: f64,
    /// The noise check of the solution returned.
    pub check: NoiseCheck,
    /// Solves the choice spent (each with its perturbed twin for the check).
    pub evaluations: usize,
    /// Whether the rule's condition holds at `scale`; false when the search stopped at an end
    /// of its range (see [`SCALE_RANGE`]) or for fixed weights.
    pub met: bool,
}

impl WeightChoice {
    fn fixed(check: NoiseCheck) -> Self {
        WeightChoice {
            scale: 1.0,
            check,
            evaluations: 1,
            met: false,
        }
    }
}

/// The scales the data-driven rules search, as multiples of their fractions: the fractions
/// are the least weights (the rules only add regularisation where the noise asks for it; below
/// them the misfit of a wrong model, not the noise, would set the weights), at most 1000 x.
pub const SCALE_RANGE: (f64, f64) = (1.0, 1e3);

/// Which condition a data-driven rule solves for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Rule {
    /// `residual = expected`: the largest scale whose misfit the noise explains.
    Discrepancy,
    /// The least estimated predictive risk.
    Risk,
}

/// The scale of the weights by `rule`, searched on ln(scale) from `start` within
/// [`SCALE_RANGE`]: steps of x4 until the condition is bracketed, then bisection
/// (discrepancy) or golden section (risk) to a factor 1.2.
fn choose_scale<S>(
    rule: Rule,
    start: f64,
    mut eval: impl FnMut(f64) -> (S, Option<NoiseCheck>),
) -> Option<(S, WeightChoice)> {
    let (lo, hi) = (SCALE_RANGE.0.ln(), SCALE_RANGE.1.ln());
    let mut tried: Vec<(f64, S, NoiseCheck)> = Vec::new();
    let mut at = |x: f64, tried: &mut Vec<(f64, S, NoiseCheck)>| -> Option<f64> {
        let x = x.clamp(lo, hi);
        if let Some(t) = tried.iter().find(|t| (t.0 - x).abs() < 1e-9) {
            return Some(value(rule, &t.2));
        }
        let (st, c) = eval(x.exp());
        let c = c?;
        let v = value(rule, &c);
        tried.push((x, st, c));
        Some(v)
    };
    let step = 4f64.ln();
    let tol = 1.2f64.ln();
    let x0 = start.max(SCALE_RANGE.0).min(SCALE_RANGE.1).ln();
    let mut met = true;
    match rule {
        Rule::Discrepancy => {
            // g(x) = residual - expected rises with the weights
            let g0 = at(x0, &mut tried)?;
            let (mut a, mut b) = (x0, x0);
            if g0 > 0.0 {
                while a > lo {
                    a = (a - step).max(lo);
                    if at(a, &mut tried)? <= 0.0 {
                        break;
                    }
                    b = a;
                }
                met = at(a, &mut tried)? <= 0.0;
            } else {
                while b < hi {
                    b = (b + step).min(hi);
                    if at(b, &mut tried)? > 0.0 {
                        break;
                    }
                    a = b;
                }
                met = at(b, &mut tried)? > 0.0;
            }
            if met {
                while b - a > tol {
                    let m = 0.5 * (a + b);
                    if at(m, &mut tried)? <= 0.0 {
                        a = m;
                    } else {
                        b = m;
                    }
                }
            }
            // the largest scale tried whose misfit the noise explains (else the least)
            let best = tried
                .iter()
                .enumerate()
                .filter(|(_, t)| value(rule, &t.2) <= 0.0)
                .max_by(|x, y| x.1 .0.total_cmp(&y.1 .0))
                .or_else(|| {
                    tried
                        .iter()
                        .enumerate()
                        .min_by(|x, y| x.1 .0.total_cmp(&y.1 .0))
                })
                .map(|(i, _)| i)?;
            finish(tried, best, met)
        }
        Rule::Risk => {
            // a bracket (a, m, b) with f(m) below both ends, or an end of the range
            let f0 = at(x0, &mut tried)?;
            let fu = at(x0 + step, &mut tried)?;
            let (mut a, mut m, mut b, dir) = if fu < f0 {
                (x0, x0 + step, (x0 + 2.0 * step).min(hi), 1.0)
            } else {
                ((x0 - step).max(lo), x0, x0 + step, -1.0)
            };
            loop {
                let (fa, fm, fb) = (at(a, &mut tried)?, at(m, &mut tried)?, at(b, &mut tried)?);
                if fm <= fa && fm <= fb {
                    break;
                }
                let edge = if dir > 0.0 { b >= hi } else { a <= lo };
                if edge {
                    met = false;
                    break;
                }
                if dir > 0.0 {
                    (a, m, b) = (m, b, (b + step).min(hi));
                } else {
                    (a, m, b) = ((a - step).max(lo), a, m);
                }
            }
            if met {
                // golden section on [a, b] about m
                let r = 0.381_966;
                while b - a > tol {
                    let x = if m - a > b - m {
                        m - r * (m - a)
                    } else {
                        m + r * (b - m)
                    };
                    let (fx, fm) = (at(x, &mut tried)?, at(m, &mut tried)?);
                    if fx < fm {
                        if x < m {
                            b = m;
                        } else {
                            a = m;
                        }
                        m = x;
                    } else if x < m {
                        a = x;
                    } else {
                        b = x;
                    }
                }
            }
            let best = tried
                .iter()
                .enumerate()
                .min_by(|x, y| value(rule, &x.1 .2).total_cmp(&value(rule, &y.1 .2)))
                .map(|(i, _)| i)?;
            // a least risk at an end of the range is not a minimum
            let x = tried[best].0;
            met &= x > lo + 1e-9 && x < hi - 1e-9;
            finish(tried, best, met)
        }
    }
}

fn value(rule: Rule, c: &NoiseCheck) -> f64 {
    match rule {
        Rule::Discrepancy => c.residual - c.expected(),
        Rule::Risk => c.risk(),
    }
}

fn finish<S>(
    mut tried: Vec<(f64, S, NoiseCheck)>,
    best: usize,
    met: bool,
) -> Option<(S, WeightChoice)> {
    let evaluations = tried.len();
    let (x, st, check) = tried.swap_remove(best);
    Some((
        st,
        WeightChoice {
            scale: x.exp(),
            check,
            evaluations,
            met,
        },
    ))
}
