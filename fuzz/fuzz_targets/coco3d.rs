//! COCO3D / Omni3D ground truth and prediction files (`la3d eval`'s inputs).
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| la3d_fuzz::coco3d(data));
