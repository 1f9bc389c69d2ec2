//! The stages cut into the units a queue runs: one scene job per image, one object job per
//! selected annotation. `run::label_dataset` and the service's workers both call these, so
//! a labelled dataset is the same whichever way it ran.

use std::path::Path;

use la3d_formats::categories;
use la3d_formats::coco;
use la3d_formats::coco3d::{annotation_from_box, Annotation, AnnotationSource, Image};
use la3d_formats::selection::{select, Selection, SelectionRules};
use la3d_geometry::PinholeCamera;
use serde::{Deserialize, Serialize};

use crate::artifacts::{
    image_dir, read_camera, read_depth, read_elevation, read_matches, read_mesh,
};
use crate::{
    object_stage_with_matches, scene_stage, Failure, Method, PipelineConfig, SceneGeometry,
};

/// Which artifact the scene's metric depth comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DepthSource {
    /// `depth_map.npy`, already metric and aligned.
    DepthMap,
    /// `relative_depth.npy` times `alignment_scale`.
    RelativeDepth,
}

/// What the scene stage hands to the image's object jobs. It is small enough to live in a
/// job row: the depth itself is re-read from the artifacts and scaled, which gives the
/// same map bit for bit as the stage computed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneSummary {
    /// Pixels.
    pub k: [[f64; 3]; 3],
    pub width: u32,
    pub height: u32,
    pub depth_source: DepthSource,
    pub alignment_scale: f64,
    /// The ground plane, `[nx, ny, nz, offset_m]` (`n . p + offset = 0`, `n` up).
    #[serde(default)]
    pub ground: Option<[f64; 4]>,
}

/// The artifacts folder of an image: its file stem, or its id when the name has none.
pub fn image_stem(image: &coco::Image) -> String {
    Path::new(&image.file_name)
        .file_stem()
        .map_or_else(|| image.id.to_string(), |s| s.to_string_lossy().to_string())
}

/// The scene stage on an image's artifacts. Errors name the file at fault.
pub fn run_scene(
    root: &Path,
    image: &coco::Image,
    config: &PipelineConfig,
) -> Result<(SceneGeometry, SceneSummary), String> {
    let dir = image_dir(root, &image_stem(image));
    let camera = read_camera(&dir)?;
    let (w, h) = (camera.width, camera.height);
    let aligned = read_depth(&dir.join("depth_map.npy"), w, h)?;
    let source = if aligned.is_some() {
        DepthSource::DepthMap
    } else {
        DepthSource::RelativeDepth
    };
    let relative = match aligned {
        Some(_) => None,
        None => read_depth(&dir.join("relative_depth.npy"), w, h)?,
    };
    let metric = match aligned {
        Some(_) => None,
        None => read_depth(&dir.join("metric_depth.npy"), w, h)?,
    };
    let scene = scene_stage(camera, aligned, relative.as_ref(), metric.as_ref(), config)?;
    let summary = SceneSummary {
        k: scene.camera.k_rows(),
        width: w,
        height: h,
        depth_source: source,
        alignment_scale: scene.alignment_scale,
        ground: scene
            .ground
            .map(|g| [g.normal.x, g.normal.y, g.normal.z, g.offset_m]),
    };
    Ok((scene, summary))
}

/// Rebuilds the scene stage's output from its summary, without fitting again.
pub fn load_scene(
    root: &Path,
    image: &coco::Image,
    summary: &SceneSummary,
) -> Result<SceneGeometry, String> {
    let dir = image_dir(root, &image_stem(image));
    let camera = PinholeCamera::from_k(summary.k, summary.width, summary.height)
        .map_err(|e| format!("scene summary of image {}: {e}", image.id))?;
    let (file, scale) = match summary.depth_source {
        DepthSource::DepthMap => ("depth_map.npy", 1.0),
        DepthSource::RelativeDepth => ("relative_depth.npy", summary.alignment_scale),
    };
    let path = dir.join(file);
    let read = read_depth(&path, summary.width, summary.height)?
        .ok_or_else(|| format!("{}: missing (the scene stage read it)", path.display()))?;
    let depth = if summary.depth_source == DepthSource::DepthMap {
        read
    } else {
        crate::scaled_depth(&read, scale)
    };
    Ok(SceneGeometry {
        camera,
        depth,
        alignment_scale: summary.alignment_scale,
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

/// The object stage for one annotation.
pub fn run_object(
    root: &Path,
    scene: &SceneGeometry,
    task: &ObjectTask,
    rules: &SelectionRules,
    config: &PipelineConfig,
) -> ObjectOutcome {
    let ObjectTask {
        image,
        coco3d_image,
        annotation,
        category_name,
        visibility,
    } = *task;
    let mask = match select(annotation, image, rules) {
        Selection::Selected { mask } => mask.to_mask(),
        Selection::Skipped(reason) => {
            return ObjectOutcome::unlabelled(
                "selection",
                reason.code(),
                serde_json::to_value(&reason).unwrap_or_default(),
            )
        }
    };
    let Some(category) = categories::by_name(category_name) else {
        return ObjectOutcome::unlabelled(
            "pipeline",
            "unknown_category",
            serde_json::json!({"category_id": annotation.category_id, "name": category_name}),
        );
    };
    let use_baseline = match config.method {
        Method::Labelany3d => false,
        Method::Baseline => true,
        Method::Ensemble => visibility.unwrap_or(1.0) < config.ensemble_visibility,
    };
    if use_baseline {
        return baseline_outcome(scene, &mask, task, category, config);
    }
    let dir = image_dir(root, &image_stem(image));
    let result = read_mesh(&dir, annotation.id)
        .map_err(|message| Failure::NoMesh { message })
        .and_then(|mesh| {
            let matches =
                read_matches(&dir, annotation.id).map_err(|message| Failure::NoMesh { message })?;
            match matches {
                Some(m) if !config.model_free_pose => {
                    object_stage_with_matches(scene, &mesh, &m, &mask, config)
                }
                // Neither a matcher nor matches: search the headings.
                _ => {
                    let elevation = read_elevation(&dir, annotation.id)
                        .map_err(|message| Failure::NoMesh { message })?;
                    crate::model_free::object_stage_model_free(
                        scene,
                        scene.ground.as_ref(),
                        elevation,
                        &mesh,
                        &mask,
                        config,
                    )
                }
            }
        });
    let r = match result {
        Ok(r) => r,
        Err(f) => return ObjectOutcome::failed(&f),
    };
    let src = AnnotationSource {
        id: categories::COCO3D_ANNOTATION_ID_START_VAL + annotation.id,
        image: coco3d_image,
        category,
        coco_bbox_xywh: annotation.bbox.as_slice().try_into().ok(),
        coco_annotation_id: Some(annotation.id),
        score: Some(r.diagnostics.score),
        diagnostics: serde_json::to_value(&r.diagnostics).ok().map(|mut d| {
            if let (Some(map), Some(v)) = (d.as_object_mut(), visibility) {
                map.insert("visibility_estimate".into(), v.into());
            }
            d
        }),
    };
    labelled(&src, &r.box_in_cam)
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
    let mut d = serde_json::to_value(&diagnostics).unwrap_or_default();
    if let (Some(map), Some(v)) = (d.as_object_mut(), task.visibility) {
        map.insert("visibility_estimate".into(), v.into());
    }
    let src = AnnotationSource {
        id: categories::COCO3D_ANNOTATION_ID_START_VAL + task.annotation.id,
        image: task.coco3d_image,
        category,
        coco_bbox_xywh: task.annotation.bbox.as_slice().try_into().ok(),
        coco_annotation_id: Some(task.annotation.id),
        score: Some(diagnostics.score),
        diagnostics: Some(d),
    };
    labelled(&src, &b)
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
