//! A span for every request, carrying its id: the client's `x-request-id` when it sends a
//! sane one, else a fresh one; the id goes back in the answer's `x-request-id`, so a
//! client's report and the coordinator's log meet on it.

use std::time::Instant;

use axum::body::Body;
use axum::http::{HeaderValue, Request};
use axum::middleware::Next;
use axum::response::Response;
use tracing::Instrument;

pub const REQUEST_ID: &str = "x-request-id";

/// A client's id is kept when it is short and plain (it goes into logs).
pub fn sane(id: &str) -> bool {
    !id.is_empty()
        && id.len() <= 64
        && id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b"-_.:/".contains(&b))
}

/// A request id for a request that brought none (or one not [`sane`]).
pub fn fresh_id() -> String {
    format!("{:016x}", rand::random::<u64>())
}

/// The request's headers as the propagator reads them.
struct HeaderExtractor<'a>(&'a axum::http::HeaderMap);

impl opentelemetry::propagation::Extractor for HeaderExtractor<'_> {
    fn get(&self, key: &str) -> Option<&str> {
        self.0.get(key).and_then(|v| v.to_str().ok())
    }

    fn keys(&self) -> Vec<&str> {
        self.0.keys().map(axum::http::HeaderName::as_str).collect()
    }
}

pub async fn trace_requests(request: Request<Body>, next: Next) -> Response {
    let id = request
        .headers()
        .get(REQUEST_ID)
        .and_then(|v| v.to_str().ok())
        .filter(|v| sane(v))
        .map_or_else(fresh_id, str::to_string);
    let path = request.uri().path();
    let span = tracing::info_span!(
        "request",
        id = %id,
        method = %request.method(),
        path = %path,
        dataset = tracing::field::Empty,
        job = tracing::field::Empty,
        worker = tracing::field::Empty,
    );
    // A client's trace context (a worker's job span) makes this request part of its trace.
    // A context that is not valid leaves the span a root.
    {
        use tracing_opentelemetry::OpenTelemetrySpanExt;
        let parent = opentelemetry::global::get_text_map_propagator(|p| {
            p.extract(&HeaderExtractor(request.headers()))
        });
        if opentelemetry::trace::TraceContextExt::has_active_span(&parent) {
            let _ = span.set_parent(parent);
        }
    }
    // The dataset or job a route names, as fields of its own for log collectors.
    let mut parts = path.split('/').skip(1);
    if let (Some("v1"), Some(kind), Some(n)) = (parts.next(), parts.next(), parts.next()) {
        if let Ok(n) = n.parse::<i64>() {
            match kind {
                "datasets" => {
                    span.record("dataset", n);
                }
                "jobs" => {
                    span.record("job", n);
                }
                _ => {}
            }
        }
    }
    let started = Instant::now();
    let mut response = next.run(request).instrument(span.clone()).await;
    let status = response.status().as_u16();
    let ms = started.elapsed().as_secs_f64() * 1e3;
    span.in_scope(|| match status {
        500.. => tracing::warn!(status, ms, "answered"),
        400..=499 => tracing::info!(status, ms, "answered"),
        _ => tracing::debug!(status, ms, "answered"),
    });
    if let Ok(value) = HeaderValue::from_str(&id) {
        response.headers_mut().insert(REQUEST_ID, value);
    }
    response
}
