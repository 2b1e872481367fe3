//! The REST surface (axum): the same messages as gRPC in the proto3 JSON mapping, plus health, readiness and
//! Prometheus metrics. Every error, including a malformed or oversized body and an unknown route, is an
//! `ErrorResponse` JSON body.

use std::time::{Duration, Instant};

use axum::{
    Router,
    body::{Body, Bytes},
    extract::{DefaultBodyLimit, State},
    http::{HeaderMap, HeaderValue, StatusCode, header},
    response::{IntoResponse, Response},
    routing::{get, post},
};
use serde::Serialize;

use futures::StreamExt;

use tracing::Instrument;

use super::{
    CallContext, Service, ServiceError,
    request_id::{self, HasRequestId, RequestId},
    service::Admission,
};
use crate::api::pb;

/// The HTTP header a REST client may set to give a request a deadline, in ms.
pub const TIMEOUT_HEADER: &str = "x-request-timeout-ms";

/// The REST router.
pub fn router(svc: Service) -> Router {
    let limit = svc.config().max_request_bytes;
    Router::new()
        .route("/v1/plan", post(plan))
        .route("/v1/render", post(render))
        .route("/v1/score", post(score))
        .route("/v1/score/batch", post(score_batch))
        .route("/v1/models", get(model_info))
        .route("/v1/info", get(model_info))
        .route("/v1/planners", get(list_planners))
        .route("/", get(super::web::index))
        .route("/v1/example", get(super::web::example))
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(DefaultBodyLimit::max(limit))
        // outermost: a call without a valid token is refused before anything else runs
        .layer(axum::middleware::from_fn_with_state(svc.clone(), super::auth::http_layer))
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

/// Reads the body up to `--max-request-bytes` (a declared larger length is refused before reading).
async fn read_body(svc: &Service, headers: &HeaderMap, body: Body) -> Result<Bytes, ServiceError> {
    let limit = svc.config().max_request_bytes;
    let too_large = || {
        svc.metrics().reject("too_large");
        ServiceError::TooLarge { limit }
    };
    let declared = headers.get(header::CONTENT_LENGTH).and_then(|v| v.to_str().ok()?.parse::<u64>().ok());
    if declared.is_some_and(|n| n > limit as u64) {
        return Err(too_large());
    }
    let mut out = bytes::BytesMut::with_capacity(declared.map_or(0, |n| n as usize));
    let mut stream = body.into_data_stream();
    while let Some(chunk) = stream.next().await {
        let chunk = chunk.map_err(|e| ServiceError::invalid("", format!("could not read the request body: {e}")))?;
        if out.len() + chunk.len() > limit {
            return Err(too_large());
        }
        out.extend_from_slice(&chunk);
    }
    Ok(out.freeze())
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

/// One REST call: admitted (an in-flight slot) before the body is read, the body read to the size limit and
/// parsed on the CPU pool, then the service call; its answer as JSON.
async fn handle<Req, Resp, Fut>(
    svc: Service,
    method: &'static str,
    headers: HeaderMap,
    body: Body,
    call: impl FnOnce(Service, Req, CallContext, Admission) -> Fut,
) -> Response
where
    Req: serde::de::DeserializeOwned + HasRequestId + Send + 'static,
    Resp: Serialize,
    Fut: std::future::Future<Output = Result<Resp, ServiceError>>,
{
    handle_with(svc, method, headers, body, call, |r| json_response(StatusCode::OK, &r)).await
}

/// [`handle`] with the success answer made by `ok` (errors are always the JSON error body).
async fn handle_with<Req, Resp, Fut>(
    svc: Service,
    method: &'static str,
    headers: HeaderMap,
    body: Body,
    call: impl FnOnce(Service, Req, CallContext, Admission) -> Fut,
    ok: impl FnOnce(Resp) -> Response,
) -> Response
where
    Req: serde::de::DeserializeOwned + HasRequestId + Send + 'static,
    Resp: Serialize,
    Fut: std::future::Future<Output = Result<Resp, ServiceError>>,
{
    let start = Instant::now();
    // the id goes by the header (or a fresh one) until the body is read and may name its own
    let id = std::sync::Mutex::new(RequestId::from_header(headers.get(request_id::HEADER)));
    let span = request_id::span("http", method, &lock(&id).id);
    let work = async {
        let ctx = ctx(&headers)?;
        check_content_type(&svc, &headers)?;
        let admission = svc.admit_request()?;
        let bytes = read_body(&svc, &headers, body).await?;
        let mut req: Req = svc.decode_json(bytes).await?;
        let settled = {
            let mut id = lock(&id);
            id.settle(req.request_id_mut());
            id.id.clone()
        };
        tracing::Span::current().record("request_id", settled.as_str());
        call(svc.clone(), req, ctx, admission).await
    };
    // a client that hangs up at any point (even while its body is read or parsed) is counted as cancelled
    let result = svc.counting_cancellation(work).instrument(span.clone()).await;
    let code = match &result {
        Ok(_) => "OK",
        Err(e) => e.code_name(),
    };
    let elapsed = start.elapsed();
    svc.metrics().observe_request("http", method, code, elapsed.as_secs_f64());
    let id = lock(&id).clone();
    span.in_scope(|| tracing::info!(code, ms = elapsed.as_secs_f64() * 1e3, "answered"));
    let mut resp = match result {
        Ok(resp) => ok(resp),
        Err(e) => e.into_http(&id.id),
    };
    if let Some(v) = id.header_value() {
        resp.headers_mut().insert(request_id::HEADER, v);
    }
    resp
}

fn lock(id: &std::sync::Mutex<RequestId>) -> std::sync::MutexGuard<'_, RequestId> {
    // a panic elsewhere cannot leave a RequestId half-written: its fields are replaced whole
    id.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

async fn plan(State(svc): State<Service>, headers: HeaderMap, body: Body) -> Response {
    handle(svc, "plan", headers, body, |svc, req: pb::PlanRequest, ctx, a| async move {
        svc.plan_admitted(req, ctx, a).await
    })
    .await
}

/// `POST /v1/render`: the body of `/v1/plan`, planned (and scored when asked) with `options.render` set; the
/// answer is the picture (`image/png`), with the planner, the total time and the headline score in headers.
async fn render(State(svc): State<Service>, headers: HeaderMap, body: Body) -> Response {
    let call = |svc: Service, mut req: pb::PlanRequest, ctx, a| async move {
        req.options.get_or_insert_with(Default::default).render = true;
        svc.plan_admitted(req, ctx, a).await
    };
    handle_with(svc, "render", headers, body, call, png_response).await
}

/// The header names `/v1/render` answers with beside the PNG.
pub mod render_headers {
    /// The planner that planned.
    pub const PLANNER: &str = "x-drama-planner";
    /// PDMS or EPDMS of the plan, when it was scored.
    pub const SCORE: &str = "x-drama-score";
    /// The server's total time for the request, ms.
    pub const TOTAL_MS: &str = "x-drama-total-ms";
}

fn png_response(resp: pb::PlanResponse) -> Response {
    let score = resp.score.as_ref().map(|s| s.score).or(resp.epdms.as_ref().map(|e| e.epdms));
    let total = resp.timings.as_ref().map_or(0.0, |t| t.total_ms);
    let mut r = (StatusCode::OK, resp.render_png).into_response();
    let h = r.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static("image/png"));
    let mut put = |name: &'static str, value: String| {
        if let Ok(v) = HeaderValue::from_str(&value) {
            h.insert(name, v);
        }
    };
    put(render_headers::PLANNER, resp.planner);
    put(render_headers::TOTAL_MS, format!("{total:.3}"));
    if let Some(s) = score {
        put(render_headers::SCORE, format!("{s}"));
    }
    r
}

async fn score(State(svc): State<Service>, headers: HeaderMap, body: Body) -> Response {
    handle(svc, "score", headers, body, |svc, req: pb::ScoreRequest, ctx, a| async move {
        svc.score_admitted(req, ctx, a).await
    })
    .await
}

async fn score_batch(State(svc): State<Service>, headers: HeaderMap, body: Body) -> Response {
    handle(svc, "score_batch", headers, body, |svc, req: pb::ScoreBatchRequest, ctx, a| async move {
        svc.score_batch_admitted(req, ctx, a).await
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

fn plain_error(status: StatusCode, code: &str, message: String, headers: &HeaderMap) -> Response {
    let id = RequestId::from_header(headers.get(request_id::HEADER));
    let body = pb::ErrorResponse {
        error: Some(pb::Error { code: code.into(), message, details: Vec::new(), retry_after_ms: 0 }),
        request_id: id.id.clone(),
    };
    let mut resp = json_response(status, &body);
    if let Some(v) = id.header_value() {
        resp.headers_mut().insert(request_id::HEADER, v);
    }
    resp
}

async fn not_found(uri: axum::http::Uri, headers: HeaderMap) -> Response {
    plain_error(StatusCode::NOT_FOUND, "NOT_FOUND", format!("no route {}", uri.path()), &headers)
}

async fn method_not_allowed(method: axum::http::Method, uri: axum::http::Uri, headers: HeaderMap) -> Response {
    let message = format!("{method} is not supported on {}", uri.path());
    plain_error(StatusCode::METHOD_NOT_ALLOWED, "UNIMPLEMENTED", message, &headers)
}
