//! Scenes with known 3D truth: a camera above a textured ground (sometimes a wall), objects
//! standing on it, rendered to an image, a depth map and visible masks.
//!
//! Frames: `world` has x right, y down, z forward and the ground at y = 0; each object's
//! own frame is +Y up with the origin at the centre of its footprint.

use la3d_formats::mask::Mask;
use la3d_geometry::frames::{rigid, similarity, Rigid3};
use la3d_geometry::mesh::{Material, TriangleMesh};
use la3d_geometry::raster::{render, RenderOptions};
use la3d_geometry::{Box3D, DepthMap, Matrix3, PinholeCamera, Point3, Rotation3, Vector3};
use rand::Rng;

use crate::catalogue::{build_mesh, sample_size, Blueprint, CATALOGUE};

/// An image size and focal length to draw cameras from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraModel {
    pub width: u32,
    pub height: u32,
    pub focal_px: f64,
}

#[derive(Debug, Clone)]
pub struct SceneObject {
    pub blueprint: &'static Blueprint,
    /// `[length, height, width]` as drawn, metres.
    pub size: [f64; 3],
    /// The mesh in the object's own +Y-up frame.
    pub mesh: TriangleMesh,
    pub world_from_obj: Rigid3,
    pub cam_from_obj: Rigid3,
    /// Ground truth: tight in the object's own axes, Omni3D conventions.
    pub box_in_cam: Box3D,
}

#[derive(Debug, Clone)]
pub struct Scene {
    pub camera: PinholeCamera,
    pub cam_from_world: Rigid3,
    pub camera_height_m: f64,
    pub pitch_deg: f64,
    pub roll_deg: f64,
    pub has_wall: bool,
    pub objects: Vec<SceneObject>,
}

/// Object-frame (+Y up) to Omni3D box axes (local +y is the object's down direction).
fn box_from_obj_axes() -> Rotation3<f64> {
    Rotation3::from_matrix_unchecked(Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0)))
}

/// The tight box of a mesh in its own frame, placed by `cam_from_obj`.
pub fn tight_box(mesh: &TriangleMesh, cam_from_obj: &Rigid3) -> Option<Box3D> {
    let (lo, hi) = mesh.bounds()?;
    let center_obj = Point3::from((lo.coords + hi.coords) / 2.0);
    let ext = hi - lo;
    Box3D::new(
        cam_from_obj * center_obj,
        [ext.z, ext.y, ext.x],
        cam_from_obj.rotation * box_from_obj_axes(),
    )
    .ok()
}

/// Whether the box around an object of `size` (its own frame: footprint centred at the
/// origin, +Y up) projects inside the image with `margin_px` to spare.
fn inside_view(
    camera: &PinholeCamera,
    cam_from_obj: &Rigid3,
    size: [f64; 3],
    margin_px: f64,
) -> bool {
    let [l, h, w] = size;
    let (wd, ht) = (f64::from(camera.width), f64::from(camera.height));
    (0..8).all(|k| {
        let p = Point3::new(
            if k & 1 == 0 { -l / 2.0 } else { l / 2.0 },
            if k & 2 == 0 { 0.0 } else { h },
            if k & 4 == 0 { -w / 2.0 } else { w / 2.0 },
        );
        camera.project(&(cam_from_obj * p)).is_some_and(|px| {
            px.x >= margin_px
                && px.y >= margin_px
                && px.x <= wd - 1.0 - margin_px
                && px.y <= ht - 1.0 - margin_px
        })
    })
}

/// Draws a scene: camera height 1 to 2 m, pitch -5 to -25 degrees, roll within 3 degrees,
/// 1 to 8 objects of the catalogue standing on the ground in and around the view.
pub fn sample_scene<R: Rng>(rng: &mut R, model: &CameraModel) -> Scene {
    // Invariant: the model's focal length and size are positive (checked by the caller).
    let camera = PinholeCamera {
        fx: model.focal_px,
        fy: model.focal_px,
        cx: (f64::from(model.width) - 1.0) / 2.0,
        cy: (f64::from(model.height) - 1.0) / 2.0,
        width: model.width,
        height: model.height,
    };
    let camera_height_m = rng.gen_range(1.0..2.0);
    let pitch_deg = rng.gen_range(5.0..25.0);
    let roll_deg = rng.gen_range(-3.0..3.0);
    let (p, r) = (f64::to_radians(pitch_deg), f64::to_radians(roll_deg));
    // Looking down by `pitch`: the optical axis is (0, sin p, cos p) in world.
    let z_cam = Vector3::new(0.0, p.sin(), p.cos());
    let x_cam = Vector3::x();
    let y_cam = z_cam.cross(&x_cam);
    let world_from_cam_rot =
        Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x_cam, y_cam, z_cam]))
            * Rotation3::from_axis_angle(&Vector3::z_axis(), r);
    let world_from_cam = rigid(world_from_cam_rot, Vector3::new(0.0, -camera_height_m, 0.0));
    let cam_from_world = world_from_cam.inverse();

    let n = rng.gen_range(1..=8);
    let half_fov = (f64::from(model.width) / 2.0 / model.focal_px).atan();
    let mut objects: Vec<SceneObject> = Vec::new();
    let mut footprints: Vec<(f64, f64, f64)> = Vec::new();
    for _ in 0..n {
        let blueprint = &CATALOGUE[rng.gen_range(0..CATALOGUE.len())];
        let size = sample_size(blueprint, rng);
        // A distance at which the object is 40 px to 90 % of the image tall.
        let near = (model.focal_px * size[1] / (0.9 * f64::from(model.height)))
            .max(1.5 + size[0].max(size[2]) / 2.0);
        let far = (model.focal_px * size[1] / 40.0).min(70.0).max(near + 0.5);
        // Most objects are placed wholly inside the view, clear of the 10-px border bands
        // the selection rules look at; one in five may be cut by the border.
        let inside_only = rng.gen_bool(0.8);
        let radius = 0.5 * (size[0].powi(2) + size[2].powi(2)).sqrt();
        let mut placed = None;
        for _ in 0..60 {
            let z = (rng.gen_range(near.ln()..far.ln())).exp();
            // Up to 10 % beyond the field of view, so some objects are cut by the border.
            let angle = rng.gen_range(-1.1 * half_fov..1.1 * half_fov);
            let x = z * angle.tan();
            let yaw = rng.gen_range(-std::f64::consts::PI..std::f64::consts::PI);
            if !footprints
                .iter()
                .all(|&(fx, fz, fr)| ((fx - x).powi(2) + (fz - z).powi(2)).sqrt() > fr + radius)
            {
                continue;
            }
            // Object +Y up to world -Y, then a turn about the vertical.
            let world_from_obj = rigid(
                Rotation3::from_axis_angle(&Vector3::y_axis(), yaw) * box_from_obj_axes(),
                Vector3::new(x, 0.0, z),
            );
            if inside_only && !inside_view(&camera, &(cam_from_world * world_from_obj), size, 12.0)
            {
                continue;
            }
            placed = Some((x, z, world_from_obj));
            break;
        }
        let Some((x, z, world_from_obj)) = placed else {
            continue;
        };
        footprints.push((x, z, radius));
        let cam_from_obj = cam_from_world * world_from_obj;
        let mesh = build_mesh(blueprint, size);
        let Some(box_in_cam) = tight_box(&mesh, &cam_from_obj) else {
            continue;
        };
        objects.push(SceneObject {
            blueprint,
            size,
            mesh,
            world_from_obj,
            cam_from_obj,
            box_in_cam,
        });
    }
    Scene {
        camera,
        cam_from_world,
        camera_height_m,
        pitch_deg,
        roll_deg,
        has_wall: rng.gen_bool(0.3),
        objects,
    }
}

/// The ground (and wall) in world coordinates, chequered and vertex-coloured.
fn backdrop(has_wall: bool) -> TriangleMesh {
    let mut m = TriangleMesh {
        colors: Some(Vec::new()),
        materials: vec![Material::default()],
        ..Default::default()
    };
    let mut quad = |q: [Point3<f64>; 4], c: [f32; 3]| {
        let base = m.positions.len() as u32;
        m.positions.extend_from_slice(&q);
        if let Some(cs) = m.colors.as_mut() {
            cs.extend([c; 4]);
        }
        m.triangles.push([base, base + 1, base + 2]);
        m.triangles.push([base, base + 2, base + 3]);
        m.triangle_materials.extend([0, 0]);
    };
    let cell = 2.0;
    for i in -40..40 {
        for j in -3..60 {
            let (x0, z0) = (f64::from(i) * cell, f64::from(j) * cell);
            let shade = if (i + j) % 2 == 0 { 0.55 } else { 0.45 };
            let tint = (((i * 7 + j * 13) % 5) as f32) * 0.02;
            quad(
                [
                    Point3::new(x0, 0.0, z0),
                    Point3::new(x0 + cell, 0.0, z0),
                    Point3::new(x0 + cell, 0.0, z0 + cell),
                    Point3::new(x0, 0.0, z0 + cell),
                ],
                [shade + tint, shade * 0.95, shade * 0.8],
            );
        }
    }
    if has_wall {
        let z = 80.0;
        for i in -20..20 {
            for k in 0..10 {
                let (x0, y0) = (f64::from(i) * 4.0, -f64::from(k + 1) * 4.0);
                let shade = if (i + k) % 2 == 0 { 0.7 } else { 0.62 };
                quad(
                    [
                        Point3::new(x0, y0, z),
                        Point3::new(x0 + 4.0, y0, z),
                        Point3::new(x0 + 4.0, y0 + 4.0, z),
                        Point3::new(x0, y0 + 4.0, z),
                    ],
                    [shade * 0.8, shade * 0.85, shade],
                );
            }
        }
    }
    m
}

/// What a scene looks like.
#[derive(Debug, Clone)]
pub struct Rendered {
    pub rgb: Vec<[u8; 3]>,
    /// Metric z-depth of everything visible.
    pub depth: DepthMap,
    /// Per object, the pixels where it is visible (occlusion applied).
    pub visible_masks: Vec<Mask>,
    /// Per object, the pixels it would cover alone (amodal).
    pub amodal_areas: Vec<u64>,
}

pub fn render_scene(scene: &Scene) -> Rendered {
    let mut world = backdrop(scene.has_wall);
    let mut starts = Vec::with_capacity(scene.objects.len());
    for o in &scene.objects {
        starts.push(world.triangles.len() as u32);
        world.append(o.mesh.map_positions(|p| o.world_from_obj * p));
    }
    let end = world.triangles.len() as u32;
    let pose = similarity(
        1.0,
        scene.cam_from_world.rotation,
        scene.cam_from_world.translation.vector,
    );
    let r = render(&world, &scene.camera, &pose, &RenderOptions::default());
    let (w, h) = (scene.camera.width, scene.camera.height);
    let mut visible_masks: Vec<Mask> = scene
        .objects
        .iter()
        .map(|_| Mask {
            height: h,
            width: w,
            bits: vec![false; w as usize * h as usize],
        })
        .collect();
    for (i, &t) in r.triangle_ids.iter().enumerate() {
        if t == la3d_geometry::raster::Render::NO_TRIANGLE
            || starts.first().is_none_or(|&s| t < s)
            || t >= end
        {
            continue;
        }
        let k = starts.partition_point(|&s| s <= t) - 1;
        visible_masks[k].bits[i] = true;
    }
    let amodal_areas = scene
        .objects
        .iter()
        .map(|o| {
            let pose = similarity(
                1.0,
                o.cam_from_obj.rotation,
                o.cam_from_obj.translation.vector,
            );
            render(
                &o.mesh,
                &scene.camera,
                &pose,
                &RenderOptions {
                    shade: false,
                    ..Default::default()
                },
            )
            .covered_pixels() as u64
        })
        .collect();
    Rendered {
        rgb: r.rgb.unwrap_or_default(),
        depth: r.depth,
        visible_masks,
        amodal_areas,
    }
}
