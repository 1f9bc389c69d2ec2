//! What a browser may do with the coordinator's pages (the dashboard and the review page):
//! never shown in another site's frame (a foreign page could frame the review and steer an
//! annotator's clicks), and only the page's own scripts run: each inline block by its
//! hash, everything else from this origin.

use axum::http::{header, HeaderName, HeaderValue};
use axum::response::{IntoResponse, Response};
use base64::Engine;
use sha2::{Digest, Sha256};

/// The contents of every inline `<script>` block of `html` (those without `src`).
fn inline_scripts(html: &str) -> Vec<&str> {
    let mut out = Vec::new();
    let mut rest = html;
    while let Some(open) = rest.find("<script") {
        let after = &rest[open..];
        let Some(tag_end) = after.find('>') else {
            break;
        };
        let tag = &after[..tag_end];
        let body = &after[tag_end + 1..];
        let Some(close) = body.find("</script>") else {
            break;
        };
        if !tag.contains(" src=") {
            out.push(&body[..close]);
        }
        rest = &body[close..];
    }
    out
}

/// The Content-Security-Policy of a page: its inline scripts by SHA-256, scripts, data and
/// connections from this origin only, no framing, no plugins, no `<base>`. Styles may be
/// inline (the pages set them in markup); images may be `data:` and `blob:` (the icon,
/// the image panel).
pub fn content_security_policy(html: &str) -> String {
    let hashes: String = inline_scripts(html)
        .iter()
        .map(|s| {
            let digest = Sha256::digest(s.as_bytes());
            format!(
                " 'sha256-{}'",
                base64::engine::general_purpose::STANDARD.encode(digest)
            )
        })
        .collect();
    format!(
        "default-src 'self'; script-src 'self'{hashes}; style-src 'self' 'unsafe-inline'; \
         img-src 'self' data: blob:; connect-src 'self'; object-src 'none'; base-uri 'none'; \
         form-action 'self'; frame-ancestors 'none'"
    )
}

/// An HTML page with its policy. The policy is computed from the page itself, so an edit
/// to an inline script cannot leave a stale hash behind.
pub fn html_page(html: &'static str, policy: &std::sync::OnceLock<HeaderValue>) -> Response {
    let csp = policy
        .get_or_init(|| {
            HeaderValue::from_str(&content_security_policy(html))
                .unwrap_or_else(|_| HeaderValue::from_static("frame-ancestors 'none'"))
        })
        .clone();
    let headers: [(HeaderName, HeaderValue); 5] = [
        (
            header::CONTENT_TYPE,
            HeaderValue::from_static("text/html; charset=utf-8"),
        ),
        (header::CONTENT_SECURITY_POLICY, csp),
        (header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY")),
        (
            header::X_CONTENT_TYPE_OPTIONS,
            HeaderValue::from_static("nosniff"),
        ),
        (
            header::REFERRER_POLICY,
            HeaderValue::from_static("same-origin"),
        ),
    ];
    (headers, html).into_response()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inline_scripts_are_hashed_and_sourced_ones_are_not() {
        let html = "<script type=\"importmap\">{\"a\": 1}</script>\n\
                    <script type=\"module\" src=\"/x.js\"></script><script>go()</script>";
        assert_eq!(inline_scripts(html), vec!["{\"a\": 1}", "go()"]);
        let csp = content_security_policy(html);
        // echo -n 'go()' | openssl dgst -sha256 -binary | base64
        assert!(
            csp.contains("'sha256-5KYv+PUboo5h+0+YAtGRPbwv5d/QxzHslP4YGnUaxRw='"),
            "{csp}"
        );
        assert!(csp.contains("frame-ancestors 'none'"), "{csp}");
        assert_eq!(csp.matches("'sha256-").count(), 2, "{csp}");
    }
}
