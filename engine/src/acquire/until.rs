//! Stop on precision: an acquisition ends when the live estimate is good enough
//! (`acquire --until mu-s-prime:2%`, `"until": "mu-s-prime:2%"` in `POST /api/acquisitions`),
//! or at its time limit, whichever comes first; the manifest's `stopped_by` says which.
//!
//! The precision is the live estimate's 1-sigma counting-noise interval relative to its value
//! (`allphotons_recon::scatter::medium_sigmas`, the same interval the offline `result.json`
//! gives). It shrinks as 1/sqrt(photons), so the stop comes near the photon count the offline
//! study predicts from a longer run. It is a statistical precision: a model that misses
//! physics biases the value by more than the interval says (README, "where it fails").
//!
//! A snapshot counts only after [`MIN_UPDATES`] streaming steps, so the first steps' still
//! moving estimate (whose interval is computed at a wrong value) cannot stop the run.

use std::fmt;
use std::str::FromStr;

use serde::Serialize;

use super::live::Snapshot;

/// Streaming steps a snapshot must have had before its interval can end a run.
pub const MIN_UPDATES: usize = 3;

/// The quantity whose precision is asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Quantity {
    /// The reduced scattering coefficient.
    MuSPrime,
    /// The absorption coefficient.
    MuA,
}

impl Quantity {
    /// The name `--until` gives it.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::MuSPrime => "mu-s-prime",
            Self::MuA => "mu-a",
        }
    }

    /// This quantity's value and 1-sigma in a snapshot.
    pub fn of(self, s: &Snapshot) -> Reading {
        let (value_per_mm, sigma_per_mm) = match self {
            Self::MuSPrime => (s.mu_s_prime_per_mm, s.mu_s_prime_sigma_per_mm),
            Self::MuA => (s.mu_a_per_mm, s.mu_a_sigma_per_mm),
        };
        Reading {
            value_per_mm,
            sigma_per_mm,
        }
    }
}

/// A quantity as a snapshot estimates it ([`Quantity::of`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reading {
    /// The estimate, 1/mm.
    pub value_per_mm: f64,
    /// Its 1-sigma, 1/mm (`None`: not available).
    pub sigma_per_mm: Option<f64>,
}

/// A target precision: the 1-sigma interval of `quantity` at most `relative` of its value.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Precision {
    /// What is measured.
    pub quantity: Quantity,
    /// The largest sigma / value that ends the run, in (0, 1).
    pub relative: f64,
}

impl Precision {
    /// The relative precision of `s` if it counts ([`MIN_UPDATES`], a finite interval).
    pub fn relative_of(&self, s: &Snapshot) -> Option<f64> {
        let Reading {
            value_per_mm: value,
            sigma_per_mm: sigma,
        } = self.quantity.of(s);
        let sigma = sigma?;
        let r = sigma / value.abs();
        (s.updates >= MIN_UPDATES && r.is_finite() && sigma > 0.0).then_some(r)
    }

    /// Whether `s` meets the target.
    pub fn reached(&self, s: &Snapshot) -> bool {
        self.relative_of(s).is_some_and(|r| r <= self.relative)
    }
}

impl fmt::Display for Precision {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}:{}%", self.quantity.as_str(), 100.0 * self.relative)
    }
}

impl FromStr for Precision {
    type Err = String;

    /// `QUANTITY:P%` with QUANTITY `mu-s-prime` or `mu-a` and P in (0, 100).
    fn from_str(text: &str) -> Result<Self, String> {
        let expected = "expected QUANTITY:P% with QUANTITY mu-s-prime or mu-a, e.g. mu-s-prime:2%";
        let (name, value) = text
            .split_once(':')
            .ok_or_else(|| format!("{text:?}: {expected}"))?;
        let quantity = match name {
            "mu-s-prime" => Quantity::MuSPrime,
            "mu-a" => Quantity::MuA,
            "tag-mm" => {
                return Err(format!(
                    "{text:?}: a tag precision is for scans (tags are localized per scan point: \
                     `scan --adaptive --until tag-mm:P`), not for a timed acquisition, which \
                     reconstructs a slab; {expected}"
                ))
            }
            _ => return Err(format!("{text:?}: unknown quantity {name:?}; {expected}")),
        };
        let percent = value
            .strip_suffix('%')
            .ok_or_else(|| format!("{text:?}: the precision is a percentage; {expected}"))?
            .trim()
            .parse::<f64>()
            .map_err(|_| format!("{text:?}: {value:?} is not a number; {expected}"))?;
        if !(percent > 0.0 && percent < 100.0) {
            return Err(format!(
                "{text:?}: the precision must be in (0, 100) %, got {percent}"
            ));
        }
        Ok(Precision {
            quantity,
            relative: percent / 100.0,
        })
    }
}

/// What ended a finished acquisition.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum StoppedBy {
    /// Its duration ran out.
    TimeLimit,
    /// Its photon target was reached.
    PhotonTarget,
    /// Its `until` precision was reached.
    Precision,
    /// The camera's recorded data ended (a replayed file's last record).
    EndOfData,
    /// Photon mode kept as many detections as a run may hold (`Setup::max_detections`).
    DetectionCap,
}

impl StoppedBy {
    /// The manifest's word for it.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::TimeLimit => "time_limit",
            Self::PhotonTarget => "photon_target",
            Self::Precision => "precision",
            Self::EndOfData => "end_of_data",
            Self::DetectionCap => "detection_cap",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn precisions_parse_print_and_refuse_by_name() {
        let p: Precision = "mu-s-prime:2%".parse().unwrap();
        assert_eq!(
            p,
            Precision {
                quantity: Quantity::MuSPrime,
                relative: 0.02
            }
        );
        assert_eq!(p.to_string(), "mu-s-prime:2%");
        assert_eq!("mu-a:0.5%".parse::<Precision>().unwrap().relative, 0.005);
        for (text, says) in [
            ("mu-s-prime", "expected QUANTITY:P%"),
            ("mu-s-prime:2", "the precision is a percentage"),
            ("mu-s-prime:x%", "\"x%\" is not a number"),
            ("mu-s-prime:0%", "must be in (0, 100) %, got 0"),
            ("mu-s-prime:NaN%", "must be in (0, 100) %, got NaN"),
            ("mu-s-prime:150%", "got 150"),
            ("g:2%", "unknown quantity \"g\""),
            ("tag-mm:1", "a tag precision is for scans"),
        ] {
            let e = text.parse::<Precision>().unwrap_err();
            assert!(e.contains(says), "{text}: {e}");
        }
    }
}
