//! A submission becomes a dataset: paths checked against the data roots, the COCO file
//! parsed, the selection rules applied, one scene job per image and one object job per
//! selected annotation, and every skipped object recorded with its reason.

use std::path::{Component, Path, PathBuf};

use la3d_formats::coco::{parse_instances, DatasetIndex};
use la3d_formats::selection::{select, Selection, SelectionRules};
use la3d_pipeline::jobs::{DatasetSpec, ObjectPayload, ScenePayload};
use la3d_pipeline::PipelineConfig;
use la3d_store::{JobKind, NewDataset, NewJob, Payload, SkippedObject};

use crate::{ApiError, Config};
use la3d_api::SubmitDataset;

/// Resolves a submitted path (or `file://` URI) and checks that it lies under one of the
/// roots. Other URI schemes are refused: the workers could not read them.
pub fn resolve_under_roots(
    field: &str,
    given: &str,
    roots: &[PathBuf],
) -> Result<PathBuf, ApiError> {
    if la3d_data::is_url(given) {
        return object_under_roots(field, given, roots);
    }
    let raw = given.strip_prefix("file://").unwrap_or(given);
    if raw.contains("://") {
        return Err(ApiError::bad_request(format!(
            "field `{field}`: {given:?}: only local paths and file:// URIs are supported"
        )));
    }
    let path = Path::new(raw);
    if path.components().any(|c| c == Component::ParentDir) {
        return Err(ApiError::new(
            axum::http::StatusCode::FORBIDDEN,
            "path_outside_roots",
            format!("field `{field}`: {given:?}: `..` is not allowed"),
        ));
    }
    // Outside the roots every answer is the same 403, whether the path exists or not and
    // wherever a link leads: the roots cannot be used to probe the machine. The message
    // names what was given, never what a link resolves to.
    let outside = || {
        ApiError::new(
            axum::http::StatusCode::FORBIDDEN,
            "path_outside_roots",
            format!("field `{field}`: {given:?} is not under a data root of this coordinator"),
        )
    };
    let resolved = match std::fs::canonicalize(path) {
        Ok(resolved) => resolved,
        Err(e) if would_be_under(path, roots) => {
            return Err(ApiError::new(
                axum::http::StatusCode::BAD_REQUEST,
                "bad_dataset",
                format!("field `{field}`: {given}: {e}"),
            ))
        }
        Err(_) => return Err(outside()),
    };
    if roots.iter().any(|r| resolved.starts_with(r)) {
        Ok(resolved)
    } else {
        Err(outside())
    }
}

/// Whether a path that does not resolve would lie under a root: its deepest folder that
/// exists, resolved, with the rest of the path after it.
fn would_be_under(path: &Path, roots: &[PathBuf]) -> bool {
    let Ok(mut existing) = std::path::absolute(path) else {
        return false;
    };
    let mut rest = Vec::new();
    loop {
        if let Ok(folder) = std::fs::canonicalize(&existing) {
            let full = rest.iter().rev().fold(folder, |p: PathBuf, s| p.join(s));
            return roots.iter().any(|r| full.starts_with(r));
        }
        match (existing.file_name(), existing.parent()) {
            (Some(name), Some(parent)) => {
                rest.push(name.to_owned());
                existing = parent.to_path_buf();
            }
            _ => return false,
        }
    }
}

/// Reads a dataset's file again after its submission (the review and the refined export
/// reread the COCO file), checking it against the roots once more: the file may have been
/// replaced by a link that leads out of them since.
pub fn read_under_roots(
    field: &str,
    location: &str,
    roots: &[PathBuf],
) -> Result<Vec<u8>, ApiError> {
    let resolved = resolve_under_roots(field, location, roots)?;
    la3d_pipeline::artifacts::read_file(&resolved).map_err(|e| {
        ApiError::new(
            axum::http::StatusCode::CONFLICT,
            "bad_dataset",
            e.to_string(),
        )
    })
}

/// An object-store URL under one of the roots that are URLs (a prefix on a `/` boundary),
/// in its normal form. Nothing is fetched: a bucket has no folders to check.
fn object_under_roots(field: &str, given: &str, roots: &[PathBuf]) -> Result<PathBuf, ApiError> {
    let url = la3d_data::ObjectUrl::parse(given).map_err(|e| {
        ApiError::new(
            axum::http::StatusCode::FORBIDDEN,
            "path_outside_roots",
            format!("field `{field}`: {e}"),
        )
    })?;
    let under = roots.iter().any(|r| {
        r.to_str()
            .and_then(|r| la3d_data::ObjectUrl::parse(r).ok())
            .is_some_and(|root| url.is_under(&root))
    });
    if !under {
        return Err(ApiError::new(
            axum::http::StatusCode::FORBIDDEN,
            "path_outside_roots",
            format!(
                "field `{field}`: {} is not under a data root of this coordinator",
                url.normal()
            ),
        ));
    }
    Ok(PathBuf::from(url.normal()))
}

fn overrides<T: serde::de::DeserializeOwned>(
    field: &str,
    value: &Option<serde_json::Value>,
) -> Result<T, ApiError> {
    serde_json::from_value(value.clone().unwrap_or_else(|| serde_json::json!({})))
        .map_err(|e| ApiError::bad_request(format!("field `{field}`: {e}")))
}

/// Builds the dataset (CPU and file work: run it off the async threads).
pub fn build_dataset(body: &SubmitDataset, config: &Config) -> Result<NewDataset, ApiError> {
    let roots = &config.data_roots[..];
    let max_attempts = config.max_attempts;
    if body.name.trim().is_empty() {
        return Err(ApiError::bad_request(
            "field `name`: must not be empty".into(),
        ));
    }
    let coco_path = resolve_under_roots("coco", &body.coco, roots)?;
    let images = resolve_under_roots("images", &body.images, roots)?;
    let artifacts = body
        .artifacts
        .as_deref()
        .map(|a| resolve_under_roots("artifacts", a, roots))
        .transpose()?;
    let scene_cache = body
        .scene_cache
        .as_deref()
        // It must exist already: only an existing folder can be checked against the roots.
        .map(|c| resolve_under_roots("scene_cache", c, roots))
        .transpose()?;
    // Only a name: what it loads, links and calls is the deployment's configuration.
    let models = config.models.resolve(body.models.as_deref()).map_err(|e| {
        ApiError::new(
            axum::http::StatusCode::BAD_REQUEST,
            "unknown_models",
            format!("field `models`: {e}"),
        )
    })?;
    if !models.scene_from_artifacts() && scene_cache.is_none() && artifacts.is_none() {
        return Err(ApiError::bad_request(format!(
            "field `scene_cache`: models configuration {:?} computes depth, which the object \
             jobs read back from a scene cache (or the artifacts folder): give one",
            body.models.as_deref().unwrap_or_default()
        )));
    }
    let pipeline: PipelineConfig = overrides("pipeline", &body.pipeline)?;
    let selection: SelectionRules = overrides("selection", &body.selection)?;
    selection
        .check()
        .map_err(|e| ApiError::bad_request(format!("field `selection`: {e}")))?;
    // Only a regular file: reading a FIFO would hang the request until a writer came.
    let bytes = la3d_pipeline::artifacts::read_file(&coco_path).map_err(|e| {
        ApiError::new(
            axum::http::StatusCode::BAD_REQUEST,
            "bad_dataset",
            e.to_string(),
        )
    })?;
    let name = coco_path.display().to_string();
    let coco = parse_instances(&name, &bytes).map_err(|e| {
        ApiError::new(
            axum::http::StatusCode::BAD_REQUEST,
            "bad_dataset",
            e.to_string(),
        )
    })?;
    // The parsed file is all that is needed from here on (the text of COCO train is 443 MB).
    drop(bytes);
    if coco.annotations.is_empty() {
        return Err(ApiError::new(
            axum::http::StatusCode::BAD_REQUEST,
            "bad_dataset",
            format!("{name}: field `annotations`: missing or empty, so there is nothing to label"),
        ));
    }
    let spec = DatasetSpec {
        coco: name,
        images: images.display().to_string(),
        artifacts: artifacts.map(|a| a.display().to_string()),
        scene_cache: scene_cache.map(|c| c.display().to_string()),
        models: body.models.clone(),
        pipeline,
        selection,
    };
    let categories: std::collections::HashMap<u64, &str> = coco
        .categories
        .iter()
        .map(|c| (c.id, c.name.as_str()))
        .collect();
    let index = DatasetIndex::new(&coco);
    let mut jobs = Vec::with_capacity(coco.images.len() + coco.annotations.len());
    let mut skipped = Vec::new();
    for (position, image) in coco.images.iter().enumerate() {
        let key = position as i64;
        jobs.push(NewJob {
            kind: JobKind::Scene,
            image_key: key,
            image_id: image.id as i64,
            annotation_id: None,
            payload: Payload::of(&ScenePayload {
                position,
                image: image.clone(),
            })
            .map_err(|e| ApiError::internal(e.to_string()))?,
        });
        let anns: Vec<&la3d_formats::coco::Annotation> = index
            .annotations_by_image
            .get(&image.id)
            .into_iter()
            .flatten()
            .map(|&i| &coco.annotations[i])
            .collect();
        // The ensemble's visibility estimate decodes every mask of the image at full size,
        // here in the coordinator: bounded, so one huge image cannot take its memory.
        let mask_bytes = u64::from(image.width)
            .saturating_mul(u64::from(image.height))
            .saturating_mul(anns.len() as u64);
        if spec.pipeline.method == la3d_pipeline::Method::Ensemble
            && mask_bytes > ENSEMBLE_MASK_BUDGET_BYTES
        {
            return Err(ApiError::new(
                axum::http::StatusCode::BAD_REQUEST,
                "bad_dataset",
                format!(
                    "{}: image {}: the ensemble's visibility estimate needs its {} masks at \
                     {}x{} ({mask_bytes} bytes), more than the {ENSEMBLE_MASK_BUDGET_BYTES} a \
                     submission may decode; label it with --method labelany3d or baseline",
                    spec.coco,
                    image.id,
                    anns.len(),
                    image.width,
                    image.height
                ),
            ));
        }
        let visibility = la3d_pipeline::jobs::visibility_estimates(image, &anns, &spec.pipeline);
        for (a, v) in anns.into_iter().zip(visibility) {
            match select(a, image, &selection) {
                Selection::Selected { .. } => jobs.push(NewJob {
                    kind: JobKind::Object,
                    image_key: key,
                    image_id: image.id as i64,
                    annotation_id: Some(a.id as i64),
                    payload: Payload::of(&ObjectPayload {
                        position,
                        image: image.clone(),
                        annotation: a.clone(),
                        category_name: categories
                            .get(&a.category_id)
                            .copied()
                            .unwrap_or("")
                            .to_string(),
                        visibility: v,
                    })
                    .map_err(|e| ApiError::internal(e.to_string()))?,
                }),
                Selection::Skipped(reason) => skipped.push(SkippedObject {
                    image_id: image.id as i64,
                    annotation_id: a.id as i64,
                    code: reason.code().to_string(),
                    detail: serde_json::to_value(&reason).unwrap_or_default(),
                }),
            }
        }
    }
    Ok(NewDataset {
        name: body.name.clone(),
        spec: serde_json::to_value(&spec).map_err(|e| ApiError::internal(e.to_string()))?,
        images_total: coco.images.len() as i64,
        objects_total: coco.annotations.len() as i64,
        jobs,
        skipped,
        max_attempts,
    })
}

/// The most mask bytes the ensemble's visibility estimate may decode for one image at
/// submission (1 GiB: 3,000 masks of a 640 x 480 image, 40 of a 24-megapixel one).
pub const ENSEMBLE_MASK_BUDGET_BYTES: u64 = 1 << 30;
