//! Fault injection for the run store: torn tails at every offset, flipped bytes, a crash
//! between temp write and rename, a writer that falls behind, and export after recovery.

use std::fs;
use std::sync::mpsc;

use super::manifest::{MANIFEST_FILE, MANIFEST_TMP};
use super::record::{
    scan_bytes, Counts, FrameGap, HistogramIncrement, LocalizationResult, StagePosition,
    StateChange, StopReason, TagEstimate,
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
    assert_eq!(report.stop, None);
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
        match &report.stop {
            None => assert_eq!(cut, last, "a cut inside a record must stop the scan"),
            Some(stop) => {
                assert_eq!(stop.offset, last as u64);
                assert_eq!(stop.index, all.len() as u64 - 1);
                assert!(stop.is_torn_tail(), "cut at {cut}: {stop}");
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
fn a_flipped_byte_in_a_middle_record_stops_the_reader_there() {
    let all = records(4);
    let (bytes, starts) = encode_all(&all);
    let middle = 4;
    let (start, end) = (starts[middle], starts[middle + 1]);
    for at in start..end {
        let mut damaged = bytes.clone();
        damaged[at] ^= 0x20;
        let (read, report) = scan_bytes(&damaged);
        assert_eq!(read, all[..middle], "flip at {at}");
        let stop = report.stop.clone().expect("a flipped byte is caught");
        assert_eq!((stop.offset, stop.index), (start as u64, middle as u64));
        assert!(
            !stop.is_torn_tail() || at >= start + 6,
            "flip at {at}: {stop}"
        );
        assert_eq!(report.valid_bytes, start as u64);
        assert_eq!(report.discarded_bytes(), (bytes.len() - start) as u64);
        if (start..start + 4).contains(&at) {
            assert_eq!(stop.reason, StopReason::BadMagic);
        }
    }
    // A payload byte: the checksum catches it, and the message says where.
    let mut damaged = bytes.clone();
    damaged[start + 12] ^= 0x01;
    let (_, report) = scan_bytes(&damaged);
    let stop = report.stop.unwrap();
    assert!(matches!(stop.reason, StopReason::Checksum { .. }), "{stop}");
    assert!(
        stop.to_string()
            .starts_with(&format!("record 4 at byte {start} fails its checksum")),
        "{stop}"
    );
}

#[test]
fn a_length_above_the_limit_is_corruption_not_an_allocation() {
    let mut bytes = histogram(0).encode().unwrap();
    bytes[6..10].copy_from_slice(&u32::MAX.to_le_bytes());
    let (read, report) = scan_bytes(&bytes);
    assert!(read.is_empty());
    assert_eq!(report.stop.unwrap().reason, StopReason::BadLength(u32::MAX));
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
            dropped_frames: 3
        }
    );
    assert_eq!(store.show(&id).unwrap(), m);
    let (runs, problems) = store.list().unwrap();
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
    let m = crate::io::folder::load_measurement(&out).unwrap();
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
        "run id \"../etc\" is not a plain folder name; use an id from `allphotons runs list`"
    );
    assert_eq!(
        store.show("nope").unwrap_err().to_string(),
        format!(
            "no run nope in {}; `allphotons runs list --store DIR` shows the runs",
            tmp.path().display()
        )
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
