//! Fault injection for the run store: torn tails at every offset, flipped bytes, a crash
//! between temp write and rename, a writer that falls behind, and export after recovery.

use std::fs;
use std::sync::mpsc;

use super::error::in_store;
use super::manifest::{MANIFEST_FILE, MANIFEST_TMP};
use super::record::{
    scan_bytes, Counts, FrameGap, HistogramIncrement, LocalizationResult, PhotonBatch,
    StagePosition, StateChange, StopReason, TagEstimate,
};
use super::*;

const SCENE: &str = "[sensor]\npixel_pitch_mm = 1.5\nbin_width_ps = 50.0\n\
                     [medium]\nn = 1.4\nd1_mm = 15.0\nd2_mm = 15.0\n";

/// A (2, 3, 4) increment; dense for even `i`, sparse for odd.
fn histogram(i: u64) -> Record {
    let counts = match i % 2 {
        0 => Counts::Dense((0..24).map(|k| (k as u32 + i as u32) % 5).collect()),
        _ => Counts::Sparse(vec![(0, 1), (23, i as u32), (7, 2), (7, 3)]),
    };
    Record::Histogram(HistogramIncrement {
        first_frame: i * 10,
        frames: 10,
        rows: 2,
        cols: 3,
        bins: 4,
        counts,
    })
}

/// One record of every kind, then histograms.
fn records(n: u64) -> Vec<Record> {
    let mut out = vec![
        Record::State(StateChange {
            state: RunState::Running,
            unix_ms: 1_700_000_000_000,
            reason: None,
        }),
        Record::FrameGap(FrameGap {
            after_frame: 41,
            missing: 3,
        }),
        Record::Stage(StagePosition {
            point: Some(2),
            x_mm: 1.25,
            z_mm: -3.5,
            unix_ms: 1_700_000_000_100,
        }),
        Record::Localization(LocalizationResult {
            point: Some(2),
            tags: vec![TagEstimate {
                position_m: [0.01, -0.02, 0.3],
                intensity: 2.5,
                uncertainty_m: Some([1e-4, 1e-4, 5e-4]),
            }],
        }),
    ];
    out.extend((0..n).map(histogram));
    out
}

fn encode_all(records: &[Record]) -> (Vec<u8>, Vec<usize>) {
    let mut bytes = Vec::new();
    let mut starts = Vec::new();
    for r in records {
        starts.push(bytes.len());
        r.encode_into(&mut bytes).unwrap();
    }
    (bytes, starts)
}

fn spec() -> RunSpec {
    RunSpec {
        config: serde_json::json!({ "rig": "sim" }),
        devices: [("spad".to_owned(), "sim-spad#0".to_owned())].into(),
        parameters: serde_json::json!({ "seconds": 0.5, "wavelength_nm": 628.0 }),
        scene_toml: Some(SCENE.to_owned()),
        provenance: None,
    }
}

#[test]
fn every_kind_round_trips_and_scans_clean() {
    let all = records(3);
    let (bytes, _) = encode_all(&all);
    let (read, report) = scan_bytes(&bytes);
    assert_eq!(read, all);
    assert_eq!(report.records, 7);
    assert_eq!(report.valid_bytes, bytes.len() as u64);
    assert_eq!(report.discarded_bytes(), 0);
    assert_eq!((report.damaged.len(), report.torn_tail.clone()), (0, None));
}

#[test]
fn truncation_at_every_offset_inside_the_last_record_keeps_exactly_the_complete_ones() {
    let all = records(6);
    let (bytes, starts) = encode_all(&all);
    let last = *starts.last().unwrap();
    for cut in last..bytes.len() {
        let (read, report) = scan_bytes(&bytes[..cut]);
        assert_eq!(read, all[..all.len() - 1], "cut at {cut}");
        assert_eq!(report.valid_bytes, last as u64, "cut at {cut}");
        assert_eq!(
            report.discarded_bytes(),
            (cut - last) as u64,
            "cut at {cut}"
        );
        assert!(
            report.damaged.is_empty(),
            "cut at {cut}: a torn tail is not damage"
        );
        match &report.torn_tail {
            None => assert_eq!(cut, last, "a cut inside a record must be reported"),
            Some(tail) => {
                assert_eq!(tail.offset, last as u64);
                assert_eq!(tail.length, (cut - last) as u64);
                assert_eq!(tail.index, all.len() as u64 - 1);
                assert!(
                    matches!(tail.reason, StopReason::Torn { .. }),
                    "cut at {cut}"
                );
            }
        }
    }
    // Cutting anywhere, not only in the last record, keeps exactly the records before the cut.
    for cut in 0..bytes.len() {
        let complete = starts[1..]
            .iter()
            .chain(std::iter::once(&bytes.len()))
            .take_while(|&&end| end <= cut)
            .count();
        let (read, _) = scan_bytes(&bytes[..cut]);
        assert_eq!(read.len(), complete, "cut at {cut}");
    }
}

#[test]
fn a_flipped_byte_in_a_middle_record_loses_that_record_only_and_is_reported_as_damage() {
    let all = records(4);
    let (bytes, starts) = encode_all(&all);
    let middle = 4;
    let (start, end) = (starts[middle], starts[middle + 1]);
    let mut expected = all.clone();
    expected.remove(middle);
    for at in start..end {
        let mut damaged = bytes.clone();
        damaged[at] ^= 0x20;
        let (read, report) = scan_bytes(&damaged);
        assert_eq!(
            read, expected,
            "flip at {at}: every later record resynchronised"
        );
        assert_eq!(
            report.torn_tail, None,
            "flip at {at}: damage is not a torn tail"
        );
        assert_eq!(report.damaged.len(), 1, "flip at {at}");
        let d = &report.damaged[0];
        assert_eq!(
            (d.offset, d.length, d.index),
            (start as u64, (end - start) as u64, middle as u64),
            "flip at {at}: {d}"
        );
        assert_eq!(report.valid_bytes, (bytes.len() - (end - start)) as u64);
        assert_eq!(report.discarded_bytes(), (end - start) as u64);
        if (start..start + 4).contains(&at) {
            assert_eq!(d.reason, StopReason::BadMagic);
        }
    }
    // A payload byte: the checksum catches it, and the message says where and what was lost.
    let mut damaged = bytes.clone();
    damaged[start + 12] ^= 0x01;
    let (_, report) = scan_bytes(&damaged);
    let d = &report.damaged[0];
    assert!(matches!(d.reason, StopReason::Checksum { .. }), "{d}");
    let shown = d.to_string();
    assert!(
        shown.starts_with(&format!(
            "bytes {start}..{end} ({} bytes) before record 4: the record at byte {start} fails \
             its checksum",
            end - start
        )),
        "{shown}"
    );
    assert!(
        shown.ends_with("lost: a histogram increment (its photons are lost)"),
        "{shown}"
    );
    // The last record damaged (not cut): damage at the end, still not a torn tail.
    let last = *starts.last().unwrap();
    let mut damaged = bytes.clone();
    damaged[last + 12] ^= 0x01;
    let (read, report) = scan_bytes(&damaged);
    assert_eq!(read, all[..all.len() - 1]);
    assert_eq!(report.torn_tail, None);
    assert_eq!(report.damaged[0].offset, last as u64);
}

#[test]
fn garbage_between_records_and_a_torn_tail_are_told_apart() {
    let all = records(3);
    let (bytes, starts) = encode_all(&all);
    // Garbage (with a false magic) inserted before record 2, and the last record cut short.
    let mut log = bytes[..starts[2]].to_vec();
    log.extend_from_slice(b"xxAPR1\x01\x00\x05\x00\x00\x00zz");
    let garbage = log.len() - starts[2];
    log.extend_from_slice(&bytes[starts[2]..bytes.len() - 3]);
    let (read, report) = scan_bytes(&log);
    assert_eq!(read, all[..all.len() - 1]);
    assert_eq!(report.damaged.len(), 1);
    assert_eq!(
        (report.damaged[0].offset, report.damaged[0].length),
        (starts[2] as u64, garbage as u64)
    );
    let tail = report
        .torn_tail
        .clone()
        .expect("the cut record is a torn tail");
    assert_eq!(tail.offset, (starts[all.len() - 1] + garbage) as u64);
    let summary = report.summary().unwrap();
    assert!(
        summary.starts_with("log damaged: 1 span(s), 14 bytes: bytes "),
        "{summary}"
    );
    assert!(
        summary.contains("; torn tail: the last record at byte"),
        "{summary}"
    );
}

#[test]
fn a_record_claiming_a_huge_shape_is_refused_before_anything_is_allocated() {
    // 2048^3 cells with one sparse count: 109 bytes on disk with a valid CRC.
    let mut payload = Vec::new();
    let huge = HistogramIncrement {
        first_frame: 0,
        frames: 1,
        rows: 2048,
        cols: 2048,
        bins: 2048,
        counts: Counts::Sparse(vec![(5, 1)]),
    };
    payload.extend(rmp_serde::to_vec_named(&huge).unwrap());
    let mut bytes = record::MAGIC.to_vec();
    bytes.extend_from_slice(&1u16.to_le_bytes());
    bytes.extend_from_slice(&(payload.len() as u32).to_le_bytes());
    bytes.extend_from_slice(&payload);
    let crc = crc32fast::hash(&bytes);
    bytes.extend_from_slice(&crc.to_le_bytes());
    let (read, report) = scan_bytes(&bytes);
    assert!(read.is_empty());
    let shown = report.damaged[0].to_string();
    assert!(
        shown.contains(
            "does not decode: histogram increment of shape (2048, 2048, 2048): \
                        8589934592 cells, more than the 67108864 a histogram may have"
        ),
        "{shown}"
    );
    assert_eq!(
        Record::Histogram(huge).encode().unwrap_err().to_string(),
        "histogram increment of shape (2048, 2048, 2048): 8589934592 cells, more than the \
         67108864 a histogram may have"
    );
    // In a run: export and its report refuse with a message, they do not abort.
    let tmp = tempfile::tempdir().unwrap();
    let store = RunStore::new(tmp.path().join("runs"));
    let writer = store.create(spec(), WriterSettings::default()).unwrap();
    let (id, dir) = (writer.run_id().to_owned(), writer.dir().to_owned());
    writer.finish(RunState::Finished, None).unwrap();
    fs::write(dir.join(LOG_FILE), &bytes).unwrap();
    let err = store
        .export(&id, &tmp.path().join("out"), None)
        .unwrap_err();
    assert_eq!(
        err.to_string(),
        format!("run {id} holds no histogram records; there is nothing to export")
    );
}

#[test]
fn a_length_above_the_limit_is_corruption_not_an_allocation() {
    let mut bytes = histogram(0).encode().unwrap();
    bytes[6..10].copy_from_slice(&u32::MAX.to_le_bytes());
    let (read, report) = scan_bytes(&bytes);
    assert!(read.is_empty());
    assert_eq!(report.damaged[0].reason, StopReason::BadLength(u32::MAX));
}

#[test]
fn records_that_do_not_fit_their_shape_are_refused() {
    let bad = Record::Histogram(HistogramIncrement {
        first_frame: 0,
        frames: 1,
        rows: 2,
        cols: 2,
        bins: 2,
        counts: Counts::Sparse(vec![(8, 1)]),
    });
    assert_eq!(
        bad.encode().unwrap_err().to_string(),
        "histogram increment of shape (2, 2, 2): sparse index 8 is not below 8"
    );
}

#[test]
fn a_finished_run_has_its_counters_and_state_in_the_manifest() {
    let tmp = tempfile::tempdir().unwrap();
    let store = RunStore::new(tmp.path().join("runs"));
    let mut writer = store.create(spec(), WriterSettings::default()).unwrap();
    let id = writer.run_id().to_owned();
    for r in records(5) {
        writer.append(r).unwrap();
    }
    let m = writer.finish(RunState::Finished, None).unwrap();
    assert_eq!(m.state, RunState::Finished);
    // 4 + 5 records + the final state change; frames 5 x 10; photons: dense 0..4 cycles.
    let photons: u64 = (0..5)
        .map(|i| match histogram(i) {
            Record::Histogram(h) => h.photons(),
            _ => 0,
        })
        .sum();
    assert_eq!(
        m.counters,
        Counters {
            records: 10,
            frames: 50,
            photons,
            dropped_frames: 3,
            detections: 0,
        }
    );
    assert_eq!(store.show(&id).unwrap(), m);
    // Where it came from, read back from manifest.json.
    let p = m
        .provenance
        .as_ref()
        .expect("a new run records its provenance");
    assert_eq!(p["software"], "allphotons");
    assert_eq!(p["version"], env!("CARGO_PKG_VERSION"));
    assert!(p["utc"].as_str().unwrap().ends_with('Z'));
    assert!(p["command"].as_array().is_some_and(|c| !c.is_empty()));
    let RunList { runs, problems } = store.list().unwrap();
    assert_eq!((runs.len(), problems.len()), (1, 0));
    let err = store.recover(&id).unwrap_err().to_string();
    assert_eq!(
        err,
        format!("run {id} is finished, not running; there is nothing to recover")
    );
}

#[test]
fn records_become_durable_within_the_flush_interval_without_finish() {
    let tmp = tempfile::tempdir().unwrap();
    let store = RunStore::new(tmp.path());
    let settings = WriterSettings {
        flush_interval: Duration::from_millis(20),
        capacity: 16,
    };
    let mut writer = store.create(spec(), settings).unwrap();
    writer.append(histogram(0)).unwrap();
    let mut waited = 0;
    while writer.durable_records() < 1 && waited < 500 {
        std::thread::sleep(Duration::from_millis(10));
        waited += 1;
    }
    assert_eq!(writer.durable_records(), 1);
    let log = fs::read(writer.dir().join(LOG_FILE)).unwrap();
    assert_eq!(scan_bytes(&log).0, vec![histogram(0)]);
    writer.finish(RunState::Finished, None).unwrap();
}

#[test]
fn a_writer_that_falls_behind_fails_the_run_loudly_and_keeps_what_it_accepted() {
    let tmp = tempfile::tempdir().unwrap();
    let store = RunStore::new(tmp.path());
    let (open, gate) = mpsc::channel();
    let settings = WriterSettings {
        flush_interval: Duration::from_millis(200),
        capacity: 2,
    };
    let mut writer = store.create_gated(spec(), settings, Some(gate)).unwrap();
    let id = writer.run_id().to_owned();
    writer.append(histogram(0)).unwrap();
    writer.append(histogram(1)).unwrap();
    let err = writer.append(histogram(2)).unwrap_err().to_string();
    assert!(
        err.starts_with(&format!(
            "run {id} failed: the run writer fell behind (2 records queued)"
        )),
        "{err}"
    );
    // Every later append fails too: the run is over.
    assert!(writer.append(histogram(3)).is_err());
    open.send(()).unwrap();
    let m = writer.finish(RunState::Finished, None).unwrap();
    assert_eq!(m.state, RunState::Failed);
    assert_eq!(m.reason.as_deref(), Some(err.as_str()));
    assert_eq!(m.counters.records, 3, "two histograms and the failed state");
}

#[test]
fn recover_after_a_torn_write_then_export_reconstructs_the_sums() {
    let tmp = tempfile::tempdir().unwrap();
    let store = RunStore::new(tmp.path().join("runs"));
    let mut writer = store.create(spec(), WriterSettings::default()).unwrap();
    let id = writer.run_id().to_owned();
    let dir = writer.dir().to_owned();
    let all = records(7);
    for r in &all {
        writer.append(r.clone()).unwrap();
    }
    // Dropping without finish flushes and leaves the manifest `running`, as a crash would.
    drop(writer);
    let log_path = dir.join(LOG_FILE);
    let full = fs::read(&log_path).unwrap();
    let (_, starts) = encode_all(&all);
    let cut = starts[all.len() - 1] + 5;
    fs::write(&log_path, &full[..cut]).unwrap();

    let report = store.recover(&id).unwrap();
    let kept = &all[..all.len() - 1];
    let mut expected = Counters::default();
    kept.iter().for_each(|r| expected.add(r));
    assert_eq!(report.manifest.state, RunState::Interrupted);
    assert_eq!(report.manifest.counters, expected);
    let recovery = report.manifest.recovery.clone().unwrap();
    assert_eq!(recovery.discarded_bytes, 5);
    assert_eq!(recovery.valid_bytes, starts[all.len() - 1] as u64);
    assert_eq!(store.show(&id).unwrap(), report.manifest);
    assert_eq!(
        fs::read(&log_path).unwrap(),
        full[..cut],
        "the log is untouched"
    );

    let out = tmp.path().join("exported");
    let exported = store.export(&id, &out, None).unwrap();
    let m = allphotons_files::folder::load_measurement(&out).unwrap();
    let mut sum = vec![0.0; 24];
    for r in kept {
        if let Record::Histogram(h) = r {
            h.add_into(&mut sum);
        }
    }
    assert_eq!(m.histogram.dim(), (2, 3, 4));
    assert_eq!(m.histogram.iter().copied().collect::<Vec<_>>(), sum);
    assert_eq!(exported.photons, expected.photons);
    assert_eq!(m.histogram.sum(), expected.photons as f64);
    assert_eq!(exported.histogram_records, 6);
    assert_eq!(
        m.scene,
        parse_scatter_scene(SCENE, Path::new("scene.toml")).unwrap()
    );
}

#[test]
fn a_crash_between_temp_write_and_rename_leaves_the_old_manifest() {
    let tmp = tempfile::tempdir().unwrap();
    let store = RunStore::new(tmp.path());
    let mut writer = store.create(spec(), WriterSettings::default()).unwrap();
    writer.append(histogram(0)).unwrap();
    let dir = writer.dir().to_owned();
    let id = writer.run_id().to_owned();
    let finished = writer.finish(RunState::Finished, None).unwrap();

    let mut newer = finished.clone();
    newer.state = RunState::Aborted;
    let text = serde_json::to_vec_pretty(&newer).unwrap();
    // The first half of the atomic write, then "power loss": no rename.
    manifest::write_temp(&dir, MANIFEST_FILE, &text[..text.len() / 2]).unwrap();
    assert!(dir.join(MANIFEST_TMP).exists());
    assert_eq!(store.show(&id).unwrap(), finished);
    // The next write replaces the stale temp file and lands whole.
    manifest::write(&dir, &newer).unwrap();
    assert_eq!(store.show(&id).unwrap(), newer);
    assert!(!dir.join(MANIFEST_TMP).exists());
}

#[test]
fn ids_are_plain_names_and_missing_runs_are_named() {
    let tmp = tempfile::tempdir().unwrap();
    let store = RunStore::new(tmp.path());
    assert_eq!(
        store.show("../etc").unwrap_err().to_string(),
        "run id \"../etc\" is not a plain folder name (letters, digits, '.', '_' and '-', no \
         leading dot, no '..', at most 64 characters); use an id from `allphotons runs list`"
    );
    assert_eq!(
        store.show("nope").unwrap_err().to_string(),
        "no run nope in the run store; `allphotons runs list --store DIR` shows the runs"
    );
    assert_eq!(utc_stamp(0), "19700101-000000-000");
    assert_eq!(utc_stamp(1_781_284_658_123), "20260612-171738-123");
}

#[test]
fn recover_keeps_a_final_state_that_reached_the_log_before_the_manifest() {
    let tmp = tempfile::tempdir().unwrap();
    let store = RunStore::new(tmp.path());
    let mut writer = store.create(spec(), WriterSettings::default()).unwrap();
    let id = writer.run_id().to_owned();
    let dir = writer.dir().to_owned();
    writer.append(histogram(1)).unwrap();
    let finished = writer
        .finish(RunState::Aborted, Some("operator".into()))
        .unwrap();
    // Put back the `running` manifest: a crash after the last flush, before the rename.
    let mut running = finished.clone();
    running.state = RunState::Running;
    running.reason = None;
    running.stopped_unix_ms = None;
    running.counters = Counters::default();
    manifest::write(&dir, &running).unwrap();

    let m = store.recover(&id).unwrap().manifest;
    assert_eq!(m.state, RunState::Aborted);
    assert_eq!(m.reason.as_deref(), Some("operator"));
    assert_eq!(m.stopped_unix_ms, finished.stopped_unix_ms);
    assert_eq!(m.counters, finished.counters);
    assert_eq!(m.recovery.unwrap().discarded_bytes, 0);
}

/// A finished run of `n` histogram records (after the four of other kinds); its id, folder and
/// the photons of each histogram record in log order.
fn finished_run(store: &RunStore, n: u64) -> (String, std::path::PathBuf, Vec<u64>) {
    let mut writer = store.create(spec(), WriterSettings::default()).unwrap();
    let (id, dir) = (writer.run_id().to_owned(), writer.dir().to_owned());
    let mut photons = Vec::new();
    for r in records(n) {
        if let Record::Histogram(h) = &r {
            photons.push(h.photons());
        }
        writer.append(r).unwrap();
    }
    writer.finish(RunState::Finished, None).unwrap();
    (id, dir, photons)
}

/// Names in `dir`, sorted.
fn listing(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    names
}

#[test]
fn run_ids_are_names_and_a_manifest_must_carry_its_folders_name() {
    for good in ["20260612-171738-123", "20260612-171738-123-2", "a.b_c-D9"] {
        assert!(validate_run_id(good).is_ok(), "{good}");
    }
    let long = "a".repeat(65);
    for bad in [
        "", ".", "..", "../x", "a/b", ".hidden", "a..b", "a b", "a\\b", &long,
    ] {
        assert!(
            matches!(validate_run_id(bad), Err(RunStoreError::BadId(_))),
            "{bad:?}"
        );
    }
    let tmp = tempfile::tempdir().unwrap();
    let store = RunStore::new(tmp.path().join("runs"));
    let (id, dir, _) = finished_run(&store, 2);
    let mut m = store.show(&id).unwrap();
    m.run_id = "../x".to_owned();
    manifest::write(&dir, &m).unwrap();
    let before = listing(tmp.path());
    let err = store.show(&id).unwrap_err().to_string();
    assert_eq!(
        err,
        format!(
            "{id}/manifest.json: not a valid run manifest (its run_id \"../x\" is not its \
             folder's name \"{id}\"); `allphotons runs recover {id}` rebuilds it from the run's log"
        )
    );
    assert!(store.export(&id, &dir.join("out"), None).is_err());
    let RunList { runs, problems } = store.list().unwrap();
    assert_eq!((runs.len(), problems.len()), (0, 1));
    for bad in ["../x", "..", "a/../b"] {
        assert!(matches!(store.show(bad), Err(RunStoreError::BadId(_))));
        assert!(matches!(store.recover(bad), Err(RunStoreError::BadId(_))));
        assert!(matches!(
            store.export(bad, &tmp.path().join("o"), None),
            Err(RunStoreError::BadId(_))
        ));
    }
    assert_eq!(
        listing(tmp.path()),
        before,
        "nothing was written beside the store"
    );
}

#[test]
fn one_flipped_byte_costs_one_record_and_export_and_list_say_so() {
    let tmp = tempfile::tempdir().unwrap();
    let store = RunStore::new(tmp.path().join("runs"));
    let (id, dir, photons) = finished_run(&store, 10);
    let total: u64 = photons.iter().sum();
    let log = dir.join(LOG_FILE);
    let mut bytes = fs::read(&log).unwrap();
    let (_, starts) = encode_all(&records(10));
    // Record 6 is histogram 2 (dense); flip a payload byte.
    bytes[starts[6] + 20] ^= 0x40;
    fs::write(&log, &bytes).unwrap();

    let out = tmp.path().join("exported");
    let exported = store.export(&id, &out, None).unwrap();
    let recovered = total - photons[2];
    assert_eq!(exported.photons, recovered);
    assert_eq!(exported.histogram_records, 9);
    assert_eq!(exported.scan.damaged.len(), 1);
    assert_eq!(exported.scan.damaged[0].offset, starts[6] as u64);
    let m = allphotons_files::folder::load_measurement(&out).unwrap();
    assert_eq!(m.histogram.sum(), recovered as f64);
    let note = ExportNote::read(&out).unwrap().unwrap();
    assert_eq!(note, exported.note);
    assert_eq!(
        (note.photons, note.manifest_photons),
        (recovered, Some(total))
    );
    assert_eq!(note.low_confidence_reasons.len(), 1);
    let reason = &note.low_confidence_reasons[0];
    assert!(
        reason.starts_with(&format!(
            "run log damaged: {recovered} of {total} photons recovered; {} bytes in 1 damaged \
             span(s) of the log were skipped",
            starts[7] - starts[6]
        )),
        "{reason}"
    );

    let RunList { runs, problems } = store.list().unwrap();
    assert!(problems.is_empty());
    let v = runs[0].verified.clone().unwrap();
    assert_eq!(v.counters.photons, recovered);
    assert_eq!(
        runs[0].counters.photons, total,
        "the manifest itself is not rewritten"
    );
    assert_eq!(v.status, "finished, log damaged");
    assert!(!v.matches_manifest);
    assert_eq!((v.damaged_spans, v.torn_tail_bytes), (1, 0));
    // `show` reads the file as it is, without the list's verification.
    assert_eq!(store.show(&id).unwrap().verified, None);
}

#[test]
fn a_clean_export_is_not_low_confidence() {
    let tmp = tempfile::tempdir().unwrap();
    let store = RunStore::new(tmp.path().join("runs"));
    let (id, _, photons) = finished_run(&store, 3);
    let out = tmp.path().join("exported");
    let note = store.export(&id, &out, None).unwrap().note;
    assert_eq!(note.photons, photons.iter().sum::<u64>());
    assert!(note.low_confidence_reasons.is_empty(), "{note:?}");
    let RunList { runs, .. } = store.list().unwrap();
    let v = runs[0].verified.clone().unwrap();
    assert!(v.matches_manifest);
    assert_eq!(v.status, "finished");
}

#[test]
fn recover_rebuilds_an_unreadable_manifest_from_the_log() {
    let tmp = tempfile::tempdir().unwrap();
    let store = RunStore::new(tmp.path().join("runs"));
    let (id, dir, photons) = finished_run(&store, 4);
    let original = store.show(&id).unwrap();
    fs::write(dir.join(MANIFEST_FILE), b"{\"format\": 1, \"run_i").unwrap();
    let err = store.show(&id).unwrap_err().to_string();
    assert!(
        err.starts_with(&format!("{id}/manifest.json: not a valid run manifest (")),
        "{err}"
    );
    assert!(err.ends_with(&format!(
        "`allphotons runs recover {id}` rebuilds it from the run's log"
    )));

    let m = store.recover(&id).unwrap().manifest;
    assert_eq!(m.run_id, id);
    // The writer's final state change is the last record: the run stays finished.
    assert_eq!(m.state, RunState::Finished);
    assert_eq!(m.counters, original.counters);
    assert_eq!(m.counters.photons, photons.iter().sum::<u64>());
    assert_eq!(m.started_unix_ms / 1000, original.started_unix_ms / 1000);
    let recovery = m.recovery.clone().unwrap();
    assert!(recovery
        .rebuilt_because
        .unwrap()
        .contains("not a valid run manifest"));
    assert!(recovery.unknown_fields.contains(&"config".to_owned()));
    assert_eq!(m.software_version, "unknown");
    assert_eq!(store.show(&id).unwrap(), m);
    assert_eq!(
        fs::read(dir.join(DAMAGED_MANIFEST_FILE)).unwrap(),
        b"{\"format\": 1, \"run_i"
    );
    // A missing manifest too; and with no log either, a different message.
    fs::remove_file(dir.join(MANIFEST_FILE)).unwrap();
    assert_eq!(
        store.recover(&id).unwrap().manifest.counters,
        original.counters
    );
    fs::write(dir.join(MANIFEST_FILE), b"not json").unwrap();
    fs::remove_file(dir.join(LOG_FILE)).unwrap();
    let err = store.recover(&id).unwrap_err().to_string();
    assert!(
        err.starts_with(&format!(
            "run {id} cannot be rebuilt: its manifest is unusable ("
        )),
        "{err}"
    );
    assert!(err.contains(&format!(
        "its log cannot be read (cannot read {id}/records.log: "
    )));
    assert!(!err.contains(&tmp.path().display().to_string()), "{err}");
}

#[test]
fn a_live_writer_locks_its_run_against_recovery() {
    let tmp = tempfile::tempdir().unwrap();
    let store = RunStore::new(tmp.path().join("runs"));
    let mut writer = store.create(spec(), WriterSettings::default()).unwrap();
    let id = writer.run_id().to_owned();
    writer.append(histogram(0)).unwrap();
    let err = store.recover(&id).unwrap_err().to_string();
    assert_eq!(
        err,
        format!(
            "run {id} is being written by a live process (pid {}); let it finish or stop it, \
             then try again",
            std::process::id()
        )
    );
    let RunList { runs, .. } = store.list().unwrap();
    let v = runs[0].verified.clone().unwrap();
    assert_eq!((v.writer_alive, v.status.as_str()), (Some(true), "running"));
    // mark_interrupted_runs leaves a live run alone.
    assert!(store.mark_interrupted_runs().is_empty());
    assert_eq!(store.show(&id).unwrap().state, RunState::Running);
    // The writer dies without finishing: the run shows as interrupted, unchanged on disk.
    drop(writer);
    let RunList { runs, .. } = store.list().unwrap();
    assert_eq!(runs[0].state, RunState::Running);
    let v = runs[0].verified.clone().unwrap();
    assert_eq!(
        (v.writer_alive, v.status.as_str()),
        (Some(false), "interrupted (writer gone)")
    );
    assert_eq!(v.counters.records, 1);
    let marked = store.mark_interrupted_runs();
    assert!(marked.problems.is_empty());
    assert_eq!(marked.recovered.len(), 1);
    assert_eq!(marked.recovered[0].manifest.state, RunState::Interrupted);
    assert_eq!(store.show(&id).unwrap().state, RunState::Interrupted);
    assert_eq!(store.show(&id).unwrap().counters.records, 1);
    assert!(
        store.mark_interrupted_runs().is_empty(),
        "nothing left to mark"
    );
}

#[test]
fn messages_name_files_relative_to_the_store() {
    let tmp = tempfile::tempdir().unwrap();
    let store = RunStore::new(tmp.path().join("runs"));
    let (id, dir, _) = finished_run(&store, 1);
    fs::remove_file(dir.join(LOG_FILE)).unwrap();
    let err = store.scan(&id, |_| {}).unwrap_err().to_string();
    assert!(
        err.starts_with(&format!("cannot read {id}/records.log: ")),
        "{err}"
    );
    assert!(!err.contains(&tmp.path().display().to_string()), "{err}");
    assert_eq!(in_store(store.root(), store.root()), "the run store folder");
}

/// One change to a run file: which file (0 the log, 1 the manifest), truncate or flip, where.
#[derive(Debug, Clone)]
struct Mutation {
    manifest: bool,
    truncate: bool,
    at: usize,
    bit: u8,
}

fn mutation() -> impl proptest::strategy::Strategy<Value = Mutation> {
    use proptest::prelude::*;
    (
        any::<bool>(),
        prop::bool::weighted(0.25),
        any::<usize>(),
        0..8u8,
    )
        .prop_map(|(manifest, truncate, at, bit)| Mutation {
            manifest,
            truncate,
            at,
            bit,
        })
}

/// Truncations and bit flips of a real run's log and manifest: nothing panics, no photon is
/// reported that a valid record does not hold, nothing is written outside the store, and every
/// outcome is honest counts or an error naming the file. 200 cases in CI;
/// `ALLPHOTONS_RELIABILITY_SCALE` times more for docs/reliability.md, which gets the figure
/// through `ALLPHOTONS_RELIABILITY_LOG`.
#[test]
fn damaged_runs_are_read_honestly() {
    let scale: u32 = std::env::var("ALLPHOTONS_RELIABILITY_SCALE")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1u32)
        .max(1);
    let mut runner = proptest::test_runner::TestRunner::new(proptest::test_runner::Config {
        cases: 200 * scale,
        failure_persistence: None,
        ..proptest::test_runner::Config::default()
    });
    let tried = std::cell::Cell::new(0u64);
    let strategy = proptest::collection::vec(mutation(), 1..4);
    let outcome = runner.run(&strategy, |mutations| {
        tried.set(tried.get() + 1);
        check_damaged_run(&mutations)
    });
    if let Err(e) = outcome {
        panic!("{e}");
    }
    if let Some(path) = std::env::var_os("ALLPHOTONS_RELIABILITY_LOG") {
        use std::io::Write;
        let line = serde_json::json!({
            "check": "damaged run logs and manifests read honestly (no panic, no unverified photon, nothing written outside the store)",
            "kind": "file",
            "tried": tried.get(),
            "held": tried.get(),
            "note": "1-3 random truncations or bit flips of records.log or manifest.json; export, list and recover each",
        });
        let mut f = fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .unwrap();
        writeln!(f, "{line}").unwrap();
    }
}

fn check_damaged_run(mutations: &[Mutation]) -> Result<(), proptest::test_runner::TestCaseError> {
    let (id, original_log, original_manifest, all) = &*SMALL_RUN;
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("runs");
    let dir = root.join(id);
    fs::create_dir_all(&dir).unwrap();
    let (mut log, mut manifest_bytes) = (original_log.clone(), original_manifest.clone());
    for m in mutations {
        let bytes = if m.manifest {
            &mut manifest_bytes
        } else {
            &mut log
        };
        if bytes.is_empty() {
            continue;
        }
        let at = m.at % bytes.len();
        if m.truncate {
            bytes.truncate(at);
        } else {
            bytes[at] ^= 1 << m.bit;
        }
    }
    fs::write(dir.join(LOG_FILE), &log).unwrap();
    fs::write(dir.join(MANIFEST_FILE), &manifest_bytes).unwrap();
    let exports = tmp.path().join("exports");
    fs::create_dir(&exports).unwrap();
    let before = listing(tmp.path());

    // The valid records are records the writer wrote, in order.
    let (valid, report) = scan_bytes(&log);
    let mut rest = all.iter();
    for r in &valid {
        proptest::prop_assert!(
            rest.any(|o| o == r),
            "a record the writer never wrote: {r:?}"
        );
    }
    let valid_photons: u64 = valid
        .iter()
        .map(|r| match r {
            Record::Histogram(h) => h.photons(),
            _ => 0,
        })
        .sum();
    proptest::prop_assert_eq!(report.total_bytes, log.len() as u64);

    let store = RunStore::new(&root);
    let names_file = |e: &RunStoreError| {
        let s = e.to_string();
        s.contains(MANIFEST_FILE) || s.contains(LOG_FILE) || s.contains(&format!("run {id} "))
    };
    match store.export(id, &exports.join("out"), None) {
        Ok(exported) => {
            let m = allphotons_files::folder::load_measurement(&exports.join("out")).unwrap();
            proptest::prop_assert_eq!(exported.photons, valid_photons);
            proptest::prop_assert_eq!(m.histogram.sum(), valid_photons as f64);
            let note = &exported.note;
            if note.low_confidence_reasons.is_empty() {
                if let Some(claimed) = note.manifest_photons {
                    proptest::prop_assert_eq!(claimed, valid_photons);
                }
                proptest::prop_assert!(report.damaged.is_empty());
            }
        }
        Err(e) => proptest::prop_assert!(names_file(&e), "{}", e),
    }
    let RunList { runs, problems } = store.list().unwrap();
    for m in &runs {
        let v = m.verified.as_ref().unwrap();
        proptest::prop_assert_eq!(v.counters.photons, valid_photons);
    }
    for p in &problems {
        proptest::prop_assert!(names_file(p), "{}", p);
    }
    match store.recover(id) {
        Ok(r) => proptest::prop_assert_eq!(r.manifest.counters.photons, valid_photons),
        Err(e) => proptest::prop_assert!(names_file(&e), "{}", e),
    }
    proptest::prop_assert_eq!(listing(tmp.path()), before);
    let mut inside = listing(&root);
    inside.retain(|n| n != id);
    proptest::prop_assert!(inside.is_empty(), "{:?}", inside);
    Ok(())
}

/// A small finished run, made once: its id, log, manifest and the records written.
/// A run's id, log bytes, manifest bytes and every record the writer wrote.
type SmallRun = (String, Vec<u8>, Vec<u8>, Vec<Record>);

static SMALL_RUN: std::sync::LazyLock<SmallRun> = std::sync::LazyLock::new(|| {
    let tmp = tempfile::tempdir().unwrap();
    let store = RunStore::new(tmp.path());
    let mut writer = store.create(spec(), WriterSettings::default()).unwrap();
    let (id, dir) = (writer.run_id().to_owned(), writer.dir().to_owned());
    let written = records(6);
    for r in &written {
        writer.append(r.clone()).unwrap();
    }
    writer.finish(RunState::Finished, None).unwrap();
    let log = fs::read(dir.join(LOG_FILE)).unwrap();
    let mut all = written;
    all.extend(scan_bytes(&log).0.into_iter().skip(all.len()));
    let manifest = fs::read(dir.join(MANIFEST_FILE)).unwrap();
    (id, log, manifest, all)
});

/// The detections behind [`histogram`]`(i)` in photon mode: a (2, 3) sensor with 8 TDC codes,
/// one photon per count of the increment's cells, bin `b` from code `7 - b` (reverse
/// start-stop), spread over the increment's frames.
fn photon_batch(i: u64) -> Record {
    let Record::Histogram(h) = histogram(i) else {
        unreachable!("histogram() makes histograms")
    };
    let mut cells = [0u32; 24];
    match &h.counts {
        Counts::Dense(v) => cells.copy_from_slice(v),
        Counts::Sparse(v) => v.iter().for_each(|&(c, n)| cells[c as usize] += n),
    }
    let mut b = PhotonBatch {
        first_frame: h.first_frame,
        frames: h.frames,
        rows: 2,
        cols: 3,
        codes: 8,
        frame: Vec::new(),
        pixel: Vec::new(),
        code: Vec::new(),
        flags: Vec::new(),
    };
    for (cell, &n) in cells.iter().enumerate() {
        for _ in 0..n {
            b.pixel.push((cell / 4) as u16);
            b.code.push(7 - (cell % 4) as u16);
            b.flags.push(u16::from(cell == 5));
        }
    }
    b.frame = (0..b.pixel.len() as u32).map(|k| k % 10).collect();
    b.frame.sort_unstable();
    Record::Photons(b)
}

#[test]
fn photon_batches_survive_a_torn_tail_and_a_nexus_export_equals_the_npy_bin_for_bin() {
    let tmp = tempfile::tempdir().unwrap();
    let store = RunStore::new(tmp.path().join("runs"));
    let mut writer = store.create(spec(), WriterSettings::default()).unwrap();
    let id = writer.run_id().to_owned();
    let dir = writer.dir().to_owned();
    let all: Vec<Record> = (0..5)
        .flat_map(|i| [histogram(i), photon_batch(i)])
        .collect();
    for r in &all {
        writer.append(r.clone()).unwrap();
    }
    // A crash while the last photon batch was being written.
    drop(writer);
    let log_path = dir.join(LOG_FILE);
    let full = fs::read(&log_path).unwrap();
    let (_, starts) = encode_all(&all);
    fs::write(&log_path, &full[..starts[all.len() - 1] + 17]).unwrap();
    let report = store.recover(&id).unwrap();
    let kept = &all[..all.len() - 1];
    let mut expected = Counters::default();
    kept.iter().for_each(|r| expected.add(r));
    assert!(report.scan.torn_tail.is_some() && report.scan.damaged.is_empty());
    assert_eq!(report.manifest.counters, expected);
    let detections: usize = kept
        .iter()
        .map(|r| match r {
            Record::Photons(b) => b.len(),
            _ => 0,
        })
        .sum();
    assert_eq!(expected.detections, detections as u64);

    // The photons read back: four whole batches, absolute frames, the histogram's photons
    // (all five increments) in the log beside them.
    let p = store.photons(&id).unwrap();
    assert_eq!((p.rows, p.cols, p.codes, p.batches), (2, 3, 8, 4));
    assert_eq!(p.pixel.len(), detections);
    assert_eq!(p.histogram_photons, expected.photons);
    let Record::Photons(b3) = &kept[7] else {
        panic!("record 7 is the fourth batch")
    };
    let tail = p.frame.len() - b3.len();
    assert_eq!(p.frame[tail], 30 + u64::from(b3.frame[0]));
    assert!(p.flags.contains(&1));

    // NeXus against npy, bin for bin, read back with an independent HDF5 reader.
    let npy = tmp.path().join("npy");
    store.export(&id, &npy, None).unwrap();
    let nxs = tmp.path().join("run.nxs");
    let r = store.export_nexus(&id, &nxs, None).unwrap();
    assert_eq!(r.photons, expected.photons);
    let m = allphotons_files::folder::load_measurement(&npy).unwrap();
    let h = hdf5_rust::Hdf5File::open(&nxs).unwrap();
    let (shape, bits) = h.read_f64("entry/data/counts").unwrap();
    assert_eq!(shape, vec![2, 3, 4]);
    let counts: Vec<f64> = bits.into_iter().map(f64::from_bits).collect();
    assert_eq!(counts, m.histogram.iter().copied().collect::<Vec<_>>());
    assert_eq!(
        h.read_u64("entry/increments/value").unwrap().1,
        (0..5)
            .map(|i| match histogram(i) {
                Record::Histogram(h) => h.photons(),
                _ => 0,
            })
            .collect::<Vec<_>>()
    );
    assert_eq!(h.read_attr_str("entry/data/t", "units").unwrap(), "s");
}

#[test]
fn bad_photon_batches_are_refused_and_a_histogram_run_has_no_photons() {
    let Record::Photons(good) = photon_batch(1) else {
        unreachable!()
    };
    for (change, says) in [
        (
            (|b: &mut PhotonBatch| b.pixel[0] = 6) as fn(&mut PhotonBatch),
            "photon batch: photon 0: pixel 6 is not below 6",
        ),
        (|b| b.code[1] = 0, "photon 1: TDC code 0 is not in 1..8"),
        (|b| b.code[1] = 8, "photon 1: TDC code 8 is not in 1..8"),
        (
            |b| {
                b.flags.pop();
            },
            "pixels but",
        ),
        (|b| b.frame[1] = 9, "photon 2: frame 2 comes after frame 9"),
        (|b| b.rows = 0, "a 0 x 3 sensor"),
    ] {
        let mut b = good.clone();
        change(&mut b);
        let e = Record::Photons(b).encode().unwrap_err().to_string();
        assert!(e.contains(says), "{e}");
    }
    let tmp = tempfile::tempdir().unwrap();
    let store = RunStore::new(tmp.path().join("runs"));
    let (id, _, _) = finished_run(&store, 2);
    let e = store.photons(&id).unwrap_err().to_string();
    assert!(e.starts_with(&format!("run {id} kept no photons")), "{e}");
    let e = store
        .export_photon_hdf5(
            &id,
            &tmp.path().join("p.h5"),
            &PhotonExportOptions::default(),
        )
        .unwrap_err()
        .to_string();
    assert!(e.contains("kept no photons"), "{e}");
    assert!(!tmp.path().join("p.h5").exists());
}

/// The dense counts of each histogram record of `records`.
fn dense_rows(records: &[Record]) -> Vec<Vec<u32>> {
    records
        .iter()
        .filter_map(|r| match r {
            Record::Histogram(h) => {
                let mut row = vec![0u32; h.cells() as usize];
                match &h.counts {
                    Counts::Dense(v) => row.copy_from_slice(v),
                    Counts::Sparse(v) => v.iter().for_each(|&(i, c)| row[i as usize] += c),
                }
                Some(row)
            }
            _ => None,
        })
        .collect()
}

#[test]
fn a_finished_run_writes_its_increments_as_hdf5_and_recovery_rewrites_them_from_the_log() {
    let tmp = tempfile::tempdir().unwrap();
    let store = RunStore::new(tmp.path().join("runs"));
    // Finished: one file, row n the n-th histogram record.
    let mut writer = store.create(spec(), WriterSettings::default()).unwrap();
    let dir = writer.dir().to_owned();
    let all = records(5);
    for r in &all {
        writer.append(r.clone()).unwrap();
    }
    writer.finish(RunState::Finished, None).unwrap();
    let h = hdf5_rust::Hdf5File::open(dir.join("increments-0000.h5")).unwrap();
    let (dims, counts) = h.read_u32("increments/counts").unwrap();
    assert_eq!(dims, vec![5, 2, 3, 4]);
    let rows = dense_rows(&all);
    assert_eq!(counts, rows.concat());
    assert_eq!(
        h.read_u64("increments/first_frame").unwrap().1,
        vec![0, 10, 20, 30, 40]
    );
    assert!(!dir.join("increments-0001.h5").exists());

    // Killed: the writer never wrote the files; the log is cut inside the last record.
    let mut writer = store.create(spec(), WriterSettings::default()).unwrap();
    let (id, dir) = (writer.run_id().to_owned(), writer.dir().to_owned());
    for r in &all {
        writer.append(r.clone()).unwrap();
    }
    drop(writer);
    assert!(
        !dir.join("increments-0000.h5").exists(),
        "no files before the end"
    );
    // A stale file (from a crash in an earlier recovery, say) is replaced, not kept.
    fs::write(dir.join("increments-0003.h5"), b"stale").unwrap();
    let log_path = dir.join(LOG_FILE);
    let full = fs::read(&log_path).unwrap();
    let (_, starts) = encode_all(&all);
    fs::write(&log_path, &full[..starts[all.len() - 1] + 3]).unwrap();
    let report = store.recover(&id).unwrap();
    assert_eq!(report.increments.increments, 4);
    assert_eq!(
        report.increments.files,
        vec![dir.join("increments-0000.h5")]
    );
    assert!(!dir.join("increments-0003.h5").exists());
    let h = hdf5_rust::Hdf5File::open(dir.join("increments-0000.h5")).unwrap();
    let (dims, counts) = h.read_u32("increments/counts").unwrap();
    assert_eq!(dims, vec![4, 2, 3, 4]);
    assert_eq!(counts, rows[..4].concat());
}

#[test]
fn increments_split_into_files_of_at_most_the_cell_budget() {
    let tmp = tempfile::tempdir().unwrap();
    let store = RunStore::new(tmp.path().join("runs"));
    let mut writer = store.create(spec(), WriterSettings::default()).unwrap();
    let (id, dir) = (writer.run_id().to_owned(), writer.dir().to_owned());
    let all = records(7);
    for r in &all {
        writer.append(r.clone()).unwrap();
    }
    drop(writer);
    // 24 cells an increment, 72 cells a file: three increments a file, files of 3, 3, 1.
    assert_eq!(
        increments::rows_per_file(24),
        increments::INCREMENT_FILE_CELLS / 24
    );
    let files = increments::write_files_with(&dir, &id, 72).unwrap();
    assert_eq!(files.increments, 7);
    assert_eq!(files.files.len(), 3);
    let rows = dense_rows(&all);
    for (f, range) in [(0, 0..3), (1, 3..6), (2, 6..7)] {
        let h = hdf5_rust::Hdf5File::open(dir.join(increments::file_name(f))).unwrap();
        let (dims, counts) = h.read_u32("increments/counts").unwrap();
        assert_eq!(dims[0], range.len(), "file {f}");
        assert_eq!(counts, rows[range.clone()].concat(), "file {f}");
        assert_eq!(
            h.read_u64("increments/first_frame").unwrap().1[0],
            range.start as u64 * 10
        );
    }
}

#[test]
fn increments_files_close_as_the_run_goes_and_recovery_writes_only_the_open_one() {
    use std::os::unix::fs::MetadataExt;
    let tmp = tempfile::tempdir().unwrap();
    let store = RunStore::new(tmp.path().join("runs"));
    // 24 cells an increment, 72 cells a file: a file closes after every third increment.
    let mut writer = store
        .create_with(spec(), WriterSettings::default(), None, 72)
        .unwrap();
    let (id, dir) = (writer.run_id().to_owned(), writer.dir().to_owned());
    let all = records(8);
    let rows = dense_rows(&all);
    for r in &all[..4 + 6] {
        writer.append(r.clone()).unwrap();
    }
    // The run is still open: the two whole blocks' files appear, readable, one row per
    // increment; the third block has no file yet and nothing is left under a temporary name.
    let file = |f: u64| dir.join(increments::file_name(f));
    let t = std::time::Instant::now();
    while !file(1).exists() {
        assert!(t.elapsed() < Duration::from_secs(10), "no second file");
        std::thread::sleep(Duration::from_millis(5));
    }
    for (f, range) in [(0, 0..3), (1, 3..6)] {
        let h = hdf5_rust::Hdf5File::open(file(f)).unwrap();
        let (dims, counts) = h.read_u32("increments/counts").unwrap();
        assert_eq!(dims, vec![3, 2, 3, 4], "file {f}");
        assert_eq!(counts, rows[range.clone()].concat(), "file {f}");
        assert_eq!(
            h.read_u64("increments/first_frame").unwrap().1,
            range.map(|i| i as u64 * 10).collect::<Vec<_>>(),
            "file {f}"
        );
    }
    assert!(!file(2).exists());
    let partial = |f: u64| dir.join(format!("{}.partial", increments::file_name(f)));
    assert!(!partial(0).exists() && !partial(1).exists());
    let inodes = [0, 1].map(|f| fs::metadata(file(f)).unwrap().ino());
    // Two more increments (the open block), then the writer is killed; the log is cut
    // inside the last record, so the crash loses it.
    writer.append(all[10].clone()).unwrap();
    writer.append(all[11].clone()).unwrap();
    drop(writer);
    assert!(!file(2).exists(), "the open block is in memory only");
    let log_path = dir.join(LOG_FILE);
    let full = fs::read(&log_path).unwrap();
    let (_, starts) = encode_all(&all);
    fs::write(&log_path, &full[..starts[all.len() - 1] + 3]).unwrap();
    // A kill in the middle of closing the next file would leave its temporary file behind.
    fs::write(partial(2), b"half a file").unwrap();
    let report = store.recover_with(&id, 72).unwrap();
    assert!(!partial(2).exists());
    assert_eq!(report.increments.increments, 7);
    assert_eq!(report.increments.files, vec![file(0), file(1), file(2)]);
    assert_eq!(report.increments.kept, vec![file(0), file(1)]);
    // The closed files were kept as they were (not rewritten: the same inodes), and only the
    // open block was written, from the log: the one increment before the cut.
    assert_eq!(inodes, [0, 1].map(|f| fs::metadata(file(f)).unwrap().ino()));
    let h = hdf5_rust::Hdf5File::open(file(2)).unwrap();
    let (dims, counts) = h.read_u32("increments/counts").unwrap();
    assert_eq!(dims, vec![1, 2, 3, 4]);
    assert_eq!(counts, rows[6]);
    assert_eq!(h.read_u64("increments/first_frame").unwrap().1, vec![60]);
    // A closed file that is damaged (not HDF5) is written again from the log; the whole
    // block's file stays, the partial block's is rewritten.
    fs::write(file(1), b"torn").unwrap();
    let files = increments::write_files_with(&dir, &id, 72).unwrap();
    assert_eq!(files.kept, vec![file(0)]);
    assert_eq!(files.files.len(), 3);
    let h = hdf5_rust::Hdf5File::open(file(1)).unwrap();
    assert_eq!(
        h.read_u32("increments/counts").unwrap().1,
        rows[3..6].concat()
    );
}
