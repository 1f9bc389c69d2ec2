//! Processes a test starts, ended whatever way the test ends: a failing assertion unwinds
//! through [`Proc`]'s drop, so no coordinator or worker outlives the test that started it.

use std::io::{Read, Write};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use la3d_store::{JobKind, JobState, NewDataset, NewJob, Queue, Reports, SqlStore};

/// A child process killed (SIGKILL) and reaped when dropped, unless it has ended already.
#[derive(Debug)]
pub struct Proc(pub Child);

impl Proc {
    pub fn id(&self) -> u32 {
        self.0.id()
    }

    /// SIGTERM, then waits for it to exit: a graceful stop.
    pub fn terminate(&mut self) {
        let _ = Command::new("kill")
            .args(["-TERM", &self.0.id().to_string()])
            .status();
        let _ = self.0.wait();
    }

    /// SIGKILL, then waits: what a crash looks like to everyone else.
    pub fn kill(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Ok(None) = self.0.try_wait() {
            self.kill();
        }
    }
}

/// A dataset of one `noop` job that sleeps `hold` (looking at its stop flag): the job a test
/// hands to one worker to know that the worker holds a lease for that long, whatever the
/// other workers are doing. Only workers that take the `noop` kind claim it.
pub async fn hold_job(store: &SqlStore, name: &str, hold: Duration) -> i64 {
    let millis = u64::try_from(hold.as_millis()).unwrap_or(u64::MAX);
    let new = NewDataset {
        name: name.into(),
        spec: serde_json::json!({}),
        images_total: 0,
        objects_total: 0,
        jobs: vec![NewJob {
            kind: JobKind::Noop,
            image_key: 0,
            image_id: 0,
            annotation_id: None,
            payload: serde_json::json!({ "sleep_ms": millis }).into(),
        }],
        skipped: Vec::new(),
        max_attempts: 5,
    };
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| i64::try_from(d.as_millis()).unwrap_or(i64::MAX));
    match store.create_dataset(&new, now).await {
        Ok(created) => created.id,
        Err(e) => panic!("creating the hold job {name}: {e}"),
    }
}

/// The status of `GET path` on 127.0.0.1:`port`, or `None` when nothing answers.
pub fn http_status(port: u16, path: &str) -> Option<u16> {
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(2))).ok()?;
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n"
    )
    .ok()?;
    let mut text = String::new();
    s.read_to_string(&mut text).ok()?;
    text.split_whitespace().nth(1)?.parse().ok()
}

/// Waits until `server` answers 200 at `path` on `port`; panics with its log if it exits
/// or is not ready within `limit` (a hang detector, not a timing).
pub fn wait_ready(
    server: &mut Proc,
    port: u16,
    path: &str,
    limit: Duration,
    log: &std::path::Path,
) {
    let started = Instant::now();
    while http_status(port, path) != Some(200) {
        let log = || std::fs::read_to_string(log).unwrap_or_default();
        if let Ok(Some(status)) = server.0.try_wait() {
            panic!(
                "the server exited ({status}) before it was ready:\n{}",
                log()
            );
        }
        if started.elapsed() > limit {
            panic!("the server was not ready within {limit:?}:\n{}", log());
        }
        std::thread::sleep(Duration::from_millis(250));
    }
}

/// A free port on loopback (bound, then released).
pub fn free_port() -> u16 {
    match std::net::TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()) {
        Ok(addr) => addr.port(),
        Err(e) => panic!("no free port on loopback: {e}"),
    }
}

/// The Python a test's real server runs on: `$var`, else `.cache/VENV/bin/python` in the
/// repository (what `scripts/test` installs). Without one the test fails saying how to get
/// one, unless `$skip` is `1` (then `None`: the test is skipped, and says so).
pub fn test_python(
    var: &str,
    venv: &str,
    skip: &str,
    installer: &str,
) -> Option<std::path::PathBuf> {
    let repo = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let python = std::env::var_os(var).map_or_else(
        || repo.join(".cache").join(venv).join("bin/python"),
        std::path::PathBuf::from,
    );
    if python.is_file() {
        return Some(python);
    }
    if std::env::var(skip).as_deref() == Ok("1") {
        eprintln!("{skip}=1: skipping a test that needs {}", python.display());
        return None;
    }
    panic!(
        "no Python at {} ({installer} installs one; set {var}, or {skip}=1 to skip)",
        python.display()
    );
}

/// Jobs of `kind` in `state` over every dataset, as the store has them now (not as a
/// cached progress report has them).
pub async fn jobs_in(store: &SqlStore, kind: JobKind, state: JobState) -> i64 {
    match store.job_counts().await {
        Ok(counts) => counts
            .iter()
            .filter(|(k, s, _)| *k == kind && *s == state)
            .map(|(_, _, n)| n)
            .sum(),
        Err(e) => panic!("reading the store's job counts: {e}"),
    }
}
