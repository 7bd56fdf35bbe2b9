//! A simulated Photon Force PF32 library: the C functions of the vendor's `PF32_API.h` that
//! the PF32 driver (`allphotons_drivers::device::pf32`) calls, exported from a shared library
//! (`liballphotons_pf32_sim.so`, `allphotons_pf32_sim.dll`), serving the frames of the
//! simulated SPAD camera of `--sim` (`allphotons_sim_devices::rig::SimCamera` on the shipped
//! Monte Carlo replay data, built by `allphotons_engine::acquire::sim`). The daemon opens it
//! through the dynamic loader exactly as it would the vendor's library (`[devices.spad]
//! driver = "pf32"`, `library = "<path>"`), so tests run the real FFI path.
//!
//! The camera sees the scene lit at [`LIGHT_POWER_PERCENT`] through the AOTF at
//! [`LIGHT_WAVELENGTH_NM`] whenever it streams: a camera does not know the laser's state, and
//! this library cannot see the daemon's simulated laser (it is another copy of the code, with
//! its own state). The laser's state is the daemon's, as on the lab rig.
//!
//! Behaviour, set by environment variables read when `PF32_construct` is called:
//!
//! | variable | effect |
//! |---|---|
//! | `ALLPHOTONS_PF32_SIM_CAMERA=absent` | no camera: `getLinkStatus` reads `disconnected` (0) |
//! | `ALLPHOTONS_PF32_SIM_GAP=F:N` | after `F` frames have been read, `N` frames are lost: the footer's frame count jumps by `N + 1` |
//! | `ALLPHOTONS_PF32_SIM_FAIL_AT=F` | the read that would return frame `F` (counting from 0) fails: `getNextFrames_short` returns `false` and `getLinkStatus` reads `disconnected` from then on, as when the cable is pulled |
//! | `ALLPHOTONS_PF32_SIM_FREE_RUNNING=1` | frames as fast as they are asked for instead of one per exposure (benchmarks) |
//! | `ALLPHOTONS_PF32_SIM_SEED=S` | the camera's random seed (default 1) |
//!
//! The gap and the failure apply to the first camera constructed in the process only, so a
//! camera constructed after the failure (the daemon reopening it, as after a replug) works.
//!
//! Exported: `PF32_construct`, `PF32_destruct`, `getLinkStatus`, `getWidth`, `getHeight`,
//! `getNoOfPixels`, `getEnabledHeight`, `getEnabledNoOfPixels`, `getNoOfTDCCodes`,
//! `getBitMode`, `setMode`, `setExposure_us`, `getExposure_us`, `setRegionsOfInterest`,
//! `setEnablePositionalData`, `getEnablePositionalData`, `purgeBulkFrameBuffer`,
//! `getNextFrames_short`, `getSerialNumber`, `getModelNumber`, with the header's types
//! (`void *` handle, `int` enums, C `bool`, `unsigned int`, `double`).
//!
//! **Invariant:** the library reuses the simulated camera and the `--sim` rig's calibration;
//! it holds no camera model of its own, only the translation between the vendor's calls and
//! the `SpadCamera` trait (frame layout, footer words, link status, the injected faults).
#![warn(missing_docs)]
// reason: this crate exists to export a C ABI: `#[no_mangle]` functions taking raw pointers.
#![allow(unsafe_code)]

use std::ffi::{c_char, c_int, c_uint, c_void};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use allphotons_drivers::codec::spad::{
    FrameBatch, Mode, RowMask, FOOTER_LEN, PIXELS, SIZE, TDC_CODES,
};
use allphotons_drivers::device::{Instrument, SpadCamera};
use allphotons_engine::acquire::sim::{build, shipped_replay};
use allphotons_sim_devices::rig::{CameraFaults, SimCamera, SimOptics, SimSource};

/// Laser power the library's scene is lit with, percent.
pub const LIGHT_POWER_PERCENT: f64 = 40.0;
/// AOTF wavelength the library's scene is lit at, nm.
pub const LIGHT_WAVELENGTH_NM: f64 = 628.0;
/// The serial number `getSerialNumber` reports.
pub const SERIAL: &str = "SIM-PF32-0001";
/// 16-bit words of the positional footer.
const FOOTER_WORDS: usize = FOOTER_LEN / 2;

/// `PF32_conn_status`: disconnected.
const DISCONNECTED: c_int = 0;
/// `PF32_conn_status`: ready.
const READY: c_int = 2;

/// Whether a camera has been constructed in this process (faults go to the first only).
static CONSTRUCTED: AtomicBool = AtomicBool::new(false);

/// The faults and pacing a camera was constructed with.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Behaviour {
    /// No camera attached.
    pub absent: bool,
    /// Frames lost (`N`) after `F` frames read.
    pub gap: Option<(u64, u64)>,
    /// The read of frame `F` fails and the link goes down.
    pub fail_at: Option<u64>,
    /// Frames as fast as asked for.
    pub free_running: bool,
    /// Random seed.
    pub seed: u64,
}

impl Behaviour {
    /// From the environment variables of the crate doc; a malformed value is ignored with a
    /// line on stderr (the C ABI has no other channel for it).
    pub fn from_env() -> Behaviour {
        let var = |k: &str| std::env::var(k).ok().filter(|v| !v.is_empty());
        let number = |k: &str, v: &str| match v.trim().parse::<u64>() {
            Ok(n) => Some(n),
            Err(_) => {
                eprintln!("allphotons-pf32-sim: {k}={v} is not a whole number; ignored");
                None
            }
        };
        let gap = var("ALLPHOTONS_PF32_SIM_GAP").and_then(|v| {
            let (f, n) = v.split_once(':').unwrap_or((&v, ""));
            Some((
                number("ALLPHOTONS_PF32_SIM_GAP", f)?,
                number("ALLPHOTONS_PF32_SIM_GAP", n)?,
            ))
        });
        Behaviour {
            absent: var("ALLPHOTONS_PF32_SIM_CAMERA").as_deref() == Some("absent"),
            gap,
            fail_at: var("ALLPHOTONS_PF32_SIM_FAIL_AT")
                .and_then(|v| number("ALLPHOTONS_PF32_SIM_FAIL_AT", &v)),
            free_running: var("ALLPHOTONS_PF32_SIM_FREE_RUNNING").as_deref() == Some("1"),
            seed: var("ALLPHOTONS_PF32_SIM_SEED")
                .and_then(|v| number("ALLPHOTONS_PF32_SIM_SEED", &v))
                .unwrap_or(1),
        }
    }
}

/// One constructed camera (what a `PF32_HANDLE` points to).
#[derive(Debug)]
pub struct SimPf32 {
    camera: SimCamera,
    faults: CameraFaults,
    _optics: SimOptics,
    status: c_int,
    exposure_us: f64,
    rows: RowMask,
    columns: [bool; SIZE],
    footer: bool,
    read: u64,
    streaming: bool,
    gap: Option<(u64, u64)>,
    fail_at: Option<u64>,
    batch: FrameBatch,
}

impl SimPf32 {
    /// A camera with `behaviour` (faults kept only when `first`).
    pub fn new(behaviour: &Behaviour, first: bool) -> Result<SimPf32, String> {
        let replay = shipped_replay().map_err(|e| e.to_string())?;
        let sim = build(&replay, behaviour.seed).map_err(|e| e.to_string())?;
        let optics = sim.optics.clone();
        let mut camera = sim
            .camera_spec
            .reopen(&optics, &sim.faults, 0)
            .map_err(|e| e.to_string())?;
        camera.set_free_running(behaviour.free_running);
        let mut source = SimSource::new(optics.clone());
        let mut light = || -> allphotons_drivers::Result<()> {
            let aotf = source.as_aotf().expect("the simulated source has an AOTF");
            aotf.set_wavelength(0, LIGHT_WAVELENGTH_NM)?;
            aotf.set_amplitude(0, 100.0)?;
            aotf.set_rf(true)?;
            let laser = source.as_laser().expect("the simulated source is a laser");
            laser.set_power(LIGHT_POWER_PERCENT)?;
            laser.set_emission(true)
        };
        light().map_err(|e| e.to_string())?;
        Ok(SimPf32 {
            exposure_us: allphotons_engine::acquire::sim::DEFAULT_EXPOSURE_S * 1e6,
            camera,
            faults: sim.faults,
            _optics: optics,
            status: if behaviour.absent {
                DISCONNECTED
            } else {
                READY
            },
            rows: RowMask::ALL,
            columns: [true; SIZE],
            footer: false,
            read: 0,
            streaming: false,
            gap: behaviour.gap.filter(|_| first),
            fail_at: behaviour.fail_at.filter(|_| first),
            batch: FrameBatch::with_capacity(64),
        })
    }

    /// Stops the simulated camera's stream: the next read starts it again, paced from then
    /// (a purge, or a setting that the camera takes only while idle).
    fn idle(&mut self) -> &mut SimCamera {
        if self.streaming {
            let _ = self.camera.stop();
            self.streaming = false;
        }
        &mut self.camera
    }

    /// Sets the frame period, us; a value the simulated camera refuses (outside 1 us - 10 s)
    /// leaves the period as it was (`false`).
    pub fn set_exposure_us(&mut self, us: f64) -> bool {
        let ok = us.is_finite()
            && us > 0.0
            && self
                .idle()
                .set_exposure(Duration::from_secs_f64(us * 1e-6))
                .is_ok();
        if ok {
            self.exposure_us = us;
        }
        ok
    }

    /// Switches the 16-byte positional footer after each frame on or off.
    pub fn set_positional_data(&mut self, on: bool) {
        self.footer = on;
    }

    /// Words of one frame in the caller's buffer.
    pub fn words_per_frame(&self) -> usize {
        self.rows.count() * SIZE + if self.footer { FOOTER_WORDS } else { 0 }
    }

    /// Fills `out` with `n` frames (pixels of the enabled rows, disabled columns zero, then
    /// the footer words when positional data are on); `false` when the link is down or goes
    /// down now.
    pub fn next_frames(&mut self, out: &mut [u16], n: usize) -> bool {
        if self.status != READY {
            return false;
        }
        let words = self.words_per_frame();
        if out.len() < n * words {
            return false;
        }
        if !self.streaming && n > 0 {
            if let Err(e) = self.camera.start() {
                eprintln!("allphotons-pf32-sim: starting the simulated camera: {e}");
                self.status = DISCONNECTED;
                return false;
            }
            self.streaming = true;
        }
        let mut done = 0;
        while done < n {
            if self.fail_at.is_some_and(|f| self.read >= f) {
                self.status = DISCONNECTED;
                return false;
            }
            if let Some((at, lost)) = self.gap {
                if self.read >= at {
                    self.faults.drop_frames(lost);
                    self.gap = None;
                }
            }
            // One frame per read, so the gap and the failure land on their exact frame.
            let want = match (self.fail_at, self.gap) {
                (Some(_), _) | (_, Some(_)) => 1,
                _ => n - done,
            };
            match self
                .camera
                .read_frames(&mut self.batch, want, Duration::from_secs(1))
            {
                Ok(_) => {}
                Err(allphotons_drivers::Error::Timeout { .. }) => continue,
                Err(e) => {
                    eprintln!("allphotons-pf32-sim: the simulated camera failed: {e}");
                    self.status = DISCONNECTED;
                    return false;
                }
            }
            for f in self.batch.iter() {
                let dst = &mut out[done * words..(done + 1) * words];
                let mut at = 0;
                for r in (0..SIZE).filter(|&r| self.rows.contains(r)) {
                    let src = &f.pixels[r * SIZE..(r + 1) * SIZE];
                    for ((d, &s), &on) in dst[at..at + SIZE].iter_mut().zip(src).zip(&self.columns)
                    {
                        *d = if on { s } else { 0 };
                    }
                    at += SIZE;
                }
                if self.footer {
                    let c = f.footer.map_or(0, |f| f.frame_count);
                    dst[at..at + FOOTER_WORDS].copy_from_slice(&[
                        0x1111,
                        0x2222,
                        c as u16,
                        (c >> 16) as u16,
                        0,
                        0,
                        0,
                        0,
                    ]);
                }
                done += 1;
                self.read += 1;
            }
        }
        true
    }
}

/// The camera behind a handle, or `None` for a null handle.
///
/// # Safety
/// `h` is null or a handle from [`PF32_construct`] not yet destroyed, used by one thread at a
/// time.
unsafe fn camera<'a>(h: *mut c_void) -> Option<&'a mut SimPf32> {
    (h as *mut SimPf32).as_mut()
}

/// `PF32_HANDLE PF32_construct()`: a new camera object (null if the simulation cannot start).
#[no_mangle]
pub extern "C" fn PF32_construct() -> *mut c_void {
    let first = !CONSTRUCTED.swap(true, Ordering::SeqCst);
    match SimPf32::new(&Behaviour::from_env(), first) {
        Ok(c) => Box::into_raw(Box::new(c)) as *mut c_void,
        Err(e) => {
            eprintln!("allphotons-pf32-sim: PF32_construct: {e}");
            std::ptr::null_mut()
        }
    }
}

/// `void PF32_destruct(PF32_HANDLE)`.
///
/// # Safety
/// `h` is null or a live handle from [`PF32_construct`]; it is invalid afterwards.
#[no_mangle]
pub unsafe extern "C" fn PF32_destruct(h: *mut c_void) {
    if !h.is_null() {
        drop(Box::from_raw(h as *mut SimPf32));
    }
}

/// `PF32_conn_status getLinkStatus(PF32_HANDLE)`.
///
/// # Safety
/// As [`camera`].
#[no_mangle]
pub unsafe extern "C" fn getLinkStatus(h: *mut c_void) -> c_int {
    camera(h).map_or(DISCONNECTED, |c| c.status)
}

/// `unsigned int getWidth(PF32_HANDLE)`.
///
/// # Safety
/// As [`camera`].
#[no_mangle]
pub unsafe extern "C" fn getWidth(h: *mut c_void) -> c_uint {
    camera(h).map_or(0, |_| SIZE as c_uint)
}

/// `unsigned int getHeight(PF32_HANDLE)`.
///
/// # Safety
/// As [`camera`].
#[no_mangle]
pub unsafe extern "C" fn getHeight(h: *mut c_void) -> c_uint {
    camera(h).map_or(0, |_| SIZE as c_uint)
}

/// `unsigned int getNoOfPixels(PF32_HANDLE)`.
///
/// # Safety
/// As [`camera`].
#[no_mangle]
pub unsafe extern "C" fn getNoOfPixels(h: *mut c_void) -> c_uint {
    camera(h).map_or(0, |_| PIXELS as c_uint)
}

/// `unsigned int getEnabledHeight(PF32_HANDLE)`.
///
/// # Safety
/// As [`camera`].
#[no_mangle]
pub unsafe extern "C" fn getEnabledHeight(h: *mut c_void) -> c_uint {
    camera(h).map_or(0, |c| c.rows.count() as c_uint)
}

/// `unsigned int getEnabledNoOfPixels(PF32_HANDLE)`.
///
/// # Safety
/// As [`camera`].
#[no_mangle]
pub unsafe extern "C" fn getEnabledNoOfPixels(h: *mut c_void) -> c_uint {
    camera(h).map_or(0, |c| (c.rows.count() * SIZE) as c_uint)
}

/// `unsigned int getNoOfTDCCodes(PF32_HANDLE)`.
///
/// # Safety
/// As [`camera`].
#[no_mangle]
pub unsafe extern "C" fn getNoOfTDCCodes(h: *mut c_void) -> c_uint {
    camera(h).map_or(0, |_| TDC_CODES as c_uint)
}

/// `unsigned int getBitMode(PF32_HANDLE)`: 16 (10-bit codes in 16-bit words).
///
/// # Safety
/// As [`camera`].
#[no_mangle]
pub unsafe extern "C" fn getBitMode(h: *mut c_void) -> c_uint {
    camera(h).map_or(0, |_| 16)
}

/// `void setMode(PF32_HANDLE, PF32_mode)`: photon counting (0) or TCSPC (1, 2); other modes
/// (raw SPAD, test patterns) are not simulated and change nothing.
///
/// # Safety
/// As [`camera`].
#[no_mangle]
pub unsafe extern "C" fn setMode(h: *mut c_void, mode: c_int) {
    if let Some(c) = camera(h) {
        let m = match mode {
            0 => Mode::Counting,
            1 | 2 => Mode::Timing,
            _ => return,
        };
        let _ = c.idle().set_mode(m);
    }
}

/// `void setExposure_us(PF32_HANDLE, double)`; a value the simulated camera refuses (outside
/// 1 us - 10 s) leaves the exposure as it was, which `getExposure_us` then shows.
///
/// # Safety
/// As [`camera`].
#[no_mangle]
pub unsafe extern "C" fn setExposure_us(h: *mut c_void, us: f64) {
    if let Some(c) = camera(h) {
        c.set_exposure_us(us);
    }
}

/// `double getExposure_us(PF32_HANDLE)`.
///
/// # Safety
/// As [`camera`].
#[no_mangle]
pub unsafe extern "C" fn getExposure_us(h: *mut c_void) -> f64 {
    camera(h).map_or(0.0, |c| c.exposure_us)
}

/// `void setRegionsOfInterest(PF32_HANDLE, const bool *columns, const bool *rows)`.
///
/// # Safety
/// As [`camera`]; `columns` and `rows` point to 32 bools each.
#[no_mangle]
pub unsafe extern "C" fn setRegionsOfInterest(
    h: *mut c_void,
    columns: *const bool,
    rows: *const bool,
) {
    let Some(c) = camera(h) else { return };
    if columns.is_null() || rows.is_null() {
        return;
    }
    let columns = std::slice::from_raw_parts(columns, SIZE);
    let rows = std::slice::from_raw_parts(rows, SIZE);
    let mask = rows
        .iter()
        .enumerate()
        .fold(0u32, |m, (r, &on)| if on { m | 1 << r } else { m });
    if c.idle().set_roi(RowMask(mask)).is_ok() {
        c.rows = RowMask(mask);
        c.columns.copy_from_slice(columns);
    }
}

/// `void setEnablePositionalData(PF32_HANDLE, bool)`.
///
/// # Safety
/// As [`camera`].
#[no_mangle]
pub unsafe extern "C" fn setEnablePositionalData(h: *mut c_void, on: bool) {
    if let Some(c) = camera(h) {
        c.set_positional_data(on);
    }
}

/// `bool getEnablePositionalData(PF32_HANDLE)`.
///
/// # Safety
/// As [`camera`].
#[no_mangle]
pub unsafe extern "C" fn getEnablePositionalData(h: *mut c_void) -> bool {
    camera(h).is_some_and(|c| c.footer)
}

/// `void purgeBulkFrameBuffer(PF32_HANDLE)`: nothing is buffered here, so the stream restarts
/// (the next frame is due one exposure after the next read).
///
/// # Safety
/// As [`camera`].
#[no_mangle]
pub unsafe extern "C" fn purgeBulkFrameBuffer(h: *mut c_void) {
    if let Some(c) = camera(h) {
        c.idle();
    }
}

/// `bool getNextFrames_short(PF32_HANDLE, uint16_t *data, unsigned int noOfFrames, bool
/// buffered, bool performInitialPurge)`: blocks until the frames are due (one per exposure
/// unless free-running); `buffered` and the purge change nothing here.
///
/// # Safety
/// As [`camera`]; `data` holds `noOfFrames` frames of `getEnabledNoOfPixels()` words, plus 8
/// words each when positional data are on.
#[no_mangle]
pub unsafe extern "C" fn getNextFrames_short(
    h: *mut c_void,
    data: *mut u16,
    frames: c_uint,
    _buffered: bool,
    _purge: bool,
) -> bool {
    let Some(c) = camera(h) else { return false };
    if data.is_null() {
        return false;
    }
    let n = frames as usize;
    let out = std::slice::from_raw_parts_mut(data, n * c.words_per_frame());
    c.next_frames(out, n)
}

/// Writes `text` NUL-terminated into a buffer of at least 33 bytes.
///
/// # Safety
/// `buf` is null or points to `MAX_SERIAL_NUMBER_LENGTH + 1` (33) writable bytes.
unsafe fn write_string(buf: *mut c_char, text: &str) {
    if buf.is_null() {
        return;
    }
    let bytes = &text.as_bytes()[..text.len().min(32)];
    let out = std::slice::from_raw_parts_mut(buf as *mut u8, bytes.len() + 1);
    out[..bytes.len()].copy_from_slice(bytes);
    out[bytes.len()] = 0;
}

/// `void getSerialNumber(PF32_HANDLE, char *buffer)`.
///
/// # Safety
/// As [`camera`]; `buf` as [`write_string`].
#[no_mangle]
pub unsafe extern "C" fn getSerialNumber(h: *mut c_void, buf: *mut c_char) {
    if camera(h).is_some() {
        write_string(buf, SERIAL);
    }
}

/// `void getModelNumber(PF32_HANDLE, char *buffer)`.
///
/// # Safety
/// As [`camera`]; `buf` as [`write_string`].
#[no_mangle]
pub unsafe extern "C" fn getModelNumber(h: *mut c_void, buf: *mut c_char) {
    if camera(h).is_some() {
        write_string(buf, "PF32 (simulated)");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam(b: Behaviour) -> SimPf32 {
        let mut c = SimPf32::new(&b, true).unwrap();
        c.camera.set_free_running(true);
        c.footer = true;
        c
    }

    fn count(words: &[u16]) -> u32 {
        u32::from(words[2]) | u32::from(words[3]) << 16
    }

    #[test]
    fn frames_carry_the_footer_words_and_an_injected_gap_jumps_the_count() {
        let mut c = cam(Behaviour {
            gap: Some((3, 5)),
            seed: 1,
            ..Behaviour::default()
        });
        let w = c.words_per_frame();
        assert_eq!(w, PIXELS + 8);
        let mut buf = vec![0u16; 6 * w];
        assert!(c.next_frames(&mut buf, 6));
        let counts: Vec<u32> = buf.chunks_exact(w).map(|f| count(&f[PIXELS..])).collect();
        let first = counts[0];
        assert_eq!(
            counts,
            [
                first,
                first + 1,
                first + 2,
                first + 8,
                first + 9,
                first + 10
            ]
        );
        assert!(buf
            .chunks_exact(w)
            .all(|f| f[PIXELS] == 0x1111 && f[PIXELS + 1] == 0x2222));
        assert!(buf
            .chunks_exact(w)
            .all(|f| f[..PIXELS].iter().all(|&v| v < 1024)));
        assert!(buf
            .chunks_exact(w)
            .any(|f| f[..PIXELS].iter().any(|&v| v > 0)));
    }

    #[test]
    fn a_failure_at_frame_f_returns_false_and_the_link_reads_disconnected() {
        let mut c = cam(Behaviour {
            fail_at: Some(4),
            seed: 1,
            ..Behaviour::default()
        });
        let w = c.words_per_frame();
        let mut buf = vec![0u16; 4 * w];
        assert!(c.next_frames(&mut buf, 4));
        assert_eq!(c.status, READY);
        assert!(!c.next_frames(&mut buf, 1));
        assert_eq!(c.status, DISCONNECTED);
        assert!(!c.next_frames(&mut buf, 1));
    }

    #[test]
    fn rows_left_out_shrink_the_frame_and_columns_left_out_read_zero() {
        let mut c = cam(Behaviour {
            seed: 1,
            ..Behaviour::default()
        });
        let mut rows = [false; SIZE];
        rows[0] = true;
        rows[31] = true;
        let mut cols = [true; SIZE];
        cols[5] = false;
        // SAFETY: a live camera and arrays of 32.
        unsafe {
            let h = &mut c as *mut SimPf32 as *mut c_void;
            setRegionsOfInterest(h, cols.as_ptr(), rows.as_ptr());
            assert_eq!(getEnabledHeight(h), 2);
            assert_eq!(getEnabledNoOfPixels(h), 64);
        }
        let w = c.words_per_frame();
        assert_eq!(w, 64 + 8);
        let mut buf = vec![0u16; 200 * w];
        assert!(c.next_frames(&mut buf, 200));
        assert!(buf.chunks_exact(w).all(|f| f[5] == 0 && f[32 + 5] == 0));
    }
}
