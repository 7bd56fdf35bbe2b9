//! The error type of file I/O.

use std::path::PathBuf;

use allphotons_config::ConfigErrors;

/// A file could not be read, written or accepted; Display names the file and what to do.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum IoError {
    /// A file or folder that must exist does not.
    #[error("{} not found; {needed}", path.display())]
    Missing {
        /// The path looked for.
        path: PathBuf,
        /// What it is for and what to provide.
        needed: String,
    },
    /// Reading failed for another reason (permissions, a folder where a file belongs, ...).
    #[error("cannot read {}: {error}; check the path and its permissions", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// The operating system's reason.
        error: std::io::Error,
    },
    /// Writing failed.
    #[error(
        "cannot write {}: {error}; check that the folder is writable and the disk not full",
        path.display()
    )]
    Write {
        /// The file.
        path: PathBuf,
        /// The reason, from the operating system or the encoder.
        error: String,
    },
    /// The file is not a valid `.npy` or `.png` file at all.
    #[error("{}: not a valid {format} file ({reason}); {hint}", path.display())]
    Format {
        /// The file.
        path: PathBuf,
        /// `.npy` or `.png`.
        format: &'static str,
        /// What the decoder said.
        reason: String,
        /// How to make a valid one.
        hint: &'static str,
    },
    /// An `.npy` array of an element type that is not accepted.
    #[error(
        "{}: {what} has dtype {found}; expected {expected} (convert it in NumPy, e.g. \
         a.astype(numpy.float64))",
        path.display()
    )]
    Dtype {
        /// The file.
        path: PathBuf,
        /// What the array is, e.g. `histogram`.
        what: String,
        /// The dtype found, e.g. `float32 ('<f4')`.
        found: String,
        /// The dtypes accepted.
        expected: &'static str,
    },
    /// An array of the wrong dimensionality or size.
    #[error("{}: {what}: expected {expected}, got shape {shape:?}", path.display())]
    Shape {
        /// The file.
        path: PathBuf,
        /// What the array is.
        what: String,
        /// The shape expected, in words.
        expected: String,
        /// The shape found.
        shape: Vec<usize>,
    },
    /// A value that is not allowed (NaN, infinite, negative, out of range).
    #[error(
        "{}: {what}: value {value} at {index}; {expected}, fix that entry",
        path.display()
    )]
    BadValue {
        /// The file.
        path: PathBuf,
        /// What the array is.
        what: String,
        /// The first bad index, with axis names, e.g. `[row 3, column 4, bin 17]`.
        index: String,
        /// The bad value.
        value: f64,
        /// What values are allowed.
        expected: String,
    },
    /// A file that is well-formed but unusable for another reason.
    #[error("{}: {message}", path.display())]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong and what to do.
        message: String,
    },
    /// `scene.toml` has problems; each line names the file and key.
    #[error("{0}")]
    Scene(ConfigErrors),
}

impl IoError {
    /// Maps a failed read: `NotFound` becomes [`IoError::Missing`] with `needed` as the hint.
    pub(crate) fn reading(path: PathBuf, error: std::io::Error, needed: &str) -> Self {
        if error.kind() == std::io::ErrorKind::NotFound {
            IoError::Missing {
                path,
                needed: needed.to_owned(),
            }
        } else {
            IoError::Read { path, error }
        }
    }

    /// A failed write.
    pub(crate) fn writing(path: PathBuf, error: impl std::fmt::Display) -> Self {
        IoError::Write {
            path,
            error: error.to_string(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn io_error_crosses_threads_for_anyhow() {
        fn assert_send_sync<T: Send + Sync + 'static>() {}
        assert_send_sync::<IoError>();
    }
}
