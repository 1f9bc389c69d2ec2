//! What the API reports: datasets, progress counts, failures, results pages for the
//! export, workers, counters. Read-only: every query here goes to the read pool.

use async_trait::async_trait;
use sqlx::Row;

use super::*;
use crate::{
    Attempt, DatasetCounts, DatasetRow, FailedJob, JobKind, JobState, Reports, Result, ResultRow,
    SkippedObject, Snapshot, WorkerRow,
};

#[async_trait]
impl Reports for SqlStore {
    async fn dataset(&self, id: i64) -> Result<DatasetRow> {
        let text = format!("SELECT {DATASET_COLUMNS} FROM datasets WHERE id = $1");
        let row = sqlx::query(sqlx::AssertSqlSafe(text))
            .bind(id)
            .fetch_optional(&self.reads)
            .await?
            .ok_or(StoreError::NotFound {
                what: "dataset",
                id,
            })?;
        dataset_row(&row)
    }

    async fn datasets(&self) -> Result<Vec<DatasetRow>> {
        let text = format!("SELECT {DATASET_COLUMNS} FROM datasets ORDER BY id");
        sqlx::query(sqlx::AssertSqlSafe(text))
            .fetch_all(&self.reads)
            .await?
            .iter()
            .map(dataset_row)
            .collect()
    }

    async fn dataset_named(&self, name: &str) -> Result<Option<DatasetRow>> {
        let text = format!("SELECT {DATASET_COLUMNS} FROM datasets WHERE name = $1");
        sqlx::query(sqlx::AssertSqlSafe(text))
            .bind(name)
            .fetch_optional(&self.reads)
            .await?
            .as_ref()
            .map(dataset_row)
            .transpose()
    }

    async fn dataset_counts(
        &self,
        id: i64,
        since_ms: i64,
        stage_samples: i64,
    ) -> Result<DatasetCounts> {
        let mut counts = DatasetCounts::default();
        for r in sqlx::query(
            "SELECT kind, state, COUNT(*) AS n FROM jobs WHERE dataset_id = $1 \
             GROUP BY kind, state ORDER BY kind, state",
        )
        .bind(id)
        .fetch_all(&self.reads)
        .await?
        {
            counts.jobs.push((
                kind_of(&r, "kind")?,
                state_of(&r, "state")?,
                r.try_get("n")?,
            ));
        }
        let grouped = |sql: &'static str| {
            let pool = &self.reads;
            async move {
                sqlx::query(sql)
                    .bind(id)
                    .fetch_all(pool)
                    .await
                    .map_err(StoreError::from)
                    .and_then(|rows| pairs(&rows))
            }
        };
        counts.skipped = grouped(
            "SELECT code, COUNT(*) FROM skipped WHERE dataset_id = $1 GROUP BY code ORDER BY code",
        )
        .await?;
        counts.failed = grouped(
            "SELECT COALESCE(error_code, 'unknown'), COUNT(*) FROM jobs \
             WHERE dataset_id = $1 AND state = 'failed' GROUP BY error_code ORDER BY 1",
        )
        .await?;
        counts.object_outcomes = grouped(
            "SELECT COALESCE(outcome, 'unknown'), COUNT(*) FROM jobs WHERE dataset_id = $1 \
             AND kind = 'object' AND state = 'succeeded' GROUP BY outcome ORDER BY 1",
        )
        .await?;
        counts.succeeded_since = sqlx::query(
            "SELECT COUNT(*) FROM jobs WHERE dataset_id = $1 AND state = 'succeeded' \
             AND finished_ms >= $2",
        )
        .bind(id)
        .bind(since_ms)
        .fetch_one(&self.reads)
        .await?
        .try_get(0)?;
        counts.stage_ms = sqlx::query(
            "SELECT stage, ms FROM stage_times WHERE dataset_id = $1 ORDER BY id DESC LIMIT $2",
        )
        .bind(id)
        .bind(stage_samples)
        .fetch_all(&self.reads)
        .await
        .map_err(StoreError::from)
        .and_then(|rows| pairs(&rows))?;
        Ok(counts)
    }

    async fn failures(&self, dataset: i64, limit: i64) -> Result<Vec<FailedJob>> {
        let rows = sqlx::query(
            "SELECT id, kind, image_key, image_id, annotation_id, error_code, error_message FROM jobs \
             WHERE dataset_id = $1 AND state = 'failed' ORDER BY id LIMIT $2",
        )
        .bind(dataset)
        .bind(limit)
        .fetch_all(&self.reads)
        .await?;
        let mut out = Vec::with_capacity(rows.len());
        for r in &rows {
            let id: i64 = r.try_get("id")?;
            let attempts = sqlx::query(
                "SELECT attempt, worker, started_ms, finished_ms, outcome, error_code, \
                 error_message FROM attempts WHERE job_id = $1 ORDER BY attempt",
            )
            .bind(id)
            .fetch_all(&self.reads)
            .await?
            .iter()
            .map(|a| {
                Ok(Attempt {
                    attempt: a.try_get("attempt")?,
                    worker: a.try_get("worker")?,
                    started_ms: a.try_get("started_ms")?,
                    finished_ms: a.try_get("finished_ms")?,
                    outcome: a.try_get("outcome")?,
                    error_code: a.try_get("error_code")?,
                    error_message: a.try_get("error_message")?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
            out.push(FailedJob {
                id,
                kind: kind_of(r, "kind")?,
                image_key: r.try_get("image_key")?,
                image_id: r.try_get("image_id")?,
                annotation_id: r.try_get("annotation_id")?,
                code: r
                    .try_get::<Option<String>, _>("error_code")?
                    .unwrap_or_default(),
                message: r
                    .try_get::<Option<String>, _>("error_message")?
                    .unwrap_or_default(),
                attempts,
            });
        }
        Ok(out)
    }

    async fn skipped(&self, dataset: i64) -> Result<Vec<SkippedObject>> {
        sqlx::query(
            "SELECT image_id, annotation_id, code, detail FROM skipped WHERE dataset_id = $1 \
             ORDER BY annotation_id",
        )
        .bind(dataset)
        .fetch_all(&self.reads)
        .await?
        .iter()
        .map(|r| {
            Ok(SkippedObject {
                image_id: r.try_get(0)?,
                annotation_id: r.try_get(1)?,
                code: r.try_get(2)?,
                detail: parse_json("skip detail", &r.try_get::<String, _>(3)?)?,
            })
        })
        .collect()
    }

    async fn results_page(
        &self,
        dataset: i64,
        kind: JobKind,
        after: i64,
        limit: i64,
    ) -> Result<Vec<ResultRow>> {
        results_page(&self.reads, dataset, kind, after, limit).await
    }

    async fn snapshot(&self) -> Result<Box<dyn Snapshot>> {
        let tx = match self.backend {
            // The snapshot is the transaction's first statement's: every page after it
            // sees the same committed jobs.
            Backend::Postgres => {
                self.reads
                    .begin_with("BEGIN ISOLATION LEVEL REPEATABLE READ READ ONLY")
                    .await?
            }
            // A WAL read transaction sees the database as of its first read.
            Backend::Sqlite => self.reads.begin().await?,
        };
        Ok(Box::new(SqlSnapshot { tx }))
    }

    async fn finished_per_minute(&self, dataset: i64, since_ms: i64) -> Result<Vec<(i64, i64)>> {
        sqlx::query(
            "SELECT (finished_ms / 60000) * 60000 AS minute, COUNT(*) FROM jobs \
             WHERE dataset_id = $1 AND state = 'succeeded' AND finished_ms >= $2 \
             GROUP BY minute ORDER BY minute",
        )
        .bind(dataset)
        .bind(since_ms)
        .fetch_all(&self.reads)
        .await
        .map_err(StoreError::from)
        .and_then(|rows| pairs(&rows))
    }

    async fn lowest_scores(&self, dataset: i64, limit: i64) -> Result<Vec<ResultRow>> {
        let text = format!(
            "SELECT {RESULT_COLUMNS} FROM jobs WHERE dataset_id = $1 AND kind = 'object' \
             AND state = 'succeeded' AND outcome = 'box' AND score IS NOT NULL \
             ORDER BY score, id LIMIT $2"
        );
        sqlx::query(sqlx::AssertSqlSafe(text))
            .bind(dataset)
            .bind(limit)
            .fetch_all(&self.reads)
            .await?
            .iter()
            .map(result_row)
            .collect()
    }

    async fn image_results(&self, dataset: i64, image_id: i64) -> Result<Vec<ResultRow>> {
        let text = format!(
            "SELECT {RESULT_COLUMNS} FROM jobs WHERE dataset_id = $1 AND image_id = $2 \
             AND state = 'succeeded' AND kind IN ('scene', 'object') ORDER BY id"
        );
        sqlx::query(sqlx::AssertSqlSafe(text))
            .bind(dataset)
            .bind(image_id)
            .fetch_all(&self.reads)
            .await?
            .iter()
            .map(result_row)
            .collect()
    }

    async fn running_by_worker(&self) -> Result<Vec<(String, i64)>> {
        sqlx::query(
            "SELECT worker, COUNT(*) FROM jobs WHERE state = 'running' AND worker IS NOT NULL \
             GROUP BY worker ORDER BY worker",
        )
        .fetch_all(&self.reads)
        .await
        .map_err(StoreError::from)
        .and_then(|rows| pairs(&rows))
    }

    async fn workers(&self) -> Result<Vec<WorkerRow>> {
        sqlx::query("SELECT id, started_ms, last_seen_ms FROM workers ORDER BY id")
            .fetch_all(&self.reads)
            .await?
            .iter()
            .map(|r| {
                Ok(WorkerRow {
                    id: r.try_get(0)?,
                    started_ms: r.try_get(1)?,
                    last_seen_ms: r.try_get(2)?,
                })
            })
            .collect()
    }

    async fn job_counts(&self) -> Result<Vec<(JobKind, JobState, i64)>> {
        sqlx::query(
            "SELECT kind, state, COUNT(*) FROM jobs GROUP BY kind, state ORDER BY kind, state",
        )
        .fetch_all(&self.reads)
        .await?
        .iter()
        .map(|r| Ok((kind_of(r, "kind")?, state_of(r, "state")?, r.try_get(2)?)))
        .collect()
    }

    async fn wal_syncs(&self) -> Result<Option<i64>> {
        match self.backend {
            Backend::Sqlite => Ok(None),
            Backend::Postgres => {
                let row = sqlx::query("SELECT wal_sync FROM pg_stat_wal")
                    .fetch_one(&self.reads)
                    .await?;
                Ok(Some(row.try_get(0)?))
            }
        }
    }

    async fn counters(&self) -> Result<Vec<(String, i64)>> {
        let mut out: Vec<(String, i64)> =
            sqlx::query("SELECT name, value FROM counters ORDER BY name")
                .fetch_all(&self.reads)
                .await?
                .iter()
                .map(|r| Ok((r.try_get(0)?, r.try_get(1)?)))
                .collect::<Result<_>>()?;
        let attempts: i64 =
            sqlx::query("SELECT CAST(COALESCE(SUM(attempt), 0) AS BIGINT) FROM jobs")
                .fetch_one(&self.reads)
                .await?
                .try_get(0)?;
        out.push(("attempts".to_string(), attempts));
        Ok(out)
    }

    async fn recent_stage_ms(&self, limit: i64) -> Result<Vec<(String, f64)>> {
        sqlx::query("SELECT stage, ms FROM stage_times ORDER BY id DESC LIMIT $1")
            .bind(limit)
            .fetch_all(&self.reads)
            .await
            .map_err(StoreError::from)
            .and_then(|rows| pairs(&rows))
    }
}

/// Succeeded jobs of `kind` with id > `after`, in id order.
async fn results_page<'e, E: sqlx::Executor<'e, Database = sqlx::Any>>(
    executor: E,
    dataset: i64,
    kind: JobKind,
    after: i64,
    limit: i64,
) -> Result<Vec<ResultRow>> {
    let text = format!(
        "SELECT {RESULT_COLUMNS} FROM jobs WHERE dataset_id = $1 AND kind = $2 \
         AND state = 'succeeded' AND id > $3 ORDER BY id LIMIT $4"
    );
    sqlx::query(sqlx::AssertSqlSafe(text))
        .bind(dataset)
        .bind(kind.as_str())
        .bind(after)
        .bind(limit)
        .fetch_all(executor)
        .await?
        .iter()
        .map(result_row)
        .collect()
}

/// One read transaction, held for a long read; rolled back (it wrote nothing) when dropped.
struct SqlSnapshot {
    tx: sqlx::Transaction<'static, sqlx::Any>,
}

#[async_trait]
impl Snapshot for SqlSnapshot {
    async fn results_page(
        &mut self,
        dataset: i64,
        kind: JobKind,
        after: i64,
        limit: i64,
    ) -> Result<Vec<ResultRow>> {
        results_page(&mut *self.tx, dataset, kind, after, limit).await
    }
}
