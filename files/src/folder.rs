//! Measurement folders (docs/design.md section 5): `scene.toml` + `histogram.npy` + the files the
//! scene refers to, and masks as `.npy` or `.png`.

use std::fs;
use std::io::BufReader;
use std::path::{Path, PathBuf};

use allphotons_config::{parse_scatter_scene, Illumination, Irf, ScatterScene};
use ndarray::{Array1, Array2, Array3, ArrayView2, ArrayView3};

use super::npy::{index_name, read_array1, read_array2, read_histogram, write_npy};
use super::IoError;

/// The scene file's name inside a measurement folder.
pub const SCENE_FILE: &str = "scene.toml";
/// The histogram's file name inside a measurement folder.
pub const HISTOGRAM_FILE: &str = "histogram.npy";

/// A loaded and checked through-scattering measurement folder.
#[derive(Debug, Clone)]
pub struct Measurement {
    /// The folder it was loaded from.
    pub dir: PathBuf,
    /// The validated scene.
    pub scene: ScatterScene,
    /// Counts, shape (rows, columns, time bins) = (y, x, t).
    pub histogram: Array3<f64>,
    /// The measured IRF when `scene.toml` names one (`sensor.irf`).
    pub irf: Option<Array1<f64>>,
    /// The illumination pattern when `illumination.kind = "image"`, shape (rows, columns).
    pub illumination_image: Option<Array2<f64>>,
    /// Legal but unusual findings, each naming its file, for the operator.
    pub warnings: Vec<String>,
    /// Every file read, in the order read (for the result's provenance).
    pub files: Vec<PathBuf>,
}

/// Loads a measurement folder, checking every file it refers to.
///
/// Reads `scene.toml` and `histogram.npy`, then the IRF and illumination image the scene
/// names (relative to the folder). The illumination image must have the histogram's (rows,
/// columns); the IRF must be 1-D, non-negative and have a positive sum.
pub fn load_measurement(dir: &Path) -> Result<Measurement, IoError> {
    if dir.is_file() {
        return Err(IoError::Invalid {
            path: dir.to_owned(),
            message: format!(
                "is a file; pass the measurement folder that holds {SCENE_FILE} and \
                 {HISTOGRAM_FILE}"
            ),
        });
    }
    if !dir.is_dir() {
        return Err(IoError::Missing {
            path: dir.to_owned(),
            needed: format!(
                "expected a measurement folder holding {SCENE_FILE} and {HISTOGRAM_FILE}"
            ),
        });
    }
    let scene_path = dir.join(SCENE_FILE);
    let text = fs::read_to_string(&scene_path).map_err(|e| {
        IoError::reading(
            scene_path.clone(),
            e,
            "a measurement folder needs scene.toml ([sensor], [medium], [illumination]) \
             next to histogram.npy",
        )
    })?;
    let histogram_path = dir.join(HISTOGRAM_FILE);
    let scene = parse_scatter_scene(&text, &scene_path).map_err(IoError::Scene)?;
    let histogram = read_histogram(&histogram_path)?;
    let files = vec![scene_path.clone(), histogram_path.clone()];
    complete(dir, scene, &scene_path, histogram, &histogram_path, files)
}

/// A measurement given in memory (the Python package's `reconstruct`): the scene's text, with
/// `scene_path` naming it in messages (the file it came from, or a stand-in), and a histogram
/// (rows, columns, time bins) named `histogram_name` in messages, checked as a folder's are;
/// files the scene names (IRF, illumination image) are read relative to `dir`. `files` lists
/// what was read from disk (the scene's file first, when it came from one).
pub fn measurement_from_parts(
    dir: &Path,
    scene_text: &str,
    scene_path: &Path,
    histogram: Array3<f64>,
    histogram_name: &Path,
    files: Vec<PathBuf>,
) -> Result<Measurement, IoError> {
    let scene = parse_scatter_scene(scene_text, scene_path).map_err(IoError::Scene)?;
    super::npy::check_histogram(histogram_name, &histogram)?;
    complete(dir, scene, scene_path, histogram, histogram_name, files)
}

/// The checks and files after the scene and histogram: the warnings, the IRF and the
/// illumination image the scene names (relative to `dir`).
fn complete(
    dir: &Path,
    scene: ScatterScene,
    scene_path: &Path,
    histogram: Array3<f64>,
    histogram_path: &Path,
    mut files: Vec<PathBuf>,
) -> Result<Measurement, IoError> {
    let mut warnings: Vec<String> = scene
        .warnings()
        .iter()
        .map(|w| format!("{}: {w}", scene_path.display()))
        .collect();
    let (rows, columns, bins) = histogram.dim();
    if histogram.sum() == 0.0 {
        warnings.push(format!(
            "{}: the histogram holds no photons",
            histogram_path.display()
        ));
    }

    let irf = match &scene.sensor.irf {
        Irf::File(name) => {
            let path = dir.join(name);
            files.push(path.clone());
            let irf = read_array1(&path, "IRF")?;
            if irf.sum() <= 0.0 {
                return Err(IoError::Invalid {
                    path,
                    message: "IRF sums to 0; it must hold the measured instrument response \
                              (non-negative, positive sum), or set sensor.irf_fwhm_ps instead"
                        .to_owned(),
                });
            }
            if irf.len() > bins {
                warnings.push(format!(
                    "{}: the IRF has {} bins, more than the histogram's {bins}",
                    path.display(),
                    irf.len()
                ));
            }
            Some(irf)
        }
        _ => None,
    };

    let illumination_image = match &scene.illumination {
        Illumination::Image { file } => {
            let path = dir.join(file);
            files.push(path.clone());
            let image = read_array2(&path, "illumination image")?;
            if image.dim() != (rows, columns) {
                return Err(IoError::Shape {
                    path,
                    what: "illumination image".to_owned(),
                    expected: format!(
                        "shape [{rows}, {columns}], the (rows, columns) of {HISTOGRAM_FILE}"
                    ),
                    shape: image.shape().to_vec(),
                });
            }
            Some(image)
        }
        _ => None,
    };

    Ok(Measurement {
        dir: dir.to_owned(),
        scene,
        histogram,
        irf,
        illumination_image,
        warnings,
        files,
    })
}

/// Writes a measurement folder: `scene.toml`, `histogram.npy` and extra 2-D arrays such as
/// `("mask.npy", mask.view())` (`.npy` is appended to a name without it).
///
/// Everything is checked before anything is written; the folder is created if needed and
/// `scene.toml` is written last, so a folder with a scene file is complete.
pub fn write_measurement(
    dir: &Path,
    scene: &ScatterScene,
    histogram: ArrayView3<'_, f64>,
    extra_arrays: &[(&str, ArrayView2<'_, f64>)],
) -> Result<(), IoError> {
    let histogram_path = dir.join(HISTOGRAM_FILE);
    if let Some((index, &value)) = histogram
        .indexed_iter()
        .find(|(_, v)| !v.is_finite() || **v < 0.0)
    {
        let (r, c, t) = index;
        return Err(IoError::BadValue {
            path: histogram_path,
            what: "histogram to write".to_owned(),
            index: index_name(&[r, c, t], &["row", "column", "bin"]),
            value,
            expected: "counts must be finite and >= 0".to_owned(),
        });
    }
    let mut extra_paths = Vec::with_capacity(extra_arrays.len());
    for (name, _) in extra_arrays {
        let file = if name.ends_with(".npy") {
            (*name).to_owned()
        } else {
            format!("{name}.npy")
        };
        let plain = Path::new(&file).file_name() == Some(file.as_ref());
        if !plain || file == HISTOGRAM_FILE || file == ".npy" {
            return Err(IoError::Invalid {
                path: dir.join(&file),
                message: format!(
                    "extra array name {name:?} must be a plain file name other than \
                     {HISTOGRAM_FILE}, e.g. \"mask.npy\""
                ),
            });
        }
        extra_paths.push(dir.join(file));
    }

    fs::create_dir_all(dir).map_err(|e| IoError::writing(dir.to_owned(), e))?;
    for (path, (_, array)) in extra_paths.iter().zip(extra_arrays) {
        write_npy(path, array)?;
    }
    write_npy(&histogram_path, &histogram)?;
    let scene_path = dir.join(SCENE_FILE);
    fs::write(&scene_path, scene.to_toml_string()).map_err(|e| IoError::writing(scene_path, e))
}

/// Reads a mask with values in [0, 1] (0 = opaque, 1 = clear) from a 2-D `.npy` or a PNG.
///
/// A `.npy` must already hold values in [0, 1]. A PNG may be grayscale or RGB(A), 1 to 16
/// bits or palette; gray levels are divided by the largest level (RGB is turned into
/// luminance with Rec. 709 weights) and alpha is ignored.
pub fn load_mask(path: &Path) -> Result<Array2<f64>, IoError> {
    let extension = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    match extension.as_deref() {
        Some("npy") => {
            let mask = read_array2(path, "mask")?;
            if let Some(((r, c), &value)) = mask.indexed_iter().find(|(_, v)| **v > 1.0) {
                return Err(IoError::BadValue {
                    path: path.to_owned(),
                    what: "mask".to_owned(),
                    index: index_name(&[r, c], &["row", "column"]),
                    value,
                    expected: "mask values must be in [0, 1] (0 = opaque, 1 = clear); divide \
                               by the maximum"
                        .to_owned(),
                });
            }
            Ok(mask)
        }
        Some("png") => read_png_mask(path),
        _ => Err(IoError::Invalid {
            path: path.to_owned(),
            message: "a mask must be a 2-D .npy or a .png file; rename or convert it".to_owned(),
        }),
    }
}

fn read_png_mask(path: &Path) -> Result<Array2<f64>, IoError> {
    let format_error = |e: ::png::DecodingError| IoError::Format {
        path: path.to_owned(),
        format: ".png",
        reason: e.to_string(),
        hint: "save the mask as an 8- or 16-bit grayscale or RGB PNG",
    };
    let file = fs::File::open(path).map_err(|e| {
        IoError::reading(
            path.to_owned(),
            e,
            "expected the mask as a .png or .npy file",
        )
    })?;
    let mut decoder = ::png::Decoder::new(BufReader::new(file));
    decoder.set_transformations(::png::Transformations::EXPAND);
    let mut reader = decoder.read_info().map_err(format_error)?;
    let mut buffer = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buffer).map_err(format_error)?;
    let samples = info.color_type.samples();
    let sixteen = info.bit_depth == ::png::BitDepth::Sixteen;
    let (bytes, max) = if sixteen { (2, 65535.0) } else { (1, 255.0) };
    let gray = matches!(
        info.color_type,
        ::png::ColorType::Grayscale | ::png::ColorType::GrayscaleAlpha
    );
    let (width, height) = (info.width as usize, info.height as usize);
    Ok(Array2::from_shape_fn((height, width), |(r, c)| {
        let pixel = r * info.line_size + c * samples * bytes;
        let sample = |k: usize| {
            let at = pixel + k * bytes;
            if sixteen {
                f64::from(u16::from_be_bytes([buffer[at], buffer[at + 1]]))
            } else {
                f64::from(buffer[at])
            }
        };
        let level = if gray {
            sample(0)
        } else {
            0.2126 * sample(0) + 0.7152 * sample(1) + 0.0722 * sample(2)
        };
        (level / max).clamp(0.0, 1.0)
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use allphotons_config::{Medium, Sensor};
    use ndarray::Array3;

    fn scene(illumination: Illumination, irf: Irf) -> ScatterScene {
        let text = "[sensor]\npixel_pitch_mm = 1.5\nbin_width_ps = 50.0\n\
                    [medium]\nn = 1.4\nd1_mm = 15.0\nd2_mm = 15.0\n";
        let mut s = parse_scatter_scene(text, Path::new("scene.toml")).unwrap();
        s.illumination = illumination;
        s.sensor.irf = irf;
        s
    }

    fn histogram() -> Array3<f64> {
        Array3::from_shape_fn((4, 5, 6), |(r, c, t)| (r + c + t) as f64)
    }

    #[test]
    fn write_then_load_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        let folder = dir.path().join("run1");
        let s = scene(
            Illumination::Image {
                file: "illumination.npy".into(),
            },
            Irf::File("irf.npy".into()),
        );
        let mask = Array2::from_elem((4, 5), 0.5);
        let illumination = Array2::from_elem((4, 5), 2.0);
        write_measurement(
            &folder,
            &s,
            histogram().view(),
            &[
                ("mask.npy", mask.view()),
                ("illumination", illumination.view()),
            ],
        )
        .unwrap();
        write_npy(&folder.join("irf.npy"), &Array1::from(vec![0.0, 1.0, 0.5])).unwrap();
        let m = load_measurement(&folder).unwrap();
        assert_eq!(m.dir, folder);
        assert_eq!(m.scene, s);
        assert_eq!(m.histogram, histogram());
        assert_eq!(m.irf, Some(Array1::from(vec![0.0, 1.0, 0.5])));
        assert_eq!(m.illumination_image, Some(illumination));
        assert!(m.warnings.is_empty(), "{:?}", m.warnings);
        assert_eq!(load_mask(&folder.join("mask.npy")).unwrap(), mask);
    }

    #[test]
    fn missing_scene_toml_is_named() {
        let dir = tempfile::tempdir().unwrap();
        write_npy(&dir.path().join(HISTOGRAM_FILE), &histogram()).unwrap();
        let shown = load_measurement(dir.path()).unwrap_err().to_string();
        let expected = format!(
            "{} not found; a measurement folder needs scene.toml",
            dir.path().join("scene.toml").display()
        );
        assert!(shown.starts_with(&expected), "{shown}");
        assert!(!shown.ends_with('.'), "{shown}");
        let shown = load_measurement(&dir.path().join("absent"))
            .unwrap_err()
            .to_string();
        assert!(
            shown.contains("absent not found; expected a measurement folder"),
            "{shown}"
        );
    }

    #[test]
    fn missing_histogram_and_bad_scene_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let s = scene(Illumination::Uniform, Irf::None);
        fs::write(dir.path().join(SCENE_FILE), s.to_toml_string()).unwrap();
        let shown = load_measurement(dir.path()).unwrap_err().to_string();
        assert!(shown.contains("histogram.npy not found"), "{shown}");
        fs::write(dir.path().join(SCENE_FILE), "[medium]\nn = 0.5\n").unwrap();
        let shown = load_measurement(dir.path()).unwrap_err().to_string();
        assert!(
            shown.contains("scene.toml: medium.n: must be >= 1"),
            "{shown}"
        );
        assert!(
            shown.contains("scene.toml: sensor.pixel_pitch_mm: missing"),
            "{shown}"
        );
    }

    #[test]
    fn illumination_image_of_wrong_shape_is_rejected() {
        let dir = tempfile::tempdir().unwrap();
        let s = scene(
            Illumination::Image {
                file: "ill.npy".into(),
            },
            Irf::None,
        );
        let wrong = Array2::from_elem((5, 4), 1.0);
        write_measurement(
            dir.path(),
            &s,
            histogram().view(),
            &[("ill.npy", wrong.view())],
        )
        .unwrap();
        let shown = load_measurement(dir.path()).unwrap_err().to_string();
        assert!(
            shown.ends_with("ill.npy: illumination image: expected shape [4, 5], the (rows, columns) of histogram.npy, got shape [5, 4]"),
            "{shown}"
        );
    }

    #[test]
    fn irf_must_be_1d_nonnegative_with_positive_sum() {
        let dir = tempfile::tempdir().unwrap();
        let s = scene(Illumination::Uniform, Irf::File("irf.npy".into()));
        write_measurement(dir.path(), &s, histogram().view(), &[]).unwrap();
        let irf = dir.path().join("irf.npy");
        let shown = load_measurement(dir.path()).unwrap_err().to_string();
        assert!(shown.contains("irf.npy not found"), "{shown}");
        write_npy(&irf, &Array2::<f64>::ones((2, 2))).unwrap();
        let shown = load_measurement(dir.path()).unwrap_err().to_string();
        assert!(
            shown.contains("IRF: expected 1 axis (time bins), got shape [2, 2]"),
            "{shown}"
        );
        write_npy(&irf, &Array1::from(vec![1.0, -0.5])).unwrap();
        let shown = load_measurement(dir.path()).unwrap_err().to_string();
        assert!(shown.contains("IRF: value -0.5 at [bin 1]"), "{shown}");
        write_npy(&irf, &Array1::<f64>::zeros(3)).unwrap();
        let shown = load_measurement(dir.path()).unwrap_err().to_string();
        assert!(shown.contains("IRF sums to 0"), "{shown}");
    }

    #[test]
    fn warnings_name_their_file() {
        let dir = tempfile::tempdir().unwrap();
        let mut s = scene(Illumination::Uniform, Irf::None);
        s.medium.n_outside = 1.6;
        write_measurement(dir.path(), &s, Array3::zeros((2, 2, 3)).view(), &[]).unwrap();
        let m = load_measurement(dir.path()).unwrap();
        assert_eq!(m.warnings.len(), 2, "{:?}", m.warnings);
        assert!(m.warnings[0].contains("scene.toml: medium.n_outside: 1.6 is larger"));
        assert!(m.warnings[1].contains("histogram.npy: the histogram holds no photons"));
    }

    #[test]
    fn write_rejects_bad_input_and_writes_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let folder = dir.path().join("out");
        let s = scene(Illumination::Uniform, Irf::None);
        let mut h = histogram();
        h[[0, 1, 2]] = f64::NAN;
        let shown = write_measurement(&folder, &s, h.view(), &[])
            .unwrap_err()
            .to_string();
        assert!(
            shown.contains("value NaN at [row 0, column 1, bin 2]"),
            "{shown}"
        );
        let m = Array2::zeros((4, 5));
        for name in ["../mask.npy", "histogram.npy", "sub/mask"] {
            let err = write_measurement(&folder, &s, histogram().view(), &[(name, m.view())]);
            assert!(
                err.unwrap_err().to_string().contains("plain file name"),
                "{name}"
            );
        }
        assert!(!folder.exists());
    }

    #[test]
    fn masks_from_png_of_every_depth_and_colour() {
        let dir = tempfile::tempdir().unwrap();
        let write_png = |name: &str, color, depth, data: &[u8]| {
            let path = dir.path().join(name);
            let file = fs::File::create(&path).unwrap();
            let mut encoder = ::png::Encoder::new(std::io::BufWriter::new(file), 2, 1);
            encoder.set_color(color);
            encoder.set_depth(depth);
            encoder
                .write_header()
                .unwrap()
                .write_image_data(data)
                .unwrap();
            path
        };
        use ::png::{BitDepth, ColorType};
        let g8 = write_png("g8.png", ColorType::Grayscale, BitDepth::Eight, &[0, 255]);
        let g16 = write_png(
            "g16.png",
            ColorType::Grayscale,
            BitDepth::Sixteen,
            &[0, 0, 0xff, 0xff],
        );
        let rgb = write_png(
            "rgb.png",
            ColorType::Rgb,
            BitDepth::Eight,
            &[0, 0, 0, 255, 255, 255],
        );
        let rgba16 = write_png(
            "rgba16.png",
            ColorType::Rgba,
            BitDepth::Sixteen,
            &[0, 0, 0, 0, 0, 0, 0, 0, 255, 255, 255, 255, 255, 255, 0, 0],
        );
        for path in [g8, g16, rgb, rgba16] {
            let mask = load_mask(&path).unwrap();
            assert_eq!(mask.dim(), (1, 2), "{}", path.display());
            assert!((mask[[0, 0]] - 0.0).abs() < 1e-12, "{}", path.display());
            assert!((mask[[0, 1]] - 1.0).abs() < 1e-12, "{}", path.display());
        }
        let half = write_png(
            "half.png",
            ColorType::Grayscale,
            BitDepth::Eight,
            &[51, 102],
        );
        let mask = load_mask(&half).unwrap();
        assert!((mask[[0, 0]] - 0.2).abs() < 1e-12 && (mask[[0, 1]] - 0.4).abs() < 1e-12);
    }

    #[test]
    fn bad_masks_are_rejected() {
        let dir = tempfile::tempdir().unwrap();
        let npy = dir.path().join("m.npy");
        write_npy(&npy, &Array2::from_elem((2, 2), 255.0)).unwrap();
        let shown = load_mask(&npy).unwrap_err().to_string();
        assert!(
            shown.contains("mask: value 255 at [row 0, column 0]; mask values must be in [0, 1]"),
            "{shown}"
        );
        let txt = dir.path().join("m.txt");
        let shown = load_mask(&txt).unwrap_err().to_string();
        assert!(shown.contains("must be a 2-D .npy or a .png"), "{shown}");
        let png = dir.path().join("m.png");
        fs::write(&png, b"junk").unwrap();
        let shown = load_mask(&png).unwrap_err().to_string();
        assert!(shown.contains("not a valid .png file"), "{shown}");
    }

    #[test]
    fn domain_types_are_constructible_for_simulators() {
        let s = ScatterScene {
            sensor: Sensor {
                pixel_pitch_mm: 1.0,
                bin_width_ps: 50.0,
                t0_ps: 0.0,
                irf: Irf::None,
                replay_effective_photons: None,
                replay_variance_coefficients: None,
            },
            medium: Medium {
                n: 1.4,
                n_outside: 1.4,
                d1_mm: 10.0,
                d2_mm: 5.0,
                mask_outside_fov: allphotons_config::MaskOutsideFov::Clear,
            },
            illumination: Illumination::Uniform,
            truth: None,
        };
        let dir = tempfile::tempdir().unwrap();
        write_measurement(dir.path(), &s, histogram().view(), &[]).unwrap();
        assert_eq!(load_measurement(dir.path()).unwrap().scene, s);
    }
}
