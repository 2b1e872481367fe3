//! The gRPC surface: `drama.v1.PlannerService` on tonic, translating to and from the [`Service`] functions.

use std::{
    pin::Pin,
    time::{Duration, Instant},
};

use bytes::Bytes;
use futures::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};

use tracing::Instrument;

use super::{
    CallContext, Service, ServiceError,
    request_id::{self, RequestId},
};
use crate::api::pb::{self, planner_service_server::PlannerService};

/// How many requests of one PlanStream are worked on at once (answers still go out in order).
const STREAM_PIPELINE: usize = 8;

/// The tonic service.
#[derive(Clone)]
pub struct GrpcPlanner {
    svc: Service,
}

impl GrpcPlanner {
    /// Wraps the service.
    pub fn new(svc: Service) -> Self {
        Self { svc }
    }

    /// The generated server, with the message size limit of the configuration; gzip-compressed requests are
    /// accepted, and responses are compressed for clients that ask for it.
    pub fn into_server(self) -> pb::planner_service_server::PlannerServiceServer<Self> {
        use tonic::codec::CompressionEncoding;
        let limit = self.svc.config().max_request_bytes;
        pb::planner_service_server::PlannerServiceServer::new(self)
            .max_decoding_message_size(limit)
            .max_encoding_message_size(limit)
            .accept_compressed(CompressionEncoding::Gzip)
            .send_compressed(CompressionEncoding::Gzip)
    }

    fn ctx<T>(req: &Request<T>) -> CallContext {
        // tonic's own timeout layer (and a tonic client's timer) end the call at the client's deadline as
        // CANCELLED; answering a little earlier (a quarter of the budget, at most 50 ms) lets the client see
        // DEADLINE_EXCEEDED instead.
        let deadline = req
            .metadata()
            .get("grpc-timeout")
            .and_then(|v| v.to_str().ok())
            .and_then(parse_grpc_timeout)
            .map(|d| Instant::now() + d.saturating_sub((d / 4).min(Duration::from_millis(50))));
        CallContext { protocol: "grpc", deadline }
    }

    /// Answers a PlanStream: one response per frame, in order. Each frame is decoded on the CPU pool; one that
    /// does not decode gets its `INVALID_ARGUMENT` in place and the stream reads on; a broken stream (corrupt
    /// compression, a cut-off frame) ends with `INVALID_ARGUMENT`, since what follows cannot be trusted to line
    /// up.
    pub fn answer_stream(
        self,
        ctx: CallContext,
        frames: impl Stream<Item = Result<Bytes, Status>> + Send + 'static,
    ) -> PlanStream {
        let out = frames
            .map(move |frame| {
                let this = self.clone();
                async move {
                    let start = Instant::now();
                    let bytes = match frame {
                        Ok(bytes) => bytes,
                        Err(status) => {
                            let (status, reason) = super::grpc_edge::as_client_error(status);
                            if let Some(reason) = reason {
                                this.svc.metrics().reject(reason);
                            }
                            let code = super::errors::code_name(status.code());
                            let elapsed = start.elapsed().as_secs_f64();
                            this.svc.metrics().observe_request("grpc", "plan_stream", code, elapsed);
                            return Err(status);
                        }
                    };
                    let (id, result) = match this.svc.decode_proto::<pb::PlanRequest>(bytes).await {
                        Ok(mut r) => {
                            // each frame is a call of its own: its body's id, or a fresh one
                            RequestId::from_header(None).settle(&mut r.request_id);
                            let id = r.request_id.clone();
                            let span = request_id::span("grpc", "plan_stream", &id);
                            (id, this.svc.plan(r, ctx).instrument(span).await)
                        }
                        Err(e) => (String::new(), Err(e)),
                    };
                    this.record("plan_stream", start, &result);
                    Ok(match result {
                        Ok(plan) => pb::PlanStreamResponse {
                            request_id: plan.request_id.clone(),
                            result: Some(pb::plan_stream_response::Result::Plan(plan)),
                        },
                        Err(e) => pb::PlanStreamResponse {
                            request_id: id,
                            result: Some(pb::plan_stream_response::Result::Error(e.to_pb())),
                        },
                    })
                }
            })
            .buffered(STREAM_PIPELINE);
        Box::pin(out)
    }

    /// The service behind the surface.
    pub fn service(&self) -> &Service {
        &self.svc
    }

    /// The call context of a request (protocol and transport deadline).
    pub fn context<T>(req: &Request<T>) -> CallContext {
        Self::ctx(req)
    }

    /// Counts one answered call in `drama_requests_total` and its latency.
    pub fn record<T>(&self, method: &str, start: Instant, result: &Result<T, ServiceError>) {
        let code = match result {
            Ok(_) => "OK",
            Err(e) => e.code_name(),
        };
        self.svc.metrics().observe_request("grpc", method, code, start.elapsed().as_secs_f64());
    }
}

/// Parses the `grpc-timeout` header: up to 8 digits and a unit (H, M, S, m, u, n).
pub fn parse_grpc_timeout(v: &str) -> Option<Duration> {
    if v.len() < 2 || v.len() > 9 {
        return None;
    }
    let (digits, unit) = v.split_at(v.len() - 1);
    let n: u64 = digits.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n.saturating_mul(3600)),
        "M" => Duration::from_secs(n.saturating_mul(60)),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

/// The answers of a PlanStream.
pub type PlanStream = Pin<Box<dyn Stream<Item = Result<pb::PlanStreamResponse, Status>> + Send>>;

#[tonic::async_trait]
impl PlannerService for GrpcPlanner {
    async fn plan(&self, req: Request<pb::PlanRequest>) -> Result<Response<pb::PlanResponse>, Status> {
        let start = Instant::now();
        let ctx = Self::ctx(&req);
        let result = self.svc.plan(req.into_inner(), ctx).await;
        self.record("plan", start, &result);
        result.map(Response::new).map_err(|e| e.to_status())
    }

    type PlanStreamStream = PlanStream;

    async fn plan_stream(
        &self,
        req: Request<Streaming<pb::PlanRequest>>,
    ) -> Result<Response<Self::PlanStreamStream>, Status> {
        // Served by the edge on the raw codec (`GrpcEdge`); this path only runs if the generated server is
        // mounted on its own, so it re-encodes what tonic decoded.
        let ctx = Self::ctx(&req);
        let frames = req.into_inner().map(|m| m.map(|m| Bytes::from(prost::Message::encode_to_vec(&m))));
        Ok(Response::new(self.clone().answer_stream(ctx, frames)))
    }

    async fn score(&self, req: Request<pb::ScoreRequest>) -> Result<Response<pb::ScoreResponse>, Status> {
        let start = Instant::now();
        let ctx = Self::ctx(&req);
        let result = self.svc.score(req.into_inner(), ctx).await;
        self.record("score", start, &result);
        result.map(Response::new).map_err(|e| e.to_status())
    }

    async fn score_batch(
        &self,
        req: Request<pb::ScoreBatchRequest>,
    ) -> Result<Response<pb::ScoreBatchResponse>, Status> {
        let start = Instant::now();
        let ctx = Self::ctx(&req);
        let result = self.svc.score_batch(req.into_inner(), ctx).await;
        self.record("score_batch", start, &result);
        result.map(Response::new).map_err(|e| e.to_status())
    }

    async fn get_model_info(&self, _req: Request<pb::GetModelInfoRequest>) -> Result<Response<pb::ModelInfo>, Status> {
        let start = Instant::now();
        let info = self.svc.model_info();
        self.record::<()>("model_info", start, &Ok(()));
        Ok(Response::new(info))
    }

    async fn list_planners(
        &self,
        _req: Request<pb::ListPlannersRequest>,
    ) -> Result<Response<pb::ListPlannersResponse>, Status> {
        let start = Instant::now();
        let list = self.svc.list_planners();
        self.record::<()>("list_planners", start, &Ok(()));
        Ok(Response::new(list))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grpc_timeout_units() {
        assert_eq!(parse_grpc_timeout("100m"), Some(Duration::from_millis(100)));
        assert_eq!(parse_grpc_timeout("2S"), Some(Duration::from_secs(2)));
        assert_eq!(parse_grpc_timeout("1H"), Some(Duration::from_secs(3600)));
        assert_eq!(parse_grpc_timeout("5x"), None);
        assert_eq!(parse_grpc_timeout("m"), None);
        assert_eq!(parse_grpc_timeout("123456789m"), None);
    }
}
