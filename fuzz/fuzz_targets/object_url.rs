//! Object-store URLs of submissions, and file names joined under a bucket's folder.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| la3d_fuzz::object_url(data));
