//! One module per subcommand.

pub mod bench;
pub mod bench_spad;
pub mod demo;
pub mod recon;
pub mod scatter_setup;
pub mod synth;
