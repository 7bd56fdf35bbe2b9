//! `allphotons._native`: the extension module under the Python package `allphotons`
//! (python/allphotons/). Each function is a thin door into the engine: the same functions that
//! `allphotons recon`, `allphotons localize` and `runs export` call
//! (`engine::report::{fit_measurement, result_document, result_images}`,
//! `engine::cases::{case_from_parts, localize_case}`, `RunStore::histogram`,
//! `engine::scan::{read_setup, read_points}`), so the numbers are the command line's. Arrays come
//! in as NumPy float64 and go out as NumPy float64; documents go out as dicts, field for field
//! the JSON the command line writes. Bad input raises `allphotons.Error` (a `ValueError`) with
//! the engine's message, which names the file, key or array at fault.

use std::fmt::Display;
use std::path::{Path, PathBuf};
use std::time::Instant;

use allphotons_engine::cases::{case_from_parts, localize_case, LocalizeMethod};
use allphotons_engine::report::{
    fit_measurement, fit_measurement_auto, result_document, result_images, Sources,
};
use allphotons_engine::scan::{point_image_path, read_points, read_setup, REPORT_FILE};
use allphotons_engine::scatter_setup::ReconModel;
use allphotons_files::folder::measurement_from_parts;
use allphotons_files::npy;
use allphotons_files::provenance::Provenance;
use allphotons_recon::scatter::{Background, ModelKind, Settings, Weights};
use allphotons_runstore::{RunStore, RunStoreError};
use ndarray::{Array2, Array3};
use numpy::{IntoPyArray, PyReadonlyArray2, PyReadonlyArray3};
use pyo3::create_exception;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyDict, PyList};
use serde_json::{json, Value};

create_exception!(
    allphotons,
    Error,
    PyValueError,
    "Bad input or a failed reconstruction; the message names the file, key or array at fault."
);

fn fail(e: impl Display) -> PyErr {
    Error::new_err(e.to_string())
}

/// What stands for the histogram and image arrays in messages and in the provenance.
const HISTOGRAM_NAME: &str = "<histogram array>";
const IMAGE_NAME: &str = "<image array>";
const SCENE_TEXT_NAME: &str = "<scene text>";

/// The scene's text, the name that stands for it in messages, and the files read for it.
fn scene_source(
    text: Option<String>,
    file: Option<PathBuf>,
) -> PyResult<(String, PathBuf, Vec<PathBuf>)> {
    match (text, file) {
        (Some(text), None) => Ok((text, PathBuf::from(SCENE_TEXT_NAME), Vec::new())),
        (None, Some(file)) => match std::fs::read_to_string(&file) {
            Ok(text) => Ok((text, file.clone(), vec![file])),
            Err(e) => Err(fail(format!(
                "{}: cannot read the scene file: {e}",
                file.display()
            ))),
        },
        _ => Err(fail(
            "give the scene either as scene.toml text (a str) or as a path to the file",
        )),
    }
}

/// A JSON document as Python objects (dict, list, str, int, float, bool, None).
fn to_py<'py>(py: Python<'py>, v: &Value) -> PyResult<Bound<'py, PyAny>> {
    Ok(match v {
        Value::Null => py.None().into_bound(py),
        Value::Bool(b) => PyBool::new(py, *b).to_owned().into_any(),
        Value::Number(n) => {
            if let Some(i) = n.as_i64() {
                i.into_pyobject(py)?.into_any()
            } else if let Some(u) = n.as_u64() {
                u.into_pyobject(py)?.into_any()
            } else {
                n.as_f64().unwrap_or(f64::NAN).into_pyobject(py)?.into_any()
            }
        }
        Value::String(s) => s.into_pyobject(py)?.into_any(),
        Value::Array(a) => {
            let list = PyList::empty(py);
            for x in a {
                list.append(to_py(py, x)?)?;
            }
            list.into_any()
        }
        Value::Object(o) => {
            let dict = PyDict::new(py);
            for (k, x) in o {
                dict.set_item(k, to_py(py, x)?)?;
            }
            dict.into_any()
        }
    })
}

fn to_dict<'py>(py: Python<'py>, v: &Value) -> PyResult<Bound<'py, PyDict>> {
    Ok(to_py(py, v)?.downcast_into::<PyDict>()?)
}

/// The bytes of an array in C order, little-endian float64 (what its SHA-256 is taken of in the
/// provenance: the same bytes `numpy.ascontiguousarray(a, "<f8").tobytes()` gives).
fn le_bytes<'a>(values: impl Iterator<Item = &'a f64>) -> Vec<u8> {
    values.flat_map(|v| v.to_le_bytes()).collect()
}

/// The model of a name (`full-slab`, `thesis`, `perforated-sheet`; `auto` is handled apart).
fn model_named(name: &str) -> PyResult<ReconModel> {
    match ModelKind::from_name(name) {
        Some(model) => Ok(ReconModel {
            model,
            ..ReconModel::default()
        }),
        None => Err(fail(format!(
            "model: unknown model {name:?}; one of full-slab, thesis, perforated-sheet, auto"
        ))),
    }
}

/// The settings `recon` uses with no method flags, with `--background` and `--weights`.
fn settings_for(background: Option<&str>, weights: Option<&str>) -> PyResult<Settings> {
    let mut s = Settings::default();
    if let Some(b) = background {
        s.background = Background::from_name(b).ok_or_else(|| {
            fail(format!(
                "background: unknown floor {b:?}; one of off, uniform"
            ))
        })?;
    }
    if let Some(w) = weights {
        s.weights = Weights::from_name(w).ok_or_else(|| {
            fail(format!(
                "weights: unknown rule {w:?}; one of relative, thesis, discrepancy, sure"
            ))
        })?;
    }
    Ok(s)
}

/// `allphotons.reconstruct`: the measurement's result document as `recon` writes result.json
/// (`files` empty: nothing is written), with the images as arrays.
#[pyfunction]
#[pyo3(signature = (histogram, scene_text, scene_file, base_dir, model, background, weights))]
fn reconstruct<'py>(
    py: Python<'py>,
    histogram: PyReadonlyArray3<'py, f64>,
    scene_text: Option<String>,
    scene_file: Option<PathBuf>,
    base_dir: PathBuf,
    model: String,
    background: Option<String>,
    weights: Option<String>,
) -> PyResult<Bound<'py, PyDict>> {
    let histogram: Array3<f64> = histogram.as_array().to_owned();
    let (text, scene_name, files) = scene_source(scene_text, scene_file)?;
    let settings = settings_for(background.as_deref(), weights.as_deref())?;
    let request = json!({
        "function": "allphotons.reconstruct",
        "scene": scene_name.display().to_string(),
        "histogram_shape": histogram.shape(),
        "model": model,
        "background": background,
        "weights": weights,
    });
    let (result, images) = py
        .allow_threads(|| -> Result<_, String> {
            let hist_bytes = le_bytes(histogram.iter());
            let m = measurement_from_parts(
                &base_dir,
                &text,
                &scene_name,
                histogram,
                Path::new(HISTOGRAM_NAME),
                files,
            )
            .map_err(|e| e.to_string())?;
            let src = Sources {
                scene: &scene_name,
                histogram: Path::new(HISTOGRAM_NAME),
            };
            let f = if model == "auto" {
                fit_measurement_auto(&m, src, &ReconModel::default(), &settings)
            } else {
                let model = model_named(&model).map_err(|e| e.to_string())?;
                fit_measurement(&m, src, &model, &settings)
            }
            .map_err(|e| e.to_string())?;
            let mut provenance = Provenance::capture().with_request(request);
            for file in &m.files {
                provenance.add_input(file).map_err(|e| e.to_string())?;
            }
            provenance.add_bytes(HISTOGRAM_NAME, &hist_bytes);
            let result =
                result_document(&m, &f, &[], &provenance, &[]).map_err(|e| e.to_string())?;
            let images = result_images(&m, &f).map_err(|e| e.to_string())?;
            Ok((result, images))
        })
        .map_err(fail)?;
    let d = to_dict(py, &result)?;
    d.set_item("target", images.target.into_pyarray(py))?;
    d.set_item("target_raw", images.target_raw.into_pyarray(py))?;
    d.set_item("time_averaged", images.time_averaged.into_pyarray(py))?;
    d.set_item("early", images.early.into_pyarray(py))?;
    Ok(d)
}

/// `allphotons.localize`: the tags of a relay-wall image as `localize` writes result.json,
/// with the fitted model image as an array.
#[pyfunction]
#[pyo3(signature = (image, scene_text, scene_file, base_dir, method, max_tags, seed))]
fn localize<'py>(
    py: Python<'py>,
    image: PyReadonlyArray2<'py, f64>,
    scene_text: Option<String>,
    scene_file: Option<PathBuf>,
    base_dir: PathBuf,
    method: String,
    max_tags: usize,
    seed: u64,
) -> PyResult<Bound<'py, PyDict>> {
    let image: Array2<f64> = image.as_array().to_owned();
    let (rows, cols) = image.dim();
    let (text, scene_name, files) = scene_source(scene_text, scene_file)?;
    let Some(which) = LocalizeMethod::from_name(&method) else {
        return Err(fail(format!(
            "method: unknown method {method:?}; one of parametric, omp, nnls"
        )));
    };
    let request = json!({
        "function": "allphotons.localize",
        "wall": scene_name.display().to_string(),
        "image_shape": [rows, cols],
        "method": method,
        "max_tags": max_tags,
        "seed": seed,
    });
    let (result, model) = py
        .allow_threads(|| -> Result<_, String> {
            let started = Instant::now();
            let image_bytes = le_bytes(image.iter());
            let case = case_from_parts(
                &base_dir,
                &text,
                &scene_name,
                image,
                Path::new(IMAGE_NAME),
                files,
            )
            .map_err(|e| e.to_string())?;
            let l =
                localize_case(&case, which, max_tags, seed, started).map_err(|e| e.to_string())?;
            let mut result = l.result;
            let mut provenance = Provenance::capture().with_request(request);
            for file in &case.files {
                provenance.add_input(file).map_err(|e| e.to_string())?;
            }
            provenance.add_bytes(IMAGE_NAME, &image_bytes);
            result["provenance"] = provenance.to_json();
            let model = Array2::from_shape_vec((rows, cols), l.model).map_err(|e| e.to_string())?;
            Ok((result, model))
        })
        .map_err(fail)?;
    let d = to_dict(py, &result)?;
    d.set_item("model_image", model.into_pyarray(py))?;
    Ok(d)
}

/// `allphotons.load_run`: run `id` of the store at `store`, summed as `runs export` sums it,
/// and a photon-mode run's detections as `runs export --format photon-hdf5` reads them
/// (`RunStore::photons`, the one reader of photon records), else `detections` None.
#[pyfunction]
fn load_run<'py>(py: Python<'py>, store: PathBuf, id: String) -> PyResult<Bound<'py, PyDict>> {
    let (run, photons) = py
        .allow_threads(|| {
            let store = RunStore::new(store);
            let run = store.histogram(&id)?;
            let photons = match store.photons(&id) {
                Ok(p) => Some(p),
                Err(RunStoreError::NoPhotons(_)) => None,
                Err(e) => return Err(e),
            };
            Ok::<_, RunStoreError>((run, photons))
        })
        .map_err(fail)?;
    let d = PyDict::new(py);
    d.set_item("run_id", &run.manifest.run_id)?;
    let manifest = serde_json::to_value(&run.manifest).map_err(fail)?;
    d.set_item("manifest", to_py(py, &manifest)?)?;
    d.set_item("photons", run.photons)?;
    d.set_item("histogram_records", run.histogram_records)?;
    let note = serde_json::to_value(&run.note).map_err(fail)?;
    d.set_item("export_note", to_py(py, &note)?)?;
    d.set_item("histogram", run.histogram.into_pyarray(py))?;
    match photons {
        None => d.set_item("detections", py.None())?,
        Some(p) => {
            let det = PyDict::new(py);
            det.set_item("rows", p.rows)?;
            det.set_item("cols", p.cols)?;
            det.set_item("codes", p.codes)?;
            det.set_item("count", p.pixel.len())?;
            det.set_item("records", p.batches)?;
            det.set_item("in_window", p.histogram_photons)?;
            det.set_item("pixel", p.pixel.into_pyarray(py))?;
            det.set_item("code", p.code.into_pyarray(py))?;
            det.set_item("frame", p.frame.into_pyarray(py))?;
            det.set_item("flags", p.flags.into_pyarray(py))?;
            d.set_item("detections", det)?;
        }
    }
    Ok(d)
}

/// `allphotons.load_scan`: a scan folder's setup (`scan.json`), every recorded point with its
/// counted image, and the report once the scan is complete (else None).
#[pyfunction]
fn load_scan<'py>(py: Python<'py>, dir: PathBuf) -> PyResult<Bound<'py, PyDict>> {
    let (setup, points, report) = py
        .allow_threads(|| -> Result<_, String> {
            let setup = read_setup(&dir).map_err(|e| e.to_string())?;
            let mut points = Vec::new();
            for p in read_points(&dir).map_err(|e| e.to_string())? {
                let path = point_image_path(&dir, p.point, p.repeat);
                let image = npy::read_array2(&path, "point image").map_err(|e| e.to_string())?;
                points.push((serde_json::to_value(&p).map_err(|e| e.to_string())?, image));
            }
            let report_path = dir.join(REPORT_FILE);
            let report = match std::fs::read_to_string(&report_path) {
                Ok(text) => Some(
                    serde_json::from_str::<Value>(&text)
                        .map_err(|e| format!("{}: not valid JSON: {e}", report_path.display()))?,
                ),
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
                Err(e) => return Err(format!("{}: cannot read: {e}", report_path.display())),
            };
            let setup = serde_json::to_value(&setup).map_err(|e| e.to_string())?;
            Ok((setup, points, report))
        })
        .map_err(fail)?;
    let d = PyDict::new(py);
    d.set_item(
        "id",
        dir.file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
    )?;
    d.set_item("setup", to_py(py, &setup)?)?;
    let list = PyList::empty(py);
    for (p, image) in points {
        let pd = to_dict(py, &p)?;
        pd.set_item("image", image.into_pyarray(py))?;
        list.append(pd)?;
    }
    d.set_item("points", list)?;
    d.set_item(
        "report",
        match &report {
            Some(r) => to_py(py, r)?,
            None => py.None().into_bound(py),
        },
    )?;
    Ok(d)
}

/// The extension module.
#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("Error", m.py().get_type::<Error>())?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_function(wrap_pyfunction!(reconstruct, m)?)?;
    m.add_function(wrap_pyfunction!(localize, m)?)?;
    m.add_function(wrap_pyfunction!(load_run, m)?)?;
    m.add_function(wrap_pyfunction!(load_scan, m)?)?;
    Ok(())
}
