//! `GET /v1/datasets/{id}/export`: the COCO3D JSON of the boxes so far, streamed page by
//! page from the store, so memory stays flat in the number of objects.

use std::collections::BTreeSet;

use axum::body::Body;
use axum::extract::State;
use axum::http::header;
use axum::response::Response;
use bytes::Bytes;
use la3d_pipeline::jobs::{ObjectOutcome, SceneResult};
use la3d_pipeline::run::{labels_info, used_categories};
use la3d_store::{JobKind, Snapshot};

use crate::api::ApiPath;
use crate::{ApiError, SharedState};

const PAGE: i64 = 500;

enum Phase {
    Start,
    Images { after: i64, first: bool },
    Annotations { after: i64, first: bool },
    End,
    Done,
}

struct Cursor {
    /// Every page from one snapshot: a scene finishing during the export is in neither
    /// `images` nor `annotations`, never in one only.
    snapshot: Box<dyn Snapshot>,
    dataset: i64,
    phase: Phase,
    categories: BTreeSet<u32>,
}

fn to_json<T: serde::Serialize>(v: &T) -> Result<Vec<u8>, std::io::Error> {
    serde_json::to_vec(v).map_err(std::io::Error::other)
}

impl Cursor {
    /// The next chunk of the document, or `None` at its end.
    async fn next_chunk(&mut self) -> Result<Option<Bytes>, std::io::Error> {
        let mut out = Vec::new();
        match &mut self.phase {
            Phase::Start => {
                out.extend_from_slice(b"{\"info\":");
                out.extend(to_json(&labels_info())?);
                out.extend_from_slice(b",\"images\":[");
                self.phase = Phase::Images {
                    after: 0,
                    first: true,
                };
            }
            Phase::Images { after, first } => {
                let page = self
                    .snapshot
                    .results_page(self.dataset, JobKind::Scene, *after, PAGE)
                    .await
                    .map_err(std::io::Error::other)?;
                for row in &page {
                    let scene: SceneResult = serde_json::from_value(row.result.clone())
                        .map_err(|e| std::io::Error::other(format!("job {}: {e}", row.job_id)))?;
                    if !std::mem::take(first) {
                        out.push(b',');
                    }
                    out.extend(to_json(&scene.image)?);
                }
                match page.last() {
                    Some(last) => *after = last.job_id,
                    None => {
                        out.extend_from_slice(b"],\"annotations\":[");
                        self.phase = Phase::Annotations {
                            after: 0,
                            first: true,
                        };
                    }
                }
            }
            Phase::Annotations { after, first } => {
                let page = self
                    .snapshot
                    .results_page(self.dataset, JobKind::Object, *after, PAGE)
                    .await
                    .map_err(std::io::Error::other)?;
                for row in &page {
                    if row.outcome != "box" {
                        continue;
                    }
                    let outcome: ObjectOutcome = serde_json::from_value(row.result.clone())
                        .map_err(|e| std::io::Error::other(format!("job {}: {e}", row.job_id)))?;
                    if let ObjectOutcome::Labelled { annotation } = outcome {
                        self.categories.insert(annotation.category_id as u32);
                        if !std::mem::take(first) {
                            out.push(b',');
                        }
                        out.extend(to_json(&annotation)?);
                    }
                }
                match page.last() {
                    Some(last) => *after = last.job_id,
                    None => self.phase = Phase::End,
                }
            }
            Phase::End => {
                out.extend_from_slice(b"],\"categories\":");
                out.extend(to_json(&used_categories(&self.categories))?);
                out.push(b'}');
                self.phase = Phase::Done;
            }
            Phase::Done => return Ok(None),
        }
        Ok(Some(Bytes::from(out)))
    }
}

/// The COCO3D labels of a dataset so far, with each box's diagnostics.
#[utoipa::path(get, path = "/v1/datasets/{id}/export", params(("id" = i64, Path)), responses(
    (status = 200, description = "COCO3D JSON (streamed)", content_type = "application/json"),
    (status = 404, body = la3d_api::ErrorBody)))]
pub async fn export(
    State(state): State<SharedState>,
    ApiPath(id): ApiPath<i64>,
) -> Result<Response, ApiError> {
    state.store.dataset(id).await?;
    let cursor = Cursor {
        snapshot: state.store.snapshot().await?,
        dataset: id,
        phase: Phase::Start,
        categories: BTreeSet::new(),
    };
    let stream = futures_util::stream::try_unfold(cursor, |mut c| async move {
        Ok::<_, std::io::Error>(c.next_chunk().await?.map(|chunk| (chunk, c)))
    });
    Response::builder()
        .header(header::CONTENT_TYPE, "application/json")
        .body(Body::from_stream(stream))
        .map_err(|e| ApiError::internal(e.to_string()))
}
