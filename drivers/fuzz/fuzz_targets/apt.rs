//! APT framer and message/payload decoders must not panic; decoded messages round-trip.
#![no_main]
use allphotons_drivers::codec::apt::{AptFramer, DcStatus, HwInfo, Message};
use allphotons_drivers::codec::Framer;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = AptFramer::scan(data);
    if let Ok(m) = Message::decode(data) {
        assert_eq!(Message::decode(&m.to_bytes()).unwrap(), m);
    }
    let _ = DcStatus::from_payload(data);
    let _ = HwInfo::from_payload(data);
});
