//! A run's histogram increments as HDF5 files beside its data (`increments-NNNN.h5` in the run
//! folder), the files its Bluesky `stream_resource` documents name (mimetype
//! `application/x-hdf5`) and its `stream_datum` documents slice.
//!
//! Layout of one file (one block of consecutive increments):
//!
//! ```text
//! /                      @creator, @run_id, @first_increment (the run's index of row 0),
//!                        @increments (rows in this file)
//! /increments/counts     (increments, rows, columns, bins) uint32, @units = "counts",
//!                        @dims = ["increment", "y", "x", "t"]: row i is the run's increment
//!                        first_increment + i, in the (y, x, t) layout of histogram.npy; one
//!                        chunk per increment, shuffle + deflate
//! /increments/first_frame (increments) uint64: device frame counter of each one's first frame
//! /increments/frames     (increments) uint64: frames summed into each
//! /increments/photons    (increments) uint64: photons in each (its counts' sum)
//! ```

use std::path::Path;

use crate::hdf5::{s, Attr, Tree};
use crate::IoError;

/// The counts dataset, as a `stream_resource`'s `parameters.dataset` names it.
pub const COUNTS_DATASET: &str = "/increments/counts";

/// One file's worth of consecutive increments.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct IncrementBlock {
    /// The run.
    pub run_id: String,
    /// The run's index (from 0) of this block's first increment.
    pub first_increment: u64,
    /// (rows, columns, bins) of every increment.
    pub shape: (usize, usize, usize),
    /// The counts, increment after increment, each row-major over (row, column, bin).
    pub counts: Vec<u32>,
    /// Device frame counter of each increment's first frame.
    pub first_frame: Vec<u64>,
    /// Frames summed into each increment.
    pub frames: Vec<u64>,
    /// Photons in each increment.
    pub photons: Vec<u64>,
}

impl IncrementBlock {
    /// Increments held.
    pub fn len(&self) -> usize {
        self.first_frame.len()
    }

    /// Whether it holds none.
    pub fn is_empty(&self) -> bool {
        self.first_frame.is_empty()
    }
}

/// The eight bytes every HDF5 file starts with (its superblock signature at offset 0, where
/// this writer puts it).
pub const HDF5_SIGNATURE: [u8; 8] = *b"\x89HDF\r\n\x1a\n";

/// Writes `block` as the file `path` (see the module docs), durably: written under a
/// temporary name, fsynced, renamed into place and the folder fsynced, so after a crash
/// `path` holds the whole block or does not exist.
pub fn write_increments(path: &Path, block: &IncrementBlock) -> Result<(), IoError> {
    let (rows, cols, bins) = block.shape;
    let n = block.len();
    let cells = rows * cols * bins;
    let consistent = cells > 0
        && block.counts.len() == n * cells
        && block.frames.len() == n
        && block.photons.len() == n;
    if !consistent {
        return Err(IoError::Write {
            path: path.to_owned(),
            error: format!(
                "{} counts, {} frame counts and {} photon counts for {n} increments of \
                 {rows} x {cols} x {bins}",
                block.counts.len(),
                block.frames.len(),
                block.photons.len()
            ),
        });
    }
    let mut t = Tree::new();
    t.root_attr(
        "creator",
        Attr::Str(format!("allphotons {}", env!("CARGO_PKG_VERSION"))),
    )
    .root_attr("run_id", Attr::Str(block.run_id.clone()))
    .root_attr("first_increment", Attr::I64(block.first_increment as i64))
    .root_attr("increments", Attr::I64(n as i64));
    let dims = Attr::Strs(["increment", "y", "x", "t"].map(str::to_owned).to_vec());
    t.compressed_dataset(
        COUNTS_DATASET.trim_start_matches('/'),
        &[n, rows, cols, bins],
        &[1, rows, cols, bins],
        &block.counts,
        &[s("units", "counts"), ("dims".to_owned(), dims)],
    );
    t.dataset("increments/first_frame", &[n], &block.first_frame, &[]);
    t.dataset("increments/frames", &[n], &block.frames, &[]);
    t.dataset(
        "increments/photons",
        &[n],
        &block.photons,
        &[s("units", "counts")],
    );
    t.write_durable(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_block_reads_back_increment_by_increment() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("increments-0000.h5");
        let shape = (2, 3, 4);
        let cells = 24;
        let mut counts = vec![0u32; 3 * cells];
        counts[5] = 7;
        counts[cells + 23] = 1;
        counts[2 * cells] = 4_000_000_000;
        let block = IncrementBlock {
            run_id: "r".into(),
            first_increment: 12,
            shape,
            counts: counts.clone(),
            first_frame: vec![100, 200, 300],
            frames: vec![100, 100, 50],
            photons: vec![7, 1, 4_000_000_000],
        };
        write_increments(&path, &block).unwrap();
        let h = hdf5_rust::Hdf5File::open(&path).unwrap();
        let (dims, back) = h.read_u32("increments/counts").unwrap();
        assert_eq!(dims, vec![3, 2, 3, 4]);
        assert_eq!(back, counts);
        assert_eq!(
            h.read_u64("increments/first_frame").unwrap().1,
            vec![100, 200, 300]
        );
        assert_eq!(
            h.read_attr_str("increments/counts", "units").unwrap(),
            "counts"
        );
        // A block whose arrays disagree is refused, naming the file.
        let bad = IncrementBlock {
            photons: vec![1],
            ..block
        };
        let e = write_increments(&path, &bad).unwrap_err().to_string();
        assert!(e.contains("increments-0000.h5"), "{e}");
    }
}
