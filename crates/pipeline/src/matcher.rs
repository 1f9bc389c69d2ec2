//! The pose by 2D-3D alignment with a matcher (the reference's step 8), in two passes:
//!
//! 1. render the mesh at 8 azimuths (0, 45, ..., 315 degrees) at the estimated elevation
//!    (512 x 512, focal 560.44 px, camera distance 1.5 from the mesh normalised to a unit
//!    cube, unlit), match the crop against each view, lift the view's matched pixels to
//!    mesh points by its rendered depth, and solve PnP with RANSAC against the crop's
//!    pixels; the view whose pose has the most inliers wins;
//! 2. re-render at that pose, match again, and solve PnP once more, now in original-image
//!    pixels with the scene's camera; metric scale and the box follow as with precomputed
//!    matches.
//!
//! One deviation: pass 1 solves with the crop's true camera (the scene's intrinsics mapped
//! into crop pixels) rather than the render camera, so its pose is already in the scene's
//! geometry and pass 2 re-renders exactly what the crop shows.

use la3d_formats::mask::Mask;
use la3d_geometry::frames::{opencv_from_yup, Similarity3};
use la3d_geometry::mesh::TriangleMesh;
use la3d_geometry::pnp::{solve_pnp_ransac, PnpRansacConfig};
use la3d_geometry::raster::{point_at, render_into, Render, RenderOptions};
use la3d_geometry::{PinholeCamera, Point2, Point3, Rotation3, Vector3};
use la3d_models::{MatcherModel, ModelError, PixelMatch, RgbImage, RgbaImage};
use nalgebra::Translation3;

use crate::crop::ObjectCrop;
use crate::{object_stage_with_matches, Failure, ObjectResult, PipelineConfig, SceneGeometry};

pub const AZIMUTHS: usize = 8;
pub const RENDER_SIDE_PX: u32 = 512;
pub const RENDER_FOCAL_PX: f64 = 560.44;
pub const RENDER_DISTANCE: f64 = 1.5;
/// Matches this close to either image's border are dropped, pixels.
pub const BORDER_PX: f64 = 3.0;

#[derive(Debug)]
pub enum MatcherError {
    Model(ModelError),
    Failure(Failure),
}

impl From<Failure> for MatcherError {
    fn from(f: Failure) -> Self {
        MatcherError::Failure(f)
    }
}

/// The mesh centred on its bounding box and scaled so its longest side is 1 (how
/// image-to-3D models normalise; the metric scale comes from depth later).
pub fn normalised(mesh: &TriangleMesh) -> Option<TriangleMesh> {
    let (lo, hi) = mesh.bounds()?;
    let side = (hi - lo).max();
    if !(side.is_finite() && side > 0.0) {
        return None;
    }
    let center = nalgebra::center(&lo, &hi);
    Some(mesh.map_positions(|p| Point3::from((p - center) / side)))
}

/// The camera looking at the normalised mesh from `azimuth_rad` about its +Y at
/// `elevation_deg`, [`RENDER_DISTANCE`] away (the same elevation convention as the
/// heading search).
pub fn view_pose(azimuth_rad: f64, elevation_deg: f64) -> Similarity3 {
    let rotation = Rotation3::from_axis_angle(&Vector3::x_axis(), -elevation_deg.to_radians())
        * Rotation3::from_axis_angle(&Vector3::y_axis(), azimuth_rad)
        * opencv_from_yup();
    Similarity3::from_parts(Translation3::new(0.0, 0.0, RENDER_DISTANCE), rotation, 1.0)
}

fn rgb_of(render: &Render) -> RgbImage {
    let bytes = render
        .rgb
        .as_deref()
        .unwrap_or_default()
        .as_flattened()
        .to_vec();
    // A shaded render has one colour per pixel; an unshaded one gives a black image.
    RgbImage::from_raw(render.width, render.height, bytes)
        .unwrap_or_else(|| RgbImage::new(render.width, render.height))
}

/// The crop's colour with everything outside the (completed) object black, as the
/// renders show their background.
fn query_of(completed: &RgbaImage) -> RgbImage {
    RgbImage::from_fn(completed.width(), completed.height(), |x, y| {
        let p = completed.get_pixel(x, y).0;
        if p[3] >= 128 {
            image::Rgb([p[0], p[1], p[2]])
        } else {
            image::Rgb([0, 0, 0])
        }
    })
}

fn away_from_border(p: [f64; 2], w: u32, h: u32) -> bool {
    p[0] >= BORDER_PX
        && p[1] >= BORDER_PX
        && p[0] <= f64::from(w) - 1.0 - BORDER_PX
        && p[1] <= f64::from(h) - 1.0 - BORDER_PX
}

/// Matches lifted to `(mesh point, query pixel)` pairs through the reference render's
/// depth; matches near a border or on pixels the mesh does not cover are dropped.
fn lift(
    matches: &[PixelMatch],
    query_size: (u32, u32),
    view: &Render,
    view_camera: &PinholeCamera,
    cam_from_mesh: &Similarity3,
) -> (Vec<Point3<f64>>, Vec<Point2<f64>>) {
    let mesh_from_cam = cam_from_mesh.inverse();
    let mut points = Vec::new();
    let mut pixels = Vec::new();
    for m in matches {
        if !away_from_border(m.query_px, query_size.0, query_size.1)
            || !away_from_border(m.reference_px, view.width, view.height)
        {
            continue;
        }
        let (col, row) = (m.reference_px[0].round(), m.reference_px[1].round());
        let Some(in_cam) = point_at(view, view_camera, col as u32, row as u32) else {
            continue;
        };
        points.push(mesh_from_cam * in_cam);
        pixels.push(Point2::new(m.query_px[0], m.query_px[1]));
    }
    (points, pixels)
}

/// The scene's camera seen through the crop: crop pixel `u` is original pixel
/// `origin + (u + 0.5) s` ([`ObjectCrop::to_original`]), so `u = (x - origin) / s - 0.5`.
fn crop_camera(scene: &PinholeCamera, crop: &ObjectCrop, side: u32) -> Option<PinholeCamera> {
    let s = crop.original_px_per_crop_px;
    PinholeCamera::new(
        scene.fx / s,
        scene.fy / s,
        (scene.cx - crop.origin_px[0]) / s - 0.5,
        (scene.cy - crop.origin_px[1]) / s - 0.5,
        side,
        side,
    )
    .ok()
}

/// Both passes and the box; also returns the milliseconds spent in the matcher.
#[allow(clippy::too_many_arguments)]
pub fn object_stage_with_matcher(
    scene: &SceneGeometry,
    mesh: &TriangleMesh,
    crop: &ObjectCrop,
    completed: &RgbaImage,
    elevation_deg: Option<f64>,
    matcher: &dyn MatcherModel,
    observed: &Mask,
    config: &PipelineConfig,
) -> Result<(ObjectResult, f64), MatcherError> {
    let started = std::time::Instant::now();
    mesh.validate().map_err(|e| Failure::MeshInvalid {
        message: e.to_string(),
    })?;
    let mesh = normalised(mesh).ok_or_else(|| Failure::MeshInvalid {
        message: "the mesh has no extent".into(),
    })?;
    let side = completed.width();
    let query = query_of(completed);
    let crop_cam = crop_camera(&scene.camera, crop, side).ok_or_else(|| Failure::PnpFailed {
        message: "the crop has no valid camera".into(),
    })?;
    let half = f64::from(RENDER_SIDE_PX) / 2.0 - 0.5;
    let render_cam = PinholeCamera::new(
        RENDER_FOCAL_PX,
        RENDER_FOCAL_PX,
        half,
        half,
        RENDER_SIDE_PX,
        RENDER_SIDE_PX,
    )
    .map_err(|e| Failure::PnpFailed {
        message: e.to_string(),
    })?;
    let options = RenderOptions::default();
    let pnp_config = PnpRansacConfig {
        max_iterations: config.pnp_iterations,
        reprojection_threshold_px: config.pnp_threshold_px,
        confidence: config.pnp_confidence,
        seed: config.seed,
        ..Default::default()
    };
    let mut matcher_ms = 0.0;
    let mut timed_match = |a: &RgbImage, b: &RgbImage| {
        let started = std::time::Instant::now();
        let m = matcher.matches(a, b).map_err(MatcherError::Model);
        matcher_ms += started.elapsed().as_secs_f64() * 1e3;
        m
    };
    let elevation = elevation_deg.unwrap_or(0.0);
    let mut view = Render::empty();
    let mut best: Option<(usize, Similarity3)> = None;
    let mut last_error = String::from("no view gave 6 usable matches");
    for k in 0..AZIMUTHS {
        let azimuth = k as f64 * std::f64::consts::TAU / AZIMUTHS as f64;
        let pose = view_pose(azimuth, elevation);
        render_into(&mut view, &mesh, &render_cam, &pose, &options);
        let matches = timed_match(&query, &rgb_of(&view))?;
        let (points, pixels) = lift(&matches, (side, side), &view, &render_cam, &pose);
        if points.len() < 6 {
            continue;
        }
        match solve_pnp_ransac(&points, &pixels, &crop_cam, &pnp_config) {
            Ok(s) if best.as_ref().is_none_or(|(n, _)| s.inliers.len() > *n) => {
                best = Some((
                    s.inliers.len(),
                    Similarity3::from_isometry(s.cam_from_obj, 1.0),
                ));
            }
            Ok(_) => {}
            Err(e) => last_error = e.to_string(),
        }
    }
    let (_, first_pose) = best.ok_or(Failure::PnpFailed {
        message: format!("first pass, every azimuth: {last_error}"),
    })?;
    // Second pass: what the crop would show at the first pose, matched again; the query's
    // pixels go back to the original image for PnP with the scene's camera.
    render_into(&mut view, &mesh, &crop_cam, &first_pose, &options);
    let matches = timed_match(&query, &rgb_of(&view))?;
    let (points, pixels) = lift(&matches, (side, side), &view, &crop_cam, &first_pose);
    let rows: Vec<[f64; 5]> = points
        .iter()
        .zip(&pixels)
        .map(|(p, q)| {
            let [u, v] = crop.to_original([q.x, q.y]);
            [u, v, p.x, p.y, p.z]
        })
        .collect();
    let mut result = object_stage_with_matches(scene, &mesh, &rows, observed, config)?;
    result.diagnostics.pose = "matcher";
    // The pose's geometry: both passes' renders, lifting and PnP, without the matcher's
    // own time (a model's, reported apart).
    let times = &mut result.diagnostics.stage_ms;
    let elapsed_ms = started.elapsed().as_secs_f64() * 1e3;
    times.pose = (elapsed_ms - matcher_ms - times.scale - times.box_fit).max(times.pose);
    Ok((result, matcher_ms))
}
