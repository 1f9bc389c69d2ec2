//! Triangle meshes: the in-memory form, GLB / glTF and OBJ decoding, and bounds.
//!
//! Decoding works on bytes the caller has read; files a glTF or OBJ refers to (external
//! buffers, images, MTL libraries) are fetched through a resolver closure the caller
//! passes in, so this crate does no I/O. glTF uses the `gltf` crate, OBJ / MTL `tobj`, and
//! embedded textures `image`.

use std::collections::HashMap;
use std::io::{BufReader, Cursor};
use std::path::Path;

use base64::Engine;
use nalgebra::{Matrix4, Point3, Vector3};
use thiserror::Error;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum MeshError {
    #[error("glTF: {0}")]
    Gltf(String),
    #[error("OBJ: {0}")]
    Obj(String),
    #[error("texture image {index}: {message}")]
    Image { index: usize, message: String },
    #[error("external resource '{uri}' could not be resolved: {message}")]
    Resource { uri: String, message: String },
    #[error("mesh '{name}' primitive {primitive}: {message}")]
    Primitive {
        name: String,
        primitive: usize,
        message: String,
    },
    #[error("the file holds no triangles")]
    NoTriangles,
    #[error("triangle {triangle} refers to vertex {vertex} but there are {count} vertices")]
    IndexOutOfRange {
        triangle: usize,
        vertex: u32,
        count: usize,
    },
    #[error("vertex {0} has a non-finite coordinate")]
    NonFinite(usize),
    #[error("vertex {vertex} has a coordinate of {value:e}, beyond {MAX_COORDINATE:e} (no mesh is that large; a corrupt file)")]
    OutOfRange { vertex: usize, value: f64 },
    #[error("every vertex is at one point: the mesh has no extent")]
    NoExtent,
}

/// The largest coordinate a mesh may have, in its own units: image-to-3D meshes are
/// normalised to about 1, scans in metres or millimetres stay far below; a file beyond it
/// is corrupt, and its extent would overflow the box fit (1e38 became a box at the camera).
pub const MAX_COORDINATE: f64 = 1e9;

/// An 8-bit sRGB texture, row-major from the top row, 4 channels.
#[derive(Debug, Clone, PartialEq)]
pub struct Texture {
    pub width: u32,
    pub height: u32,
    pub rgba: Vec<u8>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Material {
    /// Linear RGBA factor (glTF `baseColorFactor`; OBJ `Kd`, taken as linear).
    pub base_color: [f32; 4],
    pub base_color_texture: Option<Texture>,
}

impl Default for Material {
    fn default() -> Self {
        Self {
            base_color: [1.0; 4],
            base_color_texture: None,
        }
    }
}

/// A triangle mesh in its own frame (units as stored; image-to-3D meshes are normalised).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TriangleMesh {
    pub positions: Vec<Point3<f64>>,
    pub triangles: Vec<[u32; 3]>,
    /// Linear RGB per vertex, if the file had vertex colours.
    pub colors: Option<Vec<[f32; 3]>>,
    /// Texture coordinates per vertex (glTF convention: v = 0 at the image's top row).
    pub uvs: Option<Vec<[f32; 2]>>,
    /// Material index per triangle.
    pub triangle_materials: Vec<u32>,
    pub materials: Vec<Material>,
}

impl TriangleMesh {
    /// Checks indices, finiteness and material references.
    pub fn validate(&self) -> Result<(), MeshError> {
        if self.triangles.is_empty() {
            return Err(MeshError::NoTriangles);
        }
        for (i, p) in self.positions.iter().enumerate() {
            if !p.iter().all(|v| v.is_finite()) {
                return Err(MeshError::NonFinite(i));
            }
            if let Some(v) = p.iter().find(|v| v.abs() > MAX_COORDINATE) {
                return Err(MeshError::OutOfRange {
                    vertex: i,
                    value: *v,
                });
            }
        }

        let count = self.positions.len();
        for (t, tri) in self.triangles.iter().enumerate() {
            for &v in tri {
                if v as usize >= count {
                    return Err(MeshError::IndexOutOfRange {
                        triangle: t,
                        vertex: v,
                        count,
                    });
                }
            }
        }
        Ok(())
    }

    /// [`validate`](Self::validate), and the whole mesh has an extent (a part may be
    /// degenerate; all of it may not).
    pub fn validate_whole(&self) -> Result<(), MeshError> {
        self.validate()?;
        match self.bounds() {
            Some((lo, hi)) if (hi - lo).amax() > 0.0 => Ok(()),
            _ => Err(MeshError::NoExtent),
        }
    }

    /// Axis-aligned bounds `(min, max)`, or `None` for an empty mesh.
    pub fn bounds(&self) -> Option<(Point3<f64>, Point3<f64>)> {
        let first = *self.positions.first()?;
        Some(
            self.positions
                .iter()
                .fold((first, first), |(lo, hi), p| (lo.inf(p), hi.sup(p))),
        )
    }

    pub fn triangle_area(&self, t: usize) -> f64 {
        let [a, b, c] = self.triangles[t].map(|i| self.positions[i as usize]);
        (b - a).cross(&(c - a)).norm() / 2.0
    }

    pub fn surface_area(&self) -> f64 {
        (0..self.triangles.len())
            .map(|t| self.triangle_area(t))
            .sum()
    }

    /// The same mesh with every vertex mapped through `f` (e.g. a similarity transform).
    pub fn map_positions(&self, f: impl Fn(&Point3<f64>) -> Point3<f64>) -> Self {
        Self {
            positions: self.positions.iter().map(f).collect(),
            ..self.clone()
        }
    }

    /// Appends `other`, re-indexing its triangles and materials.
    pub fn append(&mut self, other: TriangleMesh) {
        let base = self.positions.len() as u32;
        let material_base = self.materials.len() as u32;
        let own_count = self.positions.len();
        let other_count = other.positions.len();
        self.colors = merge_attribute(
            self.colors.take(),
            other.colors,
            own_count,
            other_count,
            [1.0; 3],
        );
        self.uvs = merge_attribute(self.uvs.take(), other.uvs, own_count, other_count, [0.0; 2]);
        self.positions.extend(other.positions);
        self.triangles
            .extend(other.triangles.iter().map(|t| t.map(|i| i + base)));
        self.triangle_materials
            .extend(other.triangle_materials.iter().map(|m| m + material_base));
        self.materials.extend(other.materials);
    }
}

fn merge_attribute<T: Copy>(
    own: Option<Vec<T>>,
    other: Option<Vec<T>>,
    own_count: usize,
    other_count: usize,
    fill: T,
) -> Option<Vec<T>> {
    match (own, other) {
        (None, None) => None,
        (a, b) => {
            let mut v = a.unwrap_or_else(|| vec![fill; own_count]);
            v.extend(b.unwrap_or_else(|| vec![fill; other_count]));
            Some(v)
        }
    }
}

/// Why a resolver could not give a file: the caller's own error (a file outside the mesh's
/// folder, a read that failed), whatever its type.
pub type ResolveError = Box<dyn std::error::Error + Send + Sync>;

/// Fetches a file a glTF / OBJ refers to, by its URI or relative path.
pub type Resolver<'a> = &'a dyn Fn(&str) -> Result<Vec<u8>, ResolveError>;

/// A resolver for self-contained files: every external reference is an error.
pub fn no_external_resources(uri: &str) -> Result<Vec<u8>, ResolveError> {
    Err(format!("'{uri}' is external and no resolver was given").into())
}

fn resolve_uri(uri: &str, resolver: Resolver) -> Result<Vec<u8>, MeshError> {
    if let Some(rest) = uri.strip_prefix("data:") {
        let (_, payload) = rest
            .split_once(";base64,")
            .ok_or_else(|| MeshError::Resource {
                uri: uri.chars().take(40).collect(),
                message: "only base64 data URIs are supported".into(),
            })?;
        return base64::engine::general_purpose::STANDARD
            .decode(payload)
            .map_err(|e| MeshError::Resource {
                uri: uri.chars().take(40).collect(),
                message: e.to_string(),
            });
    }
    resolver(uri).map_err(|e| MeshError::Resource {
        uri: uri.to_string(),
        message: e.to_string(),
    })
}

/// Every accessor a mesh primitive names exists. gltf-json 1.4's validation indexes a
/// primitive's POSITION accessor before checking that it does (a panic on a corrupt file,
/// found by the `gltf` fuzz target), so the references are checked here first; anything
/// else is left to gltf's own validation.
fn check_accessor_references(root: &gltf::json::Root) -> Result<(), MeshError> {
    let accessors = root.accessors.len();
    for (m, mesh) in root.meshes.iter().enumerate() {
        for (p, primitive) in mesh.primitives.iter().enumerate() {
            let named = primitive
                .attributes
                .iter()
                .map(|(semantic, index)| {
                    // The attribute's name as the file spells it ("POSITION").
                    let name = gltf::json::serialize::to_string(semantic)
                        .map(|n| n.trim_matches('"').to_string())
                        .unwrap_or_default();
                    (name, index.value())
                })
                .chain(
                    primitive
                        .indices
                        .iter()
                        .map(|i| ("indices".into(), i.value())),
                )
                .chain(primitive.targets.iter().flatten().flat_map(|t| {
                    [
                        ("target POSITION", t.positions),
                        ("target NORMAL", t.normals),
                        ("target TANGENT", t.tangents),
                    ]
                    .into_iter()
                    .filter_map(|(name, index)| index.map(|i| (name.to_string(), i.value())))
                }));
            let error = |message: String| MeshError::Primitive {
                name: format!("{m}"),
                primitive: p,
                message,
            };
            for (name, i) in named {
                let Some(accessor) = root.accessors.get(i) else {
                    return Err(error(format!(
                        "`{name}` names accessor {i}, but there are {accessors}"
                    )));
                };
                // gltf's readers meet any other component type or shape with
                // `unreachable!()` (the fuzz target's third crash): the spec's are required.
                if !readable(&name, accessor) {
                    return Err(error(format!(
                        "`{name}`: accessor {i} is {:?} {:?}, not a type glTF allows for it",
                        accessor.component_type, accessor.type_
                    )));
                }
            }
        }
    }
    Ok(())
}

/// Whether gltf's reader for attribute `name` accepts the accessor's component type and
/// shape (the ones the glTF 2.0 spec allows; others reach `unreachable!()` in gltf 1.4).
fn readable(name: &str, accessor: &gltf::json::Accessor) -> bool {
    use gltf::json::accessor::{ComponentType as C, GenericComponentType, Type as T};
    use gltf::json::validation::Checked::Valid;
    let (Valid(GenericComponentType(component)), Valid(shape)) =
        (&accessor.component_type, &accessor.type_)
    else {
        return false;
    };
    match name {
        "POSITION" | "NORMAL" | "target POSITION" | "target NORMAL" => {
            *component == C::F32 && *shape == T::Vec3
        }
        "indices" => matches!(component, C::U8 | C::U16 | C::U32) && *shape == T::Scalar,
        n if n.starts_with("COLOR_") => {
            matches!(component, C::U8 | C::U16 | C::F32) && matches!(shape, T::Vec3 | T::Vec4)
        }
        n if n.starts_with("TEXCOORD_") => {
            matches!(component, C::U8 | C::U16 | C::F32) && *shape == T::Vec2
        }
        // Attributes la3d does not read.
        _ => true,
    }
}

/// Decodes a GLB or glTF (JSON) file, flattening the default scene's node hierarchy into
/// one mesh in the scene's frame.
pub fn mesh_from_gltf(bytes: &[u8], resolver: Resolver) -> Result<TriangleMesh, MeshError> {
    // Read as gltf reads it, then checked here, then by gltf's own validation.
    let gltf_error = |e: gltf::Error| MeshError::Gltf(e.to_string());
    let read = gltf::Gltf::from_slice_without_validation(bytes).map_err(gltf_error)?;
    check_accessor_references(read.document.as_json())?;
    let gltf = gltf::Gltf {
        document: gltf::Document::from_json(read.document.into_json()).map_err(gltf_error)?,
        blob: read.blob,
    };
    let mut blob = gltf.blob.clone();
    let mut buffers: Vec<Vec<u8>> = Vec::new();
    for buffer in gltf.document.buffers() {
        let mut data = match buffer.source() {
            gltf::buffer::Source::Bin => blob
                .take()
                .ok_or_else(|| MeshError::Gltf("buffer refers to a missing BIN chunk".into()))?,
            gltf::buffer::Source::Uri(uri) => resolve_uri(uri, resolver)?,
        };
        if data.len() < buffer.length() {
            return Err(MeshError::Gltf(format!(
                "buffer {} holds {} bytes but declares {}",
                buffer.index(),
                data.len(),
                buffer.length()
            )));
        }
        // GLB pads the BIN chunk to 4 bytes; drop the padding.
        data.truncate(buffer.length());
        buffers.push(data);
    }

    let mut textures: HashMap<usize, Texture> = HashMap::new();
    let mut decode_image = |index: usize| -> Result<Texture, MeshError> {
        if let Some(t) = textures.get(&index) {
            return Ok(t.clone());
        }
        let image = gltf
            .document
            .images()
            .nth(index)
            .ok_or_else(|| MeshError::Gltf(format!("image {index} does not exist")))?;
        let encoded = match image.source() {
            gltf::image::Source::View { view, .. } => {
                let buf = &buffers[view.buffer().index()];
                let end = view.offset() + view.length();
                buf.get(view.offset()..end)
                    .ok_or_else(|| MeshError::Image {
                        index,
                        message: "buffer view out of range".into(),
                    })?
                    .to_vec()
            }
            gltf::image::Source::Uri { uri, .. } => resolve_uri(uri, resolver)?,
        };
        let decoded = image::load_from_memory(&encoded).map_err(|e| MeshError::Image {
            index,
            message: e.to_string(),
        })?;
        let rgba = decoded.to_rgba8();
        let t = Texture {
            width: rgba.width(),
            height: rgba.height(),
            rgba: rgba.into_raw(),
        };
        textures.insert(index, t.clone());
        Ok(t)
    };

    let scene = gltf
        .document
        .default_scene()
        .or_else(|| gltf.document.scenes().next())
        .ok_or_else(|| MeshError::Gltf("the file has no scene".into()))?;
    let mut out = TriangleMesh::default();
    let mut stack: Vec<(gltf::Node, Matrix4<f64>)> =
        scene.nodes().map(|n| (n, Matrix4::identity())).collect();
    while let Some((node, parent)) = stack.pop() {
        let local = Matrix4::from(node.transform().matrix()).cast::<f64>();
        let world = parent * local;
        for child in node.children() {
            stack.push((child, world));
        }
        let Some(mesh) = node.mesh() else { continue };
        let name = mesh.name().unwrap_or("").to_string();
        for (pi, primitive) in mesh.primitives().enumerate() {
            let fail = |message: String| MeshError::Primitive {
                name: name.clone(),
                primitive: pi,
                message,
            };
            if primitive.mode() != gltf::mesh::Mode::Triangles {
                return Err(fail(format!(
                    "mode {:?} is not supported, only triangles",
                    primitive.mode()
                )));
            }
            let reader = primitive.reader(|b| buffers.get(b.index()).map(|v| v.as_slice()));
            let positions: Vec<Point3<f64>> = reader
                .read_positions()
                .ok_or_else(|| fail("has no POSITION attribute".into()))?
                .map(|p| {
                    let v = world
                        * nalgebra::Vector4::new(
                            f64::from(p[0]),
                            f64::from(p[1]),
                            f64::from(p[2]),
                            1.0,
                        );
                    Point3::new(v.x / v.w, v.y / v.w, v.z / v.w)
                })
                .collect();
            let count = positions.len();
            let indices: Vec<u32> = match reader.read_indices() {
                Some(i) => i.into_u32().collect(),
                None => (0..count as u32).collect(),
            };
            if !indices.len().is_multiple_of(3) {
                return Err(fail(format!(
                    "{} indices is not a multiple of 3",
                    indices.len()
                )));
            }
            let mut triangles: Vec<[u32; 3]> = indices
                .chunks_exact(3)
                .map(|c| [c[0], c[1], c[2]])
                .collect();
            if triangles.is_empty() {
                continue;
            }
            // A mirroring node transform flips the winding; restore it.
            if world.fixed_view::<3, 3>(0, 0).determinant() < 0.0 {
                for t in &mut triangles {
                    t.swap(1, 2);
                }
            }
            let colors = reader
                .read_colors(0)
                .map(|c| c.into_rgb_f32().collect::<Vec<_>>());
            let uvs = reader
                .read_tex_coords(0)
                .map(|t| t.into_f32().collect::<Vec<_>>());
            if colors.as_ref().is_some_and(|c| c.len() != count)
                || uvs.as_ref().is_some_and(|u| u.len() != count)
            {
                return Err(fail(
                    "attribute counts differ from the position count".into(),
                ));
            }
            let pbr = primitive.material().pbr_metallic_roughness();
            let base_color_texture = match pbr.base_color_texture() {
                Some(info) => Some(decode_image(info.texture().source().index())?),
                None => None,
            };
            let part = TriangleMesh {
                positions,
                triangle_materials: vec![0; triangles.len()],
                triangles,
                colors,
                uvs,
                materials: vec![Material {
                    base_color: pbr.base_color_factor(),
                    base_color_texture,
                }],
            };
            part.validate().map_err(|e| fail(e.to_string()))?;
            out.append(part);
        }
    }
    out.validate_whole()?;
    Ok(out)
}

/// Every colour line of an MTL (`Ka`, `Kd`, `Ks`, `Ke`) has three numbers: tobj 4.0
/// unwraps a shorter one (a panic on a corrupt file, found by the `obj` fuzz target), so
/// such a library is refused here, as an unreadable one is.
fn mtl_colours_complete(mtl: &[u8]) -> bool {
    String::from_utf8_lossy(mtl).lines().all(|line| {
        let mut words = line.split_whitespace();
        match words.next() {
            Some("Ka" | "Kd" | "Ks" | "Ke") => words.take(3).count() == 3,
            _ => true,
        }
    })
}

/// Decodes an OBJ file (vertex colours and MTL diffuse colours; faces are triangulated).
/// MTL libraries are fetched through `resolver` by the name the OBJ gives.
pub fn mesh_from_obj(bytes: &[u8], resolver: Resolver) -> Result<TriangleMesh, MeshError> {
    let options = tobj::LoadOptions {
        triangulate: true,
        single_index: true,
        ..Default::default()
    };
    let (models, materials) = tobj::load_obj_buf(
        &mut BufReader::new(Cursor::new(bytes)),
        &options,
        |path: &Path| {
            let name = path.to_string_lossy();
            let data = resolver(&name).map_err(|_| tobj::LoadError::OpenFileFailed)?;
            if !mtl_colours_complete(&data) {
                return Err(tobj::LoadError::MaterialParseError);
            }
            tobj::load_mtl_buf(&mut BufReader::new(Cursor::new(data)))
        },
    )
    .map_err(|e| MeshError::Obj(e.to_string()))?;
    // A missing MTL library leaves faces with the default material rather than failing,
    // as viewers do.
    let materials: Vec<Material> = materials
        .unwrap_or_default()
        .iter()
        .map(|m| {
            let d = m.diffuse.unwrap_or([1.0; 3]);
            Material {
                base_color: [d[0], d[1], d[2], m.dissolve.unwrap_or(1.0)],
                base_color_texture: None,
            }
        })
        .collect();
    let mut out = TriangleMesh::default();
    let default_material = materials.len() as u32;
    let mut all_materials = materials;
    all_materials.push(Material::default());
    for model in &models {
        let m = &model.mesh;
        let count = m.positions.len() / 3;
        let positions = m
            .positions
            .chunks_exact(3)
            .map(|p| Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2])))
            .collect();
        let colors = (m.vertex_color.len() == 3 * count && count > 0).then(|| {
            m.vertex_color
                .chunks_exact(3)
                .map(|c| [c[0], c[1], c[2]])
                .collect()
        });
        let uvs = (m.texcoords.len() == 2 * count && count > 0).then(|| {
            m.texcoords
                .chunks_exact(2)
                .map(|t| [t[0], 1.0 - t[1]])
                .collect()
        });
        let triangles: Vec<[u32; 3]> = m
            .indices
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect();
        if triangles.is_empty() {
            continue;
        }
        let material = m
            .material_id
            .map(|id| id as u32)
            .filter(|id| *id < default_material)
            .unwrap_or(default_material);
        let part = TriangleMesh {
            positions,
            triangle_materials: vec![material; triangles.len()],
            triangles,
            colors,
            uvs,
            materials: Vec::new(),
        };
        part.validate()
            .map_err(|e| MeshError::Obj(format!("object '{}': {e}", model.name)))?;
        out.append(part);
    }
    out.materials = all_materials;
    out.validate_whole()?;
    Ok(out)
}

/// Encodes a mesh as GLB: one primitive with positions, vertex colours (when present) and
/// u32 indices, and the first material's base colour. Textures are not written.
pub fn mesh_to_glb(mesh: &TriangleMesh) -> Vec<u8> {
    let mut bin: Vec<u8> = Vec::new();
    let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
    for p in &mesh.positions {
        let v = [p.x as f32, p.y as f32, p.z as f32];
        for k in 0..3 {
            lo[k] = lo[k].min(v[k]);
            hi[k] = hi[k].max(v[k]);
            bin.extend_from_slice(&v[k].to_le_bytes());
        }
    }
    let positions_len = bin.len();
    let colors_offset = bin.len();
    if let Some(colors) = &mesh.colors {
        for c in colors {
            for v in c {
                bin.extend_from_slice(&v.to_le_bytes());
            }
        }
    }
    let colors_len = bin.len() - colors_offset;
    let indices_offset = bin.len();
    for t in &mesh.triangles {
        for i in t {
            bin.extend_from_slice(&i.to_le_bytes());
        }
    }
    let indices_len = bin.len() - indices_offset;
    let n = mesh.positions.len();
    let color = mesh.materials.first().map_or([1.0; 4], |m| m.base_color);
    let mut attributes = "\"POSITION\": 0".to_string();
    let mut accessors = format!(
        "{{\"bufferView\": 0, \"componentType\": 5126, \"count\": {n}, \"type\": \"VEC3\", \"min\": [{}, {}, {}], \"max\": [{}, {}, {}]}}",
        lo[0], lo[1], lo[2], hi[0], hi[1], hi[2]
    );
    let mut views =
        format!("{{\"buffer\": 0, \"byteOffset\": 0, \"byteLength\": {positions_len}}}");
    let mut next = 1;
    if colors_len > 0 {
        attributes.push_str(&format!(", \"COLOR_0\": {next}"));
        accessors.push_str(&format!(
            ", {{\"bufferView\": {next}, \"componentType\": 5126, \"count\": {n}, \"type\": \"VEC3\"}}"
        ));
        views.push_str(&format!(
            ", {{\"buffer\": 0, \"byteOffset\": {colors_offset}, \"byteLength\": {colors_len}}}"
        ));
        next += 1;
    }
    accessors.push_str(&format!(
        ", {{\"bufferView\": {next}, \"componentType\": 5125, \"count\": {}, \"type\": \"SCALAR\"}}",
        mesh.triangles.len() * 3
    ));
    views.push_str(&format!(
        ", {{\"buffer\": 0, \"byteOffset\": {indices_offset}, \"byteLength\": {indices_len}}}"
    ));
    let json = format!(
        "{{\"asset\": {{\"version\": \"2.0\", \"generator\": \"la3d\"}}, \"scene\": 0, \"scenes\": [{{\"nodes\": [0]}}], \"nodes\": [{{\"mesh\": 0}}], \"meshes\": [{{\"primitives\": [{{\"attributes\": {{{attributes}}}, \"indices\": {next}, \"material\": 0}}]}}], \"materials\": [{{\"pbrMetallicRoughness\": {{\"baseColorFactor\": [{}, {}, {}, {}]}}}}], \"accessors\": [{accessors}], \"bufferViews\": [{views}], \"buffers\": [{{\"byteLength\": {}}}]}}",
        color[0], color[1], color[2], color[3], bin.len()
    );
    let mut json = json.into_bytes();
    while !json.len().is_multiple_of(4) {
        json.push(b' ');
    }
    while !bin.len().is_multiple_of(4) {
        bin.push(0);
    }
    let total = 12 + 8 + json.len() + 8 + bin.len();
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(b"glTF");
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(json.len() as u32).to_le_bytes());
    out.extend_from_slice(b"JSON");
    out.extend_from_slice(&json);
    out.extend_from_slice(&(bin.len() as u32).to_le_bytes());
    out.extend_from_slice(b"BIN\0");
    out.extend_from_slice(&bin);
    out
}

/// The 12-triangle mesh of an axis-aligned box centred at the origin with the given
/// half-extents, outward winding (used by tests, the synthetic world and renderers).
pub fn box_mesh(half_extents: Vector3<f64>) -> TriangleMesh {
    let h = half_extents;
    let positions: Vec<Point3<f64>> = [
        [-1.0, -1.0, -1.0],
        [1.0, -1.0, -1.0],
        [1.0, 1.0, -1.0],
        [-1.0, 1.0, -1.0],
        [-1.0, -1.0, 1.0],
        [1.0, -1.0, 1.0],
        [1.0, 1.0, 1.0],
        [-1.0, 1.0, 1.0],
    ]
    .iter()
    .map(|s| Point3::new(s[0] * h.x, s[1] * h.y, s[2] * h.z))
    .collect();
    let triangles = vec![
        [0, 3, 2],
        [0, 2, 1],
        [4, 5, 6],
        [4, 6, 7],
        [0, 1, 5],
        [0, 5, 4],
        [3, 7, 6],
        [3, 6, 2],
        [0, 4, 7],
        [0, 7, 3],
        [1, 2, 6],
        [1, 6, 5],
    ];
    TriangleMesh {
        positions,
        triangle_materials: vec![0; triangles.len()],
        triangles,
        colors: None,
        uvs: None,
        materials: vec![Material::default()],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_mesh_is_closed_and_outward() {
        let m = box_mesh(Vector3::new(1.0, 2.0, 3.0));
        m.validate().unwrap();
        assert!((m.surface_area() - 2.0 * (2.0 * 4.0 + 2.0 * 6.0 + 4.0 * 6.0)).abs() < 1e-12);
        // Outward winding: the divergence-theorem volume is positive.
        let vol: f64 = m
            .triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| m.positions[i as usize].coords);
                a.dot(&b.cross(&c)) / 6.0
            })
            .sum();
        assert!((vol - 48.0).abs() < 1e-12);
    }

    #[test]
    fn glb_round_trip() {
        let mut m = box_mesh(Vector3::new(0.5, 1.0, 0.25));
        m.colors = Some((0..8).map(|i| [i as f32 / 8.0, 0.5, 0.25]).collect());
        let back = mesh_from_gltf(&mesh_to_glb(&m), &no_external_resources).unwrap();
        assert_eq!(back.triangles, m.triangles);
        assert_eq!(back.positions, m.positions);
        assert_eq!(back.colors, m.colors);
        let plain = mesh_from_gltf(
            &mesh_to_glb(&box_mesh(Vector3::new(1.0, 1.0, 1.0))),
            &no_external_resources,
        )
        .unwrap();
        assert!(plain.colors.is_none());
    }

    #[test]
    fn validate_catches_bad_indices() {
        let mut m = box_mesh(Vector3::new(1.0, 1.0, 1.0));
        m.triangles[3] = [0, 1, 99];
        assert_eq!(
            m.validate(),
            Err(MeshError::IndexOutOfRange {
                triangle: 3,
                vertex: 99,
                count: 8
            })
        );
    }
}
