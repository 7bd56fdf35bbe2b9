//! Typed TOML configuration for allphotons, with validation.
//!
//! Each file format has two layers: serde types that mirror the file exactly (unknown keys are
//! errors) and validated domain types that the rest of the workspace uses. Parsing takes the
//! file's text and its path (for messages); reading the file is the caller's job, so this crate
//! does no I/O.
//!
//! Validation collects every problem in a file rather than stopping at the first, so an
//! operator can fix them all in one pass.

#![warn(missing_docs)]

mod error;
pub mod limits;
pub mod registry;
pub mod rig;
pub mod scan;
pub mod scene;
pub mod tags;

pub use error::{ConfigError, ConfigErrorKind, ConfigErrors, ConfigWarning};
pub use registry::{DriverInfo, DriverKind, DriverName};
pub use rig::{parse_rig, RigConfig};
pub use scan::{parse_scan_plan, ScanPlan};
pub use scene::{
    parse_scatter_scene, parse_scatter_scene_with_timing, Illumination, Irf, MaskOutsideFov,
    Medium, ScatterScene, Sensor, Truth,
};
pub use tags::{
    parse_tag_scene, FloorFile, NoiseName, PerAxis, ReflectorFile, ReflectorSpec, TagScene,
    TagSceneFile, WallGeometry,
};
