//! Figures for `docs/reliability.md`: the hardening, fault-injection and run-store tests run at
//! their CI size by default; `scripts/reliability.sh` runs them `ALLPHOTONS_RELIABILITY_SCALE`
//! times larger and collects what each tried and what held from `ALLPHOTONS_RELIABILITY_LOG`
//! (one JSON object per line), then writes the page.

use std::io::Write;

/// How many times its CI size a check runs (`ALLPHOTONS_RELIABILITY_SCALE`, at least 1).
pub fn scale() -> u32 {
    std::env::var("ALLPHOTONS_RELIABILITY_SCALE")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1)
        .max(1)
}

/// Appends one figure to `ALLPHOTONS_RELIABILITY_LOG`, when it is set: `tried` inputs or
/// faults of a `kind` for the `check`, how many the property `held` for, and a note.
pub fn record(check: &str, kind: &str, tried: u64, held: u64, note: &str) {
    let Some(path) = std::env::var_os("ALLPHOTONS_RELIABILITY_LOG") else {
        return;
    };
    let line = serde_json::json!({
        "check": check, "kind": kind, "tried": tried, "held": held, "note": note,
    });
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&path)
        .unwrap_or_else(|e| panic!("ALLPHOTONS_RELIABILITY_LOG {}: {e}", path.to_string_lossy()));
    writeln!(f, "{line}").unwrap();
}
