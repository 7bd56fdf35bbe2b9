//! Forward models of a slab with a thin mask T inside, as affine maps of T.
//!
//! Every model is written as `u(T) = base(t) + L[z(T)]`, where `L` is a lateral convolution
//! per time bin with a transfer spectrum ([`Spectrum`]) and `z(T) = g + s * embed(T)` is an
//! image on the lateral domain (`base = 0`, `s = 1` for both models here; the affine form is kept
//! for models with a laterally uniform part):
//!
//! - **Thesis** (eq. 2.8): `m = [(I * K1) . T] * K2 * irf`. The mask plane is the exit face of a
//!   slab of thickness d1 and the entry face of a second slab d2. `g` = the sheet beyond the
//!   field of view (1 if clear, 0 if opaque).
//! - **Full slab**: `m(k, t) = H_thesis(k, t) * M_s(t) / H_thesis(0, t)`: the thesis's lateral
//!   transfer per time bin, with its temporal envelope replaced by the full-slab (thickness
//!   d1 + d2) exit flux `M_s * irf`. With T = 1 it equals the full slab exactly (docs/design.md 4.1);
//!   with T = 0 it is dark; it stays linear in T and non-negative. The first-order
//!   absorbing-sheet (Born) alternative `M_s - alpha [Phi_d1 . (1 - T)] * G_d1` was evaluated
//!   and rejected: the time-integrated fluence on the mask plane grows relative to the exit flux
//!   (Phi * G / M_s rises from 2 at 0 ns to 60 at 3 ns on the 2 x 8 mm slab, mu_s' = 1/mm), so
//!   no single alpha keeps an opaque region dark without driving the model negative.
//!   Which model a scene needs is decided on Monte Carlo data.
//! - **Perforated sheet** ([`super::sheet`]): the sheet as a sink on the plane z = d1 of the full
//!   slab, every crossing counted; exact for every uniform sheet (T = 1 the full slab, T = 0
//!   dark), first order in the mask's departure from its mean Tm, which the [`Forward`] holds
//!   (`base` is then the mean sheet's response less Tm times the k = 0 transfer).
//!
//! Units: a plane wave of one photon per pixel area; responses are photons per ps per pixel
//! (the unknown source amplitude multiplies them).

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use realfft::num_complex::Complex64;

use super::fft2::{conjugate_index, Fft2};
use super::grid::{Grid, Lateral, Outside};
use super::illum::{self, IllumPieces, Illumination};
use super::kernel::{Grad3, SlabGreen, SourceDepth};
use super::optics::{ImageTerms, KernelKind, Optics};
use super::transfer::{Component, Need, SampledKernel, Spectrum, TimeFft};
use super::{black_sheet, sheet};

/// Which forward model.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum ModelKind {
    /// The thesis's two-half-slab model, eq. 2.8.
    Thesis,
    /// Full-slab Green's functions with the opaque mask as an absorbing sheet.
    FullSlab,
    /// A thin absorbing sheet with holes inside the full slab, every crossing of the sheet
    /// plane counted ([`super::sheet`]): the mean sheet exactly, the mask's departure from it
    /// to first order.
    PerforatedSheet,
}

impl ModelKind {
    /// Every model, simplest first.
    pub const ALL: [ModelKind; 3] = [
        ModelKind::FullSlab,
        ModelKind::Thesis,
        ModelKind::PerforatedSheet,
    ];

    /// The name used in settings and reports.
    pub fn name(self) -> &'static str {
        match self {
            ModelKind::Thesis => "thesis",
            ModelKind::FullSlab => "full-slab",
            ModelKind::PerforatedSheet => "perforated-sheet",
        }
    }

    /// The model of a name given by [`ModelKind::name`].
    pub fn from_name(name: &str) -> Option<ModelKind> {
        ModelKind::ALL.into_iter().find(|m| m.name() == name)
    }
}

/// The physical scene: slab, mask plane and which model and kernel describe it.
#[derive(Clone, Debug, PartialEq)]
pub struct SlabScene {
    /// Sampling.
    pub grid: Grid,
    /// Refractive index inside the slab.
    pub n: f64,
    /// Refractive index outside the faces.
    pub n_outside: f64,
    /// Entry face to mask, mm.
    pub d1_mm: f64,
    /// Mask to exit face, mm.
    pub d2_mm: f64,
    /// The sheet beyond the field of view.
    pub outside: Outside,
    /// Boundary condition of the kernels.
    pub kernel: KernelKind,
    /// Image pairs the slab Green's functions sum (extrapolated kernel).
    pub images: ImageTerms,
    /// Forward model.
    pub model: ModelKind,
    /// Light on the entry face.
    pub illumination: Illumination,
}

/// A forward model with its FFT plans.
#[derive(Debug)]
pub struct Forward {
    /// The scene.
    pub scene: SlabScene,
    pub(crate) time: TimeFft,
    fft2: Fft2,
    /// The last few evaluations: the schedule asks for the same (mu_a, mu_s') several times
    /// (final LM trial, variable projection, target update).
    cache: Mutex<Vec<CacheEntry>>,
    /// The perforated-sheet model's mean sheet Tm (f64 bits; 1 until set).
    sheet_reference: AtomicU64,
    /// The perforated-sheet model's correction to exact ([`Forward::sheet_defect`]), added to
    /// every value response while set.
    sheet_defect: Mutex<Option<SheetDefect>>,
}

/// The exactly solved perforated sheet at one mask and medium, held by the [`Forward`] so that
/// the cheap first-order operator answers with the exact model there
/// ([`Forward::sheet_defect`]). Layouts `[t][y][x]`.
#[derive(Debug, Clone)]
pub struct SheetDefect {
    /// The exact model less the first-order model, at `mu_a`.
    pub(crate) defect: Arc<Vec<f64>>,
    /// The black sheet's exit flux at the fine times, before the IRF (`[fine][y][x]`).
    fine: Arc<Vec<f64>>,
    /// Per bin, the clear sheet's discretisation divided out ([`black_sheet::clear_ratio`]).
    ratio: Arc<Vec<f64>>,
    /// The lateral-domain image z(T) of the mask it was solved for.
    z: Arc<Vec<f64>>,
    /// The mu_a and mu_s' it was solved at.
    mu_a: f64,
    mu_s_prime: f64,
}

type CacheEntry = ((u64, u64, u64), Need, Arc<Pieces>);

const CACHE_ENTRIES: usize = 4;

fn covers(have: Need, want: Need) -> bool {
    (have.mu_s_prime || !want.mu_s_prime) && (have.mu_a || !want.mu_a)
}

/// Below this fraction of its peak the thesis chain counts as empty (no light yet).
const RENORMALISE_FLOOR: f64 = 1e-30;

/// `H(k, t) <- H(k, t) m0(t) / H(0, t)` with derivatives by the product rule.
fn renormalise(spec: &mut Spectrum, m0: &[Grad3]) {
    let n = spec.ly * spec.lx;
    let smax = (0..spec.nt).map(|t| spec.h[t * n]).fold(0.0, f64::max);
    for (t, m) in m0.iter().enumerate() {
        let (s, ds, da) = (spec.h[t * n], spec.d_musp[t * n], spec.d_mua[t * n]);
        let range = t * n..(t + 1) * n;
        if s.is_nan() || s <= RENORMALISE_FLOOR * smax {
            spec.h[range.clone()].iter_mut().for_each(|v| *v = 0.0);
            spec.d_musp[range.clone()].iter_mut().for_each(|v| *v = 0.0);
            spec.d_mua[range].iter_mut().for_each(|v| *v = 0.0);
            continue;
        }
        let r = m.v / s;
        let dr_s = (m.d_musp * s - m.v * ds) / (s * s);
        let dr_a = (m.d_mua * s - m.v * da) / (s * s);
        for i in range {
            let h = spec.h[i];
            spec.d_musp[i] = spec.d_musp[i] * r + h * dr_s;
            spec.d_mua[i] = spec.d_mua[i] * r + h * dr_a;
            spec.h[i] = h * r;
        }
    }
}

/// The model's pieces at one (mu_a, mu_s').
#[derive(Clone, Debug)]
pub struct Pieces {
    /// mu_a, 1/mm.
    pub mu_a: f64,
    /// mu_s', 1/mm.
    pub mu_s_prime: f64,
    /// Laterally uniform part per bin (full slab), with derivatives.
    pub base: Option<Vec<Grad3>>,
    /// Transfer spectrum of L (plane-wave illumination).
    pub spectrum: Spectrum,
    /// The exact operator for non-uniform illumination (then `spectrum` is empty).
    pub illuminated: Option<Arc<IllumPieces>>,
}

impl Forward {
    /// Plans the model for `scene`.
    pub fn new(scene: SlabScene) -> Self {
        let time = TimeFft::new(&scene.grid);
        let (ly, lx) = scene.grid.lateral_size();
        Forward {
            scene,
            time,
            fft2: Fft2::new(ly, lx),
            cache: Mutex::new(Vec::new()),
            sheet_reference: AtomicU64::new(1f64.to_bits()),
            sheet_defect: Mutex::new(None),
        }
    }

    /// The mean sheet Tm about which the perforated-sheet model is expanded (1 until set;
    /// other models ignore it).
    pub fn sheet_reference(&self) -> f64 {
        f64::from_bits(self.sheet_reference.load(Ordering::Relaxed))
    }

    /// Sets the mean sheet Tm (clamped to [0, 1]) of the perforated-sheet model. Pieces
    /// evaluated afterwards use it; the cache keeps pieces per Tm.
    pub fn set_sheet_reference(&self, tm: f64) {
        let tm = if tm.is_finite() {
            tm.clamp(0.0, 1.0)
        } else {
            1.0
        };
        self.sheet_reference.store(tm.to_bits(), Ordering::Relaxed);
    }

    /// What the first-order perforated sheet misses at the mask `t` and (mu_a, mu_s'), for
    /// defect correction (the solvers apply the cheap first-order operator to data corrected by
    /// the exact model's defect, recomputed each round: Stetter, "The defect correction
    /// principle and discretization methods", Numer. Math. 29, 425-443, 1978): the exactly
    /// solved black sheet ([`black_sheet::exit_flux`], each face of the opaque parts a black
    /// surface), its clear sheet's discretisation divided out per bin
    /// ([`black_sheet::clear_ratio`]), less the first-order model, so that the corrected model
    /// at `t` is the black sheet's. It vanishes at T = 1 (both the full slab, to rounding) and
    /// at T = 0 (both dark). A grey uniform sheet is not the same in the two: the first-order
    /// law's grey is a sink proportional to the plane's fluence, the black sheet's passes that
    /// fraction of the partial currents. `[t][y][x]`, before the amplitude. `None` unless this
    /// is the perforated-sheet model under a plane wave.
    pub fn sheet_defect(&self, mu_a: f64, mu_s_prime: f64, t: &[f64]) -> Option<SheetDefect> {
        if self.scene.model != ModelKind::PerforatedSheet
            || self.scene.illumination != Illumination::Uniform
        {
            return None;
        }
        let g = &self.scene.grid;
        let o = self.optics(mu_a, mu_s_prime);
        let (d1, d2) = (self.scene.d1_mm, self.scene.d2_mm);
        let z = self.source_image(t);
        let fine = black_sheet::exit_flux_fine(g, &self.fft2, o, d1, d2, self.t_end(), &z);
        let exact = black_sheet::binned(g, &self.time, &fine, 0.0, o.c, Component::Value);
        let ratio = black_sheet::clear_ratio(g, &self.time, o, d1, d2, self.t_end());
        let p = self.pieces_for(mu_a, mu_s_prime, Need::VALUE);
        let npix = g.pixels();
        let mut first = vec![0.0; npix * g.nt];
        self.apply_lateral(&p, Component::Value, &z, &mut first);
        if let Some(base) = &p.base {
            for (tb, b) in base.iter().enumerate() {
                first[tb * npix..(tb + 1) * npix]
                    .iter_mut()
                    .for_each(|o| *o += b.v);
            }
        }
        let exact: Vec<f64> = exact
            .iter()
            .enumerate()
            .map(|(i, n)| n * ratio[i / npix])
            .collect();
        let defect = exact.iter().zip(&first).map(|(e, f)| e - f).collect();
        Some(SheetDefect {
            defect: Arc::new(defect),
            fine: Arc::new(fine),
            ratio: Arc::new(ratio),
            z: Arc::new(z),
            mu_a,
            mu_s_prime,
        })
    }

    /// Sets (or with `None` clears) the exact sheet held by the perforated-sheet model (see
    /// [`Forward::sheet_defect`]); one of the wrong shape is ignored. While it is held, a value
    /// response at the mu_a it was solved at is the first-order model plus its defect. At
    /// another mu_a' the correction is the held exact sheet with its absorption changed at
    /// each fine time before the IRF ([`black_sheet::binned`]) less the first-order model of
    /// the held mask at mu_a', both at the held mu_s' (the correction is held in mu_s', as the
    /// defect is). Scaling the defect alone would not do: the first-order sheet's `kappa0`
    /// depends on mu_a through the window's integral, and on the masked-slab Monte Carlo the
    /// model-corrected mu_a read 17 % low for it. The mu_a derivative is that response's.
    pub fn set_sheet_defect(&self, defect: Option<SheetDefect>) {
        let g = &self.scene.grid;
        let fits = defect.filter(|d| {
            d.defect.len() == g.pixels() * g.nt
                && d.fine.len() == g.pixels() * g.n_fine()
                && d.ratio.len() == g.nt
        });
        *self.sheet_defect.lock().expect("sheet defect lock") = fits;
    }

    /// The mean of the lateral-domain image z(T) (the sheet beyond the field of view
    /// included), clamped to [0, 1]: the mean sheet that makes the perforated-sheet model
    /// exact for a uniform T.
    pub fn mean_sheet(&self, t: &[f64]) -> f64 {
        let z = self.source_image(t);
        let m = z.iter().sum::<f64>() / z.len().max(1) as f64;
        if m.is_finite() {
            m.clamp(0.0, 1.0)
        } else {
            1.0
        }
    }

    /// The grid.
    pub fn grid(&self) -> &Grid {
        &self.scene.grid
    }

    /// Optics for the given coefficients.
    pub fn optics(&self, mu_a: f64, mu_s_prime: f64) -> Optics {
        Optics::new(
            mu_a,
            mu_s_prime,
            self.scene.n,
            self.scene.n_outside,
            self.scene.kernel,
        )
        .with_images(self.scene.images)
    }

    /// The end of the model's fine time axis, ps: every slab Green's function is built for
    /// times up to here.
    pub(crate) fn t_end(&self) -> f64 {
        let g = &self.scene.grid;
        g.fine_time(g.n_fine() - 1) + g.fine_step()
    }

    /// The slab Green's function of `thickness` the model uses at optics `o`.
    fn green(&self, o: Optics, thickness: f64) -> SlabGreen {
        SlabGreen::new(o, thickness, SourceDepth::Z0, self.t_end())
    }

    /// The largest number of image pairs any of the model's slab Green's functions sums at
    /// (mu_a, mu_s'): the slabs d1 and d2 and, for the full-slab model, d1 + d2. With
    /// [`ImageTerms::Converged`] the count depends on D and so on the coefficients.
    pub fn image_pairs(&self, mu_a: f64, mu_s_prime: f64) -> usize {
        let o = self.optics(mu_a, mu_s_prime);
        let (d1, d2) = (self.scene.d1_mm, self.scene.d2_mm);
        let mut slabs = vec![d1, d2];
        if self.scene.model != ModelKind::Thesis {
            slabs.push(d1 + d2);
        }
        slabs
            .into_iter()
            .map(|s| self.green(o, s).image_pairs())
            .max()
            .unwrap_or(0)
    }

    /// Evaluates the kernels at (mu_a, mu_s') with both derivatives.
    pub fn pieces(&self, mu_a: f64, mu_s_prime: f64) -> Arc<Pieces> {
        self.pieces_for(mu_a, mu_s_prime, Need::ALL)
    }

    /// Evaluates the kernels at (mu_a, mu_s'), with at least the derivatives in `need`
    /// (recent evaluations are reused).
    pub fn pieces_for(&self, mu_a: f64, mu_s_prime: f64, need: Need) -> Arc<Pieces> {
        let reference = match self.scene.model {
            ModelKind::PerforatedSheet => self.sheet_reference.load(Ordering::Relaxed),
            _ => 0,
        };
        let key = (mu_a.to_bits(), mu_s_prime.to_bits(), reference);
        if let Ok(cache) = self.cache.lock() {
            if let Some((_, _, p)) = cache.iter().find(|(k, n, _)| *k == key && covers(*n, need)) {
                return Arc::clone(p);
            }
        }
        let p = Arc::new(self.evaluate(mu_a, mu_s_prime, need));
        if let Ok(mut cache) = self.cache.lock() {
            if cache.len() >= CACHE_ENTRIES {
                cache.remove(0);
            }
            cache.push((key, need, Arc::clone(&p)));
        }
        p
    }

    fn evaluate(&self, mu_a: f64, mu_s_prime: f64, need: Need) -> Pieces {
        let g = &self.scene.grid;
        let o = self.optics(mu_a, mu_s_prime);
        if self.scene.illumination != Illumination::Uniform {
            // the perforated sheet under non-uniform light: the full-slab operator (documented)
            let full = self.scene.model != ModelKind::Thesis;
            let ip = illum::build(
                g,
                &self.time,
                &self.fft2,
                o,
                self.scene.d1_mm,
                self.scene.d2_mm,
                &self.scene.illumination,
                full,
                need,
            );
            let (ly, lx) = g.lateral_size();
            return Pieces {
                mu_a,
                mu_s_prime,
                base: None,
                spectrum: Spectrum {
                    ly,
                    lx,
                    nt: g.nt,
                    h: Vec::new(),
                    d_musp: Vec::new(),
                    d_mua: Vec::new(),
                },
                illuminated: Some(Arc::new(ip)),
            };
        }
        let nf = g.n_fine();
        let dt = g.fine_step();
        let abs_t: Vec<f64> = (0..nf).map(|j| g.fine_time(j)).collect();
        let lag_t: Vec<f64> = (0..nf).map(|j| j as f64 * dt).collect();
        let (d1, d2) = (self.scene.d1_mm, self.scene.d2_mm);
        match self.scene.model {
            ModelKind::Thesis => Pieces {
                mu_a,
                mu_s_prime,
                base: None,
                spectrum: self.thesis_spectrum(o, &abs_t, &lag_t, need),
                illuminated: None,
            },
            ModelKind::FullSlab => {
                let full = self.green(o, d1 + d2);
                let base_f: Vec<Grad3> = abs_t.iter().map(|&t| full.exit_flux(t)).collect();
                let m0 = self.time.temporal(None, &base_f);
                let mut spectrum = self.thesis_spectrum(o, &abs_t, &lag_t, need);
                renormalise(&mut spectrum, &m0);
                Pieces {
                    mu_a,
                    mu_s_prime,
                    base: None,
                    spectrum,
                    illuminated: None,
                }
            }
            ModelKind::PerforatedSheet => {
                let (base, spectrum) = sheet::pieces(
                    g,
                    &self.time,
                    o,
                    d1,
                    d2,
                    self.sheet_reference(),
                    self.t_end(),
                    need,
                );
                Pieces {
                    mu_a,
                    mu_s_prime,
                    base: Some(base),
                    spectrum,
                    illuminated: None,
                }
            }
        }
    }

    /// The thesis transfer [(I * K1) . T] * K2 * irf for a plane wave.
    fn thesis_spectrum(&self, o: Optics, abs_t: &[f64], lag_t: &[f64], need: Need) -> Spectrum {
        let (d1, d2) = (self.scene.d1_mm, self.scene.d2_mm);
        let (k1, k2) = (self.green(o, d1), self.green(o, d2));
        let a: Vec<Grad3> = abs_t.iter().map(|&t| k1.exit_flux(t)).collect();
        let kern = SampledKernel {
            f: lag_t.iter().map(|&t| k2.exit_flux(t)).collect(),
            q: Some(lag_t.iter().map(|&t| k2.q(t)).collect()),
        };
        self.time.lateral(&self.scene.grid, Some(&a), &kern, need)
    }

    /// The pixel-summed model curve u(T) summed over the field of view, per bin. In periodic
    /// mode the lateral weights sum to one, so this is the k = 0 time chain times sum(T) and
    /// needs no lateral spectrum; in zero-padded mode it is the sum of the full response.
    pub fn pixel_sum_curve(&self, mu_a: f64, mu_s_prime: f64, t: &[f64]) -> Vec<f64> {
        let g = &self.scene.grid;
        if g.lateral != Lateral::Periodic
            || self.scene.illumination != Illumination::Uniform
            || self.scene.model == ModelKind::PerforatedSheet
        {
            let p = self.pieces_for(mu_a, mu_s_prime, Need::VALUE);
            let u = self.response(&p, Component::Value, t);
            return u.chunks(g.pixels()).map(|c| c.iter().sum()).collect();
        }
        let o = self.optics(mu_a, mu_s_prime);
        let nf = g.n_fine();
        let dt = g.fine_step();
        let (d1, d2) = (self.scene.d1_mm, self.scene.d2_mm);
        let (k1, k2) = (self.green(o, d1), self.green(o, d2));
        let a: Vec<Grad3> = (0..nf).map(|j| k1.exit_flux(g.fine_time(j))).collect();
        let k: Vec<Grad3> = (0..nf).map(|j| k2.exit_flux(j as f64 * dt)).collect();
        let thesis = self.time.temporal(Some(&a), &k);
        let curve = match self.scene.model {
            ModelKind::FullSlab => {
                let full = self.green(o, d1 + d2);
                let k: Vec<Grad3> = (0..nf).map(|j| full.exit_flux(g.fine_time(j))).collect();
                let mut m0 = self.time.temporal(None, &k);
                // the same guard as `renormalise`: no envelope where the thesis chain is empty
                let smax = thesis.iter().map(|s| s.v).fold(0.0, f64::max);
                for (m, s) in m0.iter_mut().zip(&thesis) {
                    if s.v.is_nan() || s.v <= RENORMALISE_FLOOR * smax {
                        *m = Grad3::default();
                    }
                }
                m0
            }
            _ => thesis,
        };
        let sum_t: f64 = t.iter().sum::<f64>() * self.mask_scale();
        curve.iter().map(|c| c.v * sum_t).collect()
    }

    /// Scale s of T inside z(T) = g + s embed(T).
    pub fn mask_scale(&self) -> f64 {
        1.0
    }

    /// The lateral-domain image z(T) = g + s embed(T) for a mask `t` (ny x nx, row-major).
    pub fn source_image(&self, t: &[f64]) -> Vec<f64> {
        let g = &self.scene.grid;
        let (ly, lx) = g.lateral_size();
        let fill = match (g.lateral, self.scene.outside) {
            (Lateral::Periodic, _) | (_, Outside::Opaque) => 0.0,
            (_, Outside::Clear) => 1.0,
        };
        let s = self.mask_scale();
        let mut z = vec![0.0; ly * lx];
        for y in 0..ly {
            for x in 0..lx {
                let inside = y < g.ny && x < g.nx;
                let tv = if inside { t[y * g.nx + x] } else { fill };
                z[y * lx + x] = s * tv;
            }
        }
        z
    }

    /// `L[z]` for one component, written into `out` with layout `[t][y][x]` over the field of
    /// view (overwrites).
    pub fn apply_lateral(&self, p: &Pieces, which: Component, z: &[f64], out: &mut [f64]) {
        let g = &self.scene.grid;
        if let Some(ip) = &p.illuminated {
            ip.apply(&self.fft2, g, which, z, out);
            return;
        }
        let (ly, lx) = (p.spectrum.ly, p.spectrum.lx);
        let mut zh: Vec<Complex64> = z.iter().map(|&v| Complex64::new(v, 0.0)).collect();
        let mut tmp = Vec::new();
        self.fft2.forward(&mut zh, &mut tmp);
        let mut buf = vec![Complex64::new(0.0, 0.0); ly * lx];
        let npix = g.pixels();
        // Two bins per inverse transform: z is real and each bin's spectrum real and even, so
        // both responses are real and ride in the real and imaginary parts.
        for t in (0..g.nt).step_by(2) {
            let h0 = p.spectrum.bin(which, t);
            let h1 = (t + 1 < g.nt).then(|| p.spectrum.bin(which, t + 1));
            for i in 0..ly * lx {
                buf[i] = zh[i] * Complex64::new(h0[i], h1.map_or(0.0, |h| h[i]));
            }
            self.fft2.inverse_top(&mut buf, &mut tmp, g.ny);
            for (k, part) in [(t, false), (t + 1, true)] {
                if k >= g.nt {
                    break;
                }
                let o = &mut out[k * npix..(k + 1) * npix];
                for y in 0..g.ny {
                    for x in 0..g.nx {
                        let v = buf[y * lx + x];
                        o[y * g.nx + x] = if part { v.im } else { v.re };
                    }
                }
            }
        }
    }

    /// Adjoint of `T -> L[embed T]`: `sum_t crop(L_t^T b_t)` (the spectra are real and even, so
    /// L_t is self-adjoint on the domain).
    ///
    /// # Panics
    /// For a derivative component under non-uniform illumination (only the value's adjoint is
    /// needed by the solvers).
    pub fn adjoint_lateral(&self, p: &Pieces, which: Component, b: &[f64]) -> Vec<f64> {
        let g = &self.scene.grid;
        if let Some(ip) = &p.illuminated {
            assert_eq!(
                which,
                Component::Value,
                "illuminated adjoint exists for the value only"
            );
            return ip.adjoint(&self.fft2, g, b);
        }
        let (ly, lx) = (p.spectrum.ly, p.spectrum.lx);
        let npix = g.pixels();
        let mut acc = vec![Complex64::new(0.0, 0.0); ly * lx];
        let mut buf = vec![Complex64::new(0.0, 0.0); ly * lx];
        let mut tmp = Vec::new();
        // Two real bins per forward transform (b_t + i b_t+1), separated by the conjugate
        // symmetry of a real image's spectrum: B_t(k) = (Z(k) + conj Z(-k)) / 2 and
        // B_t+1(k) = (Z(k) - conj Z(-k)) / 2i.
        let mirror: Vec<usize> = (0..ly)
            .flat_map(|y| (0..lx).map(move |x| conjugate_index(ly, lx, y, x)))
            .collect();
        let zero = Complex64::new(0.0, 0.0);
        for t in (0..g.nt).step_by(2) {
            buf.iter_mut().for_each(|v| *v = zero);
            let b0 = &b[t * npix..(t + 1) * npix];
            let b1 = (t + 1 < g.nt).then(|| &b[(t + 1) * npix..(t + 2) * npix]);
            for y in 0..g.ny {
                for x in 0..g.nx {
                    let j = y * g.nx + x;
                    buf[y * lx + x] = Complex64::new(b0[j], b1.map_or(0.0, |b1| b1[j]));
                }
            }
            self.fft2.forward_top(&mut buf, &mut tmp, g.ny);
            let h0 = p.spectrum.bin(which, t);
            match (t + 1 < g.nt).then(|| p.spectrum.bin(which, t + 1)) {
                Some(h1) => {
                    for i in 0..ly * lx {
                        let (z, zm) = (buf[i], buf[mirror[i]].conj());
                        let (p0, p1) = ((z + zm) * 0.5, (z - zm) * Complex64::new(0.0, -0.5));
                        acc[i] += p0 * h0[i] + p1 * h1[i];
                    }
                }
                None => {
                    for i in 0..ly * lx {
                        acc[i] += buf[i] * h0[i];
                    }
                }
            }
        }
        self.fft2.inverse(&mut acc, &mut tmp);
        let mut out = vec![0.0; npix];
        for y in 0..g.ny {
            for x in 0..g.nx {
                out[y * g.nx + x] = acc[y * lx + x].re;
            }
        }
        out
    }

    /// The model response u(T) (before the source amplitude), layout `[t][y][x]`.
    pub fn response(&self, p: &Pieces, which: Component, t: &[f64]) -> Vec<f64> {
        let g = &self.scene.grid;
        let npix = g.pixels();
        let mut out = vec![0.0; npix * g.nt];
        let z = self.source_image(t);
        self.apply_lateral(p, which, &z, &mut out);
        let held = self.sheet_defect.lock().expect("sheet defect lock").clone();
        if let Some(h) = held.filter(|_| which != Component::DMuSp) {
            self.add_held_sheet(p, which, &h, &mut out);
        }
        if let Some(base) = &p.base {
            for (tb, b) in base.iter().enumerate() {
                let v = match which {
                    Component::Value => b.v,
                    Component::DMuSp => b.d_musp,
                    Component::DMuA => b.d_mua,
                };
                out[tb * npix..(tb + 1) * npix]
                    .iter_mut()
                    .for_each(|o| *o += v);
            }
        }
        out
    }

    /// Adds the held exact sheet's correction to a value or mu_a-derivative response (see
    /// [`Forward::set_sheet_defect`]): the defect where `p` is at the held mu_a; at another
    /// mu_a', the held exact model scaled to mu_a' less the first-order model of the held mask
    /// at mu_a' and the held mu_s' (the correction, like the defect, is held in mu_s'), or the
    /// mu_a derivative of that.
    fn add_held_sheet(&self, p: &Pieces, which: Component, h: &SheetDefect, out: &mut [f64]) {
        if which == Component::Value && p.mu_a == h.mu_a {
            out.iter_mut()
                .zip(h.defect.iter())
                .for_each(|(o, d)| *o += d);
            return;
        }
        let g = &self.scene.grid;
        let npix = g.pixels();
        let need = match which {
            Component::DMuA => Need {
                mu_s_prime: false,
                mu_a: true,
            },
            _ => Need::VALUE,
        };
        let ph = self.pieces_for(p.mu_a, h.mu_s_prime, need);
        let mut first = vec![0.0; npix * g.nt];
        self.apply_lateral(&ph, which, &h.z, &mut first);
        let c = self.optics(p.mu_a, h.mu_s_prime).c;
        let exact = black_sheet::binned(g, &self.time, &h.fine, p.mu_a - h.mu_a, c, which);
        for tb in 0..g.nt {
            let base = ph.base.as_ref().map_or(0.0, |b| match which {
                Component::DMuA => b[tb].d_mua,
                _ => b[tb].v,
            });
            let range = tb * npix..(tb + 1) * npix;
            for ((o, e), f) in out[range.clone()]
                .iter_mut()
                .zip(&exact[range.clone()])
                .zip(&first[range])
            {
                *o += h.ratio[tb] * e - f - base;
            }
        }
    }

    /// The constant part of u for the linear T solve: u(T) = offset + s L[embed T].
    pub fn offset(&self, p: &Pieces) -> Vec<f64> {
        let zeros = vec![0.0; self.scene.grid.pixels()];
        self.response(p, Component::Value, &zeros)
    }

    /// Linear part `s L[embed T]`.
    pub fn apply_mask(&self, p: &Pieces, t: &[f64]) -> Vec<f64> {
        let g = &self.scene.grid;
        let (ly, lx) = g.lateral_size();
        let s = self.mask_scale();
        let mut z = vec![0.0; ly * lx];
        for y in 0..g.ny {
            for x in 0..g.nx {
                z[y * lx + x] = s * t[y * g.nx + x];
            }
        }
        let mut out = vec![0.0; g.pixels() * g.nt];
        self.apply_lateral(p, Component::Value, &z, &mut out);
        out
    }

    /// Adjoint of [`Forward::apply_mask`].
    pub fn adjoint_mask(&self, p: &Pieces, b: &[f64]) -> Vec<f64> {
        let s = self.mask_scale();
        let mut v = self.adjoint_lateral(p, Component::Value, b);
        v.iter_mut().for_each(|x| *x *= s);
        v
    }

    /// Diagonal of (s L)^T (s L) in the lateral Fourier domain, if L is a circular convolution
    /// on the field of view (periodic lateral mode); `None` otherwise.
    pub fn normal_symbol(&self, p: &Pieces) -> Option<Vec<f64>> {
        if self.scene.grid.lateral != Lateral::Periodic || p.illuminated.is_some() {
            return None;
        }
        let s2 = self.mask_scale().powi(2);
        let n = p.spectrum.ly * p.spectrum.lx;
        let mut d = vec![0.0; n];
        for t in 0..p.spectrum.nt {
            for (di, h) in d.iter_mut().zip(p.spectrum.bin(Component::Value, t)) {
                *di += s2 * h * h;
            }
        }
        Some(d)
    }

    /// Upper bound of the largest eigenvalue of (s L)^T (s L) (exact in periodic mode).
    pub fn normal_norm(&self, p: &Pieces) -> f64 {
        let s2 = self.mask_scale().powi(2);
        if let Some(ip) = &p.illuminated {
            return ip.norm_bound * s2;
        }
        let n = p.spectrum.ly * p.spectrum.lx;
        (0..n)
            .map(|i| {
                (0..p.spectrum.nt)
                    .map(|t| p.spectrum.bin(Component::Value, t)[i].powi(2))
                    .sum::<f64>()
            })
            .fold(0.0, f64::max)
            * s2
    }

    /// The 2-D FFT plan of the lateral domain.
    pub fn fft2(&self) -> &Fft2 {
        &self.fft2
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::scatter::grid::Irf;

    /// A small 2 x 8 mm slab case (mu_s' = 1/mm, n = 1.4) for fast tests.
    pub(crate) fn small_scene(model: ModelKind, kernel: KernelKind, lateral: Lateral) -> SlabScene {
        SlabScene {
            grid: Grid {
                ny: 10,
                nx: 12,
                nt: 40,
                pitch_mm: 1.5,
                bin_ps: 50.0,
                t0_ps: 0.0,
                tsub: 2,
                lateral,
                irf: Irf::Gaussian { fwhm_ps: 150.0 },
            },
            n: 1.4,
            n_outside: 1.0,
            d1_mm: 8.0,
            d2_mm: 8.0,
            outside: Outside::Opaque,
            kernel,
            images: ImageTerms::Converged,
            model,
            illumination: Illumination::Uniform,
        }
    }

    fn lcg(seed: &mut u64) -> f64 {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((*seed >> 11) as f64) / ((1u64 << 53) as f64)
    }

    fn all_cases() -> Vec<SlabScene> {
        let mut v = Vec::new();
        for m in [ModelKind::Thesis, ModelKind::FullSlab] {
            for k in [KernelKind::Thesis, KernelKind::Extrapolated] {
                for l in [Lateral::Periodic, Lateral::ZeroPadded] {
                    v.push(small_scene(m, k, l));
                }
            }
            for l in [Lateral::Periodic, Lateral::ZeroPadded] {
                let mut s = small_scene(m, KernelKind::Extrapolated, l);
                s.illumination = Illumination::Gaussian {
                    sigma_mm: 4.0,
                    center_mm: [7.0, 8.0],
                };
                v.push(s);
            }
        }
        v
    }

    /// An all-ones illumination image is the plane wave: the exact illuminated operator must
    /// reproduce the plane-wave transfer (periodic mode, where both are exact).
    #[test]
    fn uniform_image_illumination_equals_the_plane_wave() {
        for m in [ModelKind::Thesis, ModelKind::FullSlab] {
            let plane = small_scene(m, KernelKind::Extrapolated, Lateral::Periodic);
            let mut img = plane.clone();
            img.illumination = Illumination::Image(vec![1.0; plane.grid.pixels()]);
            let (fp, fi) = (Forward::new(plane), Forward::new(img));
            let mut seed = 5;
            let t: Vec<f64> = (0..fp.grid().pixels()).map(|_| lcg(&mut seed)).collect();
            for which in [Component::Value, Component::DMuSp, Component::DMuA] {
                let a = fp.response(&fp.pieces(0.01, 1.0), which, &t);
                let b = fi.response(&fi.pieces(0.01, 1.0), which, &t);
                let peak = a.iter().fold(0.0f64, |m, v| m.max(v.abs()));
                for (x, y) in a.iter().zip(&b) {
                    assert!((x - y).abs() < 1e-9 * peak, "{m:?} {which:?}: {x} vs {y}");
                }
            }
        }
    }

    #[test]
    fn pixel_sum_curve_equals_the_summed_response() {
        for scene in all_cases() {
            let f = Forward::new(scene.clone());
            let g = f.grid().clone();
            let mut seed = 3;
            let t: Vec<f64> = (0..g.pixels()).map(|_| lcg(&mut seed)).collect();
            let p = f.pieces(0.0, 1.2);
            let u = f.response(&p, Component::Value, &t);
            let direct: Vec<f64> = u.chunks(g.pixels()).map(|c| c.iter().sum()).collect();
            let fast = f.pixel_sum_curve(0.0, 1.2, &t);
            let peak = direct.iter().cloned().fold(0.0, f64::max);
            for (a, b) in fast.iter().zip(&direct) {
                assert!(
                    (a - b).abs() < 1e-9 * peak,
                    "{:?} {:?}: {a} vs {b}",
                    scene.model,
                    scene.grid.lateral
                );
            }
        }
    }

    #[test]
    fn adjoint_identity_holds_to_1e10() {
        for scene in all_cases() {
            let f = Forward::new(scene.clone());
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
            assert!(
                rel < 1e-10,
                "{:?} {:?} {:?}: {rel}",
                scene.model,
                scene.kernel,
                scene.grid.lateral
            );
        }
    }

    #[test]
    fn response_derivatives_match_finite_differences() {
        for scene in all_cases() {
            let f = Forward::new(scene.clone());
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
            let scale = sp.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            for i in 0..ds.len() {
                let fds = (sp[i] - sm[i]) / (2.0 * hs);
                let fda = (ap[i] - am[i]) / (2.0 * ha);
                assert!(
                    (ds[i] - fds).abs() < 1e-5 * scale / 1e-0 + 1e-6 * fds.abs(),
                    "{:?} dmusp {i}: {} vs {fds}",
                    scene.model,
                    ds[i]
                );
                assert!(
                    (da[i] - fda).abs() < 1e-4 * scale + 1e-6 * fda.abs(),
                    "{:?} dmua {i}: {} vs {fda}",
                    scene.model,
                    da[i]
                );
            }
        }
    }

    /// With T = 1 the full-slab model is the full-slab kernel: here compared against direct
    /// quadrature of F(t) convolved with the Gaussian IRF and averaged over each bin.
    #[test]
    fn full_slab_model_at_t_one_is_the_full_slab_kernel() {
        for lateral in [Lateral::Periodic, Lateral::ZeroPadded] {
            let mut scene = small_scene(ModelKind::FullSlab, KernelKind::Extrapolated, lateral);
            scene.outside = Outside::Clear;
            let f = Forward::new(scene.clone());
            let g = f.grid().clone();
            let p = f.pieces(0.01, 1.0);
            let ones = vec![1.0; g.pixels()];
            let u = f.response(&p, Component::Value, &ones);
            let o = f.optics(0.01, 1.0);
            let k = SlabGreen::new(o, 16.0, SourceDepth::Z0, 5000.0);
            let sigma = 150.0 / (8.0 * 2f64.ln()).sqrt();
            for b in [6usize, 10, 20, 35] {
                // bin average of (F * irf), by fine quadrature
                let (lo, hi) = (b as f64 * 50.0, (b + 1) as f64 * 50.0);
                let mut acc = 0.0;
                let n = 200;
                for i in 0..n {
                    let t = lo + (i as f64 + 0.5) * (hi - lo) / n as f64;
                    let mut c = 0.0;
                    for j in -300..=300 {
                        let s = j as f64 * 2.0;
                        c += k.exit_flux(t - s).v * (-0.5 * s * s / (sigma * sigma)).exp();
                    }
                    acc += c / (sigma * (2.0 * std::f64::consts::PI).sqrt()) * 2.0;
                }
                let direct = acc / n as f64;
                for pix in [0usize, 37, g.pixels() - 1] {
                    let m = u[b * g.pixels() + pix];
                    assert!(
                        (m - direct).abs() < 0.02 * direct,
                        "{lateral:?} bin {b}: model {m}, direct {direct}"
                    );
                }
            }
        }
    }
}
