//! NKT SuperK EXTREME with a SuperK SELECT RF driver on one Interbus serial link
//! (`docs/protocols.md` A and F).
//!
//! Safety inside the driver (`docs/protocols.md` F.7 [I], `docs/design.md` 6):
//! - [`SuperK::connect`] arms the emission watchdog and reads it back before anything else,
//!   and refuses a laser whose watchdog reads back 0;
//! - emission on is refused unless the interlock register reads "OK";
//! - when a request fails with `Disconnected` or `Timeout` (every retry spent), and on `Drop`,
//!   the driver sends emission off, RF off, as far as the link still allows.

use std::fmt;
use std::time::Duration;

use super::{check_range, Aotf, Instrument, Interlock, Laser, LaserStatus};
use crate::codec::interbus::{
    generic, le_u16, le_u32, rf, superk, InterlockState, ReadRegister, WriteRegister, HOST,
};
use crate::codec::{transact, RetryPolicy, RxBuffer};
use crate::error::{hex, Error, Result};
use crate::link::SerialLink;

/// Addresses and safety settings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SuperKConfig {
    /// Our host address (A.6: >= 0xA1).
    pub host: u8,
    /// Main module address (A.6 [C2]: 0x0F).
    pub laser: u8,
    /// RF driver address, if a SELECT is fitted (A.6 [C]: 0x10 + rotary switch).
    pub rf: Option<u8>,
    /// Watchdog interval in seconds, 1-255 (F.7 [I]: 2-3 s, >= 2 s to ride out lost replies, F.6).
    pub watchdog_s: u8,
    /// Per-request timeout and attempts.
    pub policy: RetryPolicy,
}

impl Default for SuperKConfig {
    fn default() -> Self {
        SuperKConfig {
            host: HOST,
            laser: superk::ADDRESS,
            rf: Some(rf::ADDRESS),
            watchdog_s: 3,
            policy: RetryPolicy::NKT,
        }
    }
}

/// The SuperK + SELECT driver.
pub struct SuperK {
    link: Box<dyn SerialLink>,
    rx: RxBuffer,
    cfg: SuperKConfig,
    /// Connected crystal's wavelength range in pm, read on connect.
    crystal_pm: Option<(u32, u32)>,
    /// Set once the link failed; later calls fail fast.
    lost: Option<Error>,
}

impl fmt::Debug for SuperK {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("SuperK")
            .field("cfg", &self.cfg)
            .field("crystal_pm", &self.crystal_pm)
            .field("lost", &self.lost)
            .finish_non_exhaustive()
    }
}

impl SuperK {
    /// Checks the module type, arms the watchdog (and reads it back), and reads the SELECT
    /// crystal's wavelength range. Emission is not touched.
    pub fn connect(link: Box<dyn SerialLink>, cfg: SuperKConfig) -> Result<Self> {
        check_range(
            "SuperK watchdog interval (s)",
            f64::from(cfg.watchdog_s),
            1.0,
            255.0,
        )?;
        let mut me = SuperK {
            link,
            rx: RxBuffer::new(),
            cfg,
            crystal_pm: None,
            lost: None,
        };
        let ty = me.read(cfg.laser, generic::MODULE_TYPE)?;
        if !matches!(ty.as_slice(), [t, ..] if superk::MODULE_TYPES.contains(t)) {
            return Err(Error::protocol(
                format!(
                    "module at 0x{:02X} is not a SuperK EXTREME/FIANIUM (type 0x60 or 0x88)",
                    cfg.laser
                ),
                &ty,
            ));
        }
        me.arm_watchdog(cfg.watchdog_s)?;
        if let Some(rf_addr) = cfg.rf {
            let lo = me.read(rf_addr, rf::MIN_WAVELENGTH)?;
            let hi = me.read(rf_addr, rf::MAX_WAVELENGTH)?;
            match (le_u32(&lo), le_u32(&hi)) {
                (Some(lo), Some(hi)) if lo < hi => me.crystal_pm = Some((lo, hi)),
                _ => {
                    return Err(Error::protocol(
                        "SELECT crystal wavelength range unreadable (no crystal connected?)",
                        &[lo, hi].concat(),
                    ))
                }
            }
        }
        Ok(me)
    }

    /// The connected crystal's wavelength range in nm.
    pub fn crystal_range_nm(&self) -> Option<(f64, f64)> {
        self.crystal_pm
            .map(|(lo, hi)| (f64::from(lo) / 1000.0, f64::from(hi) / 1000.0))
    }

    fn arm_watchdog(&mut self, seconds: u8) -> Result<()> {
        self.write(self.cfg.laser, superk::WATCHDOG, vec![seconds])?;
        let back = self.read(self.cfg.laser, superk::WATCHDOG)?;
        if back.first() != Some(&seconds) {
            return Err(Error::Rejected {
                reason: format!(
                    "watchdog interval reads back {} after writing {seconds} s; refusing to arm",
                    hex(&back)
                ),
            });
        }
        Ok(())
    }

    fn ensure_link(&self) -> Result<()> {
        match &self.lost {
            Some(e) => Err(e.clone()),
            None => Ok(()),
        }
    }

    /// After a failed request: if the link looks lost, switch emission off as far as it allows.
    fn on_error(&mut self, e: Error) -> Error {
        if matches!(e, Error::Disconnected { .. } | Error::Timeout { .. }) && self.lost.is_none() {
            self.lost = Some(e.clone());
            self.safe_off();
        }
        e
    }

    /// Best effort: emission off, then RF off; one attempt each, errors ignored (the hardware
    /// watchdog covers what this cannot reach).
    fn safe_off(&mut self) {
        let once = RetryPolicy {
            attempts: 1,
            ..self.cfg.policy
        };
        let off = |link: &mut dyn SerialLink, rx: &mut RxBuffer, module: u8, reg: u8| {
            let cmd = WriteRegister {
                module,
                host: self.cfg.host,
                register: reg,
                data: vec![0],
            };
            transact(link, rx, &cmd, once, &mut |_| {})
        };
        let _ = off(
            &mut *self.link,
            &mut self.rx,
            self.cfg.laser,
            superk::EMISSION,
        );
        if let Some(rf_addr) = self.cfg.rf {
            let _ = off(&mut *self.link, &mut self.rx, rf_addr, rf::RF_POWER);
        }
    }

    /// READ `register` of `module`.
    pub fn read(&mut self, module: u8, register: u8) -> Result<Vec<u8>> {
        self.ensure_link()?;
        let cmd = ReadRegister {
            module,
            host: self.cfg.host,
            register,
        };
        transact(
            &mut *self.link,
            &mut self.rx,
            &cmd,
            self.cfg.policy,
            &mut |_| {},
        )
        .map_err(|e| self.on_error(e))
    }

    /// WRITE `register` of `module`.
    pub fn write(&mut self, module: u8, register: u8, data: Vec<u8>) -> Result<()> {
        self.ensure_link()?;
        let cmd = WriteRegister {
            module,
            host: self.cfg.host,
            register,
            data,
        };
        transact(
            &mut *self.link,
            &mut self.rx,
            &cmd,
            self.cfg.policy,
            &mut |_| {},
        )
        .map_err(|e| self.on_error(e))
    }

    fn read_u16(&mut self, module: u8, register: u8) -> Result<u16> {
        let d = self.read(module, register)?;
        le_u16(&d).ok_or_else(|| Error::protocol("register read back empty", &d))
    }

    fn interlock_state(&mut self) -> Result<InterlockState> {
        Ok(InterlockState::from_register(
            self.read_u16(self.cfg.laser, superk::INTERLOCK)?,
        ))
    }

    fn rf_address(&self) -> Result<u8> {
        self.cfg.rf.ok_or_else(|| Error::Unsupported {
            what: "AOTF: no SELECT RF driver configured".into(),
        })
    }

    fn check_channel(channel: usize) -> Result<u8> {
        check_range(
            "SELECT channel",
            channel as f64,
            0.0,
            (rf::CHANNELS - 1) as f64,
        )?;
        Ok(channel as u8)
    }
}

impl Laser for SuperK {
    fn set_emission(&mut self, on: bool) -> Result<()> {
        if on {
            let state = self.interlock_state()?;
            if state != InterlockState::Ok {
                return Err(Error::Interlock {
                    state: state.describe(),
                });
            }
            // The watchdog may have been cleared by a power cycle since connect.
            if self.read(self.cfg.laser, superk::WATCHDOG)?.first() == Some(&0) {
                self.arm_watchdog(self.cfg.watchdog_s)?;
            }
        }
        let v = if on { superk::EMISSION_ON } else { 0 };
        self.write(self.cfg.laser, superk::EMISSION, vec![v])
    }

    fn set_power(&mut self, percent: f64) -> Result<()> {
        check_range("SuperK power setpoint (%)", percent, 0.0, 100.0)?;
        let permille = (percent * 10.0).round() as u16;
        self.write(
            self.cfg.laser,
            superk::POWER,
            permille.to_le_bytes().to_vec(),
        )
    }

    fn power(&mut self) -> Result<f64> {
        Ok(f64::from(self.read_u16(self.cfg.laser, superk::POWER)?) / 10.0)
    }

    fn interlock(&mut self) -> Result<Interlock> {
        Ok(match self.interlock_state()? {
            InterlockState::Ok => Interlock::Ok,
            InterlockState::WaitingForReset => Interlock::NeedsReset,
            s => Interlock::Open {
                reason: s.describe(),
            },
        })
    }

    fn reset_interlock(&mut self) -> Result<()> {
        // Write > 0 resets; only works with the chain closed (A.9 [C]).
        self.write(
            self.cfg.laser,
            superk::INTERLOCK,
            1u16.to_le_bytes().to_vec(),
        )
    }

    fn set_watchdog(&mut self, interval: Duration) -> Result<()> {
        let s = interval.as_secs_f64().round();
        check_range("SuperK watchdog interval (s)", s, 1.0, 255.0)?;
        self.cfg.watchdog_s = s as u8;
        self.arm_watchdog(s as u8)
    }

    fn watchdog(&mut self) -> Result<Duration> {
        let d = self.read(self.cfg.laser, superk::WATCHDOG)?;
        let s = *d
            .first()
            .ok_or_else(|| Error::protocol("watchdog register read back empty", &d))?;
        Ok(Duration::from_secs(u64::from(s)))
    }

    fn status(&mut self) -> Result<LaserStatus> {
        let bits = self.read_u16(self.cfg.laser, generic::STATUS)?;
        let interlock = self.interlock()?;
        Ok(LaserStatus {
            emission: bits & superk::STATUS_EMISSION != 0,
            interlock,
            error: bits & superk::STATUS_ERROR != 0,
            raw: u32::from(bits),
        })
    }
}

impl Aotf for SuperK {
    fn channels(&self) -> usize {
        if self.cfg.rf.is_some() {
            rf::CHANNELS
        } else {
            0
        }
    }

    fn set_wavelength(&mut self, channel: usize, nm: f64) -> Result<()> {
        let addr = self.rf_address()?;
        let ch = Self::check_channel(channel)?;
        let (lo, hi) = self
            .crystal_range_nm()
            .unwrap_or((0.0, f64::from(u32::MAX) / 1e3));
        check_range(&format!("SELECT channel {ch} wavelength (nm)"), nm, lo, hi)?;
        // Wavelength registers hold pm (A.10 [C2]: 628 nm -> 628000).
        let pm = (nm * 1000.0).round() as u32;
        self.write(addr, rf::WAVELENGTH_0 + ch, pm.to_le_bytes().to_vec())
    }

    fn set_amplitude(&mut self, channel: usize, percent: f64) -> Result<()> {
        let addr = self.rf_address()?;
        let ch = Self::check_channel(channel)?;
        check_range(
            &format!("SELECT channel {ch} amplitude (%)"),
            percent,
            0.0,
            100.0,
        )?;
        let permille = (percent * 10.0).round() as u16;
        self.write(addr, rf::AMPLITUDE_0 + ch, permille.to_le_bytes().to_vec())
    }

    fn check_link(&mut self) -> Result<()> {
        self.ensure_link()
    }

    fn set_rf(&mut self, on: bool) -> Result<()> {
        let addr = self.rf_address()?;
        self.write(addr, rf::RF_POWER, vec![u8::from(on)])
    }
}

impl Instrument for SuperK {
    fn describe(&self) -> String {
        format!(
            "NKT SuperK at 0x{:02X}{}",
            self.cfg.laser,
            self.cfg
                .rf
                .map(|a| format!(" + SELECT RF driver at 0x{a:02X}"))
                .unwrap_or_default()
        )
    }
    fn as_laser(&mut self) -> Option<&mut dyn Laser> {
        Some(self)
    }
    fn as_aotf(&mut self) -> Option<&mut dyn Aotf> {
        self.cfg.rf.is_some().then_some(self as &mut dyn Aotf)
    }
}

impl Drop for SuperK {
    /// Emission off (and RF off) on the way out, whatever state the driver is in.
    fn drop(&mut self) {
        self.safe_off();
    }
}
