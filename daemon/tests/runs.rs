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
    // Its increments (24 cells each) fill less than one file, which only recovery writes.
    assert_eq!(
        rec["increments_files"],
        serde_json::json!(["increments-0000.h5"])
    );
    assert_eq!(rec["increments_kept"], serde_json::json!([]));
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
        "error: no run missing in the run store; `allphotons runs list --store DIR` shows the runs"
    );
    // An id that is a path is refused before it meets one, by every subcommand.
    for args in [
        &["show", "../x"][..],
        &["export", "../x", "--out", "o"],
        &["recover", "../x"],
        &["report", "../x"],
    ] {
        let o = allphotons(&[&["runs", "--store", store][..], args].concat());
        assert!(!o.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            err.starts_with("error: run id \"../x\" is not a plain folder name"),
            "{args:?}: {err}"
        );
    }
}

#[test]
fn a_flipped_byte_in_a_finished_run_is_reported_by_list_and_export() {
    let tmp = tempfile::tempdir().unwrap();
    let store = tmp.path().join("runs");
    let store_arg = store.to_str().unwrap();
    let o = allphotons(&[
        "runs",
        "--store",
        store_arg,
        "fault-append",
        "--records",
        "30",
    ]);
    assert!(o.status.success());
    let id = String::from_utf8_lossy(&o.stdout)
        .lines()
        .next()
        .unwrap()
        .strip_prefix("run ")
        .unwrap()
        .to_owned();
    let log = store.join(&id).join("records.log");
    let mut bytes = std::fs::read(&log).unwrap();
    // Every fault record has the same length (header 10 + payload + CRC 4); damage record 5.
    let record_len = u32::from_le_bytes(bytes[6..10].try_into().unwrap()) as usize + 14;
    bytes[5 * record_len + 14] ^= 0x01;
    std::fs::write(&log, &bytes).unwrap();
    // Record i holds 1 + i % 7 photons (`fault_photons`); the damaged one is record 5.
    let damaged = 5;
    let recovered = fault_photons(30) - (1 + damaged % 7);

    let listed = json(&allphotons(&[
        "runs", "--store", store_arg, "list", "--json",
    ]));
    let run = &listed["runs"][0];
    assert_eq!(
        run["counters"]["photons"],
        fault_photons(30),
        "the manifest's claim"
    );
    assert_eq!(run["verified"]["counters"]["photons"], recovered);
    assert_eq!(run["verified"]["status"], "finished, log damaged");
    let text = allphotons(&["runs", "--store", store_arg, "list"]);
    let shown = String::from_utf8_lossy(&text.stdout);
    assert!(shown.contains("finished, log damaged"), "{shown}");
    assert!(shown.contains(&recovered.to_string()), "{shown}");
    assert!(String::from_utf8_lossy(&text.stderr).contains("damaged span"));

    let out = tmp.path().join("exported");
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
    assert_eq!(exported["photons"], recovered);
    assert_eq!(exported["manifest_photons"], fault_photons(30));
    assert_eq!(exported["scan"]["damaged"][0]["offset"], 5 * record_len);
    assert_eq!(
        exported["low_confidence_reasons"][0],
        format!(
            "run log damaged: {recovered} of {} photons recovered; {record_len} bytes in 1 \
             damaged span(s) of the log were skipped",
            fault_photons(30)
        )
    );
    let note: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("export.json")).unwrap()).unwrap();
    assert_eq!(
        note["low_confidence_reasons"],
        exported["low_confidence_reasons"]
    );
}
