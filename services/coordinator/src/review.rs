//! The review: people refining a dataset's pseudo labels into a benchmark, in the same
//! store as the labelling. An admin opens a dataset for review; annotators claim images
//! (leased like jobs, renewed while the page is open), change their boxes under the image's
//! version, undo and redo, and submit; the refined export and the report read the result.

use axum::extract::State;
use axum::http::StatusCode;
use axum::Json;
use la3d_api::{
    BoxStatus, CameraBox, CategoryCounts, DiscardReason, ImageReview, ReviewChange,
    ReviewChangeBody, ReviewClaimBody, ReviewClaimed, ReviewImageState, ReviewLeaseBody,
    ReviewOrder, ReviewReport, ReviewSubmitBody, ReviewedBox,
};
use la3d_geometry::Box3D;
use la3d_pipeline::jobs::ObjectOutcome;
use la3d_store::review::{
    BoxState, ChangeRefused, ClaimOrder, NewReviewBox, NewReviewImage, ReviewBoxRow, ReviewImage,
    ReviewTarget, ReviewWrite,
};
use la3d_store::JobKind;

use crate::api::{ApiJson, ApiPath};
use crate::{now_ms, ApiError, SharedState};

/// How long a claimed image stays with its annotator without a renewal.
pub const REVIEW_LEASE_MS: i64 = 120_000;

/// The box of a labelled annotation, as the review keeps it.
fn camera_box(a: &la3d_formats::coco3d::Annotation) -> Option<CameraBox> {
    Some(CameraBox {
        center_cam: a.center_cam?,
        dimensions: a.dimensions?,
        r_cam: a.R_cam?,
    })
}

/// A camera box as a valid box: finite, positive dimensions, `R_cam` a rotation.
pub fn checked_box(b: &CameraBox) -> Result<Box3D, ApiError> {
    b.within_limits()
        .map_err(|e| ApiError::bad_request(e.to_string()))?;
    Box3D::from_omni3d(b.center_cam, b.dimensions, b.r_cam, 1e-6)
        .map_err(|e| ApiError::bad_request(format!("field `box`: {e}")))
}

fn status_name(s: BoxStatus) -> &'static str {
    match s {
        BoxStatus::Pseudo => "pseudo",
        BoxStatus::Accepted => "accepted",
        BoxStatus::Refined => "refined",
        BoxStatus::Rejected => "rejected",
        BoxStatus::Added => "added",
    }
}

fn status_of(text: &str) -> Result<BoxStatus, ApiError> {
    serde_json::from_value(serde_json::Value::String(text.into()))
        .map_err(|_| ApiError::internal(format!("stored box status {text:?} is not one")))
}

fn decode<T: serde::de::DeserializeOwned>(
    what: &str,
    v: &Option<serde_json::Value>,
) -> Result<Option<T>, ApiError> {
    v.clone()
        .map(serde_json::from_value)
        .transpose()
        .map_err(|e| ApiError::internal(format!("stored {what}: {e}")))
}

/// The page's view of an image's review.
fn view(dataset: i64, r: &ReviewImage, token: Option<String>) -> Result<ImageReview, ApiError> {
    let state = match r.image.state.as_str() {
        "open" => ReviewImageState::Open,
        "held" => ReviewImageState::Held,
        _ => ReviewImageState::Done,
    };
    let discarded = r
        .image
        .discarded
        .as_deref()
        .map(|d| {
            serde_json::from_value::<DiscardReason>(serde_json::Value::String(d.into()))
                .map_err(|_| ApiError::internal(format!("stored discard reason {d:?}")))
        })
        .transpose()?;
    let boxes = r
        .boxes
        .iter()
        .map(|b| {
            Ok(ReviewedBox {
                annotation_id: b.annotation_id,
                status: status_of(&b.state.status)?,
                current: decode("box", &b.state.current)?,
                pseudo: decode("pseudo box", &b.pseudo)?,
                score: b.score,
                category_name: b.category_name.clone(),
                reason: b.state.reason.clone(),
                annotator: b.state.annotator.clone(),
                edits: b.state.edits,
                unsure: b.state.unsure,
            })
        })
        .collect::<Result<Vec<_>, ApiError>>()?;
    Ok(ImageReview {
        dataset,
        image_id: r.image.image_id,
        state,
        version: r.image.version,
        holder: r.image.holder.clone(),
        lease_token: token,
        lease_expires_ms: r.image.lease_expires_ms,
        discarded,
        boxes,
        can_undo: r.can_undo,
        can_redo: r.can_redo,
    })
}

/// Opens the dataset for review: every image with a finished scene enters it with its
/// boxes and its boxless annotations (for boxes a person adds). Opening again adds what
/// finished since and changes nothing reviewed.
#[utoipa::path(post, path = "/v1/datasets/{id}/review", params(("id" = i64, Path)), responses(
    (status = 200, body = la3d_api::Changed), (status = 404, body = la3d_api::ErrorBody)))]
pub async fn open(
    State(state): State<SharedState>,
    ApiPath(id): ApiPath<i64>,
) -> Result<Json<la3d_api::Changed>, ApiError> {
    let row = state.store.dataset(id).await?;
    let spec: la3d_pipeline::jobs::DatasetSpec = serde_json::from_value(row.spec)
        .map_err(|e| ApiError::internal(format!("dataset {id}: spec: {e}")))?;
    let pipeline = spec.pipeline;
    // Every annotation of the COCO file, so that a person can add the box the pipeline
    // did not make (skipped by the rules or without one).
    let roots = state.config.data_roots.clone();
    let coco = tokio::task::spawn_blocking(move || {
        let bytes = crate::submit::read_under_roots("coco", &spec.coco, &roots)?;
        la3d_formats::coco::parse_instances(&spec.coco, &bytes)
            .map_err(|e| ApiError::new(StatusCode::CONFLICT, "bad_dataset", e.to_string()))
    })
    .await
    .map_err(|e| ApiError::internal(format!("reading the COCO file: {e}")))??;
    let names: std::collections::BTreeMap<u64, &str> = coco
        .categories
        .iter()
        .map(|c| (c.id, c.name.as_str()))
        .collect();
    let mut pseudo: std::collections::BTreeMap<i64, la3d_formats::coco3d::Annotation> =
        Default::default();
    crate::each_result(state.store.as_ref(), id, JobKind::Object, |row| {
        if let (Some(annotation_id), Ok(ObjectOutcome::Labelled { annotation })) =
            (row.annotation_id, serde_json::from_value(row.result))
        {
            pseudo.insert(annotation_id, *annotation);
        }
    })
    .await?;
    // The order people see: the dataset score, which reads each image's scale from all
    // the dataset's boxes (the box's own score where there is none).
    la3d_pipeline::dataset_score::rescore(pseudo.values_mut(), &pipeline);
    for a in pseudo.values_mut() {
        a.score = la3d_pipeline::dataset_score::of(a).or(a.score);
    }
    let mut images: std::collections::BTreeMap<i64, NewReviewImage> = Default::default();
    crate::each_result(state.store.as_ref(), id, JobKind::Scene, |row| {
        images.insert(
            row.image_id,
            NewReviewImage {
                image_id: row.image_id,
                min_score: None,
                category: None,
                boxes: Vec::new(),
            },
        );
    })
    .await?;
    for a in &coco.annotations {
        let (Ok(image_id), Ok(annotation_id)) = (i64::try_from(a.image_id), i64::try_from(a.id))
        else {
            continue;
        };
        let Some(image) = images.get_mut(&image_id) else {
            continue;
        };
        let box_of = pseudo.get(&annotation_id);
        if let Some(s) = box_of.and_then(|b| b.score) {
            image.min_score = Some(image.min_score.map_or(s, |m: f64| m.min(s)));
        }
        let category_name = names.get(&a.category_id).copied().unwrap_or("").to_string();
        if box_of.is_some() {
            image.category.get_or_insert_with(|| category_name.clone());
        }
        image.boxes.push(NewReviewBox {
            annotation_id,
            pseudo: box_of
                .and_then(camera_box)
                .and_then(|b| serde_json::to_value(b).ok()),
            score: box_of.and_then(|b| b.score),
            category_name,
        });
    }
    let images: Vec<NewReviewImage> = images.into_values().collect();
    let jobs = state.store.open_review(id, &images).await?;
    Ok(Json(la3d_api::Changed { jobs }))
}

/// Leases the next image to review to the annotator, in the order asked for.
#[utoipa::path(post, path = "/v1/datasets/{id}/review/claim", params(("id" = i64, Path)),
    request_body = ReviewClaimBody, responses(
    (status = 200, body = ReviewClaimed), (status = 404, body = la3d_api::ErrorBody)))]
pub async fn claim(
    State(state): State<SharedState>,
    ApiPath(id): ApiPath<i64>,
    ApiJson(body): ApiJson<ReviewClaimBody>,
) -> Result<Json<ReviewClaimed>, ApiError> {
    crate::check_text("annotator", &body.annotator, la3d_api::MAX_NAME_CHARS, true)?;
    let order = match (body.image, body.order) {
        (Some(image), _) if body.reopen => ClaimOrder::Reopen(image),
        (None, _) if body.reopen => {
            return Err(ApiError::new(
                StatusCode::BAD_REQUEST,
                "bad_request",
                "reopen: name the image to reopen (image)".into(),
            ))
        }
        (Some(image), _) => ClaimOrder::Only(image),
        (None, ReviewOrder::Score) => ClaimOrder::Score,
        (None, ReviewOrder::Category) => ClaimOrder::Category,
        (None, ReviewOrder::Image) => ClaimOrder::Image,
    };
    let claimed = state
        .store
        .claim_review(id, &body.annotator, order, REVIEW_LEASE_MS, now_ms())
        .await?;
    let Some(row) = claimed else {
        return Ok(Json(ReviewClaimed { image: None }));
    };
    let r = state.store.review_image(id, row.image_id).await?;
    Ok(Json(ReviewClaimed {
        image: Some(view(id, &r, row.lease_token)?),
    }))
}

/// One image's review as it stands.
#[utoipa::path(get, path = "/v1/datasets/{id}/review/images/{image}",
    params(("id" = i64, Path), ("image" = i64, Path)), responses(
    (status = 200, body = ImageReview), (status = 404, body = la3d_api::ErrorBody)))]
pub async fn image(
    State(state): State<SharedState>,
    ApiPath((id, image)): ApiPath<(i64, i64)>,
) -> Result<Json<ImageReview>, ApiError> {
    let r = state.store.review_image(id, image).await?;
    Ok(Json(view(id, &r, None)?))
}

/// Keeps the image's lease while the page is open.
#[utoipa::path(post, path = "/v1/datasets/{id}/review/images/{image}/renew",
    params(("id" = i64, Path), ("image" = i64, Path)), request_body = ReviewLeaseBody, responses(
    (status = 200, body = la3d_api::HeartbeatAnswer),
    (status = 409, description = "the lease was lost", body = la3d_api::ErrorBody)))]
pub async fn renew(
    State(state): State<SharedState>,
    ApiPath((id, image)): ApiPath<(i64, i64)>,
    ApiJson(body): ApiJson<ReviewLeaseBody>,
) -> Result<Json<la3d_api::HeartbeatAnswer>, ApiError> {
    let until = state
        .store
        .renew_review(id, image, &body.token, REVIEW_LEASE_MS, now_ms())
        .await?;
    Ok(Json(la3d_api::HeartbeatAnswer {
        cancel: false,
        lease_expires_ms: Some(until),
    }))
}

/// The box state a change leads to, from the box's state before it.
/// What `change` makes of a box: run by the store on the box as the changing transaction
/// reads it. `new_box` is the change's box, checked already.
fn box_after(
    before: &BoxState,
    pseudo: Option<&serde_json::Value>,
    change: &ReviewChange,
    new_box: Option<&serde_json::Value>,
    annotator: &str,
) -> Result<BoxState, ChangeRefused> {
    let refuse = |code: &'static str, message: &str| ChangeRefused {
        code,
        message: message.to_string(),
    };
    let mut after = before.clone();
    after.annotator = Some(annotator.to_string());
    match change {
        ReviewChange::Flag { unsure, .. } => {
            after.unsure = *unsure;
        }
        ReviewChange::Accept { .. } => {
            if before.current.is_none() {
                return Err(refuse(
                    "no_box",
                    "this annotation has no box to accept: add one",
                ));
            }
            after.reason = None;
            // Kept as the pipeline made it, or as a person last changed it.
            after.status = match before.status.as_str() {
                "refined" | "added" => before.status.clone(),
                _ => "accepted".into(),
            };
        }
        ReviewChange::Edit { .. } | ReviewChange::Add { .. } => {
            let adding = matches!(change, ReviewChange::Add { .. });
            if adding && pseudo.is_some() {
                return Err(refuse(
                    "has_box",
                    "this annotation has the pipeline's box: edit it instead",
                ));
            }
            if !adding && before.current.is_none() {
                return Err(refuse(
                    "no_box",
                    "this annotation has no box to edit: add one",
                ));
            }
            after.current = new_box.cloned();
            after.reason = None;
            after.edits = before.edits.saturating_add(1);
            after.status = if adding || before.status == "added" {
                "added".into()
            } else {
                "refined".into()
            };
        }
        ReviewChange::Reject { reason, text, .. } => {
            let tag = serde_json::to_value(reason)
                .ok()
                .and_then(|v| v.as_str().map(str::to_string))
                .unwrap_or_default();
            after.status = status_name(BoxStatus::Rejected).into();
            after.reason = Some(match text.as_deref().map(str::trim) {
                Some(t) if !t.is_empty() => format!("{tag}: {t}"),
                _ => tag,
            });
        }
        _ => {}
    }
    Ok(after)
}

/// The box shrunk to the scene's points inside it (every pixel's point, not the page's
/// downsampled ones).
async fn fitted(
    state: &SharedState,
    id: i64,
    image: i64,
    annotation_id: i64,
    before: &BoxState,
) -> Result<CameraBox, ApiError> {
    let current: CameraBox = decode("box", &before.current)?.ok_or_else(|| {
        ApiError::new(
            StatusCode::CONFLICT,
            "no_box",
            "this annotation has no box to fit: add one".into(),
        )
    })?;
    let b = checked_box(&current)?;
    let shown = crate::pictures::finished_scene(state, id, image).await?;
    // What the scene stage found besides the points: the ground, the camera, and the
    // object's mask box from its pseudo label (a box added by hand has none).
    let summary = &shown.scene.summary;
    let camera =
        la3d_geometry::PinholeCamera::from_k(summary.k, summary.width, summary.height).ok();
    let ground = summary.ground.and_then(|[a, b_, c, d]| {
        let normal = la3d_geometry::Vector3::new(a, b_, c);
        let norm = normal.norm();
        (norm.is_finite() && norm > 1e-9 && d.is_finite()).then(|| la3d_geometry::plane::Plane {
            normal: normal / norm,
            offset_m: d / norm,
        })
    });
    let mask_box = shown
        .rows
        .iter()
        .filter(|r| r.kind == JobKind::Object && r.annotation_id == Some(annotation_id))
        .find_map(|r| match serde_json::from_value(r.result.clone()) {
            Ok(ObjectOutcome::Labelled { annotation }) => Some(annotation.bbox2D_tight),
            _ => None,
        })
        .filter(|m| m[0] >= 0.0 && m.iter().all(|v| v.is_finite()));
    let cloud = crate::pictures::scene_cloud(&shown, image, usize::MAX, false).await?;
    let points: Vec<la3d_geometry::Point3<f64>> = cloud
        .positions
        .iter()
        .map(|p| la3d_geometry::Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2])))
        .collect();
    let context = la3d_geometry::box_edit::FitContext {
        ground,
        camera: camera.as_ref(),
        mask_box_xyxy: mask_box,
    };
    let fit = la3d_geometry::box_edit::fit_to_points(&b, &points, &context).map_err(|e| {
        ApiError::new(
            StatusCode::CONFLICT,
            "cannot_fit",
            format!("fit to points: {e}"),
        )
    })?;
    Ok(omni3d_box(&fit))
}

/// A box to start from for an annotation that has none (the page's "add box"): its COCO
/// box at the median depth of the scene's points inside its mask, as deep as it is wide,
/// axes along the camera's (la3d-geometry's `start_box`). Reads the COCO file, as opening
/// the review does.
#[utoipa::path(get, path = "/v1/datasets/{id}/review/images/{image}/boxes/{annotation}/start",
    params(("id" = i64, Path), ("image" = i64, Path), ("annotation" = i64, Path)), responses(
    (status = 200, body = CameraBox), (status = 404, body = la3d_api::ErrorBody),
    (status = 409, description = "no scene points inside the annotation's mask", body = la3d_api::ErrorBody)))]
pub async fn start_box(
    State(state): State<SharedState>,
    ApiPath((id, image, annotation)): ApiPath<(i64, i64, i64)>,
) -> Result<Json<CameraBox>, ApiError> {
    let shown = crate::pictures::finished_scene(&state, id, image).await?;
    let spec = shown.spec.clone();
    let roots = state.config.data_roots.clone();
    let (height, width) = (shown.scene.summary.height, shown.scene.summary.width);
    let found = tokio::task::spawn_blocking(move || {
        let bytes = crate::submit::read_under_roots("coco", &spec.coco, &roots)?;
        let coco = la3d_formats::coco::parse_instances(&spec.coco, &bytes)
            .map_err(|e| ApiError::new(StatusCode::CONFLICT, "bad_dataset", e.to_string()))?;
        Ok::<_, ApiError>(coco.annotations.into_iter().find(|a| {
            i64::try_from(a.id).ok() == Some(annotation)
                && i64::try_from(a.image_id).ok() == Some(image)
        }))
    })
    .await
    .map_err(|e| ApiError::internal(format!("reading the COCO file: {e}")))??;
    let not_found = || {
        ApiError::new(
            StatusCode::NOT_FOUND,
            "not_found",
            format!("annotation {annotation} is not in image {image}"),
        )
    };
    let a = found.ok_or_else(not_found)?;
    let bbox: [f64; 4] = a.bbox.as_slice().try_into().map_err(|_| not_found())?;
    let mask = match &a.segmentation {
        Some(seg) => Some(
            la3d_formats::mask::decode_segmentation(seg, height, width)
                .map_err(|e| {
                    ApiError::new(
                        StatusCode::CONFLICT,
                        "bad_dataset",
                        format!("annotation {annotation}: segmentation: {e}"),
                    )
                })?
                .to_mask(),
        ),
        None => None,
    };
    let camera = la3d_geometry::PinholeCamera::from_k(shown.scene.summary.k, width, height)
        .map_err(|e| ApiError::internal(format!("image {image}'s camera: {e}")))?;
    let cloud = crate::pictures::scene_cloud(&shown, image, usize::MAX, false).await?;
    // Each point back to its pixel; without a mask, the 2D box is the mask.
    let inside = |col: f64, row: f64| match &mask {
        Some(m) => col >= 0.0 && row >= 0.0 && m.get(row as u32, col as u32),
        None => {
            col >= bbox[0] && row >= bbox[1] && col < bbox[0] + bbox[2] && row < bbox[1] + bbox[3]
        }
    };
    let mut depths: Vec<f64> = cloud
        .positions
        .iter()
        .filter_map(|p| {
            let q = la3d_geometry::Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
            let px = camera.project(&q)?;
            let (col, row) = (px.x.round(), px.y.round());
            (col < f64::from(width) && row < f64::from(height) && inside(col, row)).then_some(q.z)
        })
        .collect();
    let b = la3d_geometry::box_edit::start_box(&camera, bbox, &mut depths).map_err(|e| {
        ApiError::new(
            StatusCode::CONFLICT,
            "cannot_start",
            format!("a box for annotation {annotation}: {e} (no scene points inside its mask)"),
        )
    })?;
    Ok(Json(omni3d_box(&b)))
}

/// A box in Omni3D's fields.
pub fn omni3d_box(b: &Box3D) -> CameraBox {
    CameraBox {
        center_cam: [b.center_in_cam.x, b.center_in_cam.y, b.center_in_cam.z],
        dimensions: b.dimensions_whl_m,
        r_cam: b.r_cam_rows(),
    }
}

/// One change to the image: a box accepted, edited, rejected or added, the image discarded
/// or taken back, or the latest change undone or redone. Durable before the answer; on
/// another version than the image's, 409 and nothing changes.
#[utoipa::path(post, path = "/v1/datasets/{id}/review/images/{image}/changes",
    params(("id" = i64, Path), ("image" = i64, Path)), request_body = ReviewChangeBody, responses(
    (status = 200, body = ImageReview),
    (status = 409, description = "the lease was lost, the version is stale, or the change does not apply", body = la3d_api::ErrorBody)))]
pub async fn change(
    State(state): State<SharedState>,
    ApiPath((id, image)): ApiPath<(i64, i64)>,
    ApiJson(body): ApiJson<ReviewChangeBody>,
) -> Result<Json<ImageReview>, ApiError> {
    if let ReviewChange::Reject {
        text: Some(text), ..
    } = &body.change
    {
        crate::check_text("change.text", text, la3d_api::MAX_TEXT_CHARS, false)?;
    }
    let write = ReviewWrite {
        dataset: id,
        image,
        token: &body.token,
        version: body.version,
        now_ms: now_ms(),
    };
    match &body.change {
        ReviewChange::Undo => {
            state.store.undo_review(&write, false).await?;
        }
        ReviewChange::Redo => {
            state.store.undo_review(&write, true).await?;
        }
        ReviewChange::Discard { reason } => {
            let tag = serde_json::to_value(reason)
                .ok()
                .and_then(|v| v.as_str().map(str::to_string));
            state
                .store
                .change_review(&write, &ReviewTarget::Image { discarded: tag })
                .await?;
        }
        ReviewChange::Restore => {
            state
                .store
                .change_review(&write, &ReviewTarget::Image { discarded: None })
                .await?;
        }
        ReviewChange::Accept { annotation_id }
        | ReviewChange::Fit { annotation_id }
        | ReviewChange::Edit { annotation_id, .. }
        | ReviewChange::Reject { annotation_id, .. }
        | ReviewChange::Flag { annotation_id, .. }
        | ReviewChange::Add { annotation_id, .. } => {
            // A fit reads the scene's points, which no transaction should wait on: it is
            // made from the box as read here and applies only if the store still has that
            // box when the change is written.
            let (change, fitted_from) = match &body.change {
                ReviewChange::Fit { annotation_id } => {
                    let current = state.store.review_image(id, image).await?;
                    let b = current
                        .boxes
                        .iter()
                        .find(|b| b.annotation_id == *annotation_id)
                        .ok_or_else(|| {
                            ApiError::new(
                                StatusCode::NOT_FOUND,
                                "not_found",
                                format!(
                                    "annotation {annotation_id} is not in image {image}'s review"
                                ),
                            )
                        })?;
                    let change = ReviewChange::Edit {
                        annotation_id: *annotation_id,
                        new_box: fitted(&state, id, image, *annotation_id, &b.state).await?,
                    };
                    (change, Some(b.state.current.clone()))
                }
                other => (other.clone(), None),
            };
            let new_box = match &change {
                ReviewChange::Edit { new_box, .. } | ReviewChange::Add { new_box, .. } => {
                    checked_box(new_box)?;
                    Some(
                        serde_json::to_value(new_box)
                            .map_err(|e| ApiError::internal(e.to_string()))?,
                    )
                }
                _ => None,
            };
            let build = |row: &ReviewBoxRow, holder: &str| {
                if fitted_from
                    .as_ref()
                    .is_some_and(|f| *f != row.state.current)
                {
                    return Err(ChangeRefused {
                        code: "box_changed",
                        message: "the box changed while it was being fitted: fit it again".into(),
                    });
                }
                box_after(
                    &row.state,
                    row.pseudo.as_ref(),
                    &change,
                    new_box.as_ref(),
                    holder,
                )
            };
            state
                .store
                .change_box(&write, *annotation_id, &build)
                .await?;
        }
    }
    let r = state.store.review_image(id, image).await?;
    Ok(Json(view(id, &r, None)?))
}

/// Done with the image: its lease ends and its time is counted.
#[utoipa::path(post, path = "/v1/datasets/{id}/review/images/{image}/submit",
    params(("id" = i64, Path), ("image" = i64, Path)), request_body = ReviewSubmitBody, responses(
    (status = 204, description = "submitted"),
    (status = 409, description = "the lease was lost or the version is stale", body = la3d_api::ErrorBody)))]
pub async fn submit(
    State(state): State<SharedState>,
    ApiPath((id, image)): ApiPath<(i64, i64)>,
    ApiJson(body): ApiJson<ReviewSubmitBody>,
) -> Result<StatusCode, ApiError> {
    let write = ReviewWrite {
        dataset: id,
        image,
        token: &body.token,
        version: body.version,
        now_ms: now_ms(),
    };
    if !(0..=la3d_api::MAX_REVIEW_TIME_MS).contains(&body.time_ms) {
        return Err(ApiError::bad_request(format!(
            "field `time_ms`: {} is not a time from 0 to {} ms (a day)",
            body.time_ms,
            la3d_api::MAX_REVIEW_TIME_MS
        )));
    }
    state.store.submit_review(&write, body.time_ms).await?;
    Ok(StatusCode::NO_CONTENT)
}

/// What the review made of the pseudo labels: boxes by category and status, reasons, and
/// the time annotators spent.
#[utoipa::path(get, path = "/v1/datasets/{id}/review/report", params(("id" = i64, Path)),
    responses((status = 200, body = ReviewReport), (status = 404, body = la3d_api::ErrorBody)))]
pub async fn report(
    State(state): State<SharedState>,
    ApiPath(id): ApiPath<i64>,
) -> Result<Json<ReviewReport>, ApiError> {
    state.store.dataset(id).await?;
    let (images, boxes) = state.store.review_rows(id).await?;
    let mut by: std::collections::BTreeMap<String, CategoryCounts> = Default::default();
    let mut reject_reasons: std::collections::BTreeMap<String, i64> = Default::default();
    let mut total = CategoryCounts {
        category: "all".into(),
        ..CategoryCounts::default()
    };
    // A discarded image's boxes leave the export, so they leave the counts too (its
    // discard is counted with its reason below).
    let discarded: std::collections::BTreeSet<i64> = images
        .iter()
        .filter(|i| i.discarded.is_some())
        .map(|i| i.image_id)
        .collect();
    for b in boxes.iter().filter(|b| !discarded.contains(&b.image_id)) {
        let c = by
            .entry(b.category_name.clone())
            .or_insert_with(|| CategoryCounts {
                category: b.category_name.clone(),
                ..CategoryCounts::default()
            });
        for counts in [&mut *c, &mut total] {
            if b.state.unsure {
                counts.unsure += 1;
            }
            match b.state.status.as_str() {
                "accepted" => counts.accepted += 1,
                "refined" => counts.refined += 1,
                "rejected" => counts.rejected += 1,
                "added" => counts.added += 1,
                _ if b.state.current.is_none() => counts.without_box += 1,
                _ => counts.pseudo += 1,
            }
        }
        if b.state.status == "rejected" {
            let tag = b.state.reason.as_deref().unwrap_or("");
            let tag = tag.split(':').next().unwrap_or(tag).to_string();
            *reject_reasons.entry(tag).or_default() += 1;
        }
    }
    let mut discard_reasons: std::collections::BTreeMap<String, i64> = Default::default();
    for i in &images {
        if let Some(d) = &i.discarded {
            *discard_reasons.entry(d.clone()).or_default() += 1;
        }
    }
    let done: Vec<i64> = images
        .iter()
        .filter(|i| i.state == "done")
        .map(|i| i.image_id)
        .collect();
    let time_ms: i64 = images
        .iter()
        .filter(|i| i.state == "done")
        .fold(0i64, |sum, i| sum.saturating_add(i.time_ms.max(0)));
    let done_boxes = boxes
        .iter()
        .filter(|b| done.contains(&b.image_id) && b.state.current.is_some())
        .count();
    let mut categories: Vec<CategoryCounts> = by.into_values().collect();
    categories.push(total);
    let compared: std::collections::BTreeSet<i64> = images
        .iter()
        .filter(|i| i.state == "done" && i.discarded.is_none())
        .map(|i| i.image_id)
        .collect();
    let quality = if compared.is_empty() {
        None
    } else {
        let refined = crate::export::collect(&state, id, "refined").await?;
        let pseudo = crate::export::collect(&state, id, "pseudo").await?;
        Some(
            tokio::task::spawn_blocking(move || pseudo_quality(refined, pseudo, &compared))
                .await
                .map_err(|e| ApiError::internal(format!("scoring the pseudo labels: {e}")))?,
        )
    };
    Ok(Json(ReviewReport {
        dataset: id,
        images: images.len() as i64,
        images_done: done.len() as i64,
        images_held: images.iter().filter(|i| i.state == "held").count() as i64,
        images_discarded: images.iter().filter(|i| i.discarded.is_some()).count() as i64,
        boxes: categories,
        reject_reasons,
        discard_reasons,
        time_ms,
        ms_per_image: (!done.is_empty()).then(|| time_ms as f64 / done.len() as f64),
        ms_per_box: (done_boxes > 0).then(|| time_ms as f64 / done_boxes as f64),
        quality,
    }))
}

/// The export restricted to the `images` (COCO ids) and their boxes.
fn only_images(
    mut file: la3d_formats::coco3d::Coco3dFile,
    images: &std::collections::BTreeSet<i64>,
) -> la3d_formats::coco3d::Coco3dFile {
    file.images.retain(|i| {
        i.coco_image_id
            .and_then(|c| i64::try_from(c).ok())
            .is_some_and(|c| images.contains(&c))
    });
    let kept: std::collections::BTreeSet<u64> = file.images.iter().map(|i| i.id).collect();
    file.annotations.retain(|a| kept.contains(&a.image_id));
    file
}

fn corners_of(a: &la3d_formats::coco3d::Annotation) -> [la3d_geometry::Point3<f64>; 8] {
    a.bbox3D_cam
        .map(|[x, y, z]| la3d_geometry::Point3::new(x, y, z))
}

/// The pseudo labels scored against the review's outcome on `images`: Omni3D's AP3D and
/// AR3D (la3d-eval, as `la3d eval` runs it), and each kept box's IoU with the pipeline's
/// box of the same annotation.
pub fn pseudo_quality(
    refined: la3d_formats::coco3d::Coco3dFile,
    pseudo: la3d_formats::coco3d::Coco3dFile,
    images: &std::collections::BTreeSet<i64>,
) -> la3d_api::PseudoQuality {
    use la3d_eval::omni3d::{evaluate_3d, Options};
    let gt = only_images(refined, images);
    let pred = only_images(pseudo, images);
    let by_annotation: std::collections::BTreeMap<u64, &la3d_formats::coco3d::Annotation> = pred
        .annotations
        .iter()
        .filter_map(|a| Some((a.coco_annotation_id?, a)))
        .collect();
    let mut ious: std::collections::BTreeMap<String, Vec<f64>> = Default::default();
    for a in &gt.annotations {
        let iou = a
            .coco_annotation_id
            .and_then(|id| by_annotation.get(&id))
            .map_or(0.0, |p| {
                la3d_geometry::iou::iou_omni3d(&corners_of(p), &corners_of(a))
            });
        ious.entry(a.category_name.clone()).or_default().push(iou);
    }
    let mean = |v: &[f64]| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
    let all: Vec<f64> = ious.values().flatten().copied().collect();
    let predictions = pred.annotations.len() as i64;
    let (report, _) = evaluate_3d(
        &gt,
        &la3d_formats::coco3d::Predictions::Coco3d(pred),
        &Options::default(),
    );
    la3d_api::PseudoQuality {
        images: gt.images.len() as i64,
        ground_truth: gt.annotations.len() as i64,
        predictions,
        ap3d: report.summary.AP,
        ap3d_15: report.summary.AP15,
        ap3d_25: report.summary.AP25,
        ap3d_50: report.summary.AP50,
        ar3d: report.summary.AR3D,
        mean_iou: mean(&all),
        categories: report
            .categories
            .iter()
            // A category of the dataset with no box on the compared images says nothing.
            .filter(|c| c.ground_truth > 0 || c.predictions > 0)
            .map(|c| la3d_api::CategoryQuality {
                category: c.name.clone(),
                ground_truth: c.ground_truth as i64,
                predictions: c.predictions as i64,
                ap3d: c.ap3d,
                ar3d: c.ar3d,
                mean_iou: ious.get(&c.name).and_then(|v| mean(v)),
            })
            .collect(),
    }
}
