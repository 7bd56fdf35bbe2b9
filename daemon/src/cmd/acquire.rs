//! `allphotons acquire --sim`: a timed acquisition on the built-in simulated rig, in-process,
//! through the acquisition engine (`crate::acquire`) and the run store.
//!
//! Progress goes to stderr (elapsed time, photons/s, the live mu_s'); the result to stdout: the
//! run id and folder, or with `--json` an object with `run_id`, `folder`, `photons`, `frames`,
//! `dropped_frames`, `mu_s_prime_per_mm`, `mu_a_per_mm` (the last live estimate, null if there
//! was none), `state` and `laser_emitting_after`. The exit code is 0 only for a finished run.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::time::Duration;

use allphotons_config::{parse_scatter_scene, RigConfig};
use allphotons_drivers::codec::spad::Mode;
use allphotons_recon::scatter::{Forward, Settings};
use anyhow::Context;
use clap::Args;
use serde_json::json;

use super::scatter_setup::{slab_scene, ModelFlags};
use crate::acquire::live::LiveSetup;
use crate::acquire::{sim, Acquisition, Request, Setup, State};
use crate::runstore::{RunSpec, RunStore, WriterSettings};

/// Arguments of `acquire`.
#[derive(Debug, Args)]
pub struct AcquireArgs {
    /// Run on the built-in simulated rig, in-process (the only mode in this version).
    #[arg(long)]
    pub sim: bool,
    /// Acquisition time, s (emission on).
    #[arg(long)]
    pub seconds: f64,
    /// AOTF wavelength, nm.
    #[arg(long)]
    pub wavelength_nm: f64,
    /// Laser power, percent.
    #[arg(long)]
    pub power: f64,
    /// Stop early at this many photons in the time window.
    #[arg(long)]
    pub photons: Option<f64>,
    /// Camera frame period, microseconds.
    #[arg(long, default_value_t = 50.0)]
    pub exposure_us: f64,
    /// Run store folder (default: the rig's storage folder).
    #[arg(long)]
    pub store: Option<PathBuf>,
    /// Seed of the simulated camera.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Simulated camera fault: lose one frame after every N frames read out (the run counts
    /// and records the gaps).
    #[arg(long, value_name = "N")]
    pub sim_drop_every: Option<u64>,
    /// No live reconstruction.
    #[arg(long)]
    pub no_live: bool,
    /// Forward model of the live reconstruction.
    #[command(flatten)]
    pub model: ModelFlags,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// Runs `acquire`.
pub fn run(args: AcquireArgs) -> anyhow::Result<()> {
    if !args.sim {
        anyhow::bail!(
            "acquire without --sim talks to a running daemon, which this version does not have yet; \
             pass --sim to run the simulated rig in-process"
        );
    }
    let rig_config = RigConfig::sim();
    let replay = sim::shipped_replay()?;
    let sim_rig = sim::build(&replay, args.seed)?;
    if let Some(n) = args.sim_drop_every {
        sim_rig.faults.drop_periodically(n, 1);
    }
    let optics = sim_rig.optics.clone();
    let scene = parse_scatter_scene(
        &sim_rig.scene_toml,
        std::path::Path::new("<built-in sim scene>"),
    )
    .map_err(|e| anyhow::anyhow!("{e}"))?;
    let window = sim_rig.window;
    let live = if args.no_live {
        None
    } else {
        let slab = slab_scene(&scene, None, None, (32, 32, window.bins), &args.model)?;
        Some(LiveSetup {
            forward: Forward::new(slab),
            settings: Settings::default(),
            final_steps: 5,
        })
    };
    let store = RunStore::new(
        args.store
            .clone()
            .unwrap_or_else(|| rig_config.storage.folder.clone()),
    );
    let (model, kernel) = args.model.names();
    let setup = Setup {
        store,
        writer: WriterSettings {
            flush_interval: Duration::from_millis(rig_config.storage.flush_interval_ms),
            capacity: rig_config.storage.writer_capacity,
        },
        spec: RunSpec {
            config: json!({
                "rig": "built-in sim",
                "storage": {"flush_interval_ms": rig_config.storage.flush_interval_ms, "writer_capacity": rig_config.storage.writer_capacity},
                "laser": {"max_power_percent": rig_config.laser.max_power_percent, "wavelength_nm": rig_config.laser.wavelength_nm},
                "live_recon": {"model": model, "kernel": kernel},
                "sim": {"replay": "slab2x8-a", "seed": args.seed},
            }),
            devices: Default::default(),
            parameters: json!({}),
            scene_toml: Some(sim_rig.scene_toml.clone()),
        },
        window,
        increment_interval: Duration::from_millis(100),
        max_power_percent: rig_config.laser.max_power_percent,
        wavelength_nm: rig_config.laser.wavelength_nm,
        live,
    };
    let bad = |what: &str, v: f64| anyhow::anyhow!("--{what} = {v} must be positive and finite");
    if !(args.seconds.is_finite() && args.seconds > 0.0) {
        return Err(bad("seconds", args.seconds));
    }
    if !(args.exposure_us.is_finite() && args.exposure_us > 0.0) {
        return Err(bad("exposure-us", args.exposure_us));
    }
    let photon_target = match args.photons {
        Some(p) if !(p.is_finite() && p >= 1.0) => return Err(bad("photons", p)),
        p => p.map(|p| p as u64),
    };
    let request = Request {
        duration: Duration::from_secs_f64(args.seconds),
        photon_target,
        wavelength_nm: args.wavelength_nm,
        power_percent: args.power,
        exposure: Duration::from_secs_f64(args.exposure_us * 1e-6),
        mode: Mode::Timing,
    };
    let acq = match Acquisition::start(sim_rig.rig, request, setup) {
        Ok(a) => a,
        Err(r) => {
            let untouched = r.rig.source.describe();
            return Err(anyhow::Error::new(r.error).context(format!(
                "request refused; nothing was sent to the {untouched}"
            )));
        }
    };
    let tty = std::io::stderr().is_terminal();
    let mut last_line = std::time::Instant::now();
    while !acq.is_done() {
        std::thread::sleep(Duration::from_millis(100));
        if !tty && last_line.elapsed() < Duration::from_secs(1) {
            continue;
        }
        last_line = std::time::Instant::now();
        let p = acq.progress();
        let live = acq.snapshot().map_or("-".to_owned(), |s| {
            format!("{:.3} /mm", s.mu_s_prime_per_mm)
        });
        let line = format!(
            "{:<10} {:6.2} s  {:.3e} photons  {:.3e} photons/s  {} frames  {} dropped  live mu_s' {live}",
            p.state.as_str(),
            p.elapsed_s,
            p.photons as f64,
            p.photons_per_s,
            p.frames,
            p.dropped_frames
        );
        if tty {
            eprint!("\r{line}   ");
        } else {
            eprintln!("{line}");
        }
    }
    let o = acq.wait();
    if tty {
        eprintln!();
    }
    let run_id = o.manifest.as_ref().map(|m| m.run_id.clone());
    let folder = o.folder.as_ref().map(|f| f.display().to_string());
    let summary = json!({
        "run_id": run_id,
        "folder": folder,
        "state": o.state.as_str(),
        "run_state": o.manifest.as_ref().map(|m| m.state.as_str()),
        "reason": o.reason,
        "photons": o.progress.photons,
        "photons_outside_window": o.progress.photons_outside,
        "frames": o.progress.frames,
        "dropped_frames": o.progress.dropped_frames,
        "elapsed_s": o.progress.elapsed_s,
        "photons_per_s": o.progress.photons_per_s,
        "mu_s_prime_per_mm": o.snapshot.as_ref().map(|s| s.mu_s_prime_per_mm),
        "mu_a_per_mm": o.snapshot.as_ref().map(|s| s.mu_a_per_mm),
        "misfit": o.snapshot.as_ref().map(|s| s.misfit),
        "live_updates": o.live.steps,
        "live_merged": o.live_merged,
        // The laser's report, and the simulated laser's own state.
        "laser_emitting_after": o.laser_emitting_after.unwrap_or(true) || optics.emission(),
        "devices": {"source": o.rig.source.describe(), "camera": o.rig.camera.describe()},
    });
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!(
            "run {} {} ({:.3e} photons, {} frames, {} dropped) in {}",
            run_id.as_deref().unwrap_or("-"),
            o.state.as_str(),
            o.progress.photons as f64,
            o.progress.frames,
            o.progress.dropped_frames,
            folder.as_deref().unwrap_or("-")
        );
        if let Some(s) = &o.snapshot {
            println!(
                "live estimate: mu_s' = {:.4} /mm, mu_a = {:.5} /mm, misfit {:.3e}",
                s.mu_s_prime_per_mm, s.mu_a_per_mm, s.misfit
            );
        }
    }
    if o.state != State::Finished {
        return Err(anyhow::anyhow!(
            "acquisition {}: {}",
            o.state.as_str(),
            o.reason.unwrap_or_default()
        ))
        .context("the run keeps the data acquired so far");
    }
    Ok(())
}
