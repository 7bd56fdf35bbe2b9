//! `allphotons bench recon` and `bench mc`: timings printed as figures (never asserted in tests).
//!
//! `bench recon` times, on the same synthetic 32 x 32 x 64 case (2 x 8 mm slab, "A" mask):
//! the thesis schedule in-process, allphotons' default schedule in-process, the whole
//! `allphotons recon` process, one streaming update, and the peak memory. When the JAX
//! reference (`api_jax.py`, see [`crate::reference`]) runs, it is timed on the same
//! folder in the same run and the ratio printed.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use allphotons_recon::scatter::{reconstruct, Forward, Settings, Streaming};
use serde_json::json;

use allphotons_engine::cases::{write_scatter, SynthScatter};
use allphotons_engine::scatter_setup::{measurement_scene, to_tyx};
use allphotons_files::folder;

/// Options of `bench mc` (the flags of the same names).
#[derive(Debug, Clone, PartialEq)]
pub struct McOptions {
    /// Photons for the 2 x 8 mm slab on all cores (a quarter of them on one core).
    pub photons: u64,
    /// Photons for the thesis geometry (30 mm, mu_s = 20/mm, g = 0.9) on all cores.
    pub thesis_photons: u64,
    /// Worker threads for the all-core runs (0 = all cores).
    pub threads: usize,
    /// Python interpreter with `pmcxcl` (and an OpenCL CPU device) for the MCX-CL peer run on
    /// the same slab (env ALLPHOTONS_REF_PYTHON, else python3); without it the peer column says
    /// why it did not run.
    pub reference_python: Option<String>,
    /// The MCX-CL peer script.
    pub reference_script: PathBuf,
    /// Photons for the MCX-CL peer run.
    pub reference_photons: u64,
    /// Print JSON.
    pub json: bool,
}

/// Options of `bench recon` (the flags of the same names).
#[derive(Debug, Clone, PartialEq)]
pub struct ReconOptions {
    /// Work folder for the synthetic case and outputs.
    pub out: PathBuf,
    /// Repetitions per figure (the median is reported).
    pub repeat: usize,
    /// Python interpreter with jax for the reference (env ALLPHOTONS_REF_PYTHON, else python3).
    pub reference_python: Option<String>,
    /// The JAX reference script (default: `api_jax.py` in `$ALLPHOTONS_REFERENCE_DIR`; not
    /// shipped, so without either the reference is not run).
    pub reference_script: Option<PathBuf>,
    /// Print JSON.
    pub json: bool,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn time_it<F: FnMut()>(repeat: usize, mut f: F) -> f64 {
    median(
        (0..repeat.max(1))
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64()
            })
            .collect(),
    )
}

fn peak_rss_mib() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

fn run_reference(
    python: &str,
    script: Option<&Path>,
    case: &Path,
    out: &Path,
    repeat: usize,
) -> Result<serde_json::Value, String> {
    let repeat = repeat.to_string();
    crate::reference::run_json(
        python,
        script,
        [
            case.as_os_str(),
            "--out".as_ref(),
            out.as_os_str(),
            "--repeat".as_ref(),
            repeat.as_ref(),
        ],
    )
}

/// Measures `bench recon`'s figures; the JSON report.
pub fn measure_recon(a: &ReconOptions) -> anyhow::Result<serde_json::Value> {
    let case = a.out.join("case");
    let synth = SynthScatter::defaults(&case);
    write_scatter(&synth)?;
    let m = folder::load_measurement(&case)?;
    let scene = measurement_scene(&m, &synth.model)?;
    let b = to_tyx(&m.histogram);
    let forward = Forward::new(scene);
    let thesis = time_it(a.repeat, || {
        reconstruct(&forward, &b, &Settings::thesis()).expect("valid case");
    });
    let default = time_it(a.repeat, || {
        reconstruct(&forward, &b, &Settings::default()).expect("valid case");
    });
    // Streaming: warm up on half the photons, then time single updates adding 1 % more each.
    let s = Streaming::new(&forward, Settings::default());
    let half: Vec<f64> = b.iter().map(|v| (v * 0.5).floor()).collect();
    let (mut st, _) = s.step(s.start(), &half)?;
    let inc: Vec<f64> = b.iter().map(|v| (v * 0.01).floor()).collect();
    let mut steps = Vec::new();
    for _ in 0..(5 * a.repeat.max(1)) {
        let t = Instant::now();
        let (next, _) = s.step(st, &inc)?;
        steps.push(t.elapsed().as_secs_f64());
        st = next;
    }
    let stream = median(steps);
    let exe = std::env::current_exe()?;
    let rec_out = a.out.join("recon");
    let process = time_it(a.repeat, || {
        let st = Command::new(&exe)
            .arg("recon")
            .arg(&case)
            .arg("--out")
            .arg(&rec_out)
            .arg("--json")
            .output();
        assert!(
            st.map(|o| o.status.success()).unwrap_or(false),
            "allphotons recon failed"
        );
    });
    let python = crate::reference::python(a.reference_python.as_deref());
    let script = crate::reference::script(a.reference_script.as_deref(), "api_jax.py");
    let reference = run_reference(
        &python,
        script.as_deref(),
        &case,
        &a.out.join("ref-out"),
        a.repeat,
    );
    let ref_run = reference
        .as_ref()
        .ok()
        .and_then(|r| r["timing"]["run_s"].as_f64());
    let report = json!({
        "case": "32x32x64, 2 x 8 mm slab, mu_s' = 1/mm, n = 1.4, \"A\" mask, 1e7 photons",
        "thesis_schedule_s": thesis,
        "default_schedule_s": default,
        "recon_process_s": process,
        "streaming_update_s": stream,
        "peak_rss_mib": peak_rss_mib(),
        "reference": match &reference { Ok(r) => json!({"run_s": r["timing"]["run_s"], "compile_s": r["timing"]["compile_s"], "mu_s_prime_per_mm": r["mu_s_prime_per_mm"]}), Err(e) => json!({"unavailable": e}) },
        "reference_run_over_recon_process": ref_run.map(|r| r / process),
        "reference_run_over_thesis_schedule": ref_run.map(|r| r / thesis),
    });
    Ok(report)
}

/// Runs `bench recon`: the figures, printed (JSON with `--json`).
pub fn recon(a: ReconOptions) -> anyhow::Result<()> {
    let report = measure_recon(&a)?;
    let g = |k: &str| report[k].as_f64().unwrap_or(f64::NAN);
    let (thesis, default, process, stream) = (
        g("thesis_schedule_s"),
        g("default_schedule_s"),
        g("recon_process_s"),
        g("streaming_update_s"),
    );
    let ref_run = report["reference"]["run_s"].as_f64();
    let reference: Result<(), String> = match report["reference"]["unavailable"].as_str() {
        Some(e) => Err(e.to_owned()),
        None => Ok(()),
    };
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!("case: {}", report["case"].as_str().unwrap_or(""));
        println!(
            "thesis schedule (RMSProp + ADMM, 3 rounds), in-process: {:.3} s",
            thesis
        );
        println!(
            "default schedule (LM + ADMM until mu_s settles):        {:.3} s",
            default
        );
        println!(
            "whole `allphotons recon` process:                        {:.3} s",
            process
        );
        println!(
            "one streaming update:                                    {:.1} ms",
            stream * 1e3
        );
        if let Some(p) = report["peak_rss_mib"].as_f64() {
            println!(
                "peak memory (this process):                              {:.0} MiB",
                p
            );
        }
        match (&reference, ref_run) {
            (Ok(_), Some(r)) => {
                println!(
                    "JAX reference compiled run:                              {:.3} s",
                    r
                );
                println!(
                    "reference / recon process: {:.1}x; reference / thesis schedule: {:.1}x",
                    r / process,
                    r / thesis
                );
            }
            (Err(e), _) => println!("JAX reference not run: {e}"),
            _ => println!("JAX reference gave no timing"),
        }
    }
    Ok(())
}

/// The figure issue 4 quotes for MCX-CL on the PoCL CPU device of the 2-core development
/// machine: 4e7 photons through the 2 x 8 mm slab (mu_s' = 1/mm isotropic, n = 1.4, plane
/// wave) in about 270 s. Printed beside the peer run of the same session.
const MCXCL_PHOTONS_PER_S: f64 = 4e7 / 270.0;

/// User + system CPU time of this process, s, from `/proc/self/stat` (Linux; clock ticks of
/// 1/100 s, the kernel's USER_HZ on every Linux platform we build for); `None` elsewhere.
fn process_cpu_s() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the command name, which is in parentheses and may hold spaces.
    let rest = stat.rsplit_once(')')?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| f.get(i)?.parse::<f64>().ok();
    // utime and stime are fields 14 and 15 of the line, 12 and 13 after the name.
    Some((ticks(11)? + ticks(12)?) / 100.0)
}

/// Measures `bench mc`'s figures; the JSON report.
pub fn measure_mc(a: &McOptions) -> anyhow::Result<serde_json::Value> {
    use allphotons_sim_devices::mc::{run, Absorption, Settings, Slab, Source};
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let time = |slab: &Slab, source: Source, photons: u64, threads: usize, similarity: bool| {
        let mut s = Settings::new(photons, 1);
        s.threads = threads;
        s.absorption = Absorption::White;
        s.similarity = similarity;
        let (t, cpu0) = (Instant::now(), process_cpu_s());
        let o = run(slab, None, source, &s)?;
        let wall = t.elapsed().as_secs_f64();
        // CPU time of the process over the run: on a shared machine the wall clock also
        // counts the time other jobs held the cores, CPU time does not.
        let cpu = process_cpu_s().zip(cpu0).map(|(b, a)| b - a);
        let used = if threads == 0 {
            cores
        } else {
            threads.min(cores)
        };
        anyhow::Ok(json!({
            "photons": photons,
            "threads": used,
            "wall_s": wall,
            "photons_per_s": photons as f64 / wall,
            "scattering_events_per_s": o.scattering_events as f64 / wall,
            "scattering_events_per_s_per_core": o.scattering_events as f64 / wall / used as f64,
            "events_per_photon": o.scattering_events as f64 / photons as f64,
            "cpu_s": cpu,
            "scattering_events_per_cpu_s": cpu
                .filter(|c| *c > 0.0)
                .map(|c| o.scattering_events as f64 / c),
            "transmittance": o.transmittance.value,
        }))
    };
    // The 2 x 8 mm slab of the issue: 16 mm, mu_s' = 1/mm isotropic, n = 1.4, plane wave.
    let small = Slab {
        thickness_mm: 16.0,
        mu_a: 0.0,
        mu_s: 1.0,
        g: 0.0,
        n: 1.4,
        n_outside: 1.0,
    };
    let plane = Source::Uniform {
        half_width_mm: 40.0,
    };
    // The thesis simulation case (docs/physics-references.md E): 30 mm, mu_s = 20/mm, g = 0.9,
    // mu_a = 0.01/mm, n = 1.
    let thesis = Slab {
        thickness_mm: 30.0,
        mu_a: 0.01,
        mu_s: 20.0,
        g: 0.9,
        n: 1.0,
        n_outside: 1.0,
    };
    let quarter = (a.photons / 4).max(1);
    // The peer first, on the idle machine's cores, then ours: the same slab in the same run.
    let python = crate::reference::python(a.reference_python.as_deref());
    let peer = crate::reference::run_json(
        &python,
        Some(&a.reference_script),
        ["--photons".to_string(), a.reference_photons.to_string()],
    );
    let report = json!({
        "cores": cores,
        "slab_2x8mm": {
            "one_core": time(&small, plane, quarter, 1, false)?,
            "all_cores": time(&small, plane, a.photons, a.threads, false)?,
            "mcx_cl_reported_photons_per_s": MCXCL_PHOTONS_PER_S,
            "mcx_cl_same_run": match &peer {
                Ok(v) => v.clone(),
                Err(e) => json!({"unavailable": e}),
            },
        },
        "thesis_30mm_g0.9": {
            "one_core": time(&thesis, plane, (a.thesis_photons / 4).max(1), 1, false)?,
            "all_cores": time(&thesis, plane, a.thesis_photons, a.threads, false)?,
            "similarity_all_cores": time(&thesis, plane, a.thesis_photons * 10, a.threads, true)?,
        },
    });
    Ok(report)
}

/// Runs `bench mc`: the figures, printed (JSON with `--json`).
pub fn mc(a: McOptions) -> anyhow::Result<()> {
    let report = measure_mc(&a)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    let line = |name: &str, v: &serde_json::Value| {
        println!(
            "{name:<44} {:>9.3e} photons/s  {:>9.3e} events/s/core  {:>9.3e} events/CPU-s  {:>7.1} events/photon  ({} threads, {:.2} s)",
            v["photons_per_s"].as_f64().unwrap_or(0.0),
            v["scattering_events_per_s_per_core"].as_f64().unwrap_or(0.0),
            v["scattering_events_per_cpu_s"].as_f64().unwrap_or(f64::NAN),
            v["events_per_photon"].as_f64().unwrap_or(0.0),
            v["threads"],
            v["wall_s"].as_f64().unwrap_or(0.0),
        )
    };
    let s = &report["slab_2x8mm"];
    line(
        "2 x 8 mm slab, mu_s' = 1/mm, n = 1.4: 1 core",
        &s["one_core"],
    );
    line("2 x 8 mm slab: all cores", &s["all_cores"]);
    let ours = s["all_cores"]["photons_per_s"].as_f64().unwrap_or(0.0);
    let peer = &s["mcx_cl_same_run"];
    match peer.get("unavailable") {
        None => {
            let v = peer;
            let theirs = v["photons_per_s"].as_f64().unwrap_or(f64::NAN);
            println!(
                "{:<44} {:>9.3e} photons/s  (this run, {} photons on {}; allphotons/MCX-CL {:.1}x)",
                "MCX-CL, same slab, all cores",
                theirs,
                v["photons"],
                v["device"].as_str().unwrap_or("?"),
                ours / theirs
            );
        }
        Some(e) => println!(
            "{:<44} not run here: {}",
            "MCX-CL, same slab",
            e.as_str().unwrap_or("?")
        ),
    }
    println!(
        "{:<44} {:>9.3e} photons/s  (figure quoted in issue 4; allphotons/quoted {:.1}x)",
        "MCX-CL as quoted, same slab, 2 cores",
        MCXCL_PHOTONS_PER_S,
        ours / MCXCL_PHOTONS_PER_S
    );
    let t = &report["thesis_30mm_g0.9"];
    line(
        "thesis 30 mm, mu_s = 20/mm, g = 0.9: 1 core",
        &t["one_core"],
    );
    line("thesis: all cores", &t["all_cores"]);
    line(
        "thesis, similarity (mu_s = 2/mm, g = 0)",
        &t["similarity_all_cores"],
    );
    Ok(())
}
