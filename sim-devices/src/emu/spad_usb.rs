//! The simulated SPAD camera as a USB bulk link: [`SpadUsbEmulator`] implements the drivers'
//! `UsbLink`, so the real `SpadUsb` driver runs against simulated photons.
//!
//! Control packets written to the OUT endpoint are decoded with the drivers' codec
//! (`Control::decode`) and applied to a [`crate::rig::SimCamera`] (mode, exposure, rows,
//! start, stop) or to the wire format (packing, footer); each read from the IN endpoint is one
//! frame from the camera, paced in real time, encoded in the format the driver asked for
//! (`Frame::encode`). The camera's own [`crate::rig::CameraFaults`] still apply (lost frames,
//! a disconnect at a given frame).
//!
//! Faults ([`super::Faults`], one per bulk transfer, writes and reads counted alike):
//! `DropReply` on a read loses that frame (the next one is served, so the counter jumps);
//! `CorruptReply` delivers the frame one byte short; `Busy` / `Nack` fail a control write with
//! `Busy` / `Rejected` and a read with `Timeout`, changing nothing; `Stall(d)` makes every
//! transfer time out for `d`; `Disconnect` fails this and every later transfer with
//! `Disconnected`.

use std::time::{Duration, Instant};

use allphotons_drivers::codec::spad::{Control, FrameFormat, EP_IN, EP_OUT};
use allphotons_drivers::device::SpadCamera;
use allphotons_drivers::link::UsbLink;
use allphotons_drivers::{Error, Result};

use super::{Fault, Faults};
use crate::rig::SimCamera;

/// The simulated camera behind a USB bulk link.
#[derive(Debug)]
pub struct SpadUsbEmulator {
    camera: SimCamera,
    format: FrameFormat,
    faults: Faults,
    stalled_until: Option<Instant>,
    unplugged: bool,
}

fn timeout(t: Duration) -> Error {
    Error::Timeout {
        waited_ms: t.as_millis() as u64,
        attempts: 1,
    }
}

fn unplugged() -> Error {
    Error::Disconnected {
        reason: "emulated SPAD camera unplugged (injected fault)".into(),
    }
}

impl SpadUsbEmulator {
    /// The link to `camera`, with `faults`; frames go out 16-bit, all rows, with footer until
    /// the driver sets a format.
    pub fn new(camera: SimCamera, faults: Faults) -> Self {
        SpadUsbEmulator {
            camera,
            format: FrameFormat::FULL16,
            faults,
            stalled_until: None,
            unplugged: false,
        }
    }

    /// Applies the fault for one transfer; `Err` ends the transfer.
    fn fault(&mut self, t: Duration) -> Result<Option<Fault>> {
        if self.unplugged {
            return Err(unplugged());
        }
        if let Some(until) = self.stalled_until {
            let now = Instant::now();
            if now < until {
                std::thread::sleep(t.min(until - now));
                return Err(timeout(t));
            }
            self.stalled_until = None;
        }
        match self.faults.take() {
            Some(Fault::Disconnect) => {
                self.unplugged = true;
                Err(unplugged())
            }
            Some(Fault::Stall(d)) => {
                self.stalled_until = Some(Instant::now() + d);
                std::thread::sleep(t.min(d));
                Err(timeout(t))
            }
            f => Ok(f),
        }
    }

    fn apply(&mut self, c: Control) -> Result<()> {
        match c {
            Control::SetMode(m) => self.camera.set_mode(m),
            Control::SetExposureUs(us) => self
                .camera
                .set_exposure(Duration::from_micros(u64::from(us))),
            Control::SetRows(r) => {
                self.camera.set_roi(r)?;
                self.format.rows = r;
                Ok(())
            }
            Control::SetFormat { packing, footer } => {
                self.format.packing = packing;
                self.format.footer = footer;
                Ok(())
            }
            Control::Start => self.camera.start(),
            Control::Stop => self.camera.stop(),
        }
    }
}

impl UsbLink for SpadUsbEmulator {
    fn bulk_write(&mut self, endpoint: u8, data: &[u8], t: Duration) -> Result<usize> {
        let fault = self.fault(t)?;
        if endpoint != EP_OUT {
            return Err(Error::protocol(
                format!("emulated SPAD camera: no OUT endpoint 0x{endpoint:02X}"),
                data,
            ));
        }
        match fault {
            Some(Fault::Busy) => return Err(Error::Busy { attempts: 1 }),
            Some(Fault::Nack) => {
                return Err(Error::Rejected {
                    reason: "emulated SPAD camera refused the control packet".into(),
                })
            }
            _ => {}
        }
        self.apply(Control::decode(data)?)?;
        Ok(data.len())
    }

    fn bulk_read(&mut self, endpoint: u8, buf: &mut [u8], t: Duration) -> Result<usize> {
        let fault = self.fault(t)?;
        if endpoint != EP_IN {
            return Err(Error::protocol(
                format!("emulated SPAD camera: no IN endpoint 0x{endpoint:02X}"),
                &[],
            ));
        }
        if matches!(fault, Some(Fault::Busy | Fault::Nack)) {
            std::thread::sleep(t);
            return Err(timeout(t));
        }
        let mut frame = self.camera.next_frames(1, t)?.remove(0);
        if fault == Some(Fault::DropReply) {
            frame = self.camera.next_frames(1, t)?.remove(0);
        }
        let mut out = Vec::with_capacity(self.format.frame_len());
        frame.encode(&self.format, &mut out);
        if fault == Some(Fault::CorruptReply) {
            out.pop();
        }
        if out.len() > buf.len() {
            return Err(Error::Io {
                kind: std::io::ErrorKind::InvalidData,
                message: format!("transfer overflow: {} bytes into {}", out.len(), buf.len()),
            });
        }
        buf[..out.len()].copy_from_slice(&out);
        Ok(out.len())
    }
}
