//! Fitting an upright box to points: the reference's rule and a better yaw rule.
//!
//! The up direction is mapped onto camera -Y, the yaw is chosen in the horizontal plane,
//! and the box is the tight (optionally trimmed) extent of the points in the resulting
//! frame. Local +y of the result is the object's down direction and local x the yaw axis,
//! as LabelAny3D stores its boxes.

use nalgebra::{Matrix2, Point2, Point3, Rotation3, Vector3};
use thiserror::Error;

use crate::box3d::{Box3D, BoxError};
use crate::frames::rotation_between;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum BoxFitError {
    #[error("need at least {needed} finite points, got {got}")]
    TooFewPoints { needed: usize, got: usize },
    #[error("up vector must be finite and non-zero")]
    BadUp,
    #[error("trim percentile must be in [0, 50), got {0}")]
    BadTrim(f64),
    #[error(transparent)]
    Box(#[from] BoxError),
}

/// How the yaw in the horizontal plane is chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum YawRule {
    /// The reference: the major axis of a PCA of the horizontal coordinates. Ambiguous
    /// for footprints that are nearly square or round.
    #[default]
    Pca,
    /// The orientation of the minimum-area rectangle around the footprint's convex hull:
    /// exact for box-shaped footprints, square or not.
    MinAreaFootprint,
}

#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BoxFitOptions {
    pub yaw: YawRule,
    /// Percentile trimmed at each end of each axis (0 = tight min/max).
    pub trim_percentile: f64,
}

/// Fits a box to camera-frame points given the object's up direction in the camera frame.
pub fn fit_upright_box(
    points_in_cam: &[Point3<f64>],
    up_in_cam: &Vector3<f64>,
    options: &BoxFitOptions,
) -> Result<Box3D, BoxFitError> {
    let pts: Vec<Point3<f64>> = points_in_cam
        .iter()
        .filter(|p| p.iter().all(|v| v.is_finite()))
        .copied()
        .collect();
    if pts.len() < 4 {
        return Err(BoxFitError::TooFewPoints {
            needed: 4,
            got: pts.len(),
        });
    }
    if !(up_in_cam.iter().all(|v| v.is_finite()) && up_in_cam.norm() > 0.0) {
        return Err(BoxFitError::BadUp);
    }
    if !(0.0..50.0).contains(&options.trim_percentile) {
        return Err(BoxFitError::BadTrim(options.trim_percentile));
    }
    let camera_up = -Vector3::y();
    let mut up = up_in_cam.normalize();
    if up.dot(&camera_up) < 0.0 {
        up = -up;
    }
    let level_from_cam = rotation_between(&up, &camera_up);
    let level: Vec<Point3<f64>> = pts.iter().map(|p| level_from_cam * p).collect();
    let footprint: Vec<Point2<f64>> = level.iter().map(|p| Point2::new(p.x, p.z)).collect();
    let yaw = match options.yaw {
        YawRule::Pca => pca_yaw(&footprint),
        YawRule::MinAreaFootprint => {
            min_area_yaw(&footprint).unwrap_or_else(|| pca_yaw(&footprint))
        }
    };
    let (c, s) = (yaw.cos(), yaw.sin());
    // Columns: local x = yaw axis, local y = down (+y in the levelled frame), z = x × y.
    let level_from_obj = Rotation3::from_matrix_unchecked(nalgebra::Matrix3::new(
        c, 0.0, -s, 0.0, 1.0, 0.0, s, 0.0, c,
    ));
    let obj_from_level = level_from_obj.inverse();
    let local: Vec<Vector3<f64>> = level.iter().map(|p| obj_from_level * p.coords).collect();
    let mut lo = Vector3::zeros();
    let mut hi = Vector3::zeros();
    for axis in 0..3 {
        let mut values: Vec<f64> = local.iter().map(|p| p[axis]).collect();
        let (a, b) = trimmed_range(&mut values, options.trim_percentile);
        lo[axis] = a;
        hi[axis] = b;
    }
    let center_local = (lo + hi) / 2.0;
    let extent = hi - lo;
    let cam_from_obj = level_from_cam.inverse() * level_from_obj;
    let center = Point3::from(cam_from_obj * center_local);
    Ok(Box3D::new(
        center,
        [extent.z, extent.y, extent.x],
        cam_from_obj,
    )?)
}

/// Percentile range with linear interpolation (numpy's default).
fn trimmed_range(values: &mut [f64], percentile: f64) -> (f64, f64) {
    values.sort_by(f64::total_cmp);
    let at = |q: f64| {
        let pos = q / 100.0 * (values.len() - 1) as f64;
        let i = pos.floor() as usize;
        let f = pos - i as f64;
        if i + 1 < values.len() {
            values[i] * (1.0 - f) + values[i + 1] * f
        } else {
            values[i]
        }
    };
    (at(percentile), at(100.0 - percentile))
}

/// Angle of the major principal axis of 2D points (x, z), radians.
fn pca_yaw(points: &[Point2<f64>]) -> f64 {
    let n = points.len() as f64;
    let mean = points
        .iter()
        .map(|p| p.coords)
        .sum::<nalgebra::Vector2<f64>>()
        / n;
    let mut cov = Matrix2::zeros();
    for p in points {
        let d = p.coords - mean;
        cov += d * d.transpose();
    }
    // Closed form of the major eigenvector's angle for a symmetric 2x2 matrix.
    0.5 * (2.0 * cov[(0, 1)]).atan2(cov[(0, 0)] - cov[(1, 1)])
}

/// Andrew's monotone chain; counter-clockwise hull without repeated points.
pub fn convex_hull(points: &[Point2<f64>]) -> Vec<Point2<f64>> {
    let mut pts: Vec<Point2<f64>> = points.to_vec();
    pts.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    pts.dedup();
    if pts.len() < 3 {
        return pts;
    }
    let cross = |o: &Point2<f64>, a: &Point2<f64>, b: &Point2<f64>| {
        (a.x - o.x) * (b.y - o.y) - (a.y - o.y) * (b.x - o.x)
    };
    let mut hull: Vec<Point2<f64>> = Vec::with_capacity(2 * pts.len());
    // Lower hull left to right, then upper hull right to left; the upper pass must not pop
    // into the lower hull.
    for p in &pts {
        while hull.len() >= 2 && cross(&hull[hull.len() - 2], &hull[hull.len() - 1], p) <= 0.0 {
            hull.pop();
        }
        hull.push(*p);
    }
    let lower_len = hull.len() + 1;
    for p in pts.iter().rev().skip(1) {
        while hull.len() >= lower_len
            && cross(&hull[hull.len() - 2], &hull[hull.len() - 1], p) <= 0.0
        {
            hull.pop();
        }
        hull.push(*p);
    }
    hull.pop();
    hull
}

/// Yaw of the minimum-area enclosing rectangle (one side is collinear with a hull edge).
fn min_area_yaw(points: &[Point2<f64>]) -> Option<f64> {
    let hull = convex_hull(points);
    if hull.len() < 3 {
        return None;
    }
    let mut best: Option<(f64, f64)> = None;
    for i in 0..hull.len() {
        let e = hull[(i + 1) % hull.len()] - hull[i];
        let len = e.norm();
        if len == 0.0 {
            continue;
        }
        let (ux, uy) = (e.x / len, e.y / len);
        let (mut a0, mut a1, mut b0, mut b1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for p in &hull {
            let a = p.x * ux + p.y * uy;
            let b = -p.x * uy + p.y * ux;
            a0 = a0.min(a);
            a1 = a1.max(a);
            b0 = b0.min(b);
            b1 = b1.max(b);
        }
        let (da, db) = (a1 - a0, b1 - b0);
        let area = da * db;
        // Prefer the longer side as local x, as PCA does.
        let angle = if da >= db {
            uy.atan2(ux)
        } else {
            ux.atan2(-uy)
        };
        if best.is_none_or(|(a, _)| area < a) {
            best = Some((area, angle));
        }
    }
    best.map(|(_, angle)| angle)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn convex_hull_of_a_square_with_interior_points() {
        let pts: Vec<Point2<f64>> = [
            (0.0, 0.0),
            (2.0, 0.0),
            (1.0, 1.0),
            (2.0, 2.0),
            (0.0, 2.0),
            (1.0, 0.0),
            (0.5, 1.5),
        ]
        .iter()
        .map(|&(x, y)| Point2::new(x, y))
        .collect();
        let hull = convex_hull(&pts);
        assert_eq!(
            hull,
            vec![
                Point2::new(0.0, 0.0),
                Point2::new(2.0, 0.0),
                Point2::new(2.0, 2.0),
                Point2::new(0.0, 2.0)
            ]
        );
    }
}
