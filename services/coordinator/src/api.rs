//! Routes and handlers. Each handler turns a request into store calls and answers JSON;
//! every error leaves as an [`ApiError`] with a stable code.

use std::collections::BTreeMap;

use axum::extract::rejection::{JsonRejection, PathRejection};
use axum::extract::{FromRequest, FromRequestParts, Path, Request, State};
use axum::http::request::Parts;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use la3d_store::{ClaimRequest, FailOutcome, HeartbeatReply};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::{now_ms, ApiError, SharedState};
use la3d_api::*;

/// `Json<T>` whose rejections are [`ApiError`]s (JSON bodies with codes), not plain text.
pub struct ApiJson<T>(pub T);

impl<S, T> FromRequest<S> for ApiJson<T>
where
    Json<T>: FromRequest<S, Rejection = JsonRejection>,
    S: Send + Sync,
{
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        match Json::<T>::from_request(req, state).await {
            Ok(Json(v)) => Ok(ApiJson(v)),
            Err(rejection) => {
                // One status for every malformed body (axum says 422 for some), so
                // clients need one rule; only an oversized body differs.
                let (status, code) = if rejection.status() == StatusCode::PAYLOAD_TOO_LARGE {
                    (StatusCode::PAYLOAD_TOO_LARGE, "payload_too_large")
                } else {
                    (StatusCode::BAD_REQUEST, "bad_request")
                };
                Err(ApiError::new(status, code, rejection.body_text()))
            }
        }
    }
}

/// `Path<T>` whose rejections are [`ApiError`]s naming the segment (`/v1/datasets/abc`:
/// 400, not axum's plain text): the one way a handler reads its path.
pub struct ApiPath<T>(pub T);

impl<S, T> FromRequestParts<S> for ApiPath<T>
where
    Path<T>: FromRequestParts<S, Rejection = PathRejection>,
    S: Send + Sync,
{
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, Self::Rejection> {
        match Path::<T>::from_request_parts(parts, state).await {
            Ok(Path(v)) => Ok(ApiPath(v)),
            Err(rejection) => Err(ApiError::bad_request(format!(
                "path {}: {}",
                parts.uri.path(),
                rejection.body_text()
            ))),
        }
    }
}

/// Who a group of routes serves; each group carries its own authentication
/// ([`crate::authorize`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Audience {
    /// Health, readiness and metrics: open, for probes and scrapers.
    Public,
    /// Admins and annotators: reading datasets, their progress, failures and labels.
    DatasetReads,
    /// Admins: submitting, retrying, cancelling, resuming, opening a review.
    DatasetWrites,
    /// Admins and annotators: the review's leases and changes.
    Review,
    /// Admins: the cluster's workers.
    Operations,
    /// Workers: claim, heartbeat, complete, fail.
    Jobs,
}

/// The probe listener's routes (`la3d serve --probe-listen`): health, readiness, metrics.
pub fn probe_router() -> axum::Router<SharedState> {
    axum::Router::new()
        .route("/healthz", axum::routing::get(healthz))
        .route("/readyz", axum::routing::get(readyz))
        .route("/metrics", axum::routing::get(crate::metrics::metrics))
}

/// Every documented route, by audience. The router and the OpenAPI document are both made
/// from this one list, so a route cannot be served undocumented or documented unserved.
pub fn groups() -> Vec<(Audience, OpenApiRouter<SharedState>)> {
    vec![
        (
            Audience::Public,
            OpenApiRouter::new()
                .routes(routes!(healthz))
                .routes(routes!(readyz))
                .routes(routes!(crate::metrics::metrics)),
        ),
        (
            Audience::DatasetReads,
            OpenApiRouter::new()
                .routes(routes!(list_datasets))
                .routes(routes!(dataset))
                .routes(routes!(failures))
                .routes(routes!(skipped))
                .routes(routes!(unlabelled))
                .routes(routes!(crate::export::export))
                .routes(routes!(throughput))
                .routes(routes!(worst))
                .routes(routes!(crate::pictures::overlay))
                .routes(routes!(crate::pictures::source_image))
                .routes(routes!(crate::pictures::points)),
        ),
        (
            Audience::DatasetWrites,
            OpenApiRouter::new()
                .routes(routes!(submit))
                .routes(routes!(retry_failed))
                .routes(routes!(cancel))
                .routes(routes!(resume))
                .routes(routes!(crate::review::open)),
        ),
        (
            Audience::Review,
            OpenApiRouter::new()
                .routes(routes!(crate::review::claim))
                .routes(routes!(crate::review::image))
                .routes(routes!(crate::review::renew))
                .routes(routes!(crate::review::change))
                .routes(routes!(crate::review::start_box))
                .routes(routes!(crate::review::submit))
                .routes(routes!(crate::review::report)),
        ),
        (
            Audience::Operations,
            OpenApiRouter::new().routes(routes!(workers)),
        ),
        (
            Audience::Jobs,
            OpenApiRouter::new()
                .routes(routes!(claim))
                .routes(routes!(heartbeat))
                .routes(routes!(complete))
                .routes(routes!(fail)),
        ),
    ]
}

/// The routes outside the API document: the document itself, the dashboard's page and the
/// review's page with its script and libraries.
pub const UNDOCUMENTED: [&str; 5] = [
    "/",
    "/v1/openapi.json",
    "/review",
    "/review/review.js",
    "/review/lib/{name}",
];

/// The application's routes, each group behind its audience's authentication.
pub fn router(state: &SharedState) -> Router<SharedState> {
    use axum::middleware::from_fn_with_state;
    let mut router = Router::new()
        .route(UNDOCUMENTED[0], get(dashboard))
        .route(UNDOCUMENTED[1], get(openapi_json))
        .route(UNDOCUMENTED[2], get(crate::review_page::page))
        .route(UNDOCUMENTED[3], get(crate::review_page::script))
        .route(UNDOCUMENTED[4], get(crate::review_page::library));
    for (audience, group) in groups() {
        let (routes, _) = group.split_for_parts();
        let routes = match audience {
            Audience::Public => routes,
            Audience::DatasetWrites | Audience::Operations => {
                routes.route_layer(from_fn_with_state(state.clone(), crate::admins_only))
            }
            Audience::DatasetReads | Audience::Review => {
                routes.route_layer(from_fn_with_state(state.clone(), crate::readers_only))
            }
            Audience::Jobs => {
                routes.route_layer(from_fn_with_state(state.clone(), crate::workers_only))
            }
        };
        router = router.merge(routes);
    }
    router
}

/// The process is up.
#[utoipa::path(get, path = "/healthz", responses((status = 200, description = "alive")))]
pub async fn healthz() -> &'static str {
    "ok"
}

/// How long readiness waits for the store.
pub const READINESS_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(1);

/// The store answers and takes writes, within a second.
#[utoipa::path(get, path = "/readyz", responses(
    (status = 200, description = "ready"),
    (status = 503, description = "the store does not answer or does not take writes", body = ErrorBody)))]
pub async fn readyz(State(state): State<SharedState>) -> Result<&'static str, ApiError> {
    match tokio::time::timeout(READINESS_TIMEOUT, state.store.ping()).await {
        Ok(answer) => answer?,
        Err(_) => {
            return Err(ApiError::new(
                axum::http::StatusCode::SERVICE_UNAVAILABLE,
                "store_unavailable",
                format!("the store did not answer within {READINESS_TIMEOUT:?}"),
            ))
        }
    }
    Ok("ready")
}

/// The dashboard: one static page that reads the JSON API.
async fn dashboard() -> Response {
    static POLICY: std::sync::OnceLock<axum::http::HeaderValue> = std::sync::OnceLock::new();
    crate::page_policy::html_page(include_str!("dashboard.html"), &POLICY)
}

/// A query parameter as an integer within bounds, or a JSON error naming it.
pub(crate) fn query_int(
    query: &BTreeMap<String, String>,
    name: &str,
    default: i64,
    max: i64,
) -> Result<i64, ApiError> {
    match query.get(name) {
        None => Ok(default),
        Some(v) => v
            .parse::<i64>()
            .ok()
            .filter(|n| (1..=max).contains(n))
            .ok_or_else(|| {
                ApiError::bad_request(format!(
                    "query `{name}`: {v:?} is not an integer in 1..={max}"
                ))
            }),
    }
}

/// Jobs finished per minute over the last `minutes` (default 60).
#[utoipa::path(get, path = "/v1/datasets/{id}/throughput",
    params(("id" = i64, Path), ("minutes" = Option<i64>, Query)), responses(
    (status = 200, body = Throughput), (status = 404, body = ErrorBody)))]
pub async fn throughput(
    State(state): State<SharedState>,
    ApiPath(id): ApiPath<i64>,
    axum::extract::Query(query): axum::extract::Query<BTreeMap<String, String>>,
) -> Result<Json<Throughput>, ApiError> {
    let minutes = query_int(&query, "minutes", 60, 24 * 60)?;
    state.store.dataset(id).await?;
    let bucket = 60_000;
    let now = now_ms();
    let first = (now / bucket - minutes + 1) * bucket;
    let counts: BTreeMap<i64, i64> = state
        .store
        .finished_per_minute(id, first)
        .await?
        .into_iter()
        .collect();
    let points = (0..minutes)
        .map(|i| {
            let t_ms = first + i * bucket;
            ThroughputPoint {
                t_ms,
                jobs: counts.get(&t_ms).copied().unwrap_or(0),
            }
        })
        .collect();
    Ok(Json(Throughput {
        dataset: id,
        bucket_ms: bucket,
        points,
    }))
}

/// The lowest-scored boxes, each with the link to its image's overlay.
#[utoipa::path(get, path = "/v1/datasets/{id}/worst",
    params(("id" = i64, Path), ("limit" = Option<i64>, Query)), responses(
    (status = 200, body = WorstBoxes), (status = 404, body = ErrorBody)))]
pub async fn worst(
    State(state): State<SharedState>,
    ApiPath(id): ApiPath<i64>,
    axum::extract::Query(query): axum::extract::Query<BTreeMap<String, String>>,
) -> Result<Json<WorstBoxes>, ApiError> {
    let limit = query_int(&query, "limit", 12, 500)?;
    state.store.dataset(id).await?;
    let boxes = state
        .store
        .lowest_scores(id, limit)
        .await?
        .into_iter()
        .map(|r| WorstBox {
            annotation_id: r.annotation_id.unwrap_or(-1),
            image_id: r.image_id,
            score: r.score.unwrap_or(f64::NAN),
            category: r.result["annotation"]["category_name"]
                .as_str()
                .unwrap_or("")
                .to_string(),
            overlay: format!(
                "/v1/datasets/{id}/images/{}/overlay.png?annotation={}",
                r.image_id,
                r.annotation_id.unwrap_or(-1)
            ),
            image_overlay: format!("/v1/datasets/{id}/images/{}/overlay.png", r.image_id),
        })
        .collect();
    Ok(Json(WorstBoxes { dataset: id, boxes }))
}

/// The document is the same for the process's life: made once.
async fn openapi_json() -> Response {
    static DOCUMENT: std::sync::OnceLock<bytes::Bytes> = std::sync::OnceLock::new();
    let body = DOCUMENT.get_or_init(|| {
        serde_json::to_vec(&crate::openapi::document())
            .map(bytes::Bytes::from)
            .unwrap_or_default()
    });
    json_bytes(body.clone())
}

/// Submits a COCO dataset: parses it, applies the selection rules and creates the jobs.
#[utoipa::path(post, path = "/v1/datasets", request_body = SubmitDataset, responses(
    (status = 201, description = "created", body = Submitted),
    (status = 200, description = "a dataset of that name exists; returned unchanged", body = Submitted),
    (status = 400, body = ErrorBody), (status = 403, body = ErrorBody)))]
pub async fn submit(
    State(state): State<SharedState>,
    ApiJson(body): ApiJson<SubmitDataset>,
) -> Result<Response, ApiError> {
    crate::check_text("name", &body.name, la3d_api::MAX_NAME_CHARS, true)?;
    let existing = state.store.dataset_named(&body.name).await?;
    let (id, created) = match existing {
        Some(d) => (d.id, false),
        None => {
            let config = state.config.clone();
            let request = body.clone();
            let new = tokio::task::spawn_blocking(move || {
                crate::submit::build_dataset(&request, &config)
            })
            .await
            .map_err(|e| ApiError::internal(format!("submission task: {e}")))??;
            let c = state.store.create_dataset(&new, now_ms()).await?;
            state.progress.clear().await;
            (c.id, c.created)
        }
    };
    let progress = crate::progress::progress(state.store.as_ref(), id, now_ms()).await?;
    let status = if created {
        StatusCode::CREATED
    } else {
        StatusCode::OK
    };
    Ok((
        status,
        Json(Submitted {
            id,
            name: progress.name.clone(),
            created,
            progress,
        }),
    )
        .into_response())
}

/// Every dataset with its progress.
#[utoipa::path(get, path = "/v1/datasets", responses((status = 200, body = DatasetList)))]
pub async fn list_datasets(State(state): State<SharedState>) -> Result<Response, ApiError> {
    let body = state.progress.list(state.store.as_ref(), now_ms()).await?;
    Ok(json_bytes(body))
}

/// A JSON body already serialised.
fn json_bytes(body: bytes::Bytes) -> Response {
    (
        [(axum::http::header::CONTENT_TYPE, "application/json")],
        body,
    )
        .into_response()
}

/// One dataset's progress.
#[utoipa::path(get, path = "/v1/datasets/{id}", params(("id" = i64, Path)), responses(
    (status = 200, body = Progress), (status = 404, body = ErrorBody)))]
pub async fn dataset(
    State(state): State<SharedState>,
    ApiPath(id): ApiPath<i64>,
) -> Result<Response, ApiError> {
    let body = state
        .progress
        .one(state.store.as_ref(), id, now_ms())
        .await?;
    Ok(json_bytes(body))
}

/// Dead jobs grouped by reason, each with its attempt history.
#[utoipa::path(get, path = "/v1/datasets/{id}/failures", params(("id" = i64, Path)), responses(
    (status = 200, body = Failures), (status = 404, body = ErrorBody)))]
pub async fn failures(
    State(state): State<SharedState>,
    ApiPath(id): ApiPath<i64>,
) -> Result<Json<Failures>, ApiError> {
    state.store.dataset(id).await?;
    let counts = state.store.dataset_counts(id, now_ms(), 0).await?;
    let jobs = state.store.failures(id, 5_000).await?;
    let mut groups: Vec<FailureGroup> = counts
        .failed
        .iter()
        .map(|(code, count)| FailureGroup {
            code: code.clone(),
            count: *count,
            jobs: Vec::new(),
        })
        .collect();
    for j in jobs {
        if let Some(g) = groups.iter_mut().find(|g| g.code == j.code) {
            if g.jobs.len() < 50 {
                g.jobs.push(FailedJobView {
                    job: j.id,
                    kind: j.kind,
                    image_id: j.image_id,
                    annotation_id: j.annotation_id,
                    message: j.message,
                    attempts: j.attempts,
                });
            }
        }
    }
    Ok(Json(Failures {
        dataset: id,
        total: counts.failed.iter().map(|(_, n)| n).sum(),
        groups,
    }))
}

/// Objects the selection rules skipped, each with its reason.
#[utoipa::path(get, path = "/v1/datasets/{id}/skipped", params(("id" = i64, Path)), responses(
    (status = 200, body = Vec<SkippedObject>), (status = 404, body = ErrorBody)))]
pub async fn skipped(
    State(state): State<SharedState>,
    ApiPath(id): ApiPath<i64>,
) -> Result<Json<Vec<SkippedObject>>, ApiError> {
    state.store.dataset(id).await?;
    Ok(Json(state.store.skipped(id).await?))
}

/// Every object without a box so far, with its reason: skipped by the rules, no box from
/// the pipeline, or a dead job.
#[utoipa::path(get, path = "/v1/datasets/{id}/unlabelled", params(("id" = i64, Path)), responses(
    (status = 200, body = UnlabelledList), (status = 404, body = ErrorBody)))]
pub async fn unlabelled(
    State(state): State<SharedState>,
    ApiPath(id): ApiPath<i64>,
) -> Result<Json<UnlabelledList>, ApiError> {
    state.store.dataset(id).await?;
    let mut objects: Vec<UnlabelledObject> = state
        .store
        .skipped(id)
        .await?
        .into_iter()
        .map(|s| UnlabelledObject {
            image_id: s.image_id,
            annotation_id: s.annotation_id,
            stage: "selection".into(),
            code: s.code,
            detail: s.detail,
        })
        .collect();
    crate::each_result(state.store.as_ref(), id, JobKind::Object, |row| {
        if row.outcome == "box" {
            return;
        }
        let (stage, code, detail) = match serde_json::from_value(row.result) {
            Ok(la3d_pipeline::jobs::ObjectOutcome::Unlabelled {
                stage,
                code,
                detail,
            }) => (stage, code, detail),
            _ => ("pipeline".to_string(), row.outcome, serde_json::Value::Null),
        };
        objects.push(UnlabelledObject {
            image_id: row.image_id,
            annotation_id: row.annotation_id.unwrap_or(-1),
            stage,
            code,
            detail,
        });
    })
    .await?;
    for job in state.store.failures(id, i64::MAX).await? {
        if let Some(annotation_id) = job.annotation_id {
            objects.push(UnlabelledObject {
                image_id: job.image_id,
                annotation_id,
                stage: "job".into(),
                code: job.code,
                detail: serde_json::json!({"message": job.message, "job": job.id}),
            });
        }
    }
    objects.sort_by_key(|o| (o.image_id, o.annotation_id));
    Ok(Json(UnlabelledList {
        dataset: id,
        objects,
    }))
}

/// Dead jobs back to the queue with fresh attempts: all of them, or one reason's.
#[utoipa::path(post, path = "/v1/datasets/{id}/retry-failed", params(("id" = i64, Path)),
    request_body(content = Option<RetryBody>, description = "optional: `{\"code\": ...}`"), responses(
    (status = 200, body = Changed), (status = 404, body = ErrorBody),
    (status = 409, description = "the dataset is cancelled", body = ErrorBody)))]
pub async fn retry_failed(
    State(state): State<SharedState>,
    ApiPath(id): ApiPath<i64>,
    body: axum::body::Bytes,
) -> Result<Json<Changed>, ApiError> {
    let body: RetryBody = if body.iter().all(u8::is_ascii_whitespace) {
        RetryBody::default()
    } else {
        serde_json::from_slice(&body).map_err(|e| ApiError::bad_request(format!("body: {e}")))?
    };
    state.store.dataset(id).await?;
    let jobs = state
        .store
        .retry_failed(
            id,
            body.code.as_deref(),
            state.config.max_attempts,
            now_ms(),
        )
        .await?;
    state.progress.clear().await;
    Ok(Json(Changed { jobs }))
}

/// Resumes a cancelled dataset on purpose: its cancelled jobs go back to the queue.
#[utoipa::path(post, path = "/v1/datasets/{id}/resume", params(("id" = i64, Path)), responses(
    (status = 200, body = Changed), (status = 404, body = ErrorBody)))]
pub async fn resume(
    State(state): State<SharedState>,
    ApiPath(id): ApiPath<i64>,
) -> Result<Json<Changed>, ApiError> {
    let jobs = state.store.resume(id, now_ms()).await?;
    state.progress.clear().await;
    Ok(Json(Changed { jobs }))
}

/// Cancels the dataset: queued jobs stop at once, running workers learn it from their
/// next heartbeat; claims hand out none of its jobs, and `retry-failed` refuses it (409)
/// until it is resumed.
#[utoipa::path(post, path = "/v1/datasets/{id}/cancel", params(("id" = i64, Path)), responses(
    (status = 200, body = Changed), (status = 404, body = ErrorBody)))]
pub async fn cancel(
    State(state): State<SharedState>,
    ApiPath(id): ApiPath<i64>,
) -> Result<Json<Changed>, ApiError> {
    let jobs = state.store.cancel(id).await?;
    state.progress.clear().await;
    Ok(Json(Changed { jobs }))
}

/// Workers seen, with the jobs each holds now.
#[utoipa::path(get, path = "/v1/workers", responses((status = 200, body = WorkerList)))]
pub async fn workers(State(state): State<SharedState>) -> Result<Json<WorkerList>, ApiError> {
    let running: BTreeMap<String, i64> =
        state.store.running_by_worker().await?.into_iter().collect();
    let workers = state
        .store
        .workers()
        .await?
        .into_iter()
        .map(|w| WorkerView {
            running: running.get(&w.id).copied().unwrap_or(0),
            id: w.id,
            started_ms: w.started_ms,
            last_seen_ms: w.last_seen_ms,
        })
        .collect();
    Ok(Json(WorkerList { workers }))
}

/// Leases up to `max` runnable jobs of the given kinds.
#[utoipa::path(post, path = "/v1/jobs/claim", request_body = ClaimBody, responses(
    (status = 200, body = Claimed), (status = 400, body = ErrorBody)))]
pub async fn claim(
    State(state): State<SharedState>,
    ApiJson(body): ApiJson<ClaimBody>,
) -> Result<Json<Claimed>, ApiError> {
    crate::check_text("worker", &body.worker, la3d_api::MAX_NAME_CHARS, true)?;
    tracing::Span::current().record("worker", body.worker.as_str());
    let jobs = state
        .store
        .claim(&ClaimRequest {
            worker: &body.worker,
            kinds: &body.kinds,
            max: body.max.min(256),
            lease_ms: state.config.lease_ms,
            now_ms: now_ms(),
        })
        .await?;
    Ok(Json(Claimed {
        jobs: jobs
            .into_iter()
            .map(|j| LeasedJob {
                id: j.id,
                dataset: j.dataset_id,
                kind: j.kind,
                attempt: j.attempt,
                lease_token: j.lease_token,
                lease_expires_ms: j.lease_expires_ms,
                payload: j.payload,
                dataset_spec: j.dataset_spec,
                scene: j.scene,
            })
            .collect(),
        lease_ms: state.config.lease_ms,
        heartbeat_ms: (state.config.lease_ms / 3).max(1),
    }))
}

/// Extends the job's lease; the answer says whether its dataset was cancelled.
#[utoipa::path(post, path = "/v1/jobs/{id}/heartbeat", params(("id" = i64, Path)),
    request_body = HeartbeatBody, responses(
    (status = 200, body = HeartbeatAnswer),
    (status = 409, description = "the lease was lost", body = ErrorBody)))]
pub async fn heartbeat(
    State(state): State<SharedState>,
    ApiPath(id): ApiPath<i64>,
    ApiJson(body): ApiJson<HeartbeatBody>,
) -> Result<Json<HeartbeatAnswer>, ApiError> {
    let reply = state
        .batcher
        .heartbeat(
            &state.store,
            id,
            body.token,
            state.config.lease_ms,
            now_ms(),
        )
        .await?;
    Ok(Json(match reply {
        HeartbeatReply::Extended { lease_expires_ms } => HeartbeatAnswer {
            cancel: false,
            lease_expires_ms: Some(lease_expires_ms),
        },
        HeartbeatReply::Cancelled => HeartbeatAnswer {
            cancel: true,
            lease_expires_ms: None,
        },
    }))
}

/// Posts the job's result. A result whose lease was lost is refused with 409.
#[utoipa::path(post, path = "/v1/jobs/{id}/complete", params(("id" = i64, Path)),
    request_body = CompleteBody, responses(
    (status = 204, description = "recorded"),
    (status = 409, description = "the lease was lost: the result is not applied", body = ErrorBody)))]
pub async fn complete(
    State(state): State<SharedState>,
    ApiPath(id): ApiPath<i64>,
    ApiJson(body): ApiJson<CompleteBody>,
) -> Result<StatusCode, ApiError> {
    let mut success = body.success;
    success.score = success.score.filter(|s| s.is_finite());
    state
        .batcher
        .complete(&state.store, id, body.token, success, now_ms())
        .await?;
    Ok(StatusCode::NO_CONTENT)
}

/// Reports a failed attempt: transient errors are retried with backoff, permanent ones
/// and the last attempt go to the dead state.
#[utoipa::path(post, path = "/v1/jobs/{id}/fail", params(("id" = i64, Path)),
    request_body = FailBody, responses(
    (status = 200, body = FailAnswer),
    (status = 409, description = "the lease was lost", body = ErrorBody)))]
pub async fn fail(
    State(state): State<SharedState>,
    ApiPath(id): ApiPath<i64>,
    ApiJson(mut body): ApiJson<FailBody>,
) -> Result<Json<FailAnswer>, ApiError> {
    // What went wrong is kept whatever it says: a NUL (which no PostgreSQL text holds)
    // becomes U+FFFD and the message is cut at 4,000 characters.
    for text in [&mut body.error.code, &mut body.error.message] {
        if text.contains('\0') || text.chars().count() > 4000 {
            *text = text.replace('\0', "\u{fffd}").chars().take(4000).collect();
        }
    }
    let outcome = state
        .store
        .fail(
            id,
            &body.token,
            &body.error,
            &state.config.retry_policy(),
            now_ms(),
        )
        .await?;
    Ok(Json(match outcome {
        FailOutcome::Retrying { run_at_ms } => FailAnswer {
            outcome: AttemptFate::Retrying,
            run_at_ms: Some(run_at_ms),
        },
        FailOutcome::Dead => FailAnswer {
            outcome: AttemptFate::Dead,
            run_at_ms: None,
        },
    }))
}
