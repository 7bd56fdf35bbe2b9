//! NKT Photonics Interbus: telegram framing, byte stuffing, CRC-16, message types and register
//! reads/writes, plus the SuperK EXTREME and SELECT RF-driver register maps.
//!
//! Facts from `docs/protocols.md` section A; each item says whether the source confirms it
//! (`[C]`, `[C2]`) or it is an inference (`[I]`), as that page does.

use super::{Command, DecodeError, Framer, Scan};
use crate::error::{Error, Result};

/// Start of telegram (A.3 [C2]).
pub const SOT: u8 = 0x0D;
/// End of telegram (A.3 [C2]).
pub const EOT: u8 = 0x0A;
/// Escape byte; the escaped byte follows as value + 0x40 (A.3 [C2]).
pub const ESC: u8 = 0x5E;
/// Most data bytes in one telegram (A.3 [C], QMI rejects more).
pub const MAX_DATA: usize = 240;
/// Our host address (A.6: hosts are 0xA1-0xFF [C]; the worked telegrams of A.11 use 0xA2).
pub const HOST: u8 = 0xA2;

/// CRC-16/XMODEM: polynomial 0x1021, init 0, no reflection, no final XOR (A.5 [C2]), over the
/// unescaped bytes from destination through the last data byte.
pub fn crc16(bytes: &[u8]) -> u16 {
    let mut crc: u16 = 0;
    for &b in bytes {
        crc ^= u16::from(b) << 8;
        for _ in 0..8 {
            crc = if crc & 0x8000 != 0 {
                (crc << 1) ^ 0x1021
            } else {
                crc << 1
            };
        }
    }
    crc
}

/// Interbus message types (A.4 [C2]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum MsgType {
    /// 0: message not understood / not applicable / not allowed.
    Nack,
    /// 1: the module saw a CRC error in our request.
    CrcError,
    /// 2: module too busy to answer.
    Busy,
    /// 3: reply to WRITE.
    Ack,
    /// 4: read a register.
    Read,
    /// 5: write a register.
    Write,
    /// 6: set the bits that are 1 in the data.
    WriteSet,
    /// 7: clear the bits that are 1 in the data.
    WriteClear,
    /// 8: reply to READ carrying the register content.
    Datagram,
    /// 9: toggle the bits that are 1 in the data.
    WriteToggle,
}

impl MsgType {
    /// The wire code.
    pub fn code(self) -> u8 {
        match self {
            MsgType::Nack => 0,
            MsgType::CrcError => 1,
            MsgType::Busy => 2,
            MsgType::Ack => 3,
            MsgType::Read => 4,
            MsgType::Write => 5,
            MsgType::WriteSet => 6,
            MsgType::WriteClear => 7,
            MsgType::Datagram => 8,
            MsgType::WriteToggle => 9,
        }
    }

    /// The type for a wire code, if it is one.
    pub fn from_code(code: u8) -> Option<Self> {
        Some(match code {
            0 => MsgType::Nack,
            1 => MsgType::CrcError,
            2 => MsgType::Busy,
            3 => MsgType::Ack,
            4 => MsgType::Read,
            5 => MsgType::Write,
            6 => MsgType::WriteSet,
            7 => MsgType::WriteClear,
            8 => MsgType::Datagram,
            9 => MsgType::WriteToggle,
            _ => return None,
        })
    }
}

/// One Interbus telegram, unescaped (A.3).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Telegram {
    /// Destination address.
    pub dest: u8,
    /// Source address.
    pub src: u8,
    /// Message type.
    pub kind: MsgType,
    /// Register number.
    pub register: u8,
    /// Data bytes (little-endian integers, A.3 [C2]); at most [`MAX_DATA`].
    pub data: Vec<u8>,
}

fn push_escaped(out: &mut Vec<u8>, b: u8) {
    if matches!(b, SOT | EOT | ESC) {
        out.push(ESC);
        out.push(b + 0x40);
    } else {
        out.push(b);
    }
}

impl Telegram {
    /// Appends SOT, the escaped body and CRC, and EOT to `out`; returns the bytes appended.
    pub fn encode(&self, out: &mut Vec<u8>) -> Result<usize> {
        if self.data.len() > MAX_DATA {
            return Err(Error::out_of_range(
                "Interbus data length (bytes)",
                self.data.len() as f64,
                0.0,
                MAX_DATA as f64,
            ));
        }
        let start = out.len();
        let mut body = Vec::with_capacity(4 + self.data.len() + 2);
        body.extend_from_slice(&[self.dest, self.src, self.kind.code(), self.register]);
        body.extend_from_slice(&self.data);
        let crc = crc16(&body);
        // The CRC is big-endian and escaped like the rest (A.3 [C2]).
        body.extend_from_slice(&crc.to_be_bytes());
        out.push(SOT);
        for &b in &body {
            push_escaped(out, b);
        }
        out.push(EOT);
        Ok(out.len() - start)
    }

    /// The encoded bytes.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut v = Vec::new();
        // Encoding only fails for oversize data, which callers of `to_bytes` never build.
        self.encode(&mut v).map(|_| v).unwrap_or_default()
    }

    /// Decodes one frame from SOT to EOT inclusive: un-escape, check length and CRC.
    ///
    /// Damage (bad escape, short body, CRC mismatch) comes back as `Error::Protocol`.
    pub fn decode(frame: &[u8]) -> Result<Telegram> {
        let inner = match frame {
            [SOT, inner @ .., EOT] => inner,
            _ => {
                return Err(Error::protocol(
                    "Interbus telegram not framed by 0D .. 0A",
                    frame,
                ))
            }
        };
        let mut body = Vec::with_capacity(inner.len());
        let mut it = inner.iter();
        while let Some(&b) = it.next() {
            match b {
                ESC => match it.next() {
                    // S-PLL rejects anything but 4A/4D/9E after the escape byte (A.3 [C]).
                    Some(&e @ (0x4A | 0x4D | 0x9E)) => body.push(e - 0x40),
                    _ => return Err(Error::protocol("Interbus bad escape sequence", frame)),
                },
                SOT | EOT => {
                    return Err(Error::protocol(
                        "Interbus unescaped 0D/0A inside telegram",
                        frame,
                    ))
                }
                b => body.push(b),
            }
        }
        // dest, src, type, register, CRC: at least 6 bytes (A.3 [C] S-QMI).
        if body.len() < 6 {
            return Err(Error::protocol(
                "Interbus telegram shorter than 6 bytes",
                frame,
            ));
        }
        let (msg, crc) = body.split_at(body.len() - 2);
        let got = u16::from_be_bytes([crc[0], crc[1]]);
        if crc16(msg) != got {
            return Err(Error::protocol("Interbus CRC mismatch", frame));
        }
        let kind = MsgType::from_code(msg[2])
            .ok_or_else(|| Error::protocol("Interbus unknown message type", frame))?;
        Ok(Telegram {
            dest: msg[0],
            src: msg[1],
            kind,
            register: msg[3],
            data: msg[4..].to_vec(),
        })
    }
}

/// Interbus framing: a telegram runs from SOT to the next EOT; bytes before a SOT are noise.
#[derive(Debug, Clone, Copy)]
pub struct InterbusFramer;

impl Framer for InterbusFramer {
    fn scan(buf: &[u8]) -> Scan {
        let Some(start) = buf.iter().position(|&b| b == SOT) else {
            return Scan::Incomplete { discard: buf.len() };
        };
        // A second SOT before EOT means the first telegram was cut short: restart there.
        for (i, &b) in buf.iter().enumerate().skip(start + 1) {
            match b {
                EOT => return Scan::Frame { start, end: i + 1 },
                SOT => return Scan::Frame { start, end: i },
                _ => {}
            }
        }
        Scan::Incomplete { discard: start }
    }
}

fn reply_for(
    frame: &[u8],
    module: u8,
    host: u8,
    register: u8,
) -> std::result::Result<Telegram, DecodeError> {
    let t = match Telegram::decode(frame) {
        Ok(t) => t,
        Err(e) => return Err(DecodeError::Corrupt(e)),
    };
    // Replies swap addresses and echo the register (A.4 [C2]); a stale or foreign reply is
    // skipped without resending (A.7 [C] S-QMI).
    if t.dest != host || t.src != module || t.register != register {
        return Err(DecodeError::Unrelated);
    }
    match t.kind {
        MsgType::Busy => Err(DecodeError::Retry(Error::Busy { attempts: 1 })),
        MsgType::CrcError => Err(DecodeError::Retry(Error::protocol(
            "module reported a CRC error in our request",
            frame,
        ))),
        MsgType::Nack => Err(DecodeError::Fatal(Error::Rejected {
            reason: format!("module 0x{module:02X} answered NACK to register 0x{register:02X}"),
        })),
        _ => Ok(t),
    }
}

/// READ a register; the reply is a DATAGRAM with the register's bytes (A.4 [C2]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReadRegister {
    /// Module address.
    pub module: u8,
    /// Host address.
    pub host: u8,
    /// Register.
    pub register: u8,
}

impl Command for ReadRegister {
    type Framer = InterbusFramer;
    type Response = Vec<u8>;

    fn encode(&self, buf: &mut Vec<u8>) -> Result<usize> {
        Telegram {
            dest: self.module,
            src: self.host,
            kind: MsgType::Read,
            register: self.register,
            data: Vec::new(),
        }
        .encode(buf)
    }

    fn decode(&self, frame: &[u8]) -> Result<Vec<u8>, DecodeError> {
        let t = reply_for(frame, self.module, self.host, self.register)?;
        match t.kind {
            MsgType::Datagram => Ok(t.data),
            _ => Err(DecodeError::Fatal(Error::protocol(
                "Interbus reply to READ is not a DATAGRAM",
                frame,
            ))),
        }
    }
}

/// WRITE a register; the reply is an ACK echoing the register (A.4 [C2]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WriteRegister {
    /// Module address.
    pub module: u8,
    /// Host address.
    pub host: u8,
    /// Register.
    pub register: u8,
    /// Little-endian value bytes.
    pub data: Vec<u8>,
}

impl Command for WriteRegister {
    type Framer = InterbusFramer;
    type Response = ();

    fn encode(&self, buf: &mut Vec<u8>) -> Result<usize> {
        Telegram {
            dest: self.module,
            src: self.host,
            kind: MsgType::Write,
            register: self.register,
            data: self.data.clone(),
        }
        .encode(buf)
    }

    fn decode(&self, frame: &[u8]) -> Result<(), DecodeError> {
        let t = reply_for(frame, self.module, self.host, self.register)?;
        match t.kind {
            MsgType::Ack => Ok(()),
            _ => Err(DecodeError::Fatal(Error::protocol(
                "Interbus reply to WRITE is not an ACK",
                frame,
            ))),
        }
    }
}

/// Reads a little-endian u16 register value (`[lo, hi]`; a 1-byte value is accepted, since
/// some registers shrink "for historical reasons", A.9 [C]).
pub fn le_u16(data: &[u8]) -> Option<u16> {
    match data {
        [lo] => Some(u16::from(*lo)),
        [lo, hi, ..] => Some(u16::from_le_bytes([*lo, *hi])),
        [] => None,
    }
}

/// Reads a little-endian u32 register value (the first four bytes).
pub fn le_u32(data: &[u8]) -> Option<u32> {
    data.get(..4)
        .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
}

/// Generic registers, all modules (A.8 [C2]).
pub mod generic {
    /// Module type (u8).
    pub const MODULE_TYPE: u8 = 0x61;
    /// Serial number (string); preferred over 0x64 (A.8).
    pub const SERIAL_NUMBER: u8 = 0x65;
    /// Status bits (u16).
    pub const STATUS: u8 = 0x66;
    /// Error code (u8, 0 = none).
    pub const ERROR_CODE: u8 = 0x67;
}

/// SuperK EXTREME / FIANIUM main module, type 0x60 at address 0x0F (A.9).
pub mod superk {
    /// Default address (A.6 [C2]).
    pub const ADDRESS: u8 = 0x0F;
    /// Module type codes accepted as "main laser module": 0x60 (register file [C]) and 0x88
    /// (one FIANIUM report [C, single source]) (A.8 [I]).
    pub const MODULE_TYPES: [u8; 2] = [0x60, 0x88];
    /// Emission (u8): 0 = off, 3 = on (A.9 [C2]).
    pub const EMISSION: u8 = 0x30;
    /// Value of [`EMISSION`] for on.
    pub const EMISSION_ON: u8 = 3;
    /// Interlock (u16): write >0 resets, write 0 switches the relays off (A.9 [C]).
    pub const INTERLOCK: u8 = 0x32;
    /// Watchdog interval (u8 seconds, 0 = disabled) (A.9 [C], F.1).
    pub const WATCHDOG: u8 = 0x36;
    /// Power setpoint (u16, 0.1 %) (A.9 [C2]).
    pub const POWER: u8 = 0x37;

    /// Status bit 0: emission on (A.9 [C2]).
    pub const STATUS_EMISSION: u16 = 0x0001;
    /// Status bit 1: interlock off / relays off, needs reset.
    pub const STATUS_INTERLOCK_OFF: u16 = 0x0002;
    /// Status bit 2: interlock power failure.
    pub const STATUS_INTERLOCK_POWER: u16 = 0x0004;
    /// Status bit 3: interlock loop open.
    pub const STATUS_INTERLOCK_LOOP: u16 = 0x0008;
    /// Status bit 15: error code present.
    pub const STATUS_ERROR: u16 = 0x8000;
}

/// SuperK SELECT RF driver (A901), type 0x66 at 0x10 + rotary switch (A.10 [C2]).
pub mod rf {
    /// Default address (A.6 [C] S-NKM uses 0x10).
    pub const ADDRESS: u8 = 0x10;
    /// RF power (u8): 0 = off, 1 = on.
    pub const RF_POWER: u8 = 0x30;
    /// Minimum wavelength of the connected crystal (u32 pm).
    pub const MIN_WAVELENGTH: u8 = 0x34;
    /// Maximum wavelength of the connected crystal (u32 pm).
    pub const MAX_WAVELENGTH: u8 = 0x35;
    /// Wavelength of channel 0 (u32 pm); channel n is `WAVELENGTH_0 + n`, n < 8.
    pub const WAVELENGTH_0: u8 = 0x90;
    /// Amplitude of channel 0 (u16, 0.1 %, 0 = channel off); channel n is `AMPLITUDE_0 + n`.
    pub const AMPLITUDE_0: u8 = 0xB0;
    /// Channels (0-7).
    pub const CHANNELS: usize = 8;
}

/// The interlock register read-back (A.9 [C], manual quoted by S-DIO).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InterlockState {
    /// LSB 0: circuit open; the MSB says where (1 key switch, 2 door, 3 external module, 4
    /// application, 5 internal module, 6 power failure, 7 disabled by light source, 255
    /// circuit failure).
    Open {
        /// The reason code.
        reason: u8,
    },
    /// LSB 1: waiting for an interlock reset.
    WaitingForReset,
    /// LSB 2: interlock OK.
    Ok,
    /// Any other LSB.
    Unknown(u16),
}

impl InterlockState {
    /// Decodes the two-byte read-back `[LSB, MSB]`.
    pub fn from_register(value: u16) -> Self {
        let [lsb, msb] = value.to_le_bytes();
        match lsb {
            0 => InterlockState::Open { reason: msb },
            1 => InterlockState::WaitingForReset,
            2 => InterlockState::Ok,
            _ => InterlockState::Unknown(value),
        }
    }

    /// The register value that reads back as this state.
    pub fn to_register(self) -> u16 {
        match self {
            InterlockState::Open { reason } => u16::from_le_bytes([0, reason]),
            InterlockState::WaitingForReset => 1,
            InterlockState::Ok => 2,
            InterlockState::Unknown(v) => v,
        }
    }

    /// Text for logs and errors.
    pub fn describe(self) -> String {
        match self {
            InterlockState::Open { reason } => {
                let why = match reason {
                    1 => "front-panel interlock / key switch off",
                    2 => "door switch open",
                    3 => "external module interlock",
                    4 => "application interlock",
                    5 => "internal module interlock",
                    6 => "interlock power failure",
                    7 => "interlock disabled by light source",
                    255 => "interlock circuit failure",
                    _ => "unknown reason",
                };
                format!("open: {why} (code {reason})")
            }
            InterlockState::WaitingForReset => "waiting for interlock reset".into(),
            InterlockState::Ok => "OK".into(),
            InterlockState::Unknown(v) => format!("unknown read-back 0x{v:04X}"),
        }
    }
}
