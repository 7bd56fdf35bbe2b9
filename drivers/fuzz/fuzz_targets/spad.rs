//! SPAD frame, histogram and control decoders must not panic; the first byte picks a format.
#![no_main]
use allphotons_drivers::codec::spad::{Control, Frame, FrameFormat, Histogram, Packing, RowMask};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&sel, rest)) = data.split_first() else { return };
    let fmt = FrameFormat {
        packing: if sel & 1 == 0 { Packing::Bits8 } else { Packing::Bits16 },
        rows: RowMask(u32::from(sel).wrapping_mul(0x0101_0101)),
        footer: sel & 2 != 0,
    };
    let _ = Frame::decode(&fmt, rest);
    let _ = Histogram::default().add_raw16(rest);
    let _ = Control::decode(rest);
});
