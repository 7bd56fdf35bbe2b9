//! Drivers against the in-memory protocol fakes of `drivers::testing`: normal operation,
//! safety rules, and injected faults giving the documented error or a successful retry.

use std::time::Duration;

use allphotons_drivers::codec::apt::{self, Scale};
use allphotons_drivers::codec::interbus::{rf, superk, InterlockState, MsgType, Telegram, HOST};
use allphotons_drivers::codec::lmm5::Lmm5Command;
use allphotons_drivers::codec::spad::{
    Control, Footer, Frame, FrameFormat, Mode, Packing, RowMask, EP_IN, EP_OUT,
};
use allphotons_drivers::codec::RetryPolicy;
use allphotons_drivers::device::apt::{AptAxis, AptStage};
use allphotons_drivers::device::lmm5::{Lmm5, Lmm5Firmware};
use allphotons_drivers::device::spad::SpadUsb;
use allphotons_drivers::device::superk::{SuperK, SuperKConfig};
use allphotons_drivers::device::zaber::{ZaberAxis, ZaberStage};
use allphotons_drivers::device::{
    check_reached, position_tolerance_mm, Aotf, Instrument, Interlock, Laser, SoftLimits,
    SpadCamera, Stage,
};
use allphotons_drivers::model::superk::SuperKUnit;
use allphotons_drivers::testing::{
    fake_serial, FakeApt, FakeSuperK, FakeZaber, Fault, HidScript, UsbScript,
};
use allphotons_drivers::Error;

fn h(s: &str) -> Vec<u8> {
    s.split_whitespace()
        .map(|b| u8::from_str_radix(b, 16).unwrap())
        .collect()
}

fn write(module: u8, register: u8, data: &[u8]) -> Telegram {
    Telegram {
        dest: module,
        src: HOST,
        kind: MsgType::Write,
        register,
        data: data.to_vec(),
    }
}

fn read(module: u8, register: u8) -> Telegram {
    Telegram {
        dest: module,
        src: HOST,
        kind: MsgType::Read,
        register,
        data: vec![],
    }
}

type Handle<D> = std::sync::Arc<std::sync::Mutex<D>>;

fn superk() -> (SuperK, Handle<FakeSuperK>) {
    let (link, dev) = fake_serial(FakeSuperK::new());
    let laser = SuperK::connect(Box::new(link), SuperKConfig::default()).unwrap();
    (laser, dev)
}

fn requests_since(dev: &Handle<FakeSuperK>, n: usize) -> Vec<Telegram> {
    dev.lock().unwrap().requests[n..].to_vec()
}

fn count(dev: &Handle<FakeSuperK>) -> usize {
    dev.lock().unwrap().requests.len()
}

// ------------------------------------------------------------------------------ SuperK

#[test]
fn superk_connect_arms_watchdog_first_and_leaves_emission_alone() {
    let (laser, dev) = superk();
    assert_eq!(
        requests_since(&dev, 0),
        vec![
            read(0x0F, 0x61),
            write(0x0F, superk::WATCHDOG, &[3]),
            read(0x0F, superk::WATCHDOG),
            read(0x10, rf::MIN_WAVELENGTH),
            read(0x10, rf::MAX_WAVELENGTH),
        ]
    );
    assert_eq!(
        dev.lock().unwrap().register(0x0F, superk::WATCHDOG),
        Some(vec![3u8])
    );
    assert!(!dev.lock().unwrap().emission());
    assert_eq!(laser.crystal_range_nm(), Some((500.0, 900.0)));
}

#[test]
fn superk_connect_refuses_a_laser_that_will_not_arm() {
    let fake = FakeSuperK::with_unit(SuperKUnit {
        watchdog_register: false,
        ..SuperKUnit::default()
    });
    let (link, _dev) = fake_serial(fake);
    assert_eq!(
        SuperK::connect(Box::new(link), SuperKConfig::default()).unwrap_err(),
        Error::Rejected {
            reason: "module 0x0F answered NACK to register 0x36".into()
        }
    );
    let fake = FakeSuperK::with_unit(SuperKUnit {
        laser_type: 0x74,
        ..SuperKUnit::default()
    });
    let (link, _dev) = fake_serial(fake);
    assert_eq!(
        SuperK::connect(Box::new(link), SuperKConfig::default()).unwrap_err(),
        Error::protocol(
            "module at 0x0F is not a SuperK EXTREME/FIANIUM (type 0x60 or 0x88)",
            &[0x74]
        )
    );
}

#[test]
fn superk_emission_on_off_and_status() {
    let (mut laser, dev) = superk();
    let n = count(&dev);
    laser.set_emission(true).unwrap();
    assert!(dev.lock().unwrap().emission());
    // Interlock checked and watchdog confirmed before the worked "emission on" telegram.
    let sent = requests_since(&dev, n);
    assert_eq!(
        sent,
        vec![
            read(0x0F, superk::INTERLOCK),
            read(0x0F, superk::WATCHDOG),
            write(0x0F, superk::EMISSION, &[3])
        ]
    );
    assert_eq!(sent[2].to_bytes(), h("0D 0F A2 05 30 03 BC E1 0A"));
    let st = laser.status().unwrap();
    assert!(st.emission && st.interlock == Interlock::Ok && !st.error);
    laser.set_emission(false).unwrap();
    assert!(!dev.lock().unwrap().emission());
    assert_eq!(
        requests_since(&dev, 0).last().unwrap().to_bytes(),
        h("0D 0F A2 05 30 00 8C 82 0A")
    );
}

#[test]
fn superk_power_and_watchdog() {
    let (mut laser, dev) = superk();
    laser.set_power(42.5).unwrap();
    assert_eq!(
        dev.lock().unwrap().register(0x0F, superk::POWER),
        Some(vec![0xA9u8, 0x01])
    );
    assert_eq!(laser.power().unwrap(), 42.5);
    let n = count(&dev);
    assert_eq!(
        laser.set_power(101.0).unwrap_err(),
        Error::out_of_range("SuperK power setpoint (%)", 101.0, 0.0, 100.0)
    );
    assert_eq!(count(&dev), n, "an out-of-range request sends nothing");
    laser.set_watchdog(Duration::from_secs(5)).unwrap();
    assert_eq!(
        requests_since(&dev, n)[0].to_bytes(),
        h("0D 0F A2 05 36 05 76 81 0A")
    );
    assert_eq!(laser.watchdog().unwrap(), Duration::from_secs(5));
}

#[test]
fn superk_select_wavelength_amplitude_rf() {
    let (mut laser, dev) = superk();
    let n = count(&dev);
    laser.set_rf(true).unwrap();
    laser.set_wavelength(0, 628.0).unwrap();
    laser.set_amplitude(0, 50.0).unwrap();
    let sent = requests_since(&dev, n);
    assert_eq!(sent[0].to_bytes(), h("0D 10 A2 05 30 01 FD 00 0A"));
    assert_eq!(sent[1].to_bytes(), h("0D 10 A2 05 90 20 95 09 00 E3 CC 0A"));
    assert_eq!(sent[2], write(0x10, 0xB0, &500u16.to_le_bytes()));
    let d = dev.lock().unwrap();
    assert!(d.rf_on());
    assert_eq!(
        d.register(0x10, 0x90),
        Some(628_000u32.to_le_bytes().to_vec())
    );
    drop(d);
    assert_eq!(
        laser.set_wavelength(1, 1000.0).unwrap_err(),
        Error::out_of_range("SELECT channel 1 wavelength (nm)", 1000.0, 500.0, 900.0)
    );
    assert_eq!(
        laser.set_amplitude(8, 10.0).unwrap_err(),
        Error::out_of_range("SELECT channel", 8.0, 0.0, 7.0)
    );
}

#[test]
fn superk_interlock_open_refuses_emission() {
    let (mut laser, dev) = superk();
    dev.lock()
        .unwrap()
        .set_interlock(InterlockState::Open { reason: 2 });
    let n = count(&dev);
    assert_eq!(
        laser.set_emission(true).unwrap_err(),
        Error::Interlock {
            state: "open: door switch open (code 2)".into()
        }
    );
    assert_eq!(requests_since(&dev, n), vec![read(0x0F, superk::INTERLOCK)]);
    assert!(!dev.lock().unwrap().emission());
    dev.lock()
        .unwrap()
        .set_interlock(InterlockState::WaitingForReset);
    assert_eq!(laser.interlock().unwrap(), Interlock::NeedsReset);
    assert!(matches!(
        laser.set_emission(true),
        Err(Error::Interlock { .. })
    ));
    // Only an explicit reset closes it.
    laser.reset_interlock().unwrap();
    laser.set_emission(true).unwrap();
    assert!(dev.lock().unwrap().emission());
}

#[test]
fn superk_retries_dropped_corrupt_busy_and_crc_error_replies() {
    for fault in [
        Fault::DropReply,
        Fault::CorruptReply,
        Fault::Busy,
        Fault::CrcError,
    ] {
        let (mut laser, dev) = superk();
        dev.lock().unwrap().faults.extend([fault, fault]);
        let n = count(&dev);
        laser.set_power(10.0).unwrap();
        let sent = requests_since(&dev, n);
        // Two failed attempts, then success: three identical telegrams (10 % = data 0A 00,
        // escaped on the wire).
        assert_eq!(
            sent,
            vec![write(0x0F, superk::POWER, &[100, 0]); 3],
            "{fault:?}"
        );
        assert_eq!(
            dev.lock().unwrap().register(0x0F, superk::POWER),
            Some(vec![100u8, 0])
        );
    }
}

#[test]
fn superk_exhausted_retries_give_timeout_or_busy_and_switch_emission_off() {
    let (mut laser, dev) = superk();
    laser.set_emission(true).unwrap();
    dev.lock().unwrap().faults.extend([Fault::DropReply; 5]);
    assert_eq!(
        laser.power().unwrap_err(),
        Error::Timeout {
            waited_ms: 100,
            attempts: 5
        }
    );
    // Link presumed lost: emission off went out on the next telegram.
    assert!(!dev.lock().unwrap().emission());
    assert_eq!(
        requests_since(&dev, 0)
            .iter()
            .rev()
            .take(2)
            .cloned()
            .collect::<Vec<_>>(),
        vec![
            write(0x10, rf::RF_POWER, &[0]),
            write(0x0F, superk::EMISSION, &[0])
        ]
    );

    let (mut laser, dev) = superk();
    dev.lock().unwrap().faults.extend([Fault::Busy; 5]);
    assert_eq!(
        laser.set_power(1.0).unwrap_err(),
        Error::Busy { attempts: 5 }
    );
    assert_eq!(count(&dev), 5 + 5);
}

#[test]
fn superk_nack_is_not_retried() {
    let (mut laser, dev) = superk();
    dev.lock().unwrap().faults.push_back(Fault::Nack);
    let n = count(&dev);
    assert_eq!(
        laser.set_power(1.0).unwrap_err(),
        Error::Rejected {
            reason: "module 0x0F answered NACK to register 0x37".into()
        }
    );
    assert_eq!(count(&dev), n + 1);
}

#[test]
fn superk_disconnect_while_emitting_then_watchdog_switches_off() {
    let (mut laser, dev) = superk();
    laser.set_emission(true).unwrap();
    dev.lock().unwrap().faults.push_back(Fault::Disconnect);
    let lost = Error::Disconnected {
        reason: "fake cable unplugged".into(),
    };
    assert_eq!(laser.status().unwrap_err(), lost);
    // Later calls fail fast with the same error.
    assert_eq!(laser.set_emission(true).unwrap_err(), lost);
    // The off telegram could not get through; the armed hardware watchdog (3 s) does it.
    assert!(dev.lock().unwrap().emission());
    dev.lock().unwrap().advance(Duration::from_secs(2));
    assert!(dev.lock().unwrap().emission());
    dev.lock().unwrap().advance(Duration::from_secs(2));
    assert!(!dev.lock().unwrap().emission());
}

#[test]
fn superk_drop_switches_emission_and_rf_off() {
    let (mut laser, dev) = superk();
    laser.set_emission(true).unwrap();
    laser.set_rf(true).unwrap();
    let mut dyn_laser: Box<dyn Instrument> = Box::new(laser);
    assert!(dyn_laser.as_laser().is_some() && dyn_laser.as_aotf().is_some());
    assert!(dyn_laser.as_stage().is_none());
    drop(dyn_laser);
    let d = dev.lock().unwrap();
    assert!(!d.emission() && !d.rf_on());
}

// ------------------------------------------------------------------------------ APT

const KDC_COUNTS: f64 = 34_554.96;

fn apt_stage(fake: FakeApt) -> (AptStage, Handle<FakeApt>) {
    let (link, dev) = fake_serial(fake);
    let axis = AptAxis {
        dest: apt::USB_UNIT,
        channel: 1,
        scale: Scale::kdc101(KDC_COUNTS),
        limits: SoftLimits {
            min_mm: 0.0,
            max_mm: 50.0,
        },
    };
    let policy = RetryPolicy {
        timeout: Duration::from_millis(100),
        attempts: 3,
    };
    (
        AptStage::connect(Box::new(link), vec![axis], policy).unwrap(),
        dev,
    )
}

fn apt_wire(dev: &Handle<FakeApt>) -> Vec<Vec<u8>> {
    dev.lock()
        .unwrap()
        .requests
        .iter()
        .map(|m| m.to_bytes())
        .collect()
}

#[test]
fn apt_home_move_and_move_complete() {
    let (mut stage, dev) = apt_stage(FakeApt::new());
    assert_eq!(stage.info().unwrap().model, "KDC101");
    stage.home(0, Duration::from_secs(1)).unwrap();
    stage.move_absolute(0, 10.0).unwrap();
    let at = stage.wait_move_complete(0, Duration::from_secs(1)).unwrap();
    assert_eq!(at, 345_550.0 / KDC_COUNTS);
    assert_eq!(dev.lock().unwrap().channels[&1].position, 345_550);
    stage.move_relative(0, -1.0).unwrap();
    stage.wait_move_complete(0, Duration::from_secs(1)).unwrap();
    assert_eq!(dev.lock().unwrap().channels[&1].position, 345_550 - 34_555);
    stage.stop(0).unwrap();
    assert_eq!(
        apt_wire(&dev),
        vec![
            h("05 00 00 00 50 01"),
            h("43 04 01 00 50 01"),
            h("53 04 06 00 D0 01 01 00 CE 45 05 00"),
            h("90 04 01 00 50 01"),
            apt::move_relative(1, -34_555).to_bytes(),
            h("65 04 01 01 50 01"),
        ]
    );
}

#[test]
fn apt_soft_limits_checked_before_sending() {
    let (mut stage, dev) = apt_stage(FakeApt::new());
    let n = dev.lock().unwrap().requests.len();
    assert_eq!(
        stage.move_absolute(0, 60.0).unwrap_err(),
        Error::out_of_range("stage axis 0 target (mm)", 60.0, 0.0, 50.0)
    );
    assert_eq!(
        stage.move_relative(0, -0.5).unwrap_err(),
        Error::out_of_range("stage axis 0 target (mm)", -0.5, 0.0, 50.0)
    );
    // Only the status request for the relative move went out.
    assert_eq!(apt_wire(&dev)[n..], [h("90 04 01 00 50 01")]);
    assert_eq!(
        stage.move_absolute(1, 1.0).unwrap_err(),
        Error::out_of_range("stage axis", 1.0, 0.0, 0.0)
    );
}

#[test]
fn apt_completion_during_another_request_is_not_lost() {
    let (mut stage, _dev) = apt_stage(FakeApt::new());
    stage.move_absolute(0, 5.0).unwrap();
    // The MOVE_COMPLETED arrives before the status reply.
    let pos = stage.position(0).unwrap();
    assert_eq!(
        pos,
        f64::from(Scale::kdc101(KDC_COUNTS).to_counts(5.0).unwrap()) / KDC_COUNTS
    );
    assert_eq!(
        stage
            .wait_move_complete(0, Duration::from_millis(10))
            .unwrap(),
        pos
    );
}

#[test]
fn apt_faults() {
    let (mut stage, dev) = apt_stage(FakeApt::new());
    dev.lock().unwrap().faults.push_back(Fault::DropReply);
    stage.move_absolute(0, 1.0).unwrap();
    assert_eq!(
        stage
            .wait_move_complete(0, Duration::from_millis(20))
            .unwrap_err(),
        Error::Timeout {
            waited_ms: 20,
            attempts: 1
        }
    );
    // A dropped status reply is retried.
    dev.lock().unwrap().faults.push_back(Fault::DropReply);
    assert_eq!(stage.position(0).unwrap(), 34_555.0 / KDC_COUNTS);
    dev.lock().unwrap().faults.push_back(Fault::Disconnect);
    assert_eq!(
        stage.position(0).unwrap_err(),
        Error::Disconnected {
            reason: "fake cable unplugged".into()
        }
    );
}

// ------------------------------------------------------------------------------ Zaber

fn zaber(fake: FakeZaber) -> (ZaberStage, Handle<FakeZaber>) {
    let (link, dev) = fake_serial(fake);
    let axes = (1..=2)
        .map(|axis| ZaberAxis {
            device: 1,
            axis,
            counts_per_mm: 20_000.0,
            limits: SoftLimits {
                min_mm: 0.0,
                max_mm: 25.0,
            },
        })
        .collect();
    let policy = RetryPolicy {
        timeout: Duration::from_millis(100),
        attempts: 3,
    };
    let mut s = ZaberStage::connect(Box::new(link), axes, policy).unwrap();
    s.poll_interval = Duration::ZERO;
    (s, dev)
}

fn zaber_sent(dev: &Handle<FakeZaber>) -> Vec<String> {
    dev.lock()
        .unwrap()
        .requests
        .iter()
        .map(|c| String::from_utf8(c.to_bytes()).unwrap())
        .collect()
}

#[test]
fn zaber_home_move_wait() {
    let (mut stage, dev) = zaber(FakeZaber::new(2));
    stage.home(1, Duration::from_secs(1)).unwrap();
    stage.move_absolute(1, 10.0).unwrap();
    assert_eq!(
        stage.wait_move_complete(1, Duration::from_secs(1)).unwrap(),
        10.0
    );
    assert_eq!(dev.lock().unwrap().axes[1].position, 200_000);
    assert_eq!(
        zaber_sent(&dev),
        [
            "/1 1\n",
            "/1 2\n",
            "/1 2 home\n",
            "/1 2\n",
            "/1 2\n",
            "/1 2\n",
            "/1 2 move abs 200000\n",
            "/1 2\n",
            "/1 2\n",
            "/1 2\n",
            "/1 2 get pos\n",
        ]
    );
    // Relative moves go out as absolute targets, so a resend cannot move twice.
    dev.lock()
        .unwrap()
        .faults
        .extend([Fault::Pass, Fault::DropReply]);
    stage.move_relative(1, -2.5).unwrap();
    assert_eq!(
        stage.wait_move_complete(1, Duration::from_secs(1)).unwrap(),
        7.5
    );
    let sent = zaber_sent(&dev);
    assert_eq!(
        sent[11..14],
        [
            "/1 2 get pos\n",
            "/1 2 move abs 150000\n",
            "/1 2 move abs 150000\n"
        ]
    );
}

#[test]
fn zaber_rejection_limits_and_faults() {
    let (mut stage, dev) = zaber(FakeZaber::new(2));
    assert_eq!(
        stage.command(0, "fly").unwrap_err(),
        Error::Rejected {
            reason: "Zaber rejected \"fly\": BADCOMMAND".into()
        }
    );
    let n = dev.lock().unwrap().requests.len();
    assert_eq!(
        stage.move_absolute(0, 30.0).unwrap_err(),
        Error::out_of_range("stage axis 0 target (mm)", 30.0, 0.0, 25.0)
    );
    assert_eq!(dev.lock().unwrap().requests.len(), n);
    dev.lock()
        .unwrap()
        .faults
        .extend([Fault::DropReply, Fault::CorruptReply]);
    assert_eq!(stage.position(0).unwrap(), 0.0);
    assert_eq!(dev.lock().unwrap().requests.len(), n + 3);
    dev.lock().unwrap().faults.extend([Fault::DropReply; 3]);
    assert_eq!(
        stage.position(0).unwrap_err(),
        Error::Timeout {
            waited_ms: 100,
            attempts: 3
        }
    );
}

// --------------------------------------------------------- stage scales and read-back (issue 13)

fn apt_axis(scale: Scale) -> AptAxis {
    AptAxis {
        dest: apt::USB_UNIT,
        channel: 1,
        scale,
        limits: SoftLimits {
            min_mm: 0.0,
            max_mm: 50.0,
        },
    }
}

const POLICY: RetryPolicy = RetryPolicy {
    timeout: Duration::from_millis(100),
    attempts: 3,
};

#[test]
fn an_implausible_apt_scale_is_refused_before_anything_is_sent() {
    for (scale, name) in [
        (Scale::kdc101(0.0), "KDC101"),
        (Scale::kdc101(f64::NAN), "KDC101"),
        (Scale::kdc101(-34_554.96), "KDC101"),
        // counts per micrometre and per metre: unit slips.
        (Scale::kdc101(34.554_96), "KDC101"),
        (Scale::kdc101(34_554_960.0), "KDC101"),
        (Scale::kst101(0.0), "KST101"),
        (Scale::kst101(1e9), "KST101"),
    ] {
        let (link, dev) = fake_serial(FakeApt::new());
        let e = AptStage::connect(Box::new(link), vec![apt_axis(scale)], POLICY).unwrap_err();
        assert!(
            matches!(e, Error::OutOfRange { .. }) && e.to_string().contains(name),
            "{scale:?}: {e}"
        );
        assert!(e.to_string().contains("counts/mm"), "{e}");
        assert!(dev.lock().unwrap().requests.is_empty(), "{scale:?}: sent");
        assert!(scale.check().is_err());
    }
    // Every documented scale is plausible (docs/protocols.md B.8; KST101 with ZST actuators).
    for scale in [
        Scale::kdc101(34_554.96),
        Scale::kdc101(34_304.0),
        Scale::kdc101(24_600.0),
        Scale::kst101(409_600.0),
        Scale::kst101(25_600.0),
        Scale::kst101(2_008_645.63),
    ] {
        scale.check().unwrap();
    }
}

#[test]
fn an_implausible_zaber_scale_is_refused_before_anything_is_sent() {
    for cpm in [0.0, f64::NAN, f64::INFINITY, -20_997.375, 1e12] {
        let (link, dev) = fake_serial(FakeZaber::new(1));
        let axis = ZaberAxis {
            device: 1,
            axis: 1,
            counts_per_mm: cpm,
            limits: SoftLimits {
                min_mm: 0.0,
                max_mm: 25.0,
            },
        };
        let e = ZaberStage::connect(Box::new(link), vec![axis], POLICY).unwrap_err();
        assert!(
            matches!(e, Error::OutOfRange { .. }) && e.to_string().contains("Zaber"),
            "{cpm}: {e}"
        );
        assert!(dev.lock().unwrap().requests.is_empty(), "{cpm}: sent");
    }
}

#[test]
fn an_apt_move_that_stops_short_is_an_error_naming_reached_and_commanded() {
    let mut fake = FakeApt::new();
    // A hardware limit switch at 10 mm.
    fake.max_position = Some(345_550);
    let (mut stage, dev) = apt_stage(fake);
    stage.move_absolute(0, 5.0).unwrap();
    stage.wait_move_complete(0, Duration::from_secs(1)).unwrap();
    stage.move_absolute(0, 20.0).unwrap();
    let e = stage
        .wait_move_complete(0, Duration::from_secs(1))
        .unwrap_err();
    let Error::MissedTarget {
        axis,
        reached_mm,
        target_mm,
        tolerance_mm,
    } = e
    else {
        panic!("{e}");
    };
    assert_eq!(axis, 0);
    assert_eq!(reached_mm, 345_550.0 / KDC_COUNTS);
    assert_eq!(target_mm, 691_099.0 / KDC_COUNTS);
    // Two counts are 58 nm on a Z8; the floor of 5 um applies.
    assert_eq!(tolerance_mm, 0.005);
    assert_eq!(
        e.to_string(),
        "stage axis 0 reached 10.0000 mm, commanded 20.0000 mm (tolerance 0.005 mm)"
    );
    assert_eq!(dev.lock().unwrap().channels[&1].position, 345_550);
    // A move within the tolerance is fine.
    dev.lock().unwrap().max_position = None;
    stage.move_absolute(0, 12.0).unwrap();
    assert_eq!(
        stage.wait_move_complete(0, Duration::from_secs(1)).unwrap(),
        f64::from(Scale::kdc101(KDC_COUNTS).to_counts(12.0).unwrap()) / KDC_COUNTS
    );
}

#[test]
fn a_zaber_move_that_stops_short_is_an_error_naming_reached_and_commanded() {
    let mut fake = FakeZaber::new(2);
    fake.max_position = Some(100_000);
    let (mut stage, _dev) = zaber(fake);
    stage.move_absolute(1, 20.0).unwrap();
    let e = stage
        .wait_move_complete(1, Duration::from_secs(1))
        .unwrap_err();
    assert_eq!(
        e,
        Error::MissedTarget {
            axis: 1,
            reached_mm: 5.0,
            target_mm: 20.0,
            tolerance_mm: 0.005
        }
    );
    assert!(
        e.to_string()
            .contains("reached 5.0000 mm, commanded 20.0000 mm"),
        "{e}"
    );
    stage.move_relative(1, -1.0).unwrap();
    assert_eq!(
        stage.wait_move_complete(1, Duration::from_secs(1)).unwrap(),
        4.0
    );
}

#[test]
fn the_position_tolerance_is_two_counts_or_five_micrometres() {
    assert_eq!(position_tolerance_mm(34_554.96), 0.005);
    assert_eq!(position_tolerance_mm(100.0), 0.02);
    assert!(check_reached(0, f64::NAN, 1.0, 0.005).is_err());
    assert!(check_reached(0, 1.004, 1.0, 0.005).is_ok());
    assert!(check_reached(0, 1.006, 1.0, 0.005).is_err());
}

// ------------------------------------------------------------------------------ SPAD

fn frame_bytes(fmt: &FrameFormat, count: u32, pixel: usize, code: u16) -> Vec<u8> {
    let mut f = Frame::empty();
    f.pixels[pixel] = code;
    f.footer = Some(Footer {
        frame_count: count,
        ..Footer::default()
    });
    let mut v = Vec::new();
    f.encode(fmt, &mut v);
    v
}

fn spad(script: &UsbScript, fmt: FrameFormat) -> SpadUsb {
    script
        .expect_write(
            EP_OUT,
            &Control::SetFormat {
                packing: fmt.packing,
                footer: fmt.footer,
            }
            .to_bytes(),
        )
        .expect_write(EP_OUT, &Control::SetRows(fmt.rows).to_bytes());
    SpadUsb::connect(Box::new(script.link()), fmt).unwrap()
}

#[test]
fn spad_stream_counts_dropped_frames_and_reports_disconnect() {
    let fmt = FrameFormat::FULL16;
    let script = UsbScript::new();
    let mut cam = spad(&script, fmt);
    script
        .expect_write(EP_OUT, &h("41 50 01 00 01 00 00 00"))
        .expect_write(EP_OUT, &h("41 50 02 00 0A 00 00 00"))
        .expect_write(EP_OUT, &h("41 50 10 00 00 00 00 00"))
        .expect_read(EP_IN, Ok(frame_bytes(&fmt, 7, 0, 1)))
        .expect_read(EP_IN, Ok(frame_bytes(&fmt, 8, 33, 1023)))
        .expect_read(EP_IN, Ok(frame_bytes(&fmt, 11, 1023, 5)))
        .expect_read(
            EP_IN,
            Err(Error::Timeout {
                waited_ms: 5,
                attempts: 1,
            }),
        );
    cam.set_mode(Mode::Timing).unwrap();
    cam.set_exposure(Duration::from_micros(10)).unwrap();
    cam.start().unwrap();
    let frames = cam.next_frames(4, Duration::from_millis(5)).unwrap();
    assert_eq!(frames.len(), 3);
    assert_eq!(frames[1].pixels[33], 1023);
    assert_eq!(frames[2].pixels[1023], 5);
    assert_eq!(frames[2].footer.unwrap().frame_count, 11);
    // 8 -> 11: frames 9 and 10 were lost.
    assert_eq!(cam.dropped_frames(), 2);
    let unplugged = Error::Disconnected {
        reason: "no such device".into(),
    };
    script
        .expect_read(EP_IN, Ok(frame_bytes(&fmt, 12, 0, 9)))
        .expect_read(EP_IN, Err(unplugged.clone()));
    assert_eq!(
        cam.next_frames(1, Duration::from_millis(5)).unwrap().len(),
        1
    );
    assert_eq!(
        cam.next_frames(1, Duration::from_millis(5)).unwrap_err(),
        unplugged
    );
    assert_eq!(
        cam.next_frames(1, Duration::from_millis(5)).unwrap_err(),
        Error::Unsupported {
            what: "reading frames while not streaming; start first".into()
        }
    );
    assert_eq!(script.remaining(), 0);
}

#[test]
fn spad_roi_and_bad_frames() {
    let fmt = FrameFormat {
        packing: Packing::Bits8,
        rows: RowMask::ALL,
        footer: true,
    };
    let script = UsbScript::new();
    let mut cam = spad(&script, fmt);
    assert_eq!(
        cam.set_roi(RowMask::rows(0, 8)).unwrap_err(),
        Error::Unsupported {
            what: "ROI rows 0x000000FF: need at least one row in 0-15 and one in 16-31".into()
        }
    );
    let roi = RowMask::rows(12, 8);
    script
        .expect_write(EP_OUT, &Control::SetRows(roi).to_bytes())
        .expect_write(EP_OUT, &Control::Start.to_bytes())
        .expect_read(EP_IN, Ok(vec![0; 10]));
    cam.set_roi(roi).unwrap();
    assert_eq!(cam.format().frame_len(), 8 * 32 + 16);
    cam.start().unwrap();
    assert_eq!(
        cam.next_frames(1, Duration::from_millis(5)).unwrap_err(),
        Error::protocol("SPAD frame is 10 bytes, the format needs 272", &[0; 10])
    );
    assert_eq!(
        cam.set_mode(Mode::Counting).unwrap_err(),
        Error::Unsupported {
            what: "changing the mode while streaming; stop first".into()
        }
    );
    assert_eq!(script.remaining(), 0);
}

// ------------------------------------------------------------------------------ LMM5

#[test]
fn lmm5_transmission_shutter_and_drop_closes_shutter() {
    let script = HidScript::new();
    script.expect(&h("00 14"), Ok(h("14 01 1E")));
    let mut lmm5 = Lmm5::connect(Box::new(script.link()), vec![488.0, 561.0]).unwrap();
    assert_eq!(
        lmm5.firmware(),
        Lmm5Firmware {
            major: 1,
            minor: 30
        }
    );
    script
        .expect(&h("00 04 01 01 F4"), Ok(h("04 00 00")))
        .expect(&h("00 01 01"), Ok(h("01")))
        .expect(&Lmm5Command::SetShutter(false).to_report(), Ok(h("01")));
    lmm5.set_wavelength(1, 561.0).unwrap();
    assert_eq!(
        lmm5.set_wavelength(1, 600.0).unwrap_err(),
        Error::Unsupported {
            what: "LMM5 line 1 is fixed at 561 nm, cannot tune to 600 nm".into()
        }
    );
    lmm5.set_amplitude(1, 50.0).unwrap();
    lmm5.set_rf(true).unwrap();
    assert_eq!(
        lmm5.set_amplitude(2, 1.0).unwrap_err(),
        Error::out_of_range("LMM5 line", 2.0, 0.0, 1.0)
    );
    drop(lmm5);
    assert_eq!(script.remaining(), 0);
}

// ------------------------------------------------------------------------------ pty

/// The real serial transport against the SuperK model on a pseudo-terminal.
#[cfg(all(unix, feature = "serial"))]
#[test]
fn superk_over_a_pty_end_to_end() {
    use allphotons_drivers::testing::serve_on_pty;
    let dev = std::sync::Arc::new(std::sync::Mutex::new(FakeSuperK::new()));
    let (server, link) = serve_on_pty(dev.clone()).unwrap();
    assert!(server.path.starts_with("/dev/"));
    let mut laser = SuperK::connect(Box::new(link), SuperKConfig::default()).unwrap();
    assert_eq!(
        dev.lock().unwrap().register(0x0F, superk::WATCHDOG),
        Some(vec![3u8])
    );
    laser.set_wavelength(0, 628.0).unwrap();
    dev.lock().unwrap().faults.push_back(Fault::CorruptReply);
    laser.set_power(25.0).unwrap();
    laser.set_emission(true).unwrap();
    assert!(dev.lock().unwrap().emission());
    assert_eq!(laser.power().unwrap(), 25.0);
    drop(laser);
    let d = dev.lock().unwrap();
    assert!(!d.emission());
    assert_eq!(
        d.register(0x10, 0x90),
        Some(628_000u32.to_le_bytes().to_vec())
    );
    drop(d);
    drop(server);
}

/// A pty whose device end disappears mid-session reads as `Disconnected`.
#[cfg(all(unix, feature = "serial"))]
#[test]
fn superk_pty_unplugged_is_disconnected() {
    use allphotons_drivers::testing::serve_on_pty;
    let dev = std::sync::Arc::new(std::sync::Mutex::new(FakeSuperK::new()));
    let (_server, link) = serve_on_pty(dev.clone()).unwrap();
    let mut laser = SuperK::connect(Box::new(link), SuperKConfig::default()).unwrap();
    laser.set_emission(true).unwrap();
    dev.lock().unwrap().faults.push_back(Fault::Disconnect);
    let e = laser.status().unwrap_err();
    assert!(matches!(e, Error::Disconnected { .. }), "{e:?}");
    // The watchdog armed on connect switches emission off on the device's own clock.
    dev.lock().unwrap().advance(Duration::from_secs(4));
    assert!(!dev.lock().unwrap().emission());
}

#[cfg(feature = "usb")]
#[test]
fn usb_listing_never_panics_without_usb_access() {
    use allphotons_drivers::transport::usb;
    match usb::list() {
        Ok(_) => {}
        Err(Error::Unavailable { what }) => {
            assert!(what.starts_with("no USB devices available"), "{what}")
        }
        Err(e) => panic!("unexpected error {e}"),
    }
}
