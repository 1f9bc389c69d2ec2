//! GLB and glTF meshes (artifacts and image-to-3D answers), no external files.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| la3d_fuzz::gltf(data));
