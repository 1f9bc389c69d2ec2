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
}

impl Render {
    pub const NO_TRIANGLE: u32 = u32::MAX;

    pub fn covered_pixels(&self) -> usize {
        self.mask.iter().filter(|m| **m).count()
    }
}

/// A clipped vertex: camera-space position and barycentric coordinates in its source
/// triangle (so attributes can be fetched from the original vertices later).
#[derive(Clone, Copy)]
struct ClipVertex {
    p: Vector3<f64>,
    bary: [f64; 3],
}

struct Target {
    width: usize,
    height: usize,
    depth: Vec<f32>,
    tri: Vec<u32>,
    bary: Vec<[f32; 2]>,
}

/// Renders `mesh` placed by `cam_from_mesh` (a similarity, so normalised meshes can be
/// drawn at metric scale).
pub fn render(
    mesh: &TriangleMesh,
    camera: &PinholeCamera,
    cam_from_mesh: &Similarity3,
    options: &RenderOptions,
) -> Render {
    let (width, height) = (camera.width as usize, camera.height as usize);
    let mut target = Target {
        width,
        height,
        depth: vec![f32::INFINITY; width * height],
        tri: vec![Render::NO_TRIANGLE; width * height],
        bary: vec![[0.0; 2]; width * height],
    };
    let in_cam: Vec<Vector3<f64>> = mesh
        .positions
        .iter()
        .map(|p| (cam_from_mesh * p).coords)
        .collect();
    let near = options.near_m;
    for (t, tri) in mesh.triangles.iter().enumerate() {
        let Some(v) = tri.iter().map(|&i| in_cam.get(i as usize).copied()).collect::<Option<Vec<_>>>() else {
            continue;
        };
        let verts = [
            ClipVertex { p: v[0], bary: [1.0, 0.0, 0.0] },
            ClipVertex { p: v[1], bary: [0.0, 1.0, 0.0] },
            ClipVertex { p: v[2], bary: [0.0, 0.0, 1.0] },
        ];
        let in_front = verts.iter().filter(|c| c.p.z >= near).count();
        match in_front {
            0 => {}
            3 => raster_triangle(&mut target, camera, &verts, t as u32),
            _ => {
                let poly = clip_near(&verts, near);
                for k in 1..poly.len().saturating_sub(1) {
                    raster_triangle(&mut target, camera, &[poly[0], poly[k], poly[k + 1]], t as u32);
                }
            }
        }
    }

    let mask: Vec<bool> = target.tri.iter().map(|&t| t != Render::NO_TRIANGLE).collect();
    let depth_values: Vec<f32> = target
        .depth
        .iter()
        .zip(&mask)
        .map(|(&d, &m)| if m { d } else { DepthMap::INVALID })
        .collect();
    let rgb = options.shade.then(|| shade(mesh, &target));
    Render {
        width: camera.width,
        height: camera.height,
        depth: DepthMap {
            width: camera.width,
            height: camera.height,
            values_m: depth_values,
        },
        mask,
        rgb,
        triangle_ids: target.tri,
    }
}

/// Sutherland–Hodgman against `z >= near`, carrying barycentrics.
fn clip_near(verts: &[ClipVertex; 3], near: f64) -> Vec<ClipVertex> {
    let mut out = Vec::with_capacity(4);
    for k in 0..3 {
        let a = verts[k];
        let b = verts[(k + 1) % 3];
        let (a_in, b_in) = (a.p.z >= near, b.p.z >= near);
        if a_in {
            out.push(a);
        }
        if a_in != b_in {
            let t = (near - a.p.z) / (b.p.z - a.p.z);
            let mut p = a.p + (b.p - a.p) * t;
            p.z = near;
            let bary = [0, 1, 2].map(|i| a.bary[i] + (b.bary[i] - a.bary[i]) * t);
            out.push(ClipVertex { p, bary });
        }
    }
    out
}

fn raster_triangle(target: &mut Target, camera: &PinholeCamera, v: &[ClipVertex; 3], triangle: u32) {
    let inv_z = [1.0 / v[0].p.z, 1.0 / v[1].p.z, 1.0 / v[2].p.z];
    let sx = [0, 1, 2].map(|k| camera.fx * v[k].p.x * inv_z[k] + camera.cx);
    let sy = [0, 1, 2].map(|k| camera.fy * v[k].p.y * inv_z[k] + camera.cy);
    let area = (sx[1] - sx[0]) * (sy[2] - sy[0]) - (sx[2] - sx[0]) * (sy[1] - sy[0]);
    if !(area.abs() > 1e-12) || !area.is_finite() {
        return;
    }
    let min_x = sx[0].min(sx[1]).min(sx[2]).ceil().max(0.0);
    let max_x = sx[0].max(sx[1]).max(sx[2]).floor().min(target.width as f64 - 1.0);
    let min_y = sy[0].min(sy[1]).min(sy[2]).ceil().max(0.0);
    let max_y = sy[0].max(sy[1]).max(sy[2]).floor().min(target.height as f64 - 1.0);
    if min_x > max_x || min_y > max_y {
        return;
    }
    let inv_area = 1.0 / area;
    // Edge function of vertex k: lambda_k = (a_k x + b_k y + c_k) / area.
    let edge = |i: usize, j: usize| {
        let a = sy[i] - sy[j];
        let b = sx[j] - sx[i];
        let c = sx[i] * sy[j] - sx[j] * sy[i];
        (a * inv_area, b * inv_area, c * inv_area)
    };
    let e = [edge(1, 2), edge(2, 0), edge(0, 1)];
    let (x0, x1, y0, y1) = (min_x as usize, max_x as usize, min_y as usize, max_y as usize);
    for row in y0..=y1 {
        let y = row as f64;
        let x = x0 as f64;
        let mut l = [
            e[0].0 * x + e[0].1 * y + e[0].2,
            e[1].0 * x + e[1].1 * y + e[1].2,
            e[2].0 * x + e[2].1 * y + e[2].2,
        ];
        let base = row * target.width;
        for col in x0..=x1 {
            if l[0] >= 0.0 && l[1] >= 0.0 && l[2] >= 0.0 {
                let w = [l[0] * inv_z[0], l[1] * inv_z[1], l[2] * inv_z[2]];
                let iz = w[0] + w[1] + w[2];
                let z = (1.0 / iz) as f32;
                let idx = base + col;
                if z < target.depth[idx] {
                    target.depth[idx] = z;
                    target.tri[idx] = triangle;
                    let q = [w[0] / iz, w[1] / iz, w[2] / iz];
                    let b1 = q[0] * v[0].bary[1] + q[1] * v[1].bary[1] + q[2] * v[2].bary[1];
                    let b2 = q[0] * v[0].bary[2] + q[1] * v[1].bary[2] + q[2] * v[2].bary[2];
                    target.bary[idx] = [b1 as f32, b2 as f32];
                }
            }
            l[0] += e[0].0;
            l[1] += e[1].0;
            l[2] += e[2].0;
        }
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

fn linear_to_srgb(c: f32) -> u8 {
    let c = c.clamp(0.0, 1.0);
    let s = if c <= 0.003_130_8 {
        c * 12.92
    } else {
        1.055 * c.powf(1.0 / 2.4) - 0.055
    };
    (s * 255.0).round() as u8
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
        [lut[t.rgba[o] as usize], lut[t.rgba[o + 1] as usize], lut[t.rgba[o + 2] as usize]]
    };
    let (x0, y0) = (x0 as i64, y0 as i64);
    let (a, b, c, d) = (texel(x0, y0), texel(x0 + 1, y0), texel(x0, y0 + 1), texel(x0 + 1, y0 + 1));
    [0, 1, 2].map(|k| {
        (a[k] * (1.0 - fx) + b[k] * fx) * (1.0 - fy) + (c[k] * (1.0 - fx) + d[k] * fx) * fy
    })
}

fn shade(mesh: &TriangleMesh, target: &Target) -> Vec<[u8; 3]> {
    let mut lut = [0.0f32; 256];
    for (i, v) in lut.iter_mut().enumerate() {
        *v = srgb_to_linear(i as u8);
    }
    let default_material = crate::mesh::Material::default();
    target
        .tri
        .iter()
        .zip(&target.bary)
        .map(|(&t, b)| {
            if t == Render::NO_TRIANGLE {
                return [0, 0, 0];
            }
            let tri = mesh.triangles[t as usize];
            let bary = [1.0 - b[0] - b[1], b[0], b[1]];
            let material = mesh
                .triangle_materials
                .get(t as usize)
                .and_then(|m| mesh.materials.get(*m as usize))
                .unwrap_or(&default_material);
            let mut c = [material.base_color[0], material.base_color[1], material.base_color[2]];
            if let Some(colors) = &mesh.colors {
                for (k, ck) in c.iter_mut().enumerate() {
                    *ck *= (0..3).map(|j| bary[j] * colors[tri[j] as usize][k]).sum::<f32>();
                }
            }
            if let (Some(tex), Some(uvs)) = (&material.base_color_texture, &mesh.uvs) {
                let u: f32 = (0..3).map(|j| bary[j] * uvs[tri[j] as usize][0]).sum();
                let v: f32 = (0..3).map(|j| bary[j] * uvs[tri[j] as usize][1]).sum();
                let s = sample_texture(tex, &lut, u, v);
                for k in 0..3 {
                    c[k] *= s[k];
                }
            }
            c.map(linear_to_srgb)
        })
        .collect()
}

/// The camera-frame point seen at a covered pixel, from the render's depth.
pub fn point_at(render: &Render, camera: &PinholeCamera, col: u32, row: u32) -> Option<Point3<f64>> {
    let z = render.depth.get(col, row)?;
    Some(camera.unproject(&nalgebra::Point2::new(f64::from(col), f64::from(row)), f64::from(z)))
}
