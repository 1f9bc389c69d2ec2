//! The object stage without a matcher and without matches: a search over headings. The
//! mesh stands upright on the scene's ground (its +Y along the ground normal); for each
//! heading its silhouette is fitted to the observed mask's box (size and position), and
//! scored by mask IoU; the best few are given metric scale by the depth ratio, and the one
//! whose rendered depth agrees best with the observed depth wins (that also settles the
//! front/back ambiguity that silhouettes leave).

use la3d_formats::mask::Mask;
use la3d_geometry::depth_scale::median_depth_ratio_masked;
use la3d_geometry::frames::{opencv_from_yup, rotation_between, Similarity3};
use la3d_geometry::mesh::TriangleMesh;
use la3d_geometry::plane::Plane;
use la3d_geometry::raster::{render_into, Render, RenderOptions};
use la3d_geometry::{DepthMap, PinholeCamera, Point2, Rotation3, Vector3};
use nalgebra::Translation3;

use crate::{
    box_of_posed_mesh, box_quality, depth_residual, mask_iou, Diagnostics, Failure, ObjectResult,
    PipelineConfig, SceneGeometry, StageTimes,
};

/// Headings tried, evenly over the full turn.
const HEADINGS: usize = 24;
/// Silhouette-fitting rounds per heading.
const FIT_ROUNDS: usize = 3;
/// Headings kept for the depth check.
const KEEP: usize = 4;
/// The silhouette search renders at most this many pixels along the crop's longer side:
/// mask IoU needs no more, and a large object's full crop made the search 3x slower.
const SEARCH_SIDE_PX: f64 = 160.0;

struct Crop {
    camera: PinholeCamera,
    mask: Vec<bool>,
    depth: DepthMap,
}

/// The mask's box grown by half its size on each side, as a smaller camera: renders cost
/// the crop's pixels, not the image's.
fn crop(scene: &SceneGeometry, observed: &Mask) -> Option<Crop> {
    let b = observed.bounds()?;
    let (w, h) = (scene.camera.width as i64, scene.camera.height as i64);
    let (bw, bh) = (
        i64::from(b.max_col - b.min_col + 1),
        i64::from(b.max_row - b.min_row + 1),
    );
    let x0 = (i64::from(b.min_col) - bw / 2).max(0);
    let y0 = (i64::from(b.min_row) - bh / 2).max(0);
    let x1 = (i64::from(b.max_col) + bw / 2 + 1).min(w);
    let y1 = (i64::from(b.max_row) + bh / 2 + 1).min(h);
    let (cw, ch) = ((x1 - x0) as usize, (y1 - y0) as usize);
    let c = &scene.camera;
    let camera = PinholeCamera::new(
        c.fx,
        c.fy,
        c.cx - x0 as f64,
        c.cy - y0 as f64,
        cw as u32,
        ch as u32,
    )
    .ok()?;
    let (x0, y0) = (x0 as usize, y0 as usize);
    let mut mask = vec![false; cw * ch];
    let mut depth = vec![DepthMap::INVALID; cw * ch];
    for r in 0..ch {
        for col in 0..cw {
            let i = (y0 + r) * w as usize + x0 + col;
            mask[r * cw + col] = observed.bits[i];
            depth[r * cw + col] = scene.depth.values_m[i];
        }
    }
    let depth = DepthMap::new(cw as u32, ch as u32, depth).ok()?;
    Some(Crop {
        camera,
        mask,
        depth,
    })
}

impl Crop {
    /// The same view at most `side` pixels along its longer side (nearest sampling of the
    /// mask; the depth is not carried, the search does not read it).
    fn downscaled(&self, side: f64) -> Option<Crop> {
        let (w, h) = (self.camera.width, self.camera.height);
        let s = (side / f64::from(w.max(h))).min(1.0);
        if s >= 1.0 {
            return Some(Crop {
                camera: self.camera,
                mask: self.mask.clone(),
                depth: DepthMap::invalid(w, h),
            });
        }
        let (sw, sh) = (
            ((f64::from(w) * s).ceil() as u32).max(1),
            ((f64::from(h) * s).ceil() as u32).max(1),
        );
        let camera = self.camera.scaled(s, s, sw, sh).ok()?;
        let mut mask = Vec::with_capacity(sw as usize * sh as usize);
        for y in 0..sh {
            let sy = (((f64::from(y) + 0.5) / s) as u32).min(h - 1);
            for x in 0..sw {
                let sx = (((f64::from(x) + 0.5) / s) as u32).min(w - 1);
                mask.push(self.mask[(sy * w + sx) as usize]);
            }
        }
        Some(Crop {
            camera,
            mask,
            depth: DepthMap::invalid(sw, sh),
        })
    }
}

/// Box of set pixels: (min col, min row, max col, max row).
fn pixel_box(bits: &[bool], width: usize) -> Option<(f64, f64, f64, f64)> {
    let mut b: Option<(usize, usize, usize, usize)> = None;
    for (i, _) in bits.iter().enumerate().filter(|(_, v)| **v) {
        let (c, r) = (i % width, i / width);
        b = Some(match b {
            None => (c, r, c, r),
            Some((a, bb, cc, d)) => (a.min(c), bb.min(r), cc.max(c), d.max(r)),
        });
    }
    b.map(|(a, bb, c, d)| (a as f64, bb as f64, c as f64 + 1.0, d as f64 + 1.0))
}

/// Pose search and box for one object. `elevation_deg` (the camera's look-down angle on
/// the object) stands in for the ground when the scene has none.
pub fn object_stage_model_free(
    scene: &SceneGeometry,
    ground: Option<&Plane>,
    elevation_deg: Option<f64>,
    mesh: &TriangleMesh,
    observed: &Mask,
    config: &PipelineConfig,
) -> Result<ObjectResult, Failure> {
    mesh.validate().map_err(|e| Failure::MeshInvalid {
        message: e.to_string(),
    })?;
    let started = std::time::Instant::now();
    let crop = crop(scene, observed).ok_or(Failure::NoMaskOverlap)?;
    let search = crop
        .downscaled(SEARCH_SIDE_PX)
        .ok_or(Failure::NoMaskOverlap)?;
    let cw = search.camera.width as usize;
    let target = pixel_box(&search.mask, cw).ok_or(Failure::NoMaskOverlap)?;
    let mut observed_depths: Vec<f64> = crop
        .mask
        .iter()
        .zip(&crop.depth.values_m)
        .filter(|(m, d)| **m && DepthMap::is_valid_value(**d))
        .map(|(_, d)| f64::from(*d))
        .collect();
    let distance =
        la3d_geometry::ransac::median(&mut observed_depths).ok_or(Failure::NoMaskOverlap)?;

    let up_in_cam = match (ground, elevation_deg) {
        (Some(g), _) => g.normal,
        (None, Some(e)) => {
            Rotation3::from_axis_angle(&Vector3::x_axis(), -e.to_radians()) * -Vector3::y()
        }
        (None, None) => -Vector3::y(),
    };
    let cam_from_level = rotation_between(&-Vector3::y(), &up_in_cam);
    let lo = mesh
        .positions
        .iter()
        .fold(Vector3::repeat(f64::MAX), |m, p| m.inf(&p.coords));
    let hi = mesh
        .positions
        .iter()
        .fold(Vector3::repeat(f64::MIN), |m, p| m.sup(&p.coords));
    let mesh_center = (lo + hi) / 2.0;
    let mesh_size = (hi - lo).norm().max(1e-9);

    let options = RenderOptions {
        shade: false,
        ..Default::default()
    };
    let mut buffer = Render::empty();
    let pose = |rotation: &Rotation3<f64>, scale: f64, center: &Vector3<f64>| {
        // Scale and turn about the mesh's own centre, then put that centre at `center`.
        let t = center - rotation * (mesh_center * scale);
        Similarity3::from_parts(Translation3::from(t), *rotation, scale)
    };
    let (tcx, tcy) = ((target.0 + target.2) / 2.0, (target.1 + target.3) / 2.0);
    let target_h = (target.3 - target.1).max(target.2 - target.0);
    let mut candidates = Vec::with_capacity(HEADINGS);
    for k in 0..HEADINGS {
        let heading = k as f64 * std::f64::consts::TAU / HEADINGS as f64;
        let rotation = cam_from_level
            * Rotation3::from_axis_angle(&Vector3::y_axis(), heading)
            * opencv_from_yup();
        // Start about the right size at the observed distance, centred on the mask.
        let mut scale = target_h * distance / search.camera.fy / mesh_size;
        let mut center = search.camera.unproject(&Point2::new(tcx, tcy), distance);
        for _ in 0..FIT_ROUNDS {
            render_into(
                &mut buffer,
                mesh,
                &search.camera,
                &pose(&rotation, scale, &center.coords),
                &options,
            );
            let Some(got) = pixel_box(&buffer.mask, cw) else {
                break;
            };
            let got_h = (got.3 - got.1).max(got.2 - got.0).max(1.0);
            scale *= target_h / got_h;
            let (gcx, gcy) = ((got.0 + got.2) / 2.0, (got.1 + got.3) / 2.0);
            // Move the centre along its depth so the silhouette's centre lands on the mask's.
            let z = center.z;
            let shifted = search.camera.unproject(
                &(search.camera.project_unchecked(&center)
                    + nalgebra::Vector2::new(tcx - gcx, tcy - gcy)),
                z,
            );
            center = shifted;
        }
        render_into(
            &mut buffer,
            mesh,
            &search.camera,
            &pose(&rotation, scale, &center.coords),
            &options,
        );
        // The IoU of the pose kept (after the last size and centre update), which is the
        // one the candidates are ranked by and the box is reported with.
        let iou = mask_iou(&buffer.mask, &search.mask);
        candidates.push((iou, rotation, scale, center, heading));
    }
    candidates.sort_by(|a, b| b.0.total_cmp(&a.0));
    let search_ms = started.elapsed().as_secs_f64() * 1e3;
    let scale_started = std::time::Instant::now();
    let mut best: Option<(f64, f64, Similarity3, f64)> = None;
    for (_, rotation, scale, center, _) in candidates.into_iter().take(KEEP) {
        let unit = pose(&rotation, scale, &center.coords);
        render_into(&mut buffer, mesh, &crop.camera, &unit, &options);
        // Reported at the crop's full resolution, not the search's.
        let iou = mask_iou(&buffer.mask, &crop.mask);
        let Ok((ratio, used)) =
            median_depth_ratio_masked(&crop.depth, &buffer.depth, &crop.mask, &buffer.mask)
        else {
            continue;
        };
        if used == 0 || !(ratio.is_finite() && ratio > 0.0) {
            continue;
        }
        let residual = depth_residual(&buffer.depth, &crop.depth, &crop.mask, ratio);
        // Scaling about the camera keeps the silhouette; the crop only moved the principal
        // point, so the pose holds in the full image too.
        let metric = Similarity3::from_scaling(ratio) * unit;
        if best.is_none_or(|(r, _, _, _)| residual < r) {
            best = Some((residual, iou, metric, ratio));
        }
    }
    let (depth_residual, iou, cam_from_mesh, metric_scale) = best.ok_or(Failure::NoMaskOverlap)?;
    let scale_ms = scale_started.elapsed().as_secs_f64() * 1e3;
    let box_started = std::time::Instant::now();
    let box_in_cam = box_of_posed_mesh(mesh, &cam_from_mesh, config)?;
    let (depth_term, score) = box_quality(&box_in_cam, iou, depth_residual, config);
    Ok(ObjectResult {
        box_in_cam,
        cam_from_mesh,
        diagnostics: Diagnostics {
            pose: "model_free",
            pnp_inliers: 0,
            pnp_inlier_ratio: 0.0,
            reprojection_rmse_px: 0.0,
            mask_iou: iou,
            depth_residual,
            metric_scale,
            depth_term,
            score,
            stage_ms: StageTimes {
                pose: search_ms,
                scale: scale_ms,
                box_fit: box_started.elapsed().as_secs_f64() * 1e3,
            },
        },
    })
}
