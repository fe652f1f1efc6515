//! The batched queries (QueryBoxes, QueryPoints, CastRays) and `StreamLeaves`: their
//! requests validated, their answers converted back.

use std::fmt::Display;

use canopy_proto::v1 as pb;
use tonic::Status;

use super::{box_m, invalid, pb_vec3, vec3_f32, Member};
use crate::map::{BoxState, Grid, LeafInfo, RayHit, SensorModel, UnknownSpace};

/// A validated ray cast.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct RayCast {
    pub origin_m: [f32; 3],
    /// Non-zero, any length.
    pub direction: [f32; 3],
    /// Finite, > 0.
    pub max_range_m: f64,
    /// Whether unknown voxels stop the ray.
    pub unknown: UnknownSpace,
}

pub(crate) fn ray(r: pb::Ray, field: impl Display + Copy) -> Result<RayCast, Status> {
    let pb::Ray {
        origin_world_m,
        direction_world,
        max_range_m,
        ignore_unknown,
    } = r;
    let origin_m = vec3_f32(origin_world_m, Member(field, "origin_world_m"))?;
    let direction = vec3_f32(direction_world, Member(field, "direction_world"))?;
    if direction == [0.0; 3] {
        return Err(invalid(
            Member(field, "direction_world"),
            "must be non-zero",
        ));
    }
    if !(max_range_m.is_finite() && max_range_m > 0.0) {
        return Err(invalid(
            Member(field, "max_range_m"),
            format_args!("must be finite and > 0, got {max_range_m}"),
        ));
    }
    Ok(RayCast {
        origin_m,
        direction,
        max_range_m,
        unknown: if ignore_unknown {
            UnknownSpace::Traversable
        } else {
            UnknownSpace::Blocked
        },
    })
}

/// Leaves per batch when the request says 0.
pub(crate) const DEFAULT_LEAF_BATCH: usize = 4096;
/// The largest batch a client may ask for (about 3 MB encoded).
pub(crate) const MAX_LEAF_BATCH: usize = 65_536;

/// Which leaves a `StreamLeaves` request asks for: at least one of the two states.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum LeafStates {
    Occupied,
    Free,
    All,
}

impl LeafStates {
    /// Whether a leaf that is occupied (`occupied`) or free (`!occupied`) is asked for.
    pub fn includes(self, occupied: bool) -> bool {
        match self {
            LeafStates::Occupied => occupied,
            LeafStates::Free => !occupied,
            LeafStates::All => true,
        }
    }
}

/// A validated `StreamLeaves` request.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct LeavesQuery {
    pub min_m: [f64; 3],
    pub max_m: [f64; 3],
    pub states: LeafStates,
    /// `None`: voxel level.
    pub max_depth: Option<u32>,
    pub batch: usize,
}

pub(crate) fn leaves_query(r: pb::StreamLeavesRequest) -> Result<LeavesQuery, Status> {
    let pb::StreamLeavesRequest {
        r#box,
        include_free,
        include_occupied,
        max_depth,
        batch_size,
        // Waited for by the handler.
        min_map_version: _,
    } = r;
    let (min_m, max_m) = box_m(r#box, "box")?;
    let states = match (include_free, include_occupied) {
        (false, true) => LeafStates::Occupied,
        (true, false) => LeafStates::Free,
        (true, true) => LeafStates::All,
        (false, false) => {
            return Err(invalid(
                "include_free",
                "include_free and include_occupied are both false: nothing to stream",
            ))
        }
    };
    let batch = match batch_size as usize {
        0 => DEFAULT_LEAF_BATCH,
        n if n <= MAX_LEAF_BATCH => n,
        n => {
            return Err(invalid(
                "batch_size",
                format_args!("{n} exceeds the limit of {MAX_LEAF_BATCH}"),
            ))
        }
    };
    Ok(LeavesQuery {
        min_m,
        max_m,
        states,
        max_depth: (max_depth != 0).then_some(max_depth),
        batch,
    })
}

// Engine values to proto messages.

pub(crate) fn occupancy(s: BoxState) -> pb::Occupancy {
    match s {
        BoxState::Occupied => pb::Occupancy::Occupied,
        BoxState::Unknown => pb::Occupancy::Unknown,
        BoxState::Free => pb::Occupancy::Free,
    }
}

/// A voxel's state from its log-odds (`None`: unknown).
pub(crate) fn point_state(logodds: Option<f32>, model: &SensorModel) -> pb::PointState {
    let (state, logodds) = match logodds {
        None => (pb::Occupancy::Unknown, 0.0),
        Some(l) if model.is_occupied(l) => (pb::Occupancy::Occupied, l),
        Some(l) => (pb::Occupancy::Free, l),
    };
    pb::PointState {
        state: state.into(),
        logodds,
    }
}

pub(crate) fn ray_result(hit: RayHit) -> pb::RayResult {
    let (kind, centre, distance_m) = match hit {
        RayHit::Occupied {
            centre_m,
            distance_m,
            ..
        } => (pb::ray_result::Kind::Occupied, Some(centre_m), distance_m),
        RayHit::Unknown {
            centre_m,
            distance_m,
            ..
        } => (pb::ray_result::Kind::Unknown, Some(centre_m), distance_m),
        RayHit::Clear => (pb::ray_result::Kind::Clear, None, 0.0),
    };
    pb::RayResult {
        kind: kind.into(),
        voxel_centre_world_m: centre.map(pb_vec3),
        distance_m,
    }
}

/// A leaf: its min corner and edge in metres (key `k` covers `[k, k + 1) * resolution`).
pub(crate) fn leaf(l: &LeafInfo, grid: &Grid, model: &SensorModel) -> pb::Leaf {
    let res = grid.resolution_m();
    pb::Leaf {
        min_world_m: Some(pb_vec3(l.key_min.map(|k| f64::from(k) * res))),
        size_m: l.edge_voxels as f64 * res,
        depth: l.depth,
        logodds: l.logodds,
        occupied: model.is_occupied(l.logodds),
    }
}
