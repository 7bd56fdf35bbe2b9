//! The run's histogram increments as HDF5 files beside its log (`increments-NNNN.h5`,
//! [`allphotons_files::increments`]), the files its event-model documents reference.
//!
//! The increments are split into blocks of [`rows_per_file`] consecutive increments, one file
//! per block, so that writing one never holds more than [`INCREMENT_FILE_CELLS`] counts in
//! memory whatever the run's length. The documents know the split in advance (it depends only
//! on the histogram's shape): increment `n` is row `n % rows_per_file` of file
//! `n / rows_per_file`.
//!
//! The files are written when the run ends ([`crate::RunWriter::finish`]) and by
//! [`crate::RunStore::recover`] from the records that survived, not as the run goes: the
//! HDF5 writer encodes a whole file at once (no extendible datasets, no appends), and the
//! crash-safe record is the log. Rows are the log's valid histogram records in order.

use std::path::{Path, PathBuf};

use allphotons_files::increments::{write_increments, IncrementBlock};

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

/// What [`write_files`] wrote.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct IncrementFiles {
    /// The files, in block order.
    pub files: Vec<PathBuf>,
    /// Increments written (the log's valid histogram records).
    pub increments: u64,
}

/// Writes the increments files of the run in `dir` from its log's valid histogram records,
/// replacing any left from before (a recovered run's files follow its recovered records).
pub(crate) fn write_files(dir: &Path, run_id: &str) -> Result<IncrementFiles, RunStoreError> {
    write_files_with(dir, run_id, INCREMENT_FILE_CELLS)
}

pub(crate) fn write_files_with(
    dir: &Path,
    run_id: &str,
    file_cells: u64,
) -> Result<IncrementFiles, RunStoreError> {
    let store = manifest::store_of(dir);
    remove_old(dir, store)?;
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
    let flush = |block: &mut IncrementBlock, out: &mut IncrementFiles| {
        if block.is_empty() {
            return Ok(());
        }
        let path = dir.join(file_name(out.files.len() as u64));
        write_increments(&path, block)?;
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
                if let Err(e) = flush(&mut block, &mut out) {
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
    flush(&mut block, &mut out)?;
    Ok(out)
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

/// Removes increments files left in `dir` (written before a crash, or by an earlier
/// recovery).
fn remove_old(dir: &Path, store: &Path) -> Result<(), RunStoreError> {
    let entries = std::fs::read_dir(dir).map_err(|e| RunStoreError::read(store, dir, e))?;
    for entry in entries.flatten() {
        let name = entry.file_name();
        let name = name.to_string_lossy();
        let ours = name.starts_with("increments-")
            && (name.ends_with(".h5") || name.ends_with(".h5.partial"));
        if ours {
            let path = entry.path();
            std::fs::remove_file(&path).map_err(|e| RunStoreError::write(store, &path, e))?;
        }
    }
    Ok(())
}
