//! LMM5-class AOTF laser combiner over USB HID (`docs/protocols.md` section D, command
//! set [C] Micro-Manager `SpectralLMM5Interface.cpp`).
//!
//! Over HID the command bytes are sent raw, after the report-ID byte 0x00 (D [C] HIDManager
//! `Write()`); the reply's first byte echoes the command, and its exact length matters
//! ("reading excess bytes can result in garbage", D [C]). Integers are big-endian.

use crate::error::{Error, Result};

/// Known VID:PID pairs (D [C] Micro-Manager HIDManager): Spectral Applied Research LMM5 and
/// the Andor-branded LMM5.
pub const IDS: [(u16, u16); 2] = [(0x1BDB, 0x0300), (0x1428, 0x0300)];

/// A command and the reply it expects.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Lmm5Command {
    /// 0x01: open (`true`) or close the shutter -> `[0x01]`.
    SetShutter(bool),
    /// 0x02: read the shutter -> `[0x02, state]`.
    GetShutter,
    /// 0x04: set a line's transmission in 0.1 % (i16 BE = 10 x percent) -> `[0x04]`.
    SetTransmission {
        /// Laser line index.
        line: u8,
        /// Transmission in 0.1 % (0-1000).
        permille: i16,
    },
    /// 0x05: read a line's transmission -> `[0x05, i16 BE]`.
    GetTransmission {
        /// Laser line index.
        line: u8,
    },
    /// 0x14: firmware version -> `[0x14, major, minor]`.
    FirmwareVersion,
}

/// A decoded reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Lmm5Reply {
    /// A set command was acknowledged.
    Done,
    /// Shutter state.
    Shutter(bool),
    /// Transmission in 0.1 %.
    Transmission(i16),
    /// Firmware (major, minor).
    Firmware(u8, u8),
}

impl Lmm5Command {
    /// The command's opcode.
    pub fn opcode(&self) -> u8 {
        match self {
            Lmm5Command::SetShutter(_) => 0x01,
            Lmm5Command::GetShutter => 0x02,
            Lmm5Command::SetTransmission { .. } => 0x04,
            Lmm5Command::GetTransmission { .. } => 0x05,
            Lmm5Command::FirmwareVersion => 0x14,
        }
    }

    /// The command bytes (without the HID report ID).
    pub fn to_bytes(&self) -> Vec<u8> {
        match *self {
            Lmm5Command::SetShutter(open) => vec![0x01, u8::from(open)],
            Lmm5Command::GetShutter => vec![0x02],
            Lmm5Command::SetTransmission { line, permille } => {
                let v = permille.to_be_bytes();
                vec![0x04, line, v[0], v[1]]
            }
            Lmm5Command::GetTransmission { line } => vec![0x05, line],
            Lmm5Command::FirmwareVersion => vec![0x14],
        }
    }

    /// The HID output report: report ID 0x00, then the command bytes (D [C]).
    pub fn to_report(&self) -> Vec<u8> {
        let mut r = vec![0x00];
        r.extend(self.to_bytes());
        r
    }

    /// Reply length in bytes.
    pub fn reply_len(&self) -> usize {
        match self {
            Lmm5Command::SetShutter(_) | Lmm5Command::SetTransmission { .. } => 1,
            Lmm5Command::GetShutter => 2,
            Lmm5Command::GetTransmission { .. } | Lmm5Command::FirmwareVersion => 3,
        }
    }

    /// Parses a command (for fakes): the inverse of [`Lmm5Command::to_bytes`].
    pub fn parse(b: &[u8]) -> Result<Self> {
        Ok(match *b {
            [0x01, s] if s <= 1 => Lmm5Command::SetShutter(s == 1),
            [0x02] => Lmm5Command::GetShutter,
            [0x04, line, hi, lo] => Lmm5Command::SetTransmission {
                line,
                permille: i16::from_be_bytes([hi, lo]),
            },
            [0x05, line] => Lmm5Command::GetTransmission { line },
            [0x14] => Lmm5Command::FirmwareVersion,
            _ => return Err(Error::protocol("LMM5 unknown command", b)),
        })
    }

    /// Decodes a reply: the first [`Lmm5Command::reply_len`] bytes of `b` (an input report
    /// may be padded); the first byte must echo the opcode.
    pub fn decode(&self, b: &[u8]) -> Result<Lmm5Reply> {
        let n = self.reply_len();
        if b.len() < n || b[0] != self.opcode() {
            return Err(Error::protocol(
                format!(
                    "LMM5 reply to command 0x{:02X} must be {n} bytes echoing it",
                    self.opcode()
                ),
                b,
            ));
        }
        let b = &b[..n];
        Ok(match self {
            Lmm5Command::SetShutter(_) | Lmm5Command::SetTransmission { .. } => Lmm5Reply::Done,
            Lmm5Command::GetShutter => Lmm5Reply::Shutter(b[1] != 0),
            Lmm5Command::GetTransmission { .. } => {
                Lmm5Reply::Transmission(i16::from_be_bytes([b[1], b[2]]))
            }
            Lmm5Command::FirmwareVersion => Lmm5Reply::Firmware(b[1], b[2]),
        })
    }
}

/// The reply bytes a device sends (for fakes and round trips).
pub fn reply_bytes(cmd: &Lmm5Command, reply: &Lmm5Reply) -> Vec<u8> {
    let mut v = vec![cmd.opcode()];
    match *reply {
        Lmm5Reply::Done => {}
        Lmm5Reply::Shutter(s) => v.push(u8::from(s)),
        Lmm5Reply::Transmission(t) => v.extend_from_slice(&t.to_be_bytes()),
        Lmm5Reply::Firmware(a, b) => v.extend_from_slice(&[a, b]),
    }
    v
}
