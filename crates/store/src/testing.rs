//! Fresh, empty stores for tests of this crate and of the services (feature `testing`).
//!
//! SQLite: a new file in the temporary folder. PostgreSQL: a new database in the server
//! that `LA3D_TEST_POSTGRES_URL` names (`scripts/with-postgres` starts a throwaway one).
//! A test that needs PostgreSQL and finds no server fails, unless `LA3D_SKIP_POSTGRES=1`
//! says to skip it, so the suite cannot pass by silently testing one backend.
// Test support (the `testing` feature): failing loudly is its job.
#![allow(clippy::panic, clippy::unwrap_used, clippy::expect_used)]

use sqlx::Connection;

use crate::{Backend, SqlStore};

/// A database URL of the backend that no one else uses, or `None` when PostgreSQL tests
/// are explicitly skipped.
pub async fn fresh_url(backend: Backend) -> Option<String> {
    let unique = format!(
        "la3d_test_{}_{}",
        std::process::id(),
        crate::new_token().get(..12).unwrap_or("0")
    );
    match backend {
        Backend::Sqlite => {
            let path = std::env::temp_dir().join(format!("{unique}.sqlite"));
            Some(format!("sqlite://{}", path.display()))
        }
        Backend::Postgres => {
            let Ok(admin) = std::env::var("LA3D_TEST_POSTGRES_URL") else {
                if std::env::var("LA3D_SKIP_POSTGRES").as_deref() == Ok("1") {
                    eprintln!("LA3D_SKIP_POSTGRES=1: skipping a PostgreSQL test");
                    return None;
                }
                panic!(
                    "this test needs PostgreSQL: run it under scripts/with-postgres, set \
                     LA3D_TEST_POSTGRES_URL, or set LA3D_SKIP_POSTGRES=1 to skip it"
                );
            };
            sqlx::any::install_default_drivers();
            let mut conn = sqlx::AnyConnection::connect(&admin)
                .await
                .unwrap_or_else(|e| panic!("connecting to {admin}: {e}"));
            sqlx::query(sqlx::AssertSqlSafe(format!("CREATE DATABASE {unique}")))
                .execute(&mut conn)
                .await
                .unwrap_or_else(|e| panic!("creating database {unique}: {e}"));
            let (base, _) = admin.rsplit_once('/').unwrap_or((&admin, ""));
            Some(format!("{base}/{unique}"))
        }
    }
}

pub async fn fresh_store(backend: Backend) -> Option<SqlStore> {
    let url = fresh_url(backend).await?;
    Some(
        SqlStore::connect(&url)
            .await
            .unwrap_or_else(|e| panic!("connecting to {url}: {e}")),
    )
}
