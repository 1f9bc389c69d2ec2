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
    let shown = finished_scene(&state, id, image_id).await?;
    let annotations: Vec<_> = shown
        .rows
        .iter()
        .filter(|r| r.kind == JobKind::Object && r.outcome == "box")
        .filter(|r| only.is_none() || r.annotation_id == only)
        .filter_map(|r| match serde_json::from_value(r.result.clone()) {
            Ok(ObjectOutcome::Labelled { annotation }) => Some(*annotation),
            _ => None,
        })
        .collect();
    png_of(shown, annotations).await
}

/// The source image alone, as PNG: the review page draws the boxes over it itself.
#[utoipa::path(get, path = "/v1/datasets/{id}/images/{image}/image.png",
    params(("id" = i64, Path), ("image" = i64, Path, description = "COCO image id")), responses(
    (status = 200, description = "PNG", content_type = "image/png"),
    (status = 404, body = la3d_api::ErrorBody)))]
pub async fn source_image(
    State(state): State<SharedState>,
    ApiPath((id, image_id)): ApiPath<(i64, i64)>,
) -> Result<Response, ApiError> {
    let shown = finished_scene(&state, id, image_id).await?;
    png_of(shown, Vec::new()).await
}

/// The largest point count [`points`] sends when not asked for fewer.
pub const DEFAULT_MAX_POINTS: i64 = 250_000;

/// The scene's coloured points, from the aligned depth the object jobs read and the
/// image's colours, downsampled to at most `max_points` (the binary layout of
/// [`la3d_api::points`]).
#[utoipa::path(get, path = "/v1/datasets/{id}/images/{image}/points",
    params(("id" = i64, Path), ("image" = i64, Path, description = "COCO image id"),
        ("max_points" = Option<i64>, Query, description = "at most this many points (default 250,000)")), responses(
    (status = 200, description = "the point cloud (LA3DPTS1)", content_type = "application/octet-stream"),
    (status = 404, body = la3d_api::ErrorBody)))]
pub async fn points(
    State(state): State<SharedState>,
    ApiPath((id, image_id)): ApiPath<(i64, i64)>,
    axum::extract::Query(query): axum::extract::Query<std::collections::BTreeMap<String, String>>,
) -> Result<Response, ApiError> {
    let max_points =
        crate::api::query_int(&query, "max_points", DEFAULT_MAX_POINTS, 4_000_000)? as usize;
    let shown = finished_scene(&state, id, image_id).await?;
    let bytes = scene_cloud(&shown, image_id, max_points, true)
        .await?
        .to_bytes()
        .map_err(|e| ApiError::internal(e.to_string()))?;
    Ok(([(header::CONTENT_TYPE, "application/octet-stream")], bytes).into_response())
}

/// The scene's points, at most `max_points` of them (coloured from the image when `colours`),
/// read on the blocking pool.
pub(crate) async fn scene_cloud(
    shown: &FinishedScene,
    image_id: i64,
    max_points: usize,
    colours: bool,
) -> Result<la3d_api::PointCloud, ApiError> {
    let sources = la3d_pipeline::jobs::Sources {
        artifacts: shown.spec.artifacts.as_ref().map(std::path::PathBuf::from),
        images: Some(std::path::PathBuf::from(&shown.spec.images)),
        scene_cache: shown
            .spec
            .scene_cache
            .as_ref()
            .map(std::path::PathBuf::from),
        ..Default::default()
    };
    let image = coco_image(&shown.scene.image, image_id);
    let summary = shown.scene.summary.clone();
    tokio::task::spawn_blocking(move || {
        la3d_pipeline::jobs::scene_points(&sources, &image, &summary, max_points, colours).map_err(
            |e| {
                ApiError::new(
                    StatusCode::UNPROCESSABLE_ENTITY,
                    "scene_unavailable",
                    format!("{}: {}", e.code, e.message),
                )
            },
        )
    })
    .await
    .map_err(|e| ApiError::internal(format!("point cloud task: {e}")))?
}

/// The COCO record the scene job read, as far as finding its files needs it.
fn coco_image(image: &la3d_formats::coco3d::Image, image_id: i64) -> la3d_formats::coco::Image {
    la3d_formats::coco::Image {
        id: image.coco_image_id.unwrap_or(image_id.unsigned_abs()),
        file_name: image.file_path.clone(),
        width: image.width,
        height: image.height,
        k: None,
    }
}

/// An image whose scene job finished, with its dataset's settings and every result row.
pub(crate) struct FinishedScene {
    pub(crate) spec: DatasetSpec,
    pub(crate) scene: SceneResult,
    pub(crate) rows: Vec<la3d_store::ResultRow>,
}

pub(crate) async fn finished_scene(
    state: &SharedState,
    id: i64,
    image_id: i64,
) -> Result<FinishedScene, ApiError> {
    let spec: DatasetSpec = serde_json::from_value(state.store.dataset(id).await?.spec)
        .map_err(|e| ApiError::internal(format!("dataset {id}: spec: {e}")))?;
    let rows = state.store.image_results(id, image_id).await?;
    let scene_row = rows
        .iter()
        .find(|r| r.kind == JobKind::Scene)
        .ok_or_else(|| {
            ApiError::new(
                StatusCode::NOT_FOUND,
                "not_found",
                format!("image {image_id} of dataset {id} has no finished scene job"),
            )
        })?;
    let scene: SceneResult = serde_json::from_value(scene_row.result.clone())
        .map_err(|e| ApiError::internal(format!("scene job {}: {e}", scene_row.job_id)))?;
    Ok(FinishedScene { spec, scene, rows })
}

/// The image with `annotations` drawn over it, as PNG.
async fn png_of(
    shown: FinishedScene,
    annotations: Vec<la3d_formats::coco3d::Annotation>,
) -> Result<Response, ApiError> {
    let images = std::path::PathBuf::from(&shown.spec.images);
    let path = images.join(&shown.scene.image.file_path);
    let k = shown.scene.image.k;
    let file_path = shown.scene.image.file_path.clone();
    let png = tokio::task::spawn_blocking(move || {
        if la3d_pipeline::artifacts::object_url(&images).is_some() {
            // In a bucket: the name's components are checked, then the object read.
            let bytes = la3d_pipeline::artifacts::file_under(&images, &file_path)
                .map_err(|e| {
                    ApiError::new(StatusCode::FORBIDDEN, "path_outside_roots", e.to_string())
                })
                .and_then(|url| {
                    la3d_pipeline::artifacts::read_file(&url).map_err(|e| {
                        ApiError::new(StatusCode::NOT_FOUND, "not_found", e.to_string())
                    })
                })?;
            return la3d_render::overlay::overlay_png(&bytes, k, &annotations).map_err(|e| {
                ApiError::new(
                    StatusCode::UNPROCESSABLE_ENTITY,
                    "bad_image",
                    format!("{}: {e}", path.display()),
                )
            });
        }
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
                // The path given, not where a link leads.
                format!("{} is outside the dataset's images folder", path.display()),
            ));
        }
        let bytes = std::fs::read(&resolved).map_err(|e| {
            ApiError::new(
                StatusCode::NOT_FOUND,
                "not_found",
                format!("{}: {e}", resolved.display()),
            )
        })?;
        la3d_render::overlay::overlay_png(&bytes, k, &annotations).map_err(|e| {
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
