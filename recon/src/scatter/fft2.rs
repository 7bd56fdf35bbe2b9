//! Complex 2-D FFTs on the lateral domain (rows x columns, row-major), with scratch kept.

use std::sync::Arc;

use rustfft::num_complex::Complex64;
use rustfft::{Fft, FftPlanner};

/// Forward and inverse 2-D transforms of one size.
#[derive(Clone)]
pub struct Fft2 {
    rows: usize,
    cols: usize,
    row_fwd: Arc<dyn Fft<f64>>,
    row_inv: Arc<dyn Fft<f64>>,
    col_fwd: Arc<dyn Fft<f64>>,
    col_inv: Arc<dyn Fft<f64>>,
}

impl std::fmt::Debug for Fft2 {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Fft2({}x{})", self.rows, self.cols)
    }
}

impl Fft2 {
    /// Plans for `rows x cols`.
    pub fn new(rows: usize, cols: usize) -> Self {
        let mut p = FftPlanner::new();
        Fft2 {
            rows,
            cols,
            row_fwd: p.plan_fft_forward(cols),
            row_inv: p.plan_fft_inverse(cols),
            col_fwd: p.plan_fft_forward(rows),
            col_inv: p.plan_fft_inverse(rows),
        }
    }

    fn run(&self, data: &mut [Complex64], inverse: bool, tmp: &mut Vec<Complex64>) {
        let (r, c) = (self.rows, self.cols);
        let (rf, cf) = if inverse {
            (&self.row_inv, &self.col_inv)
        } else {
            (&self.row_fwd, &self.col_fwd)
        };
        // one buffer for the transposed image and the transforms' scratch, kept by the caller
        let scratch = rf
            .get_inplace_scratch_len()
            .max(cf.get_inplace_scratch_len());
        tmp.resize(r * c + scratch, Complex64::new(0.0, 0.0));
        let (cols, scratch) = tmp.split_at_mut(r * c);
        rf.process_with_scratch(data, scratch);
        transpose(data, cols, r, c);
        cf.process_with_scratch(cols, scratch);
        transpose(cols, data, c, r);
    }

    /// In-place forward transform.
    pub fn forward(&self, data: &mut [Complex64], tmp: &mut Vec<Complex64>) {
        self.run(data, false, tmp);
    }

    /// In-place inverse transform, normalised (inverse(forward(x)) = x).
    pub fn inverse(&self, data: &mut [Complex64], tmp: &mut Vec<Complex64>) {
        self.run(data, true, tmp);
        let s = 1.0 / (self.rows * self.cols) as f64;
        data.iter_mut().for_each(|v| *v *= s);
    }
}

/// `to[x * rows + y] = from[y * cols + x]`, in tiles that stay in the first-level cache.
fn transpose(from: &[Complex64], to: &mut [Complex64], rows: usize, cols: usize) {
    const TILE: usize = 8;
    for y0 in (0..rows).step_by(TILE) {
        for x0 in (0..cols).step_by(TILE) {
            for y in y0..(y0 + TILE).min(rows) {
                for x in x0..(x0 + TILE).min(cols) {
                    to[x * rows + y] = from[y * cols + x];
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The 2-D transform against the DFT's definition, on a non-square size that is not a
    /// multiple of the transpose's tile.
    #[test]
    fn forward_is_the_dft_and_inverse_undoes_it() {
        let (r, c) = (6, 10);
        let x: Vec<Complex64> = (0..r * c)
            .map(|i| Complex64::new((i as f64 * 0.37).sin(), (i as f64 * 0.11).cos()))
            .collect();
        let mut y = x.clone();
        let mut tmp = Vec::new();
        let f = Fft2::new(r, c);
        f.forward(&mut y, &mut tmp);
        for (ky, kx) in [(0, 0), (1, 3), (5, 9), (3, 5)] {
            let mut d = Complex64::new(0.0, 0.0);
            for yy in 0..r {
                for xx in 0..c {
                    let ph = -2.0
                        * std::f64::consts::PI
                        * ((ky * yy) as f64 / r as f64 + (kx * xx) as f64 / c as f64);
                    d += x[yy * c + xx] * Complex64::new(ph.cos(), ph.sin());
                }
            }
            assert!((y[ky * c + kx] - d).norm() < 1e-12, "({ky}, {kx})");
        }
        f.inverse(&mut y, &mut tmp);
        for (a, b) in x.iter().zip(&y) {
            assert!((a - b).norm() < 1e-14);
        }
    }
}
