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
use crate::camera::PinholeCamera;
use crate::frames::nearest_rotation;
use crate::plane::Plane;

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
    /// The box is kept: why a fit would not be trusted.
    #[error("the box is kept: {0}")]
    FitRefused(String),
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

/// A box to start from for an object that has none: its 2D box (`[x, y, w, h]`, pixels)
/// at the median depth of the scene's points inside its mask, as deep as it is wide, its
/// front at that depth, axes along the camera's. Edits and the fit take it from there.
pub fn start_box(
    camera: &PinholeCamera,
    bbox_xywh: [f64; 4],
    depths_in_mask_m: &mut [f64],
) -> Result<Box3D, EditError> {
    let [x, y, w, h] = bbox_xywh;
    if !bbox_xywh.iter().all(|v| v.is_finite()) || w <= 0.0 || h <= 0.0 {
        return Err(EditError::NotFinite { what: "2D box" });
    }
    let mut depths: Vec<f64> = depths_in_mask_m
        .iter()
        .copied()
        .filter(|z| z.is_finite() && *z > 0.0)
        .collect();
    if depths.is_empty() {
        return Err(EditError::NoPoints);
    }
    let z = median(&mut depths);
    let k = camera.k();
    let (width_m, height_m) = (w * z / k[(0, 0)], h * z / k[(1, 1)]);
    let front = camera.unproject(&nalgebra::Point2::new(x + w / 2.0, y + h / 2.0), z);
    rebuilt(
        front + Vector3::new(0.0, 0.0, width_m / 2.0),
        [width_m, height_m, width_m],
        &Rotation3::identity(),
    )
}

/// What the fit knows of the scene beyond its points.
#[derive(Debug, Clone, Copy, Default)]
pub struct FitContext<'a> {
    /// The ground the scene stage found: its points are the floor's, not the object's.
    pub ground: Option<Plane>,
    /// The camera and the object's 2D box from its mask (`[x0, y0, x1, y1]`, pixels): a fit
    /// whose image falls well short of the mask is refused.
    pub camera: Option<&'a PinholeCamera>,
    pub mask_box_xyxy: Option<[f64; 4]>,
}

/// The box is grown by this share of each extent (and [`FIT_MARGIN_M`]) before its points
/// are gathered, so that a box too small reaches its object's edges.
pub const FIT_MARGIN: f64 = 0.25;
pub const FIT_MARGIN_M: f64 = 0.05;
/// Points this close to the ground (or under it) are the floor's.
pub const FIT_GROUND_BAND_M: f64 = 0.04;
/// Fewer points than this near the box are no evidence to move it on.
pub const FIT_MIN_POINTS: usize = 30;
/// A face whose outward normal is within about 78 degrees of the line of sight is turned
/// away: only faces the camera sees, or sees edge on, are fitted.
pub const FIT_HIDDEN_COS: f64 = 0.2;
/// The face whose normal is within about 45 degrees of down is the bottom.
pub const FIT_FLOOR_COS: f64 = 0.7;
/// A fit may not shrink a side below this share of it in one go.
pub const FIT_MIN_SIDE_SHARE: f64 = 0.6;
/// A fit's projection must span this share of the mask's 2D box on both axes.
pub const FIT_MIN_MASK_SHARE: f64 = 0.8;

/// The box fitted to the scene's points near it, keeping its rotation; refused
/// ([`EditError::FitRefused`], the box kept) when the points cannot carry a fit.
///
/// The points are those inside the box grown by [`FIT_MARGIN`], less the ground's. In the
/// box's frame, along each axis, the points are sorted and the cluster around the median is
/// kept up to the first gap wider than [`FIT_GAP_FACTOR`] times the median gap: a stray
/// depth sample or a neighbour's points across empty space stay out. A depth map sees only
/// the surfaces turned to the camera, so along an axis near the line of sight the far face
/// (and the bottom face, where the floor's points were taken out) keeps its place unless
/// points lie beyond it: the points are one-sided there and say nothing of where the
/// object ends. A fit whose image falls short of the mask's 2D box is refused.
pub fn fit_to_points(
    b: &Box3D,
    points_in_cam: &[Point3<f64>],
    context: &FitContext<'_>,
) -> Result<Box3D, EditError> {
    let to_obj = b.cam_from_obj.inverse();
    let half = b.half_extents_local();
    let grown = half * (1.0 + FIT_MARGIN) + Vector3::repeat(FIT_MARGIN_M);
    // The ground's side the box stands on: its centre's.
    let above = context
        .ground
        .map(|g| (g, g.signed_distance(&b.center_in_cam).signum()));
    let local: Vec<Vector3<f64>> = points_in_cam
        .iter()
        .filter(|p| p.iter().all(|c| c.is_finite()))
        .filter(|p| above.is_none_or(|(g, side)| g.signed_distance(p) * side > FIT_GROUND_BAND_M))
        .map(|p| to_obj * (p - b.center_in_cam))
        .filter(|l| (0..3).all(|k| l[k].abs() <= grown[k]))
        .collect();
    if local.is_empty() {
        return Err(EditError::NoPoints);
    }
    if local.len() < FIT_MIN_POINTS {
        return Err(EditError::FitRefused(format!(
            "only {} scene points near the box (at least {FIT_MIN_POINTS} are needed)",
            local.len()
        )));
    }
    // Axis by axis on the points still kept, so that the median point of each pass stays
    // and the kept set is never empty (three runs found independently may not overlap on
    // grid-like depth points).
    let mut kept: Vec<&Vector3<f64>> = local.iter().collect();
    for axis in 0..3 {
        let mut v: Vec<f64> = kept.iter().map(|p| p[axis]).collect();
        v.sort_by(f64::total_cmp);
        let (lo, hi) = dense_run(&v, FIT_MIN_GAP_SHARE * 2.0 * half[axis]);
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
    // A face turned away from the camera is hidden: the points end before it wherever the
    // object does, so it keeps its place unless points pass it. So does the bottom face,
    // whose points went with the floor's.
    let view = b.center_in_cam.coords.normalize();
    let down = above.map(|(g, side)| to_obj * (-g.normal * side));
    for k in 0..3 {
        let along = (b.cam_from_obj * Vector3::ith(k, 1.0)).dot(&view);
        for sign in [-1.0, 1.0] {
            // Past the image's edge the points stop where the picture does.
            let outside = context.camera.is_some_and(|camera| {
                let face = b.center_in_cam + b.cam_from_obj * Vector3::ith(k, sign * half[k]);
                camera.project(&face).is_none_or(|p| {
                    p.x < 0.0
                        || p.y < 0.0
                        || p.x > f64::from(camera.width)
                        || p.y > f64::from(camera.height)
                })
            });
            let hidden = along * sign > FIT_HIDDEN_COS || outside;
            let floor = down.is_some_and(|d| d[k] * sign > FIT_FLOOR_COS);
            if hidden || floor {
                if sign > 0.0 {
                    hi[k] = hi[k].max(half[k]);
                } else {
                    lo[k] = lo[k].min(-half[k]);
                }
            }
        }
    }
    // A face moves in only over space the camera is seen to look through: where a nearer
    // object covers the space it would give up, the object may go on behind it.
    if let Some(camera) = context.camera {
        let nearest = NearestDepth::of(points_in_cam, camera);
        for k in 0..3 {
            let (j, l) = ((k + 1) % 3, (k + 2) % 3);
            for sign in [-1.0, 1.0] {
                let (new, old) = (if sign > 0.0 { hi[k] } else { -lo[k] }, half[k]);
                if new >= old - 1e-9 {
                    continue;
                }
                let mut seen = 0usize;
                let mut free = 0usize;
                for t in [0.5, 1.0] {
                    for a in FIT_FREE_SAMPLES {
                        for c in FIT_FREE_SAMPLES {
                            let mut q = Vector3::zeros();
                            q[k] = sign * (new + (old - new) * t);
                            q[j] = lo[j] + (hi[j] - lo[j]) * a;
                            q[l] = lo[l] + (hi[l] - lo[l]) * c;
                            seen += 1;
                            if nearest.sees_past(&(b.center_in_cam + b.cam_from_obj * q)) {
                                free += 1;
                            }
                        }
                    }
                }
                if (free as f64) < FIT_MIN_FREE_SHARE * seen as f64 {
                    if sign > 0.0 {
                        hi[k] = old;
                    } else {
                        lo[k] = -old;
                    }
                }
            }
        }
    }
    let mid = (lo + hi) / 2.0;
    let size = hi - lo;
    let fit = rebuilt(
        b.center_in_cam + b.cam_from_obj * mid,
        [size.z, size.y, size.x],
        &b.cam_from_obj,
    )?;
    if let (Some(camera), Some(mask)) = (context.camera, context.mask_box_xyxy) {
        check_against_mask(&fit, camera, mask)?;
    }
    // A fit that cuts a side this much has met an object whose points leave gaps (a backrest and
    // its seat, a table's top and legs) or hide a side: it would lose the object.
    for k in 0..3 {
        let (old, new) = (b.dimensions_whl_m[k], fit.dimensions_whl_m[k]);
        if new < FIT_MIN_SIDE_SHARE * old {
            return Err(EditError::FitRefused(format!(
                "the fit would shrink the box's {} from {old:.2} m to {new:.2} m, below {:.0} \
                 %: its points cover only part of the object",
                ["width", "height", "length"][k],
                FIT_MIN_SIDE_SHARE * 100.0
            )));
        }
    }
    Ok(fit)
}

/// Refuses a fit whose image is much smaller than the object's mask: its points then
/// missed part of the object (a backrest without its seat), and the box would lose it.
fn check_against_mask(
    fit: &Box3D,
    camera: &PinholeCamera,
    mask: [f64; 4],
) -> Result<(), EditError> {
    let (mut x0, mut y0) = (f64::INFINITY, f64::INFINITY);
    let (mut x1, mut y1) = (f64::NEG_INFINITY, f64::NEG_INFINITY);
    for corner in fit.corners() {
        let Some(p) = camera.project(&corner) else {
            // A corner behind the camera: the image is unbounded, never too small.
            return Ok(());
        };
        (x0, y0, x1, y1) = (x0.min(p.x), y0.min(p.y), x1.max(p.x), y1.max(p.y));
    }
    let (w, h) = (f64::from(camera.width), f64::from(camera.height));
    let span = |a: f64, b: f64, limit: f64| (b.min(limit) - a.max(0.0)).max(0.0);
    let (fit_w, fit_h) = (span(x0, x1, w), span(y0, y1, h));
    let (mask_w, mask_h) = (span(mask[0], mask[2], w), span(mask[1], mask[3], h));
    if fit_w < FIT_MIN_MASK_SHARE * mask_w || fit_h < FIT_MIN_MASK_SHARE * mask_h {
        return Err(EditError::FitRefused(format!(
            "the fitted box would span {fit_w:.0} x {fit_h:.0} px of the image, less than \
             {:.0} % of its mask's {mask_w:.0} x {mask_h:.0} px: its points miss part of \
             the object",
            FIT_MIN_MASK_SHARE * 100.0
        )));
    }
    Ok(())
}

/// Where on the face's two other axes the space a face gives up is sampled.
const FIT_FREE_SAMPLES: [f64; 5] = [0.1, 0.3, 0.5, 0.7, 0.9];
/// A face moves in when the camera sees past at least this share of those samples.
pub const FIT_MIN_FREE_SHARE: f64 = 0.5;
/// The nearest-depth grid's cell, pixels.
const NEAREST_CELL_PX: u32 = 4;

/// The nearest point's depth over a grid of image cells: what the depth map saw first
/// along each ray.
struct NearestDepth<'a> {
    camera: &'a PinholeCamera,
    columns: usize,
    rows: usize,
    z: Vec<f64>,
}

impl<'a> NearestDepth<'a> {
    fn of(points_in_cam: &[Point3<f64>], camera: &'a PinholeCamera) -> Self {
        let columns = camera.width.div_ceil(NEAREST_CELL_PX) as usize;
        let rows = camera.height.div_ceil(NEAREST_CELL_PX) as usize;
        let mut grid = Self {
            camera,
            columns,
            rows,
            z: vec![f64::INFINITY; columns.saturating_mul(rows)],
        };
        for p in points_in_cam {
            if let Some(cell) = grid.cell(p) {
                grid.z[cell] = grid.z[cell].min(p.z);
            }
        }
        grid
    }

    fn cell(&self, p: &Point3<f64>) -> Option<usize> {
        if !p.iter().all(|c| c.is_finite()) {
            return None;
        }
        let px = self.camera.project(p)?;
        if !(px.x >= 0.0 && px.y >= 0.0) {
            return None;
        }
        let (c, r) = (
            (px.x / f64::from(NEAREST_CELL_PX)) as usize,
            (px.y / f64::from(NEAREST_CELL_PX)) as usize,
        );
        (c < self.columns && r < self.rows).then_some(r * self.columns + c)
    }

    /// The camera saw something beyond `q` along its ray: the space at `q` is empty.
    fn sees_past(&self, q: &Point3<f64>) -> bool {
        self.cell(q)
            .is_some_and(|cell| self.z[cell].is_finite() && self.z[cell] > q.z * 1.01 + 0.02)
    }
}

/// A gap this many times the median gap between sorted neighbours ends a cluster.
pub const FIT_GAP_FACTOR: f64 = 20.0;

/// A gap shorter than this share of the box's extent never ends a cluster: on a dense depth
/// map the median gap is a fraction of a millimetre, and a seat and its backrest, or a
/// table's top and its legs, are apart by more than twenty of those.
pub const FIT_MIN_GAP_SHARE: f64 = 0.1;

/// The run of sorted values around the median with no gap over [`FIT_GAP_FACTOR`] times
/// the median positive gap, nor over `min_gap`.
fn dense_run(sorted: &[f64], min_gap: f64) -> (f64, f64) {
    let n = sorted.len();
    let mut gaps: Vec<f64> = sorted
        .windows(2)
        .map(|w| w[1] - w[0])
        .filter(|g| *g > 0.0)
        .collect();
    let limit = (FIT_GAP_FACTOR * median(&mut gaps)).max(min_gap);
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
        for i in 0..=60 {
            for j in 0..=60 {
                let (u, v) = (f64::from(i) / 60.0, f64::from(j) / 60.0);
                points.push(Point3::new(-0.65 + 0.4 * u, 0.25 + 0.4 * v, 4.5));
                points.push(Point3::new(0.05 + 0.6 * u, -0.65 + 0.6 * v, 4.5));
            }
        }
        let fit = fit_to_points(&b, &points, &FitContext::default()).unwrap();
        // The second cluster (past the box, within its margin); along the line of sight
        // the far face stays, the points being one-sided there.
        assert!(
            (fit.center_in_cam - Point3::new(0.35, -0.35, 5.0)).norm() < 1e-9,
            "{fit:?}"
        );
        assert!((fit.dimensions_whl_m[2] - 0.6).abs() < 1e-9);
        assert!((fit.dimensions_whl_m[1] - 0.6).abs() < 1e-9);
        assert!((fit.dimensions_whl_m[0] - 1.0).abs() < 1e-9);
    }

    #[test]
    fn fit_to_points_on_known_points_returns_the_known_box() {
        let seed = 7;
        println!("seed {seed}");
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        // Turned so that each axis points away from the camera at 54.7 degrees to the
        // line of sight.
        let centre = Point3::new(0.4, 0.9, 6.0);
        let r = Rotation3::rotation_between(&Vector3::repeat(1.0), &centre.coords).unwrap();
        let known = Box3D::new(centre, [0.8, 1.1, 1.9], r).unwrap();
        let loose = Box3D::new(Point3::new(0.5, 0.8, 6.1), [1.25, 1.75, 3.0], r).unwrap();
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
            if (0..3).any(|a| in_known[a].abs() > half[a] + 0.35) {
                points.push(p);
                strays += 1;
            }
        }
        points.push(Point3::new(50.0, 0.0, 6.0));
        let fitted = fit_to_points(&loose, &points, &FitContext::default()).unwrap();
        // The faces the camera sees (each axis's negative one: every axis points away from
        // it) move to the known box's; the three turned away keep the loose box's place.
        let offset = r.inverse() * (known.center_in_cam - loose.center_in_cam);
        let lo = offset - half;
        let hi = (offset + half).sup(&loose.half_extents_local());
        let expected = Box3D::new(
            loose.center_in_cam + r * ((lo + hi) / 2.0),
            [hi.z - lo.z, hi.y - lo.y, hi.x - lo.x],
            r,
        )
        .unwrap();
        assert!(
            (fitted.center_in_cam - expected.center_in_cam).norm() < 1e-12,
            "{fitted:?}"
        );
        for k in 0..3 {
            assert!((fitted.dimensions_whl_m[k] - expected.dimensions_whl_m[k]).abs() < 1e-12);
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
        let none = FitContext::default();
        assert_eq!(
            fit_to_points(&known, &[Point3::new(99.0, 0.0, 0.0)], &none),
            Err(EditError::NoPoints)
        );
        assert!(matches!(
            fit_to_points(&known, &points[..8], &none),
            Err(EditError::FitRefused(_))
        ));
    }

    #[test]
    fn a_start_box_spans_the_2d_box_at_the_masks_median_depth() {
        let camera = PinholeCamera::new(500.0, 400.0, 320.0, 240.0, 640, 480).unwrap();
        let mut depths = vec![4.0, 4.1, 3.9, 40.0, 4.0];
        let b = start_box(&camera, [300.0, 200.0, 100.0, 80.0], &mut depths).unwrap();
        // 100 px at 4 m and 500 px focal: 0.8 m wide, as deep; 80 px at 400 px: 0.8 m high.
        assert!((b.dimensions_whl_m[2] - 0.8).abs() < 1e-12, "{b:?}");
        assert!((b.dimensions_whl_m[1] - 0.8).abs() < 1e-12, "{b:?}");
        assert!((b.dimensions_whl_m[0] - 0.8).abs() < 1e-12, "{b:?}");
        // Its front face's centre is the 2D box's centre at 4 m.
        let front = b.center_in_cam - Vector3::new(0.0, 0.0, 0.4);
        let px = camera.project(&front).unwrap();
        assert!(
            (px.x - 350.0).abs() < 1e-9 && (px.y - 240.0).abs() < 1e-9,
            "{px:?}"
        );
        assert!((front.z - 4.0).abs() < 1e-12);
        assert_eq!(
            start_box(&camera, [0.0, 0.0, 10.0, 10.0], &mut []),
            Err(EditError::NoPoints)
        );
        assert!(start_box(&camera, [0.0, 0.0, 0.0, 10.0], &mut [4.0]).is_err());
    }

    fn cube_ahead() -> Box3D {
        Box3D::new(
            Point3::new(0.0, 0.0, 5.0),
            [1.0, 1.0, 1.0],
            Rotation3::identity(),
        )
        .unwrap()
    }

    /// A grid of points on `z`, over `x` and `y` in the ranges given, 1 cm apart.
    fn sheet(x: (f64, f64), y: (f64, f64), z: f64) -> Vec<Point3<f64>> {
        let steps = |(a, b): (f64, f64)| ((b - a) / 0.01).round() as i32;
        let mut out = Vec::new();
        for i in 0..=steps(x) {
            for j in 0..=steps(y) {
                out.push(Point3::new(
                    x.0 + f64::from(i) * 0.01,
                    y.0 + f64::from(j) * 0.01,
                    z,
                ));
            }
        }
        out
    }

    #[test]
    fn a_face_the_camera_cannot_see_keeps_its_place() {
        // Only the front surface is seen, narrower than the box: the sides move in, the
        // back stays (it used to collapse the box to the front surface, 1 cm deep).
        let points = sheet((-0.3, 0.3), (-0.2, 0.4), 4.6);
        let fit = fit_to_points(&cube_ahead(), &points, &FitContext::default()).unwrap();
        assert!((fit.dimensions_whl_m[2] - 0.6).abs() < 1e-9, "{fit:?}");
        assert!((fit.dimensions_whl_m[1] - 0.6).abs() < 1e-9, "{fit:?}");
        assert!((fit.dimensions_whl_m[0] - 0.9).abs() < 1e-9, "{fit:?}");
        assert!((fit.center_in_cam - Point3::new(0.0, 0.1, 5.05)).norm() < 1e-9);
    }

    #[test]
    fn the_floors_points_are_not_the_objects() {
        // y points down: the ground at y = 0.5 under a box too wide for its object.
        let ground = Plane {
            normal: Vector3::new(0.0, 1.0, 0.0),
            offset_m: -0.5,
        };
        let wide = Box3D::new(
            Point3::new(0.0, 0.0, 5.0),
            [1.0, 1.0, 1.2],
            Rotation3::identity(),
        )
        .unwrap();
        let mut points = sheet((-0.4, 0.4), (-0.3, 0.5), 4.5);
        let mut floor = Vec::new();
        for i in 0..=100 {
            let z = 4.0 + f64::from(i) * 0.02;
            floor.extend(
                sheet((-1.2, 1.2), (0.0, 0.0), z)
                    .into_iter()
                    .map(|p| Point3::new(p.x, 0.5, p.z)),
            );
        }
        points.extend(floor);
        let on_floor = fit_to_points(&wide, &points, &FitContext::default()).unwrap();
        assert!(
            on_floor.dimensions_whl_m[2] > 1.5,
            "the floor widened it: {on_floor:?}"
        );
        let with_ground = FitContext {
            ground: Some(ground),
            ..FitContext::default()
        };
        let fit = fit_to_points(&wide, &points, &with_ground).unwrap();
        assert!((fit.dimensions_whl_m[2] - 0.8).abs() < 1e-9, "{fit:?}");
        // The bottom stays on the ground; the top comes down to the points.
        let bottom = fit.center_in_cam.y + fit.dimensions_whl_m[1] / 2.0;
        let top = fit.center_in_cam.y - fit.dimensions_whl_m[1] / 2.0;
        assert!(
            (bottom - 0.5).abs() < 1e-9 && (top + 0.3).abs() < 1e-9,
            "{fit:?}"
        );
    }

    #[test]
    fn a_fit_much_smaller_than_the_mask_is_refused() {
        let camera = PinholeCamera::new(500.0, 500.0, 320.0, 240.0, 640, 480).unwrap();
        let b = cube_ahead();
        // The mask: the cube's front face, 0.5 m either side at 4.5 m.
        let half_px = 500.0 * 0.5 / 4.5;
        let mask = [
            320.0 - half_px,
            240.0 - half_px,
            320.0 + half_px,
            240.0 + half_px,
        ];
        let context = FitContext {
            camera: Some(&camera),
            mask_box_xyxy: Some(mask),
            ..FitContext::default()
        };
        // Points on the top fifth of it only (a backrest without its seat), and a wall
        // behind, seen through the rest of the box.
        let wall = sheet((-1.0, 1.0), (-1.0, 1.0), 8.0);
        let mut top = sheet((-0.5, 0.5), (-0.5, -0.3), 4.5);
        top.extend(wall.iter().copied());
        // Without the wall the space under the points is not seen empty: the box stays.
        let unseen = sheet((-0.5, 0.5), (-0.5, -0.3), 4.5);
        let kept = fit_to_points(&b, &unseen, &context).unwrap();
        assert!((kept.dimensions_whl_m[1] - 1.0).abs() < 1e-9, "{kept:?}");
        match fit_to_points(&b, &top, &context) {
            Err(EditError::FitRefused(why)) => assert!(why.contains("mask"), "{why}"),
            other => panic!("{other:?}"),
        }
        // The whole front face fits.
        let whole = sheet((-0.5, 0.5), (-0.5, 0.5), 4.5);
        assert!(fit_to_points(&b, &whole, &context).is_ok());
    }
}
