//! The re-crossing test: does a fitted medium depend on light that re-crosses the mask?
//!
//! The full-slab and thesis models let the light meet the mask plane once: T multiplies the
//! fluence where the light crosses it on its way to the camera. A diffusing photon crosses
//! that plane many times, and every crossing over an opaque part can absorb it; the later a
//! photon arrives, the more crossings it made. So a mask steepens the curve's late decay and
//! lowers its amplitude in a way that a slab without the re-crossings can only read as more
//! absorption and a shifted mu_s'. On the project's masked-slab Monte Carlo the full slab
//! then fits the counts to within their noise (the misfit test passes) with mu_a 1-3x too
//! high: the time course alone cannot tell a mask's re-crossings from absorption.
//!
//! The thesis's two-half-slab model errs the other way (its half-slab boundary at the mask
//! plane absorbs every photon that comes back to it, holes or not, so it reads too little
//! absorption where light re-crosses through the holes); the same refit measures that too.
//!
//! What can tell them apart is the mask itself, which the fit has just reconstructed. The
//! test refits mu_s' and mu_a with the perforated-sheet model ([`super::sheet`]), which counts
//! every crossing of the sheet (solved exactly for that mask, [`Forward::sheet_defect`], its
//! correction held through the refit), with that mask held (rescaled to fraction clear and made
//! binary at a half: the exact sheet meets a grey value at every crossing)
//! and the same estimators as the schedule (LM on mu_s', mu_a from the late slope less the
//! model's own decay, or both jointly). A clear slab gives a mean sheet near 1, where the two
//! models coincide, so the test is silent; a mask that holds back light moves the refit. A
//! parameter that moves both by more than the counting noise allows (the two fits' 1-sigma
//! intervals added in quadrature, which overstates the noise of a difference of two fits to
//! the same counts, so the false-alarm rate is at most the stated one) and by more than a
//! tolerance is named: the simpler model's value of it rests on physics that model lacks.
//!
//! The tolerance is there because the mask that the test holds is an estimate. On a clear
//! slab the reconstructed T is noisy and its prior leaves it uneven (on the shipped clear
//! Monte Carlo slab at 1e7 counts its pixels spread over 0.6-1.0 of the 99th percentile), so
//! its mean sheet reads 0.84 and the refit moves mu_a by 9 % and mu_s' by 2 %, beyond the
//! counting noise of either: the test would call the mask's noise opacity. The default
//! tolerance is half the accuracy the reconstruction promises on masked slabs (mu_s' 8 %,
//! mu_a 25 %): a model dependence below it does not put the value outside that accuracy. On
//! the shipped masked cases the full slab's mu_a moves by 50-150 %, far beyond it.

use super::estimate::{fit_medium_lm_with_floor, Lm};
use super::grid::{Lateral, Outside};
use super::misfit::normal_upper_quantile;
use super::model::{Forward, ModelKind, SlabScene};
use super::pipeline::{chosen_mu_a, fraction_clear};
use super::uncertainty::{medium_sigmas, MuASource};

/// The default tolerance of [`recrossing_test`]: half the promised accuracy on masked slabs.
pub const RECROSSING_TOLERANCE: [f64; 2] = [0.04, 0.125];

/// The outcome of [`recrossing_test`].
#[derive(Clone, Debug, PartialEq)]
pub struct RecrossingTest {
    /// The mean sheet the refit used: the fraction of the mask plane that lets light through.
    pub mean_sheet: f64,
    /// mu_s' refitted with every crossing counted, 1/mm.
    pub mu_s_prime_per_mm: f64,
    /// mu_a refitted likewise, 1/mm.
    pub mu_a_per_mm: f64,
    /// `(tested - refit) / noise` for mu_s'.
    pub z_mu_s_prime: f64,
    /// The same for mu_a.
    pub z_mu_a: f64,
    /// The false-alarm rate of the test as a whole (both parameters, two-sided).
    pub false_alarm: f64,
    /// The relative moves `|tested - refit| / refit` below which a parameter is not named,
    /// `[mu_s', mu_a]`.
    pub tolerance: [f64; 2],
    /// The parameters that moved by more than the noise allows (`"mu_s'"`, `"mu_a"`).
    pub moved: Vec<&'static str>,
}

impl RecrossingTest {
    /// Whether any parameter moved.
    pub fn biased(&self) -> bool {
        !self.moved.is_empty()
    }
}

/// The fitted medium a test starts from: values, their 1-sigma intervals, and where mu_a
/// came from.
#[derive(Clone, Copy, Debug)]
pub struct FittedMedium<'a> {
    /// mu_s', 1/mm.
    pub mu_s_prime: f64,
    /// mu_a, 1/mm.
    pub mu_a: f64,
    /// 1-sigma of mu_s', 1/mm.
    pub mu_s_prime_sigma: f64,
    /// 1-sigma of mu_a, 1/mm.
    pub mu_a_sigma: f64,
    /// How mu_a was estimated (the refit uses the same estimator).
    pub source: MuASource<'a>,
}

/// The finest mask structure the counts resolve, as a fraction of the mask-to-camera depth: a
/// point on the mask plane reaches the exit face spread over a few times that depth, so
/// structure in T much finer than a quarter of it is the noise's and the prior's, not the
/// mask's. The mean sheet is read from T smoothed at that scale (Gaussian sigma), so that a
/// clear slab's pixel noise does not read as opacity: on the shipped clear Monte Carlo slab at
/// 1e5 counts the mean sheet is 0.61 unsmoothed and 0.75 smoothed, while a mask "A"
/// reads 0.23 and 0.27.
const RESOLVED_FRACTION: f64 = 0.25;

/// Rounds of (LM on mu_s', mu_a from the slope) in the refit, which starts from the tested fit.
/// Not tuned by a convergence study: four rounds, as the first rounds of the schedule move
/// mu_s' most; the refit's last change is not checked.
const REFIT_ROUNDS: usize = 4;

/// The re-crossing test of a fit by `forward` (module docs) of the counts `b` with mask `t`
/// (`forward`'s units), a free floor if `background`, at the counts' `dispersion`. `None` for
/// the perforated-sheet model itself (nothing to compare with) and where the mask or the refit
/// is not finite. The refit needs the exactly solved sheet: with the first-order sheet alone
/// the refit of the thesis model's fits moved mu_a further from the truth on the shipped
/// matched cases (0.0037 against the thesis's 0.0050, truth 0.01), with the exact one it
/// lands at 0.0101-0.0106 on "A" and wedge. A parameter is named where its move exceeds both the noise (at
/// `false_alarm`) and its `tolerance` (relative; `[mu_s', mu_a]`).
#[allow(clippy::too_many_arguments)]
pub fn recrossing_test(
    forward: &Forward,
    t: &[f64],
    b: &[f64],
    fitted: FittedMedium<'_>,
    background: bool,
    dispersion: f64,
    lm: &Lm,
    false_alarm: f64,
    tolerance: [f64; 2],
) -> Option<RecrossingTest> {
    if forward.scene.model == ModelKind::PerforatedSheet {
        return None;
    }
    let mut scene = SlabScene {
        model: ModelKind::PerforatedSheet,
        ..forward.scene.clone()
    };
    // the exact sheet zero-padded needs the sheet opaque beyond the field (a clear one couples
    // the whole domain, `RecError::ExactSheetClearOutside`): clear beyond it, periodic
    if scene.grid.lateral == Lateral::ZeroPadded && scene.outside == Outside::Clear {
        scene.grid.lateral = Lateral::Periodic;
    }
    let sheet = Forward::new(scene);
    let ts = fraction_clear(t)?;
    let g = forward.grid();
    let resolved = smoothed(
        &ts,
        g.ny,
        g.nx,
        RESOLVED_FRACTION * forward.scene.d2_mm / g.pitch_mm,
    );
    // the mean over the camera's field, where the light that reaches the camera crosses the
    // sheet, not over the lateral domain (a zero-padded domain adds as much opaque sheet again
    // around the field, which the light reaching the camera barely meets)
    // The mask held is the smoothed reconstruction made binary at half its 99th percentile,
    // clear or opaque, as the masks this test is for are: the exact sheet meets a grey value at
    // every crossing of the plane, so a clear slab's T (0.6-1.0 of its 99th percentile, the
    // noise's and the prior's) held as it is would read as an absorbing sheet (on the clear
    // Monte Carlo slab it moved mu_s' by 4.7 % and mu_a by 21 %). Its mean is the first-order
    // model's reference, so that a mask made all clear is the full slab exactly.
    let ts: Vec<f64> = fraction_clear(&resolved)?
        .iter()
        .map(|&v| if v >= 0.5 { 1.0 } else { 0.0 })
        .collect();
    let mean_sheet = ts.iter().sum::<f64>() / ts.len() as f64;
    sheet.set_sheet_reference(mean_sheet);
    let (mut mu_s, mut mu_a) = (fitted.mu_s_prime, fitted.mu_a);
    // the sheet solved exactly for this mask, its defect held through the refit
    sheet.set_sheet_defect(sheet.sheet_defect(mu_a, mu_s, &ts));
    for _ in 0..REFIT_ROUNDS {
        let joint = matches!(fitted.source, MuASource::Joint);
        let opts = Lm {
            fit_mu_a: joint,
            ..*lm
        };
        let fit = fit_medium_lm_with_floor(&sheet, &ts, b, mu_a, mu_s, &opts, background);
        mu_s = fit.mu_s_prime;
        mu_a = match fitted.source {
            MuASource::Joint => fit.mu_a,
            MuASource::Slope { fit, mode } => chosen_mu_a(&sheet, fit, mu_s, &ts, mode, Some(mu_a)),
        };
    }
    if !(mu_s.is_finite() && mu_a.is_finite()) {
        return None;
    }
    let (sigma_s, sigma_a) = medium_sigmas(
        &sheet,
        &ts,
        b,
        mu_a,
        mu_s,
        background,
        dispersion,
        fitted.source,
    );
    let z = |tested: f64, tested_sigma: f64, refit: f64, refit_sigma: f64| {
        let noise = tested_sigma.hypot(refit_sigma);
        if noise > 0.0 && noise.is_finite() {
            (tested - refit) / noise
        } else {
            f64::NAN
        }
    };
    let z_s = z(fitted.mu_s_prime, fitted.mu_s_prime_sigma, mu_s, sigma_s);
    let z_a = z(fitted.mu_a, fitted.mu_a_sigma, mu_a, sigma_a);
    // two parameters, two-sided: each at a quarter of the rate
    let critical = normal_upper_quantile(false_alarm / 4.0);
    let moved = [
        ("mu_s'", z_s, fitted.mu_s_prime, mu_s, tolerance[0]),
        ("mu_a", z_a, fitted.mu_a, mu_a, tolerance[1]),
    ]
    .into_iter()
    .filter(|&(_, z, tested, refit, tol)| {
        z.abs() > critical && (tested - refit).abs() > tol * refit.abs()
    })
    .map(|(name, ..)| name)
    .collect();
    Some(RecrossingTest {
        mean_sheet,
        mu_s_prime_per_mm: mu_s,
        mu_a_per_mm: mu_a,
        z_mu_s_prime: z_s,
        z_mu_a: z_a,
        false_alarm,
        tolerance,
        moved,
    })
}

/// `t` (`ny` x `nx`, row-major) convolved with a Gaussian of `sigma` pixels, separably, each
/// output the weighted mean of the pixels inside the grid (no wrap, no zero padding); `t`
/// itself for `sigma` below 0.3 pixels.
fn smoothed(t: &[f64], ny: usize, nx: usize, sigma: f64) -> Vec<f64> {
    if sigma.is_nan() || sigma < 0.3 || t.len() != ny * nx {
        return t.to_vec();
    }
    let reach = (3.0 * sigma).ceil() as isize;
    let taps: Vec<f64> = (-reach..=reach)
        .map(|k| (-0.5 * (k as f64 / sigma).powi(2)).exp())
        .collect();
    let pass = |src: &[f64], along_x: bool| -> Vec<f64> {
        let mut out = vec![0.0; src.len()];
        for y in 0..ny {
            for x in 0..nx {
                let (mut sum, mut weight) = (0.0, 0.0);
                for (k, w) in (-reach..=reach).zip(&taps) {
                    let (yy, xx) = if along_x {
                        (y as isize, x as isize + k)
                    } else {
                        (y as isize + k, x as isize)
                    };
                    if (0..ny as isize).contains(&yy) && (0..nx as isize).contains(&xx) {
                        let v = src[yy as usize * nx + xx as usize];
                        if v.is_finite() {
                            sum += w * v;
                            weight += w;
                        }
                    }
                }
                out[y * nx + x] = if weight > 0.0 { sum / weight } else { f64::NAN };
            }
        }
        out
    };
    pass(&pass(t, true), false)
}

/// Above this rms departure of the mask from its mean sheet, as a fraction of the mean sheet,
/// a first-order perforated-sheet result is flagged. The model is exact for the mean sheet and
/// first order in the departure, so what it drops grows with the departure over the mean; the
/// limit 0.5 is a chosen threshold, not derived: measured, binary masks have contrast 1-4, and
/// there the first-order sheet's mu_s' came out 7-19 % high on the shipped masked-slab Monte
/// Carlo cases, and its defect against the exact solve of its own law (the zero-fluence sheet,
/// since replaced by the black sheet, module `black_sheet`) fell by 4.2-5.5x per halving of the
/// departure (measured by that solve's test, removed with it).
pub const SHEET_CONTRAST_LIMIT: f64 = 0.5;

/// The rms departure of the mask `t` (the model's fraction-clear units, clamped to [0, 1];
/// the lateral domain, the sheet beyond the field included) from the perforated-sheet model's
/// mean sheet, over that mean: how far from its expansion point the first-order model works.
pub fn sheet_contrast(forward: &Forward, t: &[f64]) -> f64 {
    let clamped: Vec<f64> = t.iter().map(|v| v.clamp(0.0, 1.0)).collect();
    let z = forward.source_image(&clamped);
    let tm = forward.sheet_reference();
    let ms = z.iter().map(|v| (v - tm).powi(2)).sum::<f64>() / z.len().max(1) as f64;
    ms.sqrt() / tm.max(1e-12)
}

#[cfg(test)]
mod tests {
    use super::smoothed;

    #[test]
    fn smoothing_keeps_a_constant_and_the_mean_of_a_pattern() {
        let (ny, nx) = (12, 16);
        let flat = vec![0.7; ny * nx];
        assert!(smoothed(&flat, ny, nx, 2.0)
            .iter()
            .all(|v| (v - 0.7).abs() < 1e-12));
        // a checkerboard is finer than the kernel: it smooths to its mean inside the grid
        let board: Vec<f64> = (0..ny * nx)
            .map(|i| ((i / nx + i % nx) % 2) as f64)
            .collect();
        let s = smoothed(&board, ny, nx, 2.0);
        let centre = s[6 * nx + 8];
        assert!((centre - 0.5).abs() < 0.01, "{centre}");
        assert_eq!(smoothed(&board, ny, nx, 0.0), board);
    }
}
