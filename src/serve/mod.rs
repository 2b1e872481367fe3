//! The running service: planner pools (queue, batcher, workers), the service functions, both servers, metrics
//! and shutdown.

pub mod auth;
pub mod batcher;
pub mod clock;
pub mod codec;
pub mod errors;
pub mod grpc;
pub mod grpc_edge;
pub mod http;
pub mod metrics;
pub mod request_id;
pub mod server;
pub mod service;
pub mod shutdown;
pub mod tls;
pub mod web;

pub use errors::ServiceError;
pub use server::{Running, start};
pub use service::{CallContext, Service};
