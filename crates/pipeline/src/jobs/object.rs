//! The object job: one annotation's pose and box, from the artifacts folder or the models.

use super::contract::*;
use super::errors::*;

use la3d_api::ErrorDetail;
use la3d_formats::categories;
use la3d_formats::coco;
use la3d_formats::coco3d::{annotation_from_box, AnnotationSource, Image};
use la3d_formats::selection::{select, Selection, SelectionRules};

use crate::artifacts::{read_elevation, read_matches, read_mesh};
use crate::crop::{object_crop, paste_visible};
use crate::{object_stage_with_matches, Failure, Method, PipelineConfig, SceneGeometry};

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

/// The files an object job reads first: its scene's depth, then the mesh and matches (from
/// the artifacts) or the image (for the image-to-3D model's crop). Pure; for fetching them
/// at once and ahead of the job ([`crate::artifacts::prefetch`]).
pub fn object_inputs(
    sources: &Sources,
    image: &coco::Image,
    annotation_id: u64,
    summary: &super::SceneSummary,
) -> Vec<std::path::PathBuf> {
    let mut paths: Vec<_> = super::scene::scene_depth_path(sources, image, summary)
        .into_iter()
        .collect();
    if sources.models.image_to_3d.is_some() {
        paths.extend(sources.image_path(image));
    } else if let Ok(dir) = sources.artifact_dir(image, "the mesh") {
        paths.extend(crate::artifacts::object_files(&dir, annotation_id));
    }
    paths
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
    crate::artifacts::prefetch(&crate::artifacts::object_files(&dir, id));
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
