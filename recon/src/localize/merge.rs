//! How close a second tag could hide inside a fitted one: the per-tag resolution figure
//! (`unresolved_within`) and the `possibly_merged` check.
//!
//! **The figure.** Split a fitted tag (position `o`, intensity `J`) into two tags of intensity
//! `J/2` each at `o + (d/2) u` and `o - (d/2) u`, `u` a unit direction and `d` the separation:
//! the same light and the same centroid. The predicted image changes by
//! `s(d) = mu_split(d) - mu`, which is even in `d`; its first term is `s ~ (d^2/8) T_u` with
//! `T_u = sum_ab u_a u_b H_ab` and `H_ab` the second derivatives of the tag's image in its
//! position. The K-tag model refitted to the split image absorbs what it can of `s` (a shift of
//! depth and intensity, a background change). The deviance left between the split (K+1-tag)
//! image and the refitted K-tag image, `D(d)`, is the noncentrality of the likelihood-ratio
//! statistic between K+1 and K tags: the deviance drop that splitting the tag is expected to
//! buy. BIC (docs/physics-references.md D.3, `order.rs`) adds the tag when the drop exceeds the
//! extra parameters' penalty `dp ln N` (`dp = 4`: position and intensity; 3 with a shared
//! laser-spot efficiency; `N` pixels), so the separation where `D(d) = dp ln N` is where K
//! selection starts to separate the pair: below it the expected evidence does not pay for the extra
//! tag. That separation, found by a bracketing root search (bisection safeguarded) on the model's
//! own predicted images, is the figure.
//!
//! K selection compares the split with every K-tag model it may choose, so the fit's tags with
//! each richer background offered compete too, for their own extra penalty: the tag is split
//! only once `D_m(d) + (p_m - p) ln N` reaches `dp ln N` for every such model `m`, and the figure
//! is the largest of their separations. This matters along the line of sight, where a constant
//! background absorbs much of a split. Poorer backgrounds already lost to the fit's on the data;
//! floor variants are not followed (their albedo is bounded at zero).
//!
//! To leading order the refit removes the projection of `s` on the model's tangent space in the
//! Fisher metric, so `D(d) ~ (d^4/64) Q(u)` with `Q(u) = |P_perp T_u|^2_w` (`w_p = 1/mu_p` for
//! Poisson counts, `1/sigma^2` for least squares): the figure shrinks as `photons^(-1/4)` (`D`
//! is proportional to the photon count at a fixed image shape). `Q` is a quartic form in `u`
//! over the six projected templates `P_perp H_ab`, which gives every direction's leading-order
//! figure at once.
//!
//! **Directions.** The reported figure is along the direction the data constrain least for a
//! split, the minimum of `Q` on the unit sphere (for a tag in front of a planar wall: along the
//! line of sight, where a second tag changes the spot's profile but hardly its centroid or
//! size). Along it the split is followed with the exact refit (Fisher scoring of the K-tag model
//! on the split image), which matters there because the image is strongly curved in depth: 0.19
//! m with the refit against 0.14 m with its linearisation, for a tag 0.3 m deep on 24 x 24
//! pixels at 1e6 photons. A split is only followed while both halves stay
//! in front of the wall and within the hidden volume's diagonal; when its deviance stays below
//! the penalty that far there is no figure (the tag is too faint to say).
//!
//! **Neighbours.** A tag of a fit with K >= 2 tags (free intensities) does not report its own
//! split: for a pair the fit resolved, the question is how close the two could come before K
//! selection merges them, and a split along the line of sight of one of them answers another
//! one (issue 17: 0.56-0.68 m reported for a pair resolved 0.2 m apart). Its figure is the
//! separation at which it and its nearest neighbour become indistinguishable, computed from the
//! full K-tag model with every other parameter free: the pair (`o_a`, `J_a`; `o_b`, `J_b`) is
//! merged into one tag of light `J_a + J_b` at its centroid `(J_a o_a + J_b o_b)/(J_a + J_b)`
//! in the (K-1)-tag model (the other tags, background and albedos as fitted), and that tag is
//! split along the pair's axis with the pair's intensity ratio (the fraction `w = J_a/(J_a +
//! J_b)` at `+(1 - w) d`, the rest at `-w d`; to leading order `D = (w (1 - w)/2)^2 d^4 Q(u)`),
//! so that the split at the fitted spacing is the fitted pair. The refit of the (K-1)-tag model
//! to each split image moves every parameter (the neighbours', the merged tag's, the background)
//! in the Fisher metric of the whole model: the tag's position with the others marginalised.
//! The separation where the deviance left reaches `dp ln N` is the figure, and the reported
//! direction is the pair's axis. A pair the fit resolved at spacing `s` had a deviance gain
//! above the penalty, so its figure is below `s` unless the noise split it (the spacing study
//! in `recon/tests/localize.rs`); a pair it merged leaves one tag whose own figure, along its
//! weakest direction, is above the pair's spacing. Known miss: a pair along the line of sight
//! just below its figure is fitted as one tag nearer the wall than the pair's centroid (the near
//! tag's spot dominates), whose figure is smaller than the pair's (0.128 m against 0.148 m at
//! 0.8 of the figure, 0.3 m deep on 24 x 24 pixels at 1e6 photons). With a shared laser-spot
//! efficiency each tag keeps its own split.
//!
//! **The check.** A merged pair leaves the shape of `P_perp T_u` in the residual `r = y - mu`
//! of the fit. Its matched filter `z_u = <r, w P_perp T_u> / sqrt(Q(u))` is a standard normal
//! under the one-tag hypothesis (the residual's covariance is `diag(mu) = w^-1` projected off
//! the tangent space, so `Var <r, w P_perp T_u> = Q(u)` for Poisson counts) and has mean
//! `(d/d_u)^2 sqrt(dp ln N)` for a pair `d` apart along `u`, `d_u` the leading-order figure of
//! the check's templates. These are projected off the tangent space of the richest background
//! offered, so that background light the fit's own background left over (less than that
//! background's penalty, or K selection would have chosen it) is not taken for a merge.
//! It is one-sided: a split adds light in the shape of `T_u`. It is evaluated along
//! [`N_DIRECTIONS`] directions: the wall frame's axes, the six diagonals `(e_a +- e_b)/sqrt 2`
//! (their `u u^T` span every symmetric 3 x 3 matrix, so any split's template is a combination of
//! theirs) and the figure's direction; see [`Z_MERGED`].

use super::linalg::solve_spd;
use super::lm::{self, NoiseModel};
use super::model::{dot, norm, sub, Background, Brightness, TagModel, Vec3, Wall};
use super::order::LocalizeOptions;
use super::synth::Tag;
use super::LocalizeError;

/// One-sided threshold of the merge statistic `max_u z_u`: a tag is flagged
/// [`ConfidenceIssue::PossiblyMerged`](super::ConfidenceIssue::PossiblyMerged) above it.
///
/// Family-wise false-alarm probability `Phi(-3) = 1.35e-3` per tag (the usual 3 sigma),
/// Bonferroni over the [`N_DIRECTIONS`] directions: `1.35e-4` each, and
/// `Phi^-1(1 - 1.35e-4) = 3.64`. (The ten statistics share one residual and are correlated, so
/// the true rate is lower.) This can fail both ways: a single tag's noise trips it about once in
/// 740 tags, and a pair closer than `sqrt(3.64 / sqrt(dp ln N))` of the check's leading-order
/// figure along its direction (0.85 of it on 24 x 24 pixels) is expected to stay below it. When K
/// selection is free, a pair that trips it is usually split by K selection instead; the flag
/// speaks when K is capped (`max_tags`) or the pair sits just below the figure.
pub const Z_MERGED: f64 = 3.64;

/// Number of split directions of the merge check (module docs).
pub const N_DIRECTIONS: usize = 10;

/// Relative precision of the figure: far below what it means (its scale is set by a penalty and
/// a noise level; the deviance at the figure is known to `4 x 0.1 % = 0.4 %`, a hundredth of
/// the likelihood-ratio statistic's standard deviation `sqrt(2 (dp + 2 D))` there), and tight
/// enough to test the `d^4` law.
const ROOT_REL: f64 = 1e-3;

/// Most images per root search (each a split image and its refit); it converges in a handful.
const ROOT_STEPS: usize = 60;

/// Fisher-scoring steps of the refit of the K-tag model to a split image: the split is a small
/// change, so two or three converge (the loop stops once a step is predicted to gain little).
const REFIT_STEPS: usize = 8;

/// Step of the forward differences of the gradient that give the templates, as a fraction of
/// the tag's depth: truncation error `~ 1e-3` of the template (`~ 3e-4` of the figure, which
/// goes as its fourth root), rounding error `~ 1e-16 / 1e-3`, both negligible.
const TEMPLATE_STEP: f64 = 1e-3;

/// The resolution figure of one tag.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Resolution {
    /// The separation below which a split along [`direction`](Self::direction) is not expected
    /// to be selected; `None` when it never reaches the penalty (or the information is
    /// singular).
    pub within: Option<f64>,
    /// The direction the data constrain least for a split.
    pub direction: Option<Vec3>,
    /// `max_u z_u` over the check's directions, when a residual was given.
    pub merge_z: Option<f64>,
}

/// The six projected second-derivative templates of one tag (order xx, yy, zz, xy, xz, yz) and
/// their Fisher Gram matrix.
struct Templates {
    perp: Vec<Vec<f64>>,
    gram: [[f64; 6]; 6],
}

impl Templates {
    /// Coefficients of `T_u` in the basis `H_xx, H_yy, H_zz, H_xy, H_xz, H_yz`.
    fn coefficients(u: Vec3) -> [f64; 6] {
        [
            u[0] * u[0],
            u[1] * u[1],
            u[2] * u[2],
            2.0 * u[0] * u[1],
            2.0 * u[0] * u[2],
            2.0 * u[1] * u[2],
        ]
    }

    /// `Q(u) = |P_perp T_u|^2_w`.
    fn q(&self, u: Vec3) -> f64 {
        let v = Self::coefficients(u);
        let mut q = 0.0;
        for i in 0..6 {
            for j in 0..6 {
                q += v[i] * self.gram[i][j] * v[j];
            }
        }
        q
    }

    /// The unit direction minimising `Q` (the figure's direction): the best of a Fibonacci grid
    /// on the half sphere (`u` and `-u` are the same split), refined by a shrinking pattern
    /// search.
    fn weakest(&self) -> Vec3 {
        const GRID: usize = 400;
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        let mut best = ([0.0, 0.0, 1.0], f64::INFINITY);
        for i in 0..GRID {
            let z = 1.0 - (i as f64 + 0.5) / GRID as f64;
            let r = (1.0 - z * z).sqrt();
            let phi = golden * i as f64;
            let u = [r * phi.cos(), r * phi.sin(), z];
            let q = self.q(u);
            if q < best.1 {
                best = (u, q);
            }
        }
        let mut step = 0.1;
        while step > 1e-4 {
            let mut moved = false;
            for a in 0..3 {
                for sign in [-1.0, 1.0] {
                    let mut u = best.0;
                    u[a] += sign * step;
                    let l = norm(u);
                    let u = [u[0] / l, u[1] / l, u[2] / l];
                    let q = self.q(u);
                    if q < best.1 {
                        best = (u, q);
                        moved = true;
                    }
                }
            }
            if !moved {
                step *= 0.5;
            }
        }
        // One sign convention: the largest component positive.
        let u = best.0;
        let a = (0..3)
            .max_by(|&i, &j| u[i].abs().total_cmp(&u[j].abs()))
            .unwrap_or(2);
        if u[a] < 0.0 {
            [-u[0], -u[1], -u[2]]
        } else {
            u
        }
    }

    /// The leading-order figure along `u` for a split giving the fraction `w` of the light to
    /// one half: `D = (w (1 - w) / 2)^2 d^4 Q(u)` (`d^4/64` for equal halves) equals the
    /// penalty.
    fn leading_figure(&self, u: Vec3, penalty: f64, w: f64) -> Option<f64> {
        let q = self.q(u) * (0.5 * w * (1.0 - w)).powi(2);
        (q > 0.0 && q.is_finite()).then(|| (penalty / q).powf(0.25))
    }
}

/// A K-tag model that competes with the fit as an explanation of a split image: the fit itself
/// or the fit's tags with a richer background, at the fit (the extra coefficients zero, so the
/// same image).
struct Alternative {
    model: TagModel,
    theta: Vec<f64>,
    /// Jacobian at `theta`, parameter-major (`np x n`).
    jac: Vec<f64>,
    /// `J^T diag(w) J`.
    fisher: Vec<f64>,
    /// Its BIC penalty over the fit's, `(p' - p) ln N`.
    extra: f64,
}

/// The fitted model at its estimate, ready to split any of its tags.
pub(crate) struct SplitProbe<'a> {
    wall: &'a Wall,
    noise: NoiseModel,
    /// The model image at the fit.
    mu: Vec<f64>,
    n: usize,
    /// Fisher weights per pixel.
    w: Vec<f64>,
    /// The fit first, then the fit's tags with each richer background offered.
    alternatives: Vec<Alternative>,
    /// One tag, no background, free intensity, the fit's footprints (and reflector terms).
    unit: TagModel,
    /// The fit's reflector albedos (empty without reflector terms).
    albedos: Vec<f64>,
    positions: Vec<Vec3>,
    intensities: Vec<f64>,
    /// `dp ln N`.
    penalty: f64,
    /// Largest separation followed.
    limit: f64,
    /// Fraction of the tag's light given to the half split along `+u` (1/2: equal halves).
    weight: f64,
}

impl<'a> SplitProbe<'a> {
    /// `model` at `theta`, fitted with `options` (its backgrounds, floor and hidden volume).
    /// `sigma2` is the residual variance of a least-squares fit (ignored for Poisson).
    ///
    /// K selection compares the split (K+1 tags) with every K-tag model it may choose, so the
    /// fit's tags with a richer background of `options.backgrounds` compete too: a background
    /// term can absorb part of a split (a constant absorbs much of a split along the line of
    /// sight) for its own penalty. Poorer backgrounds already lost to the fit's on the data, and
    /// the floor variants are not followed (their albedo is bounded at zero).
    pub(crate) fn new(
        wall: &'a Wall,
        model: &TagModel,
        theta: &[f64],
        sigma2: f64,
        options: &LocalizeOptions,
    ) -> Result<Self, LocalizeError> {
        let noise = options.noise;
        let n = model.n_pixels();
        let np = model.n_params();
        let ln_n = (n as f64).ln();
        let mut mu = vec![0.0; n];
        let mut jac = vec![0.0; n * np];
        model.evaluate_with_jacobian(theta, &mut mu, &mut jac);
        let w = super::order::fisher_weights(&mu, noise, sigma2);
        let mut fisher = vec![0.0; np * np];
        lm::weighted_gram(&jac, n, np, &w, &mut fisher);
        let mut alternatives = vec![Alternative {
            model: model.clone(),
            theta: theta.to_vec(),
            jac: jac.clone(),
            fisher,
            extra: 0.0,
        }];
        let mut richer: Vec<Background> = options
            .backgrounds
            .iter()
            .copied()
            .filter(|b| b.n_terms() > model.background().n_terms())
            .collect();
        richer.sort();
        richer.dedup();
        for bg in richer {
            let mut m = TagModel::new(wall, model.k(), bg, model.brightness(), model.subpixel())?;
            if model.has_floor() {
                m = m.with_terms(model.terms().clone())?;
            }
            let off = model.background_offset();
            let mut t = theta[..off].to_vec();
            t.extend_from_slice(model.background_coefficients(theta));
            t.resize(m.n_params(), 0.0);
            let p = m.n_params();
            // The image is the fit's (the new coefficients are zero), and so are the Jacobian's
            // columns but the background's, which are the basis functions.
            let mut jac_m = jac[..off * n].to_vec();
            let nb = bg.n_terms();
            let basis = bg.basis_matrix(wall.rows(), wall.cols());
            for c in 0..nb {
                jac_m.extend((0..n).map(|q| basis[q * nb + c]));
            }
            let mut fisher_m = vec![0.0; p * p];
            lm::weighted_gram(&jac_m, n, p, &w, &mut fisher_m);
            alternatives.push(Alternative {
                extra: (p - np) as f64 * ln_n,
                model: m,
                theta: t,
                jac: jac_m,
                fisher: fisher_m,
            });
        }
        let mut unit = TagModel::new(
            wall,
            1,
            Background::None,
            Brightness::Free,
            model.subpixel(),
        )?;
        let albedos = model.albedos(theta).to_vec();
        if model.has_floor() {
            unit = unit.with_terms(model.terms().clone())?;
        }
        // The K+1 model has one more position, and one more intensity unless brightness is a
        // shared laser-spot efficiency.
        let dp = 3 + usize::from(matches!(model.brightness(), Brightness::Free));
        let v = options.volume;
        let limit = norm([
            v.max[0] - v.min[0],
            v.max[1] - v.min[1],
            v.max[2] - v.min[2],
        ]);
        Ok(Self {
            wall,
            noise,
            mu,
            n,
            w,
            alternatives,
            unit,
            albedos,
            positions: model.positions(theta),
            intensities: model.intensities(theta),
            penalty: dp as f64 * ln_n,
            limit,
            weight: 0.5,
        })
    }

    /// The Fisher information of the fit (`n_params x n_params`, row-major), as
    /// [`fisher_information`](super::fisher_information) gives it.
    pub(crate) fn fisher(&self) -> &[f64] {
        &self.alternatives[0].fisher
    }

    /// The image of one tag at `o` with intensity `j` (with its second bounces when the model
    /// has reflector terms).
    fn tag_image(&self, o: Vec3, j: f64, out: &mut [f64]) {
        let mut theta = vec![o[0], o[1], o[2], j];
        theta.extend_from_slice(&self.albedos);
        self.unit.evaluate(&theta, out);
    }

    /// `a + t u`.
    fn shifted(a: Vec3, t: f64, u: Vec3) -> Vec3 {
        [a[0] + t * u[0], a[1] + t * u[1], a[2] + t * u[2]]
    }

    /// The tag's depth, the length scale of its image.
    fn depth(&self, tag: usize) -> f64 {
        self.wall.clearance(self.positions[tag]).max(1e-4)
    }

    /// `s(d)`: the tag of position and intensity `centre` split along unit `u`, less `whole`,
    /// the fitted tag's own image.
    fn split_change(
        &self,
        centre: (Vec3, f64),
        u: Vec3,
        d: f64,
        whole: &[f64],
        scratch: &mut [f64],
        out: &mut [f64],
    ) {
        let (o, j) = centre;
        // The halves keep the tag's light and centroid: `w J` at `o + (1 - w) d u`, `(1 - w) J`
        // at `o - w d u`.
        let w = self.weight;
        self.tag_image(Self::shifted(o, (1.0 - w) * d, u), w * j, out);
        self.tag_image(Self::shifted(o, -w * d, u), (1.0 - w) * j, scratch);
        for (v, (a, w)) in out.iter_mut().zip(scratch.iter().zip(whole)) {
            *v += a - w;
        }
    }

    /// Projects `s` off the tangent space of `alt` in the Fisher metric (in place); `None`
    /// when its information is singular.
    fn project(&self, alt: &Alternative, s: &mut [f64]) -> Option<()> {
        let n = self.n;
        let np = alt.model.n_params();
        let b: Vec<f64> = (0..np)
            .map(|a| {
                let col = &alt.jac[a * n..(a + 1) * n];
                (0..n).map(|p| col[p] * self.w[p] * s[p]).sum()
            })
            .collect();
        let delta = solve_spd(&alt.fisher, np, &b)?;
        for (a, da) in delta.iter().enumerate() {
            let col = &alt.jac[a * n..(a + 1) * n];
            s.iter_mut().zip(col).for_each(|(v, c)| *v -= c * da);
        }
        Some(())
    }

    /// `<a, w b>`.
    fn inner(&self, a: &[f64], b: &[f64]) -> f64 {
        (0..self.n).map(|p| a[p] * self.w[p] * b[p]).sum()
    }

    /// The second-derivative templates of `tag` (order xx, yy, zz, xy, xz, yz): forward
    /// differences of the model's analytic position gradient, `H_ab = (D_ab + D_ba) / 2` with
    /// `D_ab = (d_a mu(o + e e_b) - d_a mu(o)) / e`.
    fn raw_templates(&self, tag: usize) -> Vec<Vec<f64>> {
        let n = self.n;
        let (o, j) = (self.positions[tag], self.intensities[tag]);
        let e = TEMPLATE_STEP * self.depth(tag);
        let np = self.unit.n_params();
        let mut mu = vec![0.0; n];
        let mut gradient = |at: Vec3| -> Vec<f64> {
            let mut theta = vec![at[0], at[1], at[2], j];
            theta.extend_from_slice(&self.albedos);
            let mut jac = vec![0.0; n * np];
            self.unit.evaluate_with_jacobian(&theta, &mut mu, &mut jac);
            jac.truncate(3 * n);
            jac
        };
        let g0 = gradient(o);
        let shifted: Vec<Vec<f64>> = (0..3)
            .map(|b| {
                let mut at = o;
                at[b] += e;
                gradient(at)
            })
            .collect();
        // D_ab: column a of the gradient at o + e e_b.
        let d = |a: usize, b: usize, p: usize| (shifted[b][a * n + p] - g0[a * n + p]) / e;
        [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)]
            .iter()
            .map(|&(a, b)| (0..n).map(|p| 0.5 * (d(a, b, p) + d(b, a, p))).collect())
            .collect()
    }

    /// `raw` projected off the tangent space of `alt`, with the Gram matrix.
    fn templates(&self, alt: &Alternative, raw: &[Vec<f64>]) -> Option<Templates> {
        let mut h = raw.to_vec();
        for t in &mut h {
            self.project(alt, t)?;
        }
        let mut gram = [[0.0; 6]; 6];
        for a in 0..6 {
            for b in a..6 {
                let v = self.inner(&h[a], &h[b]);
                gram[a][b] = v;
                gram[b][a] = v;
            }
        }
        Some(Templates { perp: h, gram })
    }

    /// `D` exactly: the deviance between the split image `mu + s` and the model of `alt`
    /// refitted to it (Fisher scoring from the fit, or from `offset`, the refit's parameter
    /// change at a nearby separation, when that starts lower); the refit's parameter change is
    /// written over `offset`. `None` when the curvature is singular.
    fn deviance(&self, alt: &Alternative, s: &[f64], offset: &mut [f64]) -> Option<f64> {
        let n = self.n;
        let np = alt.model.n_params();
        let target: Vec<f64> = self.mu.iter().zip(s).map(|(m, d)| m + d).collect();
        // Deviance per unit of cost: the cost is half the Poisson deviance, or half the residual
        // sum of squares.
        let per_cost = match self.noise {
            NoiseModel::Poisson => 2.0,
            NoiseModel::Gaussian => 2.0 * self.w[0],
        };
        // Refit until a step is predicted to gain less deviance than this: far below the
        // penalty it is compared with (and below the root search's precision, 0.4 % of it).
        let tol = 1e-3 * self.penalty / per_cost;
        let mut theta = alt.theta.clone();
        let mut mu = self.mu.clone();
        let mut jac = alt.jac.clone();
        let mut cost = lm::cost(self.noise, &target, &mu);
        let mut trial: Vec<f64> = theta.iter().zip(&*offset).map(|(t, o)| t + o).collect();
        let mut trial_mu = vec![0.0; n];
        let mut trial_jac = vec![0.0; n * np];
        if offset.iter().any(|v| *v != 0.0) {
            alt.model
                .evaluate_with_jacobian(&trial, &mut trial_mu, &mut trial_jac);
            let c = lm::cost(self.noise, &target, &trial_mu);
            if c < cost {
                cost = c;
                std::mem::swap(&mut theta, &mut trial);
                std::mem::swap(&mut mu, &mut trial_mu);
                std::mem::swap(&mut jac, &mut trial_jac);
            }
        }
        let mut g = vec![0.0; np];
        let mut h = vec![0.0; np * np];
        for _ in 0..REFIT_STEPS {
            lm::normal_equations(self.noise, &target, &mu, &jac, np, &mut g, &mut h);
            let minus_g: Vec<f64> = g.iter().map(|v| -v).collect();
            let delta = solve_spd(&h, np, &minus_g)?;
            // The quadratic model's decrease, g^T H^-1 g / 2.
            let predicted = 0.5 * minus_g.iter().zip(&delta).map(|(a, b)| a * b).sum::<f64>();
            // (A NaN prediction stops too.)
            if predicted.is_nan() || predicted <= tol {
                break;
            }
            // Halve a step that does not lower the cost.
            let mut step = 1.0;
            let mut improved = false;
            for _ in 0..8 {
                for a in 0..np {
                    trial[a] = theta[a] + step * delta[a];
                }
                alt.model
                    .evaluate_with_jacobian(&trial, &mut trial_mu, &mut trial_jac);
                let c = lm::cost(self.noise, &target, &trial_mu);
                if c < cost {
                    improved = true;
                    cost = c;
                    std::mem::swap(&mut theta, &mut trial);
                    std::mem::swap(&mut mu, &mut trial_mu);
                    std::mem::swap(&mut jac, &mut trial_jac);
                    break;
                }
                step *= 0.5;
            }
            if !improved {
                break;
            }
        }
        for (o, (t, t0)) in offset.iter_mut().zip(theta.iter().zip(&alt.theta)) {
            *o = t - t0;
        }
        let deviance = per_cost * cost;
        deviance.is_finite().then_some(deviance)
    }

    /// The largest separation along `u` for which both halves stay in front of the wall and
    /// within the limit.
    fn max_separation(&self, tag: usize, u: Vec3) -> f64 {
        let along = dot(u, self.wall.mean_normal()).abs();
        let clearance = self.wall.clearance(self.positions[tag]);
        if along > 1e-12 {
            // Half the separation along the normal must stay below the clearance.
            self.limit.min(0.999 * 2.0 * clearance / along)
        } else {
            self.limit
        }
    }

    /// The separation along unit `u` where the exact `D` of `alt` reaches the penalty less
    /// its extra penalty, from the first guess `start`; `None` when it does not within
    /// [`max_separation`](Self::max_separation) or the curvature is singular.
    ///
    /// Bracketing root search on `ln D(ln d) = ln(penalty)`: steps by the local power law
    /// (`D ~ d^4` to start with, then the slope between the bracket's ends; exact for a power
    /// law, so it converges in a few images), bisecting `ln d` whenever a step would leave the
    /// bracket.
    fn exact_along(&self, alt: &Alternative, tag: usize, u: Vec3, start: f64) -> Option<f64> {
        let n = self.n;
        let budget = self.penalty - alt.extra;
        if budget.is_nan() || budget <= 0.0 {
            return None;
        }
        let (mut s, mut scratch, mut whole) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        self.tag_image(self.positions[tag], self.intensities[tag], &mut whole);
        // The refit's parameter change, carried from one separation to the next scaled by
        // (d'/d)^2 (the split changes the image by ~d^2).
        let mut offset = vec![0.0; alt.model.n_params()];
        let mut last_d: Option<f64> = None;
        let centre = (self.positions[tag], self.intensities[tag]);
        let mut deviance_at = |d: f64| {
            if let Some(l) = last_d {
                let f = (d / l).powi(2);
                offset.iter_mut().for_each(|v| *v *= f);
            }
            last_d = Some(d);
            self.split_change(centre, u, d, &whole, &mut scratch, &mut s);
            self.deviance(alt, &s, &mut offset)
        };
        let dmax = self.max_separation(tag, u);
        if dmax.is_nan() || dmax <= 0.0 {
            return None;
        }
        let target = budget.ln();
        let mut x = start.min(dmax).ln();
        // (ln d, ln D) with D below (lo) and at or above (hi) the budget.
        let mut lo: Option<(f64, f64)> = None;
        let mut hi: Option<(f64, f64)> = None;
        for _ in 0..ROOT_STEPS {
            let dev = deviance_at(x.exp())?;
            // A vanishing change (rounding at tiny d) counts as far below the budget.
            let y = if dev > 0.0 { dev.ln() } else { target - 40.0 };
            if y < target {
                lo = Some((x, y));
            } else {
                hi = Some((x, y));
            }
            let slope = match (lo, hi) {
                (Some(l), Some(h)) if h.0 > l.0 && h.1 > l.1 => (h.1 - l.1) / (h.0 - l.0),
                _ => 4.0,
            };
            if (y - target).abs() <= slope * ROOT_REL {
                return Some(x.exp());
            }
            let mut next = x + (target - y) / slope;
            match (lo, hi) {
                (Some(l), Some(h)) => {
                    if h.0 - l.0 <= ROOT_REL {
                        return Some(h.0.exp());
                    }
                    if !(next > l.0 && next < h.0) {
                        next = 0.5 * (l.0 + h.0);
                    }
                }
                (Some(_), None) => {
                    // Still below: past dmax there is nothing to find.
                    if x >= dmax.ln() {
                        return None;
                    }
                    next = next.min(dmax.ln());
                }
                _ => {}
            }
            x = next;
        }
        None
    }

    /// Per competing alternative (those whose extra penalty is below the tag's), its projected
    /// templates and the budget `penalty - extra` its deviance must reach.
    fn competitors(&self, raw: &[Vec<f64>]) -> Option<Vec<(usize, Templates, f64)>> {
        let mut out = Vec::new();
        for (i, alt) in self.alternatives.iter().enumerate() {
            let budget = self.penalty - alt.extra;
            if budget > 0.0 {
                out.push((i, self.templates(alt, raw)?, budget));
            }
        }
        Some(out)
    }

    /// The figure along `u` given the competitors: the largest of their separations (K
    /// selection splits the tag only once the split beats every K-tag alternative), the
    /// leading order choosing which one is followed exactly. `None` when one never gets there.
    fn figure(&self, tag: usize, u: Vec3, competitors: &[(usize, Templates, f64)]) -> Option<f64> {
        let mut best: Option<(usize, f64)> = None;
        for (i, t, budget) in competitors {
            let d = t.leading_figure(u, *budget, self.weight)?;
            if best.is_none_or(|b| d > b.1) {
                best = Some((*i, d));
            }
        }
        let (i, start) = best?;
        self.exact_along(&self.alternatives[i], tag, u, start)
    }

    /// The figure of `tag` along unit `u`.
    pub(crate) fn along(&self, tag: usize, u: Vec3) -> Option<f64> {
        let raw = self.raw_templates(tag);
        let competitors = self.competitors(&raw)?;
        self.figure(tag, u, &competitors)
    }

    /// The figure of `tag` along the direction the data constrain least and, given the fit's
    /// residual `y - mu`, the merge statistic.
    pub(crate) fn assess(&self, tag: usize, residual: Option<&[f64]>) -> Resolution {
        self.assess_with(tag, residual, true)
    }

    /// [`assess`](Self::assess), computing the figure only when `with_figure` (the merge
    /// statistic needs only its direction).
    fn assess_with(&self, tag: usize, residual: Option<&[f64]>, with_figure: bool) -> Resolution {
        let none = Resolution {
            within: None,
            direction: None,
            merge_z: None,
        };
        let raw = self.raw_templates(tag);
        let Some(competitors) = self.competitors(&raw) else {
            return none;
        };
        // The weakest direction of each competitor, the one with the largest leading figure.
        let mut weakest: Option<(Vec3, f64)> = None;
        for (_, t, budget) in &competitors {
            let u = t.weakest();
            let d = t
                .leading_figure(u, *budget, self.weight)
                .unwrap_or(f64::INFINITY);
            if weakest.is_none_or(|w| d > w.1) {
                weakest = Some((u, d));
            }
        }
        let Some((u, _)) = weakest else {
            return none;
        };
        let within = if with_figure {
            self.figure(tag, u, &competitors)
        } else {
            None
        };
        // The check's templates are projected off the richest alternative: what any background
        // offered could explain is not evidence of a merge.
        let merge_z = residual.and_then(|r| {
            let richest = self.alternatives.last()?;
            let t = self.templates(richest, &raw)?;
            let c: Vec<f64> = t.perp.iter().map(|h| self.inner(r, h)).collect();
            let s = std::f64::consts::FRAC_1_SQRT_2;
            let mut dirs = vec![
                [1.0, 0.0, 0.0],
                [0.0, 1.0, 0.0],
                [0.0, 0.0, 1.0],
                [s, s, 0.0],
                [s, -s, 0.0],
                [s, 0.0, s],
                [s, 0.0, -s],
                [0.0, s, s],
                [0.0, s, -s],
            ];
            dirs.push(u);
            dirs.iter()
                .filter_map(|&d| {
                    let v = Templates::coefficients(d);
                    let q = t.q(d);
                    let num: f64 = v.iter().zip(&c).map(|(v, c)| v * c).sum();
                    let z = num / q.sqrt();
                    (q > 0.0 && z.is_finite()).then_some(z)
                })
                .max_by(f64::total_cmp)
        });
        Resolution {
            within,
            direction: Some(u),
            merge_z,
        }
    }
}

/// The resolution figure of every tag of a fit (`model` at `theta`, its probe `probe`) and,
/// given the residual, the merge statistic (module docs, "Neighbours").
///
/// A tag alone (K = 1, or a shared laser-spot efficiency) gets the figure of its own split
/// along the direction the data constrain least. A tag with neighbours gets the separation at
/// which it and its nearest neighbour would no longer be told apart: the pair merged into one
/// tag (their light at their centroid, every other parameter of the K-tag model as fitted), the
/// merged model's split along the pair's axis with the pair's intensity ratio, every parameter
/// of the (K-1)-tag model free in the refit.
pub(crate) fn resolutions(
    wall: &Wall,
    model: &TagModel,
    theta: &[f64],
    probe: &SplitProbe<'_>,
    sigma2: f64,
    options: &LocalizeOptions,
    residual: Option<&[f64]>,
) -> Result<Vec<Resolution>, LocalizeError> {
    let k = model.k();
    let with_neighbours = k >= 2 && matches!(model.brightness(), Brightness::Free);
    if !with_neighbours {
        return Ok((0..k).map(|j| probe.assess(j, residual)).collect());
    }
    let positions = model.positions(theta);
    // Per pair of tags (lower index first), its figure and axis.
    let mut pairs: Vec<((usize, usize), PairFigure)> = Vec::new();
    let mut out = Vec::with_capacity(k);
    for j in 0..k {
        let i = (0..k)
            .filter(|&i| i != j)
            .min_by(|&a, &b| {
                norm(sub(positions[a], positions[j]))
                    .total_cmp(&norm(sub(positions[b], positions[j])))
            })
            .unwrap_or(j);
        let key = (i.min(j), i.max(j));
        let pair = match pairs.iter().find(|p| p.0 == key) {
            Some(p) => p.1,
            None => {
                let f = pair_figure(wall, model, theta, sigma2, options, key.0, key.1)?;
                pairs.push((key, f));
                f
            }
        };
        let own = probe.assess_with(j, residual, false);
        out.push(Resolution {
            within: pair.map(|p| p.0),
            direction: pair.map(|p| p.1).or(own.direction),
            merge_z: own.merge_z,
        });
    }
    Ok(out)
}

/// A pair's figure and axis, `None` when the split never reaches the penalty.
type PairFigure = Option<(f64, Vec3)>;

/// The separation along their axis at which tags `a` and `b` of the fit would merge: their
/// light and centroid as one tag of the (K-1)-tag model (everything else as fitted), split
/// along the axis with their intensity ratio until the expected deviance of the split reaches
/// the penalty of the extra tag (module docs). With the axis (sign convention of
/// [`Templates::weakest`]); `None` when the split never gets there.
fn pair_figure(
    wall: &Wall,
    model: &TagModel,
    theta: &[f64],
    sigma2: f64,
    options: &LocalizeOptions,
    a: usize,
    b: usize,
) -> Result<PairFigure, LocalizeError> {
    let k = model.k();
    let positions = model.positions(theta);
    let intensities = model.intensities(theta);
    let (ja, jb) = (intensities[a].max(0.0), intensities[b].max(0.0));
    let total = ja + jb;
    let axis = sub(positions[a], positions[b]);
    let spacing = norm(axis);
    if !(total > 0.0 && spacing > 0.0 && spacing.is_finite()) {
        return Ok(None);
    }
    let u = [axis[0] / spacing, axis[1] / spacing, axis[2] / spacing];
    let centroid = [
        (ja * positions[a][0] + jb * positions[b][0]) / total,
        (ja * positions[a][1] + jb * positions[b][1]) / total,
        (ja * positions[a][2] + jb * positions[b][2]) / total,
    ];
    let mut merged = TagModel::new(
        wall,
        k - 1,
        model.background(),
        Brightness::Free,
        model.subpixel(),
    )?;
    if model.has_floor() {
        merged = merged.with_terms(model.terms().clone())?;
    }
    let others: Vec<usize> = (0..k).filter(|&t| t != a && t != b).collect();
    let mut m = Vec::with_capacity(merged.n_params());
    for &t in &others {
        m.extend_from_slice(&positions[t]);
    }
    m.extend_from_slice(&centroid);
    m.extend(others.iter().map(|&t| intensities[t]));
    m.push(total);
    m.extend_from_slice(model.albedos(theta));
    m.extend_from_slice(model.background_coefficients(theta));
    let mut probe = SplitProbe::new(wall, &merged, &m, sigma2, options)?;
    // Tag `a` is the half along +u: the fraction ja / total of the light.
    probe.weight = ja / total;
    let along = probe.along(k - 2, u);
    let c = (0..3)
        .max_by(|&i, &j| u[i].abs().total_cmp(&u[j].abs()))
        .unwrap_or(2);
    let u = if u[c] < 0.0 { [-u[0], -u[1], -u[2]] } else { u };
    Ok(along.map(|d| (d, u)))
}

/// The resolution figure of every tag of a known scene with Poisson counts, as
/// [`localize`](super::localize) with `options` would report it for a fit that found exactly
/// these tags with this background: the separation below which a second tag of equal
/// intensity, splitting the tag's light, is not expected to be separated by K selection (module
/// docs). Intensities and background coefficients are in image units (at the photon budget),
/// like [`cramer_rao`](super::crb::cramer_rao). With `direction`, the split is along it
/// (normalised); without, along the direction the data constrain least.
///
/// `None` for a tag means the split does not reach the penalty within the hidden volume's
/// diagonal (or in front of the wall), or the Fisher information is singular.
pub fn unresolved_within(
    wall: &Wall,
    tags: &[Tag],
    background: Background,
    coefficients: &[f64],
    options: &LocalizeOptions,
    direction: Option<Vec3>,
) -> Result<Vec<Option<f64>>, LocalizeError> {
    if coefficients.len() != background.n_terms() {
        return Err(LocalizeError::ShapeMismatch {
            what: "background coefficients",
            expected: background.n_terms(),
            found: coefficients.len(),
        });
    }
    let u = match direction {
        Some(u) => {
            let l = norm(u);
            if !(l > 0.0 && l.is_finite()) {
                return Err(LocalizeError::InvalidOption {
                    name: "direction",
                    reason: format!("{u:?}; give a non-zero, finite direction"),
                });
            }
            Some([u[0] / l, u[1] / l, u[2] / l])
        }
        None => None,
    };
    let model = TagModel::new(
        wall,
        tags.len(),
        background,
        Brightness::Free,
        options.subpixel,
    )?;
    let mut theta = Vec::with_capacity(model.n_params());
    for t in tags {
        theta.extend_from_slice(&t.position);
    }
    theta.extend(tags.iter().map(|t| t.intensity));
    theta.extend_from_slice(coefficients);
    let mut poisson = options.clone();
    poisson.noise = NoiseModel::Poisson;
    let probe = SplitProbe::new(wall, &model, &theta, 1.0, &poisson)?;
    match u {
        Some(u) => Ok((0..tags.len()).map(|j| probe.along(j, u)).collect()),
        None => Ok(
            resolutions(wall, &model, &theta, &probe, 1.0, &poisson, None)?
                .into_iter()
                .map(|r| r.within)
                .collect(),
        ),
    }
}
