//! Logging for every command: tracing events on stderr, one human-readable line or one JSON
//! object each (`--log-format`), filtered by `RUST_LOG`. The daemon logs from `info` by default
//! (its log is the lab's record); the other commands from `warn`, so a one-shot command's
//! stdout and stderr stay what scripts read unless something is wrong or `RUST_LOG` asks for
//! more (`RUST_LOG=info allphotons acquire --sim ...` shows the engine's laser and run events).

use clap::ValueEnum;

/// Log output format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    /// One human-readable line per event.
    Human,
    /// One JSON object per event.
    Json,
}

/// Installs the subscriber: `format` on stderr, `RUST_LOG` or `default_level`.
pub fn init(format: LogFormat, default_level: &str) {
    use tracing_subscriber::EnvFilter;
    let filter =
        EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(default_level));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    // A second subscriber (tests calling `run` twice) is not an error worth stopping for.
    let _ = match format {
        LogFormat::Human => builder.try_init(),
        LogFormat::Json => builder.json().try_init(),
    };
}
