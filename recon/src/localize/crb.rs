//! The Cramer-Rao bound for a tag scene and photon budget.
//!
//! For independent Poisson pixel counts with means `mu_p(theta)` the Fisher information is
//! `F_ab = sum_p (d mu_p/d theta_a)(d mu_p/d theta_b) / mu_p` and any unbiased estimator has
//! `Cov(theta_hat) >= F^-1` (docs/physics-references.md D.4; Ober, Ram, Ward 2004). The bound is
//! computed from the same [`TagModel`] the fits use, including the nuisance parameters
//! (intensities, background), so it is the bound for the estimator that does not know them.

use super::linalg::inverse_spd;
use super::lm::weighted_gram;
use super::model::norm;
use super::model::{Background, Brightness, Reflector, TagModel, Vec3, Wall};
use super::order::{fisher_information, fisher_weights};
use super::synth::{ReflectorClutter, Tag};
use super::{LocalizeError, NoiseModel};

/// The bound for every tag.
#[derive(Debug, Clone, PartialEq)]
pub struct CramerRao {
    /// Lower bound on the standard deviation per axis and tag, metres.
    pub sigma: Vec<Vec3>,
    /// Lower bound on the 3-D RMS error per tag, `sqrt(trace)` of its 3x3 position block, metres.
    pub rms_3d: Vec<f64>,
    /// Lower bound on the intensity standard deviation per tag (free brightness only; `None`
    /// with a laser spot).
    pub intensity_sigma: Option<Vec<f64>>,
    /// The full inverse Fisher information (`n_params x n_params`, row-major).
    pub covariance: Vec<f64>,
}

/// The Cramer-Rao bound for `tags` (intensities in image units, i.e. already at the photon
/// budget) on `wall` with background `background` / `coefficients`, with Poisson noise.
///
/// Returns [`LocalizeError::InvalidOption`] when the Fisher information is singular (e.g. two tags
/// at the same place).
pub fn cramer_rao(
    wall: &Wall,
    tags: &[Tag],
    background: Background,
    coefficients: &[f64],
    subpixel: usize,
) -> Result<CramerRao, LocalizeError> {
    cramer_rao_with_reflectors(wall, tags, background, coefficients, &[], subpixel)
}

/// [`cramer_rao`] for a scene whose light also reaches the wall by second bounces off
/// `reflectors` (their albedos free parameters of the model, as in a fit with
/// [`LocalizeOptions::reflectors`](super::LocalizeOptions::reflectors)): the bound of the
/// estimator that knows the reflectors' geometry but not their albedos.
pub fn cramer_rao_with_reflectors(
    wall: &Wall,
    tags: &[Tag],
    background: Background,
    coefficients: &[f64],
    reflectors: &[ReflectorClutter],
    subpixel: usize,
) -> Result<CramerRao, LocalizeError> {
    bound(
        wall,
        tags,
        background,
        coefficients,
        reflectors,
        subpixel,
        false,
    )
}

/// [`cramer_rao_with_reflectors`] for the estimator that knows neither the reflectors' albedos
/// nor where they are: each reflector's offset along its normal is one more parameter (the
/// room search's, module `room`), its derivative by central differences of the model over
/// +-1 mm. The bound for a room nobody described.
pub fn cramer_rao_with_unknown_reflectors(
    wall: &Wall,
    tags: &[Tag],
    background: Background,
    coefficients: &[f64],
    reflectors: &[ReflectorClutter],
    subpixel: usize,
) -> Result<CramerRao, LocalizeError> {
    bound(
        wall,
        tags,
        background,
        coefficients,
        reflectors,
        subpixel,
        true,
    )
}

/// The model of a scene and its parameters (tags, intensities, albedos, background).
fn scene_model(
    wall: &Wall,
    tags: &[Tag],
    background: Background,
    coefficients: &[f64],
    reflectors: &[ReflectorClutter],
    subpixel: usize,
) -> Result<(TagModel, Vec<f64>), LocalizeError> {
    let geometry: Vec<Reflector> = reflectors.iter().map(|r| r.reflector.clone()).collect();
    let mut model = TagModel::new(wall, tags.len(), background, Brightness::Free, subpixel)?;
    if !geometry.is_empty() {
        model = model.with_reflectors(wall, &geometry)?;
    }
    let mut theta = Vec::with_capacity(model.n_params());
    for t in tags {
        theta.extend_from_slice(&t.position);
    }
    theta.extend(tags.iter().map(|t| t.intensity));
    theta.extend(reflectors.iter().map(|r| r.albedo));
    theta.extend_from_slice(coefficients);
    Ok((model, theta))
}

fn bound(
    wall: &Wall,
    tags: &[Tag],
    background: Background,
    coefficients: &[f64],
    reflectors: &[ReflectorClutter],
    subpixel: usize,
    poses_unknown: bool,
) -> Result<CramerRao, LocalizeError> {
    if coefficients.len() != background.n_terms() {
        return Err(LocalizeError::ShapeMismatch {
            what: "background coefficients",
            expected: background.n_terms(),
            found: coefficients.len(),
        });
    }
    let (model, theta) = scene_model(wall, tags, background, coefficients, reflectors, subpixel)?;
    let (f, np) = if poses_unknown {
        let n = model.n_pixels();
        let np0 = model.n_params();
        let mut mu = vec![0.0; n];
        let mut jac = vec![0.0; n * np0];
        model.evaluate_with_jacobian(&theta, &mut mu, &mut jac);
        const H: f64 = 1e-3;
        for r in 0..reflectors.len() {
            let mut column = vec![0.0; n];
            for (sign, step) in [(1.0, H), (-1.0, -H)] {
                let mut moved = reflectors.to_vec();
                let c = &mut moved[r].reflector;
                let nrm = norm(c.normal);
                for a in 0..3 {
                    // A larger offset moves the plane away from the room, against its normal.
                    c.centre[a] -= step * c.normal[a] / nrm;
                }
                let (m, t) = scene_model(wall, tags, background, coefficients, &moved, subpixel)?;
                let mut out = vec![0.0; n];
                m.evaluate(&t, &mut out);
                for (col, v) in column.iter_mut().zip(out) {
                    *col += sign * v / (2.0 * H);
                }
            }
            jac.extend(column);
        }
        let np = np0 + reflectors.len();
        let w = fisher_weights(&mu, NoiseModel::Poisson, 1.0);
        let mut f = vec![0.0; np * np];
        weighted_gram(&jac, n, np, &w, &mut f);
        (f, np)
    } else {
        let np = model.n_params();
        (
            fisher_information(&model, &theta, NoiseModel::Poisson, 1.0),
            np,
        )
    };
    let cov = inverse_spd(&f, np).ok_or(LocalizeError::InvalidOption {
        name: "scene",
        reason: "the Fisher information is singular (tags coincide or see no pixel)".into(),
    })?;
    let k = tags.len();
    let sigma: Vec<Vec3> = (0..k)
        .map(|j| {
            let s = |a: usize| cov[(3 * j + a) * np + 3 * j + a].sqrt();
            [s(0), s(1), s(2)]
        })
        .collect();
    let rms_3d = sigma
        .iter()
        .map(|s| (s[0] * s[0] + s[1] * s[1] + s[2] * s[2]).sqrt())
        .collect();
    let intensity_sigma = Some(
        (0..k)
            .map(|j| cov[(3 * k + j) * np + 3 * k + j].sqrt())
            .collect(),
    );
    Ok(CramerRao {
        sigma,
        rms_3d,
        intensity_sigma,
        covariance: cov,
    })
}
