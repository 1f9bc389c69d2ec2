//! `.npy` files (depth maps, matches).
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = la3d_formats::npy::read_npy(data);
});
