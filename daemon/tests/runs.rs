//! `allphotons runs` through the binary, including a writer killed with SIGKILL mid-run.

use std::io::{BufRead, BufReader};
use std::process::{Command, Output, Stdio};

fn allphotons(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_allphotons"))
        .args(args)
        .output()
        .expect("binary runs")
}

fn json(o: &Output) -> serde_json::Value {
    assert!(
        o.status.success(),
        "failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&o.stdout).expect("stdout is JSON")
}

/// Photons of the first `n` records of `runs fault-append`: record i holds 1 + i % 7.
fn fault_photons(n: u64) -> u64 {
    (0..n).map(|i| 1 + i % 7).sum()
}

#[test]
fn a_sigkilled_writer_keeps_every_record_it_reported_durable() {
    let tmp = tempfile::tempdir().unwrap();
    let store = tmp.path().join("runs");
    let store_arg = store.to_str().unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_allphotons"))
        .args([
            "runs",
            "--store",
            store_arg,
            "fault-append",
            "--flush-ms",
            "5",
        ])
        .stdout(Stdio::piped())
        .spawn()
        .expect("the writer starts");
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let first = lines.next().unwrap().unwrap();
    let id = first
        .strip_prefix("run ")
        .expect("first line names the run")
        .to_owned();
    let mut durable = 0u64;
    for line in lines.by_ref() {
        let line = line.unwrap();
        durable = line.strip_prefix("durable ").unwrap().parse().unwrap();
        if durable >= 40 {
            break;
        }
    }
    // SIGKILL on Unix: no destructor, no final flush.
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(durable >= 40);

    let shown = json(&allphotons(&[
        "runs", "--store", store_arg, "show", &id, "--json",
    ]));
    assert_eq!(shown["state"], "running");

    let rec = json(&allphotons(&[
        "runs", "--store", store_arg, "recover", &id, "--json",
    ]));
    assert_eq!(rec["state"], "interrupted");
    let records = rec["counters"]["records"].as_u64().unwrap();
    assert!(
        records >= durable,
        "{records} recovered, {durable} reported durable"
    );
    assert_eq!(rec["scan"]["records"].as_u64().unwrap(), records);
    assert_eq!(rec["counters"]["frames"].as_u64().unwrap(), records);
    assert_eq!(
        rec["counters"]["photons"].as_u64().unwrap(),
        fault_photons(records)
    );
    // Whatever was cut off is a torn tail, never a checksum failure.
    assert_ne!(rec["scan"]["torn_tail"], serde_json::json!(false));

    let out = tmp.path().join("m");
    let exported = json(&allphotons(&[
        "runs",
        "--store",
        store_arg,
        "export",
        &id,
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]));
    assert_eq!(exported["shape"], serde_json::json!([2, 3, 4]));
    assert_eq!(
        exported["photons"].as_u64().unwrap(),
        fault_photons(records)
    );
    assert!(out.join("histogram.npy").is_file() && out.join("scene.toml").is_file());

    let listed = json(&allphotons(&[
        "runs", "--store", store_arg, "list", "--json",
    ]));
    assert_eq!(listed["runs"][0]["run_id"], id.as_str());
    assert_eq!(listed["runs"][0]["state"], "interrupted");

    let again = allphotons(&["runs", "--store", store_arg, "recover", &id]);
    assert!(!again.status.success());
    assert_eq!(
        String::from_utf8_lossy(&again.stderr).trim_end(),
        format!("error: run {id} is interrupted, not running; there is nothing to recover")
    );
}

#[test]
fn a_writer_that_finishes_leaves_a_finished_run() {
    let tmp = tempfile::tempdir().unwrap();
    let store = tmp.path().to_str().unwrap();
    let o = allphotons(&["runs", "--store", store, "fault-append", "--records", "25"]);
    assert!(o.status.success());
    let id = String::from_utf8_lossy(&o.stdout)
        .lines()
        .next()
        .unwrap()
        .strip_prefix("run ")
        .unwrap()
        .to_owned();
    let shown = json(&allphotons(&[
        "runs", "--store", store, "show", &id, "--json",
    ]));
    assert_eq!(shown["state"], "finished");
    assert_eq!(shown["counters"]["records"], 26);
    assert_eq!(shown["counters"]["photons"], fault_photons(25));
}

#[test]
fn unknown_runs_are_named() {
    let tmp = tempfile::tempdir().unwrap();
    let store = tmp.path().to_str().unwrap();
    let o = allphotons(&["runs", "--store", store, "show", "missing"]);
    assert!(!o.status.success());
    assert_eq!(
        String::from_utf8_lossy(&o.stderr).trim_end(),
        format!(
            "error: no run missing in {store}; `allphotons runs list --store DIR` shows the runs"
        )
    );
}
