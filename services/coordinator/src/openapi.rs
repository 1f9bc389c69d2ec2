//! The OpenAPI document of the coordinator, generated from the routes it serves
//! ([`crate::api::groups`]: each handler's `#[utoipa::path]` and the contract's types). The
//! committed copy, `services/coordinator/openapi.json`, is checked against it by a test.

use utoipa::OpenApi;

#[derive(OpenApi)]
#[openapi(info(
    title = "la3d coordinator",
    description = "Jobs, progress and labels of la3d datasets."
))]
struct Info;

/// The document of every documented route.
pub fn document() -> utoipa::openapi::OpenApi {
    let mut doc = Info::openapi();
    for (_, group) in crate::api::groups() {
        doc.merge(group.into_openapi());
    }
    doc
}

/// The document as committed: pretty JSON with a final newline.
pub fn document_text() -> String {
    let mut text = serde_json::to_string_pretty(&document()).unwrap_or_default();
    text.push('\n');
    text
}
