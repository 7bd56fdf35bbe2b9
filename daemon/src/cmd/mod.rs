//! One module per subcommand.

pub mod acquire;
pub mod bench;
pub mod check_config;
pub mod demo;
pub mod devices;
pub mod emulate;
pub mod import;
pub mod laser;
pub mod localize;
pub mod recon;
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
