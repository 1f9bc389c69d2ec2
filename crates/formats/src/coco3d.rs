//! Omni3D / COCO3D JSON: writing la3d's boxes, and reading ground truth and predictions
//! from any Omni3D-style file.
//!
//! Every 3D field of an annotation la3d writes comes from one [`Box3D`], in float64, so
//! `center_cam`, `R_cam`, `dimensions` and `bbox3D_cam` agree to rounding. When reading,
//! the corners are trusted (released files have transposed rotations and float16 corners)
//! and centre, rotation and dimensions are derived from them; where a file's own fields
//! disagree, the disagreement is reported.

use la3d_geometry::{Box3D, Matrix3, PinholeCamera, Point3, Rotation3};
use serde::{Deserialize, Serialize};

use crate::categories::Category as Omni3dCategory;
use crate::located::{describe_entry, describe_member, parse_located};

pub use crate::located::FileError as Coco3dError;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Info {
    #[serde(default)]
    pub id: i64,
    #[serde(default)]
    pub source: String,
    #[serde(default)]
    pub name: String,
    #[serde(default)]
    pub split: String,
    #[serde(default)]
    pub version: String,
    #[serde(default)]
    pub url: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Image {
    pub id: u64,
    #[serde(default)]
    pub dataset_id: i64,
    pub width: u32,
    pub height: u32,
    #[serde(default)]
    pub file_path: String,
    #[serde(rename = "K")]
    pub k: [[f64; 3]; 3],
    #[serde(default)]
    pub src_90_rotate: i64,
    #[serde(default)]
    pub src_flagged: bool,
    /// The COCO image id this image came from (la3d's addition, for joining back).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub coco_image_id: Option<u64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Category {
    pub id: u64,
    pub name: String,
    #[serde(default)]
    pub supercategory: String,
}

fn minus_one() -> f64 {
    -1.0
}
fn minus_one_i() -> i64 {
    -1
}
fn unknown_box() -> [f64; 4] {
    [-1.0; 4]
}
fn yes() -> bool {
    true
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[allow(non_snake_case)]
pub struct Annotation {
    pub id: u64,
    pub image_id: u64,
    pub category_id: u64,
    #[serde(default)]
    pub category_name: String,
    #[serde(default)]
    pub dataset_id: i64,
    #[serde(default = "yes")]
    pub valid3D: bool,
    /// XYXY pixels, -1 when unknown.
    #[serde(default = "unknown_box")]
    pub bbox2D_tight: [f64; 4],
    #[serde(default = "unknown_box")]
    pub bbox2D_proj: [f64; 4],
    #[serde(default = "unknown_box")]
    pub bbox2D_trunc: [f64; 4],
    /// Camera-frame corners, metres, Omni3D order.
    pub bbox3D_cam: [[f64; 3]; 8],
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub center_cam: Option<[f64; 3]>,
    /// `[w, h, l]`, metres.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dimensions: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub R_cam: Option<[[f64; 3]; 3]>,
    #[serde(default)]
    pub behind_camera: bool,
    #[serde(default = "minus_one")]
    pub visibility: f64,
    #[serde(default = "minus_one")]
    pub truncation: f64,
    #[serde(default = "minus_one_i")]
    pub segmentation_pts: i64,
    #[serde(default = "minus_one_i")]
    pub lidar_pts: i64,
    #[serde(default = "minus_one")]
    pub depth_error: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub score: Option<f64>,
    /// The COCO annotation id this box labels (la3d's addition).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub coco_annotation_id: Option<u64>,
    /// Per-box quality diagnostics (la3d's addition).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub diagnostics: Option<serde_json::Value>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Coco3dFile {
    #[serde(default = "default_info")]
    pub info: Info,
    pub images: Vec<Image>,
    pub categories: Vec<Category>,
    pub annotations: Vec<Annotation>,
}

fn default_info() -> Info {
    Info {
        id: -1,
        source: String::new(),
        name: String::new(),
        split: String::new(),
        version: String::new(),
        url: String::new(),
    }
}

/// One entry of an Omni3D prediction list (what Omni3D's inference writes).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[allow(non_snake_case)]
pub struct Omni3dPrediction {
    pub image_id: u64,
    pub category_id: u64,
    /// XYWH pixels.
    #[serde(default)]
    pub bbox: Option<[f64; 4]>,
    pub score: f64,
    pub bbox3D: [[f64; 3]; 8],
    #[serde(default)]
    pub center_cam: Option<[f64; 3]>,
    #[serde(default)]
    pub dimensions: Option<[f64; 3]>,
    #[serde(default)]
    pub pose: Option<[[f64; 3]; 3]>,
    #[serde(default)]
    pub depth: Option<f64>,
}

/// What `--pred` may hold.
#[derive(Debug, Clone, PartialEq)]
pub enum Predictions {
    List(Vec<Omni3dPrediction>),
    Coco3d(Coco3dFile),
}

pub fn parse_coco3d(file: &str, bytes: &[u8]) -> Result<Coco3dFile, Coco3dError> {
    parse_located(file, bytes, describe_member)
}

/// A prediction list (JSON array) or a COCO3D annotation file (JSON object).
pub fn parse_predictions(file: &str, bytes: &[u8]) -> Result<Predictions, Coco3dError> {
    let first = bytes.iter().find(|b| !b.is_ascii_whitespace());
    if first == Some(&b'[') {
        return parse_located(file, bytes, |path| describe_entry("prediction", path))
            .map(Predictions::List);
    }
    parse_coco3d(file, bytes).map(Predictions::Coco3d)
}

fn point(p: &[f64; 3]) -> Point3<f64> {
    Point3::new(p[0], p[1], p[2])
}

pub fn corners_of(a: &[[f64; 3]; 8]) -> [Point3<f64>; 8] {
    a.map(|p| point(&p))
}

/// XYXY box of the projected corners; `None` when a corner is not in front of the camera.
pub fn projected_bbox(camera: &PinholeCamera, corners: &[Point3<f64>; 8]) -> Option<[f64; 4]> {
    let mut b = [
        f64::INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::NEG_INFINITY,
    ];
    for c in corners {
        let p = camera.project(c)?;
        b = [b[0].min(p.x), b[1].min(p.y), b[2].max(p.x), b[3].max(p.y)];
    }
    Some(b)
}

/// Clips an XYXY box to the image `[0, W] x [0, H]`; `None` when nothing is left.
pub fn clip_to_image(b: [f64; 4], width: u32, height: u32) -> Option<[f64; 4]> {
    let (w, h) = (f64::from(width), f64::from(height));
    let c = [
        b[0].clamp(0.0, w),
        b[1].clamp(0.0, h),
        b[2].clamp(0.0, w),
        b[3].clamp(0.0, h),
    ];
    (c[2] > c[0] && c[3] > c[1]).then_some(c)
}

/// COCO XYWH to XYXY.
pub fn xywh_to_xyxy(b: [f64; 4]) -> [f64; 4] {
    [b[0], b[1], b[0] + b[2], b[1] + b[3]]
}

/// What an annotation records besides its box.
#[derive(Debug, Clone, PartialEq)]
pub struct AnnotationSource<'a> {
    pub id: u64,
    pub image: &'a Image,
    pub category: &'a Omni3dCategory,
    /// The COCO box `[x, y, w, h]`, kept as `bbox2D_tight`.
    pub coco_bbox_xywh: Option<[f64; 4]>,
    pub coco_annotation_id: Option<u64>,
    pub score: Option<f64>,
    pub diagnostics: Option<serde_json::Value>,
}

/// An annotation whose every 3D and projected field comes from `b`.
pub fn annotation_from_box(
    src: &AnnotationSource,
    b: &Box3D,
) -> Result<Annotation, la3d_geometry::camera::CameraError> {
    let camera = PinholeCamera::from_k(src.image.k, src.image.width, src.image.height)?;
    let corners = b.corners();
    let proj = projected_bbox(&camera, &corners);
    let trunc = proj.and_then(|p| clip_to_image(p, src.image.width, src.image.height));
    Ok(Annotation {
        id: src.id,
        image_id: src.image.id,
        category_id: u64::from(src.category.omni3d_id),
        category_name: src.category.name.to_string(),
        dataset_id: src.image.dataset_id,
        valid3D: true,
        bbox2D_tight: src.coco_bbox_xywh.map_or([-1.0; 4], xywh_to_xyxy),
        bbox2D_proj: proj.unwrap_or([-1.0; 4]),
        bbox2D_trunc: trunc.unwrap_or([-1.0; 4]),
        bbox3D_cam: corners.map(|c| [c.x, c.y, c.z]),
        center_cam: Some([b.center_in_cam.x, b.center_in_cam.y, b.center_in_cam.z]),
        dimensions: Some(b.dimensions_whl_m),
        R_cam: Some(b.r_cam_rows()),
        behind_camera: b.behind_camera(),
        visibility: -1.0,
        truncation: -1.0,
        segmentation_pts: -1,
        lidar_pts: -1,
        depth_error: -1.0,
        score: src.score,
        coco_annotation_id: src.coco_annotation_id,
        diagnostics: src.diagnostics.clone(),
    })
}

/// Where a file's own centre / rotation / dimensions disagree with its corners.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Disagreement {
    pub annotation_id: u64,
    pub field: &'static str,
    /// Metres for `center_cam` and `dimensions`, degrees for `R_cam`.
    pub difference: f64,
}

/// An annotation's box as la3d reads it: corners as given, and the box derived from them
/// when they form one.
#[derive(Debug, Clone, PartialEq)]
pub struct ReadBox {
    pub corners: [Point3<f64>; 8],
    pub derived: Option<Box3D>,
}

/// Largest corner deviation accepted as "a box" when reading: float16 corners at 8 m are
/// off by a few millimetres.
fn read_tolerance(corners: &[Point3<f64>; 8]) -> f64 {
    let far = corners.iter().map(|c| c.coords.norm()).fold(0.0, f64::max);
    1e-3 + 2e-3 * far
}

/// Reads the box of an annotation and compares the file's derived fields with it.
pub fn read_box(
    id: u64,
    bbox3d: &[[f64; 3]; 8],
    center: Option<[f64; 3]>,
    dims: Option<[f64; 3]>,
    r: Option<[[f64; 3]; 3]>,
    disagreements: &mut Vec<Disagreement>,
) -> ReadBox {
    let corners = corners_of(bbox3d);
    let derived = Box3D::from_corners(&corners, read_tolerance(&corners)).ok();
    if let Some(b) = &derived {
        if let Some(c) = center {
            let d = (point(&c) - b.center_in_cam).norm();
            if d > 1e-3 {
                disagreements.push(Disagreement {
                    annotation_id: id,
                    field: "center_cam",
                    difference: d,
                });
            }
        }
        if let Some(dm) = dims {
            let d = (0..3)
                .map(|k| (dm[k] - b.dimensions_whl_m[k]).abs())
                .fold(0.0, f64::max);
            if d > 1e-3 {
                disagreements.push(Disagreement {
                    annotation_id: id,
                    field: "dimensions",
                    difference: d,
                });
            }
        }
        if let Some(rm) = r {
            let m = Matrix3::from_fn(|i, j| rm[i][j]);
            let angle = la3d_geometry::frames::nearest_rotation(&m)
                .map(|rot| {
                    la3d_geometry::frames::rotation_angle_between(&rot, &b.cam_from_obj)
                        .to_degrees()
                })
                .unwrap_or(180.0);
            if angle > 0.1 {
                disagreements.push(Disagreement {
                    annotation_id: id,
                    field: "R_cam",
                    difference: angle,
                });
            }
        }
    }
    ReadBox { corners, derived }
}

/// The rotation of an annotation as la3d would write it (for tests and tools).
pub fn rotation_of(a: &Annotation) -> Option<Rotation3<f64>> {
    a.R_cam
        .map(|r| Rotation3::from_matrix_unchecked(Matrix3::from_fn(|i, j| r[i][j])))
}
