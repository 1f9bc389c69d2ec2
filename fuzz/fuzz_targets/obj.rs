//! OBJ meshes, with an MTL that is the input again.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| la3d_fuzz::obj(data));
