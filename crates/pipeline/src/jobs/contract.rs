//! What a job carries and returns: the dataset's settings, each kind's payload, the scene
//! stage's summary and result, an object's outcome, and where the inputs are read from.

use super::errors::{artifact_error, image_error, image_file_error, scene_file_error};
use std::path::{Path, PathBuf};

use la3d_api::ErrorDetail;
use la3d_formats::categories;
use la3d_formats::coco;
use la3d_formats::coco3d::{Annotation, Image};
use la3d_formats::selection::SelectionRules;
use la3d_geometry::PinholeCamera;
use la3d_models::{Models, RgbImage};
use serde::{Deserialize, Serialize};

use crate::artifacts::{image_dir, read_depth};
use crate::{Failure, PipelineConfig};

/// Where the scene's metric depth comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DepthSource {
    /// `depth_map.npy`, already metric and aligned.
    DepthMap,
    /// `relative_depth.npy` times `alignment_scale`.
    RelativeDepth,
    /// Computed by models and stored by the scene stage in the scene cache
    /// (`<scene cache>/<image stem>/scene_depth.npy`, aligned metric depth).
    SceneCache,
}

/// The file the scene stage stores model-computed depth in, under the scene cache.
pub const SCENE_DEPTH_FILE: &str = "scene_depth.npy";

/// What the scene stage hands to the image's object jobs. It is small enough to live in a
/// job row: the depth itself is re-read from the artifacts (and scaled) or from the scene
/// cache, which gives the same map bit for bit as the stage computed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneSummary {
    /// Pixels.
    pub k: [[f64; 3]; 3],
    pub width: u32,
    pub height: u32,
    pub depth_source: DepthSource,
    pub alignment_scale: f64,
    /// See [`crate::SceneGeometry::alignment_shift`].
    #[serde(default)]
    pub alignment_shift: f64,
    /// The ground plane, `[nx, ny, nz, offset_m]` (`n . p + offset = 0`, `n` up).
    #[serde(default)]
    pub ground: Option<[f64; 4]>,
}

/// Where a run reads its inputs and what computes the rest.
#[derive(Debug, Clone, Default)]
pub struct Sources {
    /// Precomputed model outputs (`<root>/<image stem>/...`), when there are any.
    pub artifacts: Option<PathBuf>,
    /// The images; COCO `file_name`s are relative to it. Needed when a model reads pixels.
    pub images: Option<PathBuf>,
    /// Where the scene stage stores depth it computed with models, for the image's object
    /// jobs; absent: the artifacts folder.
    pub scene_cache: Option<PathBuf>,
    pub models: Models,
}

impl Sources {
    /// Everything from an artifacts folder (built-in super-resolution, no amodal stage).
    pub fn artifacts(root: &Path) -> Self {
        Self {
            artifacts: Some(root.to_path_buf()),
            ..Default::default()
        }
    }

    pub(super) fn artifact_dir(
        &self,
        image: &coco::Image,
        what: &str,
    ) -> Result<PathBuf, ErrorDetail> {
        self.artifacts
            .as_deref()
            .map(|root| image_dir(root, &image_stem(image)))
            .ok_or_else(|| {
                artifact_error(format!(
                    "image {}: {what} comes from the artifacts folder, and the run has none",
                    image.id
                ))
            })
    }

    /// A depth file of the artifacts folder that must be there.
    pub(super) fn required_depth(
        &self,
        image: &coco::Image,
        file: &str,
        width: u32,
        height: u32,
    ) -> Result<la3d_geometry::DepthMap, ErrorDetail> {
        let path = self.artifact_dir(image, file)?.join(file);
        read_depth(&path, width, height)
            .map_err(scene_file_error)?
            .ok_or_else(|| artifact_error(format!("{}: missing", path.display())))
    }

    pub(super) fn scene_cache_dir(&self, image: &coco::Image) -> Result<PathBuf, ErrorDetail> {
        self.scene_cache
            .as_deref()
            .or(self.artifacts.as_deref())
            .map(|root| image_dir(root, &image_stem(image)))
            .ok_or_else(|| {
                artifact_error(format!(
                    "image {}: depth computed by models needs a scene cache folder (or an \
                     artifacts folder) to be kept in",
                    image.id
                ))
            })
    }

    /// Where the image's file is, if the run names an images folder and the name is one
    /// under it.
    pub(super) fn image_path(&self, image: &coco::Image) -> Option<PathBuf> {
        crate::artifacts::file_under(self.images.as_deref()?, &image.file_name).ok()
    }

    /// The image's pixels, checked against its COCO record's size.
    pub(super) fn load_image(&self, image: &coco::Image) -> Result<RgbImage, ErrorDetail> {
        let root = self.images.as_deref().ok_or_else(|| {
            image_error(format!(
                "image {}: a model needs its pixels and the run names no images folder",
                image.id
            ))
        })?;
        let path = crate::artifacts::file_under(root, &image.file_name)
            .map_err(|e| image_error(format!("image {}: field `file_name`: {e}", image.id)))?;
        let bytes = crate::artifacts::read_file(&path).map_err(image_file_error)?;
        let img = image::load_from_memory(&bytes)
            .map_err(|e| image_error(format!("{}: {e}", path.display())))?
            .to_rgb8();
        if img.dimensions() != (image.width, image.height) {
            return Err(image_error(format!(
                "{}: {}x{} pixels, but its COCO record (image {}) says {}x{}",
                path.display(),
                img.width(),
                img.height(),
                image.id,
                image.width,
                image.height
            )));
        }
        Ok(img)
    }
}

/// An object job's failure code when its scene's output has gone missing: the queue runs
/// the scene again and the image's objects wait for it (`la3d_store::Store::fail`).
pub const SCENE_OUTPUT_MISSING: &str = "scene_output_missing";

/// The artifacts folder of an image: its file stem, or its id when the name has none.
pub fn image_stem(image: &coco::Image) -> String {
    Path::new(&image.file_name)
        .file_stem()
        .map_or_else(|| image.id.to_string(), |s| s.to_string_lossy().to_string())
}

/// The COCO3D image record of the image at `position` in its COCO file (COCO3D's val
/// numbering: 1,000,000 + position).
pub fn coco3d_image(position: usize, image: &coco::Image, camera: &PinholeCamera) -> Image {
    Image {
        id: categories::COCO3D_IMAGE_ID_START_VAL + position as u64,
        dataset_id: i64::from(categories::COCO3D_DATASET_ID_VAL),
        width: image.width,
        height: image.height,
        file_path: image.file_name.clone(),
        k: camera.k_rows(),
        src_90_rotate: 0,
        src_flagged: false,
        coco_image_id: Some(image.id),
    }
}

/// How an object ended: a box, or the stage and the reason it got none.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "outcome", rename_all = "snake_case")]
pub enum ObjectOutcome {
    Labelled {
        annotation: Box<Annotation>,
    },
    Unlabelled {
        /// `selection` (skipped by the rules) or `pipeline` (a stage failed).
        stage: String,
        code: String,
        detail: serde_json::Value,
    },
}

impl ObjectOutcome {
    /// No box because a pipeline stage failed.
    pub(super) fn failed(f: &Failure) -> Self {
        Self::unlabelled(
            "pipeline",
            f.code(),
            serde_json::to_value(f).unwrap_or_default(),
        )
    }

    pub(super) fn unlabelled(stage: &str, code: &str, detail: serde_json::Value) -> Self {
        ObjectOutcome::Unlabelled {
            stage: stage.to_string(),
            code: code.to_string(),
            detail,
        }
    }
}

/// A dataset's settings as the coordinator stores them and the workers read them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetSpec {
    /// Paths as the workers see them.
    pub coco: String,
    pub images: String,
    pub artifacts: Option<String>,
    /// Where model-computed scene depth is kept for the object jobs (absent: the
    /// artifacts folder); on a cluster, storage every worker sees.
    #[serde(default)]
    pub scene_cache: Option<String>,
    /// The name of the deployment's models configuration that serves the dataset's model
    /// capabilities (absent: everything from the artifacts folder). Only a name travels:
    /// each worker resolves it in its own catalogue.
    #[serde(default)]
    pub models: Option<String>,
    pub pipeline: PipelineConfig,
    pub selection: SelectionRules,
}

/// What a scene job works on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScenePayload {
    /// The image's position in the COCO file.
    pub position: usize,
    pub image: coco::Image,
}

/// What an object job works on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObjectPayload {
    pub position: usize,
    pub image: coco::Image,
    pub annotation: coco::Annotation,
    pub category_name: String,
    /// From all the image's masks, at submission (see [`visibility_estimates`]).
    #[serde(default)]
    pub visibility: Option<f64>,
}

/// A scene job's result: the summary its object jobs rebuild the scene from, and the
/// image's COCO3D record for the export.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneResult {
    pub summary: SceneSummary,
    pub image: Image,
}
