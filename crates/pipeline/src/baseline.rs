//! The baseline labeler, OVM3D-Det (the paper's baseline, Huang et al.), on the same
//! depth as the pipeline: the eroded mask lifted to points, levelled on the ground plane,
//! a PCA-yaw tight box, then the per-category size-prior correction with its
//! ray-tracing footprint search. And the estimate of visibility from masks that the
//! ensemble uses to choose between the baseline and LabelAny3D.
//!
//! Deviation: OVM3D-Det takes the ground from a "ground"/"floor" mask; COCO's 80
//! categories have none, so the ground is a RANSAC plane of the depth map's lower part
//! with its normal near the camera's up (the objects on it are its outliers).

use la3d_formats::mask::Mask;
use la3d_geometry::boxfit::{fit_upright_box, BoxFitOptions, YawRule};
use la3d_geometry::plane::{fit_plane_ransac, Plane, PlaneRansacConfig};
use la3d_geometry::{Box3D, DepthMap, Point3, Vector3};
use rand::seq::index::sample;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::priors::SizePrior;
use crate::{Failure, SceneGeometry};

/// Points lifted per object (the reference: 500).
const POINTS: usize = 500;

/// What the baseline did to a box, stored with it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BaselineDiagnostics {
    pub method: &'static str,
    pub points: usize,
    pub ground_found: bool,
    pub height_from_prior: bool,
    pub footprint_from_prior: bool,
    /// Share of the lifted points inside the final box.
    pub inside_fraction: f64,
    pub score: f64,
}

/// OVM3D-Det's mask erosion before lifting: 3x1 and 1x3 lines, AND-ed; indoor 12
/// vertical and 6 horizontal iterations, outdoor 4 and 4; 2 for masks under 10 rows or
/// columns.
pub fn erode_for_lifting(mask: &Mask, indoor: bool) -> Mask {
    let (vertical, horizontal) = if indoor { (12, 6) } else { (4, 4) };
    let (rows, cols) = mask.bounds().map_or((0, 0), |b| {
        (b.max_row - b.min_row + 1, b.max_col - b.min_col + 1)
    });
    let v = mask.erode_line(true, if rows < 10 { 2 } else { vertical });
    let h = mask.erode_line(false, if cols < 10 { 2 } else { horizontal });
    v.and(&h)
}

/// The ground plane of a scene, normal pointing up (towards the camera side), or `None`.
pub fn ground_plane(
    depth: &DepthMap,
    camera: &la3d_geometry::PinholeCamera,
    seed: u64,
) -> Option<Plane> {
    let (w, h) = (depth.width as usize, depth.height as usize);
    let step = ((w * h / 4000).max(1) as f64).sqrt().ceil() as usize;
    let mut points = Vec::new();
    for row in (h * 2 / 5..h).step_by(step.max(1)) {
        for col in (0..w).step_by(step.max(1)) {
            let z = depth.values_m[row * w + col];
            if DepthMap::is_valid_value(z) && z < 30.0 {
                points.push(camera.unproject(
                    &la3d_geometry::Point2::new(col as f64, row as f64),
                    f64::from(z),
                ));
            }
        }
    }
    let config = PlaneRansacConfig {
        seed,
        ..Default::default()
    };
    fit_plane_ransac(&points, &config, (points.len() / 10).max(30))
        .ok()
        .map(|(p, _)| p)
}

/// Entry distance along `o + t d` into the axis-aligned box `[lo, hi]`, if the ray hits.
fn ray_entry(
    o: &Vector3<f64>,
    d: &Vector3<f64>,
    lo: &Vector3<f64>,
    hi: &Vector3<f64>,
) -> Option<f64> {
    let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
    for a in 0..3 {
        if d[a].abs() < 1e-12 {
            if o[a] < lo[a] || o[a] > hi[a] {
                return None;
            }
            continue;
        }
        let (mut ta, mut tb) = ((lo[a] - o[a]) / d[a], (hi[a] - o[a]) / d[a]);
        if ta > tb {
            std::mem::swap(&mut ta, &mut tb);
        }
        t0 = t0.max(ta);
        t1 = t1.min(tb);
        if t0 > t1 {
            return None;
        }
    }
    Some(t0)
}

fn distance_to_box(p: &Vector3<f64>, lo: &Vector3<f64>, hi: &Vector3<f64>) -> f64 {
    let mut d2 = 0.0;
    for a in 0..3 {
        let excess = (lo[a] - p[a]).max(p[a] - hi[a]).max(0.0);
        d2 += excess * excess;
    }
    d2.sqrt()
}

/// OVM3D-Det's candidate score: the ray-tracing loss (how far each point lies behind the
/// box surface its camera ray meets first; the distance to the box for rays that miss)
/// plus `lambda` times the share of points outside.
fn footprint_loss(
    points: &[Vector3<f64>],
    camera: &Vector3<f64>,
    lo: &Vector3<f64>,
    hi: &Vector3<f64>,
    lambda: f64,
) -> f64 {
    let mut ray_loss = 0.0;
    let mut inside = 0usize;
    for p in points {
        let d = p - camera;
        ray_loss += match ray_entry(camera, &d, lo, hi) {
            Some(t) => ((1.0 - t) * d.norm()).abs(),
            None => distance_to_box(p, lo, hi),
        };
        inside += usize::from((0..3).all(|a| p[a] >= lo[a] - 1e-9 && p[a] <= hi[a] + 1e-9));
    }
    let n = points.len().max(1) as f64;
    ray_loss / n + lambda * (1.0 - inside as f64 / n)
}

/// The baseline's box for one object.
pub fn baseline_box(
    scene: &SceneGeometry,
    ground: Option<&Plane>,
    observed: &Mask,
    prior: &SizePrior,
    seed: u64,
) -> Result<(Box3D, BaselineDiagnostics), Failure> {
    let eroded = erode_for_lifting(observed, prior.indoor);
    let (w, h) = (scene.depth.width as usize, scene.depth.height as usize);
    let mut points = Vec::new();
    for (i, _) in eroded.bits.iter().enumerate().filter(|(_, b)| **b) {
        let z = scene
            .depth
            .values_m
            .get(i)
            .copied()
            .unwrap_or(DepthMap::INVALID);
        if DepthMap::is_valid_value(z) {
            points.push(scene.camera.unproject(
                &la3d_geometry::Point2::new((i % w) as f64, (i / w) as f64),
                f64::from(z),
            ));
        }
    }
    if points.len() < 10 || eroded.area() < 10 || h == 0 {
        return Err(Failure::MaskTooSmall {
            pixels: points.len(),
        });
    }
    if points.len() > POINTS {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let idx = sample(&mut rng, points.len(), POINTS);
        points = idx.iter().map(|i| points[i]).collect();
    }
    let up = ground.map_or(-Vector3::y(), |g| g.normal);
    let fitted = fit_upright_box(
        &points,
        &up,
        &BoxFitOptions {
            yaw: YawRule::Pca,
            ..Default::default()
        },
    )
    .map_err(|e| Failure::BoxFailed {
        message: e.to_string(),
    })?;
    // Work in the fitted box's frame: x along the yaw axis (l), y down (h), z (w).
    let obj_from_cam = fitted.cam_from_obj.inverse();
    let local: Vec<Vector3<f64>> = points
        .iter()
        .map(|p| obj_from_cam * (p - fitted.center_in_cam))
        .collect();
    let half = fitted.half_extents_local();
    let (mut lo, mut hi) = (-half, half);
    let [pw, ph, pl] = prior.whl_m;
    // The ground's height in the local frame (y points down, away from the normal).
    let ground_y = ground.map(|g| g.offset_m + g.normal.dot(&fitted.center_in_cam.coords));
    let height = hi.y - lo.y;
    let mut height_from_prior = false;
    if prior.indoor {
        if let Some(gy) = ground_y.filter(|gy| (gy - hi.y).abs() < 0.5) {
            hi.y = gy;
        }
        if height < 0.5 * ph {
            lo.y = hi.y - ph;
            height_from_prior = true;
        }
    } else if !(0.8 * ph..=1.2 * ph).contains(&height) {
        if let Some(gy) = ground_y {
            hi.y = gy;
        }
        lo.y = hi.y - ph;
        height_from_prior = true;
    }
    let (a, b) = (hi.x - lo.x, hi.z - lo.z);
    let close = |side: f64, target: f64| {
        if prior.indoor {
            side >= 0.5 * target
        } else {
            (0.8 * target..=1.2 * target).contains(&side)
        }
    };
    let footprint_ok = (close(a, pl) && close(b, pw)) || (close(a, pw) && close(b, pl));
    if !footprint_ok {
        let lambda = if prior.indoor { 5.0 } else { 10.0 };
        let camera = obj_from_cam * (Point3::origin() - fitted.center_in_cam);
        let mut best: Option<(f64, Vector3<f64>, Vector3<f64>)> = None;
        for (dx, dz) in [(pl, pw), (pw, pl)] {
            for (x_at_lo, z_at_lo) in [(true, true), (true, false), (false, true), (false, false)] {
                let (x0, x1) = if x_at_lo {
                    (lo.x, lo.x + dx)
                } else {
                    (hi.x - dx, hi.x)
                };
                let (z0, z1) = if z_at_lo {
                    (lo.z, lo.z + dz)
                } else {
                    (hi.z - dz, hi.z)
                };
                let c_lo = Vector3::new(x0, lo.y, z0);
                let c_hi = Vector3::new(x1, hi.y, z1);
                let loss = footprint_loss(&local, &camera, &c_lo, &c_hi, lambda);
                if best.is_none_or(|(l, _, _)| loss < l) {
                    best = Some((loss, c_lo, c_hi));
                }
            }
        }
        if let Some((_, c_lo, c_hi)) = best {
            lo = c_lo;
            hi = c_hi;
        }
    }
    let inside = local
        .iter()
        .filter(|p| (0..3).all(|a| p[a] >= lo[a] - 1e-9 && p[a] <= hi[a] + 1e-9))
        .count() as f64
        / local.len() as f64;
    let center_local = (lo + hi) / 2.0;
    let extent = hi - lo;
    let center = fitted.center_in_cam + fitted.cam_from_obj * center_local;
    let b =
        Box3D::new(center, [extent.z, extent.y, extent.x], fitted.cam_from_obj).map_err(|e| {
            Failure::BoxFailed {
                message: e.to_string(),
            }
        })?;
    Ok((
        b,
        BaselineDiagnostics {
            method: "ovm3d_det",
            points: local.len(),
            ground_found: ground.is_some(),
            height_from_prior,
            footprint_from_prior: !footprint_ok,
            inside_fraction: inside,
            score: inside,
        },
    ))
}

/// Visibility from masks alone: the share of the mask's outline that is neither on the
/// image border nor against another object that stands nearer. On a ground plane the
/// nearer of two touching objects is the one whose mask reaches lower in the image.
pub fn estimate_visibility(target: &Mask, others: &[&Mask]) -> f64 {
    let (w, h) = (target.width as i64, target.height as i64);
    let bottom = |m: &Mask| m.bounds().map_or(-1, |b| i64::from(b.max_row));
    let own_bottom = bottom(target);
    let nearer: Vec<&&Mask> = others
        .iter()
        .filter(|m| m.width == target.width && m.height == target.height && bottom(m) > own_bottom)
        .collect();
    let (mut outline, mut hidden) = (0usize, 0usize);
    let set = |m: &Mask, r: i64, c: i64| {
        r >= 0 && c >= 0 && r < h && c < w && m.bits[(r * w + c) as usize]
    };
    for r in 0..h {
        for c in 0..w {
            if !set(target, r, c) {
                continue;
            }
            let around = [(r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)];
            let edge: Vec<(i64, i64)> = around
                .into_iter()
                .filter(|&(rr, cc)| !set(target, rr, cc))
                .collect();
            if edge.is_empty() {
                continue;
            }
            outline += 1;
            let at_border = edge
                .iter()
                .any(|&(rr, cc)| rr < 0 || cc < 0 || rr >= h || cc >= w);
            let against_nearer = edge
                .iter()
                .any(|&(rr, cc)| nearer.iter().any(|m| set(m, rr, cc)));
            hidden += usize::from(at_border || against_nearer);
        }
    }
    if outline == 0 {
        0.0
    } else {
        1.0 - hidden as f64 / outline as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square(h: u32, w: u32, rows: std::ops::Range<u32>, cols: std::ops::Range<u32>) -> Mask {
        let mut bits = vec![false; (h * w) as usize];
        for r in rows {
            for c in cols.clone() {
                bits[(r * w + c) as usize] = true;
            }
        }
        Mask::new(h, w, bits).unwrap()
    }

    #[test]
    fn visibility_counts_the_border_and_nearer_neighbours_only() {
        let alone = square(40, 40, 10..20, 10..20);
        assert_eq!(estimate_visibility(&alone, &[]), 1.0);
        let cut = square(40, 40, 10..20, 0..10);
        let v = estimate_visibility(&cut, &[]);
        assert!(v > 0.6 && v < 0.9, "{v}");
        // A neighbour reaching lower in the image stands nearer and hides the shared edge.
        let nearer = square(40, 40, 12..30, 20..30);
        let farther = square(40, 40, 2..15, 20..30);
        let behind = estimate_visibility(&alone, &[&nearer]);
        assert!(behind < 0.95, "{behind}");
        assert_eq!(estimate_visibility(&alone, &[&farther]), 1.0);
    }

    #[test]
    fn the_ray_loss_prefers_the_box_whose_front_the_points_lie_on() {
        // Points on the front face (z = 0) of a 1 x 1 x 1 box seen from z = -5.
        let camera = Vector3::new(0.0, 0.0, -5.0);
        let points: Vec<Vector3<f64>> = (0..100)
            .map(|i| Vector3::new(f64::from(i % 10) / 10.0, f64::from(i / 10) / 10.0, 0.0))
            .collect();
        let lo = Vector3::new(0.0, 0.0, 0.0);
        let hi = Vector3::new(1.0, 1.0, 1.0);
        let right = footprint_loss(&points, &camera, &lo, &hi, 5.0);
        let shifted = footprint_loss(
            &points,
            &camera,
            &(lo - Vector3::new(0.0, 0.0, 0.5)),
            &(hi - Vector3::new(0.0, 0.0, 0.5)),
            5.0,
        );
        assert!(right < 1e-9, "{right}");
        assert!(shifted > 0.4, "{shifted}");
        assert_eq!(
            ray_entry(&camera, &Vector3::new(0.0, 5.0, 5.0), &lo, &hi),
            None
        );
    }
}
