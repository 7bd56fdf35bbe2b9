//! `scene.toml` of a tag-localization folder (docs/design.md 5): the relay wall's geometry, optional
//! localization settings, and the truth written by simulators.
//!
//! ```toml
//! [wall]
//! points = "wall_points.npy"   # rows x columns x 3, metres; or a planar grid:
//! # origin_m = [-0.29, -0.29, 0.0]; u_step_m = [0.019, 0, 0]; v_step_m = [0, 0.019, 0]
//! normal = [0, 0, 1]           # towards the hidden side
//! gain = "gain.npy"            # optional, rows x columns
//! [localize]                   # optional
//! hidden_volume_min_m = [-0.4, -0.4, 0.01]
//! hidden_volume_max_m = [0.4, 0.4, 1.5]
//! voxel_pitch_m = [0.03, 0.03, 0.05]
//! noise = "poisson"            # "poisson" (counts) | "gaussian" (calibrated float images)
//! laser_spot_m = [0.0, 0.0, 0.0]   # optional: tag brightness follows the spot distance
//! subpixel = 2
//! learned_reflectors = 2       # optional: floor, ceiling or side walls nobody described,
//!                              # learned from the image (pose and albedo); 0 = off; unset with
//!                              # no reflector described: the room gate decides (the default)
//! [localize.floor]             # optional: a floor or side wall whose second bounce may light
//! centre_m = [0.0, -0.35, 0.5] # the wall; the fit tries it and keeps it only if the image
//! normal = [0, 1, 0]           # supports it (same criterion as the number of tags)
//! half_size_m = 0.5
//! patches = 32
//! [[localize.reflector]]       # optional, any number: further reflectors of known geometry
//! name = "left wall"           # (side walls, a ceiling); one albedo each, fitted; tried
//! centre_m = [-0.35, 0.0, 0.5] # together with the floor, kept only if the image supports them
//! normal = [1, 0, 0]
//! half_size_m = [0.5, 0.4]     # or one number for a square; [along t1, along t2] where
//! patches = [32, 24]           # t1 = normal x x-axis (x: y-axis when the normal is along x),
//!                              # t2 = normal x t1: the depth axis first for a wall facing +z
//! [truth]                      # optional, written by simulators, never read by localization
//! tags = [{ position_m = [0.05, -0.02, 0.3], intensity = 1.0 }]
//! ```

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::{ConfigError, ConfigErrorKind, ConfigErrors};

/// The file as written (serde layer).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TagSceneFile {
    /// `[wall]`.
    pub wall: WallFile,
    /// `[localize]`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub localize: Option<LocalizeFile>,
    /// `[truth]`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub truth: Option<TruthFile>,
}

/// `[wall]` as written.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WallFile {
    /// `points`: `.npy` file of wall points, relative to the folder.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub points: Option<String>,
    /// `origin_m`: the wall point of pixel (0, 0) of a planar grid.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub origin_m: Option<[f64; 3]>,
    /// `u_step_m`: step to the next column.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub u_step_m: Option<[f64; 3]>,
    /// `v_step_m`: step to the next row.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub v_step_m: Option<[f64; 3]>,
    /// `normal`: wall normal towards the hidden side.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub normal: Option<[f64; 3]>,
    /// `gain`: optional `.npy` of per-pixel gain.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gain: Option<String>,
}

/// `[localize]` as written.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LocalizeFile {
    /// Lower corner of the hidden volume, metres.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hidden_volume_min_m: Option<[f64; 3]>,
    /// Upper corner of the hidden volume, metres.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hidden_volume_max_m: Option<[f64; 3]>,
    /// Voxel pitch of the OMP baseline, metres.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub voxel_pitch_m: Option<[f64; 3]>,
    /// `"poisson"` or `"gaussian"`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub noise: Option<String>,
    /// Laser spot on the wall, metres.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub laser_spot_m: Option<[f64; 3]>,
    /// Footprint points per pixel axis, 1..=4.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub subpixel: Option<usize>,
    /// Most reflectors of unknown pose the fit may learn (0 to 4; 0 turns the room search off).
    /// Unset, with no reflector described (`[localize.floor]`, `[[localize.reflector]]`), a
    /// cheap screen of the image, the room gate, decides whether the search runs (with up to
    /// two planes); unset beside described reflectors, it does not run.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub learned_reflectors: Option<usize>,
    /// `[localize.floor]`: a floor (or side wall) of known geometry.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub floor: Option<FloorFile>,
    /// `[[localize.reflector]]`: further reflectors of known geometry.
    #[serde(default, rename = "reflector", skip_serializing_if = "Vec::is_empty")]
    pub reflectors: Vec<ReflectorFile>,
}

/// One number for both axes of a patch, or one per axis.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum PerAxis<T> {
    /// The same for both axes.
    Both(T),
    /// `[along t1, along t2]`.
    Each([T; 2]),
}

impl<T: Copy> PerAxis<T> {
    /// The two values.
    pub fn pair(self) -> [T; 2] {
        match self {
            PerAxis::Both(v) => [v, v],
            PerAxis::Each(v) => v,
        }
    }
}

/// `[[localize.reflector]]` as written: a rectangular patch of floor, side wall or ceiling that
/// may send a second bounce to the relay wall. Every key is optional in the serde layer so that
/// a missing one is reported with the reflector's index.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReflectorFile {
    /// Name in results (default `reflector[i]`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    /// Centre of the patch, metres (wall frame).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub centre_m: Option<[f64; 3]>,
    /// Normal pointing into the room (towards the tags).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub normal: Option<[f64; 3]>,
    /// Half the extent along the patch's two axes (one number: a square), metres.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub half_size_m: Option<PerAxis<f64>>,
    /// Cells along each axis in the model (default 32).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub patches: Option<PerAxis<usize>>,
}

/// A validated reflector.
#[derive(Debug, Clone, PartialEq)]
pub struct ReflectorSpec {
    /// Name in results.
    pub name: String,
    /// Centre, metres.
    pub centre_m: [f64; 3],
    /// Normal into the room (as written; non-zero and finite).
    pub normal: [f64; 3],
    /// Half extents along the patch's two axes, metres.
    pub half_size_m: [f64; 2],
    /// Cells along the patch's two axes.
    pub patches: [usize; 2],
}

/// `[localize.floor]`: a square patch of floor or side wall that may send a second bounce to the
/// relay wall.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FloorFile {
    /// Centre of the patch, metres (wall frame).
    pub centre_m: [f64; 3],
    /// Normal pointing into the room (towards the tags).
    pub normal: [f64; 3],
    /// Half the side of the square patch, metres.
    pub half_size_m: f64,
    /// Cells per side of the patch in the model (default 32).
    #[serde(default = "default_floor_patches")]
    pub patches: usize,
}

fn default_floor_patches() -> usize {
    32
}

/// `[truth]` as written.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TruthFile {
    /// The tags.
    #[serde(default)]
    pub tags: Vec<TagFile>,
    /// Photons in the image (expected total), if drawn at a budget.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub photons: Option<f64>,
    /// Background per pixel (counts), if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub background: Option<f64>,
    /// Whether a floor second bounce was added.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clutter: Option<bool>,
}

/// One true tag as written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TagFile {
    /// Position, metres.
    pub position_m: [f64; 3],
    /// Intensity in image units.
    pub intensity: f64,
}

/// Where the wall points come from.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum WallGeometry {
    /// A `.npy` file of points (rows x columns x 3), path relative to the folder.
    Points(PathBuf),
    /// A planar grid.
    Grid {
        /// Wall point of pixel (0, 0).
        origin_m: [f64; 3],
        /// Step to the next column.
        u_step_m: [f64; 3],
        /// Step to the next row.
        v_step_m: [f64; 3],
    },
}

/// The noise model named in the file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum NoiseName {
    /// Photon counts.
    Poisson,
    /// Calibrated float images.
    Gaussian,
}

/// A validated tag scene.
#[derive(Debug, Clone, PartialEq)]
pub struct TagScene {
    /// Wall geometry.
    pub geometry: WallGeometry,
    /// Unit wall normal.
    pub normal: [f64; 3],
    /// Optional gain file.
    pub gain: Option<PathBuf>,
    /// Hidden volume `(min, max)`, if given.
    pub hidden_volume: Option<([f64; 3], [f64; 3])>,
    /// Voxel pitch of the OMP baseline, if given.
    pub voxel_pitch_m: Option<[f64; 3]>,
    /// Noise model, if given.
    pub noise: Option<NoiseName>,
    /// Laser spot, if given.
    pub laser_spot_m: Option<[f64; 3]>,
    /// Footprint points per pixel axis, if given.
    pub subpixel: Option<usize>,
    /// Most reflectors of unknown pose the fit may learn, if given.
    pub learned_reflectors: Option<usize>,
    /// The floor whose second bounce the model may include, if given.
    pub floor: Option<FloorFile>,
    /// Further reflectors (`[[localize.reflector]]`), in file order.
    pub reflectors: Vec<ReflectorSpec>,
    /// The truth, if written by a simulator.
    pub truth: Option<TruthFile>,
}

fn finite3(v: &[f64; 3]) -> bool {
    v.iter().all(|x| x.is_finite())
}

/// Parses and validates `scene.toml` of a tag folder; `source` names the file in messages.
pub fn parse_tag_scene(text: &str, source: &Path) -> Result<TagScene, ConfigErrors> {
    let err = |key: &str, kind, msg: String| ConfigError::new(source, key, kind, msg);
    let file: TagSceneFile = match toml::from_str(text) {
        Ok(f) => f,
        Err(e) => {
            let msg = e.message().trim_end_matches('.').to_string();
            let kind = if msg.contains("unknown field") {
                ConfigErrorKind::UnknownKey
            } else if msg.contains("missing field") {
                ConfigErrorKind::MissingKey
            } else {
                ConfigErrorKind::Syntax
            };
            return Err(ConfigErrors(vec![err(
                "",
                kind,
                format!(
                    "{msg}; see the [wall]/[localize]/[truth] keys in docs/design.md section 5"
                ),
            )]));
        }
    };
    let mut errors = Vec::new();
    let w = &file.wall;
    let grid_keys = [
        w.origin_m.is_some(),
        w.u_step_m.is_some(),
        w.v_step_m.is_some(),
    ];
    let geometry = match (&w.points, grid_keys) {
        (Some(p), [false, false, false]) => {
            if p.trim().is_empty() {
                errors.push(err(
                    "wall.points",
                    ConfigErrorKind::InvalidValue,
                    "must name a .npy file of wall points".into(),
                ));
            }
            Some(WallGeometry::Points(PathBuf::from(p)))
        }
        (Some(_), _) => {
            errors.push(err(
                "wall.points",
                ConfigErrorKind::Conflict,
                "give either `points` or the planar grid `origin_m`/`u_step_m`/`v_step_m`, not both".into(),
            ));
            None
        }
        (None, [true, true, true]) => {
            let (o, u, v) = (
                w.origin_m.unwrap_or_default(),
                w.u_step_m.unwrap_or_default(),
                w.v_step_m.unwrap_or_default(),
            );
            for (key, val) in [
                ("wall.origin_m", o),
                ("wall.u_step_m", u),
                ("wall.v_step_m", v),
            ] {
                if !finite3(&val) {
                    errors.push(err(
                        key,
                        ConfigErrorKind::InvalidValue,
                        format!("must be finite, got {val:?}"),
                    ));
                }
            }
            let cross = [
                u[1] * v[2] - u[2] * v[1],
                u[2] * v[0] - u[0] * v[2],
                u[0] * v[1] - u[1] * v[0],
            ];
            if cross.iter().all(|c| *c == 0.0) {
                errors.push(err(
                    "wall.u_step_m",
                    ConfigErrorKind::InvalidValue,
                    "u_step_m and v_step_m must be non-zero and not parallel".into(),
                ));
            }
            Some(WallGeometry::Grid {
                origin_m: o,
                u_step_m: u,
                v_step_m: v,
            })
        }
        (None, [false, false, false]) => {
            errors.push(err(
                "wall.points",
                ConfigErrorKind::MissingKey,
                "give `points = \"wall_points.npy\"` or a planar grid (`origin_m`, `u_step_m`, `v_step_m`)".into(),
            ));
            None
        }
        (None, _) => {
            for (key, present) in ["wall.origin_m", "wall.u_step_m", "wall.v_step_m"]
                .iter()
                .zip(grid_keys)
            {
                if !present {
                    errors.push(err(
                        key,
                        ConfigErrorKind::MissingKey,
                        "a planar grid needs origin_m, u_step_m and v_step_m".into(),
                    ));
                }
            }
            None
        }
    };
    let normal = match w.normal {
        None => {
            errors.push(err(
                "wall.normal",
                ConfigErrorKind::MissingKey,
                "give the wall normal towards the hidden side, e.g. [0, 0, 1]".into(),
            ));
            None
        }
        Some(n) => {
            let l = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
            if !l.is_finite() || l == 0.0 {
                errors.push(err(
                    "wall.normal",
                    ConfigErrorKind::InvalidValue,
                    format!("must be a finite non-zero vector, got {n:?}"),
                ));
                None
            } else {
                Some([n[0] / l, n[1] / l, n[2] / l])
            }
        }
    };
    let loc = file.localize.clone().unwrap_or_default();
    let hidden_volume = match (loc.hidden_volume_min_m, loc.hidden_volume_max_m) {
        (None, None) => None,
        (Some(a), Some(b)) => {
            if !finite3(&a) || !finite3(&b) || (0..3).any(|i| a[i] >= b[i]) {
                errors.push(err(
                    "localize.hidden_volume_max_m",
                    ConfigErrorKind::InvalidValue,
                    format!("must be finite and above hidden_volume_min_m on every axis, got min {a:?}, max {b:?}"),
                ));
            }
            Some((a, b))
        }
        (Some(_), None) | (None, Some(_)) => {
            errors.push(err(
                "localize.hidden_volume_min_m",
                ConfigErrorKind::MissingKey,
                "give both hidden_volume_min_m and hidden_volume_max_m".into(),
            ));
            None
        }
    };
    if let Some(p) = loc.voxel_pitch_m {
        if !finite3(&p) || p.iter().any(|x| *x <= 0.0) {
            errors.push(err(
                "localize.voxel_pitch_m",
                ConfigErrorKind::InvalidValue,
                format!("every axis must be > 0 m, got {p:?}"),
            ));
        }
    }
    let noise = match loc.noise.as_deref() {
        None => None,
        Some("poisson") => Some(NoiseName::Poisson),
        Some("gaussian") => Some(NoiseName::Gaussian),
        Some(other) => {
            errors.push(err(
                "localize.noise",
                ConfigErrorKind::InvalidValue,
                format!("unknown noise model {other:?}; use \"poisson\" or \"gaussian\""),
            ));
            None
        }
    };
    if let Some(s) = loc.laser_spot_m {
        if !finite3(&s) {
            errors.push(err(
                "localize.laser_spot_m",
                ConfigErrorKind::InvalidValue,
                format!("must be finite, got {s:?}"),
            ));
        }
    }
    if let Some(s) = loc.subpixel {
        if !(1..=4).contains(&s) {
            errors.push(err(
                "localize.subpixel",
                ConfigErrorKind::InvalidValue,
                format!("must be 1 to 4, got {s}"),
            ));
        }
    }
    if let Some(n) = loc.learned_reflectors {
        if n > 4 {
            errors.push(err(
                "localize.learned_reflectors",
                ConfigErrorKind::InvalidValue,
                format!("must be 0 to 4 (one per edge of the wall), got {n}"),
            ));
        }
    }
    if let Some(f) = &loc.floor {
        check_patch(
            "localize.floor",
            f.centre_m,
            f.normal,
            [f.half_size_m; 2],
            [f.patches; 2],
            &mut |key, msg| errors.push(err(&key, ConfigErrorKind::InvalidValue, msg)),
        );
    }
    let mut reflectors = Vec::new();
    let mut names: Vec<String> = loc.floor.iter().map(|_| "floor".to_string()).collect();
    for (i, r) in loc.reflectors.iter().enumerate() {
        let prefix = format!("localize.reflector[{i}]");
        let mut missing = |key: &str, example: &str| {
            errors.push(err(
                &format!("{prefix}.{key}"),
                ConfigErrorKind::MissingKey,
                format!("every reflector needs `{key}`, e.g. {key} = {example}"),
            ));
        };
        if r.centre_m.is_none() {
            missing("centre_m", "[0.0, -0.35, 0.5]");
        }
        if r.normal.is_none() {
            missing("normal", "[0, 1, 0]");
        }
        if r.half_size_m.is_none() {
            missing("half_size_m", "0.5");
        }
        let name = r.name.clone().unwrap_or_else(|| format!("reflector[{i}]"));
        if name.trim().is_empty() {
            errors.push(err(
                &format!("{prefix}.name"),
                ConfigErrorKind::InvalidValue,
                "must not be empty (or leave it out)".into(),
            ));
        } else if names.contains(&name) {
            errors.push(err(
                &format!("{prefix}.name"),
                ConfigErrorKind::Conflict,
                format!(
                    "{name:?} is used by another reflector (the floor of [localize.floor] is \"floor\"); names must be unique"
                ),
            ));
        }
        names.push(name.clone());
        let (Some(centre_m), Some(normal), Some(half)) = (r.centre_m, r.normal, r.half_size_m)
        else {
            continue;
        };
        let spec = ReflectorSpec {
            name,
            centre_m,
            normal,
            half_size_m: half.pair(),
            patches: r
                .patches
                .map_or([default_floor_patches(); 2], PerAxis::pair),
        };
        check_patch(
            &prefix,
            spec.centre_m,
            spec.normal,
            spec.half_size_m,
            spec.patches,
            &mut |key, msg| errors.push(err(&key, ConfigErrorKind::InvalidValue, msg)),
        );
        reflectors.push(spec);
    }
    if let Some(t) = &file.truth {
        for (i, tag) in t.tags.iter().enumerate() {
            if !finite3(&tag.position_m) {
                errors.push(err(
                    &format!("truth.tags[{i}].position_m"),
                    ConfigErrorKind::InvalidValue,
                    "must be finite".into(),
                ));
            }
            if !tag.intensity.is_finite() || tag.intensity < 0.0 {
                errors.push(err(
                    &format!("truth.tags[{i}].intensity"),
                    ConfigErrorKind::InvalidValue,
                    format!("must be >= 0, got {}", tag.intensity),
                ));
            }
        }
    }
    match (geometry, normal) {
        (Some(geometry), Some(normal)) if errors.is_empty() => Ok(TagScene {
            geometry,
            normal,
            gain: w.gain.as_ref().map(PathBuf::from),
            hidden_volume,
            voxel_pitch_m: loc.voxel_pitch_m,
            noise,
            laser_spot_m: loc.laser_spot_m,
            subpixel: loc.subpixel,
            learned_reflectors: loc.learned_reflectors,
            floor: loc.floor,
            reflectors,
            truth: file.truth.clone(),
        }),
        _ => Err(ConfigErrors(errors)),
    }
}

/// Checks one reflector patch (`[localize.floor]` or `[[localize.reflector]]` entry `prefix`),
/// reporting each bad key through `bad(key, message)`.
fn check_patch(
    prefix: &str,
    centre: [f64; 3],
    normal: [f64; 3],
    half_size: [f64; 2],
    patches: [usize; 2],
    bad: &mut dyn FnMut(String, String),
) {
    let l = normal.iter().map(|v| v * v).sum::<f64>().sqrt();
    if !finite3(&centre) {
        bad(
            format!("{prefix}.centre_m"),
            format!("must be finite, got {centre:?}"),
        );
    }
    if !l.is_finite() || l == 0.0 {
        bad(
            format!("{prefix}.normal"),
            format!("must be a finite non-zero vector, got {normal:?}"),
        );
    }
    if half_size.iter().any(|h| !h.is_finite() || *h <= 0.0) {
        let got = if half_size[0] == half_size[1] {
            format!("{}", half_size[0])
        } else {
            format!("{half_size:?}")
        };
        bad(
            format!("{prefix}.half_size_m"),
            format!("must be > 0 m, got {got}"),
        );
    }
    if patches.iter().any(|p| !(1..=256).contains(p)) {
        let got = if patches[0] == patches[1] {
            format!("{}", patches[0])
        } else {
            format!("{patches:?}")
        };
        bad(
            format!("{prefix}.patches"),
            format!("must be 1 to 256 cells per side, got {got}"),
        );
    }
}

/// Writes a scene file as TOML text.
pub fn tag_scene_to_toml(file: &TagSceneFile) -> String {
    toml::to_string(file).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn floor_section_is_parsed_and_bad_values_are_named() {
        let base = "[wall]\npoints = \"w.npy\"\nnormal = [0, 0, 1]\n[localize.floor]\n";
        let ok =
            format!("{base}centre_m = [0, -0.35, 0.5]\nnormal = [0, 1, 0]\nhalf_size_m = 0.5\n");
        let s = parse_tag_scene(&ok, Path::new("scene.toml")).unwrap();
        let f = s.floor.unwrap();
        assert_eq!((f.centre_m, f.patches), ([0.0, -0.35, 0.5], 32));
        let bad = format!(
            "{base}centre_m = [0, -0.35, 0.5]\nnormal = [0, 0, 0]\nhalf_size_m = -1\npatches = 0\n"
        );
        let e = parse_tag_scene(&bad, Path::new("scene.toml"))
            .unwrap_err()
            .to_string();
        for key in [
            "localize.floor.normal",
            "localize.floor.half_size_m",
            "localize.floor.patches",
        ] {
            assert!(e.contains(key), "{key} missing in: {e}");
        }
        let unknown = format!(
            "{base}centre_m = [0, 0, 0]\nnormal = [0, 1, 0]\nhalf_size_m = 1\nalbedo = 0.5\n"
        );
        let e = parse_tag_scene(&unknown, Path::new("scene.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("albedo"), "{e}");
    }

    #[test]
    fn reflector_list_is_parsed_with_the_floor_and_bad_values_name_their_index() {
        let base = "[wall]\npoints = \"w.npy\"\nnormal = [0, 0, 1]\n[localize.floor]\ncentre_m = [0, -0.35, 0.5]\nnormal = [0, 1, 0]\nhalf_size_m = 0.5\n";
        let ok = format!(
            "{base}[[localize.reflector]]\nname = \"left wall\"\ncentre_m = [-0.35, 0, 0.5]\nnormal = [1, 0, 0]\nhalf_size_m = [0.5, 0.4]\npatches = [32, 24]\n[[localize.reflector]]\ncentre_m = [0, 0.4, 0.5]\nnormal = [0, -1, 0]\nhalf_size_m = 0.3\n"
        );
        let s = parse_tag_scene(&ok, Path::new("scene.toml")).unwrap();
        assert!(s.floor.is_some());
        assert_eq!(s.reflectors.len(), 2);
        assert_eq!(s.reflectors[0].name, "left wall");
        assert_eq!(s.reflectors[0].half_size_m, [0.5, 0.4]);
        assert_eq!(s.reflectors[0].patches, [32, 24]);
        assert_eq!(s.reflectors[1].name, "reflector[1]");
        assert_eq!(s.reflectors[1].half_size_m, [0.3, 0.3]);
        assert_eq!(s.reflectors[1].patches, [32, 32]);
        let bad = format!(
            "{base}[[localize.reflector]]\ncentre_m = [-0.35, 0, 0.5]\nnormal = [1, 0, 0]\nhalf_size_m = 0.5\n[[localize.reflector]]\nname = \"floor\"\ncentre_m = [0, 0.4, nan]\nnormal = [0, 0, 0]\nhalf_size_m = [0.3, -1]\npatches = 0\n[[localize.reflector]]\nnormal = [1, 0, 0]\n"
        );
        let e = parse_tag_scene(&bad, Path::new("scene.toml")).unwrap_err();
        for key in [
            "localize.reflector[1].name",
            "localize.reflector[1].centre_m",
            "localize.reflector[1].normal",
            "localize.reflector[1].half_size_m",
            "localize.reflector[1].patches",
            "localize.reflector[2].centre_m",
            "localize.reflector[2].half_size_m",
        ] {
            assert!(e.mentions_key(key), "{key} missing in {e}");
        }
        assert!(!e.mentions_key("localize.reflector[0].normal"), "{e}");
        let unknown = format!("{base}[[localize.reflector]]\nalbedo = 0.5\n");
        let e = parse_tag_scene(&unknown, Path::new("scene.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("albedo"), "{e}");
        // Written and read back.
        let file = TagSceneFile {
            wall: WallFile {
                points: Some("w.npy".into()),
                normal: Some([0.0, 0.0, 1.0]),
                ..WallFile::default()
            },
            localize: Some(LocalizeFile {
                reflectors: vec![ReflectorFile {
                    name: Some("side wall".into()),
                    centre_m: Some([0.35, 0.0, 0.5]),
                    normal: Some([-1.0, 0.0, 0.0]),
                    half_size_m: Some(PerAxis::Both(0.5)),
                    patches: Some(PerAxis::Each([16, 8])),
                }],
                ..LocalizeFile::default()
            }),
            truth: None,
        };
        let text = tag_scene_to_toml(&file);
        assert!(text.contains("[[localize.reflector]]"), "{text}");
        let s = parse_tag_scene(&text, Path::new("x.toml")).unwrap();
        assert_eq!(s.reflectors[0].patches, [16, 8]);
        assert_eq!(s.reflectors[0].name, "side wall");
    }

    #[test]
    fn parses_points_and_grid_and_round_trips() {
        let text = "[wall]\npoints = \"wall_points.npy\"\nnormal = [0, 0, 2]\n\n[truth]\ntags = [{ position_m = [0.1, 0.0, 0.3], intensity = 1.0 }]\n";
        let s = parse_tag_scene(text, Path::new("scene.toml")).unwrap();
        assert_eq!(s.geometry, WallGeometry::Points("wall_points.npy".into()));
        assert_eq!(s.normal, [0.0, 0.0, 1.0]);
        assert_eq!(s.truth.unwrap().tags.len(), 1);
        let file = TagSceneFile {
            wall: WallFile {
                origin_m: Some([-0.3, -0.3, 0.0]),
                u_step_m: Some([0.02, 0.0, 0.0]),
                v_step_m: Some([0.0, 0.02, 0.0]),
                normal: Some([0.0, 0.0, 1.0]),
                ..WallFile::default()
            },
            localize: Some(LocalizeFile {
                noise: Some("gaussian".into()),
                ..LocalizeFile::default()
            }),
            truth: None,
        };
        let s = parse_tag_scene(&tag_scene_to_toml(&file), Path::new("x.toml")).unwrap();
        assert!(matches!(s.geometry, WallGeometry::Grid { .. }));
        assert_eq!(s.noise, Some(NoiseName::Gaussian));
    }

    #[test]
    fn collects_every_problem_and_names_the_key() {
        let text = "[wall]\norigin_m = [0, 0, 0]\nnormal = [0, 0, 0]\n[localize]\nnoise = \"laplace\"\nsubpixel = 9\nlearned_reflectors = 9\nhidden_volume_min_m = [0, 0, 1]\nhidden_volume_max_m = [1, 1, 0]\n";
        let e = parse_tag_scene(text, Path::new("scene.toml")).unwrap_err();
        for key in [
            "wall.normal",
            "wall.u_step_m",
            "wall.v_step_m",
            "localize.noise",
            "localize.subpixel",
            "localize.learned_reflectors",
            "localize.hidden_volume_max_m",
        ] {
            assert!(e.mentions_key(key), "{key} missing in {e}");
        }
        let e = parse_tag_scene(
            "[wall]\npoints = \"p.npy\"\nnormal = [0,0,1]\ncolour = 3\n",
            Path::new("s.toml"),
        )
        .unwrap_err();
        assert!(e.to_string().contains("colour"), "{e}");
    }
}
