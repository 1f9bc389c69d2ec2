//! `la3d`: one binary, one subcommand per job.

mod bench;
mod bench_models;
mod bench_queue;
mod bench_submit;
mod connect;
mod demo;
#[cfg(test)]
mod deploy_check;
mod eval;
mod label;
mod otel;
mod photos;
mod pnp_trials;
mod probe;
mod quality;
mod render;
mod review;
mod score_study;
mod serve;
mod synth;
mod work;

use anyhow::Result;
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "la3d",
    version,
    about = "3D bounding boxes for objects in ordinary photos"
)]
struct Cli {
    /// Log lines on stderr: `text` for people, `json` for collectors (one object per line,
    /// with the fields of the request or job it belongs to: request id, dataset, job,
    /// worker).
    #[arg(long, global = true, env = "LA3D_LOG_FORMAT", default_value = "text")]
    log_format: LogFormat,
    /// Export traces (a coordinator's requests, a worker's jobs and the calls they made) to
    /// an OpenTelemetry collector's OTLP/HTTP base URL, e.g. `http://collector:4318`.
    #[arg(long, global = true, env = "OTEL_EXPORTER_OTLP_ENDPOINT", value_parser = otel::endpoint)]
    otlp_endpoint: Option<reqwest::Url>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum LogFormat {
    Text,
    Json,
}

static LOG_FORMAT: std::sync::OnceLock<LogFormat> = std::sync::OnceLock::new();

#[derive(Subcommand)]
enum Command {
    /// Measure the geometry core (IoU, PnP, rasteriser, scale fit) and compare with targets.
    Bench(bench::Args),
    /// Measure the job queue: no-op job lifecycles per second over HTTP, and the
    /// coordinator's peak memory.
    BenchQueue(bench_queue::Args),
    /// Measure a COCO-train-sized submission: its time and the coordinator's memory.
    BenchSubmit(bench_submit::Args),
    /// Measure each configured model's latency and throughput on real images, and the
    /// scene and object stages end to end.
    BenchModels(bench_models::Args),
    /// 3D boxes for a COCO dataset, in one process (coordinator, store and workers
    /// embedded); resumes after a crash.
    Label(label::Args),
    /// The coordinator: HTTP API over a SQLite or PostgreSQL job store.
    Serve(serve::Args),
    /// A worker: pulls jobs from a coordinator, runs them, posts the results.
    Work(work::Args),
    /// Synthetic dataset, `la3d label`, `la3d eval` and the quality table, in one go.
    Demo(demo::Args),
    /// Score 3D box predictions against COCO3D ground truth (AP3D, AR3D, relative layout).
    Eval(eval::Args),
    /// Write seeded PnP trials and la3d's answers as JSON, for comparison with other solvers.
    PnpTrials(pnp_trials::Args),
    /// Generate a synthetic COCO-style dataset with known 3D truth.
    Synth(synth::Args),
    /// Draw 3D labels: box overlays, top-down views, PLY scenes.
    Render(render::Args),
    /// The label-quality table of the pipeline on the synthetic world.
    Quality(quality::Args),
    /// A coordinator's review: open a dataset, write its refined labels, print its report,
    /// measure its latencies.
    Review(review::Args),
    /// How well box scores order boxes by their true IoU, on the profiles and on worlds
    /// drawn outside them (the review's order).
    ScoreStudy(score_study::Args),
    /// Exit 0 when a URL answers 200 (container healthchecks: the coordinator's /readyz).
    Probe(probe::Args),
}

/// Logs to stderr; `LA3D_LOG` (e.g. `debug`, `la3d_worker=debug`) overrides `default`.
/// Spans at `info` and above also go to the OpenTelemetry collector when one was named,
/// whatever the log's level.
pub fn init_logging(default: &str) {
    use tracing_subscriber::layer::SubscriberExt;
    use tracing_subscriber::util::SubscriberInitExt;
    use tracing_subscriber::Layer;
    let filter = tracing_subscriber::EnvFilter::try_from_env("LA3D_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    let fmt = tracing_subscriber::fmt::layer().with_writer(std::io::stderr);
    let fmt = match LOG_FORMAT.get().copied().unwrap_or(LogFormat::Text) {
        LogFormat::Text => fmt.with_filter(filter).boxed(),
        LogFormat::Json => fmt
            .json()
            .flatten_event(true)
            .with_current_span(false)
            .with_span_list(true)
            .with_filter(filter)
            .boxed(),
    };
    let traces = otel::layer().map(|l| {
        l.with_filter(
            tracing_subscriber::filter::Targets::new()
                .with_default(tracing::Level::INFO)
                .with_target(otel::LIFETIME, tracing_subscriber::filter::LevelFilter::OFF),
        )
    });
    // A second call (la3d demo runs several subcommands) keeps the first subscriber.
    let _ = tracing_subscriber::registry()
        .with(fmt)
        .with(traces)
        .try_init();
}

/// Parses a command line and runs the subcommand.
pub fn dispatch(args: impl IntoIterator<Item = String>) -> Result<()> {
    run(Cli::try_parse_from(args)?)
}

/// jemalloc, with a thread that returns freed pages within seconds: under glibc's malloc a
/// coordinator kept 1.2 GB of a COCO-train submission resident after it (`la3d
/// bench-submit`: 1,216 MiB 15 s after, 55 MiB with this).
#[global_allocator]
static GLOBAL: tikv_jemallocator::Jemalloc = tikv_jemallocator::Jemalloc;

fn main() -> Result<()> {
    if let Err(e) = tikv_jemalloc_ctl::background_thread::write(true) {
        eprintln!("warning: freed memory is returned only as memory is used again: {e}");
    }
    run(Cli::parse())
}

fn run(cli: Cli) -> Result<()> {
    let _ = LOG_FORMAT.set(cli.log_format);
    la3d_api::client::install_tls_provider();
    if let Some(endpoint) = cli.otlp_endpoint {
        otel::configure(otel::Settings {
            endpoint,
            service: format!("la3d-{}", command_name(&cli.command)),
        });
    }
    let result = run_command(cli.command);
    otel::shutdown();
    result
}

/// The subcommand as typed (`serve`, `work`): the service's name in traces.
fn command_name(command: &Command) -> &'static str {
    match command {
        Command::Bench(_) => "bench",
        Command::BenchQueue(_) => "bench-queue",
        Command::BenchSubmit(_) => "bench-submit",
        Command::BenchModels(_) => "bench-models",
        Command::Label(_) => "label",
        Command::Serve(_) => "serve",
        Command::Work(_) => "work",
        Command::Demo(_) => "demo",
        Command::Eval(_) => "eval",
        Command::PnpTrials(_) => "pnp-trials",
        Command::Synth(_) => "synth",
        Command::Render(_) => "render",
        Command::Quality(_) => "quality",
        Command::Review(_) => "review",
        Command::ScoreStudy(_) => "score-study",
        Command::Probe(_) => "probe",
    }
}

fn run_command(command: Command) -> Result<()> {
    match command {
        Command::Serve(args) => serve::run(&args),
        Command::BenchQueue(args) => bench_queue::run(&args),
        Command::BenchSubmit(args) => bench_submit::run(&args),
        Command::BenchModels(args) => bench_models::run(&args),
        Command::Work(args) => work::run(&args),
        Command::Demo(args) => demo::run(&args),
        Command::Bench(args) => bench::run(&args),
        Command::Eval(args) => eval::run(&args),
        Command::Label(args) => label::run(&args),
        Command::PnpTrials(args) => pnp_trials::run(&args),
        Command::Synth(args) => synth::run(&args),
        Command::Render(args) => render::run(&args),
        Command::Quality(args) => quality::run(&args),
        Command::Probe(args) => probe::run(&args),
        Command::Review(args) => review::run(&args),
        Command::ScoreStudy(args) => score_study::run(&args),
    }
}

/// A flag's positive number of seconds as a duration (`Duration::from_secs_f64` panics on
/// values past its range).
pub fn seconds(flag: &str, value: f64) -> anyhow::Result<std::time::Duration> {
    match std::time::Duration::try_from_secs_f64(value) {
        Ok(d) if value > 0.0 => Ok(d),
        _ => anyhow::bail!("--{flag} must be a positive number of seconds (at most about 1.8e19)"),
    }
}
