//! A dataset's progress report from the store's counts.

use std::collections::BTreeMap;

use la3d_store::{JobKind, Store};

use crate::ApiError;
use la3d_api::{DatasetState, JobState, Percentiles, Progress};

/// Throughput is measured over this window.
const WINDOW_MS: i64 = 5 * 60_000;
/// Stage percentiles use at most this many recent samples.
const STAGE_SAMPLES: i64 = 20_000;

/// Nearest-rank percentiles of `values` (sorted in place).
pub fn percentiles(values: &mut [f64]) -> Option<Percentiles> {
    if values.is_empty() {
        return None;
    }
    values.sort_by(f64::total_cmp);
    let rank =
        |q: f64| values[((q * values.len() as f64).ceil() as usize).clamp(1, values.len()) - 1];
    Some(Percentiles {
        count: values.len(),
        p50: rank(0.5),
        p90: rank(0.9),
        p99: rank(0.99),
        max: values[values.len() - 1],
    })
}

pub fn stage_percentiles(samples: &[(String, f64)]) -> BTreeMap<String, Percentiles> {
    let mut by_stage: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    for (stage, ms) in samples {
        by_stage.entry(stage.clone()).or_default().push(*ms);
    }
    by_stage
        .into_iter()
        .filter_map(|(stage, mut v)| percentiles(&mut v).map(|p| (stage, p)))
        .collect()
}

pub async fn progress(store: &dyn Store, id: i64, now_ms: i64) -> Result<Progress, ApiError> {
    let row = store.dataset(id).await?;
    let counts = store
        .dataset_counts(id, now_ms - WINDOW_MS, STAGE_SAMPLES)
        .await?;
    let mut jobs: BTreeMap<JobKind, BTreeMap<JobState, i64>> = BTreeMap::new();
    let (mut unfinished, mut started, mut selected, mut objects_failed) = (0, 0, 0, 0);
    for (kind, state, n) in &counts.jobs {
        *jobs.entry(*kind).or_default().entry(*state).or_default() += n;
        match state {
            JobState::Blocked | JobState::Available => unfinished += n,
            JobState::Running => {
                unfinished += n;
                started += n;
            }
            JobState::Succeeded | JobState::Failed | JobState::Cancelled => started += n,
        }
        if *kind == JobKind::Object {
            selected += n;
            if *state == JobState::Failed {
                objects_failed += n;
            }
        }
    }
    let boxes = counts
        .object_outcomes
        .iter()
        .filter(|(o, _)| o == "box")
        .map(|(_, n)| n)
        .sum();
    let no_box: BTreeMap<String, i64> = counts
        .object_outcomes
        .iter()
        .filter(|(o, _)| o != "box")
        .cloned()
        .collect();
    let state = if row.cancelled {
        DatasetState::Cancelled
    } else if unfinished == 0 {
        DatasetState::Done
    } else if started == 0 {
        DatasetState::Queued
    } else {
        DatasetState::Running
    };
    let throughput_per_min = counts.succeeded_since as f64 / (WINDOW_MS as f64 / 60_000.0);
    let eta_seconds = (throughput_per_min > 0.0 && unfinished > 0)
        .then(|| unfinished as f64 / throughput_per_min * 60.0);
    Ok(Progress {
        id,
        name: row.name,
        state,
        created_ms: row.created_ms,
        images: row.images_total,
        objects_total: row.objects_total,
        selected,
        skipped: counts.skipped.iter().cloned().collect(),
        jobs,
        failed: counts.failed.iter().cloned().collect(),
        boxes,
        objects_done: boxes + no_box.values().sum::<i64>() + objects_failed,
        no_box,
        throughput_per_min,
        eta_seconds,
        stage_ms: stage_percentiles(&counts.stage_ms),
    })
}

/// Progress answers, serialised, kept for a short interval: many clients polling (the
/// dashboard, `la3d label`, a few thousand connections in a load test) cost one store
/// computation per interval instead of one per request, and concurrent requests for the
/// same answer wait for the one computation rather than each starting its own. The
/// coordinator's own state changes (submit, cancel, resume, retry) clear it; finished jobs
/// show within the interval.
pub struct ProgressCache {
    ttl: std::time::Duration,
    list: tokio::sync::Mutex<Option<(std::time::Instant, bytes::Bytes)>>,
    one: tokio::sync::Mutex<std::collections::HashMap<i64, (std::time::Instant, bytes::Bytes)>>,
    /// How many answers were computed from the store (for the load test and `/metrics`).
    pub computed: std::sync::atomic::AtomicU64,
}

impl ProgressCache {
    pub fn new(ttl: std::time::Duration) -> Self {
        Self {
            ttl,
            list: Default::default(),
            one: Default::default(),
            computed: Default::default(),
        }
    }

    fn fresh(&self, at: std::time::Instant) -> bool {
        at.elapsed() < self.ttl
    }

    fn encode<T: serde::Serialize>(&self, value: &T) -> Result<bytes::Bytes, ApiError> {
        self.computed
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        serde_json::to_vec(value)
            .map(bytes::Bytes::from)
            .map_err(|e| ApiError::internal(e.to_string()))
    }

    /// Every dataset's progress, as `GET /v1/datasets` answers it.
    pub async fn list(&self, store: &dyn Store, now_ms: i64) -> Result<bytes::Bytes, ApiError> {
        let mut slot = self.list.lock().await;
        if let Some((at, body)) = slot.as_ref() {
            if self.fresh(*at) {
                return Ok(body.clone());
            }
        }
        let mut datasets = Vec::new();
        for d in store.datasets().await? {
            datasets.push(progress(store, d.id, now_ms).await?);
        }
        let body = self.encode(&la3d_api::DatasetList { datasets })?;
        *slot = Some((std::time::Instant::now(), body.clone()));
        Ok(body)
    }

    /// One dataset's progress.
    pub async fn one(
        &self,
        store: &dyn Store,
        id: i64,
        now_ms: i64,
    ) -> Result<bytes::Bytes, ApiError> {
        let mut map = self.one.lock().await;
        if let Some((at, body)) = map.get(&id) {
            if self.fresh(*at) {
                return Ok(body.clone());
            }
        }
        let body = self.encode(&progress(store, id, now_ms).await?)?;
        // Old entries go, so the map holds only what was asked for lately.
        let ttl = self.ttl;
        map.retain(|_, (at, _)| at.elapsed() < ttl);
        map.insert(id, (std::time::Instant::now(), body.clone()));
        Ok(body)
    }

    /// Forgets every answer (after a state change made here).
    pub async fn clear(&self) {
        *self.list.lock().await = None;
        self.one.lock().await.clear();
    }
}
