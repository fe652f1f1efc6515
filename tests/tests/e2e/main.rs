//! Canopy end to end: real recordings, OctoMap's own tools, the gRPC services (map and
//! planner) over loopback.

#![allow(clippy::unwrap_used)]

mod bags;
mod changes;
mod cli;
mod cluster_faults;
mod crash;
mod faults;
mod limits;
mod metrics;
mod octomap_services;
mod parity;
mod planner;
mod python;
mod replan;
mod replication;
mod ros2;
mod security;
mod service;
mod sessions;
mod streams;
mod viewer;
mod window;
