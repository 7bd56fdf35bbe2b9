//! `allphotons demo`: the main job end to end on simulated data: synthesise a 2 x 8 mm slab
//! with an "A" mask, reconstruct it, and compare with the truth and the baselines.

use std::path::PathBuf;

use allphotons_recon::scatter::metrics::{correlation, iou_half_max};
use clap::Args;
use serde_json::json;

use super::recon::run_recon;
use super::scatter_setup::{MethodFlags, PresetArg};
use super::synth::{write_scatter, ScatterArgs};

/// Arguments of `demo`.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Output folder (the measurement goes to OUT/measurement, the result to OUT/recon).
    #[arg(long, default_value = "demo-out")]
    pub out: PathBuf,
    /// Expected photons.
    #[arg(long, default_value_t = 1e7)]
    pub photons: f64,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// Runs the demo.
pub fn run(args: DemoArgs) -> anyhow::Result<()> {
    let meas = args.out.join("measurement");
    let mut synth = ScatterArgs::defaults(&meas);
    synth.photons = args.photons;
    let truth = write_scatter(&synth)?;
    let method = MethodFlags {
        preset: PresetArg::Default,
        medium_solver: None,
        solver: None,
        mu_a: None,
        weights: None,
        l1: None,
        tv: None,
        tikhonov: None,
        admm_iterations: None,
        alternations: None,
        mu_s_initial: None,
    };
    let o = run_recon(&meas, &args.out.join("recon"), &synth.model, &method)?;
    let r = &o.rec;
    let summary = json!({
        "truth": {"mu_a_per_mm": synth.mu_a, "mu_s_prime_per_mm": synth.mu_s_prime},
        "estimate": {"mu_a_per_mm": r.mu_a, "mu_s_prime_per_mm": r.mu_s_prime},
        "iou_half_max": {"target": iou_half_max(&r.target, &truth), "time_averaged": iou_half_max(&r.time_averaged, &truth), "early_photons": iou_half_max(&r.early.0, &truth)},
        "correlation": {"target": correlation(&r.target, &truth), "time_averaged": correlation(&r.time_averaged, &truth), "early_photons": correlation(&r.early.0, &truth)},
        "wall_time_s": o.result["wall_time_s"],
        "out": args.out.display().to_string(),
    });
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!(
            "simulated 2 x 8 mm slab, mu_a = {} /mm, mu_s' = {} /mm, {:.0e} photons, \"A\" mask",
            synth.mu_a, synth.mu_s_prime, synth.photons
        );
        println!(
            "reconstructed mu_a = {:.5} /mm, mu_s' = {:.4} /mm in {:.3} s",
            r.mu_a,
            r.mu_s_prime,
            o.result["wall_time_s"].as_f64().unwrap_or(0.0)
        );
        println!(
            "IoU against the mask: target {:.3}, time-averaged {:.3}, early photons {:.3}",
            summary["iou_half_max"]["target"].as_f64().unwrap_or(0.0),
            summary["iou_half_max"]["time_averaged"]
                .as_f64()
                .unwrap_or(0.0),
            summary["iou_half_max"]["early_photons"]
                .as_f64()
                .unwrap_or(0.0)
        );
        println!(
            "pictures and result.json in {}",
            args.out.join("recon").display()
        );
    }
    Ok(())
}
