//! Generates the canopy.v1 messages and services from `canopy/v1/*.proto` (`map.proto`,
//! `planner.proto`) with protox (a pure-Rust protobuf compiler, so no system `protoc` is
//! needed), and keeps the encoded descriptor set of both files for gRPC server reflection.

use std::path::PathBuf;

use prost::Message;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protos = ["canopy/v1/map.proto", "canopy/v1/planner.proto"];
    for p in protos {
        println!("cargo:rerun-if-changed={p}");
    }
    let fds = protox::compile(protos, ["."])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("canopy_v1_descriptor.bin"), fds.encode_to_vec())?;
    tonic_prost_build::configure()
        .build_client(true)
        .build_server(true)
        .compile_fds(fds)?;
    Ok(())
}
