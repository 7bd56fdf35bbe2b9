//! `allphotons synth ...`: synthetic measurement folders for tests and demos.

#[cfg(test)]
use std::path::Path;
use std::path::PathBuf;

use allphotons_engine::cases::{write_scatter, write_synth_tags, SynthScatter};
use clap::{Args, Subcommand};

use super::scatter_setup::{ModelFlags, SensorFlags};

/// What to synthesise.
#[derive(Debug, Subcommand)]
pub enum SynthCommand {
    /// A through-scattering measurement folder (histogram.npy, scene.toml, mask.npy).
    Scatter(ScatterArgs),
    /// A tag-localization folder (image.npy, wall_points.npy or a planar grid, scene.toml with
    /// the truth), Poisson noise at a photon budget, optional background and floor clutter.
    Tags(super::localize::SynthTagsArgs),
}

/// Arguments of `synth scatter`.
#[derive(Debug, Clone, Args)]
pub struct ScatterArgs {
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Mask: "a", "wedge", "slits", or a path to a .npy / .png (0 = opaque, 1 = clear).
    #[arg(long, default_value = "a")]
    pub mask: String,
    /// Stroke width of the "a" and "wedge" masks, mm.
    #[arg(long, default_value_t = 6.0)]
    pub stroke_mm: f64,
    /// Centre spacing of the "slits" mask, mm (slits are 2 mm x 10 mm as in the thesis).
    #[arg(long, default_value_t = 10.0)]
    pub slit_spacing_mm: f64,
    /// Expected signal photons in the whole histogram.
    #[arg(long, default_value_t = 1e7)]
    pub photons: f64,
    /// Expected dark counts per pixel per bin.
    #[arg(long, default_value_t = 0.0)]
    pub dark_per_bin: f64,
    /// True mu_a, 1/mm.
    #[arg(long, default_value_t = 0.01)]
    pub mu_a: f64,
    /// True mu_s', 1/mm.
    #[arg(long, default_value_t = 1.0)]
    pub mu_s_prime: f64,
    /// Refractive index of the slab.
    #[arg(long, default_value_t = 1.4)]
    pub n: f64,
    /// Refractive index outside.
    #[arg(long, default_value_t = 1.0)]
    pub n_outside: f64,
    /// Entry face to mask, mm.
    #[arg(long, default_value_t = 8.0)]
    pub d1_mm: f64,
    /// Mask to exit face, mm.
    #[arg(long, default_value_t = 8.0)]
    pub d2_mm: f64,
    /// Pixels per side.
    #[arg(long, default_value_t = 32)]
    pub pixels: usize,
    /// Pixel pitch, mm.
    #[arg(long, default_value_t = 1.5)]
    pub pitch_mm: f64,
    #[command(flatten)]
    pub sensor: SensorFlags,
    /// Gaussian spot illumination of this standard deviation (mm), centred on the field of
    /// view; uniform illumination when absent.
    #[arg(long)]
    pub spot_sigma_mm: Option<f64>,
    /// Random seed of the Poisson draw.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    #[command(flatten)]
    pub model: ModelFlags,
}

impl ScatterArgs {
    /// The folder these flags describe, the model checked with the flags' names.
    pub fn to_synth(&self) -> anyhow::Result<SynthScatter> {
        Ok(SynthScatter {
            out: self.out.clone(),
            mask: self.mask.clone(),
            stroke_mm: self.stroke_mm,
            slit_spacing_mm: self.slit_spacing_mm,
            photons: self.photons,
            dark_per_bin: self.dark_per_bin,
            mu_a: self.mu_a,
            mu_s_prime: self.mu_s_prime,
            n: self.n,
            n_outside: self.n_outside,
            d1_mm: self.d1_mm,
            d2_mm: self.d2_mm,
            pixels: self.pixels,
            pitch_mm: self.pitch_mm,
            bins: self.sensor.bins,
            bin_ps: self.sensor.bin_ps,
            t0_ps: self.sensor.t0_ps,
            irf_fwhm_ps: self.sensor.irf_fwhm_ps,
            spot_sigma_mm: self.spot_sigma_mm,
            seed: self.seed,
            model: self.model.to_model()?,
        })
    }

    /// The defaults (a 2 x 8 mm slab, mu_s' = 1/mm, an "A" mask, 1e7 photons) writing to `out`.
    #[cfg(test)]
    pub fn defaults(out: &Path) -> Self {
        use clap::Parser;
        #[derive(Parser)]
        struct Wrap {
            #[command(flatten)]
            a: ScatterArgs,
        }
        Wrap::parse_from(["synth", "--out", &out.display().to_string()]).a
    }
}

/// Runs a `synth` subcommand.
pub fn run(command: SynthCommand) -> anyhow::Result<()> {
    match command {
        SynthCommand::Scatter(a) => {
            write_scatter(&a.to_synth()?)?;
            println!("wrote {}", a.out.display());
            Ok(())
        }
        SynthCommand::Tags(a) => {
            let truth = write_synth_tags(&a.clone().into())?;
            for t in &truth {
                println!("tag at {:?} m, intensity {:.4e}", t.position, t.intensity);
            }
            println!("wrote {}", a.out.display());
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The flags' defaults and the library's are one folder.
    #[test]
    fn the_flag_defaults_are_the_library_defaults() {
        let out = Path::new("case");
        assert_eq!(
            ScatterArgs::defaults(out).to_synth().unwrap(),
            SynthScatter::defaults(out)
        );
    }
}
