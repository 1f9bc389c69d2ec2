//! The edits an annotator makes to a box, as pure functions: move (in the camera frame or
//! along the box's own axes), rotate about an axis through the centre, resize one side
//! (from a face, keeping the opposite one, or about the centre), flip the heading by half a
//! turn, drag a corner (the opposite corner stays), and fit to the points inside.
//!
//! Every edit returns a valid [`Box3D`]: the rotation is re-orthonormalised after each
//! change, so a long chain of small rotations never drifts from a rotation, and a
//! dimension never falls below [`MIN_DIMENSION_M`]. The corners always follow from centre,
//! dimensions and rotation, because a box is stored only as those three.

use nalgebra::{Point3, Rotation3, Unit, Vector3};
use thiserror::Error;

use crate::box3d::{Box3D, BoxError};
use crate::frames::nearest_rotation;

/// The smallest extent an edit leaves a box with: 1 cm.
pub const MIN_DIMENSION_M: f64 = 0.01;

/// One of the box's own axes, in Omni3D's convention: x carries the length `l`, y the
/// height `h`, z the width `w`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LocalAxis {
    X,
    Y,
    Z,
}

impl LocalAxis {
    fn index(self) -> usize {
        match self {
            LocalAxis::X => 0,
            LocalAxis::Y => 1,
            LocalAxis::Z => 2,
        }
    }

    /// The index into `[w, h, l]` of the dimension along this axis.
    fn dimension_index(self) -> usize {
        match self {
            LocalAxis::X => 2,
            LocalAxis::Y => 1,
            LocalAxis::Z => 0,
        }
    }
}

/// What stays in place while a side is resized.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Anchor {
    /// Both faces move by half the change.
    Center,
    /// The face on the negative side of the axis stays (the positive one is dragged).
    NegativeFace,
    /// The face on the positive side stays.
    PositiveFace,
}

#[derive(Debug, Clone, PartialEq)]
pub enum BoxEdit {
    /// Move the centre by a camera-frame vector, metres.
    Translate { by_in_cam: Vector3<f64> },
    /// Move the centre along one of the box's own axes, metres.
    Nudge { axis: LocalAxis, by_m: f64 },
    /// Turn about an axis through the centre, given in the camera frame (e.g. the scene's
    /// up), radians, right-handed.
    Rotate {
        axis_in_cam: Vector3<f64>,
        angle_rad: f64,
    },
    /// Change the extent along one local axis by `by_m` (negative shrinks).
    Resize {
        axis: LocalAxis,
        by_m: f64,
        anchor: Anchor,
    },
    /// Half a turn about the box's own y axis: the same volume, the front made the back.
    FlipHeading,
    /// Move corner `corner` (Omni3D order) to a camera-frame point; the opposite corner
    /// stays and the rotation is kept, so the box is the one spanned by the two corners
    /// along its own axes.
    DragCorner {
        corner: usize,
        to_in_cam: Point3<f64>,
    },
}

#[derive(Debug, Error, Clone, PartialEq)]
pub enum EditError {
    #[error("{what} must be finite")]
    NotFinite { what: &'static str },
    #[error("rotation axis has zero length")]
    ZeroAxis,
    #[error("corner {0} does not exist (corners are 0..=7)")]
    NoSuchCorner(usize),
    #[error("no points inside the box to fit to")]
    NoPoints,
    #[error(transparent)]
    Box(#[from] BoxError),
}

fn finite(v: &Vector3<f64>, what: &'static str) -> Result<(), EditError> {
    if v.iter().all(|c| c.is_finite()) {
        Ok(())
    } else {
        Err(EditError::NotFinite { what })
    }
}

/// The box rebuilt with its rotation re-orthonormalised and no dimension under the minimum.
fn rebuilt(
    center: Point3<f64>,
    mut dimensions_whl_m: [f64; 3],
    rotation: &Rotation3<f64>,
) -> Result<Box3D, EditError> {
    for d in &mut dimensions_whl_m {
        if !d.is_finite() {
            return Err(EditError::NotFinite { what: "dimension" });
        }
        *d = d.max(MIN_DIMENSION_M);
    }
    let rotation = nearest_rotation(rotation.matrix()).ok_or(BoxError::Degenerate)?;
    Ok(Box3D::new(center, dimensions_whl_m, rotation)?)
}

/// The box after one edit.
pub fn apply(b: &Box3D, edit: &BoxEdit) -> Result<Box3D, EditError> {
    let r = b.cam_from_obj;
    match edit {
        BoxEdit::Translate { by_in_cam } => {
            finite(by_in_cam, "translation")?;
            rebuilt(b.center_in_cam + by_in_cam, b.dimensions_whl_m, &r)
        }
        BoxEdit::Nudge { axis, by_m } => {
            if !by_m.is_finite() {
                return Err(EditError::NotFinite { what: "nudge" });
            }
            let direction = r * Vector3::ith(axis.index(), 1.0);
            rebuilt(b.center_in_cam + direction * *by_m, b.dimensions_whl_m, &r)
        }
        BoxEdit::Rotate {
            axis_in_cam,
            angle_rad,
        } => {
            finite(axis_in_cam, "rotation axis")?;
            if !angle_rad.is_finite() {
                return Err(EditError::NotFinite { what: "angle" });
            }
            let axis = Unit::try_new(*axis_in_cam, 1e-12).ok_or(EditError::ZeroAxis)?;
            let turn = Rotation3::from_axis_angle(&axis, *angle_rad);
            rebuilt(b.center_in_cam, b.dimensions_whl_m, &(turn * r))
        }
        BoxEdit::Resize { axis, by_m, anchor } => {
            if !by_m.is_finite() {
                return Err(EditError::NotFinite { what: "resize" });
            }
            let k = axis.dimension_index();
            let old = b.dimensions_whl_m[k];
            let new = (old + by_m).max(MIN_DIMENSION_M);
            let change = new - old;
            let mut dims = b.dimensions_whl_m;
            dims[k] = new;
            // The centre moves by half the change towards the face that moves.
            let shift = match anchor {
                Anchor::Center => 0.0,
                Anchor::NegativeFace => change / 2.0,
                Anchor::PositiveFace => -change / 2.0,
            };
            let direction = r * Vector3::ith(axis.index(), 1.0);
            rebuilt(b.center_in_cam + direction * shift, dims, &r)
        }
        BoxEdit::FlipHeading => {
            let half_turn = Rotation3::from_axis_angle(&Vector3::y_axis(), std::f64::consts::PI);
            rebuilt(b.center_in_cam, b.dimensions_whl_m, &(r * half_turn))
        }
        BoxEdit::DragCorner { corner, to_in_cam } => {
            if *corner > 7 {
                return Err(EditError::NoSuchCorner(*corner));
            }
            finite(&to_in_cam.coords, "corner")?;
            let corners = b.corners();
            // The corner that differs from it in every sign, in Omni3D order.
            let opposite = corners[[6, 7, 4, 5, 2, 3, 0, 1][*corner]];
            let span = r.inverse() * (to_in_cam - opposite);
            let (l, h, w) = (span.x.abs(), span.y.abs(), span.z.abs());
            let center = opposite + (to_in_cam - opposite) / 2.0;
            rebuilt(center, [w, h, l], &r)
        }
    }
}

/// The box shrunk to the points inside it, robustly, keeping its rotation. In the box's
/// frame, along each axis, the points are sorted and the cluster around the median is kept
/// up to the first gap wider than [`FIT_GAP_FACTOR`] times the median gap: a stray depth
/// sample, a neighbour's points across empty space, stay out, because they lie beyond a
/// gap the object's own dense points never leave. The points inside on every axis span
/// the new box, so the points of a known box (its corners among them) give that box.
pub fn fit_to_points(b: &Box3D, points_in_cam: &[Point3<f64>]) -> Result<Box3D, EditError> {
    let to_obj = b.cam_from_obj.inverse();
    let local: Vec<Vector3<f64>> = points_in_cam
        .iter()
        .filter(|p| p.iter().all(|c| c.is_finite()) && b.contains(p))
        .map(|p| to_obj * (p - b.center_in_cam))
        .collect();
    if local.is_empty() {
        return Err(EditError::NoPoints);
    }
    // Axis by axis on the points still kept, so that the median point of each pass stays
    // and the kept set is never empty (three runs found independently may not overlap on
    // grid-like depth points).
    let mut kept: Vec<&Vector3<f64>> = local.iter().collect();
    for axis in 0..3 {
        let mut v: Vec<f64> = kept.iter().map(|p| p[axis]).collect();
        v.sort_by(f64::total_cmp);
        let (lo, hi) = dense_run(&v);
        kept.retain(|p| p[axis] >= lo && p[axis] <= hi);
    }
    if kept.is_empty() {
        return Err(EditError::NoPoints);
    }
    let mut lo = Vector3::repeat(f64::INFINITY);
    let mut hi = Vector3::repeat(f64::NEG_INFINITY);
    for p in kept {
        lo = lo.inf(p);
        hi = hi.sup(p);
    }
    let mid = (lo + hi) / 2.0;
    let size = hi - lo;
    rebuilt(
        b.center_in_cam + b.cam_from_obj * mid,
        [size.z, size.y, size.x],
        &b.cam_from_obj,
    )
}

/// A gap this many times the median gap between sorted neighbours ends a cluster.
pub const FIT_GAP_FACTOR: f64 = 20.0;

/// The run of sorted values around the median with no gap over [`FIT_GAP_FACTOR`] times
/// the median positive gap.
fn dense_run(sorted: &[f64]) -> (f64, f64) {
    let n = sorted.len();
    let mut gaps: Vec<f64> = sorted
        .windows(2)
        .map(|w| w[1] - w[0])
        .filter(|g| *g > 0.0)
        .collect();
    let limit = FIT_GAP_FACTOR * median(&mut gaps);
    let mid = n / 2;
    let (mut lo, mut hi) = (mid, mid);
    while hi + 1 < n && sorted[hi + 1] - sorted[hi] <= limit {
        hi += 1;
    }
    while lo > 0 && sorted[lo] - sorted[lo - 1] <= limit {
        lo -= 1;
    }
    (sorted[lo], sorted[hi])
}

/// The median (the mean of the two middle values for an even count); sorts `v`.
fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n == 0 {
        return 0.0;
    }
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn is_rotation(r: &Rotation3<f64>) -> bool {
        let m = r.matrix();
        (m.transpose() * m - nalgebra::Matrix3::identity()).norm() < 1e-12
            && (m.determinant() - 1.0).abs() < 1e-12
    }

    fn seeded_box(rng: &mut impl Rng) -> Box3D {
        let axis = Vector3::new(rng.gen(), rng.gen(), rng.gen::<f64>()) - Vector3::repeat(0.5);
        Box3D::new(
            Point3::new(
                rng.gen_range(-2.0..2.0),
                rng.gen_range(-1.0..1.0),
                rng.gen_range(2.0..9.0),
            ),
            [
                rng.gen_range(0.2..2.0),
                rng.gen_range(0.2..2.0),
                rng.gen_range(0.2..2.0),
            ],
            Rotation3::from_scaled_axis(axis * 3.0),
        )
        .unwrap()
    }

    /// A seeded chain of every kind of edit keeps R a rotation, and the corners rebuilt
    /// from them give back centre, dimensions and R.
    #[test]
    fn a_long_chain_of_edits_stays_a_box() {
        let seed = 16;
        println!("seed {seed}");
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut b = seeded_box(&mut rng);
        let axes = [LocalAxis::X, LocalAxis::Y, LocalAxis::Z];
        let anchors = [Anchor::Center, Anchor::NegativeFace, Anchor::PositiveFace];
        for step in 0..5000 {
            let edit = match step % 6 {
                0 => BoxEdit::Translate {
                    by_in_cam: Vector3::new(rng.gen(), rng.gen(), rng.gen()) * 0.01,
                },
                1 => BoxEdit::Nudge {
                    axis: axes[rng.gen_range(0..3)],
                    by_m: rng.gen_range(-0.05..0.05),
                },
                2 => BoxEdit::Rotate {
                    axis_in_cam: Vector3::new(0.1, -1.0, 0.05),
                    angle_rad: rng.gen_range(-0.1..0.1),
                },
                3 => BoxEdit::Resize {
                    axis: axes[rng.gen_range(0..3)],
                    by_m: rng.gen_range(-0.05..0.06),
                    anchor: anchors[rng.gen_range(0..3)],
                },
                4 => BoxEdit::FlipHeading,
                _ => {
                    let k = rng.gen_range(0..8);
                    let c = b.corners()[k];
                    BoxEdit::DragCorner {
                        corner: k,
                        to_in_cam: c + Vector3::new(rng.gen(), rng.gen(), rng.gen()) * 0.02,
                    }
                }
            };
            b = apply(&b, &edit).unwrap();
            assert!(is_rotation(&b.cam_from_obj), "step {step}");
            assert!(b.dimensions_whl_m.iter().all(|d| *d >= MIN_DIMENSION_M));
            let back = Box3D::from_corners(&b.corners(), 1e-9).unwrap();
            assert!((back.center_in_cam - b.center_in_cam).norm() < 1e-9);
            for k in 0..3 {
                assert!((back.dimensions_whl_m[k] - b.dimensions_whl_m[k]).abs() < 1e-9);
            }
            assert!((back.cam_from_obj.matrix() - b.cam_from_obj.matrix()).norm() < 1e-9);
        }
    }

    #[test]
    fn each_edit_moves_what_it_says_and_nothing_else() {
        let r = Rotation3::from_axis_angle(&Vector3::y_axis(), 0.5);
        let b = Box3D::new(Point3::new(0.0, 1.0, 5.0), [1.0, 2.0, 4.0], r).unwrap();
        // A nudge of 0.1 m along local x moves the centre 0.1 m along R's first column.
        let n = apply(
            &b,
            &BoxEdit::Nudge {
                axis: LocalAxis::X,
                by_m: 0.1,
            },
        )
        .unwrap();
        let moved = n.center_in_cam - b.center_in_cam;
        assert!((moved - r * Vector3::new(0.1, 0.0, 0.0)).norm() < 1e-15);
        assert_eq!(n.dimensions_whl_m, b.dimensions_whl_m);
        // Resizing l by +1 from the negative face keeps that face: corner 0 stays put.
        let g = apply(
            &b,
            &BoxEdit::Resize {
                axis: LocalAxis::X,
                by_m: 1.0,
                anchor: Anchor::NegativeFace,
            },
        )
        .unwrap();
        assert_eq!(g.dimensions_whl_m, [1.0, 2.0, 5.0]);
        assert!((g.corners()[0] - b.corners()[0]).norm() < 1e-12);
        assert!((g.corners()[1] - b.corners()[1] - r * Vector3::new(1.0, 0.0, 0.0)).norm() < 1e-12);
        // About the centre, the centre stays.
        let c = apply(
            &b,
            &BoxEdit::Resize {
                axis: LocalAxis::Z,
                by_m: -0.5,
                anchor: Anchor::Center,
            },
        )
        .unwrap();
        assert_eq!(c.center_in_cam, b.center_in_cam);
        assert_eq!(c.dimensions_whl_m, [0.5, 2.0, 4.0]);
        // Shrinking past zero stops at the minimum.
        let s = apply(
            &b,
            &BoxEdit::Resize {
                axis: LocalAxis::Y,
                by_m: -9.0,
                anchor: Anchor::Center,
            },
        )
        .unwrap();
        assert_eq!(s.dimensions_whl_m[1], MIN_DIMENSION_M);
        // Two flips are the identity; one keeps the corner set.
        let f = apply(&b, &BoxEdit::FlipHeading).unwrap();
        let ff = apply(&f, &BoxEdit::FlipHeading).unwrap();
        assert!((ff.cam_from_obj.matrix() - r.matrix()).norm() < 1e-12);
        for c in f.corners() {
            assert!(b.corners().iter().any(|d| (c - d).norm() < 1e-12));
        }
        // Dragging corner 6 by (dx, dy, dz) in the box's frame grows l, h, w by those.
        let to = b.corners()[6] + r * Vector3::new(0.3, 0.2, 0.1);
        let d = apply(
            &b,
            &BoxEdit::DragCorner {
                corner: 6,
                to_in_cam: to,
            },
        )
        .unwrap();
        assert!((d.dimensions_whl_m[0] - 1.1).abs() < 1e-12);
        assert!((d.dimensions_whl_m[1] - 2.2).abs() < 1e-12);
        assert!((d.dimensions_whl_m[2] - 4.3).abs() < 1e-12);
        assert!((d.corners()[0] - b.corners()[0]).norm() < 1e-12);
        assert!((d.corners()[6] - to).norm() < 1e-12);
        // A quarter turn about the camera's y axis.
        let q = apply(
            &b,
            &BoxEdit::Rotate {
                axis_in_cam: Vector3::new(0.0, 2.0, 0.0),
                angle_rad: 0.25,
            },
        )
        .unwrap();
        let want = Rotation3::from_axis_angle(&Vector3::y_axis(), 0.75);
        assert!((q.cam_from_obj.matrix() - want.matrix()).norm() < 1e-12);
        // Bad input is a typed error, not a box.
        assert_eq!(
            apply(
                &b,
                &BoxEdit::DragCorner {
                    corner: 8,
                    to_in_cam: Point3::origin()
                }
            ),
            Err(EditError::NoSuchCorner(8))
        );
        assert!(apply(
            &b,
            &BoxEdit::Nudge {
                axis: LocalAxis::X,
                by_m: f64::NAN
            }
        )
        .is_err());
        assert!(apply(
            &b,
            &BoxEdit::Rotate {
                axis_in_cam: Vector3::zeros(),
                angle_rad: 1.0
            }
        )
        .is_err());
    }

    /// The points of a known box (seeded samples through it and its 8 corners) and stray
    /// points that the first, looser box also holds: the fit gives the known box.
    #[test]
    fn fit_keeps_one_cluster_when_the_axes_medians_fall_in_different_ones() {
        // Two equal clusters on a grid: along x the median lies in the second, along y in
        // the first. Runs found per axis independently would not overlap.
        let b = Box3D::new(
            Point3::new(0.0, 0.0, 5.0),
            [1.0, 1.0, 1.0],
            Rotation3::identity(),
        )
        .unwrap();
        let mut points = Vec::new();
        for i in 0..10 {
            for j in 0..10 {
                let (u, v) = (f64::from(i) * 0.01, f64::from(j) * 0.01);
                points.push(Point3::new(-0.4 + u, 0.3 + v, 5.0));
                points.push(Point3::new(0.3 + u, -0.4 + v, 5.0));
            }
        }
        let fit = fit_to_points(&b, &points).unwrap();
        assert!((fit.center_in_cam - Point3::new(0.345, -0.355, 5.0)).norm() < 1e-9);
        assert!((fit.dimensions_whl_m[2] - 0.09).abs() < 1e-9);
        assert!((fit.dimensions_whl_m[1] - 0.09).abs() < 1e-9);
    }

    #[test]
    fn fit_to_points_on_known_points_returns_the_known_box() {
        let seed = 7;
        println!("seed {seed}");
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let r = Rotation3::from_euler_angles(0.1, -0.7, 0.05);
        let known = Box3D::new(Point3::new(0.4, 0.9, 6.0), [0.8, 1.1, 1.9], r).unwrap();
        let loose = Box3D::new(Point3::new(0.5, 0.8, 6.1), [1.6, 2.0, 3.0], r).unwrap();
        let half = known.half_extents_local();
        let mut points: Vec<Point3<f64>> = known.corners().to_vec();
        for _ in 0..3000 {
            let local = Vector3::new(
                rng.gen_range(-half.x..half.x),
                rng.gen_range(-half.y..half.y),
                rng.gen_range(-half.z..half.z),
            );
            points.push(known.center_in_cam + r * local);
        }
        // Isolated strays inside the loose box but outside the known one, and one outside both.
        let mut strays = 0;
        while strays < 25 {
            let lh = loose.half_extents_local();
            let local = Vector3::new(
                rng.gen_range(-lh.x..lh.x),
                rng.gen_range(-lh.y..lh.y),
                rng.gen_range(-lh.z..lh.z),
            );
            let p = loose.center_in_cam + r * local;
            let in_known = r.inverse() * (p - known.center_in_cam);
            if (0..3).any(|a| in_known[a].abs() > half[a] + 0.15) {
                points.push(p);
                strays += 1;
            }
        }
        points.push(Point3::new(50.0, 0.0, 6.0));
        let fitted = fit_to_points(&loose, &points).unwrap();
        assert!(
            (fitted.center_in_cam - known.center_in_cam).norm() < 1e-12,
            "{fitted:?}"
        );
        for k in 0..3 {
            assert!((fitted.dimensions_whl_m[k] - known.dimensions_whl_m[k]).abs() < 1e-12);
        }
        // Without the gap rule the strays would have widened it.
        let naive = points
            .iter()
            .filter(|p| loose.contains(p))
            .map(|p| (r.inverse() * (p - loose.center_in_cam)).x)
            .fold(f64::NEG_INFINITY, f64::max);
        assert!(
            naive > (r.inverse() * (known.center_in_cam - loose.center_in_cam)).x + half.x + 0.1
        );
        assert!((fitted.cam_from_obj.matrix() - r.matrix()).norm() < 1e-12);
        assert_eq!(
            fit_to_points(&known, &[Point3::new(99.0, 0.0, 0.0)]),
            Err(EditError::NoPoints)
        );
    }
}
