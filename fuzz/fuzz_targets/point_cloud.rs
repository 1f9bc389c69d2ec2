//! The review page's point cloud (LA3DPTS1), decoded and encoded back.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| la3d_fuzz::point_cloud(data));
