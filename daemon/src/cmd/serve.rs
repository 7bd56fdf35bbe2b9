//! `allphotons serve [--config rig.toml | --sim] [--listen ADDR] [--token T]`: the lab daemon
//! (`allphotons_service`) on a rig.
//!
//! The first line on stdout is `listening on http://ADDR` with the bound address (so
//! `--listen 127.0.0.1:0` can be used and read back); everything else is tracing logs on
//! stderr, human-readable or one JSON object per line (the global `--log-format json`),
//! filtered by `RUST_LOG` (default `info` for `serve`; see `crate::logging`).
//!
//! Devices come from the rig file (`allphotons_engine::rig::open_devices`): the camera first
//! (the PF32 through the vendor's library, or a `spad-usb` camera on USB by id or address),
//! the SuperK (+ SELECT on its bus, or beside an LMM5 on HID) and an APT or Zaber stage
//! through the real drivers on their serial ports (a lab port or an emulator's pty); otherwise
//! the camera is simulated (`driver = "sim"`; beside a real laser it sees the laser's
//! acknowledged state). A camera or laser whose link goes down is reopened every second, which
//! is how a re-plugged USB device is picked up. What the service cannot drive is refused with
//! the devices named, before anything is opened. The acquisitions' scene and time window
//! are those of the simulated rig in either case (rig.toml does not describe the scene yet).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use allphotons_config::{parse_rig, DriverName, RigConfig};
use allphotons_drivers::device::Instrument;
use anyhow::Context;
use clap::Args;

use allphotons_engine::acquire::sim::{sim_rig, LiveRecon};
use allphotons_engine::rig::Buses;
use allphotons_engine::scatter_setup::ReconModel;
use allphotons_runstore::RunStore;
use allphotons_service::{check_listen, controller::Parts, Options};

/// Arguments of `serve`.
#[derive(Debug, Args)]
pub struct ServeArgs {
    /// The rig file (devices, limits, storage, API address and token, live-recon settings).
    #[arg(long, value_name = "rig.toml", conflicts_with = "sim")]
    pub config: Option<PathBuf>,
    /// Serve the built-in simulated rig.
    #[arg(long)]
    pub sim: bool,
    /// Listen address (default: the rig's `api.listen`, 127.0.0.1:7878); port 0 picks a free one.
    #[arg(long, value_name = "ADDR")]
    pub listen: Option<SocketAddr>,
    /// Bearer token required on every request (default: the rig's `api.token`); needed to
    /// listen on a non-loopback address.
    #[arg(
        long,
        value_name = "T",
        env = "ALLPHOTONS_TOKEN",
        hide_env_values = true
    )]
    pub token: Option<String>,
    /// Run store folder (default: the rig's `storage.folder`).
    #[arg(long, value_name = "DIR")]
    pub store: Option<PathBuf>,
    /// Longest graceful shutdown on SIGINT/SIGTERM, s: abort, laser off, run finalized.
    #[arg(long, default_value_t = 10.0, value_name = "S")]
    pub shutdown_deadline_s: f64,
    /// Seed of the simulated camera.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Simulated camera fault: unplug the camera when its frame counter reaches N (the
    /// service then reopens it, as it would a real camera that was replugged).
    #[arg(long, value_name = "N", hide = true)]
    pub sim_disconnect_at_frame: Option<u64>,
}

/// The rig, its name, and the rig file's text as it was read (`None`: built in).
fn load_rig(args: &ServeArgs) -> anyhow::Result<(RigConfig, String, Option<String>)> {
    match (&args.config, args.sim) {
        (Some(path), false) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read the rig file {}", path.display()))?;
            let rig = parse_rig(&text, path).map_err(|e| anyhow::anyhow!("{e}"))?;
            Ok((rig, path.display().to_string(), Some(text)))
        }
        (None, true) => Ok((RigConfig::sim(), "built-in sim".to_owned(), None)),
        _ => anyhow::bail!("serve needs a rig: pass --sim or --config rig.toml"),
    }
}

/// Runs `serve`.
pub fn run(args: ServeArgs) -> anyhow::Result<()> {
    let (rig_config, rig_name, rig_text) = load_rig(&args)?;
    let listen = args.listen.unwrap_or(rig_config.api.listen);
    let token = args.token.clone().or_else(|| rig_config.api.token.clone());
    check_listen(listen, token.as_deref())?;
    if !(args.shutdown_deadline_s.is_finite() && args.shutdown_deadline_s > 0.0) {
        anyhow::bail!(
            "--shutdown-deadline-s = {} must be positive",
            args.shutdown_deadline_s
        );
    }
    let refused = allphotons_engine::rig::unsupported(&rig_config);
    if !refused.is_empty() {
        anyhow::bail!(
            "{rig_name}: the service cannot drive {}; nothing was opened",
            refused.join("; ")
        );
    }
    let model = ReconModel::live(&rig_config.recon);
    let store_root = args
        .store
        .clone()
        .unwrap_or_else(|| rig_config.storage.folder.clone());
    let (mut sim, template) = sim_rig(
        &rig_config,
        args.seed,
        model,
        LiveRecon::On,
        store_root.clone(),
    )?;
    let mut template = template.with_rig_name(rig_name.clone());
    // Each run's provenance lists the rig file as it was read here.
    if let (Some(path), Some(text)) = (&args.config, &rig_text) {
        template = template.with_rig_file(path, text.as_bytes());
    }
    if let Some(n) = args.sim_disconnect_at_frame {
        sim.faults.disconnect_at_frame(n);
    }
    // The hardware rig.toml names (camera first, then laser, then stage), on the machine's
    // own USB and HID buses; simulated devices stay those of `sim`.
    let devices = allphotons_engine::rig::open_devices(&rig_config, &Buses::system(), &sim.optics)?;
    if let Some(camera) = devices.camera {
        tracing::info!(message = "Camera connected.", device = %camera.describe());
        sim.rig.camera = camera;
    }
    let real_laser = devices.source.is_some();
    if let Some(source) = devices.source {
        // A real-protocol laser beside the simulated camera: the camera sees the laser's
        // acknowledged state (allphotons_engine::rig::MirroredSource).
        tracing::info!(message = "Laser connected.", device = %source.describe(), watchdog_armed = true);
        sim.rig.source = source;
    }
    let stage = devices.stage;
    if let Some(stage) = &stage {
        tracing::info!(message = "Stage connected.", device = %stage.describe());
    }
    // Scans run on the simulated tag rig (its own source, counting camera and stage, which
    // carries the tag) when the rig's stage is simulated. A hardware stage needs the relay
    // wall's geometry, which rig.toml does not describe yet.
    let (scan, no_scan) = match &rig_config.devices.stage {
        Some(dev) if dev.driver == DriverName::Sim => {
            let (devices, optics) = super::scan::sim_devices_and_optics(args.seed)?;
            let make = super::scan::sim_setup(&super::scan::sim_scene()?, &devices);
            let parts = allphotons_service::scans::ScanParts {
                devices,
                make_setup: Box::new(make),
                laser: rig_config.laser.clone(),
                emission_probe: Some(Box::new(move || optics.emission())),
            };
            (Some(parts), String::new())
        }
        Some(dev) => (
            None,
            format!(
                "devices.stage (driver \"{}\") is a hardware stage, and a scan also needs the relay wall's geometry, \
                 which rig.toml does not describe yet; scans run on the simulated tag rig \
                 (devices.stage driver = \"sim\", or --sim)",
                dev.driver
            ),
        ),
        None => (None, "the rig has no [devices.stage]".to_owned()),
    };
    let optics = sim.optics.clone();
    let (spec, reopen_optics, faults) = (
        sim.camera_spec.clone(),
        sim.optics.clone(),
        sim.faults.clone(),
    );
    let parts = Parts {
        rig: sim.rig,
        rig_name,
        setup: Box::new(move || template.setup().map_err(|e| format!("{e:#}"))),
        store_root: store_root.clone(),
        // With a real laser its own status is the word on emission, not the mirror.
        emission_probe: (!real_laser).then(|| {
            Box::new(move || optics.emission()) as allphotons_service::controller::EmissionProbe
        }),
        reopen_camera: Some(devices.reopen_camera.unwrap_or_else(|| {
            Box::new(move |attempt| {
                spec.reopen(&reopen_optics, &faults, attempt)
                    .map(|c| Box::new(c) as Box<dyn Instrument>)
                    .map_err(|e| e.to_string())
            })
        })),
        reopen_source: devices.reopen_source,
        stage,
        scan,
        no_scan,
    };
    let store = RunStore::new(store_root);
    let marked = store.mark_interrupted_runs();
    if !marked.is_empty() {
        tracing::warn!(message = "Runs left running by a dead writer marked interrupted.", runs = %marked);
    }
    let options = Options {
        listen,
        token,
        allowed_hosts: rig_config.api.allowed_hosts.clone(),
        deadline: Duration::from_secs_f64(args.shutdown_deadline_s),
        store,
    };
    Ok(allphotons_service::run(options, parts)?)
}
