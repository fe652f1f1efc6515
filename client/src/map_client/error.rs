//! [`ClientError`]: everything a [`MapClient`](super::MapClient) call can fail with.

use std::error::Error as _;
use std::fmt::Write as _;

use crate::recording::RecordingError;

/// Result of a [`MapClient`](super::MapClient) call.
pub type Result<T, E = ClientError> = std::result::Result<T, E>;

/// Why a client call failed. Every message names the RPC (or the argument) at fault and
/// includes its causes, so `to_string()` alone is a complete report.
#[non_exhaustive]
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// The server URL does not parse as an `http://` or `https://` URI.
    #[error("invalid server URL {url:?}: {reason}")]
    InvalidUrl {
        /// The URL as given.
        url: String,
        /// What is wrong with it.
        reason: String,
    },

    /// No connection to the server could be made.
    #[error("cannot connect to {url}: {reason}")]
    Connect {
        /// The URL connected to.
        url: String,
        /// The transport error and its causes, joined with `: `.
        reason: String,
        /// The transport error itself (its causes are in `reason`, so that this error's
        /// message alone says everything; it is not reported as `source()`).
        transport: tonic::transport::Error,
    },

    /// None of several servers given to
    /// [`MapClient::connect_any`](super::MapClient::connect_any) could be reached.
    #[error("cannot connect to any of {} servers: {}", .failures.len(), join_errors(.failures))]
    NoServerReachable {
        /// Why each server could not be reached, in the order given (each a
        /// [`ClientError::Connect`]).
        failures: Vec<ClientError>,
    },

    /// The server (or the transport under it) answered an RPC with an error status.
    #[error("{rpc}: {}", describe_status(.status))]
    Rpc {
        /// The RPC, as named in `map.proto` (`QueryBoxes`, `IngestScans`, ..).
        rpc: &'static str,
        /// The status, with its code and message.
        status: tonic::Status,
    },

    /// The server's answer breaks the API's contract (a missing field, an unknown enum
    /// value, a count that does not match the request, an out-of-order acknowledgement).
    #[error("{rpc}: bad response from the server: {reason}")]
    BadResponse {
        /// The RPC.
        rpc: &'static str,
        /// What is wrong with the answer.
        reason: String,
    },

    /// An argument of a client call is invalid; nothing was sent.
    #[error("invalid argument {field}: {reason}")]
    InvalidArgument {
        /// The argument (or field of an options struct).
        field: &'static str,
        /// What is wrong with it.
        reason: String,
    },

    /// The server did not report its map service `SERVING` in time
    /// ([`MapClient::wait_until_serving`](super::MapClient::wait_until_serving)).
    #[error("{service} not SERVING after {waited:?} (last health answer: {last})")]
    NotReady {
        /// The gRPC service waited for.
        service: &'static str,
        /// How long was waited.
        waited: std::time::Duration,
        /// The last health answer (`NOT_SERVING`) or why the health call failed.
        last: String,
    },

    /// A frame source handed to [`MapClient::ingest`](super::MapClient::ingest) failed.
    /// Frames read before the failure were sent and acknowledged.
    #[error(
        "reading the recording failed after {frames_sent} frames: {}",
        error_chain(.error)
    )]
    Recording {
        /// Frames sent (and acknowledged) before the failure.
        frames_sent: u64,
        /// The reader's error (with its causes in this error's message).
        error: RecordingError,
    },
}

impl ClientError {
    /// The gRPC status, for [`ClientError::Rpc`].
    #[must_use]
    pub fn status(&self) -> Option<&tonic::Status> {
        match self {
            ClientError::Rpc { status, .. } => Some(status),
            _ => None,
        }
    }

    /// The gRPC status code, for [`ClientError::Rpc`].
    #[must_use]
    pub fn code(&self) -> Option<tonic::Code> {
        self.status().map(tonic::Status::code)
    }

    pub(crate) fn rpc(rpc: &'static str) -> impl FnOnce(tonic::Status) -> ClientError {
        move |status| ClientError::Rpc { rpc, status }
    }

    pub(crate) fn bad_response(rpc: &'static str, reason: impl Into<String>) -> ClientError {
        ClientError::BadResponse {
            rpc,
            reason: reason.into(),
        }
    }
}

/// The messages of `errors`, joined with `; `.
fn join_errors(errors: &[ClientError]) -> String {
    errors
        .iter()
        .map(ToString::to_string)
        .collect::<Vec<_>>()
        .join("; ")
}

/// `Code: message`, plus the transport cause when the status carries one (tonic puts
/// connection failures into `Unavailable` statuses whose message alone says little).
fn describe_status(status: &tonic::Status) -> String {
    let mut out = format!("{:?}", status.code());
    if !status.message().is_empty() {
        let _ = write!(out, ": {}", status.message());
    }
    let mut cause = status.source();
    while let Some(err) = cause {
        let text = err.to_string();
        if !out.ends_with(&text) {
            let _ = write!(out, ": {text}");
        }
        cause = err.source();
    }
    out
}

pub use canopy_proto::error_chain;
