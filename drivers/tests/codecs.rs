//! Byte-exact codec tables (every worked telegram and frame of `docs/protocols.md`),
//! property round trips, and "decoding arbitrary bytes never panics".

use allphotons_drivers::codec::apt::{
    self, AptFramer, Body, DcStatus, FirmwareVersion, HwInfo, Message, Scale,
};
use allphotons_drivers::codec::interbus::{
    crc16, rf, superk, InterbusFramer, InterlockState, MsgType, ReadRegister, Telegram,
    WriteRegister, HOST,
};
use allphotons_drivers::codec::lmm5::{reply_bytes, Lmm5Command, Lmm5Reply};
use allphotons_drivers::codec::spad::{
    Control, Footer, Frame, FrameFormat, Histogram, Mode, Packing, RowMask, PIXELS, TDC_CODES,
};
use allphotons_drivers::codec::zaber::{
    lrc, AxisStatus, Reply, ReplyFlag, Warning, ZCommand, ZaberFramer,
};
use allphotons_drivers::codec::{Command, DecodeError, Framer, Scan};
use allphotons_drivers::Error;
use proptest::prelude::*;

/// "0D 0F A2" -> bytes.
fn h(s: &str) -> Vec<u8> {
    s.split_whitespace()
        .map(|b| u8::from_str_radix(b, 16).unwrap())
        .collect()
}

fn write(module: u8, register: u8, data: &[u8]) -> Telegram {
    Telegram {
        dest: module,
        src: HOST,
        kind: MsgType::Write,
        register,
        data: data.to_vec(),
    }
}

// -------------------------------------------------------------- NKT Interbus (docs/protocols.md A)

#[test]
fn crc16_xmodem_check_value() {
    // A.5: CRC-16/XMODEM("123456789") = 0x31C3.
    assert_eq!(crc16(b"123456789"), 0x31C3);
}

#[test]
fn interbus_worked_telegrams_a12() {
    // Every row of docs/protocols.md A.11: (telegram, CRC, bytes on the wire).
    let table: [(Telegram, u16, &str); 6] = [
        (
            write(0x0F, 0x30, &[0x03]),
            0xBCE1,
            "0D 0F A2 05 30 03 BC E1 0A",
        ),
        (
            write(0x0F, 0x30, &[0x00]),
            0x8C82,
            "0D 0F A2 05 30 00 8C 82 0A",
        ),
        (
            Telegram {
                dest: 0x0F,
                src: HOST,
                kind: MsgType::Read,
                register: 0x66,
                data: vec![],
            },
            0xC7B6,
            "0D 0F A2 04 66 C7 B6 0A",
        ),
        (
            write(0x0F, 0x36, &[0x05]),
            0x7681,
            "0D 0F A2 05 36 05 76 81 0A",
        ),
        (
            write(0x10, 0x30, &[0x01]),
            0xFD00,
            "0D 10 A2 05 30 01 FD 00 0A",
        ),
        (
            write(0x10, 0x90, &628_000u32.to_le_bytes()),
            0xE3CC,
            "0D 10 A2 05 90 20 95 09 00 E3 CC 0A",
        ),
    ];
    for (t, crc, wire) in table {
        let mut body = vec![t.dest, t.src, t.kind.code(), t.register];
        body.extend_from_slice(&t.data);
        assert_eq!(crc16(&body), crc, "{t:?}");
        assert_eq!(t.to_bytes(), h(wire), "{t:?}");
        assert_eq!(Telegram::decode(&h(wire)).unwrap(), t);
    }
}

#[test]
fn interbus_commands_encode_the_worked_telegrams() {
    let mut buf = Vec::new();
    let n = WriteRegister {
        module: superk::ADDRESS,
        host: HOST,
        register: superk::EMISSION,
        data: vec![superk::EMISSION_ON],
    }
    .encode(&mut buf)
    .unwrap();
    assert_eq!((n, buf), (9, h("0D 0F A2 05 30 03 BC E1 0A")));
    let mut buf = Vec::new();
    ReadRegister {
        module: superk::ADDRESS,
        host: HOST,
        register: 0x66,
    }
    .encode(&mut buf)
    .unwrap();
    assert_eq!(buf, h("0D 0F A2 04 66 C7 B6 0A"));
    let mut buf = Vec::new();
    WriteRegister {
        module: rf::ADDRESS,
        host: HOST,
        register: rf::WAVELENGTH_0,
        data: 628_000u32.to_le_bytes().to_vec(),
    }
    .encode(&mut buf)
    .unwrap();
    assert_eq!(buf, h("0D 10 A2 05 90 20 95 09 00 E3 CC 0A"));
}

#[test]
fn interbus_expected_replies() {
    // A.11: WRITE -> dest=A2, src=module, type 03, reg; READ 0x66 -> type 08 + LE u16.
    // CRCs computed with the A.5 algorithm.
    let ack = h("0D A2 0F 03 30 48 2F 0A");
    let emission = WriteRegister {
        module: 0x0F,
        host: HOST,
        register: 0x30,
        data: vec![3],
    };
    assert_eq!(emission.decode(&ack), Ok(()));
    let status = ReadRegister {
        module: 0x0F,
        host: HOST,
        register: 0x66,
    };
    assert_eq!(
        status.decode(&h("0D A2 0F 08 66 01 00 90 A8 0A")),
        Ok(vec![0x01, 0x00])
    );
    // An ACK for another register is not ours: keep waiting, do not resend.
    assert_eq!(status.decode(&ack), Err(DecodeError::Unrelated));
}

#[test]
fn interbus_escaping_of_data_and_crc() {
    // Power setpoints whose data or CRC contain 0A/0D/5E (computed with A.5 and A.3).
    let table = [
        (10u16, "0D 0F A2 05 37 5E 4A 00 B8 5F 0A"),
        (13, "0D 0F A2 05 37 5E 4D 00 21 C8 0A"),
        (94, "0D 0F A2 05 37 5E 9E 00 7A 24 0A"),
        // CRC 0A9E: the CRC's first byte is escaped too.
        (115, "0D 0F A2 05 37 73 00 5E 4A 9E 0A"),
    ];
    for (v, wire) in table {
        let t = write(0x0F, 0x37, &v.to_le_bytes());
        assert_eq!(t.to_bytes(), h(wire), "power {v}");
        assert_eq!(Telegram::decode(&h(wire)).unwrap(), t);
    }
}

#[test]
fn interbus_reply_kinds() {
    let read = ReadRegister {
        module: 0x0F,
        host: HOST,
        register: 0x66,
    };
    let reply = |kind: MsgType| {
        Telegram {
            dest: HOST,
            src: 0x0F,
            kind,
            register: 0x66,
            data: vec![],
        }
        .to_bytes()
    };
    assert_eq!(
        read.decode(&reply(MsgType::Busy)),
        Err(DecodeError::Retry(Error::Busy { attempts: 1 }))
    );
    assert!(matches!(
        read.decode(&reply(MsgType::CrcError)),
        Err(DecodeError::Retry(Error::Protocol { .. }))
    ));
    assert_eq!(
        read.decode(&reply(MsgType::Nack)),
        Err(DecodeError::Fatal(Error::Rejected {
            reason: "module 0x0F answered NACK to register 0x66".into()
        }))
    );
    // A corrupted CRC is damage in transit: resend.
    let bad = h("0D A2 0F 08 66 01 00 90 A9 0A");
    assert_eq!(
        read.decode(&bad),
        Err(DecodeError::Corrupt(Error::Protocol {
            reason: "Interbus CRC mismatch".into(),
            bytes: bad.clone()
        }))
    );
}

#[test]
fn interbus_decode_errors() {
    let cases: [(&str, &str); 5] = [
        (
            "0F A2 05 30 03 BC E1 0A",
            "Interbus telegram not framed by 0D .. 0A",
        ),
        (
            "0D 0F A2 05 30 5E 41 BC E1 0A",
            "Interbus bad escape sequence",
        ),
        (
            "0D 0F A2 05 30 0A",
            "Interbus telegram shorter than 6 bytes",
        ),
        (
            "0D 0F A2 05 0D 30 03 0A",
            "Interbus unescaped 0D/0A inside telegram",
        ),
        ("0D 0F A2 05 30 03 BC E2 0A", "Interbus CRC mismatch"),
    ];
    for (wire, reason) in cases {
        assert_eq!(
            Telegram::decode(&h(wire)),
            Err(Error::protocol(reason, &h(wire))),
            "{wire}"
        );
    }
}

#[test]
fn interbus_framer() {
    let two = h("FF 0D 0F A2 04 66 C7 B6 0A 0D 0F");
    assert_eq!(InterbusFramer::scan(&two), Scan::Frame { start: 1, end: 9 });
    assert_eq!(
        InterbusFramer::scan(&two[9..]),
        Scan::Incomplete { discard: 0 }
    );
    assert_eq!(
        InterbusFramer::scan(&h("01 02")),
        Scan::Incomplete { discard: 2 }
    );
    // A telegram cut short by a new SOT ends at that SOT.
    assert_eq!(
        InterbusFramer::scan(&h("0D 0F 0D 0F A2 04 66 C7 B6 0A")),
        Scan::Frame { start: 0, end: 2 }
    );
}

#[test]
fn interlock_read_back_a9() {
    assert_eq!(InterlockState::from_register(0x0002), InterlockState::Ok);
    assert_eq!(
        InterlockState::from_register(0x0001),
        InterlockState::WaitingForReset
    );
    assert_eq!(
        InterlockState::from_register(0x0200),
        InterlockState::Open { reason: 2 }
    );
    assert_eq!(
        InterlockState::Open { reason: 2 }.describe(),
        "open: door switch open (code 2)"
    );
}

fn msg_type() -> impl Strategy<Value = MsgType> {
    (0u8..10).prop_map(|c| MsgType::from_code(c).unwrap())
}

fn telegram() -> impl Strategy<Value = Telegram> {
    (
        any::<u8>(),
        any::<u8>(),
        msg_type(),
        any::<u8>(),
        proptest::collection::vec(any::<u8>(), 0..=240),
    )
        .prop_map(|(dest, src, kind, register, data)| Telegram {
            dest,
            src,
            kind,
            register,
            data,
        })
}

proptest! {
    #[test]
    fn interbus_round_trip(t in telegram()) {
        let wire = t.to_bytes();
        // Nothing special between SOT and EOT.
        prop_assert!(wire[1..wire.len() - 1].iter().all(|b| *b != 0x0A && *b != 0x0D));
        prop_assert_eq!(InterbusFramer::scan(&wire), Scan::Frame { start: 0, end: wire.len() });
        prop_assert_eq!(Telegram::decode(&wire).unwrap(), t);
    }

    #[test]
    fn interbus_decode_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..300)) {
        let _ = Telegram::decode(&bytes);
        let _ = InterbusFramer::scan(&bytes);
        let r = ReadRegister { module: 0x0F, host: HOST, register: 0x66 };
        let _ = r.decode(&bytes);
    }
}

// -------------------------------------------------------------- Thorlabs APT (docs/protocols.md B)

#[test]
fn apt_worked_frames_b9() {
    // docs/protocols.md B.9, standalone KDC101 (dest 0x50, source 0x01).
    let scale = Scale::kdc101(34_554.96);
    let counts = scale.to_counts(10.0).unwrap();
    assert_eq!(counts, 345_550);
    let table: [(Message, &str); 4] = [
        (apt::req_info(), "05 00 00 00 50 01"),
        (apt::home(1), "43 04 01 00 50 01"),
        (apt::stop(1, false), "65 04 01 02 50 01"),
        (
            apt::move_absolute(1, counts),
            "53 04 06 00 D0 01 01 00 CE 45 05 00",
        ),
    ];
    for (m, wire) in table {
        assert_eq!(m.to_bytes(), h(wire), "{m:?}");
        assert_eq!(Message::decode(&h(wire)).unwrap(), m);
        assert_eq!(
            AptFramer::scan(&h(wire)),
            Scan::Frame {
                start: 0,
                end: h(wire).len()
            }
        );
    }
}

#[test]
fn apt_other_messages() {
    assert_eq!(apt::stop(1, true).to_bytes(), h("65 04 01 01 50 01"));
    assert_eq!(apt::req_status(1).to_bytes(), h("90 04 01 00 50 01"));
    assert_eq!(
        apt::move_relative(1, -2).to_bytes(),
        h("48 04 06 00 D0 01 01 00 FE FF FF FF")
    );
    // MOT_MOVE_COMPLETED, long form with a DC status payload (B.4).
    let st = DcStatus {
        channel: 1,
        position: 345_550,
        velocity: -3,
        status: 0x8000_0400,
    };
    let wire = h("64 04 0E 00 81 50 01 00 CE 45 05 00 FD FF 00 00 00 04 00 80");
    let m = Message {
        id: apt::id::MOT_MOVE_COMPLETED,
        dest: 0x01,
        src: 0x50,
        body: Body::Long(st.to_payload()),
    };
    assert_eq!(m.to_bytes(), wire);
    let Body::Long(p) = Message::decode(&wire).unwrap().body else {
        panic!("long message expected")
    };
    assert_eq!(DcStatus::from_payload(&p).unwrap(), st);
}

#[test]
fn apt_hw_info_b5() {
    let info = HwInfo {
        serial: 27_000_123,
        model: "KDC101".into(),
        hw_type: 16,
        firmware: FirmwareVersion {
            major: 3,
            interim: 0,
            minor: 10,
        },
        notes: "DC servo".into(),
        hw_version: 1,
        mod_state: 0,
        channels: 1,
    };
    let p = info.to_payload();
    assert_eq!(p.len(), 84);
    assert_eq!(&p[0..4], &27_000_123u32.to_le_bytes());
    assert_eq!(&p[4..12], b"KDC101\0\0");
    // Firmware stored reversed: minor, interim, major, unused.
    assert_eq!(&p[14..18], &[10, 0, 3, 0]);
    assert_eq!(&p[82..84], &[1, 0]);
    assert_eq!(HwInfo::from_payload(&p).unwrap(), info);
}

#[test]
fn apt_scaling_b8() {
    // B.8: KDC101 + Z8 with 34 554.96 counts/mm -> 772 981.37 per mm/s, 263.844 per mm/s^2.
    let s = Scale::kdc101(34_554.96);
    assert!((s.velocity_per_mm_s - 772_981.37).abs() < 0.01);
    assert!((s.accel_per_mm_s2 - 263.844).abs() < 0.001);
    let s = Scale::kst101(409_600.0);
    assert!((s.velocity_per_mm_s - 21_987_328.0).abs() < 1.0);
    assert!((s.accel_per_mm_s2 - 4506.0).abs() < 1.0);
}

#[test]
fn apt_decode_errors() {
    assert_eq!(
        Message::decode(&h("05 00 00")),
        Err(Error::protocol(
            "APT message shorter than its 6-byte header",
            &h("05 00 00")
        ))
    );
    let short_long = h("53 04 06 00 D0 01 01 00");
    assert_eq!(
        Message::decode(&short_long),
        Err(Error::protocol(
            "APT long message length mismatch",
            &short_long
        ))
    );
    assert_eq!(
        AptFramer::scan(&short_long),
        Scan::Incomplete { discard: 0 }
    );
    // A length beyond any real payload means the stream is out of step.
    assert_eq!(
        AptFramer::scan(&h("00 00 FF FF 80 01")),
        Scan::Incomplete { discard: 1 }
    );
}

fn apt_message() -> impl Strategy<Value = Message> {
    let body = prop_oneof![
        (any::<u8>(), any::<u8>()).prop_map(|(a, b)| Body::Short(a, b)),
        proptest::collection::vec(any::<u8>(), 0..=255).prop_map(Body::Long),
    ];
    (any::<u16>(), 0u8..0x80, any::<u8>(), body).prop_map(|(id, dest, src, body)| Message {
        id,
        dest,
        src,
        body,
    })
}

proptest! {
    #[test]
    fn apt_round_trip(m in apt_message()) {
        let wire = m.to_bytes();
        prop_assert_eq!(AptFramer::scan(&wire), Scan::Frame { start: 0, end: wire.len() });
        prop_assert_eq!(Message::decode(&wire).unwrap(), m);
    }

    #[test]
    fn apt_decode_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..300)) {
        let _ = Message::decode(&bytes);
        let _ = AptFramer::scan(&bytes);
        let _ = DcStatus::from_payload(&bytes);
        let _ = HwInfo::from_payload(&bytes);
    }
}

// --------------------------------------------------------------- Zaber ASCII (docs/protocols.md C)

#[test]
fn zaber_commands_c() {
    // docs/protocols.md C: `"/1 2 move abs 12345\n"`; (1, "home") -> `"/1 home\n"` (we always
    // send the axis, `/1 0 home`, which the protocol defines as the whole device).
    assert_eq!(
        ZCommand::new(1, 2, "move abs 12345").to_bytes(),
        b"/1 2 move abs 12345\n"
    );
    assert_eq!(ZCommand::new(1, 0, "home").to_bytes(), b"/1 0 home\n");
    assert_eq!(ZCommand::new(1, 1, "").to_bytes(), b"/1 1\n");
    assert_eq!(
        ZCommand::parse(b"/1 2 move abs 12345\r\n").unwrap(),
        ZCommand::new(1, 2, "move abs 12345")
    );
}

#[test]
fn zaber_reply_c() {
    // docs/protocols.md C: `@01 0 OK IDLE -- 0`.
    let r = Reply::decode(b"@01 0 OK IDLE -- 0\r\n").unwrap();
    assert_eq!(
        r,
        Reply {
            device: 1,
            axis: 0,
            flag: ReplyFlag::Ok,
            status: AxisStatus::Idle,
            warning: None,
            data: "0".into()
        }
    );
    assert_eq!(r.to_bytes(), b"@01 0 OK IDLE -- 0\r\n");
    let w = Reply::decode(b"@01 1 OK BUSY WR 0\r\n").unwrap();
    assert_eq!(w.status, AxisStatus::Busy);
    let flag = w.warning.unwrap();
    assert_eq!(flag, Warning(*b"WR"));
    assert!(flag.is_warning() && !flag.is_fault() && !flag.is_notice());
    assert!(Warning(*b"FF").is_fault() && Warning(*b"NI").is_notice());
}

#[test]
fn zaber_checksum_and_rejection() {
    // LRC: (sum + cc) & 0xFF == 0 (C [C] zproto).
    let body = b"01 0 OK IDLE -- 0";
    let cc = lrc(body);
    let sum = body.iter().fold(0u8, |s, &b| s.wrapping_add(b));
    assert_eq!(sum.wrapping_add(cc), 0);
    let line = format!("@01 0 OK IDLE -- 0:{cc:02X}\r\n");
    assert_eq!(Reply::decode(line.as_bytes()).unwrap().data, "0");
    let wrong = format!("@01 0 OK IDLE -- 0:{:02X}\r\n", cc.wrapping_add(1));
    assert_eq!(
        Reply::decode(wrong.as_bytes()),
        Err(Error::protocol(
            "Zaber reply checksum mismatch",
            wrong.as_bytes()
        ))
    );
    let cmd = ZCommand::new(1, 1, "move abs x");
    assert_eq!(
        cmd.decode(b"@01 1 RJ IDLE -- BADDATA\r\n"),
        Err(DecodeError::Fatal(Error::Rejected {
            reason: "Zaber rejected \"move abs x\": BADDATA".into()
        }))
    );
    assert_eq!(
        cmd.decode(b"@01 1 RJ BUSY -- AGAIN\r\n"),
        Err(DecodeError::Retry(Error::Busy { attempts: 1 }))
    );
    assert_eq!(
        cmd.decode(b"@02 1 OK IDLE -- 0\r\n"),
        Err(DecodeError::Unrelated)
    );
    assert_eq!(cmd.decode(b"#01 1 info\r\n"), Err(DecodeError::Unrelated));
    assert_eq!(
        ZaberFramer::scan(b"@01 1 OK"),
        Scan::Incomplete { discard: 0 }
    );
}

fn zaber_reply() -> impl Strategy<Value = Reply> {
    (
        0u8..100,
        0u8..10,
        any::<bool>(),
        any::<bool>(),
        proptest::option::of((b'A'..=b'Z', b'A'..=b'Z')),
        "[A-Z0-9]{1,8}( [0-9]{1,6}){0,2}",
    )
        .prop_map(|(device, axis, ok, idle, w, data)| Reply {
            device,
            axis,
            flag: if ok {
                ReplyFlag::Ok
            } else {
                ReplyFlag::Rejected
            },
            status: if idle {
                AxisStatus::Idle
            } else {
                AxisStatus::Busy
            },
            warning: w.map(|(a, b)| Warning([a, b])),
            data,
        })
}

proptest! {
    #[test]
    fn zaber_round_trip(r in zaber_reply(), text in "[a-z]{1,6}( [0-9]{1,6}){0,2}") {
        prop_assert_eq!(Reply::decode(&r.to_bytes()).unwrap(), r);
        let c = ZCommand::new(1, 2, text);
        prop_assert_eq!(ZCommand::parse(&c.to_bytes()).unwrap(), c);
    }

    #[test]
    fn zaber_decode_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..300)) {
        let _ = Reply::decode(&bytes);
        let _ = ZCommand::parse(&bytes);
        let _ = ZaberFramer::scan(&bytes);
        let _ = ZCommand::new(1, 1, "get pos").decode(&bytes);
    }
}

// --------------------------------------------------------------- SPAD frames (docs/protocols.md E)

#[test]
fn spad_frame_layout_16bit_with_footer() {
    // E.4: row-major, u16 per pixel, 16-byte footer with frame_count at offset 4.
    let mut f = Frame::empty();
    f.pixels[0] = 1; // row 0, column 0
    f.pixels[33] = 1023; // row 1, column 1
    f.footer = Some(Footer {
        frame_count: 0x0102_0304,
        scanner_status: 5,
        x: 6,
        y: 7,
        z: 8,
    });
    let mut wire = Vec::new();
    f.encode(&FrameFormat::FULL16, &mut wire);
    assert_eq!(wire.len(), 2048 + 16);
    assert_eq!(&wire[0..2], &[0x01, 0x00]);
    assert_eq!(&wire[66..68], &[0xFF, 0x03]);
    assert_eq!(
        &wire[2048..],
        &h("00 00 00 00 04 03 02 01 05 00 06 00 07 00 08 00")[..]
    );
    assert_eq!(Frame::decode(&FrameFormat::FULL16, &wire).unwrap(), f);
}

#[test]
fn spad_frame_8bit_roi_without_footer() {
    // Disabled rows are omitted (E.4); rows 15 and 16 only: 64 bytes.
    let fmt = FrameFormat {
        packing: Packing::Bits8,
        rows: RowMask::rows(15, 2),
        footer: false,
    };
    assert_eq!(fmt.frame_len(), 64);
    let mut wire = vec![0u8; 64];
    wire[0] = 7; // row 15 column 0
    wire[63] = 200; // row 16 column 31
    let f = Frame::decode(&fmt, &wire).unwrap();
    assert_eq!(f.pixels[15 * 32], 7);
    assert_eq!(f.pixels[16 * 32 + 31], 200);
    assert_eq!(f.pixels.iter().map(|&v| u32::from(v)).sum::<u32>(), 207);
    assert_eq!(f.footer, None);
    let mut back = Vec::new();
    f.encode(&fmt, &mut back);
    assert_eq!(back, wire);
}

#[test]
fn spad_frame_errors() {
    let fmt = FrameFormat::FULL16;
    let short = vec![0u8; 100];
    assert_eq!(
        Frame::decode(&fmt, &short),
        Err(Error::protocol(
            "SPAD frame is 100 bytes, the format needs 2064",
            &short[..32]
        ))
    );
    let mut wire = vec![0u8; 2064];
    wire[1] = 0x04; // 0x0400 = 1024: outside the 10-bit range
    assert_eq!(
        Frame::decode(&fmt, &wire),
        Err(Error::protocol(
            "SPAD 16-bit word above the 10-bit TDC range",
            &wire[..32]
        ))
    );
    let mut hist = Histogram::default();
    assert!(hist.add_raw16(&wire).is_err());
    assert_eq!((hist.photons, hist.total()), (0, 0));
}

#[test]
fn spad_histogram_counts_photons_and_empty_frames() {
    let mut f = Frame::empty();
    f.pixels[5] = 100;
    f.pixels[6] = 0;
    let mut a = Histogram::default();
    a.add(&f);
    a.add(&f);
    assert_eq!(a.photons, 2);
    assert_eq!(a.get(5, 100), 2);
    // Bin 0 counts the frames without a photon: pixel 6 twice, pixel 5 never.
    assert_eq!((a.get(6, 0), a.get(5, 0)), (2, 0));
    assert_eq!(a.total(), 2 * PIXELS as u64);
    assert_eq!(a.pixel(5).len(), TDC_CODES);
    let mut wire = Vec::new();
    f.encode(&FrameFormat::FULL16, &mut wire);
    let mut b = Histogram::default();
    b.add_raw16(&wire).unwrap();
    b.add_raw16(&wire).unwrap();
    assert_eq!(b.photons, a.photons);
    for p in 0..PIXELS {
        assert_eq!(b.pixel(p), a.pixel(p), "pixel {p}");
    }
}

#[test]
fn spad_control_packets() {
    let table = [
        (Control::SetMode(Mode::Timing), "41 50 01 00 01 00 00 00"),
        (Control::SetExposureUs(10), "41 50 02 00 0A 00 00 00"),
        (Control::SetRows(RowMask::ALL), "41 50 03 00 FF FF FF FF"),
        (
            Control::SetFormat {
                packing: Packing::Bits16,
                footer: true,
            },
            "41 50 04 00 10 01 00 00",
        ),
        (Control::Start, "41 50 10 00 00 00 00 00"),
        (Control::Stop, "41 50 11 00 00 00 00 00"),
    ];
    for (c, wire) in table {
        assert_eq!(c.to_bytes().to_vec(), h(wire), "{c:?}");
        assert_eq!(Control::decode(&h(wire)).unwrap(), c);
    }
}

fn spad_format() -> impl Strategy<Value = FrameFormat> {
    (any::<bool>(), any::<u32>(), any::<bool>()).prop_map(|(b16, rows, footer)| FrameFormat {
        packing: if b16 { Packing::Bits16 } else { Packing::Bits8 },
        rows: RowMask(rows),
        footer,
    })
}

proptest! {
    #[test]
    fn spad_round_trip(
        fmt in spad_format(),
        pixels in proptest::collection::vec(0u16..1024, PIXELS),
        count in any::<u32>(),
    ) {
        let mut f = Frame { pixels, footer: fmt.footer.then_some(Footer { frame_count: count, ..Footer::default() }) };
        for r in 0..32 {
            for c in 0..32 {
                let v = &mut f.pixels[r * 32 + c];
                if !fmt.rows.contains(r) { *v = 0 }
                if fmt.packing == Packing::Bits8 { *v &= 0xFF }
            }
        }
        let mut wire = Vec::new();
        f.encode(&fmt, &mut wire);
        prop_assert_eq!(wire.len(), fmt.frame_len());
        prop_assert_eq!(Frame::decode(&fmt, &wire).unwrap(), f);
    }

    #[test]
    fn spad_decode_never_panics(fmt in spad_format(), bytes in proptest::collection::vec(any::<u8>(), 0..2100)) {
        let _ = Frame::decode(&fmt, &bytes);
        let _ = Histogram::default().add_raw16(&bytes);
        let _ = Control::decode(&bytes);
    }
}

// ------------------------------------------------------------------ LMM5 HID (docs/protocols.md D)

#[test]
fn lmm5_commands_d() {
    // docs/protocols.md D: set transmission [0x04, line, i16 BE = 10 x percent]; HID reports start
    // with report ID 0x00.
    let table = [
        (Lmm5Command::SetShutter(true), "01 01", 1),
        (Lmm5Command::GetShutter, "02", 2),
        (
            Lmm5Command::SetTransmission {
                line: 2,
                permille: 500,
            },
            "04 02 01 F4",
            1,
        ),
        (Lmm5Command::GetTransmission { line: 2 }, "05 02", 3),
        (Lmm5Command::FirmwareVersion, "14", 3),
    ];
    for (c, wire, reply_len) in table {
        assert_eq!(c.to_bytes(), h(wire), "{c:?}");
        assert_eq!(c.to_report()[0], 0x00);
        assert_eq!(&c.to_report()[1..], &h(wire)[..]);
        assert_eq!(c.reply_len(), reply_len);
        assert_eq!(Lmm5Command::parse(&h(wire)).unwrap(), c);
    }
    let get = Lmm5Command::GetTransmission { line: 2 };
    // Input reports may be padded; only reply_len bytes count.
    assert_eq!(
        get.decode(&h("05 01 F4 00 00")),
        Ok(Lmm5Reply::Transmission(500))
    );
    assert_eq!(
        get.decode(&h("04 01")),
        Err(Error::protocol(
            "LMM5 reply to command 0x05 must be 3 bytes echoing it",
            &h("04 01")
        ))
    );
    assert_eq!(
        Lmm5Command::FirmwareVersion.decode(&reply_bytes(
            &Lmm5Command::FirmwareVersion,
            &Lmm5Reply::Firmware(1, 30)
        )),
        Ok(Lmm5Reply::Firmware(1, 30))
    );
}

proptest! {
    #[test]
    fn lmm5_decode_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..70)) {
        let _ = Lmm5Command::parse(&bytes);
        let _ = Lmm5Command::GetShutter.decode(&bytes);
        let _ = Lmm5Command::GetTransmission { line: 0 }.decode(&bytes);
    }

    #[test]
    fn lmm5_round_trip(line in any::<u8>(), permille in any::<i16>()) {
        let c = Lmm5Command::SetTransmission { line, permille };
        prop_assert_eq!(Lmm5Command::parse(&c.to_bytes()).unwrap(), c);
        let g = Lmm5Command::GetTransmission { line };
        prop_assert_eq!(g.decode(&reply_bytes(&g, &Lmm5Reply::Transmission(permille))).unwrap(), Lmm5Reply::Transmission(permille));
    }
}
