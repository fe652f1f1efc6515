//! Canopy end to end: real recordings, OctoMap's own tools.

#![allow(clippy::unwrap_used)]

mod parity;
