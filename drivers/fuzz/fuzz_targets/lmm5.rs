//! LMM5 command parser and reply decoders must not panic on any bytes.
#![no_main]
use allphotons_drivers::codec::lmm5::Lmm5Command;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = Lmm5Command::parse(data);
    for c in [
        Lmm5Command::GetShutter,
        Lmm5Command::GetTransmission { line: 0 },
        Lmm5Command::FirmwareVersion,
    ] {
        let _ = c.decode(data);
    }
});
