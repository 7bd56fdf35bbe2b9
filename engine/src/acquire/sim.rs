//! The built-in simulated rig of `--sim`: the shipped Monte Carlo replay data (a 2 x 8 mm slab,
//! mu_s' = 1/mm, mu_a = 0.01/mm, an "A" mask 8 mm deep, 32 x 32 pixels of 1.5 mm) seen by the
//! simulated SPAD camera, lit by the simulated supercontinuum laser and AOTF.
//!
//! The camera's TDC has 1023 bins of the scene's 50 ps, so the run's 64-bin window starts at code
//! 1023 ([`TimeWindow`]); the jitter is the scene's 150 ps IRF. The photon detection efficiency
//! is scaled so that the brightest pixel records a photon in [`BRIGHTEST_FILL`] of its frames at
//! full power and full AOTF transmission (low enough that per-frame pile-up stays small).

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use allphotons_config::rig::Connection;
use allphotons_config::{parse_scatter_scene, RigConfig};
use allphotons_files::provenance::{InputFile, Provenance};
use allphotons_files::ptu::PtuReader;
use allphotons_recon::scatter::{Forward, Settings};
use allphotons_runstore::{RunSpec, RunStore, WriterSettings};
use allphotons_sim_devices::replay::{HistogramSpec, Replay};
use allphotons_sim_devices::rig::{CameraFaults, SimCamera, SimOptics, SimSource, SourceConfig};
use allphotons_sim_devices::spad::{SimSpad, SpadConfig};
use ndarray::Array3;

use serde_json::json;

use super::live::LiveSetup;
use super::{AcquireError, Rig, Setup, TimeWindow};
use crate::scatter_setup::{slab_scene, ReconModel};

/// The shipped replay data.
const REPLAY: &[u8] = include_bytes!("../../../sim-devices/data/slab2x8-a/photons.replay");
/// Its measurement scene.
const SCENE: &str = include_str!("../../../sim-devices/data/slab2x8-a/scene.toml");

/// Mean detections per frame in the brightest pixel at 100 % power (1 - e^-0.3 = 26 % fill).
pub const BRIGHTEST_FILL: f64 = 0.3;
/// The default exposure the efficiency is scaled for, s.
pub const DEFAULT_EXPOSURE_S: f64 = 50e-6;
/// Repetition rate, Hz.
const REP_RATE_HZ: f64 = 20e6;

/// What a fresh simulated camera is built from: a "replugged" camera after a disconnect.
#[derive(Debug, Clone)]
pub struct CameraSpec {
    cube: Arc<Array3<f64>>,
    cube_bin_ps: f64,
    config: SpadConfig,
    seed: u64,
}

impl CameraSpec {
    /// A new camera on `optics`, with `faults` cleared of any pending disconnect; its random
    /// stream continues from a seed derived from the original and `attempt`.
    pub fn reopen(
        &self,
        optics: &SimOptics,
        faults: &CameraFaults,
        attempt: u64,
    ) -> Result<SimCamera, AcquireError> {
        let sim = |e: String| AcquireError::Sim(e);
        faults.disconnect_at_frame(u64::MAX);
        let seed = self
            .seed
            .wrapping_add(attempt.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let spad = SimSpad::new(self.config.clone(), &self.cube, self.cube_bin_ps, seed)
            .map_err(|e| sim(e.to_string()))?;
        SimCamera::new(spad, optics.clone(), faults.clone()).map_err(|e| sim(e.to_string()))
    }
}

/// The simulated rig and its test handles.
#[derive(Debug)]
pub struct SimRig {
    /// The devices.
    pub rig: Rig,
    /// The source's optical state (emission, interlock).
    pub optics: SimOptics,
    /// Camera fault injection.
    pub faults: CameraFaults,
    /// The run's `scene.toml` (the shipped scene without the truth mask file).
    pub scene_toml: String,
    /// TDC codes to the scene's bins.
    pub window: TimeWindow,
    /// Builds a fresh camera (reconnect after a disconnect).
    pub camera_spec: CameraSpec,
}

/// Decodes the shipped replay data.
pub fn shipped_replay() -> Result<Replay, AcquireError> {
    Replay::decode(REPLAY).map_err(|e| AcquireError::Sim(format!("the built-in replay data: {e}")))
}

/// Builds the rig on `replay` with the camera's random seed.
pub fn build(replay: &Replay, seed: u64) -> Result<SimRig, AcquireError> {
    let sim = |e: String| AcquireError::Sim(e);
    let pitch = replay.header.mask.as_ref().map_or(1.5, |m| m.pitch_mm);
    // 10 ps cube bins: finer than the camera's 50 ps, so the arrival times keep their shape.
    let cube_bin_ps = 10.0;
    let cube = replay
        .histogram(&HistogramSpec {
            rows: 32,
            cols: 32,
            pitch_mm: pitch,
            bins: 400,
            bin_width_ps: cube_bin_ps,
            t0_ps: 0.0,
            mu_a: replay.header.slab.mu_a,
            irf_fwhm_ps: 0.0,
            counts: None,
            seed: 0,
        })
        .map_err(|e| sim(e.to_string()))?;
    let source = SourceConfig::default();
    let pulses = (DEFAULT_EXPOSURE_S * REP_RATE_HZ).round() as u64;
    let mut config = SpadConfig {
        bin_width_ps: 50.0,
        bins: 1023,
        pulses_per_frame: pulses,
        rep_rate_hz: REP_RATE_HZ,
        dark_count_rate_hz: 100.0,
        jitter_fwhm_ps: 150.0,
        dead_time_ns: 50.0,
        detected_per_pulse_per_mw: 1.0,
        wavelength_nm: 700.0,
    };
    let probe =
        SimSpad::new(config.clone(), &cube, cube_bin_ps, seed).map_err(|e| sim(e.to_string()))?;
    let max_share = probe.max_share();
    if max_share <= 0.0 {
        return Err(sim(
            "the replay data put no photons on the 32 x 32 grid".into()
        ));
    }
    config.detected_per_pulse_per_mw =
        BRIGHTEST_FILL / (pulses as f64 * max_share * source.max_power_mw * source.aotf_peak);
    let cube = Arc::new(cube);
    let camera_spec = CameraSpec {
        cube: Arc::clone(&cube),
        cube_bin_ps,
        config: config.clone(),
        seed,
    };
    let spad = SimSpad::new(config, &cube, cube_bin_ps, seed).map_err(|e| sim(e.to_string()))?;
    let optics = SimOptics::new(source);
    let faults = CameraFaults::default();
    let camera =
        SimCamera::new(spad, optics.clone(), faults.clone()).map_err(|e| sim(e.to_string()))?;
    let scene_toml = SCENE
        .lines()
        .filter(|l| !l.trim_start().starts_with("mask ="))
        .collect::<Vec<_>>()
        .join("\n")
        + "\n";
    Ok(SimRig {
        rig: Rig {
            source: Box::new(SimSource::new(optics.clone())),
            camera: Box::new(camera),
        },
        optics,
        faults,
        scene_toml,
        window: TimeWindow {
            zero_code: 1023,
            bins: 64,
        },
        camera_spec,
    })
}

/// The laser's repetition rate a run on this rig records: `[laser] repetition_rate_hz` of the
/// rig file; else, when the camera and the laser are both simulated, the simulated camera's
/// pulse rate; else none (a hardware laser or camera whose rate the rig file does not state:
/// the drivers read no repetition rate from the devices).
pub fn repetition_rate_hz(rig_config: &RigConfig) -> Option<f64> {
    use allphotons_config::DriverName;
    let simulated = rig_config.devices.spad.driver == DriverName::Sim
        && rig_config.devices.laser.driver == DriverName::Sim;
    rig_config
        .laser
        .repetition_rate_hz
        .or(simulated.then_some(REP_RATE_HZ))
}

/// What every acquisition on the built-in simulated rig needs besides the devices: shared by
/// `acquire --sim` (one acquisition) and `serve --sim` (one [`Setup`] per acquisition).
#[derive(Debug, Clone)]
pub struct SimTemplate {
    rig_config: RigConfig,
    store: PathBuf,
    scene: allphotons_config::ScatterScene,
    scene_toml: String,
    window: TimeWindow,
    model: ReconModel,
    live: LiveRecon,
    seed: u64,
    rig_name: String,
    /// The rig file as it was loaded (`None`: the built-in rig).
    rig_file: Option<InputFile>,
}

/// Whether the acquisitions of a [`sim_rig`] reconstruct while they run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LiveRecon {
    /// Each acquisition runs a fresh live reconstruction.
    On,
    /// No live reconstruction.
    Off,
}

impl LiveRecon {
    /// [`LiveRecon::On`] for `true` (a command line's "live unless --no-live").
    pub fn on_if(on: bool) -> Self {
        if on {
            LiveRecon::On
        } else {
            LiveRecon::Off
        }
    }
}

/// Builds the simulated rig (camera seed `seed`) and the template of its acquisitions.
pub fn sim_rig(
    rig_config: &RigConfig,
    seed: u64,
    model: ReconModel,
    live: LiveRecon,
    store: PathBuf,
) -> Result<(SimRig, SimTemplate), AcquireError> {
    let replay = shipped_replay()?;
    let sim_rig = build(&replay, seed)?;
    let scene = parse_scatter_scene(
        &sim_rig.scene_toml,
        std::path::Path::new("<built-in sim scene>"),
    )
    .map_err(AcquireError::Scene)?;
    let template = SimTemplate {
        rig_config: rig_config.clone(),
        store,
        scene,
        scene_toml: sim_rig.scene_toml.clone(),
        window: sim_rig.window,
        model,
        live,
        seed,
        rig_name: "built-in sim".to_owned(),
        rig_file: None,
    };
    Ok((sim_rig, template))
}

impl SimTemplate {
    /// Names the rig (the rig file) in each run's manifest instead of "built-in sim".
    pub fn with_rig_name(mut self, name: impl Into<String>) -> Self {
        self.rig_name = name.into();
        self
    }

    /// Records the rig file the rig came from, as it was read (`bytes`), in each run's
    /// provenance (its path, size and SHA-256 among the inputs, and `provenance.rig`); without
    /// it a run's provenance says the rig is built in.
    pub fn with_rig_file(mut self, path: &std::path::Path, bytes: &[u8]) -> Self {
        self.rig_file = Some(InputFile::from_bytes(&path.display().to_string(), bytes));
        self
    }

    /// The run's provenance: this process now, the inputs it depends on (the rig file as it
    /// was loaded, a replayed PTU file as it is now, since each run replays it from the start)
    /// and, as structured values, where the rig and the scene came from (`rig`, `scene`:
    /// `source` `file` or `built-in`). A PTU file that cannot be read is listed under
    /// `unreadable_inputs` (the camera then fails the run, naming it).
    fn provenance(&self, replayed: Option<&std::path::Path>) -> serde_json::Value {
        let mut p = Provenance::capture();
        p.inputs.extend(self.rig_file.clone());
        let mut unreadable = Vec::new();
        if let Some(path) = replayed {
            match InputFile::read(path) {
                Ok(f) => p.inputs.push(f),
                Err(e) => unreadable
                    .push(json!({"path": path.display().to_string(), "error": e.to_string()})),
            }
        }
        let mut v = p.to_json();
        v["rig"] = match &self.rig_file {
            Some(f) => {
                json!({"source": "file", "name": self.rig_name, "path": f.path, "sha256": f.sha256})
            }
            None => json!({"source": "built-in", "name": self.rig_name}),
        };
        v["scene"] = json!({"source": "built-in", "name": "slab2x8-a", "what": "the simulated rig's scene (the shipped Monte Carlo replay's), for every rig (rig.toml does not describe the scene)"});
        if !unreadable.is_empty() {
            v["unreadable_inputs"] = json!(unreadable);
        }
        v
    }

    /// The PTU file of a `ptu-replay` camera, if the rig has one.
    fn replayed_file(&self) -> Option<&std::path::Path> {
        let spad = &self.rig_config.devices.spad;
        match (&spad.driver, &spad.connection) {
            (allphotons_config::DriverName::PtuReplay, Connection::File(path)) => {
                Some(path.as_path())
            }
            _ => None,
        }
    }

    /// The run store.
    pub fn store(&self) -> RunStore {
        RunStore::new(&self.store)
    }

    /// The setup of one acquisition (a fresh live reconstruction each time).
    pub fn setup(&self) -> Result<Setup, AcquireError> {
        let live = if self.live == LiveRecon::On {
            let slab = slab_scene(
                &self.scene,
                None,
                None,
                (32, 32, self.window.bins),
                &self.model,
            )?;
            Some(LiveSetup {
                forward: Forward::new(slab),
                settings: Settings::default(),
                final_steps: 5,
            })
        } else {
            None
        };
        let rig_config = &self.rig_config;
        let (model, kernel) = self.model.names();
        let replayed = self.replayed_file();
        // A replayed file's photons came at its sync rate: that is the run's repetition rate
        // (read from the file as it is now), else the rig file's.
        let rate = replayed
            .and_then(|path| PtuReader::open(path).ok())
            .and_then(|r| r.header().sync_rate_hz())
            .or_else(|| repetition_rate_hz(rig_config));
        Ok(Setup {
            store: self.store(),
            writer: WriterSettings {
                flush_interval: Duration::from_millis(rig_config.storage.flush_interval_ms),
                capacity: rig_config.storage.writer_capacity,
            },
            spec: RunSpec {
                config: json!({
                    "rig": self.rig_name,
                    "storage": {"flush_interval_ms": rig_config.storage.flush_interval_ms, "writer_capacity": rig_config.storage.writer_capacity},
                    "laser": {"max_power_percent": rig_config.laser.max_power_percent, "wavelength_nm": rig_config.laser.wavelength_nm},
                    "live_recon": {"model": model, "kernel": kernel},
                    "sim": {"replay": "slab2x8-a", "seed": self.seed},
                }),
                devices: Default::default(),
                // The laser's pulse rate (a Photon-HDF5 export of a photon-mode run needs
                // it): as the rig file states it, else the simulated camera's light model's
                // when camera and laser are both simulated, else unknown (not recorded).
                // A replayed PTU file's sync rate comes first.
                parameters: match rate {
                    Some(rate) => json!({"laser_repetition_rate_hz": rate}),
                    None => json!({}),
                },
                scene_toml: Some(self.scene_toml.clone()),
                provenance: Some(self.provenance(replayed)),
            },
            window: self.window,
            increment_interval: Duration::from_millis(100),
            max_power_percent: rig_config.laser.max_power_percent,
            wavelength_nm: rig_config.laser.wavelength_nm,
            live,
            document_sink: None,
            max_detections: allphotons_config::limits::MAX_RUN_DETECTIONS,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rig(devices: &str, laser: &str) -> RigConfig {
        let text = format!(
            "{devices}[laser]\nmax_power_percent = 60.0\nwavelength_nm = [500.0, 800.0]\n{laser}"
        );
        allphotons_config::parse_rig(&text, std::path::Path::new("rig.toml")).unwrap()
    }

    #[test]
    fn the_repetition_rate_is_the_rig_files_else_the_simulations_else_unknown() {
        let sim = "[devices.spad]\ndriver = \"sim\"\n[devices.laser]\ndriver = \"sim\"\n";
        let superk =
            "[devices.spad]\ndriver = \"sim\"\n[devices.laser]\ndriver = \"superk\"\nport = \"/dev/ttyUSB0\"\n";
        assert_eq!(repetition_rate_hz(&rig(sim, "")), Some(REP_RATE_HZ));
        // A hardware laser whose rate the rig file does not state: unknown, not the sim's.
        assert_eq!(repetition_rate_hz(&rig(superk, "")), None);
        let stated = "repetition_rate_hz = 78e6\n";
        assert_eq!(repetition_rate_hz(&rig(superk, stated)), Some(78e6));
        assert_eq!(repetition_rate_hz(&rig(sim, stated)), Some(78e6));
    }
}
