//! `scan.toml`: a stage scan plan (docs/design.md 1: scan automation walks a tag over a grid).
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
//! # until = "tag-mm:1"       # adaptive dwell: count each point in steps of dwell_s until
//! # max_dwell_s = 10         # every tag's 1-sigma is <= 1 mm on every axis, for at most 10 s
//! ```
//!
//! Grid points are visited row by row (x fastest), in the order a resumed scan relies on.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::rig::LaserLimits;
use crate::{limits, ConfigError, ConfigErrorKind, ConfigErrors};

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
    /// Adaptive dwell: count each point until every tag's 1-sigma is at most P mm on every
    /// axis (`"tag-mm:P"`), in steps of `dwell_s`, for at most `max_dwell_s`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub until: Option<String>,
    /// Longest counting time per point and repeat of an adaptive scan, seconds (default 20 x
    /// `dwell_s`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_dwell_s: Option<f64>,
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
    /// Adaptive dwell, when the plan asks for it (`until = "tag-mm:P"`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub adaptive: Option<AdaptiveDwell>,
}

/// A scan whose points each count until their tags are located well enough.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AdaptiveDwell {
    /// The largest 1-sigma (any tag, any axis) that ends a point's counting, mm.
    pub tag_mm: f64,
    /// The longest a point counts, seconds; it ends there whatever the precision.
    pub max_dwell_s: f64,
}

impl AdaptiveDwell {
    /// Parses `until = "tag-mm:P"` (P in mm, positive); the error says what is expected.
    pub fn parse_until(text: &str) -> Result<f64, String> {
        let expected = "expected tag-mm:P with P the largest 1-sigma in mm, e.g. tag-mm:1";
        let Some((name, value)) = text.split_once(':') else {
            return Err(format!("{text:?}: {expected}"));
        };
        if name != "tag-mm" {
            return Err(format!(
                "{text:?}: a scan stops its points on tag precision only; {expected}"
            ));
        }
        let mm: f64 = value
            .trim()
            .trim_end_matches("mm")
            .trim()
            .parse()
            .map_err(|_| format!("{text:?}: {value:?} is not a number; {expected}"))?;
        if !(mm.is_finite() && mm > 0.0) {
            return Err(format!(
                "{text:?}: the precision must be a positive number of mm, got {mm}"
            ));
        }
        Ok(mm)
    }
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
    /// `source` names where it came from in messages. Counts (per axis, their product, the
    /// explicit list, repeats, points x repeats) are checked before any point is built, so no
    /// plan allocates more than [`limits::MAX_SCAN_POINTS`] points.
    pub fn validate(file: ScanFile, source: &Path) -> Result<ScanPlan, ConfigErrors> {
        let mut errors = Vec::new();
        let err = |key: &str, kind, msg: String| ConfigError::new(source, key, kind, msg);
        let max = limits::MAX_SCAN_POINTS;
        // How many points the plan names, when that is known and allowed.
        let count = match (&file.points_mm, file.x_mm, file.z_mm) {
            (Some(p), None, None) if p.is_empty() => {
                errors.push(err(
                    "scan.points_mm",
                    ConfigErrorKind::InvalidValue,
                    "lists no point".into(),
                ));
                None
            }
            (Some(p), None, None) if p.len() > max => {
                errors.push(err(
                    "scan.points_mm",
                    ConfigErrorKind::InvalidValue,
                    format!("lists {} points; a scan visits at most {max}", p.len()),
                ));
                None
            }
            (Some(p), None, None) => Some(p.len()),
            (None, Some(x), Some(z)) => {
                let axis_max = limits::MAX_SCAN_AXIS_POINTS;
                let mut ok = true;
                for (key, (a, b, n)) in [("scan.x_mm", x), ("scan.z_mm", z)] {
                    if !a.is_finite() || !b.is_finite() || n == 0 || n > axis_max {
                        ok = false;
                        errors.push(err(
                            key,
                            ConfigErrorKind::InvalidValue,
                            format!("[first, last, count] needs finite ends and 1 to {axis_max} points, got [{a}, {b}, {n}]"),
                        ));
                    }
                }
                match x.2.checked_mul(z.2).filter(|&n| n <= max) {
                    Some(n) if ok => Some(n),
                    Some(_) => None,
                    None => {
                        let product = x
                            .2
                            .checked_mul(z.2)
                            .map_or_else(|| "more than usize::MAX".to_owned(), |n| n.to_string());
                        errors.push(err(
                            "scan.x_mm",
                            ConfigErrorKind::InvalidValue,
                            format!(
                                "the grid x_mm x z_mm has {} x {} = {product} points; a scan visits at most {max}",
                                x.2, z.2
                            ),
                        ));
                        None
                    }
                }
            }
            (None, None, None) => {
                errors.push(err(
                    "scan.x_mm",
                    ConfigErrorKind::MissingKey,
                    "give a grid (`x_mm` and `z_mm` as [first, last, count]) or `points_mm`".into(),
                ));
                None
            }
            (Some(_), _, _) => {
                errors.push(err(
                    "scan.points_mm",
                    ConfigErrorKind::Conflict,
                    "give either `points_mm` or the grid `x_mm`/`z_mm`, not both".into(),
                ));
                None
            }
            (None, _, _) => {
                errors.push(err(
                    "scan.z_mm",
                    ConfigErrorKind::MissingKey,
                    "a grid needs both `x_mm` and `z_mm`".into(),
                ));
                None
            }
        };
        let mut plan = ScanPlan {
            points_mm: Vec::new(),
            dwell_s: file.dwell_s.unwrap_or(0.5),
            settle_s: file.settle_s.unwrap_or(0.05),
            exposure_ms: file.exposure_ms.unwrap_or(10.0),
            repeats: file.repeats.unwrap_or(1),
            wavelength_nm: file.wavelength_nm.unwrap_or(628.0),
            power_percent: file.power_percent.unwrap_or(40.0),
            max_tags: file.max_tags.unwrap_or(1),
            adaptive: None,
        };
        match (&file.until, file.max_dwell_s) {
            (Some(text), max) => match AdaptiveDwell::parse_until(text) {
                Ok(tag_mm) => {
                    plan.adaptive = Some(AdaptiveDwell {
                        tag_mm,
                        max_dwell_s: max.unwrap_or(20.0 * plan.dwell_s),
                    })
                }
                Err(e) => errors.push(err("scan.until", ConfigErrorKind::InvalidValue, e)),
            },
            (None, Some(_)) => errors.push(err(
                "scan.max_dwell_s",
                ConfigErrorKind::Conflict,
                "only an adaptive scan (until = \"tag-mm:P\") has a longest dwell; dwell_s is \
                 every point's counting time"
                    .into(),
            )),
            (None, None) => {}
        }
        plan.check_settings(count, source, &mut errors);
        if !errors.is_empty() {
            return Err(ConfigErrors(errors));
        }
        // Only now, with the count known to be bounded, are the points built.
        plan.points_mm = match (file.points_mm, file.x_mm, file.z_mm) {
            (Some(p), _, _) => p,
            (None, Some(x), Some(z)) => Self::grid(x, z),
            _ => Vec::new(),
        };
        if let Some(i) = plan
            .points_mm
            .iter()
            .position(|p| p.iter().any(|v| !v.is_finite()))
        {
            errors.push(err(
                &format!("scan.points_mm[{i}]"),
                ConfigErrorKind::InvalidValue,
                "must be finite".into(),
            ));
            return Err(ConfigErrors(errors));
        }
        Ok(plan)
    }

    /// Checks an already built plan (one read back from a scan folder's `scan.json`) with the
    /// rules of [`ScanPlan::validate`]; `source` names where it came from.
    pub fn check(&self, source: &Path) -> Result<(), ConfigErrors> {
        let mut errors = Vec::new();
        let n = self.points_mm.len();
        let count = if n == 0 || n > limits::MAX_SCAN_POINTS {
            errors.push(ConfigError::new(
                source,
                "scan.points_mm",
                ConfigErrorKind::InvalidValue,
                format!(
                    "lists {n} points; a scan visits 1 to {}",
                    limits::MAX_SCAN_POINTS
                ),
            ));
            None
        } else {
            Some(n)
        };
        if let Some(i) = self
            .points_mm
            .iter()
            .position(|p| p.iter().any(|v| !v.is_finite()))
        {
            errors.push(ConfigError::new(
                source,
                format!("scan.points_mm[{i}]"),
                ConfigErrorKind::InvalidValue,
                "must be finite",
            ));
        }
        self.check_settings(count, source, &mut errors);
        if errors.is_empty() {
            Ok(())
        } else {
            Err(ConfigErrors(errors))
        }
    }

    /// Checks the plan's power and wavelength against a rig's laser limits (`[laser]` of
    /// rig.toml), which are narrower than the physical bounds [`ScanPlan::validate`] applies.
    pub fn check_laser(&self, laser: &LaserLimits, source: &Path) -> Result<(), ConfigErrors> {
        let mut errors = Vec::new();
        let max = laser.max_power_percent;
        let p = self.power_percent;
        if !(p.is_finite() && p > 0.0 && p <= max) {
            errors.push(ConfigError::new(
                source,
                "scan.power_percent",
                ConfigErrorKind::InvalidValue,
                format!("must be in (0, {max}] % (the rig's [laser] max_power_percent), got {p}"),
            ));
        }
        let [lo, hi] = laser.wavelength_nm;
        let w = self.wavelength_nm;
        if !(w.is_finite() && w >= lo && w <= hi) {
            errors.push(ConfigError::new(
                source,
                "scan.wavelength_nm",
                ConfigErrorKind::InvalidValue,
                format!("must be in [{lo}, {hi}] nm (the rig's [laser] wavelength_nm), got {w}"),
            ));
        }
        if errors.is_empty() {
            Ok(())
        } else {
            Err(ConfigErrors(errors))
        }
    }

    /// Everything but the points themselves; `count` is the number of points when it is known
    /// and allowed (the products are checked only then).
    fn check_settings(&self, count: Option<usize>, source: &Path, errors: &mut Vec<ConfigError>) {
        let err = |key: &str, msg: String| {
            ConfigError::new(source, key, ConfigErrorKind::InvalidValue, msg)
        };
        let mut within = |key: &str, v: f64, lo: f64, lo_open: bool, hi: f64, unit: &str| {
            let above = if lo_open { v > lo } else { v >= lo };
            let ok = v.is_finite() && above && v <= hi;
            if !ok {
                let open = if lo_open { '(' } else { '[' };
                errors.push(err(
                    key,
                    format!("must be in {open}{lo}, {hi}] {unit}, got {v}"),
                ));
            }
            ok
        };
        let dwell_ok = within(
            "scan.dwell_s",
            self.dwell_s,
            limits::MIN_SCAN_DWELL_S,
            false,
            limits::MAX_SCAN_DWELL_S,
            "s",
        );
        let settle_ok = within(
            "scan.settle_s",
            self.settle_s,
            0.0,
            false,
            limits::MAX_SCAN_SETTLE_S,
            "s",
        );
        within(
            "scan.exposure_ms",
            self.exposure_ms,
            limits::MIN_EXPOSURE_US / 1e3,
            false,
            limits::MAX_EXPOSURE_US / 1e3,
            "ms",
        );
        within(
            "scan.wavelength_nm",
            self.wavelength_nm,
            limits::MIN_WAVELENGTH_NM,
            false,
            limits::MAX_WAVELENGTH_NM,
            "nm",
        );
        within(
            "scan.power_percent",
            self.power_percent,
            0.0,
            true,
            100.0,
            "%",
        );
        let r = self.repeats;
        let repeats_ok = (1..=limits::MAX_SCAN_REPEATS).contains(&r);
        if !repeats_ok {
            errors.push(err(
                "scan.repeats",
                format!("must be 1 to {}, got {r}", limits::MAX_SCAN_REPEATS),
            ));
        }
        let t = self.max_tags;
        if !(1..=limits::MAX_SCAN_TAGS).contains(&t) {
            errors.push(err(
                "scan.max_tags",
                format!("must be 1 to {}, got {t}", limits::MAX_SCAN_TAGS),
            ));
        }
        let Some(n) = count.filter(|_| repeats_ok) else {
            return;
        };
        // Both factors are bounded here (10 000 x 1 000), so the product cannot overflow.
        let acquisitions = n * r;
        if acquisitions > limits::MAX_SCAN_ACQUISITIONS {
            errors.push(err(
                "scan.repeats",
                format!(
                    "{n} points x {r} repeats = {acquisitions} acquisitions; a scan runs at most {}",
                    limits::MAX_SCAN_ACQUISITIONS
                ),
            ));
            return;
        }
        let mut dwell_ok = dwell_ok;
        if let Some(a) = self.adaptive {
            // The step is dwell_s: the longest dwell must hold at least one step.
            let ok = a.max_dwell_s.is_finite()
                && a.max_dwell_s >= self.dwell_s
                && a.max_dwell_s <= limits::MAX_SCAN_DWELL_S;
            if !ok {
                errors.push(err(
                    "scan.max_dwell_s",
                    format!(
                        "must be in [dwell_s = {}, {}] s, got {}",
                        self.dwell_s,
                        limits::MAX_SCAN_DWELL_S,
                        a.max_dwell_s
                    ),
                ));
            }
            dwell_ok &= ok;
        }
        // The longest a point can count: the adaptive limit, else the dwell.
        let longest = self.adaptive.map_or(self.dwell_s, |a| a.max_dwell_s);
        if dwell_ok && settle_ok {
            let total_s = acquisitions as f64 * (longest + self.settle_s);
            if !(total_s.is_finite() && total_s <= limits::MAX_SCAN_S) {
                errors.push(err(
                    "scan.dwell_s",
                    format!(
                        "{n} points x {r} repeats x ({} s dwell + {} s settle) = {:.1} days; a scan may take at most {} days",
                        longest,
                        self.settle_s,
                        total_s / 86_400.0,
                        limits::MAX_SCAN_S / 86_400.0
                    ),
                ));
            }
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

#[cfg(test)]
mod bounds {
    //! The attacker's review (issue 13): every count, time and optical setting of a plan is
    //! bounded, and counts are refused before anything is built.

    use super::*;
    use crate::limits;

    fn refused(text: &str) -> String {
        parse_scan_plan(text, Path::new("scan.toml"))
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn a_huge_grid_is_refused_before_it_is_built() {
        // 1e10 points: building the grid first took the daemon to 24 GB.
        let e = refused("[scan]\nx_mm = [10, 20, 100000]\nz_mm = [10, 20, 100000]\n");
        assert!(e.contains("scan.x_mm") && e.contains("scan.z_mm"), "{e}");
        // Each axis is within its own bound, the product is not.
        let e = refused("[scan]\nx_mm = [10, 20, 1000]\nz_mm = [10, 20, 1000]\n");
        assert!(
            e.contains("scan.x_mm") && e.contains("1000000 points"),
            "{e}"
        );
        assert!(e.contains(&limits::MAX_SCAN_POINTS.to_string()), "{e}");
        // A product beyond usize is refused, not wrapped.
        let file = ScanFile {
            x_mm: Some((0.0, 1.0, usize::MAX)),
            z_mm: Some((0.0, 1.0, usize::MAX)),
            ..ScanFile::default()
        };
        let e = ScanPlan::validate(file, Path::new("cli")).unwrap_err();
        assert!(e.mentions_key("scan.x_mm"), "{e}");
        // The largest grid allowed is accepted.
        let p = parse_scan_plan(
            "[scan]\nx_mm = [0, 10, 100]\nz_mm = [0, 10, 100]\ndwell_s = 0.01\nsettle_s = 0\n",
            Path::new("s.toml"),
        )
        .unwrap();
        assert_eq!(p.points_mm.len(), limits::MAX_SCAN_POINTS);
    }

    #[test]
    fn a_long_point_list_and_too_many_acquisitions_are_refused() {
        let n = limits::MAX_SCAN_POINTS + 1;
        let file = ScanFile {
            points_mm: Some(vec![[1.0, 1.0]; n]),
            ..ScanFile::default()
        };
        let e = ScanPlan::validate(file, Path::new("scan.toml")).unwrap_err();
        assert!(e.mentions_key("scan.points_mm"), "{e}");
        assert!(e.to_string().contains(&n.to_string()), "{e}");
        // 1000 points x 1000 repeats = 1e6 acquisitions > MAX_SCAN_ACQUISITIONS.
        let e = refused("[scan]\nx_mm = [0, 10, 100]\nz_mm = [0, 10, 10]\nrepeats = 1000\ndwell_s = 0.001\nsettle_s = 0\n");
        assert!(
            e.contains("scan.repeats") && e.contains("acquisitions"),
            "{e}"
        );
        let e = refused("[scan]\npoints_mm = [[1, 1]]\nrepeats = 1001\n");
        assert!(e.contains("scan.repeats"), "{e}");
    }

    #[test]
    fn times_exposure_and_total_duration_are_bounded() {
        for (line, key) in [
            ("dwell_s = 1e300", "scan.dwell_s"),
            ("dwell_s = nan", "scan.dwell_s"),
            ("settle_s = -1", "scan.settle_s"),
            ("settle_s = inf", "scan.settle_s"),
            ("exposure_ms = 1e300", "scan.exposure_ms"),
            ("exposure_ms = 0.0001", "scan.exposure_ms"),
            ("exposure_ms = 0", "scan.exposure_ms"),
        ] {
            let e = refused(&format!("[scan]\npoints_mm = [[1, 1]]\n{line}\n"));
            assert!(e.contains(key), "{line}: {e}");
        }
        // 10 000 points x 100 repeats x 1 hour: each bound holds, the total does not.
        let e = refused(
            "[scan]\nx_mm = [0, 10, 100]\nz_mm = [0, 10, 100]\nrepeats = 10\ndwell_s = 3600\n",
        );
        assert!(e.contains("scan.dwell_s") && e.contains("days"), "{e}");
        // The exposure bounds are the camera's, in ms.
        let ok = |ms: f64| {
            parse_scan_plan(
                &format!("[scan]\npoints_mm = [[1, 1]]\nexposure_ms = {ms}\n"),
                Path::new("s.toml"),
            )
        };
        assert!(ok(limits::MIN_EXPOSURE_US / 1e3).is_ok());
        assert!(ok(limits::MAX_EXPOSURE_US / 1e3).is_ok());
        assert!(ok(limits::MAX_EXPOSURE_US / 1e3 * 1.01).is_err());
    }

    #[test]
    fn wavelength_and_power_must_be_plausible() {
        for (line, key) in [
            ("wavelength_nm = 100", "scan.wavelength_nm"),
            ("wavelength_nm = 1e9", "scan.wavelength_nm"),
            ("wavelength_nm = nan", "scan.wavelength_nm"),
            ("power_percent = 0", "scan.power_percent"),
            ("power_percent = -5", "scan.power_percent"),
            ("power_percent = 100.5", "scan.power_percent"),
        ] {
            let e = refused(&format!("[scan]\npoints_mm = [[1, 1]]\n{line}\n"));
            assert!(e.contains(key), "{line}: {e}");
        }
        let p = parse_scan_plan(
            "[scan]\npoints_mm = [[1, 1]]\npower_percent = 100\nwavelength_nm = 2400\n",
            Path::new("s.toml"),
        )
        .unwrap();
        // Against a rig's laser limits.
        let rig = crate::rig::LaserLimits {
            max_power_percent: 60.0,
            wavelength_nm: [500.0, 800.0],
            repetition_rate_hz: None,
        };
        let e = p.check_laser(&rig, Path::new("s.toml")).unwrap_err();
        assert!(e.mentions_key("scan.power_percent"), "{e}");
        assert!(e.mentions_key("scan.wavelength_nm"), "{e}");
        assert!(e.to_string().contains("[500, 800]"), "{e}");
    }

    #[test]
    fn a_plan_read_back_is_checked_like_a_new_one() {
        let mut p = parse_scan_plan("[scan]\npoints_mm = [[1, 1]]\n", Path::new("s.toml")).unwrap();
        assert!(p.check(Path::new("scan.json")).is_ok());
        p.exposure_ms = 1e300;
        let e = p.check(Path::new("scan.json")).unwrap_err();
        assert!(e.mentions_key("scan.exposure_ms"), "{e}");
        assert!(e.to_string().contains("scan.json"), "{e}");
    }
}
