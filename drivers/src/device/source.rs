//! A light source made of two devices: a laser and an AOTF on links of their own (the SuperK
//! beside an LMM5 combiner on USB HID), seen by the engine as one [`Instrument`] that is both.
//!
//! Its [`Aotf::check_link`] asks the AOTF, which the engine does beside every status read
//! during a run and the service between runs, so an AOTF unplugged mid-run ends the run the
//! way a lost laser does (emission off, the frames kept) instead of leaving the laser on
//! behind a shutter whose state nobody knows.

use std::time::Duration;

use super::{Aotf, Instrument, Interlock, Laser, LaserStatus};
use crate::error::Result;

/// A laser and a separate AOTF as one source.
#[derive(Debug)]
pub struct LaserWithAotf {
    laser: Box<dyn Instrument>,
    aotf: Box<dyn Instrument>,
    channels: usize,
}

impl LaserWithAotf {
    /// Joins `laser` (which must be a laser) and `aotf` (which must have an AOTF); `None`
    /// otherwise.
    pub fn new(mut laser: Box<dyn Instrument>, mut aotf: Box<dyn Instrument>) -> Option<Self> {
        laser.as_laser()?;
        let channels = aotf.as_aotf()?.channels();
        Some(Self {
            laser,
            aotf,
            channels,
        })
    }

    fn laser(&mut self) -> &mut dyn Laser {
        self.laser.as_laser().expect("checked in new")
    }

    fn aotf(&mut self) -> &mut dyn Aotf {
        self.aotf.as_aotf().expect("checked in new")
    }
}

impl Instrument for LaserWithAotf {
    fn describe(&self) -> String {
        format!("{} with {}", self.laser.describe(), self.aotf.describe())
    }
    fn as_laser(&mut self) -> Option<&mut dyn Laser> {
        Some(self)
    }
    fn as_aotf(&mut self) -> Option<&mut dyn Aotf> {
        Some(self)
    }
}

impl Laser for LaserWithAotf {
    fn set_emission(&mut self, on: bool) -> Result<()> {
        self.laser().set_emission(on)
    }
    fn set_power(&mut self, percent: f64) -> Result<()> {
        self.laser().set_power(percent)
    }
    fn power(&mut self) -> Result<f64> {
        self.laser().power()
    }
    fn interlock(&mut self) -> Result<Interlock> {
        self.laser().interlock()
    }
    fn reset_interlock(&mut self) -> Result<()> {
        self.laser().reset_interlock()
    }
    fn set_watchdog(&mut self, interval: Duration) -> Result<()> {
        self.laser().set_watchdog(interval)
    }
    fn watchdog(&mut self) -> Result<Duration> {
        self.laser().watchdog()
    }
    fn status(&mut self) -> Result<LaserStatus> {
        self.laser().status()
    }
}

impl Aotf for LaserWithAotf {
    fn channels(&self) -> usize {
        self.channels
    }
    fn set_wavelength(&mut self, channel: usize, nm: f64) -> Result<()> {
        self.aotf().set_wavelength(channel, nm)
    }
    fn set_amplitude(&mut self, channel: usize, percent: f64) -> Result<()> {
        self.aotf().set_amplitude(channel, percent)
    }
    fn set_rf(&mut self, on: bool) -> Result<()> {
        self.aotf().set_rf(on)
    }
    fn check_link(&mut self) -> Result<()> {
        self.aotf().check_link()
    }
}

/// What stands in the rig for a light source whose link was lost, once the service has let
/// the old drivers go (their drop switches emission off and closes the shutter as far as the
/// links allow, and frees the ports, so the reopen can claim them again): a laser and AOTF
/// whose every request fails with `Disconnected`.
#[derive(Debug, Clone)]
pub struct LostSource {
    why: String,
}

impl LostSource {
    /// Lost because of `why`.
    pub fn new(why: impl Into<String>) -> Self {
        Self { why: why.into() }
    }

    fn err<T>(&self) -> Result<T> {
        Err(crate::Error::Disconnected {
            reason: format!("the light source is lost ({})", self.why),
        })
    }
}

impl Instrument for LostSource {
    fn describe(&self) -> String {
        format!("lost light source ({})", self.why)
    }
    fn as_laser(&mut self) -> Option<&mut dyn Laser> {
        Some(self)
    }
    fn as_aotf(&mut self) -> Option<&mut dyn Aotf> {
        Some(self)
    }
}

impl Laser for LostSource {
    fn set_emission(&mut self, _on: bool) -> Result<()> {
        self.err()
    }
    fn set_power(&mut self, _percent: f64) -> Result<()> {
        self.err()
    }
    fn power(&mut self) -> Result<f64> {
        self.err()
    }
    fn interlock(&mut self) -> Result<Interlock> {
        self.err()
    }
    fn reset_interlock(&mut self) -> Result<()> {
        self.err()
    }
    fn set_watchdog(&mut self, _interval: Duration) -> Result<()> {
        self.err()
    }
    fn watchdog(&mut self) -> Result<Duration> {
        self.err()
    }
    fn status(&mut self) -> Result<LaserStatus> {
        self.err()
    }
}

impl Aotf for LostSource {
    fn channels(&self) -> usize {
        0
    }
    fn set_wavelength(&mut self, _channel: usize, _nm: f64) -> Result<()> {
        self.err()
    }
    fn set_amplitude(&mut self, _channel: usize, _percent: f64) -> Result<()> {
        self.err()
    }
    fn set_rf(&mut self, _on: bool) -> Result<()> {
        self.err()
    }
    fn check_link(&mut self) -> Result<()> {
        self.err()
    }
}
