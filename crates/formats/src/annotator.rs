//! The files of the LabelAny3D authors' refinement tool (3d_annotator): one folder per
//! image with `cam_params.json`, `input.png`, `depth_scene.ply` and `3dbbox.json` (the
//! boxes to refine); the tool writes `3dbox_refined.json`, `annotation_meta.json` and, for
//! an image left out, `deleted.json`.
//!
//! `3dbbox.json` is a list of `{obj_id, category_name, center_cam, R_cam, dimensions,
//! bbox3D_cam}` in Omni3D's conventions; the tool reads only `bbox3D_cam`, `obj_id` and
//! `category_name`. What it writes back keeps the corners in Omni3D order but its
//! `dimensions` as `[h, w, l]` and its `R_cam` from its own axes, so a refined box is
//! rebuilt from its corners alone.

use la3d_geometry::{Box3D, Point3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

pub const BOXES_FILE: &str = "3dbbox.json";
pub const REFINED_FILE: &str = "3dbox_refined.json";
pub const META_FILE: &str = "annotation_meta.json";
pub const DELETED_FILE: &str = "deleted.json";
pub const CAMERA_FILE: &str = "cam_params.json";
pub const IMAGE_FILE: &str = "input.png";
pub const POINTS_FILE: &str = "depth_scene.ply";

/// How far a refined file's corners may be from a box's, metres (the tool computes them
/// from a rotation and sizes, so they agree to rounding).
pub const CORNER_TOLERANCE_M: f64 = 1e-4;

/// One box as the tool reads and writes it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[allow(non_snake_case)]
pub struct AnnotatorBox {
    pub obj_id: String,
    pub category_name: String,
    pub center_cam: [f64; 3],
    pub R_cam: [[f64; 3]; 3],
    pub dimensions: [f64; 3],
    pub bbox3D_cam: [[f64; 3]; 8],
}

impl AnnotatorBox {
    /// A box to refine, in Omni3D's fields (`dimensions` `[w, h, l]`).
    pub fn from_box(obj_id: &str, category_name: &str, b: &Box3D) -> Self {
        Self {
            obj_id: obj_id.to_string(),
            category_name: category_name.to_string(),
            center_cam: [b.center_in_cam.x, b.center_in_cam.y, b.center_in_cam.z],
            R_cam: b.r_cam_rows(),
            dimensions: b.dimensions_whl_m,
            bbox3D_cam: b.corners().map(|c| [c.x, c.y, c.z]),
        }
    }
}

/// A box the tool wrote back, rebuilt from its corners.
#[derive(Debug, Clone, PartialEq)]
pub struct RefinedBox {
    pub obj_id: String,
    pub category_name: String,
    pub refined: Box3D,
}

/// What `annotation_meta.json` says, as far as la3d keeps it.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct AnnotationMeta {
    pub annotator: Option<String>,
    pub duration_seconds: Option<f64>,
}

#[derive(Debug, Error, PartialEq)]
pub enum AnnotatorError {
    #[error("{file}: not JSON of the tool's shape: {message}")]
    Shape { file: String, message: String },
    #[error("{file}: record {index} (obj_id {obj_id:?}): field `bbox3D_cam`: {message}")]
    Corners {
        file: String,
        index: usize,
        obj_id: String,
        message: String,
    },
    #[error("{file}: record {index}: field `obj_id`: {obj_id:?} appears twice")]
    Duplicate {
        file: String,
        index: usize,
        obj_id: String,
    },
}

#[derive(Deserialize)]
#[allow(non_snake_case)]
struct WrittenBox {
    obj_id: serde_json::Value,
    #[serde(default)]
    category_name: String,
    bbox3D_cam: [[f64; 3]; 8],
}

/// `3dbox_refined.json`: each box rebuilt from its corners (a corner set that is not a
/// box, or is mirrored, is an error naming the record).
pub fn parse_refined(file: &str, bytes: &[u8]) -> Result<Vec<RefinedBox>, AnnotatorError> {
    let shape = |e: serde_json::Error| AnnotatorError::Shape {
        file: file.to_string(),
        message: e.to_string(),
    };
    let records: Vec<WrittenBox> = serde_json::from_slice(bytes).map_err(shape)?;
    let mut seen = std::collections::BTreeSet::new();
    let mut out = Vec::with_capacity(records.len());
    for (index, r) in records.into_iter().enumerate() {
        // The tool writes ids as strings; a number is taken as the same id.
        let obj_id = match &r.obj_id {
            serde_json::Value::String(s) => s.clone(),
            other => other.to_string(),
        };
        if !seen.insert(obj_id.clone()) {
            return Err(AnnotatorError::Duplicate {
                file: file.to_string(),
                index,
                obj_id,
            });
        }
        let corners = r.bbox3D_cam.map(|[x, y, z]| Point3::new(x, y, z));
        let refined = Box3D::from_corners(&corners, CORNER_TOLERANCE_M).map_err(|e| {
            AnnotatorError::Corners {
                file: file.to_string(),
                index,
                obj_id: obj_id.clone(),
                message: e.to_string(),
            }
        })?;
        out.push(RefinedBox {
            obj_id,
            category_name: r.category_name,
            refined,
        });
    }
    Ok(out)
}

/// `annotation_meta.json`: who and how long (anything else is the tool's own).
pub fn parse_meta(file: &str, bytes: &[u8]) -> Result<AnnotationMeta, AnnotatorError> {
    let v: serde_json::Value =
        serde_json::from_slice(bytes).map_err(|e| AnnotatorError::Shape {
            file: file.to_string(),
            message: e.to_string(),
        })?;
    Ok(AnnotationMeta {
        annotator: v["annotator"].as_str().map(str::to_string),
        duration_seconds: v["durationSeconds"]
            .as_f64()
            .filter(|s| s.is_finite() && *s >= 0.0),
    })
}

/// `cam_params.json` as the tool reads it: `K`, an identity `c2w`, `W`, `H`.
pub fn cam_params_json(k: [[f64; 3]; 3], width: u32, height: u32) -> Vec<u8> {
    let identity = [
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ];
    serde_json::to_vec(&serde_json::json!({"K": k, "c2w": identity, "W": width, "H": height}))
        .unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;
    use la3d_geometry::Rotation3;

    fn known() -> Box3D {
        Box3D::new(
            Point3::new(0.4, -0.2, 6.0),
            [0.5, 1.2, 2.0],
            Rotation3::from_euler_angles(0.1, 0.7, -0.05),
        )
        .unwrap()
    }

    #[test]
    fn a_written_box_is_rebuilt_from_its_corners_not_its_dimensions() {
        let b = known();
        let mut written = AnnotatorBox::from_box("7", "chair", &b);
        // The tool's own order of the sizes, and a rotation it rebuilt from its axes.
        written.dimensions = [1.2, 0.5, 2.0];
        written.R_cam = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let bytes = serde_json::to_vec(&vec![written]).unwrap();
        let parsed = parse_refined(REFINED_FILE, &bytes).unwrap();
        assert_eq!(parsed.len(), 1);
        assert_eq!(
            (parsed[0].obj_id.as_str(), parsed[0].category_name.as_str()),
            ("7", "chair")
        );
        let r = &parsed[0].refined;
        for (got, want) in r.dimensions_whl_m.iter().zip(b.dimensions_whl_m) {
            assert!((got - want).abs() < 1e-12);
        }
        assert!((r.center_in_cam - b.center_in_cam).norm() < 1e-12);
        assert!((r.cam_from_obj.matrix() - b.cam_from_obj.matrix()).norm() < 1e-12);
    }

    #[test]
    fn bad_records_are_named() {
        let b = known();
        let mut skewed = AnnotatorBox::from_box("3", "cup", &b);
        skewed.bbox3D_cam[6][0] += 0.3;
        let bytes =
            serde_json::to_vec(&vec![AnnotatorBox::from_box("1", "cup", &b), skewed]).unwrap();
        let e = parse_refined("x/3dbox_refined.json", &bytes).unwrap_err();
        let text = e.to_string();
        assert!(
            text.contains("x/3dbox_refined.json")
                && text.contains("record 1")
                && text.contains("bbox3D_cam"),
            "{text}"
        );
        let twice = serde_json::to_vec(&vec![AnnotatorBox::from_box("1", "cup", &b); 2]).unwrap();
        assert!(matches!(
            parse_refined("f", &twice),
            Err(AnnotatorError::Duplicate { index: 1, .. })
        ));
        assert!(matches!(
            parse_refined("f", b"{\"a\": 1}"),
            Err(AnnotatorError::Shape { .. })
        ));
        let meta = parse_meta("m", br#"{"annotator": "Jin", "durationSeconds": 136.66}"#).unwrap();
        assert_eq!(
            meta,
            AnnotationMeta {
                annotator: Some("Jin".into()),
                duration_seconds: Some(136.66)
            }
        );
    }
}
