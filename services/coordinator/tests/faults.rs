//! The coordinator when its store fails under it: a store that stops taking writes
//! (SQLite's files made immutable; PostgreSQL sessions opened read-only) is not ready and
//! recovers by itself once it takes writes again; with PostgreSQL away, readiness answers
//! within a second and requests fail fast as transient, and come back with the server.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
use la3d_testkit::wait_for;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use la3d_coordinator::testing::{spawn_app, spawn_app_on, TestApp};
use la3d_coordinator::Config;
use la3d_store::Backend;
use serde_json::{json, Value};
use sqlx::Connection;

async fn status_of(response: reqwest::Response) -> (u16, Value) {
    let status = response.status().as_u16();
    let text = response.text().await.unwrap_or_default();
    (
        status,
        serde_json::from_str(&text).unwrap_or(Value::String(text)),
    )
}

async fn readyz(app: &TestApp) -> (u16, Value, Duration) {
    let started = Instant::now();
    let answer = reqwest::Client::new()
        .get(app.url("/readyz"))
        .timeout(Duration::from_secs(60))
        .send()
        .await
        .unwrap();
    let (status, body) = status_of(answer).await;
    (status, body, started.elapsed())
}

async fn claim(app: &TestApp) -> (u16, Value) {
    let answer = reqwest::Client::new()
        .post(app.url("/v1/jobs/claim"))
        .json(&json!({"worker": "w", "kinds": ["scene"], "max": 1}))
        .timeout(Duration::from_secs(60))
        .send()
        .await
        .unwrap();
    status_of(answer).await
}

async fn submit(app: &TestApp, dir: &Path) {
    let answer = reqwest::Client::new()
        .post(app.url("/v1/datasets"))
        .json(&json!({"name": "d", "coco": dir.join("instances.json"),
            "images": dir.join("images"), "artifacts": dir.join("artifacts")}))
        .send()
        .await
        .unwrap();
    let (status, body) = status_of(answer).await;
    assert_eq!(status, 201, "{body}");
}

async fn ready_again(app: &TestApp, within: Duration) -> Duration {
    let started = Instant::now();
    loop {
        let (status, body, _) = readyz(app).await;
        if status == 200 {
            return started.elapsed();
        }
        assert!(
            started.elapsed() < within,
            "not ready {within:?} after the store came back: {body}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Makes files immutable (`chattr +i`, which stops even root) and undoes it when dropped,
/// however the test ends.
struct Immutable(Vec<PathBuf>);

impl Immutable {
    fn set(files: Vec<PathBuf>) -> Option<Self> {
        let ok = std::process::Command::new("chattr")
            .arg("+i")
            .args(&files)
            .status()
            .is_ok_and(|s| s.success());
        ok.then_some(Self(files))
    }
}

impl Drop for Immutable {
    fn drop(&mut self) {
        let _ = std::process::Command::new("chattr")
            .arg("-i")
            .args(&self.0)
            .status();
    }
}

fn config(dir: &Path) -> Config {
    Config {
        data_roots: vec![dir.to_path_buf()],
        reap_interval_ms: 200,
        ..Config::default()
    }
}

async fn not_ready_then_recovered(
    app: &TestApp,
    make_read_only: impl std::future::Future<Output = ()>,
    undo: impl std::future::Future<Output = ()>,
) {
    assert_eq!(readyz(app).await.0, 200);
    make_read_only.await;
    let (status, body, took) = readyz(app).await;
    assert_eq!(status, 503, "ready while the store takes no writes: {body}");
    assert_eq!(body["error"]["code"], "store_unavailable", "{body}");
    assert!(
        took < Duration::from_millis(1500),
        "readiness took {took:?}"
    );
    let (status, body) = claim(app).await;
    assert_eq!(status, 503, "{body}");
    undo.await;
    let took = ready_again(app, Duration::from_secs(10)).await;
    eprintln!("ready {took:?} after the store took writes again");
    let (status, body) = claim(app).await;
    assert_eq!(status, 200, "{body}");
    assert_eq!(body["jobs"].as_array().map(Vec::len), Some(1), "{body}");
}

#[tokio::test]
async fn an_sqlite_store_whose_files_cannot_be_written_is_not_ready_and_recovers() {
    let dir = la3d_testkit::temp_dir("faults-sqlite");
    la3d_testkit::synth_into(&dir, 2, 3, la3d_synth::Profile::Clean);
    let app = spawn_app(Backend::Sqlite, config(&dir)).await.unwrap();
    submit(&app, &dir).await;
    let file = PathBuf::from(
        app.database_url
            .trim_start_matches("sqlite://")
            .split('?')
            .next()
            .unwrap_or_default(),
    );
    // The shared-memory index stays writable: SQLite maps it, and an immutable map is a
    // SIGBUS, not an error.
    let files = vec![
        file.clone(),
        PathBuf::from(format!("{}-wal", file.display())),
    ];
    if Immutable::set(files.clone()).is_none() {
        eprintln!("chattr +i is not available here (needs root on ext4): skipping");
        return;
    }
    drop(Immutable(files.clone()));
    let held = std::sync::Mutex::new(None);
    not_ready_then_recovered(
        &app,
        async {
            *held.lock().unwrap() = Immutable::set(files);
        },
        async {
            held.lock().unwrap().take();
        },
    )
    .await;
    std::fs::remove_dir_all(&dir).ok();
}

#[tokio::test]
async fn a_postgres_store_whose_sessions_are_read_only_is_not_ready_and_recovers() {
    let Some(app_probe) = std::env::var("LA3D_TEST_POSTGRES_URL").ok() else {
        if std::env::var("LA3D_SKIP_POSTGRES").as_deref() == Ok("1") {
            eprintln!("LA3D_SKIP_POSTGRES=1: skipping");
            return;
        }
        panic!("run under scripts/with-postgres (or LA3D_SKIP_POSTGRES=1)");
    };
    let dir = la3d_testkit::temp_dir("faults-postgres");
    la3d_testkit::synth_into(&dir, 2, 3, la3d_synth::Profile::Clean);
    let app = spawn_app(Backend::Postgres, config(&dir)).await.unwrap();
    submit(&app, &dir).await;
    let database = app
        .database_url
        .rsplit('/')
        .next()
        .unwrap_or_default()
        .to_string();
    sqlx::any::install_default_drivers();
    let set_read_only = |on: bool| {
        let (admin, database) = (app_probe.clone(), database.clone());
        async move {
            let mut c = sqlx::AnyConnection::connect(&admin).await.unwrap();
            let value = if on { "on" } else { "off" };
            sqlx::query(sqlx::AssertSqlSafe(format!(
                "ALTER DATABASE {database} SET default_transaction_read_only = {value}"
            )))
            .execute(&mut c)
            .await
            .unwrap();
            if on {
                // Sessions take the default when they start: end the coordinator's.
                sqlx::query(sqlx::AssertSqlSafe(format!(
                    "SELECT pg_terminate_backend(pid) FROM pg_stat_activity \
                     WHERE datname = '{database}' AND pid <> pg_backend_pid()"
                )))
                .execute(&mut c)
                .await
                .unwrap();
            }
        }
    };
    not_ready_then_recovered(&app, set_read_only(true), set_read_only(false)).await;
    std::fs::remove_dir_all(&dir).ok();
}

/// A TCP forwarder between the coordinator and PostgreSQL that can be taken down (its
/// port closed and every connection cut, as a server that died) and brought back.
struct Forwarder {
    port: u16,
    upstream: String,
    task: Option<tokio::task::JoinHandle<()>>,
}

impl Forwarder {
    async fn start(upstream: &str, port: u16) -> Self {
        let mut f = Self {
            port,
            upstream: upstream.to_string(),
            task: None,
        };
        f.up().await;
        f
    }

    async fn up(&mut self) {
        let listener = tokio::net::TcpListener::bind(("127.0.0.1", self.port))
            .await
            .unwrap();
        self.port = listener.local_addr().unwrap().port();
        let upstream = self.upstream.clone();
        self.task = Some(tokio::spawn(async move {
            let mut links = tokio::task::JoinSet::new();
            loop {
                let Ok((mut inbound, _)) = listener.accept().await else {
                    continue;
                };
                let upstream = upstream.clone();
                links.spawn(async move {
                    if let Ok(mut outbound) = tokio::net::TcpStream::connect(upstream).await {
                        let _ = tokio::io::copy_bidirectional(&mut inbound, &mut outbound).await;
                    }
                });
            }
        }));
    }

    /// Aborting the task drops the listener and every link.
    fn down(&mut self) {
        if let Some(t) = self.task.take() {
            t.abort();
        }
    }
}

#[tokio::test]
async fn with_postgres_away_readiness_answers_in_a_second_and_requests_fail_fast() {
    let Some(url) = la3d_store::testing::fresh_url(Backend::Postgres).await else {
        return;
    };
    // postgres://user@host:port/db: the forwarder stands in for host:port.
    let (scheme_user, rest) = url.split_once('@').unwrap();
    let (upstream, database) = rest.split_once('/').unwrap();
    let mut forwarder = Forwarder::start(upstream, 0).await;
    let through = format!("{scheme_user}@127.0.0.1:{}/{database}", forwarder.port);
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let app = spawn_app_on(&through, Config::default(), listener).await;
    assert_eq!(readyz(&app).await.0, 200);
    forwarder.down();
    wait_for(
        "readiness to see the database gone",
        Duration::from_secs(10),
        || async { readyz(&app).await.0 == 503 },
    )
    .await;
    let (status, body, took) = readyz(&app).await;
    assert_eq!(status, 503, "{body}");
    assert!(
        took < Duration::from_millis(1500),
        "readiness took {took:?}"
    );
    let started = Instant::now();
    let answer = reqwest::Client::new()
        .get(app.url("/v1/datasets"))
        .timeout(Duration::from_secs(60))
        .send()
        .await
        .unwrap();
    let (status, body) = status_of(answer).await;
    let took = started.elapsed();
    eprintln!("with PostgreSQL away: readiness 503, a request 503 in {took:?}");
    assert_eq!(status, 503, "{body}");
    assert_eq!(body["error"]["code"], "store_unavailable", "{body}");
    assert!(
        took < la3d_store::POSTGRES_ACQUIRE_TIMEOUT + Duration::from_secs(2),
        "a request took {took:?}"
    );
    forwarder.up().await;
    let took = ready_again(&app, Duration::from_secs(15)).await;
    eprintln!("ready {took:?} after PostgreSQL came back");
    let answer = reqwest::Client::new()
        .get(app.url("/v1/datasets"))
        .send()
        .await
        .unwrap();
    assert_eq!(answer.status().as_u16(), 200);
}
