//! Errors of the acquisition engine.

use allphotons_drivers::Error as DeviceError;

use allphotons_config::ConfigErrors;
use allphotons_runstore::RunStoreError;

use crate::scatter_setup::SceneError;

/// What can stop an acquisition from starting or make it fail.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum AcquireError {
    /// The request is out of range or inconsistent; nothing was touched.
    #[error("bad acquisition request: {what} = {value} ({expected})")]
    BadRequest {
        /// The [`super::Request`] field (`power_percent`, `wavelength_nm`, `duration`,
        /// `exposure`, `photon_target`) or `window` for the rig's time window.
        field: &'static str,
        /// The parameter, with its unit.
        what: &'static str,
        /// The value asked for.
        value: f64,
        /// What is allowed.
        expected: String,
    },
    /// A device lacks a capability the acquisition needs.
    #[error("the {role} device ({describe}) has no {capability}; check the rig configuration")]
    Missing {
        /// The role (source, camera).
        role: &'static str,
        /// The device's description.
        describe: String,
        /// What it lacks.
        capability: &'static str,
    },
    /// The pre-flight check found the interlock not OK; emission was never switched on.
    #[error(
        "pre-flight: laser interlock is {state}; close the door/key switch and reset the interlock"
    )]
    Interlock {
        /// The interlock state as read.
        state: String,
    },
    /// A device call failed.
    #[error("{device}: {action}: {error}")]
    Device {
        /// Which device.
        device: &'static str,
        /// What the engine was doing.
        action: &'static str,
        /// The driver's error.
        error: DeviceError,
    },
    /// The run store refused or failed.
    #[error(transparent)]
    RunStore(#[from] RunStoreError),
    /// The simulated rig could not be built.
    #[error("simulated rig: {0}")]
    Sim(String),
    /// The simulated rig's built-in scene does not validate (each problem names the key).
    #[error("{0}")]
    Scene(ConfigErrors),
    /// The live reconstruction's numerical scene could not be built.
    #[error("{0}")]
    LiveScene(#[from] SceneError),
}

impl AcquireError {
    /// A device error while doing `action`.
    pub fn device(device: &'static str, action: &'static str, error: DeviceError) -> Self {
        Self::Device {
            device,
            action,
            error,
        }
    }

    /// Whether the fault is a lost device link.
    pub fn is_disconnect(&self) -> bool {
        matches!(self, Self::Device { error, .. } if error.is_disconnect())
    }

    /// The device (`laser`, `camera`, ...) whose link was lost, when that is the fault.
    pub fn lost_device(&self) -> Option<&'static str> {
        match self {
            Self::Device { device, error, .. } if error.is_disconnect() => Some(device),
            _ => None,
        }
    }
}
