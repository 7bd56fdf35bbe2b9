//! A small tree of HDF5 groups, datasets and attributes, written with the pure-Rust
//! `hdf5-writer` crate (no libhdf5, no cmake: the binary stays self-contained and a machine with
//! only Rust and a C compiler builds it).
//!
//! What it writes is what the NeXus and Photon-HDF5 exports need and nothing more: groups
//! (made by the paths of what they hold, or by an attribute of their own), contiguous n-D
//! datasets of the numeric types, scalar fixed-length string datasets, and fixed-length string
//! or numeric attributes on groups, datasets and the root. The files are HDF5 1.8+ (superblock
//! version 2), read by h5py / libhdf5 and PyTables (`scripts/check_hdf5.py` checks that in
//! CI) and, in this crate's tests, by a second independent pure-Rust reader (`hdf5-rust`).

use std::path::Path;

use hdf5_writer::{
    AttributeBuilder, DatasetBuilder, FilterDescription, H5WriteElement, Hdf5Builder, WriteOptions,
    FILTER_DEFLATE, FILTER_SHUFFLE,
};

use crate::IoError;

/// Numeric element types a dataset or attribute may hold.
pub trait Element: H5WriteElement {}
impl Element for f64 {}
impl Element for u8 {}
impl Element for u16 {}
impl Element for u32 {}
impl Element for u64 {}
impl Element for i64 {}

/// An attribute value.
#[derive(Debug, Clone, PartialEq)]
pub enum Attr {
    /// A fixed-length string.
    Str(String),
    /// A list of fixed-length strings (NeXus `@axes`).
    Strs(Vec<String>),
    /// A 64-bit float.
    F64(f64),
    /// A 64-bit signed integer.
    I64(i64),
}

impl Attr {
    fn build(&self, name: &str) -> Result<AttributeBuilder, String> {
        Ok(match self {
            Attr::Str(s) => AttributeBuilder::fixed_string(name, s),
            Attr::Strs(v) => {
                AttributeBuilder::fixed_string_vector(name, v).map_err(|e| e.to_string())?
            }
            Attr::F64(x) => AttributeBuilder::scalar(name, *x).map_err(|e| e.to_string())?,
            Attr::I64(x) => AttributeBuilder::scalar(name, *x).map_err(|e| e.to_string())?,
        })
    }
}

/// `(name, value)` attribute list shorthand: a string attribute.
pub fn s(name: &str, value: impl Into<String>) -> (String, Attr) {
    (name.to_owned(), Attr::Str(value.into()))
}

/// The tree being built; [`Tree::write`] encodes it into a file.
#[derive(Debug, Default)]
pub struct Tree {
    builder: Hdf5Builder,
    /// The first definition the encoder refused (a bad shape or name), reported by `write`.
    problem: Option<String>,
}

impl Tree {
    /// An empty file (the root group only).
    pub fn new() -> Self {
        Self::default()
    }

    fn with(&mut self, f: impl FnOnce(Hdf5Builder) -> Result<Hdf5Builder, String>) {
        let b = std::mem::take(&mut self.builder);
        match f(b) {
            Ok(b) => self.builder = b,
            Err(e) => {
                self.problem.get_or_insert(e);
            }
        }
    }

    /// An attribute of the root group.
    pub fn root_attr(&mut self, name: &str, value: Attr) -> &mut Self {
        self.with(|b| Ok(b.attribute(value.build(name)?)));
        self
    }

    /// An attribute of the group at `path` (`a/b`, no leading slash), creating it and its
    /// parents.
    pub fn group_attr(&mut self, path: &str, name: &str, value: Attr) -> &mut Self {
        self.with(|b| Ok(b.group_attribute(path, value.build(name)?)));
        self
    }

    /// The group at `path` with its attributes (at least one: HDF5 groups are made by what
    /// they hold).
    pub fn group(&mut self, path: &str, attrs: &[(String, Attr)]) -> &mut Self {
        for (name, value) in attrs {
            self.group_attr(path, name, value.clone());
        }
        self
    }

    /// A contiguous dataset of `shape` (row-major `data`) with its attributes.
    pub fn dataset<T: Element>(
        &mut self,
        path: &str,
        shape: &[usize],
        data: &[T],
        attrs: &[(String, Attr)],
    ) -> &mut Self {
        let shape: Vec<u64> = shape.iter().map(|&d| d as u64).collect();
        self.with(|b| {
            let mut d = DatasetBuilder::typed_data(path, shape, data).map_err(|e| e.to_string())?;
            for (name, value) in attrs {
                d = d.attribute(value.build(name)?);
            }
            Ok(b.dataset(d))
        });
        self
    }

    /// A chunked dataset of `shape` (row-major `data`), each chunk `chunk` cells along each
    /// axis, stored through the shuffle and deflate filters (zlib level 4): what h5py, libhdf5
    /// and `hdf5-rust` read without plugins. For arrays that are mostly zeros (histogram
    /// increments), where a contiguous layout would store every empty cell.
    pub fn compressed_dataset<T: Element>(
        &mut self,
        path: &str,
        shape: &[usize],
        chunk: &[usize],
        data: &[T],
        attrs: &[(String, Attr)],
    ) -> &mut Self {
        let shape: Vec<u64> = shape.iter().map(|&d| d as u64).collect();
        let chunk: Vec<u64> = chunk.iter().map(|&d| d as u64).collect();
        let element = std::mem::size_of::<T>() as u32;
        self.with(|b| {
            let mut d = DatasetBuilder::typed_data(path, shape, data)
                .map_err(|e| e.to_string())?
                .chunked(chunk)
                .filter(FilterDescription {
                    id: FILTER_SHUFFLE,
                    name: None,
                    client_data: vec![element],
                })
                .filter(FilterDescription {
                    id: FILTER_DEFLATE,
                    name: None,
                    client_data: vec![4],
                });
            for (name, value) in attrs {
                d = d.attribute(value.build(name)?);
            }
            Ok(b.dataset(d))
        });
        self
    }

    /// A scalar (rank 0) numeric dataset.
    pub fn scalar<T: Element>(
        &mut self,
        path: &str,
        value: T,
        attrs: &[(String, Attr)],
    ) -> &mut Self {
        self.dataset(path, &[], &[value], attrs)
    }

    /// A scalar fixed-length string dataset (NUL-terminated, as PyTables and h5py read it).
    pub fn string(&mut self, path: &str, value: &str, attrs: &[(String, Attr)]) -> &mut Self {
        self.with(|b| {
            let mut d = DatasetBuilder::fixed_string_data(path, Vec::<u64>::new(), &[value])
                .map_err(|e| e.to_string())?;
            for (name, v) in attrs {
                d = d.attribute(v.build(name)?);
            }
            Ok(b.dataset(d))
        });
        self
    }

    /// Encodes the tree into `path` (written beside it first, then renamed into place, so a
    /// reader never sees half a file).
    pub fn write(self, path: &Path) -> Result<(), IoError> {
        self.write_as(path, false)
    }

    /// As [`Tree::write`], and durable when it returns: the file is fsynced before the rename
    /// and its folder after it, so after a crash the name holds the whole file or is absent.
    pub fn write_durable(self, path: &Path) -> Result<(), IoError> {
        self.write_as(path, true)
    }

    fn write_as(self, path: &Path, durable: bool) -> Result<(), IoError> {
        let fail = |error: String| IoError::Write {
            path: path.to_owned(),
            error,
        };
        if let Some(problem) = self.problem {
            return Err(fail(format!("HDF5 layout refused: {problem}")));
        }
        let bytes = self
            .builder
            .into_plan()
            .and_then(|p| p.encode(WriteOptions::default()))
            .map_err(|e| fail(format!("HDF5 encoding failed: {e}")))?;
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| fail(e.to_string()))?;
        }
        let mut tmp = path.as_os_str().to_owned();
        tmp.push(".partial");
        let tmp = std::path::PathBuf::from(tmp);
        if !durable {
            std::fs::write(&tmp, &bytes).map_err(|e| fail(e.to_string()))?;
            return std::fs::rename(&tmp, path).map_err(|e| fail(e.to_string()));
        }
        let mut file = std::fs::File::create(&tmp).map_err(|e| fail(e.to_string()))?;
        std::io::Write::write_all(&mut file, &bytes)
            .and_then(|()| file.sync_all())
            .map_err(|e| fail(e.to_string()))?;
        drop(file);
        std::fs::rename(&tmp, path).map_err(|e| fail(e.to_string()))?;
        let dir = match path.parent() {
            Some(d) if !d.as_os_str().is_empty() => d,
            _ => Path::new("."),
        };
        std::fs::File::open(dir)
            .and_then(|d| d.sync_all())
            .map_err(|e| fail(format!("cannot sync the folder {}: {e}", dir.display())))
    }
}
