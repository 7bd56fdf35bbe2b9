//! `allphotons recon <folder> --out <dir>`: reconstruct a through-scattering measurement.

use std::path::PathBuf;

use clap::Args;

use super::scatter_setup::{MethodFlags, ModelFlags};
use allphotons_engine::report::{run_recon, run_recon_auto, write_result_nexus};

/// Arguments of `recon`.
#[derive(Debug, Args)]
pub struct ReconArgs {
    /// Measurement folder (histogram.npy + scene.toml).
    pub folder: PathBuf,
    /// Output folder for result.json, target.npy and the PNGs.
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub model: ModelFlags,
    #[command(flatten)]
    pub method: MethodFlags,
    /// Print result.json to stdout instead of a summary.
    #[arg(long)]
    pub json: bool,
    /// `npy` (the default: result.json, target.npy and the PNGs) or `nexus` (the same, and
    /// `result.nxs`: the measurement and the result as one NeXus/HDF5 file).
    #[arg(long, value_enum, default_value_t = ReconFormat::Npy)]
    pub format: ReconFormat,
    /// A mask known beforehand (a phantom built to a design; `.npy` or PNG, fraction clear
    /// per pixel, the measurement's rows x columns): held in place of the target, so only the
    /// medium is fitted; result.json's `known_mask` names it.
    #[arg(long)]
    pub known_mask: Option<PathBuf>,
}

/// What `recon` writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ReconFormat {
    /// result.json, the `.npy` images and the PNGs.
    Npy,
    /// The same, and `result.nxs` (NeXus/HDF5).
    Nexus,
}

/// The NeXus file `recon --format nexus` writes into its output folder.
pub const RESULT_NEXUS_FILE: &str = "result.nxs";

/// Runs `recon`.
pub fn run(args: ReconArgs) -> anyhow::Result<()> {
    let settings = args.method.settings()?;
    let o = if args.model.auto() {
        run_recon_auto(
            &args.folder,
            &args.out,
            &args.model.auto_base()?,
            &settings,
            args.known_mask.as_deref(),
        )?
    } else {
        run_recon(
            &args.folder,
            &args.out,
            &args.model.to_model()?,
            &settings,
            args.known_mask.as_deref(),
        )?
    };
    if args.format == ReconFormat::Nexus {
        write_result_nexus(&args.folder, &args.out.join(RESULT_NEXUS_FILE), &o)?;
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&o.result)?);
    } else {
        let r = &o.rec;
        println!(
            "mu_a = {:.5}/mm, mu_s' = {:.4}/mm ({} model, {} kernel, {} image pairs), misfit {:.3e}, {:.3} s{}",
            r.mu_a,
            r.mu_s_prime,
            o.result["model"].as_str().unwrap_or(""),
            o.result["kernel"].as_str().unwrap_or(""),
            r.image_pairs,
            r.relative_misfit,
            o.result["wall_time_s"].as_f64().unwrap_or(0.0),
            match o.result["low_confidence_reasons"].as_array() {
                Some(reasons) if !reasons.is_empty() => format!(
                    " [low confidence: {}]",
                    reasons
                        .iter()
                        .filter_map(|v| v.as_str())
                        .collect::<Vec<_>>()
                        .join("; ")
                ),
                _ => String::new(),
            }
        );
        println!("wrote {}", args.out.join("result.json").display());
        if args.format == ReconFormat::Nexus {
            println!("wrote {}", args.out.join(RESULT_NEXUS_FILE).display());
        }
    }
    Ok(())
}
