//! The REST surface (axum): the same messages as gRPC in the proto3 JSON mapping, plus health, readiness and
//! Prometheus metrics. Every error, including a malformed or oversized body and an unknown route, is an
//! `ErrorResponse` JSON body.

use std::time::{Duration, Instant};

use axum::{
    Router,
    body::Bytes,
    extract::{DefaultBodyLimit, State, rejection::BytesRejection},
    http::{HeaderMap, HeaderValue, StatusCode, header},
    response::{IntoResponse, Response},
    routing::{get, post},
};
use serde::Serialize;

use super::{CallContext, Service, ServiceError};
use crate::api::{json, pb};

/// The HTTP header a REST client may set to give a request a deadline, in ms.
pub const TIMEOUT_HEADER: &str = "x-request-timeout-ms";

/// The REST router.
pub fn router(svc: Service) -> Router {
    let limit = svc.config().max_request_bytes;
    Router::new()
        .route("/v1/plan", post(plan))
        .route("/v1/score", post(score))
        .route("/v1/score/batch", post(score_batch))
        .route("/v1/models", get(model_info))
        .route("/v1/info", get(model_info))
        .route("/v1/planners", get(list_planners))
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(DefaultBodyLimit::max(limit))
        .with_state(svc)
}

fn json_response<T: Serialize>(status: StatusCode, body: &T) -> Response {
    match serde_json::to_vec(body) {
        Ok(bytes) => {
            let mut r = (status, bytes).into_response();
            r.headers_mut().insert(header::CONTENT_TYPE, HeaderValue::from_static("application/json"));
            r
        }
        Err(e) => ServiceError::Internal(format!("response encoding failed: {e}")).into_response(),
    }
}

fn ctx(headers: &HeaderMap) -> Result<CallContext, ServiceError> {
    let deadline = match headers.get(TIMEOUT_HEADER) {
        None => None,
        Some(v) => {
            let ms: u64 = v.to_str().ok().and_then(|s| s.trim().parse().ok()).ok_or_else(|| {
                ServiceError::invalid(format!("header {TIMEOUT_HEADER}"), "must be a whole number of ms")
            })?;
            Some(Instant::now() + Duration::from_millis(ms))
        }
    };
    Ok(CallContext { protocol: "http", deadline })
}

fn body_bytes(svc: &Service, body: Result<Bytes, BytesRejection>) -> Result<Bytes, ServiceError> {
    body.map_err(|rejection| {
        if rejection.status() == StatusCode::PAYLOAD_TOO_LARGE {
            svc.metrics().reject("too_large");
            ServiceError::TooLarge { limit: svc.config().max_request_bytes }
        } else {
            ServiceError::invalid("", format!("could not read the request body: {rejection}"))
        }
    })
}

/// A body without a content type is read as JSON; one declared as anything but JSON (`application/json`,
/// `application/*+json`) is refused with 415.
fn check_content_type(svc: &Service, headers: &HeaderMap) -> Result<(), ServiceError> {
    let Some(v) = headers.get(header::CONTENT_TYPE) else { return Ok(()) };
    let text = v.to_str().unwrap_or("");
    let essence = text.split(';').next().unwrap_or("").trim().to_ascii_lowercase();
    let json = essence == "application/json" || (essence.starts_with("application/") && essence.ends_with("+json"));
    if json {
        Ok(())
    } else {
        svc.metrics().reject("invalid");
        Err(ServiceError::UnsupportedMediaType(text.chars().take(100).collect()))
    }
}

async fn handle<Req, Resp, Fut>(
    svc: Service,
    method: &'static str,
    headers: HeaderMap,
    body: Result<Bytes, BytesRejection>,
    call: impl FnOnce(Service, Req, CallContext) -> Fut,
) -> Response
where
    Req: serde::de::DeserializeOwned,
    Resp: Serialize,
    Fut: std::future::Future<Output = Result<Resp, ServiceError>>,
{
    let start = Instant::now();
    let result = async {
        let ctx = ctx(&headers)?;
        check_content_type(&svc, &headers)?;
        let bytes = body_bytes(&svc, body)?;
        let req: Req = json::parse(&bytes).map_err(|v| {
            svc.metrics().reject("invalid");
            ServiceError::InvalidArgument(vec![v])
        })?;
        call(svc.clone(), req, ctx).await
    }
    .await;
    let code = match &result {
        Ok(_) => "OK",
        Err(e) => e.code_name(),
    };
    svc.metrics().observe_request("http", method, code, start.elapsed().as_secs_f64());
    match result {
        Ok(resp) => json_response(StatusCode::OK, &resp),
        Err(e) => e.into_http(""),
    }
}

async fn plan(State(svc): State<Service>, headers: HeaderMap, body: Result<Bytes, BytesRejection>) -> Response {
    handle(svc, "plan", headers, body, |svc, req: pb::PlanRequest, ctx| async move { svc.plan(req, ctx).await }).await
}

async fn score(State(svc): State<Service>, headers: HeaderMap, body: Result<Bytes, BytesRejection>) -> Response {
    handle(svc, "score", headers, body, |svc, req: pb::ScoreRequest, ctx| async move { svc.score(req, ctx).await })
        .await
}

async fn score_batch(State(svc): State<Service>, headers: HeaderMap, body: Result<Bytes, BytesRejection>) -> Response {
    handle(svc, "score_batch", headers, body, |svc, req: pb::ScoreBatchRequest, ctx| async move {
        svc.score_batch(req, ctx).await
    })
    .await
}

async fn model_info(State(svc): State<Service>) -> Response {
    let start = Instant::now();
    let resp = json_response(StatusCode::OK, &svc.model_info());
    svc.metrics().observe_request("http", "model_info", "OK", start.elapsed().as_secs_f64());
    resp
}

async fn list_planners(State(svc): State<Service>) -> Response {
    let start = Instant::now();
    let resp = json_response(StatusCode::OK, &svc.list_planners());
    svc.metrics().observe_request("http", "list_planners", "OK", start.elapsed().as_secs_f64());
    resp
}

async fn healthz() -> Response {
    json_response(StatusCode::OK, &serde_json::json!({"status": "alive"}))
}

async fn readyz(State(svc): State<Service>) -> Response {
    if svc.is_ready() {
        json_response(StatusCode::OK, &serde_json::json!({"status": "ready"}))
    } else {
        let mut r = json_response(StatusCode::SERVICE_UNAVAILABLE, &serde_json::json!({"status": "not ready"}));
        r.headers_mut().insert(header::RETRY_AFTER, HeaderValue::from_static("1"));
        r
    }
}

async fn metrics(State(svc): State<Service>) -> Response {
    let mut r = svc.metrics().render().into_response();
    r.headers_mut().insert(header::CONTENT_TYPE, HeaderValue::from_static("text/plain; version=0.0.4"));
    r
}

fn plain_error(status: StatusCode, code: &str, message: String) -> Response {
    let body = pb::ErrorResponse {
        error: Some(pb::Error { code: code.into(), message, details: Vec::new(), retry_after_ms: 0 }),
        request_id: String::new(),
    };
    json_response(status, &body)
}

async fn not_found(uri: axum::http::Uri) -> Response {
    plain_error(StatusCode::NOT_FOUND, "NOT_FOUND", format!("no route {}", uri.path()))
}

async fn method_not_allowed(method: axum::http::Method, uri: axum::http::Uri) -> Response {
    plain_error(StatusCode::METHOD_NOT_ALLOWED, "UNIMPLEMENTED", format!("{method} is not supported on {}", uri.path()))
}
