//! Zaber reply and command parsers must not panic on any bytes.
#![no_main]
use allphotons_drivers::codec::zaber::{Reply, ZCommand, ZaberFramer};
use allphotons_drivers::codec::{Command, Framer};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = ZaberFramer::scan(data);
    let _ = Reply::decode(data);
    let _ = ZCommand::parse(data);
    let _ = ZCommand::new(1, 1, "get pos").decode(data);
});
