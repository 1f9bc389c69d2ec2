//! The job lifecycle: datasets created with their jobs, claims, heartbeats, results and
//! failures, the reaper, retries, cancel and resume, and the readiness write.

use std::collections::BTreeSet;

use async_trait::async_trait;
use sqlx::Row;

use super::*;
use crate::{
    Beat, ClaimRequest, ClaimedJob, Completion, Created, ErrorDetail, FailOutcome, HeartbeatReply,
    JobKind, NewDataset, Queue, Result, RetryPolicy, StoreError,
};

/// Job rows are inserted this many at a time when a dataset is created.
const INSERT_BATCH: usize = 200;

/// Claims refresh a worker's `last_seen_ms` at most this often.
const WORKER_TOUCH_MS: i64 = 2_000;

/// Object jobs of a scene that died can never run: they end with the scene's failure as
/// their reason, so that every selected object has one.
/// Sets a dataset's cancelled flag; a dataset that is not there is `NotFound`.
async fn set_cancelled(tx: &mut Tx, dataset: i64, cancelled: bool) -> Result<()> {
    let found = sqlx::query("UPDATE datasets SET cancelled = $1 WHERE id = $2")
        .bind(i64::from(cancelled))
        .bind(dataset)
        .execute(&mut **tx)
        .await?
        .rows_affected();
    if found == 0 {
        return Err(StoreError::NotFound {
            what: "dataset",
            id: dataset,
        });
    }
    Ok(())
}

/// The image's waiting object jobs die with the scene, each carrying the scene's own error
/// (which names the file), so that a report of the objects says why.
async fn propagate_scene_death(
    tx: &mut Tx,
    dataset: i64,
    image_key: i64,
    now_ms: i64,
    scene_error: &str,
) -> Result<()> {
    sqlx::query(
        "UPDATE jobs SET state = 'failed', error_code = 'scene_failed', \
         error_message = $4, finished_ms = $1 \
         WHERE dataset_id = $2 AND image_key = $3 AND kind = 'object' AND state = 'blocked'",
    )
    .bind(now_ms)
    .bind(dataset)
    .bind(image_key)
    .bind(format!("the scene job of this image failed: {scene_error}"))
    .execute(&mut **tx)
    .await?;
    Ok(())
}

/// An object job found its scene's output missing: the scene job runs again (a
/// succeeded one goes back to the queue) and the image's object jobs that have not finished,
/// this one included, wait for it as they did at first. The object job gets one more
/// attempt (attempts keep their numbers): the scene was at fault, not the object.
async fn rerun_scene(
    tx: &mut Tx,
    job: i64,
    dataset: i64,
    image_key: i64,
    now_ms: i64,
) -> Result<FailOutcome> {
    sqlx::query(
        "UPDATE jobs SET state = 'available', run_at_ms = $1, result = NULL, outcome = NULL, \
         finished_ms = NULL, lease_token = NULL, lease_expires_ms = NULL \
         WHERE dataset_id = $2 AND image_key = $3 AND kind = 'scene' AND state = 'succeeded'",
    )
    .bind(now_ms)
    .bind(dataset)
    .bind(image_key)
    .execute(&mut **tx)
    .await?;
    sqlx::query(
        "UPDATE jobs SET state = 'blocked', run_at_ms = $1 WHERE dataset_id = $2 \
         AND image_key = $3 AND kind = 'object' AND state = 'available'",
    )
    .bind(now_ms)
    .bind(dataset)
    .bind(image_key)
    .execute(&mut **tx)
    .await?;
    sqlx::query(
        "UPDATE jobs SET state = 'blocked', run_at_ms = $1, max_attempts = max_attempts + 1, \
         lease_token = NULL, lease_expires_ms = NULL WHERE id = $2 AND state = 'running'",
    )
    .bind(now_ms)
    .bind(job)
    .execute(&mut **tx)
    .await?;
    Ok(FailOutcome::Retrying { run_at_ms: now_ms })
}

/// Records an attempt that did not succeed, from the job row while it still holds the
/// attempt's worker and start time. (A succeeded attempt is the job row itself: one write
/// less on the hot path.)
async fn record_attempt<'e, E: sqlx::Executor<'e, Database = sqlx::Any>>(
    executor: E,
    job: i64,
    outcome: &str,
    error: (&str, &str),
    now_ms: i64,
) -> Result<()> {
    sqlx::query(
        "INSERT INTO attempts (job_id, attempt, worker, started_ms, finished_ms, outcome, \
         error_code, error_message) SELECT id, attempt, COALESCE(worker, ''), \
         COALESCE(started_ms, $1), $1, $2, $3, $4 FROM jobs WHERE id = $5",
    )
    .bind(now_ms)
    .bind(outcome)
    .bind(error.0)
    .bind(error.1)
    .bind(job)
    .execute(executor)
    .await?;
    Ok(())
}

impl SqlStore {
    /// A batch of heartbeats in one transaction; an error of the database fails it whole.
    async fn heartbeats_in_one(
        &self,
        batch: &[Beat<'_>],
        lease_ms: i64,
        now_ms: i64,
    ) -> Result<Vec<Result<HeartbeatReply>>> {
        let expires = now_ms + lease_ms;
        let mut tx = self.begin_write().await?;
        if self.backend == Backend::Postgres {
            // Not waited to disk: a heartbeat a database crash loses only ends its lease
            // sooner (the job runs again, its late result refused), while waiting would
            // cost a WAL fsync for every batch of heartbeats.
            sqlx::query("SET LOCAL synchronous_commit = off")
                .execute(&mut *tx)
                .await?;
        }
        let mut replies = Vec::with_capacity(batch.len());
        for beat in batch {
            let extended = sqlx::query(
                "UPDATE jobs SET lease_expires_ms = $1 WHERE id = $2 AND lease_token = $3 \
                 AND state = 'running'",
            )
            .bind(expires)
            .bind(beat.job)
            .bind(beat.token)
            .execute(&mut *tx)
            .await?
            .rows_affected();
            if extended > 0 {
                replies.push(Ok(HeartbeatReply::Extended {
                    lease_expires_ms: expires,
                }));
                continue;
            }
            let state = sqlx::query("SELECT state FROM jobs WHERE id = $1 AND lease_token = $2")
                .bind(beat.job)
                .bind(beat.token)
                .fetch_optional(&mut *tx)
                .await?;
            replies.push(match state {
                Some(r) if r.try_get::<String, _>(0)? == "cancelled" => {
                    Ok(HeartbeatReply::Cancelled)
                }
                _ => Err(StoreError::LeaseLost { job: beat.job }),
            });
        }
        tx.commit().await?;
        Ok(replies)
    }

    /// A batch of completions in one transaction, with the stage times of those that
    /// succeeded; the results, and how many came after their lease. An error of the
    /// database fails it whole.
    async fn completions_in_one(
        &self,
        batch: &[Completion<'_>],
        now_ms: i64,
    ) -> Result<(Vec<Result<()>>, i64)> {
        let mut tx = self.begin_write().await?;
        let mut results = Vec::with_capacity(batch.len());
        let mut stale = 0;
        let mut stages: Vec<(i64, &str, f64)> = Vec::new();
        for one in batch {
            // One guarded statement; when a scene job succeeds, the schema's `jobs_unblock`
            // trigger makes its object jobs runnable in the same statement. The lease
            // token stays on the succeeded job, so that a complete retried after a lost
            // answer is recognised as the one already stored.
            let result = json_text(&one.success.result);
            let row = sqlx::query(
                "UPDATE jobs SET state = 'succeeded', result = $1, outcome = $2, \
                 finished_ms = $3, lease_expires_ms = NULL, score = $6 WHERE id = $4 \
                 AND lease_token = $5 AND state = 'running' RETURNING dataset_id",
            )
            .bind(&result)
            .bind(&one.success.outcome)
            .bind(now_ms)
            .bind(one.job)
            .bind(one.token)
            .bind(one.success.score)
            .fetch_optional(&mut *tx)
            .await?;
            if let Some(row) = row {
                let dataset: i64 = row.try_get(0)?;
                stages.extend(
                    one.success
                        .stage_ms
                        .iter()
                        .map(|(stage, ms)| (dataset, stage.as_str(), *ms)),
                );
                results.push(Ok(()));
                continue;
            }
            let stored = sqlx::query(
                "SELECT result, outcome FROM jobs WHERE id = $1 AND lease_token = $2 \
                 AND state = 'succeeded'",
            )
            .bind(one.job)
            .bind(one.token)
            .fetch_optional(&mut *tx)
            .await?;
            let same = match stored {
                Some(stored) => {
                    stored.try_get::<Option<String>, _>(0)?.as_deref() == Some(&result)
                        && stored.try_get::<Option<String>, _>(1)?.as_deref()
                            == Some(one.success.outcome.as_str())
                }
                None => false,
            };
            if same {
                results.push(Ok(()));
            } else {
                stale += 1;
                results.push(Err(StoreError::LeaseLost { job: one.job }));
            }
        }
        // Three parameters a row, within SQLite's 32,766 of a statement.
        for chunk in stages.chunks(1_000) {
            let rows: Vec<String> = (0..chunk.len())
                .map(|i| format!("({})", placeholders(i * 3 + 1, 3)))
                .collect();
            let text = format!(
                "INSERT INTO stage_times (dataset_id, stage, ms) VALUES {}",
                rows.join(", ")
            );
            let mut q = sqlx::query(sqlx::AssertSqlSafe(text));
            for (dataset, stage, ms) in chunk {
                q = q.bind(*dataset).bind(*stage).bind(*ms);
            }
            q.execute(&mut *tx).await?;
        }
        tx.commit().await?;
        Ok((results, stale))
    }
}

#[async_trait]
impl Queue for SqlStore {
    async fn create_dataset(&self, new: &NewDataset, now_ms: i64) -> Result<Created> {
        let mut tx = self.begin_write().await?;
        let existing = sqlx::query("SELECT id FROM datasets WHERE name = $1")
            .bind(&new.name)
            .fetch_optional(&mut *tx)
            .await?;
        if let Some(row) = existing {
            return Ok(Created {
                id: row.try_get(0)?,
                created: false,
            });
        }
        let id: i64 = sqlx::query(
            "INSERT INTO datasets (name, spec, cancelled, images_total, objects_total, created_ms) \
             VALUES ($1, $2, 0, $3, $4, $5) RETURNING id",
        )
        .bind(&new.name)
        .bind(json_text(&new.spec))
        .bind(new.images_total)
        .bind(new.objects_total)
        .bind(now_ms)
        .fetch_one(&mut *tx)
        .await?
        .try_get(0)?;
        for chunk in new.jobs.chunks(INSERT_BATCH) {
            let rows: Vec<String> = (0..chunk.len())
                .map(|i| format!("({})", placeholders(i * 9 + 1, 9)))
                .collect();
            let text = format!(
                "INSERT INTO jobs (dataset_id, kind, image_key, image_id, annotation_id, payload, \
                 state, max_attempts, run_at_ms) VALUES {}",
                rows.join(", ")
            );
            let mut q = sqlx::query(sqlx::AssertSqlSafe(text));
            for job in chunk {
                let state = if job.kind == JobKind::Object {
                    "blocked"
                } else {
                    "available"
                };
                q = q
                    .bind(id)
                    .bind(job.kind.as_str())
                    .bind(job.image_key)
                    .bind(job.image_id)
                    .bind(job.annotation_id)
                    .bind(job.payload.as_str())
                    .bind(state)
                    .bind(new.max_attempts)
                    .bind(now_ms);
            }
            q.execute(&mut *tx).await?;
        }
        for chunk in new.skipped.chunks(INSERT_BATCH) {
            let rows: Vec<String> = (0..chunk.len())
                .map(|i| format!("({})", placeholders(i * 5 + 1, 5)))
                .collect();
            let text = format!(
                "INSERT INTO skipped (dataset_id, image_id, annotation_id, code, detail) VALUES {}",
                rows.join(", ")
            );
            let mut q = sqlx::query(sqlx::AssertSqlSafe(text));
            for s in chunk {
                q = q
                    .bind(id)
                    .bind(s.image_id)
                    .bind(s.annotation_id)
                    .bind(s.code.clone())
                    .bind(json_text(&s.detail));
            }
            q.execute(&mut *tx).await?;
        }
        tx.commit().await?;
        Ok(Created { id, created: true })
    }

    async fn claim(&self, request: &ClaimRequest<'_>) -> Result<Vec<ClaimedJob>> {
        if request.max == 0 || request.kinds.is_empty() {
            return Ok(Vec::new());
        }
        let token = crate::new_token();
        let expires = request.now_ms + request.lease_ms;
        let lock = match self.backend {
            Backend::Postgres => " FOR UPDATE SKIP LOCKED",
            Backend::Sqlite => "",
        };
        // One statement, atomic on its own: no transaction round trips.
        let text = format!(
            "UPDATE jobs SET state = 'running', attempt = attempt + 1, lease_token = $1, \
             lease_expires_ms = $2, worker = $3, started_ms = $4 WHERE id IN (SELECT id FROM jobs \
             WHERE state = 'available' AND run_at_ms <= $4 AND kind IN ({}) \
             AND dataset_id NOT IN (SELECT id FROM datasets WHERE cancelled = 1) \
             ORDER BY run_at_ms, id LIMIT $5{lock}) \
             RETURNING id, dataset_id, kind, attempt, payload, image_key",
            placeholders(6, request.kinds.len())
        );
        let mut q = sqlx::query(sqlx::AssertSqlSafe(text))
            .bind(token.clone())
            .bind(expires)
            .bind(request.worker)
            .bind(request.now_ms)
            .bind(request.max as i64);
        for k in request.kinds {
            q = q.bind(k.as_str());
        }
        let rows = q.fetch_all(&self.pool).await?;
        let stale = self.touched.lock().map_or(true, |mut m| {
            let last = m.entry(request.worker.to_string()).or_insert(i64::MIN);
            let stale = request.now_ms.saturating_sub(*last) >= WORKER_TOUCH_MS;
            if stale {
                *last = request.now_ms;
            }
            stale
        });
        if stale {
            self.touch_worker(request.worker, request.now_ms).await?;
        }
        let mut jobs = Vec::with_capacity(rows.len());
        let mut images: BTreeMap<i64, Vec<i64>> = BTreeMap::new();
        for r in &rows {
            let kind = kind_of(r, "kind")?;
            let job = ClaimedJob {
                id: r.try_get("id")?,
                dataset_id: r.try_get("dataset_id")?,
                kind,
                attempt: r.try_get("attempt")?,
                lease_token: token.clone(),
                lease_expires_ms: expires,
                payload: parse_json("job payload", &r.try_get::<String, _>("payload")?)?,
                dataset_spec: serde_json::Value::Null,
                scene: None,
            };
            if kind == JobKind::Object {
                images
                    .entry(job.dataset_id)
                    .or_default()
                    .push(r.try_get("image_key")?);
            }
            jobs.push((job, r.try_get::<i64, _>("image_key")?));
        }
        let mut specs = BTreeMap::new();
        for d in jobs
            .iter()
            .map(|(j, _)| j.dataset_id)
            .collect::<BTreeSet<_>>()
        {
            specs.insert(d, self.spec(d).await?);
        }
        let mut scenes: BTreeMap<(i64, i64), serde_json::Value> = BTreeMap::new();
        for (dataset, keys) in images {
            let text = format!(
                "SELECT image_key, result FROM jobs WHERE dataset_id = $1 AND kind = 'scene' \
                 AND state = 'succeeded' AND image_key IN ({})",
                placeholders(2, keys.len())
            );
            let mut q = sqlx::query(sqlx::AssertSqlSafe(text)).bind(dataset);
            for k in &keys {
                q = q.bind(*k);
            }
            for r in q.fetch_all(&self.reads).await? {
                let result: Option<String> = r.try_get(1)?;
                if let Some(text) = result {
                    scenes.insert((dataset, r.try_get(0)?), parse_json("scene result", &text)?);
                }
            }
        }
        Ok(jobs
            .into_iter()
            .map(|(mut j, image_key)| {
                j.dataset_spec = specs.get(&j.dataset_id).cloned().unwrap_or_default();
                if j.kind == JobKind::Object {
                    j.scene = scenes.get(&(j.dataset_id, image_key)).cloned();
                }
                j
            })
            .collect())
    }

    async fn heartbeat_batch(
        &self,
        batch: &[Beat<'_>],
        lease_ms: i64,
        now_ms: i64,
    ) -> Vec<Result<HeartbeatReply>> {
        match self.heartbeats_in_one(batch, lease_ms, now_ms).await {
            Ok(replies) => replies,
            Err(e) if batch.len() == 1 => vec![Err(e)],
            Err(_) => {
                let mut replies = Vec::with_capacity(batch.len());
                for beat in batch {
                    replies.extend(self.heartbeat_batch(&[*beat], lease_ms, now_ms).await);
                }
                replies
            }
        }
    }

    async fn complete_batch(&self, batch: &[Completion<'_>], now_ms: i64) -> Vec<Result<()>> {
        match self.completions_in_one(batch, now_ms).await {
            Ok((results, stale)) => {
                // Counted after the commit, as `fail` counts: the counter is not worth a
                // batch's rollback.
                if stale > 0 {
                    if let Err(e) = self.bump_counter("stale_results", stale).await {
                        tracing::warn!("counting {stale} stale results: {e}");
                    }
                }
                results
            }
            Err(e) if batch.len() == 1 => vec![Err(e)],
            Err(_) => {
                let mut results = Vec::with_capacity(batch.len());
                for one in batch {
                    results.extend(self.complete_batch(&[*one], now_ms).await);
                }
                results
            }
        }
    }

    async fn fail(
        &self,
        job: i64,
        token: &str,
        failure: &ErrorDetail,
        policy: &RetryPolicy,
        now_ms: i64,
    ) -> Result<FailOutcome> {
        let mut tx = self.begin_write().await?;
        let row = sqlx::query(
            "SELECT attempt, max_attempts, kind, dataset_id, image_key FROM jobs \
             WHERE id = $1 AND lease_token = $2 AND state = 'running'",
        )
        .bind(job)
        .bind(token)
        .fetch_optional(&mut *tx)
        .await?;
        let Some(row) = row else {
            tx.rollback().await?;
            self.bump_counter("stale_results", 1).await?;
            return Err(StoreError::LeaseLost { job });
        };
        let attempt: i64 = row.try_get("attempt")?;
        let max_attempts: i64 = row.try_get("max_attempts")?;
        let kind = kind_of(&row, "kind")?;
        let dataset: i64 = row.try_get("dataset_id")?;
        let image_key: i64 = row.try_get("image_key")?;
        record_attempt(
            &mut *tx,
            job,
            "failed",
            (&failure.code, &failure.message),
            now_ms,
        )
        .await?;
        if kind == JobKind::Object && failure.code == crate::SCENE_OUTPUT_MISSING {
            let outcome = rerun_scene(&mut tx, job, dataset, image_key, now_ms).await?;
            tx.commit().await?;
            return Ok(outcome);
        }
        let outcome = if failure.transient && attempt < max_attempts {
            FailOutcome::Retrying {
                run_at_ms: now_ms + policy.delay_ms(attempt),
            }
        } else {
            FailOutcome::Dead
        };
        let (state, run_at, finished) = match outcome {
            FailOutcome::Retrying { run_at_ms } => ("available", run_at_ms, None),
            FailOutcome::Dead => ("failed", now_ms, Some(now_ms)),
        };
        sqlx::query(
            "UPDATE jobs SET state = $1, run_at_ms = $2, error_code = $3, error_message = $4, \
             finished_ms = $5, lease_token = NULL, lease_expires_ms = NULL \
             WHERE id = $6 AND lease_token = $7 AND state = 'running'",
        )
        .bind(state)
        .bind(run_at)
        .bind(&failure.code)
        .bind(&failure.message)
        .bind(finished)
        .bind(job)
        .bind(token)
        .execute(&mut *tx)
        .await?;
        if kind == JobKind::Scene && outcome == FailOutcome::Dead {
            let scene_error = format!("{}: {}", failure.code, failure.message);
            propagate_scene_death(&mut tx, dataset, image_key, now_ms, &scene_error).await?;
        }
        tx.commit().await?;
        Ok(outcome)
    }

    async fn reap_expired(&self, policy: &RetryPolicy, now_ms: i64) -> Result<i64> {
        let mut tx = self.begin_write().await?;
        let rows = sqlx::query(
            "SELECT id, attempt, max_attempts, kind, dataset_id, image_key FROM jobs \
             WHERE state = 'running' AND lease_expires_ms < $1 ORDER BY id LIMIT 1000",
        )
        .bind(now_ms)
        .fetch_all(&mut *tx)
        .await?;
        let mut reaped = 0;
        for r in &rows {
            let id: i64 = r.try_get("id")?;
            let attempt: i64 = r.try_get("attempt")?;
            let retry = attempt < r.try_get::<i64, _>("max_attempts")?;
            let (state, run_at) = if retry {
                ("available", now_ms + policy.delay_ms(attempt))
            } else {
                ("failed", now_ms)
            };
            // Guarded again: a heartbeat may have extended the lease since the select.
            let still_expired = sqlx::query(
                "SELECT 1 FROM jobs WHERE id = $1 AND state = 'running' AND lease_expires_ms < $2",
            )
            .bind(id)
            .bind(now_ms)
            .fetch_optional(&mut *tx)
            .await?;
            if still_expired.is_none() {
                continue;
            }
            record_attempt(
                &mut *tx,
                id,
                "lease_expired",
                ("lease_expired", "the worker stopped heartbeating"),
                now_ms,
            )
            .await?;
            let done = sqlx::query(
                "UPDATE jobs SET state = $1, run_at_ms = $2, lease_token = NULL, \
                 lease_expires_ms = NULL, error_code = 'lease_expired', \
                 error_message = 'the worker stopped heartbeating', \
                 finished_ms = $3 WHERE id = $4 AND state = 'running' AND lease_expires_ms < $5",
            )
            .bind(state)
            .bind(run_at)
            .bind((!retry).then_some(now_ms))
            .bind(id)
            .bind(now_ms)
            .execute(&mut *tx)
            .await?
            .rows_affected();
            if done == 0 {
                continue;
            }
            reaped += 1;
            if !retry && kind_of(r, "kind")? == JobKind::Scene {
                let dataset: i64 = r.try_get("dataset_id")?;
                let image_key: i64 = r.try_get("image_key")?;
                propagate_scene_death(
                    &mut tx,
                    dataset,
                    image_key,
                    now_ms,
                    "lease_expired: its lease ran out on the last attempt",
                )
                .await?;
            }
        }
        if reaped > 0 {
            sqlx::query("UPDATE counters SET value = value + $1 WHERE name = 'lease_expiries'")
                .bind(reaped)
                .execute(&mut *tx)
                .await?;
        }
        tx.commit().await?;
        Ok(reaped)
    }

    async fn retry_failed(
        &self,
        dataset: i64,
        code: Option<&str>,
        extra_attempts: i64,
        now_ms: i64,
    ) -> Result<i64> {
        let mut tx = self.begin_write().await?;
        // A cancelled dataset's dead jobs stay dead until the dataset is resumed.
        let cancelled = sqlx::query("SELECT cancelled FROM datasets WHERE id = $1")
            .bind(dataset)
            .fetch_optional(&mut *tx)
            .await?;
        match cancelled {
            None => {
                return Err(StoreError::NotFound {
                    what: "dataset",
                    id: dataset,
                })
            }
            Some(r) if r.try_get::<i64, _>(0)? != 0 => {
                return Err(StoreError::Cancelled { dataset });
            }
            Some(_) => {}
        }
        let reset = "max_attempts = attempt + $1, run_at_ms = $2, error_code = NULL, \
                     error_message = NULL, finished_ms = NULL";
        // Object jobs wait for a scene that has not succeeded; the rest run.
        let state = "CASE WHEN kind = 'object' AND NOT EXISTS (SELECT 1 FROM jobs s \
                     WHERE s.dataset_id = jobs.dataset_id AND s.image_key = jobs.image_key \
                     AND s.kind = 'scene' AND s.state = 'succeeded') THEN 'blocked' \
                     ELSE 'available' END";
        let chosen = sqlx::query(sqlx::AssertSqlSafe(format!(
            "UPDATE jobs SET state = {state}, {reset} WHERE dataset_id = $3 AND state = 'failed' \
             AND (CAST($4 AS TEXT) IS NULL OR error_code = $4)"
        )))
        .bind(extra_attempts)
        .bind(now_ms)
        .bind(dataset)
        .bind(code)
        .execute(&mut *tx)
        .await?
        .rows_affected();
        // A retried object job whose scene is dead brings the scene back with it, and a
        // retried scene brings back the object jobs its death ended.
        let mut follow = 0;
        for (new_state, which) in [
            (
                "available",
                "kind = 'scene' AND EXISTS (SELECT 1 FROM jobs o \
                 WHERE o.dataset_id = jobs.dataset_id AND o.image_key = jobs.image_key \
                 AND o.kind = 'object' AND o.state = 'blocked')",
            ),
            (
                "blocked",
                "kind = 'object' AND error_code = 'scene_failed' AND EXISTS (SELECT 1 FROM jobs s \
                 WHERE s.dataset_id = jobs.dataset_id AND s.image_key = jobs.image_key \
                 AND s.kind = 'scene' AND s.state IN ('available', 'running'))",
            ),
        ] {
            follow += sqlx::query(sqlx::AssertSqlSafe(format!(
                "UPDATE jobs SET state = '{new_state}', {reset} WHERE dataset_id = $3 \
                 AND state = 'failed' AND {which}"
            )))
            .bind(extra_attempts)
            .bind(now_ms)
            .bind(dataset)
            .execute(&mut *tx)
            .await?
            .rows_affected();
        }
        tx.commit().await?;
        Ok((chosen + follow) as i64)
    }

    async fn cancel(&self, dataset: i64) -> Result<i64> {
        let mut tx = self.begin_write().await?;
        set_cancelled(&mut tx, dataset, true).await?;
        let n = sqlx::query(
            "UPDATE jobs SET state = 'cancelled' WHERE dataset_id = $1 \
             AND state IN ('blocked', 'available', 'running')",
        )
        .bind(dataset)
        .execute(&mut *tx)
        .await?
        .rows_affected();
        tx.commit().await?;
        Ok(n as i64)
    }

    async fn resume(&self, dataset: i64, now_ms: i64) -> Result<i64> {
        let mut tx = self.begin_write().await?;
        set_cancelled(&mut tx, dataset, false).await?;
        // Scenes first, so that an object job waits only for a scene that has not succeeded.
        let mut n = 0;
        for (kind, state) in [
            ("scene", "'available'"),
            (
                "object",
                "CASE WHEN EXISTS (SELECT 1 FROM jobs s WHERE s.dataset_id = jobs.dataset_id \
                 AND s.image_key = jobs.image_key AND s.kind = 'scene' \
                 AND s.state = 'succeeded') THEN 'available' ELSE 'blocked' END",
            ),
            ("noop", "'available'"),
        ] {
            n += sqlx::query(sqlx::AssertSqlSafe(format!(
                "UPDATE jobs SET state = {state}, run_at_ms = $1, lease_token = NULL, \
                 lease_expires_ms = NULL WHERE dataset_id = $2 AND kind = '{kind}' \
                 AND state = 'cancelled'"
            )))
            .bind(now_ms)
            .bind(dataset)
            .execute(&mut *tx)
            .await?
            .rows_affected();
        }
        tx.commit().await?;
        Ok(n as i64)
    }

    async fn release_all_running(&self, now_ms: i64) -> Result<i64> {
        let mut tx = self.begin_write().await?;
        sqlx::query(
            "INSERT INTO attempts (job_id, attempt, worker, started_ms, finished_ms, outcome, \
             error_code, error_message) SELECT id, attempt, COALESCE(worker, ''), \
             COALESCE(started_ms, $1), $1, 'abandoned', 'abandoned', \
             'the process that ran it stopped' FROM jobs WHERE state = 'running'",
        )
        .bind(now_ms)
        .execute(&mut *tx)
        .await?;
        let n = sqlx::query(
            "UPDATE jobs SET state = 'available', run_at_ms = $1, lease_token = NULL, \
             lease_expires_ms = NULL WHERE state = 'running'",
        )
        .bind(now_ms)
        .execute(&mut *tx)
        .await?
        .rows_affected();
        tx.commit().await?;
        Ok(n as i64)
    }

    async fn touch_worker(&self, worker: &str, now_ms: i64) -> Result<()> {
        sqlx::query(
            "INSERT INTO workers (id, started_ms, last_seen_ms) VALUES ($1, $2, $2) \
             ON CONFLICT (id) DO UPDATE SET last_seen_ms = excluded.last_seen_ms",
        )
        .bind(worker)
        .bind(now_ms)
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    async fn ping(&self) -> Result<()> {
        sqlx::query("SELECT 1").fetch_one(&self.reads).await?;
        // Ready means taking writes, so the probe writes. Its connection is closed rather
        // than returned when the write fails: a connection spoilt while the store could not
        // be written (SQLite's, after a read-only or failing file; PostgreSQL's session
        // opened read-only) is replaced by a fresh one, and the store recovers by itself.
        let mut conn = self.pool.acquire().await?;
        let wrote = sqlx::query(
            "INSERT INTO counters (name, value) VALUES ('readiness_probes', 1) \
             ON CONFLICT (name) DO UPDATE SET value = counters.value + 1",
        )
        .execute(&mut *conn)
        .await;
        let spoil = || {
            if let Ok(mut t) = self.spoilt_at.lock() {
                *t = Some(std::time::Instant::now());
            }
        };
        if let Err(e) = wrote {
            conn.close_on_drop();
            spoil();
            self.probe_failed
                .store(true, std::sync::atomic::Ordering::Relaxed);
            return Err(e.into());
        }
        // Back after a failure: a connection opened while writes were refused but not yet
        // tried by a probe (a PostgreSQL session read-only by default) would fail the next
        // request that draws it, so every connection older than this moment is replaced.
        if self
            .probe_failed
            .swap(false, std::sync::atomic::Ordering::Relaxed)
        {
            spoil();
        }
        Ok(())
    }
}
