//! `scan.toml`: a stage scan plan (DESIGN.md 1: scan automation walks a tag over a grid).
//!
//! ```toml
//! [scan]
//! x_mm = [10.0, 40.0, 4]       # axis 0: first, last, number of points (a grid with z_mm)
//! z_mm = [10.0, 40.0, 4]       # axis 1
//! # points_mm = [[10.0, 10.0], [20.0, 10.0]]   # or an explicit list instead of the grid
//! dwell_s = 0.5                # photon counting per point and repeat, emission on
//! settle_s = 0.05              # wait after move-complete before counting
//! exposure_ms = 10             # camera frame period
//! repeats = 1                  # acquisitions (and localizations) per point
//! wavelength_nm = 628
//! power_percent = 40
//! max_tags = 1
//! ```
//!
//! Grid points are visited row by row (x fastest), in the order a resumed scan relies on.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::{ConfigError, ConfigErrorKind, ConfigErrors};

/// `[scan]` as written.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScanFile {
    /// Axis-0 grid: first, last, count.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub x_mm: Option<(f64, f64, usize)>,
    /// Axis-1 grid: first, last, count.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub z_mm: Option<(f64, f64, usize)>,
    /// Explicit points instead of a grid.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub points_mm: Option<Vec<[f64; 2]>>,
    /// Counting time per point and repeat, seconds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dwell_s: Option<f64>,
    /// Settling time after move-complete, seconds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub settle_s: Option<f64>,
    /// Camera frame period, milliseconds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub exposure_ms: Option<f64>,
    /// Acquisitions per point.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub repeats: Option<usize>,
    /// AOTF wavelength, nm.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wavelength_nm: Option<f64>,
    /// Laser power, percent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub power_percent: Option<f64>,
    /// Most tags a localization may report.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_tags: Option<usize>,
}

/// A validated scan plan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScanPlan {
    /// Stage positions (axis 0, axis 1), mm, in visiting order.
    pub points_mm: Vec<[f64; 2]>,
    /// Counting time per point and repeat, seconds.
    pub dwell_s: f64,
    /// Settling time after move-complete, seconds.
    pub settle_s: f64,
    /// Camera frame period, milliseconds.
    pub exposure_ms: f64,
    /// Acquisitions per point.
    pub repeats: usize,
    /// AOTF wavelength, nm.
    pub wavelength_nm: f64,
    /// Laser power, percent.
    pub power_percent: f64,
    /// Most tags a localization may report.
    pub max_tags: usize,
}

impl ScanPlan {
    /// Points of a grid `first..=last` with `count` points per axis, x fastest.
    pub fn grid(x: (f64, f64, usize), z: (f64, f64, usize)) -> Vec<[f64; 2]> {
        let axis = |(a, b, n): (f64, f64, usize)| -> Vec<f64> {
            match n {
                0 => Vec::new(),
                1 => vec![a],
                _ => (0..n)
                    .map(|i| a + (b - a) * i as f64 / (n - 1) as f64)
                    .collect(),
            }
        };
        let (xs, zs) = (axis(x), axis(z));
        zs.iter()
            .flat_map(|&z| xs.iter().map(move |&x| [x, z]))
            .collect()
    }

    /// Checks a plan built in code (e.g. from command-line flags) with the file's rules;
    /// `source` names where it came from in messages.
    pub fn validate(file: ScanFile, source: &Path) -> Result<ScanPlan, ConfigErrors> {
        let mut errors = Vec::new();
        let err = |key: &str, kind, msg: String| ConfigError::new(source, key, kind, msg);
        let points = match (&file.points_mm, file.x_mm, file.z_mm) {
            (Some(p), None, None) => p.clone(),
            (None, Some(x), Some(z)) => {
                for (key, (a, b, n)) in [("scan.x_mm", x), ("scan.z_mm", z)] {
                    if !a.is_finite() || !b.is_finite() || n == 0 || n > 10_000 {
                        errors.push(err(
                            key,
                            ConfigErrorKind::InvalidValue,
                            format!("[first, last, count] needs finite ends and 1 to 10000 points, got [{a}, {b}, {n}]"),
                        ));
                    }
                }
                Self::grid(x, z)
            }
            (None, None, None) => {
                errors.push(err(
                    "scan.x_mm",
                    ConfigErrorKind::MissingKey,
                    "give a grid (`x_mm` and `z_mm` as [first, last, count]) or `points_mm`".into(),
                ));
                Vec::new()
            }
            (Some(_), _, _) => {
                errors.push(err(
                    "scan.points_mm",
                    ConfigErrorKind::Conflict,
                    "give either `points_mm` or the grid `x_mm`/`z_mm`, not both".into(),
                ));
                Vec::new()
            }
            (None, _, _) => {
                errors.push(err(
                    "scan.z_mm",
                    ConfigErrorKind::MissingKey,
                    "a grid needs both `x_mm` and `z_mm`".into(),
                ));
                Vec::new()
            }
        };
        if file.points_mm.as_ref().is_some_and(|p| p.is_empty()) {
            errors.push(err(
                "scan.points_mm",
                ConfigErrorKind::InvalidValue,
                "lists no point".into(),
            ));
        }
        if let Some(i) = points.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
            errors.push(err(
                &format!("scan.points_mm[{i}]"),
                ConfigErrorKind::InvalidValue,
                "must be finite".into(),
            ));
        }
        let mut positive = |key: &str, v: Option<f64>, default: f64, min: f64, max: f64| {
            let v = v.unwrap_or(default);
            if !v.is_finite() || v < min || v > max {
                errors.push(err(
                    key,
                    ConfigErrorKind::InvalidValue,
                    format!("must be between {min} and {max}, got {v}"),
                ));
            }
            v
        };
        let dwell_s = positive("scan.dwell_s", file.dwell_s, 0.5, 1e-3, 3600.0);
        let settle_s = positive("scan.settle_s", file.settle_s, 0.05, 0.0, 60.0);
        let exposure_ms = positive("scan.exposure_ms", file.exposure_ms, 10.0, 0.01, 1000.0);
        let wavelength_nm = positive("scan.wavelength_nm", file.wavelength_nm, 628.0, 1.0, 1e5);
        let power_percent = positive("scan.power_percent", file.power_percent, 40.0, 0.0, 100.0);
        let repeats = file.repeats.unwrap_or(1);
        if !(1..=1000).contains(&repeats) {
            errors.push(err(
                "scan.repeats",
                ConfigErrorKind::InvalidValue,
                format!("must be 1 to 1000, got {repeats}"),
            ));
        }
        let max_tags = file.max_tags.unwrap_or(1);
        if !(1..=10).contains(&max_tags) {
            errors.push(err(
                "scan.max_tags",
                ConfigErrorKind::InvalidValue,
                format!("must be 1 to 10, got {max_tags}"),
            ));
        }
        if errors.is_empty() {
            Ok(ScanPlan {
                points_mm: points,
                dwell_s,
                settle_s,
                exposure_ms,
                repeats,
                wavelength_nm,
                power_percent,
                max_tags,
            })
        } else {
            Err(ConfigErrors(errors))
        }
    }
}

/// Parses and validates `scan.toml`; `source` names the file in messages. Every problem is
/// reported at once.
pub fn parse_scan_plan(text: &str, source: &Path) -> Result<ScanPlan, ConfigErrors> {
    let mut table = crate::scene::parse_table(text, source).map_err(|e| ConfigErrors(vec![e]))?;
    let mut errors = Vec::new();
    let section = table.remove("scan");
    for key in table.keys() {
        errors.push(ConfigError::new(
            source,
            key.as_str(),
            ConfigErrorKind::UnknownKey,
            "unknown section; a scan plan has only [scan]",
        ));
    }
    let Some(toml::Value::Table(section)) = section else {
        errors.push(ConfigError::new(
            source,
            "scan",
            ConfigErrorKind::MissingKey,
            "give a [scan] section",
        ));
        return Err(ConfigErrors(errors));
    };
    let file: Option<ScanFile> =
        crate::scene::deserialize_section(section, "scan", source, &mut errors);
    match (file, errors.is_empty()) {
        (Some(file), true) => ScanPlan::validate(file, source),
        (Some(file), false) => {
            if let Err(ConfigErrors(more)) = ScanPlan::validate(file, source) {
                errors.extend(more);
            }
            Err(ConfigErrors(errors))
        }
        (None, _) => Err(ConfigErrors(errors)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_plan_visits_x_fastest_with_defaults() {
        let text = "[scan]\nx_mm = [10.0, 40.0, 4]\nz_mm = [0.0, 10.0, 2]\ndwell_s = 0.2\n";
        let p = parse_scan_plan(text, Path::new("scan.toml")).unwrap();
        assert_eq!(p.points_mm.len(), 8);
        assert_eq!(p.points_mm[0], [10.0, 0.0]);
        assert_eq!(p.points_mm[1], [20.0, 0.0]);
        assert_eq!(p.points_mm[4], [10.0, 10.0]);
        assert_eq!(p.points_mm[7], [40.0, 10.0]);
        assert_eq!((p.dwell_s, p.repeats, p.max_tags), (0.2, 1, 1));
    }

    #[test]
    fn every_problem_is_named_at_once() {
        let text = "[scan]\npoints_mm = [[1.0, 2.0]]\nx_mm = [0.0, 1.0, 2]\npower_percent = 140\nrepeats = 0\ndwel_s = 1\n[extra]\n";
        let e = parse_scan_plan(text, Path::new("plan.toml"))
            .unwrap_err()
            .to_string();
        for key in [
            "scan.points_mm",
            "scan.power_percent",
            "scan.repeats",
            "scan.dwel_s",
            "extra",
        ] {
            assert!(e.contains(key), "{key} missing in: {e}");
        }
        assert!(e.contains("plan.toml"), "{e}");
        let e = parse_scan_plan("[scan]\nx_mm = [0.0, 1.0, 2]\n", Path::new("p.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("scan.z_mm"), "{e}");
    }
}
