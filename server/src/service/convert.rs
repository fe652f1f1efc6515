//! Proto messages to engine values and back, validated once here.
//!
//! Every function that takes a message destructures it fully, so a field added to the proto
//! breaks the build until it is handled. A rejected value gives `InvalidArgument` (or
//! `ResourceExhausted` for a frame over the point cap) whose message starts with the
//! field's path, e.g. `frame.points_xyz_f32: length 13 is not a multiple of 12`.

use canopy_proto::v1 as pb;
use tonic::Status;

use crate::map::{BoxState, Grid, LeafInfo, MapStats, RayHit, SensorModel};

/// How far a rotation's norm may stray from 1.
pub(crate) const QUATERNION_NORM_TOLERANCE: f64 = 1e-3;

fn invalid(field: &str, what: impl std::fmt::Display) -> Status {
    Status::invalid_argument(format!("{field}: {what}"))
}

/// A required message field.
fn required<T>(v: Option<T>, field: &str) -> Result<T, Status> {
    v.ok_or_else(|| invalid(field, "missing"))
}

fn finite(v: f64, field: &str) -> Result<f64, Status> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(invalid(field, format_args!("must be finite, got {v}")))
    }
}

/// A finite f64 that also fits in f32 (the engine's point precision).
fn finite_f32(v: f64, field: &str) -> Result<f32, Status> {
    let f = finite(v, field)? as f32;
    if f.is_finite() {
        Ok(f)
    } else {
        Err(invalid(field, format_args!("{v} does not fit in f32")))
    }
}

/// A required vector with finite coordinates, metres.
pub(crate) fn vec3(v: Option<pb::Vec3>, field: &str) -> Result<[f64; 3], Status> {
    let pb::Vec3 { x, y, z } = required(v, field)?;
    Ok([
        finite(x, &format!("{field}.x"))?,
        finite(y, &format!("{field}.y"))?,
        finite(z, &format!("{field}.z"))?,
    ])
}

/// [`vec3`] in f32.
pub(crate) fn vec3_f32(v: Option<pb::Vec3>, field: &str) -> Result<[f32; 3], Status> {
    let pb::Vec3 { x, y, z } = required(v, field)?;
    Ok([
        finite_f32(x, &format!("{field}.x"))?,
        finite_f32(y, &format!("{field}.y"))?,
        finite_f32(z, &format!("{field}.z"))?,
    ])
}

/// A required unit quaternion (w, x, y, z): finite, norm 1 within
/// [`QUATERNION_NORM_TOLERANCE`]. Used as given, not renormalised (as OctoMap does).
pub(crate) fn quaternion(q: Option<pb::Quaternion>, field: &str) -> Result<[f32; 4], Status> {
    let pb::Quaternion { w, x, y, z } = required(q, field)?;
    let wxyz = [
        finite_f32(w, &format!("{field}.w"))?,
        finite_f32(x, &format!("{field}.x"))?,
        finite_f32(y, &format!("{field}.y"))?,
        finite_f32(z, &format!("{field}.z"))?,
    ];
    let norm = (w * w + x * x + y * y + z * z).sqrt();
    if (norm - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
        return Err(invalid(
            field,
            format_args!(
                "not a unit quaternion: norm {norm} (must be 1 within {QUATERNION_NORM_TOLERANCE})"
            ),
        ));
    }
    Ok(wxyz)
}

/// A box's min and max corners, metres, with `min <= max` on every axis.
pub(crate) fn box_m(b: Option<pb::Box>, field: &str) -> Result<([f64; 3], [f64; 3]), Status> {
    let pb::Box { min_m, max_m } = required(b, field)?;
    let min = vec3(min_m, &format!("{field}.min_m"))?;
    let max = vec3(max_m, &format!("{field}.max_m"))?;
    for (axis, name) in ["x", "y", "z"].iter().enumerate() {
        if min[axis] > max[axis] {
            return Err(invalid(
                field,
                format_args!(
                    "inverted on axis {name}: min_m.{name} {} > max_m.{name} {}",
                    min[axis], max[axis]
                ),
            ));
        }
    }
    Ok((min, max))
}

/// Where a scan's points are and where they were seen from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum ScanFrame {
    /// Points in the sensor frame; the sensor-to-world pose.
    Sensor {
        translation_m: [f32; 3],
        rotation_wxyz: [f32; 4],
    },
    /// Points in the world frame, seen from this origin (metres).
    World { origin_m: [f32; 3] },
}

/// A validated frame: at least one point, all finite, at most the cap.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Scan {
    pub sensor_id: String,
    pub sequence: u64,
    pub frame: ScanFrame,
    /// Metres, in the frame [`Scan::frame`] names.
    pub points: Vec<[f32; 3]>,
    /// `None`: the server's default.
    pub max_range_m: Option<f64>,
}

/// Why a frame was rejected, before it is turned into a status.
#[derive(Debug)]
pub(crate) enum FrameError {
    Invalid(Status),
    /// More points than the cap: `ResourceExhausted`.
    TooLarge(Status),
}

impl From<Status> for FrameError {
    fn from(s: Status) -> Self {
        FrameError::Invalid(s)
    }
}

impl From<FrameError> for Status {
    fn from(e: FrameError) -> Status {
        match e {
            FrameError::Invalid(s) | FrameError::TooLarge(s) => s,
        }
    }
}

/// Validates a frame: a frame of reference, 1 to `max_points` finite points packed as 12-byte
/// little-endian f32 triples, a finite timestamp and a max range that is absent, 0 (the
/// server's default) or finite and > 0.
pub(crate) fn scan(f: pb::Frame, max_points: usize) -> Result<Scan, FrameError> {
    let pb::Frame {
        sensor_id,
        sequence,
        timestamp_s,
        frame,
        points_xyz_f32,
        max_range_m,
    } = f;
    finite(timestamp_s, "frame.timestamp_s")?;
    let frame = match frame {
        Some(pb::frame::Frame::SensorToWorld(pb::Pose {
            translation_m,
            rotation,
        })) => ScanFrame::Sensor {
            translation_m: vec3_f32(translation_m, "frame.sensor_to_world.translation_m")?,
            rotation_wxyz: quaternion(rotation, "frame.sensor_to_world.rotation")?,
        },
        Some(pb::frame::Frame::OriginWorldM(v)) => ScanFrame::World {
            origin_m: vec3_f32(Some(v), "frame.origin_world_m")?,
        },
        None => {
            return Err(invalid(
                "frame.frame",
                "missing: set sensor_to_world or origin_world_m",
            )
            .into())
        }
    };
    let max_range_m = match max_range_m {
        None => None,
        Some(0.0) => None,
        Some(r) if r.is_finite() && r > 0.0 => Some(r),
        Some(r) => {
            return Err(invalid(
                "frame.max_range_m",
                format_args!("must be finite and > 0 (or 0 for the server's default), got {r}"),
            )
            .into())
        }
    };
    let points = points(&points_xyz_f32, max_points)?;
    Ok(Scan {
        sensor_id,
        sequence,
        frame,
        points,
        max_range_m,
    })
}

/// Unpacks `frame.points_xyz_f32`.
fn points(bytes: &[u8], max_points: usize) -> Result<Vec<[f32; 3]>, FrameError> {
    const FIELD: &str = "frame.points_xyz_f32";
    let (n, rest) = (bytes.len() / 12, bytes.len() % 12);
    if rest != 0 {
        return Err(invalid(
            FIELD,
            format_args!("length {} is not a multiple of 12", bytes.len()),
        )
        .into());
    }
    if n == 0 {
        return Err(invalid(FIELD, "empty frame: no points").into());
    }
    if n > max_points {
        return Err(FrameError::TooLarge(Status::resource_exhausted(format!(
            "{FIELD}: {n} points exceed the limit of {max_points} per frame"
        ))));
    }
    let mut out = Vec::with_capacity(n);
    for (i, c) in bytes.chunks_exact(12).enumerate() {
        let f = |o: usize| f32::from_le_bytes([c[o], c[o + 1], c[o + 2], c[o + 3]]);
        let p = [f(0), f(4), f(8)];
        if let Some(axis) = p.iter().position(|v| !v.is_finite()) {
            return Err(invalid(
                FIELD,
                format_args!(
                    "point {i} has a non-finite coordinate ({} = {})",
                    ["x", "y", "z"][axis],
                    p[axis]
                ),
            )
            .into());
        }
        out.push(p);
    }
    Ok(out)
}

/// A validated ray cast.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct RayCast {
    pub origin_m: [f32; 3],
    /// Non-zero, any length.
    pub direction: [f32; 3],
    /// Finite, > 0.
    pub max_range_m: f64,
    pub ignore_unknown: bool,
}

pub(crate) fn ray(r: pb::Ray, field: &str) -> Result<RayCast, Status> {
    let pb::Ray {
        origin_world_m,
        direction_world,
        max_range_m,
        ignore_unknown,
    } = r;
    let origin_m = vec3_f32(origin_world_m, &format!("{field}.origin_world_m"))?;
    let direction = vec3_f32(direction_world, &format!("{field}.direction_world"))?;
    if direction == [0.0; 3] {
        return Err(invalid(
            &format!("{field}.direction_world"),
            "must be non-zero",
        ));
    }
    if !(max_range_m.is_finite() && max_range_m > 0.0) {
        return Err(invalid(
            &format!("{field}.max_range_m"),
            format_args!("must be finite and > 0, got {max_range_m}"),
        ));
    }
    Ok(RayCast {
        origin_m,
        direction,
        max_range_m,
        ignore_unknown,
    })
}

/// An OctoMap file format.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Format {
    /// `.bt`: max-likelihood.
    Bt,
    /// `.ot`: full log-odds.
    Ot,
}

/// A `MapFormat` given as prost's raw `i32`: BT or OT; unspecified and unknown values are
/// rejected.
pub(crate) fn format(v: i32, field: &str) -> Result<Format, Status> {
    match pb::MapFormat::try_from(v) {
        Ok(pb::MapFormat::Bt) => Ok(Format::Bt),
        Ok(pb::MapFormat::Ot) => Ok(Format::Ot),
        Ok(pb::MapFormat::Unspecified) => Err(invalid(
            field,
            "MAP_FORMAT_UNSPECIFIED: choose MAP_FORMAT_BT or MAP_FORMAT_OT",
        )),
        Err(_) => Err(invalid(field, format_args!("unknown MapFormat value {v}"))),
    }
}

impl From<Format> for pb::MapFormat {
    fn from(f: Format) -> Self {
        match f {
            Format::Bt => pb::MapFormat::Bt,
            Format::Ot => pb::MapFormat::Ot,
        }
    }
}

/// Leaves per batch when the request says 0.
pub(crate) const DEFAULT_LEAF_BATCH: usize = 4096;
/// The largest batch a client may ask for (about 3 MB encoded).
pub(crate) const MAX_LEAF_BATCH: usize = 65_536;

/// A validated `StreamLeaves` request.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct LeavesQuery {
    pub min_m: [f64; 3],
    pub max_m: [f64; 3],
    pub include_free: bool,
    pub include_occupied: bool,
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
    } = r;
    let (min_m, max_m) = box_m(r#box, "box")?;
    if !include_free && !include_occupied {
        return Err(invalid(
            "include_free",
            "include_free and include_occupied are both false: nothing to stream",
        ));
    }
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
        include_free,
        include_occupied,
        max_depth: (max_depth != 0).then_some(max_depth),
        batch,
    })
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

// Engine values to proto messages.

fn pb_vec3(v: [f64; 3]) -> pb::Vec3 {
    pb::Vec3 {
        x: v[0],
        y: v[1],
        z: v[2],
    }
}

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
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(points: Vec<u8>) -> pb::Frame {
        pb::Frame {
            frame: Some(pb::frame::Frame::OriginWorldM(pb::Vec3::default())),
            points_xyz_f32: points,
            ..Default::default()
        }
    }

    fn message(r: Result<Scan, FrameError>) -> String {
        match r {
            Ok(_) => String::from("accepted"),
            Err(e) => Status::from(e).message().to_owned(),
        }
    }

    #[test]
    fn rejects_bad_points_naming_the_field() {
        assert_eq!(
            message(scan(frame(vec![0; 13]), 10)),
            "frame.points_xyz_f32: length 13 is not a multiple of 12"
        );
        assert!(message(scan(frame(vec![]), 10)).contains("empty"));
        let nan: Vec<u8> = [1.0f32, f32::NAN, 0.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        assert!(message(scan(frame(nan), 10)).contains("point 0 has a non-finite coordinate (y"));
        assert!(matches!(
            scan(frame(vec![0; 24]), 1),
            Err(FrameError::TooLarge(_))
        ));
        assert_eq!(message(scan(frame(vec![0; 24]), 2)), "accepted");
    }

    #[test]
    fn rejects_bad_quaternions_and_boxes() {
        let q = |w: f64| {
            Some(pb::Quaternion {
                w,
                ..Default::default()
            })
        };
        assert!(quaternion(q(1.0005), "r").is_ok());
        assert!(quaternion(q(1.01), "r").is_err());
        assert!(quaternion(q(f64::NAN), "r").is_err());
        let v = |x: f64| Some(pb::Vec3 { x, y: 0.0, z: 0.0 });
        let b = |lo: f64, hi: f64| {
            Some(pb::Box {
                min_m: v(lo),
                max_m: v(hi),
            })
        };
        assert!(box_m(b(0.0, 0.0), "b").is_ok());
        let e = box_m(b(1.0, 0.0), "boxes[2]")
            .err()
            .map(|s| s.message().to_owned());
        assert_eq!(
            e.as_deref(),
            Some("boxes[2]: inverted on axis x: min_m.x 1 > max_m.x 0")
        );
        assert!(format(7, "format").is_err());
        assert!(format(0, "format").is_err());
        assert_eq!(format(2, "format").ok(), Some(Format::Ot));
    }
}
