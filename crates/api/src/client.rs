//! A typed client of the coordinator's API, for admins (submit, watch, retry, cancel,
//! export) and for workers (claim, heartbeat, complete, fail). Every answer is decoded into
//! the contract's types; every error answer into an [`ErrorDetail`].

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use reqwest::Method;
use serde::de::DeserializeOwned;
use serde::Serialize;

use crate::review::*;
use crate::wire::*;
use crate::ErrorDetail;

#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("coordinator unreachable: {}", with_causes(.0))]
    Unreachable(#[from] reqwest::Error),
    #[error("the client's TLS settings: {0}")]
    Tls(String),
    #[error("coordinator answered {status} {}: {}", error.code, error.message)]
    Api { status: u16, error: ErrorDetail },
    #[error("coordinator answered {status} with a body that is not the API's: {body}")]
    Malformed { status: u16, body: String },
    #[error("writing the coordinator's answer: {0}")]
    Io(#[from] std::io::Error),
}

impl ClientError {
    /// The job's lease is gone (reaped, cancelled, finished): its result is not wanted.
    pub fn is_lease_lost(&self) -> bool {
        matches!(self, ClientError::Api { status: 409, error } if error.code == "lease_lost")
    }

    /// The answer's status, when there was one.
    pub fn status(&self) -> Option<u16> {
        match self {
            ClientError::Api { status, .. } | ClientError::Malformed { status, .. } => {
                Some(*status)
            }
            ClientError::Unreachable(e) => e.status().map(|s| s.as_u16()),
            ClientError::Io(_) | ClientError::Tls(_) => None,
        }
    }

    /// The API's error code, when it answered with one.
    pub fn code(&self) -> Option<&str> {
        match self {
            ClientError::Api { error, .. } => Some(&error.code),
            _ => None,
        }
    }
}

pub type Result<T> = std::result::Result<T, ClientError>;

/// reqwest's own message names only the URL; why the connection failed (a certificate of
/// an unknown issuer, a refused connection) is in its sources.
fn with_causes(e: &reqwest::Error) -> String {
    let mut out = e.to_string();
    let mut source = std::error::Error::source(e);
    while let Some(cause) = source {
        let text = cause.to_string();
        if !out.contains(&text) {
            out.push_str(": ");
            out.push_str(&text);
        }
        source = cause.source();
    }
    out
}

/// Makes ring the process's TLS crypto provider, which every HTTPS client here needs
/// (reqwest is built without one, to keep aws-lc's cmake build out). Calling it again, or
/// after another provider was installed, does nothing. (ring though rustls deprecated it for
/// its lack of post-quantum key exchange: see `la3d_coordinator::tls::provider`.)
#[allow(deprecated)]
pub fn install_tls_provider() {
    let _ = rustls::crypto::ring::default_provider().install_default();
}

/// The current span's trace context as headers (W3C `traceparent`, `tracestate`), by the
/// process's propagator: a worker's calls then appear in the coordinator's trace under the
/// job's span. Nothing unless a propagator was installed (`la3d --otlp-endpoint`).
pub fn trace_context() -> Vec<(String, String)> {
    use opentelemetry::propagation::Injector;
    use tracing_opentelemetry::OpenTelemetrySpanExt;
    struct Headers(Vec<(String, String)>);
    impl Injector for Headers {
        fn set(&mut self, key: &str, value: String) {
            self.0.push((key.to_string(), value));
        }
    }
    let context = tracing::Span::current().context();
    let mut headers = Headers(Vec::new());
    opentelemetry::global::get_text_map_propagator(|p| p.inject_context(&context, &mut headers));
    headers.0
}

/// How a client reaches an `https://` coordinator.
#[derive(Debug, Clone, Default)]
pub struct ClientTls {
    /// PEM bundle of the certificate authorities to trust instead of the system's (a
    /// private CA, as `curl --cacert`).
    pub ca_pem: Option<Vec<u8>>,
    /// PEM of this client's certificate chain and its private key, for a coordinator that
    /// asks every client for one.
    pub identity_pem: Option<Vec<u8>>,
}

/// The body of a POST that carries nothing: the API takes only JSON where state changes.
#[derive(Serialize)]
struct Empty {}

const EMPTY: Empty = Empty {};

/// Which labels an export writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Labels {
    /// The pipeline's, untouched by the review.
    Pseudo,
    /// As the review left them (every image not discarded).
    Refined,
    /// As the review left them, of the images submitted in it alone.
    ReviewedOnly,
}

/// The coordinator at one base URL, with one bearer token (admin or worker).
#[derive(Clone)]
pub struct Client {
    http: reqwest::Client,
    base: String,
    token: Option<String>,
    /// Prefix of this client's request ids (`x-request-id`, in the coordinator's log).
    tag: String,
}

fn body_excerpt(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).chars().take(200).collect()
}

impl Client {
    /// `base` is e.g. `http://127.0.0.1:8080`. Requests time out after 30 s (5 s to
    /// connect).
    pub fn new(base: &str, token: Option<String>) -> Result<Self> {
        Self::with_timeout(base, token, Duration::from_secs(30))
    }

    pub fn with_timeout(base: &str, token: Option<String>, timeout: Duration) -> Result<Self> {
        Self::with_tls(base, token, timeout, &ClientTls::default())
    }

    pub fn with_tls(
        base: &str,
        token: Option<String>,
        timeout: Duration,
        tls: &ClientTls,
    ) -> Result<Self> {
        install_tls_provider();
        let mut http = reqwest::Client::builder()
            .timeout(timeout)
            .connect_timeout(Duration::from_secs(5).min(timeout));
        if let Some(pem) = &tls.ca_pem {
            let certs = reqwest::Certificate::from_pem_bundle(pem)
                .map_err(|e| ClientError::Tls(format!("the CA file: {}", with_causes(&e))))?;
            if certs.is_empty() {
                return Err(ClientError::Tls(
                    "the CA file has no CERTIFICATE block".into(),
                ));
            }
            http = http.tls_certs_only(certs);
        }
        if let Some(pem) = &tls.identity_pem {
            let identity = reqwest::Identity::from_pem(pem).map_err(|e| {
                ClientError::Tls(format!(
                    "the client certificate and key: {}",
                    with_causes(&e)
                ))
            })?;
            http = http.identity(identity);
        }
        Ok(Self {
            http: http.build()?,
            base: base.trim_end_matches('/').to_string(),
            token: token.filter(|t| !t.is_empty()),
            tag: format!("client-{}", std::process::id()),
        })
    }

    /// Request ids are `TAG-N`.
    pub fn tagged(mut self, tag: impl Into<String>) -> Self {
        self.tag = tag.into();
        self
    }

    pub fn base(&self) -> &str {
        &self.base
    }

    /// Sends one request: a success's response, its body still to read; an error answer
    /// decoded.
    async fn start<B: Serialize + ?Sized>(
        &self,
        method: Method,
        path: &str,
        body: Option<&B>,
    ) -> Result<reqwest::Response> {
        static NEXT: AtomicU64 = AtomicU64::new(1);
        let n = NEXT.fetch_add(1, Ordering::Relaxed);
        let mut request = self
            .http
            .request(method, format!("{}{path}", self.base))
            .header("x-request-id", format!("{}-{n}", self.tag));
        if let Some(body) = body {
            request = request.json(body);
        }
        if let Some(t) = &self.token {
            request = request.bearer_auth(t);
        }
        for (name, value) in trace_context() {
            request = request.header(name, value);
        }
        let response = request.send().await?;
        let status = response.status().as_u16();
        if (200..300).contains(&status) {
            return Ok(response);
        }
        let bytes = response.bytes().await?;
        match serde_json::from_slice::<ErrorBody>(&bytes) {
            Ok(e) => Err(ClientError::Api {
                status,
                error: e.error,
            }),
            Err(_) => Err(ClientError::Malformed {
                status,
                body: body_excerpt(&bytes),
            }),
        }
    }

    /// Sends one request; a success's body as bytes.
    async fn send<B: Serialize + ?Sized>(
        &self,
        method: Method,
        path: &str,
        body: Option<&B>,
    ) -> Result<(u16, bytes::Bytes)> {
        let response = self.start(method, path, body).await?;
        let status = response.status().as_u16();
        Ok((status, response.bytes().await?))
    }

    fn decode<R: DeserializeOwned>(status: u16, bytes: &[u8]) -> Result<R> {
        serde_json::from_slice(bytes).map_err(|e| ClientError::Malformed {
            status,
            body: format!("{e}: {}", body_excerpt(bytes)),
        })
    }

    async fn get<R: DeserializeOwned>(&self, path: &str) -> Result<R> {
        let (status, bytes) = self.send::<()>(Method::GET, path, None).await?;
        Self::decode(status, &bytes)
    }

    async fn post<B: Serialize + ?Sized, R: DeserializeOwned>(
        &self,
        path: &str,
        body: Option<&B>,
    ) -> Result<R> {
        let (status, bytes) = self.send(Method::POST, path, body).await?;
        Self::decode(status, &bytes)
    }

    // Admins.

    /// Submits a dataset (or returns the one of that name, unchanged).
    pub async fn submit(&self, dataset: &SubmitDataset) -> Result<Submitted> {
        self.post("/v1/datasets", Some(dataset)).await
    }

    pub async fn datasets(&self) -> Result<DatasetList> {
        self.get("/v1/datasets").await
    }

    pub async fn progress(&self, dataset: i64) -> Result<Progress> {
        self.get(&format!("/v1/datasets/{dataset}")).await
    }

    pub async fn failures(&self, dataset: i64) -> Result<Failures> {
        self.get(&format!("/v1/datasets/{dataset}/failures")).await
    }

    pub async fn skipped(&self, dataset: i64) -> Result<Vec<SkippedObject>> {
        self.get(&format!("/v1/datasets/{dataset}/skipped")).await
    }

    pub async fn unlabelled(&self, dataset: i64) -> Result<UnlabelledList> {
        self.get(&format!("/v1/datasets/{dataset}/unlabelled"))
            .await
    }

    /// Dead jobs back to the queue: all of them, or those that died of `code`.
    pub async fn retry_failed(&self, dataset: i64, code: Option<&str>) -> Result<Changed> {
        let body = RetryBody {
            code: code.map(str::to_string),
        };
        self.post(&format!("/v1/datasets/{dataset}/retry-failed"), Some(&body))
            .await
    }

    pub async fn cancel(&self, dataset: i64) -> Result<Changed> {
        self.post(&format!("/v1/datasets/{dataset}/cancel"), Some(&EMPTY))
            .await
    }

    pub async fn resume(&self, dataset: i64) -> Result<Changed> {
        self.post(&format!("/v1/datasets/{dataset}/resume"), Some(&EMPTY))
            .await
    }

    /// The COCO3D file of the dataset's boxes so far, whole in memory.
    pub async fn export_bytes(&self, dataset: i64) -> Result<bytes::Bytes> {
        let (_, bytes) = self
            .send::<()>(Method::GET, &format!("/v1/datasets/{dataset}/export"), None)
            .await?;
        Ok(bytes)
    }

    /// The COCO3D file written into `out` as it streams (it may be large); its size.
    pub async fn export_into(&self, dataset: i64, out: &mut impl std::io::Write) -> Result<u64> {
        self.export_labels_into(dataset, Labels::Pseudo, out).await
    }

    /// [`Self::export_into`], of the pseudo labels or of the review's outcome.
    pub async fn export_labels_into(
        &self,
        dataset: i64,
        labels: Labels,
        out: &mut impl std::io::Write,
    ) -> Result<u64> {
        let query = match labels {
            Labels::Pseudo => "labels=pseudo",
            Labels::Refined => "labels=refined",
            Labels::ReviewedOnly => "labels=refined&reviewed=only",
        };
        let mut response = self
            .start::<()>(
                Method::GET,
                &format!("/v1/datasets/{dataset}/export?{query}"),
                None,
            )
            .await?;
        let mut written = 0u64;
        while let Some(chunk) = response.chunk().await? {
            out.write_all(&chunk)?;
            written = written.saturating_add(chunk.len() as u64);
        }
        Ok(written)
    }

    pub async fn throughput(&self, dataset: i64) -> Result<Throughput> {
        self.get(&format!("/v1/datasets/{dataset}/throughput"))
            .await
    }

    pub async fn worst(&self, dataset: i64, limit: i64) -> Result<WorstBoxes> {
        self.get(&format!("/v1/datasets/{dataset}/worst?limit={limit}"))
            .await
    }

    pub async fn workers(&self) -> Result<WorkerList> {
        self.get("/v1/workers").await
    }

    // The review (admins open it; annotators and admins do the rest).

    /// Opens the dataset for review (again: adds what finished since); images added.
    pub async fn open_review(&self, dataset: i64) -> Result<Changed> {
        self.post(&format!("/v1/datasets/{dataset}/review"), Some(&EMPTY))
            .await
    }

    pub async fn claim_review(
        &self,
        dataset: i64,
        body: &ReviewClaimBody,
    ) -> Result<ReviewClaimed> {
        self.post(&format!("/v1/datasets/{dataset}/review/claim"), Some(body))
            .await
    }

    pub async fn review_image(&self, dataset: i64, image: i64) -> Result<ImageReview> {
        self.get(&format!("/v1/datasets/{dataset}/review/images/{image}"))
            .await
    }

    /// A box to start from for an annotation without one (its 2D box at its mask's depth).
    pub async fn review_start_box(
        &self,
        dataset: i64,
        image: i64,
        annotation: i64,
    ) -> Result<CameraBox> {
        self.get(&format!(
            "/v1/datasets/{dataset}/review/images/{image}/boxes/{annotation}/start"
        ))
        .await
    }

    pub async fn renew_review(
        &self,
        dataset: i64,
        image: i64,
        token: &str,
    ) -> Result<HeartbeatAnswer> {
        let body = ReviewLeaseBody {
            token: token.to_string(),
        };
        self.post(
            &format!("/v1/datasets/{dataset}/review/images/{image}/renew"),
            Some(&body),
        )
        .await
    }

    pub async fn change_review(
        &self,
        dataset: i64,
        image: i64,
        body: &ReviewChangeBody,
    ) -> Result<ImageReview> {
        self.post(
            &format!("/v1/datasets/{dataset}/review/images/{image}/changes"),
            Some(body),
        )
        .await
    }

    pub async fn submit_review(
        &self,
        dataset: i64,
        image: i64,
        body: &ReviewSubmitBody,
    ) -> Result<()> {
        self.send(
            Method::POST,
            &format!("/v1/datasets/{dataset}/review/images/{image}/submit"),
            Some(body),
        )
        .await
        .map(|_| ())
    }

    /// The source image as PNG.
    pub async fn source_png(&self, dataset: i64, image: i64) -> Result<bytes::Bytes> {
        let (_, bytes) = self
            .send::<()>(
                Method::GET,
                &format!("/v1/datasets/{dataset}/images/{image}/image.png"),
                None,
            )
            .await?;
        Ok(bytes)
    }

    /// The scene's coloured points (at most `max_points`), as the review page reads them.
    pub async fn points(
        &self,
        dataset: i64,
        image: i64,
        max_points: Option<u64>,
    ) -> Result<crate::PointCloud> {
        let query = max_points.map_or(String::new(), |n| format!("?max_points={n}"));
        let (status, bytes) = self
            .send::<()>(
                Method::GET,
                &format!("/v1/datasets/{dataset}/images/{image}/points{query}"),
                None,
            )
            .await?;
        crate::PointCloud::from_bytes(&bytes).map_err(|e| ClientError::Malformed {
            status,
            body: e.to_string(),
        })
    }

    pub async fn review_report(&self, dataset: i64) -> Result<ReviewReport> {
        self.get(&format!("/v1/datasets/{dataset}/review/report"))
            .await
    }

    // Workers.

    pub async fn claim(&self, body: &ClaimBody) -> Result<Claimed> {
        self.post("/v1/jobs/claim", Some(body)).await
    }

    pub async fn heartbeat(&self, job: i64, token: &str) -> Result<HeartbeatAnswer> {
        let body = HeartbeatBody {
            token: token.to_string(),
        };
        self.post(&format!("/v1/jobs/{job}/heartbeat"), Some(&body))
            .await
    }

    /// Posts a job's result (204: nothing to decode).
    pub async fn complete(&self, job: i64, body: &CompleteBody) -> Result<()> {
        self.send(
            Method::POST,
            &format!("/v1/jobs/{job}/complete"),
            Some(body),
        )
        .await
        .map(|_| ())
    }

    pub async fn fail(&self, job: i64, body: &FailBody) -> Result<FailAnswer> {
        self.post(&format!("/v1/jobs/{job}/fail"), Some(body)).await
    }
}
