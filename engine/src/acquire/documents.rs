//! What an acquisition says in its Bluesky event-model documents (`documents.jsonl` in the run
//! folder, written through [`allphotons_runstore::documents`], with the helpers of
//! [`crate::documents`] that scans share; scans compose theirs in [`crate::scan`]).
//!
//! An acquisition is one Bluesky run:
//! - `start`: the run id, rig, scene (the run's `scene.toml` text), command and parameters,
//!   the devices, the software version;
//! - stream `primary`, one event per histogram increment appended to the run log: the
//!   increment's frames and photons, the run's totals so far, dropped frames and the seconds
//!   since emission went on; the increment itself (`histogram`, rows x columns x bins, the
//!   (y, x, t) layout of `histogram.npy`) is external: it is row `n % R` of the HDF5 file
//!   `increments-NNNN.h5` number `n / R` in the run folder (`R` =
//!   [`allphotons_runstore::increments::rows_per_file`] of the shape, so no file holds more
//!   than 2^24 counts). Each file gets one `stream_resource` (mimetype `application/x-hdf5`,
//!   `parameters.dataset` `/increments/counts`) before its first increment's datum, and each
//!   event one `stream_datum` with its row. The run store closes each file as the run goes,
//!   once the log holds its last increment (the open one at the end, and `runs recover`
//!   writes what a crash left open from the records that survived): its HDF5 writer encodes a
//!   whole file at once, and the crash-safe copy of each increment is its log record;
//! - stream `live`, one event per new live estimate (mu_s', mu_a with their 1-sigma where
//!   known, misfit, the photons the estimate used), when the live reconstruction runs;
//! - `stop`: `success` (finished), `abort` (aborted) or `fail` (failed, interrupted), the
//!   reason, the events per stream.
//!
//! A documents file that cannot be written never stops the acquisition: the run log is the
//! data; the failure is logged once and no further documents are written.

use std::path::Path;
use std::time::{Duration, Instant};

use allphotons_runstore::documents::{now_s, DocumentSink, DocumentWriter};
use allphotons_runstore::record::HistogramIncrement;
use allphotons_runstore::{RunSpec, RunState};
use serde_json::{json, Map, Value};

use super::live::Snapshot;
use allphotons_runstore::increments;

use crate::documents::{configuration, exit_status, give_up, scalar};

/// The documents of one acquisition (or of a run imported from a file, which has no live
/// stream).
#[derive(Debug)]
pub struct AcquisitionDocuments {
    writer: Option<DocumentWriter>,
    /// The stream resource of the current increments file.
    resource: String,
    /// Increments per file.
    per_file: u64,
    /// (rows, columns, bins).
    shape: [usize; 3],
    /// Histogram records described so far (the index of the next one in the log).
    histograms: u64,
    frames: u64,
    photons: u64,
    dropped: u64,
    emission_on: Option<Instant>,
    live_updates: Option<usize>,
}

impl AcquisitionDocuments {
    /// Writes `start` and the descriptors into the run folder `dir`; `command` is the start's
    /// `command` (`acquire`, or `import ptu` for a run imported from a file) and names its
    /// `plan_name` (`acquisition` for `acquire`, else the command).
    #[allow(clippy::too_many_arguments)]
    pub fn open(
        dir: &Path,
        run_id: &str,
        command: &str,
        spec: &RunSpec,
        shape: [usize; 3],
        live: bool,
        sink: Option<DocumentSink>,
        sync_every: Duration,
    ) -> Option<Self> {
        let opened = (|| {
            let mut meta = Map::new();
            meta.insert("run_id".into(), run_id.into());
            let plan = if command == "acquire" {
                "acquisition"
            } else {
                command
            };
            meta.insert("plan_name".into(), plan.into());
            meta.insert("command".into(), command.into());
            meta.insert(
                "rig".into(),
                spec.config.get("rig").cloned().unwrap_or(Value::Null),
            );
            meta.insert(
                "scene".into(),
                spec.scene_toml.clone().map_or(Value::Null, Value::from),
            );
            meta.insert("parameters".into(), spec.parameters.clone());
            meta.insert("devices".into(), json!(spec.devices));
            meta.insert(
                "versions".into(),
                json!({"allphotons": env!("CARGO_PKG_VERSION")}),
            );
            let mut w = DocumentWriter::start(dir, meta, sink, sync_every)?;
            let mut keys = Map::new();
            keys.insert(
                "histogram".into(),
                json!({
                    "source": "camera",
                    "dtype": "array",
                    "dtype_numpy": "<u4",
                    "shape": shape,
                    "dims": ["y", "x", "t"],
                    "external": "STREAM:",
                }),
            );
            for (k, what) in [
                ("frames", "camera"),
                ("first_frame", "camera"),
                ("photons", "camera"),
                ("total_frames", "engine"),
                ("total_photons", "engine"),
                ("dropped_frames", "engine"),
            ] {
                keys.insert(k.into(), scalar(what, "integer", None));
            }
            keys.insert("elapsed_s".into(), scalar("engine", "number", Some("s")));
            let config = json!({"engine": configuration("engine", &spec.parameters)});
            let objects = json!({
                "camera": ["histogram", "frames", "first_frame", "photons"],
                "engine": ["total_frames", "total_photons", "dropped_frames", "elapsed_s"],
            });
            w.descriptor("primary", Value::Object(keys), config, objects)?;
            if live {
                let mut keys = Map::new();
                keys.insert("photons".into(), scalar("live", "integer", None));
                for k in ["mu_s_prime_per_mm", "mu_a_per_mm"] {
                    keys.insert(k.into(), scalar("live", "number", Some("1/mm")));
                }
                for k in ["mu_s_prime_sigma_per_mm", "mu_a_sigma_per_mm"] {
                    // null until the estimate has an interval.
                    keys.insert(k.into(), scalar("live", "number", Some("1/mm")));
                }
                keys.insert("misfit".into(), scalar("live", "number", None));
                let objects = json!({"live": keys.keys().cloned().collect::<Vec<_>>()});
                w.descriptor("live", Value::Object(keys), json!({}), objects)?;
            }
            Ok::<_, allphotons_runstore::RunStoreError>(w)
        })();
        match opened {
            Ok(w) => Some(Self {
                writer: Some(w),
                resource: String::new(),
                per_file: increments::rows_per_file(shape.iter().product::<usize>() as u64),
                shape,
                histograms: 0,
                frames: 0,
                photons: 0,
                dropped: 0,
                emission_on: None,
                live_updates: None,
            }),
            Err(e) => {
                give_up("the start of the run", &e);
                None
            }
        }
    }

    /// Emission went on: `elapsed_s` counts from now.
    pub fn emission_on(&mut self) {
        self.emission_on.get_or_insert_with(Instant::now);
    }

    /// Frames the camera lost.
    pub fn gap(&mut self, missing: u64) {
        self.dropped += missing;
    }

    /// One histogram increment appended to the log: its event and its datum.
    pub fn increment(&mut self, inc: &HistogramIncrement) {
        let photons = inc.photons();
        self.frames += inc.frames;
        self.photons += photons;
        let index = self.histograms;
        self.histograms += 1;
        let Some(w) = self.writer.as_mut() else {
            return;
        };
        let mut data = Map::new();
        data.insert("frames".into(), inc.frames.into());
        data.insert("first_frame".into(), inc.first_frame.into());
        data.insert("photons".into(), photons.into());
        data.insert("total_frames".into(), self.frames.into());
        data.insert("total_photons".into(), self.photons.into());
        data.insert("dropped_frames".into(), self.dropped.into());
        let elapsed = self.emission_on.map_or(0.0, |t| t.elapsed().as_secs_f64());
        data.insert("elapsed_s".into(), elapsed.into());
        // The file's resource before its first row, then the datum, then the event it
        // completes, as bluesky emits them.
        let (file, row) = (index / self.per_file, index % self.per_file);
        let [ny, nx, nt] = self.shape;
        let resource = if row == 0 {
            w.stream_resource(
                "histogram",
                increments::MIMETYPE,
                &increments::file_name(file),
                json!({
                    "dataset": allphotons_files::increments::COUNTS_DATASET,
                    "chunk_shape": [1, ny, nx, nt],
                    "dims": ["increment", "y", "x", "t"],
                    "dtype_numpy": "<u4",
                    "first_increment": index,
                    "swmr": false,
                    "written": "when the run ends (runs recover writes it for a run whose \
                                writer was killed)",
                }),
            )
            .map(|uid| self.resource = uid)
        } else {
            Ok(())
        };
        let seq = w.next_seq_num("primary").unwrap_or(1);
        let written = resource
            .and_then(|()| {
                w.stream_datum(&self.resource, "primary", (row, row + 1), (seq, seq + 1))
            })
            .and_then(|_| w.event("primary", now_s(), data, &[]));
        if let Err(e) = written {
            give_up("an increment's event", &e);
            self.writer = None;
        }
    }

    /// A live estimate: an event of stream `live` when it is a new one.
    pub(crate) fn live(&mut self, s: &Snapshot) {
        if self.live_updates == Some(s.updates) {
            return;
        }
        let Some(w) = self.writer.as_mut() else {
            return;
        };
        if w.descriptor_uid("live").is_none() {
            return;
        }
        self.live_updates = Some(s.updates);
        let finite = |v: f64| if v.is_finite() { json!(v) } else { Value::Null };
        let mut data = Map::new();
        data.insert("photons".into(), s.photons.into());
        data.insert("mu_s_prime_per_mm".into(), finite(s.mu_s_prime_per_mm));
        data.insert("mu_a_per_mm".into(), finite(s.mu_a_per_mm));
        data.insert(
            "mu_s_prime_sigma_per_mm".into(),
            s.mu_s_prime_sigma_per_mm.map_or(Value::Null, finite),
        );
        data.insert(
            "mu_a_sigma_per_mm".into(),
            s.mu_a_sigma_per_mm.map_or(Value::Null, finite),
        );
        data.insert("misfit".into(), finite(s.misfit));
        if let Err(e) = w.event("live", now_s(), data, &[]) {
            give_up("a live estimate's event", &e);
            self.writer = None;
        }
    }

    /// The stop document.
    pub fn stop(mut self, state: RunState, reason: Option<&str>) {
        if let Some(w) = self.writer.take() {
            if let Err(e) = w.stop(exit_status(state), reason) {
                give_up("the stop of the run", &e);
            }
        }
    }
}
