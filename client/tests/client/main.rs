//! canopy-client's integration tests, one module per concern.

mod lzf;
mod map_client;
mod recording;
