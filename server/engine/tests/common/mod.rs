//! Helpers shared by the engine's integration tests.

pub mod scene;
