//! canopy-recording's integration tests: the readers on real recordings and fixtures.

mod lzf;
mod readers;
