//! The one error type of the front ends, and its mapping to HTTP statuses,
//! gRPC codes and metric outcomes. Every transport renders errors from this
//! table, so HTTP and gRPC cannot drift apart.
//!
//! HTTP body: `{"error": message, "type": kind, "field": field-or-null}`.

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use std::time::Duration;

/// Seconds a client is told to wait after a 429 before trying again.
pub const RETRY_AFTER_SECS: u64 = 1;

/// Every value of the body's `type`, for the OpenAPI document.
pub const ERROR_KINDS: [&str; 14] = [
    "invalid_request",
    "malformed_json",
    "malformed_message",
    "schema_mismatch",
    "payload_too_large",
    "unsupported_media_type",
    "unauthorized",
    "overloaded",
    "not_ready",
    "shutting_down",
    "deadline_exceeded",
    "not_found",
    "method_not_allowed",
    "internal",
];

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ApiError {
    /// A value breaks a rule (range, shape, uniqueness, token count).
    #[error("{message}")]
    Invalid {
        field: Option<String>,
        message: String,
    },
    /// The body is not JSON at all (syntax error, truncated).
    #[error("{message}")]
    MalformedJson { message: String },
    /// A gRPC request message that is not protobuf (`api::codec`).
    #[error("{message}")]
    MalformedMessage { message: String },
    /// Well-formed JSON of the wrong shape: a wrong type, a missing or an
    /// unknown field.
    #[error("{message}")]
    Schema {
        field: Option<String>,
        message: String,
    },
    #[error("request body is larger than the limit of {limit} bytes")]
    PayloadTooLarge { limit: usize },
    #[error("{message}")]
    UnsupportedMediaType { message: String },
    /// The server has an API key and the request did not carry it.
    #[error("{message}")]
    Unauthorized { message: String },
    #[error("the generation queue is full; retry after {RETRY_AFTER_SECS} s")]
    Overloaded,
    #[error("the model is still loading")]
    NotReady,
    #[error("the server is shutting down")]
    ShuttingDown,
    #[error("the request did not finish within its deadline of {} ms", .after.as_millis())]
    DeadlineExceeded { after: Duration },
    #[error("{message}")]
    NotFound { message: String },
    #[error("method not allowed")]
    MethodNotAllowed,
    #[error("{message}")]
    Internal { message: String },
}

impl ApiError {
    /// A rule violation on `field` (a path such as `keyframes[2].joints`).
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> ApiError {
        ApiError::Invalid {
            field: Some(field.into()),
            message: message.into(),
        }
    }

    pub fn internal(message: impl Into<String>) -> ApiError {
        ApiError::Internal {
            message: message.into(),
        }
    }

    /// The `type` of the JSON body: stable, for programs to match on.
    pub fn kind(&self) -> &'static str {
        match self {
            ApiError::Invalid { .. } => "invalid_request",
            ApiError::MalformedJson { .. } => "malformed_json",
            ApiError::MalformedMessage { .. } => "malformed_message",
            ApiError::Schema { .. } => "schema_mismatch",
            ApiError::PayloadTooLarge { .. } => "payload_too_large",
            ApiError::UnsupportedMediaType { .. } => "unsupported_media_type",
            ApiError::Unauthorized { .. } => "unauthorized",
            ApiError::Overloaded => "overloaded",
            ApiError::NotReady => "not_ready",
            ApiError::ShuttingDown => "shutting_down",
            ApiError::DeadlineExceeded { .. } => "deadline_exceeded",
            ApiError::NotFound { .. } => "not_found",
            ApiError::MethodNotAllowed => "method_not_allowed",
            ApiError::Internal { .. } => "internal",
        }
    }

    /// The request field the error is about, when there is one.
    pub fn field(&self) -> Option<&str> {
        match self {
            ApiError::Invalid { field, .. } | ApiError::Schema { field, .. } => field.as_deref(),
            _ => None,
        }
    }

    pub fn http_status(&self) -> StatusCode {
        match self {
            ApiError::Invalid { .. }
            | ApiError::MalformedJson { .. }
            | ApiError::MalformedMessage { .. } => StatusCode::BAD_REQUEST,
            ApiError::Schema { .. } => StatusCode::UNPROCESSABLE_ENTITY,
            ApiError::PayloadTooLarge { .. } => StatusCode::PAYLOAD_TOO_LARGE,
            ApiError::UnsupportedMediaType { .. } => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ApiError::Unauthorized { .. } => StatusCode::UNAUTHORIZED,
            ApiError::Overloaded => StatusCode::TOO_MANY_REQUESTS,
            ApiError::NotReady | ApiError::ShuttingDown => StatusCode::SERVICE_UNAVAILABLE,
            ApiError::DeadlineExceeded { .. } => StatusCode::GATEWAY_TIMEOUT,
            ApiError::NotFound { .. } => StatusCode::NOT_FOUND,
            ApiError::MethodNotAllowed => StatusCode::METHOD_NOT_ALLOWED,
            ApiError::Internal { .. } => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    pub fn grpc_code(&self) -> tonic::Code {
        match self {
            ApiError::Invalid { .. }
            | ApiError::MalformedJson { .. }
            | ApiError::MalformedMessage { .. }
            | ApiError::Schema { .. }
            | ApiError::UnsupportedMediaType { .. }
            | ApiError::MethodNotAllowed => tonic::Code::InvalidArgument,
            ApiError::PayloadTooLarge { .. } | ApiError::Overloaded => {
                tonic::Code::ResourceExhausted
            }
            ApiError::Unauthorized { .. } => tonic::Code::Unauthenticated,
            ApiError::NotReady | ApiError::ShuttingDown => tonic::Code::Unavailable,
            ApiError::DeadlineExceeded { .. } => tonic::Code::DeadlineExceeded,
            ApiError::NotFound { .. } => tonic::Code::NotFound,
            ApiError::Internal { .. } => tonic::Code::Internal,
        }
    }

    /// The `outcome` label of `pmg_requests_total`.
    pub fn outcome(&self) -> &'static str {
        match self {
            ApiError::Invalid { .. }
            | ApiError::MalformedJson { .. }
            | ApiError::MalformedMessage { .. }
            | ApiError::Schema { .. }
            | ApiError::PayloadTooLarge { .. }
            | ApiError::UnsupportedMediaType { .. }
            | ApiError::NotFound { .. }
            | ApiError::MethodNotAllowed => "invalid",
            ApiError::Unauthorized { .. } => "unauthorized",
            ApiError::Overloaded => "overloaded",
            ApiError::NotReady | ApiError::ShuttingDown => "unavailable",
            ApiError::DeadlineExceeded { .. } => "timeout",
            ApiError::Internal { .. } => "error",
        }
    }

    pub fn body(&self) -> ErrorBody {
        ErrorBody {
            error: self.to_string(),
            kind: self.kind(),
            field: self.field().map(str::to_owned),
        }
    }

    /// The gRPC status: the message, plus the type and field as metadata
    /// (`pmg-error-type`, `pmg-error-field`) so clients need not parse text.
    pub fn to_status(&self) -> tonic::Status {
        let mut status = tonic::Status::new(self.grpc_code(), self.to_string());
        let metadata = status.metadata_mut();
        metadata.insert(
            "pmg-error-type",
            tonic::metadata::MetadataValue::from_static(self.kind()),
        );
        if let Some(field) = self.field() {
            // Field paths are ASCII we built ourselves, but a client-chosen JSON
            // key could be anything: skip the header rather than fail.
            if let Ok(value) = field.parse() {
                metadata.insert("pmg-error-field", value);
            }
        }
        if matches!(self, ApiError::Overloaded) {
            metadata.insert("retry-after", RETRY_AFTER_SECS.into());
        }
        status
    }
}

/// The JSON error body of every HTTP error response and SSE `error` event.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ErrorBody {
    pub error: String,
    #[serde(rename = "type")]
    pub kind: &'static str,
    pub field: Option<String>,
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let mut response = (self.http_status(), axum::Json(self.body())).into_response();
        if matches!(self, ApiError::Overloaded) {
            response
                .headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from(RETRY_AFTER_SECS));
        }
        if matches!(self, ApiError::Unauthorized { .. }) {
            response.headers_mut().insert(
                header::WWW_AUTHENTICATE,
                HeaderValue::from_static(r#"Bearer realm="pmg""#),
            );
        }
        response
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn body_names_type_and_field() {
        let err = ApiError::invalid("frames", "frames must be in 40..=196, got 7");
        let body = serde_json::to_value(err.body()).unwrap();
        assert_eq!(
            body,
            serde_json::json!({
                "error": "frames must be in 40..=196, got 7",
                "type": "invalid_request",
                "field": "frames",
            })
        );
        assert_eq!(err.http_status(), StatusCode::BAD_REQUEST);
        assert_eq!(err.grpc_code(), tonic::Code::InvalidArgument);
    }

    #[test]
    fn overloaded_says_when_to_retry() {
        let response = ApiError::Overloaded.into_response();
        assert_eq!(response.status(), StatusCode::TOO_MANY_REQUESTS);
        assert_eq!(response.headers()[header::RETRY_AFTER], "1");
        let status = ApiError::Overloaded.to_status();
        assert_eq!(status.code(), tonic::Code::ResourceExhausted);
        assert_eq!(status.metadata().get("retry-after").unwrap(), "1");
    }

    #[test]
    fn transports_agree() {
        let cases = [
            (ApiError::NotReady, 503, tonic::Code::Unavailable),
            (ApiError::ShuttingDown, 503, tonic::Code::Unavailable),
            (
                ApiError::DeadlineExceeded {
                    after: Duration::from_secs(1),
                },
                504,
                tonic::Code::DeadlineExceeded,
            ),
            (ApiError::internal("boom"), 500, tonic::Code::Internal),
            (
                ApiError::Unauthorized {
                    message: "m".into(),
                },
                401,
                tonic::Code::Unauthenticated,
            ),
            (
                ApiError::PayloadTooLarge { limit: 10 },
                413,
                tonic::Code::ResourceExhausted,
            ),
            (
                ApiError::MalformedMessage {
                    message: "m".into(),
                },
                400,
                tonic::Code::InvalidArgument,
            ),
        ];
        for (err, http, grpc) in cases.clone() {
            assert_eq!(err.http_status().as_u16(), http, "{err:?}");
            assert_eq!(err.grpc_code(), grpc, "{err:?}");
        }
        let mut kinds: Vec<&str> = cases.iter().map(|(e, _, _)| e.kind()).collect();
        kinds.extend(
            [
                ApiError::invalid("f", "m"),
                ApiError::MalformedJson {
                    message: "m".into(),
                },
                ApiError::Schema {
                    field: None,
                    message: "m".into(),
                },
                ApiError::UnsupportedMediaType {
                    message: "m".into(),
                },
                ApiError::Overloaded,
                ApiError::NotFound {
                    message: "m".into(),
                },
                ApiError::MethodNotAllowed,
            ]
            .iter()
            .map(ApiError::kind),
        );
        kinds.sort();
        let mut listed = ERROR_KINDS.to_vec();
        listed.sort();
        assert_eq!(kinds, listed);
    }
}
