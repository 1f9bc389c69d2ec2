//! `la3d work`: a worker.

use std::time::Duration;

use anyhow::{Context, Result};
use la3d_worker::WorkerConfig;

#[derive(clap::Args)]
pub struct Args {
    /// The coordinator's base URL.
    #[arg(long, env = "LA3D_COORDINATOR")]
    coordinator: String,
    /// The worker bearer token.
    #[arg(long, env = "LA3D_WORKER_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// Jobs run at once.
    #[arg(long, env = "LA3D_SLOTS", default_value_t = 2)]
    slots: usize,
    /// Job kinds to take: scene, object, noop.
    #[arg(
        long,
        env = "LA3D_KINDS",
        value_delimiter = ',',
        default_value = "scene,object",
        value_parser = job_kind
    )]
    kinds: Vec<la3d_api::JobKind>,
    /// On SIGTERM, seconds running jobs get to finish before they are handed back.
    #[arg(long, env = "LA3D_GRACE_SECONDS", default_value_t = 30.0)]
    grace_seconds: f64,
    /// A models configuration this worker runs, NAME=FILE (a models file; repeatable),
    /// under the name the coordinator's --models gives it.
    #[arg(long = "models", env = "LA3D_MODELS", value_delimiter = ',')]
    models: Vec<String>,
    /// How long one job (a scene or an object stage) may run before it fails as
    /// `timed_out` and goes back to the queue, seconds.
    #[arg(long, env = "LA3D_JOB_TIMEOUT_SECONDS", default_value_t = 1800.0)]
    job_timeout_seconds: f64,
    #[command(flatten)]
    tls: crate::connect::TlsArgs,
    /// Where objects read from an object store are kept (a dataset in a bucket), so an
    /// image's object jobs fetch its depth map once.
    #[arg(long, env = "LA3D_OBJECT_CACHE_DIR")]
    object_cache_dir: Option<std::path::PathBuf>,
    /// The object cache's bound, MiB (least recently used out first); 0: no cache.
    #[arg(long, env = "LA3D_OBJECT_CACHE_MIB", default_value_t = 2048)]
    object_cache_mib: u64,
    /// At most this many jobs a worker claims ahead of its free slots while its jobs read
    /// an object store, fetching their files while the jobs before them run: as many as
    /// a fetch's time covers at the rate jobs run (local files: none ahead).
    #[arg(long, env = "LA3D_PREFETCH_JOBS", default_value_t = 8)]
    prefetch_jobs: usize,
}

/// The process's data plane: object stores from the environment, and the cache.
pub fn install_data_plane(dir: Option<&std::path::Path>, mib: u64) -> Result<()> {
    let cache = (mib > 0).then(|| la3d_data::CacheConfig {
        dir: dir.map_or_else(
            || std::env::temp_dir().join("la3d-object-cache"),
            std::path::Path::to_path_buf,
        ),
        max_bytes: mib.saturating_mul(1 << 20),
    });
    la3d_data::install(la3d_data::DataPlane::new(cache)?)?;
    Ok(())
}

fn job_kind(text: &str) -> Result<la3d_api::JobKind, String> {
    la3d_api::JobKind::parse(text)
        .ok_or_else(|| format!("{text:?} is not a job kind (scene, object, noop)"))
}

pub fn run(args: &Args) -> Result<()> {
    crate::init_logging("info");
    let job_timeout = crate::seconds("job-timeout-seconds", args.job_timeout_seconds)?;
    let grace = if args.grace_seconds == 0.0 {
        Duration::ZERO
    } else {
        crate::seconds("grace-seconds", args.grace_seconds)?
    };
    let config = WorkerConfig {
        token: args.token.clone().filter(|t| !t.is_empty()),
        slots: args.slots.max(1),
        kinds: args.kinds.clone(),
        grace,
        models: std::sync::Arc::new(la3d_models::ModelCatalogue::from_entries(&args.models)?),
        job_timeout,
        tls: args.tls.load()?,
        prefetch: args.prefetch_jobs,
        ..WorkerConfig::new(&args.coordinator)
    };
    install_data_plane(args.object_cache_dir.as_deref(), args.object_cache_mib)?;
    la3d_worker::execute::preload(&config.models).context("loading this worker's --models")?;
    let id = config.id.clone();
    // Tests read this line to know the worker's identity.
    println!("worker {id}");
    let runtime = tokio::runtime::Runtime::new()?;
    let tally = runtime
        .block_on(tracing::Instrument::instrument(
            la3d_worker::run(config, crate::serve::termination()),
            tracing::info_span!(target: crate::otel::LIFETIME, "worker", worker = %id),
        ))
        .with_context(|| format!("worker {id}"))?;
    println!(
        "worker {id}: {} completed, {} failed, {} lost, {} cancelled, {} handed back",
        tally.completed, tally.failed, tally.lost, tally.cancelled, tally.released
    );
    Ok(())
}
