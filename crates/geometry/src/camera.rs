//! Pinhole cameras, depth maps and point maps.

use nalgebra::{Matrix3, Point2, Point3};
use thiserror::Error;

/// Errors of camera construction and depth-map handling.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum CameraError {
    #[error("intrinsics must be finite with fx > 0 and fy > 0, got fx={fx}, fy={fy}")]
    BadFocal { fx: f64, fy: f64 },
    #[error("intrinsics matrix must have zero skew and last row [0, 0, 1], got {0:?}")]
    NotPinhole([[f64; 3]; 3]),
    #[error("image size must be positive, got {width}x{height}")]
    BadSize { width: u32, height: u32 },
    #[error("depth map has {got} values but {width}x{height} needs {expected}")]
    DepthSize {
        width: u32,
        height: u32,
        expected: usize,
        got: usize,
    },
}

/// Pinhole intrinsics in pixels together with the image size they belong to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PinholeCamera {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: u32,
    pub height: u32,
}

impl PinholeCamera {
    pub fn new(
        fx: f64,
        fy: f64,
        cx: f64,
        cy: f64,
        width: u32,
        height: u32,
    ) -> Result<Self, CameraError> {
        if !(fx.is_finite() && fy.is_finite() && fx > 0.0 && fy > 0.0) {
            return Err(CameraError::BadFocal { fx, fy });
        }
        if !(cx.is_finite() && cy.is_finite()) {
            return Err(CameraError::NotPinhole([
                [fx, 0.0, cx],
                [0.0, fy, cy],
                [0.0, 0.0, 1.0],
            ]));
        }
        if width == 0 || height == 0 {
            return Err(CameraError::BadSize { width, height });
        }
        Ok(Self {
            fx,
            fy,
            cx,
            cy,
            width,
            height,
        })
    }

    /// From a 3x3 matrix `K` (row-major, as Omni3D's `K` field stores it).
    pub fn from_k(k: [[f64; 3]; 3], width: u32, height: u32) -> Result<Self, CameraError> {
        let tol = 1e-9 * k[0][0].abs().max(1.0);
        if k[0][1].abs() > tol
            || k[1][0].abs() > tol
            || k[2][0].abs() > 1e-12
            || k[2][1].abs() > 1e-12
            || (k[2][2] - 1.0).abs() > 1e-12
        {
            return Err(CameraError::NotPinhole(k));
        }
        Self::new(k[0][0], k[1][1], k[0][2], k[1][2], width, height)
    }

    /// From intrinsics normalised by the image size, as MoGe returns them: row 0 divided by
    /// the width and row 1 by the height, with the origin at the image's top-left corner
    /// (pixel centres at `(i + 0.5) / W`). The half-pixel shift moves the principal point
    /// into la3d's convention, where pixel centres sit at integers.
    pub fn from_normalized(
        k_norm: [[f64; 3]; 3],
        width: u32,
        height: u32,
    ) -> Result<Self, CameraError> {
        let (w, h) = (f64::from(width), f64::from(height));
        let k = [
            [k_norm[0][0] * w, k_norm[0][1] * w, k_norm[0][2] * w - 0.5],
            [k_norm[1][0] * h, k_norm[1][1] * h, k_norm[1][2] * h - 0.5],
            k_norm[2],
        ];
        Self::from_k(k, width, height)
    }

    pub fn k(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    pub fn k_rows(&self) -> [[f64; 3]; 3] {
        [
            [self.fx, 0.0, self.cx],
            [0.0, self.fy, self.cy],
            [0.0, 0.0, 1.0],
        ]
    }

    /// Projects a camera-frame point; `None` when it is not in front of the camera.
    pub fn project(&self, point_in_cam: &Point3<f64>) -> Option<Point2<f64>> {
        if point_in_cam.z <= 0.0 {
            return None;
        }
        Some(self.project_unchecked(point_in_cam))
    }

    /// Projects without the in-front check (used where the caller already knows z > 0).
    #[inline]
    pub fn project_unchecked(&self, point_in_cam: &Point3<f64>) -> Point2<f64> {
        let inv_z = 1.0 / point_in_cam.z;
        Point2::new(
            self.fx * point_in_cam.x * inv_z + self.cx,
            self.fy * point_in_cam.y * inv_z + self.cy,
        )
    }

    /// The camera-frame point at pixel `(u, v)` whose z-depth is `depth_z_m`.
    #[inline]
    pub fn unproject(&self, pixel: &Point2<f64>, depth_z_m: f64) -> Point3<f64> {
        Point3::new(
            (pixel.x - self.cx) / self.fx * depth_z_m,
            (pixel.y - self.cy) / self.fy * depth_z_m,
            depth_z_m,
        )
    }

    /// The same camera for an image resized by `(sx, sy)`, with pixel centres kept at
    /// integers: `c' = (c + 0.5) * s - 0.5`.
    pub fn scaled(&self, sx: f64, sy: f64, width: u32, height: u32) -> Result<Self, CameraError> {
        Self::new(
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
            width,
            height,
        )
    }

    /// Horizontal field of view in radians.
    pub fn horizontal_fov_rad(&self) -> f64 {
        let w = f64::from(self.width);
        ((self.cx + 0.5) / self.fx).atan() + ((w - 0.5 - self.cx) / self.fx).atan()
    }
}

/// A z-depth map in metres. A value is valid when it is finite and positive; the marker
/// written for invalid pixels is NaN.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthMap {
    pub width: u32,
    pub height: u32,
    pub values_m: Vec<f32>,
}

/// The value the reference code writes for pixels without depth.
pub const REFERENCE_INVALID_DEPTH: f32 = 10000.0;

impl DepthMap {
    pub const INVALID: f32 = f32::NAN;

    pub fn new(width: u32, height: u32, values_m: Vec<f32>) -> Result<Self, CameraError> {
        let expected = width as usize * height as usize;
        if values_m.len() != expected {
            return Err(CameraError::DepthSize {
                width,
                height,
                expected,
                got: values_m.len(),
            });
        }
        Ok(Self {
            width,
            height,
            values_m,
        })
    }

    /// Reads values where `marker` (e.g. [`REFERENCE_INVALID_DEPTH`]) means "no depth".
    pub fn with_invalid_marker(
        width: u32,
        height: u32,
        mut values_m: Vec<f32>,
        marker: f32,
    ) -> Result<Self, CameraError> {
        for v in &mut values_m {
            if *v == marker {
                *v = Self::INVALID;
            }
        }
        Self::new(width, height, values_m)
    }

    pub fn invalid(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            values_m: vec![Self::INVALID; width as usize * height as usize],
        }
    }

    #[inline]
    pub fn is_valid_value(v: f32) -> bool {
        v.is_finite() && v > 0.0
    }

    #[inline]
    pub fn get(&self, col: u32, row: u32) -> Option<f32> {
        let v = self.values_m[row as usize * self.width as usize + col as usize];
        Self::is_valid_value(v).then_some(v)
    }

    pub fn valid_count(&self) -> usize {
        self.values_m
            .iter()
            .filter(|v| Self::is_valid_value(**v))
            .count()
    }
}

/// Camera-frame points, one per pixel, row-major; `None` where the depth was invalid.
#[derive(Debug, Clone, PartialEq)]
pub struct PointMap {
    pub width: u32,
    pub height: u32,
    pub points_in_cam: Vec<Option<Point3<f64>>>,
}

/// Unprojects every valid pixel of a z-depth map with the camera's intrinsics.
pub fn point_map_from_depth(
    camera: &PinholeCamera,
    depth: &DepthMap,
) -> Result<PointMap, CameraError> {
    if depth.width != camera.width || depth.height != camera.height {
        return Err(CameraError::DepthSize {
            width: camera.width,
            height: camera.height,
            expected: camera.width as usize * camera.height as usize,
            got: depth.values_m.len(),
        });
    }
    let mut points_in_cam = Vec::with_capacity(depth.values_m.len());
    for row in 0..depth.height {
        for col in 0..depth.width {
            points_in_cam.push(depth.get(col, row).map(|z| {
                camera.unproject(&Point2::new(f64::from(col), f64::from(row)), f64::from(z))
            }));
        }
    }
    Ok(PointMap {
        width: depth.width,
        height: depth.height,
        points_in_cam,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam() -> PinholeCamera {
        PinholeCamera::new(500.0, 480.0, 319.5, 239.5, 640, 480).unwrap()
    }

    #[test]
    fn project_then_unproject_is_identity() {
        let c = cam();
        let p = Point3::new(0.3, -0.2, 4.0);
        let px = c.project(&p).unwrap();
        assert!((px.x - (500.0 * 0.3 / 4.0 + 319.5)).abs() < 1e-12);
        let back = c.unproject(&px, 4.0);
        assert!((back - p).norm() < 1e-12);
    }

    #[test]
    fn points_behind_camera_do_not_project() {
        assert!(cam().project(&Point3::new(0.0, 0.0, -1.0)).is_none());
        assert!(cam().project(&Point3::new(0.0, 0.0, 0.0)).is_none());
    }

    #[test]
    fn rejects_skewed_or_bad_intrinsics() {
        let k = [[500.0, 1.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]];
        assert!(matches!(
            PinholeCamera::from_k(k, 640, 480),
            Err(CameraError::NotPinhole(_))
        ));
        assert!(PinholeCamera::new(-1.0, 1.0, 0.0, 0.0, 10, 10).is_err());
        assert!(PinholeCamera::new(1.0, 1.0, 0.0, 0.0, 0, 10).is_err());
    }

    #[test]
    fn normalized_intrinsics_put_the_centre_between_pixels() {
        let k_norm = [[0.8, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]];
        let c = PinholeCamera::from_normalized(k_norm, 640, 480).unwrap();
        assert_eq!((c.fx, c.fy), (512.0, 480.0));
        assert_eq!((c.cx, c.cy), (319.5, 239.5));
    }

    #[test]
    fn scaling_keeps_the_image_centre() {
        let c = cam().scaled(4.0, 4.0, 2560, 1920).unwrap();
        assert_eq!(c.cx, (319.5 + 0.5) * 4.0 - 0.5);
        assert_eq!(c.cx, 1279.5);
    }

    #[test]
    fn depth_map_to_point_map_marks_invalid_pixels() {
        let c = PinholeCamera::new(2.0, 2.0, 0.5, 0.5, 2, 2).unwrap();
        let d = DepthMap::with_invalid_marker(
            2,
            2,
            vec![1.0, REFERENCE_INVALID_DEPTH, -1.0, 2.0],
            REFERENCE_INVALID_DEPTH,
        )
        .unwrap();
        assert_eq!(d.valid_count(), 2);
        let pm = point_map_from_depth(&c, &d).unwrap();
        assert_eq!(pm.points_in_cam[0], Some(Point3::new(-0.25, -0.25, 1.0)));
        assert_eq!(pm.points_in_cam[1], None);
        assert_eq!(pm.points_in_cam[2], None);
        assert_eq!(pm.points_in_cam[3], Some(Point3::new(0.5, 0.5, 2.0)));
    }

    #[test]
    fn depth_map_size_is_checked() {
        assert!(matches!(
            DepthMap::new(2, 2, vec![1.0; 3]),
            Err(CameraError::DepthSize { expected: 4, .. })
        ));
    }
}
