//! The service's own page (`/`), its API reference (`/api`), their assets (`/assets/...`)
//! and the shipped example traces (`/examples/...`), all embedded in the binary: the page works
//! offline next to the DAQ and needs no separate deployment. Every response carries a
//! Content-Security-Policy that allows nothing from another origin, the right content type,
//! an ETag and caching headers (the HTML is revalidated each time; assets are cached for an
//! hour and revalidated by ETag).
//!
//! The page (`web/`, see its README) uses only the public API, so what it shows is what a
//! client gets.

use std::sync::OnceLock;

use axum::extract::Path;
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use sha2::{Digest, Sha256};

use super::error::ApiError;

/// The policy: same-origin scripts, styles, images (and data: URIs for Swagger UI's icons),
/// fetches and WebSockets; no inline code, no frames, no forms posting elsewhere.
pub const CONTENT_SECURITY_POLICY: &str = "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; connect-src 'self'; font-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'";

/// `web/` files: path under `/assets/` (or the page itself), content type, bytes.
const ASSETS: &[(&str, &str, &[u8])] = &[
    (
        "index.html",
        "text/html; charset=utf-8",
        include_bytes!("../../web/index.html"),
    ),
    (
        "api.html",
        "text/html; charset=utf-8",
        include_bytes!("../../web/api.html"),
    ),
    (
        "app.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../../web/app.js"),
    ),
    (
        "traces.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../../web/traces.js"),
    ),
    (
        "charts.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../../web/charts.js"),
    ),
    (
        "live.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../../web/live.js"),
    ),
    (
        "record.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../../web/record.js"),
    ),
    (
        "api.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../../web/api.js"),
    ),
    (
        "app.css",
        "text/css; charset=utf-8",
        include_bytes!("../../web/app.css"),
    ),
    (
        "api.css",
        "text/css; charset=utf-8",
        include_bytes!("../../web/api.css"),
    ),
    (
        "favicon.svg",
        "image/svg+xml",
        include_bytes!("../../web/favicon.svg"),
    ),
    (
        "vendor/uplot/uPlot.iife.min.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../../web/vendor/uplot/uPlot.iife.min.js"),
    ),
    (
        "vendor/uplot/uPlot.min.css",
        "text/css; charset=utf-8",
        include_bytes!("../../web/vendor/uplot/uPlot.min.css"),
    ),
    (
        "vendor/uplot/LICENSE",
        "text/plain; charset=utf-8",
        include_bytes!("../../web/vendor/uplot/LICENSE"),
    ),
    (
        "vendor/swagger-ui/swagger-ui-bundle.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../../web/vendor/swagger-ui/swagger-ui-bundle.js"),
    ),
    (
        "vendor/swagger-ui/swagger-ui.css",
        "text/css; charset=utf-8",
        include_bytes!("../../web/vendor/swagger-ui/swagger-ui.css"),
    ),
    (
        "vendor/swagger-ui/LICENSE",
        "text/plain; charset=utf-8",
        include_bytes!("../../web/vendor/swagger-ui/LICENSE"),
    ),
    (
        "vendor/swagger-ui/NOTICE",
        "text/plain; charset=utf-8",
        include_bytes!("../../web/vendor/swagger-ui/NOTICE"),
    ),
    (
        "vendor/swagger-ui/swagger-ui-bundle.js.LICENSE.txt",
        "text/plain; charset=utf-8",
        include_bytes!("../../web/vendor/swagger-ui/swagger-ui-bundle.js.LICENSE.txt"),
    ),
];

/// The example traces (`tests/fixtures/`), the page's "shipped examples".
const EXAMPLES: &[(&str, &str, &[u8])] = &[
    (
        "trace-30kg-0.2m-150kPa.json",
        "application/json",
        include_bytes!("../../tests/fixtures/trace-30kg-0.2m-150kPa.json"),
    ),
    (
        "trace-30kg-0.2m-150kPa.csv",
        "text/csv; charset=utf-8",
        include_bytes!("../../tests/fixtures/trace-30kg-0.2m-150kPa.csv"),
    ),
    (
        "trace-30kg-0.2m-150kPa.uff",
        "application/x-uff",
        include_bytes!("../../tests/fixtures/trace-30kg-0.2m-150kPa.uff"),
    ),
    (
        "trace-30kg-0.2m-150kPa-58b.uff",
        "application/x-uff",
        include_bytes!("../../tests/fixtures/trace-30kg-0.2m-150kPa-58b.uff"),
    ),
];

fn etag(bytes: &[u8]) -> String {
    let h = Sha256::digest(bytes);
    let hex: String = h.iter().take(12).map(|b| format!("{b:02x}")).collect();
    format!("\"{hex}\"")
}

/// ETags of every embedded file, computed once.
fn etags() -> &'static Vec<String> {
    static TAGS: OnceLock<Vec<String>> = OnceLock::new();
    TAGS.get_or_init(|| {
        ASSETS
            .iter()
            .chain(EXAMPLES)
            .map(|(_, _, b)| etag(b))
            .collect()
    })
}

fn serve(index: usize, headers: &HeaderMap, html: bool) -> Response {
    let (_, ct, bytes) = ASSETS
        .iter()
        .chain(EXAMPLES)
        .nth(index)
        .copied()
        .unwrap_or(("", "text/plain", b""));
    let tag = etags().get(index).cloned().unwrap_or_default();
    let fresh = headers
        .get(header::IF_NONE_MATCH)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.split(',').any(|t| t.trim() == tag));
    let mut resp = if fresh {
        StatusCode::NOT_MODIFIED.into_response()
    } else {
        bytes.into_response()
    };
    let h = resp.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(ct));
    if let Ok(v) = HeaderValue::from_str(&tag) {
        h.insert(header::ETAG, v);
    }
    h.insert(
        header::CACHE_CONTROL,
        HeaderValue::from_static(if html {
            "no-cache"
        } else {
            "public, max-age=3600"
        }),
    );
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(CONTENT_SECURITY_POLICY),
    );
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    h.insert(
        header::REFERRER_POLICY,
        HeaderValue::from_static("no-referrer"),
    );
    h.insert(header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY"));
    resp
}

fn position(table: &[(&str, &str, &[u8])], name: &str) -> Option<usize> {
    table.iter().position(|(p, _, _)| *p == name)
}

/// `GET /`: the page.
pub async fn index(headers: HeaderMap) -> Response {
    match position(ASSETS, "index.html") {
        Some(i) => serve(i, &headers, true),
        None => ApiError::not_found("the page is not built into this binary").into_response(),
    }
}

/// `GET /api`: the API reference (Swagger UI over `/openapi.json`).
pub async fn api_reference(headers: HeaderMap) -> Response {
    match position(ASSETS, "api.html") {
        Some(i) => serve(i, &headers, true),
        None => {
            ApiError::not_found("the API reference is not built into this binary").into_response()
        }
    }
}

/// `GET /assets/{*path}`.
pub async fn asset(Path(path): Path<String>, headers: HeaderMap) -> Response {
    match position(ASSETS, &path).filter(|_| !path.ends_with(".html")) {
        Some(i) => serve(i, &headers, false),
        None => ApiError::not_found(format!("no asset {path:?}")).into_response(),
    }
}

/// `GET /examples/{name}`: a shipped example trace.
pub async fn example(Path(name): Path<String>, headers: HeaderMap) -> Response {
    match position(EXAMPLES, &name) {
        Some(i) => serve(ASSETS.len() + i, &headers, false),
        None => ApiError::not_found(format!(
            "no example {name:?}; shipped: {}",
            EXAMPLES.iter().map(|e| e.0).collect::<Vec<_>>().join(", ")
        ))
        .into_response(),
    }
}
