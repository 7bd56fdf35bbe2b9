//! `GET /metrics`: the service's counters in the Prometheus text exposition format (version
//! 0.0.4), rendered from the published [`Status`]; no metrics crate is needed for a dozen
//! series.

use std::fmt::Write;

use super::controller::Status;

/// The exposition text.
pub fn render(s: &Status) -> String {
    let t = &s.totals;
    let mut out = String::new();
    let mut metric = |name: &str, kind: &str, help: &str, samples: &[(&str, f64)]| {
        let _ = writeln!(out, "# HELP {name} {help}");
        let _ = writeln!(out, "# TYPE {name} {kind}");
        for (labels, value) in samples {
            let _ = writeln!(out, "{name}{labels} {value}");
        }
    };
    let photons_per_s = s
        .acquisition
        .as_ref()
        .filter(|_| s.acquiring)
        .map_or(0.0, |a| a.photons_per_s);
    metric(
        "allphotons_frames_total",
        "counter",
        "Camera frames received, all acquisitions since the service started.",
        &[("", t.frames as f64)],
    );
    metric(
        "allphotons_photons_total",
        "counter",
        "Photons in the time window, all acquisitions since the service started.",
        &[("", t.photons as f64)],
    );
    metric(
        "allphotons_photons_per_second",
        "gauge",
        "Photon rate of the running acquisition (0 when none runs).",
        &[("", photons_per_s)],
    );
    metric(
        "allphotons_dropped_frames_total",
        "counter",
        "Camera frames lost according to the frame counter.",
        &[("", t.dropped_frames as f64)],
    );
    metric(
        "allphotons_acquisitions_total",
        "counter",
        "Acquisitions by how they ended (started: all accepted).",
        &[
            ("{result=\"started\"}", t.acquisitions_started as f64),
            ("{result=\"finished\"}", t.acquisitions_finished as f64),
            ("{result=\"aborted\"}", t.acquisitions_aborted as f64),
            ("{result=\"failed\"}", t.acquisitions_failed as f64),
        ],
    );
    metric(
        "allphotons_acquiring",
        "gauge",
        "1 while an acquisition is preparing, acquiring or finishing.",
        &[("", f64::from(u8::from(s.acquiring)))],
    );
    metric(
        "allphotons_laser_emitting",
        "gauge",
        "1 while the laser emits, 0 when off, -1 when it could not be read.",
        &[(
            "",
            s.laser_emitting.map_or(-1.0, |e| f64::from(u8::from(e))),
        )],
    );
    metric(
        "allphotons_recon_updates_total",
        "counter",
        "Live reconstruction updates.",
        &[("", t.recon_updates as f64)],
    );
    metric(
        "allphotons_recon_latency_seconds",
        "summary",
        "Latency from a histogram's posting to the live snapshot that includes it, over the \
         snapshots published to viewers.",
        &[
            ("_sum", t.recon_latency_sum_s),
            ("_count", t.snapshots_published as f64),
        ],
    );
    metric(
        "allphotons_recon_last_latency_seconds",
        "gauge",
        "Latency of the newest live snapshot (NaN before the first).",
        &[("", t.recon_latency_s.unwrap_or(f64::NAN))],
    );
    out
}
