//! `.npy` arrays: histograms, IRFs, illumination images and masks.
//!
//! Readers accept float64 or any unsigned integer dtype (counts), in either byte order, and
//! convert to `f64`; they reject other dtypes, the wrong number of axes, and values that are
//! NaN, infinite or negative, naming the file and the first bad index. Axis order is NumPy's:
//! (rows, columns, time bins) = (y, x, t).

use std::fs;
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;

use allphotons_config::limits::{MAX_ARRAY_ELEMENTS, MAX_NPY_HEADER_BYTES};

use ndarray::{Array1, Array2, Array3, ArrayBase, ArrayD, ArrayViewD, Data, Dimension};
use ndarray_npy::{ReadNpyError, ReadNpyExt, ReadableElement};

use super::IoError;

/// The element types the readers accept, for messages.
const ACCEPTED_DTYPES: &str = "float64 or an unsigned integer type (uint8, uint16, uint32, uint64)";

/// Reads `histogram.npy`: 3 axes (rows, columns, time bins) of finite, non-negative counts.
pub fn read_histogram(path: &Path) -> Result<Array3<f64>, IoError> {
    let what = "histogram";
    let array = read_f64(path, what)?;
    let array = with_ndim(path, what, array, "3 axes (rows, columns, time bins)")?;
    check_values(
        path,
        what,
        array.view().into_dyn(),
        &["row", "column", "bin"],
    )?;
    Ok(array)
}

/// Checks a histogram given in memory (rows, columns, time bins) as [`read_histogram`] checks
/// a file's: finite, non-negative counts; `name` stands for the file in messages.
pub fn check_histogram(name: &Path, histogram: &Array3<f64>) -> Result<(), IoError> {
    check_values(
        name,
        "histogram",
        histogram.view().into_dyn(),
        &["row", "column", "bin"],
    )
}

/// Checks a 2-D array given in memory (rows, columns) as [`read_array2`] checks a file's:
/// finite, non-negative values; `name` stands for the file in messages.
pub fn check_array2(name: &Path, what: &str, array: &Array2<f64>) -> Result<(), IoError> {
    check_values(name, what, array.view().into_dyn(), &["row", "column"])
}

/// Reads a 2-D array (rows, columns) of finite, non-negative values; `what` names it in
/// messages, e.g. `illumination image` or `mask`.
pub fn read_array2(path: &Path, what: &str) -> Result<Array2<f64>, IoError> {
    let array = read_f64(path, what)?;
    let array = with_ndim(path, what, array, "2 axes (rows, columns)")?;
    check_values(path, what, array.view().into_dyn(), &["row", "column"])?;
    Ok(array)
}

/// Reads a 1-D array of finite, non-negative values, e.g. an IRF over time bins.
pub fn read_array1(path: &Path, what: &str) -> Result<Array1<f64>, IoError> {
    let array = read_f64(path, what)?;
    let array = with_ndim(path, what, array, "1 axis (time bins)")?;
    check_values(path, what, array.view().into_dyn(), &["bin"])?;
    Ok(array)
}

/// Reads a 3-D float64 array of finite values that may be negative (coordinates, e.g. wall
/// points in metres); `what` names it in messages. Unlike the count readers it accepts only
/// float64: an integer dtype here is almost certainly the wrong file.
pub fn read_signed_array3(path: &Path, what: &str) -> Result<Array3<f64>, IoError> {
    let bytes = read_checked(path, what)?;
    let array = match ArrayD::<f64>::read_npy(&bytes[..]) {
        Ok(array) => array,
        Err(ReadNpyError::WrongDescriptor(descriptor)) => {
            let descriptor = descriptor.to_string();
            return Err(IoError::Dtype {
                path: path.to_owned(),
                what: what.to_owned(),
                found: dtype_name(descriptor.trim_matches(|c| c == '\'' || c == '"')),
                expected: "float64",
            });
        }
        Err(error) => return Err(format_error(path, error)),
    };
    let array: Array3<f64> = with_ndim(path, what, array, "3 axes")?;
    if let Some((index, &value)) = array.indexed_iter().find(|(_, v)| !v.is_finite()) {
        let (a, b, c) = index;
        return Err(IoError::BadValue {
            path: path.to_owned(),
            what: what.to_owned(),
            index: index_name(&[a, b, c], &["row", "column", "component"]),
            value,
            expected: "values must be finite numbers".to_owned(),
        });
    }
    Ok(array)
}

/// Writes a float64 `.npy` of any dimensionality (C order), readable by `numpy.load`.
pub fn write_npy<S, D>(path: &Path, array: &ArrayBase<S, D>) -> Result<(), IoError>
where
    S: Data<Elem = f64>,
    D: Dimension,
{
    ndarray_npy::write_npy(path, array).map_err(|e| IoError::writing(path.to_owned(), e))
}

/// Reads any `.npy` of an accepted dtype as `f64`, whatever its number of axes.
fn read_f64(path: &Path, what: &str) -> Result<ArrayD<f64>, IoError> {
    let bytes = read_checked(path, what)?;
    let descriptor = match ArrayD::<f64>::read_npy(&bytes[..]) {
        Ok(array) => return Ok(array),
        Err(ReadNpyError::WrongDescriptor(descriptor)) => descriptor.to_string(),
        Err(error) => return Err(format_error(path, error)),
    };
    let descriptor = descriptor.trim_matches(|c| c == '\'' || c == '"');
    match descriptor {
        "|u1" | "u1" | "B" => read_as::<u8>(path, &bytes, f64::from),
        "<u2" | ">u2" => read_as::<u16>(path, &bytes, f64::from),
        "<u4" | ">u4" => read_as::<u32>(path, &bytes, f64::from),
        // Counts above 2^53 lose precision; no SPAD histogram gets near that.
        "<u8" | ">u8" => read_as::<u64>(path, &bytes, |v| v as f64),
        other => Err(IoError::Dtype {
            path: path.to_owned(),
            what: what.to_owned(),
            found: dtype_name(other),
            expected: ACCEPTED_DTYPES,
        }),
    }
}

/// The `.npy` magic.
const NPY_MAGIC: &[u8; 6] = b"\x93NUMPY";

/// Reads an `.npy` file after checking its header against the file: the shape's element count
/// must be at most [`MAX_ARRAY_ELEMENTS`] and its data must fit in the bytes after the header,
/// so nothing the header claims is allocated before the file is known to hold it (issue 13).
/// Reads at most the header and the data it declares, plus one byte for the decoder to report
/// extra bytes.
fn read_checked(path: &Path, what: &str) -> Result<Vec<u8>, IoError> {
    let reading = |e| {
        IoError::reading(
            path.to_owned(),
            e,
            &format!("expected the {what} as a NumPy .npy file (numpy.save)"),
        )
    };
    let not_npy = |reason: String| IoError::Format {
        path: path.to_owned(),
        format: ".npy",
        reason,
        hint: "write it with numpy.save (not numpy.savez or pickle)",
    };
    let mut file = fs::File::open(path).map_err(reading)?;
    let file_len = file.metadata().map_err(reading)?.len();
    let mut preamble = Vec::with_capacity(12);
    (&mut file)
        .take(12)
        .read_to_end(&mut preamble)
        .map_err(reading)?;
    if preamble.len() < 10 || preamble[..6] != NPY_MAGIC[..] {
        return Err(not_npy(
            "it does not start with the .npy magic \\x93NUMPY".to_owned(),
        ));
    }
    let (header_len, header_start) = match preamble[6] {
        1 => (
            usize::from(u16::from_le_bytes([preamble[8], preamble[9]])),
            10,
        ),
        2 | 3 if preamble.len() == 12 => {
            let len = u32::from_le_bytes([preamble[8], preamble[9], preamble[10], preamble[11]]);
            (usize::try_from(len).unwrap_or(usize::MAX), 12)
        }
        major => return Err(not_npy(format!("unsupported .npy format version {major}"))),
    };
    if header_len > MAX_NPY_HEADER_BYTES {
        return Err(not_npy(format!(
            "its header claims {header_len} bytes, above the {MAX_NPY_HEADER_BYTES}-byte limit"
        )));
    }
    let data_start = (header_start + header_len) as u64;
    let mut bytes = Vec::with_capacity(header_start + header_len);
    file.seek(SeekFrom::Start(0)).map_err(reading)?;
    (&mut file)
        .take(data_start)
        .read_to_end(&mut bytes)
        .map_err(reading)?;
    if (bytes.len() as u64) < data_start {
        return Err(not_npy(format!(
            "the file ends inside its header ({} of {data_start} bytes)",
            bytes.len()
        )));
    }
    let header = String::from_utf8_lossy(&bytes[header_start..]);
    let (shape, item_bytes) = header_shape(&header)
        .ok_or_else(|| not_npy("its header has no readable 'shape' and 'descr'".to_owned()))?;
    let claim = |message: String| IoError::Invalid {
        path: path.to_owned(),
        message: format!("{what}: {message}; the file is damaged or not what it claims"),
    };
    let elements = shape
        .iter()
        .try_fold(1usize, |n, &d| n.checked_mul(d))
        .filter(|&n| n <= MAX_ARRAY_ELEMENTS)
        .ok_or_else(|| {
            claim(format!(
                "the header claims shape {shape:?}, more than the {MAX_ARRAY_ELEMENTS} elements \
                 an array may have"
            ))
        })?;
    let needed = elements as u64 * item_bytes;
    let present = file_len.saturating_sub(data_start);
    if present < needed {
        return Err(claim(format!(
            "the header claims shape {shape:?} ({elements} elements, {needed} bytes of data) \
             but only {present} bytes follow the header"
        )));
    }
    (&mut file)
        .take(needed + 1)
        .read_to_end(&mut bytes)
        .map_err(reading)?;
    Ok(bytes)
}

/// The shape and the item size (a lower bound: the descriptor's digits, else 1) from an
/// `.npy` header dictionary such as `{'descr': '<u2', 'fortran_order': False, 'shape': (2, 3), }`.
fn header_shape(header: &str) -> Option<(Vec<usize>, u64)> {
    let after = |key: &str| header.find(key).map(|at| &header[at + key.len()..]);
    let shape_text = after("'shape'")?
        .trim_start()
        .strip_prefix(':')?
        .trim_start();
    let inner = shape_text.strip_prefix('(')?;
    let inner = &inner[..inner.find(')')?];
    let shape = inner
        .split(',')
        .map(str::trim)
        .filter(|p| !p.is_empty())
        .map(|p| p.trim_end_matches('L').parse::<usize>().ok())
        .collect::<Option<Vec<_>>>()?;
    let descr = after("'descr'")?
        .trim_start()
        .strip_prefix(':')?
        .trim_start();
    let quote = descr.chars().next().filter(|c| *c == '\'' || *c == '"')?;
    let descr = &descr[1..];
    let descr = &descr[..descr.find(quote)?];
    let digits: String = descr.chars().filter(char::is_ascii_digit).collect();
    let item_bytes = digits.parse::<u64>().ok().filter(|&b| b > 0).unwrap_or(1);
    Some((shape, item_bytes))
}

fn read_as<T: ReadableElement + Clone>(
    path: &Path,
    bytes: &[u8],
    to_f64: fn(T) -> f64,
) -> Result<ArrayD<f64>, IoError> {
    ArrayD::<T>::read_npy(bytes)
        .map(|array| array.mapv(to_f64))
        .map_err(|e| format_error(path, e))
}

fn format_error(path: &Path, error: ReadNpyError) -> IoError {
    IoError::Format {
        path: path.to_owned(),
        format: ".npy",
        reason: error.to_string(),
        hint: "write it with numpy.save (not numpy.savez or pickle)",
    }
}

/// `float32 ('<f4')` from a NumPy type descriptor such as `<f4`.
fn dtype_name(descriptor: &str) -> String {
    let body = descriptor.trim_start_matches(['<', '>', '|', '=']);
    let mut chars = body.chars();
    let kind = chars.next();
    let bytes: Option<u32> = chars.as_str().parse().ok();
    let name = match (kind, bytes) {
        (Some('f'), Some(b)) => format!("float{}", b * 8),
        (Some('i'), Some(b)) => format!("int{}", b * 8),
        (Some('u'), Some(b)) => format!("uint{}", b * 8),
        (Some('c'), Some(b)) => format!("complex{}", b * 8),
        (Some('b'), Some(1)) => "bool".to_owned(),
        (Some('U' | 'S'), _) => "string".to_owned(),
        (Some('O'), _) => "object".to_owned(),
        _ => return format!("{descriptor:?}"),
    };
    format!("{name} ('{descriptor}')")
}

fn with_ndim<D: Dimension>(
    path: &Path,
    what: &str,
    array: ArrayD<f64>,
    expected: &str,
) -> Result<ndarray::Array<f64, D>, IoError> {
    let shape = array.shape().to_vec();
    array
        .into_dimensionality::<D>()
        .map_err(|_| IoError::Shape {
            path: path.to_owned(),
            what: what.to_owned(),
            expected: expected.to_owned(),
            shape,
        })
}

/// Rejects the first NaN, infinite or negative value, naming its index with `axes`.
fn check_values(
    path: &Path,
    what: &str,
    array: ArrayViewD<'_, f64>,
    axes: &[&str],
) -> Result<(), IoError> {
    let bad = array
        .indexed_iter()
        .find(|(_, v)| !v.is_finite() || **v < 0.0);
    let Some((index, &value)) = bad else {
        return Ok(());
    };
    let expected = if value.is_finite() {
        "values must be >= 0"
    } else {
        "values must be finite numbers"
    };
    Err(IoError::BadValue {
        path: path.to_owned(),
        what: what.to_owned(),
        index: index_name(index.slice(), axes),
        value,
        expected: expected.to_owned(),
    })
}

/// `[row 3, column 4, bin 17]`.
pub(crate) fn index_name(index: &[usize], axes: &[&str]) -> String {
    let parts: Vec<String> = index
        .iter()
        .zip(axes)
        .map(|(i, axis)| format!("{axis} {i}"))
        .collect();
    format!("[{}]", parts.join(", "))
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::{Array, Array3};
    use ndarray_npy::WritableElement;

    fn ramp<T: Copy>(values: &[T]) -> Array3<T> {
        Array::from_shape_fn((2, 3, 4), |(r, c, t)| {
            values[(r * 12 + c * 4 + t) % values.len()]
        })
    }

    fn expected_ramp(values: &[f64]) -> Array3<f64> {
        ramp(values)
    }

    fn write<T: WritableElement>(dir: &Path, name: &str, array: &Array3<T>) -> std::path::PathBuf {
        let path = dir.join(name);
        ndarray_npy::write_npy(&path, array).unwrap();
        path
    }

    #[test]
    fn every_accepted_dtype_reads_as_f64() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let want = expected_ramp(&[0.0, 1.0, 7.0, 200.0, 3.0]);
        let u8s = write(d, "u8.npy", &ramp(&[0u8, 1, 7, 200, 3]));
        let u16s = write(d, "u16.npy", &ramp(&[0u16, 1, 7, 200, 3]));
        let u32s = write(d, "u32.npy", &ramp(&[0u32, 1, 7, 200, 3]));
        let u64s = write(d, "u64.npy", &ramp(&[0u64, 1, 7, 200, 3]));
        let f64s = write(d, "f64.npy", &want);
        for path in [u8s, u16s, u32s, u64s, f64s] {
            assert_eq!(read_histogram(&path).unwrap(), want, "{}", path.display());
        }
    }

    #[test]
    fn big_endian_counts_read() {
        let dir = tempfile::tempdir().unwrap();
        let little = write(dir.path(), "le.npy", &ramp(&[1u16, 2, 300, 65535]));
        let mut bytes = fs::read(&little).unwrap();
        let header_end = bytes.iter().position(|&b| b == b'\n').unwrap() + 1;
        let at = bytes
            .windows(5)
            .position(|w| w == b"'<u2'")
            .expect("little-endian uint16 descriptor in the header");
        bytes[at + 1] = b'>';
        for pair in bytes[header_end..].chunks_mut(2) {
            pair.swap(0, 1);
        }
        let big = dir.path().join("be.npy");
        fs::write(&big, bytes).unwrap();
        assert_eq!(
            read_histogram(&big).unwrap(),
            expected_ramp(&[1.0, 2.0, 300.0, 65535.0])
        );
    }

    #[test]
    fn other_dtypes_are_rejected_with_the_dtype_named() {
        let dir = tempfile::tempdir().unwrap();
        let f32s = write(dir.path(), "f32.npy", &ramp(&[1.0f32]));
        let i32s = write(dir.path(), "i32.npy", &ramp(&[1i32]));
        let bools = write(dir.path(), "bool.npy", &ramp(&[true]));
        for (path, found) in [
            (f32s, "float32 ('<f4')"),
            (i32s, "int32 ('<i4')"),
            (bools, "bool ('|b1')"),
        ] {
            let shown = read_histogram(&path).unwrap_err().to_string();
            assert!(shown.starts_with(&path.display().to_string()), "{shown}");
            assert!(
                shown.contains(&format!("histogram has dtype {found}; expected float64 or an unsigned integer type (uint8, uint16, uint32, uint64)")),
                "{shown}"
            );
            assert!(!shown.ends_with('.'), "{shown}");
        }
    }

    #[test]
    fn wrong_dimensionality_is_rejected() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("flat.npy");
        write_npy(&path, &Array2::<f64>::zeros((4, 5))).unwrap();
        let shown = read_histogram(&path).unwrap_err().to_string();
        assert!(
            shown.ends_with(
                "histogram: expected 3 axes (rows, columns, time bins), got shape [4, 5]"
            ),
            "{shown}"
        );
        let shown = read_array1(&path, "IRF").unwrap_err().to_string();
        assert!(
            shown.contains("IRF: expected 1 axis (time bins), got shape [4, 5]"),
            "{shown}"
        );
        assert_eq!(read_array2(&path, "mask").unwrap().dim(), (4, 5));
    }

    #[test]
    fn nan_inf_and_negative_values_name_the_first_bad_index() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("h.npy");
        let mut h = Array3::<f64>::ones((3, 4, 5));
        h[[1, 2, 3]] = f64::NAN;
        h[[2, 0, 0]] = -1.0;
        write_npy(&path, &h).unwrap();
        let shown = read_histogram(&path).unwrap_err().to_string();
        assert!(
            shown.contains(
                "histogram: value NaN at [row 1, column 2, bin 3]; values must be finite numbers"
            ),
            "{shown}"
        );
        h[[1, 2, 3]] = f64::INFINITY;
        write_npy(&path, &h).unwrap();
        let shown = read_histogram(&path).unwrap_err().to_string();
        assert!(
            shown.contains("value inf at [row 1, column 2, bin 3]"),
            "{shown}"
        );
        h[[1, 2, 3]] = 0.0;
        write_npy(&path, &h).unwrap();
        let shown = read_histogram(&path).unwrap_err().to_string();
        assert!(
            shown.contains("value -1 at [row 2, column 0, bin 0]; values must be >= 0"),
            "{shown}"
        );
    }

    #[test]
    fn signed_reader_keeps_negatives_and_rejects_nan_and_other_dtypes() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.npy");
        let mut a =
            Array3::from_shape_fn((2, 3, 3), |(r, c, k)| r as f64 - c as f64 - 0.5 * k as f64);
        write_npy(&path, &a).unwrap();
        assert_eq!(read_signed_array3(&path, "wall points").unwrap(), a);
        a[[1, 2, 0]] = f64::NAN;
        write_npy(&path, &a).unwrap();
        let shown = read_signed_array3(&path, "wall points")
            .unwrap_err()
            .to_string();
        assert!(
            shown.contains("wall points: value NaN at [row 1, column 2, component 0]; values must be finite numbers"),
            "{shown}"
        );
        a[[1, 2, 0]] = f64::NEG_INFINITY;
        write_npy(&path, &a).unwrap();
        let shown = read_signed_array3(&path, "wall points")
            .unwrap_err()
            .to_string();
        assert!(
            shown.contains("value -inf at [row 1, column 2, component 0]"),
            "{shown}"
        );
        let u16s = write(dir.path(), "u16.npy", &ramp(&[1u16]));
        let shown = read_signed_array3(&u16s, "wall points")
            .unwrap_err()
            .to_string();
        assert!(
            shown.contains("uint16 ('<u2')") && shown.contains("float64"),
            "{shown}"
        );
        let flat = dir.path().join("flat.npy");
        write_npy(&flat, &Array2::<f64>::zeros((4, 3))).unwrap();
        let shown = read_signed_array3(&flat, "wall points")
            .unwrap_err()
            .to_string();
        assert!(shown.contains("expected 3 axes"), "{shown}");
    }

    #[test]
    fn missing_and_garbage_files_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("nope.npy");
        let shown = read_histogram(&missing).unwrap_err().to_string();
        assert!(
            shown.starts_with(&format!("{} not found", missing.display())),
            "{shown}"
        );
        let garbage = dir.path().join("garbage.npy");
        fs::write(&garbage, b"not an npy file").unwrap();
        let shown = read_array1(&garbage, "IRF").unwrap_err().to_string();
        assert!(shown.contains("not a valid .npy file"), "{shown}");
        assert!(shown.contains("numpy.save"), "{shown}");
    }

    /// A valid `.npy` preamble and header for `shape` of `descr`, padded as numpy.save does.
    fn npy_header(descr: &str, shape: &str) -> Vec<u8> {
        let mut dict =
            format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}");
        while (10 + dict.len() + 1) % 64 != 0 {
            dict.push(' ');
        }
        dict.push('\n');
        let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
        bytes.extend_from_slice(&(dict.len() as u16).to_le_bytes());
        bytes.extend_from_slice(dict.as_bytes());
        bytes
    }

    #[test]
    fn a_header_claiming_more_than_the_file_holds_is_refused_before_allocating() {
        let dir = tempfile::tempdir().unwrap();
        // 1 KB on disk claiming 2048^3 float64 values (64 GiB): refused, not allocated.
        let path = dir.path().join("histogram.npy");
        let mut bytes = npy_header("<f8", "(2048, 2048, 2048)");
        bytes.resize(1024, 0);
        fs::write(&path, &bytes).unwrap();
        let shown = read_histogram(&path).unwrap_err().to_string();
        assert!(shown.starts_with(&path.display().to_string()), "{shown}");
        assert!(
            shown.contains(
                "the header claims shape [2048, 2048, 2048], more than the 67108864 elements"
            ),
            "{shown}"
        );
        // Within the element limit but longer than the file: claimed and present bytes named.
        let mut bytes = npy_header("<u4", "(64, 64, 1024)");
        bytes.resize(1024, 0);
        fs::write(&path, &bytes).unwrap();
        let shown = read_histogram(&path).unwrap_err().to_string();
        assert!(
            shown.contains(
                "histogram: the header claims shape [64, 64, 1024] (4194304 elements, 16777216 \
                 bytes of data) but only 896 bytes follow the header"
            ),
            "{shown}"
        );
        let shown = read_signed_array3(&path, "wall points")
            .unwrap_err()
            .to_string();
        assert!(
            shown.contains("only 896 bytes follow the header"),
            "{shown}"
        );
        // A product that overflows usize.
        let bytes = npy_header("|u1", "(18446744073709551615, 2)");
        fs::write(&path, &bytes).unwrap();
        let shown = read_array2(&path, "mask").unwrap_err().to_string();
        assert!(shown.contains("more than the 67108864 elements"), "{shown}");
        // The exact size still reads.
        let mut bytes = npy_header("|u1", "(2, 3, 4)");
        bytes.extend(0..24u8);
        fs::write(&path, &bytes).unwrap();
        assert_eq!(
            read_histogram(&path).unwrap().sum(),
            (0..24).sum::<u32>() as f64
        );
    }

    #[test]
    fn write_then_read_round_trips_1_2_3_axes() {
        let dir = tempfile::tempdir().unwrap();
        let a1 = Array1::from(vec![0.0, 0.5, 2.0]);
        let a2 = Array2::from_shape_fn((3, 2), |(r, c)| (r * 2 + c) as f64);
        let a3 = Array3::from_shape_fn((2, 3, 4), |(r, c, t)| (r + 10 * c + 100 * t) as f64);
        let p1 = dir.path().join("a1.npy");
        let p2 = dir.path().join("a2.npy");
        let p3 = dir.path().join("a3.npy");
        write_npy(&p1, &a1).unwrap();
        write_npy(&p2, &a2.view()).unwrap();
        write_npy(&p3, &a3).unwrap();
        assert_eq!(read_array1(&p1, "IRF").unwrap(), a1);
        assert_eq!(read_array2(&p2, "mask").unwrap(), a2);
        assert_eq!(read_histogram(&p3).unwrap(), a3);
        // A transposed (Fortran-order) view reads back with the same logical axes.
        let p2t = dir.path().join("a2t.npy");
        write_npy(&p2t, &a2.t()).unwrap();
        assert_eq!(read_array2(&p2t, "mask").unwrap(), a2.t());
    }
}
