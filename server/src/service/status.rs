//! Engine errors to gRPC statuses, in one exhaustive `match`.

use tonic::{Code, Status};

use crate::map::{FileError, MapError};

/// An error of the engine: a map operation or a map file.
#[derive(Debug, thiserror::Error)]
pub(crate) enum EngineError {
    #[error(transparent)]
    Map(#[from] MapError),
    #[error(transparent)]
    File(#[from] FileError),
}

/// The gRPC code of an engine error. Bad arguments and bad files are the client's
/// (`InvalidArgument`); a map too large for OctoMap's files cannot be exported in its
/// current state (`FailedPrecondition`); an I/O error on an in-memory buffer is ours
/// (`Internal`).
fn code(e: &EngineError) -> Code {
    match e {
        EngineError::Map(
            MapError::InvalidResolution(_)
            | MapError::InvalidModel { .. }
            | MapError::NonFinite { .. }
            | MapError::InvertedBox { .. }
            | MapError::InvalidMaxRange(_)
            | MapError::OutOfBounds { .. }
            | MapError::ZeroDirection
            | MapError::InvalidDepth { .. },
        ) => Code::InvalidArgument,
        EngineError::File(
            FileError::BadMagic { .. }
            | FileError::BadHeader { .. }
            | FileError::UnsupportedId(_)
            | FileError::Truncated { .. }
            | FileError::Corrupt { .. }
            | FileError::SizeMismatch { .. },
        ) => Code::InvalidArgument,
        EngineError::File(FileError::TooDeep { .. })
        | EngineError::Map(MapError::GridMismatch { .. }) => Code::FailedPrecondition,
        EngineError::File(FileError::Io { .. }) => Code::Internal,
    }
}

/// The status for an engine error met while handling `context` (a field path such as
/// `"frame"` or `"rays[3]"`, or the file being read); the message starts with it.
pub(crate) fn engine(context: &str, e: impl Into<EngineError>) -> Status {
    let e = e.into();
    Status::new(code(&e), format!("{context}: {e}"))
}
