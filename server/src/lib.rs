//! Canopy's server crate: the gRPC service ([`service`]) over the OctoMap-exact map engine
//! ([`map`]) and its planner ([`plan`]), its durability ([`store`]), replication
//! ([`replica`]) and the `canopy-server` binary.
//!
//! The engine is its own crate, `canopy-engine` (`server/engine`): a library with no runtime,
//! no sockets and no file paths. It is re-exported here as [`map`] and [`plan`]. The service
//! wraps it in tonic.

pub use canopy_engine::{map, plan};
pub mod replica;
pub mod service;
pub mod store;
