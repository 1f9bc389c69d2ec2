//! OBJ meshes, with an MTL that is the input again.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let mtl = |_: &str| -> Result<Vec<u8>, String> { Ok(data.to_vec()) };
    let _ = la3d_geometry::mesh::mesh_from_obj(data, &mtl);
});
