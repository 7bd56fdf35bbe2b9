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

    /// The buffer for the transposed image and the transforms' scratch, kept by the caller.
    fn buffers<'a>(
        &self,
        tmp: &'a mut Vec<Complex64>,
    ) -> (&'a mut [Complex64], &'a mut [Complex64]) {
        let scratch = self
            .row_fwd
            .get_inplace_scratch_len()
            .max(self.col_fwd.get_inplace_scratch_len())
            .max(self.row_inv.get_inplace_scratch_len())
            .max(self.col_inv.get_inplace_scratch_len());
        tmp.resize(self.rows * self.cols + scratch, Complex64::new(0.0, 0.0));
        tmp.split_at_mut(self.rows * self.cols)
    }

    /// In-place forward transform of an image whose rows from `nonzero_rows` on are zero (their
    /// row transforms are zero and skipped).
    pub fn forward_top(
        &self,
        data: &mut [Complex64],
        tmp: &mut Vec<Complex64>,
        nonzero_rows: usize,
    ) {
        let (r, c) = (self.rows, self.cols);
        let (cols, scratch) = self.buffers(tmp);
        self.row_fwd
            .process_with_scratch(&mut data[..nonzero_rows.min(r) * c], scratch);
        transpose(data, cols, r, c);
        self.col_fwd.process_with_scratch(cols, scratch);
        transpose(cols, data, c, r);
    }

    /// In-place inverse transform, normalised, of which only the rows before `rows_needed` are
    /// computed (the columns are transformed first, then only those rows; later rows are left
    /// half-transformed).
    pub fn inverse_top(
        &self,
        data: &mut [Complex64],
        tmp: &mut Vec<Complex64>,
        rows_needed: usize,
    ) {
        let (r, c) = (self.rows, self.cols);
        let keep = rows_needed.min(r) * c;
        let (cols, scratch) = self.buffers(tmp);
        transpose(data, cols, r, c);
        self.col_inv.process_with_scratch(cols, scratch);
        transpose(cols, data, c, r);
        self.row_inv
            .process_with_scratch(&mut data[..keep], scratch);
        let s = 1.0 / (r * c) as f64;
        data[..keep].iter_mut().for_each(|v| *v *= s);
    }

    /// In-place forward transform.
    pub fn forward(&self, data: &mut [Complex64], tmp: &mut Vec<Complex64>) {
        self.forward_top(data, tmp, self.rows);
    }

    /// In-place inverse transform, normalised (inverse(forward(x)) = x).
    pub fn inverse(&self, data: &mut [Complex64], tmp: &mut Vec<Complex64>) {
        self.inverse_top(data, tmp, self.rows);
    }
}

/// The index of frequency `(-y, -x)` on a `rows x cols` grid (row-major): where a real image's
/// spectrum holds the conjugate of the value at `(y, x)`.
pub fn conjugate_index(rows: usize, cols: usize, y: usize, x: usize) -> usize {
    ((rows - y) % rows) * cols + (cols - x) % cols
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
        // an image that is zero from row 4 on, transformed with those rows skipped, and only
        // its first 4 rows brought back
        let mut top = x.clone();
        top[4 * c..]
            .iter_mut()
            .for_each(|v| *v = Complex64::new(0.0, 0.0));
        let mut full = top.clone();
        f.forward(&mut full, &mut tmp);
        let mut part = top.clone();
        f.forward_top(&mut part, &mut tmp, 4);
        for (a, b) in full.iter().zip(&part) {
            assert!((a - b).norm() < 1e-12);
        }
        f.inverse_top(&mut part, &mut tmp, 4);
        for (a, b) in top[..4 * c].iter().zip(&part[..4 * c]) {
            assert!((a - b).norm() < 1e-14);
        }
    }
}
