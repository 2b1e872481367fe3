//! The wire contract: the generated `drama.v1` protobuf types (with their proto3-JSON serde impls), and the one
//! place that turns those untrusted messages into validated [`crate::scene`] types.

pub mod convert;
pub mod enums;
pub mod json;

pub use convert::{Limits, ValidPlanRequest, ValidScoreRequest};

/// The generated `drama.v1` messages, the tonic service and the serde impls of the proto3 JSON mapping.
#[allow(missing_docs, clippy::all)]
pub mod pb {
    tonic::include_proto!("drama.v1");
    include!(concat!(env!("OUT_DIR"), "/drama.v1.serde.rs"));
}

/// The encoded file-descriptor set of `proto/`, served by gRPC reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/drama_descriptor.bin"));
