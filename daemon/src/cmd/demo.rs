//! `allphotons demo`: the main job on the simulated rig (issue 6, item 8). A timed acquisition
//! on the built-in simulated rig (the SPAD camera, laser and AOTF behind the real driver traits,
//! photons from the shipped Monte Carlo replay of a 2 x 8 mm slab with an "A" mask) with the live
//! reconstruction beside it, printing the photons and the live mu_s' as they arrive; then the
//! run is exported from the run store as a measurement folder and reconstructed in full, and
//! the result is compared with the simulation's truth (mu_s' and the mask, by IoU at half
//! maximum).
//!
//! Writes `OUT/runs/<run>` (the crash-safe run), `OUT/measurement` (the export) and
//! `OUT/recon` (`result.json`, `target.png`, `comparison.png`, `curve.png`, the arrays).
//! The reconstruction uses the thesis model with zero-padded lateral convolutions, the model
//! the Monte Carlo evidence picks for this mostly opaque mask (ARCHITECTURE.md).

use std::path::PathBuf;
use std::time::Duration;

use allphotons_config::RigConfig;
use allphotons_drivers::codec::spad::Mode;
use allphotons_recon::scatter::metrics::iou_half_max;
use anyhow::Context;
use clap::Args;
use serde_json::json;

use allphotons_engine::acquire::sim::{sim_rig, LiveRecon};
use allphotons_engine::acquire::{sim, Acquisition, Request, State};
use allphotons_engine::report::run_recon;
use allphotons_engine::scatter_setup::ReconModel;
use allphotons_recon::scatter::{KernelKind, Lateral, ModelKind, Settings};

/// Arguments of `demo`.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Output folder (the run under OUT/runs, its export in OUT/measurement, the result in
    /// OUT/recon).
    #[arg(long, default_value = "demo-out")]
    pub out: PathBuf,
    /// Longest acquisition, s (emission on).
    #[arg(long, default_value_t = 20.0)]
    pub seconds: f64,
    /// Stop the acquisition at this many photons in the time window.
    #[arg(long, default_value_t = 3e6)]
    pub photons: f64,
    /// Laser power, percent.
    #[arg(long, default_value_t = 100.0)]
    pub power: f64,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// Runs the demo.
pub fn run(args: DemoArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.seconds.is_finite() && args.seconds > 0.0,
        "--seconds {} must be positive",
        args.seconds
    );
    anyhow::ensure!(
        args.photons.is_finite() && args.photons >= 1.0,
        "--photons {} must be at least 1",
        args.photons
    );
    let model = ReconModel {
        model: ModelKind::Thesis,
        kernel: KernelKind::Extrapolated,
        lateral: Lateral::ZeroPadded,
        tsub: 4,
        image_pairs: None,
    };
    let store = args.out.join("runs");
    let rig_config = RigConfig::sim();
    let (rig, template) = sim_rig(&rig_config, 1, model, LiveRecon::On, store.clone())?;
    let optics = rig.optics.clone();
    let request = Request {
        duration: Duration::from_secs_f64(args.seconds),
        photon_target: Some(args.photons as u64),
        until: None,
        wavelength_nm: 628.0,
        power_percent: args.power,
        exposure: Duration::from_secs_f64(sim::DEFAULT_EXPOSURE_S),
        mode: Mode::Timing,
        photon_mode: false,
    };
    if !args.json {
        println!(
            "acquiring on the simulated rig: 628 nm, {} % power, until {:.1e} photons or {} s",
            args.power, args.photons, args.seconds
        );
    }
    let acq = Acquisition::start(rig.rig, request, template.setup()?)
        .map_err(|r| anyhow::Error::new(r.error).context("the demo's request was refused"))?;
    let mut last_updates = 0;
    while !acq.is_done() {
        std::thread::sleep(Duration::from_millis(100));
        if let Some(s) = acq.snapshot() {
            let p = acq.progress();
            if s.updates > last_updates && p.state == State::Acquiring && !args.json {
                last_updates = s.updates;
                println!(
                    "  {:5.2} s  {:.3e} photons  live mu_s' = {:.3} /mm  misfit {:.2e}",
                    p.elapsed_s, s.photons as f64, s.mu_s_prime_per_mm, s.misfit
                );
            }
        }
    }
    let o = acq.wait();
    anyhow::ensure!(
        o.state == State::Finished,
        "the demo's acquisition {}: {}",
        o.state.as_str(),
        o.reason.unwrap_or_default()
    );
    let manifest = o.manifest.context("the finished run has a manifest")?;
    let emitting_after = o.laser_emitting_after.unwrap_or(true) || optics.emission();
    let meas = args.out.join("measurement");
    template
        .store()
        .export(&manifest.run_id, &meas, None)
        .with_context(|| format!("exporting run {}", manifest.run_id))?;
    let recon_dir = args.out.join("recon");
    let r = run_recon(&meas, &recon_dir, &model, &Settings::default(), None)?;
    let replay = sim::shipped_replay()?;
    let truth_mu_s = replay.header.slab.mu_s_prime();
    let truth_mu_a = replay.header.slab.mu_a;
    let (sigma_s, sigma_a) = (r.rec.mu_s_prime_sigma_per_mm, r.rec.mu_a_sigma_per_mm);
    let iou = replay
        .header
        .mask
        .as_ref()
        .filter(|m| m.transmission.len() == r.rec.target.len())
        .map(|m| iou_half_max(&r.rec.target, &m.transmission));
    let live = o.snapshot.as_ref().map(|s| s.mu_s_prime_per_mm);
    let summary = json!({
        "run_id": manifest.run_id,
        "run_folder": store.join(&manifest.run_id).display().to_string(),
        "photons": o.progress.photons,
        "frames": o.progress.frames,
        "dropped_frames": o.progress.dropped_frames,
        "acquisition_s": o.progress.elapsed_s,
        "laser_emitting_after": emitting_after,
        "live": {"mu_s_prime_per_mm": live, "updates": o.live.steps},
        "truth": {"mu_s_prime_per_mm": truth_mu_s, "mu_a_per_mm": truth_mu_a},
        "estimate": {
            "mu_a_per_mm": r.rec.mu_a,
            "mu_a_sigma_per_mm": sigma_a.is_finite().then_some(sigma_a),
            "mu_s_prime_per_mm": r.rec.mu_s_prime,
            "mu_s_prime_sigma_per_mm": sigma_s.is_finite().then_some(sigma_s),
        },
        "low_confidence_reasons": r.result["low_confidence_reasons"],
        "iou_half_max": iou,
        "recon_wall_time_s": r.result["wall_time_s"],
        "png": recon_dir.join("comparison.png").display().to_string(),
    });
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!(
            "run {} finished: {:.3e} photons in {:.2} s, {} frames, {} dropped, final live \
             mu_s' = {}, laser {}",
            manifest.run_id,
            o.progress.photons as f64,
            o.progress.elapsed_s,
            o.progress.frames,
            o.progress.dropped_frames,
            live.map_or("-".to_owned(), |m| format!("{m:.3} /mm")),
            if emitting_after {
                "STILL EMITTING"
            } else {
                "off"
            }
        );
        println!(
            "reconstructed from the exported run: mu_s' = {:.4} +- {sigma_s:.4} /mm (truth \
             {truth_mu_s}, {:+.1} %), mu_a = {:.5} +- {sigma_a:.5} /mm (truth {truth_mu_a}, \
             {:+.1} %), IoU with the mask {}",
            r.rec.mu_s_prime,
            (r.rec.mu_s_prime / truth_mu_s - 1.0) * 100.0,
            r.rec.mu_a,
            (r.rec.mu_a / truth_mu_a - 1.0) * 100.0,
            iou.map_or("-".to_owned(), |v| format!("{v:.3}"))
        );
        if let Some(reasons) = r.result["low_confidence_reasons"].as_array() {
            for reason in reasons.iter().filter_map(|v| v.as_str()) {
                println!("low confidence: {reason}");
            }
        }
        println!("pictures and result.json in {}", recon_dir.display());
    }
    Ok(())
}
