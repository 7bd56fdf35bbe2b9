//! A measurement (and, from `recon`, its reconstruction) as one NeXus/HDF5 file
//! (`runs export ID --format nexus`, `recon --format nexus`; docs/file-formats.md).
//!
//! Layout, with the NeXus base classes (NeXus NXDL reference, `NX_class` on every group):
//!
//! ```text
//! /                          @default = "entry", @creator, @file_time, @NX_class = "NXroot"
//! /entry                     NXentry, @default = "data": title, program_name (@version,
//!                            @commit), start_time, end_time (ISO 8601), command
//! /entry/data                NXdata, @signal = "counts", @axes = ["y", "x", "t"],
//!                            @y_indices = 0, @x_indices = 1, @t_indices = 2
//!   counts (rows, columns, bins) float64, @units = "counts": bin for bin the histogram.npy
//!   y, x   pixel centres on the exit face, metres from the sensor centre, @units = "m"
//!   t      time-bin centres after the pulse enters the slab, seconds, @units = "s"
//! /entry/instrument          NXinstrument: detector (NXdetector: description, x/y_pixel_size
//!                            in m, time_bin_width in s, t0 in s), source (NXsource: name,
//!                            type, probe, wavelength in m, power setpoint in percent), one
//!                            NXpositioner per other device (the stage of a scan rig)
//! /entry/sample              NXsample: thickness (d1 + d2) in m, d1, d2 in m,
//!                            refractive_index, n_outside, scene_toml (the scene.toml text)
//! /entry/increments          NXlog of the run's histogram records: time (s from the first
//!                            frame), value (photons), first_frame, frames
//! /entry/result              NXprocess (recon only): mu_s_prime, mu_a in 1/m with
//!                            *_errors (one sigma), background, background_per_bin (+ errors),
//!                            target (rows, columns), model, low_confidence_reasons
//! /entry/export_note         NXnote (run exports): export.json, the photons against the
//!                            manifest's count and the log's damage
//! /entry/provenance          NXnote: type = "application/json", data = the provenance JSON
//! ```
//!
//! Every length is in metres and every time in seconds (SI), each with its `@units`; the counts
//! keep the folder contract's axis order (y, x, t).

use std::path::Path;

use allphotons_config::ScatterScene;
use ndarray::{ArrayView2, ArrayView3};

use crate::hdf5::{s, Attr, Tree};
use crate::IoError;

/// The rig as the run's manifest records it.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Instrument {
    /// Device role (`source`, `camera`, `stage`, ...) and its identity string.
    pub devices: Vec<(String, String)>,
    /// The source's wavelength, nm.
    pub wavelength_nm: Option<f64>,
    /// The laser power setpoint, percent.
    pub power_percent: Option<f64>,
    /// The camera's frame period, s.
    pub exposure_s: Option<f64>,
    /// `tcspc` or `counting`.
    pub mode: Option<String>,
}

/// The run's histogram records, one entry per record.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Increments {
    /// Device frame counter of each record's first frame.
    pub first_frame: Vec<u64>,
    /// Frames summed into each record.
    pub frames: Vec<u64>,
    /// Photons in each record.
    pub photons: Vec<u64>,
}

/// A reconstruction to store with the measurement (`recon --format nexus`).
#[derive(Debug, Clone, PartialEq)]
pub struct ReconResult<'a> {
    /// Reduced scattering coefficient, 1/mm.
    pub mu_s_prime_per_mm: f64,
    /// Its one-sigma interval, 1/mm (None when not computed).
    pub mu_s_prime_sigma_per_mm: Option<f64>,
    /// Absorption coefficient, 1/mm.
    pub mu_a_per_mm: f64,
    /// Its one-sigma interval, 1/mm.
    pub mu_a_sigma_per_mm: Option<f64>,
    /// The background model's name (`off`, `uniform`).
    pub background: String,
    /// The fitted floor, counts per bin, with its one-sigma interval.
    pub background_per_bin: Option<(f64, Option<f64>)>,
    /// The target image (rows, columns), transmittance.
    pub target: ArrayView2<'a, f64>,
    /// The model's name.
    pub model: String,
    /// Why the result is low-confidence (empty when it is not).
    pub low_confidence_reasons: Vec<String>,
}

/// Everything one NeXus file holds.
#[derive(Debug, Clone)]
pub struct NexusFile<'a> {
    /// `/entry/title`: the run id or the folder.
    pub title: String,
    /// The histogram (rows, columns, bins).
    pub counts: ArrayView3<'a, f64>,
    /// The scene (sensor geometry, time axis, slab).
    pub scene: &'a ScatterScene,
    /// The rig.
    pub instrument: Instrument,
    /// The run's records (None for a plain measurement folder).
    pub increments: Option<Increments>,
    /// The reconstruction (recon only).
    pub result: Option<ReconResult<'a>>,
    /// Run start and end, ISO 8601 UTC (None when unknown).
    pub start_time: Option<String>,
    /// Run end.
    pub end_time: Option<String>,
    /// The provenance object of the export (or of the result), as JSON.
    pub provenance: serde_json::Value,
    /// A run export's `export.json` (photons against the manifest, the log's damage), as JSON.
    pub export_note: Option<String>,
}

const MM: f64 = 1e-3;
const PS: f64 = 1e-12;

fn units(u: &str) -> Vec<(String, Attr)> {
    vec![s("units", u)]
}

fn class(c: &str) -> Vec<(String, Attr)> {
    vec![s("NX_class", c)]
}

/// Writes `file` to `path` (see the module docs for the layout).
pub fn write_nexus(path: &Path, file: &NexusFile<'_>) -> Result<(), IoError> {
    let (ny, nx, nt) = file.counts.dim();
    if let Some((index, &value)) = file
        .counts
        .indexed_iter()
        .find(|(_, v)| !v.is_finite() || **v < 0.0)
    {
        return Err(IoError::BadValue {
            path: path.to_owned(),
            what: "histogram to write".to_owned(),
            index: format!("row {}, column {}, bin {}", index.0, index.1, index.2),
            value,
            expected: "counts must be finite and >= 0".to_owned(),
        });
    }
    let p = &file.provenance;
    let text = |k: &str| p[k].as_str().unwrap_or("unknown").to_owned();
    let mut t = Tree::new();
    t.root_attr("NX_class", Attr::Str("NXroot".into()))
        .root_attr("default", Attr::Str("entry".into()))
        .root_attr(
            "creator",
            Attr::Str(format!("{} {}", text("software"), text("version"))),
        )
        .root_attr("file_time", Attr::Str(text("utc")))
        .root_attr(
            "file_name",
            Attr::Str(
                path.file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default(),
            ),
        );
    t.group("entry", &[s("NX_class", "NXentry"), s("default", "data")]);
    t.string("entry/title", &file.title, &[]);
    t.string(
        "entry/program_name",
        &text("software"),
        &[s("version", text("version")), s("commit", text("commit"))],
    );
    let command: Vec<String> = p["command"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|v| v.as_str().map(str::to_owned))
                .collect()
        })
        .unwrap_or_default();
    t.string("entry/command", &command.join(" "), &[]);
    if let Some(start) = &file.start_time {
        t.string("entry/start_time", start, &[]);
    }
    if let Some(end) = &file.end_time {
        t.string("entry/end_time", end, &[]);
    }

    // The data and its axes.
    let sensor = &file.scene.sensor;
    let pitch_m = sensor.pixel_pitch_mm * MM;
    let centred = |n: usize| -> Vec<f64> {
        (0..n)
            .map(|i| (i as f64 - (n as f64 - 1.0) / 2.0) * pitch_m)
            .collect()
    };
    let times: Vec<f64> = (0..nt)
        .map(|k| (sensor.t0_ps + (k as f64 + 0.5) * sensor.bin_width_ps) * PS)
        .collect();
    t.group(
        "entry/data",
        &[
            s("NX_class", "NXdata"),
            s("signal", "counts"),
            (
                "axes".to_owned(),
                Attr::Strs(vec!["y".into(), "x".into(), "t".into()]),
            ),
            ("y_indices".to_owned(), Attr::I64(0)),
            ("x_indices".to_owned(), Attr::I64(1)),
            ("t_indices".to_owned(), Attr::I64(2)),
        ],
    );
    let flat: Vec<f64> = file.counts.iter().copied().collect();
    t.dataset(
        "entry/data/counts",
        &[ny, nx, nt],
        &flat,
        &[
            s("units", "counts"),
            s("long_name", "photons per pixel and time bin"),
        ],
    );
    t.dataset(
        "entry/data/y",
        &[ny],
        &centred(ny),
        &[
            s("units", "m"),
            s("long_name", "pixel centre on the exit face, row axis"),
        ],
    );
    t.dataset(
        "entry/data/x",
        &[nx],
        &centred(nx),
        &[
            s("units", "m"),
            s("long_name", "pixel centre on the exit face, column axis"),
        ],
    );
    t.dataset(
        "entry/data/t",
        &[nt],
        &times,
        &[
            s("units", "s"),
            s(
                "long_name",
                "time-bin centre after the pulse enters the slab",
            ),
        ],
    );

    // The instrument.
    let inst = &file.instrument;
    t.group("entry/instrument", &class("NXinstrument"));
    t.group("entry/instrument/detector", &class("NXdetector"));
    let identity = |role: &str| {
        inst.devices
            .iter()
            .find(|(r, _)| r == role)
            .map(|(_, id)| id.clone())
    };
    t.string(
        "entry/instrument/detector/description",
        &identity("camera").unwrap_or_else(|| "SPAD camera (not recorded)".to_owned()),
        &[],
    );
    t.scalar(
        "entry/instrument/detector/x_pixel_size",
        pitch_m,
        &units("m"),
    );
    t.scalar(
        "entry/instrument/detector/y_pixel_size",
        pitch_m,
        &units("m"),
    );
    t.scalar(
        "entry/instrument/detector/time_bin_width",
        sensor.bin_width_ps * PS,
        &units("s"),
    );
    t.scalar(
        "entry/instrument/detector/t0",
        sensor.t0_ps * PS,
        &units("s"),
    );
    if let Some(e) = inst.exposure_s {
        t.scalar("entry/instrument/detector/frame_time", e, &units("s"));
    }
    if let Some(mode) = &inst.mode {
        t.string("entry/instrument/detector/acquisition_mode", mode, &[]);
    }
    t.group("entry/instrument/source", &class("NXsource"));
    t.string(
        "entry/instrument/source/name",
        &identity("source").unwrap_or_else(|| "laser (not recorded)".to_owned()),
        &[],
    );
    t.string("entry/instrument/source/type", "Optical Laser", &[]);
    t.string("entry/instrument/source/probe", "visible light", &[]);
    if let Some(w) = inst.wavelength_nm {
        t.scalar("entry/instrument/source/wavelength", w * 1e-9, &units("m"));
    }
    if let Some(pw) = inst.power_percent {
        t.scalar(
            "entry/instrument/source/power_setpoint",
            pw,
            &units("percent"),
        );
    }
    for (role, id) in &inst.devices {
        if role == "camera" || role == "source" {
            continue;
        }
        let g = format!("entry/instrument/{}", hdf5_name(role));
        t.group(&g, &class("NXpositioner"));
        t.string(&format!("{g}/name"), id, &[]);
    }

    // The sample: the slab and its mask sheet.
    let m = &file.scene.medium;
    t.group("entry/sample", &class("NXsample"));
    t.string(
        "entry/sample/name",
        "scattering slab with a mask sheet",
        &[],
    );
    t.scalar(
        "entry/sample/thickness",
        (m.d1_mm + m.d2_mm) * MM,
        &units("m"),
    );
    t.scalar("entry/sample/d1", m.d1_mm * MM, &units("m"));
    t.scalar("entry/sample/d2", m.d2_mm * MM, &units("m"));
    t.scalar("entry/sample/refractive_index", m.n, &[]);
    t.scalar("entry/sample/n_outside", m.n_outside, &[]);
    t.string("entry/sample/scene_toml", &file.scene.to_toml_string(), &[]);

    if let Some(inc) = &file.increments {
        t.group("entry/increments", &class("NXlog"));
        let n = inc.photons.len();
        let first = inc.first_frame.first().copied().unwrap_or(0);
        let exposure = inst.exposure_s.unwrap_or(f64::NAN);
        let times: Vec<f64> = inc
            .first_frame
            .iter()
            .map(|&f| f.saturating_sub(first) as f64 * exposure)
            .collect();
        t.dataset(
            "entry/increments/time",
            &[n],
            &times,
            &[
                s("units", "s"),
                s(
                    "long_name",
                    "first frame of the record, from the run's first frame",
                ),
            ],
        );
        t.dataset(
            "entry/increments/value",
            &[n],
            &inc.photons,
            &[
                s("units", "counts"),
                s("long_name", "photons in the record"),
            ],
        );
        t.dataset("entry/increments/first_frame", &[n], &inc.first_frame, &[]);
        t.dataset("entry/increments/frames", &[n], &inc.frames, &[]);
    }

    if let Some(r) = &file.result {
        let per_m = |v: f64| v / MM;
        t.group("entry/result", &class("NXprocess"));
        t.string("entry/result/program", &text("software"), &[]);
        t.string("entry/result/model", &r.model, &[]);
        t.scalar(
            "entry/result/mu_s_prime",
            per_m(r.mu_s_prime_per_mm),
            &units("1/m"),
        );
        if let Some(sig) = r.mu_s_prime_sigma_per_mm {
            t.scalar("entry/result/mu_s_prime_errors", per_m(sig), &units("1/m"));
        }
        t.scalar("entry/result/mu_a", per_m(r.mu_a_per_mm), &units("1/m"));
        if let Some(sig) = r.mu_a_sigma_per_mm {
            t.scalar("entry/result/mu_a_errors", per_m(sig), &units("1/m"));
        }
        t.string("entry/result/background", &r.background, &[]);
        if let Some((b, sig)) = r.background_per_bin {
            t.scalar("entry/result/background_per_bin", b, &units("counts"));
            if let Some(sig) = sig {
                t.scalar(
                    "entry/result/background_per_bin_errors",
                    sig,
                    &units("counts"),
                );
            }
        }
        let (ty, tx) = r.target.dim();
        let target: Vec<f64> = r.target.iter().copied().collect();
        t.dataset(
            "entry/result/target",
            &[ty, tx],
            &target,
            &[s("long_name", "mask transmittance per pixel (y, x)")],
        );
        t.string(
            "entry/result/low_confidence_reasons",
            &r.low_confidence_reasons.join("\n"),
            &[],
        );
    }

    if let Some(note) = &file.export_note {
        t.group("entry/export_note", &class("NXnote"));
        t.string("entry/export_note/type", "application/json", &[]);
        t.string("entry/export_note/data", note, &[]);
    }
    t.group("entry/provenance", &class("NXnote"));
    t.string("entry/provenance/type", "application/json", &[]);
    t.string("entry/provenance/data", &p.to_string(), &[]);
    t.write(path)
}

/// A device role as an HDF5 link name (letters, digits and `_` kept, the rest `_`).
fn hdf5_name(role: &str) -> String {
    role.chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::Array3;

    fn scene() -> ScatterScene {
        allphotons_config::parse_scatter_scene(
            "[sensor]\npixel_pitch_mm = 1.5\nbin_width_ps = 50.0\nt0_ps = 100.0\n\
             [medium]\nn = 1.4\nd1_mm = 15.0\nd2_mm = 10.0\n",
            Path::new("scene.toml"),
        )
        .expect("a valid scene")
    }

    #[test]
    fn the_counts_read_back_bin_for_bin_with_si_axes() {
        let dir = tempfile::tempdir().unwrap();
        let counts = Array3::from_shape_fn((3, 4, 5), |(r, c, b)| (r * 100 + c * 10 + b) as f64);
        let target = ndarray::Array2::from_elem((3, 4), 0.5);
        let scene = scene();
        let path = dir.path().join("m.nxs");
        let file = NexusFile {
            title: "run-1".into(),
            counts: counts.view(),
            scene: &scene,
            instrument: Instrument {
                devices: vec![
                    ("camera".into(), "simulated SPAD".into()),
                    ("stage".into(), "Zaber X-LSM".into()),
                ],
                wavelength_nm: Some(780.0),
                power_percent: Some(50.0),
                exposure_s: Some(1e-3),
                mode: Some("tcspc".into()),
            },
            increments: Some(Increments {
                first_frame: vec![10, 110],
                frames: vec![100, 50],
                photons: vec![7, 8],
            }),
            result: Some(ReconResult {
                mu_s_prime_per_mm: 1.1,
                mu_s_prime_sigma_per_mm: Some(0.01),
                mu_a_per_mm: 0.01,
                mu_a_sigma_per_mm: None,
                background: "off".into(),
                background_per_bin: None,
                target: target.view(),
                model: "full-slab".into(),
                low_confidence_reasons: vec![],
            }),
            start_time: Some("2026-12-24T10:00:00.000Z".into()),
            end_time: None,
            export_note: None,
            provenance: serde_json::json!({"software": "allphotons", "version": "0.1.0",
                "commit": "abc", "utc": "2026-12-24T10:00:01.000Z", "command": ["allphotons", "x"]}),
        };
        write_nexus(&path, &file).unwrap();
        let h = hdf5_rust::Hdf5File::open(&path).unwrap();
        let (shape, bits) = h.read_f64("entry/data/counts").unwrap();
        assert_eq!(shape, vec![3, 4, 5]);
        let got: Vec<f64> = bits.into_iter().map(f64::from_bits).collect();
        assert_eq!(got, counts.iter().copied().collect::<Vec<_>>());
        let axis = |name: &str| -> Vec<f64> {
            let (_, b) = h.read_f64(name).unwrap();
            b.into_iter().map(f64::from_bits).collect()
        };
        // Pixel centres 1.5 mm apart about the sensor centre; bin centres 100 + 25 + 50 k ps.
        let x = axis("entry/data/x");
        for (got, want) in x.iter().zip([-2.25e-3, -0.75e-3, 0.75e-3, 2.25e-3]) {
            assert!((got - want).abs() < 1e-15, "{x:?}");
        }
        let t = axis("entry/data/t");
        assert!(
            (t[0] - 125e-12).abs() < 1e-24 && (t[4] - 325e-12).abs() < 1e-24,
            "{t:?}"
        );
        assert_eq!(h.read_attr_str("entry/data/t", "units").unwrap(), "s");
        assert_eq!(h.read_attr_str("entry/data/x", "units").unwrap(), "m");
        assert_eq!(axis("entry/sample/thickness"), vec![0.025]);
        assert_eq!(axis("entry/instrument/source/wavelength"), vec![780e-9]);
        assert_eq!(axis("entry/increments/time"), vec![0.0, 0.1]);
        assert_eq!(h.read_u64("entry/increments/value").unwrap().1, vec![7, 8]);
        let mu = axis("entry/result/mu_s_prime")[0];
        assert!((mu - 1100.0).abs() < 1e-9, "{mu}");
        let groups = h.list_groups();
        for g in ["entry/instrument/stage", "entry/provenance", "entry/result"] {
            assert!(groups.iter().any(|x| x == g), "{g} in {groups:?}");
        }
    }

    #[test]
    fn negative_counts_are_refused_naming_the_bin() {
        let dir = tempfile::tempdir().unwrap();
        let mut counts = Array3::zeros((2, 2, 2));
        counts[[1, 0, 1]] = -1.0;
        let scene = scene();
        let file = NexusFile {
            title: "x".into(),
            counts: counts.view(),
            scene: &scene,
            instrument: Instrument::default(),
            increments: None,
            result: None,
            start_time: None,
            end_time: None,
            provenance: serde_json::json!({}),
            export_note: None,
        };
        let e = write_nexus(&dir.path().join("m.nxs"), &file).unwrap_err();
        assert!(e.to_string().contains("row 1, column 0, bin 1"), "{e}");
        assert!(!dir.path().join("m.nxs").exists());
    }
}
