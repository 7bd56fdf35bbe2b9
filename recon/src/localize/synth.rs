//! Noiseless rendering of tag scenes: the tags' direct light, a smooth background and second
//! bounces off a floor plane and any number of other reflectors (side walls, a ceiling: the usual
//! model mismatch in real rooms).
//!
//! Noise is not drawn here (no RNG in `recon`): callers draw Poisson counts from the mean image,
//! after scaling it to a photon budget with [`scale_to_photons`].

use super::model::{
    kernel, Background, Brightness, CellLayout, Reflector, ReflectorCells, TagModel, Vec3, Wall,
};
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

/// A reflector of the scene (floor, side wall, ceiling: a rectangular patch) with its albedo.
#[derive(Debug, Clone, PartialEq)]
pub struct ReflectorClutter {
    /// Geometry and discretisation.
    pub reflector: Reflector,
    /// Albedo (0..1).
    pub albedo: f64,
}

impl From<FloorClutter> for ReflectorClutter {
    fn from(f: FloorClutter) -> Self {
        Self {
            reflector: Reflector {
                name: "floor".into(),
                centre: f.centre,
                normal: f.normal,
                half_size: [f.half_size; 2],
                patches: [f.patches; 2],
            },
            albedo: f.albedo,
        }
    }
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
    /// Optional second-bounce clutter off a floor.
    pub clutter: Option<FloorClutter>,
    /// Second bounces off further reflectors, each added to the image.
    pub reflectors: Vec<ReflectorClutter>,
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
    let floor = scene.clutter.map(ReflectorClutter::from);
    for c in floor.iter().chain(&scene.reflectors) {
        let clutter = reflector_bounce(wall, &scene.tags, c)?;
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
    reflector_bounce(wall, tags, &ReflectorClutter::from(*floor))
}

/// The second-bounce image of one reflector alone (pixel centres; it is smooth on the wall).
///
/// Each cell `q` (area `A`, normal `n_f`) receives `E_q = sum_k J_k n_f.(o_k - q)/|o_k - q|^3`,
/// reflects radiance `albedo E_q / pi`, and lights wall point `d` with
/// `(albedo E_q / pi) A cos(theta_f) n.(q - d)/|q - d|^3`: the kernel of
/// docs/physics-references.md D.1 applied twice.
pub fn reflector_bounce(
    wall: &Wall,
    tags: &[Tag],
    clutter: &ReflectorClutter,
) -> Result<Vec<f64>, LocalizeError> {
    if !(0.0..=1.0).contains(&clutter.albedo) {
        return Err(LocalizeError::InvalidOption {
            name: "clutter",
            reason: format!(
                "albedo of {:?} must be in 0..1, got {}",
                clutter.reflector.name, clutter.albedo
            ),
        });
    }
    let ReflectorCells {
        centres: cells,
        normal: nf,
        ..
    } = clutter.reflector.cells()?;
    let layout = CellLayout::new(&clutter.reflector, nf);
    let mut out = vec![0.0; wall.len()];
    for q in cells {
        let e_floor: f64 = tags
            .iter()
            .map(|t| t.intensity * kernel(t.position, q, nf))
            .sum();
        if e_floor <= 0.0 {
            continue;
        }
        // The patch as a Lambertian emitter of radiance albedo E / pi (the irradiance taken at
        // the cell's centre); each wall pixel receives it through the D.1 kernel, integrated
        // over the cell near the pixel (`CellLayout::transfer`).
        let radiance = clutter.albedo * e_floor;
        for (p, o) in out.iter_mut().enumerate() {
            *o += radiance * layout.transfer(wall, p, q, nf);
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
