//! `allphotons status [--server URL] [--json]`: a running daemon's `GET /api/status`: each
//! device's state, whether the laser is emitting, the current (or last) acquisition.

use clap::Args;
use serde_json::Value;

/// Arguments of `status`.
#[derive(Debug, Args)]
pub struct StatusArgs {
    #[command(flatten)]
    pub daemon: crate::client::DaemonTarget,
    /// Print the status JSON as the daemon sent it.
    #[arg(long)]
    pub json: bool,
}

/// Runs `status`.
pub fn run(args: StatusArgs) -> anyhow::Result<()> {
    let client = args.daemon.client()?;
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
