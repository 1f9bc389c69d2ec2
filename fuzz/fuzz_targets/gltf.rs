//! GLB and glTF meshes (artifacts and image-to-3D answers), no external files.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = la3d_geometry::mesh::mesh_from_gltf(data, &la3d_geometry::mesh::no_external_resources);
});
