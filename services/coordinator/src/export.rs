//! `GET /v1/datasets/{id}/export`: the COCO3D JSON of the boxes so far, streamed page by
//! page from the store. Memory grows by three numbers per box, the scale prior's first
//! pass (the dataset score needs every box's size); the records themselves stream.

use std::collections::{BTreeMap, BTreeSet};

use axum::body::Body;
use axum::extract::State;
use axum::http::header;
use axum::response::Response;
use bytes::Bytes;
use la3d_api::CameraBox;
use la3d_formats::categories;
use la3d_formats::coco3d::{annotation_from_box, Annotation, AnnotationSource, Image};
use la3d_pipeline::dataset_score::{BoxFacts, ScalePrior, SizeFact};
use la3d_pipeline::jobs::{ObjectOutcome, SceneResult};
use la3d_pipeline::run::{labels_info, used_categories};
use la3d_pipeline::PipelineConfig;
use la3d_store::review::ReviewBoxRow;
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
    /// `labels=refined`: the review's outcome applied.
    refined: Option<Refined>,
    /// Each image's scale as the dataset's boxes see it, and the run's configuration: every
    /// box's score is its dataset score (`la3d_pipeline::dataset_score`).
    prior: ScalePrior,
    pipeline: PipelineConfig,
    /// Annotations written so far, and the largest id among them.
    written: u64,
    max_id: u64,
}

/// What the review made of the pseudo labels.
struct Refined {
    discarded: BTreeSet<i64>,
    /// `reviewed=only`: the images submitted in the review, the only ones written.
    reviewed: Option<BTreeSet<i64>>,
    boxes: BTreeMap<i64, ReviewBoxRow>,
    /// The export's images so far, for rebuilding a changed box's projected fields.
    images: BTreeMap<i64, Image>,
    /// The COCO boxes `[x, y, w, h]` of the annotations a person added a box for.
    added_bboxes: BTreeMap<i64, [f64; 4]>,
}

impl Refined {
    /// The image is not in this export: discarded, or not reviewed when only those are.
    fn leaves_out(&self, image: i64) -> bool {
        self.discarded.contains(&image)
            || self.reviewed.as_ref().is_some_and(|r| !r.contains(&image))
    }

    /// The boxes people added (for annotations the pipeline gave none), as COCO3D records
    /// numbered from `next_id`, in annotation order; none of a discarded image. One the
    /// export cannot write (a box stored before edits were bounded) is left out and logged:
    /// the export never fails on what an annotator stored.
    fn added(&self, mut next_id: u64) -> Vec<Annotation> {
        let mut out = Vec::new();
        for row in self.boxes.values() {
            if row.state.status != "added" || self.leaves_out(row.image_id) {
                continue;
            }
            let (Some(image), Some(current)) = (self.images.get(&row.image_id), &row.state.current)
            else {
                continue;
            };
            let Some(category) = categories::by_name(&row.category_name) else {
                tracing::warn!(
                    "refined export: annotation {}: category {:?} is not one of COCO's; \
                     its added box is left out",
                    row.annotation_id,
                    row.category_name
                );
                continue;
            };
            let source = AnnotationSource {
                id: next_id,
                image,
                category,
                coco_bbox_xywh: self.added_bboxes.get(&row.annotation_id).copied(),
                coco_annotation_id: u64::try_from(row.annotation_id).ok(),
                score: None,
                diagnostics: None,
            };
            let a = match rebuilt(&source, Some(current)) {
                Ok(a) => a,
                Err(e) => {
                    tracing::warn!(
                        "refined export: annotation {}: the added box cannot be written ({e}); \
                         it is left out",
                        row.annotation_id
                    );
                    continue;
                }
            };
            next_id = next_id.saturating_add(1);
            out.push(provenance(
                a,
                "added",
                row.state.annotator.as_deref(),
                row.state.edits,
                row.state.unsure,
            ));
        }
        out
    }

    /// The annotation as the review left it, or `None` when it is left out.
    fn apply(&self, mut a: Annotation) -> Result<Option<Annotation>, std::io::Error> {
        let coco_id = a.coco_annotation_id.and_then(|i| i64::try_from(i).ok());
        let Some(row) = coco_id.and_then(|i| self.boxes.get(&i)) else {
            // Not in the review (it finished after the review was opened): as it came.
            return Ok(Some(provenance(a, "pseudo", None, 0, false)));
        };
        if self.leaves_out(row.image_id) {
            return Ok(None);
        }
        let status = row.state.status.as_str();
        match status {
            "rejected" => return Ok(None),
            "refined" | "added" => {
                let Some(image) = self.images.get(&row.image_id) else {
                    return Ok(None);
                };
                let category = categories::by_omni3d_id(a.category_id as u32)
                    .ok_or_else(|| std::io::Error::other("unknown category"))?;
                let [x, y, w, h] = [
                    a.bbox2D_tight[0],
                    a.bbox2D_tight[1],
                    a.bbox2D_tight[2] - a.bbox2D_tight[0],
                    a.bbox2D_tight[3] - a.bbox2D_tight[1],
                ];
                let source = AnnotationSource {
                    id: a.id,
                    image,
                    category,
                    coco_bbox_xywh: (a.bbox2D_tight[0] >= 0.0).then_some([x, y, w, h]),
                    coco_annotation_id: a.coco_annotation_id,
                    score: a.score,
                    diagnostics: a.diagnostics.clone(),
                };
                match rebuilt(&source, row.state.current.as_ref()) {
                    Ok(refined) => a = refined,
                    Err(e) => {
                        // Kept from before edits were bounded: the pipeline's box stays,
                        // marked, so the export is whole and the reason is in the file.
                        let mut kept = provenance(
                            a,
                            "invalid_edit",
                            row.state.annotator.as_deref(),
                            row.state.edits,
                            row.state.unsure,
                        );
                        if let Some(review) = kept
                            .diagnostics
                            .as_mut()
                            .and_then(|d| d.get_mut("review"))
                            .and_then(|r| r.as_object_mut())
                        {
                            review.insert("error".into(), e.to_string().into());
                        }
                        return Ok(Some(kept));
                    }
                }
            }
            _ => {}
        }
        Ok(Some(provenance(
            a,
            if status == "pseudo" { "pseudo" } else { status },
            row.state.annotator.as_deref(),
            row.state.edits,
            row.state.unsure,
        )))
    }
}

/// The COCO3D record of a box a person made (`current`, the API's `CameraBox`), every
/// projected field derived from it.
fn rebuilt(
    source: &AnnotationSource,
    current: Option<&serde_json::Value>,
) -> Result<Annotation, std::io::Error> {
    let b: CameraBox = current
        .cloned()
        .map(serde_json::from_value)
        .transpose()
        .map_err(std::io::Error::other)?
        .ok_or_else(|| std::io::Error::other("a refined box without a box"))?;
    let fitted = crate::review::checked_box(&b).map_err(|e| std::io::Error::other(e.message))?;
    annotation_from_box(source, &fitted).map_err(std::io::Error::other)
}

/// The box's provenance, in its diagnostics: how the review left it, who, how many edits.
fn provenance(
    mut a: Annotation,
    status: &str,
    annotator: Option<&str>,
    edits: i64,
    unsure: bool,
) -> Annotation {
    let mut d = a
        .diagnostics
        .take()
        .unwrap_or_else(|| serde_json::json!({}));
    if let Some(map) = d.as_object_mut() {
        map.insert(
            "review".into(),
            serde_json::json!({"status": status, "annotator": annotator, "edits": edits,
                "unsure": unsure}),
        );
    }
    a.diagnostics = Some(d);
    a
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
                    if let Some(r) = &mut self.refined {
                        if r.leaves_out(row.image_id) {
                            continue;
                        }
                        r.images.insert(row.image_id, scene.image.clone());
                    }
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
                    if let ObjectOutcome::Labelled { mut annotation } = outcome {
                        if let Some(facts) = BoxFacts::of(&annotation) {
                            la3d_pipeline::dataset_score::apply(
                                &mut annotation,
                                &facts,
                                &self.prior,
                                &self.pipeline,
                            );
                        }
                        let annotation = match &self.refined {
                            Some(r) => match r.apply(*annotation)? {
                                Some(a) => Box::new(a),
                                None => continue,
                            },
                            None => annotation,
                        };
                        self.categories.insert(annotation.category_id as u32);
                        if !std::mem::take(first) {
                            out.push(b',');
                        }
                        self.written += 1;
                        self.max_id = self.max_id.max(annotation.id);
                        out.extend(to_json(&annotation)?);
                    }
                }
                match page.last() {
                    Some(last) => *after = last.job_id,
                    None => self.phase = Phase::End,
                }
            }
            Phase::End => {
                if let Some(r) = &self.refined {
                    for a in r.added(self.max_id.saturating_add(1)) {
                        self.categories.insert(a.category_id as u32);
                        if self.written > 0 {
                            out.push(b',');
                        }
                        self.written += 1;
                        out.extend(to_json(&a)?);
                    }
                }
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

/// The COCO3D labels of a dataset so far, with each box's diagnostics. With
/// `labels=refined`, as the review left them: rejected boxes and discarded images left out,
/// refined boxes as people made them, each box's provenance in `diagnostics.review`; with
/// `reviewed=only` too, the images submitted in the review alone.
#[utoipa::path(get, path = "/v1/datasets/{id}/export",
    params(("id" = i64, Path),
        ("labels" = Option<String>, Query, description = "`pseudo` (the default) or `refined`"),
        ("reviewed" = Option<String>, Query, description = "`only`: with `labels=refined`, the images submitted in the review alone")),
    responses(
    (status = 200, description = "COCO3D JSON (streamed)", content_type = "application/json"),
    (status = 400, body = la3d_api::ErrorBody), (status = 404, body = la3d_api::ErrorBody)))]
pub async fn export(
    State(state): State<SharedState>,
    ApiPath(id): ApiPath<i64>,
    axum::extract::Query(query): axum::extract::Query<BTreeMap<String, String>>,
) -> Result<Response, ApiError> {
    let only_reviewed = match query.get("reviewed").map(String::as_str) {
        None => false,
        Some("only") if query.get("labels").map(String::as_str) == Some("refined") => true,
        Some(other) => {
            return Err(ApiError::bad_request(format!(
                "query `reviewed`: {other:?}: only `only`, with `labels=refined`"
            )))
        }
    };
    let mut cursor = cursor(&state, id, query.get("labels").map(String::as_str)).await?;
    if only_reviewed {
        let (images, _) = state.store.review_rows(id).await?;
        if let Some(r) = &mut cursor.refined {
            r.reviewed = Some(
                images
                    .iter()
                    .filter(|i| i.state == "done")
                    .map(|i| i.image_id)
                    .collect(),
            );
        }
    }
    let stream = futures_util::stream::try_unfold(cursor, |mut c| async move {
        Ok::<_, std::io::Error>(c.next_chunk().await?.map(|chunk| (chunk, c)))
    });
    Response::builder()
        .header(header::CONTENT_TYPE, "application/json")
        .body(Body::from_stream(stream))
        .map_err(|e| ApiError::internal(e.to_string()))
}

/// The COCO boxes of `wanted` annotations, from the dataset's COCO file (the review keeps
/// only its own fields; a box people added takes its 2D box from the annotation).
async fn coco_bboxes(
    spec: serde_json::Value,
    wanted: BTreeSet<i64>,
    roots: Vec<std::path::PathBuf>,
) -> Result<BTreeMap<i64, [f64; 4]>, ApiError> {
    let spec: la3d_pipeline::jobs::DatasetSpec = serde_json::from_value(spec)
        .map_err(|e| ApiError::internal(format!("dataset spec: {e}")))?;
    tokio::task::spawn_blocking(move || {
        let bytes = crate::submit::read_under_roots("coco", &spec.coco, &roots)?;
        let coco = la3d_formats::coco::parse_instances(&spec.coco, &bytes).map_err(|e| {
            ApiError::new(
                axum::http::StatusCode::CONFLICT,
                "bad_dataset",
                e.to_string(),
            )
        })?;
        Ok(coco
            .annotations
            .iter()
            .filter_map(|a| {
                let id = i64::try_from(a.id).ok()?;
                let b: [f64; 4] = a.bbox.as_slice().try_into().ok()?;
                wanted.contains(&id).then_some((id, b))
            })
            .collect())
    })
    .await
    .map_err(|e| ApiError::internal(format!("reading the COCO file: {e}")))?
}

/// A cursor over the dataset's export: `labels` `None` or `pseudo`, or `refined`.
async fn cursor(state: &SharedState, id: i64, labels: Option<&str>) -> Result<Cursor, ApiError> {
    let dataset = state.store.dataset(id).await?;
    let refined = match labels {
        None | Some("pseudo") => None,
        Some("refined") => {
            let (images, boxes) = state.store.review_rows(id).await?;
            let added: BTreeSet<i64> = boxes
                .iter()
                .filter(|b| b.state.status == "added")
                .map(|b| b.annotation_id)
                .collect();
            let added_bboxes = if added.is_empty() {
                BTreeMap::new()
            } else {
                coco_bboxes(dataset.spec.clone(), added, state.config.data_roots.clone()).await?
            };
            Some(Refined {
                reviewed: None,
                added_bboxes,
                discarded: images
                    .iter()
                    .filter(|i| i.discarded.is_some())
                    .map(|i| i.image_id)
                    .collect(),
                boxes: boxes.into_iter().map(|b| (b.annotation_id, b)).collect(),
                images: BTreeMap::new(),
            })
        }
        Some(other) => {
            return Err(ApiError::bad_request(format!(
                "query `labels`: {other:?} is not `pseudo` or `refined`"
            )))
        }
    };
    let pipeline = serde_json::from_value::<la3d_pipeline::jobs::DatasetSpec>(dataset.spec)
        .map(|s| s.pipeline)
        .map_err(|e| ApiError::internal(format!("dataset {id}: spec: {e}")))?;
    let mut snapshot = state.store.snapshot().await?;
    let prior = scale_prior(snapshot.as_mut(), id).await?;
    Ok(Cursor {
        refined,
        prior,
        pipeline,
        snapshot,
        dataset: id,
        phase: Phase::Start,
        categories: BTreeSet::new(),
        written: 0,
        max_id: 0,
    })
}

/// The scale prior over every box of the snapshot: a first pass that keeps three numbers
/// per box, so that each box's score in the export can use the whole dataset's evidence.
async fn scale_prior(snapshot: &mut dyn Snapshot, dataset: i64) -> Result<ScalePrior, ApiError> {
    let mut sizes: Vec<SizeFact> = Vec::new();
    let mut after = 0;
    loop {
        let page = snapshot
            .results_page(dataset, JobKind::Object, after, PAGE)
            .await?;
        let Some(last) = page.last() else { break };
        after = last.job_id;
        for row in page.iter().filter(|r| r.outcome == "box") {
            if let Ok(ObjectOutcome::Labelled { annotation }) =
                serde_json::from_value::<ObjectOutcome>(row.result.clone())
            {
                sizes.extend(BoxFacts::of(&annotation).and_then(|f| f.size()));
            }
        }
    }
    Ok(ScalePrior::from_sizes(&sizes))
}

/// The whole export in memory, parsed (the review's report scores one against the other).
pub async fn collect(
    state: &SharedState,
    id: i64,
    labels: &str,
) -> Result<la3d_formats::coco3d::Coco3dFile, ApiError> {
    let mut c = cursor(state, id, Some(labels)).await?;
    let mut bytes = Vec::new();
    while let Some(chunk) = c
        .next_chunk()
        .await
        .map_err(|e| ApiError::internal(format!("export of dataset {id}: {e}")))?
    {
        bytes.extend_from_slice(&chunk);
    }
    la3d_formats::coco3d::parse_coco3d("export", &bytes)
        .map_err(|e| ApiError::internal(format!("export of dataset {id}: {e}")))
}
