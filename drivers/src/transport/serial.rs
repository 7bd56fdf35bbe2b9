//! Serial ports (and pseudo-terminals) via serialport, built without libudev.

use std::io::{self, Read, Write};
use std::thread;
use std::time::Duration;

use serialport::{ClearBuffer, DataBits, FlowControl, Parity, SerialPort, StopBits};

use super::Candidate;
use crate::error::{Error, Result};
use crate::link::SerialLink;

/// A serial port as a [`SerialLink`].
///
/// Ports are opened exclusively (TIOCEXCL). A pseudo-terminal's tty outlives its client, so
/// the flag would stay set after close and refuse the next (non-root) opener with EBUSY; the
/// link therefore clears it again when dropped.
pub struct SerialPortLink {
    port: Box<dyn SerialPort>,
    #[cfg(unix)]
    release: Option<serialport::TTYPort>,
}

impl std::fmt::Debug for SerialPortLink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SerialPortLink")
            .field("name", &self.port.name())
            .finish()
    }
}

fn port_error(path: &str, e: serialport::Error) -> Error {
    match e.kind() {
        serialport::ErrorKind::NoDevice => Error::Disconnected {
            reason: format!("{path}: {e}"),
        },
        serialport::ErrorKind::Io(kind) => Error::Io {
            kind,
            message: format!("{path}: {e}"),
        },
        _ => Error::Io {
            kind: io::ErrorKind::Other,
            message: format!("{path}: {e}"),
        },
    }
}

impl SerialPortLink {
    /// Wraps an open port.
    pub fn new(port: Box<dyn SerialPort>) -> Self {
        SerialPortLink {
            port,
            #[cfg(unix)]
            release: None,
        }
    }

    /// Opens `path` at `baud`, 8N1, with `flow` control, and discards any bytes already
    /// waiting (left over from an earlier session on the same port).
    pub fn open(path: &str, baud: u32, rts_cts: bool) -> Result<Self> {
        let builder = serialport::new(path, baud)
            .data_bits(DataBits::Eight)
            .parity(Parity::None)
            .stop_bits(StopBits::One)
            .flow_control(if rts_cts {
                FlowControl::Hardware
            } else {
                FlowControl::None
            })
            .timeout(Duration::from_millis(100));
        #[cfg(unix)]
        let me = {
            let tty = builder.open_native().map_err(|e| port_error(path, e))?;
            let release = tty.try_clone_native().ok();
            SerialPortLink {
                port: Box::new(tty),
                release,
            }
        };
        #[cfg(not(unix))]
        let me = SerialPortLink::new(builder.open().map_err(|e| port_error(path, e))?);
        me.port
            .clear(ClearBuffer::Input)
            .map_err(|e| port_error(path, e))?;
        Ok(me)
    }

    /// NKT Interbus: 115200 baud (docs/protocols.md A.2 [C2]), 8N1 without flow control (A.2 [I]).
    pub fn open_nkt(path: &str) -> Result<Self> {
        Self::open(path, 115_200, false)
    }

    /// Zaber ASCII: 115200 baud, 8N1, no flow control (docs/protocols.md C [C]).
    pub fn open_zaber(path: &str) -> Result<Self> {
        Self::open(path, 115_200, false)
    }

    /// Thorlabs APT on an FTDI port: 115200 8N1 (docs/protocols.md B.7 [C2]), then the FTDI set-up
    /// sequence of B.7 [C] (S-THM): wait 50 ms, purge RX and TX, wait 50 ms, RTS/CTS flow control,
    /// assert RTS.
    pub fn open_apt(path: &str) -> Result<Self> {
        let mut me = Self::open(path, 115_200, false)?;
        let err = |e| port_error(path, e);
        thread::sleep(Duration::from_millis(50));
        me.port.clear(ClearBuffer::All).map_err(err)?;
        thread::sleep(Duration::from_millis(50));
        me.port
            .set_flow_control(FlowControl::Hardware)
            .map_err(err)?;
        // A pseudo-terminal (an emulator) has no modem-control lines: asserting RTS fails there
        // with ENOTTY and means nothing, so it is skipped.
        if !is_pty(path) {
            me.port.write_request_to_send(true).map_err(err)?;
        }
        Ok(me)
    }
}

#[cfg(unix)]
impl Drop for SerialPortLink {
    fn drop(&mut self) {
        if let Some(tty) = &mut self.release {
            // Best effort: a port that has gone cannot be released and needs no release.
            let _ = tty.set_exclusive(false);
        }
    }
}

/// The two sides of a pseudo-terminal ([`pty_pair`]).
#[cfg(unix)]
#[derive(Debug)]
pub struct PtyPair {
    /// The master side: what an emulator serves on.
    pub master: SerialPortLink,
    /// The slave side: keep it open while serving, so that the master never reads EIO between
    /// clients.
    pub slave: SerialPortLink,
    /// The slave's path: what a client opens, like any serial port.
    pub path: String,
}

/// A new pseudo-terminal pair.
///
/// Pair creation is serialised through a process-wide lock: serialport notes that it is not
/// thread-safe.
#[cfg(unix)]
pub fn pty_pair() -> Result<PtyPair> {
    static PAIR: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let pair = {
        let _guard = PAIR.lock().unwrap_or_else(|p| p.into_inner());
        serialport::TTYPort::pair()
    };
    let (master, slave) = pair.map_err(|e| Error::Io {
        kind: io::ErrorKind::Other,
        message: format!("cannot create a pseudo-terminal pair: {e}"),
    })?;
    let path = slave.name().unwrap_or_default();
    Ok(PtyPair {
        master: SerialPortLink::new(Box::new(master)),
        slave: SerialPortLink::new(Box::new(slave)),
        path,
    })
}

/// Whether `path` names a pseudo-terminal's slave side (Linux devpts).
fn is_pty(path: &str) -> bool {
    cfg!(target_os = "linux") && path.starts_with("/dev/pts/")
}

/// EIO: what Linux returns for a tty whose other end (USB adapter, pty master) has gone;
/// reported as `BrokenPipe`, i.e. `Disconnected`.
fn gone(e: io::Error) -> io::Error {
    #[cfg(target_os = "linux")]
    if e.raw_os_error() == Some(5) {
        return io::Error::new(io::ErrorKind::BrokenPipe, e);
    }
    e
}

impl Read for SerialPortLink {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        self.port.read(buf).map_err(gone)
    }
}

impl Write for SerialPortLink {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.port.write(buf).map_err(gone)
    }
    /// serialport reports a failed `tcdrain` as "flush failed" without the errno; on a tty
    /// that means the other end has gone, so it reads as `Disconnected` too.
    fn flush(&mut self) -> io::Result<()> {
        self.port.flush().map_err(|e| match e.kind() {
            io::ErrorKind::Other if e.raw_os_error().is_none() => {
                io::Error::new(io::ErrorKind::BrokenPipe, e)
            }
            _ => gone(e),
        })
    }
}

impl SerialLink for SerialPortLink {
    fn set_timeout(&mut self, timeout: Duration) -> Result<()> {
        let name = self.port.name().unwrap_or_default();
        self.port
            .set_timeout(timeout.max(Duration::from_millis(1)))
            .map_err(|e| port_error(&name, e))
    }

    fn clear_input(&mut self) -> Result<()> {
        let name = self.port.name().unwrap_or_default();
        self.port
            .clear(ClearBuffer::Input)
            .map_err(|e| port_error(&name, e))
    }
}

/// Serial ports present, with the USB VID:PID where the port is a USB bridge.
pub fn list() -> Result<Vec<Candidate>> {
    let ports = serialport::available_ports().map_err(|e| port_error("serial ports", e))?;
    Ok(ports
        .into_iter()
        .map(|p| {
            let usb_id = match &p.port_type {
                serialport::SerialPortType::UsbPort(u) => Some((u.vid, u.pid)),
                _ => None,
            };
            Candidate {
                transport: "serial",
                location: p.port_name,
                usb_id,
            }
        })
        .collect())
}
