//! The review's bodies: people refining a dataset's boxes, image by image, under a lease,
//! each change naming the image's version (a stale page gets 409, never a lost update).

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// Which image an annotator gets next.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ReviewOrder {
    /// The image whose worst box scored lowest first: what most likely needs a person.
    #[default]
    Score,
    /// By its boxes' category, then score.
    Category,
    /// By COCO image id.
    Image,
}

/// Where a box stands in the review.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum BoxStatus {
    /// As the pipeline made it; nobody has looked yet.
    Pseudo,
    /// Looked at and kept unchanged.
    Accepted,
    /// Changed by a person.
    Refined,
    /// Not an object to label (see the reason).
    Rejected,
    /// Drawn by a person for an annotation the pipeline gave no box.
    Added,
}

/// Why a box is rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum RejectReason {
    /// A mirror's, window's or screen's image of an object.
    Reflection,
    /// A poster, a symbol, a picture of the object.
    Depiction,
    /// The reconstruction or its alignment is wrong beyond fixing.
    BadReconstruction,
    NotAnObject,
    Other,
}

/// Why a whole image is left out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum DiscardReason {
    /// The relative geometry of the scene is wrong.
    WrongGeometry,
    NoValidObject,
}

/// A box as Omni3D writes it: centre in the camera frame (metres), `[w, h, l]` (metres),
/// `R_cam` (object to camera, rows). A box a person sends stays within [`BoxLimits`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CameraBox {
    /// Metres; in front of the camera: `z` from 0.05 to 1000, `x` and `y` within ±1000.
    pub center_cam: [f64; 3],
    /// `[w, h, l]`, metres, each from 0.005 to 500.
    pub dimensions: [f64; 3],
    #[serde(rename = "R_cam")]
    pub r_cam: [[f64; 3]; 3],
}

/// The longest name (a dataset's, an annotator's, a worker's id), in characters.
pub const MAX_NAME_CHARS: usize = 200;
/// The longest free text (a reject's note), in characters.
pub const MAX_TEXT_CHARS: usize = 500;
/// The longest time one submit may count for its image: a day, in milliseconds.
pub const MAX_REVIEW_TIME_MS: i64 = 86_400_000;

/// What a box can be: an object a photo shows, in metres. Wider than any COCO object (an
/// airliner is 80 m long, a train seen whole a few hundred) and than any depth a
/// monocular estimate gives, narrow enough that every field derived from the box (its
/// corners, projection and depth) stays finite.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoxLimits {
    pub min_size_m: f64,
    pub max_size_m: f64,
    /// The centre's least depth: a box is in front of the camera.
    pub min_depth_m: f64,
    /// The largest any centre coordinate may be.
    pub max_distance_m: f64,
}

pub const BOX_LIMITS: BoxLimits = BoxLimits {
    min_size_m: 0.005,
    max_size_m: 500.0,
    min_depth_m: 0.05,
    max_distance_m: 1000.0,
};

/// A box outside [`BOX_LIMITS`]: the field and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("field `{field}`: {message}")]
pub struct OutOfBounds {
    pub field: &'static str,
    pub message: String,
}

impl CameraBox {
    /// Checks the centre and sizes against [`BOX_LIMITS`] (the rotation is the geometry's
    /// to check).
    pub fn within_limits(&self) -> Result<(), OutOfBounds> {
        let l = BOX_LIMITS;
        for (axis, d) in ["w", "h", "l"].iter().zip(self.dimensions) {
            if !(l.min_size_m..=l.max_size_m).contains(&d) {
                return Err(OutOfBounds {
                    field: "box.dimensions",
                    message: format!(
                        "{axis} = {d} m is not a size from {} to {} m",
                        l.min_size_m, l.max_size_m
                    ),
                });
            }
        }
        for (axis, c) in ["x", "y", "z"].iter().zip(self.center_cam) {
            if !(c.is_finite() && c.abs() <= l.max_distance_m) {
                return Err(OutOfBounds {
                    field: "box.center_cam",
                    message: format!("{axis} = {c} m is beyond ±{} m", l.max_distance_m),
                });
            }
        }
        let z = self.center_cam[2];
        if z < l.min_depth_m {
            return Err(OutOfBounds {
                field: "box.center_cam",
                message: format!(
                    "z = {z} m: the centre must be in front of the camera (z at least {} m)",
                    l.min_depth_m
                ),
            });
        }
        Ok(())
    }
}

/// One change to an image under review.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(tag = "action", rename_all = "snake_case", deny_unknown_fields)]
pub enum ReviewChange {
    /// Keep the box as it is.
    Accept { annotation_id: i64 },
    /// The box, changed (the page applies the edit; the server checks it is a box).
    Edit {
        annotation_id: i64,
        #[serde(rename = "box")]
        new_box: CameraBox,
    },
    /// Shrink the box to the scene's points inside it, robustly (the server fits it on the
    /// full-resolution points: la3d-geometry's `fit_to_points`).
    Fit { annotation_id: i64 },
    Reject {
        annotation_id: i64,
        reason: RejectReason,
        /// Free text, for `other` above all. At most 500 characters, no NUL.
        #[serde(default)]
        text: Option<String>,
    },
    /// A box for an annotation of this image that has none.
    Add {
        annotation_id: i64,
        #[serde(rename = "box")]
        new_box: CameraBox,
    },
    /// Flag the box as one the annotator is unsure of (or take the flag off), for a second
    /// look; its status stays.
    Flag { annotation_id: i64, unsure: bool },
    /// Leave the whole image out.
    Discard { reason: DiscardReason },
    /// Take the image back in after a discard.
    Restore,
    /// Take back the latest change still in force.
    Undo,
    /// Put back the latest change undone, if nothing changed since.
    Redo,
}

/// `POST /v1/datasets/{id}/review/claim`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ReviewClaimBody {
    /// Who is reviewing (recorded with every change). At most 200 characters, no NUL.
    pub annotator: String,
    #[serde(default)]
    pub order: ReviewOrder,
    /// This image only (its COCO id), if nobody holds it: for a tool importing edits, or
    /// an annotator going back to one. The answer has no image when it is not free.
    #[serde(default)]
    pub image: Option<i64>,
    /// With `image`: that image even when it was submitted (to correct it), if nobody
    /// holds it. It is done again when submitted again.
    #[serde(default)]
    pub reopen: bool,
}

/// What a lease on an image needs to name.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ReviewLeaseBody {
    pub token: String,
}

/// `POST /v1/datasets/{id}/review/images/{image}/changes`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ReviewChangeBody {
    pub token: String,
    /// The image's version the page showed; another is 409.
    pub version: i64,
    pub change: ReviewChange,
}

/// `POST /v1/datasets/{id}/review/images/{image}/submit`: done with the image.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ReviewSubmitBody {
    pub token: String,
    pub version: i64,
    /// Time the annotator spent on the image, milliseconds: from 0 to a day.
    #[serde(default)]
    pub time_ms: i64,
}

/// An image's state in the review.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ReviewImageState {
    Open,
    Held,
    Done,
}

/// A box in the review, with where it came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ReviewedBox {
    pub annotation_id: i64,
    pub status: BoxStatus,
    /// The box now (none for an annotation without one yet).
    #[serde(rename = "box")]
    pub current: Option<CameraBox>,
    /// The pipeline's box, as it was.
    pub pseudo: Option<CameraBox>,
    pub score: Option<f64>,
    pub category_name: String,
    #[serde(default)]
    pub reason: Option<String>,
    pub annotator: Option<String>,
    pub edits: i64,
    /// Flagged as unsure by an annotator, for a second look.
    #[serde(default)]
    pub unsure: bool,
}

/// An image under review, as the page shows it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ImageReview {
    pub dataset: i64,
    pub image_id: i64,
    pub state: ReviewImageState,
    pub version: i64,
    pub holder: Option<String>,
    /// Given only in the answer to the claim that made the lease.
    pub lease_token: Option<String>,
    pub lease_expires_ms: Option<i64>,
    pub discarded: Option<DiscardReason>,
    pub boxes: Vec<ReviewedBox>,
    pub can_undo: bool,
    pub can_redo: bool,
}

/// The review's answer to a claim: an image, or none left.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ReviewClaimed {
    pub image: Option<ImageReview>,
}

/// One category's boxes by where they stand in the review.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct CategoryCounts {
    pub category: String,
    pub pseudo: i64,
    pub accepted: i64,
    pub refined: i64,
    pub rejected: i64,
    pub added: i64,
    /// Annotations without a box that nobody added one for.
    pub without_box: i64,
    /// Boxes flagged unsure (whatever their status: counted there too).
    #[serde(default)]
    pub unsure: i64,
}

/// `GET /v1/datasets/{id}/review/report`: what the review made of the pseudo labels.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ReviewReport {
    pub dataset: i64,
    pub images: i64,
    pub images_done: i64,
    pub images_held: i64,
    pub images_discarded: i64,
    /// By category, then summed over all (`category` = `all`, last).
    pub boxes: Vec<CategoryCounts>,
    /// Reject reasons and discard reasons, with counts.
    pub reject_reasons: std::collections::BTreeMap<String, i64>,
    pub discard_reasons: std::collections::BTreeMap<String, i64>,
    /// Time annotators spent on the submitted images, milliseconds.
    pub time_ms: i64,
    pub ms_per_image: Option<f64>,
    /// Over the boxes of submitted images.
    pub ms_per_box: Option<f64>,
    /// The pseudo labels scored against the refined ones on the submitted images that
    /// were not discarded (none before one is submitted).
    pub quality: Option<PseudoQuality>,
}

/// The paper's table of pseudo-label quality: the pipeline's boxes as predictions (with
/// their scores), the review's outcome as ground truth, Omni3D's evaluation (`la3d eval`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct PseudoQuality {
    /// Submitted images compared (discarded ones left out).
    pub images: i64,
    /// Boxes the review kept (accepted, refined, added, or left as they were).
    pub ground_truth: i64,
    /// The pipeline's boxes on those images, rejected ones included.
    pub predictions: i64,
    /// Omni3D's AP3D over IoU 0.05 to 0.5, and at 0.15, 0.25, 0.5; AR3D (x100).
    pub ap3d: f64,
    pub ap3d_15: f64,
    pub ap3d_25: f64,
    pub ap3d_50: f64,
    pub ar3d: f64,
    /// Mean 3D IoU of each kept box with the pipeline's box of the same annotation (0 for
    /// an added box, which had none): how far people moved the boxes.
    pub mean_iou: Option<f64>,
    pub categories: Vec<CategoryQuality>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CategoryQuality {
    pub category: String,
    pub ground_truth: i64,
    pub predictions: i64,
    /// x100; -1 without ground truth.
    pub ap3d: f64,
    pub ar3d: f64,
    pub mean_iou: Option<f64>,
}
