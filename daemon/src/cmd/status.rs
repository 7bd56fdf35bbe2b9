//! `allphotons status [--server URL] [--json]`: a running daemon's `GET /api/status`: each
//! device's state, whether the laser is emitting, the current (or last) acquisition.

use clap::Args;
use serde_json::Value;

use crate::client::Client;

/// Arguments of `status`.
#[derive(Debug, Args)]
pub struct StatusArgs {
    /// The daemon's URL (default: the rig file's `[api] listen`, else http://127.0.0.1:7878).
    #[arg(long, value_name = "URL")]
    pub server: Option<String>,
    /// Take the daemon's address and token from this rig file's `[api]` section.
    #[arg(long, value_name = "rig.toml")]
    pub config: Option<std::path::PathBuf>,
    /// Bearer token, if the daemon requires one.
    #[arg(
        long,
        value_name = "T",
        env = "ALLPHOTONS_TOKEN",
        hide_env_values = true
    )]
    pub token: Option<String>,
    /// Print the status JSON as the daemon sent it.
    #[arg(long)]
    pub json: bool,
}

/// Runs `status`.
pub fn run(args: StatusArgs) -> anyhow::Result<()> {
    let client = Client::resolve(
        args.server.as_deref(),
        args.config.as_deref(),
        args.token.clone(),
    )?;
    let s = client.get("/api/status")?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&s)?);
        return Ok(());
    }
    let text = |v: &Value| match v {
        Value::String(s) => s.clone(),
        Value::Null => "-".to_owned(),
        other => other.to_string(),
    };
    let emitting = match s["laser_emitting"].as_bool() {
        Some(true) => "EMITTING",
        Some(false) => "off",
        None => "unknown",
    };
    println!("service: {} ({})", text(&s["service"]), text(&s["rig"]));
    println!(
        "laser: {emitting} (reported by {}, interlock {})",
        text(&s["laser"]["reported_by"]),
        text(&s["laser"]["interlock"])
    );
    for d in s["devices"].as_array().into_iter().flatten() {
        println!(
            "device {}: {} ({})",
            text(&d["role"]),
            text(&d["state"]),
            text(&d["identity"])
        );
    }
    let a = &s["acquisition"];
    if a.is_null() {
        println!("acquisition: none since the service started");
    } else {
        println!(
            "acquisition: run {} {} ({:.2} s, {} photons, {} frames, {} dropped)",
            text(&a["run_id"]),
            text(&a["state"]),
            a["elapsed_s"].as_f64().unwrap_or(0.0),
            text(&a["photons"]),
            text(&a["frames"]),
            text(&a["dropped_frames"])
        );
    }
    Ok(())
}
