//! `allphotons serve --sim` end to end over HTTP: the daemon is started as a process on
//! `127.0.0.1:0` (it prints `listening on http://ADDR` first), driven through its API and the
//! `acquire --server` / `status` clients, and stopped with SIGTERM.
//!
//! The daemons are started one test at a time (`SERIAL`): each acquisition is paced in real time
//! with a live reconstruction beside it, and two at once on a 2-core machine only slow both.
//! Acquisitions are short (<= 20 s asked for, aborted after a few live snapshots).

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use serde_json::{json, Value};

mod common;
use common::{agent, call};

static SERIAL: Mutex<()> = Mutex::new(());

const BIN: &str = env!("CARGO_BIN_EXE_allphotons");
const TOKEN: &str = "test-token-0123456789abcdef";

struct Daemon {
    child: Child,
    base: String,
    store: PathBuf,
    log: PathBuf,
    _tmp: tempfile::TempDir,
}

impl Daemon {
    /// Starts `serve --sim --listen 127.0.0.1:0` with JSON logs and reads the bound address.
    fn start(extra: &[&str]) -> Self {
        let tmp = tempfile::tempdir().unwrap();
        let store = tmp.path().join("runs");
        let mut args: Vec<std::ffi::OsString> = ["serve", "--sim", "--listen", "127.0.0.1:0"]
            .iter()
            .map(Into::into)
            .collect();
        args.extend(["--store".into(), store.clone().into()]);
        args.extend(extra.iter().map(Into::into));
        Self::launch(&args, tmp, store)
    }

    /// Starts `allphotons ARGS --log-format json` and reads the bound address.
    fn launch(args: &[std::ffi::OsString], tmp: tempfile::TempDir, store: PathBuf) -> Self {
        let log = tmp.path().join("serve.log");
        let mut cmd = Command::new(BIN);
        cmd.args(args).args(["--log-format", "json"]);
        let (child, base) = common::spawn_listening(cmd, &log);
        assert!(base.starts_with("http://127.0.0.1:"), "{base}");
        Self {
            child,
            base,
            store,
            log,
            _tmp: tmp,
        }
    }

    fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    fn get(&self, path: &str) -> (u16, Value) {
        call(agent().get(&self.url(path)).call())
    }

    fn get_with(&self, path: &str, token: &str) -> (u16, Value) {
        call(
            agent()
                .get(&self.url(path))
                .header("Authorization", format!("Bearer {token}"))
                .call(),
        )
    }

    fn post(&self, path: &str, body: &str) -> (u16, Value) {
        call(
            agent()
                .post(&self.url(path))
                .header("Content-Type", "application/json")
                .send(body),
        )
    }

    fn status(&self) -> Value {
        let (code, v) = self.get("/api/status");
        assert_eq!(code, 200, "{v}");
        v
    }

    /// Polls the status until `pred` holds (at most `limit`).
    fn wait_status(&self, limit: Duration, pred: impl Fn(&Value) -> bool) -> Value {
        let t = Instant::now();
        loop {
            let s = self.status();
            if pred(&s) {
                return s;
            }
            assert!(t.elapsed() < limit, "status never matched: {s}");
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    fn log_events(&self) -> Vec<Value> {
        std::fs::read_to_string(&self.log)
            .unwrap()
            .lines()
            .filter_map(|l| serde_json::from_str(l).ok())
            .collect()
    }

    fn sigterm(&self) {
        let ok = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status()
            .unwrap();
        assert!(ok.success());
    }

    /// Waits for the process to exit, at most `limit`.
    fn wait_exit(&mut self, limit: Duration) -> (ExitStatus, Duration) {
        let t = Instant::now();
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                return (status, t.elapsed());
            }
            assert!(
                t.elapsed() < limit,
                "the daemon did not exit within {limit:?}; log: {}",
                std::fs::read_to_string(&self.log).unwrap_or_default()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    fn stop(mut self) {
        self.sigterm();
        let (status, _) = self.wait_exit(Duration::from_secs(30));
        assert!(status.success(), "{status}");
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        if self.child.try_wait().ok().flatten().is_none() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

fn start_body(seconds: f64) -> String {
    json!({"duration_s": seconds, "wavelength_nm": 628.0, "power_percent": 40.0}).to_string()
}

fn manifest(dir: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json")).unwrap()).unwrap()
}

/// One `name value` sample from the Prometheus text.
fn metric(text: &str, name: &str) -> f64 {
    text.lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' '))
        .unwrap_or_else(|| panic!("no {name} in\n{text}"))
        .parse()
        .unwrap()
}

/// Reads server-sent events until `snapshots` live snapshots have arrived, returning the
/// photons of each snapshot and of each status event.
fn read_events(d: &Daemon, snapshots: usize) -> (Vec<u64>, Vec<u64>) {
    let r = agent().get(&d.url("/api/events")).call().unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let content_type = r.headers()["content-type"].to_str().unwrap().to_owned();
    assert_eq!(content_type, "text/event-stream");
    let reader = BufReader::new(r.into_body().into_reader());
    let (mut snaps, mut statuses) = (Vec::new(), Vec::new());
    let mut event = String::new();
    for line in reader.lines() {
        let line = line.unwrap();
        if let Some(e) = line.strip_prefix("event: ") {
            event = e.to_owned();
        } else if let Some(data) = line.strip_prefix("data: ") {
            let v: Value = serde_json::from_str(data).unwrap();
            match event.as_str() {
                "snapshot" => {
                    assert_eq!(v["rows"], 32);
                    assert_eq!(v["target"].as_array().unwrap().len(), 32);
                    snaps.push(v["photons"].as_u64().unwrap());
                }
                "status" => statuses.push(v["acquisition"]["photons"].as_u64().unwrap_or(0)),
                other => panic!("unexpected event {other:?}"),
            }
            if snaps.len() >= snapshots {
                break;
            }
        }
    }
    (snaps, statuses)
}

#[test]
fn an_acquisition_over_http_streams_growing_photon_counts_and_abort_switches_the_laser_off() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let d = Daemon::start(&[]);
    let s = d.status();
    assert_eq!(s["service"], "running");
    assert_eq!(s["laser_emitting"], false);
    assert_eq!(s["laser"]["reported_by"], "simulated optics");
    assert_eq!(s["laser"]["interlock"], "ok");
    assert_eq!(s["acquiring"], false);
    assert_eq!(s["acquisition"], Value::Null);
    let devices = s["devices"].as_array().unwrap();
    assert_eq!(devices.len(), 2);
    assert!(devices.iter().all(|d| d["state"] == "ready"), "{s}");
    let (code, v) = d.get("/api/devices");
    assert_eq!(code, 200);
    assert_eq!(v["devices"], s["devices"]);
    let (code, v) = d.get("/api/snapshot");
    assert_eq!(code, 404, "{v}");
    assert!(v["error"]
        .as_str()
        .unwrap()
        .contains("no live snapshot yet"));

    let (code, started) = d.post("/api/acquisitions", &start_body(20.0));
    assert_eq!(code, 201, "{started}");
    let run_id = started["run_id"].as_str().unwrap().to_owned();
    let folder = PathBuf::from(started["folder"].as_str().unwrap());
    assert_eq!(folder, d.store.join(&run_id));
    assert!(folder.join("manifest.json").is_file());

    let (snaps, statuses) = read_events(&d, 3);
    assert!(
        snaps.windows(2).all(|w| w[1] > w[0]) && snaps[0] > 0,
        "snapshot photons must grow: {snaps:?}"
    );
    assert!(
        statuses.len() >= 2 && statuses.last() > statuses.first(),
        "status photons must grow: {statuses:?}"
    );

    let s = d.status();
    assert_eq!(s["acquiring"], true);
    assert_eq!(s["laser_emitting"], true);
    assert_eq!(s["acquisition"]["state"], "acquiring");
    assert_eq!(s["acquisition"]["run_id"], run_id.as_str());
    assert_eq!(s["acquisition"]["request"]["power_percent"], 40.0);
    assert_eq!(s["devices"][0]["state"], "emitting");
    assert_eq!(s["devices"][1]["state"], "streaming");
    let (code, snap) = d.get("/api/snapshot");
    assert_eq!(code, 200);
    assert_eq!(snap["run_id"], run_id.as_str());
    assert_eq!(
        (snap["rows"].as_u64(), snap["cols"].as_u64()),
        (Some(32), Some(32))
    );
    let mu_s = snap["mu_s_prime_per_mm"].as_f64().unwrap();
    assert!(mu_s > 0.1 && mu_s < 10.0, "{mu_s}");
    assert!(snap["misfit"].as_f64().unwrap().is_finite());
    assert!(snap["photons"].as_u64().unwrap() >= snaps[0]);
    // The live view's fields: the pixel-summed curve with its model fit on one time axis,
    // the time-averaged frame holding the snapshot's photons, and the estimates so far.
    let floats = |v: &Value| -> Vec<f64> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    };
    let time_ps = floats(&snap["time_ps"]);
    let curve = floats(&snap["curve"]);
    let model = floats(&snap["model_curve"]);
    assert!(time_ps.len() > 10, "{}", time_ps.len());
    assert!(time_ps.windows(2).all(|w| w[1] > w[0]));
    assert_eq!((curve.len(), model.len()), (time_ps.len(), time_ps.len()));
    let curve_sum: f64 = curve.iter().sum();
    assert_eq!(curve_sum, snap["photons"].as_f64().unwrap());
    let model_sum: f64 = model.iter().sum();
    assert!(
        model.iter().all(|v| v.is_finite() && *v >= 0.0)
            && (model_sum / curve_sum - 1.0).abs() < 0.5,
        "model {model_sum} vs data {curve_sum}"
    );
    let tavg = snap["time_averaged"].as_array().unwrap();
    assert_eq!(tavg.len(), 32);
    let tavg_sum: f64 = tavg.iter().flat_map(floats).sum();
    assert_eq!(tavg_sum, curve_sum);
    let history = &snap["history"];
    let hp: Vec<u64> = history["photons"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    assert!(
        hp.len() >= 3 && hp.windows(2).all(|w| w[1] >= w[0]),
        "{hp:?}"
    );
    assert_eq!(hp.last().copied(), snap["photons"].as_u64());
    assert_eq!(floats(&history["mu_s_prime_per_mm"]).last(), Some(&mu_s));
    assert_eq!(floats(&history["mu_a_per_mm"]).len(), hp.len());

    let (code, ended) = d.post("/api/acquisitions/current/abort", "");
    assert_eq!(code, 200, "{ended}");
    assert_eq!(ended["state"], "aborted");
    assert_eq!(ended["reason"], "aborted on request");
    assert_eq!(ended["laser_emitting_after"], false);
    let s = d.status();
    assert_eq!(s["laser_emitting"], false);
    assert_eq!(s["acquiring"], false);
    assert_eq!(s["acquisition"]["state"], "aborted");
    assert!(s["devices"]
        .as_array()
        .unwrap()
        .iter()
        .all(|d| d["state"] == "ready"));
    let photons = s["acquisition"]["photons"].as_u64().unwrap();
    assert!(photons >= *snaps.last().unwrap());

    // The run as the store has it, through the API and on disk.
    let (code, m) = d.get(&format!("/api/runs/{run_id}"));
    assert_eq!(code, 200);
    assert_eq!(m["state"], "aborted");
    assert_eq!(m["laser_emitting_after"], false);
    assert_eq!(m["counters"]["photons"].as_u64(), Some(photons));
    assert_eq!(manifest(&folder), m);
    let (code, runs) = d.get("/api/runs");
    assert_eq!(code, 200);
    assert_eq!(runs["runs"].as_array().unwrap().len(), 1);
    assert_eq!(runs["runs"][0]["run_id"], run_id.as_str());
    let (code, v) = d.get("/api/runs/20000101-000000-000");
    assert_eq!(code, 404, "{v}");
    // The run's report, made on first request: the reconstruction and its figures.
    let (code, report) = d.get(&format!("/api/runs/{run_id}/report/result.json"));
    assert_eq!(code, 200, "{report}");
    assert_eq!(report["run_id"], run_id.as_str());
    assert_eq!(report["photons"].as_f64(), Some(photons as f64));
    let report_mu_s = report["mu_s_prime_per_mm"].as_f64().unwrap();
    assert!(report_mu_s > 0.1 && report_mu_s < 10.0, "{report_mu_s}");
    for figure in ["curve.png", "convergence.png", "comparison.png"] {
        let mut r = agent()
            .get(&d.url(&format!("/api/runs/{run_id}/report/{figure}")))
            .call()
            .unwrap();
        assert_eq!(r.status().as_u16(), 200, "{figure}");
        assert_eq!(r.headers()["content-type"], "image/png");
        let bytes = r.body_mut().read_to_vec().unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{figure}");
        assert!(folder.join("report").join(figure).is_file());
    }
    let (code, v) = d.get(&format!("/api/runs/{run_id}/report/records.log"));
    assert_eq!(code, 404, "{v}");
    // Each chart as SVG too, listed in result.json's files and served beside the PNGs.
    let listed: Vec<&str> = report["files"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(Value::as_str)
        .collect();
    for figure in [
        "curve.svg",
        "convergence.svg",
        "comparison.svg",
        "target.svg",
    ] {
        assert!(listed.contains(&figure), "{figure} in {listed:?}");
        let png = figure.replace(".svg", ".png");
        assert!(listed.contains(&png.as_str()), "{png} in {listed:?}");
        let mut r = agent()
            .get(&d.url(&format!("/api/runs/{run_id}/report/{figure}")))
            .call()
            .unwrap();
        assert_eq!(r.status().as_u16(), 200, "{figure}");
        assert_eq!(r.headers()["content-type"], "image/svg+xml");
        let text = r.body_mut().read_to_string().unwrap();
        assert!(
            text.contains("<svg"),
            "{figure}: {}",
            &text[..text.len().min(200)]
        );
        assert_eq!(
            text.as_bytes(),
            std::fs::read(folder.join("report").join(figure)).unwrap(),
            "{figure} is the file on disk"
        );
    }
    // Hostile names: only the listed names are served, nothing above the report folder.
    for hostile in [
        "..%2Fmanifest.json",
        "..%2F..%2F..%2Fetc%2Fpasswd",
        "%2e%2e%2fmanifest.json",
        "curve.svg%00.png",
        "%2Fetc%2Fpasswd",
        "report%2Fcurve.svg",
        "curve.SVG",
        "..",
    ] {
        let (code, v) = d.get(&format!("/api/runs/{run_id}/report/{hostile}"));
        assert_eq!(code, 404, "{hostile}: {v}");
        assert!(
            !v.to_string().contains("\"run_id\""),
            "{hostile} served a manifest: {v}"
        );
    }

    // Abort with nothing running changes nothing.
    let (code, v) = d.post("/api/acquisitions/current/abort", "");
    assert_eq!(code, 409, "{v}");
    assert!(v["error"]
        .as_str()
        .unwrap()
        .contains("no acquisition is running"));

    let r = agent().get(&d.url("/metrics")).call().unwrap();
    let content_type = r.headers()["content-type"].to_str().unwrap().to_owned();
    assert!(
        content_type.starts_with("text/plain; version=0.0.4"),
        "{content_type}"
    );
    let text = r.into_body().read_to_string().unwrap();
    let frames = s["acquisition"]["frames"].as_f64().unwrap();
    assert!(frames > 0.0);
    assert_eq!(metric(&text, "allphotons_frames_total"), frames);
    assert_eq!(metric(&text, "allphotons_photons_total"), photons as f64);
    assert_eq!(metric(&text, "allphotons_dropped_frames_total"), 0.0);
    assert_eq!(
        metric(&text, "allphotons_acquisitions_total{result=\"aborted\"}"),
        1.0
    );
    assert_eq!(metric(&text, "allphotons_laser_emitting"), 0.0);
    assert!(metric(&text, "allphotons_recon_latency_seconds_count") >= 3.0);
    assert!(metric(&text, "allphotons_recon_updates_total") >= 3.0);
    d.stop();
}

#[test]
fn bad_requests_are_refused_with_4xx_naming_the_field_and_change_nothing() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let d = Daemon::start(&[]);
    let before = d.status();
    let cases: [(&str, u16, Option<&str>, &str); 7] = [
        (
            r#"{"duration_s": 1, "wavelength_nm": 628, "power_percent": 40, "powr": 1}"#,
            400,
            Some("powr"),
            "unknown field `powr`",
        ),
        (
            r#"{"duration_s": 1, "wavelength_nm": 628, "power_percent": 150}"#,
            422,
            Some("power_percent"),
            "power_percent = 150 is out of range: power (%) must be in (0, 100]",
        ),
        (
            r#"{"duration_s": 1, "wavelength_nm": 300, "power_percent": 40}"#,
            422,
            Some("wavelength_nm"),
            "wavelength_nm = 300 is out of range: wavelength (nm) must be in [450, 2000]",
        ),
        (
            r#"{"duration_s": -1, "wavelength_nm": 628, "power_percent": 40}"#,
            422,
            Some("duration_s"),
            "duration_s = -1 must be in (0, 86400] s",
        ),
        (
            r#"{"duration_s": 1, "wavelength_nm": 628}"#,
            400,
            Some("power_percent"),
            "missing field `power_percent`",
        ),
        (
            r#"{"duration_s": 1, "wavelength_nm": 628, "power_percent": "40"}"#,
            400,
            Some("power_percent"),
            "invalid type: string",
        ),
        (r#"{"duration_s": 1,"#, 400, None, "bad JSON body"),
    ];
    for (body, code, field, message) in cases {
        let (got, v) = d.post("/api/acquisitions", body);
        assert_eq!(got, code, "{body}: {v}");
        assert_eq!(v["field"].as_str(), field, "{body}: {v}");
        let error = v["error"].as_str().unwrap();
        assert!(error.contains(message), "{body}: {error}");
        assert!(error.ends_with("nothing was changed"), "{body}: {error}");
    }
    // Nothing happened: no acquisition, no run, the laser off.
    let after = d.status();
    assert_eq!(after, before);
    assert_eq!(after["totals"]["acquisitions_started"], 0);
    assert_eq!(after["laser_emitting"], false);
    let (_, runs) = d.get("/api/runs");
    assert_eq!(runs["runs"], json!([]));
    assert!(!d.store.exists() || std::fs::read_dir(&d.store).unwrap().count() == 0);

    // Starting while acquiring is refused, and the running acquisition goes on untouched.
    let (code, first) = d.post("/api/acquisitions", &start_body(20.0));
    assert_eq!(code, 201, "{first}");
    d.wait_status(Duration::from_secs(20), |s| {
        s["acquisition"]["state"] == "acquiring"
    });
    let (code, v) = d.post("/api/acquisitions", &start_body(1.0));
    assert_eq!(code, 409, "{v}");
    let error = v["error"].as_str().unwrap();
    assert!(
        error.contains("an acquisition is already running"),
        "{error}"
    );
    assert!(error.contains(first["run_id"].as_str().unwrap()), "{error}");
    let s = d.status();
    assert_eq!(s["acquisition"]["run_id"], first["run_id"]);
    assert_eq!(s["acquisition"]["state"], "acquiring");
    assert_eq!(s["totals"]["acquisitions_started"], 1);
    let (_, runs) = d.get("/api/runs");
    assert_eq!(runs["runs"].as_array().unwrap().len(), 1);
    let (code, _) = d.post("/api/acquisitions/current/abort", "");
    assert_eq!(code, 200);

    let (code, v) = d.get("/api/nothing-here");
    assert_eq!(code, 404);
    assert!(v["error"]
        .as_str()
        .unwrap()
        .contains("GET /api/nothing-here"));
    let (code, v) = d.get("/api/acquisitions");
    assert_eq!(code, 405, "{v}");
    let error = v["error"].as_str().unwrap();
    assert!(
        error.contains("GET is not allowed on /api/acquisitions"),
        "{error}"
    );
    d.stop();
}

#[test]
fn a_non_loopback_address_without_a_token_refuses_to_start() {
    let o = Command::new(BIN)
        .args(["serve", "--sim", "--listen", "0.0.0.0:0"])
        .env_remove("ALLPHOTONS_TOKEN")
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(
        o.stdout.is_empty(),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("refusing to listen on 0.0.0.0:0 without a token"),
        "{err}"
    );
    assert!(err.contains("--token"), "{err}");
    let o = Command::new(BIN)
        .args(["serve", "--sim", "--listen", "127.0.0.1:0", "--token", ""])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--token is empty"));
}

#[test]
fn with_a_token_every_request_without_it_gets_401() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let d = Daemon::start(&["--token", TOKEN]);
    for path in [
        "/api/status",
        "/api/runs",
        "/api/events",
        "/metrics",
        "/api/nothing-here",
    ] {
        let r = agent().get(&d.url(path)).call().unwrap();
        assert_eq!(r.status().as_u16(), 401, "{path}");
        assert_eq!(r.headers()["www-authenticate"], "Bearer");
        let v: Value = serde_json::from_str(&r.into_body().read_to_string().unwrap()).unwrap();
        assert!(
            v["error"]
                .as_str()
                .unwrap()
                .contains("Authorization: Bearer <token>"),
            "{v}"
        );
        let (code, _) = d.get_with(path, "wrong-token-0123456789abcdef");
        assert_eq!(code, 401, "{path}");
    }
    let (code, v) = d.post("/api/acquisitions", &start_body(1.0));
    assert_eq!(code, 401, "{v}");
    let (code, s) = d.get_with("/api/status", TOKEN);
    assert_eq!(code, 200);
    assert_eq!(s["totals"]["acquisitions_started"], 0);
    // The scheme is case-insensitive (RFC 7235); the token is not.
    let r = agent()
        .get(&d.url("/api/status"))
        .header("authorization", format!("bearer {TOKEN}"))
        .call()
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let (code, _) = d.get_with("/api/status", &TOKEN.to_uppercase());
    assert_eq!(code, 401);

    // The command-line client with and without the token.
    let o = Command::new(BIN)
        .args(["status", "--server", &d.base, "--json", "--token", TOKEN])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["laser_emitting"], false);
    let o = Command::new(BIN)
        .args(["status", "--server", &d.base, "--json"])
        .env("ALLPHOTONS_TOKEN", TOKEN)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = Command::new(BIN)
        .args(["status", "--server", &d.base, "--json"])
        .env_remove("ALLPHOTONS_TOKEN")
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("HTTP 401") && err.contains("bearer token"),
        "{err}"
    );
    let events = d.log_events();
    assert!(events.iter().any(|e| e["fields"]["message"]
        .as_str()
        .is_some_and(|m| m.starts_with("Request refused: missing or wrong bearer token"))
        && e["fields"]["path"] == "/api/status"));
    d.stop();
}

#[test]
fn the_live_page_is_served_and_a_browser_carries_the_token_by_query_or_cookie() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    // Without a token the page and its assets are served as they are.
    let d = Daemon::start(&[]);
    for (path, kind, needle) in [
        ("/", "text/html", "id=\"emission\""),
        ("/live/app.js", "text/javascript", "new EventSource"),
        ("/live/style.css", "text/css", ".emission.on"),
    ] {
        let mut r = agent().get(&d.url(path)).call().unwrap();
        assert_eq!(r.status().as_u16(), 200, "{path}");
        let ct = r.headers()["content-type"].to_str().unwrap().to_owned();
        assert!(ct.starts_with(kind), "{path}: {ct}");
        assert!(
            r.body_mut().read_to_string().unwrap().contains(needle),
            "{path}"
        );
    }
    d.stop();

    let d = Daemon::start(&["--token", TOKEN]);
    let no_redirects: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .max_redirects(0)
        .timeout_global(Some(Duration::from_secs(60)))
        .build()
        .into();
    let code = |path: &str, cookie: Option<&str>| {
        let mut req = no_redirects.get(&d.url(path));
        if let Some(c) = cookie {
            req = req.header("Cookie", c);
        }
        req.call().unwrap().status().as_u16()
    };
    let wrong = "wrong-token-0123456789abcdef";
    for path in ["/", "/live/app.js", "/live/style.css", "/api/events"] {
        assert_eq!(code(path, None), 401, "{path}");
        assert_eq!(code(&format!("{path}?token={wrong}"), None), 401, "{path}");
        let cookie = format!("allphotons_token={wrong}");
        assert_eq!(code(path, Some(&cookie)), 401, "{path}");
    }
    // `?token=` on any route, percent-encoded or not; a wrong one next to a right one is
    // still judged by the first `token` parameter.
    assert_eq!(code(&format!("/api/status?token={TOKEN}"), None), 200);
    let encoded = TOKEN.replace('-', "%2D");
    assert_eq!(code(&format!("/api/status?token={encoded}"), None), 200);
    assert_eq!(
        code(&format!("/api/status?token={wrong}&token={TOKEN}"), None),
        401
    );
    // The event stream with the token in the query (what an EventSource can do).
    let r = agent()
        .get(&d.url(&format!("/api/events?token={TOKEN}")))
        .call()
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    assert_eq!(r.headers()["content-type"], "text/event-stream");
    let mut lines = BufReader::new(r.into_body().into_reader()).lines();
    assert_eq!(lines.next().unwrap().unwrap(), "event: status");
    // Opening `/?token=T` sets the cookie and sends the browser to `/` without the token.
    let r = no_redirects
        .get(&d.url(&format!("/?token={TOKEN}")))
        .call()
        .unwrap();
    assert_eq!(r.status().as_u16(), 303);
    assert_eq!(r.headers()["location"], "/");
    let set = r.headers()["set-cookie"].to_str().unwrap().to_owned();
    assert_eq!(
        set,
        format!("allphotons_token={TOKEN}; Path=/; HttpOnly; SameSite=Strict")
    );
    let cookie = format!("theme=dark; allphotons_token={TOKEN}");
    for path in ["/", "/live/app.js", "/api/status", "/api/events"] {
        assert_eq!(code(path, Some(&cookie)), 200, "{path}");
    }
    // The bearer header still takes precedence and still works.
    let (status, _) = d.get_with("/api/status", TOKEN);
    assert_eq!(status, 200);
    d.stop();
}

#[test]
fn the_cli_acquires_through_the_daemon_and_reads_its_status() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let d = Daemon::start(&[]);
    let o = Command::new(BIN)
        .args(["acquire", "--server", &d.base, "--seconds", "0.5"])
        .args(["--wavelength-nm", "628", "--power", "40", "--json"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["state"], "finished", "{v}");
    assert_eq!(v["laser_emitting_after"], false);
    let photons = v["photons"].as_u64().unwrap();
    assert!(photons > 10_000, "{photons}");
    let run_id = v["run_id"].as_str().unwrap();
    let folder = PathBuf::from(v["folder"].as_str().unwrap());
    assert_eq!(folder, d.store.join(run_id));
    let m = manifest(&folder);
    assert_eq!(m["state"], "finished");
    assert_eq!(m["counters"]["photons"].as_u64(), Some(photons));
    assert_eq!(m["parameters"]["wavelength_nm"], 628.0);
    assert_eq!(m["parameters"]["duration_s"], 0.5);
    // 0.5 s of emission, give or take one frame batch.
    let elapsed = v["elapsed_s"].as_f64().unwrap();
    assert!((0.5..1.5).contains(&elapsed), "{elapsed}");

    // `runs --server` reads the daemon's store through the API.
    let o = Command::new(BIN)
        .args(["runs", "--server", &d.base, "list", "--json"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let list: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(list["runs"][0]["run_id"], run_id);
    let o = Command::new(BIN)
        .args(["runs", "--server", &d.base, "show", run_id])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains(&format!("run {run_id}\nstate: finished")),
        "{text}"
    );
    let o = Command::new(BIN)
        .args(["runs", "--server", &d.base, "show", "20000101-000000-000"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("HTTP 404"));

    let o = Command::new(BIN)
        .args(["status", "--server", &d.base, "--json"])
        .output()
        .unwrap();
    assert!(o.status.success());
    let s: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(s["laser_emitting"], false);
    assert_eq!(s["acquisition"]["run_id"], run_id);
    assert_eq!(s["acquisition"]["state"], "finished");
    assert_eq!(s["totals"]["acquisitions_finished"], 1);
    let o = Command::new(BIN)
        .args(["status", "--server", &d.base])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains("laser: off (reported by simulated optics"),
        "{text}"
    );
    assert!(
        text.contains(&format!("acquisition: run {run_id} finished")),
        "{text}"
    );

    // A refusal reaches the operator with the daemon's message and a non-zero exit.
    let o = Command::new(BIN)
        .args(["acquire", "--server", &d.base, "--seconds", "0.5"])
        .args(["--wavelength-nm", "628", "--power", "101"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("HTTP 422") && err.contains("power_percent = 101"),
        "{err}"
    );
    d.stop();

    // Nothing listening: the client says where it tried.
    let o = Command::new(BIN)
        .args(["status", "--server", &d_base_gone(), "--json"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("cannot reach the daemon"));
}

/// A loopback URL nothing listens on (a port just released).
fn d_base_gone() -> String {
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = l.local_addr().unwrap().port();
    drop(l);
    format!("http://127.0.0.1:{port}")
}

#[test]
fn sigterm_during_an_acquisition_finalizes_the_run_with_the_laser_off_within_the_deadline() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let mut d = Daemon::start(&["--shutdown-deadline-s", "10"]);
    let (code, started) = d.post("/api/acquisitions", &start_body(20.0));
    assert_eq!(code, 201, "{started}");
    let folder = PathBuf::from(started["folder"].as_str().unwrap());
    let s = d.wait_status(Duration::from_secs(20), |s| {
        s["acquisition"]["photons"].as_u64().unwrap_or(0) > 0
    });
    assert_eq!(s["laser_emitting"], true);
    assert_eq!(manifest(&folder)["state"], "running");
    // An event stream is open during the shutdown: it must not hold the process up.
    let stream = agent().get(&d.url("/api/events")).call().unwrap();
    d.sigterm();
    let (status, took) = d.wait_exit(Duration::from_secs(15));
    assert!(status.success(), "{status}");
    assert!(took < Duration::from_secs(10), "{took:?}");
    drop(stream);

    let m = manifest(&folder);
    assert_eq!(m["state"], "aborted");
    // A shutdown is recorded as one, not as an operator's abort.
    assert_eq!(
        m["reason"],
        "the service shut down (SIGINT/SIGTERM) during the acquisition"
    );
    assert_eq!(m["laser_emitting_after"], false);
    assert!(m["stopped_unix_ms"].as_u64().is_some());
    assert!(m["counters"]["photons"].as_u64().unwrap() > 0);
    let events = d.log_events();
    let message = |e: &Value| e["fields"]["message"].as_str().unwrap_or("").to_owned();
    let at = |text: &str| {
        events
            .iter()
            .position(|e| message(e) == text)
            .unwrap_or_else(|| panic!("no {text:?} in the log: {events:?}"))
    };
    let shutting = at("Shutting down.");
    assert_eq!(events[shutting]["fields"]["signal"], "SIGTERM");
    let off = at("Laser emission off.");
    let ended = at("Acquisition ended.");
    let stopped = at("Rig stopped.");
    assert!(
        shutting < off && off < ended && ended < stopped,
        "{events:?}"
    );
    assert_eq!(events[ended]["fields"]["state"], "aborted");
    assert_eq!(events[stopped]["fields"]["laser_after"], "off");
    assert_eq!(events[ended]["fields"]["laser_after"], "off");
    assert!(at("Stopped.") > stopped);

    // The run store agrees through the command line.
    let o = Command::new(BIN)
        .args(["runs", "--store"])
        .arg(&d.store)
        .args(["show", started["run_id"].as_str().unwrap(), "--json"])
        .output()
        .unwrap();
    assert!(o.status.success());
    let shown: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(shown["state"], "aborted");
}

#[test]
fn a_rig_file_sets_the_address_store_and_limits_and_the_example_pf32_rig_names_the_missing_library()
{
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let store = tmp.path().join("lab-runs");
    let rig = tmp.path().join("rig.toml");
    std::fs::write(
        &rig,
        format!(
            "[devices.spad]\ndriver = \"sim\"\n[devices.laser]\ndriver = \"sim\"\n\
             [laser]\nmax_power_percent = 60.0\nwavelength_nm = [500.0, 800.0]\n\
             [storage]\nfolder = {:?}\n[api]\nlisten = \"127.0.0.1:0\"\n",
            store.display().to_string()
        ),
    )
    .unwrap();
    let args = [
        "serve".into(),
        "--config".into(),
        rig.clone().into_os_string(),
    ];
    let d = Daemon::launch(&args, tmp, store.clone());
    assert_eq!(d.status()["rig"], rig.display().to_string());
    let (code, v) = d.post(
        "/api/acquisitions",
        &start_body(0.3).replace("40.0", "70.0"),
    );
    assert_eq!(code, 422, "{v}");
    assert!(
        v["error"].as_str().unwrap().contains("must be in (0, 60]"),
        "{v}"
    );
    let (code, v) = d.post(
        "/api/acquisitions",
        r#"{"duration_s": 0.3, "wavelength_nm": 850, "power_percent": 40}"#,
    );
    assert_eq!(code, 422, "{v}");
    assert!(v["error"].as_str().unwrap().contains("[500, 800]"), "{v}");
    let (code, started) = d.post("/api/acquisitions", &start_body(0.3));
    assert_eq!(code, 201, "{started}");
    let run_id = started["run_id"].as_str().unwrap();
    d.wait_status(Duration::from_secs(20), |s| {
        s["acquisition"]["state"] == "finished"
    });
    let m = manifest(&store.join(run_id));
    assert_eq!(m["state"], "finished");
    assert_eq!(m["config"]["rig"], rig.display().to_string());
    assert_eq!(m["config"]["laser"]["max_power_percent"], 60.0);
    // The clients find the daemon through a rig file's [api] address.
    let client_rig = store.with_file_name("client-rig.toml");
    let addr = d.base.strip_prefix("http://").unwrap();
    std::fs::write(
        &client_rig,
        format!(
            "[devices.spad]\ndriver = \"sim\"\n[devices.laser]\ndriver = \"sim\"\n\
             [api]\nlisten = \"{addr}\"\n"
        ),
    )
    .unwrap();
    let o = Command::new(BIN)
        .args(["status", "--json", "--config"])
        .arg(&client_rig)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(s["acquisition"]["run_id"], run_id);
    d.stop();

    let example = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../config/rig-example.toml");
    let o = Command::new(BIN)
        .args(["serve", "--config"])
        .arg(&example)
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(o.stdout.is_empty());
    let err = String::from_utf8_lossy(&o.stderr);
    // The example's camera is the PF32 through the vendor's library, opened first: on a machine
    // without the PF32 SDK the library is named, with what to install, before any port is
    // touched.
    let lib = allphotons_drivers::device::pf32::default_library();
    assert!(
        err.contains(&format!(
            "devices.spad: cannot load the PF32 library \"{lib}\" ("
        )),
        "{err}"
    );
    assert!(err.contains("install Photon Force's PF32 SDK"), "{err}");
}

#[test]
fn ctrl_c_on_the_client_aborts_the_acquisition_on_the_daemon() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let d = Daemon::start(&[]);
    let client = Command::new(BIN)
        .args(["acquire", "--server", &d.base, "--seconds", "20"])
        .args(["--wavelength-nm", "628", "--power", "40"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let s = d.wait_status(Duration::from_secs(20), |s| {
        s["acquisition"]["photons"].as_u64().unwrap_or(0) > 0
    });
    assert_eq!(s["laser_emitting"], true);
    let ok = Command::new("kill")
        .args(["-INT", &client.id().to_string()])
        .status()
        .unwrap();
    assert!(ok.success());
    let o = client.wait_with_output().unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("interrupted: aborting run"), "{err}");
    assert!(
        err.contains("acquisition aborted: aborted on request"),
        "{err}"
    );
    let s = d.status();
    assert_eq!(s["acquisition"]["state"], "aborted");
    assert_eq!(s["acquisition"]["laser_emitting_after"], false);
    assert_eq!(s["laser_emitting"], false);
    d.stop();
}

#[test]
fn a_camera_disconnect_mid_run_keeps_the_data_and_the_daemon_reconnects_for_the_next_run() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    // 4000 frames of 50 us: the camera is unplugged 0.2 s into the first acquisition.
    let d = Daemon::start(&["--sim-disconnect-at-frame", "4000"]);
    let (code, first) = d.post("/api/acquisitions", &start_body(20.0));
    assert_eq!(code, 201, "{first}");
    // The API and the manifest agree: the run was interrupted (issue 13).
    let s = d.wait_status(Duration::from_secs(20), |s| {
        s["acquisition"]["state"] == "interrupted"
    });
    let a = &s["acquisition"];
    assert!(
        a["reason"]
            .as_str()
            .unwrap()
            .contains("camera: reading frames"),
        "{a}"
    );
    assert_eq!(a["laser_emitting_after"], false);
    assert_eq!(s["laser_emitting"], false);
    let m = manifest(Path::new(first["folder"].as_str().unwrap()));
    assert_eq!(m["state"], "interrupted");
    assert_eq!(m["laser_emitting_after"], false);
    let photons = m["counters"]["photons"].as_u64().unwrap();
    assert!(photons > 0);
    assert_eq!(a["photons"].as_u64(), Some(photons));
    assert_eq!(m["counters"]["frames"].as_u64(), Some(4000));

    // The daemon stays up and reopens the camera; the next acquisition works.
    let s = d.wait_status(Duration::from_secs(20), |s| {
        s["devices"][1]["state"] == "ready"
    });
    assert_eq!(s["service"], "running");
    let (code, second) = d.post("/api/acquisitions", &start_body(0.3));
    assert_eq!(code, 201, "{second}");
    d.wait_status(Duration::from_secs(20), |s| {
        s["acquisition"]["run_id"] == second["run_id"] && s["acquisition"]["state"] == "finished"
    });
    let m = manifest(Path::new(second["folder"].as_str().unwrap()));
    assert_eq!(m["state"], "finished");
    assert!(m["counters"]["photons"].as_u64().unwrap() > 0);
    assert_eq!(m["counters"]["dropped_frames"], 0);
    let events = d.log_events();
    let has = |text: &str| events.iter().any(|e| e["fields"]["message"] == text);
    assert!(has(
        "Camera link lost; the run keeps its data and the camera will be reopened."
    ));
    assert!(has("Camera reconnected."));
    let (_, metrics) = call(agent().get(&d.url("/metrics")).call());
    let text = metrics.as_str().unwrap().to_owned();
    assert_eq!(
        metric(&text, "allphotons_acquisitions_total{result=\"failed\"}"),
        1.0
    );
    assert_eq!(
        metric(&text, "allphotons_acquisitions_total{result=\"finished\"}"),
        1.0
    );
    d.stop();
}
