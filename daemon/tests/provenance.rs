//! Provenance over every writer of result.json, a report or a run manifest (issue 18, item 7):
//! `recon`, `localize`, `acquire` (the run manifest, with the request), a run that `serve
//! --config rig.toml` starts for `POST /api/acquisitions`, `scan` (report.json) and `import ptu
//! --store` (the run manifest) each record the software and its version, the commit, a UTC
//! time, the command line (and for a run the request), each input file with its size and
//! SHA-256 (checked here against `sha256sum`'s, an implementation of its own), and settings as
//! structured values, never Rust debug text. A run on the built-in rig says so
//! (`provenance.rig.source` `built-in`, no inputs); a run on a rig file lists that file.

use std::path::Path;
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use serde_json::{json, Value};

mod common;

const BIN: &str = env!("CARGO_BIN_EXE_allphotons");

fn allphotons(args: &[&str]) -> Output {
    let o = Command::new(BIN).args(args).output().expect("binary runs");
    assert!(
        o.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

fn read_json(path: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

/// The provenance fields every writer must have; `inputs` the file names it must list.
fn check(what: &str, p: &Value, subcommand: &str, inputs: &[&str]) {
    assert_eq!(p["software"], "allphotons", "{what}: {p}");
    assert_eq!(p["version"], env!("CARGO_PKG_VERSION"), "{what}");
    let commit = p["commit"].as_str().unwrap_or_default();
    assert!(
        commit == "unknown"
            || (commit.len() == 40 && commit.bytes().all(|b| b.is_ascii_hexdigit())),
        "{what}: commit {commit:?}"
    );
    let utc = p["utc"].as_str().unwrap_or_default();
    assert!(
        utc.len() == 24 && utc.ends_with('Z') && utc.as_bytes()[10] == b'T',
        "{what}: utc {utc:?}"
    );
    let command: Vec<&str> = p["command"]
        .as_array()
        .unwrap_or_else(|| panic!("{what}: no command line"))
        .iter()
        .filter_map(Value::as_str)
        .collect();
    assert!(command.contains(&subcommand), "{what}: command {command:?}");
    let listed: Vec<&str> = p["inputs"]
        .as_array()
        .unwrap_or_else(|| panic!("{what}: no inputs"))
        .iter()
        .map(|i| {
            let sha = i["sha256"].as_str().unwrap_or_default();
            assert!(
                sha.len() == 64 && sha.bytes().all(|b| b.is_ascii_hexdigit()),
                "{what}: {i}"
            );
            let path = i["path"].as_str().unwrap();
            assert_eq!(
                i["bytes"].as_u64(),
                std::fs::metadata(path).ok().map(|m| m.len()),
                "{what}: {path}"
            );
            assert_eq!(
                sha,
                common::sha256sum(Path::new(path)),
                "{what}: {path}'s SHA-256"
            );
            path.rsplit('/').next().unwrap()
        })
        .collect();
    for name in inputs {
        assert!(listed.contains(name), "{what}: {name} not in {listed:?}");
    }
}

/// No string anywhere in `v` reads like a Rust debug rendering of a struct or option.
fn structured(what: &str, v: &Value) {
    match v {
        Value::String(s) => assert!(
            !(s.contains("Some(") || s.contains(" { ") || s.contains("::")),
            "{what}: {s:?} is debug text, not a structured value"
        ),
        Value::Array(a) => a.iter().for_each(|x| structured(what, x)),
        Value::Object(o) => o.values().for_each(|x| structured(what, x)),
        _ => {}
    }
}

#[test]
fn every_writer_records_version_commit_time_command_inputs_and_structured_settings() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    let s = |p: &Path| p.to_str().unwrap().to_owned();

    // recon
    let meas = t.join("m");
    allphotons(&[
        "synth",
        "scatter",
        "--out",
        &s(&meas),
        "--pixels",
        "8",
        "--bins",
        "40",
        "--photons",
        "1e5",
    ]);
    let recon = t.join("r");
    allphotons(&["recon", &s(&meas), "--out", &s(&recon)]);
    let r = read_json(&recon.join("result.json"));
    check(
        "recon",
        &r["provenance"],
        "recon",
        &["scene.toml", "histogram.npy"],
    );
    assert!(r["settings"].is_object(), "{}", r["settings"]);
    structured("recon settings", &r["settings"]);

    // localize
    let tags = t.join("tags");
    allphotons(&["synth", "tags", "--out", &s(&tags), "--pixels", "12"]);
    let loc = t.join("loc");
    allphotons(&["localize", &s(&tags), "--out", &s(&loc), "--max-tags", "1"]);
    let l = read_json(&loc.join("result.json"));
    check(
        "localize",
        &l["provenance"],
        "localize",
        &["scene.toml", "image.npy"],
    );
    structured("localize result", &l);

    // acquire: the run manifest, with the request that started the run.
    let store = t.join("runs");
    let o = allphotons(&[
        "acquire",
        "--sim",
        "--seconds",
        "0.3",
        "--wavelength-nm",
        "628",
        "--power",
        "50",
        "--store",
        &s(&store),
        "--no-live",
        "--json",
    ]);
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    let id = v["run_id"].as_str().unwrap();
    let m = read_json(&store.join(id).join("manifest.json"));
    check("acquire manifest", &m["provenance"], "acquire", &[]);
    let request = &m["provenance"]["request"];
    assert_eq!(request["wavelength_nm"], 628.0, "{request}");
    assert_eq!(request["power_percent"], 50.0, "{request}");
    structured("acquire parameters", &m["parameters"]);
    // The built-in rig read no file: said so, not left as an unexplained empty list.
    let p = &m["provenance"];
    assert_eq!(
        p["rig"],
        json!({"source": "built-in", "name": "built-in sim"}),
        "{p}"
    );
    assert_eq!(p["scene"]["source"], "built-in", "{p}");
    assert_eq!(p["inputs"], json!([]), "{p}");

    // serve --config rig.toml: a run started through the API lists the rig file as loaded.
    let rig = t.join("rig.toml");
    std::fs::write(
        &rig,
        format!(
            "[devices.spad]\ndriver = \"sim\"\n[devices.laser]\ndriver = \"sim\"\n\
             [storage]\nfolder = {:?}\n[api]\nlisten = \"127.0.0.1:0\"\n",
            s(&t.join("served"))
        ),
    )
    .unwrap();
    let m = served_run(&rig, &t.join("serve.log"));
    check("served manifest", &m["provenance"], "serve", &["rig.toml"]);
    let p = &m["provenance"];
    assert_eq!(p["rig"]["source"], "file", "{p}");
    assert_eq!(p["rig"]["path"], s(&rig), "{p}");
    assert_eq!(p["rig"]["sha256"], common::sha256sum(&rig).as_str(), "{p}");
    assert_eq!(p["request"]["wavelength_nm"], 628.0, "{p}");
    assert_eq!(p["inputs"].as_array().map(Vec::len), Some(1), "{p}");

    // scan: report.json, with scan.json (the plan) as its input.
    let scan = t.join("scan");
    allphotons(&[
        "scan",
        "--sim",
        "--x-mm",
        "10,40,2",
        "--z-mm",
        "10,40,2",
        "--dwell-s",
        "0.05",
        "--settle-s",
        "0.02",
        "--out",
        &s(&scan),
    ]);
    let rep = read_json(&scan.join("report.json"));
    check("scan report", &rep["provenance"], "scan", &["scan.json"]);
    assert!(
        rep["points"].as_array().is_some_and(|p| !p.is_empty()),
        "{rep}"
    );

    // import ptu --store: the run manifest names the PTU file and the scene.
    let scene = t.join("scene.toml");
    std::fs::write(
        &scene,
        "[sensor]\npixel_pitch_mm = 1.5\n[medium]\nn = 1.4\nd1_mm = 8.0\nd2_mm = 8.0\n",
    )
    .unwrap();
    let ptu = t.join("t2.ptu");
    std::fs::write(&ptu, picoharp_t2()).unwrap();
    let o = allphotons(&[
        "import",
        "ptu",
        &s(&ptu),
        "--scene",
        &s(&scene),
        "--store",
        &s(&store),
        "--bins",
        "16",
        "--json",
    ]);
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    let m = read_json(
        &store
            .join(v["run_id"].as_str().unwrap())
            .join("manifest.json"),
    );
    check(
        "import manifest",
        &m["provenance"],
        "import",
        &["t2.ptu", "scene.toml"],
    );
    structured("import parameters", &m["parameters"]);
}

/// Starts `serve --config rig`, runs a 0.3 s acquisition through `POST /api/acquisitions`
/// until it finishes, stops the daemon and returns the run's manifest.
fn served_run(rig: &Path, log: &Path) -> Value {
    let mut cmd = Command::new(BIN);
    cmd.args(["serve", "--config"]).arg(rig);
    let (mut child, base) = common::spawn_listening(cmd, log);
    let agent = common::agent();
    let body = json!({"duration_s": 0.3, "wavelength_nm": 628.0, "power_percent": 40.0});
    let (code, started) = common::call(
        agent
            .post(&format!("{base}/api/acquisitions"))
            .header("Content-Type", "application/json")
            .send(body.to_string()),
    );
    let folder = started["folder"].as_str().map(str::to_owned);
    let t = Instant::now();
    let done = code == 201
        && loop {
            let (_, st) = common::call(agent.get(&format!("{base}/api/status")).call());
            if st["acquisition"]["run_id"] == started["run_id"]
                && st["acquisition"]["state"] == "finished"
            {
                break true;
            }
            if t.elapsed() > Duration::from_secs(30) {
                break false;
            }
            std::thread::sleep(Duration::from_millis(50));
        };
    let _ = child.kill();
    let _ = child.wait();
    assert!(
        done,
        "{code} {started}; log: {}",
        std::fs::read_to_string(log).unwrap_or_default()
    );
    read_json(&Path::new(&folder.unwrap()).join("manifest.json"))
}

/// A PicoHarp T2 file (PicoQuant's tagged header, records as little-endian u32): syncs on
/// channel 0, one photon on channel 1 after each.
fn picoharp_t2() -> Vec<u8> {
    let records: Vec<u32> = (0..20u32)
        .flat_map(|k| [10_000 * k, (1 << 28) | (10_000 * k + 3 + k % 5)])
        .collect();
    common::ptu_file(0x0001_0203, 40, 4e-12, 4e-12, &records)
}
