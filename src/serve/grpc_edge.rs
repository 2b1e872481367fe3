//! The gRPC edge: what sits between the connection and the generated `PlannerService` server.
//!
//! - tonic answers a malformed request (corrupt gzip, a compressed flag without `grpc-encoding`, a cut-off
//!   frame, an empty request stream) with `INTERNAL` before any handler runs; those are the client's mistakes,
//!   so the edge rewrites them to `INVALID_ARGUMENT`; a message that inflates past the size limit gets
//!   `OUT_OF_RANGE`, as one sent that large does (tonic says `RESOURCE_EXHAUSTED`, which means overload); and
//!   the edge counts them all (and the codec's decode failures) in `drama_requests_total` /
//!   `drama_rejections_total` as the handlers count every other rejection;
//! - the heavy methods (Plan, Score, ScoreBatch, PlanStream) run on [`RawCodec`]: a unary request is admitted
//!   (an in-flight slot) before its body is read, so an overloaded server refuses it before paying for it, and
//!   every message is decoded on the CPU pool, off the reactor; a PlanStream frame that does not decode gets its
//!   error in place and the stream goes on.

use std::{
    convert::Infallible,
    future::Future,
    marker::PhantomData,
    task::{Context, Poll},
    time::Instant,
};

use bytes::Bytes;
use http::HeaderValue;
use tonic::{
    Request, Response, Status, Streaming,
    body::Body,
    codec::{CompressionEncoding, EnabledCompressionEncodings},
    codegen::{BoxFuture, StdError},
    server::{Grpc, NamedService, StreamingService, UnaryService},
};

use super::codec::{DECODE_ERROR_PREFIX, RawCodec};
use super::grpc::{GrpcPlanner, PlanStream};
use tracing::Instrument;

use super::{
    CallContext, Service, ServiceError,
    request_id::{self, HasRequestId, RequestId},
    service::Admission,
};
use crate::api::pb::{self, planner_service_server::PlannerServiceServer};

/// tonic's messages for a request it could not read (all sent as `INTERNAL`).
const TONIC_FRAMING_ERRORS: &[&str] = &[
    "protocol error: received message with",
    "Error decompressing",
    "Unexpected EOF decoding stream",
    "Missing request message",
];

/// The metric label of a method path (`None` for paths this service does not have).
pub fn method_label(path: &str) -> Option<&'static str> {
    Some(match path.rsplit('/').next()? {
        "Plan" => "plan",
        "PlanStream" => "plan_stream",
        "Score" => "score",
        "ScoreBatch" => "score_batch",
        "GetModelInfo" => "model_info",
        "ListPlanners" => "list_planners",
        _ => return None,
    })
}

/// The `grpc-message` header percent-decoded (gRPC percent-encodes everything outside printable ASCII, and
/// tonic the spaces too).
fn percent_decoded(raw: &[u8]) -> Vec<u8> {
    let hex = |b: u8| (b as char).to_digit(16);
    let mut out = Vec::with_capacity(raw.len());
    let mut i = 0;
    while i < raw.len() {
        match (raw[i], raw.get(i + 1).and_then(|&b| hex(b)), raw.get(i + 2).and_then(|&b| hex(b))) {
            (b'%', Some(h), Some(l)) => {
                out.push((h * 16 + l) as u8);
                i += 3;
            }
            (b, _, _) => {
                out.push(b);
                i += 1;
            }
        }
    }
    out
}

fn is_framing_error(message: &[u8]) -> bool {
    TONIC_FRAMING_ERRORS.iter().any(|p| message.starts_with(p.as_bytes()))
}

/// tonic's messages for a message over the size limit: `OUT_OF_RANGE` as sent, but `RESOURCE_EXHAUSTED` when
/// the limit is hit while inflating gzip.
const TONIC_SIZE_ERRORS: &[&str] = &["Error, decoded message length too large", "Error decompressing: size limit"];

/// A request tonic refused before any handler ran, as the client's error.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Refused {
    /// It could not be read (`INVALID_ARGUMENT`, counted as `invalid`).
    Unreadable,
    /// It is larger than `--max-request-bytes`, inflated or not (`OUT_OF_RANGE`, counted as `too_large`).
    TooLarge,
}

impl Refused {
    fn of(code: tonic::Code, message: &[u8]) -> Option<Self> {
        use tonic::Code::*;
        match code {
            Internal if is_framing_error(message) => Some(Self::Unreadable),
            // the generated server's own codec (the small messages) reports decode failures this way
            InvalidArgument if message.starts_with(DECODE_ERROR_PREFIX.as_bytes()) => Some(Self::Unreadable),
            OutOfRange | ResourceExhausted if TONIC_SIZE_ERRORS.iter().any(|p| message.starts_with(p.as_bytes())) => {
                Some(Self::TooLarge)
            }
            _ => None,
        }
    }

    fn code(self) -> tonic::Code {
        match self {
            Self::Unreadable => tonic::Code::InvalidArgument,
            Self::TooLarge => tonic::Code::OutOfRange,
        }
    }

    fn reason(self) -> &'static str {
        match self {
            Self::Unreadable => "invalid",
            Self::TooLarge => "too_large",
        }
    }
}

/// A status tonic produced for an unreadable or oversized request, as the client's error; with the rejection
/// reason to count, if it was one.
pub fn as_client_error(status: Status) -> (Status, Option<&'static str>) {
    match Refused::of(status.code(), status.message().as_bytes()) {
        Some(r) if r.code() != status.code() => {
            let message = match r {
                Refused::Unreadable => format!("the request could not be read: {}", status.message()),
                Refused::TooLarge => status.message().to_string(),
            };
            (Status::new(r.code(), message), Some(r.reason()))
        }
        Some(r) => (status, Some(r.reason())),
        None => (status, None),
    }
}

/// The generated server behind the edge.
#[derive(Clone)]
pub struct GrpcEdge {
    server: PlannerServiceServer<GrpcPlanner>,
    planner: GrpcPlanner,
    limit: usize,
}

impl GrpcEdge {
    /// The edge over `planner`, with the configuration's message size limit and gzip both ways.
    pub fn new(planner: GrpcPlanner) -> Self {
        let limit = planner.service().config().max_request_bytes;
        Self { server: planner.clone().into_server(), planner, limit }
    }
}

impl NamedService for GrpcEdge {
    const NAME: &'static str = crate::serve::server::GRPC_SERVICE_NAME;
}

/// PlanStream on the raw codec.
struct RawPlanStream(GrpcPlanner);

impl StreamingService<Bytes> for RawPlanStream {
    type Response = pb::PlanStreamResponse;
    type ResponseStream = PlanStream;
    type Future = BoxFuture<Response<PlanStream>, Status>;

    fn call(&mut self, req: Request<Streaming<Bytes>>) -> Self::Future {
        let planner = self.0.clone();
        Box::pin(async move {
            let ctx = GrpcPlanner::context(&req);
            Ok(Response::new(planner.answer_stream(ctx, req.into_inner())))
        })
    }
}

/// A unary method admitted before its body is read and decoded on the CPU pool: `call` is the service
/// function for the decoded message.
struct Admitted<Req, F> {
    planner: GrpcPlanner,
    method: &'static str,
    start: Instant,
    admission: Option<Admission>,
    call: F,
    _req: PhantomData<fn(Req)>,
}

impl<Req, Resp, F, Fut> UnaryService<Bytes> for Admitted<Req, F>
where
    Req: prost::Message + Default + HasRequestId + Send + 'static,
    Resp: Send + 'static,
    F: Fn(Service, Req, CallContext, Admission) -> Fut + Copy + Send + 'static,
    Fut: Future<Output = Result<Resp, ServiceError>> + Send + 'static,
{
    type Response = Resp;
    type Future = BoxFuture<Response<Resp>, Status>;

    fn call(&mut self, req: Request<Bytes>) -> Self::Future {
        let ctx = GrpcPlanner::context(&req);
        let (planner, method, start, call) = (self.planner.clone(), self.method, self.start, self.call);
        let admission = self.admission.take();
        let mut id = RequestId::from_header(
            req.metadata()
                .get(request_id::HEADER)
                .and_then(|v| {
                    // metadata values are header values on the wire
                    http::HeaderValue::from_bytes(v.as_bytes()).ok()
                })
                .as_ref(),
        );
        let span = request_id::span("grpc", method, &id.id);
        let work = async move {
            let svc = planner.service().clone();
            let result = match admission {
                Some(admission) => match svc.decode_proto::<Req>(req.into_inner()).await {
                    Ok(mut msg) => {
                        id.settle(msg.request_id_mut());
                        tracing::Span::current().record("request_id", id.id.as_str());
                        call(svc.clone(), msg, ctx, admission).await
                    }
                    Err(e) => Err(e),
                },
                None => Err(ServiceError::Internal("a unary call was answered twice".into())),
            };
            planner.record(method, start, &result);
            let code = result.as_ref().map_or_else(|e| e.code_name(), |_| "OK");
            tracing::info!(code, ms = start.elapsed().as_secs_f64() * 1e3, "answered");
            let value = id.id.parse::<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>().ok();
            match result {
                Ok(r) => {
                    let mut resp = Response::new(r);
                    if let Some(v) = value {
                        resp.metadata_mut().insert(request_id::HEADER, v);
                    }
                    Ok(resp)
                }
                Err(e) => {
                    let mut status = e.to_status();
                    if let Some(v) = value {
                        status.metadata_mut().insert(request_id::HEADER, v);
                    }
                    Err(status)
                }
            }
        };
        Box::pin(work.instrument(span))
    }
}

impl GrpcEdge {
    /// The gRPC machinery for one of the heavy methods: the raw codec, gzip both ways, the size limit.
    fn raw<T: prost::Message + Send + 'static>(&self) -> Grpc<RawCodec<T>> {
        let mut gzip = EnabledCompressionEncodings::default();
        gzip.enable(CompressionEncoding::Gzip);
        Grpc::new(RawCodec::<T>::default())
            .apply_compression_config(gzip, gzip)
            .apply_max_message_size_config(Some(self.limit), Some(self.limit))
    }

    /// Serves a heavy unary method: admission first (a refusal costs no body read), then tonic reads the
    /// message and [`Admitted`] decodes it on the CPU pool and calls the service.
    fn unary<B, Req, Resp, F, Fut>(
        &self,
        method: &'static str,
        start: Instant,
        req: http::Request<B>,
        call: F,
    ) -> BoxFuture<http::Response<Body>, Infallible>
    where
        B: tonic::codegen::Body + Send + 'static,
        B::Error: Into<StdError> + Send + 'static,
        Req: prost::Message + Default + HasRequestId + Send + 'static,
        Resp: prost::Message + Send + 'static,
        F: Fn(Service, Req, CallContext, Admission) -> Fut + Copy + Send + 'static,
        Fut: Future<Output = Result<Resp, ServiceError>> + Send + 'static,
    {
        let planner = self.planner.clone();
        let mut grpc = self.raw::<Resp>();
        Box::pin(async move {
            let svc = planner.service().clone();
            let admission = match svc.admit_request() {
                Ok(a) => a,
                Err(e) => {
                    planner.record::<()>(method, start, &Err(e.clone()));
                    return Ok(e.to_status().into_http());
                }
            };
            let admitted =
                Admitted { planner, method, start, admission: Some(admission), call, _req: PhantomData::<fn(Req)> };
            // a client that hangs up while its body is read or decoded is counted as cancelled
            Ok(svc.counting_cancellation(grpc.unary(admitted, req)).await)
        })
    }
}

impl<B> tower::Service<http::Request<B>> for GrpcEdge
where
    B: tonic::codegen::Body + Send + 'static,
    B::Error: Into<StdError> + Send + 'static,
{
    type Response = http::Response<Body>;
    type Error = Infallible;
    type Future = BoxFuture<Self::Response, Infallible>;

    fn poll_ready(&mut self, _cx: &mut Context<'_>) -> Poll<Result<(), Infallible>> {
        Poll::Ready(Ok(()))
    }

    fn call(&mut self, req: http::Request<B>) -> Self::Future {
        let start = Instant::now();
        let method = method_label(req.uri().path());
        let sent_id = req.headers().get(request_id::HEADER).cloned();
        let is_ours = req.uri().path().starts_with(&format!("/{}/", Self::NAME));
        let answer: Self::Future = match method.filter(|_| is_ours) {
            Some("plan") => self.unary("plan", start, req, |svc, r: pb::PlanRequest, ctx, a| async move {
                svc.plan_admitted(r, ctx, a).await
            }),
            Some("score") => self.unary("score", start, req, |svc, r: pb::ScoreRequest, ctx, a| async move {
                svc.score_admitted(r, ctx, a).await
            }),
            Some("score_batch") => {
                self.unary("score_batch", start, req, |svc, r: pb::ScoreBatchRequest, ctx, a| async move {
                    svc.score_batch_admitted(r, ctx, a).await
                })
            }
            Some("plan_stream") => {
                let mut grpc = self.raw::<pb::PlanStreamResponse>();
                let planner = self.planner.clone();
                Box::pin(async move { Ok(grpc.streaming(RawPlanStream(planner), req).await) })
            }
            _ => {
                let mut server = self.server.clone();
                Box::pin(async move {
                    let Ok(resp) = tower::Service::call(&mut server, req).await;
                    Ok(resp)
                })
            }
        };
        let metrics = self.planner.service().metrics().clone();
        Box::pin(async move {
            let Ok(mut resp) = answer.await;
            let headers = resp.headers_mut();
            if !headers.contains_key(request_id::HEADER)
                && let Some(v) = RequestId::from_header(sent_id.as_ref()).header_value()
            {
                headers.insert(request_id::HEADER, v);
            }
            // A handler that ran counted itself; a request refused before one ran is seen here, as a
            // trailers-only answer whose status sits in the headers.
            let status = headers.get("grpc-status").map(|v| v.as_bytes().to_vec());
            let message = headers.get("grpc-message").map(|v| percent_decoded(v.as_bytes())).unwrap_or_default();
            let code = status.as_deref().and_then(|c| std::str::from_utf8(c).ok()?.parse::<i32>().ok());
            if let Some(refused) = code.and_then(|c| Refused::of(tonic::Code::from_i32(c), &message)) {
                let as_sent = refused.code();
                headers.insert("grpc-status", HeaderValue::from(as_sent as i32));
                if let Some(m) = method {
                    metrics.reject(refused.reason());
                    let name = super::errors::code_name(as_sent);
                    metrics.observe_request("grpc", m, name, start.elapsed().as_secs_f64());
                }
            }
            Ok(resp)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_are_percent_decoded() {
        assert_eq!(percent_decoded(b"Error%20decompressing:%20x%2"), b"Error decompressing: x%2");
        assert!(is_framing_error(&percent_decoded(b"Missing%20request%20message.")));
        assert_eq!(method_label("/drama.v1.PlannerService/ScoreBatch"), Some("score_batch"));
        assert_eq!(method_label("/other.Service/Nope"), None);
        let (s, reason) = as_client_error(Status::internal("Unexpected EOF decoding stream."));
        assert_eq!((s.code(), reason), (tonic::Code::InvalidArgument, Some("invalid")));
        assert_eq!(as_client_error(Status::internal("a CPU task panicked")).0.code(), tonic::Code::Internal);
        let inflated = Status::resource_exhausted("Error decompressing: size limit, of 10 bytes, exceeded");
        let (s, reason) = as_client_error(inflated);
        assert_eq!((s.code(), reason), (tonic::Code::OutOfRange, Some("too_large")));
        let overloaded = Status::resource_exhausted("overloaded: too many requests in flight");
        assert_eq!(as_client_error(overloaded).1, None);
    }
}
