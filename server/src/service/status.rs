//! Engine errors to gRPC statuses, in one exhaustive `match` each: map and file errors to
//! codes, planning errors to `PlanStatus` values; data directory errors are `Unavailable`.

use canopy_proto::v1 as pb;
use tonic::{Code, Status};

use crate::map::{FileError, MapError};
use crate::plan::PlanError;
use crate::store::StoreError;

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
/// current state (`FailedPrecondition`); an I/O error on an in-memory buffer and a ray walk
/// this CPU lacks are ours (`Internal`).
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
            | MapError::InvalidDepth { .. }
            | MapError::BoxTooLarge { .. },
        ) => Code::InvalidArgument,
        // The map's extent, not the request, makes the grid too large.
        EngineError::Map(MapError::ProjectionTooLarge { .. }) => Code::ResourceExhausted,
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
        // The server's own configuration, which `serve` checks before serving.
        EngineError::Map(MapError::WalkUnavailable(_)) => Code::Internal,
        EngineError::File(FileError::Io { .. }) => Code::Internal,
    }
}

/// The status for an engine error met while handling `context` (a field path such as
/// `"frame"` or `"rays[3]"`, or the file being read); the message starts with it.
pub(crate) fn engine(context: &str, e: impl Into<EngineError>) -> Status {
    let e = e.into();
    Status::new(code(&e), format!("{context}: {e}"))
}

/// A store failure as a status: the frame or change was not made durable, so it is not
/// acknowledged; the client may retry later.
pub(crate) fn durability(e: &StoreError) -> Status {
    Status::unavailable(format!("durability: {e}"))
}

/// The `PlanStatus` of a planning failure. A failure to plan is an answer, not an RPC
/// error; only a request the engine found invalid (e.g. a start outside the search bounds,
/// a cell smaller than half a voxel) is `InvalidArgument`, its message starting with the
/// field as the API names it.
pub(crate) fn plan_status(e: &PlanError) -> Result<pb::PlanStatus, Status> {
    match e {
        PlanError::InvalidRequest { field, reason } => {
            // The engine's names are the API's, but for the bounds box.
            let field = match *field {
                "bounds" => "bounds_world",
                other => other,
            };
            Err(Status::invalid_argument(format!("{field}: {reason}")))
        }
        PlanError::StartBlocked(_) => Ok(pb::PlanStatus::StartBlocked),
        PlanError::GoalBlocked(_) => Ok(pb::PlanStatus::GoalBlocked),
        PlanError::NoPath { .. } => Ok(pb::PlanStatus::NoPath),
        PlanError::BudgetExhausted { .. } => Ok(pb::PlanStatus::BudgetExhausted),
        PlanError::DeadlineExceeded { .. } => Ok(pb::PlanStatus::DeadlineExceeded),
        PlanError::TrajectoryInfeasible(_) => Ok(pb::PlanStatus::TrajectoryInfeasible),
        PlanError::CheckFailed { .. } => Ok(pb::PlanStatus::CheckFailed),
    }
}
