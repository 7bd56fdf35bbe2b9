//! Stage-scan calibration: the rigid transform from stage coordinates to the wall frame.
//!
//! A stage moves the tag over a grid (thesis figs. 3-9, 3-10, docs/design.md 1); at each commanded
//! position `p_i` the tag is localized at `q_i`. The rigid transform `q = R p + t` minimising
//! `sum |R p_i + t - q_i|^2` is found in closed form by Horn's quaternion method (Horn 1987, J. Opt.
//! Soc. Am. A 4, 629): the rotation is the eigenvector of the largest eigenvalue of a symmetric 4x4
//! matrix built from the cross-covariance of the centred point sets. A planar (x-z) scan is fine;
//! collinear points leave a rotation undetermined and are rejected.

use super::linalg::jacobi_eigen4;
use super::model::{sub, Vec3};
use super::LocalizeError;

/// A rotation and translation, `q = rotation p + translation`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigidTransform {
    /// Rotation matrix, row-major.
    pub rotation: [[f64; 3]; 3],
    /// Translation, metres.
    pub translation: Vec3,
}

impl RigidTransform {
    /// Applies the transform to a point.
    pub fn apply(&self, p: Vec3) -> Vec3 {
        let r = &self.rotation;
        let mut q = self.translation;
        for (i, qi) in q.iter_mut().enumerate() {
            *qi += r[i][0] * p[0] + r[i][1] * p[1] + r[i][2] * p[2];
        }
        q
    }
}

/// The fitted transform and how well it explains the scan.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    /// Stage -> wall frame.
    pub transform: RigidTransform,
    /// Per point: estimated minus transformed commanded position, metres.
    pub residuals: Vec<Vec3>,
    /// Per point 3-D error, metres.
    pub errors: Vec<f64>,
    /// RMS of the 3-D errors, metres.
    pub rms: f64,
}

/// Fits the rigid transform from commanded stage positions to estimated wall-frame positions.
pub fn fit_rigid(stage: &[Vec3], estimated: &[Vec3]) -> Result<Calibration, LocalizeError> {
    if stage.len() != estimated.len() {
        return Err(LocalizeError::ShapeMismatch {
            what: "calibration point pairs",
            expected: stage.len(),
            found: estimated.len(),
        });
    }
    let n = stage.len();
    if let Some(index) = stage
        .iter()
        .chain(estimated)
        .position(|p| p.iter().any(|v| !v.is_finite()))
    {
        return Err(LocalizeError::NonFinite {
            what: "calibration points",
            index,
        });
    }
    if n < 3 {
        return Err(LocalizeError::DegenerateCalibration { points: n });
    }
    let mean = |v: &[Vec3]| {
        let mut m = [0.0; 3];
        for p in v {
            for a in 0..3 {
                m[a] += p[a] / n as f64;
            }
        }
        m
    };
    let (pc, qc) = (mean(stage), mean(estimated));
    // Cross-covariance S_ab = sum p_a q_b and the stage scatter (for the collinearity check).
    let mut s = [[0.0; 3]; 3];
    let mut spread = [[0.0; 3]; 3];
    for (p, q) in stage.iter().zip(estimated) {
        let (p, q) = (sub(*p, pc), sub(*q, qc));
        for a in 0..3 {
            for b in 0..3 {
                s[a][b] += p[a] * q[b];
                spread[a][b] += p[a] * p[b];
            }
        }
    }
    // Collinear (or coincident) stage points: the scatter has rank < 2. Its second invariant
    // (sum of the 2x2 principal minors) vanishes exactly then.
    let trace = spread[0][0] + spread[1][1] + spread[2][2];
    let minors = spread[0][0] * spread[1][1] - spread[0][1] * spread[1][0]
        + spread[0][0] * spread[2][2]
        - spread[0][2] * spread[2][0]
        + spread[1][1] * spread[2][2]
        - spread[1][2] * spread[2][1];
    if trace.is_nan() || trace <= 0.0 || minors <= 1e-10 * trace * trace {
        return Err(LocalizeError::DegenerateCalibration { points: n });
    }
    let (sxx, sxy, sxz) = (s[0][0], s[0][1], s[0][2]);
    let (syx, syy, syz) = (s[1][0], s[1][1], s[1][2]);
    let (szx, szy, szz) = (s[2][0], s[2][1], s[2][2]);
    let m = [
        [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
        [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
        [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
        [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
    ];
    let (w, v) = jacobi_eigen4(m);
    let imax = (0..4).max_by(|&a, &b| w[a].total_cmp(&w[b])).unwrap_or(0);
    let (q0, qx, qy, qz) = (v[0][imax], v[1][imax], v[2][imax], v[3][imax]);
    let rotation = [
        [
            q0 * q0 + qx * qx - qy * qy - qz * qz,
            2.0 * (qx * qy - q0 * qz),
            2.0 * (qx * qz + q0 * qy),
        ],
        [
            2.0 * (qy * qx + q0 * qz),
            q0 * q0 - qx * qx + qy * qy - qz * qz,
            2.0 * (qy * qz - q0 * qx),
        ],
        [
            2.0 * (qz * qx - q0 * qy),
            2.0 * (qz * qy + q0 * qx),
            q0 * q0 - qx * qx - qy * qy + qz * qz,
        ],
    ];
    let mut transform = RigidTransform {
        rotation,
        translation: [0.0; 3],
    };
    let rp = transform.apply(pc);
    transform.translation = sub(qc, rp);
    let residuals: Vec<Vec3> = stage
        .iter()
        .zip(estimated)
        .map(|(p, q)| sub(*q, transform.apply(*p)))
        .collect();
    let errors: Vec<f64> = residuals
        .iter()
        .map(|r| (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt())
        .collect();
    let rms = (errors.iter().map(|e| e * e).sum::<f64>() / n as f64).sqrt();
    Ok(Calibration {
        transform,
        residuals,
        errors,
        rms,
    })
}
