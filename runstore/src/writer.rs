//! The run writer: a dedicated thread that appends framed records to `records.log`, behind a
//! bounded channel, flushing (write + fsync) at a bounded interval and on finish.
//!
//! Durability promise: a record accepted by [`RunWriter::append`] is on disk (fsynced) no later
//! than `flush_interval` after it was accepted (plus the time of the write itself), or when
//! [`RunWriter::finish`] returns. [`RunWriter::durable_records`] tells how many are durable.
//!
//! Backpressure policy: lossless. When the channel is full the writer does not keep up, and
//! `append` returns [`RunStoreError::WriterBehind`]; the run is then marked failed at finish.
//! The caller must stop the acquisition; nothing is ever dropped silently.
//!
//! Increments files: each whole block of histogram increments is flushed to the log and then
//! handed to [`Segments`], which writes its `increments-NNNN.h5` while the run goes on
//! ([`crate::increments`]); `finish` writes the last, open block.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{self, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::increments::Segments;
use super::manifest::{self, Counters, Manifest, RunState};
use super::record::{Record, StateChange};
use super::{unix_ms, RunStoreError};

/// Flush early once this many encoded bytes are buffered.
const MAX_BUFFER: usize = 8 << 20;

/// The writer side of one run; see the module docs.
#[derive(Debug)]
pub struct RunWriter {
    dir: PathBuf,
    manifest: Manifest,
    capacity: usize,
    tx: Option<SyncSender<Record>>,
    thread: Option<JoinHandle<Result<Counters, RunStoreError>>>,
    durable: Arc<AtomicU64>,
    failure: Option<String>,
    /// Counts per increments file ([`crate::increments::INCREMENT_FILE_CELLS`]; smaller in
    /// tests).
    file_cells: u64,
    /// `writer.lock`, locked while this writer lives (see `lock.rs`).
    _lock: File,
}

impl RunWriter {
    /// Starts the writer thread on a fresh run folder whose manifest is already written.
    pub(super) fn start(
        dir: PathBuf,
        manifest: Manifest,
        lock: File,
        log: File,
        flush_interval: Duration,
        capacity: usize,
        gate: Option<mpsc::Receiver<()>>,
        file_cells: u64,
    ) -> Self {
        let (tx, rx) = mpsc::sync_channel::<Record>(capacity);
        let durable = Arc::new(AtomicU64::new(0));
        let thread_durable = Arc::clone(&durable);
        let log_path = dir.join(super::LOG_FILE);
        let run_id = manifest.run_id.clone();
        let segments = Segments::new(&dir, &run_id, file_cells);
        let thread = std::thread::Builder::new()
            .name(format!("run-writer {}", manifest.run_id))
            .spawn(move || {
                // Tests hold the thread here to fill the channel deterministically.
                if let Some(gate) = gate {
                    let _ = gate.recv();
                }
                write_loop(
                    log,
                    &log_path,
                    &run_id,
                    rx,
                    flush_interval,
                    &thread_durable,
                    segments,
                )
            })
            .expect("the OS can start a thread");
        Self {
            dir,
            manifest,
            capacity,
            tx: Some(tx),
            thread: Some(thread),
            durable,
            failure: None,
            file_cells,
            _lock: lock,
        }
    }

    /// The run id.
    pub fn run_id(&self) -> &str {
        &self.manifest.run_id
    }

    /// The run folder.
    #[cfg(test)]
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Records written and fsynced so far.
    pub fn durable_records(&self) -> u64 {
        self.durable.load(Ordering::Acquire)
    }

    /// Queues a record for the log without blocking.
    ///
    /// Fails with [`RunStoreError::WriterBehind`] when the queue is full and with
    /// [`RunStoreError::WriterFailed`] when the writer thread stopped (disk error); after
    /// either, the run is failed and every later append fails too.
    pub fn append(&mut self, record: Record) -> Result<(), RunStoreError> {
        let run_id = self.admit(&record)?;
        let tx = self.tx.as_ref().expect("the sender lives until finish");
        match tx.try_send(record) {
            Ok(()) => Ok(()),
            Err(TrySendError::Full(_)) => {
                let error = RunStoreError::WriterBehind {
                    run_id,
                    capacity: self.capacity,
                };
                self.failure = Some(error.to_string());
                Err(error)
            }
            Err(TrySendError::Disconnected(_)) => {
                let reason = match self.join() {
                    Err(e) => e.to_string(),
                    Ok(_) => "the writer thread ended early".to_owned(),
                };
                self.failure = Some(reason.clone());
                Err(RunStoreError::WriterFailed { run_id, reason })
            }
        }
    }

    /// Queues a record for the log, waiting while the queue is full (a producer that may
    /// wait for the disk, such as a file import; a camera uses [`Self::append`]).
    pub fn append_waiting(&mut self, record: Record) -> Result<(), RunStoreError> {
        let run_id = self.admit(&record)?;
        let tx = self.tx.as_ref().expect("the sender lives until finish");
        if tx.send(record).is_err() {
            let reason = match self.join() {
                Err(e) => e.to_string(),
                Ok(_) => "the writer thread ended early".to_owned(),
            };
            self.failure = Some(reason.clone());
            return Err(RunStoreError::WriterFailed { run_id, reason });
        }
        Ok(())
    }

    /// The run's id if `record` may be queued: the writer has not failed and the record is
    /// well formed (the same checks for both ways of queueing).
    fn admit(&self, record: &Record) -> Result<String, RunStoreError> {
        let run_id = self.manifest.run_id.clone();
        if let Some(reason) = &self.failure {
            return Err(RunStoreError::WriterFailed {
                run_id,
                reason: reason.clone(),
            });
        }
        record.check().map_err(|error| RunStoreError::Record {
            run_id: run_id.clone(),
            error,
        })?;
        Ok(run_id)
    }

    fn join(&mut self) -> Result<Counters, RunStoreError> {
        self.tx = None;
        match self.thread.take() {
            Some(thread) => thread.join().unwrap_or_else(|_| {
                Err(RunStoreError::WriterFailed {
                    run_id: self.manifest.run_id.clone(),
                    reason: "the writer thread panicked".to_owned(),
                })
            }),
            None => Err(RunStoreError::WriterFailed {
                run_id: self.manifest.run_id.clone(),
                reason: self.failure.clone().unwrap_or_default(),
            }),
        }
    }

    /// Notes in the final manifest what the laser reported after emission was switched off.
    pub fn set_laser_emitting_after(&mut self, emitting: Option<bool>) {
        self.manifest.laser_emitting_after = emitting;
    }

    /// Records what ended the acquisition (`time_limit`, `photon_target`, `precision`).
    pub fn set_stopped_by(&mut self, by: Option<String>) {
        self.manifest.stopped_by = by;
    }

    /// Ends the run: appends the final state change, flushes, writes the increments' HDF5
    /// files the run did not close as it went ([`crate::increments`]: the open block) and the
    /// manifest.
    ///
    /// `state` is the state asked for (finished, aborted or failed); a run whose writer fell
    /// behind or failed ends as failed regardless, with the reason in the manifest.
    pub fn finish(
        mut self,
        state: RunState,
        reason: Option<String>,
    ) -> Result<Manifest, RunStoreError> {
        let (state, reason) = match self.failure.clone() {
            Some(why) => (RunState::Failed, Some(why)),
            None => (state, reason),
        };
        let now = unix_ms();
        if let Some(tx) = &self.tx {
            // Blocking send: finishing may wait for the disk.
            let _ = tx.send(Record::State(StateChange {
                state,
                unix_ms: now,
                reason: reason.clone(),
            }));
        }
        let counters = self.join();
        let mut manifest = self.manifest.clone();
        manifest.stopped_unix_ms = Some(now);
        match counters {
            Ok(counters) => {
                manifest.state = state;
                manifest.reason = reason;
                manifest.counters = counters;
                // The log is complete: the increments' HDF5 files the documents reference.
                if let Err(e) = crate::increments::write_files_with(
                    &self.dir,
                    &manifest.run_id,
                    self.file_cells,
                ) {
                    manifest.state = RunState::Failed;
                    manifest.reason = Some(format!(
                        "the increments' HDF5 files were not written (the log holds the \
                         data): {e}"
                    ));
                }
            }
            Err(error) => {
                manifest.state = RunState::Failed;
                manifest.reason = Some(error.to_string());
                // What reached the log still gets its increments files (the documents name
                // them); a log that cannot be read leaves none, as the reason says why.
                let _ = crate::increments::write_files_with(
                    &self.dir,
                    &manifest.run_id,
                    self.file_cells,
                );
                manifest::write(&self.dir, &manifest)?;
                return Err(error);
            }
        }
        manifest::write(&self.dir, &manifest)?;
        Ok(manifest)
    }
}

impl Drop for RunWriter {
    fn drop(&mut self) {
        // Not finished: let the thread flush what it holds; the manifest stays `running`, and
        // `recover` rebuilds it from the log.
        if self.thread.is_some() {
            let _ = self.join();
        }
    }
}

fn write_loop(
    mut log: File,
    path: &Path,
    run_id: &str,
    rx: mpsc::Receiver<Record>,
    flush_interval: Duration,
    durable: &AtomicU64,
    mut segments: Segments,
) -> Result<Counters, RunStoreError> {
    let mut counters = Counters::default();
    let mut buffer = Vec::new();
    let mut pending = 0u64;
    let mut deadline: Option<Instant> = None;
    let mut flush = |buffer: &mut Vec<u8>, pending: &mut u64| -> Result<(), RunStoreError> {
        if buffer.is_empty() {
            return Ok(());
        }
        log.write_all(buffer)
            .and_then(|()| log.sync_data())
            .map_err(|e| {
                let dir = path.parent().unwrap_or(path);
                RunStoreError::write(manifest::store_of(dir), path, e)
            })?;
        buffer.clear();
        durable.fetch_add(*pending, Ordering::Release);
        *pending = 0;
        Ok(())
    };
    loop {
        if deadline.is_some_and(|d| Instant::now() >= d) || buffer.len() >= MAX_BUFFER {
            flush(&mut buffer, &mut pending)?;
            deadline = None;
        }
        let received = match deadline {
            None => rx.recv().map_err(|_| RecvTimeoutError::Disconnected),
            Some(d) => rx.recv_timeout(d.saturating_duration_since(Instant::now())),
        };
        match received {
            Ok(record) => {
                record
                    .encode_into(&mut buffer)
                    .map_err(|e| RunStoreError::WriterFailed {
                        run_id: run_id.to_owned(),
                        reason: e.to_string(),
                    })?;
                counters.add(&record);
                pending += 1;
                deadline.get_or_insert_with(|| Instant::now() + flush_interval);
                // A whole block of increments: its file once the log holds every row of it.
                if let Record::Histogram(h) = &record {
                    if segments.push(h) {
                        flush(&mut buffer, &mut pending)?;
                        deadline = None;
                        segments.close();
                    }
                }
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => {
                flush(&mut buffer, &mut pending)?;
                segments.join();
                return Ok(counters);
            }
        }
    }
}
