//! Reflectors of unknown pose, learned from the image: the room a user has not described.
//!
//! A floor, ceiling or side wall relays tag light to the relay wall (the second bounce of
//! [`Reflector`]). When scene.toml does not describe it, that light is explained by phantom tags
//! (the clutter lies outside every smooth [`Background`](super::Background): it is brightest at
//! the wall's edge nearest the reflector and falls off as `1/r^2` or faster), so K comes out too
//! high. The room search adds such reflectors itself, each a plane perpendicular to the relay
//! wall beyond one of its four edges (floor below, ceiling above, side walls left and right)
//! at an unknown offset from that edge, with a free albedo: two parameters per reflector, the
//! offset counted in the criterion's penalty like any other parameter. The model of one is the
//! known reflector's, so the physics and the Jacobian are those of
//! [`Reflector`] (module `model`).
//!
//! The search (in `order`, when
//! [`LocalizeOptions::learned_reflectors`](super::LocalizeOptions) allows it, or when the room
//! gate fires: `order`'s module docs, "The room gate") runs for every K
//! up to the best model's, from the fit with a constant background and from the K + 1 fit less
//! its cheapest tag (the phantom that stood in for the room's light): every edge at every offset
//! of [`OFFSETS_M`] is screened with the tag positions held (coarse cells; the intensities,
//! albedo and background by least squares), then pairs of edges; for the best single plane and
//! the best pair the offsets (a parabolic line search each; in later rounds from the last
//! round's offset, a millimetre either side first) and everything else (a full
//! Levenberg-Marquardt fit) are fitted by turns. From the single plane's fit a second plane is
//! searched the same way. The BIC of `order` compares these models with every other one, the
//! offsets counted as parameters and the choice of edges weighed by a uniform prior over them
//! (`2 ln C(4, m)` for `m` planes), so a room is learned only when the image supports it.
//!
//! What this does not cover, stated: reflectors that are not perpendicular to the relay wall,
//! ones that end within the hidden volume, and bounces beyond the second. The planes extend
//! from the wall to the hidden volume's far depth and across the wall's extent plus a third of
//! that depth on each side.

use super::model::{HiddenVolume, Reflector, Vec3, Wall};

/// Offsets (metres) of the screened planes beyond the wall's edge: geometric, about 2x apart,
/// from nearly touching the edge to a room twice as wide as a typical relay wall.
pub const OFFSETS_M: [f64; 6] = [0.01, 0.025, 0.05, 0.1, 0.2, 0.4];

/// The planes run from the wall to this many times the hidden volume's far depth, and past the
/// wall's sides by [`MARGIN_FACTOR`] of that: beyond where the tags' light reaches, as a room's
/// floor and walls do (their far edges then barely matter; a patch whose edges lie inside the
/// light is what this does not model).
pub const DEPTH_FACTOR: f64 = 2.0;

/// See [`DEPTH_FACTOR`].
pub const MARGIN_FACTOR: f64 = 0.5;

/// Cells of a screened plane along (depth, the edge): coarse, for choosing among 24 planes.
pub(crate) const SCREEN_PATCHES: [usize; 2] = [8, 6];

/// Offsets (metres) of the room gate's planes (`order`'s `room_gate`): three of
/// [`OFFSETS_M`]'s six, one per factor of about three, enough to tell a plane's light (brightest
/// at one edge, falling off away from it) from a tag's spot.
pub const GATE_OFFSETS_M: [f64; 3] = [0.025, 0.1, 0.4];

/// Cells of a room gate's plane along (depth, the edge): coarser than [`SCREEN_PATCHES`], as
/// the gate only asks whether any plane explains light the tags do not.
pub(crate) const GATE_PATCHES: [usize; 2] = [12, 8];

/// Cell size (metres) of a learned plane in the refinement and the full fit, along (depth, the
/// edge). Chosen on the undescribed-room study (16 x 16 pixels, floor and side wall 0.07 m
/// beyond the edge pixels, rendered then at 5 cm cell centres, three rounds of turns): 19 x 30
/// cm cells left the one-tag errors at 2.5 sqrt(CRB) of the room-unknown bound, 10 x 15 cm at
/// 2.2; the transfer near a pixel was integrated over sub-cells either way (now exactly, module
/// `model`, `CellLayout::transfer`).
pub(crate) const FIT_CELL_M: [f64; 2] = [0.10, 0.15];

/// Which cells a plane gets.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Cells {
    /// [`SCREEN_PATCHES`].
    Screen,
    /// [`GATE_PATCHES`].
    Gate,
    /// [`FIT_CELL_M`].
    Fit,
}

/// Which edge of the relay wall a learned reflector lies beyond.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
#[non_exhaustive]
pub enum RoomSide {
    /// Below the wall's lowest pixel (-y): a floor.
    Floor,
    /// Above the wall's highest pixel (+y): a ceiling.
    Ceiling,
    /// Beyond the wall's left edge (-x).
    LeftWall,
    /// Beyond the wall's right edge (+x).
    RightWall,
}

impl RoomSide {
    /// Every side, in search order.
    pub const ALL: [RoomSide; 4] = [
        RoomSide::Floor,
        RoomSide::Ceiling,
        RoomSide::LeftWall,
        RoomSide::RightWall,
    ];

    /// Name used in results.
    pub fn name(self) -> &'static str {
        match self {
            RoomSide::Floor => "floor",
            RoomSide::Ceiling => "ceiling",
            RoomSide::LeftWall => "left wall",
            RoomSide::RightWall => "right wall",
        }
    }
}

/// A reflector the room search learned: where it is and its albedo.
#[derive(Debug, Clone, PartialEq)]
pub struct LearnedReflector {
    /// Which edge of the wall it lies beyond.
    pub side: RoomSide,
    /// Its distance beyond the wall's outermost pixel centre on that edge, metres.
    pub offset_m: f64,
    /// The plane as the model used it.
    pub reflector: Reflector,
    /// Its fitted albedo (in the wall gain's units, as the known reflectors').
    pub albedo: f64,
}

/// The extent of the relay wall and the hidden volume's depth, from which the candidate planes
/// are placed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct RoomFrame {
    min: [f64; 2],
    max: [f64; 2],
    depth: f64,
}

impl RoomFrame {
    pub(crate) fn new(wall: &Wall, volume: &HiddenVolume) -> Self {
        let mut min = [f64::INFINITY; 2];
        let mut max = [f64::NEG_INFINITY; 2];
        for p in wall.points() {
            for a in 0..2 {
                min[a] = min[a].min(p[a]);
                max[a] = max[a].max(p[a]);
            }
        }
        Self {
            min,
            max,
            depth: DEPTH_FACTOR * volume.max[2].max(1e-3),
        }
    }

    /// The plane beyond `side` at `offset` metres, with the cells of `patches`.
    pub(crate) fn plane(&self, side: RoomSide, offset: f64, patches: Cells) -> Reflector {
        let centre_of = |a: usize| 0.5 * (self.min[a] + self.max[a]);
        let half_of = |a: usize| 0.5 * (self.max[a] - self.min[a]) + MARGIN_FACTOR * self.depth;
        let z = 0.5 * self.depth;
        let (centre, normal, along): (Vec3, Vec3, usize) = match side {
            RoomSide::Floor => ([centre_of(0), self.min[1] - offset, z], [0.0, 1.0, 0.0], 0),
            RoomSide::Ceiling => ([centre_of(0), self.max[1] + offset, z], [0.0, -1.0, 0.0], 0),
            RoomSide::LeftWall => ([self.min[0] - offset, centre_of(1), z], [1.0, 0.0, 0.0], 1),
            RoomSide::RightWall => ([self.max[0] + offset, centre_of(1), z], [-1.0, 0.0, 0.0], 1),
        };
        // For a wall facing +z, `Reflector::axes` makes t1 the depth axis for all four.
        let half_size = [0.5 * self.depth, half_of(along)];
        let patches = match patches {
            Cells::Screen => SCREEN_PATCHES,
            Cells::Gate => GATE_PATCHES,
            Cells::Fit => [
                (2.0 * half_size[0] / FIT_CELL_M[0]).ceil() as usize,
                (2.0 * half_size[1] / FIT_CELL_M[1]).ceil() as usize,
            ],
        };
        Reflector {
            name: format!("learned {} ({:.3} m beyond the wall)", side.name(), offset),
            centre,
            normal,
            half_size,
            patches,
        }
    }
}

/// The minimum of `f` inside the bracket `a < b < c` (`fb` no greater than `fa`, `fc`), by
/// successive parabolic interpolation through the best three points, a golden-section step into
/// the larger side wherever the parabola's vertex falls outside the bracket; stops when a point
/// `tolerance` from the best, towards the vertex, is no better, when the bracket is narrower
/// than twice `tolerance`, or after `evaluations` calls of `f`. Returns the best point and its value. (Each call of `f` is a plane's transfer
/// built anew, so calls are what this saves: a smooth minimum takes three or four.)
#[allow(clippy::too_many_arguments)]
pub(crate) fn parabolic_minimum(
    mut f: impl FnMut(f64) -> f64,
    (mut a, mut fa): (f64, f64),
    (mut b, mut fb): (f64, f64),
    (mut c, mut fc): (f64, f64),
    tolerance: f64,
    evaluations: usize,
) -> (f64, f64) {
    const GOLDEN: f64 = 0.381_966_011_250_105_1;
    for _ in 0..evaluations {
        if c - a < 2.0 * tolerance {
            break;
        }
        let (p, q) = ((b - a) * (fb - fc), (b - c) * (fb - fa));
        let denominator = 2.0 * (p - q);
        // Negative for a bracket (`fb` below both ends); zero when the three are collinear.
        let vertex = if denominator < 0.0 {
            Some(b - ((b - a) * p - (b - c) * q) / denominator)
        } else {
            None
        };
        // A vertex closer to `b` than the tolerance is stepped to that distance: if even that
        // point is no better, `b` is within the tolerance of the minimum.
        let (x, last) = match vertex {
            Some(x) if x > a + tolerance && x < c - tolerance => {
                if (x - b).abs() < tolerance {
                    (b + tolerance.copysign(x - b), true)
                } else {
                    (x, false)
                }
            }
            _ if b - a > c - b => (b - GOLDEN * (b - a), false),
            _ => (b + GOLDEN * (c - b), false),
        };
        let fx = f(x);
        if last && fx >= fb {
            break;
        }
        if fx < fb {
            if x < b {
                (c, fc) = (b, fb);
            } else {
                (a, fa) = (b, fb);
            }
            (b, fb) = (x, fx);
        } else if x < b {
            (a, fa) = (x, fx);
        } else {
            (c, fc) = (x, fx);
        }
    }
    (b, fb)
}

#[cfg(test)]
mod tests {
    use super::super::model::ReflectorCells;
    use super::*;

    fn wall() -> Wall {
        Wall::planar(
            4,
            4,
            [-0.3, -0.3, 0.0],
            [0.2, 0.0, 0.0],
            [0.0, 0.2, 0.0],
            [0.0, 0.0, 1.0],
        )
        .unwrap()
    }

    #[test]
    fn planes_lie_beyond_each_edge_facing_the_room_with_depth_first() {
        let volume = HiddenVolume {
            min: [-0.4, -0.4, 0.01],
            max: [0.4, 0.4, 1.5],
        };
        let frame = RoomFrame::new(&wall(), &volume);
        let floor = frame.plane(RoomSide::Floor, 0.05, Cells::Screen);
        let close = |a: [f64; 3], b: [f64; 3]| (0..3).all(|i| (a[i] - b[i]).abs() < 1e-12);
        assert!(close(floor.centre, [0.0, -0.35, 1.5]), "{:?}", floor.centre);
        assert_eq!(floor.normal, [0.0, 1.0, 0.0]);
        assert!((floor.half_size[0] - 1.5).abs() < 1e-12);
        assert!((floor.half_size[1] - 1.8).abs() < 1e-12);
        assert_eq!(floor.patches, SCREEN_PATCHES);
        let fit = frame.plane(RoomSide::Floor, 0.05, Cells::Fit);
        assert_eq!(fit.patches, [30, 24]);
        let right = frame.plane(RoomSide::RightWall, 0.1, Cells::Screen);
        assert!((right.centre[0] - 0.4).abs() < 1e-12);
        assert_eq!(right.normal, [-1.0, 0.0, 0.0]);
        // Every cell is in front of the wall, between it and the far depth.
        for side in RoomSide::ALL {
            let ReflectorCells {
                centres: cells,
                normal: nf,
                ..
            } = frame.plane(side, 0.02, Cells::Fit).cells().unwrap();
            assert!(cells.iter().all(|c| c[2] > 0.0 && c[2] < 3.0), "{side:?}");
            // The normal points at the wall's centre.
            let to_centre: f64 = (0..2).map(|a| -cells[0][a] * nf[a]).sum();
            assert!(to_centre > 0.0, "{side:?}");
        }
    }

    #[test]
    fn the_parabolic_line_search_finds_a_smooth_minimum_in_few_calls() {
        // An exact parabola: one vertex step lands on it.
        let f = |x: f64| (x - 0.037).powi(2) + 1.0;
        let mut calls = 0;
        let (x, fx) = parabolic_minimum(
            |x| {
                calls += 1;
                f(x)
            },
            (0.01, f(0.01)),
            (0.05, f(0.05)),
            (0.1, f(0.1)),
            1e-4,
            8,
        );
        assert!((x - 0.037).abs() < 1e-9, "{x}");
        assert!((fx - 1.0).abs() < 1e-12);
        assert!(calls <= 3, "{calls} calls");
        // A skewed minimum (not a parabola) to a tenth of a millimetre within eight calls.
        let g = |x: f64| (x / 0.061).ln().powi(2) + 0.3 * x;
        let truth = {
            // g'(x) = 2 ln(x / 0.061) / x + 0.3 = 0 by bisection.
            let (mut lo, mut hi) = (0.01_f64, 0.061_f64);
            for _ in 0..200 {
                let m = 0.5 * (lo + hi);
                if 2.0 * (m / 0.061).ln() / m + 0.3 < 0.0 {
                    lo = m;
                } else {
                    hi = m;
                }
            }
            0.5 * (lo + hi)
        };
        let (x, _) = parabolic_minimum(
            g,
            (0.025, g(0.025)),
            (0.05, g(0.05)),
            (0.2, g(0.2)),
            1e-4,
            8,
        );
        assert!((x - truth).abs() < 1e-4, "{x} vs {truth}");
    }
}
