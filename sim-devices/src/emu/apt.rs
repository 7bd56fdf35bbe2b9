//! Thorlabs APT emulator over the simulated stage ([`super::stage::StageModel`]): the
//! drivers' APT machine (`allphotons_drivers::model::apt`), the one the drivers' `FakeApt`
//! runs, here on the emulator's clock and fault plan. It answers what a
//! KDC101 (one axis) or a BBD20x rack (more axes) answers, so the project's driver and
//! third-party clients (pylablib's `KinesisMotor`, thorlabs_apt_device's `KDC101` / `BBD20x`)
//! can drive it. `docs/apt-emulator.md` lists every message, payload and default value with
//! its public source.
//!
//! Endpoints, for any number of axes n (the emulator answers more addresses than any one real
//! controller, so a client set up for either kind finds it):
//! - 0x50, the standalone USB unit: the first axis, channel ident 1, as a K-cube answers.
//!   With n > 1 this is the first axis of the rack seen as a standalone unit; its
//!   HW_GET_INFO is the rack's (same serial, model, n channels), since it is one device.
//! - 0x11, the rack controller / motherboard: HW_GET_INFO, bay occupancy, update messages;
//!   channel messages with channel ident k reach axis k (1..=n) and are answered with ident k.
//! - 0x21 + i, bay i: axis i, channel ident 1, as a card in a BBD/BSC rack answers.
//!
//! Served: HW_REQ_INFO -> HW_GET_INFO; RACK_REQ_BAYUSED -> RACK_GET_BAYUSED;
//! HW_START_UPDATEMSGS / HW_STOP_UPDATEMSGS (while started, an unsolicited
//! MOT_GET_DCSTATUSUPDATE every 100 ms from each started endpoint, through [`Protocol::tick`]);
//! MOD_SET / REQ -> GET_CHANENABLESTATE (a disabled channel ignores motion commands and
//! reports the enabled bit clear); MOT_REQ_STATUSBITS, MOT_REQ_STATUSUPDATE,
//! MOT_REQ_DCSTATUSUPDATE, MOT_REQ_POSCOUNTER, MOT_REQ_ENCCOUNTER -> their GETs; SET / REQ ->
//! GET of velocity, jog, home, general-move, relative-move and absolute-move parameters (a
//! SET is stored and read back; the maximum velocity also sets the axis's speed);
//! MOT_SET_POSCOUNTER / MOT_SET_ENCCOUNTER (a counter offset, cleared by homing);
//! MOT_MOVE_HOME -> MOT_MOVE_HOMED when homing ends; MOT_MOVE_ABSOLUTE / MOT_MOVE_RELATIVE
//! (long form, or short form with the stored parameters), MOT_MOVE_JOG and
//! MOT_MOVE_VELOCITY -> MOT_MOVE_COMPLETED (long form with the DC status) when the move ends,
//! after distance / velocity; MOT_MOVE_STOP -> MOT_MOVE_STOPPED. Completions go out from the
//! endpoint and channel ident that commanded the motion. Status acknowledgements, identify
//! and disconnect are accepted silently; other messages are ignored, as controllers ignore
//! what they do not know.

use std::time::Duration;

pub use allphotons_drivers::model::apt::{address, BAY0, RACK, UPDATE_PERIOD};
use allphotons_drivers::model::apt::{AptMachine, AptUnit, Handling};

use super::stage::StageModel;
use super::{Fault, Faults, Output, Protocol};

#[cfg(test)]
use allphotons_drivers::codec::apt::{self, id, Body, DcStatus, HwInfo, Message};

/// Controller parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct AptConfig {
    /// Encoder counts per mm (34 554.96 for a KDC101 with a Z8 motor).
    pub counts_per_mm: f64,
    /// Serial number reported in HW_GET_INFO.
    pub serial: u32,
}

impl Default for AptConfig {
    fn default() -> Self {
        let unit = AptUnit::default();
        AptConfig {
            counts_per_mm: unit.counts_per_mm,
            serial: unit.serial,
        }
    }
}

/// The APT emulator: the drivers' [`AptMachine`] on the emulator's clock, with the
/// emulator's fault plan.
#[derive(Debug)]
pub struct AptEmulator {
    machine: AptMachine,
    faults: Faults,
}

impl AptEmulator {
    /// An emulator driving `stage` (keep a clone to watch it), with `faults`.
    pub fn new(cfg: AptConfig, stage: StageModel, faults: Faults) -> Self {
        let unit = AptUnit {
            counts_per_mm: cfg.counts_per_mm,
            serial: cfg.serial,
            ..AptUnit::default()
        };
        AptEmulator {
            machine: AptMachine::new(unit, stage),
            faults,
        }
    }
}

impl Protocol for AptEmulator {
    fn name(&self) -> &'static str {
        "apt"
    }

    fn receive(&mut self, bytes: &[u8], now: Duration) -> Output {
        let mut out = Output::default();
        self.machine.inbox.push(bytes);
        while let Some(m) = self.machine.inbox.next_request() {
            if !self.machine.addressed(&m) {
                continue;
            }
            let fault = self.faults.take();
            if !out.apply(fault) {
                self.machine.inbox.clear();
                break;
            }
            let handling = match fault {
                Some(Fault::Busy | Fault::Nack) => Handling::Refuse,
                Some(Fault::DropReply) => Handling::DropReply,
                Some(Fault::CorruptReply) => Handling::CorruptReply,
                _ => Handling::Answer,
            };
            out.bytes.extend(self.machine.answer(&m, now, handling));
        }
        out
    }

    fn tick(&mut self, now: Duration) -> Vec<u8> {
        self.machine.tick(now)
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
    fn protocols_md_b9_frames_home_and_move_a_kdc101_with_completion_after_the_move_time() {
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
        // An endpoint that is not there (bay 2 of two) is not answered.
        let mut other = apt::req_info();
        other.dest = 0x23;
        assert!(
            e.receive(&other.to_bytes(), S(0.0)).bytes.is_empty(),
            "no bay at 0x23"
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

    /// Bytes from a hex string with spaces.
    fn hx(s: &str) -> Vec<u8> {
        s.split_whitespace()
            .map(|b| u8::from_str_radix(b, 16).unwrap())
            .collect()
    }

    /// The reply bytes to one request.
    fn ask(e: &mut AptEmulator, req: &str, t: f64) -> Vec<u8> {
        let out = e.receive(&hx(req), S(t));
        assert!(!out.halted());
        out.bytes
    }

    /// HW_GET_INFO's 84-byte payload: serial 27 000 001, `model`, type 16, firmware 3.0.10,
    /// the notes, 12 reserved bytes, hardware version 1, modification state 0, `channels`.
    fn info_payload(model: &str, channels: u8) -> String {
        let mut p = vec![0xC1, 0xFC, 0x9B, 0x01];
        let mut m = model.as_bytes().to_vec();
        m.resize(8, 0);
        p.extend(m);
        p.extend([0x10, 0x00, 0x0A, 0x00, 0x03, 0x00]);
        let mut notes = b"allphotons APT emulator".to_vec();
        notes.resize(48, 0);
        p.extend(notes);
        p.extend([0; 12]);
        p.extend([0x01, 0x00, 0x00, 0x00, channels, 0x00]);
        p.iter()
            .map(|b| format!("{b:02X}"))
            .collect::<Vec<_>>()
            .join(" ")
    }

    /// Request bytes as pylablib's `KinesisMotor` (kinesis.py: `send_comm` packs `<HBBBB`
    /// with dest 0x50 and channel 1) and thorlabs_apt_device's `KDC101` (protocol
    /// functions with dest=EndPoint.USB, chan_ident=1) send them to a KDC101, and the
    /// replies a KDC101 sends (payload layouts as both clients unpack them): a KDC101-like
    /// one-axis emulator at power-up, 5 mm = 172 775 counts, not homed, channel enabled.
    #[test]
    fn kdc101_byte_table_for_the_requests_of_pylablib_and_thorlabs_apt_device() {
        let (mut e, _, _) = emu(1);
        let info = info_payload("KDC101", 1);
        let table: Vec<(&str, &str, String)> = vec![
            // HW_REQ_INFO at the unit and at the rack address.
            (
                "HW_REQ_INFO @0x50",
                "05 00 00 00 50 01",
                format!("06 00 54 00 81 50 {info}"),
            ),
            (
                "HW_REQ_INFO @0x11",
                "05 00 00 00 11 01",
                format!("06 00 54 00 81 11 {info}"),
            ),
            // pylablib's status request for every model but the MPC: chan 1, status u32.
            (
                "MOT_REQ_STATUSBITS",
                "29 04 01 00 50 01",
                "2A 04 06 00 81 50 01 00 00 00 00 80".into(),
            ),
            // chan, position, encoder count, status.
            (
                "MOT_REQ_STATUSUPDATE",
                "80 04 01 00 50 01",
                "81 04 0E 00 81 50 01 00 E7 A2 02 00 E7 A2 02 00 00 00 00 80".into(),
            ),
            // thorlabs_apt_device's KDC101 polls this: chan, position, velocity i16,
            // reserved, status.
            (
                "MOT_REQ_DCSTATUSUPDATE",
                "90 04 01 00 50 01",
                "91 04 0E 00 81 50 01 00 E7 A2 02 00 00 00 00 00 00 00 00 80".into(),
            ),
            // pylablib's get_position.
            (
                "MOT_REQ_POSCOUNTER",
                "11 04 01 00 50 01",
                "12 04 06 00 81 50 01 00 E7 A2 02 00".into(),
            ),
            (
                "MOT_REQ_ENCCOUNTER",
                "0A 04 01 00 50 01",
                "0B 04 06 00 81 50 01 00 E7 A2 02 00".into(),
            ),
            // A short reply: p1 channel, p2 0x01 enabled.
            (
                "MOD_REQ_CHANENABLESTATE",
                "11 02 01 00 50 01",
                "12 02 01 01 01 50".into(),
            ),
            // min 0, acceleration 1.5 mm/s^2 = 396, max 10 mm/s = 7 729 814 (KDC101:
            // counts x 2048/6e6 x 65536 per mm/s).
            (
                "MOT_REQ_VELPARAMS",
                "14 04 01 00 50 01",
                "15 04 0E 00 81 50 01 00 00 00 00 00 8C 01 00 00 96 F2 75 00".into(),
            ),
            // step mode (2), 0.1 mm = 3 455, min 0, acceleration, max, profiled stop (2).
            (
                "MOT_REQ_JOGPARAMS",
                "17 04 01 00 50 01",
                "18 04 16 00 81 50 01 00 02 00 7F 0D 00 00 00 00 00 00 8C 01 00 00 96 F2 75 00 02 00"
                    .into(),
            ),
            // reverse (2), reverse limit switch (1), velocity, offset 0.
            (
                "MOT_REQ_HOMEPARAMS",
                "41 04 01 00 50 01",
                "42 04 0E 00 81 50 01 00 02 00 01 00 96 F2 75 00 00 00 00 00".into(),
            ),
            // backlash 0.
            (
                "MOT_REQ_GENMOVEPARAMS",
                "3B 04 01 00 50 01",
                "3C 04 06 00 81 50 01 00 00 00 00 00".into(),
            ),
            // Accepted silently.
            ("HW_STOP_UPDATEMSGS", "12 00 00 00 50 01", String::new()),
            ("MOT_ACK_DCSTATUSUPDATE", "92 04 00 00 50 01", String::new()),
            ("MOD_IDENTIFY", "23 02 00 00 50 01", String::new()),
            // Not served: MOT_REQ_LIMSWITCHPARAMS, pylablib's KCube trigger IO request, an ID
            // no controller has, and a bay a KDC101 does not have.
            ("MOT_REQ_LIMSWITCHPARAMS", "24 04 01 00 50 01", String::new()),
            ("MOT_REQ_KCUBETRIGIOCONFIG", "24 05 01 00 50 01", String::new()),
            ("unknown 0x7777", "77 77 01 00 50 01", String::new()),
            ("bay 1 of 1", "29 04 01 00 22 01", String::new()),
        ];
        for (name, req, reply) in &table {
            assert_eq!(ask(&mut e, req, 0.0), hx(reply), "{name}: {req}");
        }
    }

    #[test]
    fn set_parameters_are_stored_read_back_and_the_max_velocity_sets_the_move_time() {
        let (mut e, stage, _) = emu(1);
        // thorlabs_apt_device's set_velocity_params(acceleration=528, max_velocity=3 864 907)
        // (2 mm/s^2, 5 mm/s): mot_set_velparams packs `<Hlll` after the header.
        let set = "13 04 0E 00 D0 01 01 00 00 00 00 00 10 02 00 00 4B F9 3A 00";
        assert!(ask(&mut e, set, 0.0).is_empty());
        assert_eq!(
            ask(&mut e, "14 04 01 00 50 01", 0.0),
            hx("15 04 0E 00 81 50 01 00 00 00 00 00 10 02 00 00 4B F9 3A 00")
        );
        assert!((stage.velocity_mm_s(0).unwrap() - 5.0).abs() < 1e-6);
        // 5 mm -> 10 mm at 5 mm/s: 1 s.
        e.receive(&apt::move_absolute(1, 345_550).to_bytes(), S(0.0));
        assert!(e.tick(S(0.99)).is_empty());
        assert_eq!(decode_all(&e.tick(S(1.01)))[0].id, id::MOT_MOVE_COMPLETED);
        // set_jog_params(size=6 911, acceleration=528, max_velocity=3 864 907,
        // continuous=False, immediate_stop=True): `<HHllllH`.
        let set =
            "16 04 16 00 D0 01 01 00 02 00 FF 1A 00 00 00 00 00 00 10 02 00 00 4B F9 3A 00 01 00";
        assert!(ask(&mut e, set, 1.0).is_empty());
        let got = ask(&mut e, "17 04 01 00 50 01", 1.0);
        assert_eq!(got[6..], hx(set)[6..]);
        assert_eq!(got[..6], hx("18 04 16 00 81 50"));
        // set_home_params(velocity=3 864 907, offset_distance=0, direction="forward"):
        // direction 1, limit switch 4, `<HHHll`.
        let set = "40 04 0E 00 D0 01 01 00 01 00 04 00 4B F9 3A 00 00 00 00 00";
        assert!(ask(&mut e, set, 1.0).is_empty());
        let got = ask(&mut e, "41 04 01 00 50 01", 1.0);
        assert_eq!(got[6..], hx(set)[6..]);
        // set_move_params(backlash_distance=1 728): `<Hl`.
        assert!(ask(&mut e, "3A 04 06 00 D0 01 01 00 C0 06 00 00", 1.0).is_empty());
        assert_eq!(
            ask(&mut e, "3B 04 01 00 50 01", 1.0),
            hx("3C 04 06 00 81 50 01 00 C0 06 00 00")
        );
        // A SET of the wrong length is ignored.
        assert!(ask(&mut e, "3A 04 04 00 D0 01 01 00 C0 06", 1.0).is_empty());
        assert_eq!(
            ask(&mut e, "3B 04 01 00 50 01", 1.0),
            hx("3C 04 06 00 81 50 01 00 C0 06 00 00")
        );
    }

    #[test]
    fn short_moves_use_the_stored_targets_and_jogs_step_up_or_down() {
        let (mut e, _, _) = emu(1);
        // MOT_SET_MOVEABSPARAMS 20 mm = 691 099, then the short MOT_MOVE_ABSOLUTE.
        assert!(ask(&mut e, "50 04 06 00 D0 01 01 00 9B 8B 0A 00", 0.0).is_empty());
        assert_eq!(
            ask(&mut e, "51 04 01 00 50 01", 0.0),
            hx("52 04 06 00 81 50 01 00 9B 8B 0A 00")
        );
        assert!(ask(&mut e, "53 04 01 00 50 01", 0.0).is_empty());
        let done = decode_all(&e.tick(S(1.5)));
        let Body::Long(p) = &done[0].body else {
            panic!()
        };
        assert_eq!(DcStatus::from_payload(p).unwrap().position, 691_099);
        // MOT_SET_MOVERELPARAMS -1 mm = -34 555, then the short MOT_MOVE_RELATIVE.
        assert!(ask(&mut e, "45 04 06 00 D0 01 01 00 05 79 FF FF", 2.0).is_empty());
        assert!(ask(&mut e, "48 04 01 00 50 01", 2.0).is_empty());
        let done = decode_all(&e.tick(S(2.2)));
        let Body::Long(p) = &done[0].body else {
            panic!()
        };
        assert_eq!(
            DcStatus::from_payload(p).unwrap().position,
            691_099 - 34_555
        );
        // MOT_MOVE_JOG, direction 2 (up, as pylablib's jog("+") sends it): one 0.1 mm step.
        assert!(ask(&mut e, "6A 04 01 02 50 01", 3.0).is_empty());
        let done = decode_all(&e.tick(S(3.1)));
        let Body::Long(p) = &done[0].body else {
            panic!()
        };
        assert_eq!(
            DcStatus::from_payload(p).unwrap().position,
            691_099 - 34_555 + 3_455
        );
        // MOT_MOVE_VELOCITY down: runs to the end of the travel and stops at the limit.
        assert!(ask(&mut e, "57 04 01 01 50 01", 4.0).is_empty());
        let st = decode_all(&ask(&mut e, "90 04 01 00 50 01", 4.5));
        let Body::Long(p) = &st[0].body else { panic!() };
        assert_ne!(
            DcStatus::from_payload(p).unwrap().status & apt::STATUS_MOVING,
            0
        );
        let done = decode_all(&e.tick(S(10.0)));
        let Body::Long(p) = &done[0].body else {
            panic!()
        };
        let st = DcStatus::from_payload(p).unwrap();
        assert_eq!(st.position, 0);
        assert_ne!(st.status & apt::STATUS_HW_LIMIT, 0);
    }

    #[test]
    fn a_disabled_channel_ignores_motion_and_reports_the_enabled_bit_clear() {
        let (mut e, stage, _) = emu(1);
        // thorlabs_apt_device's set_enabled(False): p2 = 0x02.
        assert!(ask(&mut e, "10 02 01 02 50 01", 0.0).is_empty());
        assert_eq!(
            ask(&mut e, "11 02 01 00 50 01", 0.0),
            hx("12 02 01 02 01 50")
        );
        assert_eq!(
            ask(&mut e, "29 04 01 00 50 01", 0.0),
            hx("2A 04 06 00 81 50 01 00 00 00 00 00")
        );
        assert!(ask(&mut e, "43 04 01 00 50 01", 0.0).is_empty());
        assert!(
            e.tick(S(5.0)).is_empty(),
            "a disabled channel does not home"
        );
        assert!(!stage.homed(0).unwrap());
        assert!(ask(&mut e, "10 02 01 01 50 01", 5.0).is_empty());
        assert_eq!(
            ask(&mut e, "11 02 01 00 50 01", 5.0),
            hx("12 02 01 01 01 50")
        );
    }

    #[test]
    fn homing_clears_the_homed_bit_until_it_ends_and_the_counter_offset() {
        let (mut e, _, _) = emu(1);
        e.receive(&apt::home(1).to_bytes(), S(0.0));
        e.tick(S(1.0));
        // SET_POSCOUNTER to 1 000 at 0 mm: the counter reads 1 000 more from now on.
        assert!(ask(&mut e, "10 04 06 00 D0 01 01 00 E8 03 00 00", 1.0).is_empty());
        assert_eq!(
            ask(&mut e, "11 04 01 00 50 01", 1.0),
            hx("12 04 06 00 81 50 01 00 E8 03 00 00")
        );
        // An absolute move to counter 35 555 is 1 mm.
        e.receive(&apt::move_absolute(1, 35_555).to_bytes(), S(1.0));
        e.tick(S(2.0));
        assert_eq!(
            ask(&mut e, "11 04 01 00 50 01", 2.0),
            hx("12 04 06 00 81 50 01 00 E3 8A 00 00")
        );
        // Homed (0x400) and enabled before; homing 0x200 | 0x20 without 0x400 during a
        // second homing; homed again and the counter back to the model's after it.
        assert_eq!(
            ask(&mut e, "29 04 01 00 50 01", 2.0),
            hx("2A 04 06 00 81 50 01 00 00 04 00 80")
        );
        e.receive(&apt::home(1).to_bytes(), S(2.0));
        assert_eq!(
            ask(&mut e, "29 04 01 00 50 01", 2.05),
            hx("2A 04 06 00 81 50 01 00 20 02 00 80")
        );
        assert_eq!(decode_all(&e.tick(S(2.2)))[0].id, id::MOT_MOVE_HOMED);
        assert_eq!(
            ask(&mut e, "29 04 01 00 50 01", 2.2),
            hx("2A 04 06 00 81 50 01 00 00 04 00 80")
        );
        assert_eq!(
            ask(&mut e, "11 04 01 00 50 01", 2.2),
            hx("12 04 06 00 81 50 01 00 00 00 00 00")
        );
    }

    #[test]
    fn update_messages_come_every_100_ms_from_the_started_endpoint_until_stopped() {
        let (mut e, _, _) = emu(1);
        assert!(e.tick(S(0.5)).is_empty(), "off at power-up");
        assert!(ask(&mut e, "11 00 00 00 50 01", 1.0).is_empty());
        // MOT_GET_DCSTATUSUPDATE to the host (0x81 = 0x01 | long) from 0x50.
        let want = hx("91 04 0E 00 81 50 01 00 E7 A2 02 00 00 00 00 00 00 00 00 80");
        assert_eq!(e.tick(S(1.0)), want);
        assert!(e.tick(S(1.05)).is_empty());
        assert!(e.tick(S(1.099)).is_empty());
        assert_eq!(e.tick(S(1.1)), want);
        assert_eq!(e.tick(S(1.2)), want);
        // A motion's completion comes before the update of the same tick.
        e.receive(&apt::home(1).to_bytes(), S(1.2));
        let out = decode_all(&e.tick(S(1.8)));
        assert_eq!(
            out.iter().map(|m| m.id).collect::<Vec<_>>(),
            [id::MOT_MOVE_HOMED, id::MOT_GET_DCSTATUSUPDATE]
        );
        assert!(ask(&mut e, "12 00 00 00 50 01", 2.0).is_empty());
        assert!(e.tick(S(2.0)).is_empty());
        assert!(e.tick(S(5.0)).is_empty());
    }

    /// A BBD202-like rack of two: the rack at 0x11 with channel idents 1 and 2, bays 0x21 and
    /// 0x22 with ident 1 (thorlabs_apt_device's `BBD202`: bays (0x21, 0x22), channels (1,)),
    /// and 0x50 as the first axis, as a standalone unit.
    #[test]
    fn rack_byte_table_for_the_rack_the_bays_and_the_unit_address() {
        let (mut e, _, _) = emu(2);
        let info = info_payload("BBD202", 2);
        let table: Vec<(&str, &str, String)> = vec![
            (
                "HW_REQ_INFO @0x11",
                "05 00 00 00 11 01",
                format!("06 00 54 00 81 11 {info}"),
            ),
            (
                "HW_REQ_INFO @0x50",
                "05 00 00 00 50 01",
                format!("06 00 54 00 81 50 {info}"),
            ),
            (
                "HW_REQ_INFO @0x21",
                "05 00 00 00 21 01",
                format!("06 00 54 00 81 21 {info}"),
            ),
            // Bay occupancy (pylablib `_find_bays`): bays 0 and 1 used, 2 empty.
            (
                "RACK_REQ_BAYUSED 0",
                "60 00 00 00 11 01",
                "61 00 00 01 01 11".into(),
            ),
            (
                "RACK_REQ_BAYUSED 1",
                "60 00 01 00 11 01",
                "61 00 01 01 01 11".into(),
            ),
            (
                "RACK_REQ_BAYUSED 2",
                "60 00 02 00 11 01",
                "61 00 02 02 01 11".into(),
            ),
            // Channel ident 2 at the rack; ident 1 at bay 0x22 (pylablib rack mode: dest
            // 0x20 + channel, channel 1): the same axis.
            (
                "MOT_REQ_STATUSBITS @0x11 chan 2",
                "29 04 02 00 11 01",
                "2A 04 06 00 81 11 02 00 00 00 00 80".into(),
            ),
            (
                "MOT_REQ_STATUSBITS @0x22",
                "29 04 01 00 22 01",
                "2A 04 06 00 81 22 01 00 00 00 00 80".into(),
            ),
            (
                "MOT_REQ_DCSTATUSUPDATE @0x21",
                "90 04 01 00 21 01",
                "91 04 0E 00 81 21 01 00 E7 A2 02 00 00 00 00 00 00 00 00 80".into(),
            ),
            (
                "MOT_REQ_STATUSUPDATE @0x11 chan 1",
                "80 04 01 00 11 01",
                "81 04 0E 00 81 11 01 00 E7 A2 02 00 E7 A2 02 00 00 00 00 80".into(),
            ),
            (
                "MOD_REQ_CHANENABLESTATE @0x11 chan 2",
                "11 02 02 00 11 01",
                "12 02 02 01 01 11".into(),
            ),
            // BBD time unit 102.4 us: 10 mm/s = 2 318 944, 1.5 mm/s^2 = 36.
            (
                "MOT_REQ_VELPARAMS @0x22",
                "14 04 01 00 22 01",
                "15 04 0E 00 81 22 01 00 00 00 00 00 24 00 00 00 60 62 23 00".into(),
            ),
            (
                "MOT_REQ_STATUSBITS @0x50",
                "29 04 01 00 50 01",
                "2A 04 06 00 81 50 01 00 00 00 00 80".into(),
            ),
            // No channel 3, no bay 0x23.
            (
                "MOT_REQ_STATUSBITS @0x11 chan 3",
                "29 04 03 00 11 01",
                String::new(),
            ),
            (
                "MOT_REQ_STATUSBITS @0x23",
                "29 04 01 00 23 01",
                String::new(),
            ),
        ];
        for (name, req, reply) in &table {
            assert_eq!(ask(&mut e, req, 0.0), hx(reply), "{name}: {req}");
        }
    }

    #[test]
    fn rack_enable_state_names_channels_3_and_4_by_bit() {
        let (mut e, _, _) = emu(4);
        // Disable channel 3 (ident 0x04) at the rack; channel 4 (0x08) stays enabled.
        assert!(ask(&mut e, "10 02 04 02 11 01", 0.0).is_empty());
        assert_eq!(
            ask(&mut e, "11 02 04 00 11 01", 0.0),
            hx("12 02 04 02 01 11")
        );
        assert_eq!(
            ask(&mut e, "11 02 08 00 11 01", 0.0),
            hx("12 02 08 01 01 11")
        );
        // The same axis as bay 0x23 (ident 1), and as ident 3 in other messages.
        assert_eq!(
            ask(&mut e, "11 02 01 00 23 01", 0.0),
            hx("12 02 01 02 01 23")
        );
        assert_eq!(
            ask(&mut e, "29 04 03 00 11 01", 0.0),
            hx("2A 04 06 00 81 11 03 00 00 00 00 00")
        );
    }

    #[test]
    fn rack_motions_complete_where_they_were_commanded_and_updates_come_per_endpoint() {
        let (mut e, stage, _) = emu(2);
        // Axis 2 through the rack (channel ident 2): 1 mm = 34 555, completion from 0x11
        // with ident 2.
        assert!(ask(&mut e, "53 04 06 00 91 01 02 00 FB 86 00 00", 0.0).is_empty());
        // Axis 1 through 0x50: completion from 0x50.
        assert!(ask(&mut e, "43 04 01 00 50 01", 0.0).is_empty());
        let done = decode_all(&e.tick(S(1.0)));
        assert_eq!(done.len(), 2);
        assert_eq!(
            done[0],
            Message {
                id: id::MOT_MOVE_HOMED,
                dest: 0x01,
                src: 0x50,
                body: Body::Short(1, 0)
            }
        );
        assert_eq!((done[1].id, done[1].src), (id::MOT_MOVE_COMPLETED, 0x11));
        let Body::Long(p) = &done[1].body else {
            panic!()
        };
        assert_eq!(DcStatus::from_payload(p).unwrap().channel, 2);
        assert!(stage.homed(0).unwrap());
        assert!((stage.position_mm(1, S(1.0)).unwrap() - 1.0).abs() < 1e-4);
        // thorlabs_apt_device's BBD202 starts updates at each bay; the rack's start gives
        // both axes from 0x11 with idents 1 and 2.
        ask(&mut e, "11 00 00 00 22 01", 2.0);
        let up = decode_all(&e.tick(S(2.0)));
        assert_eq!(
            up.iter().map(|m| (m.id, m.src)).collect::<Vec<_>>(),
            [(id::MOT_GET_DCSTATUSUPDATE, 0x22)]
        );
        ask(&mut e, "11 00 00 00 11 01", 2.05);
        ask(&mut e, "12 00 00 00 22 01", 2.05);
        let up = decode_all(&e.tick(S(2.1)));
        let from: Vec<(u8, u16)> = up
            .iter()
            .map(|m| {
                let Body::Long(p) = &m.body else { panic!() };
                (m.src, DcStatus::from_payload(p).unwrap().channel)
            })
            .collect();
        assert_eq!(from, [(0x11, 1), (0x11, 2)]);
    }

    /// The fake the drivers are tested against and this emulator are one machine: the same
    /// messages to the unit, the rack and the bays, with faults, limits, homing, a disabled
    /// channel and update messages, get the same bytes back, the emulator on its clock at the
    /// times the fake's clock jumps to.
    #[test]
    fn the_drivers_fake_and_the_emulator_answer_every_message_alike() {
        use allphotons_drivers::model::apt::AptUnit;
        use allphotons_drivers::testing::{FakeApt, Fault as FakeFault, SerialDevice};
        let stage = StageModel::new(StageModelConfig {
            axes: 2,
            start_mm: 0.0,
            ..StageModelConfig::default()
        });
        let faults = Faults::none();
        let mut e = AptEmulator::new(AptConfig::default(), stage.clone(), faults.clone());
        let mut fake = FakeApt::with_unit(AptUnit::default(), 2);
        // The emulator's travel, 0-50 mm, as limit switches in counts.
        fake.min_position = Some(0);
        fake.max_position = Some(1_727_748);
        type Step = (&'static str, Option<(Fault, FakeFault)>);
        let script: Vec<Step> = vec![
            ("05 00 00 00 50 01", None),
            ("05 00 00 00 11 01", None),
            ("60 00 01 00 11 01", None),
            ("60 00 02 00 11 01", None),
            ("29 04 01 00 21 01", None),
            // Home axis 1 at 0x50 (already at 0: homed at once), then 10 mm on bay 0x22.
            ("43 04 01 00 50 01", None),
            ("53 04 06 00 A2 01 01 00 CE 45 05 00", None),
            ("90 04 01 00 22 01", None),
            // Axis 2 through the rack, velocity move up: stops at the 50 mm limit.
            ("57 04 02 02 11 01", None),
            ("80 04 02 00 11 01", None),
            ("29 04 02 00 11 01", None),
            // Parameters: 5 mm/s set and read back, a 1 mm relative move at that speed.
            (
                "13 04 0E 00 D0 01 01 00 00 00 00 00 24 00 00 00 30 B1 11 00",
                None,
            ),
            ("14 04 01 00 50 01", None),
            ("48 04 06 00 D0 01 01 00 FB 86 00 00", None),
            ("11 04 01 00 50 01", None),
            // A disabled bay ignores homing; enabled again it homes.
            ("10 02 01 02 21 01", None),
            ("11 02 01 00 21 01", None),
            ("43 04 01 00 21 01", None),
            ("29 04 01 00 21 01", None),
            ("10 02 01 01 21 01", None),
            ("43 04 01 00 21 01", None),
            // A counter offset, read back (the homings at the end clear it).
            ("10 04 06 00 D0 01 01 00 E8 03 00 00", None),
            ("11 04 01 00 50 01", None),
            // A jog step down on bay 0x22, then a stop.
            ("6A 04 01 01 22 01", None),
            ("65 04 01 02 22 01", None),
            ("41 04 01 00 22 01", None),
            // Unknown messages, a missing bay and channel: no answer.
            ("77 77 01 00 50 01", None),
            ("29 04 01 00 23 01", None),
            ("29 04 03 00 11 01", None),
            // Faults: an error report instead of a status; a move whose reply and completion
            // are lost; a damaged status reply.
            ("29 04 01 00 50 01", Some((Fault::Busy, FakeFault::Busy))),
            (
                "53 04 06 00 D0 01 01 00 9B 8B 0A 00",
                Some((Fault::DropReply, FakeFault::DropReply)),
            ),
            (
                "90 04 01 00 50 01",
                Some((Fault::CorruptReply, FakeFault::CorruptReply)),
            ),
            ("90 04 01 00 50 01", None),
            // Update messages from 0x50 while a homing runs, then off.
            ("11 00 00 00 50 01", None),
            ("43 04 01 00 50 01", None),
            ("12 00 00 00 50 01", None),
            ("43 04 01 00 50 01", None),
        ];
        let mut replies = Vec::new();
        for (i, (req, fault)) in script.iter().enumerate() {
            if let Some((emu_fault, fake_fault)) = fault {
                faults.next(*emu_fault);
                fake.faults.push_back(*fake_fault);
            }
            let t0 = fake.now;
            let faked = fake.receive(&hx(req));
            let mut emulated = e.receive(&hx(req), t0).bytes;
            emulated.extend(e.tick(fake.now));
            assert_eq!(faked, emulated, "request {i}: {req}");
            replies.push(faked);
        }
        // The script went through motions that took time on the emulator's clock.
        let ids = |i: usize| {
            decode_all(&replies[i])
                .iter()
                .map(|m| m.id)
                .collect::<Vec<_>>()
        };
        assert_eq!(ids(6), [id::MOT_MOVE_COMPLETED]);
        let Body::Long(p) = &decode_all(&replies[8])[0].body else {
            panic!("{:?}", replies[8])
        };
        let at_limit = DcStatus::from_payload(p).unwrap();
        assert_eq!(at_limit.position, 1_727_748);
        assert_ne!(at_limit.status & apt::STATUS_HW_LIMIT, 0);
        assert_eq!(
            ids(17),
            Vec::<u16>::new(),
            "a disabled channel does not home"
        );
        assert_eq!(ids(20), [id::MOT_MOVE_HOMED]);
        assert_eq!(ids(24), [id::MOT_MOVE_STOPPED]);
        assert_eq!(ids(29), [id::HW_RESPONSE]);
        assert!(replies[30].is_empty());
        assert_eq!(
            ids(34),
            [id::MOT_MOVE_HOMED, id::MOT_GET_DCSTATUSUPDATE],
            "the completion, then the update due"
        );
        assert_eq!(ids(36), [id::MOT_MOVE_HOMED]);
        assert!(fake.now > S(5.0), "{:?}", fake.now);
        for axis in 0..2 {
            let mm = stage.position_mm(axis, fake.now).unwrap();
            assert_eq!(
                fake.channels[&(axis as u8 + 1)].position,
                (mm * 34_554.96).round() as i32,
                "axis {axis}"
            );
        }
        assert!((stage.position_mm(1, fake.now).unwrap() - 49.9).abs() < 1e-4);
    }
}
