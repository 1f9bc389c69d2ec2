//! Completions and heartbeats that arrive together are written together: one transaction,
//! so one commit and one fsync, for as many as came while the last batch was being
//! written (River's batch completer, without its wait: a lone request is written at once,
//! and batches grow only with the load). Each request still gets its own answer.

use std::sync::{Arc, OnceLock};

use la3d_api::JobSuccess;
use la3d_store::{Beat, Completion, HeartbeatReply, Store, StoreError};
use tokio::sync::{mpsc, oneshot, Mutex};

/// At most this many requests a transaction, unless the deployment says otherwise.
pub const DEFAULT_BATCH: usize = 256;
/// Batches written at once: one is being written while the next gathers.
const WRITERS: usize = 2;
/// Requests waiting beyond the batches being written; more wait for room (back-pressure).
const QUEUE: usize = 1024;

struct CompleteRequest {
    job: i64,
    token: String,
    success: JobSuccess,
    now_ms: i64,
    answer: oneshot::Sender<Result<(), StoreError>>,
}

struct HeartbeatRequest {
    job: i64,
    token: String,
    lease_ms: i64,
    now_ms: i64,
    answer: oneshot::Sender<Result<HeartbeatReply, StoreError>>,
}

/// Sizes of the batches written, for `/metrics`.
#[derive(Debug, Default)]
pub struct BatchCounts {
    pub completion_batches: std::sync::atomic::AtomicU64,
    pub completions: std::sync::atomic::AtomicU64,
    pub heartbeat_batches: std::sync::atomic::AtomicU64,
    pub heartbeats: std::sync::atomic::AtomicU64,
}

/// The coordinator's batchers; their tasks start with the first request (inside the
/// server's runtime).
pub struct Batcher {
    max: usize,
    completes: OnceLock<mpsc::Sender<CompleteRequest>>,
    heartbeats: OnceLock<mpsc::Sender<HeartbeatRequest>>,
    pub counts: Arc<BatchCounts>,
}

/// Takes what is waiting, up to `max`, after the first request.
async fn gather<T>(queue: &Mutex<mpsc::Receiver<T>>, max: usize) -> Option<Vec<T>> {
    let mut queue = queue.lock().await;
    let first = queue.recv().await?;
    let mut batch = vec![first];
    while batch.len() < max {
        match queue.try_recv() {
            Ok(next) => batch.push(next),
            Err(_) => break,
        }
    }
    Some(batch)
}

fn gone() -> StoreError {
    StoreError::Closing
}

impl Batcher {
    /// Batches of at most `max` requests (at least 1).
    pub fn new(max: usize) -> Self {
        Self {
            max: max.max(1),
            completes: OnceLock::new(),
            heartbeats: OnceLock::new(),
            counts: Arc::default(),
        }
    }

    fn completes(&self, store: &Arc<dyn Store>) -> &mpsc::Sender<CompleteRequest> {
        self.completes.get_or_init(|| {
            let (send, receive) = mpsc::channel::<CompleteRequest>(QUEUE);
            let receive = Arc::new(Mutex::new(receive));
            for _ in 0..WRITERS {
                let (store, receive, counts) =
                    (store.clone(), receive.clone(), self.counts.clone());
                let max = self.max;
                tokio::spawn(async move {
                    while let Some(batch) = gather(&receive, max).await {
                        // One clock for the batch: its requests are written at one moment.
                        let now = batch.iter().map(|r| r.now_ms).max().unwrap_or_default();
                        let items: Vec<Completion> = batch
                            .iter()
                            .map(|r| Completion {
                                job: r.job,
                                token: &r.token,
                                success: &r.success,
                            })
                            .collect();
                        let results = store.complete_batch(&items, now).await;
                        drop(items);
                        counts.count_completions(batch.len());
                        for (request, result) in batch.into_iter().zip(results) {
                            // A request whose client went away has no one to answer.
                            let _ = request.answer.send(result);
                        }
                    }
                });
            }
            send
        })
    }

    fn heartbeats(&self, store: &Arc<dyn Store>) -> &mpsc::Sender<HeartbeatRequest> {
        self.heartbeats.get_or_init(|| {
            let (send, receive) = mpsc::channel::<HeartbeatRequest>(QUEUE);
            let receive = Arc::new(Mutex::new(receive));
            for _ in 0..WRITERS {
                let (store, receive, counts) =
                    (store.clone(), receive.clone(), self.counts.clone());
                let max = self.max;
                tokio::spawn(async move {
                    while let Some(batch) = gather(&receive, max).await {
                        let now = batch.iter().map(|r| r.now_ms).max().unwrap_or_default();
                        // Every request of the coordinator has the same lease length.
                        let lease = batch.iter().map(|r| r.lease_ms).max().unwrap_or_default();
                        let items: Vec<Beat> = batch
                            .iter()
                            .map(|r| Beat {
                                job: r.job,
                                token: &r.token,
                            })
                            .collect();
                        let replies = store.heartbeat_batch(&items, lease, now).await;
                        drop(items);
                        counts.count_heartbeats(batch.len());
                        for (request, reply) in batch.into_iter().zip(replies) {
                            let _ = request.answer.send(reply);
                        }
                    }
                });
            }
            send
        })
    }

    /// [`la3d_store::Queue::complete`], written with whatever else is completing now.
    pub async fn complete(
        &self,
        store: &Arc<dyn Store>,
        job: i64,
        token: String,
        success: JobSuccess,
        now_ms: i64,
    ) -> Result<(), StoreError> {
        let (answer, answered) = oneshot::channel();
        let request = CompleteRequest {
            job,
            token,
            success,
            now_ms,
            answer,
        };
        self.completes(store)
            .send(request)
            .await
            .map_err(|_| gone())?;
        answered.await.map_err(|_| gone())?
    }

    /// [`la3d_store::Queue::heartbeat`], written with whatever else is beating now.
    pub async fn heartbeat(
        &self,
        store: &Arc<dyn Store>,
        job: i64,
        token: String,
        lease_ms: i64,
        now_ms: i64,
    ) -> Result<HeartbeatReply, StoreError> {
        let (answer, answered) = oneshot::channel();
        let request = HeartbeatRequest {
            job,
            token,
            lease_ms,
            now_ms,
            answer,
        };
        self.heartbeats(store)
            .send(request)
            .await
            .map_err(|_| gone())?;
        answered.await.map_err(|_| gone())?
    }
}

impl BatchCounts {
    fn count_completions(&self, n: usize) {
        use std::sync::atomic::Ordering::Relaxed;
        self.completion_batches.fetch_add(1, Relaxed);
        self.completions.fetch_add(n as u64, Relaxed);
    }

    fn count_heartbeats(&self, n: usize) {
        use std::sync::atomic::Ordering::Relaxed;
        self.heartbeat_batches.fetch_add(1, Relaxed);
        self.heartbeats.fetch_add(n as u64, Relaxed);
    }
}
