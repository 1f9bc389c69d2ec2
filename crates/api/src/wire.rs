//! The JSON bodies of the HTTP API. These types are the API: the coordinator's OpenAPI
//! document is generated from them, and the worker, the CLI and the tests use the same ones.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::{ErrorDetail, JobKind, JobState, JobSuccess};

/// `POST /v1/datasets`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SubmitDataset {
    /// Submitting the same name again returns the existing dataset. At most 200
    /// characters, no NUL.
    pub name: String,
    /// COCO instances JSON: a path (or `file://` URI) or an object-store URL (`s3://`,
    /// `gs://`, `az://`) under one of the coordinator's data roots, readable by the workers
    /// at the same location.
    pub coco: String,
    /// The images folder.
    pub images: String,
    /// Precomputed model outputs (see the README's layout).
    #[serde(default)]
    pub artifacts: Option<String>,
    /// Where depth computed by models is kept for the object jobs (default: the artifacts
    /// folder); a folder or an object-store prefix under a data root that every worker
    /// reaches.
    #[serde(default)]
    pub scene_cache: Option<String>,
    /// The name of one of the deployment's models configurations (`la3d serve --models
    /// NAME=FILE`; default: every model output from the artifacts folder). Model files,
    /// the ONNX Runtime library and model servers are chosen by the deployment, never by a
    /// submission.
    #[serde(default)]
    pub models: Option<String>,
    /// Overrides of the pipeline's settings (`PipelineConfig` fields).
    #[serde(default)]
    #[schema(value_type = Option<Object>)]
    pub pipeline: Option<serde_json::Value>,
    /// Overrides of the selection rules (`SelectionRules` fields).
    #[serde(default)]
    #[schema(value_type = Option<Object>)]
    pub selection: Option<serde_json::Value>,
}

impl SubmitDataset {
    /// A dataset of a COCO file and its images, with every other setting left default.
    pub fn new(
        name: impl Into<String>,
        coco: impl Into<String>,
        images: impl Into<String>,
    ) -> Self {
        Self {
            name: name.into(),
            coco: coco.into(),
            images: images.into(),
            artifacts: None,
            scene_cache: None,
            models: None,
            pipeline: None,
            selection: None,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Submitted {
    pub id: i64,
    pub name: String,
    /// `false` when the name existed: nothing was changed.
    pub created: bool,
    pub progress: Progress,
}

/// Time percentiles of one stage, milliseconds, over its most recent runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Percentiles {
    pub count: usize,
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub max: f64,
}

/// Where a dataset is, as a whole.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum DatasetState {
    /// Nothing has started yet.
    Queued,
    Running,
    /// Every job has finished (succeeded or dead).
    Done,
    Cancelled,
}

/// A dataset's progress, as users want it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Progress {
    pub id: i64,
    pub name: String,
    pub state: DatasetState,
    pub created_ms: i64,
    pub images: i64,
    /// Annotations in the COCO file.
    pub objects_total: i64,
    /// Objects that passed the selection rules (one object job each).
    pub selected: i64,
    /// Skipped by the selection rules, by reason.
    pub skipped: BTreeMap<String, i64>,
    /// Jobs by kind, then state.
    pub jobs: BTreeMap<JobKind, BTreeMap<JobState, i64>>,
    /// Dead jobs by error code.
    pub failed: BTreeMap<String, i64>,
    pub boxes: i64,
    /// Objects whose job finished without a box, by the pipeline's reason.
    pub no_box: BTreeMap<String, i64>,
    /// Selected objects that have their final answer: a box, a reason, or a dead job.
    pub objects_done: i64,
    /// Jobs finished per minute over the last five minutes.
    pub throughput_per_min: f64,
    /// Seconds to go at that rate; absent when nothing finished lately.
    pub eta_seconds: Option<f64>,
    /// Per-stage time percentiles, milliseconds.
    pub stage_ms: BTreeMap<String, Percentiles>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct DatasetList {
    pub datasets: Vec<Progress>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct AttemptView {
    pub attempt: i64,
    pub worker: String,
    pub started_ms: i64,
    pub finished_ms: Option<i64>,
    pub outcome: Option<String>,
    pub error_code: Option<String>,
    pub error_message: Option<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct FailedJobView {
    pub job: i64,
    pub kind: JobKind,
    /// The COCO image id.
    pub image_id: i64,
    pub annotation_id: Option<i64>,
    pub message: String,
    pub attempts: Vec<AttemptView>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct FailureGroup {
    pub code: String,
    pub count: i64,
    /// The first jobs of the group (at most 50).
    pub jobs: Vec<FailedJobView>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Failures {
    pub dataset: i64,
    pub total: i64,
    pub groups: Vec<FailureGroup>,
}

/// An object the selection rules skipped, and why.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SkippedObject {
    pub image_id: i64,
    pub annotation_id: i64,
    pub code: String,
    #[schema(value_type = Object)]
    pub detail: serde_json::Value,
}

/// An object without a box, and why.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct UnlabelledObject {
    pub image_id: i64,
    pub annotation_id: i64,
    /// `selection` (skipped by the rules), `pipeline` (a stage found no box) or `job`
    /// (the job died; see the failures).
    pub stage: String,
    pub code: String,
    #[schema(value_type = Object)]
    pub detail: serde_json::Value,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct UnlabelledList {
    pub dataset: i64,
    pub objects: Vec<UnlabelledObject>,
}

/// `POST /v1/datasets/{id}/retry-failed` (the body is optional).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RetryBody {
    /// Only the dead jobs of this reason (and what they depend on or what depends on them).
    #[serde(default)]
    pub code: Option<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ThroughputPoint {
    /// Start of the minute, milliseconds since the epoch.
    pub t_ms: i64,
    pub jobs: i64,
}

/// Jobs finished per minute, oldest first, empty minutes included.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Throughput {
    pub dataset: i64,
    pub bucket_ms: i64,
    pub points: Vec<ThroughputPoint>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct WorstBox {
    pub annotation_id: i64,
    pub image_id: i64,
    pub score: f64,
    pub category: String,
    /// This box drawn over its image: a PNG.
    pub overlay: String,
    /// The image with all its boxes: a PNG.
    pub image_overlay: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct WorstBoxes {
    pub dataset: i64,
    pub boxes: Vec<WorstBox>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Changed {
    /// How many jobs changed state.
    pub jobs: i64,
}

/// `POST /v1/jobs/claim`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ClaimBody {
    /// Unique per worker process start. At most 200 characters, no NUL.
    pub worker: String,
    pub kinds: Vec<JobKind>,
    /// Free slots: at most this many jobs are leased.
    pub max: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct LeasedJob {
    pub id: i64,
    pub dataset: i64,
    pub kind: JobKind,
    pub attempt: i64,
    /// Carry it in every heartbeat, complete and fail of this job.
    pub lease_token: String,
    pub lease_expires_ms: i64,
    /// What the job works on (image, annotation, ...).
    #[schema(value_type = Object)]
    pub payload: serde_json::Value,
    /// The dataset's settings: paths, pipeline and selection settings.
    #[schema(value_type = Object)]
    pub dataset_spec: serde_json::Value,
    /// Object jobs: the result of their image's scene job.
    #[schema(value_type = Option<Object>)]
    pub scene: Option<serde_json::Value>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Claimed {
    pub jobs: Vec<LeasedJob>,
    pub lease_ms: i64,
    /// Send a heartbeat at least this often.
    pub heartbeat_ms: i64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct HeartbeatBody {
    pub token: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct HeartbeatAnswer {
    /// The dataset was cancelled: stop the job and post nothing.
    pub cancel: bool,
    pub lease_expires_ms: Option<i64>,
}

/// `POST /v1/jobs/{id}/complete`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CompleteBody {
    pub token: String,
    pub success: JobSuccess,
}

/// `POST /v1/jobs/{id}/fail`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct FailBody {
    pub token: String,
    pub error: ErrorDetail,
}

/// What became of a failed attempt's job.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum AttemptFate {
    /// Back in the queue, runnable at `run_at_ms`.
    Retrying,
    /// Dead: attempts used up or the error was permanent.
    Dead,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct FailAnswer {
    pub outcome: AttemptFate,
    pub run_at_ms: Option<i64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct WorkerView {
    pub id: String,
    pub started_ms: i64,
    pub last_seen_ms: i64,
    /// Jobs it holds leases on now.
    pub running: i64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct WorkerList {
    pub workers: Vec<WorkerView>,
}

/// Every error answer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ErrorBody {
    pub error: ErrorDetail,
}
