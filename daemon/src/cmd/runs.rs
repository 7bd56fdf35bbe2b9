//! `allphotons runs list|show|export|report|recover`: the run store on disk (docs/design.md section 6).
//!
//! Works on the folder given by `--store` (default `runs/`) without a running daemon. The
//! hidden `fault-append` subcommand is a writer for crash tests: it appends histogram records
//! and prints `durable N` each time the count of fsynced records grows, so a test can SIGKILL
//! it and check that recovery keeps every record it was told is durable.

use std::io::Write;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use clap::{Args, Subcommand};
use serde_json::json;

use super::scatter_setup::{MethodFlags, ModelFlags};
use allphotons_engine::report::{write_report, REPORT_DIR};

use allphotons_runstore::record::{Counts, HistogramIncrement};
use allphotons_runstore::{
    Manifest, Record, RunList, RunSpec, RunState, RunStore, ScanReport, WriterSettings,
};

/// Arguments of `runs`.
#[derive(Debug, Clone, Args)]
pub struct RunsArgs {
    /// The run store folder.
    #[arg(long, global = true, default_value = "runs", conflicts_with_all = ["server", "config"])]
    pub store: PathBuf,
    /// Machine-readable output.
    #[arg(long, global = true)]
    pub json: bool,
    /// A running daemon to ask instead of reading --store (`list` and `show` only).
    #[command(flatten)]
    pub daemon: crate::client::DaemonTarget,
    /// What to do.
    #[command(subcommand)]
    pub command: RunsCommand,
}

/// `runs` subcommands.
#[derive(Debug, Clone, Subcommand)]
pub enum RunsCommand {
    /// List the runs in the store.
    List,
    /// Show one run's manifest.
    Show {
        /// The run id.
        id: String,
    },
    /// Write a run as a measurement folder (histogram.npy + scene.toml), a NeXus/HDF5 file
    /// (`--format nexus`) or, for a photon-mode run, a Photon-HDF5 file (`--format photon-hdf5`).
    Export {
        /// The run id.
        id: String,
        /// The measurement folder to write (`npy`), or the file (`nexus`, `photon-hdf5`).
        #[arg(long)]
        out: PathBuf,
        /// A scene.toml to use instead of the one recorded in the manifest (`npy`, `nexus`).
        #[arg(long)]
        scene: Option<PathBuf>,
        /// `npy` (the measurement folder, the default), `nexus` (the histogram with SI axes,
        /// the rig, the scene and the per-record series in one HDF5 file) or `photon-hdf5`
        /// (every detection of a photon-mode run, Photon-HDF5 0.5).
        #[arg(long, value_enum, default_value_t = ExportFormat::Npy)]
        format: ExportFormat,
        /// The laser's repetition rate, Hz, for `photon-hdf5` when the run does not record it
        /// (`parameters.laser_repetition_rate_hz`).
        #[arg(long)]
        laser_rep_rate_hz: Option<f64>,
    },
    /// Write a run's report: the run exported as a measurement folder and reconstructed, with
    /// result.json and the figures (curve.png: the pixel-summed time curve with the model fit;
    /// convergence.png: mu_s' per round; comparison.png: target and baselines).
    Report {
        /// The run id.
        id: String,
        /// The report folder (default: `report/` inside the run's folder).
        #[arg(long)]
        out: Option<PathBuf>,
        #[command(flatten)]
        model: ModelFlags,
        #[command(flatten)]
        method: MethodFlags,
    },
    /// Rebuild the manifest of a run whose writer was killed, from its valid records.
    Recover {
        /// The run id.
        id: String,
    },
    /// Crash-test writer: append records until killed (hidden).
    #[command(hide = true)]
    FaultAppend {
        /// Records to append before finishing normally.
        #[arg(long, default_value_t = 1_000_000)]
        records: u64,
        /// Flush interval, ms.
        #[arg(long, default_value_t = 10)]
        flush_ms: u64,
    },
}

/// The formats of `runs export`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ExportFormat {
    /// A measurement folder: histogram.npy, scene.toml, export.json.
    Npy,
    /// One NeXus/HDF5 file.
    Nexus,
    /// One Photon-HDF5 file (photon-mode runs only).
    PhotonHdf5,
}

/// Runs a `runs` subcommand.
pub fn run(args: RunsArgs) -> anyhow::Result<()> {
    if args.daemon.named() {
        return remote(&args);
    }
    let store = RunStore::new(&args.store);
    match args.command {
        RunsCommand::List => list(&store, args.json),
        RunsCommand::Show { id } => {
            let m = store.show(&id)?;
            if args.json {
                println!("{}", serde_json::to_string_pretty(&m)?);
            } else {
                print_manifest(&m);
            }
            Ok(())
        }
        RunsCommand::Export {
            id,
            out,
            scene,
            format: ExportFormat::PhotonHdf5,
            laser_rep_rate_hz,
        } => {
            if scene.is_some() {
                anyhow::bail!(
                    "--scene is for --format npy and nexus; a Photon-HDF5 export takes the TDC's \
                     code width from the run's own scene"
                );
            }
            if let Some(r) = laser_rep_rate_hz.filter(|r| !(r.is_finite() && *r > 0.0)) {
                anyhow::bail!("--laser-rep-rate-hz = {r} must be positive and finite");
            }
            let options = allphotons_runstore::PhotonExportOptions {
                laser_repetition_rate_hz: laser_rep_rate_hz,
                author: std::env::var("USER").unwrap_or_else(|_| "unknown".to_owned()),
            };
            let r = store.export_photon_hdf5(&id, &out, &options)?;
            if args.json {
                let v = json!({
                    "run_id": id,
                    "format": "photon-hdf5",
                    "out": r.out,
                    "photons": r.photons,
                    "photon_records": r.batches,
                    "histogram_photons": r.histogram_photons,
                    "scan": scan_json(&r.scan),
                });
                println!("{}", serde_json::to_string_pretty(&v)?);
            } else {
                println!(
                    "exported run {id} to {} (Photon-HDF5): {} photons from {} records; {} of \
                     them inside the histogram's time window",
                    r.out.display(),
                    r.photons,
                    r.batches,
                    r.histogram_photons
                );
                print_scan(&r.scan);
            }
            Ok(())
        }
        RunsCommand::Export {
            id,
            out,
            scene,
            format,
            laser_rep_rate_hz,
        } => {
            if laser_rep_rate_hz.is_some() {
                anyhow::bail!("--laser-rep-rate-hz is for --format photon-hdf5");
            }
            let text = match &scene {
                Some(path) => Some(
                    std::fs::read_to_string(path)
                        .with_context(|| format!("cannot read the scene {}", path.display()))?,
                ),
                None => None,
            };
            let override_scene = text.as_deref().zip(scene.as_deref());
            let report = if format == ExportFormat::Nexus {
                store.export_nexus(&id, &out, override_scene)?
            } else {
                store.export(&id, &out, override_scene)?
            };
            let format_name = if format == ExportFormat::Nexus {
                "nexus"
            } else {
                "npy"
            };
            let (rows, cols, bins) = report.shape;
            if args.json {
                let v = json!({
                    "run_id": id,
                    "format": format_name,
                    "out": report.out,
                    "shape": [rows, cols, bins],
                    "photons": report.photons,
                    "manifest_photons": report.note.manifest_photons,
                    "histogram_records": report.histogram_records,
                    "low_confidence_reasons": report.note.low_confidence_reasons,
                    "scan": scan_json(&report.scan),
                });
                println!("{}", serde_json::to_string_pretty(&v)?);
            } else {
                println!(
                    "exported run {id} to {}: histogram ({rows}, {cols}, {bins}), {} photons \
                     from {} records",
                    report.out.display(),
                    report.photons,
                    report.histogram_records
                );
                print_scan(&report.scan);
                for reason in &report.note.low_confidence_reasons {
                    println!("warning: {reason}");
                }
            }
            Ok(())
        }
        RunsCommand::Report {
            id,
            out,
            model,
            method,
        } => {
            // The id is a name, never a path: checked before it builds the default folder.
            allphotons_runstore::validate_run_id(&id)?;
            let out = out.unwrap_or_else(|| store.root().join(&id).join(REPORT_DIR));
            let o = write_report(&store, &id, &out, &model.to_model()?, &method.settings()?)?;
            if args.json {
                println!("{}", serde_json::to_string_pretty(&o)?);
            } else {
                println!(
                    "report of run {id} in {}: mu_s' = {:.4}/mm, mu_a = {:.5}/mm; figures \
                     curve.png, convergence.png, comparison.png",
                    out.display(),
                    o["mu_s_prime_per_mm"].as_f64().unwrap_or(f64::NAN),
                    o["mu_a_per_mm"].as_f64().unwrap_or(f64::NAN),
                );
            }
            Ok(())
        }
        RunsCommand::Recover { id } => {
            let report = store.recover(&id)?;
            let m = &report.manifest;
            if args.json {
                let v = json!({
                    "run_id": m.run_id,
                    "state": m.state,
                    "counters": m.counters,
                    "scan": scan_json(&report.scan),
                    "increments_files": report
                        .increments
                        .files
                        .iter()
                        .filter_map(|f| f.file_name().map(|n| n.to_string_lossy().into_owned()))
                        .collect::<Vec<_>>(),
                    "increments": report.increments.increments,
                    // The files the writer closed during the run, kept as they were.
                    "increments_kept": report
                        .increments
                        .kept
                        .iter()
                        .filter_map(|f| f.file_name().map(|n| n.to_string_lossy().into_owned()))
                        .collect::<Vec<_>>(),
                });
                println!("{}", serde_json::to_string_pretty(&v)?);
            } else {
                println!(
                    "recovered run {}: state {}, {} records, {} frames, {} photons, {} dropped \
                     frames",
                    m.run_id,
                    m.state.as_str(),
                    m.counters.records,
                    m.counters.frames,
                    m.counters.photons,
                    m.counters.dropped_frames
                );
                print_scan(&report.scan);
                println!(
                    "{} increments in {} HDF5 file(s) (increments-NNNN.h5): {} closed during \
                     the run kept, {} written from the log",
                    report.increments.increments,
                    report.increments.files.len(),
                    report.increments.kept.len(),
                    report.increments.files.len() - report.increments.kept.len()
                );
            }
            Ok(())
        }
        RunsCommand::FaultAppend { records, flush_ms } => fault_append(&store, records, flush_ms),
    }
}

fn scan_json(scan: &ScanReport) -> serde_json::Value {
    json!({
        "records": scan.records,
        "valid_bytes": scan.valid_bytes,
        "discarded_bytes": scan.discarded_bytes(),
        "damaged_bytes": scan.damaged_bytes(),
        "damaged": scan.damaged.iter().map(|d| json!({
            "offset": d.offset,
            "length": d.length,
            "before_record": d.index,
            "why": d.reason.to_string(),
            "lost": d.lost(),
        })).collect::<Vec<_>>(),
        "torn_tail": scan.torn_tail.as_ref().map(|t| json!({
            "offset": t.offset,
            "length": t.length,
            "why": t.reason.to_string(),
        })),
        "summary": scan.summary(),
    })
}

fn print_scan(scan: &ScanReport) {
    println!(
        "log: {} valid records, {} bytes of {}",
        scan.records, scan.valid_bytes, scan.total_bytes
    );
    for d in &scan.damaged {
        println!("log damaged: {d}");
    }
    if let Some(t) = &scan.torn_tail {
        println!(
            "torn tail (normal after a crash): the last record at byte {} {}; {} bytes discarded",
            t.offset, t.reason, t.length
        );
    }
}

/// `runs --server URL list|show ID`: the daemon's `GET /api/runs` and `GET /api/runs/{id}`.
fn remote(args: &RunsArgs) -> anyhow::Result<()> {
    let client = args.daemon.client()?;
    match &args.command {
        RunsCommand::List => {
            let v = client.get("/api/runs")?;
            let runs: Vec<Manifest> = serde_json::from_value(v["runs"].clone())
                .context("the daemon's run list is not a list of manifests")?;
            let problems: Vec<String> =
                serde_json::from_value(v["problems"].clone()).unwrap_or_default();
            print_list(&runs, &problems, args.json)
        }
        RunsCommand::Show { id } => {
            allphotons_runstore::validate_run_id(id)?;
            let v = client.get(&format!("/api/runs/{id}"))?;
            if args.json {
                println!("{}", serde_json::to_string_pretty(&v)?);
            } else {
                let m: Manifest = serde_json::from_value(v)
                    .context("the daemon's answer is not a run manifest")?;
                print_manifest(&m);
            }
            Ok(())
        }
        _ => anyhow::bail!(
            "--server works with `runs list` and `runs show ID`; export and recover read the run \
             folder itself: run them where the daemon's store is, with --store DIR"
        ),
    }
}

fn list(store: &RunStore, json: bool) -> anyhow::Result<()> {
    let RunList { runs, problems } = store.list()?;
    let problems: Vec<String> = problems.iter().map(ToString::to_string).collect();
    print_list(&runs, &problems, json)
}

/// Prints the runs with their verified totals (from a scan of each log, see
/// `RunStore::list`); a run whose log disagrees with its manifest is marked and explained.
fn print_list(runs: &[Manifest], problems: &[String], json: bool) -> anyhow::Result<()> {
    if json {
        let v = json!({
            "runs": runs,
            "problems": problems,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!(
            "{:<24} {:<38} {:>10} {:>14} {:>8}",
            "run", "state", "frames", "photons", "dropped"
        );
        let mut notes = Vec::new();
        for m in runs {
            let (state, c) = match &m.verified {
                Some(v) => (v.status.clone(), v.counters),
                None => (m.state.as_str().to_owned(), m.counters),
            };
            println!(
                "{:<24} {:<38} {:>10} {:>14} {:>8}",
                m.run_id, state, c.frames, c.photons, c.dropped_frames
            );
            if let Some(v) = &m.verified {
                if let Some(problem) = &v.problem {
                    notes.push(format!("run {}: {problem}", m.run_id));
                } else if v.damaged_spans > 0
                    || (m.state != RunState::Running && !v.matches_manifest)
                {
                    notes.push(format!(
                        "run {}: the log's valid records hold {} photons, the manifest claims \
                         {}; {} damaged span(s), {} bytes",
                        m.run_id,
                        v.counters.photons,
                        m.counters.photons,
                        v.damaged_spans,
                        v.damaged_bytes
                    ));
                }
            }
        }
        for n in notes {
            eprintln!("warning: {n}");
        }
        for p in problems {
            eprintln!("warning: {p}");
        }
    }
    Ok(())
}

fn print_manifest(m: &Manifest) {
    println!("run {}", m.run_id);
    println!("state: {}", m.state.as_str());
    if let Some(reason) = &m.reason {
        println!("reason: {reason}");
    }
    println!("software version: {}", m.software_version);
    println!("started (unix ms): {}", m.started_unix_ms);
    match m.stopped_unix_ms {
        Some(t) => println!("stopped (unix ms): {t}"),
        None => println!("stopped: not yet"),
    }
    for (role, identity) in &m.devices {
        println!("device {role}: {identity}");
    }
    println!("parameters: {}", m.parameters);
    let c = &m.counters;
    println!(
        "counters: {} records, {} frames, {} photons, {} dropped frames",
        c.records, c.frames, c.photons, c.dropped_frames
    );
}

fn fault_append(store: &RunStore, records: u64, flush_ms: u64) -> anyhow::Result<()> {
    let settings = WriterSettings {
        flush_interval: Duration::from_millis(flush_ms),
        capacity: 4096,
    };
    let scene = "[sensor]\npixel_pitch_mm = 1.5\nbin_width_ps = 50.0\n\
                 [medium]\nn = 1.4\nd1_mm = 15.0\nd2_mm = 15.0\n";
    let spec = RunSpec {
        parameters: json!({ "fault_append": records }),
        scene_toml: Some(scene.to_owned()),
        ..RunSpec::default()
    };
    let mut writer = store.create(spec, settings)?;
    let mut out = std::io::stdout().lock();
    writeln!(out, "run {}", writer.run_id())?;
    out.flush()?;
    let mut reported = 0;
    for i in 0..records {
        writer.append(fault_record(i))?;
        let durable = writer.durable_records();
        if durable > reported {
            reported = durable;
            writeln!(out, "durable {durable}")?;
            out.flush()?;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    writer.finish(RunState::Finished, None)?;
    Ok(())
}

/// Record `i` of `fault-append`: one cell of a (2, 3, 4) histogram with `1 + i % 7` photons.
pub fn fault_record(i: u64) -> Record {
    Record::Histogram(HistogramIncrement {
        first_frame: i,
        frames: 1,
        rows: 2,
        cols: 3,
        bins: 4,
        counts: Counts::Sparse(vec![((i % 24) as u32, 1 + (i % 7) as u32)]),
    })
}
