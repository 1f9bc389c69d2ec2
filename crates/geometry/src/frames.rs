//! Rigid and similarity transforms, and the two axis conventions la3d meets.
//!
//! Transforms are nalgebra's matrix-backed isometry and similarity, so composition and
//! inversion come from a well-tested crate; this module adds the named conventions and
//! the helpers the pipeline needs.

use nalgebra::{Matrix3, Rotation3, Translation3, Unit, Vector3};

/// A rigid transform `a_from_b`: `a_from_b * point_in_b` is the point in frame `a`.
pub type Rigid3 = nalgebra::IsometryMatrix3<f64>;

/// A similarity transform (uniform scale, rotation, translation), e.g. `cam_from_mesh` for a
/// mesh in normalised units placed at metric scale.
pub type Similarity3 = nalgebra::SimilarityMatrix3<f64>;

/// Builds `a_from_b` from a rotation matrix and a translation.
pub fn rigid(rotation: Rotation3<f64>, translation: Vector3<f64>) -> Rigid3 {
    Rigid3::from_parts(Translation3::from(translation), rotation)
}

/// Builds a similarity `a_from_b` from scale, rotation and translation: `p_a = s R p_b + t`.
pub fn similarity(scale: f64, rotation: Rotation3<f64>, translation: Vector3<f64>) -> Similarity3 {
    Similarity3::from_parts(Translation3::from(translation), rotation, scale)
}

/// The rotation between OpenCV's camera convention (x right, y down, z forward) and the
/// +Y-up convention of glTF and of image-to-3D meshes (x right, y up, z towards the
/// viewer). It is a half-turn about x and its own inverse, so the same matrix serves as
/// `opencv_from_yup` and `yup_from_opencv`.
pub fn opencv_from_yup() -> Rotation3<f64> {
    Rotation3::from_matrix_unchecked(Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0))
}

/// See [`opencv_from_yup`]; the inverse is the same half-turn.
pub fn yup_from_opencv() -> Rotation3<f64> {
    opencv_from_yup()
}

/// The smallest rotation taking unit direction `from` onto unit direction `to`. For
/// opposite directions any half-turn about an axis perpendicular to `from` is smallest; one
/// is chosen deterministically.
pub fn rotation_between(from: &Vector3<f64>, to: &Vector3<f64>) -> Rotation3<f64> {
    let a = from.normalize();
    let b = to.normalize();
    let cos = a.dot(&b).clamp(-1.0, 1.0);
    let axis = a.cross(&b);
    let sin = axis.norm();
    if sin < 1e-12 {
        if cos > 0.0 {
            return Rotation3::identity();
        }
        // Half-turn about any axis perpendicular to `a`.
        let helper = if a.x.abs() < 0.9 {
            Vector3::x()
        } else {
            Vector3::y()
        };
        let perp = Unit::new_normalize(a.cross(&helper));
        return Rotation3::from_axis_angle(&perp, std::f64::consts::PI);
    }
    Rotation3::from_axis_angle(&Unit::new_unchecked(axis / sin), sin.atan2(cos))
}

/// Re-orthonormalises a near-rotation matrix to the closest rotation (in Frobenius norm),
/// with det = +1. Returns `None` when the matrix is degenerate or a reflection.
pub fn nearest_rotation(m: &Matrix3<f64>) -> Option<Rotation3<f64>> {
    if m.determinant() <= 0.0 || !m.iter().all(|v| v.is_finite()) {
        return None;
    }
    let svd = m.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut r = u * v_t;
    if r.determinant() < 0.0 {
        // Proven unreachable for det(m) > 0 up to rounding; flip the weakest axis if it
        // happens so the result stays a rotation.
        let mut u2 = u;
        let mut col = u2.column_mut(2);
        col.neg_mut();
        r = u2 * v_t;
    }
    Some(Rotation3::from_matrix_unchecked(r))
}

/// Angle in radians of the rotation `a * b^T` (the geodesic distance between rotations).
pub fn rotation_angle_between(a: &Rotation3<f64>, b: &Rotation3<f64>) -> f64 {
    // atan2 of sine and cosine stays accurate near 0, where acos((trace - 1) / 2) loses
    // half the digits.
    let m = (a * b.inverse()).into_inner();
    let sin = 0.5
        * Vector3::new(
            m[(2, 1)] - m[(1, 2)],
            m[(0, 2)] - m[(2, 0)],
            m[(1, 0)] - m[(0, 1)],
        )
        .norm();
    let cos = 0.5 * (m.trace() - 1.0);
    sin.atan2(cos)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    #[test]
    fn yup_and_opencv_round_trip() {
        let p_yup = Point3::new(0.1, 0.5, -2.0);
        let p_cv = opencv_from_yup() * p_yup;
        assert_eq!(p_cv, Point3::new(0.1, -0.5, 2.0));
        assert_eq!(yup_from_opencv() * p_cv, p_yup);
        assert!((opencv_from_yup().matrix().determinant() - 1.0).abs() < 1e-15);
    }

    #[test]
    fn composition_follows_frame_names() {
        let world_from_cam = rigid(
            Rotation3::from_euler_angles(0.1, 0.2, 0.3),
            Vector3::new(1.0, 2.0, 3.0),
        );
        let cam_from_obj = rigid(
            Rotation3::from_euler_angles(-0.3, 0.5, 0.0),
            Vector3::new(0.0, 0.0, 5.0),
        );
        let world_from_obj = world_from_cam * cam_from_obj;
        let point_in_obj = Point3::new(0.2, -0.1, 0.4);
        let a = world_from_obj * point_in_obj;
        let b = world_from_cam * (cam_from_obj * point_in_obj);
        assert!((a - b).norm() < 1e-12);
        let obj_from_cam = cam_from_obj.inverse();
        assert!((obj_from_cam * (cam_from_obj * point_in_obj) - point_in_obj).norm() < 1e-12);
    }

    #[test]
    fn similarity_scales_about_its_origin() {
        let s = similarity(2.0, Rotation3::identity(), Vector3::new(0.0, 0.0, 1.0));
        assert_eq!(s * Point3::new(1.0, 0.0, 0.0), Point3::new(2.0, 0.0, 1.0));
    }

    #[test]
    fn rotation_between_handles_all_cases() {
        let cases = [
            (Vector3::new(0.0, 1.0, 0.0), Vector3::new(0.0, -1.0, 0.0)),
            (Vector3::new(1.0, 0.0, 0.0), Vector3::new(1.0, 0.0, 0.0)),
            (Vector3::new(0.3, -0.9, 0.1), Vector3::new(0.0, -1.0, 0.0)),
            (Vector3::new(1.0, 0.0, 0.0), Vector3::new(-1.0, 0.0, 0.0)),
        ];
        for (a, b) in cases {
            let r = rotation_between(&a, &b);
            assert!(
                (r * a.normalize() - b.normalize()).norm() < 1e-12,
                "{a} -> {b}"
            );
        }
    }

    #[test]
    fn nearest_rotation_fixes_noise_and_refuses_reflections() {
        let r = Rotation3::from_euler_angles(0.4, -0.2, 1.0);
        let noisy = r.matrix() + Matrix3::from_element(1e-4);
        let fixed = nearest_rotation(&noisy).unwrap();
        assert!(rotation_angle_between(&fixed, &r) < 1e-3);
        let mirror = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0));
        assert!(nearest_rotation(&mirror).is_none());
    }
}
