//! A plane from 3D points with outliers: RANSAC on three-point hypotheses whose normal lies
//! within an angle of an expected direction, refined by least squares on the inliers. The
//! baseline labeler finds the ground this way.

use rand::seq::index::sample;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use thiserror::Error;

use crate::{Point3, Vector3};

/// `normal . p + offset = 0`, `normal` a unit vector.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plane {
    pub normal: Vector3<f64>,
    pub offset_m: f64,
}

impl Plane {
    /// Signed distance, metres: positive on the side the normal points to.
    pub fn signed_distance(&self, p: &Point3<f64>) -> f64 {
        self.normal.dot(&p.coords) + self.offset_m
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlaneRansacConfig {
    pub iterations: usize,
    /// Inlier distance, metres.
    pub threshold_m: f64,
    /// Expected normal direction (either sign) and the largest angle from it, radians.
    pub expected_normal: Vector3<f64>,
    pub max_angle_rad: f64,
    pub seed: u64,
}

impl Default for PlaneRansacConfig {
    fn default() -> Self {
        Self {
            iterations: 300,
            threshold_m: 0.05,
            expected_normal: -Vector3::y(),
            max_angle_rad: 35f64.to_radians(),
            seed: 0,
        }
    }
}

#[derive(Debug, Error, Clone, PartialEq)]
pub enum PlaneError {
    #[error("{got} points; a plane needs at least {needed}")]
    TooFewPoints { needed: usize, got: usize },
    #[error("no plane within the allowed angle has {needed} inliers")]
    NotFound { needed: usize },
}

/// Least-squares plane through points: the centroid and the direction of least spread.
fn least_squares(points: &[Point3<f64>]) -> Option<Plane> {
    let n = points.len() as f64;
    let centroid = points.iter().map(|p| p.coords).sum::<Vector3<f64>>() / n;
    let mut cov = nalgebra::Matrix3::zeros();
    for p in points {
        let d = p.coords - centroid;
        cov += d * d.transpose();
    }
    let eig = cov.symmetric_eigen();
    let (i, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    let normal = eig.eigenvectors.column(i).into_owned().normalize();
    normal.iter().all(|v| v.is_finite()).then(|| Plane {
        normal,
        offset_m: -normal.dot(&centroid),
    })
}

/// The plane with the most inliers among hypotheses within the allowed angle, refined on
/// its inliers; the normal is turned towards `expected_normal`. Also returns the inliers'
/// count. At least `min_inliers` (and 3) are required.
pub fn fit_plane_ransac(
    points: &[Point3<f64>],
    config: &PlaneRansacConfig,
    min_inliers: usize,
) -> Result<(Plane, usize), PlaneError> {
    let needed = min_inliers.max(3);
    if points.len() < needed {
        return Err(PlaneError::TooFewPoints {
            needed,
            got: points.len(),
        });
    }
    let expected = config.expected_normal.normalize();
    let cos_max = config.max_angle_rad.cos();
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let mut best: Option<(Plane, usize)> = None;
    let count = |plane: &Plane| {
        points
            .iter()
            .filter(|p| plane.signed_distance(p).abs() <= config.threshold_m)
            .count()
    };
    for _ in 0..config.iterations {
        let idx = sample(&mut rng, points.len(), 3);
        let (a, b, c) = (
            points[idx.index(0)],
            points[idx.index(1)],
            points[idx.index(2)],
        );
        let cross = (b - a).cross(&(c - a));
        let norm = cross.norm();
        if norm.is_nan() || norm <= 1e-12 {
            continue;
        }
        let mut normal = cross / norm;
        if normal.dot(&expected) < 0.0 {
            normal = -normal;
        }
        if normal.dot(&expected) < cos_max {
            continue;
        }
        let plane = Plane {
            normal,
            offset_m: -normal.dot(&a.coords),
        };
        let n = count(&plane);
        if best.is_none_or(|(_, m)| n > m) {
            best = Some((plane, n));
        }
    }
    let (plane, n) = best.ok_or(PlaneError::NotFound { needed })?;
    if n < needed {
        return Err(PlaneError::NotFound { needed });
    }
    let inliers: Vec<Point3<f64>> = points
        .iter()
        .filter(|p| plane.signed_distance(p).abs() <= config.threshold_m)
        .copied()
        .collect();
    let mut refined = least_squares(&inliers).ok_or(PlaneError::NotFound { needed })?;
    if refined.normal.dot(&expected) < 0.0 {
        refined = Plane {
            normal: -refined.normal,
            offset_m: -refined.offset_m,
        };
    }
    let n = count(&refined);
    Ok((refined, n))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn finds_a_tilted_ground_among_outliers() {
        let seed = 41;
        eprintln!("seed {seed}");
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        for trial in 0..50 {
            // A ground 1.5 m below a camera pitched down by up to 25 degrees.
            let pitch: f64 = rng.gen_range(0.0..25f64.to_radians());
            let roll: f64 = rng.gen_range(-3f64.to_radians()..3f64.to_radians());
            let rot = nalgebra::Rotation3::from_euler_angles(pitch, 0.0, roll);
            let up = rot * -Vector3::y();
            let height = rng.gen_range(1.0..2.0);
            let mut points = Vec::new();
            for _ in 0..600 {
                let (x, z) = (rng.gen_range(-4.0..4.0), rng.gen_range(1.0..15.0));
                let on = rot * Vector3::new(x, height, z) + up * rng.gen_range(-0.01..0.01);
                points.push(Point3::from(on));
            }
            for _ in 0..400 {
                points.push(Point3::new(
                    rng.gen_range(-4.0..4.0),
                    rng.gen_range(-2.0..2.0),
                    rng.gen_range(1.0..15.0),
                ));
            }
            let config = PlaneRansacConfig {
                seed: trial,
                ..Default::default()
            };
            let (plane, inliers) = fit_plane_ransac(&points, &config, 50).unwrap();
            let angle = plane.normal.dot(&up).clamp(-1.0, 1.0).acos().to_degrees();
            assert!(angle < 0.5, "trial {trial}: normal off by {angle} deg");
            assert!(
                (plane.offset_m - height).abs() < 0.02,
                "trial {trial}: {plane:?}"
            );
            assert!(inliers >= 600, "{inliers}");
        }
    }

    #[test]
    fn refuses_too_few_points_and_walls() {
        let wall: Vec<Point3<f64>> = (0..100)
            .map(|i| Point3::new(f64::from(i % 10), f64::from(i / 10), 5.0))
            .collect();
        assert!(matches!(
            fit_plane_ransac(&wall, &PlaneRansacConfig::default(), 10),
            Err(PlaneError::NotFound { .. })
        ));
        assert!(matches!(
            fit_plane_ransac(&wall[..2], &PlaneRansacConfig::default(), 1),
            Err(PlaneError::TooFewPoints { .. })
        ));
    }
}
