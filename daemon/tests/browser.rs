//! The live page in a real browser: headless Chromium driven over WebDriver (plain HTTP calls
//! to `chromedriver`, no client crate) against `allphotons serve --sim --token T` on loopback.
//!
//! It asserts that the page loads with no console errors, that live updates arrive during an
//! acquisition started from the page's form, and that the page's abort button stops it and the
//! emission indicator turns off; screenshots go to `target/ci-artifacts/`. The daemon runs with
//! a token and the browser opens `/?token=T`, so the browser's way of carrying it (the cookie
//! that address sets, sent with the page's requests and its `EventSource`) is exercised too.
//!
//! Without `chromedriver` and a Chromium on the machine the test prints a loud SKIPPED message
//! and passes, so `cargo test` needs only Rust and a C compiler; `.ci/run` installs both
//! (Debian packages `chromium` and `chromium-driver`) and then sets `ALLPHOTONS_REQUIRE_BROWSER`,
//! which turns a skip into a failure. `CHROMEDRIVER` and `CHROME_BIN` name them explicitly.

use std::io::Write;
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::{json, Value};

mod common;
use common::agent;

const BIN: &str = env!("CARGO_BIN_EXE_allphotons");
const TOKEN: &str = "browser-token-0123456789abcdef";

/// A child process killed on drop.
struct Proc(Child);

impl Drop for Proc {
    fn drop(&mut self) {
        if self.0.try_wait().ok().flatten().is_none() {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

fn find_program(env: &str, names: &[&str], extra: &[&str]) -> Option<PathBuf> {
    if let Some(p) = std::env::var_os(env) {
        let p = PathBuf::from(p);
        return p.is_file().then_some(p);
    }
    let path = std::env::var_os("PATH").unwrap_or_default();
    std::env::split_paths(&path)
        .flat_map(|dir| names.iter().map(move |n| dir.join(n)))
        .chain(extra.iter().map(PathBuf::from))
        .find(|p| p.is_file())
}

fn skip(why: &str) {
    assert!(
        std::env::var_os("ALLPHOTONS_REQUIRE_BROWSER").is_none(),
        "ALLPHOTONS_REQUIRE_BROWSER is set (by .ci/run after installing Chromium) but {why}"
    );
    let bar = "=".repeat(78);
    // Straight to stderr, past the test harness's capture, so `cargo test` shows it.
    let _ = writeln!(
        std::io::stderr(),
        "\n{bar}\nSKIPPED: the browser test of the live page did not run: {why}.\nInstall \
         Chromium and its WebDriver (Debian: apt-get install -y chromium chromium-driver; .ci/run \
         does this) or set CHROMEDRIVER and CHROME_BIN.\n{bar}\n"
    );
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A WebDriver session over plain HTTP.
struct Browser {
    base: String,
    session: String,
}

impl Browser {
    fn call(&self, method: &str, path: &str, body: Option<Value>) -> (u16, Value) {
        let url = format!("{}{path}", self.base);
        let r = match (method, body) {
            ("GET", _) => agent().get(&url).call(),
            ("DELETE", _) => agent().delete(&url).call(),
            (_, b) => agent()
                .post(&url)
                .header("Content-Type", "application/json")
                .send(b.unwrap_or_else(|| json!({})).to_string()),
        };
        let mut r = r.expect("chromedriver answers");
        let code = r.status().as_u16();
        let text = r.body_mut().read_to_string().unwrap();
        (
            code,
            serde_json::from_str(&text).unwrap_or(Value::String(text)),
        )
    }

    fn cmd(&self, method: &str, what: &str, body: Option<Value>) -> Value {
        let (code, v) = self.call(method, &format!("/session/{}{what}", self.session), body);
        assert_eq!(code, 200, "WebDriver {method} {what}: {v}");
        v["value"].clone()
    }

    fn run_js(&self, script: &str) -> Value {
        self.cmd(
            "POST",
            "/execute/sync",
            Some(json!({"script": script, "args": []})),
        )
    }

    fn element(&self, css: &str) -> String {
        let v = self.cmd(
            "POST",
            "/element",
            Some(json!({"using": "css selector", "value": css})),
        );
        v.as_object()
            .and_then(|o| o.values().next())
            .and_then(Value::as_str)
            .unwrap_or_else(|| panic!("no element {css}: {v}"))
            .to_owned()
    }

    fn click(&self, css: &str) {
        let id = self.element(css);
        self.cmd("POST", &format!("/element/{id}/click"), None);
    }

    fn set_value(&self, css: &str, text: &str) {
        let id = self.element(css);
        self.cmd("POST", &format!("/element/{id}/clear"), None);
        self.cmd(
            "POST",
            &format!("/element/{id}/value"),
            Some(json!({ "text": text })),
        );
    }

    /// Polls `script` (returning a value) until `pred` holds.
    fn wait_js(&self, limit: Duration, script: &str, pred: impl Fn(&Value) -> bool) -> Value {
        let t = Instant::now();
        loop {
            let v = self.run_js(script);
            if pred(&v) {
                return v;
            }
            assert!(
                t.elapsed() < limit,
                "{script} never matched; last {v}; page message {:?}; page log {:?}",
                self.run_js("return document.getElementById('message').textContent"),
                self.console()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// The browser console entries since the last call (chromedriver's log endpoint).
    fn console(&self) -> Vec<Value> {
        let (code, v) = self.call(
            "POST",
            &format!("/session/{}/se/log", self.session),
            Some(json!({"type": "browser"})),
        );
        assert_eq!(code, 200, "chromedriver's log endpoint: {v}");
        v["value"].as_array().cloned().unwrap_or_default()
    }

    fn screenshot(&self, path: &Path) {
        let v = self.cmd("GET", "/screenshot", None);
        let bytes = base64_decode(v.as_str().expect("a base64 screenshot"));
        assert_eq!(&bytes[1..4], b"PNG");
        std::fs::write(path, bytes).unwrap();
    }
}

fn base64_decode(s: &str) -> Vec<u8> {
    let value = |c: u8| match c {
        b'A'..=b'Z' => Some(c - b'A'),
        b'a'..=b'z' => Some(c - b'a' + 26),
        b'0'..=b'9' => Some(c - b'0' + 52),
        b'+' => Some(62),
        b'/' => Some(63),
        _ => None,
    };
    let (mut out, mut acc, mut bits) = (Vec::new(), 0u32, 0);
    for v in s.bytes().filter_map(value) {
        acc = (acc << 6) | u32::from(v);
        bits += 6;
        if bits >= 8 {
            bits -= 8;
            out.push((acc >> bits) as u8);
        }
    }
    out
}

fn errors(entries: &[Value]) -> Vec<&Value> {
    entries
        .iter()
        .filter(|e| e["level"] == "SEVERE" || e["level"] == "ERROR")
        .collect()
}

fn artifacts() -> PathBuf {
    let target = std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../target"));
    let dir = target.join("ci-artifacts");
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn the_live_page_shows_an_acquisition_and_its_abort_button_switches_the_laser_off() {
    let Some(driver) = find_program(
        "CHROMEDRIVER",
        &["chromedriver", "chromium-driver"],
        &["/usr/lib/chromium/chromedriver"],
    ) else {
        return skip("no chromedriver found (CHROMEDRIVER, PATH)");
    };
    let Some(chrome) = find_program(
        "CHROME_BIN",
        &["chromium", "chromium-browser", "google-chrome"],
        &["/usr/lib/chromium/chromium"],
    ) else {
        return skip("no Chromium found (CHROME_BIN, PATH)");
    };

    // The daemon, with a token (the page must carry it).
    let tmp = tempfile::tempdir().unwrap();
    let log = tmp.path().join("serve.log");
    let mut cmd = Command::new(BIN);
    cmd.args([
        "serve",
        "--sim",
        "--listen",
        "127.0.0.1:0",
        "--token",
        TOKEN,
    ])
    .arg("--store")
    .arg(tmp.path().join("runs"));
    let (daemon, base) = common::spawn_listening(cmd, &log);
    let daemon = Proc(daemon);
    let api = |path: &str| -> Value {
        let mut r = agent()
            .get(&format!("{base}{path}"))
            .header("Authorization", format!("Bearer {TOKEN}"))
            .call()
            .unwrap();
        serde_json::from_str(&r.body_mut().read_to_string().unwrap()).unwrap()
    };

    // chromedriver on a free loopback port.
    let port = free_port();
    let driver_log = tmp.path().join("chromedriver.log");
    let chromedriver = Command::new(&driver)
        .arg(format!("--port={port}"))
        .arg(format!("--log-path={}", driver_log.display()))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn();
    let Ok(chromedriver) = chromedriver else {
        return skip(&format!("{} would not start", driver.display()));
    };
    let _chromedriver = Proc(chromedriver);
    let wd = format!("http://127.0.0.1:{port}");
    let t = Instant::now();
    loop {
        let ready = agent()
            .get(&format!("{wd}/status"))
            .call()
            .ok()
            .and_then(|mut r| r.body_mut().read_to_string().ok())
            .and_then(|t| serde_json::from_str::<Value>(&t).ok())
            .is_some_and(|v| v["value"]["ready"] == true);
        if ready {
            break;
        }
        assert!(
            t.elapsed() < Duration::from_secs(20),
            "chromedriver did not come up; log: {}",
            std::fs::read_to_string(&driver_log).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let mut browser = Browser {
        base: wd,
        session: String::new(),
    };
    let (code, v) = browser.call(
        "POST",
        "/session",
        Some(json!({"capabilities": {"alwaysMatch": {
            "browserName": "chrome",
            "goog:loggingPrefs": {"browser": "ALL"},
            "goog:chromeOptions": {
                "binary": chrome,
                "args": ["--headless=new", "--no-sandbox", "--disable-gpu",
                         "--disable-dev-shm-usage", "--window-size=1400,1250"]
            }
        }}})),
    );
    assert_eq!(code, 200, "new session: {v}");
    browser.session = v["value"]["sessionId"].as_str().unwrap().to_owned();
    let out = artifacts();

    // The page loads, connects and shows the laser off, with no console errors.
    browser.cmd(
        "POST",
        "/url",
        Some(json!({ "url": format!("{base}/?token={TOKEN}") })),
    );
    assert_eq!(browser.cmd("GET", "/title", None), "allphotons live");
    browser.wait_js(
        Duration::from_secs(20),
        "return document.getElementById('link').textContent",
        |v| v == "live",
    );
    browser.wait_js(
        Duration::from_secs(10),
        "return document.getElementById('emission').dataset.emitting",
        |v| v == "false",
    );
    assert_eq!(
        browser.run_js("return document.getElementById('interlock').textContent"),
        "ok"
    );
    let console = browser.console();
    assert!(
        errors(&console).is_empty(),
        "console errors on load: {console:?}"
    );

    // Start from the form; live updates arrive and the photon counter grows.
    browser.set_value("#duration", "30");
    browser.set_value("#power", "40");
    browser.click("#start");
    browser.wait_js(
        Duration::from_secs(20),
        "return document.getElementById('emission').dataset.emitting",
        |v| v == "true",
    );
    assert_eq!(api("/api/status")["laser_emitting"], true);
    let updates = "return Number(document.getElementById('updates').dataset.count)";
    let first = browser.wait_js(Duration::from_secs(60), updates, |v| v.as_u64() >= Some(2));
    let photons = "return Number(document.getElementById('photons').dataset.photons)";
    let p1 = browser.run_js(photons).as_u64().unwrap();
    browser.wait_js(Duration::from_secs(60), updates, |v| {
        v.as_u64() >= first.as_u64().map(|f| f + 2)
    });
    let p2 = browser.wait_js(Duration::from_secs(30), photons, |v| v.as_u64() > Some(p1));
    assert!(p2.as_u64().unwrap() > p1);
    // The canvases were drawn from the snapshot (not left as placeholders): the curve has
    // data and model, the frames have as many columns as the camera.
    let drawn = browser.run_js(
        "const s = view.snapshot; return [s.curve.length, s.model_curve.length, \
         s.time_averaged[0].length, s.target[0].length, s.history.photons.length]",
    );
    let drawn: Vec<u64> = drawn
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    assert!(drawn[0] > 10 && drawn[0] == drawn[1], "{drawn:?}");
    assert_eq!((drawn[2], drawn[3]), (32, 32));
    assert!(drawn[4] >= 2, "{drawn:?}");
    let emission_text =
        browser.run_js("return document.getElementById('emission-text').textContent");
    assert_eq!(emission_text, "LASER EMITTING");
    browser.screenshot(&out.join("live-acquiring.png"));

    // Abort from the page: the run ends aborted and the indicator turns off.
    browser.click("#abort");
    browser.wait_js(
        Duration::from_secs(20),
        "return document.getElementById('state').dataset.state",
        |v| v == "aborted",
    );
    browser.wait_js(
        Duration::from_secs(10),
        "return document.getElementById('emission').dataset.emitting",
        |v| v == "false",
    );
    assert_eq!(
        browser.run_js("return document.getElementById('emission-text').textContent"),
        "LASER OFF"
    );
    let s = api("/api/status");
    assert_eq!(s["laser_emitting"], false, "{s}");
    assert_eq!(s["acquisition"]["state"], "aborted");
    assert_eq!(s["acquisition"]["laser_emitting_after"], false);
    // The run list shows the run with its links.
    let run_id = s["acquisition"]["run_id"].as_str().unwrap().to_owned();
    browser.wait_js(
        Duration::from_secs(10),
        "return document.querySelector('#runs tbody').textContent",
        |v| v.as_str().is_some_and(|t| t.contains(run_id.as_str())),
    );
    browser.screenshot(&out.join("live-aborted.png"));
    let console = browser.console();
    assert!(
        errors(&console).is_empty(),
        "console errors during the run: {console:?}"
    );
    // A real scan through the service (3 x 3 points on the simulated tag rig): the panel
    // fills in from the `scan` events while it runs.
    let mut r = agent()
        .post(&format!("{base}/api/scans"))
        .header("Authorization", format!("Bearer {TOKEN}"))
        .send_json(json!({"x_mm": [10.0, 40.0, 4], "z_mm": [10.0, 30.0, 4], "dwell_s": 0.4, "settle_s": 0.02}))
        .unwrap();
    let body = r.body_mut().read_to_string().unwrap();
    assert_eq!(r.status().as_u16(), 201, "{body}");
    browser.wait_js(
        Duration::from_secs(60),
        "return document.getElementById('scan-text').textContent",
        |v| {
            v.as_str()
                .and_then(|t| t.split_whitespace().nth(1))
                .and_then(|d| d.parse::<u32>().ok())
                .is_some_and(|d| d >= 3)
        },
    );
    browser.screenshot(&out.join("live-scan-panel.png"));
    let console = browser.console();
    assert!(
        errors(&console).is_empty(),
        "console errors drawing the scan: {console:?}"
    );
    // While the scan runs the laser emits with no acquisition: the page's stop button is
    // live (it was disabled here once) and cancels the scan.
    assert_eq!(
        browser.run_js("return document.getElementById('abort').disabled"),
        false
    );
    browser.click("#abort");
    let t0 = Instant::now();
    loop {
        let last = api("/api/scans")["scans"]
            .as_array()
            .and_then(|v| v.last().cloned())
            .unwrap();
        if last["state"] != "running" {
            // A stopped scan's folder reads `incomplete` (resumable), short of its total.
            assert_eq!(last["state"], "incomplete", "{last}");
            assert!(last["done"].as_u64() < last["total"].as_u64(), "{last}");
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(30), "scan did not stop");
        std::thread::sleep(Duration::from_millis(100));
    }
    browser.wait_js(
        Duration::from_secs(10),
        "return document.getElementById('emission').dataset.emitting",
        |v| v == "false",
    );
    assert_eq!(api("/api/status")["laser_emitting"], false);

    // A page on another origin (another loopback port: the same site, so the browser sends
    // the token cookie with its requests) tries to start the laser every way a page can
    // without the daemon's consent: a no-cors fetch, a beacon and a form post (text/plain
    // bodies, no preflight), and a CORS JSON fetch (preflighted). None may start a run.
    let runs_before = api("/api/runs")["runs"].as_array().unwrap().len();
    let attacker = serve_page(&attacker_page(&base));
    browser.cmd("POST", "/url", Some(json!({ "url": attacker })));
    let outcome = browser.wait_js(
        Duration::from_secs(20),
        "return document.title === 'done' ? window.results : null",
        |v| !v.is_null(),
    );
    std::thread::sleep(Duration::from_millis(500));
    let s = api("/api/status");
    assert_eq!(s["laser_emitting"], false, "{s} after {outcome}");
    assert_eq!(s["acquisition"]["run_id"].as_str(), Some(run_id.as_str()));
    assert_eq!(
        api("/api/runs")["runs"].as_array().unwrap().len(),
        runs_before,
        "a cross-origin page started a run: {outcome}"
    );
    let refused = std::fs::read_to_string(&log)
        .unwrap()
        .matches("Cross-origin or non-JSON request refused.")
        .count();
    assert!(
        refused >= 2,
        "the daemon should have refused and logged the page's simple requests ({refused} \
         logged; page saw {outcome})"
    );
    browser.screenshot(&out.join("cross-origin-page.png"));
    browser.cmd("DELETE", "", None);
    drop(daemon);
}

/// The attacker's page: every cross-origin way to POST to `base`, then `done` in the title.
fn attacker_page(base: &str) -> String {
    format!(
        r#"<!doctype html><html><head><title>loading</title></head><body>
<form id="f" method="POST" action="{base}/api/acquisitions" enctype="text/plain" target="sink">
<input name='{{"duration_s":5,"power_percent":100,"pad":"' value='"}}'></form>
<iframe name="sink"></iframe>
<script>
const url = "{base}/api/acquisitions";
const body = JSON.stringify({{duration_s: 5, power_percent: 100}});
window.results = [];
(async () => {{
  try {{
    await fetch(url, {{method: "POST", mode: "no-cors", credentials: "include",
      headers: {{"Content-Type": "text/plain"}}, body}});
    results.push("no-cors fetch sent");
  }} catch (e) {{ results.push("no-cors fetch: " + e); }}
  results.push("beacon queued: " + navigator.sendBeacon(url, body));
  try {{
    const r = await fetch(url, {{method: "POST", credentials: "include",
      headers: {{"Content-Type": "application/json"}}, body}});
    results.push("cors fetch answered " + r.status);
  }} catch (e) {{ results.push("cors fetch blocked: " + e); }}
  document.getElementById("f").submit();
  setTimeout(() => {{ document.title = "done"; }}, 1500);
}})();
</script></body></html>"#
    )
}

/// Serves `html` to every request on a fresh loopback port (a thread for the test's life);
/// returns the page's address.
fn serve_page(html: &str) -> String {
    use std::io::Read;
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    let reply = format!(
        "HTTP/1.1 200 OK\r\nContent-Type: text/html; charset=utf-8\r\nContent-Length: {}\r\n\
         Connection: close\r\n\r\n{html}",
        html.len()
    );
    std::thread::spawn(move || {
        for mut conn in listener.incoming().flatten() {
            let mut buf = [0u8; 4096];
            let mut got = Vec::new();
            while !got.windows(4).any(|w| w == b"\r\n\r\n") {
                match conn.read(&mut buf) {
                    Ok(0) | Err(_) => break,
                    Ok(n) => got.extend_from_slice(&buf[..n]),
                }
            }
            let _ = conn.write_all(reply.as_bytes());
        }
    });
    format!("http://{addr}/")
}
