//! A whole dataset through the stages, on precomputed artifacts: selection, the scene
//! stage per image, the object stage per selected object, and the COCO3D labels with every
//! object that got no box listed with its reason.

use std::path::Path;

use la3d_formats::categories;
use la3d_formats::coco::{Dataset, DatasetIndex};
use la3d_formats::coco3d::{
    annotation_from_box, AnnotationSource, Category, Coco3dFile, Image, Info,
};
use la3d_formats::selection::{select, Selection, SelectionRules};
use serde::Serialize;

use crate::artifacts::{image_dir, read_camera, read_depth, read_matches, read_mesh};
use crate::{object_stage_with_matches, scene_stage, Failure, PipelineConfig};

/// An object without a box, and why.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Unlabelled {
    pub image_id: u64,
    pub annotation_id: u64,
    /// `selection` (skipped by the rules) or `pipeline` (a stage failed).
    pub stage: &'static str,
    pub code: String,
    pub detail: serde_json::Value,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunReport {
    pub images: usize,
    pub objects: usize,
    pub selected: usize,
    pub boxes: usize,
    pub unlabelled: Vec<Unlabelled>,
}

/// Labels `coco` with the artifacts under `root`. COCO3D image ids follow COCO3D's
/// numbering (val: 1,000,000 + the image's position in the COCO file), annotation ids
/// 100,000,000 + the COCO annotation id; the COCO ids are kept beside them.
pub fn label_dataset(
    coco: &Dataset,
    root: &Path,
    rules: &SelectionRules,
    config: &PipelineConfig,
) -> (Coco3dFile, RunReport) {
    let mut out = Coco3dFile {
        info: Info {
            id: i64::from(categories::COCO3D_DATASET_ID_VAL),
            source: "COCO".into(),
            name: "la3d labels".into(),
            split: "val".into(),
            version: env!("CARGO_PKG_VERSION").into(),
            url: String::new(),
        },
        images: Vec::new(),
        categories: Vec::new(),
        annotations: Vec::new(),
    };
    let mut report = RunReport {
        images: coco.images.len(),
        objects: coco.annotations.len(),
        selected: 0,
        boxes: 0,
        unlabelled: Vec::new(),
    };
    let coco_names: std::collections::HashMap<u64, &str> = coco
        .categories
        .iter()
        .map(|c| (c.id, c.name.as_str()))
        .collect();
    let mut used = std::collections::BTreeSet::new();
    let fail = |report: &mut RunReport,
                image_id: u64,
                annotation_id: u64,
                stage: &'static str,
                code: &str,
                detail: serde_json::Value| {
        report.unlabelled.push(Unlabelled {
            image_id,
            annotation_id,
            stage,
            code: code.to_string(),
            detail,
        });
    };
    let index_of = DatasetIndex::new(coco);
    for (index, image) in coco.images.iter().enumerate() {
        let anns: Vec<_> = index_of
            .annotations_by_image
            .get(&image.id)
            .map(|v| v.iter().map(|&i| &coco.annotations[i]).collect())
            .unwrap_or_default();
        let stem = Path::new(&image.file_name)
            .file_stem()
            .map_or_else(|| image.id.to_string(), |s| s.to_string_lossy().to_string());
        let dir = image_dir(root, &stem);
        let scene = read_camera(&dir).and_then(|camera| {
            let aligned = read_depth(&dir.join("depth_map.npy"), camera.width, camera.height)?;
            let relative =
                read_depth(&dir.join("relative_depth.npy"), camera.width, camera.height)?;
            let metric = read_depth(&dir.join("metric_depth.npy"), camera.width, camera.height)?;
            scene_stage(camera, aligned, relative.as_ref(), metric.as_ref(), config)
        });
        let scene = match scene {
            Ok(s) => s,
            Err(message) => {
                for a in &anns {
                    fail(
                        &mut report,
                        image.id,
                        a.id,
                        "pipeline",
                        "scene_failed",
                        serde_json::json!({"message": message}),
                    );
                }
                continue;
            }
        };
        let c3_image = Image {
            id: categories::COCO3D_IMAGE_ID_START_VAL + index as u64,
            dataset_id: i64::from(categories::COCO3D_DATASET_ID_VAL),
            width: image.width,
            height: image.height,
            file_path: image.file_name.clone(),
            k: scene.camera.k_rows(),
            src_90_rotate: 0,
            src_flagged: false,
            coco_image_id: Some(image.id),
        };
        for a in anns {
            let mask = match select(a, image, rules) {
                Selection::Selected { mask } => mask.to_mask(),
                Selection::Skipped(reason) => {
                    let code = reason.code();
                    fail(
                        &mut report,
                        image.id,
                        a.id,
                        "selection",
                        code,
                        serde_json::to_value(&reason).unwrap_or_default(),
                    );
                    continue;
                }
            };
            report.selected += 1;
            let Some(category) = coco_names
                .get(&a.category_id)
                .and_then(|n| categories::by_name(n))
            else {
                fail(
                    &mut report,
                    image.id,
                    a.id,
                    "pipeline",
                    "unknown_category",
                    serde_json::json!({"category_id": a.category_id}),
                );
                continue;
            };
            let result = read_mesh(&dir, a.id)
                .map_err(|message| Failure::NoMesh { message })
                .and_then(|mesh| {
                    let matches =
                        read_matches(&dir, a.id).map_err(|message| Failure::NoMesh { message })?;
                    let matches = matches.ok_or(Failure::NoMatches)?;
                    object_stage_with_matches(&scene, &mesh, &matches, &mask, config)
                });
            match result {
                Ok(r) => {
                    let src = AnnotationSource {
                        id: categories::COCO3D_ANNOTATION_ID_START_VAL + a.id,
                        image: &c3_image,
                        category,
                        coco_bbox_xywh: a.bbox.as_slice().try_into().ok(),
                        coco_annotation_id: Some(a.id),
                        score: Some(r.diagnostics.score),
                        diagnostics: serde_json::to_value(&r.diagnostics).ok(),
                    };
                    match annotation_from_box(&src, &r.box_in_cam) {
                        Ok(ann) => {
                            used.insert(category.omni3d_id);
                            out.annotations.push(ann);
                            report.boxes += 1;
                        }
                        Err(e) => fail(
                            &mut report,
                            image.id,
                            a.id,
                            "pipeline",
                            "bad_camera",
                            serde_json::json!({"message": e.to_string()}),
                        ),
                    }
                }
                Err(f) => {
                    let code = f.code();
                    fail(
                        &mut report,
                        image.id,
                        a.id,
                        "pipeline",
                        code,
                        serde_json::to_value(&f).unwrap_or_default(),
                    );
                }
            }
        }
        out.images.push(c3_image);
    }
    out.categories = used
        .iter()
        .filter_map(|&id| categories::by_omni3d_id(id))
        .map(|c| Category {
            id: u64::from(c.omni3d_id),
            name: c.name.to_string(),
            supercategory: c.supercategory.to_string(),
        })
        .collect();
    (out, report)
}
