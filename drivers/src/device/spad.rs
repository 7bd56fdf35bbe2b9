//! The SPAD camera over a USB bulk link, speaking our own frame format (see
//! [`crate::codec::spad`]: modelled on the public PF32 layout, because the vendor's own link
//! is an Opal Kelly FrontPanel module).
//!
//! Dropped frames are counted from gaps in the footer's frame counter (as pando does,
//! `docs/protocols.md` E.4 [C]); a disconnect mid-stream is reported as `Disconnected`
//! and ends streaming.

use std::fmt;
use std::time::Duration;

use super::{Instrument, SpadCamera};
use crate::codec::spad::{Control, FrameBatch, FrameFormat, Mode, RowMask, EP_IN, EP_OUT};
use crate::error::{Error, Result};
use crate::link::UsbLink;

/// Timeout for control packets.
pub const CONTROL_TIMEOUT: Duration = Duration::from_millis(200);

/// The SPAD camera driver.
pub struct SpadUsb {
    link: Box<dyn UsbLink>,
    format: FrameFormat,
    streaming: bool,
    last_count: Option<u32>,
    dropped: u64,
    buf: Vec<u8>,
}

impl fmt::Debug for SpadUsb {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("SpadUsb")
            .field("format", &self.format)
            .field("streaming", &self.streaming)
            .field("dropped", &self.dropped)
            .finish_non_exhaustive()
    }
}

impl SpadUsb {
    /// Opens the camera and sends it `format` (packing, footer and rows).
    pub fn connect(link: Box<dyn UsbLink>, format: FrameFormat) -> Result<Self> {
        let mut me = SpadUsb {
            link,
            format,
            streaming: false,
            last_count: None,
            dropped: 0,
            buf: Vec::new(),
        };
        me.control(Control::SetFormat {
            packing: format.packing,
            footer: format.footer,
        })?;
        me.control(Control::SetRows(format.rows))?;
        Ok(me)
    }

    fn control(&mut self, c: Control) -> Result<()> {
        let b = c.to_bytes();
        let n = self.link.bulk_write(EP_OUT, &b, CONTROL_TIMEOUT)?;
        if n != b.len() {
            return Err(Error::protocol(
                "SPAD control packet written short",
                &b[..n.min(b.len())],
            ));
        }
        Ok(())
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

    /// Reads one transfer and appends its frame to `batch`.
    fn next_frame(&mut self, batch: &mut FrameBatch, timeout: Duration) -> Result<()> {
        let len = self.format.frame_len();
        self.buf.resize(len, 0);
        let n = match self.link.bulk_read(EP_IN, &mut self.buf, timeout) {
            Ok(n) => n,
            Err(e) => {
                if e.is_disconnect() {
                    self.streaming = false;
                }
                return Err(e);
            }
        };
        batch.push_decoded(&self.format, &self.buf[..n])?;
        if let Some(f) = batch.frame(batch.len() - 1).footer {
            if let Some(prev) = self.last_count {
                // Counter gaps are lost frames; u32 wrap-around is handled.
                self.dropped += u64::from(f.frame_count.wrapping_sub(prev).wrapping_sub(1));
            }
            self.last_count = Some(f.frame_count);
        }
        Ok(())
    }
}

impl SpadCamera for SpadUsb {
    fn set_mode(&mut self, mode: Mode) -> Result<()> {
        self.idle("changing the mode")?;
        self.control(Control::SetMode(mode))
    }

    fn set_exposure(&mut self, exposure: Duration) -> Result<()> {
        self.idle("changing the exposure")?;
        let us = exposure.as_micros();
        if us == 0 || us > u128::from(u32::MAX) {
            return Err(Error::out_of_range(
                "SPAD exposure (us)",
                us as f64,
                1.0,
                f64::from(u32::MAX),
            ));
        }
        self.control(Control::SetExposureUs(us as u32))
    }

    fn set_roi(&mut self, rows: RowMask) -> Result<()> {
        self.idle("changing the ROI")?;
        // PF32 firmware quirk (E.4 [C] pando): a row in 0-15 and one in 16-31 are needed, else
        // frames corrupt. Kept here so a vendor-library backend behaves the same.
        if rows.0 & 0xFFFF == 0 || rows.0 >> 16 == 0 {
            return Err(Error::Unsupported {
                what: format!(
                    "ROI rows 0x{:08X}: need at least one row in 0-15 and one in 16-31",
                    rows.0
                ),
            });
        }
        self.control(Control::SetRows(rows))?;
        self.format.rows = rows;
        Ok(())
    }

    fn format(&self) -> FrameFormat {
        self.format
    }

    fn start(&mut self) -> Result<()> {
        self.control(Control::Start)?;
        self.streaming = true;
        self.last_count = None;
        Ok(())
    }

    fn stop(&mut self) -> Result<()> {
        self.streaming = false;
        self.control(Control::Stop)
    }

    fn read_frames(
        &mut self,
        batch: &mut FrameBatch,
        max: usize,
        timeout: Duration,
    ) -> Result<usize> {
        if !self.streaming {
            return Err(Error::Unsupported {
                what: "reading frames while not streaming; start first".into(),
            });
        }
        batch.clear();
        while batch.len() < max.max(1) {
            match self.next_frame(batch, timeout) {
                Ok(()) => {}
                // Frames already received are handed over; the timeout shows on the next call.
                Err(Error::Timeout { .. }) if !batch.is_empty() => break,
                Err(e) => return Err(e),
            }
        }
        Ok(batch.len())
    }

    fn dropped_frames(&self) -> u64 {
        self.dropped
    }
}

impl Instrument for SpadUsb {
    fn describe(&self) -> String {
        "SPAD 32x32 camera (USB bulk)".into()
    }
    fn as_spad_camera(&mut self) -> Option<&mut dyn SpadCamera> {
        Some(self)
    }
}
