//! COCO instances files: parsing, and each annotation's segmentation decoded at its
//! image's size, as submission does.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| la3d_fuzz::coco_instances(data));
