//! Thorlabs APT emulator over the simulated stage ([`super::stage::StageModel`])
//! (`reference/hardware.md` B).
//!
//! One axis is a standalone unit at 0x50 (KDC101-like); more axes are bays 0x21, 0x22, ... of
//! a rack controller, channel 1 each (B.3 [C2]: "rack systems use dest 0x20 + channel").
//! Served: HW_REQ_INFO -> HW_GET_INFO; MOT_MOVE_HOME -> MOT_MOVE_HOMED when homing ends;
//! MOT_MOVE_ABSOLUTE / MOT_MOVE_RELATIVE -> MOT_MOVE_COMPLETED (long form with the DC status)
//! when the move ends, after distance / velocity; MOT_MOVE_STOP -> MOT_MOVE_STOPPED;
//! MOT_REQ_DCSTATUSUPDATE -> MOT_GET_DCSTATUSUPDATE with position, moving / homing / homed
//! bits; update-message start/stop and status acknowledgements are accepted silently; other
//! messages are ignored, as controllers ignore what they do not know [I].

use std::time::Duration;

use allphotons_drivers::codec::apt::{self, id, AptFramer, Body, DcStatus, HwInfo, Message};
use allphotons_drivers::codec::RxBuffer;

use super::stage::{Completion, StageModel};
use super::{Fault, Faults, Output, Protocol};

/// Controller parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct AptConfig {
    /// Encoder counts per mm (B.8: 34 554.96 for a KDC101 with a Z8 motor).
    pub counts_per_mm: f64,
    /// Serial number reported in HW_GET_INFO.
    pub serial: u32,
}

impl Default for AptConfig {
    fn default() -> Self {
        AptConfig {
            counts_per_mm: 34_554.96,
            serial: 27_000_001,
        }
    }
}

/// The destination byte of `axis` in a stage of `axes` axes.
pub fn address(axes: usize, axis: usize) -> u8 {
    if axes <= 1 {
        apt::USB_UNIT
    } else {
        0x21 + axis as u8
    }
}

/// Channel enabled (B.6): set in every status this emulator reports.
const STATUS_ENABLED: u32 = 0x8000_0000;

/// The APT emulator.
#[derive(Debug)]
pub struct AptEmulator {
    cfg: AptConfig,
    stage: StageModel,
    faults: Faults,
    /// A fault to apply to each axis's next completion message.
    completion_fault: Vec<Option<Fault>>,
    rx: RxBuffer,
}

impl AptEmulator {
    /// An emulator driving `stage` (keep a clone to watch it), with `faults`.
    pub fn new(cfg: AptConfig, stage: StageModel, faults: Faults) -> Self {
        let n = stage.axes();
        AptEmulator {
            cfg,
            stage,
            faults,
            completion_fault: vec![None; n],
            rx: RxBuffer::new(),
        }
    }

    fn axis_of(&self, dest: u8) -> Option<usize> {
        let n = self.stage.axes();
        (0..n).find(|&a| address(n, a) == dest)
    }

    fn counts(&self, mm: f64) -> i32 {
        (mm * self.cfg.counts_per_mm).round() as i32
    }

    fn mm(&self, counts: i32) -> f64 {
        f64::from(counts) / self.cfg.counts_per_mm
    }

    fn status(&self, axis: usize, now: Duration) -> DcStatus {
        let pos = self.stage.position_mm(axis, now).unwrap_or(0.0);
        let mut bits = STATUS_ENABLED;
        if self.stage.homed(axis).unwrap_or(false) {
            bits |= apt::STATUS_HOMED;
        }
        match self.stage.moving(axis, now).ok().flatten() {
            Some(Completion::Homed) => bits |= apt::STATUS_HOMING | 0x20,
            Some(_) => bits |= 0x10,
            None => {}
        }
        DcStatus {
            channel: 1,
            position: self.counts(pos),
            velocity: 0,
            status: bits,
        }
    }

    fn info(&self) -> HwInfo {
        let n = self.stage.axes();
        HwInfo {
            serial: self.cfg.serial,
            model: if n <= 1 { "KDC101" } else { "BBD202" }.into(),
            hw_type: 16,
            firmware: (3, 0, 10),
            notes: "allphotons APT emulator".into(),
            hw_version: 1,
            mod_state: 0,
            channels: n as u16,
        }
    }

    fn to_host(m: &Message, msg_id: u16, body: Body) -> Message {
        Message {
            id: msg_id,
            dest: m.src,
            src: m.dest,
            body,
        }
    }

    /// Carries out one message to `axis`; returns the immediate reply, if the message has one.
    fn execute(&mut self, m: &Message, axis: usize, now: Duration) -> Option<Message> {
        let chan_i32 = |b: &Body| match b {
            Body::Long(p) if p.len() == 6 => Some(i32::from_le_bytes([p[2], p[3], p[4], p[5]])),
            _ => None,
        };
        match (m.id, &m.body) {
            (id::HW_REQ_INFO, _) => Some(Self::to_host(
                m,
                id::HW_GET_INFO,
                Body::Long(self.info().to_payload()),
            )),
            (id::MOT_MOVE_HOME, _) => {
                let _ = self.stage.home(axis, now);
                None
            }
            (id::MOT_MOVE_ABSOLUTE, b) => {
                if let Some(c) = chan_i32(b) {
                    let _ = self.stage.move_to(axis, self.mm(c), now);
                }
                None
            }
            (id::MOT_MOVE_RELATIVE, b) => {
                if let Some(c) = chan_i32(b) {
                    let _ = self.stage.move_by(axis, self.mm(c), now);
                }
                None
            }
            (id::MOT_MOVE_STOP, _) => {
                let _ = self.stage.stop(axis, now);
                None
            }
            (id::MOT_REQ_DCSTATUSUPDATE, _) => Some(Self::to_host(
                m,
                id::MOT_GET_DCSTATUSUPDATE,
                Body::Long(self.status(axis, now).to_payload()),
            )),
            _ => None,
        }
    }

    fn wire(m: &Message, fault: Option<Fault>) -> Vec<u8> {
        let mut b = m.to_bytes();
        match fault {
            Some(Fault::DropReply) => Vec::new(),
            Some(Fault::CorruptReply) => {
                // APT has no checksum: damage the message ID, so the frame answers nothing.
                b[1] ^= 0x80;
                b
            }
            _ => b,
        }
    }
}

/// Messages that start a motion and are answered by a completion message later.
fn is_motion(msg_id: u16) -> bool {
    matches!(
        msg_id,
        id::MOT_MOVE_HOME | id::MOT_MOVE_ABSOLUTE | id::MOT_MOVE_RELATIVE | id::MOT_MOVE_STOP
    )
}

impl Protocol for AptEmulator {
    fn name(&self) -> &'static str {
        "apt"
    }

    fn receive(&mut self, bytes: &[u8], now: Duration) -> Output {
        let mut out = Output::default();
        self.rx.push(bytes);
        while let Some(frame) = self.rx.pop_frame::<AptFramer>() {
            let Ok(m) = Message::decode(&frame) else {
                continue;
            };
            let Some(axis) = self.axis_of(m.dest) else {
                continue;
            };
            let fault = self.faults.take();
            if !out.apply(fault) {
                self.rx.clear();
                break;
            }
            if matches!(fault, Some(Fault::Busy | Fault::Nack)) {
                // No busy answer in APT: an error report, request not carried out (B.4).
                let r = Self::to_host(&m, id::HW_RESPONSE, Body::Short(0, 0));
                out.bytes.extend(r.to_bytes());
                continue;
            }
            let reply = self.execute(&m, axis, now);
            if is_motion(m.id) {
                self.completion_fault[axis] = fault;
            }
            if let Some(r) = reply {
                out.bytes.extend(Self::wire(&r, fault));
            }
        }
        out
    }

    fn tick(&mut self, now: Duration) -> Vec<u8> {
        let n = self.stage.axes();
        let mut out = Vec::new();
        for f in self.stage.completions(now) {
            let dest = address(n, f.axis);
            let msg = |msg_id, body| Message {
                id: msg_id,
                dest: apt::HOST,
                src: dest,
                body,
            };
            let mut st = self.status(f.axis, now);
            st.position = self.counts(f.position_mm);
            if f.at_limit {
                st.status |= apt::STATUS_HW_LIMIT;
            }
            let m = match f.kind {
                Completion::Homed => msg(id::MOT_MOVE_HOMED, Body::Short(1, 0)),
                Completion::Moved => msg(id::MOT_MOVE_COMPLETED, Body::Long(st.to_payload())),
                Completion::Stopped => msg(id::MOT_MOVE_STOPPED, Body::Long(st.to_payload())),
            };
            let fault = self.completion_fault[f.axis].take();
            out.extend(Self::wire(&m, fault));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::emu::stage::StageModelConfig;

    const S: fn(f64) -> Duration = Duration::from_secs_f64;

    fn emu(axes: usize) -> (AptEmulator, StageModel, Faults) {
        let stage = StageModel::new(StageModelConfig {
            axes,
            ..StageModelConfig::default()
        });
        let faults = Faults::none();
        (
            AptEmulator::new(AptConfig::default(), stage.clone(), faults.clone()),
            stage,
            faults,
        )
    }

    fn decode_all(mut bytes: &[u8]) -> Vec<Message> {
        let mut v = Vec::new();
        while !bytes.is_empty() {
            let n = 6 + if bytes[4] & 0x80 != 0 {
                usize::from(u16::from_le_bytes([bytes[2], bytes[3]]))
            } else {
                0
            };
            v.push(Message::decode(&bytes[..n]).unwrap());
            bytes = &bytes[n..];
        }
        v
    }

    #[test]
    fn hardware_md_b9_frames_home_and_move_a_kdc101_with_completion_after_the_move_time() {
        let (mut e, stage, _) = emu(1);
        // HW_REQ_INFO 05 00 00 00 50 01 -> HW_GET_INFO, 84 bytes, from 0x50 to 0x01.
        let out = e.receive(&[0x05, 0x00, 0x00, 0x00, 0x50, 0x01], S(0.0));
        let r = &decode_all(&out.bytes)[0];
        assert_eq!((r.id, r.dest, r.src), (id::HW_GET_INFO, 0x01, 0x50));
        let Body::Long(p) = &r.body else { panic!() };
        assert_eq!(HwInfo::from_payload(p).unwrap().model, "KDC101");
        // home channel 1: 43 04 01 00 50 01; from 5 mm at 10 mm/s = 0.5 s.
        assert!(e
            .receive(&[0x43, 0x04, 0x01, 0x00, 0x50, 0x01], S(1.0))
            .bytes
            .is_empty());
        assert!(e.tick(S(1.4)).is_empty());
        let homed = decode_all(&e.tick(S(1.5)));
        assert_eq!(
            homed,
            vec![Message {
                id: id::MOT_MOVE_HOMED,
                dest: 0x01,
                src: 0x50,
                body: Body::Short(1, 0)
            }]
        );
        // move absolute to 10 mm (345 550 counts): 53 04 06 00 D0 01 01 00 CE 45 05 00.
        let mv = [
            0x53, 0x04, 0x06, 0x00, 0xD0, 0x01, 0x01, 0x00, 0xCE, 0x45, 0x05, 0x00,
        ];
        e.receive(&mv, S(2.0));
        // Halfway (5 mm) after 0.5 s: the status says moving and where.
        let st = e.receive(&apt::req_status(1).to_bytes(), S(2.5));
        let Body::Long(p) = &decode_all(&st.bytes)[0].body else {
            panic!()
        };
        let st = DcStatus::from_payload(p).unwrap();
        assert_eq!(st.position, 172_775);
        assert_ne!(st.status & apt::STATUS_MOVING, 0);
        assert_ne!(st.status & apt::STATUS_HOMED, 0);
        let done = decode_all(&e.tick(S(3.1)));
        assert_eq!(done[0].id, id::MOT_MOVE_COMPLETED);
        let Body::Long(p) = &done[0].body else {
            panic!()
        };
        let st = DcStatus::from_payload(p).unwrap();
        assert_eq!((st.position, st.status & apt::STATUS_MOVING), (345_550, 0));
        assert_eq!(stage.position_mm(0, S(9.0)).unwrap(), 345_550.0 / 34_554.96);
    }

    #[test]
    fn bays_of_a_two_axis_rack_are_addressed_separately() {
        let (mut e, stage, _) = emu(2);
        let mut m = apt::move_absolute(1, 34_555);
        m.dest = 0x22;
        e.receive(&m.to_bytes(), S(0.0));
        let mut other = apt::req_info();
        other.dest = 0x50;
        assert!(
            e.receive(&other.to_bytes(), S(0.0)).bytes.is_empty(),
            "no unit at 0x50"
        );
        let done = decode_all(&e.tick(S(10.0)));
        assert_eq!((done[0].id, done[0].src), (id::MOT_MOVE_COMPLETED, 0x22));
        assert_eq!(stage.position_mm(0, S(10.0)).unwrap(), 5.0);
        assert!((stage.position_mm(1, S(10.0)).unwrap() - 1.0).abs() < 1e-4);
    }

    #[test]
    fn faults_drop_and_corrupt_completions_and_busy_is_an_error_report() {
        let (mut e, stage, faults) = emu(1);
        faults.next(Fault::DropReply);
        e.receive(&apt::home(1).to_bytes(), S(0.0));
        assert!(e.tick(S(5.0)).is_empty(), "the completion was dropped");
        assert!(stage.homed(0).unwrap(), "but the stage homed");
        faults.next(Fault::Busy);
        let out = e.receive(&apt::move_absolute(1, 100_000).to_bytes(), S(5.0));
        assert_eq!(decode_all(&out.bytes)[0].id, id::HW_RESPONSE);
        assert!(e.tick(S(50.0)).is_empty(), "a refused move does not move");
        faults.next(Fault::CorruptReply);
        let out = e.receive(&apt::req_status(1).to_bytes(), S(50.0));
        let m = Message::decode(&out.bytes).unwrap();
        assert_eq!(m.id, id::MOT_GET_DCSTATUSUPDATE ^ 0x8000);
        faults.next(Fault::Disconnect);
        assert!(
            e.receive(&apt::req_status(1).to_bytes(), S(50.0))
                .disconnect
        );
    }
}
