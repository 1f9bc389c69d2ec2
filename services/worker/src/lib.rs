//! A stateless worker: it claims jobs from a coordinator over HTTP, runs them (the pipeline
//! on the blocking pool), heartbeats while they run, and posts each result or failure with
//! its lease token. It never touches the database. When the coordinator is away it
//! reconnects with capped exponential backoff; on shutdown it stops claiming, lets running
//! jobs finish within a grace period, and hands back the rest so they run again at once.

pub mod execute;

use std::time::Duration;

use la3d_api::{ClaimBody, CompleteBody, ErrorDetail, FailBody, JobKind, JobSuccess, LeasedJob};
pub use la3d_api::{Client, ClientError};
use rand::Rng;
use tokio::sync::watch;
use tokio::task::JoinSet;

pub use execute::{execute, StopFlag};

#[derive(Debug, Clone)]
pub struct WorkerConfig {
    /// Base URL, e.g. `http://127.0.0.1:8080`.
    pub coordinator: String,
    pub token: Option<String>,
    /// Jobs run at once.
    pub slots: usize,
    pub kinds: Vec<JobKind>,
    /// Unique per process start (see [`unique_worker_id`]).
    pub id: String,
    /// How long running jobs may take to finish after shutdown is asked for.
    pub grace: Duration,
    /// Pause between claims when the queue is empty.
    pub idle_poll: Duration,
    /// The models configurations this worker runs, by the names datasets give.
    pub models: std::sync::Arc<la3d_models::ModelCatalogue>,
    /// How long one job (a scene or an object stage) may run; past it the job fails as
    /// `timed_out` (transient: it runs again, and dies after its attempts).
    pub job_timeout: Duration,
    /// How to reach an `https://` coordinator (its CA, this worker's certificate).
    pub tls: la3d_api::client::ClientTls,
    /// At most this many jobs claimed ahead of the free slots while the jobs claimed read
    /// an object store: their files are fetched while the jobs before them run, so a
    /// bucket's round trips are not waited through; as many are held as a fetch's time
    /// covers at the rate jobs run here ([`Pace`]). Local files claim none ahead (nothing
    /// to gain, and a job held ahead is one another worker could be running).
    pub prefetch: usize,
}

impl WorkerConfig {
    pub fn new(coordinator: &str) -> Self {
        Self {
            coordinator: coordinator.trim_end_matches('/').to_string(),
            token: None,
            slots: 2,
            kinds: vec![JobKind::Scene, JobKind::Object],
            id: unique_worker_id(),
            grace: Duration::from_secs(30),
            idle_poll: Duration::from_millis(250),
            models: Default::default(),
            job_timeout: Duration::from_secs(30 * 60),
            tls: Default::default(),
            prefetch: 8,
        }
    }
}

/// `host-pid-random`: unique per process start, so a restarted worker never inherits
/// the identity (and the stalled jobs) of its predecessor.
pub fn unique_worker_id() -> String {
    let host = std::env::var("HOSTNAME")
        .ok()
        .or_else(|| std::fs::read_to_string("/etc/hostname").ok())
        .map(|h| h.trim().to_string())
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "worker".to_string());
    let tag: u32 = rand::random();
    format!("{host}-{}-{tag:08x}", std::process::id())
}

/// What a worker did, for its log line at exit.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Tally {
    pub completed: u64,
    pub failed: u64,
    /// Results refused because the lease was lost (the job is someone else's now).
    pub lost: u64,
    /// Jobs stopped because their dataset was cancelled.
    pub cancelled: u64,
    /// Jobs handed back at shutdown.
    pub released: u64,
}

#[derive(Debug)]
enum JobEnd {
    Completed,
    Failed,
    Lost,
    Cancelled,
    Released,
}

/// Capped exponential backoff with jitter, for reconnecting.
fn backoff(attempt: u32) -> Duration {
    let ms = (100u64 << attempt.min(7)).min(10_000);
    Duration::from_millis((ms as f64 * rand::thread_rng().gen_range(0.8..1.2)) as u64)
}

/// Posts with retries while the coordinator is unreachable (a lost lease is final).
async fn post_until_answered<F, Fut>(mut send: F) -> Result<(), ClientError>
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Result<(), ClientError>>,
{
    let mut attempt = 0;
    loop {
        match send().await {
            Err(ClientError::Unreachable(e)) if attempt < 8 => {
                tracing::warn!("posting a result: {e}; retrying");
                tokio::time::sleep(backoff(attempt)).await;
                attempt += 1;
            }
            other => return other,
        }
    }
}

/// Tells the work to stop and waits until it has; work still waiting for its slot is
/// dropped instead (it holds none).
async fn stop_and_wait<T>(
    stop: &std::sync::atomic::AtomicBool,
    work: &mut tokio::task::JoinHandle<T>,
    started: bool,
    end: JobEnd,
) -> JobEnd {
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    if !started {
        work.abort();
    }
    let _ = work.await;
    end
}

/// What a claimed job's work needs beside the job: its models, the slots it waits for,
/// whether to fetch its files while it waits, and where to record how long both took.
struct JobWork {
    models: std::sync::Arc<la3d_models::ModelCatalogue>,
    slots: std::sync::Arc<tokio::sync::Semaphore>,
    prefetch: bool,
    pace: std::sync::Arc<std::sync::Mutex<Pace>>,
}

/// How long fetching a job's files and running it take here, as moving averages: enough
/// jobs are claimed ahead for their fetches to cover one fetch's time at the rate the
/// slots run jobs (a bucket's 40 ms round trip against a 5 ms job: 8; against a model's
/// 2 s: 1).
#[derive(Debug, Default)]
struct Pace {
    fetch_ms: Option<f64>,
    run_ms: Option<f64>,
}

impl Pace {
    fn record(slot: &mut Option<f64>, ms: f64) {
        *slot = Some(slot.map_or(ms, |m| 0.8 * m + 0.2 * ms));
    }

    /// Jobs to hold ahead of `slots` running ones, at most `cap`.
    fn ahead(&self, slots: usize, cap: usize) -> usize {
        // `--prefetch-jobs 0`: none (and `clamp` below would panic on a bound of 0).
        if cap == 0 {
            return 0;
        }
        let (Some(fetch), Some(run)) = (self.fetch_ms, self.run_ms) else {
            return 1;
        };
        let wanted = (fetch * slots as f64 / run.max(0.1)).ceil();
        (wanted.clamp(1.0, cap as f64)) as usize
    }
}

/// The job's work: its inputs fetched, then a slot, then the pipeline on the blocking pool.
/// The slot's permit goes into the blocking task, so a worker runs at most its slots at
/// once even when the job's end is not waited for.
fn spawn_work(
    job: LeasedJob,
    work: JobWork,
    stop: StopFlag,
    started: tokio::sync::oneshot::Sender<()>,
) -> tokio::task::JoinHandle<Result<JobSuccess, ErrorDetail>> {
    let span = tracing::Span::current();
    tokio::spawn(async move {
        let JobWork {
            models,
            slots,
            prefetch,
            pace,
        } = work;
        let ms = |since: std::time::Instant| since.elapsed().as_secs_f64() * 1e3;
        if prefetch {
            // A fetch that fails only leaves the file to the job's own read, which names it.
            let (job, models) = (job.clone(), models.clone());
            let fetching = std::time::Instant::now();
            let _ = tokio::task::spawn_blocking(move || {
                la3d_pipeline::artifacts::prefetch(&execute::inputs(&job, &models))
            })
            .await;
            if let Ok(mut p) = pace.lock() {
                Pace::record(&mut p.fetch_ms, ms(fetching));
            }
        }
        let permit = slots.acquire_owned().await.map_err(|_| {
            ErrorDetail::transient("worker_shutdown", "the worker stopped running jobs")
        })?;
        let _ = started.send(());
        tokio::task::spawn_blocking(move || {
            let _permit = permit;
            let running = std::time::Instant::now();
            let done = span.in_scope(|| execute(&job, &models, &stop));
            if let Ok(mut p) = pace.lock() {
                Pace::record(&mut p.run_ms, ms(running));
            }
            done
        })
        .await
        .unwrap_or_else(|e| {
            Err(ErrorDetail::permanent(
                "worker_panic",
                format!("the job's task ended abnormally: {e}"),
            ))
        })
    })
}

/// Hands a job that has not started back to the queue, to run again at once elsewhere.
async fn hand_back<T>(
    client: &Client,
    id: i64,
    token: &str,
    stop: &std::sync::atomic::AtomicBool,
    work: &mut tokio::task::JoinHandle<T>,
) -> JobEnd {
    let end = stop_and_wait(stop, work, false, JobEnd::Released).await;
    let _ = client
        .fail(
            id,
            &shutdown(token, "the worker shut down before the job started"),
        )
        .await;
    end
}

/// A job's failure when the worker shuts down before it ends: transient, so it runs again
/// at once elsewhere.
fn shutdown(token: &str, message: &'static str) -> FailBody {
    FailBody {
        token: token.to_string(),
        error: ErrorDetail::transient("worker_shutdown", message),
    }
}

/// Runs one job beside its heartbeats and posts how it ended. A job claimed ahead waits
/// for a slot (heartbeating, its time limit not yet running). The job's slot is held until
/// its work has really ended: when the result is no longer wanted (cancelled, lease lost,
/// time up, shutdown) the stop flag is set and the work is waited for, so a worker never
/// runs more than its slots at once; a job still waiting is dropped at once.
async fn run_job(
    client: Client,
    job: LeasedJob,
    work: JobWork,
    heartbeat_every: Duration,
    time_limit: Duration,
    mut release: watch::Receiver<bool>,
    mut draining: watch::Receiver<bool>,
) -> JobEnd {
    let id = job.id;
    let token = job.lease_token.clone();
    let stop = StopFlag::default();
    let (started_tx, mut started_rx) = tokio::sync::oneshot::channel();
    let mut work = spawn_work(job, work, stop.clone(), started_tx);
    let mut started = false;
    let mut beat = tokio::time::interval(heartbeat_every);
    // After a heartbeat that waited out its limit, the next one is an interval away, not
    // a burst of the ticks it missed.
    beat.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    beat.tick().await;
    // The time limit is the stage's: it starts with the job's slot.
    let deadline = tokio::time::sleep(Duration::from_secs(365 * 24 * 3600));
    tokio::pin!(deadline);
    let fail_with = |error: ErrorDetail| {
        let client = client.clone();
        let body = FailBody {
            token: token.clone(),
            error,
        };
        async move { post_until_answered(|| async { client.fail(id, &body).await.map(|_| ()) }).await }
    };
    // A heartbeat may hang on a link that went quiet (a pooled connection waits for its
    // request timeout); it must not keep the job's result from being posted, so it gets
    // the heartbeat interval and no more.
    let beat_limit = heartbeat_every.max(Duration::from_millis(500));
    loop {
        tokio::select! {
            // A finished job's result goes before a heartbeat that is due at the same
            // time: the heartbeat could only learn what posting the result learns.
            biased;
            done = &mut work => {
                let executed = done.unwrap_or_else(|e| Err(ErrorDetail::permanent(
                    "worker_panic",
                    format!("the job's task ended abnormally: {e}"),
                )));
                let sent = match executed {
                    Ok(success) => {
                        let body = CompleteBody { token: token.clone(), success };
                        post_until_answered(|| client.complete(id, &body)).await.map(|_| JobEnd::Completed)
                    }
                    Err(error) => fail_with(error).await.map(|_| JobEnd::Failed),
                };
                return match sent {
                    Ok(end) => {
                        tracing::debug!(end = ?end, "job posted");
                        end
                    }
                    Err(e) if e.is_lease_lost() => {
                        tracing::warn!("job {id}: lease lost, result discarded");
                        JobEnd::Lost
                    }
                    Err(e) => {
                        tracing::error!("job {id}: result not delivered: {e}");
                        JobEnd::Lost
                    }
                };
            }
            _ = beat.tick() => {
                match tokio::time::timeout(beat_limit, client.heartbeat(id, &token)).await {
                    Err(_) => tracing::warn!("job {id}: heartbeat: no answer within {beat_limit:?}"),
                    Ok(Ok(a)) if a.cancel => {
                        tracing::info!("job {id}: dataset cancelled, stopping");
                        return stop_and_wait(&stop, &mut work, started, JobEnd::Cancelled).await;
                    }
                    Ok(Ok(_)) => {}
                    Ok(Err(e)) if e.is_lease_lost() => {
                        tracing::warn!("job {id}: lease lost, stopping");
                        return stop_and_wait(&stop, &mut work, started, JobEnd::Lost).await;
                    }
                    // The coordinator may be back before the lease ends.
                    Ok(Err(e)) => tracing::warn!("job {id}: heartbeat: {e}"),
                }
            }
            () = &mut deadline => {
                tracing::error!("job {id}: past the time limit of {time_limit:?}, failing it");
                let error = ErrorDetail::transient(
                    "timed_out",
                    format!(
                        "job {id}: the stage ran past this worker's time limit of {} s \
                         (--job-timeout-seconds)",
                        time_limit.as_secs_f64()
                    ),
                );
                let _ = fail_with(error).await;
                return stop_and_wait(&stop, &mut work, started, JobEnd::Failed).await;
            }
            Ok(()) = &mut started_rx, if !started => {
                started = true;
                deadline.as_mut().reset(tokio::time::Instant::now() + time_limit);
            }
            // A job claimed ahead that has not started when the worker begins to drain
            // goes back at once: it could wait out the whole grace period for a slot.
            _ = draining.changed(), if !started => {
                return hand_back(&client, id, &token, &stop, &mut work).await;
            }
            _ = release.changed() => {
                if !started {
                    return hand_back(&client, id, &token, &stop, &mut work).await;
                }
                let body = shutdown(&token, "the worker shut down before the job finished");
                let _ = client.fail(id, &body).await;
                stop.store(true, std::sync::atomic::Ordering::Relaxed);
                return JobEnd::Released;
            }
        }
    }
}

/// Runs until `shutdown` resolves, then drains.
pub async fn run(
    config: WorkerConfig,
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<Tally, ClientError> {
    let client = Client::with_tls(
        &config.coordinator,
        config.token.clone(),
        Duration::from_secs(30),
        &config.tls,
    )?
    .tagged(format!("worker-{}", std::process::id()));
    let (release_tx, release_rx) = watch::channel(false);
    let (draining_tx, draining_rx) = watch::channel(false);
    let slots = std::sync::Arc::new(tokio::sync::Semaphore::new(config.slots));
    // Whether the jobs last claimed read an object store (then jobs are claimed ahead).
    let mut remote = false;
    let pace = std::sync::Arc::new(std::sync::Mutex::new(Pace::default()));
    let mut running: JoinSet<JobEnd> = JoinSet::new();
    let mut tally = Tally::default();
    let mut failures = 0u32;
    tokio::pin!(shutdown);
    let record = |tally: &mut Tally, end: JobEnd| match end {
        JobEnd::Completed => tally.completed += 1,
        JobEnd::Failed => tally.failed += 1,
        JobEnd::Lost => tally.lost += 1,
        JobEnd::Cancelled => tally.cancelled += 1,
        JobEnd::Released => tally.released += 1,
    };
    tracing::info!("worker {} on {}", config.id, config.coordinator);
    'claiming: loop {
        while let Some(end) = running.try_join_next() {
            record(&mut tally, end.unwrap_or(JobEnd::Lost));
        }
        let ahead = match pace.lock() {
            Ok(p) if remote => p.ahead(config.slots, config.prefetch),
            _ => 0,
        };
        let free = (config.slots + ahead).saturating_sub(running.len());
        let mut pause = None;
        if free > 0 {
            let body = ClaimBody {
                worker: config.id.clone(),
                kinds: config.kinds.clone(),
                max: free,
            };
            match client.claim(&body).await {
                Ok(claimed) => {
                    failures = 0;
                    if claimed.jobs.is_empty() {
                        pause = Some(config.idle_poll);
                    }
                    let every = Duration::from_millis(claimed.heartbeat_ms.max(1) as u64);
                    for job in claimed.jobs {
                        remote = execute::reads_object_store(&job);
                        let work = JobWork {
                            models: config.models.clone(),
                            slots: slots.clone(),
                            prefetch: remote,
                            pace: pace.clone(),
                        };
                        let span = tracing::info_span!(
                            "job",
                            id = job.id,
                            kind = %job.kind,
                            dataset = job.dataset,
                        );
                        running.spawn(tracing::Instrument::instrument(
                            run_job(
                                client.clone(),
                                job,
                                work,
                                every,
                                config.job_timeout,
                                release_rx.clone(),
                                draining_rx.clone(),
                            ),
                            span,
                        ));
                    }
                }
                Err(e @ ClientError::Api { status, .. }) if status < 500 => {
                    // The coordinator refuses this worker (bad token, bad kinds): retrying
                    // cannot help.
                    return Err(e);
                }
                Err(e) => {
                    let wait = backoff(failures);
                    failures += 1;
                    tracing::warn!("claim: {e}; retrying in {wait:?}");
                    pause = Some(wait);
                }
            }
        }
        tokio::select! {
            _ = &mut shutdown => break 'claiming,
            Some(end) = running.join_next(), if !running.is_empty() && (free == 0 || pause.is_some()) => {
                record(&mut tally, end.unwrap_or(JobEnd::Lost));
            }
            _ = tokio::time::sleep(pause.unwrap_or(Duration::ZERO)), if pause.is_some() || free > 0 => {}
        }
    }
    // Drain: no more claims; jobs claimed ahead go back at once, running jobs get the
    // grace period, then are handed back.
    let _ = draining_tx.send(true);
    let deadline = tokio::time::sleep(config.grace);
    tokio::pin!(deadline);
    loop {
        tokio::select! {
            next = running.join_next() => match next {
                Some(end) => record(&mut tally, end.unwrap_or(JobEnd::Lost)),
                None => break,
            },
            _ = &mut deadline => {
                let _ = release_tx.send(true);
                while let Some(end) = running.join_next().await {
                    record(&mut tally, end.unwrap_or(JobEnd::Lost));
                }
                break;
            }
        }
    }
    tracing::info!("worker {} stopped: {tally:?}", config.id);
    Ok(tally)
}

#[cfg(test)]
mod tests {
    use super::Pace;

    #[test]
    fn jobs_ahead_cover_a_fetch_at_the_rate_jobs_run() {
        let unknown = Pace::default();
        assert_eq!(unknown.ahead(1, 8), 1);
        assert_eq!(unknown.ahead(1, 0), 0);
        let bucket = Pace {
            fetch_ms: Some(40.0),
            run_ms: Some(5.0),
        };
        assert_eq!(bucket.ahead(1, 16), 8);
        assert_eq!(bucket.ahead(2, 16), 16);
        assert_eq!(bucket.ahead(2, 8), 8);
        assert_eq!(bucket.ahead(1, 0), 0, "--prefetch-jobs 0 holds none ahead");
        let model = Pace {
            fetch_ms: Some(40.0),
            run_ms: Some(2000.0),
        };
        assert_eq!(model.ahead(4, 8), 1);
        let mut p = Pace::default();
        Pace::record(&mut p.run_ms, 10.0);
        Pace::record(&mut p.run_ms, 20.0);
        assert_eq!(p.run_ms, Some(12.0));
    }
}
