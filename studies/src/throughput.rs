//! `allphotons bench throughput`: one table of the speed figures (issue 8, item 5), each next
//! to its reference measured in the same run: ingest against the simulated camera alone and the
//! goal, Monte Carlo against one core and MCX-CL (run in the same session when pmcxcl is
//! installed, else only the figure quoted in issue 4), reconstruction against the JAX
//! reference and localization against the SciPy reference (both skipped, with the reason, when
//! their Python is not installed).

use std::fmt::Write as _;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use serde_json::{json, Value};

use crate::ingest::{measure as measure_ingest, IngestOptions};
use crate::localize::{measure_localize, LocalizeBenchOptions};
use crate::speed::{measure_mc, measure_recon, McOptions, ReconOptions};

/// Options of `bench throughput` (the flags of the same names).
#[derive(Debug, Clone, PartialEq)]
pub struct ThroughputOptions {
    /// Output folder (docs/bench in the repository): throughput.md, throughput.json.
    pub out: PathBuf,
    /// Work folder for the cases (removed afterwards).
    pub work: PathBuf,
    /// Python with jax (recon reference) and scipy + scikit-learn (localization reference);
    /// env ALLPHOTONS_REF_PYTHON, else python3.
    pub reference_python: Option<String>,
    /// Folder of the Python references (`api_jax.py`, `localize_scipy.py`; not shipped); env
    /// ALLPHOTONS_REFERENCE_DIR.
    pub reference_dir: Option<PathBuf>,
    /// Seconds per ingest run.
    pub ingest_seconds: f64,
    /// Monte Carlo photons (2 x 8 mm slab, all cores).
    pub mc_photons: u64,
}

fn num(v: &Value) -> f64 {
    v.as_f64().unwrap_or(f64::NAN)
}

fn sci(v: f64) -> String {
    if v.is_finite() {
        format!("{v:.3e}")
    } else {
        "-".into()
    }
}

/// Runs `bench throughput`.
pub fn throughput(a: ThroughputOptions) -> anyhow::Result<()> {
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let t0 = Instant::now();
    let load = || {
        std::fs::read_to_string("/proc/loadavg")
            .ok()
            .and_then(|l| l.split_whitespace().next().map(str::to_owned))
            .unwrap_or_else(|| "?".into())
    };
    let load_start = load();
    let ingest = measure_ingest(&IngestOptions {
        seconds: a.ingest_seconds,
        out: a.work.join("ingest"),
        pf32_library: None,
        json: true,
    })?;
    let mc = measure_mc(&McOptions {
        photons: a.mc_photons,
        thesis_photons: 20_000,
        threads: 0,
        reference_python: a.reference_python.clone(),
        reference_script: PathBuf::from("tools/reference/mcxcl_slab.py"),
        reference_photons: 1_000_000,
        json: true,
    })?;
    let recon = measure_recon(&ReconOptions {
        out: a.work.join("recon"),
        repeat: 3,
        reference_python: a.reference_python.clone(),
        reference_script: a.reference_dir.as_ref().map(|d| d.join("api_jax.py")),
        json: true,
    })?;
    let (localize, _) = measure_localize(&LocalizeBenchOptions {
        out: a.work.join("localize"),
        repeat: 5,
        pixels: 64,
        reference_python: a.reference_python.clone(),
        reference_script: a
            .reference_dir
            .as_ref()
            .map(|d| d.join("localize_scipy.py")),
        case: None,
        json: true,
    })?;
    std::fs::remove_dir_all(&a.work).ok();
    let mut md = String::from("# Throughput (`allphotons bench throughput`)\n\n");
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let _ = writeln!(
        md,
        "Every figure next to the reference it is compared with, measured in the same run on this machine ({cores} cores, shared with other work: indicative, +-30 %; \
         1-minute load average {load_start} at the start, {{LOAD_END}} at the end: above {cores} the figures are slowed by other jobs). \
         Ratio > 1 means allphotons is faster (or above the goal).\n"
    );
    md.push_str("| what | allphotons | reference (same run unless noted) | reference value | ratio |\n|---|---|---|---|---|\n");
    let row = |md: &mut String, what: &str, ours: String, rname: &str, rval: String, ratio: f64| {
        let r = if ratio.is_finite() {
            format!("{ratio:.2}x")
        } else {
            "-".into()
        };
        let _ = writeln!(md, "| {what} | {ours} | {rname} | {rval} | {r} |");
    };
    let alone = &ingest["camera_alone"];
    let full = &ingest["engine_on_full_frames"];
    let pregen = &ingest["engine_on_pregenerated"];
    let sim = &ingest["engine_on_sim_camera"];
    let goal_f = num(&ingest["goal_frames_per_s"]);
    let goal_p = num(&ingest["goal_photons_per_s"]);
    row(
        &mut md,
        "ingest, engine on pre-generated full frames (1024 photons/frame), frames/s",
        sci(num(&full["frames_per_s"])),
        "goal: 5x PF32 full-frame rate (constant)",
        sci(goal_f),
        num(&full["frames_per_s"]) / goal_f,
    );
    row(
        &mut md,
        "ingest, same run, photons/s",
        sci(num(&full["photons_per_s"])),
        "goal: 5 x 250 kfps x 1024 px (constant)",
        sci(goal_p),
        num(&full["photons_per_s"]) / goal_p,
    );
    row(
        &mut md,
        &format!(
            "ingest, engine on pre-generated simulated frames ({:.0} photons/frame), frames/s",
            num(&pregen["photons_per_frame"])
        ),
        sci(num(&pregen["frames_per_s"])),
        "goal (constant)",
        sci(goal_f),
        num(&pregen["frames_per_s"]) / goal_f,
    );
    row(
        &mut md,
        "ingest, engine on the simulated camera at 1 us exposure, frames/s",
        sci(num(&sim["frames_per_s"])),
        "simulated camera alone, no engine",
        sci(num(&alone["frames_per_s"])),
        num(&sim["frames_per_s"]) / num(&alone["frames_per_s"]),
    );
    let free = &ingest["engine_on_free_running_sim_camera"];
    let free_alone = &ingest["camera_alone_free_running"];
    row(
        &mut md,
        &format!(
            "ingest, engine on the free-running simulated camera (4 us frames, {:.1} photons/frame), frames/s",
            num(&free["photons_per_frame"])
        ),
        sci(num(&free["frames_per_s"])),
        "the free-running simulated camera alone, no engine",
        sci(num(&free_alone["frames_per_s"])),
        num(&free["frames_per_s"]) / num(&free_alone["frames_per_s"]),
    );
    let drops = [sim, free, pregen, full]
        .iter()
        .map(|v| {
            format!(
                "{} ({})",
                v["dropped_frames"],
                v["state"].as_str().unwrap_or("?")
            )
        })
        .collect::<Vec<_>>()
        .join(", ");
    row(
        &mut md,
        "dropped frames in the four ingest runs (run state)",
        drops,
        "must be 0",
        "0".into(),
        f64::NAN,
    );
    for (name, v) in [("simulated camera", sim), ("full frames", full)] {
        let l = &v["latency_ms"];
        row(&mut md, &format!("snapshot latency at 10 Hz, {name}: newest frame -> snapshot, median ms (p95; mean photon; oldest frame)"), format!("{:.1} ({:.1}; {:.1}; {:.1})", num(&l["newest_frame_median"]), num(&l["newest_frame_p95"]), num(&l["mean_photon_median"]), num(&l["oldest_frame_median"])), "goal < 100 ms", "100".into(), 100.0 / num(&l["newest_frame_median"]));
    }
    let one = &mc["slab_2x8mm"]["one_core"];
    let all = &mc["slab_2x8mm"]["all_cores"];
    row(
        &mut md,
        "Monte Carlo, 2 x 8 mm slab, scattering events/s, all cores",
        sci(num(&all["scattering_events_per_s"])),
        "same code on 1 core",
        sci(num(&one["scattering_events_per_s"])),
        num(&all["scattering_events_per_s"]) / num(&one["scattering_events_per_s"]),
    );
    let peer = &mc["slab_2x8mm"]["mcx_cl_same_run"];
    if peer.get("unavailable").is_none() {
        row(
            &mut md,
            "Monte Carlo, 2 x 8 mm slab, photons/s, all cores",
            sci(num(&all["photons_per_s"])),
            "MCX-CL on PoCL, same slab, same run",
            sci(num(&peer["photons_per_s"])),
            num(&all["photons_per_s"]) / num(&peer["photons_per_s"]),
        );
    }
    row(
        &mut md,
        "Monte Carlo, 2 x 8 mm slab, photons/s, all cores",
        sci(num(&all["photons_per_s"])),
        "MCX-CL on PoCL, 2 cores (the figure quoted in issue 4)",
        sci(num(&mc["slab_2x8mm"]["mcx_cl_reported_photons_per_s"])),
        num(&all["photons_per_s"]) / num(&mc["slab_2x8mm"]["mcx_cl_reported_photons_per_s"]),
    );
    let th = &mc["thesis_30mm_g0.9"];
    row(
        &mut md,
        "Monte Carlo, thesis slab (30 mm, g = 0.9), events/s, all cores",
        sci(num(&th["all_cores"]["scattering_events_per_s"])),
        "same code on 1 core",
        sci(num(&th["one_core"]["scattering_events_per_s"])),
        num(&th["all_cores"]["scattering_events_per_s"])
            / num(&th["one_core"]["scattering_events_per_s"]),
    );
    let ref_run = num(&recon["reference"]["run_s"]);
    let note = |v: &Value| -> String {
        v["unavailable"].as_str().map_or(String::new(), |e| {
            format!(" (not run: {})", e.lines().next().unwrap_or(""))
        })
    };
    let rn = note(&recon["reference"]);
    row(
        &mut md,
        "reconstruction, 32 x 32 x 64, whole `allphotons recon` process, s",
        format!("{:.3}", num(&recon["recon_process_s"])),
        &format!("JAX reference, compiled run{rn}"),
        format!("{:.3}", ref_run),
        ref_run / num(&recon["recon_process_s"]),
    );
    row(
        &mut md,
        "reconstruction, thesis schedule in-process, s",
        format!("{:.3}", num(&recon["thesis_schedule_s"])),
        &format!("JAX reference (thesis schedule){rn}"),
        format!("{:.3}", ref_run),
        ref_run / num(&recon["thesis_schedule_s"]),
    );
    row(
        &mut md,
        "reconstruction, default schedule in-process, s",
        format!("{:.3}", num(&recon["default_schedule_s"])),
        "thesis schedule in-process",
        format!("{:.3}", num(&recon["thesis_schedule_s"])),
        num(&recon["thesis_schedule_s"]) / num(&recon["default_schedule_s"]),
    );
    row(
        &mut md,
        "reconstruction, one streaming update, ms",
        format!("{:.1}", 1e3 * num(&recon["streaming_update_s"])),
        "10 Hz refresh budget",
        "100".into(),
        0.1 / num(&recon["streaming_update_s"]),
    );
    for c in &localize {
        let name = c["case"].as_str().unwrap_or("?");
        let r = &c["reference"];
        let rt = num(&r["time_s"]);
        row(
            &mut md,
            &format!(
                "localization {name} (64 x 64 px, {:.0e} photons), ms (RMS error mm)",
                num(&c["photons"])
            ),
            format!(
                "{:.2} ({:.2})",
                1e3 * num(&c["time_s"]),
                1e3 * num(&c["rms_error_m"])
            ),
            &format!("SciPy reference{}", note(r)),
            format!("{:.1} ({:.2})", 1e3 * rt, 1e3 * num(&r["rms_error_m"])),
            rt / num(&c["time_s"]),
        );
    }
    let _ = writeln!(
        md,
        "\nThe table took {:.0} s to measure. Raw figures: `throughput.json`.",
        t0.elapsed().as_secs_f64()
    );
    let md = md.replace("{LOAD_END}", &load());
    std::fs::write(a.out.join("throughput.md"), &md)?;
    std::fs::write(
        a.out.join("throughput.json"),
        serde_json::to_string_pretty(
            &json!({"ingest": ingest, "mc": mc, "recon": recon, "localize": localize}),
        )?,
    )?;
    print!("{md}");
    Ok(())
}

/// Options of `bench all` (the flags of the same names).
#[derive(Debug, Clone, PartialEq)]
pub struct AllOptions {
    /// Output folder (docs/bench in the repository).
    pub out: PathBuf,
    /// Python for the references (see `bench throughput`).
    pub reference_python: Option<String>,
    /// Folder of the Python references (`api_jax.py`, `localize_scipy.py`; not shipped); env
    /// ALLPHOTONS_REFERENCE_DIR.
    pub reference_dir: Option<PathBuf>,
    /// Poisson draws per point of the tag study.
    pub draws: usize,
}

/// Runs `bench all`: the scattering studies, the tag study and the throughput table.
pub fn all(a: AllOptions) -> anyhow::Result<()> {
    let t = Instant::now();
    crate::scatter::all(crate::scatter::AllScatterOptions {
        out: a.out.clone(),
        repeat: 3,
    })?;
    crate::tags::tags(crate::tags::TagsOptions {
        out: a.out.clone(),
        draws: a.draws,
        only: vec![],
        ci: false,
    })?;
    throughput(ThroughputOptions {
        out: a.out.clone(),
        work: PathBuf::from("bench-out/throughput"),
        reference_python: a.reference_python,
        reference_dir: a.reference_dir,
        ingest_seconds: 3.0,
        mc_photons: 1_000_000,
    })?;
    println!("bench all took {:.0} s", t.elapsed().as_secs_f64());
    Ok(())
}
