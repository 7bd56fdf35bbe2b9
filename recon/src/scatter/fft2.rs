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
        rf.process(data);
        tmp.resize(r * c, Complex64::new(0.0, 0.0));
        for y in 0..r {
            for x in 0..c {
                tmp[x * r + y] = data[y * c + x];
            }
        }
        cf.process(tmp);
        for y in 0..r {
            for x in 0..c {
                data[y * c + x] = tmp[x * r + y];
            }
        }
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
