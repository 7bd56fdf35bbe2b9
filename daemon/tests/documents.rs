//! Bluesky event-model documents of acquisitions through `serve --sim`: the run folder's
//! `documents.jsonl` and the live `GET /api/documents` stream (behind the token like every
//! route) carry the same documents, in an order and with links a Bluesky consumer relies on;
//! an aborted run's stop says `abort`. Where a Python with `event_model` is at hand (`.venv`
//! at the workspace root, which `scripts/apt-clients.sh --venv` makes with event-model in it, or
//! `ALLPHOTONS_EVENT_MODEL_PYTHON`), `scripts/check_documents.py` validates the files against
//! event-model's JSON schemas; without one the test prints a loud SKIPPED banner for that part
//! (`ALLPHOTONS_REQUIRE_EVENT_MODEL=1` turns the skip into a failure).

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use serde_json::{json, Value};

mod common;
use common::{agent, call};

const BIN: &str = env!("CARGO_BIN_EXE_allphotons");
const TOKEN: &str = "documents-token-0123456789abcdef";

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("the workspace root")
        .to_path_buf()
}

struct Daemon {
    child: Child,
    base: String,
    _tmp: tempfile::TempDir,
}

impl Drop for Daemon {
    fn drop(&mut self) {
        let _ = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status();
        let t = Instant::now();
        while self.child.try_wait().ok().flatten().is_none() {
            if t.elapsed() > Duration::from_secs(20) {
                let _ = self.child.kill();
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Daemon {
    fn post(&self, path: &str, body: &str) -> (u16, Value) {
        call(
            agent()
                .post(format!("{}{path}", self.base))
                .header("Content-Type", "application/json")
                .header("Authorization", format!("Bearer {TOKEN}"))
                .send(body),
        )
    }

    fn status(&self) -> Value {
        let (code, v) = call(
            agent()
                .get(format!("{}/api/status", self.base))
                .header("Authorization", format!("Bearer {TOKEN}"))
                .call(),
        );
        assert_eq!(code, 200, "{v}");
        v
    }

    fn wait_idle(&self) {
        let t = Instant::now();
        while self.status()["acquiring"] == true {
            assert!(t.elapsed() < Duration::from_secs(30), "still acquiring");
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

/// Reads `/api/documents` until `stops` stop documents arrived.
fn read_documents(
    base: &str,
    stops: usize,
    subscribed: std::sync::mpsc::Sender<()>,
) -> Vec<(String, Value)> {
    let r = agent()
        .get(format!("{base}/api/documents"))
        .header("Authorization", format!("Bearer {TOKEN}"))
        .call()
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    assert_eq!(r.headers()["content-type"], "text/event-stream");
    subscribed.send(()).unwrap();
    let mut docs = Vec::new();
    let mut name = String::new();
    for line in BufReader::new(r.into_body().into_reader()).lines() {
        let line = line.unwrap();
        if let Some(n) = line.strip_prefix("event: ") {
            name = n.to_owned();
        } else if let Some(data) = line.strip_prefix("data: ") {
            docs.push((name.clone(), serde_json::from_str(data).unwrap()));
            if docs.iter().filter(|(n, _)| n == "stop").count() == stops {
                break;
            }
        }
    }
    docs
}

fn read_file(dir: &Path) -> Vec<(String, Value)> {
    std::fs::read_to_string(dir.join("documents.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<(String, Value)>(l).expect("a [name, doc] line"))
        .collect()
}

/// Every datum's rows of the HDF5 file its resource names, against the run's log: row by row
/// exactly the counts of the log's histogram record that increment is, and the event's
/// `photons` and `first_frame`. Returns the increments checked.
fn check_datums_against_the_log(dir: &Path, docs: &[(String, Value)]) -> usize {
    use allphotons_runstore::record::{Counts, Record};
    let mut records = Vec::new();
    let log = std::fs::File::open(dir.join("records.log")).unwrap();
    allphotons_runstore::record::scan(BufReader::new(log), |r| {
        if let Record::Histogram(h) = r {
            records.push(h);
        }
    })
    .unwrap();
    let mut files = std::collections::BTreeMap::new();
    let mut checked = 0;
    for (i, (name, datum)) in docs.iter().enumerate() {
        if name != "stream_datum" {
            continue;
        }
        let resource = docs
            .iter()
            .find(|(n, d)| n == "stream_resource" && d["uid"] == datum["stream_resource"])
            .map(|(_, d)| d)
            .expect("the datum's resource");
        let uri = resource["uri"].as_str().unwrap().to_owned();
        let (dims, counts) = files.entry(uri.clone()).or_insert_with(|| {
            let h = hdf5_rust::Hdf5File::open(dir.join(&uri)).unwrap();
            let dataset = resource["parameters"]["dataset"].as_str().unwrap();
            h.read_u32(dataset.trim_start_matches('/')).unwrap()
        });
        assert_eq!(dims[1..], [32, 32, 64], "{uri}");
        let cells = 32 * 32 * 64;
        let event = &docs[i + 1].1;
        let (start, stop) = (
            datum["indices"]["start"].as_u64().unwrap() as usize,
            datum["indices"]["stop"].as_u64().unwrap() as usize,
        );
        assert_eq!(stop, start + 1);
        assert!(
            stop <= dims[0],
            "{uri}: rows {start}..{stop} of {}",
            dims[0]
        );
        let row = &counts[start * cells..stop * cells];
        // The increment the event is: the log's histogram record number first_increment + row.
        let n = resource["parameters"]["first_increment"].as_u64().unwrap() as usize + start;
        let record = &records[n];
        let mut expected = vec![0u32; cells];
        match &record.counts {
            Counts::Dense(v) => expected.copy_from_slice(v),
            Counts::Sparse(v) => v.iter().for_each(|&(i, c)| expected[i as usize] += c),
        }
        assert!(
            row == &expected[..],
            "{uri} row {start} differs from histogram record {n}"
        );
        let sum: u64 = row.iter().map(|&c| u64::from(c)).sum();
        assert_eq!(event["data"]["photons"], sum, "datum {i}");
        assert_eq!(event["data"]["first_frame"], record.first_frame);
        checked += 1;
    }
    assert_eq!(checked, records.len(), "one datum per increment in the log");
    checked
}

/// The structure one run's documents must have; returns the stop document.
fn check_structure(docs: &[(String, Value)], run_id: &str) -> Value {
    let names: Vec<&str> = docs.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names[0], "start", "{names:?}");
    assert_eq!(*names.last().unwrap(), "stop", "{names:?}");
    assert_eq!(
        names
            .iter()
            .filter(|n| **n == "start" || **n == "stop")
            .count(),
        2
    );
    let start = &docs[0].1;
    let start_uid = start["uid"].as_str().unwrap();
    assert_eq!(start_uid.len(), 36, "a UUID: {start_uid}");
    assert_eq!(start["run_id"], run_id);
    assert_eq!(start["rig"], "built-in sim");
    assert_eq!(start["command"], "acquire");
    assert!(start["scene"].as_str().unwrap().contains("[medium]"));
    assert_eq!(start["parameters"]["wavelength_nm"], 628.0);
    // The descriptors right after the start: primary (increments) and live (estimates).
    assert_eq!(&names[1..3], ["descriptor", "descriptor"], "{names:?}");
    let mut streams = std::collections::BTreeMap::new();
    for (_, d) in docs.iter().filter(|(n, _)| n == "descriptor") {
        assert_eq!(d["run_start"], start_uid);
        streams.insert(
            d["uid"].as_str().unwrap().to_owned(),
            d["name"].as_str().unwrap().to_owned(),
        );
    }
    let primary = &docs[1].1;
    assert_eq!(primary["name"], "primary");
    assert_eq!(primary["data_keys"]["histogram"]["external"], "STREAM:");
    assert_eq!(
        primary["data_keys"]["histogram"]["shape"],
        json!([32, 32, 64])
    );
    assert_eq!(docs[2].1["name"], "live");
    // One resource per increments file (a short run has one): the run folder's HDF5 file.
    assert_eq!(names[3], "stream_resource");
    let resources: Vec<&Value> = docs
        .iter()
        .filter(|(n, _)| n == "stream_resource")
        .map(|(_, d)| d)
        .collect();
    assert_eq!(resources.len(), 1, "a short run's increments fit one file");
    let resource = resources[0];
    assert_eq!(resource["uri"], "increments-0000.h5");
    assert_eq!(resource["mimetype"], "application/x-hdf5");
    assert_eq!(resource["data_key"], "histogram");
    assert_eq!(resource["parameters"]["dataset"], "/increments/counts");
    assert_eq!(resource["parameters"]["first_increment"], 0);
    assert_eq!(resource["run_start"], start_uid);
    let mut counts: std::collections::BTreeMap<String, u64> = Default::default();
    let mut datums = 0;
    for (i, (name, d)) in docs.iter().enumerate() {
        match name.as_str() {
            "event" => {
                let stream = &streams[d["descriptor"].as_str().unwrap()];
                let n = counts.entry(stream.clone()).or_default();
                *n += 1;
                assert_eq!(d["seq_num"], *n, "{stream} event {i}");
                assert!(d["time"].as_f64().unwrap() >= start["time"].as_f64().unwrap());
                for k in d["data"].as_object().unwrap().keys() {
                    assert!(d["timestamps"].get(k).is_some(), "{k} has a timestamp");
                }
                if stream == "primary" {
                    // Its datum comes right before it, naming it and the n-th histogram record.
                    let (prev, datum) = &docs[i - 1];
                    assert_eq!(prev, "stream_datum");
                    assert_eq!(datum["stream_resource"], resource["uid"]);
                    assert_eq!(datum["descriptor"], d["descriptor"]);
                    assert_eq!(datum["seq_nums"], json!({"start": *n, "stop": *n + 1}));
                    assert_eq!(datum["indices"], json!({"start": *n - 1, "stop": *n}));
                    assert!(d["data"]["photons"].as_u64().is_some());
                    assert!(d["data"].get("histogram").is_none(), "external, not inline");
                } else {
                    assert!(d["data"]["mu_s_prime_per_mm"].as_f64().unwrap() > 0.0);
                }
            }
            "stream_datum" => datums += 1,
            _ => {}
        }
    }
    assert!(counts["primary"] >= 1, "{counts:?}");
    assert_eq!(datums, counts["primary"]);
    let stop = docs.last().unwrap().1.clone();
    assert_eq!(stop["run_start"], start_uid);
    assert_eq!(stop["num_events"], json!(counts));
    stop
}

fn event_model_python() -> Result<PathBuf, String> {
    let py = std::env::var_os("ALLPHOTONS_EVENT_MODEL_PYTHON")
        .map_or_else(|| root().join(".venv/bin/python"), PathBuf::from);
    if !py.exists() {
        return Err(format!("no Python environment at {}", py.display()));
    }
    let out = Command::new(&py)
        .args(["-c", "import event_model, h5py"])
        .output()
        .map_err(|e| format!("cannot run {}: {e}", py.display()))?;
    if !out.status.success() {
        return Err(format!(
            "{} cannot import event_model and h5py",
            py.display()
        ));
    }
    Ok(py)
}

fn validate_with_event_model(files: &[PathBuf]) {
    let py = match event_model_python() {
        Ok(py) => py,
        Err(why) => {
            if std::env::var_os("ALLPHOTONS_REQUIRE_EVENT_MODEL").is_some_and(|v| v == "1") {
                panic!("ALLPHOTONS_REQUIRE_EVENT_MODEL=1 but the schema check cannot run: {why}");
            }
            let bar = "=".repeat(78);
            let _ = writeln!(
                std::io::stderr(),
                "\n{bar}\nSKIPPED: the event-model schema check of documents.jsonl did not run: \
                 {why}.\nMake the environment with scripts/apt-clients.sh --venv (event-model from \
                 PyPI into .venv) or set ALLPHOTONS_EVENT_MODEL_PYTHON.\n{bar}\n"
            );
            return;
        }
    };
    let out = Command::new(py)
        .arg(root().join("scripts/check_documents.py"))
        .args(files)
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        out.status.success(),
        "event-model schema check failed:\n{text}"
    );
    assert_eq!(text.matches("ok ").count(), files.len(), "{text}");
    // The HDF5 resources were opened and every datum read (a run has at least one increment).
    assert_eq!(text.matches("datums read").count(), files.len(), "{text}");
    assert!(!text.contains(" 0 datums read"), "{text}");
}

#[test]
fn acquisitions_write_event_model_documents_and_stream_them_live() {
    let tmp = tempfile::tempdir().unwrap();
    let store = tmp.path().join("runs");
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
    .arg(&store)
    .args(["--log-format", "json"]);
    let (child, base) = common::spawn_listening(cmd, &tmp.path().join("serve.log"));
    let d = Daemon {
        child,
        base,
        _tmp: tmp,
    };
    // The token applies to the document stream as to every route.
    let (code, _) = call(agent().get(format!("{}/api/documents", d.base)).call());
    assert_eq!(code, 401);

    let (tx, subscribed) = std::sync::mpsc::channel();
    let base = d.base.clone();
    let reader = std::thread::spawn(move || read_documents(&base, 2, tx));
    subscribed.recv_timeout(Duration::from_secs(30)).unwrap();

    let body = |s: f64| {
        json!({"duration_s": s, "wavelength_nm": 628.0, "power_percent": 40.0}).to_string()
    };
    let (code, started) = d.post("/api/acquisitions", &body(0.3));
    assert_eq!(code, 201, "{started}");
    let finished_id = started["run_id"].as_str().unwrap().to_owned();
    d.wait_idle();
    let (code, started) = d.post("/api/acquisitions", &body(20.0));
    assert_eq!(code, 201, "{started}");
    let aborted_id = started["run_id"].as_str().unwrap().to_owned();
    std::thread::sleep(Duration::from_millis(300));
    let (code, v) = d.post("/api/acquisitions/current/abort", "{}");
    assert_eq!(code, 200, "{v}");
    assert_eq!(v["state"], "aborted");

    let streamed = reader.join().unwrap();
    let split = streamed.iter().position(|(n, _)| n == "stop").unwrap() + 1;
    let files = [store.join(&finished_id), store.join(&aborted_id)];
    for (dir, live, id) in [
        (&files[0], &streamed[..split], &finished_id),
        (&files[1], &streamed[split..], &aborted_id),
    ] {
        let on_disk = read_file(dir);
        // The live stream carries exactly the documents of the file, in its order.
        assert_eq!(live, &on_disk[..], "{id}");
        let stop = check_structure(&on_disk, id);
        assert!(check_datums_against_the_log(dir, &on_disk) >= 1);
        if id == &finished_id {
            assert_eq!(stop["exit_status"], "success", "{stop}");
        } else {
            assert_eq!(stop["exit_status"], "abort", "{stop}");
            assert_eq!(stop["reason"], "aborted on request");
        }
    }
    validate_with_event_model(&files.map(|f| f.join("documents.jsonl")));
}

/// A scan's documents: one run (start, the `primary` descriptor, per recorded point its
/// resource, datum and event, a `success` stop), each point's image external in its HDF5 file
/// `points/PPPP-RR.h5`, and every datum resolving (with the pure-Rust `hdf5-rust` reader) to
/// the image of the point its event is, bit for bit the point's `.npy`. Then event-model's
/// validators and `check_documents.py`'s h5py read of the same datums.
#[test]
fn scans_write_event_model_documents_whose_datums_are_the_point_images_in_hdf5() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("scan");
    let out = Command::new(BIN)
        .args(["scan", "--sim", "--x-mm", "10,40,3", "--z-mm", "10,20,2"])
        .args(["--dwell-s", "0.05", "--settle-s", "0.02", "--json", "--out"])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "scan failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let docs = read_file(&dir);
    let names: Vec<&str> = docs.iter().map(|(n, _)| n.as_str()).collect();
    let mut expected = vec!["start", "descriptor"];
    for _ in 0..6 {
        expected.extend(["stream_resource", "stream_datum", "event"]);
    }
    expected.push("stop");
    assert_eq!(names, expected);
    let start_uid = &docs[0].1["uid"];
    assert_eq!(docs[0].1["plan_name"], "scan");
    let descriptor = &docs[1].1;
    let key = &descriptor["data_keys"]["image"];
    assert_eq!(key["external"], "STREAM:");
    let shape: Vec<usize> = key["shape"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as usize)
        .collect();
    assert_eq!(shape.len(), 2, "{key}");
    let cells = shape[0] * shape[1];
    let mut seen = std::collections::BTreeSet::new();
    for (i, seq) in (2..docs.len() - 1).step_by(3).zip(1u64..) {
        let (resource, datum, event) = (&docs[i].1, &docs[i + 1].1, &docs[i + 2].1);
        assert_eq!(resource["run_start"], *start_uid);
        assert_eq!(resource["mimetype"], "application/x-hdf5");
        assert_eq!(resource["data_key"], "image");
        assert_eq!(resource["parameters"]["dataset"], "/point/image");
        let (point, repeat) = (
            event["data"]["point"].as_u64().unwrap() as usize,
            event["data"]["repeat"].as_u64().unwrap() as usize,
        );
        assert!(seen.insert((point, repeat)), "point {point} twice");
        let name = format!("{point:04}-{repeat:02}");
        assert_eq!(resource["uri"], format!("points/{name}.h5"));
        assert_eq!(resource["parameters"]["npy"], format!("points/{name}.npy"));
        // The keys the `.npy` resource had, kept.
        assert_eq!(resource["parameters"]["shape"], json!(shape));
        assert_eq!(resource["parameters"]["dtype"], "<f8");
        assert_eq!(resource["parameters"]["frames"], 1);
        assert_eq!(datum["stream_resource"], resource["uid"]);
        assert_eq!(datum["descriptor"], descriptor["uid"]);
        assert_eq!(datum["seq_nums"], json!({"start": seq, "stop": seq + 1}));
        assert_eq!(datum["indices"], json!({"start": 0, "stop": 1}));
        assert_eq!(event["seq_num"], seq);
        assert!(event["data"].get("image").is_none(), "external, not inline");
        // The datum's row of the HDF5 file is the point's .npy image, every bit.
        let h = hdf5_rust::Hdf5File::open(dir.join(resource["uri"].as_str().unwrap())).unwrap();
        let dataset = resource["parameters"]["dataset"].as_str().unwrap();
        let (dims, bits) = h.read_f64(dataset.trim_start_matches('/')).unwrap();
        assert_eq!(dims, [1, shape[0], shape[1]], "{name}");
        let npy = allphotons_files::npy::read_array2(
            &dir.join("points").join(format!("{name}.npy")),
            "point image",
        )
        .unwrap();
        assert_eq!(npy.dim(), (shape[0], shape[1]));
        let row = &bits[..cells];
        let want: Vec<u64> = npy.iter().map(|v| v.to_bits()).collect();
        assert!(row == &want[..], "{name}.h5 differs from {name}.npy");
        let photons: f64 = row.iter().map(|&b| f64::from_bits(b)).sum();
        assert!(photons > 0.0, "{name}: an empty image");
        assert_eq!(
            event["data"]["photons"].as_f64().unwrap(),
            photons,
            "{name}"
        );
    }
    assert_eq!(seen.len(), 6);
    let stop = &docs.last().unwrap().1;
    assert_eq!(stop["exit_status"], "success", "{stop}");
    assert_eq!(stop["num_events"], json!({"primary": 6}));
    validate_with_event_model(&[dir.join("documents.jsonl")]);
}
