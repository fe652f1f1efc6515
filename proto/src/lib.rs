//! Canopy's gRPC API, version 1 (`proto/canopy/v1/map.proto`, `planner.proto`): the
//! messages, the `MapService` and `PlannerService` clients and servers, and the encoded
//! descriptor set for server reflection; and what both ends of it share: bearer tokens
//! ([`auth`]) and [`error_chain`].

use std::fmt::Write as _;

pub mod auth;

/// The `canopy.v1` package.
pub mod v1 {
    #![allow(
        missing_docs,
        clippy::all,
        clippy::pedantic,
        missing_debug_implementations
    )]
    tonic::include_proto!("canopy.v1");
}

/// The encoded `FileDescriptorSet` of the API, for gRPC server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/canopy_v1_descriptor.bin"));

/// An error's message and those of its causes ([`std::error::Error::source`]), joined with
/// `: `; a cause whose message already ends the text is left out (many errors repeat their
/// source's message). For errors whose own message says little, such as tonic's
/// "transport error".
///
/// ```
/// use std::error::Error;
///
/// #[derive(Debug)]
/// struct Export(std::io::Error);
/// impl std::fmt::Display for Export {
///     fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
///         f.write_str("writing map.bt")
///     }
/// }
/// impl Error for Export {
///     fn source(&self) -> Option<&(dyn Error + 'static)> {
///         Some(&self.0)
///     }
/// }
///
/// let e = Export(std::io::Error::other("disk full"));
/// assert_eq!(canopy_proto::error_chain(&e), "writing map.bt: disk full");
/// ```
#[must_use]
pub fn error_chain(err: &(dyn std::error::Error + 'static)) -> String {
    let mut out = err.to_string();
    let mut cause = err.source();
    while let Some(e) = cause {
        let text = e.to_string();
        if !out.ends_with(&text) {
            let _ = write!(out, ": {text}");
        }
        cause = e.source();
    }
    out
}
