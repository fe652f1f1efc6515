//! `ClearBox` and `ProjectMap`: the box and mode of a clear, the band of a projection, and
//! the grid back.

use canopy_proto::v1 as pb;
use tonic::Status;

use super::{box_m, finite, invalid};
use crate::map::{ClearMode, Projection};
use crate::store::ClearRecord;

/// A `ClearBoxRequest` as the record logged: a finite, non-inverted box (`box.min_m.x` ...
/// named otherwise) and a known mode (`mode`). The engine's own limits (the box's voxel
/// count, its reach) are checked against the map ([`crate::map::OccupancyMap::check_clear_box`]).
pub(crate) fn clear_request(r: pb::ClearBoxRequest) -> Result<ClearRecord, Status> {
    let pb::ClearBoxRequest { r#box, mode } = r;
    let (min_m, max_m) = box_m(r#box, "box")?;
    let mode = match pb::ClearMode::try_from(mode) {
        Ok(pb::ClearMode::Free) => ClearMode::Free,
        Ok(pb::ClearMode::Unknown) => ClearMode::Unknown,
        Ok(pb::ClearMode::Unspecified) => {
            return Err(invalid(
                "mode",
                "CLEAR_MODE_UNSPECIFIED: choose CLEAR_MODE_FREE or CLEAR_MODE_UNKNOWN",
            ))
        }
        Err(_) => {
            return Err(invalid(
                "mode",
                format_args!("unknown ClearMode value {mode}"),
            ))
        }
    };
    Ok(ClearRecord { min_m, max_m, mode })
}

/// The band `(min_z_m, max_z_m)` of a `ProjectMapRequest`: finite, `min_z_m <= max_z_m`.
pub(crate) fn project_band(r: &pb::ProjectMapRequest) -> Result<(f64, f64), Status> {
    let pb::ProjectMapRequest {
        min_z_m,
        max_z_m,
        min_map_version: _,
    } = *r;
    let lo = finite(min_z_m, "min_z_m")?;
    let hi = finite(max_z_m, "max_z_m")?;
    if lo > hi {
        return Err(invalid(
            "min_z_m",
            format_args!("{lo} exceeds max_z_m {hi}: the band is inverted"),
        ));
    }
    Ok((lo, hi))
}

/// The grid as a `ProjectMapResponse` (cells as two's-complement bytes).
pub(crate) fn projection(
    p: &Projection,
    resolution_m: f64,
    map_version: u64,
) -> Result<pb::ProjectMapResponse, Status> {
    let side = |n: usize, what: &str| {
        u32::try_from(n).map_err(|_| Status::internal(format!("projection {what} {n}")))
    };
    let [origin_x_m, origin_y_m] = p.origin_m(resolution_m);
    Ok(pb::ProjectMapResponse {
        width: side(p.width, "width")?,
        height: side(p.height, "height")?,
        resolution_m,
        origin_x_m,
        origin_y_m,
        cells: p.cells.iter().map(|&c| c as u8).collect(),
        map_version,
    })
}
