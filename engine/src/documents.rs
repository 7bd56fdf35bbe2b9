//! The event-model (Bluesky) document helpers that acquisitions and scans share: the
//! resources' mimetypes, a run state as a stop document's exit status, data-key and
//! configuration descriptions, and the one way a documents failure is given up (logged, never
//! stopping the run). What an acquisition says is composed in `crate::acquire::documents`, a
//! scan's in [`crate::scan`]; both write through [`allphotons_runstore::documents`].

use allphotons_runstore::documents::{now_s, ExitStatus};
use allphotons_runstore::RunState;
use serde_json::{json, Map, Value};

/// The resource mimetype of a `.npy` file (the scan point images' `.npy` copies, which the
/// documents no longer name: they reference the HDF5 copies, [`HDF5_MIMETYPE`]).
pub const NPY_MIMETYPE: &str = "application/x-npy";

/// The resource mimetype of an HDF5 file: a run's increments files and a scan's point image
/// files (the one value both use, [`allphotons_runstore::increments::MIMETYPE`]).
pub const HDF5_MIMETYPE: &str = allphotons_runstore::increments::MIMETYPE;

/// How a run state reads as a stop document's `exit_status`.
pub fn exit_status(state: RunState) -> ExitStatus {
    match state {
        RunState::Finished => ExitStatus::Success,
        RunState::Aborted => ExitStatus::Abort,
        _ => ExitStatus::Fail,
    }
}

/// A scalar data key.
pub(crate) fn scalar(source: &str, dtype: &str, units: Option<&str>) -> Value {
    json!({"source": source, "dtype": dtype, "shape": [], "units": units})
}

/// A descriptor's `configuration` entry for `source`: each top-level field of `values` with
/// its data key (objects and nulls as their JSON text, since event-model has no object dtype).
pub(crate) fn configuration(source: &str, values: &Value) -> Value {
    let now = now_s();
    let (mut data, mut keys, mut stamps) = (Map::new(), Map::new(), Map::new());
    for (k, v) in values.as_object().into_iter().flatten() {
        let (dtype, v) = match v {
            Value::Bool(_) => ("boolean", v.clone()),
            Value::Number(n) if n.is_f64() => ("number", v.clone()),
            Value::Number(_) => ("integer", v.clone()),
            Value::String(_) => ("string", v.clone()),
            other => ("string", Value::from(other.to_string())),
        };
        keys.insert(
            k.clone(),
            json!({"source": source, "dtype": dtype, "shape": []}),
        );
        data.insert(k.clone(), v);
        stamps.insert(k.clone(), now.into());
    }
    json!({"data": data, "data_keys": keys, "timestamps": stamps})
}

/// Logs a documents failure once and gives the writer up.
pub(crate) fn give_up(what: &str, error: &dyn std::fmt::Display) {
    tracing::warn!(
        message = "Documents not written; the data are unaffected.",
        what,
        error = %error
    );
}
