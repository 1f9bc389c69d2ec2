//! Completions and heartbeats that arrive together are written together: one transaction,
//! so one commit and one fsync, for as many as came while the last batch was being
//! written (River's batch completer, without its wait: a lone request is written at once,
//! and batches grow only with the load). Each request still gets its own answer.

use std::future::Future;
use std::sync::atomic::{AtomicU64, Ordering};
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

/// Requests written and the transactions they took, for `/metrics`.
#[derive(Debug, Default)]
pub struct Tally {
    pub requests: AtomicU64,
    pub batches: AtomicU64,
}

impl Tally {
    fn count(&self, requests: usize) {
        self.batches.fetch_add(1, Ordering::Relaxed);
        self.requests.fetch_add(requests as u64, Ordering::Relaxed);
    }
}

#[derive(Debug, Default)]
pub struct BatchCounts {
    pub completions: Tally,
    pub heartbeats: Tally,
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

/// [`WRITERS`] tasks that write what the returned queue gathers, a batch of at most `max`
/// at a time, with `write`.
fn start_writers<R, W, F>(max: usize, write: W) -> mpsc::Sender<R>
where
    R: Send + 'static,
    W: Fn(Vec<R>) -> F + Clone + Send + 'static,
    F: Future<Output = ()> + Send,
{
    let (send, receive) = mpsc::channel::<R>(QUEUE);
    let receive = Arc::new(Mutex::new(receive));
    for _ in 0..WRITERS {
        let (receive, write) = (receive.clone(), write.clone());
        tokio::spawn(async move {
            while let Some(batch) = gather(&receive, max).await {
                write(batch).await;
            }
        });
    }
    send
}

/// Queues the request `make` builds around its answer's sender, and waits for the answer.
async fn ask<R, T>(
    queue: &mpsc::Sender<R>,
    make: impl FnOnce(oneshot::Sender<Result<T, StoreError>>) -> R,
) -> Result<T, StoreError> {
    let (answer, answered) = oneshot::channel();
    queue
        .send(make(answer))
        .await
        .map_err(|_| StoreError::Closing)?;
    answered.await.map_err(|_| StoreError::Closing)?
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
            let (store, counts) = (store.clone(), self.counts.clone());
            start_writers(self.max, move |batch: Vec<CompleteRequest>| {
                let (store, counts) = (store.clone(), counts.clone());
                async move {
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
                    counts.completions.count(batch.len());
                    for (request, result) in batch.into_iter().zip(results) {
                        // A request whose client went away has no one to answer.
                        let _ = request.answer.send(result);
                    }
                }
            })
        })
    }

    fn heartbeats(&self, store: &Arc<dyn Store>) -> &mpsc::Sender<HeartbeatRequest> {
        self.heartbeats.get_or_init(|| {
            let (store, counts) = (store.clone(), self.counts.clone());
            start_writers(self.max, move |batch: Vec<HeartbeatRequest>| {
                let (store, counts) = (store.clone(), counts.clone());
                async move {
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
                    counts.heartbeats.count(batch.len());
                    for (request, reply) in batch.into_iter().zip(replies) {
                        let _ = request.answer.send(reply);
                    }
                }
            })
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
        ask(self.completes(store), |answer| CompleteRequest {
            job,
            token,
            success,
            now_ms,
            answer,
        })
        .await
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
        ask(self.heartbeats(store), |answer| HeartbeatRequest {
            job,
            token,
            lease_ms,
            now_ms,
            answer,
        })
        .await
    }
}
