//! `allphotons`: the command-line entry point.
//!
//! Each subcommand lives in its own module under `cmd/`; this file only parses arguments,
//! dispatches, and turns errors into a message on stderr and a non-zero exit code.

mod client;
mod cmd;
mod logging;

use clap::{Parser, Subcommand};

/// Imaging with scattered photons: reconstruction through scattering slabs and tag localisation.
#[derive(Debug, Parser)]
#[command(name = "allphotons", version, about)]
struct Cli {
    /// Log format on stderr, for every command: one human-readable line or one JSON object per
    /// event (filtered by RUST_LOG; default `info` for serve, `warn` otherwise).
    #[arg(long, global = true, value_enum, default_value_t = logging::LogFormat::Human)]
    log_format: logging::LogFormat,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Synthesise a slab measurement, reconstruct it and compare with the truth.
    Demo(cmd::demo::DemoArgs),
    /// Run a timed acquisition (`--server URL`: on a running daemon; `--sim`: on the built-in
    /// simulated rig, in-process).
    Acquire(cmd::acquire::AcquireArgs),
    /// Run the lab daemon: the HTTP JSON API on the rig (`--sim` or `--config rig.toml`).
    Serve(cmd::serve::ServeArgs),
    /// Show a running daemon's status: devices, laser emission, the current acquisition.
    Status(cmd::status::StatusArgs),
    /// List candidate serial, USB and HID devices and the driver that would claim each.
    Devices(cmd::devices::DevicesArgs),
    /// Reconstruct a through-scattering measurement folder.
    Recon(cmd::recon::ReconArgs),
    /// Localize hidden tags from a relay-wall image folder (image.npy, scene.toml).
    Localize(cmd::localize::LocalizeArgs),
    /// Synthesise a measurement folder from a forward model with Poisson noise.
    #[command(subcommand)]
    Synth(cmd::synth::SynthCommand),
    /// Import data from other instruments as a measurement folder (PicoQuant PTU).
    #[command(subcommand)]
    Import(cmd::import::ImportCommand),
    /// Run simulations (Monte Carlo photon transport).
    #[command(subcommand)]
    Simulate(cmd::simulate::SimulateCommand),
    /// Time the reconstruction and print figures.
    #[command(subcommand)]
    Bench(cmd::bench::BenchCommand),
    /// Validate a rig file (rig.toml) without touching hardware.
    CheckConfig(cmd::check_config::CheckConfigArgs),
    /// List, show, export and recover recorded runs (the run store).
    Runs(cmd::runs::RunsArgs),
    /// Run (or resume) a stage scan on the simulated tag rig (`--sim`) or on a running daemon
    /// (`--server URL`) and report the stage calibration.
    Scan(cmd::scan::ScanArgs),
    /// Manual control of an NKT SuperK laser on a serial port: status, on for a time, off, power.
    Laser(cmd::laser::LaserArgs),
    /// Manual control of the SuperK SELECT AOTF on a serial port: wavelength and amplitude.
    Aotf(cmd::laser::AotfArgs),
    /// Manual control of a 2-axis stage (APT or Zaber) on a serial port: home, move, where.
    Stage(cmd::stage::StageArgs),
    /// Serve an emulated device (nkt, apt, zaber) on a new pty until SIGTERM; prints the path.
    Emulate(cmd::emulate::EmulateArgs),
    /// Print udev rules (group access, stable /dev/allphotons-* names) for every USB, HID and
    /// USB-serial device the device registry knows.
    UdevRules(cmd::udev_rules::UdevRulesArgs),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    allphotons_files::provenance::set_commit(env!("ALLPHOTONS_GIT_COMMIT"));
    let level = if matches!(cli.command, Command::Serve(_)) {
        "info"
    } else {
        "warn"
    };
    logging::init(cli.log_format, level);
    let result: anyhow::Result<()> = match cli.command {
        Command::Demo(a) => cmd::demo::run(a),
        Command::Devices(a) => cmd::devices::run(a),
        Command::Acquire(a) => cmd::acquire::run(a),
        Command::Serve(a) => cmd::serve::run(a),
        Command::Status(a) => cmd::status::run(a),
        Command::Recon(a) => cmd::recon::run(a),
        Command::Localize(a) => cmd::localize::run(a),
        Command::Synth(c) => cmd::synth::run(c),
        Command::Import(c) => cmd::import::run(c),
        Command::Simulate(c) => cmd::simulate::run(c),
        Command::Bench(c) => cmd::bench::run(c),
        Command::CheckConfig(a) => cmd::check_config::run(a),
        Command::Runs(a) => cmd::runs::run(a),
        Command::Scan(a) => cmd::scan::run(a),
        Command::Laser(a) => cmd::laser::run_laser(a),
        Command::Aotf(a) => cmd::laser::run_aotf(a),
        Command::Stage(a) => cmd::stage::run(a),
        Command::UdevRules(a) => cmd::udev_rules::run(a),
        Command::Emulate(a) => cmd::emulate::run(a),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("error: {error:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use clap::{CommandFactory, Parser};

    use super::{Cli, Command};

    #[test]
    fn the_command_line_is_consistent_and_every_client_takes_the_same_daemon_flags() {
        // clap's own checks: argument ids, conflicts and defaults that name real arguments.
        Cli::command().debug_assert();
        let parse = |args: &[&str]| Cli::try_parse_from(args.iter().copied());
        // `--server`, `--config` and `--token` are one group on every client command.
        for cmd in [
            vec!["allphotons", "status", "--config", "rig.toml"],
            vec!["allphotons", "runs", "--config", "rig.toml", "list"],
            vec![
                "allphotons",
                "runs",
                "list",
                "--server",
                "http://127.0.0.1:1",
            ],
            vec!["allphotons", "scan", "--config", "rig.toml"],
            vec![
                "allphotons",
                "acquire",
                "--config",
                "rig.toml",
                "--seconds",
                "1",
                "--wavelength-nm",
                "628",
                "--power",
                "10",
            ],
        ] {
            let cli = parse(&cmd).unwrap_or_else(|e| panic!("{cmd:?}: {e}"));
            let target = match cli.command {
                Command::Status(a) => a.daemon,
                Command::Runs(a) => a.daemon,
                Command::Scan(a) => a.daemon,
                Command::Acquire(a) => a.daemon,
                _ => unreachable!(),
            };
            assert!(target.named(), "{cmd:?}");
        }
        // In-process work and a daemon exclude each other.
        for cmd in [
            vec!["allphotons", "scan", "--sim", "--config", "rig.toml"],
            vec![
                "allphotons",
                "runs",
                "--store",
                "x",
                "--server",
                "http://h:1",
                "list",
            ],
            vec![
                "allphotons",
                "status",
                "--server",
                "http://h:1",
                "--config",
                "r.toml",
            ],
        ] {
            let e = parse(&cmd)
                .err()
                .unwrap_or_else(|| panic!("{cmd:?} parsed"));
            assert!(
                e.to_string().contains("cannot be used with"),
                "{cmd:?}: {e}"
            );
        }
    }
}
