//! Slab Green's functions of the diffusion approximation by the method of images, with their
//! analytic derivatives in mu_s' and mu_a.
//!
//! Each function is split into a laterally integrated temporal factor and a unit-integral lateral
//! Gaussian of variance q/2 with q = 4 D c t:
//!
//! `K(x, y, t) = F(t) * exp(-(x^2 + y^2)/q) / (pi q)`.
//!
//! For a slab of thickness `s` with a source at depth `z_s` the image sources sit at
//! `z+_m = 2m (s + 2 z_e) + z_s` and `z-_m = 2m (s + 2 z_e) - 2 z_e - z_s`
//! (Contini et al. 1997, eq. 36; docs/physics-references.md B.1). The exit flux at `z = s` is
//!
//! `F(t) = f (4 pi D c)^(-1/2) t^(-3/2) exp(-mu_a c t) sum_m [u+ e^(-u+^2/q) - u- e^(-u-^2/q)]`,
//! `u± = s - z±_m`, with `f = 1/2` (Fick's law) for the extrapolated kernel and `f = 1` for the
//! thesis kernel (eq. 2.7 as printed, m = 0, -1 only, z_e = 0, z_s = z0). The lateral factor of
//! eq. 2.7 is taken with rho^2 = x^2 + y^2 (docs/design.md 4.1, correction 1; Patterson et al. 1989).
//!
//! The fluence (times c) inside the slab at depth `z` is
//! `Phi(t) = c (4 pi D c t)^(-1/2) exp(-mu_a c t) sum_m [e^(-(z - z+_m)^2/q) - e^(-(z - z-_m)^2/q)]`.

use super::optics::{ImageTerms, KernelKind, Optics};

/// A value with its derivatives in mu_s' and mu_a (1/mm).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Grad3 {
    /// The value.
    pub v: f64,
    /// Derivative with respect to mu_s'.
    pub d_musp: f64,
    /// Derivative with respect to mu_a.
    pub d_mua: f64,
}

impl Grad3 {
    /// A constant (zero derivatives).
    pub fn constant(v: f64) -> Self {
        Grad3 {
            v,
            d_musp: 0.0,
            d_mua: 0.0,
        }
    }
}

/// Where the isotropic source of a slab Green's function sits.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum SourceDepth {
    /// At z0 = 1/mu_s' below the entry face: a collimated beam entering the slab.
    Z0,
    /// At a fixed depth in mm (a source inside the slab, e.g. on the mask plane).
    Fixed(f64),
}

/// Relative size below which image terms are dropped ([`ImageTerms::Converged`]).
pub const IMAGE_TOLERANCE: f64 = 1e-12;

/// A slab Green's function: thickness, source depth and medium.
#[derive(Clone, Debug)]
pub struct SlabGreen {
    optics: Optics,
    thickness: f64,
    source: SourceDepth,
    /// Image pairs m in `m_lo..=m_hi`.
    m_lo: i32,
    m_hi: i32,
    /// Prefactor f of the exit flux.
    flux_factor: f64,
}

impl SlabGreen {
    /// A Green's function for times up to `t_max_ps`: with [`ImageTerms::Converged`] the
    /// image sum is converged (pairs below [`IMAGE_TOLERANCE`] dropped) over that window; with
    /// [`ImageTerms::Pairs`] it holds exactly that many pairs (extrapolated kernel only; the
    /// thesis kernel is its printed m = 0, -1).
    pub fn new(optics: Optics, thickness: f64, source: SourceDepth, t_max_ps: f64) -> Self {
        let (m_lo, m_hi, flux_factor) = match (optics.kind, optics.images) {
            (KernelKind::Thesis, _) => (-1, 0, 1.0),
            (KernelKind::Extrapolated, ImageTerms::Pairs(p)) => {
                let p = p.clamp(1, 1 << 20) as i32;
                (-((p - 1) / 2), p / 2, 0.5)
            }
            (KernelKind::Extrapolated, _) => {
                let q_max = 4.0 * optics.diffusion() * optics.c * t_max_ps.max(1.0);
                let period = thickness + 2.0 * optics.z_e();
                let reach = (thickness * thickness + q_max * (1.0 / IMAGE_TOLERANCE).ln()).sqrt();
                let m = ((reach / period + 1.0) / 2.0).ceil() as i32 + 1;
                (-m, m, 0.5)
            }
        };
        SlabGreen {
            optics,
            thickness,
            source,
            m_lo,
            m_hi,
            flux_factor,
        }
    }

    /// Number of image pairs summed.
    pub fn image_pairs(&self) -> usize {
        (self.m_hi - self.m_lo + 1) as usize
    }

    /// q = 4 D c t with its derivatives.
    pub fn q(&self, t: f64) -> Grad3 {
        let o = &self.optics;
        let d = o.diffusion();
        let dd = -3.0 * d * d; // dD/dmu_s' = dD/dmu_a
        Grad3 {
            v: 4.0 * d * o.c * t,
            d_musp: 4.0 * dd * o.c * t,
            d_mua: 4.0 * dd * o.c * t,
        }
    }

    /// Image positions z+_m, z-_m and their derivatives, for each m.
    fn images(&self) -> impl Iterator<Item = (Grad3, Grad3)> + '_ {
        let o = &self.optics;
        let d = o.diffusion();
        let dd = -3.0 * d * d;
        let ze = o.z_e();
        let dze = if ze > 0.0 { 2.0 * o.a_factor * dd } else { 0.0 };
        let (zs, dzs_musp) = match self.source {
            SourceDepth::Z0 => (o.z0(), -1.0 / (o.mu_s_prime * o.mu_s_prime)),
            SourceDepth::Fixed(z) => (z, 0.0),
        };
        let s = self.thickness;
        (self.m_lo..=self.m_hi).map(move |m| {
            let m = m as f64;
            let plus = Grad3 {
                v: 2.0 * m * (s + 2.0 * ze) + zs,
                d_musp: 4.0 * m * dze + dzs_musp,
                d_mua: 4.0 * m * dze,
            };
            let minus = Grad3 {
                v: 2.0 * m * (s + 2.0 * ze) - 2.0 * ze - zs,
                d_musp: (4.0 * m - 2.0) * dze - dzs_musp,
                d_mua: (4.0 * m - 2.0) * dze,
            };
            (plus, minus)
        })
    }

    /// Common prefactor exp(-mu_a c t) D^(-1/2) derivative: d ln P = -dD/(2D) - dmu_a c t.
    fn log_prefactor_derivs(&self, t: f64) -> (f64, f64) {
        let o = &self.optics;
        let d = o.diffusion();
        let dd = -3.0 * d * d;
        let dlog_d = -dd / (2.0 * d);
        (dlog_d, dlog_d - o.c * t)
    }

    /// Laterally integrated exit flux F(t) at z = thickness (photons per ps per source photon).
    pub fn exit_flux(&self, t: f64) -> Grad3 {
        if t <= 0.0 {
            return Grad3::default();
        }
        let o = &self.optics;
        let q = self.q(t);
        let s = self.thickness;
        let (mut b, mut db_s, mut db_a) = (0.0, 0.0, 0.0);
        let mut term = |z: Grad3, sign: f64| {
            let u = s - z.v;
            let e = (-u * u / q.v).exp();
            let du_dz = -1.0;
            let coef_u = e * (1.0 - 2.0 * u * u / q.v) * du_dz;
            let coef_q = e * u * u * u / (q.v * q.v);
            b += sign * u * e;
            db_s += sign * (coef_u * z.d_musp + coef_q * q.d_musp);
            db_a += sign * (coef_u * z.d_mua + coef_q * q.d_mua);
        };
        for (zp, zm) in self.images() {
            term(zp, 1.0);
            term(zm, -1.0);
        }
        let p = self.flux_factor
            * (4.0 * std::f64::consts::PI * o.diffusion() * o.c).powf(-0.5)
            * t.powf(-1.5)
            * (-o.mu_a * o.c * t).exp();
        let (dl_s, dl_a) = self.log_prefactor_derivs(t);
        Grad3 {
            v: p * b,
            d_musp: p * (dl_s * b + db_s),
            d_mua: p * (dl_a * b + db_a),
        }
    }

    /// Laterally integrated fluence rate c * phi(z, t) at depth `z` inside the slab.
    pub fn fluence(&self, z_obs: f64, t: f64) -> Grad3 {
        if t <= 0.0 {
            return Grad3::default();
        }
        let o = &self.optics;
        let q = self.q(t);
        let (mut b, mut db_s, mut db_a) = (0.0, 0.0, 0.0);
        let mut term = |z: Grad3, sign: f64| {
            let u = z_obs - z.v;
            let e = (-u * u / q.v).exp();
            let coef_u = e * 2.0 * u / q.v; // d e/du * du/dz with du/dz = -1
            let coef_q = e * u * u / (q.v * q.v);
            b += sign * e;
            db_s += sign * (coef_u * z.d_musp + coef_q * q.d_musp);
            db_a += sign * (coef_u * z.d_mua + coef_q * q.d_mua);
        };
        for (zp, zm) in self.images() {
            term(zp, 1.0);
            term(zm, -1.0);
        }
        let p = o.c
            * (4.0 * std::f64::consts::PI * o.diffusion() * o.c * t).powf(-0.5)
            * (-o.mu_a * o.c * t).exp();
        let (dl_s, dl_a) = self.log_prefactor_derivs(t);
        Grad3 {
            v: p * b,
            d_musp: p * (dl_s * b + db_s),
            d_mua: p * (dl_a * b + db_a),
        }
    }

    /// The full kernel K(rho, t) at lateral distance `rho` (mm): exit flux per mm^2 per ps.
    pub fn exit_flux_at(&self, rho: f64, t: f64) -> f64 {
        if t <= 0.0 {
            return 0.0;
        }
        let q = self.q(t).v;
        self.exit_flux(t).v * (-rho * rho / q).exp() / (std::f64::consts::PI * q)
    }
}

/// A pixel's weight and its derivative in the Gaussian's width ([`pixel_weight`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PixelWeight {
    /// The fraction of the Gaussian in the pixel.
    pub weight: f64,
    /// Its derivative in q.
    pub d_dq: f64,
}

/// Fraction of a unit-integral 1-D Gaussian exp(-x^2/q)/sqrt(pi q) that falls in the pixel
/// `[(l - 1/2) p, (l + 1/2) p]`, and its derivative in q.
pub fn pixel_weight(l: f64, pitch: f64, q: f64) -> PixelWeight {
    let sq = q.sqrt();
    let (ap, am) = ((l + 0.5) * pitch, (l - 0.5) * pitch);
    let w = 0.5 * (libm::erf(ap / sq) - libm::erf(am / sq));
    let k = -0.5 / std::f64::consts::PI.sqrt() * q.powf(-1.5);
    let dw = k * (ap * (-ap * ap / q).exp() - am * (-am * am / q).exp());
    PixelWeight {
        weight: w,
        d_dq: dw,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fd<F: Fn(Optics) -> f64>(o: Optics, f: F) -> (f64, f64) {
        let h_s = 1e-6 * o.mu_s_prime;
        let h_a = 1e-6 * o.mu_a.max(1e-3);
        let ds = (f(o.with_coefficients(o.mu_a, o.mu_s_prime + h_s))
            - f(o.with_coefficients(o.mu_a, o.mu_s_prime - h_s)))
            / (2.0 * h_s);
        let da = (f(o.with_coefficients(o.mu_a + h_a, o.mu_s_prime))
            - f(o.with_coefficients(o.mu_a - h_a, o.mu_s_prime)))
            / (2.0 * h_a);
        (ds, da)
    }

    fn close(a: f64, b: f64, rel: f64) -> bool {
        (a - b).abs() <= rel * a.abs().max(b.abs()) + 1e-300
    }

    #[test]
    fn derivatives_match_finite_differences() {
        for kind in [KernelKind::Thesis, KernelKind::Extrapolated] {
            let o = Optics::new(0.01, 1.0, 1.4, 1.0, kind);
            for src in [SourceDepth::Z0, SourceDepth::Fixed(8.0)] {
                for t in [150.0, 400.0, 1500.0] {
                    let g = |o: Optics| SlabGreen::new(o, 16.0, src, 4000.0);
                    let f = g(o).exit_flux(t);
                    let (ds, da) = fd(o, |o| g(o).exit_flux(t).v);
                    assert!(
                        close(f.d_musp, ds, 1e-5),
                        "{kind:?} {src:?} t={t}: {} vs {ds}",
                        f.d_musp
                    );
                    assert!(
                        close(f.d_mua, da, 1e-5),
                        "{kind:?} {src:?} t={t}: {} vs {da}",
                        f.d_mua
                    );
                    let f = g(o).fluence(8.0, t);
                    let (ds, da) = fd(o, |o| g(o).fluence(8.0, t).v);
                    assert!(close(f.d_musp, ds, 1e-5), "fluence {kind:?} t={t}");
                    assert!(close(f.d_mua, da, 1e-5), "fluence {kind:?} t={t}");
                }
            }
        }
    }

    /// The factorised kernel equals eq. 2.7 (lateral term corrected) evaluated term by term.
    #[test]
    fn thesis_kernel_equals_its_printed_formula() {
        let (mua, musp, n, d) = (0.01, 2.0, 1.0, 15.0);
        let o = Optics::new(mua, musp, n, 1.0, KernelKind::Thesis);
        let g = SlabGreen::new(o, d, SourceDepth::Z0, 3000.0);
        let (dd, z0, c) = (1.0 / (3.0 * (mua + musp)), 1.0 / musp, o.c);
        for t in [200.0, 767.0, 2500.0] {
            for rho in [0.0, 3.0, 10.0] {
                let q = 4.0 * dd * c * t;
                let e = |z: f64| z * (-z * z / q).exp();
                let direct = (4.0 * std::f64::consts::PI * dd * c).powf(-1.5)
                    * t.powf(-2.5)
                    * (-mua * c * t).exp()
                    * (-rho * rho / q).exp()
                    * (e(d - z0) - e(d + z0) + e(3.0 * d - z0) - e(3.0 * d + z0));
                assert!(
                    close(g.exit_flux_at(rho, t), direct, 1e-12),
                    "t={t} rho={rho}"
                );
            }
        }
    }

    /// Peak times quoted in docs/physics-references.md B.1 for the thesis simulation case (30 mm,
    /// mu_s' = 2, mu_a = 0.01, n = 1): 767 ps with the 4-term zero-boundary kernel, 789 ps with the
    /// extrapolated boundary (A = 1).
    #[test]
    fn peak_times_match_reference_values() {
        for (kind, peak) in [
            (KernelKind::Thesis, 767.0),
            (KernelKind::Extrapolated, 789.0),
        ] {
            let o = Optics::new(0.01, 2.0, 1.0, 1.0, kind);
            let g = SlabGreen::new(o, 30.0, SourceDepth::Z0, 3000.0);
            let (mut best, mut tbest) = (0.0, 0.0);
            for i in 1..30000 {
                let t = i as f64 * 0.1;
                let v = g.exit_flux_at(0.0, t);
                if v > best {
                    best = v;
                    tbest = t;
                }
            }
            assert!(
                (tbest - peak).abs() < 1.5,
                "{kind:?}: peak {tbest} ps, reference {peak}"
            );
        }
    }

    /// Time-integrated transmittance of a non-absorbing slab from the steady 1-D diffusion
    /// equation with extrapolated boundaries: (z0 + z_e)/(s + 2 z_e).
    #[test]
    fn total_transmittance_matches_steady_state_closed_form() {
        let o = Optics::new(0.0, 1.0, 1.4, 1.0, KernelKind::Extrapolated);
        let s = 16.0;
        let g = SlabGreen::new(o, s, SourceDepth::Z0, 400_000.0);
        let dt = 0.5;
        let total: f64 = (1..800_000)
            .map(|i| g.exit_flux(i as f64 * dt).v * dt)
            .sum();
        let expected = (o.z0() + o.z_e()) / (s + 2.0 * o.z_e());
        assert!(close(total, expected, 2e-3), "{total} vs {expected}");
    }

    #[test]
    fn lateral_integral_of_full_kernel_is_the_temporal_factor() {
        let o = Optics::new(0.008, 2.3, 1.4, 1.0, KernelKind::Extrapolated);
        let g = SlabGreen::new(o, 13.0, SourceDepth::Z0, 3000.0);
        let t = 900.0;
        // radial quadrature of K(rho, t) 2 pi rho d rho
        let dr = 0.01;
        let integral: f64 = (0..20000)
            .map(|i| {
                let r = (i as f64 + 0.5) * dr;
                g.exit_flux_at(r, t) * 2.0 * std::f64::consts::PI * r * dr
            })
            .sum();
        assert!(close(integral, g.exit_flux(t).v, 1e-6));
    }

    /// Exit flux of the extrapolated-boundary slab from its eigenmode series, independent of
    /// the image sum (the two are Poisson-summation duals): with zero fluence at z = -z_e and
    /// z = s + z_e, L = s + 2 z_e and k_n = n pi / L,
    /// `Phi(z, t) = c e^(-mu_a c t) (2/L) sum_n sin(k_n (z_s + z_e)) sin(k_n (z + z_e)) e^(-k_n^2 D c t)`
    /// and the flux is `F = -D dPhi/dz` at z = s.
    fn eigen_exit_flux(o: &Optics, s: f64, zs: f64, t: f64) -> f64 {
        let (d, ze) = (o.diffusion(), o.z_e());
        let l = s + 2.0 * ze;
        let sum: f64 = (1..=400)
            .map(|n| {
                let k = n as f64 * std::f64::consts::PI / l;
                k * (k * (zs + ze)).sin() * (k * (s + ze)).cos() * (-k * k * d * o.c * t).exp()
            })
            .sum();
        -d * o.c * (2.0 / l) * (-o.mu_a * o.c * t).exp() * sum
    }

    /// The contribution of image pair m to the exit flux, written out from Contini et al.
    /// (1997) eq. 36 for a source at z0: `p [u+ e^(-u+^2/q) - u- e^(-u-^2/q)]` with
    /// `u+ = s (1 - 2m) - 4 m z_e - z0`, `u- = s (1 - 2m) - (4m - 2) z_e + z0` and
    /// `p = (1/2) (4 pi D c)^(-1/2) t^(-3/2) e^(-mu_a c t)`.
    fn pair(o: &Optics, s: f64, m: f64, t: f64) -> f64 {
        let (d, ze, z0) = (o.diffusion(), o.z_e(), o.z0());
        let q = 4.0 * d * o.c * t;
        let p = 0.5
            * (4.0 * std::f64::consts::PI * d * o.c).powf(-0.5)
            * t.powf(-1.5)
            * (-o.mu_a * o.c * t).exp();
        let up = s * (1.0 - 2.0 * m) - 4.0 * m * ze - z0;
        let um = s * (1.0 - 2.0 * m) - (4.0 * m - 2.0) * ze + z0;
        p * (up * (-up * up / q).exp() - um * (-um * um / q).exp())
    }

    /// The image-pair count: converged and generous truncations equal the eigenmode series;
    /// each added pair is the next one in the order m = 0, 1, -1, 2, ...; one pair fails at
    /// late times by a derived amount; and the count a Green's function reports is the one it
    /// summed. Thin slab (4 mm, mu_s' = 1/mm, n = 1.4 in air: z_e = 1.95 mm, L = 7.9 mm), where
    /// the late-time image sum converges slowest.
    #[test]
    fn truncated_image_sums_against_the_eigenmode_series() {
        let o = Optics::new(0.01, 1.0, 1.4, 1.0, KernelKind::Extrapolated);
        let s = 4.0;
        let g = |images| SlabGreen::new(o.with_images(images), s, SourceDepth::Z0, 4000.0);
        let converged = g(ImageTerms::Converged);
        assert!(converged.image_pairs() > 20, "{}", converged.image_pairs());
        for p in [1, 2, 3, 7, 41] {
            assert_eq!(g(ImageTerms::Pairs(p)).image_pairs(), p);
        }
        // Enough pairs: the image sum is the eigenmode series. Image terms of size ~p * L
        // cancel to F, which at 1 ns is ~1e-4 of them, so double precision leaves ~1e-12.
        for t in [100.0, 300.0, 1000.0] {
            let e = eigen_exit_flux(&o, s, o.z0(), t);
            for f in [
                converged.exit_flux(t).v,
                g(ImageTerms::Pairs(41)).exit_flux(t).v,
            ] {
                assert!(close(f, e, 1e-9), "t={t}: {f} vs eigenmodes {e}");
            }
        }
        // Each added pair is the next in the order m = 0, 1, -1, 2, -2 (differences of sums
        // are exact to the sums' rounding, ~1e-15 of them).
        for t in [150.0, 600.0] {
            let mut prev = 0.0_f64;
            for (p, m) in [(1, 0.0), (2, 1.0), (3, -1.0), (4, 2.0), (5, -2.0)] {
                let f = g(ImageTerms::Pairs(p)).exit_flux(t).v;
                let want = pair(&o, s, m, t);
                let tol = 1e-9 * want.abs() + 1e-13 * f.abs().max(prev.abs());
                assert!(
                    (f - prev - want).abs() <= tol,
                    "t={t} P={p}: {} vs {want}",
                    f - prev
                );
                prev = f;
            }
        }
        // One pair at a late time (t = 2 ns, q = 4 D c t = 566 mm^2 > u^2): the pair m = 0 is a
        // dipole of separation u- - u+ = 2 (z_e + z0), which only the omitted images cancel.
        // Expanding u e^(-u^2/q) = u - u^3/q + u^5/(2 q^2) - ... (alternating and decreasing
        // for u^2 < q), F_1 / p = (u+ - u-) - (u+^3 - u-^3)/q to within (u+^5 + u-^5)/(2 q^2):
        // here -5.9 + 1.20 = -4.7 (+- 0.09), a negative flux, while the true flux is e^-22 of
        // the early one (slowest mode k_1^2 D c t = 22). So one pair is off by +4.7 p.
        let t = 2000.0;
        let (d, ze, z0) = (o.diffusion(), o.z_e(), o.z0());
        let q = 4.0 * d * o.c * t;
        let p = 0.5
            * (4.0 * std::f64::consts::PI * d * o.c).powf(-0.5)
            * t.powf(-1.5)
            * (-o.mu_a * o.c * t).exp();
        let (up, um) = (s - z0, s + 2.0 * ze + z0);
        let series = (up - um) - (up.powi(3) - um.powi(3)) / q;
        let bound = (up.powi(5) + um.powi(5)) / (2.0 * q * q);
        let one = g(ImageTerms::Pairs(1)).exit_flux(t).v;
        let full = converged.exit_flux(t).v;
        assert!(
            ((one - full) / p - series).abs() < bound + 1e-6,
            "{} vs {series} +- {bound}",
            (one - full) / p
        );
        assert!(one < 0.0 && full > 0.0 && full < 1e-6 * one.abs());
    }

    #[test]
    fn pixel_weights_sum_to_one_and_differentiate() {
        let q = 7.3;
        let s: f64 = (-40..=40)
            .map(|l| pixel_weight(l as f64, 1.5, q).weight)
            .sum();
        assert!((s - 1.0).abs() < 1e-12);
        let h = 1e-6;
        let dw = pixel_weight(2.0, 1.5, q).d_dq;
        let fdw = (pixel_weight(2.0, 1.5, q + h).weight - pixel_weight(2.0, 1.5, q - h).weight)
            / (2.0 * h);
        assert!(close(dw, fdw, 1e-6));
    }
}
