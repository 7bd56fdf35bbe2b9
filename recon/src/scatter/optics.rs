//! Optical constants of a homogeneous slab in the diffusion approximation.
//!
//! Conventions (docs/design.md 4.1, docs/physics-references.md A): lengths in mm, times in ps,
//! `D = 1/(3 (mu_a + mu_s'))`, `z0 = 1/mu_s'`, `c = c0/n`, extrapolated boundary `z_e = 2 A D`.

/// Speed of light in vacuum, mm/ps.
pub const C0_MM_PER_PS: f64 = 0.299_792_458;

/// Which boundary condition a slab kernel uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum KernelKind {
    /// Thesis eq. 2.7 with the lateral term corrected to rho^2 = x^2 + y^2: zero fluence on the
    /// physical faces, the four image terms m = 0, -1, no factor 1/2.
    Thesis,
    /// Extrapolated boundary z_e = 2 A D (Contini, Martelli, Zaccanti, Appl. Opt. 36, 4587,
    /// 1997), image pairs summed until they fall below a tolerance, Fick's-law flux (factor 1/2).
    Extrapolated,
}

/// How many image-source pairs the slab Green's functions sum.
///
/// Pair `m` holds the images at `z+_m = 2m (s + 2 z_e) + z_s` and `z-_m = z+_m - 2 (z_e + z_s)`
/// (see [`super::kernel`]). Seen from the exit face their nearest images lie at distances
/// `s - z_s`, `s + 2 z_e - z_s`, `3 s + 4 z_e - z_s`, `3 s + 6 z_e - z_s`, ... for
/// m = 0, 1, -1, 2, -2, ..., so a truncated sum takes the pairs in that order: P pairs are
/// `m = -((P - 1)/2) ..= P/2`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
#[non_exhaustive]
pub enum ImageTerms {
    /// Pairs are added until they fall below 1e-12 of the leading term over the whole time
    /// window (the number then depends on D, the thickness and the window).
    #[default]
    Converged,
    /// Exactly this many pairs, in the order above (values below 1 count as 1). Used by the
    /// extrapolated kernel; the thesis kernel always has its printed two pairs (m = 0, -1).
    Pairs(usize),
}

impl ImageTerms {
    /// "converged" or the number of pairs, for reports.
    pub fn describe(self) -> String {
        match self {
            ImageTerms::Converged => "converged".to_string(),
            ImageTerms::Pairs(p) => p.max(1).to_string(),
        }
    }
}

impl KernelKind {
    /// The name used in settings and reports.
    pub fn name(self) -> &'static str {
        match self {
            KernelKind::Thesis => "thesis",
            KernelKind::Extrapolated => "extrapolated",
        }
    }
}

/// Unpolarised Fresnel reflectance for light inside a medium of relative index `n_rel`
/// (inside / outside) hitting the face at angle `theta` from the normal.
fn fresnel_reflectance(n_rel: f64, theta: f64) -> f64 {
    let sin_t = n_rel * theta.sin();
    if sin_t >= 1.0 {
        return 1.0;
    }
    let cos_i = theta.cos();
    let cos_t = (1.0 - sin_t * sin_t).sqrt();
    let rs = (n_rel * cos_i - cos_t) / (n_rel * cos_i + cos_t);
    let rp = (n_rel * cos_t - cos_i) / (n_rel * cos_t + cos_i);
    0.5 * (rs * rs + rp * rp)
}

/// The boundary factor A(n) = (1 + R_eff)/(1 - R_eff) from the Fresnel integrals
/// R_phi = int 2 sin cos R_F, R_j = int 3 sin cos^2 R_F, R_eff = (R_phi + R_j)/(2 - R_phi + R_j)
/// (Haskell et al., JOSA A 11, 2727, 1994; docs/physics-references.md B.2: A(1.4) = 2.9485).
///
/// `n_rel` = n_inside / n_outside; A = 1 for index-matched faces.
pub fn boundary_factor_a(n_rel: f64) -> f64 {
    if (n_rel - 1.0).abs() < 1e-12 {
        return 1.0;
    }
    // Composite Simpson on [0, pi/2]; the integrand has a kink at the critical angle, so use
    // many panels (the result is stable to 1e-7 at 20000).
    let panels = 20_000;
    let h = std::f64::consts::FRAC_PI_2 / panels as f64;
    let (mut r_phi, mut r_j) = (0.0, 0.0);
    for i in 0..=panels {
        let th = i as f64 * h;
        let w = if i == 0 || i == panels {
            1.0
        } else if i % 2 == 1 {
            4.0
        } else {
            2.0
        };
        let rf = fresnel_reflectance(n_rel, th);
        let (s, c) = th.sin_cos();
        r_phi += w * 2.0 * s * c * rf;
        r_j += w * 3.0 * s * c * c * rf;
    }
    r_phi *= h / 3.0;
    r_j *= h / 3.0;
    let r_eff = (r_phi + r_j) / (2.0 - r_phi + r_j);
    (1.0 + r_eff) / (1.0 - r_eff)
}

/// Optical properties of the slab medium and the quantities derived from them.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Optics {
    /// Absorption coefficient, 1/mm.
    pub mu_a: f64,
    /// Reduced scattering coefficient, 1/mm.
    pub mu_s_prime: f64,
    /// Speed of light in the medium, mm/ps.
    pub c: f64,
    /// Boundary factor A (1 for the thesis kernel, which has no extrapolation length).
    pub a_factor: f64,
    /// Boundary condition.
    pub kind: KernelKind,
    /// How many image pairs the slab Green's functions sum.
    pub images: ImageTerms,
}

impl Optics {
    /// Builds the optics for a medium of index `n` with faces towards `n_outside`.
    pub fn new(mu_a: f64, mu_s_prime: f64, n: f64, n_outside: f64, kind: KernelKind) -> Self {
        let a_factor = match kind {
            KernelKind::Thesis => 1.0,
            KernelKind::Extrapolated => boundary_factor_a(n / n_outside),
        };
        Optics {
            mu_a,
            mu_s_prime,
            c: C0_MM_PER_PS / n,
            a_factor,
            kind,
            images: ImageTerms::Converged,
        }
    }

    /// The same medium with the image sum truncated (or converged) as `images` says.
    pub fn with_images(self, images: ImageTerms) -> Self {
        Optics { images, ..self }
    }

    /// The same medium with other coefficients (the boundary factor does not depend on them).
    pub fn with_coefficients(&self, mu_a: f64, mu_s_prime: f64) -> Self {
        Optics {
            mu_a,
            mu_s_prime,
            ..*self
        }
    }

    /// Diffusion coefficient D = 1/(3 (mu_a + mu_s')), mm.
    pub fn diffusion(&self) -> f64 {
        1.0 / (3.0 * (self.mu_a + self.mu_s_prime))
    }

    /// Depth of the equivalent isotropic source, z0 = 1/mu_s', mm.
    pub fn z0(&self) -> f64 {
        1.0 / self.mu_s_prime
    }

    /// Extrapolation length z_e = 2 A D (0 for the thesis kernel), mm.
    pub fn z_e(&self) -> f64 {
        match self.kind {
            KernelKind::Thesis => 0.0,
            KernelKind::Extrapolated => 2.0 * self.a_factor * self.diffusion(),
        }
    }

    /// Asymptotic decay rate of a slab of thickness `s` beyond absorption:
    /// pi^2 D c / (s + 2 z_e)^2, 1/ps (slowest mode of the 1-D diffusion equation between the
    /// extrapolated boundaries; docs/physics-references.md B.4).
    pub fn slab_decay_rate(&self, s: f64) -> f64 {
        let l = s + 2.0 * self.z_e();
        std::f64::consts::PI.powi(2) * self.diffusion() * self.c / (l * l)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn boundary_factor_matches_published_table() {
        // docs/physics-references.md B.2 (the Fresnel integrals).
        for (n, a) in [(1.33, 2.5154), (1.4, 2.9485), (1.44, 3.2117), (1.5, 3.6279)] {
            let got = boundary_factor_a(n);
            assert!((got - a).abs() < 2e-4, "A({n}) = {got}, table {a}");
        }
        assert_eq!(boundary_factor_a(1.0), 1.0);
    }

    #[test]
    fn derived_quantities_for_the_experiment_case() {
        // docs/physics-references.md B.2: n = 1.4, mu_s' = 2.3, mu_a = 0.008 -> D = 0.1444 mm,
        // z_e = 0.852 mm.
        let o = Optics::new(0.008, 2.3, 1.4, 1.0, KernelKind::Extrapolated);
        assert!((o.diffusion() - 0.1444).abs() < 1e-4);
        assert!((o.z_e() - 0.852).abs() < 1e-3);
        assert!((o.c - 0.21414).abs() < 1e-5);
    }
}
