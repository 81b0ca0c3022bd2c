//! The web studio: `GET /` (the page) and `GET /studio/{file}` (its script, style,
//! training poses and three.js), embedded in the binary at compile time so that
//! nothing is fetched at run time. Outside the API key, like `/healthz`: the page
//! asks for the key and sends it on its own `/v1/*` calls. `--no-studio` leaves
//! these routes out (then `/` is the usual JSON 404).
//!
//! The page's own files live in `server/web/`; three.js is the npm package pinned in
//! `server/web/package.json`, installed by `npm ci --prefix server/web` (the
//! scripts and the Dockerfile run it before cargo; `build.rs` stops with that
//! command when it is missing). No bundler: the page is plain ES modules, and an
//! import map points the bare `three` at `studio/three.module.js`.
//!
//! Every answer carries an `ETag` (a hash of the file) and `Cache-Control:
//! no-cache`: browsers revalidate and get a 304 until the binary changes.

use super::error::ApiError;
use super::AppState;
use axum::extract::Path;
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use sha2::{Digest, Sha256};
use std::sync::{Arc, LazyLock};

macro_rules! web {
    ($path:literal) => {
        include_bytes!(concat!(env!("CARGO_MANIFEST_DIR"), "/web/", $path))
    };
}

const HTML: &str = "text/html; charset=utf-8";
const JS: &str = "text/javascript; charset=utf-8";

/// `(name under /studio/, content type, bytes)`; the page itself is `/`.
const FILES: &[(&str, &str, &[u8])] = &[
    ("studio.js", JS, web!("studio.js")),
    ("studio.css", "text/css; charset=utf-8", web!("studio.css")),
    ("poses.json", "application/json", web!("poses.json")),
    (
        "three.module.js",
        JS,
        web!("node_modules/three/build/three.module.js"),
    ),
    (
        "three.core.js",
        JS,
        web!("node_modules/three/build/three.core.js"),
    ),
    (
        "OrbitControls.js",
        JS,
        web!("node_modules/three/examples/jsm/controls/OrbitControls.js"),
    ),
    (
        "TransformControls.js",
        JS,
        web!("node_modules/three/examples/jsm/controls/TransformControls.js"),
    ),
];

const INDEX: &[u8] = web!("index.html");

struct Asset {
    content_type: &'static str,
    bytes: &'static [u8],
    etag: HeaderValue,
}

fn asset(content_type: &'static str, bytes: &'static [u8]) -> Asset {
    let hash = Sha256::digest(bytes);
    let etag = format!("\"{}\"", hex::encode(&hash[..12]));
    Asset {
        content_type,
        bytes,
        etag: HeaderValue::from_str(&etag).expect("hex is a valid header value"),
    }
}

static ASSETS: LazyLock<Vec<(&'static str, Asset)>> = LazyLock::new(|| {
    std::iter::once(("", asset(HTML, INDEX)))
        .chain(
            FILES
                .iter()
                .map(|&(name, ct, bytes)| (name, asset(ct, bytes))),
        )
        .collect()
});

/// The studio's routes, merged into the HTTP router unless `--no-studio`.
pub fn routes() -> Router<Arc<AppState>> {
    Router::new()
        .route("/", get(index))
        .route("/studio/{file}", get(file))
}

async fn index(headers: HeaderMap) -> Response {
    serve("", &headers)
}

async fn file(Path(name): Path<String>, headers: HeaderMap) -> Response {
    if name.is_empty() {
        return not_found(&name);
    }
    serve(&name, &headers)
}

fn serve(name: &str, headers: &HeaderMap) -> Response {
    let Some((_, asset)) = ASSETS.iter().find(|(n, _)| *n == name) else {
        return not_found(name);
    };
    let cached = headers
        .get_all(header::IF_NONE_MATCH)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .any(|tag| tag.trim() == "*" || tag.trim().trim_start_matches("W/") == asset.etag);
    let common = [
        (header::ETAG, asset.etag.clone()),
        (header::CACHE_CONTROL, HeaderValue::from_static("no-cache")),
        (
            header::X_CONTENT_TYPE_OPTIONS,
            HeaderValue::from_static("nosniff"),
        ),
    ];
    if cached {
        return (StatusCode::NOT_MODIFIED, common).into_response();
    }
    (
        common,
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static(asset.content_type),
        )],
        asset.bytes,
    )
        .into_response()
}

fn not_found(name: &str) -> Response {
    ApiError::NotFound {
        message: format!(
            "no studio file {name:?}; the studio has {}",
            FILES
                .iter()
                .map(|(n, _, _)| *n)
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
    .into_response()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_file_is_there_once() {
        let mut names: Vec<&str> = ASSETS.iter().map(|(n, _)| *n).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), FILES.len() + 1);
        for (name, asset) in ASSETS.iter() {
            assert!(!asset.bytes.is_empty(), "{name} is empty");
        }
        let index = std::str::from_utf8(INDEX).unwrap();
        for file in [
            "studio/studio.js",
            "studio/studio.css",
            "studio/three.module.js",
        ] {
            assert!(index.contains(file), "index.html does not load {file}");
        }
    }

    #[test]
    fn a_matching_etag_is_not_modified() {
        let (_, asset) = &ASSETS[1];
        let mut headers = HeaderMap::new();
        headers.insert(header::IF_NONE_MATCH, asset.etag.clone());
        assert_eq!(
            serve("studio.js", &headers).status(),
            StatusCode::NOT_MODIFIED
        );
        assert_eq!(
            serve("studio.js", &HeaderMap::new()).status(),
            StatusCode::OK
        );
        assert_eq!(serve("nope.js", &headers).status(), StatusCode::NOT_FOUND);
    }
}
