//! GLB / glTF and OBJ decoding on files the tests build themselves.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use base64::Engine;
use la3d_geometry::frames::similarity;
use la3d_geometry::mesh::{mesh_from_gltf, mesh_from_obj, no_external_resources, MeshError};
use la3d_geometry::raster::{render, RenderOptions};
use la3d_geometry::sampling::sample_surface;
use la3d_geometry::{PinholeCamera, Point3, Rotation3, Vector3};
use serde_json::json;

fn f32_bytes(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

fn png_2x2() -> Vec<u8> {
    // Top row red and green, bottom row blue and white.
    let img = image::RgbaImage::from_raw(
        2,
        2,
        vec![
            255, 0, 0, 255, 0, 255, 0, 255, 0, 0, 255, 255, 255, 255, 255, 255,
        ],
    )
    .unwrap();
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

/// A textured, vertex-coloured unit quad in the z = 0 plane under a two-node hierarchy
/// (parent translated by +1 in x, child scaled by 2). Returns (json, binary buffer).
fn quad_gltf(index_override: Option<u16>) -> (serde_json::Value, Vec<u8>) {
    let positions = f32_bytes(&[
        -0.5, -0.5, 0.0, 0.5, -0.5, 0.0, 0.5, 0.5, 0.0, -0.5, 0.5, 0.0,
    ]);
    let colors = f32_bytes(&[1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]);
    let uvs = f32_bytes(&[0.25, 0.25, 0.25, 0.25, 0.25, 0.25, 0.25, 0.25]);
    let last = index_override.unwrap_or(3);
    let indices: Vec<u8> = [0u16, 1, 2, 0, 2, last]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let png = png_2x2();
    let mut bin = Vec::new();
    let mut views = Vec::new();
    for part in [&positions, &colors, &uvs, &indices, &png] {
        while !bin.len().is_multiple_of(4) {
            bin.push(0);
        }
        views.push(json!({"buffer": 0, "byteOffset": bin.len(), "byteLength": part.len()}));
        bin.extend_from_slice(part);
    }
    let doc = json!({
        "asset": {"version": "2.0"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"children": [1], "translation": [1.0, 0.0, 0.0]}, {"mesh": 0, "scale": [2.0, 2.0, 2.0]}],
        "meshes": [{"name": "quad", "primitives": [{
            "attributes": {"POSITION": 0, "COLOR_0": 1, "TEXCOORD_0": 2},
            "indices": 3, "material": 0}]}],
        "materials": [{"pbrMetallicRoughness": {"baseColorFactor": [1.0, 1.0, 1.0, 1.0], "baseColorTexture": {"index": 0}}}],
        "textures": [{"source": 0}],
        "images": [{"bufferView": 4, "mimeType": "image/png"}],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": 4, "type": "VEC3", "min": [-0.5, -0.5, 0.0], "max": [0.5, 0.5, 0.0]},
            {"bufferView": 1, "componentType": 5126, "count": 4, "type": "VEC3"},
            {"bufferView": 2, "componentType": 5126, "count": 4, "type": "VEC2"},
            {"bufferView": 3, "componentType": 5123, "count": 6, "type": "SCALAR"}
        ],
        "bufferViews": views,
        "buffers": [{"byteLength": bin.len()}]
    });
    (doc, bin)
}

fn glb(doc: &serde_json::Value, bin: &[u8]) -> Vec<u8> {
    let mut json = serde_json::to_vec(doc).unwrap();
    while !json.len().is_multiple_of(4) {
        json.push(b' ');
    }
    let mut bin = bin.to_vec();
    while !bin.len().is_multiple_of(4) {
        bin.push(0);
    }
    let total = 12 + 8 + json.len() + 8 + bin.len();
    let mut out = Vec::new();
    out.extend_from_slice(b"glTF");
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(json.len() as u32).to_le_bytes());
    out.extend_from_slice(&0x4E4F_534Au32.to_le_bytes());
    out.extend_from_slice(&json);
    out.extend_from_slice(&(bin.len() as u32).to_le_bytes());
    out.extend_from_slice(&0x004E_4942u32.to_le_bytes());
    out.extend_from_slice(&bin);
    out
}

fn check_quad(mesh: &la3d_geometry::mesh::TriangleMesh) {
    assert_eq!(mesh.triangles.len(), 2);
    // Child scale 2, then parent translation +1 in x.
    assert_eq!(mesh.positions[0], Point3::new(0.0, -1.0, 0.0));
    assert_eq!(mesh.positions[2], Point3::new(2.0, 1.0, 0.0));
    assert!((mesh.surface_area() - 4.0).abs() < 1e-12);
    let tex = mesh.materials[0].base_color_texture.as_ref().unwrap();
    assert_eq!((tex.width, tex.height), (2, 2));
    assert_eq!(&tex.rgba[..4], &[255, 0, 0, 255]);
    assert_eq!(mesh.colors.as_ref().unwrap().len(), 4);
    assert_eq!(mesh.uvs.as_ref().unwrap()[0], [0.25, 0.25]);
}

#[test]
fn glb_with_hierarchy_colours_and_texture() {
    let (doc, bin) = quad_gltf(None);
    let mesh = mesh_from_gltf(&glb(&doc, &bin), &no_external_resources).unwrap();
    check_quad(&mesh);
    // Rendered head-on, every pixel takes the texel at uv (0.25, 0.25): red.
    let cam = PinholeCamera::new(100.0, 100.0, 49.5, 49.5, 100, 100).unwrap();
    let pose = similarity(1.0, Rotation3::identity(), Vector3::new(-1.0, 0.0, 5.0));
    let r = render(&mesh, &cam, &pose, &RenderOptions::default());
    assert!(r.covered_pixels() > 1000);
    let rgb = r.rgb.as_ref().unwrap();
    for (c, m) in rgb.iter().zip(&r.mask) {
        if *m {
            assert_eq!(*c, [255, 0, 0]);
        }
    }
    let samples = sample_surface(&mesh, 1000, 1);
    assert!(samples
        .iter()
        .all(|s| s.point.z == 0.0 && (0.0..=2.0).contains(&s.point.x)));
}

#[test]
fn gltf_json_with_data_uri_and_with_external_buffer() {
    let (mut doc, bin) = quad_gltf(None);
    let encoded = base64::engine::general_purpose::STANDARD.encode(&bin);
    doc["buffers"][0]["uri"] = json!(format!("data:application/octet-stream;base64,{encoded}"));
    let mesh = mesh_from_gltf(&serde_json::to_vec(&doc).unwrap(), &no_external_resources).unwrap();
    check_quad(&mesh);

    doc["buffers"][0]["uri"] = json!("quad.bin");
    let text = serde_json::to_vec(&doc).unwrap();
    let resolver = |uri: &str| -> Result<Vec<u8>, la3d_geometry::mesh::ResolveError> {
        if uri == "quad.bin" {
            Ok(bin.clone())
        } else {
            Err(format!("no such file {uri}").into())
        }
    };
    check_quad(&mesh_from_gltf(&text, &resolver).unwrap());
    let err = mesh_from_gltf(&text, &no_external_resources).unwrap_err();
    assert!(
        matches!(err, MeshError::Resource { ref uri, .. } if uri == "quad.bin"),
        "{err}"
    );
}

#[test]
fn broken_gltf_files_give_clear_errors() {
    let (doc, bin) = quad_gltf(None);
    let good = glb(&doc, &bin);
    let truncated = &good[..good.len() / 2];
    assert!(matches!(
        mesh_from_gltf(truncated, &no_external_resources),
        Err(MeshError::Gltf(_))
    ));
    assert!(matches!(
        mesh_from_gltf(b"not a mesh", &no_external_resources),
        Err(MeshError::Gltf(_))
    ));
    let (doc, bin) = quad_gltf(Some(9));
    let err = mesh_from_gltf(&glb(&doc, &bin), &no_external_resources).unwrap_err();
    let text = err.to_string();
    assert!(text.contains("quad") && text.contains("vertex 9"), "{text}");
    let (mut doc, bin) = quad_gltf(None);
    doc["images"][0]["bufferView"] = json!(0);
    let err = mesh_from_gltf(&glb(&doc, &bin), &no_external_resources).unwrap_err();
    assert!(matches!(err, MeshError::Image { index: 0, .. }), "{err}");
}

const OBJ: &str = "\
mtllib parts.mtl
v 0 0 0 1 0 0
v 1 0 0 1 0 0
v 1 1 0 1 0 0
v 0 1 0 1 0 0
v 0 0 1 0 1 0
usemtl red
f 1 2 3 4
usemtl green
f 1 2 5
";

const MTL: &str = "\
newmtl red
Kd 0.8 0.1 0.1
newmtl green
Kd 0.1 0.7 0.2
";

#[test]
fn obj_with_mtl_colours_and_vertex_colours() {
    let resolver = |name: &str| -> Result<Vec<u8>, la3d_geometry::mesh::ResolveError> {
        if name.ends_with("parts.mtl") {
            Ok(MTL.as_bytes().to_vec())
        } else {
            Err(format!("no such file {name}").into())
        }
    };
    let mesh = mesh_from_obj(OBJ.as_bytes(), &resolver).unwrap();
    assert_eq!(mesh.triangles.len(), 3, "the quad is triangulated");
    assert!((mesh.surface_area() - 1.5).abs() < 1e-12);
    let colors: Vec<[f32; 4]> = mesh
        .triangle_materials
        .iter()
        .map(|&m| mesh.materials[m as usize].base_color)
        .collect();
    assert!(colors.contains(&[0.8, 0.1, 0.1, 1.0]));
    assert!(colors.contains(&[0.1, 0.7, 0.2, 1.0]));
    assert!(mesh.colors.is_some());
    // Without its MTL the geometry still loads, with the default material.
    let bare = mesh_from_obj(OBJ.as_bytes(), &no_external_resources).unwrap();
    assert_eq!(bare.triangles.len(), 3);
}

#[test]
fn broken_obj_files_give_clear_errors() {
    let bad_index = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 7\n";
    assert!(mesh_from_obj(bad_index.as_bytes(), &no_external_resources).is_err());
    let empty = "# nothing\n";
    assert_eq!(
        mesh_from_obj(empty.as_bytes(), &no_external_resources),
        Err(MeshError::NoTriangles)
    );
    let garbage = "v 0 zero 0\nf 1 1 1\n";
    assert!(matches!(
        mesh_from_obj(garbage.as_bytes(), &no_external_resources),
        Err(MeshError::Obj(_))
    ));
}

/// gltf-json 1.4 indexes a primitive's POSITION accessor before checking that it exists
/// (the `gltf` fuzz target's crash, kept in fuzz/regressions/gltf/): such a file is a named
/// error, not a panic.
#[test]
fn a_primitive_naming_a_missing_accessor_is_an_error() {
    let json = br#"{"asset": {"version": "2.0"}, "accessors": [],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 5}}]}]}"#;
    let e = la3d_geometry::mesh::mesh_from_gltf(json, &la3d_geometry::mesh::no_external_resources)
        .unwrap_err()
        .to_string();
    assert!(e.contains("POSITION") && e.contains("accessor 5"), "{e}");
}

/// tobj 4.0 unwraps an MTL colour line of fewer than three numbers (the `obj` fuzz
/// target's crash, kept in fuzz/regressions/obj/): the library is refused and the mesh
/// keeps its default material, as with an unreadable library.
#[test]
fn an_mtl_colour_line_of_two_numbers_is_not_a_panic() {
    let obj = b"mtllib a.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl m\nf 1 2 3\n";
    let mtl = |_: &str| -> Result<Vec<u8>, la3d_geometry::mesh::ResolveError> {
        Ok(b"newmtl m\nKe 1 2\n".to_vec())
    };
    let mesh = la3d_geometry::mesh::mesh_from_obj(obj, &mtl).unwrap();
    assert_eq!(mesh.triangles.len(), 1);
}
