//! Canopy end to end: real recordings, OctoMap's own tools, the gRPC service over loopback.

#![allow(clippy::unwrap_used)]

mod parity;
mod service;
