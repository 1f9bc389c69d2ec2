//! Omni3D-style box files, both forms.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = la3d_formats::boxes::parse_box_file("boxes.json", data, &|id| Ok(format!("{id}.jpg")));
});
