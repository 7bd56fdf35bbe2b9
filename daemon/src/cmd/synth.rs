//! `allphotons synth ...`: synthetic measurement folders for tests and demos.

use clap::Subcommand;

/// What to synthesise.
#[derive(Debug, Subcommand)]
pub enum SynthCommand {}

/// Runs a `synth` subcommand.
pub fn run(command: SynthCommand) -> anyhow::Result<()> {
    match command {}
}
