//! Zaber ASCII protocol: commands, replies and warning flags (`docs/protocols.md`
//! section C).

use super::{Command, DecodeError, Framer, Scan};
use crate::error::{Error, Result};

/// A command `/device axis text\n` (C [C] zproto: `"/1 2 move abs 12345\n"`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ZCommand {
    /// Device address (0 = all devices).
    pub device: u8,
    /// Axis (0 = whole device).
    pub axis: u8,
    /// The command and its arguments, e.g. `move abs 12345`; may be empty (a status poll).
    pub text: String,
}

/// LRC checksum: two's complement of the 8-bit sum of the bytes between the leading `/`/`@`
/// and `:` (C [C] zproto `checksum.rs`).
pub fn lrc(body: &[u8]) -> u8 {
    let sum = body.iter().fold(0u8, |s, &b| s.wrapping_add(b));
    (!sum).wrapping_add(1)
}

impl ZCommand {
    /// A command.
    pub fn new(device: u8, axis: u8, text: impl Into<String>) -> Self {
        ZCommand {
            device,
            axis,
            text: text.into(),
        }
    }

    /// The bytes on the wire, terminated by `\n` (the device accepts `\r`, `\n` or both, C [C]).
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut s = format!("/{} {}", self.device, self.axis);
        if !self.text.is_empty() {
            s.push(' ');
            s.push_str(&self.text);
        }
        s.push('\n');
        s.into_bytes()
    }

    /// Parses a command line (for fakes): `/d a text`, terminator and optional `:CC` allowed.
    pub fn parse(line: &[u8]) -> Result<Self> {
        let s = std::str::from_utf8(line)
            .map_err(|_| Error::protocol("Zaber command is not ASCII", line))?;
        let s = s.trim_end_matches(['\r', '\n']);
        let s = s
            .strip_prefix('/')
            .ok_or_else(|| Error::protocol("Zaber command does not start with '/'", line))?;
        let s = match s.rsplit_once(':') {
            Some((body, cc)) if cc.len() == 2 => {
                let cc = u8::from_str_radix(cc, 16)
                    .map_err(|_| Error::protocol("Zaber checksum is not hex", line))?;
                if lrc(body.as_bytes()) != cc {
                    return Err(Error::protocol("Zaber checksum mismatch", line));
                }
                body
            }
            _ => s,
        };
        let mut it = s.split_whitespace();
        let num = |t: Option<&str>| t.and_then(|t| t.parse::<u8>().ok());
        let device = num(it.next()).unwrap_or(0);
        let axis = num(it.next()).unwrap_or(0);
        Ok(ZCommand {
            device,
            axis,
            text: it.collect::<Vec<_>>().join(" "),
        })
    }
}

/// Reply flag: `OK` or `RJ` (rejected) (C [C]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReplyFlag {
    /// Accepted.
    Ok,
    /// Rejected; the data field says why.
    Rejected,
}

/// Axis/device status: `BUSY` or `IDLE` (C [C]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AxisStatus {
    /// Moving or otherwise busy.
    Busy,
    /// Idle.
    Idle,
}

/// A two-letter warning flag; `--` (none) is `None` in [`Reply::warning`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Warning(pub [u8; 2]);

impl Warning {
    /// First letter `F`: fault (C [C] zproto).
    pub fn is_fault(self) -> bool {
        self.0[0] == b'F'
    }
    /// First letter `W`: warning.
    pub fn is_warning(self) -> bool {
        self.0[0] == b'W'
    }
    /// First letter `N`: notice.
    pub fn is_notice(self) -> bool {
        self.0[0] == b'N'
    }
    /// The flag as text.
    pub fn as_str(&self) -> &str {
        std::str::from_utf8(&self.0).unwrap_or("??")
    }
}

/// A reply `@01 0 OK IDLE -- 0` (C [C] Zaber article).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Reply {
    /// Device address.
    pub device: u8,
    /// Axis.
    pub axis: u8,
    /// OK or rejected.
    pub flag: ReplyFlag,
    /// Busy or idle.
    pub status: AxisStatus,
    /// Highest-priority warning, `None` for `--`.
    pub warning: Option<Warning>,
    /// The data field (`0` if none; a reason word such as `BADDATA` when rejected).
    pub data: String,
}

impl Reply {
    /// The bytes on the wire, terminated by `\r\n` (replies always end so, C [C]).
    pub fn to_bytes(&self) -> Vec<u8> {
        format!(
            "@{:02} {} {} {} {} {}\r\n",
            self.device,
            self.axis,
            match self.flag {
                ReplyFlag::Ok => "OK",
                ReplyFlag::Rejected => "RJ",
            },
            match self.status {
                AxisStatus::Busy => "BUSY",
                AxisStatus::Idle => "IDLE",
            },
            self.warning.as_ref().map_or("--", Warning::as_str),
            self.data
        )
        .into_bytes()
    }

    /// Decodes one line (terminator optional; an optional `:CC` checksum is verified).
    pub fn decode(line: &[u8]) -> Result<Reply> {
        let bad = |why: &str| Error::protocol(format!("Zaber reply {why}"), line);
        let s = std::str::from_utf8(line).map_err(|_| bad("is not ASCII"))?;
        let s = s.trim_end_matches(['\r', '\n']);
        let s = s
            .strip_prefix('@')
            .ok_or_else(|| bad("does not start with '@'"))?;
        let s = match s.rsplit_once(':') {
            Some((body, cc)) if cc.len() == 2 && cc.bytes().all(|c| c.is_ascii_hexdigit()) => {
                let cc = u8::from_str_radix(cc, 16).map_err(|_| bad("checksum is not hex"))?;
                if lrc(body.as_bytes()) != cc {
                    return Err(bad("checksum mismatch"));
                }
                body
            }
            _ => s,
        };
        let f: Vec<&str> = s.split(' ').collect();
        if f.len() < 6 {
            return Err(bad("has fewer than 6 fields"));
        }
        let device = f[0]
            .parse()
            .map_err(|_| bad("device address is not a number"))?;
        let axis = f[1].parse().map_err(|_| bad("axis is not a number"))?;
        let flag = match f[2] {
            "OK" => ReplyFlag::Ok,
            "RJ" => ReplyFlag::Rejected,
            _ => return Err(bad("flag is neither OK nor RJ")),
        };
        let status = match f[3] {
            "BUSY" => AxisStatus::Busy,
            "IDLE" => AxisStatus::Idle,
            _ => return Err(bad("status is neither BUSY nor IDLE")),
        };
        let warning = match f[4].as_bytes() {
            b"--" => None,
            [a, b] if a.is_ascii_uppercase() && b.is_ascii_uppercase() => Some(Warning([*a, *b])),
            _ => return Err(bad("warning flag is not two capital letters")),
        };
        Ok(Reply {
            device,
            axis,
            flag,
            status,
            warning,
            data: f[5..].join(" "),
        })
    }
}

/// Zaber framing: one line, ended by `\n`.
#[derive(Debug, Clone, Copy)]
pub struct ZaberFramer;

/// Longest line accepted before the stream is declared out of step.
pub const MAX_LINE: usize = 256;

impl Framer for ZaberFramer {
    fn scan(buf: &[u8]) -> Scan {
        match buf.iter().position(|&b| b == b'\n') {
            Some(i) => Scan::Frame {
                start: 0,
                end: i + 1,
            },
            None if buf.len() > MAX_LINE => Scan::Incomplete { discard: buf.len() },
            None => Scan::Incomplete { discard: 0 },
        }
    }
}

impl Command for ZCommand {
    type Framer = ZaberFramer;
    type Response = Reply;

    fn encode(&self, buf: &mut Vec<u8>) -> Result<usize> {
        let b = self.to_bytes();
        buf.extend_from_slice(&b);
        Ok(b.len())
    }

    /// Info (`#`) and alert (`!`) lines and replies from other addresses are unrelated;
    /// `RJ AGAIN` is busy (resend); any other `RJ` is a fatal rejection carrying the reason
    /// word.
    fn decode(&self, frame: &[u8]) -> Result<Reply, DecodeError> {
        if matches!(frame.first(), Some(b'#' | b'!')) {
            return Err(DecodeError::Unrelated);
        }
        let r = Reply::decode(frame).map_err(DecodeError::Corrupt)?;
        if (self.device != 0 && r.device != self.device) || (self.axis != 0 && r.axis != self.axis)
        {
            return Err(DecodeError::Unrelated);
        }
        // `AGAIN`: "the command cannot be processed right now; send it again" (C [I]).
        if r.flag == ReplyFlag::Rejected && r.data == "AGAIN" {
            return Err(DecodeError::Retry(Error::Busy { attempts: 1 }));
        }
        if r.flag == ReplyFlag::Rejected {
            return Err(DecodeError::Fatal(Error::Rejected {
                reason: format!("Zaber rejected {:?}: {}", self.text, r.data),
            }));
        }
        Ok(r)
    }
}
