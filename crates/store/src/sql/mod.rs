//! [`crate::Store`] on SQLite and PostgreSQL through sqlx's runtime-chosen `Any` driver
//! with runtime (not compile-time checked) queries. This module sets the store up
//! (connections, pragmas, migrations) and holds the row helpers; `queue` is the job
//! lifecycle, `reports` the read-only side. The SQL is shared; where the dialects
//! differ (claiming with `FOR UPDATE SKIP LOCKED`, write transactions, start-up pragmas,
//! the migration lock) [`Backend`] picks the text.
//!
//! SQLite write transactions start with `BEGIN IMMEDIATE`: a deferred transaction that
//! reads and then writes fails with SQLITE_BUSY, without waiting, when another writer
//! committed in between.

use std::collections::{BTreeMap, BTreeSet};

use sqlx::any::{AnyPoolOptions, AnyRow};
use sqlx::{AnyPool, Executor, Row};

use crate::{DatasetRow, JobKind, JobState, Result, ResultRow, StoreError};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    Sqlite,
    Postgres,
}

const MIGRATIONS_SQLITE: &[(i64, &str)] = &[
    (
        1,
        include_str!("../../../../migrations/sqlite/0001_init.sql"),
    ),
    (
        2,
        include_str!("../../../../migrations/sqlite/0002_job_checks.sql"),
    ),
    (
        3,
        include_str!("../../../../migrations/sqlite/0003_review.sql"),
    ),
    (
        4,
        include_str!("../../../../migrations/sqlite/0004_review_unsure.sql"),
    ),
];
const MIGRATIONS_POSTGRES: &[(i64, &str)] = &[
    (
        1,
        include_str!("../../../../migrations/postgres/0001_init.sql"),
    ),
    (
        2,
        include_str!("../../../../migrations/postgres/0002_job_checks.sql"),
    ),
    (
        3,
        include_str!("../../../../migrations/postgres/0003_review.sql"),
    ),
    (
        4,
        include_str!("../../../../migrations/postgres/0004_review_unsure.sql"),
    ),
];

pub struct SqlStore {
    /// Every write goes through this pool (one connection on SQLite).
    pool: AnyPool,
    /// Reads: on SQLite a separate pool, so reports and exports never queue behind the
    /// writer; on PostgreSQL the same pool.
    reads: AnyPool,
    backend: Backend,
    /// Dataset specs never change once created, so claims need not read them again.
    specs: std::sync::Mutex<BTreeMap<i64, serde_json::Value>>,
    /// When this process last wrote each worker's `last_seen_ms`: claims refresh it at
    /// most every [`WORKER_TOUCH_MS`], a write less on most claims.
    touched: std::sync::Mutex<BTreeMap<String, i64>>,
    /// When the readiness probe last failed to write: write connections opened before it
    /// are closed on their next acquire instead of used.
    spoilt_at: std::sync::Arc<std::sync::Mutex<Option<std::time::Instant>>>,
    /// The last readiness write failed: the next one that succeeds retires every
    /// connection opened before it (some may have opened while writes were refused).
    probe_failed: std::sync::atomic::AtomicBool,
}

type Tx = sqlx::Transaction<'static, sqlx::Any>;

fn json_text(v: &serde_json::Value) -> String {
    v.to_string()
}

fn parse_json(what: &'static str, text: &str) -> Result<serde_json::Value> {
    serde_json::from_str(text).map_err(|e| StoreError::Corrupt {
        what,
        message: e.to_string(),
    })
}

/// The first two columns of each row.
fn pairs<A, B>(rows: &[AnyRow]) -> Result<Vec<(A, B)>>
where
    A: for<'r> sqlx::Decode<'r, sqlx::Any> + sqlx::Type<sqlx::Any>,
    B: for<'r> sqlx::Decode<'r, sqlx::Any> + sqlx::Type<sqlx::Any>,
{
    rows.iter()
        .map(|r| Ok((r.try_get(0)?, r.try_get(1)?)))
        .collect()
}

fn state_of(row: &AnyRow, column: &str) -> Result<JobState> {
    let text: String = row.try_get(column)?;
    JobState::parse(&text).ok_or(StoreError::Corrupt {
        what: "job state",
        message: text,
    })
}

fn kind_of(row: &AnyRow, column: &str) -> Result<JobKind> {
    let text: String = row.try_get(column)?;
    JobKind::parse(&text).ok_or(StoreError::Corrupt {
        what: "job kind",
        message: text,
    })
}

/// `$first, $first+1, ...`: placeholders for an `IN (...)` list.
fn placeholders(first: usize, n: usize) -> String {
    (first..first + n)
        .map(|i| format!("${i}"))
        .collect::<Vec<_>>()
        .join(", ")
}

impl SqlStore {
    /// Connects to `sqlite://FILE` (created if missing) or `postgres://...` and applies the
    /// migrations not yet applied.
    pub async fn connect(url: &str) -> Result<Self> {
        sqlx::any::install_default_drivers();
        let (backend, url) = if let Some(rest) = url.strip_prefix("sqlite://") {
            let with_mode = if rest.contains('?') {
                format!("sqlite://{rest}")
            } else {
                format!("sqlite://{rest}?mode=rwc")
            };
            (Backend::Sqlite, with_mode)
        } else if url.starts_with("postgres://") || url.starts_with("postgresql://") {
            (Backend::Postgres, url.to_string())
        } else {
            return Err(StoreError::BadUrl(crate::redact_url(url)));
        };
        let options = AnyPoolOptions::new()
            // SQLite has one writer at a time; several connections contending for it
            // wait in SQLite's sleeping busy handler, while one connection queues in the
            // pool without sleeping (queue benchmark, same code otherwise: 4 connections
            // 1,140 lifecycles/s, 1 connection 1,440).
            .max_connections(match backend {
                Backend::Sqlite => 1,
                Backend::Postgres => 16,
            })
            // With the server away, sqlx keeps trying to connect until this passes: a
            // request fails fast with a transient error instead of hanging 30 s (sqlx's
            // default). SQLite's single writer queues longer under load, so it keeps that.
            .acquire_timeout(match backend {
                Backend::Sqlite => std::time::Duration::from_secs(30),
                Backend::Postgres => POSTGRES_ACQUIRE_TIMEOUT,
            })
            .after_connect(move |conn, _| {
                Box::pin(async move {
                    if backend == Backend::Sqlite {
                        // WAL lets readers run beside the writer; NORMAL syncs at
                        // checkpoints, durable against process crashes (not power loss).
                        conn.execute(
                            "PRAGMA journal_mode = WAL; PRAGMA synchronous = NORMAL; \
                             PRAGMA busy_timeout = 30000; PRAGMA foreign_keys = ON;",
                        )
                        .await?;
                    }
                    Ok(())
                })
            });
        // A connection older than the last failed write probe may be one of those the
        // failure spoilt (a PostgreSQL session opened read-only keeps its default): it is
        // closed on acquire, and the pool opens a fresh one.
        let spoilt_at = std::sync::Arc::new(std::sync::Mutex::new(None::<std::time::Instant>));
        let seen = spoilt_at.clone();
        let pool = options
            .clone()
            .before_acquire(move |_, meta| {
                let fresh = seen
                    .lock()
                    .ok()
                    .and_then(|t| *t)
                    .is_none_or(|t| meta.age < t.elapsed());
                Box::pin(async move { Ok(fresh) })
            })
            .connect(&url)
            .await?;
        let reads = match backend {
            Backend::Sqlite => options.max_connections(4).connect(&url).await?,
            Backend::Postgres => pool.clone(),
        };
        let store = Self {
            pool,
            reads,
            backend,
            specs: std::sync::Mutex::new(BTreeMap::new()),
            touched: std::sync::Mutex::new(BTreeMap::new()),
            spoilt_at,
            probe_failed: std::sync::atomic::AtomicBool::new(false),
        };
        store.migrate().await?;
        Ok(store)
    }

    pub fn backend(&self) -> Backend {
        self.backend
    }

    async fn begin_write(&self) -> Result<Tx> {
        Ok(match self.backend {
            Backend::Sqlite => self.pool.begin_with("BEGIN IMMEDIATE").await?,
            Backend::Postgres => self.pool.begin().await?,
        })
    }

    async fn migrate(&self) -> Result<()> {
        match self.backend {
            Backend::Postgres => self.migrate_in(self.begin_write().await?).await,
            Backend::Sqlite => {
                // A migration that rebuilds a table (SQLite cannot add a CHECK otherwise)
                // drops it while other tables refer to it: SQLite's documented way is with
                // foreign keys off, outside the transaction, and checked before commit.
                let mut conn = self.pool.acquire().await?;
                conn.execute("PRAGMA foreign_keys = OFF").await?;
                let tx = sqlx::Connection::begin_with(&mut *conn, "BEGIN IMMEDIATE").await?;
                let migrated = self.migrate_in(tx).await;
                let restored = conn.execute("PRAGMA foreign_keys = ON").await;
                if restored.is_err() {
                    // Never hand the pool a connection without its foreign keys.
                    conn.close_on_drop();
                }
                migrated?;
                restored?;
                Ok(())
            }
        }
    }

    /// Applies the migrations not yet applied, in one transaction.
    async fn migrate_in<'c>(&self, mut tx: sqlx::Transaction<'c, sqlx::Any>) -> Result<()> {
        if self.backend == Backend::Postgres {
            // Several coordinators may start at once; one applies, the others wait.
            tx.execute("SELECT pg_advisory_xact_lock(74263001)").await?;
        }
        tx.execute("CREATE TABLE IF NOT EXISTS la3d_migrations (version BIGINT PRIMARY KEY)")
            .await?;
        let applied: BTreeSet<i64> = sqlx::query("SELECT version FROM la3d_migrations")
            .fetch_all(&mut *tx)
            .await?
            .iter()
            .map(|r| r.try_get::<i64, _>(0))
            .collect::<std::result::Result<_, _>>()?;
        let all = match self.backend {
            Backend::Sqlite => MIGRATIONS_SQLITE,
            Backend::Postgres => MIGRATIONS_POSTGRES,
        };
        for (version, text) in all {
            if applied.contains(version) {
                continue;
            }
            sqlx::raw_sql(sqlx::AssertSqlSafe(*text))
                .execute(&mut *tx)
                .await?;
            sqlx::query("INSERT INTO la3d_migrations (version) VALUES ($1)")
                .bind(*version)
                .execute(&mut *tx)
                .await?;
        }
        if self.backend == Backend::Sqlite {
            let broken = sqlx::query("PRAGMA foreign_key_check")
                .fetch_all(&mut *tx)
                .await?;
            if !broken.is_empty() {
                return Err(StoreError::Corrupt {
                    what: "schema",
                    message: format!(
                        "{} rows refer to rows that do not exist after the migrations",
                        broken.len()
                    ),
                });
            }
        }
        tx.commit().await?;
        Ok(())
    }

    async fn spec(&self, dataset: i64) -> Result<serde_json::Value> {
        if let Some(v) = self
            .specs
            .lock()
            .ok()
            .and_then(|m| m.get(&dataset).cloned())
        {
            return Ok(v);
        }
        let row = sqlx::query("SELECT spec FROM datasets WHERE id = $1")
            .bind(dataset)
            .fetch_one(&self.reads)
            .await?;
        let spec = parse_json("dataset spec", &row.try_get::<String, _>(0)?)?;
        if let Ok(mut m) = self.specs.lock() {
            m.insert(dataset, spec.clone());
        }
        Ok(spec)
    }

    async fn bump_counter(&self, name: &str, by: i64) -> Result<()> {
        sqlx::query("UPDATE counters SET value = value + $1 WHERE name = $2")
            .bind(by)
            .bind(name)
            .execute(&self.pool)
            .await?;
        Ok(())
    }
}

/// How long a PostgreSQL request waits for a connection before it fails as transient.
pub const POSTGRES_ACQUIRE_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(3);

fn dataset_row(r: &AnyRow) -> Result<DatasetRow> {
    Ok(DatasetRow {
        id: r.try_get("id")?,
        name: r.try_get("name")?,
        spec: parse_json("dataset spec", &r.try_get::<String, _>("spec")?)?,
        cancelled: r.try_get::<i64, _>("cancelled")? != 0,
        images_total: r.try_get("images_total")?,
        objects_total: r.try_get("objects_total")?,
        created_ms: r.try_get("created_ms")?,
    })
}

const RESULT_COLUMNS: &str = "id, kind, image_key, image_id, annotation_id, outcome, score, result";

fn result_row(r: &AnyRow) -> Result<ResultRow> {
    Ok(ResultRow {
        job_id: r.try_get("id")?,
        kind: kind_of(r, "kind")?,
        image_key: r.try_get("image_key")?,
        image_id: r.try_get("image_id")?,
        annotation_id: r.try_get("annotation_id")?,
        outcome: r
            .try_get::<Option<String>, _>("outcome")?
            .unwrap_or_default(),
        score: r.try_get("score")?,
        result: parse_json("job result", &r.try_get::<String, _>("result")?)?,
    })
}

const DATASET_COLUMNS: &str = "id, name, spec, cancelled, images_total, objects_total, created_ms";

// The job lifecycle (the `Queue` side) and what is reported (the read-only `Reports` side).
mod queue;
mod reports;
mod review;
