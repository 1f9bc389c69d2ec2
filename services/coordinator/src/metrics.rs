//! `GET /metrics`: Prometheus text exposition, computed from the store on each scrape so
//! that every coordinator behind a load balancer reports the same numbers.

use std::fmt::Write;

use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};

use crate::progress::stage_percentiles;
use crate::{now_ms, ApiError, SharedState};

/// Workers seen within this window count as active.
const ACTIVE_MS: i64 = 60_000;

/// Connections this process closed on accept because every slot was taken (a number of
/// this process, unlike the store's).
static CONNECTIONS_REFUSED: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

pub fn connection_refused() {
    CONNECTIONS_REFUSED.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
}

/// TLS handshakes that failed or did not finish in the header timeout.
static TLS_HANDSHAKES_FAILED: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

pub fn tls_handshake_failed() {
    TLS_HANDSHAKES_FAILED.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
}

#[utoipa::path(get, path = "/metrics", responses(
    (status = 200, description = "Prometheus text format", content_type = "text/plain")))]
pub async fn metrics(State(state): State<SharedState>) -> Result<Response, ApiError> {
    let store = state.store.as_ref();
    let mut out = String::new();
    // Writing to a String cannot fail.
    let _ = writeln!(
        out,
        "# HELP la3d_jobs Jobs by kind and state.\n# TYPE la3d_jobs gauge"
    );
    for (kind, s, n) in store.job_counts().await? {
        let _ = writeln!(
            out,
            "la3d_jobs{{kind=\"{}\",state=\"{s}\"}} {n}",
            kind.as_str()
        );
    }
    for (name, value) in store.counters().await? {
        let help = match name.as_str() {
            "lease_expiries" => "Leases that expired and were reaped.",
            "stale_results" => "Results and failures refused because their lease was lost.",
            "attempts" => "Job attempts started.",
            "readiness_probes" => "Readiness probes that wrote to the store.",
            _ => "Counter.",
        };
        let _ = writeln!(
            out,
            "# HELP la3d_{name}_total {help}\n# TYPE la3d_{name}_total counter\nla3d_{name}_total {value}"
        );
    }
    let now = now_ms();
    // Claims refresh `last_seen`; a worker deep in long jobs shows by its leases instead.
    let holding: std::collections::BTreeSet<String> = store
        .running_by_worker()
        .await?
        .into_iter()
        .map(|(w, _)| w)
        .collect();
    let active = store
        .workers()
        .await?
        .iter()
        .filter(|w| now - w.last_seen_ms < ACTIVE_MS || holding.contains(&w.id))
        .count();
    let _ = writeln!(
        out,
        "# HELP la3d_workers_active Workers seen in the last minute or holding a lease.\n# TYPE la3d_workers_active gauge\nla3d_workers_active {active}"
    );
    let _ = writeln!(
        out,
        "# HELP la3d_stage_duration_ms Stage durations over recent jobs, milliseconds.\n# TYPE la3d_stage_duration_ms summary"
    );
    for (stage, p) in stage_percentiles(&store.recent_stage_ms(20_000).await?) {
        for (q, v) in [("0.5", p.p50), ("0.9", p.p90), ("0.99", p.p99)] {
            let _ = writeln!(
                out,
                "la3d_stage_duration_ms{{stage=\"{stage}\",quantile=\"{q}\"}} {v}"
            );
        }
        let _ = writeln!(
            out,
            "la3d_stage_duration_ms_count{{stage=\"{stage}\"}} {}",
            p.count
        );
    }
    let _ = writeln!(
        out,
        "# HELP la3d_progress_computations_total Progress answers this coordinator computed from the store (the rest came from its cache).\n# TYPE la3d_progress_computations_total counter\nla3d_progress_computations_total {}",
        state.progress.computed.load(std::sync::atomic::Ordering::Relaxed)
    );
    let _ = writeln!(
        out,
        "# HELP la3d_connections_refused_total Connections this coordinator closed at the connection limit.\n# TYPE la3d_connections_refused_total counter\nla3d_connections_refused_total {}",
        CONNECTIONS_REFUSED.load(std::sync::atomic::Ordering::Relaxed)
    );
    let _ = writeln!(
        out,
        "# HELP la3d_tls_handshakes_failed_total TLS handshakes this coordinator saw fail or time out (a client without the CA, a plain-HTTP client, a missing client certificate).\n# TYPE la3d_tls_handshakes_failed_total counter\nla3d_tls_handshakes_failed_total {}",
        TLS_HANDSHAKES_FAILED.load(std::sync::atomic::Ordering::Relaxed)
    );
    let counts = &state.batcher.counts;
    for (name, what, tally) in [
        ("completions", "Completions", &counts.completions),
        ("heartbeats", "Heartbeats", &counts.heartbeats),
    ] {
        let load = |c: &std::sync::atomic::AtomicU64| c.load(std::sync::atomic::Ordering::Relaxed);
        let _ = writeln!(
            out,
            "# HELP la3d_{name}_written_total {what} this coordinator wrote to the store.\n# TYPE la3d_{name}_written_total counter\nla3d_{name}_written_total {}\n# HELP la3d_{name}_batches_total Transactions those were written in (a batch each).\n# TYPE la3d_{name}_batches_total counter\nla3d_{name}_batches_total {}",
            load(&tally.requests),
            load(&tally.batches)
        );
    }
    Ok(([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], out).into_response())
}
