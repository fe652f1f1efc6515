//! Map files (`ExportMap`, `ImportMap`), `ResetMap` and `MapInfo`.

use std::fmt::Display;

use canopy_proto::v1 as pb;
use tonic::Status;

use super::{invalid, pb_vec3, vec3};
use crate::map::{FileError, MapStats, MapWindow, OccupancyMap, SensorModel};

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

impl Format {
    /// Reads a whole file of this format: `.bt` and `.ot` with `model`; a native file holds
    /// its own sensor model.
    pub(crate) fn read(self, bytes: &[u8], model: SensorModel) -> Result<OccupancyMap, FileError> {
        match self {
            Format::Bt => OccupancyMap::read_bt_with_model(bytes, model),
            Format::Ot => OccupancyMap::read_ot_with_model(bytes, model),
            Format::Native => OccupancyMap::read_native(bytes).map(|(map, _)| map),
        }
    }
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

/// What an `ExportMap` call asks for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct ExportRequest {
    pub(crate) format: Format,
    /// A window export's centre, world metres (finite); only with [`Format::Bt`] and
    /// [`Format::Ot`].
    pub(crate) window_centre_m: Option<[f64; 3]>,
}

/// An `ExportMapRequest`: a known format, and a finite window centre (naming the axis
/// otherwise) that is not asked of a native file, which holds any map whole.
pub(crate) fn export_request(r: pb::ExportMapRequest) -> Result<ExportRequest, Status> {
    let pb::ExportMapRequest {
        format: f,
        window_centre_m,
        // Waited for by the handler.
        min_map_version: _,
    } = r;
    let format = format(f, "format")?;
    let window_centre_m = window_centre_m
        .map(|c| vec3(Some(c), "window_centre_m"))
        .transpose()?;
    if window_centre_m.is_some() && format == Format::Native {
        return Err(invalid(
            "window_centre_m",
            "a window is an OctoMap file (MAP_FORMAT_BT or MAP_FORMAT_OT); a native file \
             holds any map whole, so leave the centre unset",
        ));
    }
    Ok(ExportRequest {
        format,
        window_centre_m,
    })
}

/// How a window export's file relates to the map, for its first chunk.
pub(crate) fn export_window(w: &MapWindow) -> pb::ExportWindow {
    let [x, y, z] = w.shift_voxels();
    pb::ExportWindow {
        shift_voxels: Some(pb::VoxelOffset { x, y, z }),
        shift_m: Some(pb_vec3(w.shift_m())),
        left_out_voxels: w.left_out_voxels(),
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

/// `s` was counted at map version `statistics_map_version`.
pub(crate) fn map_info(
    s: &MapStats,
    statistics_map_version: u64,
    frames_ingested: u64,
    map_version: u64,
) -> pb::MapInfo {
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
        statistics_map_version,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn window_centres_are_finite_and_not_for_native_files() {
        let request = |format: pb::MapFormat, c: Option<[f64; 3]>| pb::ExportMapRequest {
            format: format.into(),
            window_centre_m: c.map(pb_vec3),
            min_map_version: 0,
        };
        let ok = export_request(request(pb::MapFormat::Bt, Some([5000.0, 1.0, -2.0])));
        assert_eq!(
            ok.ok(),
            Some(ExportRequest {
                format: Format::Bt,
                window_centre_m: Some([5000.0, 1.0, -2.0])
            })
        );
        let whole = export_request(request(pb::MapFormat::Native, None));
        assert_eq!(whole.ok().and_then(|r| r.window_centre_m), None);
        for (c, field) in [
            ([f64::NAN, 0.0, 0.0], "window_centre_m.x"),
            ([0.0, 0.0, f64::NEG_INFINITY], "window_centre_m.z"),
        ] {
            let e = export_request(request(pb::MapFormat::Ot, Some(c))).expect_err("not finite");
            assert_eq!(e.code(), tonic::Code::InvalidArgument);
            assert!(e.message().starts_with(field), "{}", e.message());
        }
        let e = export_request(request(pb::MapFormat::Native, Some([0.0; 3]))).expect_err("native");
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(
            e.message().starts_with("window_centre_m:"),
            "{}",
            e.message()
        );
    }

    #[test]
    fn rejects_unspecified_and_unknown_formats() {
        assert!(format(7, "format").is_err());
        assert!(format(0, "format").is_err());
        assert_eq!(format(2, "format").ok(), Some(Format::Ot));
    }
}
