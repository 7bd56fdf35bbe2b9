//! Photon-by-photon data as a Photon-HDF5 file (format version 0.5, photon-hdf5.org; Ingargiola
//! et al., Biophys. J. 110, 26 (2016)), the file `runs export ID --format photon-hdf5` writes
//! from a photon-mode run.
//!
//! Every node carries the `TITLE` the specification gives it word for word (the validator of
//! `phconvert`, `phconvert.hdf5.assert_valid_photon_hdf5`, compares them; `scripts/check_hdf5.py`
//! runs it in CI). What a SPAD-array detection becomes:
//!
//! - `/photon_data/timestamps` (int64): the frame the photon was detected in, with
//!   `timestamps_specs/timestamps_unit` = the frame period in seconds: a frame is the finest
//!   macrotime the camera gives;
//! - `/photon_data/nanotimes` (uint16): the TDC code turned into a forward arrival time,
//!   `nanotime = (tcspc_num_bins - 1) - code` (the camera's TDC runs reverse start-stop), with
//!   `nanotimes_specs/tcspc_unit` = one code in seconds, `tcspc_num_bins` = the codes of the
//!   TDC and `tcspc_range` their product;
//! - `/photon_data/detectors` (uint16): the pixel, `row * columns + column`; `/setup/detectors`
//!   lists every pixel id with its count (one spot, `num_pixels` = rows x columns);
//! - `/user/allphotons`: what the specification has no field for (run id, sensor shape, the
//!   histogram window's `zero_code` and bins, and per photon its frame's marker flags).

use std::path::Path;

use crate::hdf5::{s, Attr, Tree};
use crate::IoError;

/// One photon-mode run as Photon-HDF5 content.
#[derive(Debug, Clone)]
pub struct PhotonData<'a> {
    /// `/description`.
    pub description: String,
    /// The run id (`/user/allphotons/run_id`, `/provenance/filename` names its log).
    pub run_id: String,
    /// Frame number of each photon (macrotime).
    pub timestamps: &'a [i64],
    /// One timestamp unit (the frame period), s.
    pub timestamps_unit_s: f64,
    /// TDC code of each photon, as the camera gave it (reverse start-stop).
    pub codes: &'a [u16],
    /// One TDC code, s.
    pub tcspc_unit_s: f64,
    /// TDC codes the camera has.
    pub tcspc_num_bins: u16,
    /// Pixel of each photon, `row * cols + col`.
    pub detectors: &'a [u16],
    /// Marker flags of each photon's frame.
    pub flags: &'a [u16],
    /// Sensor rows and columns.
    pub rows: u16,
    /// Columns.
    pub cols: u16,
    /// The histogram window: code of bin 0's leading edge, and bins.
    pub window: (u16, u32),
    /// Laser repetition rate, Hz.
    pub laser_repetition_rate_hz: f64,
    /// Excitation wavelength, m.
    pub excitation_wavelength_m: Option<f64>,
    /// Acquisition duration, s.
    pub acquisition_duration_s: f64,
    /// `/identity/author` (the user running the export).
    pub author: String,
    /// `/identity/creation_time`, `YYYY-MM-DD HH:MM:SS`.
    pub creation_time: String,
    /// `/identity/filename`.
    pub filename: String,
    /// Software version.
    pub software_version: String,
    /// The provenance object, as JSON (`/user/allphotons/provenance`).
    pub provenance: serde_json::Value,
}

const FORMAT_NAME: &str = "Photon-HDF5";
const FORMAT_VERSION: &str = "0.5";
const FORMAT_URL: &str = "http://photon-hdf5.org/";

/// A node's `TITLE` with the PyTables attributes that make PyTables (which `phconvert` reads
/// with) read the node as its own writer would: a scalar as a Python value, an array as a NumPy
/// array, a group as a group (PyTables file format, `CLASS` / `VERSION` / `FLAVOR`).
fn meta(t: &str, class: &str, version: &str, python: bool) -> Vec<(String, Attr)> {
    let mut v = vec![s("TITLE", t), s("CLASS", class), s("VERSION", version)];
    if python {
        v.push(s("FLAVOR", "python"));
    }
    v
}

fn scalar_meta(t: &str) -> Vec<(String, Attr)> {
    meta(t, "ARRAY", "2.4", true)
}

fn array_meta(t: &str) -> Vec<(String, Attr)> {
    meta(t, "ARRAY", "2.4", false)
}

fn group_meta(t: &str) -> Vec<(String, Attr)> {
    meta(t, "GROUP", "1.0", false)
}

/// Writes `d` to `path`. The photon arrays must have one entry per photon each; every pixel id
/// below `rows * cols`, every code below `tcspc_num_bins`.
pub fn write_photon_hdf5(path: &Path, d: &PhotonData<'_>) -> Result<(), IoError> {
    let n = d.timestamps.len();
    let invalid = |message: String| IoError::Invalid {
        path: path.to_owned(),
        message,
    };
    if d.codes.len() != n || d.detectors.len() != n || d.flags.len() != n {
        return Err(invalid(format!(
            "{n} timestamps but {} nanotimes, {} detectors and {} flags; every photon needs one \
             of each",
            d.codes.len(),
            d.detectors.len(),
            d.flags.len()
        )));
    }
    let pixels = u32::from(d.rows) * u32::from(d.cols);
    if pixels == 0 || pixels > u32::from(u16::MAX) + 1 {
        return Err(invalid(format!(
            "a {} x {} sensor cannot be written (1 to 65536 pixels)",
            d.rows, d.cols
        )));
    }
    if let Some((i, &p)) = d
        .detectors
        .iter()
        .enumerate()
        .find(|(_, &p)| u32::from(p) >= pixels)
    {
        return Err(invalid(format!(
            "photon {i}: pixel {p} is not below {pixels}"
        )));
    }
    if let Some((i, &c)) = d
        .codes
        .iter()
        .enumerate()
        .find(|(_, &c)| c >= d.tcspc_num_bins)
    {
        return Err(invalid(format!(
            "photon {i}: TDC code {c} is not below {}",
            d.tcspc_num_bins
        )));
    }
    for (what, v) in [
        ("timestamps_unit", d.timestamps_unit_s),
        ("tcspc_unit", d.tcspc_unit_s),
        ("laser_repetition_rate", d.laser_repetition_rate_hz),
    ] {
        if !(v.is_finite() && v > 0.0) {
            return Err(invalid(format!("{what} must be finite and > 0, got {v}")));
        }
    }
    let top = d.tcspc_num_bins - 1;
    let nanotimes: Vec<u16> = d.codes.iter().map(|&c| top - c).collect();
    let mut counts = vec![0i64; pixels as usize];
    for &p in d.detectors {
        counts[usize::from(p)] += 1;
    }
    let ids: Vec<u16> = (0..pixels).map(|p| p as u16).collect();

    let mut t = Tree::new();
    t.root_attr(
        "TITLE",
        Attr::Str(
            "A file format for photon-counting detector based single-molecule spectroscopy \
             experiments."
                .into(),
        ),
    )
    .root_attr("format_name", Attr::Str(FORMAT_NAME.into()))
    .root_attr("format_version", Attr::Str(FORMAT_VERSION.into()))
    .root_attr("format_url", Attr::Str(FORMAT_URL.into()));
    t.scalar(
        "acquisition_duration",
        d.acquisition_duration_s,
        &scalar_meta("Measurement duration in seconds."),
    );
    t.string(
        "description",
        &d.description,
        &scalar_meta("A user-defined comment describing the data file."),
    );
    t.string(
        "format_name",
        FORMAT_NAME,
        &scalar_meta("Name of the file format."),
    );
    t.string(
        "format_version",
        FORMAT_VERSION,
        &scalar_meta("Version for the Photon-HDF5 format."),
    );

    // /photon_data
    t.group(
        "photon_data",
        &group_meta("Group containing arrays of photon-data."),
    );
    t.dataset(
        "photon_data/timestamps",
        &[n],
        d.timestamps,
        &array_meta(
            "Array of photon timestamps. Units specified in timestamps_units (defined in \
             timestamps_specs/).",
        ),
    );
    t.group(
        "photon_data/timestamps_specs",
        &group_meta("Specifications for timestamps."),
    );
    t.scalar(
        "photon_data/timestamps_specs/timestamps_unit",
        d.timestamps_unit_s,
        &scalar_meta("Value of 1-unit timestamp-increment in seconds."),
    );
    t.dataset(
        "photon_data/detectors",
        &[n],
        d.detectors,
        &array_meta("Array of pixel IDs for each timestamp."),
    );
    t.dataset(
        "photon_data/nanotimes",
        &[n],
        &nanotimes,
        &array_meta(
            "TCSPC photon arrival time (nanotimes). Units and other specifications are in \
             nanotimes_specs group.",
        ),
    );
    t.group(
        "photon_data/nanotimes_specs",
        &group_meta("Group for nanotime-specific data."),
    );
    t.scalar(
        "photon_data/nanotimes_specs/tcspc_unit",
        d.tcspc_unit_s,
        &scalar_meta("Value of 1-unit nanotime-increment in seconds (TCSPC bin size)."),
    );
    t.scalar(
        "photon_data/nanotimes_specs/tcspc_num_bins",
        i64::from(d.tcspc_num_bins),
        &scalar_meta("Number of TCSPC bins."),
    );
    t.scalar(
        "photon_data/nanotimes_specs/tcspc_range",
        d.tcspc_unit_s * f64::from(d.tcspc_num_bins),
        &scalar_meta("TCSPC full-scale range in seconds."),
    );
    t.group(
        "photon_data/measurement_specs",
        &group_meta("Metadata necessary for interpretation of the particular type of measurement."),
    );
    t.string(
        "photon_data/measurement_specs/measurement_type",
        "generic",
        &scalar_meta("Name of the measurement the data represents."),
    );
    t.scalar(
        "photon_data/measurement_specs/laser_repetition_rate",
        d.laser_repetition_rate_hz,
        &scalar_meta("Repetition rate of the pulsed excitation laser (in Hertz)."),
    );
    t.group(
        "photon_data/measurement_specs/detectors_specs",
        &group_meta("Mapping between the pixel IDs and the detection channels."),
    );

    // /setup
    t.group(
        "setup",
        &group_meta("Information about the experimental setup."),
    );
    let int = |t: &mut Tree, name: &str, v: i64, descr: &str| {
        t.scalar(&format!("setup/{name}"), v, &scalar_meta(descr));
    };
    int(
        &mut t,
        "num_pixels",
        i64::from(pixels),
        "Total number of detector pixels.",
    );
    int(
        &mut t,
        "num_spots",
        1,
        "Number of excitation (or detection) \"spots\" in the sample.",
    );
    int(
        &mut t,
        "num_spectral_ch",
        1,
        "Number of distinct spectral bands which are acquired.",
    );
    int(
        &mut t,
        "num_polarization_ch",
        1,
        "Number of distinct polarization states which are acquired.",
    );
    int(
        &mut t,
        "num_split_ch",
        1,
        "Number of distinct detection channels detecting the same spectral band and \
         polarization. This value is > 1 when using a non-polarizing beam splitter.",
    );
    int(
        &mut t,
        "modulated_excitation",
        0,
        "True (i.e. 1) if there is any form of excitation modulation of excitation wavelength \
         (as in us-ALEX or PAX) or polarization. This field is also True for pulse-interleaved \
         excitation (PIE) or ns-ALEX measurements.",
    );
    int(
        &mut t,
        "lifetime",
        1,
        "True (i.e. 1) if the measurement includes a nanotimes array of photon arrival times \
         with respect to a laser pulse (as in TCSPC measurements).",
    );
    t.dataset(
        "setup/excitation_alternated",
        &[1],
        &[0u8],
        &array_meta(
            "New in version 0.5. Indicates whether each excitation source is alternated (True, \
             or 1) or not alternated (False, or 0).",
        ),
    );
    t.dataset(
        "setup/excitation_cw",
        &[1],
        &[0u8],
        &array_meta(
            "For each excitation source, this field indicates whether excitation is continuous \
             wave (CW), True (i.e. 1), or pulsed, False (i.e. 0).",
        ),
    );
    t.dataset(
        "setup/laser_repetition_rates",
        &[1],
        &[d.laser_repetition_rate_hz],
        &array_meta("Repetition rates in Hz for each laser. CW lasers have a value of 0."),
    );
    if let Some(w) = d.excitation_wavelength_m {
        t.dataset(
            "setup/excitation_wavelengths",
            &[1],
            &[w],
            &array_meta(
                "List of excitation wavelengths (center wavelength if broad-band) in increasing \
                 order (unit: meter).",
            ),
        );
        // Time-of-flight imaging detects the excitation light itself (no emission filter).
        t.dataset(
            "setup/detection_wavelengths",
            &[1],
            &[w],
            &array_meta("Reference wavelengths (units: meter) for each detected spectral band."),
        );
    }
    t.group(
        "setup/detectors",
        &group_meta(
            "Metadata relative to each detector's pixel. Each field is an array with size equal \
             to the number of the detectors.",
        ),
    );
    t.dataset(
        "setup/detectors/id",
        &[ids.len()],
        &ids,
        &array_meta("Detector IDs as they appear on /photon_data/detectors."),
    );
    t.dataset(
        "setup/detectors/id_hardware",
        &[ids.len()],
        &ids,
        &array_meta("Original IDs assigned by the acquisition hardware to each detector."),
    );
    t.dataset(
        "setup/detectors/counts",
        &[counts.len()],
        &counts,
        &array_meta("Total number of counts detected by each detector."),
    );

    // /identity and /provenance
    t.group(
        "identity",
        &group_meta("Information about the Photon-HDF5 data file."),
    );
    for (name, value, descr) in [
        (
            "author",
            d.author.as_str(),
            "Author of the current data file.",
        ),
        (
            "creation_time",
            d.creation_time.as_str(),
            "Creation time of the current Photon-HDF5 file.",
        ),
        (
            "filename",
            d.filename.as_str(),
            "Original file name of the current Photon-HDF5 file (i.e. file name at creation \
             time).",
        ),
        ("format_name", FORMAT_NAME, "Name of the file format."),
        (
            "format_version",
            FORMAT_VERSION,
            "Version for the Photon-HDF5 format.",
        ),
        (
            "format_url",
            FORMAT_URL,
            "Official URL for the Photon-HDF5 format.",
        ),
        (
            "software",
            "allphotons",
            "Name of the software used to create the current Photon-HDF5 file.",
        ),
        (
            "software_version",
            d.software_version.as_str(),
            "Version of the software used to create current the Photon-HDF5 file.",
        ),
    ] {
        t.string(&format!("identity/{name}"), value, &scalar_meta(descr));
    }
    t.group(
        "provenance",
        &group_meta("Information about the original data file."),
    );
    t.string(
        "provenance/filename",
        &format!("{}/records.log", d.run_id),
        &scalar_meta("File name of the original data file before conversion to Photon-HDF5."),
    );
    t.string(
        "provenance/software",
        "allphotons",
        &scalar_meta("Software used to save the original data file."),
    );
    t.string(
        "provenance/software_version",
        &d.software_version,
        &scalar_meta("Version of the software used to save the original data file."),
    );

    // What the specification has no field for.
    let u = "user/allphotons";
    t.group(u, &[s("TITLE", "allphotons run data")]);
    t.string(&format!("{u}/run_id"), &d.run_id, &[]);
    t.scalar(&format!("{u}/rows"), i64::from(d.rows), &[]);
    t.scalar(&format!("{u}/cols"), i64::from(d.cols), &[]);
    t.scalar(&format!("{u}/zero_code"), i64::from(d.window.0), &[]);
    t.scalar(&format!("{u}/bins"), i64::from(d.window.1), &[]);
    t.dataset(
        &format!("{u}/frame_flags"),
        &[n],
        d.flags,
        &[s(
            "long_name",
            "marker flags (footer scanner-status word) of each photon's frame",
        )],
    );
    t.string(&format!("{u}/provenance"), &d.provenance.to_string(), &[]);
    t.write(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data<'a>(
        ts: &'a [i64],
        codes: &'a [u16],
        det: &'a [u16],
        flags: &'a [u16],
    ) -> PhotonData<'a> {
        PhotonData {
            description: "test".into(),
            run_id: "20261224-100000-000".into(),
            timestamps: ts,
            timestamps_unit_s: 1e-3,
            codes,
            tcspc_unit_s: 50e-12,
            tcspc_num_bins: 1024,
            detectors: det,
            flags,
            rows: 32,
            cols: 32,
            window: (600, 64),
            laser_repetition_rate_hz: 20e6,
            excitation_wavelength_m: Some(780e-9),
            acquisition_duration_s: 0.5,
            author: "lab".into(),
            creation_time: "2026-12-24 10:00:00".into(),
            filename: "run.h5".into(),
            software_version: "0.1.0".into(),
            provenance: serde_json::json!({}),
        }
    }

    #[test]
    fn photons_read_back_with_forward_nanotimes_and_per_pixel_counts() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.h5");
        let (ts, codes, det, flags) = (
            [0i64, 0, 3],
            [600u16, 1, 1023],
            [5u16, 1023, 5],
            [0u16, 0, 2],
        );
        write_photon_hdf5(&path, &data(&ts, &codes, &det, &flags)).unwrap();
        let h = hdf5_rust::Hdf5File::open(&path).unwrap();
        assert_eq!(h.read_i64("photon_data/timestamps").unwrap().1, ts.to_vec());
        assert_eq!(
            h.read_u16("photon_data/nanotimes").unwrap().1,
            vec![423, 1022, 0]
        );
        assert_eq!(h.read_u16("photon_data/detectors").unwrap().1, det.to_vec());
        let counts = h.read_i64("setup/detectors/counts").unwrap().1;
        assert_eq!(
            (
                counts.len(),
                counts[5],
                counts[1023],
                counts.iter().sum::<i64>()
            ),
            (1024, 2, 1, 3)
        );
        assert_eq!(
            h.read_attr_str("photon_data/timestamps_specs/timestamps_unit", "TITLE")
                .unwrap(),
            "Value of 1-unit timestamp-increment in seconds."
        );
    }

    #[test]
    fn a_pixel_or_code_out_of_range_is_refused_by_index() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.h5");
        let e = write_photon_hdf5(&path, &data(&[0, 1], &[3, 4], &[1, 1024], &[0, 0])).unwrap_err();
        assert!(
            e.to_string()
                .contains("photon 1: pixel 1024 is not below 1024"),
            "{e}"
        );
        let e = write_photon_hdf5(&path, &data(&[0], &[1024], &[1], &[0])).unwrap_err();
        assert!(
            e.to_string()
                .contains("photon 0: TDC code 1024 is not below 1024"),
            "{e}"
        );
        let e = write_photon_hdf5(&path, &data(&[0], &[1, 2], &[1], &[0])).unwrap_err();
        assert!(
            e.to_string().contains("1 timestamps but 2 nanotimes"),
            "{e}"
        );
        assert!(!path.exists());
    }
}
