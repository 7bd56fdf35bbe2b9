//! The USB camera (`driver = "spad-usb"`) and the HID combiner (`driver = "lmm5"`) through the
//! daemon: rig.toml parsed, the devices opened by `allphotons_engine::rig::open_devices` (the
//! function `allphotons serve` calls) on emulated USB / HID buses, driven by the service's
//! controller. The emulated devices are the real protocols (the SPAD frame format and control
//! packets, the LMM5 HID commands) spoken by the real drivers; a plug pulls them out mid-run and
//! puts them back at a new bus address, as a cable would.

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::SyncSender;
use std::sync::Arc;
use std::time::{Duration, Instant};

use allphotons_config::{parse_rig, RigConfig};
use allphotons_drivers::codec::spad::Mode;
use allphotons_drivers::link::{HidLink, UsbLink};
use allphotons_engine::acquire::sim::{sim_rig, LiveRecon, SimRig, SimTemplate};
use allphotons_engine::acquire::Request;
use allphotons_engine::rig::{open_devices, Buses, RigDevices};
use allphotons_engine::scatter_setup::ReconModel;
use allphotons_runstore::{RunState, RunStore};
use allphotons_service::controller::{
    spawn, Command, Parts, Published, Status, QUEUE, RECONNECT_EVERY,
};
use allphotons_sim_devices::emu::lmm5::{Lmm5Emulator, Lmm5State};
use allphotons_sim_devices::emu::nkt::{NktConfig, SuperKEmulator};
use allphotons_sim_devices::emu::plug::{
    EmptyBus, EmulatedHidBus, EmulatedUsbBus, Identity, Plug, BUS, FIRST_ADDRESS,
};
use allphotons_sim_devices::emu::spad_usb::SpadUsbEmulator;
use allphotons_sim_devices::emu::{Emulator, Faults};
use allphotons_sim_devices::rig::{SimOptics, SourceConfig};
use tokio::sync::oneshot;

const CAMERA: Identity = Identity {
    vid: 0x1209,
    pid: 0x0001,
    serial: String::new(),
    what: "SPAD camera",
};

fn rig(text: &str) -> RigConfig {
    parse_rig(text, Path::new("usb-rig.toml")).unwrap_or_else(|e| panic!("{e}"))
}

/// The simulated rig for `config` (its scene, store and, for a sim camera, the camera).
fn sim(config: &RigConfig, store: &Path) -> (SimRig, SimTemplate) {
    sim_rig(
        config,
        1,
        ReconModel::default(),
        LiveRecon::Off,
        store.to_owned(),
    )
    .unwrap()
}

/// A USB bus with the simulated camera behind the SPAD frame format on it, serial `serial`.
fn camera_bus(sim: &SimRig, serial: &str) -> (Arc<EmulatedUsbBus>, Plug) {
    let (spec, optics, faults) = (
        sim.camera_spec.clone(),
        sim.optics.clone(),
        sim.faults.clone(),
    );
    let opens = AtomicU64::new(0);
    let bus = EmulatedUsbBus::new(
        Identity {
            serial: serial.to_owned(),
            ..CAMERA
        },
        Box::new(move || {
            let n = opens.fetch_add(1, Ordering::SeqCst);
            let camera = spec.reopen(&optics, &faults, n).map_err(|e| {
                allphotons_drivers::Error::Unavailable {
                    what: e.to_string(),
                }
            })?;
            Ok(Box::new(SpadUsbEmulator::new(camera, Faults::default())) as Box<dyn UsbLink>)
        }),
    );
    let plug = bus.plug();
    (Arc::new(bus), plug)
}

/// The controller on `sim` with the opened hardware in place of the simulated devices.
fn controller(
    sim: SimRig,
    template: SimTemplate,
    devices: RigDevices,
    store: &Path,
) -> (SyncSender<Command>, Published, std::thread::JoinHandle<()>) {
    let mut rig = sim.rig;
    if let Some(camera) = devices.camera {
        rig.camera = camera;
    }
    if let Some(source) = devices.source {
        rig.source = source;
    }
    let parts = Parts {
        rig,
        rig_name: "usb-rig.toml".into(),
        setup: Box::new(move || template.setup().map_err(|e| e.to_string())),
        store_root: store.to_owned(),
        emission_probe: None,
        reopen_camera: devices.reopen_camera,
        reopen_source: devices.reopen_source,
        stage: None,
        scan: None,
        no_scan: "no stage".into(),
    };
    let (tx, rx) = std::sync::mpsc::sync_channel(QUEUE);
    let (published, thread) = spawn(parts, rx).unwrap();
    (tx, published, thread)
}

fn start(tx: &SyncSender<Command>, seconds: f64, wavelength_nm: f64) -> Result<String, String> {
    let (reply, answer) = oneshot::channel();
    tx.send(Command::Start {
        request: Box::new(Request {
            duration: Duration::from_secs_f64(seconds),
            photon_target: None,
            until: None,
            wavelength_nm,
            power_percent: 40.0,
            exposure: Duration::from_micros(50),
            mode: Mode::Timing,
            photon_mode: false,
        }),
        echo: serde_json::json!({}),
        reply,
    })
    .unwrap();
    answer
        .blocking_recv()
        .unwrap()
        .map(|s| s.run_id)
        .map_err(|e| e.message)
}

fn wait(published: &Published, what: &str, limit: Duration, pred: impl Fn(&Status) -> bool) {
    let t = Instant::now();
    loop {
        let s = published.status.borrow().clone();
        if pred(&s) {
            return;
        }
        assert!(t.elapsed() < limit, "{what}: {s:#?}");
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn state<'a>(s: &'a Status, role: &str) -> &'a str {
    s.devices.iter().find(|d| d.role == role).unwrap().state
}

fn shutdown(tx: &SyncSender<Command>, thread: std::thread::JoinHandle<()>) {
    let (reply, answer) = oneshot::channel();
    tx.send(Command::Shutdown {
        deadline: Instant::now() + Duration::from_secs(10),
        reply,
    })
    .unwrap();
    assert!(answer.blocking_recv().unwrap().finalized);
    thread.join().unwrap();
}

/// A camera named by id and serial: unplugged mid-run the run ends interrupted with every frame
/// the camera delivered in the store and the laser off; while it is out, starts are refused and
/// the reopen attempts find nothing; plugged back in (at a new address) it is found by its id
/// and the next run streams from it.
#[test]
fn a_spad_usb_camera_unplugged_mid_run_keeps_its_frames_and_is_found_again_when_replugged() {
    let tmp = tempfile::tempdir().unwrap();
    let store = tmp.path().join("runs");
    let config = rig(
        "[devices.spad]\ndriver = \"spad-usb\"\nid = \"1209:0001\"\nserial = \"EMU-7\"\n\
         [devices.laser]\ndriver = \"sim\"\n",
    );
    let (sim, template) = sim(&config, &store);
    let (usb, plug) = camera_bus(&sim, "EMU-7");
    // A second camera with the same id but another serial is not the one rig.toml names.
    let (other, _) = camera_bus(&sim, "EMU-8");
    let wrong = Buses {
        usb: other,
        hid: Arc::new(EmptyBus),
    };
    let e = open_devices(&config, &wrong, &sim.optics).unwrap_err();
    assert_eq!(
        format!("{e:#}"),
        "devices.spad: no USB device with id 1209:0001 serial EMU-7 found (emulated bus)"
    );
    let buses = Buses {
        usb,
        hid: Arc::new(EmptyBus),
    };
    let devices = open_devices(&config, &buses, &sim.optics).unwrap();
    assert_eq!(
        devices.camera.as_ref().unwrap().describe(),
        "SPAD 32x32 camera (USB bulk)"
    );
    assert_eq!(plug.opens(), 1);
    let optics = sim.optics.clone();
    let (tx, published, thread) = controller(sim, template, devices, &store);

    let run = start(&tx, 30.0, 628.0).unwrap();
    wait(
        &published,
        "frames streaming",
        Duration::from_secs(20),
        |s| s.acquisition.as_ref().is_some_and(|a| a.frames >= 500),
    );
    plug.unplug();
    wait(&published, "the run ending", Duration::from_secs(20), |s| {
        !s.acquiring
    });
    let s = published.status.borrow().clone();
    let a = s.acquisition.clone().unwrap();
    assert_eq!(a.run_id.as_deref(), Some(run.as_str()));
    assert_eq!(a.state, "interrupted", "{a:?}");
    assert!(a.frames >= 500, "{a:?}");
    assert_eq!(a.laser_emitting_after, Some(false));
    assert!(!optics.emission());
    // Every frame the status counted is in the store.
    let manifest = RunStore::new(&store).show(&run).unwrap();
    assert_eq!(manifest.state, RunState::Interrupted);
    assert_eq!(manifest.counters.frames, a.frames);
    assert!(manifest.counters.photons > 0);
    assert_eq!(state(&s, "camera"), "reconnecting");
    let refused = start(&tx, 1.0, 628.0).unwrap_err();
    assert!(refused.contains("the camera is disconnected"), "{refused}");
    // Out of its socket the reopen attempts find nothing.
    std::thread::sleep(RECONNECT_EVERY * 2 + Duration::from_millis(200));
    assert_eq!(plug.opens(), 1);
    assert_eq!(state(&published.status.borrow(), "camera"), "reconnecting");
    plug.plug_in();
    assert_eq!(plug.address(), FIRST_ADDRESS + 1);
    wait(&published, "the camera back", RECONNECT_EVERY * 5, |s| {
        state(s, "camera") == "ready"
    });
    assert_eq!(plug.opens(), 2);
    let again = start(&tx, 0.3, 628.0).unwrap();
    assert_ne!(again, run);
    wait(&published, "the second run", Duration::from_secs(20), |s| {
        !s.acquiring && s.acquisition.as_ref().and_then(|a| a.run_id.as_deref()) == Some(&again)
    });
    let a = published.status.borrow().acquisition.clone().unwrap();
    assert_eq!(a.state, "finished", "{a:?}");
    assert!(a.frames > 0 && a.photons > 0, "{a:?}");
    shutdown(&tx, thread);
}

/// A camera named by `usb = "bus:address"` is opened there, and after a re-plug (a new address)
/// it is not found again: why rig.toml should name a camera by id (ARCHITECTURE.md).
#[test]
fn a_camera_named_by_address_is_not_found_at_its_old_address_after_a_replug() {
    let tmp = tempfile::tempdir().unwrap();
    let config = rig(&format!(
        "[devices.spad]\ndriver = \"spad-usb\"\nusb = \"{BUS}:{FIRST_ADDRESS}\"\n\
         [devices.laser]\ndriver = \"sim\"\n"
    ));
    let (sim, _) = sim(&config, tmp.path());
    let (usb, plug) = camera_bus(&sim, "EMU-1");
    let buses = Buses {
        usb,
        hid: Arc::new(EmptyBus),
    };
    let mut devices = open_devices(&config, &buses, &sim.optics).unwrap();
    assert!(devices.camera.is_some());
    plug.unplug();
    plug.plug_in();
    let reopen = devices.reopen_camera.as_mut().unwrap();
    let e = reopen(1).unwrap_err();
    assert_eq!(
        e,
        format!(
            "devices.spad: no USB device with bus {BUS} address {FIRST_ADDRESS} found (emulated bus)"
        )
    );
}

/// The SuperK (the NKT emulator on a pty) beside an LMM5 on HID: an acquisition opens the
/// combiner's shutter at full transmission on line 0 and closes it at the end; a wavelength
/// that is not one of its lines is refused before emission; the combiner unplugged mid-run
/// ends the run with the laser off and the frames kept, the source is reported lost, and once
/// it is plugged back in the source is reopened and runs again.
#[test]
fn an_lmm5_beside_the_superk_is_driven_and_its_unplug_switches_the_laser_off() {
    let tmp = tempfile::tempdir().unwrap();
    let store = tmp.path().join("runs");
    let laser_optics = SimOptics::new(SourceConfig::default());
    let nkt = Emulator::spawn(SuperKEmulator::new(
        NktConfig::default(),
        laser_optics.clone(),
        Faults::default(),
    ))
    .unwrap();
    let config = rig(&format!(
        "[devices.spad]\ndriver = \"sim\"\n[devices.laser]\ndriver = \"superk\"\nport = \"{}\"\n\
         [devices.aotf]\ndriver = \"lmm5\"\nlines_nm = [640.0, 561.0, 488.0]\n\
         [laser]\nwavelength_nm = [450.0, 700.0]\n",
        nkt.path()
    ));
    let (sim, template) = sim(&config, &store);
    let lmm5 = Lmm5State::new(3);
    let hid = {
        let lmm5 = lmm5.clone();
        EmulatedHidBus::new(
            Identity {
                vid: 0x1BDB,
                pid: 0x0300,
                serial: "LMM5-1".into(),
                what: "LMM5",
            },
            Box::new(move || Ok(Box::new(Lmm5Emulator::new(lmm5.clone())) as Box<dyn HidLink>)),
        )
    };
    let plug = hid.plug();
    let buses = Buses {
        usb: Arc::new(EmptyBus),
        hid: Arc::new(hid),
    };
    let devices = open_devices(&config, &buses, &sim.optics).unwrap();
    let described = devices.source.as_ref().unwrap().describe();
    assert!(
        described.contains("LMM5 combiner fw 2.7 (3 lines)"),
        "{described}"
    );
    let camera_optics = sim.optics.clone();
    let (tx, published, thread) = controller(sim, template, devices, &store);

    let refused = start(&tx, 1.0, 600.0).unwrap_err();
    assert!(
        refused.contains("LMM5 line 0 is fixed at 640 nm, cannot tune to 600 nm"),
        "{refused}"
    );
    assert!(!laser_optics.emission());
    wait(
        &published,
        "ready after the refusal",
        Duration::from_secs(10),
        |s| !s.acquiring,
    );

    let run = start(&tx, 30.0, 640.0).unwrap();
    wait(&published, "emitting", Duration::from_secs(20), |s| {
        s.acquisition.as_ref().is_some_and(|a| a.frames >= 500)
    });
    let on = lmm5.snapshot();
    assert!(on.shutter_open && on.permille[0] == 1000, "{on:?}");
    assert!(laser_optics.emission() && camera_optics.emission());
    plug.unplug();
    wait(&published, "the run ending", Duration::from_secs(20), |s| {
        !s.acquiring
    });
    let s = published.status.borrow().clone();
    let a = s.acquisition.clone().unwrap();
    assert_eq!(a.run_id.as_deref(), Some(run.as_str()));
    assert_eq!(a.state, "interrupted", "{a:?}");
    assert_eq!(a.laser_emitting_after, Some(false));
    assert!(!laser_optics.emission() && !camera_optics.emission());
    let manifest = RunStore::new(&store).show(&run).unwrap();
    assert_eq!(manifest.counters.frames, a.frames);
    assert!(manifest.counters.frames >= 500);
    assert_eq!(s.laser.link, "lost", "{s:?}");
    plug.plug_in();
    wait(&published, "the source back", RECONNECT_EVERY * 5, |s| {
        s.laser.link == "ok"
    });
    let again = start(&tx, 0.3, 640.0).unwrap();
    wait(&published, "the second run", Duration::from_secs(20), |s| {
        !s.acquiring && s.acquisition.as_ref().and_then(|a| a.run_id.as_deref()) == Some(&again)
    });
    let a = published.status.borrow().acquisition.clone().unwrap();
    assert_eq!(a.state, "finished", "{a:?}");
    // The end of the run closed the combiner's shutter behind the laser.
    assert!(!lmm5.snapshot().shutter_open);
    assert!(!laser_optics.emission());
    shutdown(&tx, thread);
    drop(nkt);
}
