//! Noiseless rendering of tag scenes: the tags' direct light, a smooth background and an optional
//! second bounce off a floor plane (the usual model mismatch in real rooms).
//!
//! Noise is not drawn here (no RNG in `recon`): callers draw Poisson counts from the mean image,
//! after scaling it to a photon budget with [`scale_to_photons`].

use super::model::{dot, kernel, sub, Background, Brightness, TagModel, Vec3, Wall};
use super::LocalizeError;

/// A tag: position (metres) and radiant intensity in image units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tag {
    /// Position in the wall frame, metres.
    pub position: Vec3,
    /// Radiant intensity `J` (image units: counts per unit gain times m^2).
    pub intensity: f64,
}

/// A Lambertian floor (or side wall) that relays tag light to the wall: a square patch of a plane.
///
/// Each floor patch receives `E_f = J n_f.(o - q)/|o - q|^3` from every tag, reflects radiance
/// `albedo E_f / pi`, and lights wall point `d` with `L cos(theta_f) cos(theta_w) A / r^2`: the
/// kernel of docs/physics-references.md D.1 applied twice.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FloorClutter {
    /// Centre of the floor patch, metres.
    pub centre: Vec3,
    /// Floor normal (pointing into the room).
    pub normal: Vec3,
    /// Half the side of the square patch, metres.
    pub half_size: f64,
    /// Floor albedo (0..1).
    pub albedo: f64,
    /// Patches per side of the discretisation.
    pub patches: usize,
}

/// A scene to render.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    /// The tags.
    pub tags: Vec<Tag>,
    /// Background model.
    pub background: Background,
    /// Its coefficients (length `background.n_terms()`).
    pub background_coefficients: Vec<f64>,
    /// Optional second-bounce clutter.
    pub clutter: Option<FloorClutter>,
    /// Footprint points per pixel axis (1..=4).
    pub subpixel: usize,
}

/// The mean image of a scene on `wall` (row-major, one value per pixel).
pub fn render(wall: &Wall, scene: &Scene) -> Result<Vec<f64>, LocalizeError> {
    if scene.background_coefficients.len() != scene.background.n_terms() {
        return Err(LocalizeError::ShapeMismatch {
            what: "background coefficients",
            expected: scene.background.n_terms(),
            found: scene.background_coefficients.len(),
        });
    }
    let model = TagModel::new(
        wall,
        scene.tags.len(),
        scene.background,
        Brightness::Free,
        scene.subpixel,
    )?;
    let mut theta = Vec::with_capacity(model.n_params());
    for t in &scene.tags {
        theta.extend_from_slice(&t.position);
    }
    theta.extend(scene.tags.iter().map(|t| t.intensity));
    theta.extend_from_slice(&scene.background_coefficients);
    let mut mu = vec![0.0; wall.len()];
    model.evaluate(&theta, &mut mu);
    if let Some(c) = &scene.clutter {
        let clutter = second_bounce(wall, &scene.tags, c)?;
        for (m, c) in mu.iter_mut().zip(clutter) {
            *m += c;
        }
    }
    Ok(mu)
}

/// The second-bounce image alone (pixel centres; the floor term is smooth on the wall).
pub fn second_bounce(
    wall: &Wall,
    tags: &[Tag],
    floor: &FloorClutter,
) -> Result<Vec<f64>, LocalizeError> {
    let nf = {
        let l = dot(floor.normal, floor.normal).sqrt();
        if l == 0.0 || !l.is_finite() {
            return Err(LocalizeError::InvalidNormal { index: None });
        }
        [
            floor.normal[0] / l,
            floor.normal[1] / l,
            floor.normal[2] / l,
        ]
    };
    if floor.patches == 0
        || floor.half_size.is_nan()
        || floor.half_size <= 0.0
        || !(0.0..=1.0).contains(&floor.albedo)
    {
        return Err(LocalizeError::InvalidOption {
            name: "clutter",
            reason: "needs patches >= 1, half_size > 0 and albedo in 0..1".into(),
        });
    }
    // Two unit vectors spanning the floor.
    let helper = if nf[0].abs() < 0.9 {
        [1.0, 0.0, 0.0]
    } else {
        [0.0, 1.0, 0.0]
    };
    let t1 = {
        let c = [
            nf[1] * helper[2] - nf[2] * helper[1],
            nf[2] * helper[0] - nf[0] * helper[2],
            nf[0] * helper[1] - nf[1] * helper[0],
        ];
        let l = dot(c, c).sqrt();
        [c[0] / l, c[1] / l, c[2] / l]
    };
    let t2 = [
        nf[1] * t1[2] - nf[2] * t1[1],
        nf[2] * t1[0] - nf[0] * t1[2],
        nf[0] * t1[1] - nf[1] * t1[0],
    ];
    let m = floor.patches;
    let step = 2.0 * floor.half_size / m as f64;
    let area = step * step;
    let mut out = vec![0.0; wall.len()];
    for i in 0..m {
        for j in 0..m {
            let a = -floor.half_size + (i as f64 + 0.5) * step;
            let b = -floor.half_size + (j as f64 + 0.5) * step;
            let q = [
                floor.centre[0] + a * t1[0] + b * t2[0],
                floor.centre[1] + a * t1[1] + b * t2[1],
                floor.centre[2] + a * t1[2] + b * t2[2],
            ];
            let e_floor: f64 = tags
                .iter()
                .map(|t| t.intensity * kernel(t.position, q, nf))
                .sum();
            if e_floor <= 0.0 {
                continue;
            }
            // The patch as a Lambertian emitter: intensity towards d is
            // (albedo E / pi) A cos(theta_f); the wall then receives it through the D.1 kernel.
            let radiance = floor.albedo * e_floor / std::f64::consts::PI;
            for (p, o) in out.iter_mut().enumerate() {
                let d = wall.points()[p];
                let v = sub(d, q);
                let r = dot(v, v).sqrt();
                let cos_f = dot(nf, v) / r;
                if cos_f <= 0.0 {
                    continue;
                }
                let intensity = radiance * area * cos_f;
                *o += wall.gain()[p] * intensity * kernel(q, d, wall.normals()[p]);
            }
        }
    }
    Ok(out)
}

/// Scales a mean image so that it sums to `photons`; returns the factor applied.
pub fn scale_to_photons(image: &mut [f64], photons: f64) -> Result<f64, LocalizeError> {
    let total: f64 = image.iter().sum();
    if !(total.is_finite() && total > 0.0 && photons.is_finite() && photons > 0.0) {
        return Err(LocalizeError::InvalidOption {
            name: "photons",
            reason: format!("cannot scale an image of total {total} to {photons} photons"),
        });
    }
    let f = photons / total;
    image.iter_mut().for_each(|v| *v *= f);
    Ok(f)
}
