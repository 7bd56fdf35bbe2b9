//! Bluesky event-model documents beside a run's data: `documents.jsonl`, one document per
//! line as the two-element JSON array `[name, doc]`, the form bluesky's own JSON-lines
//! serializer (suitcase-jsonl) writes and reads.
//!
//! A [`DocumentWriter`] writes one run: `start` first, then `descriptor`s, `event`s,
//! `stream_resource`s and `stream_datum`s in the order the caller emits them, and `stop` last
//! with `exit_status` `success`, `abort` or `fail` and `num_events` per stream. Each document
//! is one `write(2)` of one whole line (a killed process never leaves half a line), fsynced
//! after `start` and `stop` and otherwise at most `sync_every` apart, in the spirit of the run
//! log. A writer dropped without [`DocumentWriter::stop`] writes a `fail` stop itself;
//! [`close_interrupted`] (called by `recover`) appends one for a killed writer.
//!
//! Uids are random (v4) UUIDs. Times are seconds since the Unix epoch, as event-model wants.
//! Every document written is also handed to the writer's [`DocumentSink`], if it has one (the
//! service's live `/api/documents` stream).
//!
//! The store knows nothing of what the documents say: the engine composes them.

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use serde_json::{json, Map, Value};

use super::manifest;
use super::RunStoreError;

/// The documents' file name inside a run or scan folder.
pub const DOCUMENTS_FILE: &str = "documents.jsonl";

/// A random (v4) UUID as a string, the uid of one document.
pub fn new_uid() -> String {
    uuid::Uuid::new_v4().to_string()
}

/// Seconds since the Unix epoch, now.
pub fn now_s() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// One document: its event-model name (`start`, `descriptor`, `event`, `stream_resource`,
/// `stream_datum`, `stop`) and its body.
#[derive(Debug, Clone, PartialEq)]
pub struct Document {
    /// The document's name.
    pub name: &'static str,
    /// The document.
    pub doc: Value,
}

impl Document {
    /// The `[name, doc]` line, without its newline.
    pub fn to_line(&self) -> String {
        Value::Array(vec![Value::from(self.name), self.doc.clone()]).to_string()
    }
}

/// Receives every document a writer wrote, in order, after it is on its way to disk. It must
/// not block (it is called on the device thread).
#[derive(Clone)]
pub struct DocumentSink(Arc<dyn Fn(&Document) + Send + Sync>);

impl DocumentSink {
    /// A sink calling `f`.
    pub fn new(f: impl Fn(&Document) + Send + Sync + 'static) -> Self {
        Self(Arc::new(f))
    }

    fn send(&self, d: &Document) {
        (self.0)(d);
    }
}

impl std::fmt::Debug for DocumentSink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("DocumentSink")
    }
}

/// How a run ended, as the stop document's `exit_status`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExitStatus {
    /// Ended as planned.
    Success,
    /// Stopped on request.
    Abort,
    /// Stopped by a fault (or the writer went away).
    Fail,
}

impl ExitStatus {
    /// The event-model name.
    pub fn as_str(self) -> &'static str {
        match self {
            ExitStatus::Success => "success",
            ExitStatus::Abort => "abort",
            ExitStatus::Fail => "fail",
        }
    }
}

/// The writer of one run's documents; see the module docs.
#[derive(Debug)]
pub struct DocumentWriter {
    file: Option<File>,
    path: PathBuf,
    start_uid: String,
    /// Stream name -> (descriptor uid, events so far).
    streams: BTreeMap<String, (String, u64)>,
    sink: Option<DocumentSink>,
    sync_every: Duration,
    last_sync: Instant,
}

impl DocumentWriter {
    /// Opens (appending) `dir/documents.jsonl` and writes the start document: `metadata` plus
    /// `uid` and `time`. Top-level metadata keys must not hold `.` or `/` (the schema's rule).
    pub fn start(
        dir: &Path,
        metadata: Map<String, Value>,
        sink: Option<DocumentSink>,
        sync_every: Duration,
    ) -> Result<Self, RunStoreError> {
        let path = dir.join(DOCUMENTS_FILE);
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(|e| RunStoreError::write(manifest::store_of(dir), &path, e))?;
        let mut w = Self {
            file: Some(file),
            path,
            start_uid: new_uid(),
            streams: BTreeMap::new(),
            sink,
            sync_every,
            last_sync: Instant::now(),
        };
        let mut doc = metadata;
        doc.insert("uid".into(), w.start_uid.clone().into());
        doc.insert("time".into(), now_s().into());
        w.write("start", Value::Object(doc), true)?;
        Ok(w)
    }

    /// The start document's uid.
    pub fn start_uid(&self) -> &str {
        &self.start_uid
    }

    /// The descriptor uid of `stream`, if it has one.
    pub fn descriptor_uid(&self, stream: &str) -> Option<&str> {
        self.streams.get(stream).map(|(uid, _)| uid.as_str())
    }

    /// The `seq_num` the next event of `stream` will get (a stream datum names it before the
    /// event, as bluesky emits them).
    pub fn next_seq_num(&self, stream: &str) -> Option<u64> {
        self.streams.get(stream).map(|(_, n)| n + 1)
    }

    /// Writes the descriptor of `stream` (`name`) with its `data_keys` (each with `source`,
    /// `dtype`, `shape`, and `external: "STREAM:"` for data in a stream resource) and
    /// `configuration` / `object_keys` (may be empty objects); returns its uid.
    pub fn descriptor(
        &mut self,
        stream: &str,
        data_keys: Value,
        configuration: Value,
        object_keys: Value,
    ) -> Result<String, RunStoreError> {
        let uid = new_uid();
        let doc = json!({
            "uid": uid,
            "run_start": self.start_uid,
            "time": now_s(),
            "name": stream,
            "data_keys": data_keys,
            "configuration": configuration,
            "object_keys": object_keys,
            "hints": {},
        });
        self.write("descriptor", doc, false)?;
        self.streams.insert(stream.to_owned(), (uid.clone(), 0));
        Ok(uid)
    }

    /// Writes a stream resource for `data_key`: the file at `uri` (relative to the folder
    /// holding `documents.jsonl`), its `mimetype` and the reader's `parameters`; returns its uid.
    pub fn stream_resource(
        &mut self,
        data_key: &str,
        mimetype: &str,
        uri: &str,
        parameters: Value,
    ) -> Result<String, RunStoreError> {
        let uid = new_uid();
        let doc = json!({
            "uid": uid,
            "run_start": self.start_uid,
            "data_key": data_key,
            "mimetype": mimetype,
            "uri": uri,
            "parameters": parameters,
        });
        self.write("stream_resource", doc, false)?;
        Ok(uid)
    }

    /// Writes one event of `stream` (its descriptor first) with `data`, all timestamped `time`
    /// (`filled` false for the keys in `external`); returns its `seq_num` (from 1).
    pub fn event(
        &mut self,
        stream: &str,
        time: f64,
        data: Map<String, Value>,
        external: &[&str],
    ) -> Result<u64, RunStoreError> {
        let Some((descriptor, count)) = self.streams.get(stream).cloned() else {
            return Err(self.misuse(format!(
                "an event of stream {stream:?} before its descriptor"
            )));
        };
        let seq_num = count + 1;
        let timestamps: Map<String, Value> =
            data.keys().map(|k| (k.clone(), time.into())).collect();
        let filled: Map<String, Value> = external
            .iter()
            .map(|k| ((*k).to_owned(), false.into()))
            .collect();
        let doc = json!({
            "uid": new_uid(),
            "descriptor": descriptor,
            "seq_num": seq_num,
            "time": time,
            "data": data,
            "timestamps": timestamps,
            "filled": filled,
        });
        self.write("event", doc, false)?;
        if let Some(s) = self.streams.get_mut(stream) {
            s.1 = seq_num;
        }
        Ok(seq_num)
    }

    /// Writes a stream datum: rows `indices` (start, stop: stop exclusive) of the resource
    /// `resource` hold the external data of the events `seq_nums` (start, stop) of `stream`.
    pub fn stream_datum(
        &mut self,
        resource: &str,
        stream: &str,
        indices: (u64, u64),
        seq_nums: (u64, u64),
    ) -> Result<String, RunStoreError> {
        let Some(descriptor) = self.descriptor_uid(stream).map(str::to_owned) else {
            return Err(self.misuse(format!(
                "a datum of stream {stream:?} before its descriptor"
            )));
        };
        let uid = format!("{resource}/{}", new_uid());
        let doc = json!({
            "uid": uid,
            "stream_resource": resource,
            "descriptor": descriptor,
            "indices": {"start": indices.0, "stop": indices.1},
            "seq_nums": {"start": seq_nums.0, "stop": seq_nums.1},
        });
        self.write("stream_datum", doc, false)?;
        Ok(uid)
    }

    /// Writes the stop document (`num_events` per stream) and fsyncs.
    pub fn stop(mut self, exit: ExitStatus, reason: Option<&str>) -> Result<(), RunStoreError> {
        self.write_stop(exit, reason)
    }

    fn write_stop(&mut self, exit: ExitStatus, reason: Option<&str>) -> Result<(), RunStoreError> {
        let num_events: Map<String, Value> = self
            .streams
            .iter()
            .map(|(name, (_, n))| (name.clone(), (*n).into()))
            .collect();
        let doc = json!({
            "uid": new_uid(),
            "run_start": self.start_uid,
            "time": now_s(),
            "exit_status": exit.as_str(),
            "reason": reason.unwrap_or(""),
            "num_events": num_events,
        });
        let written = self.write("stop", doc, true);
        self.file = None;
        written
    }

    fn misuse(&self, what: String) -> RunStoreError {
        let dir = self.path.parent().unwrap_or(&self.path);
        RunStoreError::DocumentOrder {
            file: super::error::in_store(manifest::store_of(dir), &self.path),
            what,
        }
    }

    fn write(&mut self, name: &'static str, doc: Value, sync: bool) -> Result<(), RunStoreError> {
        let Some(file) = self.file.as_mut() else {
            return Err(self.misuse(format!("a {name} document after the stop")));
        };
        let d = Document { name, doc };
        let mut line = d.to_line();
        line.push('\n');
        let dir = self.path.parent().unwrap_or(&self.path);
        let fail = |e| RunStoreError::write(manifest::store_of(dir), &self.path, e);
        file.write_all(line.as_bytes()).map_err(fail)?;
        if sync || self.last_sync.elapsed() >= self.sync_every {
            file.sync_data().map_err(fail)?;
            self.last_sync = Instant::now();
        }
        if let Some(sink) = &self.sink {
            sink.send(&d);
        }
        Ok(())
    }
}

impl Drop for DocumentWriter {
    fn drop(&mut self) {
        if self.file.is_some() {
            let _ = self.write_stop(
                ExitStatus::Fail,
                Some("the run ended without closing its documents"),
            );
        }
    }
}

/// Reads the documents of `dir/documents.jsonl` (at most `limit` bytes): every whole line
/// that parses as `[name, doc]`; other lines (a torn last line) are left out.
pub fn read(dir: &Path, limit: u64) -> Result<Vec<(String, Value)>, RunStoreError> {
    let path = dir.join(DOCUMENTS_FILE);
    let file =
        File::open(&path).map_err(|e| RunStoreError::read(manifest::store_of(dir), &path, e))?;
    let mut out = Vec::new();
    for line in BufReader::new(file.take(limit)).lines() {
        let line = line.map_err(|e| RunStoreError::read(manifest::store_of(dir), &path, e))?;
        if let Ok(d) = serde_json::from_str::<(String, Value)>(&line) {
            out.push(d);
        }
    }
    Ok(out)
}

/// After a killed writer: when `dir/documents.jsonl` has a start without a stop after it,
/// appends the stop (`fail`, `reason`, the events counted per stream). Returns whether it
/// wrote one. A torn last line is ended with a newline first, so it stays one bad line.
pub fn close_interrupted(dir: &Path, reason: &str) -> Result<bool, RunStoreError> {
    let path = dir.join(DOCUMENTS_FILE);
    if !path.is_file() {
        return Ok(false);
    }
    let read_error = |e| RunStoreError::read(manifest::store_of(dir), &path, e);
    let file = File::open(&path).map_err(read_error)?;
    // One pass, line by line: the last start, and after it its streams and events.
    let mut start_uid: Option<String> = None;
    let mut stopped = false;
    let mut names: BTreeMap<String, String> = BTreeMap::new();
    let mut counts: BTreeMap<String, u64> = BTreeMap::new();
    let mut torn = false;
    let mut reader = BufReader::new(file);
    let mut line = String::new();
    loop {
        line.clear();
        if reader.read_line(&mut line).map_err(read_error)? == 0 {
            break;
        }
        torn = !line.ends_with('\n');
        let Ok((name, doc)) = serde_json::from_str::<(String, Value)>(&line) else {
            continue;
        };
        match name.as_str() {
            "start" => {
                start_uid = doc["uid"].as_str().map(str::to_owned);
                stopped = false;
                names.clear();
                counts.clear();
            }
            "stop" => stopped = true,
            "descriptor" => {
                let stream = doc["name"].as_str().unwrap_or("primary").to_owned();
                let uid = doc["uid"].as_str().unwrap_or_default().to_owned();
                names.insert(uid, stream.clone());
                counts.entry(stream).or_insert(0);
            }
            "event" => {
                if let Some(s) = doc["descriptor"].as_str().and_then(|d| names.get(d)) {
                    *counts.entry(s.clone()).or_insert(0) += 1;
                }
            }
            _ => {}
        }
    }
    let Some(start_uid) = start_uid.filter(|_| !stopped) else {
        return Ok(false);
    };
    let stop = Document {
        name: "stop",
        doc: json!({
            "uid": new_uid(),
            "run_start": start_uid,
            "time": now_s(),
            "exit_status": ExitStatus::Fail.as_str(),
            "reason": reason,
            "num_events": counts,
        }),
    };
    let fail = |e| RunStoreError::write(manifest::store_of(dir), &path, e);
    let mut file = OpenOptions::new().append(true).open(&path).map_err(fail)?;
    let line = format!("{}{}\n", if torn { "\n" } else { "" }, stop.to_line());
    file.write_all(line.as_bytes())
        .and_then(|()| file.sync_data())
        .map_err(fail)?;
    Ok(true)
}
