//! `allphotons scan --sim`: a stage scan on the built-in simulated tag rig, in-process
//! (`allphotons_engine::scan`): at each point move, wait for move-complete, settle, count with emission on,
//! localize, record; then the report (per-point estimate against the commanded position, the
//! fitted stage -> wall transform and its RMS error) as JSON, a markdown table and a PNG.
//!
//! The plan comes from `--plan scan.toml` (see `allphotons_config::scan`) or from the flags
//! (`--x-mm first,last,count --z-mm first,last,count`, `--dwell-s`, ...). `--resume DIR`
//! continues an interrupted scan at its first unfinished point. Progress goes to stderr; the
//! result to stdout: the folder and RMS error, or with `--json` the report.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

use allphotons_config::scan::ScanFile;
use allphotons_config::{parse_scan_plan, ScanPlan};
use allphotons_recon::localize::Background;
use allphotons_sim_devices::rig::{hidden_tag_rig, SimOptics, SourceConfig};
use allphotons_sim_devices::scene::{TagScene, TagSceneConfig};
use allphotons_sim_devices::stage::AxisConfig;
use anyhow::Context;
use clap::Args;

use allphotons_engine::scan::{
    create_scan, preflight, read_setup, report, run_scan, write_report, ScanDevices, ScanEnd,
    ScanSetup,
};

/// Arguments of `scan`.
#[derive(Debug, Args)]
pub struct ScanArgs {
    /// Run on the built-in simulated tag rig (a tag on a 2-axis stage, 32 x 32 counting camera).
    #[arg(long, conflicts_with_all = ["server", "config"])]
    pub sim: bool,
    /// The daemon to run the scan on and follow (instead of --sim).
    #[command(flatten)]
    pub daemon: crate::client::DaemonTarget,
    /// Plan file (`[scan]` section); the flags below override nothing when it is given.
    #[arg(long, conflicts_with_all = ["x_mm", "z_mm", "resume", "adaptive"])]
    pub plan: Option<PathBuf>,
    /// Axis-0 grid: first,last,count (mm).
    #[arg(long, value_parser = parse_triple, requires = "z_mm")]
    pub x_mm: Option<(f64, f64, usize)>,
    /// Axis-1 grid: first,last,count (mm).
    #[arg(long, value_parser = parse_triple, requires = "x_mm")]
    pub z_mm: Option<(f64, f64, usize)>,
    /// Counting time per point and repeat, s.
    #[arg(long)]
    pub dwell_s: Option<f64>,
    /// Settling time after move-complete, s.
    #[arg(long)]
    pub settle_s: Option<f64>,
    /// Camera frame period, ms.
    #[arg(long)]
    pub exposure_ms: Option<f64>,
    /// Acquisitions per point.
    #[arg(long)]
    pub repeats: Option<usize>,
    /// AOTF wavelength, nm.
    #[arg(long)]
    pub wavelength_nm: Option<f64>,
    /// Laser power, percent.
    #[arg(long)]
    pub power: Option<f64>,
    /// Most tags per localization.
    #[arg(long)]
    pub max_tags: Option<usize>,
    /// Adaptive dwell: each point counts in steps of --dwell-s until its tags are located as
    /// well as --until asks (or --max-dwell-s has passed).
    #[arg(long, requires = "until")]
    pub adaptive: bool,
    /// The precision an adaptive point stops at: `tag-mm:P`, every tag's 1-sigma at most P mm
    /// on every axis.
    #[arg(long, value_name = "tag-mm:P", requires = "adaptive")]
    pub until: Option<String>,
    /// Longest counting time of an adaptive point, s (default 20 x --dwell-s).
    #[arg(long, requires = "adaptive")]
    pub max_dwell_s: Option<f64>,
    /// New scan folder (in-process; the daemon chooses its own under its store).
    #[arg(long, required_unless_present_any = ["resume", "server", "config"])]
    pub out: Option<PathBuf>,
    /// Continue the scan in this folder at its first unfinished point.
    #[arg(long, conflicts_with_all = ["out", "server", "config"])]
    pub resume: Option<PathBuf>,
    /// Seed of the simulated camera.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

fn parse_triple(s: &str) -> Result<(f64, f64, usize), String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let [a, b, n] = parts.as_slice() else {
        return Err(format!("{s:?}: give first,last,count, e.g. 10,40,4"));
    };
    let num = |v: &str| v.parse::<f64>().map_err(|e| format!("{v:?}: {e}"));
    Ok((
        num(a)?,
        num(b)?,
        n.parse().map_err(|e| format!("{n:?}: count: {e}"))?,
    ))
}

/// The plan from the file or the flags.
fn plan_of(a: &ScanArgs) -> anyhow::Result<ScanPlan> {
    if let Some(path) = &a.plan {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("{}: cannot read the scan plan", path.display()))?;
        return Ok(parse_scan_plan(&text, path)?);
    }
    let file = ScanFile {
        x_mm: a.x_mm,
        z_mm: a.z_mm,
        points_mm: None,
        dwell_s: a.dwell_s,
        settle_s: a.settle_s,
        exposure_ms: a.exposure_ms,
        repeats: a.repeats,
        wavelength_nm: a.wavelength_nm,
        power_percent: a.power,
        max_tags: a.max_tags,
        until: a.until.clone(),
        max_dwell_s: a.max_dwell_s,
    };
    Ok(ScanPlan::validate(file, Path::new("command line"))?)
}

/// The simulated tag rig's scene (also what tests compare against).
pub fn sim_scene() -> anyhow::Result<TagScene> {
    Ok(TagScene::new(TagSceneConfig::example())?)
}

/// The simulated stage's axes: 50 mm of travel at 100 mm/s (1000 mm/s^2), a motorised stage
/// quick enough that a 4 x 4 scan takes seconds.
pub fn sim_axes() -> Vec<AxisConfig> {
    let axis = AxisConfig {
        velocity_mm_s: 100.0,
        acceleration_mm_s2: 1000.0,
        ..AxisConfig::travel_50mm()
    };
    vec![axis, axis]
}

/// The simulated tag rig's devices (the camera's random seed `seed`).
pub fn sim_devices(seed: u64) -> anyhow::Result<ScanDevices> {
    Ok(sim_devices_and_optics(seed)?.0)
}

/// As [`sim_devices`], with the tag rig's optical state (whether its laser is emitting).
pub fn sim_devices_and_optics(seed: u64) -> anyhow::Result<(ScanDevices, SimOptics)> {
    let rig = hidden_tag_rig(sim_scene()?, sim_axes(), SourceConfig::default(), seed)?;
    let devices = ScanDevices {
        source: Box::new(rig.source),
        camera: Box::new(rig.camera),
        stage: Box::new(rig.stage),
    };
    Ok((devices, rig.optics))
}

/// Turns a plan into the setup of a scan on the simulated tag rig (its wall, hidden volume and
/// `devices`' identities).
pub fn sim_setup(
    scene: &TagScene,
    devices: &ScanDevices,
) -> impl Fn(ScanPlan) -> ScanSetup + Send + 'static {
    let wall = scene.wall();
    let (shape, points, normal) = (
        (wall.rows(), wall.cols()),
        wall.points().to_vec(),
        wall.normals()[0],
    );
    let identities = vec![
        (
            "source".to_owned(),
            format!("{:?}", devices.source.describe()),
        ),
        ("camera".to_owned(), devices.camera.describe()),
        ("stage".to_owned(), devices.stage.describe()),
    ];
    move |plan| ScanSetup {
        plan,
        wall_shape: shape,
        wall_points_m: points.clone(),
        wall_normal: normal,
        hidden_volume_m: ([-0.4, -0.4, 0.01], [0.4, 0.4, 1.0]),
        devices: identities.clone(),
        move_timeout_s: 30.0,
        // Dark counts and ambient light are constant over the wall in the simulated room; a
        // lab with a window or a lamp would add the linear and quadratic terms.
        backgrounds: vec![Background::Constant.name().to_string()],
    }
}

/// `scan --server URL`: posts the plan to the daemon, follows `GET /api/scans/{id}` and prints
/// the same result as the in-process scan; Ctrl-C cancels the scan on the daemon.
fn remote(a: &ScanArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        a.out.is_none(),
        "--out applies to the in-process scan; the daemon writes under its store (scans/ID)"
    );
    let plan = plan_of(a)?;
    let client = a.daemon.client()?;
    let body = serde_json::json!({
        "points_mm": plan.points_mm,
        "dwell_s": plan.dwell_s,
        "settle_s": plan.settle_s,
        "exposure_ms": plan.exposure_ms,
        "repeats": plan.repeats,
        "wavelength_nm": plan.wavelength_nm,
        "power_percent": plan.power_percent,
        "max_tags": plan.max_tags,
    });
    let interrupted = super::acquire::watch_signals()?;
    let started = client
        .post("/api/scans", &body)
        .context("starting the scan")?;
    let id = started["id"].as_str().unwrap_or_default().to_owned();
    let mut abort_sent = false;
    let mut shown = 0;
    let v = loop {
        let v = client.get(&format!("/api/scans/{id}"))?;
        let state = v["state"].as_str().unwrap_or_default();
        let done = v["done"].as_u64().unwrap_or(0);
        if done > shown {
            shown = done;
            eprintln!(
                "point {done}/{}: {} photons",
                v["total"], v["last_point"]["photons"]
            );
        }
        if state != "running" {
            break v;
        }
        if !abort_sent && interrupted.load(std::sync::atomic::Ordering::SeqCst) {
            abort_sent = true;
            eprintln!("interrupted: cancelling scan {id} on the daemon");
            if let Err(e) = client.post("/api/scans/current/abort", &serde_json::json!({})) {
                eprintln!("warning: {e:#}");
            }
            continue;
        }
        std::thread::sleep(std::time::Duration::from_millis(200));
    };
    let state = v["state"].as_str().unwrap_or_default();
    if a.json {
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!(
            "scan {id} {state}: {}/{} points in {}, RMS error {} mm after the stage -> wall fit",
            v["done"],
            v["total"],
            v["folder"].as_str().unwrap_or("-"),
            v["rms_error_m"]
                .as_f64()
                .map_or("-".to_owned(), |r| format!("{:.3}", r * 1e3))
        );
    }
    anyhow::ensure!(
        state == "complete",
        "scan {state}: {}; the folder keeps the recorded points",
        v["reason"].as_str().unwrap_or("cancelled")
    );
    Ok(())
}

/// Runs `scan`.
pub fn run(a: ScanArgs) -> anyhow::Result<()> {
    if a.daemon.named() {
        return remote(&a);
    }
    anyhow::ensure!(
        a.sim,
        "scan needs --sim (the simulated tag rig, in-process) or --server URL (a running \
         `allphotons serve`)"
    );
    let dir = match (&a.resume, &a.out) {
        (Some(dir), _) => {
            read_setup(dir)?;
            dir.clone()
        }
        (None, Some(out)) => {
            let plan = plan_of(&a)?;
            let mut devices = sim_devices(a.seed)?;
            // Everything is checked before the folder exists: the rig's laser limits (the
            // built-in sim rig's `[laser]`) and the stage's soft limits.
            let source = a.plan.clone().unwrap_or_else(|| "command line".into());
            preflight(
                &mut devices,
                &plan,
                &allphotons_config::RigConfig::sim().laser,
                &source,
            )?;
            let setup = sim_setup(&sim_scene()?, &devices)(plan);
            create_scan(out, &setup)?;
            out.clone()
        }
        (None, None) => anyhow::bail!("give --out DIR for a new scan or --resume DIR"),
    };
    let mut devices = sim_devices(a.seed)?;
    let cancel = AtomicBool::new(false);
    let tty = std::io::stderr().is_terminal();
    let end = run_scan(&dir, &mut devices, &cancel, |p, r| {
        let tag = r.tags.first().map_or("no tag".to_string(), |t| {
            format!(
                "tag at ({:.1}, {:.1}, {:.1}) mm",
                t.position_m[0] * 1e3,
                t.position_m[1] * 1e3,
                t.position_m[2] * 1e3
            )
        });
        let resumed = if p.resumed_from > 0 {
            format!(" (resumed after {})", p.resumed_from)
        } else {
            String::new()
        };
        let line = format!(
            "point {}/{}{resumed} (x {:.2} mm, z {:.2} mm): {} photons, {tag}",
            p.done, p.total, r.commanded_mm[0], r.commanded_mm[1], r.photons
        );
        if tty {
            eprint!("\r{line}\x1b[K");
        } else {
            eprintln!("{line}");
        }
    })?;
    if tty {
        eprintln!();
    }
    anyhow::ensure!(
        end == ScanEnd::Complete,
        "scan cancelled; resume with --resume {}",
        dir.display()
    );
    let r = report(&dir)?;
    let files = write_report(&dir, &r)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        println!(
            "scan {}: {} points, RMS error {:.3} mm after the stage -> wall fit (RMS Fisher uncertainty {:.3} mm); {}",
            dir.display(),
            r.points.len(),
            r.rms_error_m * 1e3,
            r.rms_uncertainty_m * 1e3,
            files
                .iter()
                .map(|f| f.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    Ok(())
}
