//! One error type for the whole request path and its one mapping to gRPC status codes and HTTP statuses, so
//! both surfaces answer the same failure the same way.

use std::time::Duration;

use axum::{
    http::{HeaderValue, StatusCode, header},
    response::{IntoResponse, Response},
};
use tonic_types::{ErrorDetails, StatusExt};

use crate::{api::pb, scene::FieldViolation};

/// Why a request failed.
#[derive(Debug, Clone, thiserror::Error)]
pub enum ServiceError {
    /// Bad input: every violation found.
    #[error("invalid request: {}", summary(.0))]
    InvalidArgument(Vec<FieldViolation>),
    /// A REST body declared as something other than JSON.
    #[error("unsupported media type {0:?}: send the body as application/json")]
    UnsupportedMediaType(String),
    /// The request is larger than `max_request_bytes`.
    #[error("the request exceeds the limit of {limit} bytes (--max-request-bytes)")]
    TooLarge {
        /// The limit.
        limit: usize,
    },
    /// Queue full or too many requests in flight.
    #[error("overloaded: {reason}; retry after {} ms", retry_after.as_millis())]
    Overloaded {
        /// What is full.
        reason: &'static str,
        /// When to retry.
        retry_after: Duration,
    },
    /// Not ready yet, or shutting down.
    #[error("unavailable: {reason}")]
    Unavailable {
        /// Why.
        reason: String,
    },
    /// The deadline passed before the work was done.
    #[error("deadline exceeded after {} ms", .0.as_millis())]
    DeadlineExceeded(Duration),
    /// The planner could not plan this scene (e.g. no route to follow).
    #[error("failed precondition: {0}")]
    FailedPrecondition(String),
    /// Something broke inside the server.
    #[error("internal error: {0}")]
    Internal(String),
    /// The call has no valid bearer token.
    #[error("unauthenticated: {}", .0.message())]
    Unauthenticated(super::auth::Refusal),
}

fn summary(v: &[FieldViolation]) -> String {
    let mut s: Vec<String> = v.iter().take(5).map(ToString::to_string).collect();
    if v.len() > 5 {
        s.push(format!("... and {} more", v.len() - 5));
    }
    s.join("; ")
}

impl ServiceError {
    /// An invalid-argument error over `violations`, capped at [`crate::scene::validation::MAX_REPORTED_VIOLATIONS`]
    /// plus a count of the rest.
    pub fn invalid_all(violations: Vec<FieldViolation>) -> Self {
        Self::InvalidArgument(crate::scene::Violations::capped(violations))
    }

    /// A single-field invalid-argument error.
    pub fn invalid(field: impl Into<String>, description: impl Into<String>) -> Self {
        Self::InvalidArgument(vec![FieldViolation::new(field, description)])
    }

    /// The gRPC code.
    pub fn code(&self) -> tonic::Code {
        match self {
            Self::InvalidArgument(_) | Self::UnsupportedMediaType(_) => tonic::Code::InvalidArgument,
            // tonic itself answers an oversized gRPC message with OUT_OF_RANGE; REST uses the same code name.
            Self::TooLarge { .. } => tonic::Code::OutOfRange,
            Self::Overloaded { .. } => tonic::Code::ResourceExhausted,
            Self::Unavailable { .. } => tonic::Code::Unavailable,
            Self::DeadlineExceeded(_) => tonic::Code::DeadlineExceeded,
            Self::FailedPrecondition(_) => tonic::Code::FailedPrecondition,
            Self::Internal(_) => tonic::Code::Internal,
            Self::Unauthenticated(_) => tonic::Code::Unauthenticated,
        }
    }

    /// The HTTP status.
    pub fn http_status(&self) -> StatusCode {
        match self {
            Self::InvalidArgument(_) => StatusCode::BAD_REQUEST,
            Self::UnsupportedMediaType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            Self::TooLarge { .. } => StatusCode::PAYLOAD_TOO_LARGE,
            Self::Overloaded { .. } => StatusCode::TOO_MANY_REQUESTS,
            Self::Unavailable { .. } => StatusCode::SERVICE_UNAVAILABLE,
            Self::DeadlineExceeded(_) => StatusCode::GATEWAY_TIMEOUT,
            Self::FailedPrecondition(_) => StatusCode::UNPROCESSABLE_ENTITY,
            Self::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
            Self::Unauthenticated(_) => StatusCode::UNAUTHORIZED,
        }
    }

    /// The canonical upper-case name of the gRPC code (`"INVALID_ARGUMENT"`), used as the metric label and
    /// in the REST error body.
    pub fn code_name(&self) -> &'static str {
        code_name(self.code())
    }

    fn retry_after(&self) -> Option<Duration> {
        match self {
            Self::Overloaded { retry_after, .. } => Some(*retry_after),
            Self::Unavailable { .. } => Some(Duration::from_secs(1)),
            _ => None,
        }
    }

    /// The error as the `drama.v1.Error` message.
    pub fn to_pb(&self) -> pb::Error {
        let details = match self {
            Self::InvalidArgument(v) => crate::scene::Violations::capped(v.clone())
                .iter()
                .map(|f| pb::FieldViolation { field: f.field.clone(), description: f.description.clone() })
                .collect(),
            _ => Vec::new(),
        };
        pb::Error {
            code: self.code_name().to_string(),
            message: self.to_string(),
            details,
            retry_after_ms: self.retry_after().map_or(0, |d| d.as_millis() as u32),
        }
    }

    /// The error as a gRPC status, with `google.rpc.BadRequest` / `RetryInfo` details.
    pub fn to_status(&self) -> tonic::Status {
        let mut details = ErrorDetails::new();
        if let Self::InvalidArgument(v) = self {
            for f in crate::scene::Violations::capped(v.clone()) {
                details.add_bad_request_violation(f.field, f.description);
            }
        }
        if let Some(d) = self.retry_after() {
            details.set_retry_info(Some(d));
        }
        let mut status = tonic::Status::with_error_details(self.code(), self.to_string(), details);
        if let Some(d) = self.retry_after()
            && let Ok(v) = d.as_millis().to_string().parse()
        {
            // The gRPC retry-policy pushback header, understood by grpc-go/grpc-java clients.
            status.metadata_mut().insert("grpc-retry-pushback-ms", v);
        }
        status
    }

    /// The REST response: this status and an `ErrorResponse` JSON body.
    pub fn into_http(self, request_id: &str) -> Response {
        let body = pb::ErrorResponse { error: Some(self.to_pb()), request_id: request_id.to_string() };
        let json = serde_json::to_vec(&body).unwrap_or_else(|_| b"{}".to_vec());
        let mut resp = (self.http_status(), json).into_response();
        resp.headers_mut().insert(header::CONTENT_TYPE, HeaderValue::from_static("application/json"));
        if let Some(d) = self.retry_after() {
            let secs = d.as_secs_f64().ceil().max(1.0) as u64;
            if let Ok(v) = HeaderValue::from_str(&secs.to_string()) {
                resp.headers_mut().insert(header::RETRY_AFTER, v);
            }
        }
        if let Self::Unauthenticated(r) = &self {
            resp.headers_mut().insert(header::WWW_AUTHENTICATE, HeaderValue::from_static(r.challenge()));
        }
        resp
    }
}

impl IntoResponse for ServiceError {
    fn into_response(self) -> Response {
        self.into_http("")
    }
}

/// The canonical upper-case name of a gRPC code.
pub fn code_name(code: tonic::Code) -> &'static str {
    use tonic::Code::*;
    match code {
        Ok => "OK",
        Cancelled => "CANCELLED",
        Unknown => "UNKNOWN",
        InvalidArgument => "INVALID_ARGUMENT",
        DeadlineExceeded => "DEADLINE_EXCEEDED",
        NotFound => "NOT_FOUND",
        AlreadyExists => "ALREADY_EXISTS",
        PermissionDenied => "PERMISSION_DENIED",
        ResourceExhausted => "RESOURCE_EXHAUSTED",
        FailedPrecondition => "FAILED_PRECONDITION",
        Aborted => "ABORTED",
        OutOfRange => "OUT_OF_RANGE",
        Unimplemented => "UNIMPLEMENTED",
        Internal => "INTERNAL",
        Unavailable => "UNAVAILABLE",
        DataLoss => "DATA_LOSS",
        Unauthenticated => "UNAUTHENTICATED",
    }
}
