//! Synthetic measurements for tests and demos: masks, and histograms drawn from either forward
//! model with Poisson noise at a chosen photon budget plus dark counts.

use rand::Rng;

use super::model::Forward;
use super::transfer::Component;

/// Built-in masks (1 = clear, 0 = opaque).
#[derive(Clone, Copy, Debug, PartialEq)]
#[non_exhaustive]
pub enum MaskShape {
    /// A capital "A" of strokes `stroke_mm` wide filling most of the field of view.
    LetterA {
        /// Stroke width, mm.
        stroke_mm: f64,
    },
    /// Two bars meeting at the top, opening towards the bottom.
    Wedge {
        /// Bar width, mm.
        stroke_mm: f64,
    },
    /// Two vertical slits (bars `width_mm` x `length_mm`) with centres `spacing_mm` apart.
    TwoSlits {
        /// Centre-to-centre spacing, mm.
        spacing_mm: f64,
        /// Slit width, mm (thesis: 2).
        width_mm: f64,
        /// Slit length, mm (thesis: 10).
        length_mm: f64,
    },
}

fn segment_distance(p: (f64, f64), a: (f64, f64), b: (f64, f64)) -> f64 {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let l2 = dx * dx + dy * dy;
    let t = if l2 > 0.0 {
        (((p.0 - a.0) * dx + (p.1 - a.1) * dy) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let (cx, cy) = (a.0 + t * dx, a.1 + t * dy);
    ((p.0 - cx).powi(2) + (p.1 - cy).powi(2)).sqrt()
}

/// Rasterises a mask on `ny x nx` pixels of `pitch_mm` (row-major, row 0 at the top), with
/// 4 x 4 supersampling so edges carry partial transmission.
pub fn mask(shape: MaskShape, ny: usize, nx: usize, pitch_mm: f64) -> Vec<f64> {
    let (w, h) = (nx as f64 * pitch_mm, ny as f64 * pitch_mm);
    let inside = |x: f64, y: f64| -> bool {
        match shape {
            MaskShape::LetterA { stroke_mm } => {
                let apex = (0.5 * w, 0.12 * h);
                let (bl, br) = ((0.18 * w, 0.88 * h), (0.82 * w, 0.88 * h));
                let bar_y = 0.62 * h;
                let lx = apex.0 + (bl.0 - apex.0) * (bar_y - apex.1) / (bl.1 - apex.1);
                let rx = apex.0 + (br.0 - apex.0) * (bar_y - apex.1) / (br.1 - apex.1);
                let r = 0.5 * stroke_mm;
                segment_distance((x, y), apex, bl) < r
                    || segment_distance((x, y), apex, br) < r
                    || segment_distance((x, y), (lx, bar_y), (rx, bar_y)) < r
            }
            MaskShape::Wedge { stroke_mm } => {
                let apex = (0.5 * w, 0.12 * h);
                let r = 0.5 * stroke_mm;
                segment_distance((x, y), apex, (0.25 * w, 0.88 * h)) < r
                    || segment_distance((x, y), apex, (0.75 * w, 0.88 * h)) < r
            }
            MaskShape::TwoSlits {
                spacing_mm,
                width_mm,
                length_mm,
            } => {
                let (cx, cy) = (0.5 * w, 0.5 * h);
                (y - cy).abs() < 0.5 * length_mm
                    && ((x - (cx - 0.5 * spacing_mm)).abs() < 0.5 * width_mm
                        || (x - (cx + 0.5 * spacing_mm)).abs() < 0.5 * width_mm)
            }
        }
    };
    let ss = 4;
    let mut out = vec![0.0; ny * nx];
    for iy in 0..ny {
        for ix in 0..nx {
            let mut c = 0;
            for sy in 0..ss {
                for sx in 0..ss {
                    let x = (ix as f64 + (sx as f64 + 0.5) / ss as f64) * pitch_mm;
                    let y = (iy as f64 + (sy as f64 + 0.5) / ss as f64) * pitch_mm;
                    c += inside(x, y) as usize;
                }
            }
            out[iy * nx + ix] = c as f64 / (ss * ss) as f64;
        }
    }
    out
}

/// What to synthesise.
#[derive(Clone, Debug, PartialEq)]
pub struct SynthSpec {
    /// True mu_a, 1/mm.
    pub mu_a: f64,
    /// True mu_s', 1/mm.
    pub mu_s_prime: f64,
    /// Expected number of signal photons in the whole histogram.
    pub photons: f64,
    /// Expected dark counts per pixel per bin.
    pub dark_per_bin: f64,
}

/// Expected counts `[t][y][x]` for `mask` under `forward`'s model, scaled to `spec.photons`
/// signal photons, plus the dark level.
pub fn expected_counts(forward: &Forward, mask: &[f64], spec: &SynthSpec) -> Vec<f64> {
    let p = forward.pieces(spec.mu_a, spec.mu_s_prime);
    let mut u = forward.response(&p, Component::Value, mask);
    u.iter_mut().for_each(|v| *v = v.max(0.0));
    let total: f64 = u.iter().sum();
    let scale = if total > 0.0 {
        spec.photons / total
    } else {
        0.0
    };
    u.iter_mut()
        .for_each(|v| *v = *v * scale + spec.dark_per_bin);
    u
}

/// A Poisson draw of the expected counts.
pub fn poisson_draw<R: Rng + ?Sized>(expected: &[f64], rng: &mut R) -> Vec<f64> {
    crate::stats::poisson_draws(expected, rng)
}
