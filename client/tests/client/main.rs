//! canopy-client's integration tests, one module per concern.

mod map_client;
