//! The stages cut into the units a queue runs: one scene job per image, one object job per
//! selected annotation. `run::label_dataset` and the service's workers both call these, so
//! a labelled dataset is the same whichever way it ran.

use std::path::{Path, PathBuf};

use la3d_api::ErrorDetail;
use la3d_formats::categories;
use la3d_formats::coco;
use la3d_formats::coco3d::{annotation_from_box, Annotation, AnnotationSource, Image};
use la3d_formats::npy::write_npy_f32;
use la3d_formats::selection::{select, Selection, SelectionRules};
use la3d_geometry::PinholeCamera;
use la3d_models::{ModelError, Models, RgbImage};
use serde::{Deserialize, Serialize};

use crate::artifacts::{
    image_dir, read_camera, read_depth, read_elevation, read_matches, read_mesh,
};
use crate::crop::{object_crop, paste_visible};
use crate::{
    object_stage_with_matches, scene_stage, Failure, Method, PipelineConfig, SceneGeometry,
};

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

    fn artifact_dir(&self, image: &coco::Image, what: &str) -> Result<PathBuf, ErrorDetail> {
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
    fn required_depth(
        &self,
        image: &coco::Image,
        file: &str,
        width: u32,
        height: u32,
    ) -> Result<la3d_geometry::DepthMap, ErrorDetail> {
        let path = self.artifact_dir(image, file)?.join(file);
        read_depth(&path, width, height)
            .map_err(artifact_error)?
            .ok_or_else(|| artifact_error(format!("{}: missing", path.display())))
    }

    fn scene_cache_dir(&self, image: &coco::Image) -> Result<PathBuf, ErrorDetail> {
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

    /// The image's pixels, checked against its COCO record's size.
    fn load_image(&self, image: &coco::Image) -> Result<RgbImage, ErrorDetail> {
        let root = self.images.as_deref().ok_or_else(|| {
            image_error(format!(
                "image {}: a model needs its pixels and the run names no images folder",
                image.id
            ))
        })?;
        let path = crate::artifacts::file_under(root, &image.file_name)
            .map_err(|e| image_error(format!("image {}: field `file_name`: {e}", image.id)))?;
        let bytes = crate::artifacts::read(&path).map_err(image_error)?;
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

// Why a stage could not run at all (as opposed to an object that got no box) is the
// contract's one error record, `la3d_api::ErrorDetail`: `artifact_error`, `image_error`,
// `model_error` or [`SCENE_OUTPUT_MISSING`], and whether it is worth running again later.

fn artifact_error(message: String) -> ErrorDetail {
    ErrorDetail::permanent("artifact_error", message)
}

fn image_error(message: String) -> ErrorDetail {
    ErrorDetail::permanent("image_error", message)
}

fn model_error(e: &ModelError) -> ErrorDetail {
    ErrorDetail::new("model_error", e.to_string(), e.is_transient())
}

/// The artifacts folder of an image: its file stem, or its id when the name has none.
pub fn image_stem(image: &coco::Image) -> String {
    Path::new(&image.file_name)
        .file_stem()
        .map_or_else(|| image.id.to_string(), |s| s.to_string_lossy().to_string())
}

/// The scene stage: intrinsics, relative and metric depth from the models or artifacts
/// the run names, aligned. Depth computed by models is stored in the scene cache for the
/// object jobs. Errors name the file or model at fault.
pub fn run_scene(
    sources: &Sources,
    image: &coco::Image,
    config: &PipelineConfig,
) -> Result<(SceneGeometry, SceneSummary), ErrorDetail> {
    let models = &sources.models;
    if models.relative_geometry.is_none() && models.metric_depth.is_none() {
        return scene_from_artifacts(sources, image, config);
    }
    let pixels = sources.load_image(image)?;
    let relative = match &models.relative_geometry {
        Some(m) => Some(m.relative_geometry(&pixels).map_err(|e| model_error(&e))?),
        None => None,
    };
    let (w, h) = (image.width, image.height);
    let camera = match (
        known_camera(image)?,
        relative.as_ref().and_then(|r| r.k_normalised),
    ) {
        (Some(camera), _) => camera,
        (None, Some(k)) => PinholeCamera::from_normalized(k, w, h).map_err(|e| {
            model_error(&ModelError::BadResponse {
                model: "relative geometry".into(),
                message: format!("intrinsics: {e}"),
            })
        })?,
        (None, None) => {
            read_camera(&sources.artifact_dir(image, "the camera")?).map_err(artifact_error)?
        }
    };
    let (relative_depth, relative_kind) = match relative {
        Some(r) => (r.depth, r.kind),
        None => (
            sources.required_depth(image, "relative_depth.npy", w, h)?,
            la3d_models::RelativeKind::Depth,
        ),
    };
    let metric_depth = match &models.metric_depth {
        Some(m) => {
            m.metric_depth(&pixels, Some(camera.fx))
                .map_err(|e| model_error(&e))?
                .depth
        }
        None => sources.required_depth(image, "metric_depth.npy", w, h)?,
    };
    let scene = scene_stage(
        camera,
        None,
        Some(&relative_depth),
        Some(&metric_depth),
        relative_kind,
        config,
    )
    .map_err(|m| {
        model_error(&ModelError::BadResponse {
            model: "depth".into(),
            message: format!("image {}: {m}", image.id),
        })
    })?;
    let dir = sources.scene_cache_dir(image)?;
    let path = dir.join(SCENE_DEPTH_FILE);
    std::fs::create_dir_all(&dir)
        .and_then(|()| {
            std::fs::write(
                &path,
                write_npy_f32(&[h as usize, w as usize], &scene.depth.values_m),
            )
        })
        .map_err(|e| artifact_error(format!("{}: {e}", path.display())))?;
    let summary = summary_of(&scene, DepthSource::SceneCache);
    Ok((scene, summary))
}

/// The camera the dataset gives for the image (Omni3D-style inputs carry K): it wins
/// over the relative-geometry model's and the artifacts folder's estimates.
fn known_camera(image: &coco::Image) -> Result<Option<PinholeCamera>, ErrorDetail> {
    image
        .k
        .map(|k| {
            PinholeCamera::from_k(k, image.width, image.height)
                .map_err(|e| image_error(format!("image {}: field `K`: {e}", image.id)))
        })
        .transpose()
}

fn summary_of(scene: &SceneGeometry, source: DepthSource) -> SceneSummary {
    SceneSummary {
        k: scene.camera.k_rows(),
        width: scene.camera.width,
        height: scene.camera.height,
        depth_source: source,
        alignment_scale: scene.alignment_scale,
        alignment_shift: scene.alignment_shift,
        ground: scene
            .ground
            .map(|g| [g.normal.x, g.normal.y, g.normal.z, g.offset_m]),
    }
}

fn scene_from_artifacts(
    sources: &Sources,
    image: &coco::Image,
    config: &PipelineConfig,
) -> Result<(SceneGeometry, SceneSummary), ErrorDetail> {
    let dir = sources.artifact_dir(image, "the scene")?;
    let camera = match known_camera(image)? {
        Some(camera) => camera,
        None => read_camera(&dir).map_err(artifact_error)?,
    };
    let (w, h) = (camera.width, camera.height);
    if (w, h) != (image.width, image.height) {
        return Err(artifact_error(format!(
            "{}: fields `W`, `H`: {w}x{h}, but image {} of the COCO file is {}x{}",
            dir.join("cam_params.json").display(),
            image.id,
            image.width,
            image.height
        )));
    }
    let read = |file: &str| read_depth(&dir.join(file), w, h).map_err(artifact_error);
    let aligned = read("depth_map.npy")?;
    let source = if aligned.is_some() {
        DepthSource::DepthMap
    } else {
        DepthSource::RelativeDepth
    };
    let (relative, metric) = match aligned {
        Some(_) => (None, None),
        None => (read("relative_depth.npy")?, read("metric_depth.npy")?),
    };
    let scene = scene_stage(
        camera,
        aligned,
        relative.as_ref(),
        metric.as_ref(),
        la3d_models::RelativeKind::Depth,
        config,
    )
    .map_err(|m| artifact_error(format!("{}: {m}", dir.display())))?;
    let summary = summary_of(&scene, source);
    Ok((scene, summary))
}

/// Rebuilds the scene stage's output from its summary, without fitting again.
pub fn load_scene(
    sources: &Sources,
    image: &coco::Image,
    summary: &SceneSummary,
) -> Result<SceneGeometry, ErrorDetail> {
    let camera = PinholeCamera::from_k(summary.k, summary.width, summary.height)
        .map_err(|e| artifact_error(format!("scene summary of image {}: {e}", image.id)))?;
    let path = match summary.depth_source {
        DepthSource::DepthMap => sources.artifact_dir(image, "depth")?.join("depth_map.npy"),
        DepthSource::RelativeDepth => sources
            .artifact_dir(image, "depth")?
            .join("relative_depth.npy"),
        DepthSource::SceneCache => sources.scene_cache_dir(image)?.join(SCENE_DEPTH_FILE),
    };
    let read = read_depth(&path, summary.width, summary.height)
        .map_err(artifact_error)?
        .ok_or_else(|| match summary.depth_source {
            // The scene stage's own output is gone (a cleaned or lost cache): the scene
            // job can make it again, and the queue sends it back for that.
            DepthSource::SceneCache => ErrorDetail::transient(
                SCENE_OUTPUT_MISSING,
                format!(
                    "{}: the scene stage's output is missing; its scene runs again",
                    path.display()
                ),
            ),
            _ => artifact_error(format!(
                "{}: missing (the scene stage read it)",
                path.display()
            )),
        })?;
    let depth = if summary.depth_source == DepthSource::RelativeDepth {
        crate::scaled_depth(&read, summary.alignment_scale)
    } else {
        read
    };
    Ok(SceneGeometry {
        camera,
        depth,
        alignment_scale: summary.alignment_scale,
        alignment_shift: summary.alignment_shift,
        ground: summary
            .ground
            .map(|[x, y, z, offset_m]| la3d_geometry::plane::Plane {
                normal: la3d_geometry::Vector3::new(x, y, z),
                offset_m,
            }),
    })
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
    fn failed(f: &Failure) -> Self {
        Self::unlabelled(
            "pipeline",
            f.code(),
            serde_json::to_value(f).unwrap_or_default(),
        )
    }

    fn unlabelled(stage: &str, code: &str, detail: serde_json::Value) -> Self {
        ObjectOutcome::Unlabelled {
            stage: stage.to_string(),
            code: code.to_string(),
            detail,
        }
    }
}

/// One annotation of an image whose scene stage has run.
pub struct ObjectTask<'a> {
    pub image: &'a coco::Image,
    pub coco3d_image: &'a Image,
    pub annotation: &'a coco::Annotation,
    /// The annotation's COCO category name.
    pub category_name: &'a str,
    /// Visibility estimated from the image's masks ([`visibility_estimates`]), for the
    /// ensemble.
    pub visibility: Option<f64>,
}

/// Each annotation's visibility estimated from all the image's masks (annotation order)
/// when the run's method uses it (the ensemble), `None` otherwise; annotations without a
/// decodable mask get 0.
pub fn visibility_estimates(
    image: &coco::Image,
    annotations: &[&coco::Annotation],
    config: &PipelineConfig,
) -> Vec<Option<f64>> {
    if config.method != Method::Ensemble {
        return vec![None; annotations.len()];
    }
    let masks: Vec<Option<la3d_formats::mask::Mask>> = annotations
        .iter()
        .map(|a| {
            a.segmentation.as_ref().and_then(|s| {
                la3d_formats::mask::decode_segmentation(s, image.height, image.width)
                    .ok()
                    .map(|r| r.to_mask())
            })
        })
        .collect();
    (0..masks.len())
        .map(|i| {
            let Some(target) = &masks[i] else {
                return Some(0.0);
            };
            let others: Vec<&la3d_formats::mask::Mask> = masks
                .iter()
                .enumerate()
                .filter(|(j, _)| *j != i)
                .filter_map(|(_, m)| m.as_ref())
                .collect();
            Some(crate::baseline::estimate_visibility(target, &others))
        })
        .collect()
}

/// The crop the image-to-3D stages see: side, pixels, and the share of it the object's
/// longer side fills (the reference's 512 and 70 %).
pub const CROP_SIDE_PX: u32 = 512;
pub const CROP_FILL: f64 = 0.7;

/// Why an object's pose could not be found: a recorded reason, or a stage that could not
/// run.
enum ObjectError {
    Failure(Failure),
    Stage(ErrorDetail),
}

impl From<Failure> for ObjectError {
    fn from(f: Failure) -> Self {
        ObjectError::Failure(f)
    }
}

impl From<ErrorDetail> for ObjectError {
    fn from(e: ErrorDetail) -> Self {
        ObjectError::Stage(e)
    }
}

impl From<crate::matcher::MatcherError> for ObjectError {
    fn from(e: crate::matcher::MatcherError) -> Self {
        match e {
            crate::matcher::MatcherError::Model(e) => model_err(e),
            crate::matcher::MatcherError::Failure(f) => ObjectError::Failure(f),
        }
    }
}

fn model_err(e: ModelError) -> ObjectError {
    ObjectError::Stage(model_error(&e))
}

/// The object stage for one annotation: a box, or the reason it got none. `Err` only for
/// a model that was away or overloaded: the job is worth running again later.
pub fn run_object(
    sources: &Sources,
    scene: &SceneGeometry,
    task: &ObjectTask,
    rules: &SelectionRules,
    config: &PipelineConfig,
) -> Result<ObjectOutcome, ErrorDetail> {
    let ObjectTask {
        image,
        annotation,
        category_name,
        visibility,
        ..
    } = *task;
    let mask = match select(annotation, image, rules) {
        Selection::Selected { mask } => mask.to_mask(),
        Selection::Skipped(reason) => {
            return Ok(ObjectOutcome::unlabelled(
                "selection",
                reason.code(),
                serde_json::to_value(&reason).unwrap_or_default(),
            ))
        }
    };
    let Some(category) = categories::by_name(category_name) else {
        return Ok(ObjectOutcome::unlabelled(
            "pipeline",
            "unknown_category",
            serde_json::json!({"category_id": annotation.category_id, "name": category_name}),
        ));
    };
    let use_baseline = match config.method {
        Method::Labelany3d => false,
        Method::Baseline => true,
        Method::Ensemble => visibility.unwrap_or(1.0) < config.ensemble_visibility,
    };
    if use_baseline {
        return Ok(baseline_outcome(scene, &mask, task, category, config));
    }
    let result = match &sources.models.image_to_3d {
        Some(model) => pose_from_models(sources, model.as_ref(), scene, task, &mask, config),
        None => pose_from_artifacts(sources, scene, task, &mask, config),
    };
    let (r, model_ms) = match result {
        Ok(r) => r,
        Err(ObjectError::Failure(f)) => return Ok(ObjectOutcome::failed(&f)),
        Err(ObjectError::Stage(e)) if e.transient => return Err(e),
        Err(ObjectError::Stage(e)) => {
            return Ok(ObjectOutcome::unlabelled(
                "pipeline",
                &e.code,
                serde_json::json!({"message": e.message}),
            ))
        }
    };
    let mut diagnostics = serde_json::to_value(&r.diagnostics).unwrap_or_default();
    if let (Some(map), Some(ms)) = (diagnostics.as_object_mut(), model_ms) {
        map.insert("model_ms".into(), ms.into());
    }
    Ok(box_outcome(
        task,
        category,
        r.diagnostics.score,
        diagnostics,
        &r.box_in_cam,
    ))
}

/// An artifact that cannot be read now is the storage's trouble (transient: the job runs
/// again); one that is there but wrong is this object's answer.
fn artifact_io(message: String) -> ObjectError {
    ObjectError::Stage(ErrorDetail::transient("artifact_io", message))
}

/// The mesh: missing is `no_mesh`, there but unreadable as a mesh is `mesh_invalid`.
fn mesh_error(e: crate::artifacts::ArtifactError) -> ObjectError {
    use crate::artifacts::ArtifactError;
    match e {
        ArtifactError::Missing(message) => Failure::NoMesh { message }.into(),
        ArtifactError::Corrupt(message) => Failure::MeshInvalid { message }.into(),
        ArtifactError::Io(message) => artifact_io(message),
    }
}

/// Matches and elevation files: there but wrong is `artifact_invalid` (it used to read as
/// `no_mesh`).
fn side_file_error(e: crate::artifacts::ArtifactError) -> ObjectError {
    use crate::artifacts::ArtifactError;
    match e {
        ArtifactError::Missing(message) | ArtifactError::Corrupt(message) => {
            Failure::ArtifactInvalid { message }.into()
        }
        ArtifactError::Io(message) => artifact_io(message),
    }
}

/// The pose from the artifacts folder's mesh: by its matches, or by the heading search.
fn pose_from_artifacts(
    sources: &Sources,
    scene: &SceneGeometry,
    task: &ObjectTask,
    mask: &la3d_formats::mask::Mask,
    config: &PipelineConfig,
) -> Result<(crate::ObjectResult, Option<f64>), ObjectError> {
    let id = task.annotation.id;
    let dir = sources.artifact_dir(task.image, "the mesh")?;
    let mesh = read_mesh(&dir, id).map_err(mesh_error)?;
    let r = match read_matches(&dir, id).map_err(side_file_error)? {
        Some(m) if !config.model_free_pose => {
            object_stage_with_matches(scene, &mesh, &m, mask, config)?
        }
        // Neither a matcher nor matches: search the headings, at the elevation model's
        // angle when the run has one (on the crop the reference shows it), else the file's.
        _ => {
            let elevation = match &sources.models.elevation {
                Some(model) => {
                    let (_, completed) = completed_crop(sources, task, mask)?;
                    Some(model.elevation_deg(&completed).map_err(model_err)?)
                }
                None => read_elevation(&dir, id).map_err(side_file_error)?,
            };
            heading_search(scene, elevation, &mesh, mask, config)?
        }
    };
    Ok((r, None))
}

/// The reference's crop of the object (super-resolved, 70 % fill, mask as alpha), and the
/// same after amodal completion with the visible pixels pasted back.
fn completed_crop(
    sources: &Sources,
    task: &ObjectTask,
    mask: &la3d_formats::mask::Mask,
) -> Result<(crate::crop::ObjectCrop, la3d_models::RgbaImage), ObjectError> {
    let models = &sources.models;
    let pixels = sources.load_image(task.image)?;
    let crop = object_crop(
        &pixels,
        mask,
        models.super_resolution.as_ref(),
        CROP_SIDE_PX,
        CROP_FILL,
    )
    .map_err(model_err)?
    .ok_or(Failure::NoMaskOverlap)?;
    let completed = models
        .amodal_completion
        .complete(&crop.image, task.category_name)
        .map_err(model_err)?;
    let completed = paste_visible(&crop.image, &completed);
    Ok((crop, completed))
}

/// The reference's object stages on models: super-resolved crop, amodal completion,
/// elevation, image to 3D; then the pose by the matcher's two passes when the run has
/// a matcher, else by the heading search. Returns the time spent in model calls too.
fn pose_from_models(
    sources: &Sources,
    image_to_3d: &dyn la3d_models::ImageTo3dModel,
    scene: &SceneGeometry,
    task: &ObjectTask,
    mask: &la3d_formats::mask::Mask,
    config: &PipelineConfig,
) -> Result<(crate::ObjectResult, Option<f64>), ObjectError> {
    let models = &sources.models;
    let started = std::time::Instant::now();
    let (crop, completed) = completed_crop(sources, task, mask)?;
    let elevation = match (&models.elevation, &sources.artifacts) {
        (Some(m), _) => Some(m.elevation_deg(&completed).map_err(model_err)?),
        (None, Some(_)) => read_elevation(
            &sources.artifact_dir(task.image, "the elevation")?,
            task.annotation.id,
        )
        .map_err(side_file_error)?,
        (None, None) => None,
    };
    let glb = image_to_3d.mesh_glb(&completed).map_err(model_err)?;
    let mesh =
        la3d_geometry::mesh::mesh_from_gltf(&glb, &la3d_geometry::mesh::no_external_resources)
            .map_err(|e| Failure::MeshInvalid {
                message: format!("the image-to-3D model's GLB: {e}"),
            })?;
    let mut model_ms = started.elapsed().as_secs_f64() * 1e3;
    let r = match &models.matcher {
        Some(matcher) => {
            let (r, matcher_ms) = crate::matcher::object_stage_with_matcher(
                scene,
                &mesh,
                &crop,
                &completed,
                elevation,
                matcher.as_ref(),
                mask,
                config,
            )?;
            model_ms += matcher_ms;
            r
        }
        None => heading_search(scene, elevation, &mesh, mask, config)?,
    };
    Ok((r, Some(model_ms)))
}

/// The pose without a matcher or matches, on the scene's ground.
fn heading_search(
    scene: &SceneGeometry,
    elevation_deg: Option<f64>,
    mesh: &la3d_geometry::mesh::TriangleMesh,
    mask: &la3d_formats::mask::Mask,
    config: &PipelineConfig,
) -> Result<crate::ObjectResult, Failure> {
    crate::model_free::object_stage_model_free(
        scene,
        scene.ground.as_ref(),
        elevation_deg,
        mesh,
        mask,
        config,
    )
}

fn baseline_outcome(
    scene: &SceneGeometry,
    mask: &la3d_formats::mask::Mask,
    task: &ObjectTask,
    category: &'static la3d_formats::categories::Category,
    config: &PipelineConfig,
) -> ObjectOutcome {
    let Some(prior) = crate::priors::prior(task.category_name) else {
        let f = Failure::NoPrior {
            category: task.category_name.to_string(),
        };
        return ObjectOutcome::failed(&f);
    };
    let (b, diagnostics) =
        match crate::baseline::baseline_box(scene, scene.ground.as_ref(), mask, prior, config.seed)
        {
            Ok(r) => r,
            Err(f) => return ObjectOutcome::failed(&f),
        };
    let d = serde_json::to_value(&diagnostics).unwrap_or_default();
    box_outcome(task, category, diagnostics.score, d, &b)
}

/// The COCO3D annotation of an object's box, its score and diagnostics (with the
/// visibility estimate added when there is one).
fn box_outcome(
    task: &ObjectTask,
    category: &'static la3d_formats::categories::Category,
    score: f64,
    mut diagnostics: serde_json::Value,
    b: &la3d_geometry::Box3D,
) -> ObjectOutcome {
    if let (Some(map), Some(v)) = (diagnostics.as_object_mut(), task.visibility) {
        map.insert("visibility_estimate".into(), v.into());
    }
    let src = AnnotationSource {
        id: categories::COCO3D_ANNOTATION_ID_START_VAL + task.annotation.id,
        image: task.coco3d_image,
        category,
        coco_bbox_xywh: task.annotation.bbox.as_slice().try_into().ok(),
        coco_annotation_id: Some(task.annotation.id),
        score: Some(score),
        diagnostics: Some(diagnostics),
    };
    labelled(&src, b)
}

/// The COCO3D annotation of a box, or `bad_camera` when the image's camera cannot take it.
fn labelled(src: &AnnotationSource, b: &la3d_geometry::Box3D) -> ObjectOutcome {
    match annotation_from_box(src, b) {
        Ok(a) => ObjectOutcome::Labelled {
            annotation: Box::new(a),
        },
        Err(e) => ObjectOutcome::unlabelled(
            "pipeline",
            "bad_camera",
            serde_json::json!({"message": e.to_string()}),
        ),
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
