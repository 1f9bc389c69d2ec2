//! `.npy` files (depth maps, matches).
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| la3d_fuzz::npy(data));
