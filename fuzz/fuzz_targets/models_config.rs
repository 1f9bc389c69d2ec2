//! The models file (TOML): every backend's section, and where an error is placed.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| la3d_fuzz::models_config(data));
