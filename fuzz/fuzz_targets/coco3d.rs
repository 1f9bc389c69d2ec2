//! COCO3D / Omni3D ground truth and prediction files (`la3d eval`'s inputs).
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = la3d_formats::coco3d::parse_coco3d("gt.json", data);
    let _ = la3d_formats::coco3d::parse_predictions("pred.json", data);
});
