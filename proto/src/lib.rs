//! Canopy's gRPC API, version 1 (`proto/canopy/v1/map.proto`, `planner.proto`): the
//! messages, the `MapService` and `PlannerService` clients and servers, and the encoded
//! descriptor set for server reflection.

/// The `canopy.v1` package.
pub mod v1 {
    #![allow(
        missing_docs,
        clippy::all,
        clippy::pedantic,
        missing_debug_implementations
    )]
    tonic::include_proto!("canopy.v1");
}

/// The encoded `FileDescriptorSet` of the API, for gRPC server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/canopy_v1_descriptor.bin"));
