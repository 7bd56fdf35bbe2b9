//! The serde types of `scene.toml`: the file-format boundary, never used outside this crate.
//!
//! Every field is optional here and every value is wrapped in [`Field`], so deserialisation
//! fails only on unknown keys; missing keys, wrong types and bad values are all found by
//! validation, which reports every one of them.

use serde::de::DeserializeOwned;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// A value as written in the file: either of the expected type or kept raw for the message.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Field<T> {
    /// The value has the expected type.
    Value(T),
    /// The value has another type; kept so validation can say what was found.
    WrongType(toml::Value),
}

impl<'de, T: DeserializeOwned> Deserialize<'de> for Field<T> {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        let raw = toml::Value::deserialize(deserializer)?;
        Ok(match T::deserialize(raw.clone()) {
            Ok(value) => Field::Value(value),
            Err(_) => Field::WrongType(raw),
        })
    }
}

impl<T: Serialize> Serialize for Field<T> {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        match self {
            Field::Value(value) => value.serialize(serializer),
            Field::WrongType(raw) => raw.serialize(serializer),
        }
    }
}

/// The whole file. Section names are listed in [`SECTIONS`] for error collection.
#[derive(Debug, Clone, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct SceneFile {
    pub sensor: Option<SensorFile>,
    pub medium: Option<MediumFile>,
    pub illumination: Option<IlluminationFile>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub truth: Option<TruthFile>,
}

/// The sections of [`SceneFile`], in file order.
pub(crate) const SECTIONS: [&str; 4] = ["sensor", "medium", "illumination", "truth"];

/// `[sensor]`.
#[derive(Debug, Clone, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct SensorFile {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pixel_pitch_mm: Option<Field<f64>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bin_width_ps: Option<Field<f64>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub t0_ps: Option<Field<f64>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub irf_fwhm_ps: Option<Field<f64>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub irf: Option<Field<String>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub replay_effective_photons: Option<Field<f64>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub replay_variance_coefficients: Option<Field<[f64; 2]>>,
}

/// `[medium]`.
#[derive(Debug, Clone, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct MediumFile {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub n: Option<Field<f64>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub n_outside: Option<Field<f64>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub d1_mm: Option<Field<f64>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub d2_mm: Option<Field<f64>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mask_outside_fov: Option<Field<String>>,
}

/// `[illumination]`: flat, because which keys belong depends on `kind`; validation checks that.
#[derive(Debug, Clone, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct IlluminationFile {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub kind: Option<Field<String>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sigma_mm: Option<Field<f64>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub center_mm: Option<Field<[f64; 2]>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub file: Option<Field<String>>,
}

/// `[truth]`.
#[derive(Debug, Clone, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct TruthFile {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mu_a_per_mm: Option<Field<f64>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mu_s_prime_per_mm: Option<Field<f64>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mask: Option<Field<String>>,
}
