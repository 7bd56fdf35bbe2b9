//! Small dense linear algebra for the localization fits.
//!
//! Parameter counts are at most a few tens (4 per tag, up to 5 tags, plus a handful of background
//! terms), so plain row-major `Vec<f64>` matrices with a Cholesky factorisation are all the fits
//! need. Symmetric systems are equilibrated by their diagonal first, because positions (metres),
//! amplitudes (counts x m^2) and background coefficients (counts) differ by many orders of
//! magnitude.

/// Solves `a x = b` for a symmetric positive definite `a` (row-major, `n x n`).
///
/// Returns `None` when `a` is not numerically positive definite.
pub(crate) fn solve_spd(a: &[f64], n: usize, b: &[f64]) -> Option<Vec<f64>> {
    let s = equilibration(a, n)?;
    let mut m = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..n {
            m[i * n + j] = a[i * n + j] * s[i] * s[j];
        }
    }
    cholesky_in_place(&mut m, n)?;
    let mut x: Vec<f64> = (0..n).map(|i| b[i] * s[i]).collect();
    cholesky_solve_in_place(&m, n, &mut x);
    for i in 0..n {
        x[i] *= s[i];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}

/// Inverse of a symmetric positive definite matrix (row-major), or `None` when it is singular.
pub(crate) fn inverse_spd(a: &[f64], n: usize) -> Option<Vec<f64>> {
    let s = equilibration(a, n)?;
    let mut m = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..n {
            m[i * n + j] = a[i * n + j] * s[i] * s[j];
        }
    }
    cholesky_in_place(&mut m, n)?;
    let mut inv = vec![0.0; n * n];
    let mut col = vec![0.0; n];
    for j in 0..n {
        col.iter_mut().for_each(|v| *v = 0.0);
        col[j] = 1.0;
        cholesky_solve_in_place(&m, n, &mut col);
        for i in 0..n {
            inv[i * n + j] = col[i] * s[i] * s[j];
        }
    }
    inv.iter().all(|v| v.is_finite()).then_some(inv)
}

/// `1/sqrt(a_ii)` per row, or `None` if a diagonal entry is not positive and finite.
fn equilibration(a: &[f64], n: usize) -> Option<Vec<f64>> {
    (0..n)
        .map(|i| {
            let d = a[i * n + i];
            (d > 0.0 && d.is_finite()).then(|| 1.0 / d.sqrt())
        })
        .collect()
}

/// Lower Cholesky factor in place (the upper triangle is left as is).
fn cholesky_in_place(m: &mut [f64], n: usize) -> Option<()> {
    for j in 0..n {
        let mut d = m[j * n + j];
        for k in 0..j {
            d -= m[j * n + k] * m[j * n + k];
        }
        // Relative pivot threshold on the equilibrated matrix (unit diagonal).
        if d <= 1e-13 || !d.is_finite() {
            return None;
        }
        let d = d.sqrt();
        m[j * n + j] = d;
        for i in j + 1..n {
            let mut v = m[i * n + j];
            for k in 0..j {
                v -= m[i * n + k] * m[j * n + k];
            }
            m[i * n + j] = v / d;
        }
    }
    Some(())
}

fn cholesky_solve_in_place(l: &[f64], n: usize, x: &mut [f64]) {
    for i in 0..n {
        let mut v = x[i];
        for k in 0..i {
            v -= l[i * n + k] * x[k];
        }
        x[i] = v / l[i * n + i];
    }
    for i in (0..n).rev() {
        let mut v = x[i];
        for k in i + 1..n {
            v -= l[k * n + i] * x[k];
        }
        x[i] = v / l[i * n + i];
    }
}

/// Eigen-decomposition of a symmetric 4x4 matrix by cyclic Jacobi rotations.
///
/// Returns the eigenvalues and the eigenvectors as columns of the second value.
pub(crate) fn jacobi_eigen4(mut a: [[f64; 4]; 4]) -> ([f64; 4], [[f64; 4]; 4]) {
    let mut v = [[0.0; 4]; 4];
    for (i, row) in v.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    for _sweep in 0..64 {
        let off: f64 = (0..4)
            .flat_map(|i| (0..4).filter(move |&j| j != i).map(move |j| (i, j)))
            .map(|(i, j)| a[i][j] * a[i][j])
            .sum();
        let scale: f64 = (0..4).map(|i| a[i][i] * a[i][i]).sum::<f64>() + off;
        if off <= 1e-30 * scale.max(f64::MIN_POSITIVE) {
            break;
        }
        for p in 0..4 {
            for q in p + 1..4 {
                if a[p][q] == 0.0 {
                    continue;
                }
                let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let t = if theta == 0.0 { 1.0 } else { t };
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for k in 0..4 {
                    let akp = a[k][p];
                    let akq = a[k][q];
                    a[k][p] = c * akp - s * akq;
                    a[k][q] = s * akp + c * akq;
                }
                for k in 0..4 {
                    let apk = a[p][k];
                    let aqk = a[q][k];
                    a[p][k] = c * apk - s * aqk;
                    a[q][k] = s * apk + c * aqk;
                }
                for k in 0..4 {
                    let vkp = v[k][p];
                    let vkq = v[k][q];
                    v[k][p] = c * vkp - s * vkq;
                    v[k][q] = s * vkp + c * vkq;
                }
            }
        }
    }
    ([a[0][0], a[1][1], a[2][2], a[3][3]], v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn solves_badly_scaled_spd_system() {
        // diag scales 1e-6 .. 1e8, well conditioned after equilibration.
        let s = [1e-3, 1.0, 1e4];
        let base = [4.0, 1.0, 0.5, 1.0, 3.0, 0.2, 0.5, 0.2, 2.0];
        let mut a = vec![0.0; 9];
        for i in 0..3 {
            for j in 0..3 {
                a[i * 3 + j] = base[i * 3 + j] * s[i] * s[j];
            }
        }
        let x_true = [3.0e3, -2.0, 1.0e-4];
        let b: Vec<f64> = (0..3)
            .map(|i| (0..3).map(|j| a[i * 3 + j] * x_true[j]).sum())
            .collect();
        let x = solve_spd(&a, 3, &b).unwrap();
        for i in 0..3 {
            assert!((x[i] - x_true[i]).abs() <= 1e-10 * x_true[i].abs());
        }
        let inv = inverse_spd(&a, 3).unwrap();
        for i in 0..3 {
            for j in 0..3 {
                let e: f64 = (0..3).map(|k| a[i * 3 + k] * inv[k * 3 + j]).sum();
                // Off-diagonal entries of A A^-1 carry the ratio of the row scales.
                let tol = 1e-12 * (s[i] / s[j]).max(1.0);
                assert!((e - f64::from(u8::from(i == j))).abs() < tol, "{i} {j} {e}");
            }
        }
        assert!(solve_spd(&[1.0, 1.0, 1.0, 1.0], 2, &[1.0, 1.0]).is_none());
    }

    #[test]
    fn jacobi_reconstructs_matrix() {
        let a = [
            [4.0, 1.0, -2.0, 0.5],
            [1.0, 3.0, 0.0, 1.0],
            [-2.0, 0.0, 5.0, 2.0],
            [0.5, 1.0, 2.0, -1.0],
        ];
        let (w, v) = jacobi_eigen4(a);
        for i in 0..4 {
            for j in 0..4 {
                let r: f64 = (0..4).map(|k| v[i][k] * w[k] * v[j][k]).sum();
                assert!((r - a[i][j]).abs() < 1e-12, "{i} {j}");
            }
        }
    }
}
