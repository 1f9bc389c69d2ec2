//! `GET /v1/datasets/{id}/images/{image}/overlay.png`: an image with its boxes drawn, for
//! the dashboard's gallery and for anyone checking a box by eye.

use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use la3d_pipeline::jobs::{DatasetSpec, ObjectOutcome, SceneResult};
use la3d_store::JobKind;

use crate::api::ApiPath;
use crate::{ApiError, SharedState};

/// The image with its boxes drawn over it (PNG): all of them, or with `annotation` only
/// that one (a COCO annotation id).
#[utoipa::path(get, path = "/v1/datasets/{id}/images/{image}/overlay.png",
    params(("id" = i64, Path), ("image" = i64, Path, description = "COCO image id"),
        ("annotation" = Option<i64>, Query, description = "draw only this annotation's box")), responses(
    (status = 200, description = "PNG", content_type = "image/png"),
    (status = 404, body = la3d_api::ErrorBody)))]
pub async fn overlay(
    State(state): State<SharedState>,
    ApiPath((id, image_id)): ApiPath<(i64, i64)>,
    axum::extract::Query(query): axum::extract::Query<std::collections::BTreeMap<String, String>>,
) -> Result<Response, ApiError> {
    let parse = |what: &str, t: &str| {
        t.parse::<i64>()
            .map_err(|_| ApiError::bad_request(format!("{what} id {t:?} is not an integer")))
    };
    let only = query
        .get("annotation")
        .map(|a| parse("annotation", a))
        .transpose()?;
    let spec: DatasetSpec = serde_json::from_value(state.store.dataset(id).await?.spec)
        .map_err(|e| ApiError::internal(format!("dataset {id}: spec: {e}")))?;
    let rows = state.store.image_results(id, image_id).await?;
    let not_found = || {
        ApiError::new(
            StatusCode::NOT_FOUND,
            "not_found",
            format!("image {image_id} of dataset {id} has no finished scene job"),
        )
    };
    let scene_row = rows
        .iter()
        .find(|r| r.kind == JobKind::Scene)
        .ok_or_else(not_found)?;
    let scene: SceneResult = serde_json::from_value(scene_row.result.clone())
        .map_err(|e| ApiError::internal(format!("scene job {}: {e}", scene_row.job_id)))?;
    let annotations: Vec<_> = rows
        .iter()
        .filter(|r| r.kind == JobKind::Object && r.outcome == "box")
        .filter(|r| only.is_none() || r.annotation_id == only)
        .filter_map(|r| match serde_json::from_value(r.result.clone()) {
            Ok(ObjectOutcome::Labelled { annotation }) => Some(*annotation),
            _ => None,
        })
        .collect();
    let images = std::path::PathBuf::from(&spec.images);
    let path = images.join(&scene.image.file_path);
    let png = tokio::task::spawn_blocking(move || {
        // The file name comes from the COCO file: it must not lead out of the images folder.
        let resolved = std::fs::canonicalize(&path).map_err(|e| {
            ApiError::new(
                StatusCode::NOT_FOUND,
                "not_found",
                format!("{}: {e}", path.display()),
            )
        })?;
        if !resolved.starts_with(&images) {
            return Err(ApiError::new(
                StatusCode::FORBIDDEN,
                "path_outside_roots",
                format!(
                    "{} is outside the dataset's images folder",
                    resolved.display()
                ),
            ));
        }
        let bytes = std::fs::read(&resolved).map_err(|e| {
            ApiError::new(
                StatusCode::NOT_FOUND,
                "not_found",
                format!("{}: {e}", resolved.display()),
            )
        })?;
        la3d_render::overlay::overlay_png(&bytes, scene.image.k, &annotations).map_err(|e| {
            ApiError::new(
                StatusCode::UNPROCESSABLE_ENTITY,
                "bad_image",
                format!("{}: {e}", resolved.display()),
            )
        })
    })
    .await
    .map_err(|e| ApiError::internal(format!("overlay task: {e}")))??;
    Ok(([(header::CONTENT_TYPE, "image/png")], png).into_response())
}
