//! The artifacts' side JSON files: cam_params.json and <id>.elevation.json.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| la3d_fuzz::side_json(data));
