//! `spawn_app()`: the real coordinator on a random loopback port with a fresh database,
//! for tests of this crate, the worker and the CLI (feature `testing`).
// Test support (the `testing` feature): failing loudly is its job.
#![allow(clippy::panic, clippy::unwrap_used, clippy::expect_used)]

use std::sync::Arc;

use la3d_store::{Backend, SqlStore};

use crate::{serve, Config};

pub struct TestApp {
    /// `http://127.0.0.1:PORT`, or `https://` with [`Config::tls`].
    pub base: String,
    pub store: Arc<SqlStore>,
    pub database_url: String,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    server: Option<tokio::task::JoinHandle<std::io::Result<()>>>,
}

impl TestApp {
    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    /// Stops the server (graceful shutdown) and waits for it.
    pub async fn stop(mut self) {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
        if let Some(server) = self.server.take() {
            let _ = server.await;
        }
    }
}

impl Drop for TestApp {
    fn drop(&mut self) {
        if let Some(server) = &self.server {
            server.abort();
        }
    }
}

/// Starts a coordinator; `None` when PostgreSQL tests are skipped (`LA3D_SKIP_POSTGRES=1`).
pub async fn spawn_app(backend: Backend, config: Config) -> Option<TestApp> {
    let database_url = la3d_store::testing::fresh_url(backend).await?;
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .unwrap_or_else(|e| panic!("binding a loopback port: {e}"));
    Some(spawn_app_on(&database_url, config, listener).await)
}

/// A coordinator on a given listener and database (e.g. to restart one on its port).
pub async fn spawn_app_on(
    database_url: &str,
    config: Config,
    listener: tokio::net::TcpListener,
) -> TestApp {
    let database_url = database_url.to_string();
    let store = Arc::new(
        SqlStore::connect(&database_url)
            .await
            .unwrap_or_else(|e| panic!("{database_url}: {e}")),
    );
    let port = listener
        .local_addr()
        .unwrap_or_else(|e| panic!("local address: {e}"))
        .port();
    // Tests build reqwest clients directly; reqwest here has no provider of its own.
    let _ = crate::tls::provider().as_ref().clone().install_default();
    let scheme = if config.tls.is_some() {
        "https"
    } else {
        "http"
    };
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(serve(store.clone(), config, listener, async {
        let _ = rx.await;
    }));
    TestApp {
        base: format!("{scheme}://127.0.0.1:{port}"),
        store,
        database_url,
        stop: Some(tx),
        server: Some(server),
    }
}
