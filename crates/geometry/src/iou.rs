//! Exact intersection volume and IoU of two convex hexahedra given by 8 corners in Omni3D /
//! PyTorch3D order (boxes, and the skewed boxes PyTorch3D's tests use).
//!
//! Why hand-written: PyTorch3D's `box3d_overlap` is wrong for boxes sharing a face plane,
//! far from the origin and in a few reported cases above 1, and a general mesh library
//! (parry3d) gave 3.1875 instead of 2.25 for two boxes on one floor. Both failures come from
//! counting a shared face twice or from float32 cancellation.
//!
//! Method: the boundary of `A ∩ B` is made of the faces of A clipped by B's half-spaces and
//! the faces of B clipped by A's. The volume follows from the divergence theorem as the sum
//! of the signed cone volumes of those polygons. No cap polygons are built, so nothing has
//! to be sorted. A face of B lying in a face plane of A with the same outward side is the
//! same piece of boundary as A's face and is counted once (A's). Everything is computed
//! relative to A's centroid, so boxes 10 km from the origin lose no precision.

use nalgebra::{Point3, Vector3};
use thiserror::Error;

use crate::box3d::Box3D;

/// The six faces, wound so that their normals point outwards for a right-handed box in
/// Omni3D order. Left-handed input is reoriented per face.
const FACES: [[usize; 4]; 6] = [
    [0, 3, 2, 1],
    [4, 5, 6, 7],
    [0, 1, 5, 4],
    [3, 7, 6, 2],
    [0, 4, 7, 3],
    [1, 2, 6, 5],
];

/// PyTorch3D's `_box_planes`, used for its planarity check.
const PT3D_PLANES: [[usize; 4]; 6] = [
    [0, 1, 2, 3],
    [3, 2, 6, 7],
    [0, 1, 5, 4],
    [0, 3, 7, 4],
    [1, 2, 6, 5],
    [4, 5, 6, 7],
];

/// PyTorch3D's `_box_triangles`, used for its zero-area check.
const PT3D_TRIANGLES: [[usize; 3]; 12] = [
    [0, 1, 2],
    [0, 3, 2],
    [4, 5, 6],
    [4, 6, 7],
    [1, 5, 6],
    [1, 6, 2],
    [0, 4, 7],
    [0, 7, 3],
    [3, 2, 6],
    [3, 6, 7],
    [0, 1, 5],
    [0, 4, 5],
];

/// Which argument of a two-box call an error is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Which {
    First,
    Second,
}

impl std::fmt::Display for Which {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Which::First => "first",
            Which::Second => "second",
        })
    }
}

#[derive(Debug, Error, Clone, PartialEq)]
pub enum IouError {
    #[error("{which} box: plane vertices are not coplanar (face {face}: 4th corner {residual} from the plane of the other 3, limit {limit})")]
    NotCoplanar {
        which: Which,
        face: usize,
        residual: f64,
        limit: f64,
    },
    #[error(
        "{which} box: planes have zero areas (triangle {triangle}: area {area}, limit {limit})"
    )]
    ZeroArea {
        which: Which,
        triangle: usize,
        area: f64,
        limit: f64,
    },
    #[error("{which} box: a corner coordinate is not finite")]
    NonFinite { which: Which },
}

/// Limits of the validity checks, in the units of the corners (metres).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Validity {
    /// Largest distance of a face's 4th corner from the plane of its first three.
    pub coplanar_eps: f64,
    /// Smallest area of each of the 12 face triangles.
    pub min_triangle_area: f64,
}

impl Validity {
    /// PyTorch3D's `box3d_overlap` checks (both boxes).
    pub const PYTORCH3D: Validity = Validity {
        coplanar_eps: 1e-4,
        min_triangle_area: 1e-4,
    };
    /// Omni3D's evaluator checks on predictions (ground truth is not checked).
    pub const OMNI3D_PREDICTION: Validity = Validity {
        coplanar_eps: 1e-4,
        min_triangle_area: 1e-8,
    };
}

/// Volumes and IoU of a pair.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Overlap {
    pub intersection: f64,
    pub volume_first: f64,
    pub volume_second: f64,
    pub iou: f64,
}

impl Overlap {
    const DISJOINT_IOU: f64 = 0.0;
}

/// Checks a hexahedron the way PyTorch3D does (per face, rather than PyTorch3D's sum over
/// faces of signed residuals, which lets errors cancel).
pub fn validate(
    corners: &[Point3<f64>; 8],
    limits: Validity,
    which: Which,
) -> Result<(), IouError> {
    if !corners.iter().all(|c| c.iter().all(|v| v.is_finite())) {
        return Err(IouError::NonFinite { which });
    }
    // F.normalize semantics: a zero vector stays zero instead of becoming NaN.
    let normalize = |v: Vector3<f64>| v / v.norm().max(1e-12);
    for (face, idx) in PT3D_PLANES.iter().enumerate() {
        let [v0, v1, v2, v3] = idx.map(|i| corners[i]);
        let n = normalize(normalize(v1 - v0).cross(&normalize(v2 - v0)));
        let residual = (v3 - v0).dot(&n).abs();
        if residual.is_nan() || residual >= limits.coplanar_eps {
            return Err(IouError::NotCoplanar {
                which,
                face,
                residual,
                limit: limits.coplanar_eps,
            });
        }
    }
    for (triangle, idx) in PT3D_TRIANGLES.iter().enumerate() {
        let [v0, v1, v2] = idx.map(|i| corners[i]);
        let area = (v1 - v0).cross(&(v2 - v0)).norm() / 2.0;
        if area.is_nan() || area < limits.min_triangle_area {
            return Err(IouError::ZeroArea {
                which,
                triangle,
                area,
                limit: limits.min_triangle_area,
            });
        }
    }
    Ok(())
}

/// Strict overlap, as PyTorch3D's `box3d_overlap` defines it: both boxes are checked with
/// [`Validity::PYTORCH3D`] and an invalid one is an error.
pub fn box3d_overlap(
    first: &[Point3<f64>; 8],
    second: &[Point3<f64>; 8],
) -> Result<Overlap, IouError> {
    validate(first, Validity::PYTORCH3D, Which::First)?;
    validate(second, Validity::PYTORCH3D, Which::Second)?;
    Ok(overlap_unchecked(first, second))
}

/// Lenient IoU for evaluation, as Omni3D's evaluator computes it: an invalid prediction
/// scores 0 and the ground truth is not checked.
pub fn iou_omni3d(prediction: &[Point3<f64>; 8], ground_truth: &[Point3<f64>; 8]) -> f64 {
    if validate(prediction, Validity::OMNI3D_PREDICTION, Which::First).is_err()
        || !ground_truth.iter().all(|c| c.iter().all(|v| v.is_finite()))
    {
        return Overlap::DISJOINT_IOU;
    }
    overlap_unchecked(prediction, ground_truth).iou
}

/// Overlap of two [`Box3D`]s, which are valid cuboids by construction.
pub fn box_overlap(first: &Box3D, second: &Box3D) -> Overlap {
    overlap_unchecked(&first.corners(), &second.corners())
}

/// Overlap without validity checks. The corners must describe convex hexahedra with planar
/// faces; for anything else the result is meaningless but finite.
pub fn overlap_unchecked(first: &[Point3<f64>; 8], second: &[Point3<f64>; 8]) -> Overlap {
    let origin = centroid(first);
    let va: [Vector3<f64>; 8] = first.map(|c| c - origin);
    let vb: [Vector3<f64>; 8] = second.map(|c| c - origin);
    let volume_first = hexahedron_volume(&va);
    let volume_second = hexahedron_volume(&vb);
    // Cheap early exit: bounding spheres that do not meet.
    let (ca, ra) = bounding_sphere(&va);
    let (cb, rb) = bounding_sphere(&vb);
    if (ca - cb).norm() > ra + rb {
        return Overlap {
            intersection: 0.0,
            volume_first,
            volume_second,
            iou: Overlap::DISJOINT_IOU,
        };
    }
    let a = Hexahedron::new(&va, ca, ra);
    let b = Hexahedron::new(&vb, cb, rb);
    let eps = 1e-10 * a.radius.max(b.radius).max(f64::MIN_POSITIVE);

    let mut six_volume = 0.0;
    for face in &a.faces {
        six_volume += clipped_cone_volume6(face, &b.planes, eps);
    }
    for face in &b.faces {
        if a.planes.iter().any(|p| p.holds_same_side(face, eps)) {
            continue;
        }
        six_volume += clipped_cone_volume6(face, &a.planes, eps);
    }
    let intersection = (six_volume / 6.0).clamp(0.0, volume_first.min(volume_second));
    let union = volume_first + volume_second - intersection;
    let iou = if union > 0.0 && intersection > 0.0 {
        (intersection / union).clamp(0.0, 1.0)
    } else {
        0.0
    };
    Overlap {
        intersection,
        volume_first,
        volume_second,
        iou,
    }
}

fn centroid(corners: &[Point3<f64>; 8]) -> Point3<f64> {
    Point3::from(corners.iter().map(|c| c.coords).sum::<Vector3<f64>>() / 8.0)
}

/// Plane `normal · p = offset` with an outward unit normal.
#[derive(Clone, Copy)]
struct Plane {
    normal: Vector3<f64>,
    offset: f64,
}

impl Plane {
    #[inline]
    fn distance(&self, p: &Vector3<f64>) -> f64 {
        self.normal.dot(p) - self.offset
    }

    /// Whether `quad` lies in this plane (within `eps`) and faces the same way.
    fn holds_same_side(&self, quad: &Quad, eps: f64) -> bool {
        self.normal.dot(&quad.normal) > 0.0
            && quad.pts.iter().all(|p| self.distance(p).abs() <= eps)
    }
}

#[derive(Clone, Copy)]
struct Quad {
    pts: [Vector3<f64>; 4],
    normal: Vector3<f64>,
}

struct Hexahedron {
    faces: [Quad; 6],
    planes: [Plane; 6],
    radius: f64,
}

/// Centroid of the corners and the largest distance from it.
fn bounding_sphere(v: &[Vector3<f64>; 8]) -> (Vector3<f64>, f64) {
    let center = v.iter().sum::<Vector3<f64>>() / 8.0;
    let radius = v.iter().map(|p| (p - center).norm()).fold(0.0, f64::max);
    (center, radius)
}

/// Volume by the divergence theorem over the faces as wound in [`FACES`]; a mirrored corner
/// order flips every face's sign together, hence the absolute value.
fn hexahedron_volume(v: &[Vector3<f64>; 8]) -> f64 {
    FACES
        .iter()
        .map(|f| fan_volume6(&f.map(|i| v[i])))
        .sum::<f64>()
        .abs()
        / 6.0
}

impl Hexahedron {
    fn new(v: &[Vector3<f64>; 8], center: Vector3<f64>, radius: f64) -> Self {
        let faces = FACES.map(|idx| {
            let mut pts = idx.map(|i| v[i]);
            let mut normal = newell_normal(&pts);
            let face_center = pts.iter().sum::<Vector3<f64>>() / 4.0;
            if normal.dot(&(face_center - center)) < 0.0 {
                pts.reverse();
                normal = -normal;
            }
            Quad { pts, normal }
        });
        let planes = faces.map(|q| Plane {
            normal: q.normal,
            offset: q.pts.iter().map(|p| q.normal.dot(p)).sum::<f64>() / 4.0,
        });
        Self {
            faces,
            planes,
            radius,
        }
    }
}

/// Unit normal of a planar polygon by Newell's method (robust to a nearly collinear corner).
fn newell_normal(pts: &[Vector3<f64>; 4]) -> Vector3<f64> {
    let mut n = Vector3::zeros();
    for i in 0..4 {
        n += pts[i].cross(&pts[(i + 1) % 4]);
    }
    let len = n.norm();
    if len > 0.0 {
        n / len
    } else {
        n
    }
}

/// Six times the signed volume of the cone from the origin over a polygon.
#[inline]
fn fan_volume6(pts: &[Vector3<f64>]) -> f64 {
    let mut sum = 0.0;
    for k in 1..pts.len().saturating_sub(1) {
        sum += pts[0].dot(&pts[k].cross(&pts[k + 1]));
    }
    sum
}

/// Room for a quad clipped by six planes (at most 10 vertices for a convex polygon) with
/// headroom for near-degenerate sign patterns.
const MAX_POLY: usize = 32;

#[derive(Clone, Copy)]
struct Poly {
    pts: [Vector3<f64>; MAX_POLY],
    len: usize,
}

impl Poly {
    #[inline]
    fn push(&mut self, p: Vector3<f64>) {
        if self.len < MAX_POLY {
            self.pts[self.len] = p;
            self.len += 1;
        }
    }
}

fn clipped_cone_volume6(face: &Quad, planes: &[Plane; 6], eps: f64) -> f64 {
    let mut a = Poly {
        pts: [Vector3::zeros(); MAX_POLY],
        len: 4,
    };
    a.pts[..4].copy_from_slice(&face.pts);
    let mut b = Poly {
        pts: [Vector3::zeros(); MAX_POLY],
        len: 0,
    };
    let (mut cur, mut next) = (&mut a, &mut b);
    let mut dist = [0.0; MAX_POLY];
    for plane in planes {
        // Most planes leave most faces untouched: test before copying anything.
        let (mut any_out, mut all_out) = (false, true);
        for (d, p) in dist.iter_mut().zip(&cur.pts[..cur.len]) {
            *d = plane.distance(p);
            let out = *d > eps;
            any_out |= out;
            all_out &= out;
        }
        if all_out {
            return 0.0;
        }
        if !any_out {
            continue;
        }
        clip(cur, &dist, eps, next);
        std::mem::swap(&mut cur, &mut next);
        if cur.len < 3 {
            return 0.0;
        }
    }
    fan_volume6(&cur.pts[..cur.len])
}

/// Sutherland–Hodgman against one half-space, given each vertex's signed distance; points
/// within `eps` of the plane are inside.
#[inline]
fn clip(input: &Poly, dist: &[f64; MAX_POLY], eps: f64, out: &mut Poly) {
    out.len = 0;
    let n = input.len;
    let mut prev = input.pts[n - 1];
    let mut d_prev = dist[n - 1];
    for (&cur, &d_cur) in input.pts[..n].iter().zip(&dist[..n]) {
        let cur_in = d_cur <= eps;
        let prev_in = d_prev <= eps;
        if cur_in != prev_in {
            let t = (d_prev / (d_prev - d_cur)).clamp(0.0, 1.0);
            out.push(prev + (cur - prev) * t);
        }
        if cur_in {
            out.push(cur);
        }
        prev = cur;
        d_prev = d_cur;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;

    fn aabb(min: [f64; 3], max: [f64; 3]) -> [Point3<f64>; 8] {
        let c = Point3::new(
            (min[0] + max[0]) / 2.0,
            (min[1] + max[1]) / 2.0,
            (min[2] + max[2]) / 2.0,
        );
        // dims [w, h, l] = extents along z, y, x.
        Box3D::new(
            c,
            [max[2] - min[2], max[1] - min[1], max[0] - min[0]],
            Rotation3::identity(),
        )
        .unwrap()
        .corners()
    }

    #[test]
    fn boxes_on_one_floor_sharing_a_face_plane() {
        // The case parry3d got wrong (3.1875 instead of 2.25).
        let a = aabb([0.0, 0.0, 0.0], [2.0, 1.0, 2.0]);
        let b = aabb([0.5, 0.0, 0.5], [2.0, 1.5, 2.0]);
        let o = box3d_overlap(&a, &b).unwrap();
        assert!((o.intersection - 2.25).abs() < 1e-12, "{}", o.intersection);
    }

    #[test]
    fn identical_boxes_share_all_planes() {
        let a = aabb([0.0, 0.0, 0.0], [1.0, 2.0, 3.0]);
        let o = box3d_overlap(&a, &a).unwrap();
        assert!((o.iou - 1.0).abs() < 1e-12);
        assert!((o.intersection - 6.0).abs() < 1e-12);
    }

    #[test]
    fn shared_edge_and_touching_faces_give_zero() {
        let a = aabb([0.0, 0.0, 0.0], [1.0, 1.0, 1.0]);
        let face = aabb([1.0, 0.0, 0.0], [2.0, 1.0, 1.0]);
        let edge = aabb([1.0, 1.0, 0.0], [2.0, 2.0, 1.0]);
        let corner = aabb([1.0, 1.0, 1.0], [2.0, 2.0, 2.0]);
        for b in [face, edge, corner] {
            let o = box3d_overlap(&a, &b).unwrap();
            assert!(o.intersection.abs() < 1e-12 && o.iou == 0.0, "{o:?}");
        }
    }

    #[test]
    fn half_overlapping_boxes_sharing_an_edge_line() {
        // Overlap in x only half, y and z aligned exactly (two shared planes and 4 edges).
        let a = aabb([0.0, 0.0, 0.0], [1.0, 1.0, 1.0]);
        let b = aabb([0.5, 0.0, 0.0], [1.5, 1.0, 1.0]);
        let o = box3d_overlap(&a, &b).unwrap();
        assert!((o.intersection - 0.5).abs() < 1e-12);
        assert!((o.iou - 1.0 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn nested_boxes() {
        let outer = aabb([-2.0, -2.0, -2.0], [2.0, 2.0, 2.0]);
        let inner = aabb([-0.5, -1.0, 0.0], [0.5, 1.0, 1.0]);
        for (x, y) in [(outer, inner), (inner, outer)] {
            let o = box3d_overlap(&x, &y).unwrap();
            assert!((o.intersection - 2.0).abs() < 1e-12);
            assert!((o.iou - 2.0 / 64.0).abs() < 1e-12);
        }
        // Nested and sharing the floor plane.
        let floor = aabb([-0.5, -2.0, 0.0], [0.5, 1.0, 1.0]);
        let o = box3d_overlap(&outer, &floor).unwrap();
        assert!((o.intersection - 3.0).abs() < 1e-12);
    }

    #[test]
    fn far_from_origin() {
        let shift = [1.0e4, -1.0e4, 1.0e4];
        let a = aabb([0.0, 0.0, 0.0], [2.0, 1.0, 2.0]);
        let b = aabb([0.5, 0.0, 0.5], [2.0, 1.5, 2.0]);
        let move_all = |c: [Point3<f64>; 8]| {
            c.map(|p| Point3::new(p.x + shift[0], p.y + shift[1], p.z + shift[2]))
        };
        let o = box3d_overlap(&move_all(a), &move_all(b)).unwrap();
        assert!((o.intersection - 2.25).abs() < 1e-8, "{}", o.intersection);
        let s = box3d_overlap(&move_all(a), &move_all(a)).unwrap();
        assert!((s.iou - 1.0).abs() < 1e-10);
    }

    #[test]
    fn lenient_mode_scores_invalid_predictions_zero() {
        let good = aabb([0.0, 0.0, 0.0], [1.0, 1.0, 1.0]);
        let mut warped = good;
        warped[6] = Point3::new(1.3, 1.2, 1.1);
        assert_eq!(iou_omni3d(&warped, &good), 0.0);
        assert!(box3d_overlap(&warped, &good).is_err());
        // Omni3D's area limit (1e-8) is far looser than PyTorch3D's (1e-4).
        let tiny = aabb([0.0, 0.0, 0.0], [0.005, 0.005, 0.005]);
        assert!(matches!(
            box3d_overlap(&tiny, &tiny),
            Err(IouError::ZeroArea { .. })
        ));
        assert!((iou_omni3d(&tiny, &tiny) - 1.0).abs() < 1e-9);
        // Ground truth is not checked.
        assert!(iou_omni3d(&good, &warped) > 0.0);
    }

    #[test]
    fn mirrored_corner_order_gives_the_same_volume() {
        let a = aabb([0.0, 0.0, 0.0], [1.0, 1.0, 1.0]);
        let mirrored = [a[4], a[5], a[6], a[7], a[0], a[1], a[2], a[3]];
        let b = aabb([0.5, 0.0, 0.0], [1.5, 1.0, 1.0]);
        let o = box3d_overlap(&mirrored, &b).unwrap();
        assert!((o.volume_first - 1.0).abs() < 1e-12);
        assert!((o.intersection - 0.5).abs() < 1e-12);
    }
}
