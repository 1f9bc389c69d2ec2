//! `la3d label`: the embedded mode. A coordinator on loopback, a SQLite job store beside
//! the output and N workers, all in this process, doing exactly what a cluster does. Run
//! it again after a crash and it resumes where it stopped: the store remembers every
//! finished job.

use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use la3d_api::{DatasetState, Failures, Progress, SubmitDataset, UnlabelledList};
use la3d_coordinator::Config;
use la3d_store::{Queue, Reports, SqlStore};
use la3d_worker::WorkerConfig;
use serde_json::json;

#[derive(clap::Args)]
pub struct Args {
    /// COCO instances JSON (masks from its segmentations).
    #[arg(
        long,
        required_unless_present_any = ["omni3d", "photos"],
        conflicts_with_all = ["omni3d", "photos"]
    )]
    coco: Option<PathBuf>,
    /// An Omni3D-style file instead: images with K and 2D boxes, no masks. Each box's mask
    /// comes from the models file's `[segmentation]` model, and each image's K wins over
    /// estimated intrinsics; the COCO file made from them is kept as OUT.coco.json.
    #[arg(long, conflicts_with = "photos")]
    omni3d: Option<PathBuf>,
    /// A folder of photos (.jpg, .jpeg, .png) with no annotations at all: the objects of
    /// `--categories` in each are found by the models file's `[detection]` model and
    /// segmented by its `[segmentation]` model; the COCO file made from them is kept as
    /// OUT.coco.json.
    #[arg(long, requires = "categories", conflicts_with = "images")]
    photos: Option<PathBuf>,
    /// With --photos: the categories to find, comma-separated COCO3D names
    /// ("chair,person,potted plant").
    #[arg(long, requires = "photos")]
    categories: Option<String>,
    /// The images folder (default: `images/` beside the COCO or Omni3D file).
    #[arg(long)]
    images: Option<PathBuf>,
    /// The artifacts folder (per image: cam_params.json, depth, objects/...).
    #[arg(long)]
    artifacts: Option<PathBuf>,
    /// Where to write the COCO3D labels.
    #[arg(long)]
    out: PathBuf,
    /// The models file (TOML): which backend serves each model (ONNX, remote, built in;
    /// the README's table). Without one, everything comes from the artifacts folder.
    #[arg(long)]
    models: Option<PathBuf>,
    /// Where depth computed by models is kept for the object jobs (default: `OUT.scenes/`
    /// beside the output).
    #[arg(long)]
    scene_cache: Option<PathBuf>,
    /// Also write every object without a box, with its reason, as JSON.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Workers in this process.
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// How long one job (a scene or an object stage) may run before it fails as
    /// `timed_out` and is tried again, seconds (a model server that never answers, a
    /// mesh that takes forever).
    #[arg(long, default_value_t = 1800.0)]
    job_timeout_seconds: f64,
    /// The job store (default: `sqlite://OUT.la3d.sqlite`, beside the output).
    #[arg(long)]
    db: Option<String>,
    /// Yaw from the minimum-area footprint instead of the reference's PCA.
    #[arg(long)]
    min_area_yaw: bool,
    /// Rescale each image's boxes by the image's scale offset as all the dataset's boxes
    /// estimate it (their sizes against their categories'): the metric AP gains where the
    /// depth's scale is off per image, and loses where it is not (README, "Scale
    /// calibration"); the relative metric cannot see it.
    #[arg(long)]
    calibrate_scale: bool,
    /// Align depth with the reference's scikit-learn RANSAC instead of one-point RANSAC.
    #[arg(long)]
    reference_alignment: bool,
    /// Search the pose over headings even where 2D-3D matches exist.
    #[arg(long)]
    model_free_pose: bool,
    /// Label objects cut by the image border too (the reference's selection skips masks
    /// with 10 or more pixels in the 10-pixel border bands; Omni3D's evaluation counts
    /// objects up to a third truncated).
    #[arg(long)]
    keep_truncated: bool,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
    /// The labeler: LabelAny3D, the OVM3D-Det baseline, or their ensemble (the baseline
    /// for objects whose estimated visibility is low).
    #[arg(long, value_enum, default_value = "labelany3d")]
    method: MethodArg,
    /// Where objects read from an object store are kept (inputs in a bucket), so an
    /// image's object jobs fetch its depth map once.
    #[arg(long, env = "LA3D_OBJECT_CACHE_DIR")]
    object_cache_dir: Option<PathBuf>,
    /// The object cache's bound, MiB (least recently used out first); 0: no cache.
    #[arg(long, env = "LA3D_OBJECT_CACHE_MIB", default_value_t = 2048)]
    object_cache_mib: u64,
    /// At most this many jobs each worker claims ahead of its free slots while its jobs
    /// read an object store, fetching their files while the jobs before them run: as many
    /// as a fetch's time covers at the rate jobs run (local files: none ahead).
    #[arg(long, env = "LA3D_PREFETCH_JOBS", default_value_t = 8)]
    prefetch_jobs: usize,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum MethodArg {
    Labelany3d,
    Baseline,
    Ensemble,
}

/// FNV-1a: a hash that stays the same across builds, so a rerun finds its dataset.
fn stable_hash(text: &str) -> u64 {
    stable_hash_bytes(text.as_bytes())
}

fn stable_hash_bytes(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ u64::from(*b)).wrapping_mul(0x0100_0000_01b3)
    })
}

/// The parts of a run's record that differ, in words.
fn what_changed(before: &serde_json::Value, now: &serde_json::Value) -> String {
    let name = |key: &str| match key {
        "coco" => "the COCO file's path".to_string(),
        "coco_content" => "the COCO file's content".to_string(),
        "images" => "the images folder".to_string(),
        "artifacts" => "the artifacts folder".to_string(),
        "models" => "the models file".to_string(),
        other => other.to_string(),
    };
    let mut changed = Vec::new();
    for key in ["coco", "coco_content", "images", "artifacts", "models"] {
        if before.get(key) != now.get(key) {
            changed.push(name(key));
        }
    }
    for group in ["pipeline", "selection"] {
        let (b, n) = (&before[group], &now[group]);
        let keys: std::collections::BTreeSet<&String> = b
            .as_object()
            .into_iter()
            .chain(n.as_object())
            .flat_map(|o| o.keys())
            .collect();
        for k in keys {
            if b.get(k) != n.get(k) {
                changed.push(format!("{group} setting `{k}`"));
            }
        }
    }
    if changed.is_empty() {
        "something".into()
    } else {
        changed.join(", ")
    }
}

/// A local path made absolute, or an object-store URL (`s3://...`) in its normal form.
fn canonical(path: &Path, what: &str) -> Result<PathBuf> {
    if let Some(url) = la3d_pipeline::artifacts::object_url(path) {
        return la3d_data::ObjectUrl::parse(url)
            .map(|u| PathBuf::from(u.normal()))
            .map_err(|e| anyhow::anyhow!("{what}: {e}"));
    }
    std::fs::canonicalize(path).with_context(|| format!("{what} {}", path.display()))
}

/// A path that must be on this machine (the Omni3D file and the photos folder are read
/// before any job, with the local file system).
fn local(path: &Path, what: &str) -> Result<PathBuf> {
    if la3d_pipeline::artifacts::object_url(path).is_some() {
        bail!(
            "{what} {}: must be a local path (--coco, --images, --artifacts and --scene-cache \
             may be object-store URLs)",
            path.display()
        );
    }
    canonical(path, what)
}

fn bar(p: &Progress, started: Instant) -> String {
    let done = p.objects_done as f64;
    let total = p.selected.max(1) as f64;
    let width = 30;
    let filled = ((done / total) * width as f64).round() as usize;
    let failed: i64 = p.failed.values().sum();
    let eta = p
        .eta_seconds
        .map_or_else(|| "-".to_string(), |s| format!("{s:.0}s"));
    format!(
        "[{}{}] {}/{} objects, {} boxes, {} failed jobs, {:.0}s, ETA {eta}",
        "#".repeat(filled.min(width)),
        " ".repeat(width - filled.min(width)),
        p.objects_done,
        p.selected,
        p.boxes,
        failed,
        started.elapsed().as_secs_f64()
    )
}

fn summary_table(p: &Progress, seconds: f64) -> String {
    let mut rows: Vec<(String, String)> = vec![
        ("images".into(), p.images.to_string()),
        ("objects".into(), p.objects_total.to_string()),
        ("selected".into(), p.selected.to_string()),
        ("boxes".into(), p.boxes.to_string()),
    ];
    for (code, n) in &p.skipped {
        rows.push((format!("skipped: {code}"), n.to_string()));
    }
    for (code, n) in &p.no_box {
        rows.push((format!("no box: {code}"), n.to_string()));
    }
    for (code, n) in &p.failed {
        rows.push((format!("failed jobs: {code}"), n.to_string()));
    }
    for (stage, s) in &p.stage_ms {
        rows.push((
            format!("{stage} ms p50/p90/max"),
            format!("{:.1} / {:.1} / {:.1}", s.p50, s.p90, s.max),
        ));
    }
    if let Ok(plane) = la3d_data::global() {
        let t = &plane.traffic;
        let fetches = t.fetches.load(std::sync::atomic::Ordering::Relaxed);
        let bytes = t.fetched_bytes.load(std::sync::atomic::Ordering::Relaxed);
        let hits = t.cache_hits.load(std::sync::atomic::Ordering::Relaxed);
        if fetches + hits > 0 {
            rows.push(("object store fetches".into(), fetches.to_string()));
            rows.push((
                "object store MB fetched".into(),
                format!("{:.2}", bytes as f64 / 1e6),
            ));
            rows.push(("object cache hits".into(), hits.to_string()));
            rows.push((
                "object store kB per object".into(),
                format!("{:.1}", bytes as f64 / 1e3 / (p.selected.max(1) as f64)),
            ));
        }
    }
    rows.push(("wall time".into(), format!("{seconds:.1} s")));
    let width = rows.iter().map(|(k, _)| k.len()).max().unwrap_or(0);
    rows.iter()
        .map(|(k, v)| format!("  {k:<width$}  {v:>12}\n"))
        .collect()
}

pub fn run(args: &Args) -> Result<()> {
    crate::init_logging("warn");
    if args.workers == 0 {
        bail!("--workers must be at least 1");
    }
    let job_timeout = crate::seconds("job-timeout-seconds", args.job_timeout_seconds)?;
    crate::work::install_data_plane(args.object_cache_dir.as_deref(), args.object_cache_mib)?;
    // Before any work: an output folder that is not there would fail only at the end.
    if la3d_pipeline::artifacts::object_url(&args.out).is_some() {
        bail!(
            "--out {}: must be a local path (la3d label keeps its run state beside it); to \
             put the labels in a bucket, submit the dataset to `la3d serve` and write them \
             with `la3d review export --out`",
            args.out.display()
        );
    }
    if let Some(parent) = args.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        if !parent.is_dir() {
            bail!(
                "--out {}: the folder {} does not exist",
                args.out.display(),
                parent.display()
            );
        }
    }
    let input = match (&args.coco, &args.omni3d, &args.photos) {
        (Some(file), _, _) => canonical(file, "COCO file")?,
        (None, Some(file), _) => local(file, "Omni3D file")?,
        (None, None, Some(dir)) => local(dir, "photos folder")?,
        (None, None, None) => bail!("give --coco, --omni3d or --photos"),
    };
    let images = match (&args.images, &args.photos) {
        (Some(i), _) => canonical(i, "images folder")?,
        (None, Some(_)) => input.clone(),
        (None, None) => input.parent().map(|p| p.join("images")).unwrap_or_default(),
    };
    // Before any model loads: names that are not COCO3D's would find nothing to label.
    let wanted = args
        .categories
        .as_deref()
        .map(crate::photos::categories)
        .transpose()?;
    let artifacts = args
        .artifacts
        .as_ref()
        .map(|a| canonical(a, "artifacts folder"))
        .transpose()?;
    let models = match &args.models {
        Some(file) => la3d_models::ModelsConfig::load(file)?,
        None => la3d_models::ModelsConfig::default(),
    };
    let scene_cache = if models.scene_from_artifacts() && args.scene_cache.is_none() {
        None
    } else {
        let dir = args
            .scene_cache
            .clone()
            .unwrap_or_else(|| PathBuf::from(format!("{}.scenes", args.out.display())));
        if la3d_pipeline::artifacts::object_url(&dir).is_none() {
            std::fs::create_dir_all(&dir)
                .with_context(|| format!("scene cache {}", dir.display()))?;
        }
        Some(canonical(&dir, "scene cache")?)
    };
    let models_json = serde_json::to_value(&models)?;
    // This process is the deployment: its models file is the one configuration offered.
    let mut catalogue = la3d_models::ModelCatalogue::default();
    let models_name = args.models.as_ref().map(|_| "run");
    if let Some(name) = models_name {
        catalogue.insert(name, models.clone())?;
    }
    // Every model is loaded and checked before the first job, not found wrong by each.
    if let Some(file) = &args.models {
        la3d_worker::execute::preload(&catalogue)
            .with_context(|| format!("models file {}", file.display()))?;
    }
    let derived = PathBuf::from(format!("{}.coco.json", args.out.display()));
    let coco = match (&args.omni3d, &wanted) {
        (Some(_), _) => {
            masks_from_boxes(&input, &images, &models, &derived, args.quiet)?;
            canonical(&derived, "COCO file")?
        }
        (None, Some(wanted)) => {
            crate::photos::detect_and_segment(&images, wanted, &models, &derived, args.quiet)?;
            canonical(&derived, "COCO file")?
        }
        (None, None) => input,
    };
    let db = args
        .db
        .clone()
        .unwrap_or_else(|| format!("sqlite://{}.la3d.sqlite", args.out.display()));
    let method = match args.method {
        MethodArg::Labelany3d => "labelany3d",
        MethodArg::Baseline => "baseline",
        MethodArg::Ensemble => "ensemble",
    };
    let pipeline = json!({
        "calibrate_scale": args.calibrate_scale,
        "min_area_yaw": args.min_area_yaw,
        "reference_alignment": args.reference_alignment,
        "method": method,
        "model_free_pose": args.model_free_pose,
    });
    let selection = if args.keep_truncated {
        json!({"max_border_pixels": u64::MAX})
    } else {
        json!({})
    };
    let coco_bytes = la3d_pipeline::artifacts::read_file(&coco)?;
    let record = json!({
        "coco": coco.display().to_string(),
        "coco_content": format!("{:016x}", stable_hash_bytes(&coco_bytes)),
        "images": images.display().to_string(),
        "artifacts": artifacts.as_ref().map(|a| a.display().to_string()),
        "pipeline": pipeline,
        "selection": selection,
        "models": models_json,
    });
    let name = format!(
        "label {} #{:016x}",
        coco.file_name()
            .map(|f| f.to_string_lossy())
            .unwrap_or_default(),
        stable_hash(&record.to_string())
    );
    let record_path = PathBuf::from(format!("{}.la3d.run.json", args.out.display()));
    // The folders are roots themselves (a bucket's prefix cannot be asked whether it is a
    // folder); the COCO file's folder is.
    let mut roots: Vec<PathBuf> = [
        (Some(&coco), false),
        (Some(&images), true),
        (artifacts.as_ref(), true),
        (scene_cache.as_ref(), true),
    ]
    .into_iter()
    .filter_map(|(p, folder)| p.map(|p| (p, folder)))
    .filter_map(|(p, folder)| {
        let url = la3d_pipeline::artifacts::object_url(p).is_some();
        if (url && folder) || p.is_dir() {
            Some(p.clone())
        } else {
            p.parent().map(Path::to_path_buf)
        }
    })
    .collect();
    roots.dedup();
    let started = Instant::now();
    let runtime = tokio::runtime::Runtime::new()?;
    let progress = runtime.block_on(async {
        let store =
            Arc::new(SqlStore::connect(&db).await.with_context(|| {
                format!("opening the job store {}", la3d_store::redact_url(&db))
            })?);
        // A store holding another run (other inputs or settings) is not resumed: its boxes
        // would be another dataset's. What changed is named from the run's record.
        let stored = store.datasets().await?;
        if let Some(other) = stored.iter().find(|d| d.name != name) {
            let before: Option<serde_json::Value> = std::fs::read(&record_path)
                .ok()
                .and_then(|b| serde_json::from_slice(&b).ok());
            let changed = before.map_or_else(
                || "the inputs or settings".to_string(),
                |b| what_changed(&b, &record),
            );
            bail!(
                "{}: the run stored there ({:?}) was made from other inputs or settings: {changed} \
                 changed. Give another --out, or remove {} and {} to start over",
                la3d_store::redact_url(&db),
                other.name,
                la3d_store::redact_url(&db),
                record_path.display()
            );
        }
        if stored.is_empty() {
            std::fs::write(&record_path, serde_json::to_vec_pretty(&record)?)
                .with_context(|| format!("writing {}", record_path.display()))?;
        }
        // Only this process uses this store: whatever was running belonged to a run that
        // stopped, so it runs again now rather than after its lease.
        let released = store
            .release_all_running(la3d_coordinator::now_ms())
            .await?;
        if released > 0 && !args.quiet {
            eprintln!("resuming: {released} jobs were running when the last run stopped");
        }
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
        let base = format!("http://{}", listener.local_addr()?);
        // The embedded coordinator is reachable by anything on this machine, browsers
        // included: tokens of its own, unguessable and never printed, and loopback names.
        let admin_token = random_token();
        let worker_token = random_token();
        let config = Config {
            data_roots: roots,
            lease_ms: 60_000,
            models: catalogue.clone(),
            admin_token: Some(admin_token.clone()),
            worker_token: Some(worker_token.clone()),
            allowed_hosts: crate::serve::allowed_hosts(&listener.local_addr()?, &[]),
            // This process is its only reader: a cached answer would only tell it late
            // (up to the cache's second) that the run is done.
            progress_cache_ms: 0,
            ..Config::default()
        };
        let (stop_server, server_stopped) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(la3d_coordinator::serve(
            store.clone(),
            config,
            listener,
            async {
                let _ = server_stopped.await;
            },
        ));
        let client = la3d_api::Client::new(&base, Some(admin_token.clone()))?.tagged("label");
        let submitted = client
            .submit(&SubmitDataset {
                name: name.clone(),
                coco: coco.display().to_string(),
                images: images.display().to_string(),
                artifacts: artifacts.as_ref().map(|a| a.display().to_string()),
                scene_cache: scene_cache.as_ref().map(|a| a.display().to_string()),
                models: models_name.map(str::to_string),
                pipeline: Some(pipeline.clone()),
                selection: Some(selection.clone()),
            })
            .await?;
        let id = submitted.id;
        // Running la3d label again on a run that was cancelled is asking for it to go on.
        if submitted.progress.state == DatasetState::Cancelled {
            client
                .resume(id)
                .await
                .context("resuming the cancelled run")?;
            if !args.quiet {
                eprintln!("the last run was cancelled: resuming it");
            }
        }
        if !submitted.created && !args.quiet {
            eprintln!(
                "resuming dataset {id}: {} of {} objects already done",
                submitted.progress.objects_done, submitted.progress.selected
            );
        }
        let mut workers = Vec::new();
        for _ in 0..args.workers {
            let (tx, rx) = tokio::sync::oneshot::channel::<()>();
            let config = WorkerConfig {
                slots: 1,
                idle_poll: Duration::from_millis(50),
                models: Arc::new(catalogue.clone()),
                token: Some(worker_token.clone()),
                job_timeout,
                prefetch: args.prefetch_jobs,
                ..WorkerConfig::new(&base)
            };
            workers.push((
                tx,
                tokio::spawn(la3d_worker::run(config, async {
                    let _ = rx.await;
                })),
            ));
        }
        let tty = std::io::stderr().is_terminal() && !args.quiet;
        let progress = loop {
            let p: Progress = client.progress(id).await?;
            if tty {
                eprint!("\r{}", bar(&p, started));
                let _ = std::io::stderr().flush();
            }
            if matches!(p.state, DatasetState::Done | DatasetState::Cancelled) {
                if tty {
                    eprintln!();
                }
                break p;
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        };
        for (tx, handle) in workers {
            let _ = tx.send(());
            handle.await??;
        }
        let tmp = args.out.with_extension("json.partial");
        let mut file = std::io::BufWriter::new(
            std::fs::File::create(&tmp).with_context(|| format!("writing {}", tmp.display()))?,
        );
        client
            .export_into(id, &mut file)
            .await
            .with_context(|| format!("writing {}", tmp.display()))?;
        file.flush()?;
        drop(file);
        std::fs::rename(&tmp, &args.out)
            .with_context(|| format!("writing {}", args.out.display()))?;
        // What a run without a box failed on: asked only then.
        let failures: Option<Failures> = if progress.boxes == 0 {
            Some(client.failures(id).await?)
        } else {
            None
        };
        let unlabelled: Option<UnlabelledList> = if args.report.is_some() || progress.boxes == 0 {
            Some(client.unlabelled(id).await?)
        } else {
            None
        };
        if let (Some(path), Some(unlabelled)) = (&args.report, &unlabelled) {
            let report = json!({
                "images": progress.images,
                "objects": progress.objects_total,
                "selected": progress.selected,
                "boxes": progress.boxes,
                "unlabelled": unlabelled.objects,
            });
            std::fs::write(path, serde_json::to_vec_pretty(&report)?)
                .with_context(|| format!("writing {}", path.display()))?;
        }
        let _ = stop_server.send(());
        server.await??;
        Ok::<_, anyhow::Error>((progress, failures, unlabelled))
    })?;
    let (progress, failures, unlabelled) = progress;
    if progress.state == DatasetState::Cancelled {
        bail!(
            "the run was cancelled (dataset {:?}): {} of {} objects were done, {} boxes written to {}",
            progress.name,
            progress.objects_done,
            progress.selected,
            progress.boxes,
            args.out.display()
        );
    }
    if let Some(message) = all_failed_on_models(&progress, failures.as_ref(), unlabelled.as_ref()) {
        bail!(
            "no object got a box: every one failed on the models ({} selected); the first error: {message}",
            progress.selected
        );
    }
    println!(
        "{} boxes for {} selected objects written to {}",
        progress.boxes,
        progress.selected,
        args.out.display()
    );
    print!(
        "{}",
        summary_table(&progress, started.elapsed().as_secs_f64())
    );
    Ok(())
}

/// 32 random bytes as hex.
fn random_token() -> String {
    use rand::RngCore;
    let mut bytes = [0u8; 32];
    rand::thread_rng().fill_bytes(&mut bytes);
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Segments every box of an Omni3D-style file with the run's segmentation model, an image
/// at a time (encoded once for all its boxes), and writes the COCO file of those masks and
/// the images' K to `out`.
fn masks_from_boxes(
    file: &Path,
    images: &Path,
    config: &la3d_models::ModelsConfig,
    out: &Path,
    quiet: bool,
) -> Result<()> {
    let bytes = std::fs::read(file).with_context(|| format!("reading {}", file.display()))?;
    // The list form names no files: `<image_id>.jpg` (or .jpeg, .png) in the images folder.
    let file_of = |id: u64| -> Result<String, la3d_formats::boxes::NoImageFile> {
        ["jpg", "jpeg", "png"]
            .iter()
            .map(|ext| format!("{id}.{ext}"))
            .find(|name| images.join(name).is_file())
            .ok_or_else(|| {
                format!(
                    "the record names no file, and no {id}.jpg, {id}.jpeg or {id}.png is in {}",
                    images.display()
                )
                .into()
            })
    };
    let dataset =
        la3d_formats::boxes::parse_box_file(&file.display().to_string(), &bytes, &file_of)?;
    if !dataset.left_out_categories.is_empty() && !quiet {
        let counts: Vec<String> = dataset
            .left_out_categories
            .iter()
            .map(|(id, n)| format!("{n} of category {id}"))
            .collect();
        eprintln!(
            "{}: boxes of categories outside COCO3D's 80 left out: {}",
            file.display(),
            counts.join(", ")
        );
    }
    let models = la3d_worker::execute::models_for(config)?;
    let Some(segmentation) = &models.segmentation else {
        bail!(
            "{}: boxes without masks need a [segmentation] model in the models file (--models)",
            file.display()
        );
    };
    let mut masks = std::collections::HashMap::new();
    for image in &dataset.images {
        let boxes: Vec<&la3d_formats::boxes::BoxAnnotation> = dataset
            .annotations
            .iter()
            .filter(|a| a.image_id == image.id)
            .collect();
        if boxes.is_empty() {
            continue;
        }
        let path = la3d_pipeline::artifacts::file_under(images, &image.file_path).map_err(|e| {
            anyhow::anyhow!(
                "{}: image {}: field `file_path`: {e}",
                file.display(),
                image.id
            )
        })?;
        let pixels = image::open(&path)
            .with_context(|| path.display().to_string())?
            .to_rgb8();
        if pixels.dimensions() != (image.width, image.height) {
            bail!(
                "{}: {}x{} pixels, but image {} of {} says {}x{}",
                path.display(),
                pixels.width(),
                pixels.height(),
                image.id,
                file.display(),
                image.width,
                image.height
            );
        }
        let prompts: Vec<[f64; 4]> = boxes.iter().filter_map(|a| a.xyxy()).collect();
        let found = segmentation
            .segment_boxes(&pixels, &prompts)
            .with_context(|| format!("segmenting image {}", image.id))?;
        for (a, m) in boxes.iter().zip(found) {
            let mask = la3d_formats::mask::Mask::new(m.height, m.width, m.inside).map_err(|e| {
                anyhow::anyhow!("annotation {}: the segmentation's mask: {e}", a.id)
            })?;
            masks.insert(a.id, mask);
        }
    }
    let (coco, missing) = la3d_formats::boxes::coco_with_masks(&dataset, &masks);
    std::fs::write(out, serde_json::to_vec(&coco)?)
        .with_context(|| format!("writing {}", out.display()))?;
    if !quiet {
        eprintln!(
            "{} boxes of {} images segmented into {} ({} without an image)",
            masks.len(),
            dataset.images.len(),
            out.display(),
            missing.len()
        );
    }
    Ok(())
}

/// When a run gave no box and every selected object ended on a models problem (a dead
/// scene or object job with `model_error` or `unknown_models`, or objects that ended
/// `model_error` or `scene_failed` for it), the first such error.
fn all_failed_on_models(
    progress: &Progress,
    failures: Option<&Failures>,
    unlabelled: Option<&UnlabelledList>,
) -> Option<String> {
    // A stage past its time limit is, in practice, a model that did not answer in time.
    let models_codes = ["model_error", "unknown_models", "timed_out"];
    // An object whose scene died is `scene_failed`; the scene's own code is beside it, so a
    // scene that died of something else than its models still keeps the rule false.
    let dead_on_models = progress
        .failed
        .keys()
        .all(|c| models_codes.contains(&c.as_str()) || c == "scene_failed");
    let no_box_on_models = progress
        .no_box
        .keys()
        .all(|c| c == "model_error" || c == "scene_failed");
    if progress.boxes > 0 || progress.selected == 0 || !dead_on_models || !no_box_on_models {
        return None;
    }
    let first = failures
        .into_iter()
        .flat_map(|f| &f.groups)
        .filter(|g| models_codes.contains(&g.code.as_str()))
        .flat_map(|g| g.jobs.first())
        .map(|j| j.message.clone())
        .next();
    let object = || {
        unlabelled?
            .objects
            .iter()
            .find(|o| o.code == "model_error")
            .map(|o| {
                o.detail
                    .get("message")
                    .and_then(|m| m.as_str())
                    .map_or_else(|| o.detail.to_string(), str::to_string)
            })
    };
    first.or_else(object)
}

#[cfg(test)]
mod tests {
    use super::stable_hash;

    #[test]
    fn the_dataset_name_hash_is_fnv1a() {
        // Published FNV-1a 64 test vectors.
        assert_eq!(stable_hash(""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(stable_hash("a"), 0xaf63_dc4c_8601_ec8c);
        assert_eq!(stable_hash("foobar"), 0x8594_4171_f739_67e8);
    }
}
