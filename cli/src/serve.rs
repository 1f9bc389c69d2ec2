//! `la3d serve`: the coordinator.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use la3d_coordinator::Config;
use la3d_store::SqlStore;

#[derive(clap::Args)]
pub struct Args {
    /// The job store: `sqlite://FILE` (created if missing) or `postgres://...`.
    #[arg(long, env = "LA3D_DB", default_value = "sqlite://la3d.sqlite")]
    db: String,
    /// Address to listen on; port 0 picks a free one (the address is printed).
    #[arg(long, env = "LA3D_LISTEN", default_value = "127.0.0.1:8080")]
    listen: SocketAddr,
    /// Dataset paths must lie under one of these folders or object-store prefixes
    /// (`s3://bucket/coco`, `gs://...`, `az://...`; repeatable; default: the current
    /// folder). An object store's endpoint and credentials come from the environment
    /// (`AWS_*`, `GOOGLE_*`, `AZURE_*`), the same on the coordinator and the workers.
    #[arg(long = "data-root", env = "LA3D_DATA_ROOTS", value_delimiter = ',')]
    data_roots: Vec<PathBuf>,
    /// Bearer token of submitters and admins (required beyond loopback).
    #[arg(long, env = "LA3D_ADMIN_TOKEN", hide_env_values = true)]
    admin_token: Option<String>,
    /// Bearer token of workers (required beyond loopback).
    #[arg(long, env = "LA3D_WORKER_TOKEN", hide_env_values = true)]
    worker_token: Option<String>,
    /// Bearer token of annotators: they read datasets and review them (no submitting,
    /// cancelling or retrying).
    #[arg(long, env = "LA3D_ANNOTATOR_TOKEN", hide_env_values = true)]
    annotator_token: Option<String>,
    /// Lease of a claimed job without heartbeats, seconds.
    #[arg(long, env = "LA3D_LEASE_SECONDS", default_value_t = 30.0)]
    lease_seconds: f64,
    /// Attempts before a job is dead.
    #[arg(long, env = "LA3D_MAX_ATTEMPTS", default_value_t = 5)]
    max_attempts: i64,
    /// At most this many job completions (and, apart, heartbeats) that arrive together
    /// are written in one transaction; 1 writes each on its own.
    #[arg(long, env = "LA3D_WRITE_BATCH", default_value_t = la3d_coordinator::batch::DEFAULT_BATCH)]
    write_batch: usize,
    /// First retry delay, milliseconds (doubling up to five minutes).
    #[arg(long, env = "LA3D_RETRY_BASE_MS", default_value_t = 1000)]
    retry_base_ms: i64,
    /// A models configuration submissions may name, NAME=FILE (a models file; repeatable).
    /// Give the workers the same names. Submissions name one and cannot say more.
    #[arg(long = "models", env = "LA3D_MODELS", value_delimiter = ',')]
    models: Vec<String>,
    /// A host name requests may be addressed to (repeatable). On loopback only localhost,
    /// 127.0.0.1 and ::1 are answered unless more are given (so a web page whose name
    /// rebinds to this machine cannot reach it); beyond loopback any, unless some are given.
    #[arg(
        long = "allowed-host",
        env = "LA3D_ALLOWED_HOSTS",
        value_delimiter = ','
    )]
    allowed_hosts: Vec<String>,
    /// A request's headers must arrive within this (also how long an idle keep-alive
    /// connection stays open), seconds.
    #[arg(long, env = "LA3D_HEADER_TIMEOUT_SECONDS", default_value_t = 10.0)]
    header_timeout_seconds: f64,
    /// A request's body must arrive whole within this, seconds.
    #[arg(long, env = "LA3D_BODY_TIMEOUT_SECONDS", default_value_t = 30.0)]
    body_timeout_seconds: f64,
    /// Connections served at once; more are closed on accept.
    #[arg(long, env = "LA3D_MAX_CONNECTIONS", default_value_t = 1024)]
    max_connections: usize,
    /// The folder of the review page's npm install (`npm ci --prefix
    /// services/coordinator/web` makes one; default: that folder of this build's source).
    #[arg(long, env = "LA3D_WEB_ASSETS")]
    web_assets: Option<PathBuf>,
    /// A second address serving only /healthz, /readyz and /metrics (plain HTTP), with
    /// connection slots of its own: an orchestrator's probes are answered even when
    /// clients hold every slot of --listen.
    #[arg(long, env = "LA3D_PROBE_LISTEN")]
    probe_listen: Option<SocketAddr>,
    /// HTTPS: the server's certificate chain, PEM (with --tls-key). Without it the
    /// coordinator speaks plain HTTP, and warns when it listens beyond loopback.
    #[arg(long, env = "LA3D_TLS_CERT", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// HTTPS: the certificate's private key, PEM (PKCS#8, PKCS#1 or SEC1).
    #[arg(long, env = "LA3D_TLS_KEY", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// HTTPS with client certificates: every client (workers, the CLI, browsers) must show
    /// a certificate this CA (PEM) signed, besides its token.
    #[arg(long, env = "LA3D_TLS_CLIENT_CA", requires = "tls_cert")]
    tls_client_ca: Option<PathBuf>,
}

fn read_pem(flag: &str, path: &std::path::Path) -> Result<Vec<u8>> {
    std::fs::read(path).with_context(|| format!("{flag} {}", path.display()))
}

fn tls_from(args: &Args) -> Result<Option<Arc<rustls::ServerConfig>>> {
    let (Some(cert), Some(key)) = (&args.tls_cert, &args.tls_key) else {
        return Ok(None);
    };
    let cert_pem = read_pem("--tls-cert", cert)?;
    let key_pem = read_pem("--tls-key", key)?;
    let client_ca = match &args.tls_client_ca {
        Some(ca) => Some(read_pem("--tls-client-ca", ca)?),
        None => None,
    };
    let config = la3d_coordinator::tls::server_config(&cert_pem, &key_pem, client_ca.as_deref())
        .with_context(|| {
            format!(
                "the TLS certificate {} and key {}",
                cert.display(),
                key.display()
            )
        })?;
    Ok(Some(config))
}

pub fn config_from(args: &Args) -> Result<Config> {
    let roots = if args.data_roots.is_empty() {
        vec![std::env::current_dir()?]
    } else {
        args.data_roots.clone()
    };
    let data_roots = roots
        .iter()
        .map(|r| match r.to_str().filter(|r| la3d_data::is_url(r)) {
            // A bucket's prefix: kept in its normal form, checked by prefix.
            Some(url) => la3d_data::ObjectUrl::parse(url)
                .map(|u| PathBuf::from(u.normal()))
                .map_err(|e| anyhow::anyhow!("data root: {e}")),
            None => std::fs::canonicalize(r).with_context(|| format!("data root {}", r.display())),
        })
        .collect::<Result<Vec<_>>>()?;
    if !args.lease_seconds.is_finite() || args.lease_seconds <= 0.0 {
        bail!("--lease-seconds must be positive");
    }
    let lease_ms = (args.lease_seconds * 1e3) as i64;
    let config = Config {
        lease_ms,
        max_attempts: args.max_attempts.max(1),
        write_batch: args.write_batch,
        retry_base_ms: args.retry_base_ms.max(1),
        data_roots,
        admin_token: args.admin_token.clone().filter(|t| !t.is_empty()),
        worker_token: args.worker_token.clone().filter(|t| !t.is_empty()),
        annotator_token: args.annotator_token.clone().filter(|t| !t.is_empty()),
        reap_interval_ms: (lease_ms / 4).clamp(50, 5_000) as u64,
        models: la3d_models::ModelCatalogue::from_entries(&args.models)?,
        allowed_hosts: allowed_hosts(&args.listen, &args.allowed_hosts),
        limits: la3d_coordinator::ConnectionLimits {
            header_timeout: crate::seconds("header-timeout-seconds", args.header_timeout_seconds)?,
            body_timeout: crate::seconds("body-timeout-seconds", args.body_timeout_seconds)?,
            max_connections: args.max_connections.max(1),
        },
        web_assets: args.web_assets.clone(),
        tls: tls_from(args)?,
        ..Config::default()
    };
    config.check_exposure(&args.listen)?;
    // What each group of routes takes, exactly; routes no token opens are said loudly.
    use la3d_coordinator::{Access, Needs};
    let note = config.access_note();
    if [Needs::Admin, Needs::Reader, Needs::Worker]
        .into_iter()
        .any(|n| config.access(n) == Access::Closed)
    {
        tracing::warn!("on {}: {note}", args.listen);
    } else {
        tracing::info!("on {}: {note}", args.listen);
    }
    if config.tls.is_none() && !args.listen.ip().is_loopback() {
        tracing::warn!(
            "plain HTTP on {} (beyond loopback): tokens and data cross the network in \
             clear; give --tls-cert and --tls-key",
            args.listen
        );
    }
    Ok(config)
}

/// The `Host` names answered: loopback's on loopback, plus those given; beyond loopback
/// only those given, or any.
pub fn allowed_hosts(listen: &SocketAddr, given: &[String]) -> Option<Vec<String>> {
    let mut names: Vec<String> = given
        .iter()
        .map(|h| la3d_coordinator::guard::host_name(h))
        .filter(|h| !h.is_empty())
        .collect();
    if listen.ip().is_loopback() {
        names.extend(
            la3d_coordinator::guard::LOOPBACK_HOSTS
                .iter()
                .map(|h| h.to_string()),
        );
    } else if names.is_empty() {
        return None;
    }
    Some(names)
}

/// Resolves on SIGTERM or Ctrl-C.
pub async fn termination() {
    #[cfg(unix)]
    {
        let mut term =
            match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
                Ok(s) => s,
                Err(_) => {
                    let _ = tokio::signal::ctrl_c().await;
                    return;
                }
            };
        tokio::select! {
            _ = term.recv() => {}
            _ = tokio::signal::ctrl_c() => {}
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}

pub fn run(args: &Args) -> Result<()> {
    crate::init_logging("info");
    let config = config_from(args)?;
    let runtime = tokio::runtime::Runtime::new()?;
    runtime.block_on(async {
        let store = SqlStore::connect(&args.db).await.with_context(|| {
            format!("opening the job store {}", la3d_store::redact_url(&args.db))
        })?;
        let listener = tokio::net::TcpListener::bind(args.listen)
            .await
            .with_context(|| format!("listening on {}", args.listen))?;
        let addr = listener.local_addr()?;
        let probes = match args.probe_listen {
            Some(at) => Some(
                tokio::net::TcpListener::bind(at)
                    .await
                    .with_context(|| format!("listening for probes on {at}"))?,
            ),
            None => None,
        };
        let scheme = if config.tls.is_some() {
            "https"
        } else {
            "http"
        };
        // Tests and scripts read this line to find a port chosen by the system.
        println!("listening on {scheme}://{addr}");
        tracing::info!(
            "coordinator on {scheme}://{addr}, store {:?}, roots {:?}",
            store.backend(),
            config.data_roots
        );
        if let Some(probes) = &probes {
            println!("probes on http://{}", probes.local_addr()?);
        }
        la3d_coordinator::serve_with_probes(
            Arc::new(store),
            config,
            listener,
            probes,
            termination(),
        )
        .await
        .context("serving")
    })
}
