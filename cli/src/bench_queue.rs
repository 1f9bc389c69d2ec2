//! `la3d bench-queue`: the job queue's throughput. No-op jobs go straight into the store;
//! a real `la3d serve` process serves them; concurrent HTTP workers on loopback run each
//! job's lifecycle (claim, heartbeat, complete). Prints lifecycles per second, the
//! coordinator's peak resident memory, each call's rate and latency (p50, p99) and, on
//! PostgreSQL, lifecycles per WAL fsync. Every job must be completed exactly once (a job
//! handed to two leases would be completed twice, or refused to one of them, and fail the
//! run). `--workers 1000` is the load test of a thousand workers in one process.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use la3d_api::{ClaimBody, CompleteBody, JobState, JobSuccess};
use la3d_store::{JobKind, NewDataset, NewJob, Queue, Reports, SqlStore};
use la3d_worker::Client;

#[derive(clap::Args)]
pub struct Args {
    /// The job store the coordinator uses: `sqlite://FILE` or `postgres://...`.
    #[arg(long)]
    db: String,
    /// No-op jobs to run.
    #[arg(long, default_value_t = 100_000)]
    jobs: usize,
    /// Concurrent HTTP workers.
    #[arg(long, default_value_t = 32)]
    workers: usize,
    /// Jobs per claim.
    #[arg(long, default_value_t = 4)]
    batch: usize,
    /// The coordinator's `--write-batch` (1: every completion and heartbeat its own
    /// transaction, as before batching).
    #[arg(long, default_value_t = la3d_coordinator::batch::DEFAULT_BATCH)]
    write_batch: usize,
    /// Append the result as one JSON line to this file.
    #[arg(long)]
    json: Option<std::path::PathBuf>,
}

/// Seconds each call of a worker's lifecycles waited for its answer.
#[derive(Default)]
struct Latencies {
    claim: Vec<f64>,
    heartbeat: Vec<f64>,
    complete: Vec<f64>,
}

/// Peak resident set size of a process, KiB (Linux).
fn peak_rss_kib(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
}

pub fn run(args: &Args) -> Result<()> {
    if args.workers == 0 || args.batch == 0 {
        bail!("--workers and --batch must be at least 1");
    }
    let runtime = tokio::runtime::Runtime::new()?;
    runtime.block_on(async {
        let store = SqlStore::connect(&args.db)
            .await
            .with_context(|| format!("opening {}", la3d_store::redact_url(&args.db)))?;
        let loaded = Instant::now();
        let new = NewDataset {
            name: format!("bench-queue-{}", la3d_coordinator::now_ms()),
            spec: serde_json::json!({}),
            images_total: 0,
            objects_total: 0,
            jobs: (0..args.jobs)
                .map(|i| NewJob {
                    kind: JobKind::Noop,
                    image_key: i as i64,
                    image_id: 0,
                    annotation_id: None,
                    payload: serde_json::Value::Null.into(),
                })
                .collect(),
            skipped: Vec::new(),
            max_attempts: 5,
        };
        let dataset = store.create_dataset(&new, la3d_coordinator::now_ms()).await?.id;
        drop(new);
        let load_s = loaded.elapsed().as_secs_f64();

        let mut server = Command::new(std::env::current_exe()?)
            .args(["serve", "--db", &args.db, "--listen", "127.0.0.1:0", "--lease-seconds", "60"])
            .args(["--write-batch", &args.write_batch.to_string()])
            .env("LA3D_LOG", "warn")
            .stdout(Stdio::piped())
            .spawn()
            .context("starting la3d serve")?;
        let mut line = String::new();
        BufReader::new(server.stdout.take().context("server stdout")?).read_line(&mut line)?;
        let base = line
            .trim()
            .strip_prefix("listening on ")
            .with_context(|| format!("unexpected first line from la3d serve: {line:?}"))?
            .to_string();
        let rss_before = peak_rss_kib(server.id());
        let syncs_before = store.wal_syncs().await?;
        let done = Arc::new(AtomicU64::new(0));
        let started = Instant::now();
        let mut tasks = Vec::new();
        for w in 0..args.workers {
            let client = Client::new(&base, None)?;
            let done = done.clone();
            let batch = args.batch;
            tasks.push(tokio::spawn(async move {
                let claim = ClaimBody {
                    worker: format!("bench-{w}"),
                    kinds: vec![JobKind::Noop],
                    max: batch,
                };
                let mut took = Latencies::default();
                loop {
                    let asked = Instant::now();
                    let claimed = client.claim(&claim).await?;
                    took.claim.push(asked.elapsed().as_secs_f64());
                    if claimed.jobs.is_empty() {
                        return Ok::<_, la3d_worker::ClientError>(took);
                    }
                    for job in claimed.jobs {
                        let asked = Instant::now();
                        client.heartbeat(job.id, &job.lease_token).await?;
                        took.heartbeat.push(asked.elapsed().as_secs_f64());
                        let asked = Instant::now();
                        client
                            .complete(
                                job.id,
                                &CompleteBody {
                                    token: job.lease_token,
                                    success: JobSuccess::ok(),
                                },
                            )
                            .await?;
                        took.complete.push(asked.elapsed().as_secs_f64());
                        done.fetch_add(1, Ordering::Relaxed);
                    }
                }
            }));
        }
        let mut took = Latencies::default();
        for t in tasks {
            let one = t.await??;
            took.claim.extend(one.claim);
            took.heartbeat.extend(one.heartbeat);
            took.complete.extend(one.complete);
        }
        let seconds = started.elapsed().as_secs_f64();
        let peak = peak_rss_kib(server.id());
        let _ = Command::new("kill")
            .args(["-TERM", &server.id().to_string()])
            .status();
        let _ = server.wait();
        // The server's sessions report their WAL statistics as they end.
        tokio::time::sleep(std::time::Duration::from_millis(500)).await;
        let syncs = match (syncs_before, store.wal_syncs().await?) {
            (Some(before), Some(after)) => Some(after - before),
            _ => None,
        };
        let completed = done.load(Ordering::Relaxed);
        let counts = store.dataset_counts(dataset, 0, 0).await?;
        let succeeded: i64 = counts
            .jobs
            .iter()
            .filter(|(_, s, _)| *s == JobState::Succeeded)
            .map(|(_, _, n)| n)
            .sum();
        if succeeded != args.jobs as i64 || completed != args.jobs as u64 {
            bail!("{succeeded} jobs succeeded and {completed} were completed, of {}", args.jobs);
        }
        let rate = completed as f64 / seconds;
        let backend = format!("{:?}", store.backend()).to_lowercase();
        // Lifecycles per WAL flush: what batching completions and heartbeats buys on a
        // durable PostgreSQL (each flush is an fsync; compare with the disk's own rate).
        let per_sync = syncs
            .filter(|n| *n > 0)
            .map(|n| completed as f64 / n as f64);
        let fsync_text = match (syncs, per_sync) {
            (Some(n), Some(per)) => format!(
                "  WAL fsyncs {n} ({:.0}/s), {per:.2} lifecycles per fsync (goal >= 2)",
                n as f64 / seconds
            ),
            _ => String::new(),
        };
        println!(
            "{backend:<9} {:>8} jobs  {:>3} workers  batch {:>2}  write batch {:>3}  {:>8.0} lifecycles/s  {:>6.1} s  coordinator peak RSS {:>7.1} MiB (at start {:.1} MiB)  load {:.1} s  (goal >= 2000/s){fsync_text}",
            args.jobs,
            args.workers,
            args.batch,
            args.write_batch,
            rate,
            seconds,
            peak.unwrap_or(0) as f64 / 1024.0,
            rss_before.unwrap_or(0) as f64 / 1024.0,
            load_s,
        );
        // Each call of the lifecycle: how many a second the coordinator answered, and how
        // long a worker waited for the answer.
        let mut calls = serde_json::Map::new();
        for (name, times) in [
            ("claim", &mut took.claim),
            ("heartbeat", &mut took.heartbeat),
            ("complete", &mut took.complete),
        ] {
            times.sort_by(f64::total_cmp);
            let at = |q: f64| {
                let i = ((times.len() as f64 - 1.0) * q).round() as usize;
                times.get(i).copied().unwrap_or(0.0) * 1e3
            };
            println!(
                "          {name:<9} {:>8.0} /s  p50 {:>7.2} ms  p99 {:>7.2} ms  max {:>7.2} ms",
                times.len() as f64 / seconds,
                at(0.5),
                at(0.99),
                at(1.0)
            );
            calls.insert(
                name.into(),
                serde_json::json!({"per_s": times.len() as f64 / seconds,
                    "p50_ms": at(0.5), "p99_ms": at(0.99), "max_ms": at(1.0)}),
            );
        }
        if let Some(path) = &args.json {
            use std::io::Write;
            let mut f = std::fs::OpenOptions::new().create(true).append(true).open(path)?;
            writeln!(
                f,
                "{}",
                serde_json::json!({
                    "backend": backend, "jobs": args.jobs, "workers": args.workers,
                    "batch": args.batch, "write_batch": args.write_batch, "lifecycles_per_s": rate, "seconds": seconds,
                    "peak_rss_kib": peak, "start_rss_kib": rss_before,
                    "wal_fsyncs": syncs, "lifecycles_per_fsync": per_sync, "calls": calls,
                })
            )?;
        }
        Ok(())
    })
}
