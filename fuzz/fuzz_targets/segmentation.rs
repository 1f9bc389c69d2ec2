//! One segmentation (polygons, uncompressed or compressed RLE) decoded and rasterised at a
//! size from the input, as the pipeline does.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| la3d_fuzz::segmentation(data));
