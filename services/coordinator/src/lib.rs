//! The coordinator: an axum HTTP API over the job store. It keeps no state outside the
//! database, so several can run behind a load balancer: submission, progress, failures,
//! retry and cancel, the streamed COCO3D export, the workers' claim / heartbeat / complete /
//! fail, Prometheus metrics, health, and a reaper that returns expired leases to the queue.

pub mod api;
pub mod batch;
pub mod export;
pub mod guard;
pub mod metrics;
pub mod openapi;
pub mod page_policy;
pub mod pictures;
pub mod progress;
pub mod review;
pub mod review_page;
pub mod submit;
pub mod telemetry;
#[cfg(feature = "testing")]
pub mod testing;
pub mod tls;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use axum::http::{header, Request, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::Json;
use la3d_store::{RetryPolicy, Store, StoreError};
use rand::Rng;

use la3d_api::{ErrorBody, ErrorDetail};

/// Settings of a coordinator.
#[derive(Debug, Clone)]
pub struct Config {
    /// How long a claim holds a job without a heartbeat.
    pub lease_ms: i64,
    /// Attempts a job gets before it is dead.
    pub max_attempts: i64,
    pub retry_base_ms: i64,
    pub retry_cap_ms: i64,
    /// Dataset paths must resolve under one of these (canonical) folders.
    pub data_roots: Vec<PathBuf>,
    /// Bearer token of submitters and admins; `None` disables authentication (loopback).
    pub admin_token: Option<String>,
    /// Bearer token of workers.
    pub worker_token: Option<String>,
    /// Bearer token of annotators: they read datasets and review them, and nothing else
    /// (no submitting, cancelling or retrying).
    pub annotator_token: Option<String>,
    /// Largest request body accepted, bytes.
    pub body_limit: usize,
    /// How often this coordinator reaps expired leases.
    pub reap_interval_ms: u64,
    /// The models configurations submissions may name (the workers hold the same names).
    pub models: la3d_models::ModelCatalogue,
    /// The host names requests may be addressed to (`Host`); `None`: any. A loopback
    /// coordinator keeps to loopback names, so a page whose name rebinds to 127.0.0.1
    /// cannot reach it.
    pub allowed_hosts: Option<Vec<String>>,
    /// What one client may hold of the server.
    pub limits: ConnectionLimits,
    /// Progress answers are computed at most once per this interval, milliseconds.
    pub progress_cache_ms: u64,
    /// The folder of the review page's npm install (`web/`: its `node_modules`); `None`:
    /// [`review_page::DEFAULT_WEB_ASSETS`].
    pub web_assets: Option<PathBuf>,
    /// HTTPS: the server's certificate, key and optional client CA ([`tls::server_config`]);
    /// `None`: plain HTTP.
    pub tls: Option<Arc<rustls::ServerConfig>>,
    /// At most this many completions (and, apart, heartbeats) a transaction
    /// ([`batch::Batcher`]); 1 writes each on its own.
    pub write_batch: usize,
}

/// Limits on connections, so that slow or idle clients cannot hold the server.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConnectionLimits {
    /// A request's headers must arrive within this, counted from when the connection is
    /// ready for a request: also how long an idle keep-alive connection stays open.
    pub header_timeout: Duration,
    /// A request's body must arrive whole within this.
    pub body_timeout: Duration,
    /// Connections served at once; further ones are closed on accept.
    pub max_connections: usize,
}

impl Default for ConnectionLimits {
    fn default() -> Self {
        Self {
            header_timeout: Duration::from_secs(10),
            body_timeout: Duration::from_secs(30),
            max_connections: 1024,
        }
    }
}

impl Default for Config {
    fn default() -> Self {
        Self {
            lease_ms: 30_000,
            max_attempts: 5,
            retry_base_ms: 1_000,
            retry_cap_ms: 300_000,
            data_roots: Vec::new(),
            admin_token: None,
            worker_token: None,
            annotator_token: None,
            body_limit: 16 << 20,
            reap_interval_ms: 1_000,
            models: la3d_models::ModelCatalogue::default(),
            allowed_hosts: None,
            limits: ConnectionLimits::default(),
            progress_cache_ms: 1_000,
            write_batch: batch::DEFAULT_BATCH,
            web_assets: None,
            tls: None,
        }
    }
}

impl Config {
    /// Capped exponential backoff with +-10 % jitter.
    pub fn retry_policy(&self) -> RetryPolicy {
        RetryPolicy {
            base_ms: self.retry_base_ms,
            cap_ms: self.retry_cap_ms,
            jitter: rand::thread_rng().gen_range(0.9..1.1),
        }
    }

    /// Authentication is required whenever the coordinator listens beyond loopback.
    pub fn check_exposure(&self, listen: &SocketAddr) -> Result<(), ExposureError> {
        if !listen.ip().is_loopback() && (self.admin_token.is_none() || self.worker_token.is_none())
        {
            return Err(ExposureError { listen: *listen });
        }
        Ok(())
    }
}

/// A coordinator beyond loopback without both tokens.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("listening on {listen} (beyond loopback) needs both an admin and a worker token")]
pub struct ExposureError {
    pub listen: SocketAddr,
}

pub struct AppState {
    pub store: Arc<dyn Store>,
    pub config: Config,
    pub progress: progress::ProgressCache,
    /// Completions and heartbeats written a batch a transaction.
    pub batcher: batch::Batcher,
}

impl AppState {
    pub fn new(store: Arc<dyn Store>, config: Config) -> Self {
        let progress =
            progress::ProgressCache::new(Duration::from_millis(config.progress_cache_ms));
        let batcher = batch::Batcher::new(config.write_batch);
        Self {
            store,
            config,
            progress,
            batcher,
        }
    }
}

pub type SharedState = Arc<AppState>;

/// An error answer: a status and a JSON body with a stable code.
#[derive(Debug)]
pub struct ApiError {
    pub status: StatusCode,
    pub code: &'static str,
    pub message: String,
}

impl ApiError {
    pub fn new(status: StatusCode, code: &'static str, message: String) -> Self {
        Self {
            status,
            code,
            message,
        }
    }

    pub fn bad_request(message: String) -> Self {
        Self::new(StatusCode::BAD_REQUEST, "bad_request", message)
    }

    pub fn internal(message: String) -> Self {
        Self::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", message)
    }
}

impl From<StoreError> for ApiError {
    fn from(e: StoreError) -> Self {
        match e {
            StoreError::LeaseLost { .. } | StoreError::ReviewLeaseLost { .. } => {
                Self::new(StatusCode::CONFLICT, "lease_lost", e.to_string())
            }
            StoreError::StaleVersion { .. } => {
                Self::new(StatusCode::CONFLICT, "stale_version", e.to_string())
            }
            StoreError::NotFound { .. } => {
                Self::new(StatusCode::NOT_FOUND, "not_found", e.to_string())
            }
            StoreError::Cancelled { .. } => {
                Self::new(StatusCode::CONFLICT, "dataset_cancelled", e.to_string())
            }
            StoreError::ChangeRefused(refused) => {
                Self::new(StatusCode::CONFLICT, refused.code, refused.message)
            }
            StoreError::Closing => Self::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "store_unavailable",
                e.to_string(),
            ),
            StoreError::Database(_) => {
                tracing::error!("store: {e}");
                Self::new(
                    StatusCode::SERVICE_UNAVAILABLE,
                    "store_unavailable",
                    e.to_string(),
                )
            }
            StoreError::Corrupt { .. } | StoreError::BadUrl(_) => {
                tracing::error!("store: {e}");
                Self::internal(e.to_string())
            }
        }
    }
}

/// A text field as every store keeps it: not blank (when `required`), no NUL character
/// (PostgreSQL's text has none: sent on, it is a store error that clients would retry),
/// at most `max` characters. Else 400 naming the field.
pub fn check_text(field: &str, value: &str, max: usize, required: bool) -> Result<(), ApiError> {
    if required && value.trim().is_empty() {
        return Err(ApiError::bad_request(format!(
            "field `{field}`: must not be empty"
        )));
    }
    if value.contains('\0') {
        return Err(ApiError::bad_request(format!(
            "field `{field}`: contains a NUL character"
        )));
    }
    let chars = value.chars().count();
    if chars > max {
        return Err(ApiError::bad_request(format!(
            "field `{field}`: {chars} characters, at most {max}"
        )));
    }
    Ok(())
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        // What a client may simply try again: the store away, a slow body, too many at once.
        let transient = matches!(
            self.status,
            StatusCode::SERVICE_UNAVAILABLE
                | StatusCode::REQUEST_TIMEOUT
                | StatusCode::TOO_MANY_REQUESTS
        );
        let body = ErrorBody {
            error: ErrorDetail::new(self.code, self.message, transient),
        };
        (self.status, Json(body)).into_response()
    }
}

/// Every succeeded job of `kind`, page by page in id order, each handed to `visit`.
pub async fn each_result(
    store: &dyn Store,
    dataset: i64,
    kind: la3d_store::JobKind,
    mut visit: impl FnMut(la3d_store::ResultRow),
) -> Result<(), ApiError> {
    let mut after = 0;
    loop {
        let page = store.results_page(dataset, kind, after, 1000).await?;
        let Some(last) = page.last() else {
            return Ok(());
        };
        after = last.job_id;
        page.into_iter().for_each(&mut visit);
    }
}

pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum Role {
    Admin,
    Worker,
    Annotator,
}

/// What a route needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Needs {
    /// The admin token.
    Admin,
    /// The worker token (or the admin's).
    Worker,
    /// The annotator token (or the admin's): reading datasets and reviewing them.
    Reader,
}

/// The admin token's routes (datasets, operations), attached to their groups by
/// [`api::router`].
pub async fn admins_only(
    axum::extract::State(state): axum::extract::State<SharedState>,
    request: Request<axum::body::Body>,
    next: Next,
) -> Response {
    authorize(&state, Needs::Admin, request, next).await
}

/// Routes annotators share with admins: reading datasets, and the review.
pub async fn readers_only(
    axum::extract::State(state): axum::extract::State<SharedState>,
    request: Request<axum::body::Body>,
    next: Next,
) -> Response {
    authorize(&state, Needs::Reader, request, next).await
}

/// The worker token's routes (jobs); the admin token opens them too.
pub async fn workers_only(
    axum::extract::State(state): axum::extract::State<SharedState>,
    request: Request<axum::body::Body>,
    next: Next,
) -> Response {
    authorize(&state, Needs::Worker, request, next).await
}

/// Who may use a group of routes under a configuration's tokens: with no token at all,
/// anyone (loopback only); with any, a role's own token or the admin token, and nobody when
/// neither is set (a worker token alone used to leave submitting and cancelling open).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    Open,
    /// The role's token or the admin token.
    Token,
    /// The admin token only (the role has no token of its own).
    AdminToken,
    /// No token set opens it.
    Closed,
}

impl Config {
    /// What `needed` routes take under this configuration's tokens.
    pub fn access(&self, needed: Needs) -> Access {
        let (admin, worker, annotator) = (
            self.admin_token.is_some(),
            self.worker_token.is_some(),
            self.annotator_token.is_some(),
        );
        if !(admin || worker || annotator) {
            return Access::Open;
        }
        let own = match needed {
            Needs::Admin => false,
            Needs::Worker => worker,
            Needs::Reader => annotator,
        };
        match (own, admin) {
            (true, _) => Access::Token,
            (false, true) => Access::AdminToken,
            (false, false) => Access::Closed,
        }
    }

    /// One line that says what each group of routes takes, for the start-up log.
    pub fn access_note(&self) -> String {
        let say = |needed: Needs, role: &str| match self.access(needed) {
            Access::Open => "open to anyone who reaches it".to_string(),
            Access::Token => format!("the {role} or the admin token"),
            Access::AdminToken => "the admin token".to_string(),
            Access::Closed if needed == Needs::Admin => "closed: no --admin-token is set".into(),
            Access::Closed => format!("closed: no --admin-token nor --{role}-token is set"),
        };
        format!(
            "submitting, cancelling, retrying, opening reviews and listing workers: {}; \
             reading datasets and reviewing: {}; the workers' job routes: {}",
            say(Needs::Admin, "admin"),
            say(Needs::Reader, "annotator"),
            say(Needs::Worker, "worker"),
        )
    }
}

/// Bearer-token check for a route that needs `needed` ([`Config::access`]).
async fn authorize(
    state: &AppState,
    needed: Needs,
    request: Request<axum::body::Body>,
    next: Next,
) -> Response {
    let (admin, worker, annotator) = (
        state.config.admin_token.as_deref(),
        state.config.worker_token.as_deref(),
        state.config.annotator_token.as_deref(),
    );
    match state.config.access(needed) {
        Access::Open => return next.run(request).await,
        Access::Closed => {
            return ApiError::new(
                StatusCode::FORBIDDEN,
                "forbidden",
                "closed on this coordinator: it was given no token for these routes".into(),
            )
            .into_response()
        }
        Access::Token | Access::AdminToken => {}
    }
    let given = request
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "));
    let role = match given {
        Some(t) if admin.is_some_and(|a| same_token(t, a)) => Some(Role::Admin),
        Some(t) if worker.is_some_and(|w| same_token(t, w)) => Some(Role::Worker),
        Some(t) if annotator.is_some_and(|w| same_token(t, w)) => Some(Role::Annotator),
        _ => None,
    };
    let allowed = matches!(
        (needed, role),
        (_, Some(Role::Admin))
            | (Needs::Worker, Some(Role::Worker))
            | (Needs::Reader, Some(Role::Annotator))
    );
    match role {
        None => ApiError::new(
            StatusCode::UNAUTHORIZED,
            "unauthorized",
            "a valid bearer token is required".into(),
        )
        .into_response(),
        Some(_) if allowed => next.run(request).await,
        Some(_) => ApiError::new(
            StatusCode::FORBIDDEN,
            "forbidden",
            "this token's role cannot do this".into(),
        )
        .into_response(),
    }
}

/// Token equality in time independent of where the strings differ (the length is not
/// secret), so a client cannot find a token byte by byte from response times.
fn same_token(given: &str, expected: &str) -> bool {
    use subtle::ConstantTimeEq;
    bool::from(given.as_bytes().ct_eq(expected.as_bytes()))
}

/// The whole application, ready to serve. Outermost first: the request's span and id,
/// the host and cross-site rules, the body read within its time, then each route group's
/// authentication ([`api::router`]).
pub fn app(state: SharedState) -> axum::Router {
    use axum::middleware::from_fn_with_state;
    api::router(&state)
        .layer(from_fn_with_state(state.clone(), guard::read_body_in_time))
        .layer(from_fn_with_state(
            state.clone(),
            guard::check_browser_rules,
        ))
        .layer(axum::extract::DefaultBodyLimit::max(
            state.config.body_limit,
        ))
        .layer(axum::middleware::from_fn(telemetry::trace_requests))
        .with_state(state)
}

/// Reaps expired leases every `reap_interval_ms` until the process ends.
pub fn spawn_reaper(state: SharedState) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_millis(state.config.reap_interval_ms));
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tick.tick().await;
            match state
                .store
                .reap_expired(&state.config.retry_policy(), now_ms())
                .await
            {
                Ok(0) => {}
                Ok(n) => tracing::warn!("reaped {n} expired leases"),
                Err(e) => {
                    tracing::error!("reaper: {e}");
                    // The write probe replaces connections the failure may have spoilt, so
                    // the store recovers without a restart once it takes writes again.
                    if let Err(e) = state.store.ping().await {
                        tracing::error!("the store does not take writes: {e}");
                    }
                }
            }
        }
    })
}

/// Serves on `listener` until `shutdown` resolves, reaping leases meanwhile; then lets the
/// requests in flight finish.
///
/// The accept loop is hyper's own rather than `axum::serve`, which has no header timeout
/// and no connection limit: each connection holds a slot of `max_connections` (a
/// connection beyond them is closed at once) and must send each request's headers within
/// `header_timeout`.
pub async fn serve(
    store: Arc<dyn Store>,
    config: Config,
    listener: tokio::net::TcpListener,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    serve_with_probes(store, config, listener, None, shutdown).await
}

/// Connections the probe listener serves at once.
pub const PROBE_CONNECTIONS: usize = 32;

/// [`serve`], and on `probes` (plain HTTP) only `/healthz`, `/readyz` and `/metrics`, with
/// slots of their own: a server whose every connection is taken still answers its
/// orchestrator's probes.
pub async fn serve_with_probes(
    store: Arc<dyn Store>,
    config: Config,
    listener: tokio::net::TcpListener,
    probes: Option<tokio::net::TcpListener>,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let limits = config.limits.clone();
    let tls = config.tls.clone().map(tokio_rustls::TlsAcceptor::from);
    let state = Arc::new(AppState::new(store, config));
    let reaper = spawn_reaper(state.clone());
    let (closing, closing_seen) = tokio::sync::watch::channel(false);
    let main = accept_loop(
        listener,
        app(state.clone()),
        limits.max_connections,
        limits.header_timeout,
        tls,
        closing_seen.clone(),
    );
    let probe = async {
        if let Some(probes) = probes {
            let router = api::probe_router().with_state(state.clone());
            accept_loop(
                probes,
                router,
                PROBE_CONNECTIONS,
                limits.header_timeout,
                None,
                closing_seen,
            )
            .await;
        }
    };
    let stop = async move {
        shutdown.await;
        let _ = closing.send(true);
    };
    tokio::join!(main, probe, stop);
    reaper.abort();
    Ok(())
}

/// Accepts connections until `closing` turns true, then waits for those open to finish
/// (each closes gracefully).
async fn accept_loop(
    listener: tokio::net::TcpListener,
    router: axum::Router,
    max_connections: usize,
    header_timeout: Duration,
    tls: Option<tokio_rustls::TlsAcceptor>,
    mut closing: tokio::sync::watch::Receiver<bool>,
) {
    let slots = Arc::new(tokio::sync::Semaphore::new(max_connections.max(1)));
    let mut connections = tokio::task::JoinSet::new();
    let closing_seen = closing.clone();
    loop {
        let stream = tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok((stream, _)) => stream,
                Err(e) => {
                    // Out of descriptors or the like: wait instead of spinning.
                    tracing::warn!("accepting a connection: {e}");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
            // The guard `wait_for` returns is dropped inside: it may not cross an await.
            () = async { let _ = closing.wait_for(|closed| *closed).await; } => break,
        };
        while connections.try_join_next().is_some() {}
        let Ok(slot) = slots.clone().try_acquire_owned() else {
            metrics::connection_refused();
            drop(stream);
            continue;
        };
        let service = hyper_util::service::TowerToHyperService::new(router.clone());
        let closing_seen = closing_seen.clone();
        let tls = tls.clone();
        connections.spawn(async move {
            let _slot = slot;
            let Some(acceptor) = tls else {
                return serve_connection(stream, service, header_timeout, closing_seen).await;
            };
            // The handshake must finish within the header timeout: a client that connects
            // and sends nothing holds a slot no longer over TLS than without.
            match tokio::time::timeout(header_timeout, acceptor.accept(stream)).await {
                Ok(Ok(stream)) => {
                    serve_connection(stream, service, header_timeout, closing_seen).await
                }
                Ok(Err(e)) => {
                    metrics::tls_handshake_failed();
                    tracing::debug!("TLS handshake: {e}");
                }
                Err(_) => {
                    metrics::tls_handshake_failed();
                    tracing::debug!("TLS handshake: not finished in {header_timeout:?}");
                }
            }
        });
    }
    while connections.join_next().await.is_some() {}
}

/// One connection, plain or TLS, until it ends or the server closes (then gracefully).
async fn serve_connection<S>(
    stream: S,
    service: hyper_util::service::TowerToHyperService<axum::Router>,
    header_timeout: Duration,
    mut closing_seen: tokio::sync::watch::Receiver<bool>,
) where
    S: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin + Send + 'static,
{
    let mut builder = hyper::server::conn::http1::Builder::new();
    builder
        .timer(hyper_util::rt::TokioTimer::new())
        .header_read_timeout(header_timeout);
    let connection = builder.serve_connection(hyper_util::rt::TokioIo::new(stream), service);
    let mut connection = std::pin::pin!(connection);
    let closed = async move {
        while !*closing_seen.borrow_and_update() {
            if closing_seen.changed().await.is_err() {
                break;
            }
        }
    };
    tokio::select! {
        result = connection.as_mut() => {
            if let Err(e) = result {
                tracing::debug!("connection: {e}");
            }
        }
        () = closed => {
            connection.as_mut().graceful_shutdown();
            let _ = connection.await;
        }
    }
}
