//! The run's histogram increments as HDF5 files beside its log (`increments-NNNN.h5`,
//! [`allphotons_files::increments`]), the files its event-model documents reference.
//!
//! The increments are split into blocks of [`rows_per_file`] consecutive increments, one file
//! per block, so that writing one never holds more than [`INCREMENT_FILE_CELLS`] counts in
//! memory whatever the run's length. The documents know the split in advance (it depends only
//! on the histogram's shape): increment `n` is row `n % rows_per_file` of file
//! `n / rows_per_file`.
//!
//! The files appear as the run goes: the run writer ([`Segments`], on a thread of its own
//! beside the log's) closes each block once its last increment is fsynced in the log, as a
//! file written under a temporary name, fsynced, renamed into place and its folder fsynced
//! (the HDF5 writer encodes a whole file at once: no extendible datasets, no appends, so the
//! block being filled is in memory only). A crash loses at most that open block, and the log
//! still holds it: at the end of a run ([`crate::RunWriter::finish`]) and in
//! [`crate::RunStore::recover`], [`write_files_with`] keeps every closed file whose block the log
//! holds whole and writes only the rest from the log's valid records (the open block, a file
//! a failed write left missing, a stale one); files past the log's blocks are removed. Rows
//! are the log's valid histogram records in order (a closed file keeps its rows as they were
//! appended, which are those records while the log is undamaged).

use std::path::{Path, PathBuf};

use allphotons_files::increments::{write_increments, IncrementBlock, HDF5_SIGNATURE};

use crate::record::{Counts, HistogramIncrement, Record};
use crate::{manifest, RunStoreError, LOG_FILE};

/// The most counts one increments file holds (64 MiB of uint32).
pub const INCREMENT_FILE_CELLS: u64 = 1 << 24;

/// The mimetype of the increments files in `stream_resource` documents.
pub const MIMETYPE: &str = "application/x-hdf5";

/// Increments per file for histograms of `cells` cells (at least one).
pub fn rows_per_file(cells: u64) -> u64 {
    (INCREMENT_FILE_CELLS / cells.max(1)).max(1)
}

/// The file name of block `block`, relative to the run folder.
pub fn file_name(block: u64) -> String {
    format!("increments-{block:04}.h5")
}

/// What [`write_files_with`] wrote.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct IncrementFiles {
    /// The files, in block order.
    pub files: Vec<PathBuf>,
    /// Increments written (the log's valid histogram records).
    pub increments: u64,
    /// Those of `files` that were closed during the run and kept as they were (the rest were
    /// written now, from the log).
    pub kept: Vec<PathBuf>,
}

/// Writes the increments files of the run in `dir` (files of at most `file_cells` counts:
/// [`INCREMENT_FILE_CELLS`], smaller in tests) from its log's valid histogram records: a closed
/// file whose block the log holds whole is kept, every other block written, and any other
/// increments file left from before removed (a recovered run's files follow its recovered
/// records).
pub(crate) fn write_files_with(
    dir: &Path,
    run_id: &str,
    file_cells: u64,
) -> Result<IncrementFiles, RunStoreError> {
    let store = manifest::store_of(dir);
    let log = dir.join(LOG_FILE);
    let file = std::fs::File::open(&log).map_err(|e| RunStoreError::read(store, &log, e))?;
    let mut out = IncrementFiles::default();
    let mut block = IncrementBlock {
        run_id: run_id.to_owned(),
        ..IncrementBlock::default()
    };
    let mut per_file = 0u64;
    let mut problem: Option<RunStoreError> = None;
    let mut index = 0u64;
    // `whole`: the log holds the block's every row (a closed file of it may be kept).
    let flush = |block: &mut IncrementBlock, out: &mut IncrementFiles, whole: bool| {
        if block.is_empty() {
            return Ok(());
        }
        let path = dir.join(file_name(out.files.len() as u64));
        if whole && is_closed(&path) {
            out.kept.push(path.clone());
        } else {
            write_increments(&path, block)?;
        }
        out.increments += block.len() as u64;
        out.files.push(path);
        block.first_increment = out.increments;
        block.counts.clear();
        block.first_frame.clear();
        block.frames.clear();
        block.photons.clear();
        Ok::<_, RunStoreError>(())
    };
    crate::record::scan(std::io::BufReader::new(file), |r| {
        if problem.is_some() {
            return;
        }
        if let Record::Histogram(h) = &r {
            let shape = (h.rows as usize, h.cols as usize, h.bins as usize);
            if block.is_empty() && out.increments == 0 {
                if let Err(e) = h.check() {
                    problem = Some(RunStoreError::Invalid {
                        file: format!("{run_id}/{LOG_FILE}"),
                        what: format!("record {index}: {e}"),
                    });
                    return;
                }
                block.shape = shape;
                per_file = (file_cells / h.cells()).max(1);
            } else if shape != block.shape {
                let s = block.shape;
                problem = Some(RunStoreError::ShapeMismatch {
                    run_id: run_id.to_owned(),
                    index,
                    expected: (s.0 as u32, s.1 as u32, s.2 as u32),
                    found: (h.rows, h.cols, h.bins),
                });
                return;
            }
            append(&mut block, h);
            if block.len() as u64 == per_file {
                if let Err(e) = flush(&mut block, &mut out, true) {
                    problem = Some(e);
                }
            }
        }
        index += 1;
    })
    .map_err(|e| RunStoreError::read(store, &log, e))?;
    if let Some(e) = problem {
        return Err(e);
    }
    flush(&mut block, &mut out, false)?;
    remove_others(dir, store, &out.files)?;
    Ok(out)
}

/// Whether `path` is a file the writer closed: present under its final name (written whole
/// and renamed into place) and starting with the HDF5 signature.
fn is_closed(path: &Path) -> bool {
    let mut head = [0u8; 8];
    std::fs::File::open(path)
        .and_then(|mut f| std::io::Read::read_exact(&mut f, &mut head))
        .is_ok_and(|()| head == HDF5_SIGNATURE)
}

/// The run writer's side: fills the open block from the histogram records it appends and
/// hands each whole block, once the log holds it, to a thread of its own that writes the file
/// ([`write_increments`]: temporary name, fsync, rename, folder fsync), so the log's flushes
/// never wait for an HDF5 encoding. At most one block waits for that thread (a rendezvous
/// channel), so the memory stays two blocks of [`INCREMENT_FILE_CELLS`] at most. A file that
/// fails to write is left to [`write_files_with`] at the end of the run; a record whose shape
/// differs from the first ends the live files (the end of the run reports it).
#[derive(Debug)]
pub(crate) struct Segments {
    dir: PathBuf,
    file_cells: u64,
    per_file: u64,
    block: IncrementBlock,
    next_file: u64,
    stopped: bool,
    tx: Option<std::sync::mpsc::SyncSender<(PathBuf, IncrementBlock)>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Segments {
    /// Segments of the run `run_id` in `dir`, files of at most `file_cells` counts.
    pub(crate) fn new(dir: &Path, run_id: &str, file_cells: u64) -> Self {
        Self {
            dir: dir.to_owned(),
            file_cells,
            per_file: 0,
            block: IncrementBlock {
                run_id: run_id.to_owned(),
                ..IncrementBlock::default()
            },
            next_file: 0,
            stopped: false,
            tx: None,
            thread: None,
        }
    }

    /// Adds `h` (an increment the log has been handed) to the open block; true when the
    /// block is whole and should be closed ([`Self::close`]) once the log is fsynced.
    pub(crate) fn push(&mut self, h: &HistogramIncrement) -> bool {
        if self.stopped {
            return false;
        }
        let shape = (h.rows as usize, h.cols as usize, h.bins as usize);
        if self.per_file == 0 {
            if h.check().is_err() {
                self.stopped = true;
                return false;
            }
            self.block.shape = shape;
            self.per_file = (self.file_cells / h.cells()).max(1);
        } else if shape != self.block.shape {
            self.stopped = true;
            return false;
        }
        append(&mut self.block, h);
        self.block.len() as u64 == self.per_file
    }

    /// Hands the whole open block to the file thread (started on first use).
    pub(crate) fn close(&mut self) {
        let first = self.block.first_increment + self.block.len() as u64;
        let next = IncrementBlock {
            run_id: self.block.run_id.clone(),
            first_increment: first,
            shape: self.block.shape,
            ..IncrementBlock::default()
        };
        let block = std::mem::replace(&mut self.block, next);
        let path = self.dir.join(file_name(self.next_file));
        self.next_file += 1;
        let tx = self.tx.get_or_insert_with(|| {
            let (tx, rx) = std::sync::mpsc::sync_channel::<(PathBuf, IncrementBlock)>(0);
            self.thread = Some(
                std::thread::Builder::new()
                    .name(format!("run-increments {}", block.run_id))
                    .spawn(move || {
                        for (path, block) in rx {
                            // A failure leaves no file (or a `.partial`): the end of the run
                            // writes it from the log.
                            let _ = write_increments(&path, &block);
                        }
                    })
                    .expect("the OS can start a thread"),
            );
            tx
        });
        if tx.send((path, block)).is_err() {
            self.stopped = true;
        }
    }

    /// Waits for the files handed over so far to be written (the open block is dropped: the
    /// log holds it).
    pub(crate) fn join(&mut self) {
        self.tx = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for Segments {
    fn drop(&mut self) {
        self.join();
    }
}

/// Appends one increment's dense counts (its shape checked by the caller).
fn append(block: &mut IncrementBlock, h: &HistogramIncrement) {
    let start = block.counts.len();
    let cells = h.cells() as usize;
    match &h.counts {
        Counts::Dense(v) => block.counts.extend_from_slice(v),
        Counts::Sparse(v) => {
            block.counts.resize(start + cells, 0);
            let row = &mut block.counts[start..];
            for &(i, c) in v {
                if let Some(cell) = row.get_mut(i as usize) {
                    *cell = cell.saturating_add(c);
                }
            }
        }
    }
    block.counts.resize(start + cells, 0);
    block.first_frame.push(h.first_frame);
    block.frames.push(h.frames);
    block.photons.push(h.photons());
}

/// Removes the increments files in `dir` other than `keep` (written before a crash, or by an
/// earlier recovery, and past the log's blocks now; temporary files of a write cut short).
fn remove_others(dir: &Path, store: &Path, keep: &[PathBuf]) -> Result<(), RunStoreError> {
    let entries = std::fs::read_dir(dir).map_err(|e| RunStoreError::read(store, dir, e))?;
    for entry in entries.flatten() {
        let name = entry.file_name();
        let name = name.to_string_lossy();
        let ours = name.starts_with("increments-")
            && (name.ends_with(".h5") || name.ends_with(".h5.partial"));
        let path = entry.path();
        if ours && !keep.contains(&path) {
            std::fs::remove_file(&path).map_err(|e| RunStoreError::write(store, &path, e))?;
        }
    }
    Ok(())
}
