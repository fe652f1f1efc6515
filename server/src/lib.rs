//! Canopy's server crate: the OctoMap-exact map engine ([`map`]) and the `canopy-server`
//! binary.
//!
//! The engine is a library with no runtime, no sockets and no file paths: scans come in as
//! slices, files go through `impl Read` / `impl Write`.

pub mod map;
