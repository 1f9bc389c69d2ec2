//! An annotator's review change, and the box it carries checked and edited.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| la3d_fuzz::review_change(data));
