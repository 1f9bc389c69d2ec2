//! Oriented 3D boxes in Omni3D's conventions.
//!
//! A box is a centre in the camera frame (metres), dimensions `[w, h, l]` (metres) and the
//! rotation `cam_from_obj`. Its local half-extents are `(l/2, h/2, w/2)` along local
//! `(x, y, z)`, so `w` is the extent along local z, `h` along local y and `l` along local x.
//! Corners are `cam_from_obj * local + center`, in Omni3D / PyTorch3D order:
//! v0 (-x,-y,-z), v1 (+x,-y,-z), v2 (+x,+y,-z), v3 (-x,+y,-z), then v4..v7 the same with +z.

use nalgebra::{Matrix3, Point3, Rotation3, Vector3};
use thiserror::Error;

use crate::frames::nearest_rotation;

/// Signs of the local corner coordinates in Omni3D order, per axis.
const CORNER_SIGNS: [[f64; 3]; 8] = [
    [-1.0, -1.0, -1.0],
    [1.0, -1.0, -1.0],
    [1.0, 1.0, -1.0],
    [-1.0, 1.0, -1.0],
    [-1.0, -1.0, 1.0],
    [1.0, -1.0, 1.0],
    [1.0, 1.0, 1.0],
    [-1.0, 1.0, 1.0],
];

/// Corner pairs that are edges along local x, y and z.
const EDGES_X: [(usize, usize); 4] = [(0, 1), (3, 2), (4, 5), (7, 6)];
const EDGES_Y: [(usize, usize); 4] = [(0, 3), (1, 2), (4, 7), (5, 6)];
const EDGES_Z: [(usize, usize); 4] = [(0, 4), (1, 5), (2, 6), (3, 7)];

#[derive(Debug, Error, Clone, PartialEq)]
pub enum BoxError {
    #[error("box dimensions must be finite and positive, got [w, h, l] = {0:?}")]
    BadDimensions([f64; 3]),
    #[error("box centre must be finite, got {0:?}")]
    BadCenter([f64; 3]),
    #[error("corners are degenerate (an edge direction has zero length)")]
    Degenerate,
    #[error("corners are mirrored (left-handed): not a rotation of Omni3D's corner order")]
    Mirrored,
    #[error(
        "R is not a rotation: |R^T R - I| = {deviation} (tolerance {tolerance}), det {determinant}"
    )]
    NotARotation {
        deviation: f64,
        determinant: f64,
        tolerance: f64,
    },
    #[error("corners are not a box: a corner lies {max_deviation_m} m from the fitted box (tolerance {tolerance_m} m)")]
    NotABox {
        max_deviation_m: f64,
        tolerance_m: f64,
    },
}

/// An oriented box; see the module documentation for its conventions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Box3D {
    /// Centre in the camera frame, metres.
    pub center_in_cam: Point3<f64>,
    /// `[w, h, l]` in metres: extents along local z, y and x.
    pub dimensions_whl_m: [f64; 3],
    /// Rotation taking object-frame vectors to the camera frame (Omni3D's `R_cam`).
    pub cam_from_obj: Rotation3<f64>,
}

impl Box3D {
    pub fn new(
        center_in_cam: Point3<f64>,
        dimensions_whl_m: [f64; 3],
        cam_from_obj: Rotation3<f64>,
    ) -> Result<Self, BoxError> {
        if !dimensions_whl_m.iter().all(|d| d.is_finite() && *d > 0.0) {
            return Err(BoxError::BadDimensions(dimensions_whl_m));
        }
        if !center_in_cam.iter().all(|c| c.is_finite()) {
            return Err(BoxError::BadCenter([
                center_in_cam.x,
                center_in_cam.y,
                center_in_cam.z,
            ]));
        }
        Ok(Self {
            center_in_cam,
            dimensions_whl_m,
            cam_from_obj,
        })
    }

    /// Half-extents along local (x, y, z) = (l/2, h/2, w/2).
    /// `R_cam` as Omni3D stores it, as rows: what [`Self::from_omni3d`] reads back.
    pub fn r_cam_rows(&self) -> [[f64; 3]; 3] {
        let m = self.cam_from_obj.matrix();
        [0, 1, 2].map(|i| [m[(i, 0)], m[(i, 1)], m[(i, 2)]])
    }

    /// A box from Omni3D's stored fields (`center_cam`, `dimensions`, `R_cam` as rows),
    /// refused unless `R_cam` is a rotation within `tolerance` (orthonormal, determinant 1);
    /// kept as given, not re-orthonormalised, so a stored box reads back exactly.
    pub fn from_omni3d(
        center_cam: [f64; 3],
        dimensions_whl_m: [f64; 3],
        r_cam_rows: [[f64; 3]; 3],
        tolerance: f64,
    ) -> Result<Self, BoxError> {
        let m = Matrix3::from_fn(|i, j| r_cam_rows[i][j]);
        let deviation = (m.transpose() * m - Matrix3::identity()).norm();
        let determinant = m.determinant();
        // NaN fails both comparisons.
        if !(deviation <= tolerance && (determinant - 1.0).abs() <= tolerance) {
            return Err(BoxError::NotARotation {
                deviation,
                determinant,
                tolerance,
            });
        }
        let [x, y, z] = center_cam;
        Self::new(
            Point3::new(x, y, z),
            dimensions_whl_m,
            Rotation3::from_matrix_unchecked(m),
        )
    }

    pub fn half_extents_local(&self) -> Vector3<f64> {
        let [w, h, l] = self.dimensions_whl_m;
        Vector3::new(l / 2.0, h / 2.0, w / 2.0)
    }

    pub fn volume_m3(&self) -> f64 {
        self.dimensions_whl_m.iter().product()
    }

    /// The 8 corners in the camera frame, Omni3D order.
    pub fn corners(&self) -> [Point3<f64>; 8] {
        let half = self.half_extents_local();
        CORNER_SIGNS.map(|s| {
            let local = Vector3::new(s[0] * half.x, s[1] * half.y, s[2] * half.z);
            self.center_in_cam + self.cam_from_obj * local
        })
    }

    /// Recovers the box from 8 corners in Omni3D order.
    ///
    /// Each local axis is the mean of its four parallel edges; the three directions are
    /// orthonormalised to the nearest rotation (SVD), which spreads float16 or float32
    /// rounding evenly instead of trusting one edge. The result must reproduce every input
    /// corner within `tolerance_m`, else the corners were not a box.
    pub fn from_corners(corners: &[Point3<f64>; 8], tolerance_m: f64) -> Result<Self, BoxError> {
        let mean_edge = |edges: &[(usize, usize); 4]| -> Vector3<f64> {
            edges
                .iter()
                .map(|&(a, b)| corners[b] - corners[a])
                .sum::<Vector3<f64>>()
                / 4.0
        };
        let (ex, ey, ez) = (
            mean_edge(&EDGES_X),
            mean_edge(&EDGES_Y),
            mean_edge(&EDGES_Z),
        );
        let (l, h, w) = (ex.norm(), ey.norm(), ez.norm());
        if ![l, h, w].iter().all(|d| d.is_finite() && *d > 0.0) {
            return Err(BoxError::Degenerate);
        }
        let directions = Matrix3::from_columns(&[ex / l, ey / h, ez / w]);
        if directions.determinant() <= 0.0 {
            return Err(BoxError::Mirrored);
        }
        let rotation = nearest_rotation(&directions).ok_or(BoxError::Degenerate)?;
        let center = Point3::from(corners.iter().map(|c| c.coords).sum::<Vector3<f64>>() / 8.0);
        let fitted = Self::new(center, [w, h, l], rotation)?;
        let max_deviation_m = fitted
            .corners()
            .iter()
            .zip(corners)
            .map(|(a, b)| (a - b).norm())
            .fold(0.0_f64, f64::max);
        // NaN deviations (non-finite corners) fail too.
        if max_deviation_m.is_nan() || max_deviation_m > tolerance_m {
            return Err(BoxError::NotABox {
                max_deviation_m,
                tolerance_m,
            });
        }
        Ok(fitted)
    }

    /// The box moved by a rigid transform `new_from_cam`.
    pub fn transformed(&self, new_from_cam: &crate::Rigid3) -> Self {
        Self {
            center_in_cam: new_from_cam * self.center_in_cam,
            dimensions_whl_m: self.dimensions_whl_m,
            cam_from_obj: new_from_cam.rotation * self.cam_from_obj,
        }
    }

    /// The box with its centre and dimensions multiplied by `s` (a scale about the camera
    /// origin, as the relative-layout metric applies it).
    pub fn scaled_about_camera(&self, s: f64) -> Self {
        Self {
            center_in_cam: Point3::from(self.center_in_cam.coords * s),
            dimensions_whl_m: self.dimensions_whl_m.map(|d| d * s),
            cam_from_obj: self.cam_from_obj,
        }
    }

    /// Whether a camera-frame point lies inside (or on) the box.
    pub fn contains(&self, point_in_cam: &Point3<f64>) -> bool {
        let local = self.cam_from_obj.inverse() * (point_in_cam - self.center_in_cam);
        let half = self.half_extents_local();
        local.x.abs() <= half.x && local.y.abs() <= half.y && local.z.abs() <= half.z
    }

    /// Omni3D's `behind_camera`: any corner with z <= 0.20 m.
    pub fn behind_camera(&self) -> bool {
        self.corners().iter().any(|c| c.z <= 0.20)
    }

    /// Mean z of the corners (the `depth` field of Omni3D predictions).
    pub fn mean_corner_depth_m(&self) -> f64 {
        self.corners().iter().map(|c| c.z).sum::<f64>() / 8.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn omni3d_fields_must_hold_a_rotation() {
        let r = Rotation3::from_euler_angles(0.3, -0.2, 1.1);
        let m = r.matrix();
        let rows = [0, 1, 2].map(|i| [m[(i, 0)], m[(i, 1)], m[(i, 2)]]);
        let b = Box3D::from_omni3d([0.0, 1.0, 4.0], [1.0, 2.0, 3.0], rows, 1e-9).unwrap();
        assert_eq!(b.cam_from_obj.matrix(), m);
        let mut skew = rows;
        skew[0][0] += 0.1;
        assert!(matches!(
            Box3D::from_omni3d([0.0; 3], [1.0; 3], skew, 1e-9),
            Err(BoxError::NotARotation { .. })
        ));
        let mut mirror = rows;
        mirror[2] = mirror[2].map(|v| -v);
        assert!(Box3D::from_omni3d([0.0; 3], [1.0; 3], mirror, 1e-9).is_err());
        let mut nan = rows;
        nan[1][1] = f64::NAN;
        assert!(Box3D::from_omni3d([0.0; 3], [1.0; 3], nan, 1e-9).is_err());
        assert!(Box3D::from_omni3d([0.0; 3], [0.0, 1.0, 1.0], rows, 1e-9).is_err());
    }

    #[test]
    fn corners_follow_omni3d_order() {
        let b = Box3D::new(Point3::origin(), [2.0, 4.0, 6.0], Rotation3::identity()).unwrap();
        let c = b.corners();
        // l = 6 along x, h = 4 along y, w = 2 along z.
        assert_eq!(c[0], Point3::new(-3.0, -2.0, -1.0));
        assert_eq!(c[1], Point3::new(3.0, -2.0, -1.0));
        assert_eq!(c[2], Point3::new(3.0, 2.0, -1.0));
        assert_eq!(c[3], Point3::new(-3.0, 2.0, -1.0));
        assert_eq!(c[6], Point3::new(3.0, 2.0, 1.0));
        assert_eq!(b.volume_m3(), 48.0);
    }

    #[test]
    fn round_trip_through_corners() {
        let b = Box3D::new(
            Point3::new(1.0, -0.5, 7.0),
            [0.5, 1.7, 0.8],
            Rotation3::from_euler_angles(0.3, -1.2, 0.05),
        )
        .unwrap();
        let back = Box3D::from_corners(&b.corners(), 1e-9).unwrap();
        assert!((back.center_in_cam - b.center_in_cam).norm() < 1e-12);
        for k in 0..3 {
            assert!((back.dimensions_whl_m[k] - b.dimensions_whl_m[k]).abs() < 1e-12);
        }
        assert!(crate::frames::rotation_angle_between(&back.cam_from_obj, &b.cam_from_obj) < 1e-9);
    }

    #[test]
    fn refuses_non_boxes_and_mirrors() {
        let b = Box3D::new(Point3::origin(), [1.0, 1.0, 1.0], Rotation3::identity()).unwrap();
        let mut c = b.corners();
        c[6].x += 0.2;
        assert!(matches!(
            Box3D::from_corners(&c, 1e-3),
            Err(BoxError::NotABox { .. })
        ));
        let mut mirrored = b.corners();
        for p in &mut mirrored {
            p.z = -p.z;
        }
        assert_eq!(
            Box3D::from_corners(&mirrored, 1e-3),
            Err(BoxError::Mirrored)
        );
        assert!(matches!(
            Box3D::from_corners(&[Point3::origin(); 8], 1e-3),
            Err(BoxError::Degenerate)
        ));
    }

    #[test]
    fn rejects_bad_dimensions() {
        assert!(Box3D::new(Point3::origin(), [0.0, 1.0, 1.0], Rotation3::identity()).is_err());
        assert!(Box3D::new(
            Point3::origin(),
            [f64::NAN, 1.0, 1.0],
            Rotation3::identity()
        )
        .is_err());
    }

    #[test]
    fn behind_camera_uses_omni3d_threshold() {
        let near = Box3D::new(
            Point3::new(0.0, 0.0, 0.69),
            [1.0, 1.0, 1.0],
            Rotation3::identity(),
        )
        .unwrap();
        assert!(near.behind_camera());
        let far = Box3D::new(
            Point3::new(0.0, 0.0, 0.71),
            [1.0, 1.0, 1.0],
            Rotation3::identity(),
        )
        .unwrap();
        assert!(!far.behind_camera());
    }
}
