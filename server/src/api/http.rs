//! The HTTP API (axum): generation as JSON or as Server-Sent Events, model
//! info, liveness, readiness, Prometheus metrics and the OpenAPI document.
//!
//! The generate handler reads the body itself instead of using axum's `Json`
//! extractor, so that a wrong content type, an oversized or malformed body and
//! a wrong field type all get the same structured error body as a rule
//! violation. A file format asked for by `?format=` or the Accept header
//! (`application/x-bvh`, `model/gltf-binary`) makes the response that file itself.

use super::auth;
use super::error::ApiError;
use super::observe::{request_id, RequestObserver};
use super::pipeline::{self, Deadline, Progress, Submitted};
use super::types::{sample_file, GenerateResponse, StageEvent, WindowEvent};
use super::validate;
use super::AppState;
use crate::metrics::METRICS;
use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::extract::{DefaultBodyLimit, RawQuery, Request, State};
use axum::http::{header, HeaderMap, HeaderName, HeaderValue, Method, StatusCode};
use axum::middleware::{self, Next};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use futures::Stream;
use std::convert::Infallible;
use std::sync::Arc;
use std::time::Duration;
use tower_http::cors::{AllowOrigin, CorsLayer};
use tracing::Instrument;

pub const REQUEST_ID: &str = "x-request-id";

/// The routes. `/v1/*` sit behind the API key when one is set; health,
/// readiness, metrics, the OpenAPI document and the studio (`/`, `/studio/*`)
/// never do. CORS, when origins are
/// given, wraps everything (so preflights are answered before the key check).
pub fn router(state: Arc<AppState>) -> Router {
    let body_limit = state.config.body_limit;
    let cors = cors_layer(&state.config.cors_origins).unwrap_or_else(|e| {
        // Server::bind checks the origins first, so this is not reached
        tracing::error!("CORS disabled: {e}");
        None
    });
    let v1 = Router::new()
        .route("/v1/generate", post(generate))
        .route("/v1/model", get(model))
        .route_layer(middleware::from_fn_with_state(state.clone(), require_key));
    // The studio's page and files stay outside the key, like /healthz (api/studio.rs).
    let studio = if state.config.studio {
        super::studio::routes()
    } else {
        Router::new()
    };
    let router = Router::new()
        .merge(v1)
        .merge(studio)
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .route("/openapi.json", get(openapi))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(DefaultBodyLimit::max(body_limit))
        .with_state(state);
    match cors {
        Some(cors) => router.layer(cors),
        None => router,
    }
}

/// `Authorization: Bearer <key>` when the server has a key: 401 with the JSON
/// error body and `WWW-Authenticate: Bearer` otherwise.
async fn require_key(State(app): State<Arc<AppState>>, request: Request, next: Next) -> Response {
    let checked = auth::authorize(
        app.config.api_key.as_ref(),
        request
            .headers()
            .get(header::AUTHORIZATION)
            .map(HeaderValue::as_bytes),
        "http",
    );
    match checked {
        Ok(()) => next.run(request).await,
        Err(err) => {
            tracing::info!(path = %request.uri().path(), "request refused: {err}");
            err.into_response()
        }
    }
}

/// The CORS layer for `origins` (`None` when empty: no CORS headers, so browsers
/// on other origins cannot read the answers). `*` allows any origin. Origins are
/// `scheme://host[:port]`, exactly as browsers send them.
pub fn cors_layer(origins: &[String]) -> Result<Option<CorsLayer>, String> {
    if origins.is_empty() {
        return Ok(None);
    }
    let allow = if origins.iter().any(|o| o.trim() == "*") {
        if origins.len() > 1 {
            return Err("--cors-origin '*' allows every origin: give it alone".into());
        }
        AllowOrigin::any()
    } else {
        let values = origins
            .iter()
            .map(|o| {
                let o = o.trim();
                let rest = o
                    .strip_prefix("https://")
                    .or_else(|| o.strip_prefix("http://"));
                match rest {
                    Some(host) if !host.is_empty() && !host.contains('/') => {
                        HeaderValue::from_str(o).map_err(|e| format!("--cors-origin {o:?}: {e}"))
                    }
                    _ => Err(format!(
                        "--cors-origin {o:?} is not an origin: expected scheme://host[:port] \
                         (http or https, no path or trailing slash) or *"
                    )),
                }
            })
            .collect::<Result<Vec<_>, _>>()?;
        AllowOrigin::list(values)
    };
    Ok(Some(
        CorsLayer::new()
            .allow_origin(allow)
            .allow_methods([Method::GET, Method::POST])
            .allow_headers([
                header::CONTENT_TYPE,
                header::AUTHORIZATION,
                header::ACCEPT,
                HeaderName::from_static(REQUEST_ID),
            ])
            .expose_headers([HeaderName::from_static(REQUEST_ID), header::RETRY_AFTER])
            .max_age(Duration::from_secs(600)),
    ))
}

async fn generate(
    State(app): State<Arc<AppState>>,
    RawQuery(query): RawQuery,
    headers: HeaderMap,
    body: Result<Bytes, BytesRejection>,
) -> Response {
    let id = request_id(headers.get(REQUEST_ID).and_then(|v| v.to_str().ok()));
    let mut observer = app.observe("http", &id);
    let span = observer.span().clone();
    let file = match file_format(query.as_deref(), &headers) {
        Ok(file) => file,
        Err(err) => {
            observer.fail(&err);
            return err.into_response();
        }
    };
    let mut response = match prepare(&app, &headers, body, file, &observer)
        .instrument(span.clone())
        .await
    {
        Err(err) => {
            observer.fail(&err);
            err.into_response()
        }
        Ok(job) if wants_event_stream(&headers) => event_stream(job, observer).into_response(),
        Ok(mut job) => match job.finish().instrument(span).await {
            Ok(result) => {
                let answer = match file {
                    Some(format) => file_response(&result, format, job.fps),
                    None => GenerateResponse::new(
                        result,
                        job.fps,
                        job.frames,
                        &job.windows,
                        &job.formats,
                    )
                    .map(|r| Json(r).into_response())
                    .map_err(ApiError::internal),
                };
                match answer {
                    Ok(response) => {
                        observer.succeed();
                        response
                    }
                    Err(err) => {
                        observer.fail(&err);
                        err.into_response()
                    }
                }
            }
            Err(err) => {
                observer.fail(&err);
                err.into_response()
            }
        },
    };
    if let Ok(value) = HeaderValue::from_str(&id) {
        response.headers_mut().insert(REQUEST_ID, value);
    }
    response
}

/// The media type of each file format.
fn media_type(format: &str) -> &'static str {
    if format == "bvh" {
        "application/x-bvh"
    } else {
        "model/gltf-binary"
    }
}

/// The file format the response should be, from `?format=` (which wins) or the
/// Accept header; `None` for the JSON (or event-stream) response.
fn file_format(query: Option<&str>, headers: &HeaderMap) -> Result<Option<&'static str>, ApiError> {
    if let Some(pair) = query.unwrap_or("").split('&').find(|p| !p.is_empty()) {
        let (key, value) = pair.split_once('=').unwrap_or((pair, ""));
        if key != "format" {
            return Err(ApiError::invalid(
                key.to_owned(),
                format!("unknown query parameter {key:?}: the only one is \"format\""),
            ));
        }
        if query
            .unwrap_or("")
            .split('&')
            .filter(|p| !p.is_empty())
            .count()
            > 1
        {
            return Err(ApiError::invalid(
                "format",
                "give one query parameter, format=NAME",
            ));
        }
        return match validate::FILE_FORMATS.iter().find(|f| **f == value) {
            Some(f) => Ok(Some(f)),
            None => Err(ApiError::invalid(
                "format",
                format!(
                    "format must be one of {} (the file the response is), got {value:?}",
                    validate::quoted_list(&validate::FILE_FORMATS)
                ),
            )),
        };
    }
    let accept: Vec<String> = headers
        .get_all(header::ACCEPT)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .map(|v| {
            v.split(';')
                .next()
                .unwrap_or("")
                .trim()
                .to_ascii_lowercase()
        })
        .collect();
    Ok(["bvh", "glb"]
        .into_iter()
        .find(|f| accept.iter().any(|a| a == media_type(f))))
}

/// The file of the only sample, as a download.
fn file_response(
    result: &crate::request::GenerateResult,
    format: &str,
    fps: f64,
) -> Result<Response, ApiError> {
    let sample = result
        .samples
        .first()
        .ok_or_else(|| ApiError::internal("the engine returned no sample"))?;
    let bytes = sample_file(sample, format, fps).map_err(ApiError::internal)?;
    let ext = if format == "bvh" { "bvh" } else { "glb" };
    let name = format!("attachment; filename=\"pmg-{}.{ext}\"", result.seed);
    let mut response = bytes.into_response();
    let h = response.headers_mut();
    h.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static(media_type(format)),
    );
    if let Ok(v) = HeaderValue::from_str(&name) {
        h.insert(header::CONTENT_DISPOSITION, v);
    }
    Ok(response)
}

/// Everything before the engine's first event: content type, body, parse,
/// readiness, validation and queueing. Errors here are plain HTTP errors
/// even for event-stream requests, since no stream has started.
async fn prepare(
    app: &AppState,
    headers: &HeaderMap,
    body: Result<Bytes, BytesRejection>,
    file: Option<&str>,
    observer: &RequestObserver,
) -> Result<Submitted, ApiError> {
    check_content_type(headers)?;
    let bytes = body.map_err(|rejection| {
        if rejection.status() == StatusCode::PAYLOAD_TOO_LARGE {
            ApiError::PayloadTooLarge {
                limit: app.config.body_limit,
            }
        } else {
            ApiError::Invalid {
                field: None,
                message: format!("could not read the request body: {}", rejection.body_text()),
            }
        }
    })?;
    let mut body = validate::parse_json(&bytes)?;
    if let Some(format) = file {
        validate::ask_for_file(&mut body, format)?;
    }
    observer.describe(&body);
    let engine = app.engine()?;
    let deadline = Deadline::after(app.config.request_timeout);
    pipeline::submit(
        engine,
        body,
        app.config.max_request_frames,
        deadline,
        app.accepted(),
    )
    .await
}

fn check_content_type(headers: &HeaderMap) -> Result<(), ApiError> {
    let given = headers
        .get(header::CONTENT_TYPE)
        .map(|v| v.to_str().unwrap_or("(not text)"));
    let essence = given
        .and_then(|v| v.split(';').next())
        .map(|v| v.trim().to_ascii_lowercase());
    match essence.as_deref() {
        Some("application/json") => Ok(()),
        Some(other) if other.starts_with("application/") && other.ends_with("+json") => Ok(()),
        _ => Err(ApiError::UnsupportedMediaType {
            message: format!(
                "Content-Type must be application/json, got {}",
                given.unwrap_or("none")
            ),
        }),
    }
}

fn wants_event_stream(headers: &HeaderMap) -> bool {
    headers
        .get_all(header::ACCEPT)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .any(|v| v.to_ascii_lowercase().contains("text/event-stream"))
}

/// `event: stage` per stage of each sample (and, for a timeline, `event: window` as
/// each window is final), then `event: done` with the same body the JSON response
/// has, or `event: error` with the error body.
fn event_stream(mut job: Submitted, mut observer: RequestObserver) -> Response {
    let span = observer.span().clone();
    let events = async_stream::stream! {
        loop {
            match job.next().instrument(span.clone()).await {
                Ok(Progress::Stage(update)) => yield Ok(json_event("stage", &StageEvent::from(update))),
                Ok(Progress::Window(update)) => yield Ok(json_event("window", &WindowEvent::from(update))),
                Ok(Progress::Done(result)) => {
                    match GenerateResponse::new(result, job.fps, job.frames, &job.windows, &job.formats) {
                        Ok(response) => {
                            observer.succeed();
                            yield Ok(json_event("done", &response));
                        }
                        Err(message) => {
                            let err = ApiError::internal(message);
                            observer.fail(&err);
                            yield Ok(json_event("error", &err.body()));
                        }
                    }
                    break;
                }
                Err(err) => {
                    observer.fail(&err);
                    yield Ok(json_event("error", &err.body()));
                    break;
                }
            }
        }
    };
    sse_response(events)
}

fn sse_response<S>(events: S) -> Response
where
    S: Stream<Item = Result<Event, Infallible>> + Send + 'static,
{
    let mut response = Sse::new(events)
        .keep_alive(KeepAlive::default())
        .into_response();
    // Proxies such as nginx would otherwise hold events back.
    response
        .headers_mut()
        .insert("x-accel-buffering", HeaderValue::from_static("no"));
    response
}

fn json_event<T: serde::Serialize>(name: &str, data: &T) -> Event {
    Event::default()
        .event(name)
        .json_data(data)
        .unwrap_or_else(|e| {
            Event::default().event("error").data(format!(
            r#"{{"error":"could not encode the {name} event: {}","type":"internal","field":null}}"#,
            e.to_string().replace(['"', '\\', '\n'], " ")
        ))
        })
}

async fn model(State(app): State<Arc<AppState>>) -> Json<serde_json::Value> {
    Json(app.model_info.clone())
}

async fn openapi(State(app): State<Arc<AppState>>) -> Json<serde_json::Value> {
    Json(app.openapi.clone())
}

async fn healthz() -> Json<serde_json::Value> {
    Json(serde_json::json!({"status": "ok"}))
}

async fn readyz(State(app): State<Arc<AppState>>) -> Response {
    match app.engine() {
        Ok(_) => Json(serde_json::json!({"status": "ready"})).into_response(),
        Err(err) => (
            StatusCode::SERVICE_UNAVAILABLE,
            Json(serde_json::json!({"status": err.kind(), "reason": err.to_string()})),
        )
            .into_response(),
    }
}

async fn metrics() -> impl IntoResponse {
    (
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("text/plain; version=0.0.4; charset=utf-8"),
        )],
        METRICS.render(),
    )
}

async fn not_found() -> ApiError {
    ApiError::NotFound {
        message: "no such route; see /openapi.json".into(),
    }
}

async fn method_not_allowed() -> ApiError {
    ApiError::MethodNotAllowed
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn content_types() {
        let with = |v: &'static str| {
            let mut h = HeaderMap::new();
            h.insert(header::CONTENT_TYPE, HeaderValue::from_static(v));
            check_content_type(&h)
        };
        assert!(with("application/json").is_ok());
        assert!(with("Application/JSON; charset=utf-8").is_ok());
        assert!(with("application/merge-patch+json").is_ok());
        assert_eq!(
            with("text/plain").unwrap_err().kind(),
            "unsupported_media_type"
        );
        assert!(check_content_type(&HeaderMap::new()).is_err());
    }

    #[test]
    fn event_stream_is_asked_for() {
        let mut h = HeaderMap::new();
        assert!(!wants_event_stream(&h));
        h.insert(
            header::ACCEPT,
            HeaderValue::from_static("application/json, text/event-stream"),
        );
        assert!(wants_event_stream(&h));
    }
}
