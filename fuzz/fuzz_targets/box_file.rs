//! Omni3D-style box files, both forms.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| la3d_fuzz::box_file(data));
