//! The contract between la3d's coordinator, its workers and its clients: every JSON body of
//! the HTTP API ([`wire`]), the job enums the store keeps, the one error record
//! ([`ErrorDetail`]: API errors, failed stages and failed jobs alike) and the one success
//! record ([`JobSuccess`]), and, with the `client` feature, a typed client ([`Client`]).
//!
//! The coordinator generates its OpenAPI document from these types; the worker depends on
//! this crate and the pipeline, never on the coordinator or the store.

#[cfg(feature = "client")]
pub mod client;
pub mod points;
pub mod review;
pub mod wire;

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

#[cfg(feature = "client")]
pub use client::{Client, ClientError};
pub use points::{PointCloud, PointsError};
pub use review::*;
pub use wire::*;

/// What a job does.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize, ToSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum JobKind {
    /// One per image: depth and intrinsics.
    Scene,
    /// One per selected annotation; runnable once its image's scene job has succeeded.
    Object,
    /// Does nothing: the queue benchmark's job.
    Noop,
}

impl JobKind {
    pub const ALL: [JobKind; 3] = [JobKind::Scene, JobKind::Object, JobKind::Noop];

    pub fn as_str(self) -> &'static str {
        match self {
            JobKind::Scene => "scene",
            JobKind::Object => "object",
            JobKind::Noop => "noop",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.as_str() == s)
    }
}

impl std::fmt::Display for JobKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Where a job is in its life. `Blocked` object jobs wait for their scene job; `Failed` is
/// the dead state (attempts used up or a permanent error), kept with its attempt history.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize, ToSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum JobState {
    Blocked,
    Available,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl JobState {
    pub const ALL: [JobState; 6] = [
        JobState::Blocked,
        JobState::Available,
        JobState::Running,
        JobState::Succeeded,
        JobState::Failed,
        JobState::Cancelled,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            JobState::Blocked => "blocked",
            JobState::Available => "available",
            JobState::Running => "running",
            JobState::Succeeded => "succeeded",
            JobState::Failed => "failed",
            JobState::Cancelled => "cancelled",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.as_str() == s)
    }
}

impl std::fmt::Display for JobState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Every error record: an API error's body, a stage that could not run, a failed job.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ErrorDetail {
    /// Stable, machine-readable. API errors: `not_found`, `lease_lost`, `bad_request`,
    /// `unauthorized`, `forbidden`, `path_outside_roots`, `bad_dataset`,
    /// `payload_too_large`, `store_unavailable`, `internal`, ...; jobs: `artifact_error`,
    /// `image_error`, `model_error`, `timed_out`, ...
    pub code: String,
    pub message: String,
    /// Worth trying again later (a server away, a store unavailable); permanent errors are
    /// not retried.
    #[serde(default)]
    pub transient: bool,
}

impl ErrorDetail {
    pub fn new(code: impl Into<String>, message: impl Into<String>, transient: bool) -> Self {
        Self {
            code: code.into(),
            message: message.into(),
            transient,
        }
    }

    pub fn permanent(code: impl Into<String>, message: impl Into<String>) -> Self {
        Self::new(code, message, false)
    }

    pub fn transient(code: impl Into<String>, message: impl Into<String>) -> Self {
        Self::new(code, message, true)
    }
}

impl std::fmt::Display for ErrorDetail {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.code, self.message)
    }
}

impl std::error::Error for ErrorDetail {}

/// A job that ran to its result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct JobSuccess {
    /// Object jobs: `box` or the reason there is none; `ok` otherwise.
    pub outcome: String,
    #[schema(value_type = Object)]
    pub result: serde_json::Value,
    /// Stage durations, milliseconds.
    #[serde(default)]
    pub stage_ms: BTreeMap<String, f64>,
    /// Object jobs with a box: its score (the dashboard shows the worst).
    #[serde(default)]
    pub score: Option<f64>,
}

impl JobSuccess {
    /// A job with nothing to report but that it ran.
    pub fn ok() -> Self {
        Self {
            outcome: "ok".into(),
            result: serde_json::Value::Null,
            stage_ms: BTreeMap::new(),
            score: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_enums_spell_what_the_schemas_check() {
        for k in JobKind::ALL {
            assert_eq!(JobKind::parse(k.as_str()), Some(k));
            assert_eq!(
                serde_json::to_value(k).ok(),
                Some(serde_json::json!(k.as_str()))
            );
        }
        for s in JobState::ALL {
            assert_eq!(JobState::parse(s.as_str()), Some(s));
            assert_eq!(
                serde_json::to_value(s).ok(),
                Some(serde_json::json!(s.as_str()))
            );
        }
        assert_eq!(JobKind::parse("Scene"), None);
    }

    #[test]
    fn an_error_without_transient_is_permanent() {
        let e: ErrorDetail = serde_json::from_str(r#"{"code": "x", "message": "y"}"#).unwrap();
        assert_eq!(e, ErrorDetail::permanent("x", "y"));
        assert!(
            serde_json::from_str::<ErrorDetail>(r#"{"code": "x", "message": "y", "z": 1}"#)
                .is_err()
        );
    }
}
