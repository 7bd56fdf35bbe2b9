//! A scan point's counted image as an HDF5 file beside its `.npy` (`points/PPPP-RR.h5` in the
//! scan folder), the file the scan's Bluesky `stream_resource` documents name (mimetype
//! `application/x-hdf5`, as the run's increments files) and its `stream_datum` documents slice.
//!
//! Layout of one file (one point and repeat):
//!
//! ```text
//! /                   @creator, @scan (the scan folder's name), @point, @repeat
//! /point/image        (1, rows, columns) float64, @units = "counts", @dims = ["point", "y", "x"]:
//!                     row 0 is the point's image, the same values, bit for bit, as
//!                     points/PPPP-RR.npy; the leading axis is the one a stream_datum's
//!                     indices slice (as the increments' files)
//! /point/commanded_mm (2) float64 (x, z) the plan's stage position
//! /point/reached_mm   (2) float64 (x, z) the stage's reported position
//! ```
//!
//! One file per point, written durably (temporary name, fsync, rename, folder fsync) before the
//! point's record, which is the scan's commit marker: a recorded point always has its file, and
//! a crash loses at most the point being counted, as it does for the `.npy` images.

use std::path::Path;

use crate::hdf5::{s, Attr, Tree};
use crate::IoError;

/// The image dataset, as a `stream_resource`'s `parameters.dataset` names it.
pub const IMAGE_DATASET: &str = "/point/image";

/// One recorded point's image and where it was taken.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PointImage {
    /// The scan folder's name.
    pub scan: String,
    /// The plan's point index.
    pub point: usize,
    /// The repeat at that point.
    pub repeat: usize,
    /// (rows, columns) of the image.
    pub shape: (usize, usize),
    /// Counts per wall pixel, row-major.
    pub image: Vec<f64>,
    /// The plan's (x, z) stage position, mm.
    pub commanded_mm: [f64; 2],
    /// The stage's reported (x, z) position, mm.
    pub reached_mm: [f64; 2],
}

/// Writes `p` as the file `path` (see the module docs), durably: after a crash `path` holds
/// the whole file or does not exist.
pub fn write_point_image(path: &Path, p: &PointImage) -> Result<(), IoError> {
    let (rows, cols) = p.shape;
    if rows == 0 || cols == 0 || p.image.len() != rows * cols {
        return Err(IoError::Write {
            path: path.to_owned(),
            error: format!(
                "point {} repeat {}: {} image values for {rows} x {cols} pixels",
                p.point,
                p.repeat,
                p.image.len()
            ),
        });
    }
    let mut t = Tree::new();
    t.root_attr(
        "creator",
        Attr::Str(format!("allphotons {}", env!("CARGO_PKG_VERSION"))),
    )
    .root_attr("scan", Attr::Str(p.scan.clone()))
    .root_attr("point", Attr::I64(p.point as i64))
    .root_attr("repeat", Attr::I64(p.repeat as i64));
    let dims = Attr::Strs(["point", "y", "x"].map(str::to_owned).to_vec());
    t.dataset(
        IMAGE_DATASET.trim_start_matches('/'),
        &[1, rows, cols],
        &p.image,
        &[s("units", "counts"), ("dims".to_owned(), dims)],
    );
    let xz = Attr::Strs(["x", "z"].map(str::to_owned).to_vec());
    t.dataset(
        "point/commanded_mm",
        &[2],
        &p.commanded_mm,
        &[s("units", "mm"), ("axes".to_owned(), xz.clone())],
    );
    t.dataset(
        "point/reached_mm",
        &[2],
        &p.reached_mm,
        &[s("units", "mm"), ("axes".to_owned(), xz)],
    );
    t.write_durable(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_point_image_reads_back_bit_for_bit() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("points").join("0003-01.h5");
        // Values whose bits a lossy path would change: a fraction, a huge count, -0.0.
        let image = vec![0.0, 1.0, 12345.0, 0.1, 4.0e15, -0.0];
        let p = PointImage {
            scan: "s".into(),
            point: 3,
            repeat: 1,
            shape: (2, 3),
            image: image.clone(),
            commanded_mm: [10.0, 20.5],
            reached_mm: [10.001, 20.499],
        };
        write_point_image(&path, &p).unwrap();
        assert!(!tmp.path().join("points/0003-01.h5.partial").exists());
        let h = hdf5_rust::Hdf5File::open(&path).unwrap();
        let (dims, bits) = h.read_f64("point/image").unwrap();
        assert_eq!(dims, vec![1, 2, 3]);
        let want: Vec<u64> = image.iter().map(|v| v.to_bits()).collect();
        assert_eq!(bits, want);
        let reached: Vec<f64> = h
            .read_f64("point/reached_mm")
            .unwrap()
            .1
            .into_iter()
            .map(f64::from_bits)
            .collect();
        assert_eq!(reached, vec![10.001, 20.499]);
        assert_eq!(h.read_attr_str("point/image", "units").unwrap(), "counts");
        // An image whose length disagrees with its shape is refused, naming the file.
        let bad = PointImage { shape: (3, 3), ..p };
        let e = write_point_image(&path, &bad).unwrap_err().to_string();
        assert!(
            e.contains("0003-01.h5") && e.contains("6 image values"),
            "{e}"
        );
    }
}
