//! Canopy end to end: real recordings, OctoMap's own tools, the gRPC services (map and
//! planner) over loopback.

#![allow(clippy::unwrap_used)]

mod cli;
mod crash;
mod faults;
mod limits;
mod metrics;
mod parity;
mod planner;
mod replan;
mod replication;
mod security;
mod service;
mod streams;
mod window;
