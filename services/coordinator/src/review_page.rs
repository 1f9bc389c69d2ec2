//! The review page: the paper's four panels (the scene's points with every box, three
//! orthographic views along the selected box's axes, its attributes and shortcuts, the image
//! with the boxes projected), one static page over the review API.
//!
//! The page is ours and embedded; three.js comes from npm (`web/package.json`, pinned by
//! `web/package-lock.json`) and is read at request time from the deployment's install of it
//! ([`crate::Config::web_assets`]), never vendored into the repository.

use axum::extract::{Path, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};

use crate::{ApiError, SharedState};

/// The install the page's libraries come from when the deployment names none: this
/// source tree's `web/` (after `npm ci --prefix services/coordinator/web`).
pub const DEFAULT_WEB_ASSETS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/web");

/// The library files the page imports, by the name it asks for, and where npm puts them.
const LIBRARIES: [(&str, &str); 3] = [
    (
        "three.module.min.js",
        "node_modules/three/build/three.module.min.js",
    ),
    (
        "three.core.min.js",
        "node_modules/three/build/three.core.min.js",
    ),
    (
        "OrbitControls.js",
        "node_modules/three/examples/jsm/controls/OrbitControls.js",
    ),
];

pub async fn page() -> Response {
    static POLICY: std::sync::OnceLock<axum::http::HeaderValue> = std::sync::OnceLock::new();
    crate::page_policy::html_page(include_str!("../web/review.html"), &POLICY)
}

pub async fn script() -> Response {
    (
        [(header::CONTENT_TYPE, "text/javascript; charset=utf-8")],
        include_str!("../web/review.js"),
    )
        .into_response()
}

/// One of [`LIBRARIES`], from the deployment's npm install; any other name is 404, so no
/// request chooses a file.
pub async fn library(
    State(state): State<SharedState>,
    Path(name): Path<String>,
) -> Result<Response, ApiError> {
    let Some((_, relative)) = LIBRARIES.iter().find(|(n, _)| *n == name) else {
        return Err(ApiError::new(
            StatusCode::NOT_FOUND,
            "not_found",
            format!("the review page has no library {name:?}"),
        ));
    };
    let root = state
        .config
        .web_assets
        .clone()
        .unwrap_or_else(|| DEFAULT_WEB_ASSETS.into());
    let path = root.join(relative);
    match tokio::fs::read(&path).await {
        Ok(bytes) => Ok((
            [
                (header::CONTENT_TYPE, "text/javascript; charset=utf-8"),
                (header::CACHE_CONTROL, "max-age=3600"),
            ],
            bytes,
        )
            .into_response()),
        Err(e) => Err(ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "page_libraries_missing",
            format!(
                "{}: {e}: the review page's libraries are not installed; run `npm ci \
                 --prefix services/coordinator/web` (or give --web-assets the folder \
                 holding that install)",
                path.display()
            ),
        )),
    }
}
