//! A whole dataset through the stages in one process: the
//! reference the service's output is checked against. Selection, the scene stage per
//! image, the object stage per selected object, and the COCO3D labels with every object
//! that got no box listed with its reason.

use std::collections::{BTreeSet, HashMap};

use la3d_formats::categories;
use la3d_formats::coco::{Dataset, DatasetIndex};
use la3d_formats::coco3d::{Category, Coco3dFile, Info};
use la3d_formats::selection::{select, Selection, SelectionRules};
use serde::Serialize;

use crate::jobs::{
    coco3d_image, run_object, run_scene, visibility_estimates, ObjectOutcome, ObjectTask, Sources,
};
use crate::PipelineConfig;

/// An object without a box, and why.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Unlabelled {
    pub image_id: u64,
    pub annotation_id: u64,
    /// `selection` (skipped by the rules) or `pipeline` (a stage failed).
    pub stage: String,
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

/// The `info` block of every labels file la3d writes.
pub fn labels_info() -> Info {
    Info {
        id: i64::from(categories::COCO3D_DATASET_ID_VAL),
        source: "COCO".into(),
        name: "la3d labels".into(),
        split: "val".into(),
        version: env!("CARGO_PKG_VERSION").into(),
        url: String::new(),
    }
}

/// The `categories` block for the Omni3D ids the annotations use.
pub fn used_categories(omni3d_ids: &BTreeSet<u32>) -> Vec<Category> {
    omni3d_ids
        .iter()
        .filter_map(|&id| categories::by_omni3d_id(id))
        .map(|c| Category {
            id: u64::from(c.omni3d_id),
            name: c.name.to_string(),
            supercategory: c.supercategory.to_string(),
        })
        .collect()
}

/// Labels `coco` with the models and artifacts of `sources`. COCO3D image ids follow COCO3D's
/// numbering (val: 1,000,000 + the image's position in the COCO file), annotation ids
/// 100,000,000 + the COCO annotation id; the COCO ids are kept beside them.
pub fn label_dataset(
    coco: &Dataset,
    sources: &Sources,
    rules: &SelectionRules,
    config: &PipelineConfig,
) -> (Coco3dFile, RunReport) {
    let mut out = Coco3dFile {
        info: labels_info(),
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
    let coco_names: HashMap<u64, &str> = coco
        .categories
        .iter()
        .map(|c| (c.id, c.name.as_str()))
        .collect();
    let mut used = BTreeSet::new();
    let index_of = DatasetIndex::new(coco);
    for (position, image) in coco.images.iter().enumerate() {
        let anns: Vec<_> = index_of
            .annotations_by_image
            .get(&image.id)
            .map(|v| v.iter().map(|&i| &coco.annotations[i]).collect())
            .unwrap_or_default();
        let mut record = |a: &la3d_formats::coco::Annotation, stage: &str, code: &str, detail| {
            report.unlabelled.push(Unlabelled {
                image_id: image.id,
                annotation_id: a.id,
                stage: stage.to_string(),
                code: code.to_string(),
                detail,
            })
        };
        let scene = match run_scene(sources, image, config) {
            Ok((scene, _)) => scene,
            Err(e) => {
                for a in &anns {
                    if let Selection::Skipped(reason) = select(a, image, rules) {
                        record(a, "selection", reason.code(), serde_json::json!(reason));
                    } else {
                        record(
                            a,
                            "pipeline",
                            "scene_failed",
                            serde_json::json!({"code": e.code, "message": e.message}),
                        );
                    }
                }
                continue;
            }
        };
        let c3_image = coco3d_image(position, image, &scene.camera);
        let visibility = visibility_estimates(image, &anns, config);
        for (a, v) in anns.into_iter().zip(visibility) {
            let task = ObjectTask {
                image,
                coco3d_image: &c3_image,
                annotation: a,
                category_name: coco_names.get(&a.category_id).copied().unwrap_or(""),
                visibility: v,
            };
            // In one process there is no queue to retry a model that was away later: the
            // object is listed with the model's error instead.
            let outcome = run_object(sources, &scene, &task, rules, config).unwrap_or_else(|e| {
                ObjectOutcome::Unlabelled {
                    stage: "pipeline".into(),
                    code: e.code,
                    detail: serde_json::json!({"message": e.message, "transient": true}),
                }
            });
            match outcome {
                ObjectOutcome::Labelled { annotation } => {
                    report.selected += 1;
                    report.boxes += 1;
                    used.insert(annotation.category_id as u32);
                    out.annotations.push(*annotation);
                }
                ObjectOutcome::Unlabelled {
                    stage,
                    code,
                    detail,
                } => {
                    report.selected += usize::from(stage != "selection");
                    record(a, &stage, &code, detail);
                }
            }
        }
        out.images.push(c3_image);
    }
    out.categories = used_categories(&used);
    crate::dataset_score::rescore(&mut out.annotations, config);
    (out, report)
}
