//! The Photon Force PF32 camera through the vendor's C library, loaded at run time.
//!
//! The PF32's USB link is an Opal Kelly FrontPanel module that only the vendor's library
//! drives, so this driver is a thin layer over that library's public C API (`PF32_API.h` and
//! `PF_types.h`, published with Meta's pando acquisition software,
//! <https://github.com/facebookresearch/pando>, `third-party/pf32_api/pf32_api/`). The library
//! is opened with `libloading` from the path rig.toml gives (`[devices.spad] library`), or by
//! its name on the loader path ([`default_library`]); a `.dll` and a `.so` are opened alike.
//!
//! What the driver relies on, from those headers and pando's use of them:
//! - `PF32_construct()` returns a handle (null on failure) and `getLinkStatus` says whether a
//!   camera is there: `disconnected = 0`, `connected_pre_init = 1`, `ready = 2`, `error = 3`.
//!   The connect refuses anything but `ready`; the handle is destroyed on drop
//!   (`PF32_destruct`).
//! - Modes (`setMode`, `PF32_mode`): `photon_counting = 0`, `TCSPC_laser_master = 1` (the
//!   laser's SYNC stops the TDC), which are this crate's `Mode::Counting` and `Mode::Timing`.
//! - `setExposure_us(double)` sets the frame period; it is read back with `getExposure_us` and
//!   a different value is refused (as pando does).
//! - Rows: `setRegionsOfInterest(bool columns[32], bool rows[32])`; disabled rows are left out
//!   of the frames and `getEnabledHeight` reports how many remain. Like [`super::spad`], the
//!   driver needs a row in 0-15 and one in 16-31 (pando's work-around for a firmware fault).
//! - Frames: `getNextFrames_short(handle, uint16_t *data, n, buffered, purge)` writes `n`
//!   frames of `getEnabledHeight() x getWidth()` 16-bit words (a 10-bit TDC code or a count,
//!   0 = no photon), each followed, when positional data are on
//!   (`setEnablePositionalData`), by the 16-byte footer `u16 reserved, u16 reserved, u32
//!   frame count, u16 scanner status, u16 x, y, z` (pando's `FrameFooter`; little-endian on the
//!   PCs the library runs on [I]; the reserved words are not read). Gaps in
//!   the frame count are dropped frames ([`SpadCamera::dropped_frames`]); without the footer
//!   (the feature may need unlocking by the vendor) none can be counted.
//! - The header's functions report failure as `false` (no error codes); after a failed read
//!   the driver reads the link status, and anything but `ready` is `Error::Disconnected`, so
//!   the engine ends the run with the frames so far kept and the service reopens the camera.
//!
//! Every failure to load names the library and what to install: a missing file, a missing
//! symbol (a library that is not the PF32 API), no camera, a camera that is not ready.

mod ffi;

use std::fmt;
use std::time::Duration;

use super::{Instrument, SpadCamera};
use crate::codec::spad::{
    Footer, FrameBatch, FrameFormat, Mode, Packing, RowMask, FOOTER_LEN, SIZE, TDC_CODES,
};
use crate::error::{Error, Result};

pub use ffi::SYMBOLS;

/// Words of the positional footer in a 16-bit frame buffer.
const FOOTER_WORDS: usize = FOOTER_LEN / 2;

/// What to install, in every load error.
const INSTALL: &str = "install Photon Force's PF32 SDK (its PF32_API library with Opal Kelly's \
                       okFrontPanel beside it) or point [devices.spad] library at it";

/// The vendor library's file name on this platform: `PF32_API.dll` on Windows, `libPF32_API.so`
/// on Linux (the header's export macro is `PF32_API_EXPORTS`, so the library is `PF32_API`
/// [I]); searched on the loader path (`PATH`, `LD_LIBRARY_PATH`).
pub fn default_library() -> String {
    libloading::library_filename("PF32_API")
        .to_string_lossy()
        .into_owned()
}

/// The PF32 camera behind the [`SpadCamera`] trait.
pub struct Pf32 {
    camera: ffi::Camera,
    library: String,
    serial: String,
    format: FrameFormat,
    streaming: bool,
    purge: bool,
    last_count: Option<u32>,
    dropped: u64,
    buf: Vec<u16>,
}

impl fmt::Debug for Pf32 {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Pf32")
            .field("library", &self.library)
            .field("serial", &self.serial)
            .field("format", &self.format)
            .field("streaming", &self.streaming)
            .field("dropped", &self.dropped)
            .finish_non_exhaustive()
    }
}

/// The name of a `PF32_conn_status` value.
fn status_name(s: i32) -> &'static str {
    match s {
        ffi::status::DISCONNECTED => "disconnected",
        ffi::status::CONNECTED_PRE_INIT => "connected_pre_init",
        ffi::status::READY => "ready",
        ffi::status::ERROR => "error",
        _ => "unknown",
    }
}

impl Pf32 {
    /// Loads `library` (a path, or a file name searched on the loader path), constructs the
    /// camera object, checks that a camera is ready, switches the positional footer on and
    /// reads out all rows in timing mode.
    pub fn open(library: &str) -> Result<Self> {
        let (lib, api) = ffi::load(library).map_err(|e| match e {
            ffi::LoadError::Open(msg) => Error::Unavailable {
                what: format!("cannot load the PF32 library \"{library}\" ({msg}); {INSTALL}"),
            },
            ffi::LoadError::Symbol(symbol, msg) => Error::Unavailable {
                what: format!(
                    "the library \"{library}\" has no symbol {symbol} ({msg}), so it is not \
                     Photon Force's PF32 API; {INSTALL}"
                ),
            },
        })?;
        let mut camera = ffi::Camera::construct(lib, api).ok_or_else(|| Error::Unavailable {
            what: format!(
                "PF32 library \"{library}\": PF32_construct returned no handle; reinstall the \
                 PF32 SDK and see its log"
            ),
        })?;
        let status = camera.link_status();
        if status != ffi::status::READY {
            let what = match status {
                ffi::status::DISCONNECTED => format!(
                    "no PF32 camera found through \"{library}\" (getLinkStatus: disconnected = 0); \
                     connect the camera's USB cable and power it on"
                ),
                ffi::status::CONNECTED_PRE_INIT => format!(
                    "the PF32 camera found through \"{library}\" is not initialised \
                     (getLinkStatus: connected_pre_init = 1): its firmware did not load; \
                     reinstall the PF32 SDK with its bitfiles and power-cycle the camera"
                ),
                ffi::status::ERROR => format!(
                    "the PF32 camera found through \"{library}\" reports an error \
                     (getLinkStatus: error = 3); see the vendor's log and power-cycle the camera"
                ),
                other => format!(
                    "PF32 library \"{library}\": getLinkStatus returned {other}, not a \
                     PF32_conn_status; {INSTALL}"
                ),
            };
            return Err(Error::Unavailable { what });
        }
        let (w, h) = (camera.width(), camera.height());
        if (w, h) != (SIZE as u32, SIZE as u32) {
            return Err(Error::Unsupported {
                what: format!("a PF32 of {w} x {h} pixels through \"{library}\" (needs 32 x 32)"),
            });
        }
        let bits = camera.bit_mode();
        if bits != 16 {
            return Err(Error::Unsupported {
                what: format!(
                    "PF32 firmware with {bits}-bit pixels through \"{library}\": this driver reads \
                     16-bit frames (getNextFrames_short); load the 10-bit firmware"
                ),
            });
        }
        camera.set_enable_positional_data(true);
        let footer = camera.positional_data();
        let serial = camera.serial_number();
        let mut me = Pf32 {
            camera,
            library: library.to_owned(),
            serial,
            format: FrameFormat {
                packing: Packing::Bits16,
                rows: RowMask::ALL,
                footer,
            },
            streaming: false,
            purge: false,
            last_count: None,
            dropped: 0,
            buf: Vec::new(),
        };
        me.set_roi(RowMask::ALL)?;
        me.set_mode(Mode::Timing)?;
        Ok(me)
    }

    /// The library this camera was opened through.
    pub fn library(&self) -> &str {
        &self.library
    }

    fn idle(&self, what: &str) -> Result<()> {
        if self.streaming {
            Err(Error::Unsupported {
                what: format!("{what} while streaming; stop first"),
            })
        } else {
            Ok(())
        }
    }

    /// The error after a failed vendor call: the link is gone unless the camera still reads
    /// `ready`.
    fn failed(&mut self, call: &str) -> Error {
        let status = self.camera.link_status();
        if status == ffi::status::READY {
            Error::Rejected {
                reason: format!(
                    "PF32 {call} failed through \"{}\" with the camera ready",
                    self.library
                ),
            }
        } else {
            self.streaming = false;
            Error::Disconnected {
                reason: format!(
                    "PF32 {call} failed through \"{}\" and getLinkStatus reads {} ({status})",
                    self.library,
                    status_name(status)
                ),
            }
        }
    }

    /// Words of one frame in the vendor's 16-bit buffer.
    fn words_per_frame(&self) -> usize {
        self.format.rows.count() * SIZE + if self.format.footer { FOOTER_WORDS } else { 0 }
    }
}

/// Copies one frame of the vendor's buffer (`words`: the enabled rows, then the footer) into
/// `batch`, counting footer gaps into `dropped`. A word above the 10-bit range is a
/// `Protocol` error and appends nothing.
fn push_frame(
    batch: &mut FrameBatch,
    format: &FrameFormat,
    words: &[u16],
    last_count: &mut Option<u32>,
    dropped: &mut u64,
) -> Result<()> {
    let footer = format.footer.then(|| {
        let f = &words[words.len() - FOOTER_WORDS..];
        Footer {
            frame_count: u32::from(f[2]) | u32::from(f[3]) << 16,
            scanner_status: f[4],
            x: f[5],
            y: f[6],
            z: f[7],
        }
    });
    let pixels = &words[..format.rows.count() * SIZE];
    // Checked before anything is copied (one pass the compiler vectorises).
    if pixels.iter().fold(0u16, |a, &v| a | v) >= TDC_CODES as u16 {
        let head: Vec<u8> = words
            .iter()
            .take(16)
            .flat_map(|w| w.to_le_bytes())
            .collect();
        return Err(Error::protocol(
            "PF32 16-bit word above the 10-bit TDC range",
            &head,
        ));
    }
    if format.rows == RowMask::ALL {
        // Every row read out: the frame is the buffer's words as they are.
        batch.push(pixels, footer);
    } else {
        let dst = batch.push_zeroed(footer);
        let mut src = pixels.chunks_exact(SIZE);
        for (r, row) in dst.chunks_exact_mut(SIZE).enumerate() {
            if format.rows.contains(r) {
                row.copy_from_slice(src.next().expect("the buffer holds every enabled row"));
            }
        }
    }
    if let Some(f) = footer {
        if let Some(prev) = *last_count {
            // Counter gaps are lost frames; u32 wrap-around is handled.
            *dropped += u64::from(f.frame_count.wrapping_sub(prev).wrapping_sub(1));
        }
        *last_count = Some(f.frame_count);
    }
    Ok(())
}

impl SpadCamera for Pf32 {
    fn set_mode(&mut self, mode: Mode) -> Result<()> {
        self.idle("changing the mode")?;
        self.camera.set_mode(match mode {
            Mode::Counting => ffi::mode::PHOTON_COUNTING,
            Mode::Timing => ffi::mode::TCSPC_LASER_MASTER,
        });
        Ok(())
    }

    fn set_exposure(&mut self, exposure: Duration) -> Result<()> {
        self.idle("changing the exposure")?;
        let us = exposure.as_secs_f64() * 1e6;
        if !(1.0..=1e7).contains(&us) {
            return Err(Error::out_of_range("PF32 exposure (us)", us, 1.0, 1e7));
        }
        self.camera.set_exposure_us(us);
        let back = self.camera.exposure_us();
        if (back - us).abs() > 1e-6 * us.max(1.0) {
            return Err(Error::Rejected {
                reason: format!(
                    "PF32 exposure {us} us requested, the camera reads back {back} us \
                     (getExposure_us)"
                ),
            });
        }
        Ok(())
    }

    fn set_roi(&mut self, rows: RowMask) -> Result<()> {
        self.idle("changing the ROI")?;
        if rows.0 & 0xFFFF == 0 || rows.0 >> 16 == 0 {
            return Err(Error::Unsupported {
                what: format!(
                    "ROI rows 0x{:08X}: need at least one row in 0-15 and one in 16-31",
                    rows.0
                ),
            });
        }
        let columns = [true; SIZE];
        let mut enabled = [false; SIZE];
        for (r, e) in enabled.iter_mut().enumerate() {
            *e = rows.contains(r);
        }
        self.camera.set_regions_of_interest(&columns, &enabled);
        let height = self.camera.enabled_height() as usize;
        if height != rows.count() {
            return Err(Error::Rejected {
                reason: format!(
                    "PF32 ROI of {} rows set, getEnabledHeight reads {height}",
                    rows.count()
                ),
            });
        }
        self.format.rows = rows;
        Ok(())
    }

    fn format(&self) -> FrameFormat {
        self.format
    }

    fn start(&mut self) -> Result<()> {
        let status = self.camera.link_status();
        if status != ffi::status::READY {
            return Err(Error::Disconnected {
                reason: format!(
                    "PF32 through \"{}\": getLinkStatus reads {} ({status})",
                    self.library,
                    status_name(status)
                ),
            });
        }
        self.camera.purge();
        self.streaming = true;
        self.purge = true;
        self.last_count = None;
        Ok(())
    }

    fn stop(&mut self) -> Result<()> {
        self.streaming = false;
        Ok(())
    }

    /// Reads `max` frames in one `getNextFrames_short` call. The vendor call blocks until the
    /// frames have arrived (it takes no timeout), so `timeout` is not applied here.
    fn read_frames(
        &mut self,
        batch: &mut FrameBatch,
        max: usize,
        _timeout: Duration,
    ) -> Result<usize> {
        if !self.streaming {
            return Err(Error::Unsupported {
                what: "reading frames while not streaming; start first".into(),
            });
        }
        batch.clear();
        let n = max.clamp(1, u32::MAX as usize);
        let words = self.words_per_frame();
        self.buf.resize(n * words, 0);
        let purge = std::mem::take(&mut self.purge);
        if !self
            .camera
            .next_frames_short(&mut self.buf, n as u32, words, purge)
        {
            return Err(self.failed("getNextFrames_short"));
        }
        for frame in self.buf.chunks_exact(words).take(n) {
            push_frame(
                batch,
                &self.format,
                frame,
                &mut self.last_count,
                &mut self.dropped,
            )?;
        }
        Ok(batch.len())
    }

    fn dropped_frames(&self) -> u64 {
        self.dropped
    }
}

impl Instrument for Pf32 {
    fn describe(&self) -> String {
        if self.serial.is_empty() {
            format!("Photon Force PF32 (library {})", self.library)
        } else {
            format!(
                "Photon Force PF32 {} (library {})",
                self.serial, self.library
            )
        }
    }
    fn as_spad_camera(&mut self) -> Option<&mut dyn SpadCamera> {
        Some(self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(rows: RowMask, footer: Option<u32>, fill: u16) -> Vec<u16> {
        let mut w = vec![fill; rows.count() * SIZE];
        if let Some(c) = footer {
            w.extend([0x1111, 0x2222, c as u16, (c >> 16) as u16, 0, 1, 2, 3]);
        }
        w
    }

    #[test]
    fn a_vendor_frame_lands_in_its_rows_and_footer_gaps_count_as_dropped() {
        let rows = RowMask(0x0001_8001); // rows 0, 15 and 16
        let format = FrameFormat {
            packing: Packing::Bits16,
            rows,
            footer: true,
        };
        let mut batch = FrameBatch::default();
        let (mut last, mut dropped) = (None, 0);
        for c in [0x0001_FFFF, 0x0002_0000, 0x0002_0004] {
            push_frame(
                &mut batch,
                &format,
                &frame(rows, Some(c), 7),
                &mut last,
                &mut dropped,
            )
            .unwrap();
        }
        assert_eq!(dropped, 3);
        assert_eq!(batch.len(), 3);
        let f = batch.frame(1);
        assert_eq!(f.footer.unwrap().frame_count, 0x0002_0000);
        assert_eq!((f.footer.unwrap().x, f.footer.unwrap().z), (1, 3));
        for r in 0..SIZE {
            let want = if rows.contains(r) { 7 } else { 0 };
            assert!(
                f.pixels[r * SIZE..(r + 1) * SIZE]
                    .iter()
                    .all(|&p| p == want),
                "row {r}"
            );
        }
        // A word above 1023 is refused and leaves the batch as it was.
        let e = push_frame(
            &mut batch,
            &format,
            &frame(rows, Some(9), 1024),
            &mut last,
            &mut dropped,
        )
        .unwrap_err();
        assert!(e.to_string().contains("above the 10-bit TDC range"), "{e}");
        assert_eq!(batch.len(), 3);
    }

    #[test]
    fn a_missing_library_names_itself_and_what_to_install() {
        let e = Pf32::open("/nonexistent/libPF32_API.so").unwrap_err();
        let text = e.to_string();
        assert!(
            text.starts_with("cannot load the PF32 library \"/nonexistent/libPF32_API.so\" ("),
            "{text}"
        );
        assert!(text.ends_with(INSTALL), "{text}");
    }

    #[test]
    fn the_default_library_is_the_vendor_name_of_this_platform() {
        let name = default_library();
        if cfg!(windows) {
            assert_eq!(name, "PF32_API.dll");
        } else if cfg!(target_os = "macos") {
            assert_eq!(name, "libPF32_API.dylib");
        } else {
            assert_eq!(name, "libPF32_API.so");
        }
    }
}
