//! Map files (`ExportMap`, `ImportMap`), `ResetMap` and `MapInfo`.

use std::fmt::Display;

use canopy_proto::v1 as pb;
use tonic::Status;

use super::{invalid, pb_vec3};
use crate::map::MapStats;

/// An OctoMap file format.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Format {
    /// `.bt`: max-likelihood.
    Bt,
    /// `.ot`: full log-odds.
    Ot,
    /// `.cmap`: Canopy's native map file.
    Native,
}

/// A `MapFormat` given as prost's raw `i32`: BT, OT or NATIVE; unspecified and unknown
/// values are rejected.
pub(crate) fn format(v: i32, field: impl Display + Copy) -> Result<Format, Status> {
    match pb::MapFormat::try_from(v) {
        Ok(pb::MapFormat::Bt) => Ok(Format::Bt),
        Ok(pb::MapFormat::Ot) => Ok(Format::Ot),
        Ok(pb::MapFormat::Native) => Ok(Format::Native),
        Ok(pb::MapFormat::Unspecified) => Err(invalid(
            field,
            "MAP_FORMAT_UNSPECIFIED: choose MAP_FORMAT_BT, MAP_FORMAT_OT or MAP_FORMAT_NATIVE",
        )),
        Err(_) => Err(invalid(field, format_args!("unknown MapFormat value {v}"))),
    }
}

impl From<Format> for pb::MapFormat {
    fn from(f: Format) -> Self {
        match f {
            Format::Bt => pb::MapFormat::Bt,
            Format::Ot => pb::MapFormat::Ot,
            Format::Native => pb::MapFormat::Native,
        }
    }
}

/// `ResetMap`'s resolution: `None` keeps the current one (the request says 0).
pub(crate) fn reset_resolution(r: pb::ResetMapRequest) -> Result<Option<f64>, Status> {
    let pb::ResetMapRequest { resolution_m } = r;
    if resolution_m == 0.0 {
        Ok(None)
    } else if resolution_m.is_finite() && resolution_m > 0.0 {
        Ok(Some(resolution_m))
    } else {
        Err(invalid(
            "resolution_m",
            format_args!(
                "must be finite and > 0 (or 0 to keep the current one), got {resolution_m}"
            ),
        ))
    }
}

pub(crate) fn map_info(s: &MapStats, frames_ingested: u64, map_version: u64) -> pb::MapInfo {
    pb::MapInfo {
        resolution_m: s.resolution_m,
        tree_depth: s.depth,
        bounds_world: s.bounds_m.map(|(lo, hi)| pb::Box {
            min_m: Some(pb_vec3(lo)),
            max_m: Some(pb_vec3(hi)),
        }),
        nodes: s.nodes,
        leaves: s.leaves,
        occupied_leaves: s.occupied_leaves,
        memory_bytes: s.memory_bytes,
        frames_ingested,
        map_version,
        replication: None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_unspecified_and_unknown_formats() {
        assert!(format(7, "format").is_err());
        assert!(format(0, "format").is_err());
        assert_eq!(format(2, "format").ok(), Some(Format::Ot));
    }
}
