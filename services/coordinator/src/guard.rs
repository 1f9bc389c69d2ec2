//! What a browser or a slow client can do to the coordinator, refused before any handler:
//! requests for a host the coordinator is not (DNS rebinding), state changes from another
//! site (cross-site request forgery: a form or `text/plain` POST needs no preflight, so
//! every POST must be JSON and same-origin), and bodies that arrive too slowly.

use axum::body::Body;
use axum::extract::State;
use axum::http::{header, HeaderMap, Method, Request, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use crate::{ApiError, SharedState};

/// The host names a loopback coordinator answers to by default.
pub const LOOPBACK_HOSTS: [&str; 3] = ["localhost", "127.0.0.1", "::1"];

/// The host part of a `Host` header value or of an origin's authority: without the port,
/// IPv6 brackets removed, lower case.
pub fn host_name(authority: &str) -> String {
    let authority = authority.trim();
    let name = match authority.strip_prefix('[') {
        Some(rest) => rest.split(']').next().unwrap_or_default(),
        None => authority.split(':').next().unwrap_or_default(),
    };
    name.trim_end_matches('.').to_ascii_lowercase()
}

fn refuse(status: StatusCode, code: &'static str, message: String) -> Response {
    ApiError::new(status, code, message).into_response()
}

/// The `Host` a request names must be one of the allowed names (when the coordinator has a
/// list); a state change must be JSON, and must not come from another origin.
pub async fn check_browser_rules(
    State(state): State<SharedState>,
    request: Request<Body>,
    next: Next,
) -> Response {
    let headers = request.headers();
    let host = headers
        .get(header::HOST)
        .and_then(|v| v.to_str().ok())
        .map(str::to_string)
        .or_else(|| request.uri().authority().map(|a| a.to_string()));
    if let Some(allowed) = &state.config.allowed_hosts {
        let name = host.as_deref().map(host_name).unwrap_or_default();
        if !allowed.iter().any(|a| a.eq_ignore_ascii_case(&name)) {
            return refuse(
                StatusCode::MISDIRECTED_REQUEST,
                "unknown_host",
                format!(
                    "this coordinator answers to {allowed:?}, not to the host {name:?} (a name \
                     that resolves here is not enough: give it with --allowed-host)"
                ),
            );
        }
    }
    let safe = matches!(
        *request.method(),
        Method::GET | Method::HEAD | Method::OPTIONS
    );
    if !safe {
        if let Some(problem) = cross_site(headers, host.as_deref()) {
            return refuse(StatusCode::FORBIDDEN, "cross_origin", problem);
        }
        let json = headers
            .get(header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.split(';').next())
            .is_some_and(|t| t.trim().eq_ignore_ascii_case("application/json"));
        if !json {
            return refuse(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "json_required",
                "a request that changes anything must be `Content-Type: application/json` \
                 (an empty body is `{}`)"
                    .into(),
            );
        }
    }
    next.run(request).await
}

/// Why a state-changing request looks like it came from another site: its `Origin` is not
/// this host, or the browser says so (`Sec-Fetch-Site`). Clients that are not browsers send
/// neither header.
pub fn cross_site(headers: &HeaderMap, host: Option<&str>) -> Option<String> {
    if let Some(site) = headers.get("sec-fetch-site").and_then(|v| v.to_str().ok()) {
        if !matches!(site, "same-origin" | "none") {
            return Some(format!("a {site} request may not change anything here"));
        }
    }
    let origin = headers.get(header::ORIGIN)?.to_str().unwrap_or("null");
    let authority = origin
        .strip_prefix("http://")
        .or_else(|| origin.strip_prefix("https://"));
    let same = match (authority, host) {
        (Some(a), Some(h)) => a.eq_ignore_ascii_case(h.trim()),
        _ => false,
    };
    (!same).then(|| {
        format!(
            "a request from the origin {origin:?} may not change anything on {}",
            host.unwrap_or("this host")
        )
    })
}

/// A request body must arrive whole within the body timeout: a client that declares a
/// large body and sends it a byte at a time would otherwise hold its connection for ever.
pub async fn read_body_in_time(
    State(state): State<SharedState>,
    request: Request<Body>,
    next: Next,
) -> Response {
    if matches!(*request.method(), Method::GET | Method::HEAD) {
        return next.run(request).await;
    }
    let (parts, body) = request.into_parts();
    let limit = state.config.body_limit;
    let limited = http_body_util::Limited::new(body, limit);
    let read = tokio::time::timeout(
        state.config.limits.body_timeout,
        http_body_util::BodyExt::collect(limited),
    )
    .await;
    match read {
        Ok(Ok(collected)) => {
            let body = Body::from(collected.to_bytes());
            next.run(Request::from_parts(parts, body)).await
        }
        Ok(Err(e)) if e.is::<http_body_util::LengthLimitError>() => refuse(
            StatusCode::PAYLOAD_TOO_LARGE,
            "payload_too_large",
            format!("the body is larger than {limit} bytes"),
        ),
        Ok(Err(e)) => refuse(
            StatusCode::BAD_REQUEST,
            "bad_request",
            format!("reading the body: {e}"),
        ),
        Err(_) => {
            let mut answer = refuse(
                StatusCode::REQUEST_TIMEOUT,
                "body_timeout",
                format!(
                    "the body did not arrive within {:?}",
                    state.config.limits.body_timeout
                ),
            );
            answer.headers_mut().insert(
                header::CONNECTION,
                axum::http::HeaderValue::from_static("close"),
            );
            answer
        }
    }
}
