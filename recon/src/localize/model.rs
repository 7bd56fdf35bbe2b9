//! Forward model for K tags seen on a relay wall, with its analytic Jacobian.
//!
//! Physics (docs/design.md 4.2, docs/physics-references.md D.1): a tag at `o` emits isotropically with
//! radiant intensity `J`; a Lambertian wall point `d` with unit normal `n` receives the irradiance
//! `E(d) = J n.(o - d) / |o - d|^3` (zero where `n.(o - d) <= 0`), and the camera pixel looking at
//! `d` records `gain_d E(d)` (the albedo/pi and the camera's etendue are folded into the per-pixel
//! gain), plus a background. Images of several tags add. Each pixel averages the kernel over its
//! footprint on the wall with `S x S` Gauss-Legendre points, because the camera integrates over the
//! footprint (this matters for tags within a few pixel pitches of the wall).
//!
//! With the optional laser spot ([`Brightness::LaserSpot`]) a tag's intensity is not free but
//! follows its excitation: the spot is a small Lambertian patch of the same wall, so by the same
//! kernel the tag receives `n_s.(o - s) / |o - s|^3` and `J_k = eta * n_s.(o_k - s)/|o_k - s|^3`
//! with one efficiency `eta` shared by all tags.
//!
//! The parameter vector is laid out as `[o_1 (3), ..., o_K (3), brightness, background]`, where
//! brightness is `J_1..J_K` (free) or `eta` (laser spot), and background holds the coefficients
//! of [`Background`]'s polynomial basis in normalised pixel coordinates.

use std::sync::{Arc, OnceLock};

use super::LocalizeError;

/// A point or vector in the wall frame, metres.
pub type Vec3 = [f64; 3];

pub(crate) fn dot(a: Vec3, b: Vec3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

pub(crate) fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

pub(crate) fn norm(a: Vec3) -> f64 {
    dot(a, a).sqrt()
}

fn normalised(n: Vec3) -> Option<Vec3> {
    let l = norm(n);
    (l.is_finite() && l > 1e-12).then(|| [n[0] / l, n[1] / l, n[2] / l])
}

/// Wall normals: one for the whole wall, or one per pixel.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum Normals {
    /// The same normal for every pixel (a planar wall).
    Uniform(Vec3),
    /// One normal per pixel, row-major like the points.
    PerPixel(Vec<Vec3>),
}

/// The relay wall as the camera sees it: one wall point, normal and gain per pixel.
///
/// Pixels are row-major, `rows x cols`, the same layout as the image.
#[derive(Debug, Clone, PartialEq)]
pub struct Wall {
    rows: usize,
    cols: usize,
    points: Vec<Vec3>,
    normals: Vec<Vec3>,
    gain: Vec<f64>,
    du: Vec<Vec3>,
    dv: Vec<Vec3>,
    /// Footprint samples per subpixel count, built on first use and shared by every model of
    /// this wall.
    footprints: FootprintCache,
}

/// See [`Wall::footprints`]; derived data, so it takes no part in equality.
#[derive(Clone, Default)]
struct FootprintCache([OnceLock<Arc<Footprints>>; 4]);

impl PartialEq for FootprintCache {
    fn eq(&self, _: &Self) -> bool {
        true
    }
}

impl std::fmt::Debug for FootprintCache {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("FootprintCache")
    }
}

impl Wall {
    /// A wall from one point per pixel (e.g. `wall_points.npy`, `rows x cols x 3`, metres).
    ///
    /// Normals are normalised here; a zero-length or non-finite normal is an error naming the
    /// pixel. The footprint of each pixel on the wall is taken from the steps to its neighbours.
    pub fn new(
        rows: usize,
        cols: usize,
        points: Vec<Vec3>,
        normals: Normals,
    ) -> Result<Self, LocalizeError> {
        let n = rows * cols;
        if n == 0 {
            return Err(LocalizeError::ShapeMismatch {
                what: "wall",
                expected: 1,
                found: 0,
            });
        }
        if points.len() != n {
            return Err(LocalizeError::ShapeMismatch {
                what: "wall points",
                expected: n,
                found: points.len(),
            });
        }
        if let Some(index) = points.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
            return Err(LocalizeError::NonFinite {
                what: "wall points",
                index,
            });
        }
        let normals = match normals {
            Normals::Uniform(v) => {
                let u = normalised(v).ok_or(LocalizeError::InvalidNormal { index: None })?;
                vec![u; n]
            }
            Normals::PerPixel(v) => {
                if v.len() != n {
                    return Err(LocalizeError::ShapeMismatch {
                        what: "wall normals",
                        expected: n,
                        found: v.len(),
                    });
                }
                v.into_iter()
                    .enumerate()
                    .map(|(i, x)| {
                        normalised(x).ok_or(LocalizeError::InvalidNormal { index: Some(i) })
                    })
                    .collect::<Result<Vec<_>, _>>()?
            }
        };
        let step = |a: usize, b: usize, span: f64| -> Vec3 {
            let d = sub(points[b], points[a]);
            [d[0] / span, d[1] / span, d[2] / span]
        };
        let mut du = vec![[0.0; 3]; n];
        let mut dv = vec![[0.0; 3]; n];
        for r in 0..rows {
            for c in 0..cols {
                let i = r * cols + c;
                if cols > 1 {
                    let (a, b) = (c.saturating_sub(1), (c + 1).min(cols - 1));
                    du[i] = step(r * cols + a, r * cols + b, (b - a) as f64);
                }
                if rows > 1 {
                    let (a, b) = (r.saturating_sub(1), (r + 1).min(rows - 1));
                    dv[i] = step(a * cols + c, b * cols + c, (b - a) as f64);
                }
            }
        }
        Ok(Self {
            rows,
            cols,
            points,
            normals,
            gain: vec![1.0; n],
            du,
            dv,
            footprints: FootprintCache::default(),
        })
    }

    /// A planar wall grid: pixel `(r, c)` looks at `origin + c u_step + r v_step`.
    pub fn planar(
        rows: usize,
        cols: usize,
        origin: Vec3,
        u_step: Vec3,
        v_step: Vec3,
        normal: Vec3,
    ) -> Result<Self, LocalizeError> {
        let cross = [
            u_step[1] * v_step[2] - u_step[2] * v_step[1],
            u_step[2] * v_step[0] - u_step[0] * v_step[2],
            u_step[0] * v_step[1] - u_step[1] * v_step[0],
        ];
        if norm(cross) == 0.0 || !norm(cross).is_finite() {
            return Err(LocalizeError::InvalidOption {
                name: "wall grid steps",
                reason: "u_step and v_step must be finite, non-zero and not parallel".into(),
            });
        }
        let points = (0..rows)
            .flat_map(|r| {
                (0..cols).map(move |c| {
                    let (r, c) = (r as f64, c as f64);
                    [
                        origin[0] + c * u_step[0] + r * v_step[0],
                        origin[1] + c * u_step[1] + r * v_step[1],
                        origin[2] + c * u_step[2] + r * v_step[2],
                    ]
                })
            })
            .collect();
        Self::new(rows, cols, points, Normals::Uniform(normal))
    }

    /// Sets the per-pixel gain (albedo/pi times the camera's response; default 1).
    pub fn with_gain(mut self, gain: Vec<f64>) -> Result<Self, LocalizeError> {
        if gain.len() != self.len() {
            return Err(LocalizeError::ShapeMismatch {
                what: "wall gain",
                expected: self.len(),
                found: gain.len(),
            });
        }
        if let Some(index) = gain.iter().position(|g| !g.is_finite() || *g < 0.0) {
            return Err(LocalizeError::InvalidOption {
                name: "wall gain",
                reason: format!("pixel {index} is negative or not finite"),
            });
        }
        self.gain = gain;
        self.footprints = FootprintCache::default();
        Ok(self)
    }

    /// Number of pixel rows.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Number of pixel columns.
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// Number of pixels.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Always false: a wall has at least one pixel.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Wall point per pixel, metres.
    pub fn points(&self) -> &[Vec3] {
        &self.points
    }

    /// Unit normal per pixel.
    pub fn normals(&self) -> &[Vec3] {
        &self.normals
    }

    /// Gain per pixel.
    pub fn gain(&self) -> &[f64] {
        &self.gain
    }

    /// The `subpixel x subpixel` Gauss-Legendre footprint samples of every pixel (1..=4), with
    /// quadrature weight times gain.
    fn footprints(&self, subpixel: usize) -> Arc<Footprints> {
        self.footprints.0[subpixel - 1]
            .get_or_init(|| {
                let nodes = gauss_legendre(subpixel);
                let mut samples = Footprints::with_capacity(self.len() * subpixel * subpixel);
                for i in 0..self.len() {
                    let d = self.points[i];
                    let (du, dv) = self.footprint(i);
                    for &(a, wa) in &nodes {
                        for &(b, wb) in &nodes {
                            samples.push(
                                [
                                    d[0] + a * du[0] + b * dv[0],
                                    d[1] + a * du[1] + b * dv[1],
                                    d[2] + a * du[2] + b * dv[2],
                                ],
                                self.normals[i],
                                wa * wb * self.gain[i],
                            );
                        }
                    }
                }
                Arc::new(samples)
            })
            .clone()
    }

    /// The footprint steps (along columns, along rows) of pixel `i`, metres.
    pub fn footprint(&self, i: usize) -> (Vec3, Vec3) {
        (self.du[i], self.dv[i])
    }

    /// Mean of the pixel normals, normalised (the wall's "hidden side" direction).
    pub fn mean_normal(&self) -> Vec3 {
        let mut m = [0.0; 3];
        for n in &self.normals {
            for a in 0..3 {
                m[a] += n[a];
            }
        }
        normalised(m).unwrap_or(self.normals[0])
    }

    /// Distance of `o` in front of the wall along the mean normal, from the wall point that is
    /// furthest out (positive on the hidden side).
    pub fn clearance(&self, o: Vec3) -> f64 {
        let n = self.mean_normal();
        let front = self
            .points
            .iter()
            .map(|p| dot(n, *p))
            .fold(f64::NEG_INFINITY, f64::max);
        dot(n, o) - front
    }
}

/// An axis-aligned box in the wall frame where tags may be, metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HiddenVolume {
    /// Lower corner.
    pub min: Vec3,
    /// Upper corner.
    pub max: Vec3,
}

impl HiddenVolume {
    /// Checks the box is finite, non-empty and entirely on the hidden side of the wall (in front
    /// of every wall point along the wall's mean normal).
    pub fn validate(&self, wall: &Wall) -> Result<(), LocalizeError> {
        if self.min.iter().chain(&self.max).any(|v| !v.is_finite())
            || (0..3).any(|a| self.min[a] >= self.max[a])
        {
            return Err(LocalizeError::InvalidOption {
                name: "hidden volume",
                reason: format!(
                    "min {:?} must be finite and below max {:?} on every axis",
                    self.min, self.max
                ),
            });
        }
        let clearance = self
            .corners()
            .iter()
            .map(|c| wall.clearance(*c))
            .fold(f64::INFINITY, f64::min);
        if clearance <= 0.0 {
            return Err(LocalizeError::HiddenVolumeWrongSide {
                clearance_m: clearance,
            });
        }
        Ok(())
    }

    /// The eight corners.
    pub fn corners(&self) -> [Vec3; 8] {
        let mut out = [[0.0; 3]; 8];
        for (i, c) in out.iter_mut().enumerate() {
            for a in 0..3 {
                c[a] = if i >> a & 1 == 1 {
                    self.max[a]
                } else {
                    self.min[a]
                };
            }
        }
        out
    }

    /// Clamps a point into the box.
    pub fn clamp(&self, o: Vec3) -> Vec3 {
        [
            o[0].clamp(self.min[0], self.max[0]),
            o[1].clamp(self.min[1], self.max[1]),
            o[2].clamp(self.min[2], self.max[2]),
        ]
    }

    /// Centre of the box.
    pub fn centre(&self) -> Vec3 {
        [
            0.5 * (self.min[0] + self.max[0]),
            0.5 * (self.min[1] + self.max[1]),
            0.5 * (self.min[2] + self.max[2]),
        ]
    }
}

/// Smooth background: a low-order polynomial in normalised pixel coordinates
/// `u = 2 c/(cols-1) - 1`, `v = 2 r/(rows-1) - 1`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[non_exhaustive]
pub enum Background {
    /// No background (0 terms).
    None,
    /// Constant (1 term: dark counts, stray light).
    Constant,
    /// Plane `c0 + c1 u + c2 v` (3 terms).
    Linear,
    /// Quadratic `... + c3 u^2 + c4 u v + c5 v^2` (6 terms).
    Quadratic,
}

impl Background {
    /// All levels, simplest first.
    pub const ALL: [Background; 4] = [
        Background::None,
        Background::Constant,
        Background::Linear,
        Background::Quadratic,
    ];

    /// Number of coefficients.
    pub fn n_terms(self) -> usize {
        match self {
            Background::None => 0,
            Background::Constant => 1,
            Background::Linear => 3,
            Background::Quadratic => 6,
        }
    }

    /// Name used in reports: "none", "constant", "linear", "quadratic".
    pub fn name(self) -> &'static str {
        match self {
            Background::None => "none",
            Background::Constant => "constant",
            Background::Linear => "linear",
            Background::Quadratic => "quadratic",
        }
    }

    /// Basis values at normalised pixel coordinates, written into `out[..n_terms]`.
    pub fn basis(self, u: f64, v: f64, out: &mut [f64]) {
        let all = [1.0, u, v, u * u, u * v, v * v];
        let n = self.n_terms();
        out[..n].copy_from_slice(&all[..n]);
    }

    /// The basis for every pixel of a `rows x cols` image, pixel-major (`P x n_terms`).
    pub fn basis_matrix(self, rows: usize, cols: usize) -> Vec<f64> {
        let b = self.n_terms();
        let mut out = vec![0.0; rows * cols * b];
        let coord = |i: usize, n: usize| {
            if n > 1 {
                2.0 * i as f64 / (n - 1) as f64 - 1.0
            } else {
                0.0
            }
        };
        for r in 0..rows {
            for c in 0..cols {
                let p = r * cols + c;
                self.basis(coord(c, cols), coord(r, rows), &mut out[p * b..(p + 1) * b]);
            }
        }
        out
    }
}

/// How tag brightness is modelled.
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub enum Brightness {
    /// Each tag has its own free intensity (the default).
    Free,
    /// Intensities follow the excitation by a laser spot at `position` on the wall with unit
    /// `normal`: `J_k = eta n.(o_k - s)/|o_k - s|^3`, one shared efficiency `eta`.
    LaserSpot {
        /// Spot position, metres.
        position: Vec3,
        /// Wall normal at the spot.
        normal: Vec3,
    },
}

/// A Lambertian floor (or side wall) of known geometry that relays tag light to the wall: the
/// explicit second-bounce term. Its albedo is a free parameter of the fit; the plane is a square
/// patch discretised into `patches x patches` cells.
///
/// Each cell `q` (area `A`, normal `n_f`) receives `E_q = sum_k J_k n_f.(o_k - q)/|o_k - q|^3`,
/// re-emits radiance `albedo E_q / pi`, and the wall pixel `d` (normal `n`, gain `g`) records
/// `g albedo/pi sum_q E_q A cos_f(q -> d) n.(q - d)/|q - d|^3`: the kernel of
/// docs/physics-references.md D.1 applied twice (light from the floor cell is evaluated at pixel
/// centres; it is smooth on the wall).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FloorPlane {
    /// Centre of the patch, metres.
    pub centre: Vec3,
    /// Normal pointing into the room (towards the tags).
    pub normal: Vec3,
    /// Half the side of the square patch, metres.
    pub half_size: f64,
    /// Cells per side.
    pub patches: usize,
}

impl FloorPlane {
    /// The cell centres, the unit normal and the cell area, or an error for a bad plane.
    pub fn cells(&self) -> Result<ReflectorCells, LocalizeError> {
        Reflector::from(*self).cells()
    }
}

/// A Lambertian reflector of known geometry (floor, side wall, ceiling) that relays tag light to
/// the wall: a rectangular patch of a plane, discretised into `patches[0] x patches[1]` cells.
/// The model adds one explicit second-bounce term per reflector, each with its own free albedo
/// (the physics of [`FloorPlane`]; a floor is the square reflector named "floor").
///
/// The patch spans `centre + a t1 + b t2` with `|a| <= half_size[0]`, `|b| <= half_size[1]`,
/// where `t1 = normalise(n x h)`, `h` the x axis unless the normal is within 26 degrees of it
/// (then the y axis), and `t2 = n x t1`. For a relay wall facing +z this makes `t1` the depth
/// axis (+-z) for floors, ceilings and side walls alike.
#[derive(Debug, Clone, PartialEq)]
pub struct Reflector {
    /// Name used in results (e.g. "floor", "left wall").
    pub name: String,
    /// Centre of the patch, metres.
    pub centre: Vec3,
    /// Normal pointing into the room (towards the tags).
    pub normal: Vec3,
    /// Half the extent along `t1` and `t2`, metres.
    pub half_size: [f64; 2],
    /// Cells along `t1` and `t2`.
    pub patches: [usize; 2],
}

impl From<FloorPlane> for Reflector {
    fn from(f: FloorPlane) -> Self {
        Self {
            name: "floor".into(),
            centre: f.centre,
            normal: f.normal,
            half_size: [f.half_size; 2],
            patches: [f.patches; 2],
        }
    }
}

impl Reflector {
    /// The in-plane unit axes `t1`, `t2` of a plane with unit normal `nf` (type docs).
    pub fn axes(nf: Vec3) -> (Vec3, Vec3) {
        let helper = if nf[0].abs() < 0.9 {
            [1.0, 0.0, 0.0]
        } else {
            [0.0, 1.0, 0.0]
        };
        let t1 = normalised(cross(nf, helper)).unwrap_or([1.0, 0.0, 0.0]);
        (t1, cross(nf, t1))
    }

    /// The cell centres (row-major over `t1`, then `t2`), the unit normal and the cell area, or
    /// an error for a bad patch.
    pub fn cells(&self) -> Result<ReflectorCells, LocalizeError> {
        let nf = normalised(self.normal).ok_or(LocalizeError::InvalidNormal { index: None })?;
        if self.patches.contains(&0)
            || self.half_size.iter().any(|h| !h.is_finite() || *h <= 0.0)
            || self.centre.iter().any(|v| !v.is_finite())
        {
            return Err(LocalizeError::InvalidOption {
                name: "reflector",
                reason: format!(
                    "{:?} needs patches >= 1, a finite centre and half sizes > 0",
                    self.name
                ),
            });
        }
        let (t1, t2) = Self::axes(nf);
        let [m1, m2] = self.patches;
        let step1 = 2.0 * self.half_size[0] / m1 as f64;
        let step2 = 2.0 * self.half_size[1] / m2 as f64;
        let mut cells = Vec::with_capacity(m1 * m2);
        for i in 0..m1 {
            for j in 0..m2 {
                let a = -self.half_size[0] + (i as f64 + 0.5) * step1;
                let b = -self.half_size[1] + (j as f64 + 0.5) * step2;
                cells.push([
                    self.centre[0] + a * t1[0] + b * t2[0],
                    self.centre[1] + a * t1[1] + b * t2[1],
                    self.centre[2] + a * t1[2] + b * t2[2],
                ]);
            }
        }
        Ok(ReflectorCells {
            centres: cells,
            normal: nf,
            area_m2: step1 * step2,
        })
    }
}

/// A reflector cut into cells ([`Reflector::cells`]).
#[derive(Debug, Clone, PartialEq)]
pub struct ReflectorCells {
    /// The cell centres, metres.
    pub centres: Vec<Vec3>,
    /// The unit normal, pointing into the room.
    pub normal: Vec3,
    /// The area of one cell, m^2.
    pub area_m2: f64,
}

pub(crate) fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// How the transfer from a reflector cell to a wall point is integrated: at the cell's centre
/// far from the point, and near it (closer than [`NEAR_CELLS`](Self::NEAR_CELLS) cell sizes,
/// where the kernel's `r^-3` varies within the cell) exactly, by the point's form factor to the
/// cell ([`transfer`](Self::transfer)); a near cell that straddles the point's horizon by the
/// midpoint rule on `m x m` sub-cells, `m` growing as the point nears (up to
/// [`MAX_SUBDIVISION`](Self::MAX_SUBDIVISION)). So the transfer follows the plane rather than its
/// cell centres. The model and the scene renderer both use it.
#[derive(Debug, Clone, Copy)]
pub(crate) struct CellLayout {
    t1: Vec3,
    t2: Vec3,
    step: [f64; 2],
    area: f64,
    /// Cell sizes within which a cell is near a point ([`NEAR_CELLS`](Self::NEAR_CELLS)
    /// unless [`with_near`](Self::with_near) says otherwise).
    near_cells: f64,
}

impl CellLayout {
    /// Most sub-cells per axis of a cell near a point.
    pub(crate) const MAX_SUBDIVISION: usize = 8;

    /// A cell closer to a point than this many cell sizes is integrated exactly (or over
    /// sub-cells where it straddles the point's horizon).
    pub(crate) const NEAR_CELLS: f64 = 3.0;

    pub(crate) fn new(reflector: &Reflector, nf: Vec3) -> Self {
        let (t1, t2) = Reflector::axes(nf);
        let step = [
            2.0 * reflector.half_size[0] / reflector.patches[0] as f64,
            2.0 * reflector.half_size[1] / reflector.patches[1] as f64,
        ];
        Self {
            t1,
            t2,
            step,
            area: step[0] * step[1],
            near_cells: Self::NEAR_CELLS,
        }
    }

    /// The layout with cells near a point only within `cells` cell sizes (fewer exact form
    /// factors, the cheaper and the rougher): for screens that only compare planes.
    pub(crate) fn with_near(mut self, cells: f64) -> Self {
        self.near_cells = cells;
        self
    }

    /// The transfer from the cell centred at `cell` (unit normal `nf`) to wall pixel `p` per
    /// unit albedo and unit irradiance: [`lambertian_transfer`] integrated over the cell. Far
    /// from the pixel the cell's centre stands for it; near it, when the whole cell lies in
    /// front of the pixel, the integral is exact: it is the pixel's differential form factor to
    /// the cell (times its gain), `(1 / 2 pi) sum_i theta_i n.g_i` over the cell's four edges
    /// (Lambert's contour integral: `theta_i` the angle the edge subtends at the pixel, `g_i`
    /// the unit normal of the plane through the pixel and the edge). A cell that straddles the
    /// pixel's horizon is integrated over sub-cells ([`elements`](Self::elements)).
    pub(crate) fn transfer(&self, wall: &Wall, p: usize, cell: Vec3, nf: Vec3) -> f64 {
        let d = wall.points[p];
        let v = sub(d, cell);
        if dot(v, v) >= self.near_r2() {
            return lambertian_transfer(wall, p, cell, nf, self.area);
        }
        self.near_transfer(wall, p, cell, nf)
    }

    /// The squared distance below which a cell is near a point (see [`transfer`](Self::transfer)).
    fn near_r2(&self) -> f64 {
        let near = self.near_cells * self.step[0].max(self.step[1]);
        near * near
    }

    /// [`transfer`](Self::transfer) from every cell of `cells` to pixel `p`, into `out`: the
    /// same values, the far cells in one loop without branches over the cells' coordinates
    /// `columns` (x, y and z of `cells`, so that the loop is vectorised), then the near ones.
    pub(crate) fn transfer_row(
        &self,
        wall: &Wall,
        p: usize,
        (cells, columns): (&[Vec3], [&[f64]; 3]),
        nf: Vec3,
        out: &mut [f64],
    ) {
        let d = wall.points[p];
        let n = wall.normals[p];
        let scale = wall.gain[p] * self.area / std::f64::consts::PI;
        let near_r2 = self.near_r2();
        let [xs, ys, zs] = columns;
        let mut near = 0usize;
        for (((o, x), y), z) in out.iter_mut().zip(xs).zip(ys).zip(zs) {
            let v = [d[0] - x, d[1] - y, d[2] - z];
            let r2 = dot(v, v);
            near += usize::from(r2 < near_r2);
            // `far_transfer`, written for the vectoriser: both arms computed, one selected.
            let (cos_f, cos_w) = (dot(nf, v), -dot(n, v));
            let t = scale * cos_f * cos_w / (r2 * r2);
            *o = if cos_f > 0.0 && cos_w > 0.0 { t } else { 0.0 };
        }
        if near > 0 {
            for (o, cell) in out.iter_mut().zip(cells) {
                let v = sub(d, *cell);
                if dot(v, v) < near_r2 {
                    *o = self.near_transfer(wall, p, *cell, nf);
                }
            }
        }
    }

    /// [`transfer`](Self::transfer) for a cell near the pixel.
    fn near_transfer(&self, wall: &Wall, p: usize, cell: Vec3, nf: Vec3) -> f64 {
        let d = wall.points[p];
        match self.form_factor(d, wall.normals[p], cell, nf) {
            Some(f) => wall.gain[p] * f,
            None => self
                .elements(cell, d)
                .map(|(x, a)| lambertian_transfer(wall, p, x, nf, a))
                .sum(),
        }
    }

    /// The form factor from a point `d` with unit normal `n` to the cell centred at `cell`, or
    /// `None` when the cell straddles the point's horizon (the contour integral then needs the
    /// cell clipped).
    fn form_factor(&self, d: Vec3, n: Vec3, cell: Vec3, nf: Vec3) -> Option<f64> {
        // Seen from behind, the cell sends nothing (as `lambertian_transfer`'s cos_f <= 0).
        if dot(nf, sub(d, cell)) <= 0.0 {
            return Some(0.0);
        }
        let (h1, h2) = (0.5 * self.step[0], 0.5 * self.step[1]);
        let corner = |a: f64, b: f64| {
            let x = [
                cell[0] + a * self.t1[0] + b * self.t2[0],
                cell[1] + a * self.t1[1] + b * self.t2[1],
                cell[2] + a * self.t1[2] + b * self.t2[2],
            ];
            sub(x, d)
        };
        let rel = [
            corner(-h1, -h2),
            corner(h1, -h2),
            corner(h1, h2),
            corner(-h1, h2),
        ];
        // A corner within rounding of the pixel's plane (a room plane that starts at the wall)
        // counts as on it.
        let tolerance = 1e-12 * self.step[0].max(self.step[1]);
        let heights = rel.map(|v| dot(n, v));
        if heights.iter().all(|h| *h <= tolerance) {
            return Some(0.0);
        }
        if heights.iter().any(|h| *h < -tolerance) {
            return None;
        }
        let mut sum = 0.0;
        for i in 0..4 {
            let (a, b) = (rel[i], rel[(i + 1) % 4]);
            let c = cross(a, b);
            let s = norm(c);
            if s <= 0.0 {
                // The pixel lies on the edge's line: the edge subtends no angle.
                continue;
            }
            let theta = s.atan2(dot(a, b));
            sum += theta * dot(n, c) / s;
        }
        Some(sum.abs() / (2.0 * std::f64::consts::PI))
    }

    /// The elements (position, area) of the cell centred at `cell` as seen from `d`.
    pub(crate) fn elements(&self, cell: Vec3, d: Vec3) -> impl Iterator<Item = (Vec3, f64)> {
        let size = self.step[0].max(self.step[1]);
        let r = norm(sub(d, cell));
        let m = if r < Self::NEAR_CELLS * size {
            ((Self::NEAR_CELLS * size / r.max(1e-9)).ceil() as usize)
                .clamp(2, Self::MAX_SUBDIVISION)
        } else {
            1
        };
        let layout = *self;
        (0..m * m).map(move |ij| {
            let (i, j) = (ij / m, ij % m);
            let a = ((i as f64 + 0.5) / m as f64 - 0.5) * layout.step[0];
            let b = ((j as f64 + 0.5) / m as f64 - 0.5) * layout.step[1];
            (
                [
                    cell[0] + a * layout.t1[0] + b * layout.t2[0],
                    cell[1] + a * layout.t1[1] + b * layout.t2[1],
                    cell[2] + a * layout.t1[2] + b * layout.t2[2],
                ],
                layout.area / (m * m) as f64,
            )
        })
    }
}

/// Light from a Lambertian element at `x` (area `a`, normal `nf`) per unit albedo and unit
/// irradiance, recorded by wall pixel `p`: `g a cos_f / pi` times the wall kernel.
pub(crate) fn lambertian_transfer(wall: &Wall, p: usize, x: Vec3, nf: Vec3, a: f64) -> f64 {
    let v = sub(wall.points[p], x);
    far_transfer(
        wall.gain[p] * a / std::f64::consts::PI,
        v,
        dot(v, v),
        nf,
        wall.normals[p],
    )
}

/// [`lambertian_transfer`] from the element's offset `v = d - x` to the wall point and its
/// square `r2`, `scale = g a / pi`: `cos_f` is `nf.v / r` and the wall kernel `-n.v / r^3`,
/// so their product is `(nf.v)(-n.v) / r2^2`, with no square root. Zero where either cosine
/// is not positive (the element seen from behind, or behind the wall point).
#[inline]
fn far_transfer(scale: f64, v: Vec3, r2: f64, nf: Vec3, n: Vec3) -> f64 {
    let cos_f = dot(nf, v);
    let cos_w = -dot(n, v);
    if cos_f > 0.0 && cos_w > 0.0 {
        scale * cos_f * cos_w / (r2 * r2)
    } else {
        0.0
    }
}

/// One reflector's term precomputed for a wall: transfer `T[p][q]` from cell `q` to pixel `p`
/// per unit albedo and unit irradiance (gain, `A cos_f / pi` and the wall kernel folded in).
#[derive(Debug, Clone)]
struct FloorTransfer {
    cells: Vec<Vec3>,
    normal: Vec3,
    /// Pixel-major, `P x Q`.
    transfer: Vec<f64>,
}

impl FloorTransfer {
    fn new(wall: &Wall, reflector: &Reflector, near_cells: f64) -> Result<Self, LocalizeError> {
        let ReflectorCells {
            centres: cells,
            normal: nf,
            ..
        } = reflector.cells()?;
        let layout = CellLayout::new(reflector, nf).with_near(near_cells);
        let q = cells.len();
        let columns: [Vec<f64>; 3] = std::array::from_fn(|a| cells.iter().map(|c| c[a]).collect());
        let columns = [&columns[0][..], &columns[1][..], &columns[2][..]];
        let mut transfer = vec![0.0; wall.len() * q];
        for (p, row) in transfer.chunks_exact_mut(q.max(1)).enumerate() {
            layout.transfer_row(wall, p, (&cells, columns), nf, row);
        }
        Ok(Self {
            cells,
            normal: nf,
            transfer,
        })
    }
}

/// The second-bounce terms of a list of reflectors, precomputed for one wall and shared (cheaply
/// cloned) by every model of a fit.
#[derive(Debug, Clone, Default)]
pub struct ReflectorTerms {
    terms: Arc<Vec<Arc<FloorTransfer>>>,
    n_pixels: usize,
}

impl ReflectorTerms {
    /// The terms of `reflectors` on `wall` (an error names a bad reflector).
    pub fn new(wall: &Wall, reflectors: &[Reflector]) -> Result<Self, LocalizeError> {
        Self::with_near(wall, reflectors, CellLayout::NEAR_CELLS)
    }

    /// [`new`](Self::new) with the transfer integrated exactly only within `near_cells` cell
    /// sizes of a pixel (the cell's centre standing for it beyond): the room gate's rough,
    /// cheaper planes.
    pub(crate) fn with_near(
        wall: &Wall,
        reflectors: &[Reflector],
        near_cells: f64,
    ) -> Result<Self, LocalizeError> {
        let terms = reflectors
            .iter()
            .map(|r| FloorTransfer::new(wall, r, near_cells).map(Arc::new))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            terms: Arc::new(terms),
            n_pixels: wall.len(),
        })
    }

    /// Number of reflectors.
    pub fn len(&self) -> usize {
        self.terms.len()
    }

    /// These terms followed by `more`'s (the same wall), in that order.
    pub fn concat(&self, more: &[&ReflectorTerms]) -> Result<Self, LocalizeError> {
        let mut terms: Vec<Arc<FloorTransfer>> = self.terms.as_ref().clone();
        let mut n_pixels = self.n_pixels;
        for m in more {
            if m.is_empty() {
                continue;
            }
            if !terms.is_empty() && m.n_pixels != n_pixels {
                return Err(LocalizeError::ShapeMismatch {
                    what: "reflector wall",
                    expected: n_pixels,
                    found: m.n_pixels,
                });
            }
            n_pixels = m.n_pixels;
            terms.extend(m.terms.iter().cloned());
        }
        Ok(Self {
            terms: Arc::new(terms),
            n_pixels,
        })
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.terms.is_empty()
    }
}

/// Kernel `g = n.(o-d)/|o-d|^3` (docs/physics-references.md D.1) and its gradient with respect to
/// `o`.
#[inline]
pub(crate) fn kernel_grad(o: Vec3, d: Vec3, n: Vec3) -> (f64, Vec3) {
    let dx = o[0] - d[0];
    let dy = o[1] - d[1];
    let dz = o[2] - d[2];
    let c = n[0] * dx + n[1] * dy + n[2] * dz;
    if c <= 0.0 {
        return (0.0, [0.0; 3]);
    }
    let r2 = dx * dx + dy * dy + dz * dz;
    let inv_r = 1.0 / r2.sqrt();
    let inv3 = inv_r * inv_r * inv_r;
    let g = c * inv3;
    let f = 3.0 * g / r2;
    (
        g,
        [
            n[0] * inv3 - f * dx,
            n[1] * inv3 - f * dy,
            n[2] * inv3 - f * dz,
        ],
    )
}

/// Kernel value only.
#[inline]
pub(crate) fn kernel(o: Vec3, d: Vec3, n: Vec3) -> f64 {
    let dx = o[0] - d[0];
    let dy = o[1] - d[1];
    let dz = o[2] - d[2];
    let c = n[0] * dx + n[1] * dy + n[2] * dz;
    if c <= 0.0 {
        return 0.0;
    }
    let r2 = dx * dx + dy * dy + dz * dz;
    c / (r2 * r2.sqrt())
}

/// Gauss-Legendre nodes and weights on [-1/2, 1/2] (weights sum to 1), `s` = 1..=4.
fn gauss_legendre(s: usize) -> Vec<(f64, f64)> {
    let (x, w): (&[f64], &[f64]) = match s {
        1 => (&[0.0], &[2.0]),
        2 => (
            &[-0.577_350_269_189_625_8, 0.577_350_269_189_625_8],
            &[1.0, 1.0],
        ),
        3 => (
            &[-0.774_596_669_241_483_4, 0.0, 0.774_596_669_241_483_4],
            &[5.0 / 9.0, 8.0 / 9.0, 5.0 / 9.0],
        ),
        _ => (
            &[
                -0.861_136_311_594_052_6,
                -0.339_981_043_584_856_3,
                0.339_981_043_584_856_3,
                0.861_136_311_594_052_6,
            ],
            &[
                0.347_854_845_137_453_9,
                0.652_145_154_862_546_1,
                0.652_145_154_862_546_1,
                0.347_854_845_137_453_9,
            ],
        ),
    };
    x.iter().zip(w).map(|(x, w)| (0.5 * x, 0.5 * w)).collect()
}

/// The forward model for a fixed number of tags, background and brightness model.
///
/// Precomputes the footprint sample points of every pixel and the background basis, so one
/// model serves every evaluation of a fit.
#[derive(Debug, Clone)]
pub struct TagModel {
    k: usize,
    background: Background,
    brightness: Brightness,
    subpixel: usize,
    n_pixels: usize,
    /// Footprint sample points with their pixel's normal and weight, pixel-major (`P x S^2`).
    samples: Arc<Footprints>,
    /// Background basis, term-major (`n_terms x P`).
    basis: Vec<f64>,
    /// Second-bounce terms, one albedo parameter each.
    reflectors: ReflectorTerms,
}

impl TagModel {
    /// A model of `k` tags on `wall` with `subpixel x subpixel` footprint points per pixel
    /// (1 = pixel centres; at most 4).
    pub fn new(
        wall: &Wall,
        k: usize,
        background: Background,
        brightness: Brightness,
        subpixel: usize,
    ) -> Result<Self, LocalizeError> {
        if !(1..=4).contains(&subpixel) {
            return Err(LocalizeError::InvalidOption {
                name: "subpixel",
                reason: format!("{subpixel} footprint points per axis; use 1 to 4"),
            });
        }
        if let Brightness::LaserSpot { position, normal } = brightness {
            if position.iter().any(|v| !v.is_finite()) || normalised(normal).is_none() {
                return Err(LocalizeError::InvalidOption {
                    name: "laser spot",
                    reason: "position must be finite and the normal non-zero".into(),
                });
            }
        }
        let brightness = match brightness {
            Brightness::LaserSpot { position, normal } => Brightness::LaserSpot {
                position,
                normal: normalised(normal).unwrap_or(normal),
            },
            b => b,
        };
        Ok(Self {
            k,
            background,
            brightness,
            subpixel,
            n_pixels: wall.len(),
            samples: wall.footprints(subpixel),
            basis: column_major(
                &background.basis_matrix(wall.rows, wall.cols),
                background.n_terms(),
            ),
            reflectors: ReflectorTerms::default(),
        })
    }

    /// Adds the explicit second-bounce term of `floor`, with its albedo as one more parameter
    /// (placed after the brightness and any earlier reflector's albedo, before the background
    /// coefficients).
    pub fn with_floor(self, wall: &Wall, floor: &FloorPlane) -> Result<Self, LocalizeError> {
        self.with_reflectors(wall, &[Reflector::from(*floor)])
    }

    /// Adds one second-bounce term per reflector, each with its albedo as one more parameter
    /// (after the brightness, in the order given, before the background coefficients).
    pub fn with_reflectors(
        self,
        wall: &Wall,
        reflectors: &[Reflector],
    ) -> Result<Self, LocalizeError> {
        if wall.len() != self.n_pixels {
            return Err(LocalizeError::ShapeMismatch {
                what: "reflector wall",
                expected: self.n_pixels,
                found: wall.len(),
            });
        }
        let mut terms: Vec<Arc<FloorTransfer>> = self.reflectors.terms.as_ref().clone();
        terms.extend(ReflectorTerms::new(wall, reflectors)?.terms.iter().cloned());
        self.with_terms(ReflectorTerms {
            terms: Arc::new(terms),
            n_pixels: wall.len(),
        })
    }

    /// The model with these precomputed reflector terms (replacing any it had).
    pub fn with_terms(mut self, terms: ReflectorTerms) -> Result<Self, LocalizeError> {
        if !terms.is_empty() && terms.n_pixels != self.n_pixels {
            return Err(LocalizeError::ShapeMismatch {
                what: "reflector wall",
                expected: self.n_pixels,
                found: terms.n_pixels,
            });
        }
        self.reflectors = terms;
        Ok(self)
    }

    /// The model's reflector terms (to give another model of the same wall the same ones).
    pub fn terms(&self) -> &ReflectorTerms {
        &self.reflectors
    }

    /// Whether the model has second-bounce reflector terms (a floor or others).
    pub fn has_floor(&self) -> bool {
        !self.reflectors.is_empty()
    }

    /// Number of reflector terms (albedo parameters).
    pub fn n_reflectors(&self) -> usize {
        self.reflectors.len()
    }

    /// Index of the first reflector albedo in the parameter vector, if the model has any.
    pub fn floor_offset(&self) -> Option<usize> {
        self.has_floor().then(|| 3 * self.k + self.n_brightness())
    }

    /// The reflector albedos from a parameter vector (empty without reflector terms).
    pub fn albedos<'t>(&self, theta: &'t [f64]) -> &'t [f64] {
        let a = 3 * self.k + self.n_brightness();
        &theta[a..a + self.n_reflectors()]
    }

    /// Number of tags.
    pub fn k(&self) -> usize {
        self.k
    }

    /// Background model.
    pub fn background(&self) -> Background {
        self.background
    }

    /// Brightness model.
    pub fn brightness(&self) -> Brightness {
        self.brightness
    }

    /// Footprint points per axis.
    pub fn subpixel(&self) -> usize {
        self.subpixel
    }

    /// Number of pixels.
    pub fn n_pixels(&self) -> usize {
        self.n_pixels
    }

    /// Number of brightness parameters: `k` (free) or 1 (laser spot).
    pub fn n_brightness(&self) -> usize {
        match self.brightness {
            Brightness::Free => self.k,
            Brightness::LaserSpot { .. } => 1,
        }
    }

    /// Total number of parameters.
    pub fn n_params(&self) -> usize {
        self.background_offset() + self.background.n_terms()
    }

    /// Index of the first background coefficient in the parameter vector.
    pub fn background_offset(&self) -> usize {
        3 * self.k + self.n_brightness() + self.n_reflectors()
    }

    /// Tag positions from a parameter vector.
    pub fn positions(&self, theta: &[f64]) -> Vec<Vec3> {
        (0..self.k)
            .map(|j| [theta[3 * j], theta[3 * j + 1], theta[3 * j + 2]])
            .collect()
    }

    /// Tag intensities `J_k` from a parameter vector (through the laser-spot excitation if set).
    pub fn intensities(&self, theta: &[f64]) -> Vec<f64> {
        let b0 = 3 * self.k;
        match self.brightness {
            Brightness::Free => theta[b0..b0 + self.k].to_vec(),
            Brightness::LaserSpot { position, normal } => self
                .positions(theta)
                .iter()
                .map(|o| theta[b0] * kernel(*o, position, normal))
                .collect(),
        }
    }

    /// Background coefficients from a parameter vector.
    pub fn background_coefficients<'t>(&self, theta: &'t [f64]) -> &'t [f64] {
        &theta[self.background_offset()..]
    }

    /// The mean image `mu` for parameters `theta` (length [`n_params`](Self::n_params)).
    ///
    /// # Panics
    /// If `theta` or `mu` have the wrong length.
    pub fn evaluate(&self, theta: &[f64], mu: &mut [f64]) {
        self.eval_impl(theta, mu, None, None);
    }

    /// The mean image and its Jacobian `d mu_p / d theta_a`, parameter-major
    /// (`n_params x P`: `jac[a * P + p]`), so that the normal equations are dot products of
    /// contiguous columns.
    ///
    /// # Panics
    /// If a slice has the wrong length.
    pub fn evaluate_with_jacobian(&self, theta: &[f64], mu: &mut [f64], jac: &mut [f64]) {
        self.eval_impl(theta, mu, Some(jac), None);
    }

    /// The model's pieces at the tag positions of `theta`: per tag, its direct image at unit
    /// intensity (`direct`, `K x P`) and the light it relays to the wall through each reflector
    /// at unit intensity and albedo (`relayed`, `(r * K + j) x P`), so that the mean image is
    /// `sum_j J_j (direct_j + sum_r a_r relayed_rj) + background`. One evaluation's work.
    pub(crate) fn pieces(&self, theta: &[f64]) -> Pieces {
        let n = self.n_pixels;
        let mut pieces = Pieces {
            direct: vec![0.0; self.k * n],
            relayed: vec![0.0; self.n_reflectors() * self.k * n],
        };
        let mut mu = vec![0.0; n];
        self.eval_impl(theta, &mut mu, None, Some(&mut pieces));
        pieces
    }

    /// The background basis, term-major (`n_terms x P`): the image of each coefficient at 1.
    pub(crate) fn background_basis(&self) -> &[f64] {
        &self.basis
    }

    fn eval_impl(
        &self,
        theta: &[f64],
        mu: &mut [f64],
        mut jac: Option<&mut [f64]>,
        mut pieces: Option<&mut Pieces>,
    ) {
        let np = self.n_params();
        let n = self.n_pixels;
        assert_eq!(theta.len(), np, "parameter vector length");
        assert_eq!(mu.len(), n, "image length");
        if let Some(j) = jac.as_deref() {
            assert_eq!(j.len(), n * np, "Jacobian length");
        }
        let k = self.k;
        let b0 = 3 * k;
        let bg0 = self.background_offset();
        let nb = self.background.n_terms();
        let positions = self.positions(theta);
        // Per-tag intensity, its gradient with respect to the tag position and (laser spot) the
        // excitation h_k = n_s.(o_k - s)/|o_k - s|^3, so that J_k = eta h_k.
        let mut amp = vec![0.0; k];
        let mut amp_grad = vec![[0.0; 3]; k];
        let mut excitation = vec![0.0; k];
        match self.brightness {
            Brightness::Free => amp.copy_from_slice(&theta[b0..b0 + k]),
            Brightness::LaserSpot { position, normal } => {
                let eta = theta[b0];
                for j in 0..k {
                    let (h, gh) = kernel_grad(positions[j], position, normal);
                    excitation[j] = h;
                    amp[j] = eta * h;
                    amp_grad[j] = [eta * gh[0], eta * gh[1], eta * gh[2]];
                }
            }
        }
        let with_grad = jac.is_some();
        // Reflector terms: per reflector and tag the irradiance of every cell (and its
        // gradient), so that pixel p sees albedo_r * sum_q T_r[p][q] (sum_k amp_k kern_rkq).
        let a0 = 3 * k + self.n_brightness();
        let floors: Vec<_> = self
            .reflectors
            .terms
            .iter()
            .enumerate()
            .map(|(r, f)| {
                let q = f.cells.len();
                let mut kern = vec![0.0; k * q];
                let g = if with_grad { k * q } else { 0 };
                let mut kern_g = [vec![0.0; g], vec![0.0; g], vec![0.0; g]];
                for j in 0..k {
                    for (c, cell) in f.cells.iter().enumerate() {
                        let (v, dv) = kernel_grad(positions[j], *cell, f.normal);
                        kern[j * q + c] = v;
                        if with_grad {
                            for a in 0..3 {
                                kern_g[a][j * q + c] = dv[a];
                            }
                        }
                    }
                }
                (f, q, theta[a0 + r], kern, kern_g)
            })
            .collect();
        let nr = floors.len();
        let s2 = self.subpixel * self.subpixel;
        // Pixels are processed in chunks: per tag the weighted footprint kernel of every sample
        // of the chunk in one vectorisable loop and its sum per pixel, then the floor light, the
        // mean and the Jacobian columns of the chunk. The buffers stay in cache and are
        // allocated once per call.
        let chunk = EVAL_CHUNK_PIXELS.min(n.max(1));
        let mut buf = SampleBuffers::new(chunk * s2, with_grad);
        let mut direct = vec![0.0; k * chunk];
        let mut direct_grad = [
            vec![0.0; if with_grad { k * chunk } else { 0 }],
            vec![0.0; if with_grad { k * chunk } else { 0 }],
            vec![0.0; if with_grad { k * chunk } else { 0 }],
        ];
        // Per reflector and tag, the light relayed to each pixel of the chunk per unit albedo.
        let mut floor_light = vec![0.0; nr * k * chunk];
        let mut p0 = 0;
        while p0 < n {
            let p1 = (p0 + chunk).min(n);
            let m = p1 - p0;
            for j in 0..k {
                self.samples
                    .kernels(positions[j], p0 * s2..p1 * s2, &mut buf);
                let c = j * chunk..j * chunk + m;
                sum_groups(&buf.v[..m * s2], s2, &mut direct[c.clone()]);
                if with_grad {
                    sum_groups(&buf.gx[..m * s2], s2, &mut direct_grad[0][c.clone()]);
                    sum_groups(&buf.gy[..m * s2], s2, &mut direct_grad[1][c.clone()]);
                    sum_groups(&buf.gz[..m * s2], s2, &mut direct_grad[2][c]);
                }
            }
            if let Some(pc) = pieces.as_deref_mut() {
                for j in 0..k {
                    pc.direct[j * n + p0..j * n + p1]
                        .copy_from_slice(&direct[j * chunk..j * chunk + m]);
                }
            }
            for (r, (f, q, albedo, kern, kern_g)) in floors.iter().enumerate() {
                for i in 0..m {
                    let p = p0 + i;
                    let t = &f.transfer[p * q..(p + 1) * q];
                    for j in 0..k {
                        let kj = &kern[j * q..(j + 1) * q];
                        let (acc, acc_g) = if with_grad {
                            let s = j * q..(j + 1) * q;
                            let d = dot4(
                                t,
                                [
                                    kj,
                                    &kern_g[0][s.clone()],
                                    &kern_g[1][s.clone()],
                                    &kern_g[2][s],
                                ],
                            );
                            (d[0], [d[1], d[2], d[3]])
                        } else {
                            (dot_slices(t, kj), [0.0; 3])
                        };
                        floor_light[(r * k + j) * chunk + i] = acc;
                        direct[j * chunk + i] += albedo * acc;
                        if with_grad {
                            for a in 0..3 {
                                direct_grad[a][j * chunk + i] += albedo * acc_g[a];
                            }
                        }
                    }
                }
            }
            if let Some(pc) = pieces.as_deref_mut() {
                for rj in 0..nr * k {
                    pc.relayed[rj * n + p0..rj * n + p1]
                        .copy_from_slice(&floor_light[rj * chunk..rj * chunk + m]);
                }
            }
            let out = &mut mu[p0..p1];
            out.iter_mut().for_each(|v| *v = 0.0);
            for j in 0..k {
                axpy(amp[j], &direct[j * chunk..j * chunk + m], out);
            }
            for t in 0..nb {
                axpy(theta[bg0 + t], &self.basis[t * n + p0..t * n + p1], out);
            }
            let Some(jac) = jac.as_deref_mut() else {
                p0 = p1;
                continue;
            };
            let column = |a: usize| a * n + p0..a * n + p1;
            for j in 0..k {
                let g = &direct[j * chunk..j * chunk + m];
                for a in 0..3 {
                    let gg = &direct_grad[a][j * chunk..j * chunk + m];
                    let (s, t) = (amp[j], amp_grad[j][a]);
                    for ((o, gg), g) in jac[column(3 * j + a)].iter_mut().zip(gg).zip(g) {
                        *o = s * gg + t * g;
                    }
                }
            }
            match self.brightness {
                Brightness::Free => {
                    for j in 0..k {
                        jac[column(b0 + j)].copy_from_slice(&direct[j * chunk..j * chunk + m]);
                    }
                }
                Brightness::LaserSpot { .. } => {
                    let o = &mut jac[column(b0)];
                    o.iter_mut().for_each(|v| *v = 0.0);
                    for j in 0..k {
                        axpy(excitation[j], &direct[j * chunk..j * chunk + m], o);
                    }
                }
            }
            for r in 0..nr {
                let o = &mut jac[column(a0 + r)];
                o.iter_mut().for_each(|v| *v = 0.0);
                for j in 0..k {
                    let c0 = (r * k + j) * chunk;
                    axpy(amp[j], &floor_light[c0..c0 + m], o);
                }
            }
            for t in 0..nb {
                jac[column(bg0 + t)].copy_from_slice(&self.basis[t * n + p0..t * n + p1]);
            }
            p0 = p1;
        }
    }
}

/// A model's pieces at held tag positions ([`TagModel::pieces`]).
pub(crate) struct Pieces {
    /// Per tag its direct image at unit intensity, `K x P`.
    pub(crate) direct: Vec<f64>,
    /// Per reflector and tag the relayed image at unit intensity and albedo, at `(r * K + j) * P`.
    pub(crate) relayed: Vec<f64>,
}

/// Lanes of the dot products below: independent partial sums, so the loop is not bound by the
/// latency of one chain of additions and vectorises.
const LANES: usize = 8;

/// `sum_i t_i x_i` over two slices, in [`LANES`] partial sums.
fn dot_slices(t: &[f64], x: &[f64]) -> f64 {
    let mut acc = [0.0; LANES];
    let (tc, xc) = (t.chunks_exact(LANES), x.chunks_exact(LANES));
    let tail: f64 = tc
        .remainder()
        .iter()
        .zip(xc.remainder())
        .map(|(a, b)| a * b)
        .sum();
    for (a, b) in tc.zip(xc) {
        for l in 0..LANES {
            acc[l] += a[l] * b[l];
        }
    }
    acc.iter().sum::<f64>() + tail
}

/// `sum_i t_i x_ci` for four vectors `x_c` at once (one pass over `t`), in [`LANES`] partial
/// sums each.
fn dot4(t: &[f64], x: [&[f64]; 4]) -> [f64; 4] {
    // Four lanes per product: sixteen partial sums fit the vector registers.
    const L4: usize = 4;
    let mut acc = [[0.0; L4]; 4];
    let n = t.len() / L4 * L4;
    let (x0, x1, x2, x3) = (&x[0][..n], &x[1][..n], &x[2][..n], &x[3][..n]);
    for (i, tt) in t[..n].chunks_exact(L4).enumerate() {
        let r = i * L4..i * L4 + L4;
        let (a, b, c, d) = (&x0[r.clone()], &x1[r.clone()], &x2[r.clone()], &x3[r]);
        for l in 0..L4 {
            acc[0][l] += tt[l] * a[l];
            acc[1][l] += tt[l] * b[l];
            acc[2][l] += tt[l] * c[l];
            acc[3][l] += tt[l] * d[l];
        }
    }
    let mut out = [0.0; 4];
    for c in 0..4 {
        out[c] = acc[c].iter().sum::<f64>()
            + t[n..]
                .iter()
                .zip(&x[c][n..])
                .map(|(a, b)| a * b)
                .sum::<f64>();
    }
    out
}

/// `out += a x`.
fn axpy(a: f64, x: &[f64], out: &mut [f64]) {
    for (o, x) in out.iter_mut().zip(x) {
        *o += a * x;
    }
}

/// Sums of consecutive groups of `s` values: `out[i] = sum(v[i s..(i + 1) s])`.
fn sum_groups(v: &[f64], s: usize, out: &mut [f64]) {
    match s {
        1 => out.copy_from_slice(v),
        4 => {
            for (o, g) in out.iter_mut().zip(v.chunks_exact(4)) {
                *o = (g[0] + g[1]) + (g[2] + g[3]);
            }
        }
        _ => {
            for (o, g) in out.iter_mut().zip(v.chunks_exact(s)) {
                *o = g.iter().sum();
            }
        }
    }
}

/// A pixel-major matrix (`P x t`) as term-major (`t x P`).
fn column_major(pixel_major: &[f64], t: usize) -> Vec<f64> {
    let n = pixel_major.len() / t.max(1);
    let mut out = vec![0.0; pixel_major.len()];
    for p in 0..n {
        for c in 0..t {
            out[c * n + p] = pixel_major[p * t + c];
        }
    }
    out
}

/// Pixels per chunk of [`TagModel::evaluate`]: the sample buffers (up to 16 samples per pixel,
/// four arrays) stay in the L1/L2 cache.
const EVAL_CHUNK_PIXELS: usize = 128;

/// Footprint sample points and their wall normals, as separate coordinate arrays so that the
/// kernel over all samples is one vectorisable loop.
#[derive(Debug, Clone, Default)]
struct Footprints {
    x: Vec<f64>,
    y: Vec<f64>,
    z: Vec<f64>,
    nx: Vec<f64>,
    ny: Vec<f64>,
    nz: Vec<f64>,
    /// Quadrature weight times pixel gain.
    w: Vec<f64>,
}

/// Kernel values (and gradients) of one tag at every footprint sample.
#[derive(Debug)]
struct SampleBuffers {
    v: Vec<f64>,
    gx: Vec<f64>,
    gy: Vec<f64>,
    gz: Vec<f64>,
}

impl SampleBuffers {
    fn new(len: usize, with_grad: bool) -> Self {
        let g = if with_grad { len } else { 0 };
        Self {
            v: vec![0.0; len],
            gx: vec![0.0; g],
            gy: vec![0.0; g],
            gz: vec![0.0; g],
        }
    }
}

impl Footprints {
    fn with_capacity(n: usize) -> Self {
        let v = || Vec::with_capacity(n);
        Self {
            x: v(),
            y: v(),
            z: v(),
            nx: v(),
            ny: v(),
            nz: v(),
            w: v(),
        }
    }

    fn push(&mut self, d: Vec3, n: Vec3, w: f64) {
        self.w.push(w);
        self.x.push(d[0]);
        self.y.push(d[1]);
        self.z.push(d[2]);
        self.nx.push(n[0]);
        self.ny.push(n[1]);
        self.nz.push(n[2]);
    }

    /// The weighted [`kernel`] (and, when `out` has gradient buffers, [`kernel_grad`]) of a tag
    /// at `o` for the samples in `range`, into the start of `out`. Written branch-free over equal-length slices so that it compiles to SIMD.
    fn kernels(&self, o: Vec3, range: std::ops::Range<usize>, out: &mut SampleBuffers) {
        let len = range.len();
        let (x, y, z) = (
            &self.x[range.clone()],
            &self.y[range.clone()],
            &self.z[range.clone()],
        );
        let (nx, ny, nz) = (
            &self.nx[range.clone()],
            &self.ny[range.clone()],
            &self.nz[range.clone()],
        );
        let w = &self.w[range];
        let v = &mut out.v[..len];
        if out.gx.is_empty() {
            for i in 0..len {
                let (dx, dy, dz) = (o[0] - x[i], o[1] - y[i], o[2] - z[i]);
                let c = nx[i] * dx + ny[i] * dy + nz[i] * dz;
                let r2 = dx * dx + dy * dy + dz * dz;
                let inv_r = 1.0 / r2.sqrt();
                let g = w[i] * c * inv_r * inv_r * inv_r;
                v[i] = if c > 0.0 { g } else { 0.0 };
            }
            return;
        }
        let (gx, gy, gz) = (&mut out.gx[..len], &mut out.gy[..len], &mut out.gz[..len]);
        for i in 0..len {
            let (dx, dy, dz) = (o[0] - x[i], o[1] - y[i], o[2] - z[i]);
            let c = nx[i] * dx + ny[i] * dy + nz[i] * dz;
            let r2 = dx * dx + dy * dy + dz * dz;
            let inv_r = 1.0 / r2.sqrt();
            let inv_r2 = inv_r * inv_r;
            // Zero on the wall's back side (c <= 0), as in `kernel_grad`.
            let inv3 = if c > 0.0 { w[i] * inv_r2 * inv_r } else { 0.0 };
            let g = c * inv3;
            let f = 3.0 * g * inv_r2;
            v[i] = g;
            gx[i] = nx[i] * inv3 - f * dx;
            gy[i] = ny[i] * inv3 - f * dy;
            gz[i] = nz[i] * inv3 - f * dz;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One pixel at the origin facing `n`, gain 1 (a 1 x 1 wall).
    fn point_wall(n: Vec3) -> Wall {
        Wall::new(1, 1, vec![[0.0; 3]], Normals::Uniform(n)).unwrap()
    }

    /// The midpoint rule on `m x m` sub-cells, for reference.
    fn midpoint(layout: &CellLayout, wall: &Wall, cell: Vec3, nf: Vec3, m: usize) -> f64 {
        let mut sum = 0.0;
        for i in 0..m {
            for j in 0..m {
                let a = ((i as f64 + 0.5) / m as f64 - 0.5) * layout.step[0];
                let b = ((j as f64 + 0.5) / m as f64 - 0.5) * layout.step[1];
                let x = [
                    cell[0] + a * layout.t1[0] + b * layout.t2[0],
                    cell[1] + a * layout.t1[1] + b * layout.t2[1],
                    cell[2] + a * layout.t1[2] + b * layout.t2[2],
                ];
                sum += lambertian_transfer(wall, 0, x, nf, layout.area / (m * m) as f64);
            }
        }
        sum
    }

    fn one_cell(centre: Vec3, normal: Vec3, half_size: [f64; 2]) -> (Reflector, CellLayout, Vec3) {
        let r = Reflector {
            name: "cell".into(),
            centre,
            normal,
            half_size,
            patches: [1, 1],
        };
        let nf = r.cells().unwrap().normal;
        let layout = CellLayout::new(&r, nf);
        (r, layout, nf)
    }

    /// The point below the corner of a parallel rectangle a x b at height c: the closed form
    /// of the differential form factor (Siegel and Howell, Thermal Radiation Heat Transfer,
    /// configuration "differential area to a parallel rectangle, normal through a corner").
    #[test]
    fn the_near_cell_transfer_is_the_closed_form_form_factor() {
        let (a, b, c) = (0.12_f64, 0.08_f64, 0.05_f64);
        let wall = point_wall([0.0, 0.0, 1.0]);
        // The cell faces the point (normal -z) with one corner straight above it; for that
        // normal the first in-plane axis is -y and the second -x (`Reflector::axes`).
        let centre = [b / 2.0, a / 2.0, c];
        let (_, layout, nf) = one_cell(centre, [0.0, 0.0, -1.0], [a / 2.0, b / 2.0]);
        let got = layout.transfer(&wall, 0, centre, nf);
        let (x, y) = (a / c, b / c);
        let (sx, sy) = ((1.0 + x * x).sqrt(), (1.0 + y * y).sqrt());
        let want = ((x / sx) * (y / sx).atan() + (y / sy) * (x / sy).atan())
            / (2.0 * std::f64::consts::PI);
        assert!((got - want).abs() < 1e-12 * want, "{got} vs {want}");
    }

    /// A cell perpendicular to the wall beside a pixel (the floor under a wall's bottom edge),
    /// at several distances: the exact transfer agrees with a 400 x 400 midpoint rule, and the
    /// sub-cells of `elements` are off by far more.
    #[test]
    fn the_near_cell_transfer_follows_a_fine_midpoint_rule() {
        let wall = point_wall([0.0, 0.0, 1.0]);
        for (dy, dz) in [(0.01, 0.0), (0.03, 0.05), (0.1, 0.2)] {
            // A floor cell (normal +y), 15 x 10 cm, its near edge at the wall plane (z = 0).
            let centre = [0.02, -dy, dz + 0.075];
            let (_, layout, nf) = one_cell(centre, [0.0, 1.0, 0.0], [0.075, 0.05]);
            let got = layout.transfer(&wall, 0, centre, nf);
            let fine = midpoint(&layout, &wall, centre, nf, 400);
            let sub: f64 = layout
                .elements(centre, [0.0; 3])
                .map(|(x, a)| lambertian_transfer(&wall, 0, x, nf, a))
                .sum();
            let (exact, coarse) = ((got - fine).abs() / fine, (sub - fine).abs() / fine);
            // Measured: 7e-5 / 4e-6 / 5e-7 exact against 13 % / 4 % / 2 % by sub-cells (the
            // 400 x 400 reference itself is good to about 1e-4 one centimetre from the cell).
            assert!(exact < 1e-4, "at {dy}, {dz}: {got} vs {fine}");
            assert!(coarse > 10.0 * exact, "at {dy}, {dz}: {sub} vs {fine}");
        }
        // A cell seen from behind sends nothing; one behind the pixel's plane neither.
        let (_, layout, nf) = one_cell([0.0, 0.05, 0.1], [0.0, 1.0, 0.0], [0.05, 0.05]);
        assert_eq!(layout.transfer(&wall, 0, [0.0, 0.05, 0.1], nf), 0.0);
        let (_, layout, nf) = one_cell([0.0, -0.05, -0.2], [0.0, 1.0, 0.0], [0.05, 0.05]);
        assert_eq!(layout.transfer(&wall, 0, [0.0, -0.05, -0.2], nf), 0.0);
    }

    /// A row of transfers (`transfer_row`, what a reflector's precomputed term is built from)
    /// is the per-cell [`CellLayout::transfer`] of every cell, near (exact and sub-cell) and far
    /// alike, to rounding.
    #[test]
    fn a_row_of_transfers_is_the_transfer_of_each_cell() {
        let wall = Wall::planar(
            6,
            5,
            [-0.25, -0.2, 0.0],
            [0.1, 0.0, 0.0],
            [0.0, 0.1, 0.0],
            [0.0, 0.0, 1.0],
        )
        .unwrap();
        // A floor starting at the wall plane (cells straddling some pixels' horizon, near
        // cells, far cells) and one seen partly from behind.
        for (centre, normal) in [
            ([0.0, -0.3, 0.6], [0.0, 1.0, 0.0]),
            ([0.2, 0.0, 0.4], [-1.0, 0.0, 0.0]),
        ] {
            let reflector = Reflector {
                name: "floor".into(),
                centre,
                normal,
                half_size: [0.6, 0.5],
                patches: [12, 10],
            };
            let ReflectorCells {
                centres,
                normal: nf,
                ..
            } = reflector.cells().unwrap();
            let layout = CellLayout::new(&reflector, nf);
            let mut row = vec![0.0; centres.len()];
            let columns: [Vec<f64>; 3] =
                std::array::from_fn(|a| centres.iter().map(|c| c[a]).collect());
            let columns = [&columns[0][..], &columns[1][..], &columns[2][..]];
            let mut lit = 0;
            for p in 0..wall.len() {
                layout.transfer_row(&wall, p, (&centres, columns), nf, &mut row);
                for (c, got) in centres.iter().zip(&row) {
                    let want = layout.transfer(&wall, p, *c, nf);
                    assert!(
                        (got - want).abs() <= 1e-14 * want.abs(),
                        "pixel {p}: {got} vs {want}"
                    );
                }
                lit += usize::from(row.iter().any(|v| *v > 0.0));
            }
            assert!(lit > 0, "no pixel sees the reflector");
        }
    }
}
