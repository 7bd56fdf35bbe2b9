//! Interbus framer, telegram decoder and reply decoders must not panic on any bytes, and a
//! decoded telegram must re-encode to a frame that decodes to itself.
#![no_main]
use allphotons_drivers::codec::interbus::{InterbusFramer, ReadRegister, Telegram, WriteRegister};
use allphotons_drivers::codec::{Command, Framer};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = InterbusFramer::scan(data);
    if let Ok(t) = Telegram::decode(data) {
        assert_eq!(Telegram::decode(&t.to_bytes()).unwrap(), t);
    }
    let _ = ReadRegister { module: 0x0F, host: 0xA2, register: 0x66 }.decode(data);
    let _ = WriteRegister { module: 0x0F, host: 0xA2, register: 0x30, data: vec![3] }.decode(data);
});
