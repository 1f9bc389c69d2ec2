//! The durable job store: datasets, jobs with leases, attempts, results, skipped objects,
//! workers and counters, behind one interface ([`Store`]) with a SQLite and a PostgreSQL
//! backend ([`SqlStore`]). One conformance suite (`tests/conformance.rs`) runs against
//! both.
//!
//! Leases follow the lessons of mature queues: a claim takes several jobs in one atomic
//! statement and gives them a fresh random lease token; heartbeat, complete and fail
//! must carry it, and every state change is guarded by `state = 'running' AND lease_token
//! = $token`, so a result that arrives after its lease was reaped is refused
//! ([`StoreError::LeaseLost`]) and counted, never applied. Times are milliseconds since
//! the Unix epoch and are passed in by the caller, which keeps the store deterministic
//! under test.

pub mod review;
mod sql;
#[cfg(feature = "testing")]
pub mod testing;

use async_trait::async_trait;
use serde::{Deserialize, Serialize};
use thiserror::Error;

// The job enums and the success and error records are the API's: one definition from the
// store's rows to the wire.
pub use la3d_api::{
    AttemptView as Attempt, ErrorDetail, JobKind, JobState, JobSuccess, SkippedObject,
};
pub use sql::{Backend, SqlStore, POSTGRES_ACQUIRE_TIMEOUT};

/// An object job's failure code when its scene's output has gone missing (the pipeline's
/// `SCENE_OUTPUT_MISSING`): [`Store::fail`] runs the scene again instead of counting a
/// failure.
pub const SCENE_OUTPUT_MISSING: &str = "scene_output_missing";

#[derive(Debug, Error)]
pub enum StoreError {
    #[error("database: {0}")]
    Database(#[from] sqlx::Error),
    #[error("job {job} is not running under this lease (it was reaped, cancelled or finished)")]
    LeaseLost { job: i64 },
    #[error("image {image} is not held under this lease (it ran out, or the image was submitted)")]
    ReviewLeaseLost { image: i64 },
    #[error(
        "image {image} is at version {current}, not {given}: reload it (another change came first)"
    )]
    StaleVersion {
        image: i64,
        given: i64,
        current: i64,
    },
    #[error("{what} {id} not found")]
    NotFound { what: &'static str, id: i64 },
    #[error(transparent)]
    ChangeRefused(#[from] review::ChangeRefused),
    #[error(
        "dataset {dataset} is cancelled: resume it first (POST /v1/datasets/{dataset}/resume)"
    )]
    Cancelled { dataset: i64 },
    #[error("stored {what} is not valid JSON: {message}")]
    Corrupt { what: &'static str, message: String },
    /// The process is shutting down and takes no more writes: try again (elsewhere).
    #[error("the coordinator is shutting down")]
    Closing,
    /// The URL is kept redacted ([`redact_url`]).
    #[error("unsupported database URL {0:?}: expected sqlite://FILE or postgres://...")]
    BadUrl(String),
}

pub type Result<T> = std::result::Result<T, StoreError>;

/// A database URL fit to print or log: the password of `scheme://user:password@host/...`
/// (and any `password=` query parameter) replaced by `***`.
pub fn redact_url(url: &str) -> String {
    let mut out = match url.split_once("://") {
        Some((scheme, rest)) => {
            let (authority, tail) = match rest.find(['/', '?']) {
                Some(i) => rest.split_at(i),
                None => (rest, ""),
            };
            match authority.rsplit_once('@') {
                Some((userinfo, host)) => {
                    let user = userinfo.split_once(':').map_or(userinfo, |(u, _)| u);
                    let hidden = if userinfo.contains(':') { ":***" } else { "" };
                    format!("{scheme}://{user}{hidden}@{host}{tail}")
                }
                None => url.to_string(),
            }
        }
        None => url.to_string(),
    };
    if let Some(at) = out.find("password=") {
        let end = out[at..].find('&').map_or(out.len(), |e| at + e);
        out.replace_range(at + "password=".len()..end, "***");
    }
    out
}

#[derive(Debug, Clone, PartialEq)]
pub struct NewJob {
    pub kind: JobKind,
    /// The image's position in the COCO file: object jobs wait for the scene job with the
    /// same key.
    pub image_key: i64,
    /// The COCO image id (0 for jobs without an image).
    pub image_id: i64,
    pub annotation_id: Option<i64>,
    pub payload: Payload,
}

/// A job's payload as the JSON text the store keeps, serialised once when the job is made.
/// A COCO-train submission held its 600,000 payloads as `serde_json::Value` trees, about
/// four times their text.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Payload(String);

impl Payload {
    pub fn of<T: Serialize + ?Sized>(value: &T) -> std::result::Result<Self, serde_json::Error> {
        serde_json::to_string(value).map(Self)
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl From<serde_json::Value> for Payload {
    fn from(value: serde_json::Value) -> Self {
        Self(value.to_string())
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct NewDataset {
    pub name: String,
    pub spec: serde_json::Value,
    pub images_total: i64,
    pub objects_total: i64,
    pub jobs: Vec<NewJob>,
    pub skipped: Vec<SkippedObject>,
    pub max_attempts: i64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Created {
    pub id: i64,
    /// `false` when a dataset of that name existed: submission is idempotent by name.
    pub created: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetRow {
    pub id: i64,
    pub name: String,
    pub spec: serde_json::Value,
    pub cancelled: bool,
    pub images_total: i64,
    pub objects_total: i64,
    pub created_ms: i64,
}

/// Counts a progress report is built from.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct DatasetCounts {
    /// (kind, state) -> jobs.
    pub jobs: Vec<(JobKind, JobState, i64)>,
    /// Skipped at submission, by reason.
    pub skipped: Vec<(String, i64)>,
    /// Dead jobs, by error code.
    pub failed: Vec<(String, i64)>,
    /// Object jobs that succeeded, by outcome (`box` or why there is none).
    pub object_outcomes: Vec<(String, i64)>,
    /// Jobs that succeeded at or after the `since_ms` asked for.
    pub succeeded_since: i64,
    /// Recent stage durations (stage, milliseconds), newest first.
    pub stage_ms: Vec<(String, f64)>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct ClaimRequest<'a> {
    pub worker: &'a str,
    pub kinds: &'a [JobKind],
    pub max: usize,
    pub lease_ms: i64,
    pub now_ms: i64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClaimedJob {
    pub id: i64,
    pub dataset_id: i64,
    pub kind: JobKind,
    pub attempt: i64,
    pub lease_token: String,
    pub lease_expires_ms: i64,
    pub payload: serde_json::Value,
    pub dataset_spec: serde_json::Value,
    /// For object jobs: the result of the image's scene job.
    pub scene: Option<serde_json::Value>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum HeartbeatReply {
    Extended {
        lease_expires_ms: i64,
    },
    /// The dataset was cancelled: stop, and do not post a result.
    Cancelled,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RetryPolicy {
    pub base_ms: i64,
    pub cap_ms: i64,
    /// Multiplies the delay: drawn by the caller from e.g. [0.9, 1.1].
    pub jitter: f64,
}

impl RetryPolicy {
    /// Capped exponential backoff: `base * 2^(attempt-1)`, at most `cap`, times the jitter.
    pub fn delay_ms(&self, attempt: i64) -> i64 {
        let doublings = (attempt - 1).clamp(0, 40) as u32;
        let raw = self.base_ms.saturating_mul(1i64 << doublings.min(62));
        ((raw.min(self.cap_ms) as f64) * self.jitter).round() as i64
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum FailOutcome {
    /// Back in the queue, runnable at this time.
    Retrying { run_at_ms: i64 },
    /// Dead: attempts used up or the error was permanent.
    Dead,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FailedJob {
    pub id: i64,
    pub kind: JobKind,
    pub image_key: i64,
    pub image_id: i64,
    pub annotation_id: Option<i64>,
    pub code: String,
    pub message: String,
    pub attempts: Vec<Attempt>,
}

/// A page of stored results, in job id order.
#[derive(Debug, Clone, PartialEq)]
pub struct ResultRow {
    pub job_id: i64,
    pub kind: JobKind,
    pub image_key: i64,
    pub image_id: i64,
    pub annotation_id: Option<i64>,
    pub outcome: String,
    pub score: Option<f64>,
    pub result: serde_json::Value,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WorkerRow {
    pub id: String,
    pub started_ms: i64,
    pub last_seen_ms: i64,
}

/// One result of a batch of completions ([`Queue::complete_batch`]).
#[derive(Debug, Clone, Copy)]
pub struct Completion<'a> {
    pub job: i64,
    pub token: &'a str,
    pub success: &'a JobSuccess,
}

/// One heartbeat of a batch ([`Queue::heartbeat_batch`]).
#[derive(Debug, Clone, Copy)]
pub struct Beat<'a> {
    pub job: i64,
    pub token: &'a str,
}

/// The queue: what changes jobs. Every state change is guarded by the job's state and lease
/// token in the same statement.
#[async_trait]
pub trait Queue: Send + Sync {
    /// Creates the dataset with its jobs and skipped objects in one transaction, or returns
    /// the existing dataset of that name untouched.
    async fn create_dataset(&self, new: &NewDataset, now_ms: i64) -> Result<Created>;

    /// Atomically leases up to `max` runnable jobs of the given kinds.
    async fn claim(&self, request: &ClaimRequest<'_>) -> Result<Vec<ClaimedJob>>;

    async fn heartbeat(
        &self,
        job: i64,
        token: &str,
        lease_ms: i64,
        now_ms: i64,
    ) -> Result<HeartbeatReply> {
        self.heartbeat_batch(&[Beat { job, token }], lease_ms, now_ms)
            .await
            .pop()
            .unwrap_or(Err(StoreError::LeaseLost { job }))
    }

    async fn complete(
        &self,
        job: i64,
        token: &str,
        success: &JobSuccess,
        now_ms: i64,
    ) -> Result<()> {
        let one = [Completion {
            job,
            token,
            success,
        }];
        self.complete_batch(&one, now_ms)
            .await
            .pop()
            .unwrap_or(Err(StoreError::LeaseLost { job }))
    }

    /// Completions that arrived together, in one transaction (one commit, one fsync),
    /// each guarded by its own lease as [`Queue::complete`] is: the answer has one result
    /// per completion, in order. A batch the store refuses as a whole (one completion's
    /// text the database cannot hold) is done again one by one, so no completion fails for
    /// another's.
    async fn complete_batch(&self, batch: &[Completion<'_>], now_ms: i64) -> Vec<Result<()>>;

    /// Heartbeats that arrived together, in one transaction, each answered as
    /// [`Queue::heartbeat`] answers it, in order.
    async fn heartbeat_batch(
        &self,
        batch: &[Beat<'_>],
        lease_ms: i64,
        now_ms: i64,
    ) -> Vec<Result<HeartbeatReply>>;

    async fn fail(
        &self,
        job: i64,
        token: &str,
        failure: &ErrorDetail,
        policy: &RetryPolicy,
        now_ms: i64,
    ) -> Result<FailOutcome>;

    /// Returns expired leases to the queue (or to the dead state when their attempts are
    /// used up); returns how many.
    async fn reap_expired(&self, policy: &RetryPolicy, now_ms: i64) -> Result<i64>;

    /// Dead jobs back to the queue, each with `extra_attempts` more; with `code`, only
    /// those that died of it. Object jobs wait again until their scene succeeds, and the
    /// dead scene job of a retried object job is retried with it (and the other way
    /// round), so no retry leaves a job waiting for a dead one. Returns how many.
    async fn retry_failed(
        &self,
        dataset: i64,
        code: Option<&str>,
        extra_attempts: i64,
        now_ms: i64,
    ) -> Result<i64>;

    /// Cancels every unfinished job of the dataset, running ones included (their workers
    /// learn of it in the heartbeat reply); returns how many.
    async fn cancel(&self, dataset: i64) -> Result<i64>;

    /// Resumes a cancelled dataset on purpose: its cancelled jobs go back to the queue
    /// (object jobs waiting again for a scene that has not succeeded), attempts kept;
    /// returns how many.
    async fn resume(&self, dataset: i64, now_ms: i64) -> Result<i64>;

    /// Every running job back to the queue at once, its attempt recorded as `abandoned`:
    /// for an embedded run restarting after a crash, when no other process can hold a
    /// lease. Returns how many.
    async fn release_all_running(&self, now_ms: i64) -> Result<i64>;

    async fn touch_worker(&self, worker: &str, now_ms: i64) -> Result<()>;

    /// Readiness: a read and a small write (the store must take writes); a connection whose
    /// write failed is replaced.
    async fn ping(&self) -> Result<()>;
}

/// What is reported about datasets, jobs and workers: reads only, which never change a job
/// (on SQLite they go to a pool of their own, beside the one writer).
#[async_trait]
pub trait Reports: Send + Sync {
    async fn dataset(&self, id: i64) -> Result<DatasetRow>;

    async fn datasets(&self) -> Result<Vec<DatasetRow>>;

    /// The dataset of that name, if any (names are unique).
    async fn dataset_named(&self, name: &str) -> Result<Option<DatasetRow>>;

    /// Counts for a progress report; `since_ms` bounds the throughput window and
    /// `stage_samples` the durations returned.
    async fn dataset_counts(
        &self,
        id: i64,
        since_ms: i64,
        stage_samples: i64,
    ) -> Result<DatasetCounts>;

    async fn failures(&self, dataset: i64, limit: i64) -> Result<Vec<FailedJob>>;

    async fn skipped(&self, dataset: i64) -> Result<Vec<SkippedObject>>;

    /// Succeeded jobs of `kind` with id > `after`, at most `limit`, in id order: the
    /// export streams pages of these.
    async fn results_page(
        &self,
        dataset: i64,
        kind: JobKind,
        after: i64,
        limit: i64,
    ) -> Result<Vec<ResultRow>>;

    /// Succeeded jobs per minute since `since_ms`: (minute start, ms since the epoch; jobs).
    /// A consistent view for reads of many pages.
    async fn snapshot(&self) -> Result<Box<dyn Snapshot>>;
    async fn finished_per_minute(&self, dataset: i64, since_ms: i64) -> Result<Vec<(i64, i64)>>;

    /// Succeeded object jobs with a box, lowest score first.
    async fn lowest_scores(&self, dataset: i64, limit: i64) -> Result<Vec<ResultRow>>;

    /// Succeeded jobs of one image (by COCO image id): its scene and its objects.
    async fn image_results(&self, dataset: i64, image_id: i64) -> Result<Vec<ResultRow>>;

    /// Running jobs per worker.
    async fn running_by_worker(&self) -> Result<Vec<(String, i64)>>;

    async fn workers(&self) -> Result<Vec<WorkerRow>>;

    /// Jobs by (kind, state) over every dataset.
    async fn job_counts(&self) -> Result<Vec<(JobKind, JobState, i64)>>;

    /// `stale_results`, `lease_expiries`, `attempts`.
    async fn counters(&self) -> Result<Vec<(String, i64)>>;

    /// Recent stage durations over every dataset, newest first.
    async fn recent_stage_ms(&self, limit: i64) -> Result<Vec<(String, f64)>>;

    /// The WAL flushes to disk the database server has made since its statistics were
    /// reset (PostgreSQL's `pg_stat_wal.wal_sync`): what a benchmark divides commits by.
    /// `None` where the store has no such count (SQLite).
    async fn wal_syncs(&self) -> Result<Option<i64>>;
}

/// The store as it was at one moment, for a read of many pages (the export): every page
/// comes from the same committed state, so a job finishing meanwhile is in none of them
/// rather than in some.
#[async_trait]
pub trait Snapshot: Send {
    /// [`Reports::results_page`], as of the snapshot.
    async fn results_page(
        &mut self,
        dataset: i64,
        kind: JobKind,
        after: i64,
        limit: i64,
    ) -> Result<Vec<ResultRow>>;
}

/// A whole store: the queue, its reports and the review. The coordinator holds one as
/// `dyn Store`.
pub trait Store: Queue + Reports + review::Review {}

impl<T: Queue + Reports + review::Review> Store for T {}

/// A fresh random lease token (128 bits, hex).
pub fn new_token() -> String {
    let v: u128 = rand::random();
    format!("{v:032x}")
}

#[cfg(test)]
mod redaction_tests {
    use super::redact_url;

    #[test]
    fn passwords_never_reach_a_printed_url() {
        for (url, want) in [
            (
                "postgres://la3d:s3cret@db:5432/la3d",
                "postgres://la3d:***@db:5432/la3d",
            ),
            (
                "postgres://la3d:p@ss@word@db/la3d?sslmode=require",
                "postgres://la3d:***@db/la3d?sslmode=require",
            ),
            ("postgres://la3d@db/la3d", "postgres://la3d@db/la3d"),
            (
                "postgres://db/la3d?user=u&password=s3cret&sslmode=disable",
                "postgres://db/la3d?user=u&password=***&sslmode=disable",
            ),
            ("sqlite://la3d.sqlite", "sqlite://la3d.sqlite"),
        ] {
            assert_eq!(redact_url(url), want);
        }
        let err = super::StoreError::BadUrl(redact_url("mysql://root:hunter2@db/x")).to_string();
        assert!(!err.contains("hunter2"), "{err}");
    }
}
