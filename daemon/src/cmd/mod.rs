//! One module per subcommand.

pub mod acquire;
pub mod bench;
pub mod bench_ingest;
pub mod bench_spad;
pub mod bench_study;
pub mod bench_tags;
pub mod bench_throughput;
pub mod check_config;
pub mod demo;
pub mod devices;
pub mod emulate;
pub mod laser;
pub mod localize;
pub mod recon;
pub mod reference;
pub mod runs;
pub mod scan;
pub mod scatter_setup;
pub mod serve;
pub mod simulate;
pub mod stage;
pub mod status;
pub mod stop_signal;
pub mod synth;
pub mod udev_rules;
