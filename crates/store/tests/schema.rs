//! The two schemas are one: after every migration, SQLite's and PostgreSQL's tables,
//! columns (type, nullability, default), keys, indexes, foreign keys, triggers and checks
//! are the same, once each dialect's spelling of the same thing is normalised (an
//! auto-incrementing id, SQLite's integer affinity). Both refuse a job kind or state that
//! is not the contract's, and an old SQLite store migrates with its rows and keys intact.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::collections::{BTreeMap, BTreeSet};

use la3d_store::testing::fresh_url;
use la3d_store::{Backend, JobKind, JobState, Reports, SqlStore};
use sqlx::any::AnyRow;
use sqlx::{AnyConnection, Connection, Row};

#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
struct Column {
    table: String,
    name: String,
    ty: String,
    not_null: bool,
    default: Option<String>,
}

#[derive(Debug, Default, PartialEq, Eq)]
struct Schema {
    columns: BTreeSet<Column>,
    primary_keys: BTreeSet<(String, Vec<String>)>,
    unique: BTreeSet<(String, Vec<String>)>,
    indexes: BTreeSet<(String, String, Vec<String>)>,
    foreign_keys: BTreeSet<(String, String, String, String)>,
    triggers: BTreeSet<(String, String)>,
    /// CHECK constraints per table.
    checks: BTreeMap<String, usize>,
}

const AUTO: &str = "auto-increment";

/// One name for each storage class both dialects mean.
fn normal_type(ty: &str) -> String {
    match ty.to_ascii_lowercase().as_str() {
        // SQLite has one integer storage (8 bytes): INTEGER and BIGINT are one affinity.
        "integer" | "bigint" | "int8" => "int64".into(),
        "text" => "text".into(),
        "double precision" | "real" | "float8" => "float64".into(),
        other => other.into(),
    }
}

fn text(r: &AnyRow, i: usize) -> String {
    r.try_get::<String, _>(i).unwrap()
}

fn opt_text(r: &AnyRow, i: usize) -> Option<String> {
    r.try_get::<Option<String>, _>(i).unwrap()
}

async fn all(conn: &mut AnyConnection, sql: &str) -> Vec<AnyRow> {
    sqlx::query(sqlx::AssertSqlSafe(sql.to_string()))
        .fetch_all(conn)
        .await
        .unwrap_or_else(|e| panic!("{sql}: {e}"))
}

async fn sqlite_schema(url: &str) -> Schema {
    let mut conn = AnyConnection::connect(url).await.unwrap();
    let mut s = Schema::default();
    let tables: Vec<(String, String)> = all(
        &mut conn,
        "SELECT name, sql FROM sqlite_master WHERE type = 'table' \
         AND name NOT LIKE 'sqlite_%' ORDER BY name",
    )
    .await
    .iter()
    .map(|r| (text(r, 0), text(r, 1)))
    .collect();
    for (table, sql) in &tables {
        let mut pk: Vec<(i64, String)> = Vec::new();
        for r in all(&mut conn, &format!("PRAGMA table_info({table})")).await {
            let name = text(&r, 1);
            let key: i64 = r.try_get(5).unwrap();
            let auto = key > 0 && sql.contains("AUTOINCREMENT");
            if key > 0 {
                pk.push((key, name.clone()));
            }
            s.columns.insert(Column {
                table: table.clone(),
                ty: normal_type(&text(&r, 2)),
                not_null: r.try_get::<i64, _>(3).unwrap() == 1 || key > 0,
                default: if auto {
                    Some(AUTO.into())
                } else {
                    opt_text(&r, 4)
                },
                name,
            });
        }
        pk.sort();
        if !pk.is_empty() {
            s.primary_keys
                .insert((table.clone(), pk.into_iter().map(|(_, c)| c).collect()));
        }
        for r in all(&mut conn, &format!("PRAGMA index_list({table})")).await {
            let (index, origin) = (text(&r, 1), text(&r, 3));
            let columns: Vec<String> = all(&mut conn, &format!("PRAGMA index_info({index})"))
                .await
                .iter()
                .map(|c| text(c, 2))
                .collect();
            match origin.as_str() {
                "u" => {
                    s.unique.insert((table.clone(), columns));
                }
                "c" => {
                    s.indexes.insert((index, table.clone(), columns));
                }
                _ => {} // the primary key's own index
            }
        }
        for r in all(&mut conn, &format!("PRAGMA foreign_key_list({table})")).await {
            s.foreign_keys
                .insert((table.clone(), text(&r, 3), text(&r, 2), text(&r, 4)));
        }
        let checks = sql.matches("CHECK (").count();
        if checks > 0 {
            s.checks.insert(table.clone(), checks);
        }
    }
    for r in all(
        &mut conn,
        "SELECT name, tbl_name FROM sqlite_master WHERE type = 'trigger'",
    )
    .await
    {
        s.triggers.insert((text(&r, 0), text(&r, 1)));
    }
    s
}

async fn postgres_schema(url: &str) -> Schema {
    let mut conn = AnyConnection::connect(url).await.unwrap();
    let mut s = Schema::default();
    for r in all(
        &mut conn,
        "SELECT table_name::text, column_name::text, data_type::text, is_nullable::text, \
         column_default::text FROM information_schema.columns WHERE table_schema = 'public'",
    )
    .await
    {
        let default = opt_text(&r, 4);
        s.columns.insert(Column {
            table: text(&r, 0),
            name: text(&r, 1),
            ty: normal_type(&text(&r, 2)),
            not_null: text(&r, 3) == "NO",
            default: if default
                .as_deref()
                .is_some_and(|d| d.starts_with("nextval("))
            {
                Some(AUTO.into())
            } else {
                default
            },
        });
    }
    // Keys and uniques with their columns in key order.
    for r in all(
        &mut conn,
        "SELECT c.contype::text, c.conrelid::regclass::text, \
         array_to_string(ARRAY(SELECT a.attname::text FROM unnest(c.conkey) WITH ORDINALITY k(n, i) \
           JOIN pg_attribute a ON a.attrelid = c.conrelid AND a.attnum = k.n ORDER BY k.i), ',') \
         FROM pg_constraint c JOIN pg_namespace ns ON ns.oid = c.connamespace \
         WHERE ns.nspname = 'public' AND c.contype IN ('p', 'u', 'c')",
    )
    .await
    {
        let (kind, table) = (text(&r, 0), text(&r, 1));
        let columns: Vec<String> = text(&r, 2).split(',').map(str::to_string).collect();
        match kind.as_str() {
            "p" => {
                s.primary_keys.insert((table, columns));
            }
            "u" => {
                s.unique.insert((table, columns));
            }
            _ => *s.checks.entry(table).or_default() += 1,
        }
    }
    // Indexes that back no constraint.
    for r in all(
        &mut conn,
        "SELECT i.relname::text, t.relname::text, \
         array_to_string(ARRAY(SELECT a.attname::text FROM unnest(x.indkey) WITH ORDINALITY k(n, o) \
           JOIN pg_attribute a ON a.attrelid = t.oid AND a.attnum = k.n ORDER BY k.o), ',') \
         FROM pg_index x JOIN pg_class i ON i.oid = x.indexrelid JOIN pg_class t ON t.oid = x.indrelid \
         JOIN pg_namespace ns ON ns.oid = t.relnamespace \
         WHERE ns.nspname = 'public' \
           AND NOT EXISTS (SELECT 1 FROM pg_constraint c WHERE c.conindid = x.indexrelid)",
    )
    .await
    {
        s.indexes.insert((
            text(&r, 0),
            text(&r, 1),
            text(&r, 2).split(',').map(str::to_string).collect(),
        ));
    }
    for r in all(
        &mut conn,
        "SELECT c.conrelid::regclass::text, a.attname::text, c.confrelid::regclass::text, \
         af.attname::text FROM pg_constraint c \
         JOIN pg_attribute a ON a.attrelid = c.conrelid AND a.attnum = c.conkey[1] \
         JOIN pg_attribute af ON af.attrelid = c.confrelid AND af.attnum = c.confkey[1] \
         JOIN pg_namespace ns ON ns.oid = c.connamespace \
         WHERE ns.nspname = 'public' AND c.contype = 'f'",
    )
    .await
    {
        s.foreign_keys
            .insert((text(&r, 0), text(&r, 1), text(&r, 2), text(&r, 3)));
    }
    for r in all(
        &mut conn,
        "SELECT DISTINCT trigger_name::text, event_object_table::text \
         FROM information_schema.triggers WHERE trigger_schema = 'public'",
    )
    .await
    {
        s.triggers.insert((text(&r, 0), text(&r, 1)));
    }
    s
}

#[tokio::test]
async fn the_sqlite_and_postgres_schemas_are_one() {
    sqlx::any::install_default_drivers();
    let Some(pg) = fresh_url(Backend::Postgres).await else {
        return;
    };
    let lite = fresh_url(Backend::Sqlite).await.unwrap();
    SqlStore::connect(&pg).await.unwrap();
    SqlStore::connect(&lite).await.unwrap();
    let (a, b) = (sqlite_schema(&lite).await, postgres_schema(&pg).await);
    assert!(
        a.columns.len() > 40 && a.indexes.len() >= 6 && !a.triggers.is_empty(),
        "{a:#?}"
    );
    assert_eq!(a.checks.get("jobs"), Some(&2), "{:?}", a.checks);
    let only = |x: &BTreeSet<Column>, y: &BTreeSet<Column>| -> Vec<Column> {
        x.difference(y).cloned().collect()
    };
    assert!(
        a.columns == b.columns,
        "columns only in SQLite: {:#?}\ncolumns only in PostgreSQL: {:#?}",
        only(&a.columns, &b.columns),
        only(&b.columns, &a.columns)
    );
    assert_eq!(a.primary_keys, b.primary_keys);
    assert_eq!(a.unique, b.unique);
    assert_eq!(a.indexes, b.indexes);
    assert_eq!(a.foreign_keys, b.foreign_keys);
    assert_eq!(a.triggers, b.triggers);
    assert_eq!(a.checks, b.checks);
}

/// A row of each job kind and state goes in; one spelled otherwise is refused.
async fn refuses_what_the_contract_does_not_spell(url: &str) {
    let store = SqlStore::connect(url).await.unwrap();
    drop(store);
    let mut conn = AnyConnection::connect(url).await.unwrap();
    sqlx::query(
        "INSERT INTO datasets (name, spec, images_total, objects_total, created_ms) \
         VALUES ('d', '{}', 0, 0, 0)",
    )
    .execute(&mut conn)
    .await
    .unwrap();
    let insert = |kind: &str, state: &str| {
        format!(
            "INSERT INTO jobs (dataset_id, kind, image_key, image_id, payload, state, \
             max_attempts, run_at_ms) VALUES (1, '{kind}', 0, 0, '{{}}', '{state}', 1, 0)"
        )
    };
    for kind in JobKind::ALL {
        for state in JobState::ALL {
            sqlx::query(sqlx::AssertSqlSafe(insert(kind.as_str(), state.as_str())))
                .execute(&mut conn)
                .await
                .unwrap_or_else(|e| panic!("{kind} {state}: {e}"));
        }
    }
    for (kind, state) in [("Scene", "available"), ("scene", "dead"), ("", "running")] {
        let refused = sqlx::query(sqlx::AssertSqlSafe(insert(kind, state)))
            .execute(&mut conn)
            .await;
        let message = refused.map(|_| String::new()).unwrap_err().to_string();
        assert!(
            message.to_lowercase().contains("check"),
            "{kind} {state}: {message}"
        );
    }
}

#[tokio::test]
async fn sqlite_refuses_a_kind_or_state_the_contract_does_not_spell() {
    refuses_what_the_contract_does_not_spell(&fresh_url(Backend::Sqlite).await.unwrap()).await;
}

#[tokio::test]
async fn postgres_refuses_a_kind_or_state_the_contract_does_not_spell() {
    if let Some(url) = fresh_url(Backend::Postgres).await {
        refuses_what_the_contract_does_not_spell(&url).await;
    }
}

/// A store made before the checks (only the first migration applied, with rows in it)
/// migrates in place: its jobs, their attempts and the keys between them survive, and the
/// rebuilt table keeps its trigger and its id sequence.
#[tokio::test]
async fn an_sqlite_store_from_before_the_checks_migrates_with_its_rows() {
    sqlx::any::install_default_drivers();
    let url = fresh_url(Backend::Sqlite).await.unwrap();
    let mut conn = AnyConnection::connect(&format!("{url}?mode=rwc"))
        .await
        .unwrap();
    let first = include_str!("../../../migrations/sqlite/0001_init.sql");
    sqlx::raw_sql(sqlx::AssertSqlSafe(format!(
        "PRAGMA foreign_keys = ON; {first}
         CREATE TABLE la3d_migrations (version BIGINT PRIMARY KEY);
         INSERT INTO la3d_migrations VALUES (1);
         INSERT INTO datasets (name, spec, images_total, objects_total, created_ms)
             VALUES ('old', '{{}}', 1, 1, 5);
         INSERT INTO jobs (dataset_id, kind, image_key, image_id, payload, state, attempt,
             max_attempts, run_at_ms) VALUES
             (1, 'scene', 0, 9, '{{}}', 'running', 1, 3, 0),
             (1, 'object', 0, 9, '{{}}', 'blocked', 0, 3, 0);
         INSERT INTO attempts (job_id, attempt, worker, started_ms) VALUES (1, 1, 'w', 5);"
    )))
    .execute(&mut conn)
    .await
    .unwrap();
    conn.close().await.unwrap();

    let store = SqlStore::connect(&url).await.unwrap();
    let counts = store.dataset_counts(1, 0, 0).await.unwrap();
    assert_eq!(
        counts.jobs,
        vec![
            (JobKind::Object, JobState::Blocked, 1),
            (JobKind::Scene, JobState::Running, 1)
        ]
    );
    drop(store);
    let mut conn = AnyConnection::connect(&url).await.unwrap();
    sqlx::raw_sql("PRAGMA foreign_keys = ON")
        .execute(&mut conn)
        .await
        .unwrap();
    let versions: Vec<i64> = all(&mut conn, "SELECT version FROM la3d_migrations ORDER BY 1")
        .await
        .iter()
        .map(|r| r.try_get(0).unwrap())
        .collect();
    assert_eq!(versions, [1, 2, 3, 4]);
    // The attempt still refers to its job, and a dangling one is refused.
    assert_eq!(all(&mut conn, "PRAGMA foreign_key_check").await.len(), 0);
    let dangling = sqlx::query(
        "INSERT INTO attempts (job_id, attempt, worker, started_ms) VALUES (99, 1, 'w', 5)",
    )
    .execute(&mut conn)
    .await;
    assert!(dangling.is_err());
    // The trigger came back with the table: the scene's success frees its object.
    sqlx::query("UPDATE jobs SET state = 'succeeded', finished_ms = 7 WHERE id = 1")
        .execute(&mut conn)
        .await
        .unwrap();
    let freed: String = sqlx::query("SELECT state FROM jobs WHERE id = 2")
        .fetch_one(&mut conn)
        .await
        .unwrap()
        .try_get(0)
        .unwrap();
    assert_eq!(freed, "available");
    // Ids go on from where they were.
    sqlx::query(
        "INSERT INTO jobs (dataset_id, kind, image_key, image_id, payload, state, \
         max_attempts, run_at_ms) VALUES (1, 'noop', 0, 0, '{}', 'available', 1, 0)",
    )
    .execute(&mut conn)
    .await
    .unwrap();
    let last: i64 = sqlx::query("SELECT MAX(id) FROM jobs")
        .fetch_one(&mut conn)
        .await
        .unwrap()
        .try_get(0)
        .unwrap();
    assert_eq!(last, 3);
}
