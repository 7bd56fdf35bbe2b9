//! The daemon under attack and under clumsy use (issue 13): every test here was written
//! against a finding that the code before it failed, and asserts what must hold instead.
//!
//! - a web page the operator opens cannot change the rig (no JSON content type, a foreign
//!   `Origin` or `Sec-Fetch-Site`, a rebound `Host`), and the page cannot be framed;
//! - idle and half-sent connections cannot starve the API (status and stop still answer with
//!   more sockets open than the service serves);
//! - bodies: an oversized one gets a JSON 413, an absurd exposure a 422, and no body up to 2 MB
//!   panics the service or grows its memory past a stated bound (a property test);
//! - weak tokens are refused on a non-loopback address, wrong tokens are rate-limited with one
//!   log line per address and minute;
//! - the page's one "stop emission" action stops a scan as well as an acquisition;
//! - a lost laser is reported as the laser, with the run interrupted in API and manifest alike;
//! - a shutdown is recorded as a shutdown, not as an abort on request.
//!
//! The daemons run one at a time (`SERIAL`), on `127.0.0.1:0`.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use proptest::prelude::*;
use proptest::test_runner::{Config, TestRunner};
use serde_json::{json, Value};

mod common;
#[path = "common/reliability.rs"]
mod reliability;

static SERIAL: Mutex<()> = Mutex::new(());

const BIN: &str = env!("CARGO_BIN_EXE_allphotons");
const TOKEN: &str = "hardening-token-0123456789abcdef";

struct Daemon {
    child: Child,
    addr: String,
    store: PathBuf,
    log: PathBuf,
    _tmp: tempfile::TempDir,
}

impl Daemon {
    fn start(extra: &[&str]) -> Self {
        let tmp = tempfile::tempdir().unwrap();
        let store = tmp.path().join("runs");
        let log = tmp.path().join("serve.log");
        let mut cmd = Command::new(BIN);
        cmd.args([
            "serve",
            "--sim",
            "--listen",
            "127.0.0.1:0",
            "--log-format",
            "json",
        ])
        .arg("--store")
        .arg(&store)
        .args(extra);
        let (child, base) = common::spawn_listening(cmd, &log);
        Self {
            child,
            addr: base.trim_start_matches("http://").to_owned(),
            store,
            log,
            _tmp: tmp,
        }
    }

    /// One raw HTTP/1.1 request with exactly these headers (plus Host unless given, and
    /// Connection: close): the status and the body as JSON (or a string).
    fn raw(&self, method: &str, path: &str, headers: &[(&str, &str)], body: &[u8]) -> Reply {
        let mut s = TcpStream::connect(&self.addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
        let mut head = format!("{method} {path} HTTP/1.1\r\n");
        if !headers.iter().any(|(k, _)| k.eq_ignore_ascii_case("host")) {
            head.push_str(&format!("Host: {}\r\n", self.addr));
        }
        for (k, v) in headers {
            head.push_str(&format!("{k}: {v}\r\n"));
        }
        head.push_str(&format!(
            "Content-Length: {}\r\nConnection: close\r\n\r\n",
            body.len()
        ));
        s.write_all(head.as_bytes()).unwrap();
        // The server may answer (413) and close before the whole body is sent.
        let _ = s.write_all(body);
        let mut out = Vec::new();
        let _ = s.read_to_end(&mut out);
        Reply::parse(&out)
    }

    fn post_json(&self, path: &str, body: &Value) -> Reply {
        self.raw(
            "POST",
            path,
            &[("Content-Type", "application/json")],
            body.to_string().as_bytes(),
        )
    }

    fn status(&self) -> Value {
        let r = self.raw("GET", "/api/status", &[], b"");
        assert_eq!(r.code, 200, "{:?}", r.body);
        r.body
    }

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

    fn runs_in_store(&self) -> usize {
        std::fs::read_dir(&self.store).map_or(0, |d| d.count())
    }

    fn log_messages(&self) -> Vec<Value> {
        std::fs::read_to_string(&self.log)
            .unwrap_or_default()
            .lines()
            .filter_map(|l| serde_json::from_str::<Value>(l).ok())
            .collect()
    }

    fn count_log(&self, message: &str) -> usize {
        self.log_messages()
            .iter()
            .filter(|e| e["fields"]["message"] == message)
            .count()
    }

    fn pid(&self) -> u32 {
        self.child.id()
    }

    fn alive(&mut self) -> bool {
        self.child.try_wait().unwrap().is_none()
    }

    fn stop(self) {
        drop(self.stop_keeping_files());
    }

    /// SIGTERM, wait for the exit, and hand back the temporary folder (store and log) so the
    /// caller can read what the daemon left.
    fn stop_keeping_files(mut self) -> tempfile::TempDir {
        let _ = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status();
        let t = Instant::now();
        while self.child.try_wait().unwrap().is_none() {
            assert!(
                t.elapsed() < Duration::from_secs(30),
                "no exit after SIGTERM"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        std::mem::replace(&mut self._tmp, tempfile::tempdir().unwrap())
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

#[derive(Debug)]
struct Reply {
    code: u16,
    headers: Vec<(String, String)>,
    body: Value,
}

impl Reply {
    fn parse(bytes: &[u8]) -> Self {
        let text = String::from_utf8_lossy(bytes);
        let (head, body) = text.split_once("\r\n\r\n").unwrap_or((&text, ""));
        let mut lines = head.lines();
        let code = lines
            .next()
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|c| c.parse().ok())
            .unwrap_or(0);
        let headers: Vec<(String, String)> = lines
            .filter_map(|l| l.split_once(':'))
            .map(|(k, v)| (k.trim().to_ascii_lowercase(), v.trim().to_owned()))
            .collect();
        let chunked = headers
            .iter()
            .any(|(k, v)| k == "transfer-encoding" && v.contains("chunked"));
        let body = if chunked {
            dechunk(body)
        } else {
            body.to_owned()
        };
        let body = serde_json::from_str(&body).unwrap_or(Value::String(body));
        Self {
            code,
            headers,
            body,
        }
    }

    fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(k, _)| k == name)
            .map(|(_, v)| v.as_str())
    }

    fn error(&self) -> &str {
        self.body["error"].as_str().unwrap_or("")
    }
}

fn dechunk(mut s: &str) -> String {
    let mut out = String::new();
    while let Some((size, rest)) = s.split_once("\r\n") {
        let n = usize::from_str_radix(size.trim(), 16).unwrap_or(0);
        if n == 0 || rest.len() < n {
            break;
        }
        out.push_str(&rest[..n]);
        s = rest[n..].trim_start_matches("\r\n");
    }
    out
}

fn start_body() -> Value {
    json!({"duration_s": 10.0, "wavelength_nm": 628.0, "power_percent": 100.0})
}

/// Request headers, the status they must get and the field the refusal must name.
type RefusedCase<'a> = (Vec<(&'a str, &'a str)>, u16, &'a str);

#[test]
fn a_cross_origin_or_non_json_post_and_a_rebound_host_cannot_start_the_laser() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let d = Daemon::start(&[]);
    let body = start_body().to_string();
    let host = d.addr.clone();
    let cases: Vec<RefusedCase> = vec![
        // What `fetch(..., {mode: "no-cors"})` sends from another origin.
        (
            vec![
                ("Content-Type", "text/plain;charset=UTF-8"),
                ("Origin", "http://attacker.example"),
                ("Sec-Fetch-Site", "cross-site"),
            ],
            415,
            "Content-Type",
        ),
        // A form post.
        (
            vec![("Content-Type", "application/x-www-form-urlencoded")],
            415,
            "Content-Type",
        ),
        // No content type at all.
        (vec![], 415, "Content-Type"),
        // JSON with a foreign origin (a browser would have preflighted; a tool need not).
        (
            vec![
                ("Content-Type", "application/json"),
                ("Origin", "http://attacker.example"),
            ],
            403,
            "Origin",
        ),
        (
            vec![
                ("Content-Type", "application/json"),
                ("Sec-Fetch-Site", "cross-site"),
            ],
            403,
            "Origin",
        ),
        // DNS rebinding: the attacker's name resolves to 127.0.0.1.
        (
            vec![
                ("Content-Type", "application/json"),
                ("Host", "attacker.example:7878"),
                ("Origin", "http://attacker.example:7878"),
            ],
            403,
            "Host",
        ),
    ];
    for (headers, code, field) in &cases {
        let r = d.raw("POST", "/api/acquisitions", headers, body.as_bytes());
        assert_eq!(r.code, *code, "{headers:?}: {:?}", r.body);
        assert_eq!(r.body["field"], *field, "{headers:?}: {:?}", r.body);
        assert!(r.error().contains("nothing was changed"), "{:?}", r.body);
    }
    // A rebound Host cannot read either.
    let r = d.raw("GET", "/api/status", &[("Host", "attacker.example")], b"");
    assert_eq!(r.code, 403, "{:?}", r.body);
    // Nothing started, no run folder.
    let s = d.status();
    assert_eq!(s["acquisition"], Value::Null, "{s}");
    assert_eq!(s["laser_emitting"], false);
    assert_eq!(d.runs_in_store(), 0);
    reliability::record(
        "cross-origin, non-JSON and rebound-Host requests to start the laser refused",
        "request",
        cases.len() as u64 + 1,
        cases.len() as u64 + 1,
        "text/plain, form, multipart, no type, foreign Origin, cross-site Sec-Fetch-Site, \
         rebound Host; nothing started (the browser test adds a real page)",
    );
    // The page itself, the CLI (no Origin) and the same origin still work.
    let origin = format!("http://{host}");
    let r = d.raw(
        "POST",
        "/api/acquisitions",
        &[
            ("Content-Type", "application/json"),
            ("Origin", &origin),
            ("Sec-Fetch-Site", "same-origin"),
        ],
        start_body().to_string().as_bytes(),
    );
    assert_eq!(r.code, 201, "{:?}", r.body);
    let r = d.post_json("/api/stop", &json!({}));
    assert_eq!(r.code, 200, "{:?}", r.body);
    assert_eq!(r.body["stopped"], json!(["acquisition"]));
    assert_eq!(r.body["laser_emitting_after"], false);
    // `localhost` is served (it cannot be rebound).
    let r = d.raw("GET", "/api/status", &[("Host", "localhost")], b"");
    assert_eq!(r.code, 200);
    d.stop();
}

#[test]
fn the_page_cannot_be_framed_and_refusals_are_json() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let d = Daemon::start(&[]);
    let r = d.raw("GET", "/", &[], b"");
    assert_eq!(r.code, 200);
    assert_eq!(r.header("x-frame-options"), Some("DENY"));
    assert!(r
        .header("content-security-policy")
        .is_some_and(|c| c.contains("frame-ancestors 'none'")));
    assert_eq!(r.header("x-content-type-options"), Some("nosniff"));
    assert_eq!(r.header("referrer-policy"), Some("no-referrer"));
    // An oversized body: a JSON 413 before the body is read, and nothing changes.
    let big = vec![b' '; (1 << 20) + 1];
    let r = d.raw(
        "POST",
        "/api/acquisitions",
        &[("Content-Type", "application/json")],
        &big,
    );
    assert_eq!(r.code, 413, "{:?}", r.body);
    assert!(
        r.error().contains("larger than 1048576 bytes"),
        "{:?}",
        r.body
    );
    assert_eq!(r.header("x-frame-options"), Some("DENY"));
    // An absurd exposure is refused by name, not a panic (the daemon answers and lives on).
    let mut body = start_body();
    body["exposure_us"] = json!(1e300);
    let r = d.post_json("/api/acquisitions", &body);
    assert_eq!(r.code, 422, "{:?}", r.body);
    assert_eq!(r.body["field"], "exposure_us");
    assert_eq!(d.status()["acquisition"], Value::Null);
    d.stop();
}

/// Peak resident memory of a process, bytes (`VmHWM`).
fn peak_rss(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
        .map(|kb| kb * 1024)
        .expect("VmHWM in /proc/PID/status")
}

/// Hostile bodies: random bytes, deep nesting, huge numbers and counts, long lists, and
/// near-valid requests with one field pushed out of range; up to 2 MB.
fn hostile_body() -> impl Strategy<Value = Vec<u8>> {
    let number = prop_oneof![
        Just("1e300".to_owned()),
        Just("-1e300".to_owned()),
        Just("1e-320".to_owned()),
        Just("0".to_owned()),
        Just("-0".to_owned()),
        Just("18446744073709551616".to_owned()),
        Just("99999999999999999999999999999".to_owned()),
        any::<f64>().prop_map(|f| if f.is_finite() {
            f.to_string()
        } else {
            "1e309".into()
        }),
        any::<u64>().prop_map(|u| u.to_string()),
    ];
    let field = prop_oneof![
        Just("duration_s"),
        Just("exposure_us"),
        Just("photon_target"),
        Just("wavelength_nm"),
        Just("power_percent"),
        Just("mode"),
    ];
    prop_oneof![
        proptest::collection::vec(any::<u8>(), 0..4096),
        (1usize..200_000).prop_map(|n| "[".repeat(n).into_bytes()),
        (1usize..2_000_000).prop_map(|n| {
            let mut v = b"{\"duration_s\": \"".to_vec();
            v.extend(std::iter::repeat_n(b'x', n));
            v.extend(b"\"}");
            v
        }),
        (field, number.clone()).prop_map(|(f, n)| {
            let mut v = json!({"duration_s": 1.0, "wavelength_nm": 628.0,
                               "power_percent": 40.0, "exposure_us": 50.0})
            .to_string();
            v = v.replacen(&format!("\"{f}\":"), &format!("\"{f}\":{n},\"_{f}\":"), 1);
            v.into_bytes()
        }),
        (number.clone(), number.clone(), 0u64..u64::MAX).prop_map(|(a, b, n)| {
            format!("{{\"x_mm\":[{a},{b},{n}],\"z_mm\":[{a},{b},{n}]}}").into_bytes()
        }),
        (1usize..140_000).prop_map(|n| {
            let mut s = String::from("{\"points_mm\":[");
            for i in 0..n {
                if i > 0 {
                    s.push(',');
                }
                s.push_str("[1,2]");
            }
            s.push_str("]}");
            s.into_bytes()
        }),
    ]
}

#[test]
fn no_request_body_up_to_2_mb_panics_the_service_or_grows_it_past_64_mib() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let mut d = Daemon::start(&[]);
    // Warm up: every endpoint once, so lazily built state is in the baseline.
    for path in ["/api/acquisitions", "/api/scans"] {
        let _ = d.post_json(path, &json!({}));
    }
    let baseline = peak_rss(d.pid());
    let endpoints = ["/api/acquisitions", "/api/scans"];
    let mut runner = TestRunner::new(Config {
        cases: 160 * reliability::scale(),
        failure_persistence: None,
        ..Config::default()
    });
    let tried = std::cell::Cell::new(0u32);
    let result = runner.run(&(hostile_body(), 0..endpoints.len()), |(body, which)| {
        tried.set(tried.get() + 1);
        let path = endpoints[which];
        let r = d.raw("POST", path, &[("Content-Type", "application/json")], &body);
        // Every answer is a JSON refusal (a valid start is possible by chance: stop it).
        if r.code == 201 {
            let _ = d.post_json("/api/stop", &json!({}));
        } else {
            prop_assert!(
                (400..500).contains(&r.code) || r.code == 503,
                "{path} answered {}: {:?} for a {}-byte body",
                r.code,
                r.body,
                body.len()
            );
            prop_assert!(!r.error().is_empty(), "{path}: {:?}", r.body);
        }
        Ok(())
    });
    assert!(d.alive(), "the daemon died under hostile bodies");
    result.unwrap();
    let grown = peak_rss(d.pid()).saturating_sub(baseline);
    let tried = tried.get();
    eprintln!(
        "hostile bodies: {tried} tried; peak RSS grew {} KiB",
        grown / 1024
    );
    assert!(
        grown < 64 << 20,
        "peak RSS grew {} MiB under {tried} hostile bodies (bound 64 MiB)",
        grown >> 20
    );
    assert_eq!(d.status()["service"], "running");
    reliability::record(
        "hostile request bodies (up to 2 MB) answered with a JSON refusal, no panic",
        "request",
        u64::from(tried),
        u64::from(tried),
        &format!(
            "POST /api/acquisitions and /api/scans; peak RSS grew {} KiB (bound 64 MiB)",
            grown / 1024
        ),
    );
    d.stop();
}

#[test]
fn a_scan_claiming_ten_billion_points_is_refused_before_it_is_built_even_mid_acquisition() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let mut d = Daemon::start(&[]);
    let r = d.post_json(
        "/api/acquisitions",
        &json!({"duration_s": 20.0, "wavelength_nm": 628.0, "power_percent": 40.0}),
    );
    assert_eq!(r.code, 201, "{:?}", r.body);
    d.wait_status(Duration::from_secs(10), |s| s["laser_emitting"] == true);
    let baseline = peak_rss(d.pid());
    // The finding's body: it grew the daemon to 24 GB until the kernel killed it.
    for body in [
        json!({"x_mm": [10, 20, 100000], "z_mm": [10, 20, 100000]}),
        json!({"x_mm": [10, 20, 1000], "z_mm": [10, 20, 1000]}),
    ] {
        let r = d.post_json("/api/scans", &body);
        assert_eq!(r.code, 422, "{body}: {:?}", r.body);
        assert!(
            r.error().contains("points") && r.error().contains("10000"),
            "{:?}",
            r.body
        );
    }
    assert!(d.alive());
    let grown = peak_rss(d.pid()).saturating_sub(baseline);
    assert!(grown < 16 << 20, "peak RSS grew {} KiB", grown / 1024);
    // The acquisition goes on and ends as asked.
    let s = d.status();
    assert_eq!(s["acquiring"], true, "{s}");
    let r = d.post_json("/api/stop", &json!({}));
    assert_eq!(r.body["stopped"], json!(["acquisition"]), "{:?}", r.body);
    d.stop();
}

#[test]
fn idle_and_half_sent_connections_cannot_starve_status_and_stop() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let d = Daemon::start(&[]);
    // 140 sockets that never send anything and 20 that send half a request head: more than
    // the 64 the service serves.
    let mut idle: Vec<TcpStream> = (0..140)
        .filter_map(|_| TcpStream::connect(&d.addr).ok())
        .collect();
    for _ in 0..20 {
        if let Ok(mut s) = TcpStream::connect(&d.addr) {
            let _ = s.write_all(b"POST /api/acquisitions HTTP/1.1\r\nHost: x\r\nContent-Le");
            idle.push(s);
        }
    }
    std::thread::sleep(Duration::from_millis(300));
    // Status, stop and an ordinary request all still answer, at once.
    let t = Instant::now();
    assert_eq!(d.status()["service"], "running");
    let r = d.post_json("/api/stop", &json!({}));
    assert_eq!(r.code, 200, "{:?}", r.body);
    let r = d.raw("GET", "/api/runs", &[], b"");
    assert_eq!(r.code, 200, "{:?}", r.body);
    assert!(t.elapsed() < Duration::from_secs(5), "{:?}", t.elapsed());
    // The idle sockets are closed by the server: within the header timeout (10 s) each one
    // reads end-of-file.
    let t = Instant::now();
    let mut closed = 0;
    for s in &mut idle {
        s.set_read_timeout(Some(Duration::from_secs(15))).unwrap();
        let mut buf = [0u8; 512];
        match s.read(&mut buf) {
            // A read timeout means the server kept the socket open.
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            // End of file, a reset, or a last answer before the close.
            _ => closed += 1,
        }
    }
    assert_eq!(closed, idle.len());
    assert!(t.elapsed() < Duration::from_secs(15), "{:?}", t.elapsed());
    assert!(d.count_log("Connection limit reached (summary of the last 10 s).") >= 1);
    reliability::record(
        "idle and half-sent connections cannot starve status and stop",
        "request",
        idle.len() as u64,
        closed as u64,
        "140 idle and 20 half-sent sockets (file limit 128 in the finding); status, stop and \
         runs answered within 5 s; every socket closed by the server within 15 s",
    );
    d.stop();
}

#[test]
fn a_weak_token_cannot_guard_a_network_address_and_wrong_tokens_are_rate_limited() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    for weak in ["a", "aaaaaaaaaaaaaaaaaaaaaaaaaaaa", "abcdabcdabcdabcd"] {
        let out = Command::new(BIN)
            .args(["serve", "--sim", "--listen", "0.0.0.0:0", "--token", weak])
            .env_remove("ALLPHOTONS_TOKEN")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .output()
            .unwrap();
        assert!(!out.status.success(), "{weak}: started");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("weak token"), "{weak}: {err}");
        assert!(out.stdout.is_empty(), "{weak}: listened");
    }
    let d = Daemon::start(&["--token", TOKEN]);
    let auth = format!("Bearer {TOKEN}");
    let wrong: Vec<u16> = (0..25)
        .map(|i| {
            let bad = format!("Bearer guess-{i}-0123456789abcdef");
            d.raw("GET", "/api/status", &[("Authorization", &bad)], b"")
                .code
        })
        .collect();
    assert!(wrong[..10].iter().all(|&c| c == 401), "{wrong:?}");
    assert!(wrong[10..].iter().all(|&c| c == 429), "{wrong:?}");
    // While locked out even the right token gets 429 (the answers are no oracle).
    let r = d.raw("GET", "/api/status", &[("Authorization", &auth)], b"");
    assert_eq!(r.code, 429);
    assert!(r.header("retry-after").is_some());
    // One log line for the 25 attempts, not 25.
    let lines = d
        .log_messages()
        .iter()
        .filter(|e| {
            e["fields"]["message"]
                .as_str()
                .is_some_and(|m| m.starts_with("Request refused: missing or wrong bearer token"))
        })
        .count();
    assert_eq!(lines, 1);
    reliability::record(
        "weak tokens refused on a network address; wrong tokens rate-limited",
        "request",
        3 + 25,
        3 + 25,
        "3 weak tokens refused at start-up; 25 wrong guesses: 10 x 401 then 429, one log line",
    );
    d.stop();
}

#[test]
fn stop_emission_cancels_a_scan_and_the_status_says_a_scan_runs() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let d = Daemon::start(&[]);
    let r = d.post_json(
        "/api/scans",
        &json!({"x_mm": [10.0, 40.0, 5], "z_mm": [10.0, 30.0, 5], "dwell_s": 0.5}),
    );
    assert_eq!(r.code, 201, "{:?}", r.body);
    let s = d.wait_status(Duration::from_secs(20), |s| {
        s["scanning"] == true && s["laser_emitting"] == true
    });
    assert_eq!(s["acquiring"], false);
    let r = d.post_json("/api/stop", &json!({}));
    assert_eq!(r.code, 200, "{:?}", r.body);
    assert_eq!(r.body["stopped"], json!(["scan"]), "{:?}", r.body);
    assert_eq!(r.body["scan"]["state"], "cancelled");
    assert_eq!(r.body["laser_emitting_after"], false);
    assert_eq!(r.body["problems"], json!([]));
    let s = d.status();
    assert_eq!(s["scanning"], false);
    assert_eq!(s["laser_emitting"], false);
    d.stop();
}

#[test]
fn a_shutdown_is_recorded_as_a_shutdown() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let d = Daemon::start(&[]);
    let r = d.post_json("/api/acquisitions", &start_body());
    assert_eq!(r.code, 201, "{:?}", r.body);
    let folder = PathBuf::from(r.body["folder"].as_str().unwrap());
    d.wait_status(Duration::from_secs(10), |s| s["laser_emitting"] == true);
    let _files = d.stop_keeping_files();
    let m: Value =
        serde_json::from_str(&std::fs::read_to_string(folder.join("manifest.json")).unwrap())
            .unwrap();
    assert_eq!(m["state"], "aborted");
    assert!(
        m["reason"]
            .as_str()
            .is_some_and(|r| r.contains("the service shut down")),
        "{m}"
    );
}

/// An `allphotons emulate nkt` process with its fault plan.
struct Emulator {
    child: Child,
    path: String,
    lines: std::sync::mpsc::Receiver<String>,
}

impl Emulator {
    fn start(faults: &str) -> Self {
        let mut child = Command::new(BIN)
            .args(["emulate", "nkt", "--faults", faults])
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let out = BufReader::new(child.stdout.take().unwrap());
        let (tx, lines) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for l in out.lines().map_while(Result::ok) {
                if tx.send(l).is_err() {
                    break;
                }
            }
        });
        let path = lines.recv_timeout(Duration::from_secs(20)).unwrap();
        Self { child, path, lines }
    }
}

impl Drop for Emulator {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn rig_daemon(dir: &Path, laser_port: &str) -> (Child, String, PathBuf) {
    let (child, base, log) = common::serve_with_laser_on(dir, laser_port, "");
    (child, base.trim_start_matches("http://").to_owned(), log)
}

#[test]
fn a_lost_laser_is_reported_as_the_laser_and_the_run_is_interrupted_in_api_and_manifest() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    // The emulated SuperK drops its link at its 40th request: a few seconds into the
    // acquisition (connect, pre-flight and emission on come first, then a status read every
    // 250 ms).
    let emu = Emulator::start("disconnect@40");
    let tmp = tempfile::tempdir().unwrap();
    let (child, addr, log) = rig_daemon(tmp.path(), &emu.path);
    let d = Daemon {
        child,
        addr,
        store: tmp.path().join("runs"),
        log,
        _tmp: tempfile::tempdir().unwrap(),
    };
    let r = d.post_json(
        "/api/acquisitions",
        &json!({"duration_s": 30.0, "wavelength_nm": 628.0, "power_percent": 40.0}),
    );
    assert_eq!(r.code, 201, "{:?}", r.body);
    let folder = PathBuf::from(r.body["folder"].as_str().unwrap());
    let s = d.wait_status(Duration::from_secs(30), |s| {
        s["acquiring"] == false && s["acquisition"]["state"] != "preparing"
    });
    let a = &s["acquisition"];
    assert_eq!(a["state"], "interrupted", "{s}");
    assert!(
        a["reason"]
            .as_str()
            .is_some_and(|r| r.starts_with("laser: ")),
        "{s}"
    );
    let m: Value =
        serde_json::from_str(&std::fs::read_to_string(folder.join("manifest.json")).unwrap())
            .unwrap();
    assert_eq!(m["state"], "interrupted");
    assert!(m["counters"]["photons"].as_u64().unwrap() > 0, "{m}");
    // The status names the laser, not the camera: lost, unread, and being reopened.
    let s = d.wait_status(Duration::from_secs(5), |s| s["laser"]["link"] == "lost");
    assert_eq!(s["devices"][0]["role"], "source");
    assert_eq!(s["devices"][0]["state"], "lost", "{s}");
    assert_eq!(s["devices"][1]["state"], "ready", "{s}");
    assert_eq!(s["laser_emitting"], Value::Null);
    assert_eq!(s["laser"]["interlock"], Value::Null);
    let r = d.post_json(
        "/api/acquisitions",
        &json!({"duration_s": 1.0, "wavelength_nm": 628.0, "power_percent": 40.0}),
    );
    assert_eq!(r.code, 503, "{:?}", r.body);
    assert!(
        r.error().contains("the laser is disconnected"),
        "{:?}",
        r.body
    );
    std::thread::sleep(Duration::from_millis(1500));
    assert_eq!(
        d.count_log("Laser link lost; the service will reopen it every second."),
        1
    );
    assert!(d.count_log("Laser reconnect failed; trying again every second.") >= 1);
    assert_eq!(
        d.count_log("Camera link lost; the run keeps its data and the camera will be reopened."),
        0
    );
    // The emulated laser itself ended emission (its watchdog, with the link gone).
    let deadline = Instant::now() + Duration::from_secs(6);
    let mut seen = Vec::new();
    while !seen.iter().any(|l: &String| l.contains("emission off")) {
        let left = deadline.saturating_duration_since(Instant::now());
        match emu.lines.recv_timeout(left) {
            Ok(l) => seen.push(l),
            Err(_) => panic!("the emulated laser never switched emission off; it said {seen:?}"),
        }
    }
    reliability::record(
        "a laser lost mid-run is reported as the laser; emission ends; run interrupted",
        "fault",
        1,
        1,
        "emulated SuperK disconnects at its 40th request during `serve --config` acquisition",
    );
    d.stop();
}

/// Writes `docs/reliability.md` from the figures the other checks recorded in
/// `ALLPHOTONS_RELIABILITY_LOG`; `scripts/reliability.sh` runs it last. Ignored in CI: the
/// page is a record of a larger run, and the checks themselves run in CI at their own size.
#[test]
#[ignore = "writes docs/reliability.md; run by scripts/reliability.sh"]
fn write_reliability_doc() {
    let path = std::env::var_os("ALLPHOTONS_RELIABILITY_LOG")
        .expect("ALLPHOTONS_RELIABILITY_LOG names the figures file (see scripts/reliability.sh)");
    let text = std::fs::read_to_string(&path).unwrap();
    // (check, kind) -> (tried, held, notes), in first-seen order.
    let mut rows: Vec<(String, String, u64, u64, Vec<String>)> = Vec::new();
    for line in text.lines().filter(|l| !l.trim().is_empty()) {
        let v: Value = serde_json::from_str(line).unwrap();
        let (check, kind) = (v["check"].as_str().unwrap(), v["kind"].as_str().unwrap());
        let (tried, held) = (v["tried"].as_u64().unwrap(), v["held"].as_u64().unwrap());
        let note = v["note"].as_str().unwrap_or("").to_owned();
        match rows.iter_mut().find(|r| r.0 == check && r.1 == kind) {
            Some(r) => {
                r.2 += tried;
                r.3 += held;
                if !r.4.contains(&note) {
                    r.4.push(note);
                }
            }
            None => rows.push((check.into(), kind.into(), tried, held, vec![note])),
        }
    }
    assert!(!rows.is_empty(), "no figures in {}", path.to_string_lossy());
    let total = |kind: &str| -> (u64, u64) {
        rows.iter()
            .filter(|r| r.1 == kind)
            .fold((0, 0), |(t, h), r| (t + r.2, h + r.3))
    };
    let scale = reliability::scale();
    let mut md = String::from(
        "# Reliability\n\n\
         What the daemon was tried with and what held: hostile and malformed requests against \
         `serve --sim`, damaged run-store files, and device faults injected by the protocol \
         emulators. Every row is a test in the suite that runs in CI at its own (smaller) size; \
         this page records one run of the same tests at a larger size.\n\n\
         Regenerate it with `scripts/reliability.sh` (about ten minutes on two cores; \
         `SCALE=N` sets the size, default 10).\n\n",
    );
    md.push_str(&format!(
        "Size: {scale} x the CI size. Written by `write_reliability_doc` in \
         `daemon/tests/hardening.rs`.\n\n"
    ));
    for (kind, what) in [
        ("request", "requests tried"),
        ("file", "bad inputs (damaged files) tried"),
        ("fault", "device faults injected"),
    ] {
        let (t, h) = total(kind);
        md.push_str(&format!("- {what}: {t}, held in {h}\n"));
    }
    md.push_str("\n| check | kind | tried | held | how |\n|---|---|---|---|---|\n");
    for (check, kind, tried, held, notes) in &rows {
        md.push_str(&format!(
            "| {check} | {kind} | {tried} | {held} | {} |\n",
            notes.join("; ").replace('|', "\\|")
        ));
    }
    md.push_str(
        "\n\"Held\" means the property in the check's name held for that input or fault; a \
         check that fails stops the run, so a page with tried != held is never written by a \
         passing run.\n",
    );
    let out = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/reliability.md");
    std::fs::write(&out, md).unwrap();
    eprintln!("wrote {}", out.display());
}
