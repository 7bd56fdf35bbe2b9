//! LMM5-class AOTF laser combiner over USB HID (`docs/protocols.md` D).
//!
//! As an [`Aotf`]: one channel per laser line (wavelengths fixed by the lines fitted, given in
//! the configuration), amplitude = transmission, RF on/off = shutter. Dropping the driver
//! closes the shutter.

use std::fmt;
use std::time::Duration;

use super::{check_range, Aotf, Instrument};
use crate::codec::lmm5::{Lmm5Command, Lmm5Reply};
use crate::error::{Error, Result};
use crate::link::HidLink;

/// Reply timeout (D [C]: Micro-Manager's default answer timeout is 20 ms; we allow more).
pub const REPLY_TIMEOUT: Duration = Duration::from_millis(100);

/// The LMM5 driver.
pub struct Lmm5 {
    link: Box<dyn HidLink>,
    lines_nm: Vec<f64>,
    firmware: Lmm5Firmware,
}

/// The combiner's firmware version, major.minor ([`Lmm5::firmware`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Lmm5Firmware {
    /// Major version.
    pub major: u8,
    /// Minor version.
    pub minor: u8,
}

impl fmt::Debug for Lmm5 {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Lmm5")
            .field("lines_nm", &self.lines_nm)
            .field("firmware", &self.firmware)
            .finish_non_exhaustive()
    }
}

impl Lmm5 {
    /// Opens the combiner: reads the firmware version. `lines_nm` are the fitted laser lines.
    pub fn connect(link: Box<dyn HidLink>, lines_nm: Vec<f64>) -> Result<Self> {
        let mut me = Lmm5 {
            link,
            lines_nm,
            firmware: Lmm5Firmware::default(),
        };
        if let Lmm5Reply::Firmware(a, b) = me.exchange(Lmm5Command::FirmwareVersion)? {
            me.firmware = Lmm5Firmware { major: a, minor: b };
        }
        Ok(me)
    }

    /// The firmware version read at connect.
    pub fn firmware(&self) -> Lmm5Firmware {
        self.firmware
    }

    /// Sends one command and decodes its reply.
    pub fn exchange(&mut self, cmd: Lmm5Command) -> Result<Lmm5Reply> {
        self.link.write_report(&cmd.to_report())?;
        let mut buf = [0u8; 64];
        let n = self.link.read_report(&mut buf, REPLY_TIMEOUT)?;
        if n == 0 {
            return Err(Error::Timeout {
                waited_ms: REPLY_TIMEOUT.as_millis() as u64,
                attempts: 1,
            });
        }
        cmd.decode(&buf[..n])
    }

    fn line(&self, channel: usize) -> Result<u8> {
        if channel < self.lines_nm.len() {
            Ok(channel as u8)
        } else {
            Err(Error::out_of_range(
                "LMM5 line",
                channel as f64,
                0.0,
                self.lines_nm.len().saturating_sub(1) as f64,
            ))
        }
    }
}

impl Aotf for Lmm5 {
    fn channels(&self) -> usize {
        self.lines_nm.len()
    }

    fn set_wavelength(&mut self, channel: usize, nm: f64) -> Result<()> {
        let line = self.line(channel)?;
        let fixed = self.lines_nm[usize::from(line)];
        if (nm - fixed).abs() <= 0.5 {
            Ok(())
        } else {
            Err(Error::Unsupported {
                what: format!("LMM5 line {line} is fixed at {fixed} nm, cannot tune to {nm} nm"),
            })
        }
    }

    fn set_amplitude(&mut self, channel: usize, percent: f64) -> Result<()> {
        let line = self.line(channel)?;
        check_range(
            &format!("LMM5 line {line} transmission (%)"),
            percent,
            0.0,
            100.0,
        )?;
        let permille = (percent * 10.0).round() as i16;
        self.exchange(Lmm5Command::SetTransmission { line, permille })?;
        Ok(())
    }

    fn set_rf(&mut self, on: bool) -> Result<()> {
        self.exchange(Lmm5Command::SetShutter(on))?;
        Ok(())
    }

    fn check_link(&mut self) -> Result<()> {
        self.exchange(Lmm5Command::GetShutter).map(drop)
    }
}

impl Instrument for Lmm5 {
    fn describe(&self) -> String {
        format!(
            "LMM5 combiner fw {}.{} ({} lines)",
            self.firmware.major,
            self.firmware.minor,
            self.lines_nm.len()
        )
    }
    fn as_aotf(&mut self) -> Option<&mut dyn Aotf> {
        Some(self)
    }
}

impl Drop for Lmm5 {
    fn drop(&mut self) {
        let _ = self.exchange(Lmm5Command::SetShutter(false));
    }
}
