//! A z-buffer rasteriser: a triangle mesh at a camera pose to z-depth, coverage and colour.
//!
//! Pixel centres are at integer coordinates (la3d's convention), a pixel is covered when
//! its centre lies inside a triangle, triangles are two-sided, and geometry in front of the
//! near plane is clipped in camera space before projection. Attributes are interpolated
//! perspective-correctly: visibility pass first (depth, triangle, barycentrics), shading of
//! the visible pixel only afterwards.

use nalgebra::{Point3, Vector3};

use crate::camera::{DepthMap, PinholeCamera};
use crate::frames::Similarity3;
use crate::mesh::{Texture, TriangleMesh};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderOptions {
    /// Near clipping plane, metres (camera z).
    pub near_m: f64,
    /// Compute the RGB image (the depth and mask are always produced).
    pub shade: bool,
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self {
            near_m: 1e-3,
            shade: true,
        }
    }
}

/// What a render produces, each row-major at the camera's resolution.
#[derive(Debug, Clone, PartialEq)]
pub struct Render {
    pub width: u32,
    pub height: u32,
    /// z-depth in metres, [`DepthMap::INVALID`] where nothing was drawn.
    pub depth: DepthMap,
    pub mask: Vec<bool>,
    /// sRGB colour, black where nothing was drawn; `None` unless shading was asked for.
    pub rgb: Option<Vec<[u8; 3]>>,
    /// Index of the visible triangle, [`Render::NO_TRIANGLE`] where nothing was drawn.
    pub triangle_ids: Vec<u32>,
    /// Buffers kept between [`render_into`] calls so that repeated renders (8 azimuths per
    /// object) neither allocate nor fault in fresh pages.
    scratch: Scratch,
}

#[derive(Debug, Clone, PartialEq, Default)]
struct Scratch {
    in_cam: Vec<Vector3<f64>>,
    ray_setups: Vec<Option<RayBary>>,
}

impl Render {
    pub const NO_TRIANGLE: u32 = u32::MAX;

    /// An empty render to pass to [`render_into`].
    pub fn empty() -> Self {
        Self {
            width: 0,
            height: 0,
            depth: DepthMap {
                width: 0,
                height: 0,
                values_m: Vec::new(),
            },
            mask: Vec::new(),
            rgb: None,
            triangle_ids: Vec::new(),
            scratch: Scratch::default(),
        }
    }

    pub fn covered_pixels(&self) -> usize {
        self.mask.iter().filter(|m| **m).count()
    }
}

struct Target<'a> {
    width: usize,
    height: usize,
    inv_depth: &'a mut [f32],
    tri: &'a mut [u32],
}

/// Renders `mesh` placed by `cam_from_mesh` (a similarity, so normalised meshes can be
/// drawn at metric scale).
pub fn render(
    mesh: &TriangleMesh,
    camera: &PinholeCamera,
    cam_from_mesh: &Similarity3,
    options: &RenderOptions,
) -> Render {
    let mut out = Render::empty();
    render_into(&mut out, mesh, camera, cam_from_mesh, options);
    out
}

/// [`render`] into an existing [`Render`], reusing its buffers.
pub fn render_into(
    out: &mut Render,
    mesh: &TriangleMesh,
    camera: &PinholeCamera,
    cam_from_mesh: &Similarity3,
    options: &RenderOptions,
) {
    let (width, height) = (camera.width as usize, camera.height as usize);
    let n = width * height;
    out.width = camera.width;
    out.height = camera.height;
    out.depth.width = camera.width;
    out.depth.height = camera.height;
    // The depth buffer holds 1/z while drawing (0 = empty) and is converted at the end.
    out.depth.values_m.clear();
    out.depth.values_m.resize(n, 0.0);
    out.triangle_ids.clear();
    out.triangle_ids.resize(n, Render::NO_TRIANGLE);
    let in_cam = &mut out.scratch.in_cam;
    in_cam.clear();
    in_cam.extend(mesh.positions.iter().map(|p| (cam_from_mesh * p).coords));

    let mut target = Target {
        width,
        height,
        inv_depth: &mut out.depth.values_m,
        tri: &mut out.triangle_ids,
    };
    let near = options.near_m;
    for (t, tri) in mesh.triangles.iter().enumerate() {
        let (Some(&p0), Some(&p1), Some(&p2)) = (
            in_cam.get(tri[0] as usize),
            in_cam.get(tri[1] as usize),
            in_cam.get(tri[2] as usize),
        ) else {
            continue;
        };
        let verts = [p0, p1, p2];
        let in_front = verts.iter().filter(|p| p.z >= near).count();
        match in_front {
            0 => {}
            3 => raster_triangle(&mut target, camera, &verts, t as u32),
            _ => {
                let poly = clip_near(&verts, near);
                for k in 1..poly.len().saturating_sub(1) {
                    raster_triangle(
                        &mut target,
                        camera,
                        &[poly[0], poly[k], poly[k + 1]],
                        t as u32,
                    );
                }
            }
        }
    }

    out.mask.clear();
    out.mask
        .extend(out.triangle_ids.iter().map(|&t| t != Render::NO_TRIANGLE));
    if options.shade {
        let mut rgb = out.rgb.take().unwrap_or_default();
        shade(
            mesh,
            camera,
            &out.scratch.in_cam,
            &out.triangle_ids,
            width,
            &mut out.scratch.ray_setups,
            &mut rgb,
        );
        out.rgb = Some(rgb);
    } else {
        out.rgb = None;
    }
    for v in &mut out.depth.values_m {
        *v = if *v > 0.0 {
            1.0 / *v
        } else {
            DepthMap::INVALID
        };
    }
}

/// Sutherland–Hodgman against `z >= near`.
fn clip_near(verts: &[Vector3<f64>; 3], near: f64) -> Vec<Vector3<f64>> {
    let mut out = Vec::with_capacity(4);
    for k in 0..3 {
        let a = verts[k];
        let b = verts[(k + 1) % 3];
        let (a_in, b_in) = (a.z >= near, b.z >= near);
        if a_in {
            out.push(a);
        }
        if a_in != b_in {
            let t = (near - a.z) / (b.z - a.z);
            let mut p = a + (b - a) * t;
            p.z = near;
            out.push(p);
        }
    }
    out
}

/// `floor` for pixel bounds, clamped to ±2^31 (far beyond any image). The baseline x86-64
/// target has no rounding instruction, and the libm call showed in profiles.
#[inline]
fn floor_clamped(x: f64) -> f64 {
    let x = x.clamp(-2_147_483_648.0, 2_147_483_647.0);
    let t = (x as i64) as f64;
    if t > x {
        t - 1.0
    } else {
        t
    }
}

#[inline]
fn ceil_clamped(x: f64) -> f64 {
    -floor_clamped(-x)
}

fn raster_triangle(
    target: &mut Target,
    camera: &PinholeCamera,
    v: &[Vector3<f64>; 3],
    triangle: u32,
) {
    let inv_z = [1.0 / v[0].z, 1.0 / v[1].z, 1.0 / v[2].z];
    let sx = [0, 1, 2].map(|k| camera.fx * v[k].x * inv_z[k] + camera.cx);
    let sy = [0, 1, 2].map(|k| camera.fy * v[k].y * inv_z[k] + camera.cy);
    let area = (sx[1] - sx[0]) * (sy[2] - sy[0]) - (sx[2] - sx[0]) * (sy[1] - sy[0]);
    if !area.is_finite() || area.abs() <= 1e-12 {
        return;
    }
    let min_x = ceil_clamped(sx[0].min(sx[1]).min(sx[2])).max(0.0);
    let max_x = floor_clamped(sx[0].max(sx[1]).max(sx[2])).min(target.width as f64 - 1.0);
    let min_y = ceil_clamped(sy[0].min(sy[1]).min(sy[2])).max(0.0);
    let max_y = floor_clamped(sy[0].max(sy[1]).max(sy[2])).min(target.height as f64 - 1.0);
    if min_x > max_x || min_y > max_y {
        return;
    }
    let inv_area = 1.0 / area;
    // Barycentric lambda_k = a_k x + b_k y + c_k is affine in screen space, and so is 1/z.
    let edge = |i: usize, j: usize| {
        let a = sy[i] - sy[j];
        let b = sx[j] - sx[i];
        let c = sx[i] * sy[j] - sx[j] * sy[i];
        [a * inv_area, b * inv_area, c * inv_area]
    };
    let e = [edge(1, 2), edge(2, 0), edge(0, 1)];
    let iz_coef = [0, 1, 2].map(|c| e[0][c] * inv_z[0] + e[1][c] * inv_z[1] + e[2][c] * inv_z[2]);
    // Each edge bounds x on a row by a value linear in y: x >= bound (a_k > 0) or x <= bound
    // (a_k < 0). Bounds step by a constant per row, so no division inside the loop.
    let mut bound = [0.0; 3];
    let mut bound_dy = [0.0; 3];
    let mut lower = [false; 3];
    let mut empty_edge = [false; 3];
    for k in 0..3 {
        let [a, b, c] = e[k];
        if a != 0.0 {
            bound[k] = -(b * min_y + c) / a;
            bound_dy[k] = -b / a;
            lower[k] = a > 0.0;
        } else {
            empty_edge[k] = true;
        }
    }
    for row in min_y as usize..=max_y as usize {
        let y = row as f64;
        let (mut lo, mut hi) = (min_x, max_x);
        for k in 0..3 {
            if empty_edge[k] {
                if e[k][1] * y + e[k][2] < 0.0 {
                    hi = -1.0;
                }
            } else if lower[k] {
                lo = lo.max(ceil_clamped(bound[k]));
            } else {
                hi = hi.min(floor_clamped(bound[k]));
            }
            bound[k] += bound_dy[k];
        }
        if lo > hi {
            continue;
        }
        let base = row * target.width;
        let mut iz = iz_coef[0] * lo + iz_coef[1] * y + iz_coef[2];
        for idx in base + lo as usize..=base + hi as usize {
            // The buffer holds 1/z: nearer is larger.
            let izf = iz as f32;
            if izf > target.inv_depth[idx] {
                target.inv_depth[idx] = izf;
                target.tri[idx] = triangle;
            }
            iz += iz_coef[0];
        }
    }
}

/// Per-triangle constants for exact perspective-correct barycentrics: the ray through
/// pixel `(u, v)` with direction `d` meets the triangle's plane at barycentrics
/// `b1 = d·n1 / d·n0`, `b2 = d·n2 / d·n0` (Möller–Trumbore with the ray origin at the
/// camera centre, rearranged so that only the direction varies per pixel).
#[derive(Debug, Clone, Copy, PartialEq)]
struct RayBary {
    n0: Vector3<f64>,
    n1: Vector3<f64>,
    n2: Vector3<f64>,
}

impl RayBary {
    fn new(v: &[Vector3<f64>; 3]) -> Self {
        let e1 = v[1] - v[0];
        let e2 = v[2] - v[0];
        let s = -v[0];
        Self {
            n0: e2.cross(&e1),
            n1: e2.cross(&s),
            n2: s.cross(&e1),
        }
    }

    #[inline]
    fn at(&self, dir: &Vector3<f64>) -> [f64; 2] {
        let det = dir.dot(&self.n0);
        if det.abs() < f64::MIN_POSITIVE {
            return [0.0, 0.0];
        }
        let inv = 1.0 / det;
        [dir.dot(&self.n1) * inv, dir.dot(&self.n2) * inv]
    }
}

fn srgb_to_linear(c: u8) -> f32 {
    let c = f32::from(c) / 255.0;
    if c <= 0.04045 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    }
}

fn linear_to_srgb_exact(c: f32) -> u8 {
    let c = c.clamp(0.0, 1.0);
    let s = if c <= 0.003_130_8 {
        c * 12.92
    } else {
        1.055 * c.powf(1.0 / 2.4) - 0.055
    };
    (s * 255.0).round() as u8
}

/// Linear to sRGB through a 4096-entry table (exact at 0 and 1; within one 8-bit step
/// elsewhere), since `powf` per channel per pixel dominated shading.
struct SrgbEncoder {
    table: Vec<u8>,
}

impl SrgbEncoder {
    const SIZE: usize = 4096;

    fn new() -> Self {
        Self {
            table: (0..Self::SIZE)
                .map(|i| linear_to_srgb_exact(i as f32 / (Self::SIZE - 1) as f32))
                .collect(),
        }
    }

    #[inline]
    fn encode(&self, c: f32) -> u8 {
        let i = (c.clamp(0.0, 1.0) * (Self::SIZE - 1) as f32 + 0.5) as usize;
        self.table[i.min(Self::SIZE - 1)]
    }
}

/// Bilinear sample with repeat wrapping; returns linear RGB.
fn sample_texture(t: &Texture, lut: &[f32; 256], u: f32, v: f32) -> [f32; 3] {
    let (w, h) = (t.width as i64, t.height as i64);
    if w == 0 || h == 0 {
        return [1.0; 3];
    }
    let x = u * w as f32 - 0.5;
    let y = v * h as f32 - 0.5;
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    let texel = |xi: i64, yi: i64| -> [f32; 3] {
        let xi = xi.rem_euclid(w) as usize;
        let yi = yi.rem_euclid(h) as usize;
        let o = (yi * t.width as usize + xi) * 4;
        [
            lut[t.rgba[o] as usize],
            lut[t.rgba[o + 1] as usize],
            lut[t.rgba[o + 2] as usize],
        ]
    };
    let (x0, y0) = (x0 as i64, y0 as i64);
    let (a, b, c, d) = (
        texel(x0, y0),
        texel(x0 + 1, y0),
        texel(x0, y0 + 1),
        texel(x0 + 1, y0 + 1),
    );
    [0, 1, 2].map(|k| {
        (a[k] * (1.0 - fx) + b[k] * fx) * (1.0 - fy) + (c[k] * (1.0 - fx) + d[k] * fx) * fy
    })
}

fn shade(
    mesh: &TriangleMesh,
    camera: &PinholeCamera,
    in_cam: &[Vector3<f64>],
    triangle_ids: &[u32],
    width: usize,
    setups: &mut Vec<Option<RayBary>>,
    out: &mut Vec<[u8; 3]>,
) {
    // Both tables cost more to build than shading a small object: built once per process.
    static TABLES: std::sync::OnceLock<([f32; 256], SrgbEncoder)> = std::sync::OnceLock::new();
    let (lut, encoder) = TABLES.get_or_init(|| {
        let mut lut = [0.0f32; 256];
        for (i, v) in lut.iter_mut().enumerate() {
            *v = srgb_to_linear(i as u8);
        }
        (lut, SrgbEncoder::new())
    });
    let default_material = crate::mesh::Material::default();
    // Constants are built for visible triangles only.
    setups.clear();
    setups.resize(mesh.triangles.len(), None);
    out.clear();
    out.resize(triangle_ids.len(), [0u8; 3]);
    let height = triangle_ids.len() / width.max(1);
    let inv_fx = 1.0 / camera.fx;
    let inv_fy = 1.0 / camera.fy;
    for row in 0..height {
        let dir_y = (row as f64 - camera.cy) * inv_fy;
        let base = row * width;
        for col in 0..width {
            let t = triangle_ids[base + col];
            if t == Render::NO_TRIANGLE {
                continue;
            }
            let tri = mesh.triangles[t as usize];
            let setup = setups[t as usize]
                .get_or_insert_with(|| RayBary::new(&tri.map(|i| in_cam[i as usize])));
            let dir = Vector3::new((col as f64 - camera.cx) * inv_fx, dir_y, 1.0);
            let [b1, b2] = setup.at(&dir);
            let bary = [(1.0 - b1 - b2) as f32, b1 as f32, b2 as f32];
            let material = mesh
                .triangle_materials
                .get(t as usize)
                .and_then(|m| mesh.materials.get(*m as usize))
                .unwrap_or(&default_material);
            let mut c = [
                material.base_color[0],
                material.base_color[1],
                material.base_color[2],
            ];
            if let Some(colors) = &mesh.colors {
                let [c0, c1, c2] = tri.map(|i| colors[i as usize]);
                for k in 0..3 {
                    c[k] *= bary[0] * c0[k] + bary[1] * c1[k] + bary[2] * c2[k];
                }
            }
            if let (Some(tex), Some(uvs)) = (&material.base_color_texture, &mesh.uvs) {
                let [t0, t1, t2] = tri.map(|i| uvs[i as usize]);
                let u = bary[0] * t0[0] + bary[1] * t1[0] + bary[2] * t2[0];
                let v = bary[0] * t0[1] + bary[1] * t1[1] + bary[2] * t2[1];
                let s = sample_texture(tex, lut, u, v);
                for k in 0..3 {
                    c[k] *= s[k];
                }
            }
            out[base + col] = c.map(|v| encoder.encode(v));
        }
    }
}

/// The camera-frame point seen at a covered pixel, from the render's depth.
pub fn point_at(
    render: &Render,
    camera: &PinholeCamera,
    col: u32,
    row: u32,
) -> Option<Point3<f64>> {
    let z = render.depth.get(col, row)?;
    Some(camera.unproject(
        &nalgebra::Point2::new(f64::from(col), f64::from(row)),
        f64::from(z),
    ))
}
