//! The real serial drivers against the pty emulators, end to end: the driver opens the pty's
//! path through the real serial transport like any port.
//!
//! pty pair creation is not thread-safe (serialport's note), and every test here runs a
//! serving thread and a driver against each other: the tests take one lock, so they run one
//! at a time whatever the test harness's thread count.

use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

use allphotons_drivers::codec::apt::Scale;
use allphotons_drivers::codec::RetryPolicy;
use allphotons_drivers::device::apt::{AptAxis, AptStage};
use allphotons_drivers::device::superk::{SuperK, SuperKConfig};
use allphotons_drivers::device::zaber::{ZaberAxis, ZaberStage};
use allphotons_drivers::device::{Aotf, Interlock, Laser, SoftLimits, Stage};
use allphotons_drivers::transport::serial::SerialPortLink;
use allphotons_drivers::Error;
use allphotons_sim_devices::emu::apt::{self as apt_emu, AptConfig, AptEmulator};
use allphotons_sim_devices::emu::nkt::{NktConfig, SuperKEmulator};
use allphotons_sim_devices::emu::stage::{StageModel, StageModelConfig};
use allphotons_sim_devices::emu::zaber::{ZaberConfig, ZaberEmulator};
use allphotons_sim_devices::emu::{Emulator, Fault, Faults};
use allphotons_sim_devices::rig::{SimOptics, SourceConfig};

static PTY: Mutex<()> = Mutex::new(());

fn serial() -> MutexGuard<'static, ()> {
    PTY.lock().unwrap_or_else(|p| p.into_inner())
}

/// Waits (at most 10 s) until `cond` holds; the emulator's clock is real time.
fn eventually(what: &str, mut cond: impl FnMut() -> bool) {
    let deadline = Instant::now() + Duration::from_secs(10);
    while !cond() {
        assert!(Instant::now() < deadline, "never happened: {what}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn nkt(faults: &Faults) -> (Emulator, SimOptics) {
    let optics = SimOptics::new(SourceConfig::default());
    let emu = SuperKEmulator::new(NktConfig::default(), optics.clone(), faults.clone());
    (Emulator::spawn(emu).unwrap(), optics)
}

/// Per-attempt wait of the tests' drivers: long enough that a busy machine never makes an
/// answered request look lost (the exact resend counts below depend on it).
const ATTEMPT: Duration = Duration::from_millis(300);

fn superk(emu: &Emulator, watchdog_s: u8) -> SuperK {
    let link = SerialPortLink::open_nkt(emu.path()).unwrap();
    let cfg = SuperKConfig {
        watchdog_s,
        policy: RetryPolicy {
            timeout: ATTEMPT,
            attempts: 5,
        },
        ..SuperKConfig::default()
    };
    SuperK::connect(Box::new(link), cfg).unwrap()
}

#[test]
fn superk_sets_power_wavelength_amplitude_and_switches_emission() {
    let _g = serial();
    let faults = Faults::none();
    let (emu, optics) = nkt(&faults);
    let mut sk = superk(&emu, 3);
    assert_eq!(
        optics.snapshot().watchdog,
        Duration::from_secs(3),
        "armed on connect"
    );
    assert_eq!(sk.crystal_range_nm(), Some((500.0, 900.0)));
    sk.set_power(40.0).unwrap();
    sk.set_wavelength(0, 628.0).unwrap();
    sk.set_amplitude(0, 80.0).unwrap();
    sk.set_rf(true).unwrap();
    let s = optics.snapshot();
    assert_eq!(
        (s.power_percent, s.wavelength_nm, s.amplitude_percent, s.rf),
        (40.0, 628.0, 80.0, true)
    );
    assert_eq!(sk.power().unwrap(), 40.0);
    assert!(!s.emission);
    sk.set_emission(true).unwrap();
    assert!(optics.emission());
    let st = sk.status().unwrap();
    assert!(st.emission);
    assert_eq!(st.interlock, Interlock::Ok);
    sk.set_emission(false).unwrap();
    assert!(!sk.status().unwrap().emission);
    assert!(!optics.emission());
    // Out of the crystal's range: refused by the driver, nothing sent.
    let before = emu.traffic().received;
    assert!(matches!(
        sk.set_wavelength(0, 950.0),
        Err(Error::OutOfRange { .. })
    ));
    assert_eq!(emu.traffic().received, before);
    sk.set_emission(true).unwrap();
    drop(sk);
    let s = optics.snapshot();
    assert!(
        !s.emission && !s.rf,
        "dropping the driver switches emission and RF off"
    );
    assert_eq!(s.emission_on_count, 2);
}

#[test]
fn superk_interlock_open_refuses_emission_over_the_pty() {
    let _g = serial();
    let (emu, optics) = nkt(&Faults::none());
    let mut sk = superk(&emu, 3);
    optics.set_interlock(Interlock::Open {
        reason: "door switch open".into(),
    });
    let e = sk.set_emission(true).unwrap_err();
    assert_eq!(
        e,
        Error::Interlock {
            state: "open: door switch open (code 2)".into()
        }
    );
    assert_eq!(optics.snapshot().emission_on_count, 0);
}

#[test]
fn superk_retries_a_dropped_a_corrupted_and_a_busy_reply() {
    let _g = serial();
    let faults = Faults::none();
    let (emu, optics) = nkt(&faults);
    let mut sk = superk(&emu, 3);
    for fault in [Fault::DropReply, Fault::CorruptReply, Fault::Busy] {
        let n = faults.requests();
        faults.next(fault);
        sk.set_power(25.0).unwrap();
        // set_power is one WRITE: the fault hit it, the resend succeeded.
        assert_eq!(faults.requests(), n + 2, "{fault}: one resend");
        assert_eq!(faults.applied().last(), Some(&(n + 1, fault)));
    }
    assert_eq!(optics.power_percent(), 25.0);
    // Busy on every attempt (5): Busy, and the driver keeps the link.
    for _ in 0..5 {
        faults.next(Fault::Busy);
    }
    assert_eq!(sk.set_power(30.0), Err(Error::Busy { attempts: 5 }));
    assert_eq!(optics.power_percent(), 25.0);
    sk.set_emission(true).unwrap();
    drop(sk);
    assert!(!optics.emission());
    drop(emu);
}

#[test]
fn superk_stall_gives_timeout_and_the_watchdog_switches_emission_off() {
    let _g = serial();
    let faults = Faults::none();
    let (emu, optics) = nkt(&faults);
    let mut sk = superk(&emu, 1);
    sk.set_emission(true).unwrap();
    faults.next(Fault::Stall(Duration::from_secs(3)));
    // 5 attempts x 300 ms, all inside the stall; the driver's emission-off is lost too.
    assert_eq!(
        sk.status().unwrap_err(),
        Error::Timeout {
            waited_ms: 300,
            attempts: 5
        }
    );
    // Later calls fail fast with the same error: the link counts as lost.
    assert!(matches!(sk.power(), Err(Error::Timeout { .. })));
    eventually("the watchdog switches emission off", || !optics.emission());
    let s = optics.snapshot();
    assert_eq!(s.watchdog_trips, 1);
    assert_eq!(emu.stalls(), 1);
}

#[test]
fn superk_disconnect_while_emitting_is_disconnected_and_the_watchdog_ends_emission() {
    let _g = serial();
    let faults = Faults::none();
    let (emu, optics) = nkt(&faults);
    let mut sk = superk(&emu, 1);
    sk.set_emission(true).unwrap();
    faults.next(Fault::Disconnect);
    let e = sk.status().unwrap_err();
    assert!(e.is_disconnect(), "{e}");
    assert!(emu.disconnected());
    assert!(
        !std::path::Path::new(emu.path()).exists(),
        "the pty is gone"
    );
    eventually("the watchdog switches emission off", || !optics.emission());
    assert_eq!(optics.snapshot().watchdog_trips, 1);
}

#[test]
fn faults_planned_by_request_number_hit_those_requests() {
    let _g = serial();
    // connect: module type (1), watchdog write (2, reply dropped; resent as 3), read back
    // (4, reply corrupted; resent as 5), crystal min (6) and max (7).
    let faults = Faults::parse("drop@2,corrupt@4").unwrap();
    let (emu, optics) = nkt(&faults);
    let sk = superk(&emu, 2);
    assert_eq!(
        faults.applied(),
        vec![(2, Fault::DropReply), (4, Fault::CorruptReply)]
    );
    assert_eq!(faults.requests(), 7, "two resends");
    assert_eq!(optics.snapshot().watchdog, Duration::from_secs(2));
    drop(sk);
}

fn apt_rig(faults: &Faults) -> (Emulator, StageModel) {
    let stage = StageModel::new(StageModelConfig {
        velocity_mm_s: 20.0,
        ..StageModelConfig::default()
    });
    let emu = AptEmulator::new(AptConfig::default(), stage.clone(), faults.clone());
    (Emulator::spawn(emu).unwrap(), stage)
}

fn apt_driver(emu: &Emulator) -> AptStage {
    let link = SerialPortLink::open_apt(emu.path()).unwrap();
    let axes = (0..2)
        .map(|i| AptAxis {
            dest: apt_emu::address(2, i),
            channel: 1,
            scale: Scale::kdc101(34_554.96),
            limits: SoftLimits {
                min_mm: 0.0,
                max_mm: 45.0,
            },
        })
        .collect();
    let policy = RetryPolicy {
        timeout: ATTEMPT,
        attempts: 3,
    };
    AptStage::connect(Box::new(link), axes, policy).unwrap()
}

const WAIT: Duration = Duration::from_secs(5);

#[test]
fn apt_homes_and_moves_both_axes_with_move_complete() {
    let _g = serial();
    let (emu, stage) = apt_rig(&Faults::none());
    let mut st = apt_driver(&emu);
    assert_eq!(st.info().map(|i| i.model.as_str()), Some("BBD202"));
    st.home(0, WAIT).unwrap();
    st.home(1, WAIT).unwrap();
    assert!(stage.homed(0).unwrap() && stage.homed(1).unwrap());
    assert_eq!(st.position(0).unwrap(), 0.0);
    st.move_absolute(0, 12.5).unwrap();
    st.move_absolute(1, 3.0).unwrap();
    // 12.5 mm = 431 937 counts; the long MOVE_COMPLETED carries the position.
    let x = st.wait_move_complete(0, WAIT).unwrap();
    let y = st.wait_move_complete(1, WAIT).unwrap();
    assert_eq!(x, 431_937.0 / 34_554.96);
    assert_eq!(y, 103_665.0 / 34_554.96);
    assert!(
        (stage.position_mm(0, Duration::from_secs(3600)).unwrap() - 12.5).abs() < 1.0 / 34_554.96
    );
    st.move_relative(0, -2.5).unwrap();
    assert!((st.wait_move_complete(0, WAIT).unwrap() - 10.0).abs() < 1e-4);
    // Soft limits: refused before anything is sent.
    let sent = emu.traffic().received;
    assert!(matches!(
        st.move_absolute(1, 46.0),
        Err(Error::OutOfRange { .. })
    ));
    assert_eq!(emu.traffic().received, sent);
}

#[test]
fn apt_faults_give_timeout_retry_rejection_and_disconnect() {
    let _g = serial();
    let faults = Faults::none();
    let (emu, stage) = apt_rig(&faults);
    let mut st = apt_driver(&emu);
    // A lost MOVE_COMPLETED: waiting for it times out, the stage got there all the same.
    faults.next(Fault::DropReply);
    st.move_absolute(0, 1.0).unwrap();
    let e = st
        .wait_move_complete(0, Duration::from_millis(800))
        .unwrap_err();
    assert_eq!(
        e,
        Error::Timeout {
            waited_ms: 800,
            attempts: 1
        }
    );
    assert!((st.position(0).unwrap() - 1.0).abs() < 1e-4);
    // A damaged status reply: resent, answered.
    faults.next(Fault::CorruptReply);
    let n = faults.requests();
    assert!((st.position(0).unwrap() - 1.0).abs() < 1e-4);
    assert_eq!(faults.requests(), n + 2);
    // Busy (an error report): rejected, nothing moved.
    faults.next(Fault::Busy);
    let e = st.position(1).unwrap_err();
    assert!(matches!(e, Error::Rejected { .. }), "{e}");
    // Stall: the status request times out after every attempt.
    faults.next(Fault::Stall(Duration::from_secs(2)));
    assert_eq!(
        st.position(1).unwrap_err(),
        Error::Timeout {
            waited_ms: 300,
            attempts: 3
        }
    );
    eventually("the stall ends", || {
        std::thread::sleep(Duration::from_millis(100));
        st.position(1).is_ok()
    });
    faults.next(Fault::Disconnect);
    let e = st.position(0).unwrap_err();
    assert!(e.is_disconnect(), "{e}");
    assert_eq!(stage.position_mm(1, Duration::ZERO).unwrap(), 5.0);
}

fn zaber_rig(faults: &Faults) -> (Emulator, StageModel, ZaberStage) {
    let stage = StageModel::new(StageModelConfig {
        velocity_mm_s: 25.0,
        ..StageModelConfig::default()
    });
    let emu = ZaberEmulator::new(ZaberConfig::default(), stage.clone(), faults.clone());
    let emu = Emulator::spawn(emu).unwrap();
    let link = SerialPortLink::open_zaber(emu.path()).unwrap();
    let axes = (1..=2)
        .map(|a| ZaberAxis {
            device: 1,
            axis: a,
            counts_per_mm: 20_997.375,
            limits: SoftLimits {
                min_mm: 0.0,
                max_mm: 45.0,
            },
        })
        .collect();
    let policy = RetryPolicy {
        timeout: ATTEMPT,
        attempts: 3,
    };
    let drv = ZaberStage::connect(Box::new(link), axes, policy).unwrap();
    (emu, stage, drv)
}

#[test]
fn zaber_homes_and_moves_with_completion_by_polling() {
    let _g = serial();
    let (_emu, stage, mut z) = zaber_rig(&Faults::none());
    z.home(0, WAIT).unwrap();
    assert!(stage.homed(0).unwrap());
    assert!(!stage.homed(1).unwrap());
    z.move_absolute(0, 20.0).unwrap();
    // 20 mm = 419 947.5 -> 419 948 microsteps.
    assert_eq!(
        z.wait_move_complete(0, WAIT).unwrap(),
        419_948.0 / 20_997.375
    );
    assert_eq!(z.position_counts(0).unwrap(), 419_948);
    z.move_relative(1, 2.0).unwrap();
    let y = z.wait_move_complete(1, WAIT).unwrap();
    assert!((y - 7.0).abs() < 1e-4, "{y}");
}

#[test]
fn zaber_faults_give_retries_busy_timeout_and_disconnect() {
    let _g = serial();
    let faults = Faults::none();
    let (emu, _stage, mut z) = zaber_rig(&faults);
    for fault in [Fault::DropReply, Fault::CorruptReply, Fault::Busy] {
        let n = faults.requests();
        faults.next(fault);
        assert_eq!(z.position_counts(1).unwrap(), 104_987, "{fault}");
        assert_eq!(faults.requests(), n + 2, "{fault}: one resend");
    }
    for _ in 0..3 {
        faults.next(Fault::Busy);
    }
    assert_eq!(z.position_counts(1), Err(Error::Busy { attempts: 3 }));
    faults.next(Fault::Stall(Duration::from_secs(2)));
    assert_eq!(
        z.position_counts(1),
        Err(Error::Timeout {
            waited_ms: 300,
            attempts: 3
        })
    );
    eventually("the stall ends", || {
        std::thread::sleep(Duration::from_millis(100));
        z.position_counts(1).is_ok()
    });
    faults.next(Fault::Disconnect);
    let e = z.position_counts(0).unwrap_err();
    assert!(e.is_disconnect(), "{e}");
    assert!(emu.disconnected());
}
