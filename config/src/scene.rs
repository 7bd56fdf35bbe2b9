//! The scene of a through-scattering measurement folder: `scene.toml` (docs/design.md section 5).
//!
//! [`parse_scatter_scene`] turns the file's text into a validated [`ScatterScene`] or into
//! [`ConfigErrors`] listing every problem found; [`ScatterScene::to_toml_string`] writes the
//! same keys back, for simulators that create measurement folders. Optional keys take their
//! defaults from the checked-in `config/default.toml`.

pub(crate) mod file;

use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;

use crate::error::{ConfigError, ConfigErrorKind, ConfigErrors, ConfigWarning};
use crate::limits;
use file::{Field, IlluminationFile, MediumFile, SceneFile, SensorFile, TruthFile, SECTIONS};

/// Defaults for optional keys, compiled in from the checked-in file.
const DEFAULT_TOML: &str = include_str!("../default.toml");

/// A validated `scene.toml`: the geometry and optics of one through-scattering measurement.
#[derive(Debug, Clone, PartialEq)]
pub struct ScatterScene {
    /// The SPAD camera and its timing.
    pub sensor: Sensor,
    /// The scattering slab with the mask inside.
    pub medium: Medium,
    /// How the entry face is lit.
    pub illumination: Illumination,
    /// Ground truth written by simulators; never read by reconstruction.
    pub truth: Option<Truth>,
}

/// `[sensor]`: the camera as seen on the exit face, and its time axis.
#[derive(Debug, Clone, PartialEq)]
pub struct Sensor {
    /// Pixel pitch on the exit face, mm (> 0).
    pub pixel_pitch_mm: f64,
    /// Width of one time bin, ps (> 0).
    pub bin_width_ps: f64,
    /// Leading edge of bin 0 relative to the pulse entering the slab, ps.
    pub t0_ps: f64,
    /// The instrument response.
    pub irf: Irf,
    /// Counts redrawn from Monte Carlo replay data: the effective number of independent
    /// photons behind their expectation (`sensor.replay_effective_photons`, written by the
    /// simulators). Each photon is then reused `counts / N_eff` times on average and the counts
    /// are over-dispersed by `1 + counts / N_eff` against the exact expectation. `None` for a
    /// camera: Poisson counts, dispersion 1.
    pub replay_effective_photons: Option<f64>,
    /// Counts redrawn from replay data: `[a1, a2]` in the variance of a least-squares misfit
    /// about the exact expectation m, `2 sum m^2 (1 + 2 a1 x + a2 x^2)` with
    /// `x = counts / N_eff` (`sensor.replay_variance_coefficients`). Unequal photon weights
    /// and the IRF's sharing of each photon between neighbouring bins make them exceed 1.
    /// `None`: `[1, 1]`, independent bins of one dispersion.
    pub replay_variance_coefficients: Option<[f64; 2]>,
}

impl Sensor {
    /// Variance over mean of `counts` photon counts recorded this way against their exact
    /// expectation: 1 for a camera (Poisson), `1 + counts / N_eff` for counts redrawn from
    /// replay data (see [`Sensor::replay_effective_photons`]).
    pub fn count_dispersion(&self, counts: f64) -> f64 {
        match self.replay_effective_photons {
            Some(n) if n > 0.0 => 1.0 + counts.max(0.0) / n,
            _ => 1.0,
        }
    }
}

/// The instrument response function convolved with the model in time.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum Irf {
    /// No IRF (`irf_fwhm_ps = 0`).
    None,
    /// A Gaussian of the given full width at half maximum.
    Gaussian {
        /// Full width at half maximum, ps (> 0).
        fwhm_ps: f64,
    },
    /// A measured IRF: a 1-D `.npy` with the sensor's bin width, relative to the folder.
    File(PathBuf),
}

/// `[medium]`: the slab and the mask sheet inside it.
#[derive(Debug, Clone, PartialEq)]
pub struct Medium {
    /// Refractive index inside the slab (>= 1).
    pub n: f64,
    /// Refractive index outside the faces (>= 1): 1 = air, equal to `n` if index-matched.
    pub n_outside: f64,
    /// Entry face to mask, mm (> 0).
    pub d1_mm: f64,
    /// Mask to exit face, mm (> 0).
    pub d2_mm: f64,
    /// What the mask sheet is beyond the field of view.
    pub mask_outside_fov: MaskOutsideFov,
}

/// What the mask sheet is beyond the camera's field of view.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum MaskOutsideFov {
    /// Opaque (T = 0) outside the field of view.
    Opaque,
    /// Clear (T = 1) outside the field of view.
    Clear,
}

impl MaskOutsideFov {
    fn as_str(self) -> &'static str {
        match self {
            MaskOutsideFov::Opaque => "opaque",
            MaskOutsideFov::Clear => "clear",
        }
    }
}

/// `[illumination]`: the light pattern on the entry face.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum Illumination {
    /// Uniform over the entry face.
    Uniform,
    /// A Gaussian spot.
    Gaussian {
        /// Standard deviation, mm (> 0).
        sigma_mm: f64,
        /// Centre `[x, y]` in mm; `None` means the centre of the field of view.
        center_mm: Option<[f64; 2]>,
    },
    /// A measured pattern: a 2-D `.npy` of shape (rows, columns), relative to the folder.
    Image {
        /// The image file.
        file: PathBuf,
    },
}

/// `[truth]`: what a simulator used; every key optional.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Truth {
    /// Absorption coefficient, 1/mm (>= 0).
    pub mu_a_per_mm: Option<f64>,
    /// Reduced scattering coefficient, 1/mm (>= 0).
    pub mu_s_prime_per_mm: Option<f64>,
    /// The true mask, a file relative to the folder.
    pub mask: Option<PathBuf>,
}

impl ScatterScene {
    /// Writes the scene as `scene.toml` text with every key explicit; parses back to `self`.
    pub fn to_toml_string(&self) -> String {
        let s = &self.sensor;
        let (irf_fwhm_ps, irf) = match &s.irf {
            Irf::None => (Some(0.0), None),
            Irf::Gaussian { fwhm_ps } => (Some(*fwhm_ps), None),
            Irf::File(path) => (None, Some(path_string(path))),
        };
        let sensor = SensorFile {
            pixel_pitch_mm: Some(Field::Value(s.pixel_pitch_mm)),
            bin_width_ps: Some(Field::Value(s.bin_width_ps)),
            t0_ps: Some(Field::Value(s.t0_ps)),
            irf_fwhm_ps: irf_fwhm_ps.map(Field::Value),
            irf: irf.map(Field::Value),
            replay_effective_photons: s.replay_effective_photons.map(Field::Value),
            replay_variance_coefficients: s.replay_variance_coefficients.map(Field::Value),
        };
        let m = &self.medium;
        let medium = MediumFile {
            n: Some(Field::Value(m.n)),
            n_outside: Some(Field::Value(m.n_outside)),
            d1_mm: Some(Field::Value(m.d1_mm)),
            d2_mm: Some(Field::Value(m.d2_mm)),
            mask_outside_fov: Some(Field::Value(m.mask_outside_fov.as_str().to_owned())),
        };
        let illumination = match &self.illumination {
            Illumination::Uniform => IlluminationFile {
                kind: Some(Field::Value("uniform".to_owned())),
                ..IlluminationFile::default()
            },
            Illumination::Gaussian {
                sigma_mm,
                center_mm,
            } => IlluminationFile {
                kind: Some(Field::Value("gaussian".to_owned())),
                sigma_mm: Some(Field::Value(*sigma_mm)),
                center_mm: center_mm.map(Field::Value),
                file: None,
            },
            Illumination::Image { file } => IlluminationFile {
                kind: Some(Field::Value("image".to_owned())),
                file: Some(Field::Value(path_string(file))),
                ..IlluminationFile::default()
            },
        };
        let truth = self.truth.as_ref().map(|t| TruthFile {
            mu_a_per_mm: t.mu_a_per_mm.map(Field::Value),
            mu_s_prime_per_mm: t.mu_s_prime_per_mm.map(Field::Value),
            mask: t.mask.as_deref().map(|p| Field::Value(path_string(p))),
        });
        let file = SceneFile {
            sensor: Some(sensor),
            medium: Some(medium),
            illumination: Some(illumination),
            truth,
        };
        // Numbers, strings and arrays of numbers always serialise.
        toml::to_string(&file).expect("a scene of plain values serialises to TOML")
    }

    /// Legal but unusual settings, e.g. `n_outside > n`; one entry per finding.
    pub fn warnings(&self) -> Vec<ConfigWarning> {
        let mut warnings = Vec::new();
        if self.medium.n_outside > self.medium.n {
            warnings.push(ConfigWarning {
                key: "medium.n_outside".to_owned(),
                message: format!(
                    "{} is larger than medium.n = {}; unusual for a slab in air or water, \
                     check the two are not swapped",
                    self.medium.n_outside, self.medium.n
                ),
            });
        }
        warnings
    }
}

fn path_string(path: &Path) -> String {
    path.to_string_lossy().into_owned()
}

/// Parses and validates the text of a `scene.toml`; `source` names the file in messages.
///
/// Every problem is reported: TOML syntax (which stops everything else), unknown keys,
/// missing required keys, values of the wrong type, non-finite numbers, non-physical values
/// and conflicting keys. Warnings are available from [`ScatterScene::warnings`].
pub fn parse_scatter_scene(text: &str, source: &Path) -> Result<ScatterScene, ConfigErrors> {
    parse_scene_with(text, source, |_, _| {})
}

/// Parses a `scene.toml` whose time axis comes from the data rather than the user, e.g. an
/// imported TCSPC file: `sensor.bin_width_ps` and `sensor.t0_ps` are set to the values given.
/// The text may leave them out; where it states one that differs, that is an error naming the
/// key (the file's own timing wins, and a silent replacement would hide a mistake).
pub fn parse_scatter_scene_with_timing(
    text: &str,
    source: &Path,
    bin_width_ps: f64,
    t0_ps: f64,
) -> Result<ScatterScene, ConfigErrors> {
    parse_scene_with(text, source, |table, check| {
        let sensor = table
            .entry("sensor")
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        // A `sensor` that is not a table is reported by the validation that follows.
        let toml::Value::Table(sensor) = sensor else {
            return;
        };
        for (key, value) in [("bin_width_ps", bin_width_ps), ("t0_ps", t0_ps)] {
            if let Some(stated) = sensor.get(key) {
                let same = match stated {
                    toml::Value::Float(v) => *v == value,
                    toml::Value::Integer(v) => *v as f64 == value,
                    _ => false,
                };
                if !same {
                    check.push(
                        &format!("sensor.{key}"),
                        ConfigErrorKind::Conflict,
                        format!(
                            "the data set it to {value} ps, the scene states {stated}; remove \
                             the key (the imported file's timing is used)"
                        ),
                    );
                }
            }
            sensor.insert(key.to_owned(), toml::Value::Float(value));
        }
    })
}

/// Parses the TOML, lets `edit` change the table (recording its own problems), then validates.
fn parse_scene_with(
    text: &str,
    source: &Path,
    edit: impl FnOnce(&mut toml::Table, &mut Check<'_>),
) -> Result<ScatterScene, ConfigErrors> {
    let mut check = Check {
        file: source,
        errors: Vec::new(),
    };
    let mut table = match parse_table(text, source) {
        Ok(table) => table,
        Err(error) => return Err(ConfigErrors(vec![error])),
    };
    edit(&mut table, &mut check);
    finish_scene(check, table)
}

fn finish_scene(mut check: Check<'_>, table: toml::Table) -> Result<ScatterScene, ConfigErrors> {
    let file = check.scene_file(table);
    let defaults = default_scene_file();
    let scene = check.scene(file, defaults);
    match scene {
        Some(scene) if check.errors.is_empty() => Ok(scene),
        _ => Err(ConfigErrors(check.errors)),
    }
}

fn default_scene_file() -> SceneFile {
    // Tested in `default_toml_is_valid_and_holds_only_optional_keys`.
    toml::from_str(DEFAULT_TOML).expect("config/default.toml is valid")
}

pub(crate) fn line_column(text: &str, offset: usize) -> (usize, usize) {
    let before = &text[..offset.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let column = before.chars().rev().take_while(|&c| c != '\n').count() + 1;
    (line, column)
}

/// What a number must satisfy, with its unit for messages. Every rule has an upper bound
/// (`config::limits`): a finite but unphysical value (`d1_mm = 1e300`) is refused like a
/// negative one.
#[derive(Debug, Clone, Copy)]
enum Rule {
    /// `|v| <= bound`.
    Finite(&'static str, f64),
    /// `0 < v <= max`.
    Positive(&'static str, f64),
    /// `0 <= v <= max`.
    NonNegative(&'static str, f64),
    /// `1 <= n <= limits::MAX_REFRACTIVE_INDEX`.
    RefractiveIndex,
}

const LENGTH: Rule = Rule::Positive("mm", limits::MAX_SCENE_LENGTH_MM);
const TIME: Rule = Rule::Positive("ps", limits::MAX_SCENE_TIME_PS);

/// Collects errors while building the domain types.
struct Check<'a> {
    file: &'a Path,
    errors: Vec<ConfigError>,
}

impl Check<'_> {
    fn push(&mut self, key: &str, kind: ConfigErrorKind, message: impl Into<String>) {
        self.errors
            .push(ConfigError::new(self.file, key, kind, message));
    }

    /// Splits the top-level table into sections, reporting unknown sections and keys.
    fn scene_file(&mut self, mut table: toml::Table) -> SceneFile {
        let mut file = SceneFile::default();
        for name in SECTIONS {
            let Some(value) = table.remove(name) else {
                continue;
            };
            let toml::Value::Table(section) = value else {
                self.push(
                    name,
                    ConfigErrorKind::WrongType,
                    format!("expected a table [{name}], got {}", describe(&value)),
                );
                continue;
            };
            match name {
                "sensor" => file.sensor = self.section(section, name),
                "medium" => file.medium = self.section(section, name),
                "illumination" => file.illumination = self.section(section, name),
                _ => file.truth = self.section(section, name),
            }
        }
        for key in table.keys() {
            self.push(
                key,
                ConfigErrorKind::UnknownKey,
                "unknown section; expected only [sensor], [medium], [illumination] and [truth] \
                 (check the spelling)",
            );
        }
        file
    }

    /// Deserialises one section, removing and reporting unknown keys one at a time.
    fn section<T: DeserializeOwned>(&mut self, table: toml::Table, name: &str) -> Option<T> {
        deserialize_section(table, name, self.file, &mut self.errors)
    }

    fn scene(&mut self, file: SceneFile, defaults: SceneFile) -> Option<ScatterScene> {
        let d_sensor = defaults.sensor.unwrap_or_default();
        let d_medium = defaults.medium.unwrap_or_default();
        let d_illumination = defaults.illumination.unwrap_or_default();
        let sensor = self.sensor(file.sensor.unwrap_or_default(), d_sensor);
        let medium = self.medium(file.medium.unwrap_or_default(), d_medium);
        let illumination = self.illumination(file.illumination, d_illumination);
        let truth = file.truth.map(|t| self.truth(t));
        Some(ScatterScene {
            sensor: sensor?,
            medium: medium?,
            illumination: illumination?,
            truth: match truth {
                Some(t) => Some(t?),
                None => None,
            },
        })
    }

    fn sensor(&mut self, file: SensorFile, defaults: SensorFile) -> Option<Sensor> {
        let pitch = self.required_number(
            "sensor.pixel_pitch_mm",
            file.pixel_pitch_mm,
            LENGTH,
            "the pixel pitch on the exit face in mm, e.g. pixel_pitch_mm = 1.5",
        );
        let bin = self.required_number(
            "sensor.bin_width_ps",
            file.bin_width_ps,
            TIME,
            "the time bin width in ps, e.g. bin_width_ps = 50.0",
        );
        let t0 = self.number(
            "sensor.t0_ps",
            file.t0_ps.or(defaults.t0_ps),
            Rule::Finite("ps", limits::MAX_SCENE_TIME_PS),
        );
        let irf = match (file.irf_fwhm_ps, file.irf) {
            (Some(_), Some(_)) => {
                self.push(
                    "sensor.irf",
                    ConfigErrorKind::Conflict,
                    "give either irf (a file) or irf_fwhm_ps (a Gaussian), not both",
                );
                None
            }
            (None, Some(name)) => self.file_name("sensor.irf", name).map(Irf::File),
            (fwhm, None) => {
                let fwhm = self.number(
                    "sensor.irf_fwhm_ps",
                    fwhm.or(defaults.irf_fwhm_ps),
                    Rule::NonNegative("ps", limits::MAX_SCENE_TIME_PS),
                );
                fwhm.map(|f| {
                    if f == 0.0 {
                        Irf::None
                    } else {
                        Irf::Gaussian { fwhm_ps: f }
                    }
                })
            }
        };
        let replay_present = file.replay_effective_photons.is_some();
        let replay = self.number(
            "sensor.replay_effective_photons",
            file.replay_effective_photons,
            Rule::Positive("photons", limits::MAX_REPLAY_EFFECTIVE_PHOTONS),
        );
        let coefficients = match file.replay_variance_coefficients {
            None => Some(None),
            Some(Field::Value(c))
                if c.iter().all(|v| {
                    v.is_finite() && *v > 0.0 && *v <= limits::MAX_REPLAY_VARIANCE_COEFFICIENT
                }) =>
            {
                Some(Some(c))
            }
            Some(Field::Value(c)) => {
                self.push(
                    "sensor.replay_variance_coefficients",
                    ConfigErrorKind::InvalidValue,
                    format!(
                        "must be two finite numbers > 0 [a1, a2], got {c:?} (each at most {})",
                        limits::MAX_REPLAY_VARIANCE_COEFFICIENT
                    ),
                );
                None
            }
            Some(Field::WrongType(raw)) => {
                self.push(
                    "sensor.replay_variance_coefficients",
                    ConfigErrorKind::WrongType,
                    format!("expected [a1, a2], got {}", describe(&raw)),
                );
                None
            }
        };
        Some(Sensor {
            pixel_pitch_mm: pitch?,
            bin_width_ps: bin?,
            t0_ps: t0?,
            irf: irf?,
            replay_effective_photons: optional(replay_present, replay)?,
            replay_variance_coefficients: coefficients?,
        })
    }

    fn medium(&mut self, file: MediumFile, defaults: MediumFile) -> Option<Medium> {
        let n = self.required_number(
            "medium.n",
            file.n,
            Rule::RefractiveIndex,
            "the refractive index inside the slab, e.g. n = 1.4",
        );
        let n_outside = self.number(
            "medium.n_outside",
            file.n_outside.or(defaults.n_outside),
            Rule::RefractiveIndex,
        );
        let d1 = self.required_number(
            "medium.d1_mm",
            file.d1_mm,
            LENGTH,
            "the distance from the entry face to the mask in mm, e.g. d1_mm = 15.0",
        );
        let d2 = self.required_number(
            "medium.d2_mm",
            file.d2_mm,
            LENGTH,
            "the distance from the mask to the exit face in mm, e.g. d2_mm = 15.0",
        );
        let outside = file.mask_outside_fov.or(defaults.mask_outside_fov);
        let outside = self
            .string("medium.mask_outside_fov", outside)
            .and_then(|s| match s.as_str() {
                "opaque" => Some(MaskOutsideFov::Opaque),
                "clear" => Some(MaskOutsideFov::Clear),
                other => {
                    self.push(
                        "medium.mask_outside_fov",
                        ConfigErrorKind::InvalidValue,
                        format!("must be \"opaque\" or \"clear\", got {other:?}"),
                    );
                    None
                }
            });
        Some(Medium {
            n: n?,
            n_outside: n_outside?,
            d1_mm: d1?,
            d2_mm: d2?,
            mask_outside_fov: outside?,
        })
    }

    fn illumination(
        &mut self,
        file: Option<IlluminationFile>,
        defaults: IlluminationFile,
    ) -> Option<Illumination> {
        let file = file.unwrap_or_default();
        let kind = self.string("illumination.kind", file.kind.or(defaults.kind))?;
        let unused = |check: &mut Self, key: &str, present: bool, used_by: &str| {
            if present {
                check.push(
                    &format!("illumination.{key}"),
                    ConfigErrorKind::Conflict,
                    format!("only used with kind = {used_by}, but kind = {kind:?}; remove it"),
                );
            }
        };
        match kind.as_str() {
            "uniform" => {
                unused(self, "sigma_mm", file.sigma_mm.is_some(), "\"gaussian\"");
                unused(self, "center_mm", file.center_mm.is_some(), "\"gaussian\"");
                unused(self, "file", file.file.is_some(), "\"image\"");
                Some(Illumination::Uniform)
            }
            "gaussian" => {
                unused(self, "file", file.file.is_some(), "\"image\"");
                let sigma = self.required_number(
                    "illumination.sigma_mm",
                    file.sigma_mm,
                    LENGTH,
                    "the spot's standard deviation in mm with kind = \"gaussian\", \
                     e.g. sigma_mm = 5.0",
                );
                let center = match file.center_mm {
                    None => Some(None),
                    Some(Field::Value(c))
                        if c.iter()
                            .all(|v| v.is_finite() && v.abs() <= limits::MAX_SCENE_LENGTH_MM) =>
                    {
                        Some(Some(c))
                    }
                    Some(Field::Value(c)) => {
                        self.push(
                            "illumination.center_mm",
                            ConfigErrorKind::InvalidValue,
                            format!(
                                "must be two finite numbers [x, y] in mm, got {c:?} (each within \
                                 +-{} mm)",
                                limits::MAX_SCENE_LENGTH_MM
                            ),
                        );
                        None
                    }
                    Some(Field::WrongType(raw)) => {
                        self.push(
                            "illumination.center_mm",
                            ConfigErrorKind::WrongType,
                            format!("expected [x, y] in mm, got {}", describe(&raw)),
                        );
                        None
                    }
                };
                Some(Illumination::Gaussian {
                    sigma_mm: sigma?,
                    center_mm: center?,
                })
            }
            "image" => {
                unused(self, "sigma_mm", file.sigma_mm.is_some(), "\"gaussian\"");
                unused(self, "center_mm", file.center_mm.is_some(), "\"gaussian\"");
                let Some(name) = file.file else {
                    self.push(
                        "illumination.file",
                        ConfigErrorKind::MissingKey,
                        "missing; kind = \"image\" needs file = \"<name>.npy\", a 2-D array of \
                         shape (rows, columns) in the measurement folder",
                    );
                    return None;
                };
                let file = self.file_name("illumination.file", name)?;
                Some(Illumination::Image { file })
            }
            other => {
                self.push(
                    "illumination.kind",
                    ConfigErrorKind::InvalidValue,
                    format!("must be \"uniform\", \"gaussian\" or \"image\", got {other:?}"),
                );
                None
            }
        }
    }

    fn truth(&mut self, file: TruthFile) -> Option<Truth> {
        let mu_a_present = file.mu_a_per_mm.is_some();
        let mu_a = self.number(
            "truth.mu_a_per_mm",
            file.mu_a_per_mm,
            Rule::NonNegative("1/mm", limits::MAX_MU_A_PER_MM),
        );
        let mu_s_present = file.mu_s_prime_per_mm.is_some();
        let mu_s = self.number(
            "truth.mu_s_prime_per_mm",
            file.mu_s_prime_per_mm,
            Rule::Positive("1/mm", limits::MAX_MU_S_PRIME_PER_MM),
        );
        let mask_present = file.mask.is_some();
        let mask = file.mask.and_then(|f| self.file_name("truth.mask", f));
        Some(Truth {
            mu_a_per_mm: optional(mu_a_present, mu_a)?,
            mu_s_prime_per_mm: optional(mu_s_present, mu_s)?,
            mask: optional(mask_present, mask)?,
        })
    }

    /// A required number: reports it missing with `what` as the hint.
    fn required_number(
        &mut self,
        key: &str,
        field: Option<Field<f64>>,
        rule: Rule,
        what: &str,
    ) -> Option<f64> {
        if field.is_none() {
            self.push(
                key,
                ConfigErrorKind::MissingKey,
                format!("missing; add {what}"),
            );
            return None;
        }
        self.number(key, field, rule)
    }

    /// An optional number already merged with its default; `None` (silently) if absent.
    fn number(&mut self, key: &str, field: Option<Field<f64>>, rule: Rule) -> Option<f64> {
        let (unit, kind_of_number) = match rule {
            Rule::Finite(u, _) | Rule::Positive(u, _) | Rule::NonNegative(u, _) => {
                (u, format!("in {u}"))
            }
            Rule::RefractiveIndex => ("(a refractive index)", "(a refractive index)".to_owned()),
        };
        let value = match field? {
            Field::Value(v) => v,
            Field::WrongType(raw) => {
                self.push(
                    key,
                    ConfigErrorKind::WrongType,
                    format!("expected a number {kind_of_number}, got {}", describe(&raw)),
                );
                return None;
            }
        };
        let got = number_text(value);
        let problem = if !value.is_finite() {
            Some(format!(
                "must be a finite number {kind_of_number}, got {got}"
            ))
        } else {
            let above =
                |max: f64| (value > max).then(|| format!("must be <= {max} {unit}, got {got}"));
            match rule {
                Rule::Finite(_, b) => (value.abs() > b)
                    .then(|| format!("must be between -{b} and {b} {unit}, got {got}")),
                Rule::Positive(_, max) => (value <= 0.0)
                    .then(|| format!("must be > 0 {unit}, got {got}"))
                    .or_else(|| above(max)),
                Rule::NonNegative(_, max) => (value < 0.0)
                    .then(|| format!("must be >= 0 {unit}, got {got}"))
                    .or_else(|| above(max)),
                Rule::RefractiveIndex => (value < 1.0)
                    .then(|| format!("must be >= 1 {unit}, got {got}"))
                    .or_else(|| above(limits::MAX_REFRACTIVE_INDEX)),
            }
        };
        match problem {
            Some(message) => {
                self.push(key, ConfigErrorKind::InvalidValue, message);
                None
            }
            None => Some(value),
        }
    }

    fn string(&mut self, key: &str, field: Option<Field<String>>) -> Option<String> {
        match field? {
            Field::Value(s) => Some(s),
            Field::WrongType(raw) => {
                self.push(
                    key,
                    ConfigErrorKind::WrongType,
                    format!("expected a string, got {}", describe(&raw)),
                );
                None
            }
        }
    }

    fn file_name(&mut self, key: &str, field: Field<String>) -> Option<PathBuf> {
        let name = self.string(key, Some(field))?;
        if name.trim().is_empty() {
            self.push(
                key,
                ConfigErrorKind::InvalidValue,
                "must name a file in the measurement folder, got an empty string",
            );
            return None;
        }
        Some(PathBuf::from(name))
    }
}

/// A number for a message: as written for ordinary magnitudes (`-3`, `0.5`), in exponent form
/// for huge or tiny ones (`1e300`, not three hundred digits).
fn number_text(v: f64) -> String {
    if v != 0.0 && v.is_finite() && !(1e-6..1e15).contains(&v.abs()) {
        format!("{v:e}")
    } else {
        v.to_string()
    }
}

/// An optional key: `Some(None)` if absent, `None` if present but invalid.
fn optional<T>(present: bool, value: Option<T>) -> Option<Option<T>> {
    if present {
        value.map(Some)
    } else {
        Some(None)
    }
}

/// `string "abc"`, `integer 3`, ... for messages.
pub(crate) fn describe(value: &toml::Value) -> String {
    format!("{} {value}", value.type_str())
}

/// Picks the key and the expectation out of serde's "unknown field `k`, expected ..." message.
/// Parses TOML text into a table, or one syntax error naming line and column. Shared by every
/// file parser of this crate.
pub(crate) fn parse_table(text: &str, file: &Path) -> Result<toml::Table, ConfigError> {
    text.parse().map_err(|error: toml::de::Error| {
        let location = error.span().map_or(String::new(), |span| {
            let (line, column) = line_column(text, span.start);
            format!("line {line}, column {column}: ")
        });
        ConfigError::new(
            file,
            "",
            ConfigErrorKind::Syntax,
            format!(
                "{location}not valid TOML: {}; fix the syntax",
                error.message().trim_end_matches('.')
            ),
        )
    })
}

/// Deserialises one section of a file, removing and reporting unknown keys one at a time so
/// that every unknown key is named (serde's `deny_unknown_fields` stops at the first). Shared by
/// every file parser of this crate.
pub(crate) fn deserialize_section<T: DeserializeOwned>(
    mut table: toml::Table,
    name: &str,
    file: &Path,
    errors: &mut Vec<ConfigError>,
) -> Option<T> {
    loop {
        let error = match T::deserialize(toml::Value::Table(table.clone())) {
            Ok(section) => return Some(section),
            Err(error) => error,
        };
        let message = error.message().to_owned();
        if let Some((key, expected)) = unknown_field(&message) {
            if table.remove(&key).is_some() {
                errors.push(ConfigError::new(
                    file,
                    format!("{name}.{key}"),
                    ConfigErrorKind::UnknownKey,
                    format!("unknown key; {expected} (check the spelling)"),
                ));
                continue;
            }
        }
        errors.push(ConfigError::new(
            file,
            name,
            ConfigErrorKind::InvalidValue,
            message,
        ));
        return None;
    }
}

pub(crate) fn unknown_field(message: &str) -> Option<(String, String)> {
    let rest = message.strip_prefix("unknown field `")?;
    let (key, rest) = rest.split_once('`')?;
    let expected = rest.trim_start_matches(',').trim();
    let expected = if expected.is_empty() {
        "this section takes no keys".to_owned()
    } else {
        expected.to_owned()
    };
    Some((key.to_owned(), expected))
}

#[cfg(test)]
mod tests;
