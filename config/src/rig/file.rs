//! The serde types of `rig.toml`: the file-format boundary, never used outside this crate.
//!
//! As for `scene.toml`, every field is optional and wrapped in `Field`, so deserialisation fails
//! only on unknown keys; validation reports missing keys, wrong types and bad values.

use std::collections::BTreeMap;

use serde::Deserialize;

use crate::scene::file::Field;

/// The top-level sections, in file order.
pub(crate) const SECTIONS: [&str; 6] = ["devices", "stage", "laser", "storage", "api", "recon"];

/// The whole file.
#[derive(Debug, Clone, Default)]
pub(crate) struct RigFile {
    pub devices: Option<DevicesFile>,
    pub stage: Option<StageFile>,
    pub laser: Option<LaserFile>,
    pub storage: Option<StorageFile>,
    pub api: Option<ApiFile>,
    pub recon: Option<ReconFile>,
}

/// `[devices.*]` by role; `None` where the section had errors already reported.
#[derive(Debug, Clone, Default)]
pub(crate) struct DevicesFile(pub BTreeMap<&'static str, Option<DeviceFile>>);

/// `[devices.<role>]`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct DeviceFile {
    pub driver: Option<Field<String>>,
    pub port: Option<Field<String>>,
    pub usb: Option<Field<String>>,
    pub bus: Option<Field<String>>,
    pub library: Option<Field<String>>,
    pub id: Option<Field<String>>,
    pub serial: Option<Field<String>>,
    pub lines_nm: Option<Field<Vec<f64>>>,
    pub path: Option<Field<String>>,
    pub channels: Option<Field<Vec<i64>>>,
    pub bin_ps: Option<Field<f64>>,
    pub zero_code: Option<Field<i64>>,
    pub speed: Option<Field<f64>>,
    pub sync_channel: Option<Field<i64>>,
}

/// `[stage]`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct StageFile {
    pub units: Option<Field<String>>,
    pub x_limits: Option<Field<[f64; 2]>>,
    pub z_limits: Option<Field<[f64; 2]>>,
}

/// `[laser]`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct LaserFile {
    pub max_power_percent: Option<Field<f64>>,
    pub wavelength_nm: Option<Field<[f64; 2]>>,
    pub repetition_rate_hz: Option<Field<f64>>,
}

/// `[storage]`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct StorageFile {
    pub folder: Option<Field<String>>,
    pub flush_interval_ms: Option<Field<i64>>,
    pub writer_capacity: Option<Field<i64>>,
}

/// `[api]`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct ApiFile {
    pub listen: Option<Field<String>>,
    pub token: Option<Field<String>>,
    pub allowed_hosts: Option<Field<Vec<String>>>,
}

/// `[recon]`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct ReconFile {
    pub kernel: Option<Field<String>>,
    pub model: Option<Field<String>>,
    pub refresh_hz: Option<Field<f64>>,
}
