//! `allphotons acquire --sim`: a timed acquisition on the built-in simulated rig, in-process,
//! through the acquisition engine (`allphotons_engine::acquire`) and the run store.
//!
//! Progress goes to stderr (elapsed time, photons/s, the live mu_s'); the result to stdout: the
//! run id and folder, or with `--json` an object with `run_id`, `folder`, `photons`, `frames`,
//! `dropped_frames`, `mu_s_prime_per_mm`, `mu_a_per_mm` (the last live estimate, null if there
//! was none), `state` and `laser_emitting_after`. The exit code is 0 only for a finished run.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use allphotons_config::RigConfig;
use allphotons_drivers::codec::spad::Mode;
use anyhow::Context;
use clap::Args;
use serde_json::json;

use super::scatter_setup::ModelFlags;
use allphotons_engine::acquire::sim::{sim_rig, LiveRecon};
use allphotons_engine::acquire::until::Precision;
use allphotons_engine::acquire::{Acquisition, Request, State};

/// Arguments of `acquire`.
#[derive(Debug, Args)]
pub struct AcquireArgs {
    /// Run on the built-in simulated rig, in-process.
    #[arg(long, conflicts_with_all = ["server", "config"])]
    pub sim: bool,
    #[command(flatten)]
    pub daemon: crate::client::DaemonTarget,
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
    /// Stop early once the live estimate is this precise: `mu-s-prime:P%` or `mu-a:P%` (its
    /// 1-sigma counting-noise interval at most P % of its value); `--seconds` stays the time
    /// limit, and the manifest's `stopped_by` says which ended the run.
    #[arg(long, value_name = "QUANTITY:P%", value_parser = parse_until)]
    pub until: Option<Precision>,
    /// Camera frame period, microseconds.
    #[arg(long, default_value_t = 50.0)]
    pub exposure_us: f64,
    /// Photon mode: keep every detection (frame, pixel, TDC code, marker flags) in the run
    /// beside the histogram, for `runs export ID --format photon-hdf5`; at most
    /// 100,000,000 detections (limits::MAX_RUN_DETECTIONS), after which the run ends with
    /// `stopped_by` `detection_cap`.
    #[arg(long)]
    pub photon_mode: bool,
    /// Run store folder (default: the rig's storage folder; --sim only).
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

fn parse_until(text: &str) -> Result<Precision, String> {
    text.parse()
}

/// Runs `acquire`.
pub fn run(args: AcquireArgs) -> anyhow::Result<()> {
    if args.daemon.named() {
        if args.sim {
            anyhow::bail!("--sim runs the rig in-process and --server talks to a running daemon; pass one of them");
        }
        return remote(&args);
    }
    if !args.sim {
        anyhow::bail!(
            "acquire needs --server URL or --config rig.toml (a running `allphotons serve`), or \
             --sim (the simulated rig, in-process)"
        );
    }
    let rig_config = RigConfig::sim();
    let store = args
        .store
        .clone()
        .unwrap_or_else(|| rig_config.storage.folder.clone());
    let (sim_rig, template) = sim_rig(
        &rig_config,
        args.seed,
        args.model.to_model()?,
        LiveRecon::on_if(!args.no_live),
        store,
    )?;
    if let Some(n) = args.sim_drop_every {
        sim_rig.faults.drop_periodically(n, 1);
    }
    let optics = sim_rig.optics.clone();
    let setup = template.setup()?;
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
        until: args.until,
        wavelength_nm: args.wavelength_nm,
        power_percent: args.power,
        exposure: Duration::from_secs_f64(args.exposure_us * 1e-6),
        mode: Mode::Timing,
        photon_mode: args.photon_mode,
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
        let live = acq
            .snapshot()
            .map_or("-".to_owned(), |s| live_line(&s, args.until));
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
        "mu_s_prime_sigma_per_mm": o.snapshot.as_ref().and_then(|s| s.mu_s_prime_sigma_per_mm),
        "mu_a_sigma_per_mm": o.snapshot.as_ref().and_then(|s| s.mu_a_sigma_per_mm),
        "until": args.until.map(|u| u.to_string()),
        "stopped_by": o.manifest.as_ref().and_then(|m| m.stopped_by.clone()),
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

/// The live estimate for the progress line: mu_s' with its interval, and with `--until` the
/// precision reached against its target.
fn live_line(s: &allphotons_engine::acquire::live::Snapshot, until: Option<Precision>) -> String {
    let sigma = s
        .mu_s_prime_sigma_per_mm
        .map_or(String::new(), |v| format!(" +- {v:.3}"));
    let target = until.map_or(String::new(), |u| {
        let now = u
            .relative_of(s)
            .map_or("-".to_owned(), |r| format!("{:.2} %", 100.0 * r));
        format!("  precision {now} (target {u})")
    });
    format!("{:.3}{sigma} /mm{target}", s.mu_s_prime_per_mm)
}

/// `acquire --server URL`: starts the acquisition on a running daemon, follows it through
/// `GET /api/status` and prints the same summary as the in-process path.
fn remote(args: &AcquireArgs) -> anyhow::Result<()> {
    if args.store.is_some() || args.sim_drop_every.is_some() {
        anyhow::bail!(
            "--store and --sim-drop-every apply to --sim only; the daemon uses its own rig and store"
        );
    }
    let client = args.daemon.client()?;
    let server = client.base().to_owned();
    let mut body = json!({
        "duration_s": args.seconds,
        "wavelength_nm": args.wavelength_nm,
        "power_percent": args.power,
        "exposure_us": args.exposure_us,
    });
    if let Some(p) = args.photons {
        body["photon_target"] = json!(p);
    }
    if let Some(u) = args.until {
        body["until"] = json!(u.to_string());
    }
    if args.photon_mode {
        body["photon_mode"] = json!(true);
    }
    // SIGINT/SIGTERM while following the acquisition abort it on the daemon: the operator's
    // Ctrl-C stops the laser, not only the client. Installed before the start request.
    let interrupted = watch_signals()?;
    let started = client
        .post("/api/acquisitions", &body)
        .context("starting the acquisition")?;
    let mut abort_sent = false;
    let run_id = started["run_id"].as_str().unwrap_or_default().to_owned();
    let tty = std::io::stderr().is_terminal();
    let mut last_line: Option<std::time::Instant> = None;
    let a = loop {
        let status = client.get("/api/status")?;
        let a = status["acquisition"].clone();
        if a["run_id"].as_str() != Some(run_id.as_str()) {
            anyhow::bail!(
                "the daemon's current acquisition is no longer run {run_id} (now {}); see `allphotons runs` on the daemon's store",
                a["run_id"]
            );
        }
        let state = a["state"].as_str().unwrap_or_default();
        let done = matches!(state, "finished" | "aborted" | "failed");
        if !done && !abort_sent && interrupted.load(Ordering::SeqCst) {
            abort_sent = true;
            eprintln!("interrupted: aborting run {run_id} on the daemon");
            if let Err(e) = client.post("/api/acquisitions/current/abort", &json!({})) {
                eprintln!("warning: {e:#}");
            }
            continue;
        }
        if done || !last_line.is_some_and(|t| t.elapsed() < Duration::from_secs(1) && !tty) {
            last_line = Some(std::time::Instant::now());
            let live = a["live"]["mu_s_prime_per_mm"]
                .as_f64()
                .map_or("-".to_owned(), |m| format!("{m:.3} /mm"));
            let line = format!(
                "{:<10} {:6.2} s  {:.3e} photons  {:.3e} photons/s  {} frames  {} dropped  live mu_s' {live}",
                state,
                a["elapsed_s"].as_f64().unwrap_or(0.0),
                a["photons"].as_f64().unwrap_or(0.0),
                a["photons_per_s"].as_f64().unwrap_or(0.0),
                a["frames"],
                a["dropped_frames"]
            );
            if tty {
                eprint!("\r{line}   ");
            } else {
                eprintln!("{line}");
            }
        }
        if done {
            break a;
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    if tty {
        eprintln!();
    }
    let state = a["state"].as_str().unwrap_or_default().to_owned();
    let summary = json!({
        "run_id": run_id,
        "folder": a["folder"],
        "state": state,
        "reason": a["reason"],
        "photons": a["photons"],
        "photons_outside_window": a["photons_outside_window"],
        "frames": a["frames"],
        "dropped_frames": a["dropped_frames"],
        "elapsed_s": a["elapsed_s"],
        "photons_per_s": a["photons_per_s"],
        "mu_s_prime_per_mm": a["live"]["mu_s_prime_per_mm"],
        "mu_a_per_mm": a["live"]["mu_a_per_mm"],
        "misfit": a["live"]["misfit"],
        "laser_emitting_after": a["laser_emitting_after"],
        "server": server,
    });
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!(
            "run {run_id} {state} ({:.3e} photons, {} frames, {} dropped) in {}",
            a["photons"].as_f64().unwrap_or(0.0),
            a["frames"],
            a["dropped_frames"],
            a["folder"].as_str().unwrap_or("-")
        );
    }
    if state != "finished" {
        anyhow::bail!(
            "acquisition {state}: {}; the run keeps the data acquired so far",
            a["reason"].as_str().unwrap_or_default()
        );
    }
    Ok(())
}

/// Sets the returned flag on the first SIGINT or SIGTERM (handlers installed before return).
pub fn watch_signals() -> anyhow::Result<Arc<AtomicBool>> {
    let flag = Arc::new(AtomicBool::new(false));
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("cannot start the signal runtime")?;
    let mut signals = runtime
        .block_on(async { allphotons_service::signal::Signals::install() })
        .context("cannot install the SIGINT/SIGTERM handlers")?;
    let set = Arc::clone(&flag);
    std::thread::Builder::new()
        .name("signals".into())
        .spawn(move || {
            runtime.block_on(signals.recv());
            set.store(true, Ordering::SeqCst);
        })
        .context("cannot start the signal thread")?;
    Ok(flag)
}
