//! The real `SpadUsb` driver against the simulated camera behind a USB bulk link: frames
//! decoded in the format the driver sets, photons from the simulated source, dropped frames
//! counted from the frame counter, a corrupted transfer, a stall and a mid-stream disconnect;
//! and the whole simulated rig through real drivers: the SuperK driver over the NKT emulator's
//! pty switches the light the SPAD driver sees.

use std::time::Duration;

use allphotons_drivers::codec::spad::{FrameFormat, Mode, Packing, RowMask};
use allphotons_drivers::device::spad::SpadUsb;
use allphotons_drivers::device::{Aotf, Laser, SpadCamera};
use allphotons_drivers::Error;
use allphotons_sim_devices::emu::spad_usb::SpadUsbEmulator;
use allphotons_sim_devices::emu::{Fault, Faults};
use allphotons_sim_devices::rig::{CameraFaults, SimCamera, SimOptics, SimSource, SourceConfig};
use allphotons_sim_devices::spad::{SimSpad, SpadConfig};
use ndarray::Array3;

/// Every pixel: 1e-3 detections per pulse at 1 mW and full transmission, all at 1 ns (bin
/// 20 of 50 ps), so a signal photon reads code 1023 - 20 = 1003.
fn rig(faults: &Faults) -> (SpadUsbEmulator, SimSource, CameraFaults) {
    let optics = SimOptics::new(SourceConfig::default());
    let (emu, cam_faults) = camera(&optics, faults);
    (emu, SimSource::new(optics), cam_faults)
}

fn camera(optics: &SimOptics, faults: &Faults) -> (SpadUsbEmulator, CameraFaults) {
    let mut cube = Array3::zeros((32, 32, 100));
    for r in 0..32 {
        for c in 0..32 {
            cube[[r, c, 20]] = 1e-3;
        }
    }
    let config = SpadConfig {
        bin_width_ps: 50.0,
        bins: 1023,
        pulses_per_frame: 1000,
        rep_rate_hz: 20e6,
        dark_count_rate_hz: 1000.0,
        jitter_fwhm_ps: 0.0,
        dead_time_ns: 50.0,
        detected_per_pulse_per_mw: 1e-3,
        wavelength_nm: 700.0,
    };
    let spad = SimSpad::new(config, &cube, 50.0, 7).unwrap();
    let cam_faults = CameraFaults::default();
    let cam = SimCamera::new(spad, optics.clone(), cam_faults.clone()).unwrap();
    (SpadUsbEmulator::new(cam, faults.clone()), cam_faults)
}

fn frames(cam: &mut SpadUsb, n: usize) -> Vec<allphotons_drivers::codec::spad::Frame> {
    let mut v = Vec::new();
    while v.len() < n {
        v.extend(
            cam.next_frames(n - v.len(), Duration::from_secs(1))
                .unwrap(),
        );
    }
    v
}

#[test]
fn frames_carry_the_simulated_sources_photons_in_the_drivers_format() {
    let faults = Faults::none();
    let (emu, mut src, _) = rig(&faults);
    let mut cam = SpadUsb::connect(Box::new(emu), FrameFormat::FULL16).unwrap();
    cam.set_exposure(Duration::from_micros(50)).unwrap();
    cam.start().unwrap();
    let n = 200;
    let dark = frames(&mut cam, n);
    let at_1ns = |f: &[allphotons_drivers::codec::spad::Frame]| {
        f.iter()
            .flat_map(|f| &f.pixels)
            .filter(|&&p| p == 1003)
            .count()
    };
    // Dark counts only: 1 kHz x 50 us = 0.05 per pixel-frame, spread over 1023 codes.
    assert!(at_1ns(&dark) < 60, "{}", at_1ns(&dark));
    let counters: Vec<u32> = dark.iter().map(|f| f.footer.unwrap().frame_count).collect();
    assert!(
        counters.windows(2).all(|w| w[1] == w[0] + 1),
        "{counters:?}"
    );
    src.set_power(50.0).unwrap();
    src.set_wavelength(0, 700.0).unwrap();
    src.set_amplitude(0, 100.0).unwrap();
    src.set_rf(true).unwrap();
    src.set_emission(true).unwrap();
    let lit = frames(&mut cam, n);
    // 50 mW x 0.9 x 1e-3 x 1e-3 x 1000 pulses = 0.045 signal per pixel-frame, at code 1003;
    // a pixel records at most one photon a frame, so it fires with 1 - e^-0.045, and the count
    // over n x 1024 pixel-frames is binomial about that (plus dark counts, < 60 above).
    let want = two_sided_signal_bound(n);
    let got = at_1ns(&lit) as f64;
    assert!((want.0..=want.1).contains(&got), "{got} outside {want:?}");
    assert_eq!(cam.dropped_frames(), 0);
}

#[test]
fn eight_bit_counting_frames_leave_disabled_rows_out() {
    let (emu, _, _) = rig(&Faults::none());
    let rows = RowMask(RowMask::rows(0, 4).0 | RowMask::rows(16, 4).0);
    let format = FrameFormat {
        packing: Packing::Bits8,
        rows,
        footer: true,
    };
    let mut cam = SpadUsb::connect(Box::new(emu), format).unwrap();
    cam.set_mode(Mode::Counting).unwrap();
    cam.set_exposure(Duration::from_micros(100)).unwrap();
    cam.start().unwrap();
    let f = frames(&mut cam, 50);
    // Dark counts 1 kHz x 100 us = 0.1 per pixel-frame on the enabled rows, none elsewhere.
    let on: usize = f
        .iter()
        .map(|f| f.pixels[..4 * 32].iter().filter(|&&p| p > 0).count())
        .sum();
    let off: usize = f
        .iter()
        .map(|f| f.pixels[4 * 32..16 * 32].iter().filter(|&&p| p > 0).count())
        .sum();
    assert!(on > 0, "dark counts on enabled rows");
    assert_eq!(off, 0);
}

#[test]
fn dropped_corrupt_stalled_and_unplugged_transfers_give_the_documented_errors() {
    let faults = Faults::none();
    let (emu, _, cam_faults) = rig(&faults);
    let mut cam = SpadUsb::connect(Box::new(emu), FrameFormat::FULL16).unwrap();
    cam.set_exposure(Duration::from_micros(50)).unwrap();
    cam.start().unwrap();
    frames(&mut cam, 3);
    // A lost frame: the next counter jumps by two, the driver counts one dropped frame.
    faults.next(Fault::DropReply);
    frames(&mut cam, 2);
    assert_eq!(cam.dropped_frames(), 1);
    // The camera's own lost frames are counted too.
    cam_faults.drop_frames(3);
    frames(&mut cam, 1);
    assert_eq!(cam.dropped_frames(), 4);
    // One byte short: a Protocol error naming both lengths; the stream goes on.
    faults.next(Fault::CorruptReply);
    match cam.next_frames(1, Duration::from_secs(1)) {
        Err(Error::Protocol { reason, .. }) => {
            assert_eq!(reason, "SPAD frame is 2063 bytes, the format needs 2064")
        }
        other => panic!("{other:?}"),
    }
    frames(&mut cam, 1);
    // A stall: the read times out.
    faults.next(Fault::Stall(Duration::from_millis(200)));
    assert_eq!(
        cam.next_frames(1, Duration::from_millis(50)).unwrap_err(),
        Error::Timeout {
            waited_ms: 50,
            attempts: 1
        }
    );
    std::thread::sleep(Duration::from_millis(200));
    frames(&mut cam, 1);
    // Unplugged mid-stream: Disconnected, and streaming has ended.
    faults.next(Fault::Disconnect);
    let e = cam.next_frames(4, Duration::from_secs(1)).unwrap_err();
    assert!(e.is_disconnect(), "{e}");
    assert!(matches!(
        cam.next_frames(1, Duration::from_secs(1)),
        Err(Error::Unsupported { .. })
    ));
    assert!(cam.start().unwrap_err().is_disconnect());
}

#[test]
fn the_superk_driver_over_the_nkt_emulator_switches_the_light_the_spad_driver_sees() {
    use allphotons_drivers::device::superk::{SuperK, SuperKConfig};
    use allphotons_drivers::transport::serial::SerialPortLink;
    use allphotons_sim_devices::emu::nkt::{NktConfig, SuperKEmulator};
    use allphotons_sim_devices::emu::Emulator;

    let optics = SimOptics::new(SourceConfig::default());
    let nkt = Emulator::spawn(SuperKEmulator::new(
        NktConfig::default(),
        optics.clone(),
        Faults::none(),
    ))
    .unwrap();
    let link = SerialPortLink::open_nkt(nkt.path()).unwrap();
    let mut laser = SuperK::connect(Box::new(link), SuperKConfig::default()).unwrap();
    let (usb, _) = camera(&optics, &Faults::none());
    let mut cam = SpadUsb::connect(Box::new(usb), FrameFormat::FULL16).unwrap();
    cam.set_exposure(Duration::from_micros(50)).unwrap();
    cam.start().unwrap();
    let signal = |f: &[allphotons_drivers::codec::spad::Frame]| {
        f.iter()
            .flat_map(|f| &f.pixels)
            .filter(|&&p| p == 1003)
            .count()
    };
    let n = 200;
    assert!(
        signal(&frames(&mut cam, n)) < 60,
        "dark before the laser is on"
    );
    laser.set_power(50.0).unwrap();
    laser.set_wavelength(0, 700.0).unwrap();
    laser.set_amplitude(0, 100.0).unwrap();
    laser.set_rf(true).unwrap();
    laser.set_emission(true).unwrap();
    let lit = signal(&frames(&mut cam, n)) as f64;
    let want = two_sided_signal_bound(n);
    assert!((want.0..=want.1).contains(&lit), "{lit} outside {want:?}");
    // Dropping the driver switches emission and RF off: dark again.
    drop(laser);
    assert!(!optics.emission());
    assert!(
        signal(&frames(&mut cam, n)) < 60,
        "dark after the driver let go"
    );
}

/// The range the signal count at code 1003 must fall in for `n` frames of 1024 pixels at
/// 0.045 expected photons per pixel-frame: the binomial mean of 1 - e^-0.045 per pixel-frame
/// +- 5 standard deviations, plus up to 60 dark counts.
fn two_sided_signal_bound(n: usize) -> (f64, f64) {
    let trials = (n * 1024) as f64;
    let p = 1.0 - (-0.045f64).exp();
    let (mean, sd) = (trials * p, (trials * p * (1.0 - p)).sqrt());
    (mean - 5.0 * sd, mean + 5.0 * sd + 60.0)
}
