//! The gRPC edge: what sits between the connection and the generated `PlannerService` server.
//!
//! - tonic answers a malformed request (corrupt gzip, a compressed flag without `grpc-encoding`, a cut-off
//!   frame, an empty request stream) with `INTERNAL` before any handler runs; those are the client's mistakes,
//!   so the edge rewrites them to `INVALID_ARGUMENT`, and counts them (and the codec's decode failures) in
//!   `drama_requests_total` / `drama_rejections_total` as the handlers count every other rejection;
//! - PlanStream runs on [`FrameCodec`], so a frame that does not decode gets its error in place and the
//!   stream goes on.

use std::{
    convert::Infallible,
    task::{Context, Poll},
    time::Instant,
};

use http::HeaderValue;
use tonic::{
    Request, Response, Status, Streaming,
    body::Body,
    codec::{CompressionEncoding, EnabledCompressionEncodings},
    codegen::{BoxFuture, StdError},
    server::{Grpc, NamedService, StreamingService},
};

use super::codec::{DECODE_ERROR_PREFIX, FrameCodec};
use super::grpc::{GrpcPlanner, PlanStream};
use crate::api::pb::{self, planner_service_server::PlannerServiceServer};

/// tonic's messages for a request it could not read (all sent as `INTERNAL`).
const TONIC_FRAMING_ERRORS: &[&str] = &[
    "protocol error: received message with",
    "Error decompressing",
    "Unexpected EOF decoding stream",
    "Missing request message",
];

const PLAN_STREAM_PATH: &str = "/drama.v1.PlannerService/PlanStream";

/// The metric label of a method path (`None` for paths this service does not have).
fn method_label(path: &str) -> Option<&'static str> {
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

/// A status tonic produced for an unreadable request, as the client's error.
pub fn as_client_error(status: Status) -> Status {
    if status.code() == tonic::Code::Internal && is_framing_error(status.message().as_bytes()) {
        Status::invalid_argument(format!("the request could not be read: {}", status.message()))
    } else {
        status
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

/// PlanStream on the frame codec.
struct FramedPlanStream(GrpcPlanner);

impl StreamingService<Result<pb::PlanRequest, Status>> for FramedPlanStream {
    type Response = pb::PlanStreamResponse;
    type ResponseStream = PlanStream;
    type Future = BoxFuture<Response<PlanStream>, Status>;

    fn call(&mut self, req: Request<Streaming<Result<pb::PlanRequest, Status>>>) -> Self::Future {
        let planner = self.0.clone();
        Box::pin(async move {
            let ctx = GrpcPlanner::context(&req);
            Ok(Response::new(planner.answer_stream(ctx, req.into_inner())))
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
        if req.uri().path() == PLAN_STREAM_PATH {
            let planner = self.planner.clone();
            let limit = self.limit;
            return Box::pin(async move {
                let mut gzip = EnabledCompressionEncodings::default();
                gzip.enable(CompressionEncoding::Gzip);
                let mut grpc = Grpc::new(FrameCodec::<pb::PlanStreamResponse, pb::PlanRequest>::default())
                    .apply_compression_config(gzip, gzip)
                    .apply_max_message_size_config(Some(limit), Some(limit));
                Ok(grpc.streaming(FramedPlanStream(planner), req).await)
            });
        }
        let mut server = self.server.clone();
        let metrics = self.planner.service().metrics().clone();
        Box::pin(async move {
            let Ok(mut resp) = tower::Service::call(&mut server, req).await;
            // A handler that ran counted itself; a request refused before one ran is seen here, as a
            // trailers-only answer whose status sits in the headers.
            let headers = resp.headers_mut();
            let status = headers.get("grpc-status").map(|v| v.as_bytes().to_vec());
            let message = headers.get("grpc-message").map(|v| percent_decoded(v.as_bytes())).unwrap_or_default();
            let framing = status.as_deref() == Some(b"13") && is_framing_error(&message);
            if framing {
                headers.insert("grpc-status", HeaderValue::from_static("3"));
            }
            let decode = status.as_deref() == Some(b"3") && message.starts_with(DECODE_ERROR_PREFIX.as_bytes());
            if (framing || decode)
                && let Some(m) = method
            {
                metrics.reject("invalid");
                metrics.observe_request("grpc", m, "INVALID_ARGUMENT", start.elapsed().as_secs_f64());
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
        let s = as_client_error(Status::internal("Unexpected EOF decoding stream."));
        assert_eq!(s.code(), tonic::Code::InvalidArgument);
        assert_eq!(as_client_error(Status::internal("a CPU task panicked")).code(), tonic::Code::Internal);
    }
}
