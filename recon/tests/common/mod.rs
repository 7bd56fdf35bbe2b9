//! The project's own Monte Carlo measurement folders (`sim-devices/data`, made by the slab
//! Monte Carlo of `sim-devices`, which shares nothing with the fitted diffusion models), read as
//! plain `.npy` bytes: the recon crate does no I/O and does not depend on sim-devices.

#![allow(dead_code)] // each test file uses its own part

/// The "A"-mask slab's histogram (2 x 8 mm slab, mask 8 mm deep; 1e7 counts).
pub const A_HIST: &[u8] = include_bytes!("../../../sim-devices/data/slab2x8-a/histogram.npy");
/// Its mask (1 = clear).
pub const A_MASK: &[u8] = include_bytes!("../../../sim-devices/data/slab2x8-a/mask.npy");
/// The clear slab's histogram.
pub const CLEAR_HIST: &[u8] =
    include_bytes!("../../../sim-devices/data/slab2x8-clear/histogram.npy");

/// The data of a little-endian float64 `.npy` (format 1.0 header).
pub fn plane(bytes: &[u8]) -> Vec<f64> {
    let header = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    bytes[10 + header..]
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

/// A float64 `.npy` of shape (32, 32, 64) = (y, x, t), as recon's `[t][y][x]`.
pub fn cube(bytes: &[u8]) -> Vec<f64> {
    let (ny, nx, nt) = (32, 32, 64);
    let v = plane(bytes);
    assert_eq!(v.len(), ny * nx * nt, "a 32 x 32 x 64 histogram");
    let mut out = vec![0.0; v.len()];
    for y in 0..ny {
        for x in 0..nx {
            for t in 0..nt {
                out[t * ny * nx + y * nx + x] = v[(y * nx + x) * nt + t];
            }
        }
    }
    out
}
