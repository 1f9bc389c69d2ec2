//! Request ids in answers and log spans, in a test binary of its own: the check reads the
//! coordinator's log through a subscriber set for this thread, and tracing caches each
//! callsite's interest process-wide, so another test's first request on another thread
//! could leave the request span disabled here (a CI run logged the events without their
//! span).

use std::time::Duration;

use la3d_coordinator::testing::spawn_app;
use la3d_coordinator::Config;
use la3d_store::Backend;

/// Lines the coordinator logged in this test process.
#[derive(Clone, Default)]
struct Captured(std::sync::Arc<std::sync::Mutex<Vec<u8>>>);

impl std::io::Write for Captured {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        if let Ok(mut b) = self.0.lock() {
            b.extend_from_slice(buf);
        }
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// Every request runs in a span carrying its id (the client's `x-request-id` when sane,
/// else a fresh one), the answer carries the id back, and the log line of a refused
/// request names it.
#[tokio::test]
async fn every_request_has_an_id_in_its_answer_and_its_log_span() {
    let captured = Captured::default();
    let writer = captured.clone();
    let subscriber = tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::new("la3d_coordinator=debug"))
        .with_ansi(false)
        .with_writer(move || writer.clone())
        .finish();
    let _guard = tracing::subscriber::set_default(subscriber);
    let app = spawn_app(Backend::Sqlite, Config::default()).await.unwrap();
    let client = reqwest::Client::new();
    let answer = client
        .get(app.url("/v1/datasets/77"))
        .header("x-request-id", "client-run-1")
        .send()
        .await
        .unwrap();
    assert_eq!(answer.status().as_u16(), 404);
    assert_eq!(answer.headers()["x-request-id"], "client-run-1");
    let answer = client
        .get(app.url("/healthz"))
        .header("x-request-id", "not a sane id; drop table")
        .send()
        .await
        .unwrap();
    let fresh = answer.headers()["x-request-id"]
        .to_str()
        .unwrap()
        .to_string();
    assert_eq!(fresh.len(), 16, "{fresh}");
    let text = {
        let started = std::time::Instant::now();
        loop {
            let text = String::from_utf8_lossy(&captured.0.lock().unwrap()).into_owned();
            if text.contains(&fresh) || started.elapsed() > Duration::from_secs(5) {
                break text;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    };
    let line = text
        .lines()
        .find(|l| l.contains("id=client-run-1"))
        .unwrap_or_else(|| panic!("no span with the client's id in:\n{text}"));
    assert!(
        line.contains("path=/v1/datasets/77") && line.contains("status=404"),
        "{line}"
    );
    assert!(text.contains(&format!("id={fresh}")), "{text}");
}
