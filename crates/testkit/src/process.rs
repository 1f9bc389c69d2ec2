//! Processes a test starts, ended whatever way the test ends: a failing assertion unwinds
//! through [`Proc`]'s drop, so no coordinator or worker outlives the test that started it.

use std::process::{Child, Command};
use std::time::Duration;

use la3d_store::{JobKind, NewDataset, NewJob, Queue, SqlStore};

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
            payload: serde_json::json!({ "sleep_ms": millis }),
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
