//! Canopy's engine: the OctoMap-exact occupancy map ([`map`]) and the corridor planner over it
//! ([`plan`]).
//!
//! A library with no runtime, no sockets and no file paths: scans come in as slices, files go
//! through `impl Read` / `impl Write`. The server (`canopy-server`) wraps it in its gRPC
//! service and its durability; a client links it only for a local mirror of a map (the
//! `canopy-client` feature `mirror`).

pub mod map;
pub mod plan;
