//! `la3d bench-submit`: a COCO-train-sized submission. Writes a synthetic instances file of
//! COCO train2017's shape (118,000 images, about 860,000 annotations), starts a real `la3d
//! serve` on the store given, submits the file, and prints how long the submission took,
//! the jobs it made and the coordinator's resident memory before and at its peak. With
//! `--export`, every job is then finished through the store itself (a scene result with
//! the image's camera, a box for every selected object, as a worker writes them), a fresh
//! coordinator is started on the store, and the export is streamed from it: its time, its
//! size and that coordinator's peak memory, which must not grow with the boxes.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use la3d_api::{Client, JobKind, JobSuccess, SubmitDataset};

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
    /// Then finish every job and stream the export from a fresh coordinator.
    #[arg(long)]
    export: bool,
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

/// `la3d serve` on `db` with `root` as its data root: the process and its base URL.
fn serve(db: &str, root: &std::path::Path) -> Result<(Server, String)> {
    let mut server = Server(
        Command::new(std::env::current_exe()?)
            .args([
                "serve",
                "--db",
                db,
                "--listen",
                "127.0.0.1:0",
                "--data-root",
            ])
            .arg(root)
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
    Ok((server, base))
}

/// A worker's answer to a claimed job, made without running the pipeline: the scene's
/// camera (focal the image's longer side, principal point at its centre) and a 1 m box
/// 5 m in front of it for each object.
fn finished(job: &la3d_store::ClaimedJob) -> Result<JobSuccess> {
    use la3d_formats::coco3d::{annotation_from_box, AnnotationSource};
    use la3d_pipeline::jobs::{
        coco3d_image, DepthSource, ObjectOutcome, ObjectPayload, ScenePayload, SceneResult,
        SceneSummary,
    };
    let camera = |w: u32, h: u32| {
        let f = f64::from(w.max(h));
        [
            [f, 0.0, f64::from(w) / 2.0],
            [0.0, f, f64::from(h) / 2.0],
            [0.0, 0.0, 1.0],
        ]
    };
    match job.kind {
        JobKind::Scene => {
            let payload: ScenePayload = serde_json::from_value(job.payload.clone())?;
            let (w, h) = (payload.image.width, payload.image.height);
            let k = camera(w, h);
            let pinhole = la3d_geometry::camera::PinholeCamera::from_k(k, w, h)?;
            let result = SceneResult {
                image: coco3d_image(payload.position, &payload.image, &pinhole),
                summary: SceneSummary {
                    k,
                    width: w,
                    height: h,
                    depth_source: DepthSource::DepthMap,
                    alignment_scale: 1.0,
                    alignment_shift: 0.0,
                    ground: None,
                },
            };
            Ok(JobSuccess {
                outcome: "ok".into(),
                result: serde_json::to_value(&result)?,
                ..JobSuccess::ok()
            })
        }
        JobKind::Object => {
            let payload: ObjectPayload = serde_json::from_value(job.payload.clone())?;
            let (w, h) = (payload.image.width, payload.image.height);
            let pinhole = la3d_geometry::camera::PinholeCamera::from_k(camera(w, h), w, h)?;
            let image = coco3d_image(payload.position, &payload.image, &pinhole);
            // The synthetic file names its categories "class N" after COCO's ids.
            let category = la3d_formats::categories::by_name(&payload.category_name)
                .or_else(|| {
                    u32::try_from(payload.annotation.category_id)
                        .ok()
                        .and_then(la3d_formats::categories::by_coco_id)
                })
                .or_else(|| la3d_formats::categories::by_name("chair"))
                .context("no category")?;
            let b = la3d_geometry::Box3D::new(
                la3d_geometry::Point3::new(0.0, 0.0, 5.0),
                [1.0, 1.0, 1.0],
                la3d_geometry::Rotation3::identity(),
            )?;
            let annotation = annotation_from_box(
                &AnnotationSource {
                    id: la3d_formats::categories::COCO3D_ANNOTATION_ID_START_VAL
                        + payload.annotation.id,
                    image: &image,
                    category,
                    coco_bbox_xywh: payload.annotation.bbox.as_slice().try_into().ok(),
                    coco_annotation_id: Some(payload.annotation.id),
                    score: Some(0.5),
                    diagnostics: Some(serde_json::json!({"bench": "bench-submit --export"})),
                },
                &b,
            )?;
            Ok(JobSuccess {
                outcome: "box".into(),
                result: serde_json::to_value(ObjectOutcome::Labelled {
                    annotation: Box::new(annotation),
                })?,
                score: Some(0.5),
                ..JobSuccess::ok()
            })
        }
        other => anyhow::bail!("a {other:?} job in a labelling dataset"),
    }
}

/// Every job of the store finished as [`finished`] answers it, claims of 500 and their
/// completions in one batch each; the jobs finished.
async fn finish_all(db: &str) -> Result<usize> {
    use la3d_store::{ClaimRequest, Completion, Queue};
    let store = la3d_store::SqlStore::connect(db).await?;
    let mut done = 0;
    loop {
        let claimed = store
            .claim(&ClaimRequest {
                worker: "bench-submit",
                kinds: &[JobKind::Scene, JobKind::Object],
                max: 500,
                lease_ms: 3_600_000,
                now_ms: la3d_coordinator::now_ms(),
            })
            .await?;
        if claimed.is_empty() {
            return Ok(done);
        }
        let answers = claimed.iter().map(finished).collect::<Result<Vec<_>>>()?;
        let batch: Vec<Completion> = claimed
            .iter()
            .zip(&answers)
            .map(|(job, success)| Completion {
                job: job.id,
                token: &job.lease_token,
                success,
            })
            .collect();
        for result in store
            .complete_batch(&batch, la3d_coordinator::now_ms())
            .await
        {
            result?;
        }
        done += claimed.len();
    }
}

/// Finishes every job, then streams the export from a coordinator started afresh (its
/// peak memory is the export's alone) and prints the figures.
fn export(
    db: &str,
    root: &std::path::Path,
    dataset: i64,
    runtime: &tokio::runtime::Runtime,
) -> Result<()> {
    let started = Instant::now();
    let jobs = runtime.block_on(finish_all(db))?;
    println!(
        "finished {jobs} jobs through the store in {:.1} s",
        started.elapsed().as_secs_f64()
    );
    let (server, base) = serve(db, root)?;
    let pid = server.0.id();
    let at_start = rss_kib(pid, "VmRSS:");
    let started = Instant::now();
    let mut counter = Counted::default();
    runtime.block_on(async {
        Client::with_timeout(&base, None, Duration::from_secs(3600))?
            .export_into(dataset, &mut counter)
            .await
            .context("the export")
    })?;
    let seconds = started.elapsed().as_secs_f64();
    let peak = rss_kib(pid, "VmHWM:");
    let mib = |k: Option<u64>| k.unwrap_or(0) as f64 / 1024.0;
    println!(
        "exported {} boxes, {:.0} MB, in {seconds:.1} s ({:.0} boxes/s); a fresh coordinator's \
         RSS {:.1} MiB at start, {:.1} MiB at its peak",
        counter.boxes,
        counter.bytes as f64 / 1e6,
        counter.boxes as f64 / seconds,
        mib(at_start),
        mib(peak),
    );
    drop(server);
    Ok(())
}

/// The export's bytes, counted and dropped; its boxes counted by their `"bbox3D_cam"` key.
#[derive(Default)]
struct Counted {
    bytes: u64,
    boxes: u64,
    /// The end of the last chunk, for a key cut between two.
    tail: Vec<u8>,
}

impl std::io::Write for Counted {
    fn write(&mut self, chunk: &[u8]) -> std::io::Result<usize> {
        const KEY: &[u8] = b"\"bbox3D_cam\"";
        self.bytes += chunk.len() as u64;
        let mut joined = std::mem::take(&mut self.tail);
        joined.extend_from_slice(chunk);
        self.boxes += joined.windows(KEY.len()).filter(|w| *w == KEY).count() as u64;
        let keep = joined.len().min(KEY.len() - 1);
        self.tail = joined[joined.len() - keep..].to_vec();
        Ok(chunk.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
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

    let (server, base) = serve(&args.db, dir.path())?;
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
    drop(server);
    if args.export {
        export(&args.db, dir.path(), submitted.id, &runtime)?;
    }
    Ok(())
}
