//! Thorlabs APT / Kinesis binary protocol: the 6-byte header, long messages, and the motion
//! messages a stage needs (`docs/protocols.md` section B).

use super::{Command, DecodeError, Framer, Scan};
use crate::error::{Error, Result};

/// Host endpoint (B.3 [C2]).
pub const HOST: u8 = 0x01;
/// Generic USB unit: standalone T-/K-cubes and LTS (B.3 [C2]).
pub const USB_UNIT: u8 = 0x50;
/// Bit 7 of the destination byte: a payload follows (B.2 [C2]).
pub const LONG_FLAG: u8 = 0x80;

/// Message IDs used here (B.4 [C2]).
pub mod id {
    /// Request hardware information (short).
    pub const HW_REQ_INFO: u16 = 0x0005;
    /// Hardware information (long, 84 bytes).
    pub const HW_GET_INFO: u16 = 0x0006;
    /// Start periodic status updates.
    pub const HW_START_UPDATEMSGS: u16 = 0x0011;
    /// Stop periodic status updates.
    pub const HW_STOP_UPDATEMSGS: u16 = 0x0012;
    /// Error report (short).
    pub const HW_RESPONSE: u16 = 0x0080;
    /// Error report with notes (long).
    pub const HW_RICHRESPONSE: u16 = 0x0081;
    /// Home (short, p1 = channel).
    pub const MOT_MOVE_HOME: u16 = 0x0443;
    /// Homed (short, unsolicited on completion).
    pub const MOT_MOVE_HOMED: u16 = 0x0444;
    /// Move relative (long(6): chan u16, distance i32).
    pub const MOT_MOVE_RELATIVE: u16 = 0x0448;
    /// Move absolute (long(6): chan u16, position i32).
    pub const MOT_MOVE_ABSOLUTE: u16 = 0x0453;
    /// Move completed (short or long(14) with a DC status payload).
    pub const MOT_MOVE_COMPLETED: u16 = 0x0464;
    /// Stop (short, p2 = 1 immediate / 2 profiled).
    pub const MOT_MOVE_STOP: u16 = 0x0465;
    /// Stopped (short or long(14)).
    pub const MOT_MOVE_STOPPED: u16 = 0x0466;
    /// Request DC status (short).
    pub const MOT_REQ_DCSTATUSUPDATE: u16 = 0x0490;
    /// DC status (long(14)).
    pub const MOT_GET_DCSTATUSUPDATE: u16 = 0x0491;
    /// Status keepalive acknowledgement (short).
    pub const MOT_ACK_DCSTATUSUPDATE: u16 = 0x0492;
    /// Disconnect notice (short).
    pub const HW_DISCONNECT: u16 = 0x0002;
    /// Ask whether a rack bay is occupied (short, p1 = bay index from 0).
    pub const RACK_REQ_BAYUSED: u16 = 0x0060;
    /// Bay occupancy (short, p1 = bay index, p2 = 0x01 occupied / 0x02 empty).
    pub const RACK_GET_BAYUSED: u16 = 0x0061;
    /// Enable or disable a channel (short, p1 = channel, p2 = 0x01 enable / 0x02 disable).
    pub const MOD_SET_CHANENABLESTATE: u16 = 0x0210;
    /// Request a channel's enable state (short, p1 = channel).
    pub const MOD_REQ_CHANENABLESTATE: u16 = 0x0211;
    /// Channel enable state (short, p1 = channel, p2 = 0x01 enabled / 0x02 disabled).
    pub const MOD_GET_CHANENABLESTATE: u16 = 0x0212;
    /// Identify: flash the front-panel LED (short, p1 = channel).
    pub const MOD_IDENTIFY: u16 = 0x0223;
    /// Set the encoder counter (long(6): chan u16, count i32).
    pub const MOT_SET_ENCCOUNTER: u16 = 0x0409;
    /// Request the encoder counter (short).
    pub const MOT_REQ_ENCCOUNTER: u16 = 0x040A;
    /// Encoder counter (long(6): chan u16, count i32).
    pub const MOT_GET_ENCCOUNTER: u16 = 0x040B;
    /// Set the position counter (long(6): chan u16, position i32).
    pub const MOT_SET_POSCOUNTER: u16 = 0x0410;
    /// Request the position counter (short).
    pub const MOT_REQ_POSCOUNTER: u16 = 0x0411;
    /// Position counter (long(6): chan u16, position i32).
    pub const MOT_GET_POSCOUNTER: u16 = 0x0412;
    /// Set velocity parameters (long(14): chan u16, min velocity i32, acceleration i32, max
    /// velocity i32).
    pub const MOT_SET_VELPARAMS: u16 = 0x0413;
    /// Request velocity parameters (short).
    pub const MOT_REQ_VELPARAMS: u16 = 0x0414;
    /// Velocity parameters (long(14), as the SET).
    pub const MOT_GET_VELPARAMS: u16 = 0x0415;
    /// Set jog parameters (long(22): chan u16, mode u16, step i32, min velocity i32,
    /// acceleration i32, max velocity i32, stop mode u16).
    pub const MOT_SET_JOGPARAMS: u16 = 0x0416;
    /// Request jog parameters (short).
    pub const MOT_REQ_JOGPARAMS: u16 = 0x0417;
    /// Jog parameters (long(22), as the SET).
    pub const MOT_GET_JOGPARAMS: u16 = 0x0418;
    /// Request status bits (short).
    pub const MOT_REQ_STATUSBITS: u16 = 0x0429;
    /// Status bits (long(6): chan u16, status u32).
    pub const MOT_GET_STATUSBITS: u16 = 0x042A;
    /// Set general move parameters (long(6): chan u16, backlash i32).
    pub const MOT_SET_GENMOVEPARAMS: u16 = 0x043A;
    /// Request general move parameters (short).
    pub const MOT_REQ_GENMOVEPARAMS: u16 = 0x043B;
    /// General move parameters (long(6), as the SET).
    pub const MOT_GET_GENMOVEPARAMS: u16 = 0x043C;
    /// Set home parameters (long(14): chan u16, direction u16, limit switch u16, velocity i32,
    /// offset i32).
    pub const MOT_SET_HOMEPARAMS: u16 = 0x0440;
    /// Request home parameters (short).
    pub const MOT_REQ_HOMEPARAMS: u16 = 0x0441;
    /// Home parameters (long(14), as the SET).
    pub const MOT_GET_HOMEPARAMS: u16 = 0x0442;
    /// Set the distance of a short-form relative move (long(6): chan u16, distance i32).
    pub const MOT_SET_MOVERELPARAMS: u16 = 0x0445;
    /// Request the relative-move distance (short).
    pub const MOT_REQ_MOVERELPARAMS: u16 = 0x0446;
    /// Relative-move distance (long(6)).
    pub const MOT_GET_MOVERELPARAMS: u16 = 0x0447;
    /// Set the target of a short-form absolute move (long(6): chan u16, position i32).
    pub const MOT_SET_MOVEABSPARAMS: u16 = 0x0450;
    /// Request the absolute-move target (short).
    pub const MOT_REQ_MOVEABSPARAMS: u16 = 0x0451;
    /// Absolute-move target (long(6)).
    pub const MOT_GET_MOVEABSPARAMS: u16 = 0x0452;
    /// Move at the set velocity until stopped (short, p2 = direction).
    pub const MOT_MOVE_VELOCITY: u16 = 0x0457;
    /// Jog (short, p2 = direction 1 / 2).
    pub const MOT_MOVE_JOG: u16 = 0x046A;
    /// Request a status update (short).
    pub const MOT_REQ_STATUSUPDATE: u16 = 0x0480;
    /// Status update (long(14): chan u16, position i32, encoder count i32, status u32).
    pub const MOT_GET_STATUSUPDATE: u16 = 0x0481;
}

/// Status bits (B.6 [C]): any hardware limit switch (the direction naming disagrees between
/// sources, so only "any limit" is used, B.6 [I]).
pub const STATUS_HW_LIMIT: u32 = 0x1 | 0x2;
/// Moving forward or reverse.
pub const STATUS_MOVING: u32 = 0x10 | 0x20;
/// Homing.
pub const STATUS_HOMING: u32 = 0x200;
/// Homed.
pub const STATUS_HOMED: u32 = 0x400;
/// Motion error.
pub const STATUS_MOTION_ERROR: u32 = 0x4000;

/// A message body: two parameter bytes, or a payload.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Body {
    /// Short message: header bytes 2 and 3.
    Short(u8, u8),
    /// Long message: the payload after the header.
    Long(Vec<u8>),
}

/// One APT message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Message {
    /// Message ID.
    pub id: u16,
    /// Destination (without the long-message flag).
    pub dest: u8,
    /// Source.
    pub src: u8,
    /// Parameters or payload.
    pub body: Body,
}

impl Message {
    /// A short message to a standalone unit.
    pub fn short(id: u16, p1: u8, p2: u8) -> Self {
        Message {
            id,
            dest: USB_UNIT,
            src: HOST,
            body: Body::Short(p1, p2),
        }
    }

    /// A long message to a standalone unit.
    pub fn long(id: u16, payload: Vec<u8>) -> Self {
        Message {
            id,
            dest: USB_UNIT,
            src: HOST,
            body: Body::Long(payload),
        }
    }

    /// Appends the header (and payload) to `out` (B.2 [C2]); returns the bytes appended.
    pub fn encode(&self, out: &mut Vec<u8>) -> Result<usize> {
        let start = out.len();
        out.extend_from_slice(&self.id.to_le_bytes());
        match &self.body {
            Body::Short(p1, p2) => {
                out.extend_from_slice(&[*p1, *p2, self.dest & !LONG_FLAG, self.src]);
            }
            Body::Long(p) => {
                let n = u16::try_from(p.len()).map_err(|_| {
                    Error::out_of_range("APT payload length (bytes)", p.len() as f64, 0.0, 65535.0)
                })?;
                out.extend_from_slice(&n.to_le_bytes());
                out.extend_from_slice(&[self.dest | LONG_FLAG, self.src]);
                out.extend_from_slice(p);
            }
        }
        Ok(out.len() - start)
    }

    /// The encoded bytes.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut v = Vec::new();
        // Only payloads over 64 KiB fail, and none of the constructors here build one.
        self.encode(&mut v).map(|_| v).unwrap_or_default()
    }

    /// Decodes one complete message (as cut by [`AptFramer`]).
    pub fn decode(frame: &[u8]) -> Result<Message> {
        if frame.len() < 6 {
            return Err(Error::protocol(
                "APT message shorter than its 6-byte header",
                frame,
            ));
        }
        let id = u16::from_le_bytes([frame[0], frame[1]]);
        let dest = frame[4];
        let src = frame[5];
        if dest & LONG_FLAG != 0 {
            let n = usize::from(u16::from_le_bytes([frame[2], frame[3]]));
            if frame.len() != 6 + n {
                return Err(Error::protocol("APT long message length mismatch", frame));
            }
            Ok(Message {
                id,
                dest: dest & !LONG_FLAG,
                src,
                body: Body::Long(frame[6..].to_vec()),
            })
        } else {
            if frame.len() != 6 {
                return Err(Error::protocol(
                    "APT short message with trailing bytes",
                    frame,
                ));
            }
            Ok(Message {
                id,
                dest,
                src,
                body: Body::Short(frame[2], frame[3]),
            })
        }
    }
}

/// Longest payload accepted from a device: HW_GET_INFO's 84 bytes with margin. APT has no sync
/// byte, so a length beyond this means the stream is out of step.
pub const MAX_PAYLOAD: usize = 255;

/// APT framing: read 6 bytes; if byte 4 has bit 7 set, N more (B.2 [C] S-PLK).
#[derive(Debug, Clone, Copy)]
pub struct AptFramer;

impl Framer for AptFramer {
    fn scan(buf: &[u8]) -> Scan {
        if buf.len() < 6 {
            return Scan::Incomplete { discard: 0 };
        }
        let n = if buf[4] & LONG_FLAG != 0 {
            usize::from(u16::from_le_bytes([buf[2], buf[3]]))
        } else {
            0
        };
        if n > MAX_PAYLOAD {
            // Out of step: drop one byte and try to resynchronise.
            return Scan::Incomplete { discard: 1 };
        }
        if buf.len() < 6 + n {
            return Scan::Incomplete { discard: 0 };
        }
        Scan::Frame {
            start: 0,
            end: 6 + n,
        }
    }
}

/// DC status (MOT_GET_DCSTATUSUPDATE payload, 14 bytes; also the long MOVE_COMPLETED/STOPPED
/// payload) (B.4 [C2]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DcStatus {
    /// Channel.
    pub channel: u16,
    /// Position in encoder counts.
    pub position: i32,
    /// Velocity, signed (S-YAQ: "documentation is wrong", B.4 [C]).
    pub velocity: i16,
    /// Status bits (B.6).
    pub status: u32,
}

impl DcStatus {
    /// Encodes the 14-byte payload.
    pub fn to_payload(&self) -> Vec<u8> {
        let mut p = Vec::with_capacity(14);
        p.extend_from_slice(&self.channel.to_le_bytes());
        p.extend_from_slice(&self.position.to_le_bytes());
        p.extend_from_slice(&self.velocity.to_le_bytes());
        p.extend_from_slice(&0u16.to_le_bytes());
        p.extend_from_slice(&self.status.to_le_bytes());
        p
    }

    /// Decodes the 14-byte payload.
    pub fn from_payload(p: &[u8]) -> Result<Self> {
        if p.len() != 14 {
            return Err(Error::protocol("APT DC status payload is not 14 bytes", p));
        }
        Ok(DcStatus {
            channel: u16::from_le_bytes([p[0], p[1]]),
            position: i32::from_le_bytes([p[2], p[3], p[4], p[5]]),
            velocity: i16::from_le_bytes([p[6], p[7]]),
            status: u32::from_le_bytes([p[10], p[11], p[12], p[13]]),
        })
    }
}

/// A controller's firmware version, major.interim.minor (B.5: stored minor first).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FirmwareVersion {
    /// Major version.
    pub major: u8,
    /// Interim version.
    pub interim: u8,
    /// Minor version.
    pub minor: u8,
}

impl std::fmt::Display for FirmwareVersion {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}.{}.{}", self.major, self.interim, self.minor)
    }
}

/// HW_GET_INFO payload, 84 bytes (B.5 [C2]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct HwInfo {
    /// Serial number.
    pub serial: u32,
    /// Model number (ASCII, NUL padding removed).
    pub model: String,
    /// Hardware type.
    pub hw_type: u16,
    /// Firmware version.
    pub firmware: FirmwareVersion,
    /// Notes (ASCII, NUL padding removed).
    pub notes: String,
    /// Hardware version.
    pub hw_version: u16,
    /// Modification state.
    pub mod_state: u16,
    /// Number of channels.
    pub channels: u16,
}

fn ascii(b: &[u8]) -> String {
    let end = b.iter().position(|&c| c == 0).unwrap_or(b.len());
    String::from_utf8_lossy(&b[..end]).into_owned()
}

fn padded(s: &str, n: usize) -> Vec<u8> {
    let mut v: Vec<u8> = s.bytes().take(n).collect();
    v.resize(n, 0);
    v
}

impl HwInfo {
    /// Decodes the 84-byte payload.
    pub fn from_payload(p: &[u8]) -> Result<Self> {
        if p.len() != 84 {
            return Err(Error::protocol(
                "APT HW_GET_INFO payload is not 84 bytes",
                p,
            ));
        }
        let u16_at = |i: usize| u16::from_le_bytes([p[i], p[i + 1]]);
        Ok(HwInfo {
            serial: u32::from_le_bytes([p[0], p[1], p[2], p[3]]),
            model: ascii(&p[4..12]),
            hw_type: u16_at(12),
            // Stored reversed: minor, interim, major, unused (B.5 [C2]).
            firmware: FirmwareVersion {
                major: p[16],
                interim: p[15],
                minor: p[14],
            },
            notes: ascii(&p[18..66]),
            hw_version: u16_at(78),
            mod_state: u16_at(80),
            channels: u16_at(82),
        })
    }

    /// Encodes the 84-byte payload (for fakes and round trips).
    pub fn to_payload(&self) -> Vec<u8> {
        let mut p = Vec::with_capacity(84);
        p.extend_from_slice(&self.serial.to_le_bytes());
        p.extend_from_slice(&padded(&self.model, 8));
        p.extend_from_slice(&self.hw_type.to_le_bytes());
        let f = self.firmware;
        p.extend_from_slice(&[f.minor, f.interim, f.major, 0]);
        p.extend_from_slice(&padded(&self.notes, 48));
        p.extend_from_slice(&[0; 12]);
        p.extend_from_slice(&self.hw_version.to_le_bytes());
        p.extend_from_slice(&self.mod_state.to_le_bytes());
        p.extend_from_slice(&self.channels.to_le_bytes());
        p
    }
}

/// HW_REQ_INFO (B.4): the reply is HW_GET_INFO.
pub fn req_info() -> Message {
    Message::short(id::HW_REQ_INFO, 0, 0)
}

/// MOT_MOVE_HOME on `channel` (B.4); completion is an unsolicited MOT_MOVE_HOMED.
pub fn home(channel: u8) -> Message {
    Message::short(id::MOT_MOVE_HOME, channel, 0)
}

fn chan_i32(channel: u16, v: i32) -> Vec<u8> {
    let mut p = Vec::with_capacity(6);
    p.extend_from_slice(&channel.to_le_bytes());
    p.extend_from_slice(&v.to_le_bytes());
    p
}

/// MOT_MOVE_ABSOLUTE, long form (B.4); completion is MOT_MOVE_COMPLETED.
pub fn move_absolute(channel: u16, counts: i32) -> Message {
    Message::long(id::MOT_MOVE_ABSOLUTE, chan_i32(channel, counts))
}

/// MOT_MOVE_RELATIVE, long form (B.4).
pub fn move_relative(channel: u16, counts: i32) -> Message {
    Message::long(id::MOT_MOVE_RELATIVE, chan_i32(channel, counts))
}

/// MOT_MOVE_STOP: `immediate` sends p2 = 1, else 2 (profiled) (B.4 [C] S-PLK, F.5).
pub fn stop(channel: u8, immediate: bool) -> Message {
    Message::short(id::MOT_MOVE_STOP, channel, if immediate { 1 } else { 2 })
}

/// MOT_REQ_DCSTATUSUPDATE (B.4); the reply is MOT_GET_DCSTATUSUPDATE.
pub fn req_status(channel: u8) -> Message {
    Message::short(id::MOT_REQ_DCSTATUSUPDATE, channel, 0)
}

/// The APT controller family an axis's scale belongs to (B.8).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Controller {
    /// KDC101 / TDC001 DC servo.
    Kdc101,
    /// TST101 / KST101 / BSC20x stepper.
    Kst101,
}

impl Controller {
    /// The family's name for messages.
    pub fn name(self) -> &'static str {
        match self {
            Controller::Kdc101 => "KDC101 (DC servo)",
            Controller::Kst101 => "KST101 (stepper)",
        }
    }

    /// Plausible encoder counts (microsteps) per mm, `[min, max]`.
    ///
    /// KDC101: Z6 actuators 24 600, Z8 34 304 or 34 554.96 (B.8 [C] S-PLK, S-THM); the range
    /// is ~30x either way, so it refuses 0, negative and non-finite scales and the unit slips
    /// (counts per um: 34.6; per m: 3.5e7) without refusing an actuator B.8 does not list.
    /// KST101: the old stepper family 25 600, the new 409 600, ZST actuators 2 008 645.63, ZFS
    /// 2 184 533.33 (B.8 [C] S-PLK); same margin.
    pub fn counts_per_mm_range(self) -> [f64; 2] {
        match self {
            Controller::Kdc101 => [1e3, 1e6],
            Controller::Kst101 => [1e4, 1e7],
        }
    }
}

/// Counts-per-mm and velocity/acceleration scaling of one axis (B.8).
///
/// The counts per mm are a configuration value per axis: the sources disagree by ~0.7 % for
/// Z8 motors (34 304 vs 34 554.96) [I]. [`Scale::check`] (which `AptStage::connect` runs for
/// every axis before sending anything) refuses a scale outside the controller's plausible
/// range.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scale {
    /// The controller family the scaling is for.
    pub controller: Controller,
    /// Encoder counts (or microsteps) per mm.
    pub counts_per_mm: f64,
    /// Device velocity units per mm/s.
    pub velocity_per_mm_s: f64,
    /// Device acceleration units per mm/s^2.
    pub accel_per_mm_s2: f64,
}

impl Scale {
    /// KDC101 / TDC001 DC servo: T = 2048 / 6e6 s, velocity = counts x T x 65536, acceleration
    /// = counts x T^2 x 65536 (B.8 [C] S-PLK).
    pub fn kdc101(counts_per_mm: f64) -> Self {
        let t = 2048.0 / 6e6;
        Scale {
            controller: Controller::Kdc101,
            counts_per_mm,
            velocity_per_mm_s: counts_per_mm * t * 65536.0,
            accel_per_mm_s2: counts_per_mm * t * t * 65536.0,
        }
    }

    /// TST101 / KST101 / BSC20x stepper family: velocity = counts x 53.68, acceleration =
    /// counts x 53.68 x 204.94e-6 (B.8 [C] S-PLK).
    pub fn kst101(counts_per_mm: f64) -> Self {
        Scale {
            controller: Controller::Kst101,
            counts_per_mm,
            velocity_per_mm_s: counts_per_mm * 53.68,
            accel_per_mm_s2: counts_per_mm * 53.68 * 204.94e-6,
        }
    }

    /// `Ok` if the counts per mm are finite and within the controller's plausible range
    /// ([`Controller::counts_per_mm_range`]), else `OutOfRange` naming the controller.
    pub fn check(&self) -> Result<()> {
        let [min, max] = self.controller.counts_per_mm_range();
        let c = self.counts_per_mm;
        if c.is_finite() && c >= min && c <= max {
            Ok(())
        } else {
            Err(Error::out_of_range(
                format!("APT {} scale (counts/mm)", self.controller.name()),
                c,
                min,
                max,
            ))
        }
    }

    /// Millimetres to counts, rounded to the nearest count; `None` beyond i32.
    pub fn to_counts(&self, mm: f64) -> Option<i32> {
        let c = (mm * self.counts_per_mm).round();
        (c.is_finite() && c >= f64::from(i32::MIN) && c <= f64::from(i32::MAX)).then_some(c as i32)
    }

    /// Counts to millimetres.
    pub fn to_mm(&self, counts: i32) -> f64 {
        f64::from(counts) / self.counts_per_mm
    }
}

/// A request answered by one message with a known ID (REQ n -> GET n+1, B.4 [C] S-PLK).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Request {
    /// The request.
    pub message: Message,
    /// The reply's ID.
    pub reply_id: u16,
}

impl Command for Request {
    type Framer = AptFramer;
    type Response = Message;

    fn encode(&self, buf: &mut Vec<u8>) -> Result<usize> {
        self.message.encode(buf)
    }

    fn decode(&self, frame: &[u8]) -> Result<Message, DecodeError> {
        let m = Message::decode(frame).map_err(DecodeError::Corrupt)?;
        if m.id == id::HW_RESPONSE || m.id == id::HW_RICHRESPONSE {
            return Err(DecodeError::Fatal(Error::Rejected {
                reason: format!("APT controller error report (message 0x{:04X})", m.id),
            }));
        }
        if m.id != self.reply_id || m.dest != self.message.src {
            return Err(DecodeError::Unrelated);
        }
        Ok(m)
    }
}
