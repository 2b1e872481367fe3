//! Compiles `proto/` with protox (pure Rust, so no `protoc` is needed on any machine), generates the prost
//! messages, the tonic service, the proto3-JSON serde impls (pbjson) that the REST surface uses, and the
//! descriptor set that gRPC server reflection serves.

use std::{env, fs, path::PathBuf};

use prost::Message;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protos = ["proto/drama/v1/scene.proto", "proto/drama/v1/planner.proto"];
    for p in &protos {
        println!("cargo:rerun-if-changed={p}");
    }
    let out = PathBuf::from(env::var("OUT_DIR")?);
    let fds = protox::compile(protos, ["proto"])?;
    let encoded = fds.encode_to_vec();
    fs::write(out.join("drama_descriptor.bin"), &encoded)?;

    // Decode failures are the client's mistake: the service's codec answers them INVALID_ARGUMENT.
    tonic_prost_build::configure()
        .bytes(".drama.v1")
        .codec_path("crate::serve::codec::RequestCodec")
        .compile_fds(fds)?;

    pbjson_build::Builder::new().register_descriptors(&encoded)?.emit_fields().build(&[".drama.v1"])?;
    Ok(())
}
