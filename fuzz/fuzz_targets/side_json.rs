//! The artifacts' side JSON files: cam_params.json and <id>.elevation.json.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = la3d_pipeline::artifacts::parse_camera("cam_params.json", data);
    let _ = la3d_pipeline::artifacts::parse_elevation("1.elevation.json", data);
});
