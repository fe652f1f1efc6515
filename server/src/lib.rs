//! Canopy's server crate: the OctoMap-exact map engine ([`map`]), its gRPC service
//! ([`service`]), its durability ([`store`]) and the `canopy-server` binary.
//!
//! The engine is a library with no runtime, no sockets and no file paths: scans come in as
//! slices, files go through `impl Read` / `impl Write`. The service wraps it in tonic.

pub mod map;
pub mod plan;
pub mod replica;
pub mod service;
pub mod store;
