//! `la3d bench-submit`: a COCO-train-sized submission. Writes a synthetic instances file of
//! COCO train2017's shape (118,000 images, about 860,000 annotations), starts a real `la3d
//! serve` on the store given, submits the file, and prints how long the submission took,
//! the jobs it made and the coordinator's resident memory before and at its peak.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use la3d_api::{Client, SubmitDataset};

#[derive(clap::Args)]
pub struct Args {
    /// The job store the coordinator uses: `sqlite://FILE` or `postgres://...`.
    #[arg(long)]
    db: String,
    /// Images of the synthetic file (7 to 8 annotations each; 118,000 is COCO train's).
    #[arg(long, default_value_t = 118_000)]
    images: usize,
    /// The synthetic file's seed.
    #[arg(long, default_value_t = 7)]
    seed: u64,
}

/// Resident set size of a process, KiB (Linux): now (`VmRSS`) or at its peak (`VmHWM`).
fn rss_kib(pid: u32, field: &str) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    status
        .lines()
        .find_map(|l| l.strip_prefix(field))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
}

/// The coordinator, stopped when the bench ends however it ends.
struct Server(std::process::Child);

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// The scratch folder, removed when the bench ends.
struct Scratch(std::path::PathBuf);

impl Scratch {
    fn path(&self) -> &std::path::Path {
        &self.0
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

pub fn run(args: &Args) -> Result<()> {
    let dir = Scratch(std::env::temp_dir().join(format!(
        "la3d-bench-submit-{}-{}",
        std::process::id(),
        la3d_coordinator::now_ms()
    )));
    std::fs::create_dir_all(dir.path().join("images"))
        .with_context(|| format!("creating {}", dir.path().display()))?;
    let coco = dir.path().join("instances.json");
    let bytes = la3d_formats::scenarios::synthetic_instances_json(args.images, 7, 24, args.seed);
    let file_mb = bytes.len() as f64 / 1e6;
    std::fs::write(&coco, &bytes).with_context(|| format!("writing {}", coco.display()))?;
    drop(bytes);
    println!(
        "seed {}: {} images, {file_mb:.0} MB of COCO instances",
        args.seed, args.images
    );

    let mut server = Server(
        Command::new(std::env::current_exe()?)
            .args([
                "serve",
                "--db",
                &args.db,
                "--listen",
                "127.0.0.1:0",
                "--data-root",
            ])
            .arg(dir.path())
            .env("LA3D_LOG", "warn")
            .stdout(Stdio::piped())
            .spawn()
            .context("starting la3d serve")?,
    );
    let mut line = String::new();
    BufReader::new(server.0.stdout.take().context("server stdout")?).read_line(&mut line)?;
    let base = line
        .trim()
        .strip_prefix("listening on ")
        .with_context(|| format!("unexpected first line from la3d serve: {line:?}"))?
        .to_string();
    let pid = server.0.id();
    let at_start = rss_kib(pid, "VmRSS:");
    let runtime = tokio::runtime::Runtime::new()?;
    let started = Instant::now();
    let submitted = runtime.block_on(async {
        let client = Client::with_timeout(&base, None, Duration::from_secs(3600))?;
        client
            .submit(&SubmitDataset::new(
                "coco-train-sized",
                coco.display().to_string(),
                dir.path().join("images").display().to_string(),
            ))
            .await
            .context("the submission")
    })?;
    let seconds = started.elapsed().as_secs_f64();
    let peak = rss_kib(pid, "VmHWM:");
    let after = rss_kib(pid, "VmRSS:");
    // What a long-running coordinator keeps: the allocator may give memory back late.
    std::thread::sleep(Duration::from_secs(15));
    let settled = rss_kib(pid, "VmRSS:");
    let progress = runtime.block_on(async {
        Client::with_timeout(&base, None, Duration::from_secs(600))?
            .progress(submitted.id)
            .await
            .context("the dataset's progress")
    })?;
    let jobs: i64 = progress.jobs.values().flat_map(|s| s.values()).sum();
    let mib = |k: Option<u64>| k.unwrap_or(0) as f64 / 1024.0;
    println!(
        "submitted {} objects ({} selected) of {} images as {jobs} jobs in {seconds:.1} s \
         ({:.0} objects/s); coordinator RSS {:.1} MiB at start, {:.1} MiB at its peak \
         ({:.2}x the file), {:.1} MiB after, {:.1} MiB 15 s later",
        progress.objects_total,
        progress.selected,
        args.images,
        progress.objects_total as f64 / seconds,
        mib(at_start),
        mib(peak),
        mib(peak) * 1024.0 * 1024.0 / (file_mb * 1e6),
        mib(after),
        mib(settled),
    );
    Ok(())
}
