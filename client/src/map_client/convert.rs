//! Conversions between the client's types ([`recording::Frame`], `[f64; 3]`, [`Occupancy`],
//! [`MapFormat`]) and the `canopy.v1` messages.
//!
//! Points travel as packed little-endian f32 `x, y, z` triples, 12 bytes per point
//! (`Frame.points_xyz_f32`). Poses travel in f64; the recording's f32 values widen exactly,
//! so `pose_from_proto(&pose_to_proto(p)) == p` for every finite pose.

use std::fmt;
use std::path::Path;

use canopy_proto::v1 as pb;

use crate::recording::{Frame, Pose};

/// Bytes per packed point: three little-endian f32.
pub const BYTES_PER_POINT: usize = 12;

/// Why a `canopy.v1` message does not convert to a client value.
#[non_exhaustive]
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConvertError {
    /// `points_xyz_f32` is not a whole number of 12-byte points.
    #[error("points_xyz_f32: length {len} bytes is not a multiple of 12 (f32 x, y, z per point)")]
    PointsLength {
        /// The length found, bytes.
        len: usize,
    },
    /// A field the conversion needs is absent.
    #[error("{field}: missing")]
    Missing {
        /// The field's path in the message, e.g. `sensor_to_world.rotation`.
        field: &'static str,
    },
    /// A value does not fit the client's type (an f64 beyond the f32 range, or NaN).
    #[error("{field}: {value} is not a finite f32")]
    NotFiniteF32 {
        /// The field's path in the message.
        field: &'static str,
        /// The value found.
        value: f64,
    },
    /// The frame's points are in the world frame (`origin_world_m`), which a
    /// [`recording::Frame`](crate::recording::Frame) (points in the sensor frame) cannot hold.
    #[error("frame: points are in the world frame (origin_world_m), not the sensor frame")]
    WorldFrame,
    /// An enum field holds a value this client does not know.
    #[error("{field}: unknown enum value {value}")]
    UnknownEnum {
        /// The field.
        field: &'static str,
        /// The raw value.
        value: i32,
    },
    /// Fields disagree with each other (e.g. a count with another's).
    #[error("{field}: {reason}")]
    Inconsistent {
        /// The field at fault.
        field: &'static str,
        /// How it disagrees.
        reason: String,
    },
}

/// The state of a box or voxel in the map.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Occupancy {
    /// Every voxel overlapping the box's interior is known and free.
    Free,
    /// At least one voxel overlapping the box's interior is occupied.
    Occupied,
    /// No voxel is occupied, and at least one is unknown.
    Unknown,
}

impl Occupancy {
    /// `free`, `occupied` or `unknown`.
    #[must_use]
    pub fn as_str(self) -> &'static str {
        match self {
            Occupancy::Free => "free",
            Occupancy::Occupied => "occupied",
            Occupancy::Unknown => "unknown",
        }
    }

    /// The wire value.
    #[must_use]
    pub fn to_proto(self) -> pb::Occupancy {
        match self {
            Occupancy::Free => pb::Occupancy::Free,
            Occupancy::Occupied => pb::Occupancy::Occupied,
            Occupancy::Unknown => pb::Occupancy::Unknown,
        }
    }

    /// From the wire value.
    ///
    /// # Errors
    /// [`ConvertError::UnknownEnum`] for `OCCUPANCY_UNSPECIFIED` or a value outside the enum;
    /// `field` names the field in the error.
    pub fn from_proto(value: i32, field: &'static str) -> Result<Self, ConvertError> {
        match pb::Occupancy::try_from(value) {
            Ok(pb::Occupancy::Free) => Ok(Occupancy::Free),
            Ok(pb::Occupancy::Occupied) => Ok(Occupancy::Occupied),
            Ok(pb::Occupancy::Unknown) => Ok(Occupancy::Unknown),
            Ok(pb::Occupancy::Unspecified) | Err(_) => {
                Err(ConvertError::UnknownEnum { field, value })
            }
        }
    }
}

impl fmt::Display for Occupancy {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// How unknown space (never observed, or outside the map) is treated: by a ray
/// ([`Ray::unknown_space`](super::Ray::unknown_space)) and by the planner
/// ([`PlanRequest::unknown_space`](super::PlanRequest::unknown_space)).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum UnknownSpace {
    /// Unknown space blocks like an obstacle: a ray stops at the first unknown voxel and
    /// reports it ([`RayResult::Unknown`](super::RayResult::Unknown)); a plan keeps to
    /// known free space. The default.
    #[default]
    Blocked,
    /// Unknown space is passed through: a ray stops only at an occupied voxel; a plan may
    /// go through unknown space (optimistic: it may meet an obstacle no scan has seen).
    Traversable,
}

impl UnknownSpace {
    /// The wire value: the bool `Ray.ignore_unknown` and `PlanRequest.allow_unknown`,
    /// `true` for [`UnknownSpace::Traversable`].
    #[must_use]
    pub fn to_proto(self) -> bool {
        match self {
            UnknownSpace::Blocked => false,
            UnknownSpace::Traversable => true,
        }
    }
}

/// Which leaves [`MapClient::stream_leaves`](super::MapClient::stream_leaves) returns, by
/// state (a leaf is known, so it is free or occupied).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum LeafStates {
    /// Occupied leaves only: the obstacles. The default.
    #[default]
    Occupied,
    /// Free leaves only.
    Free,
    /// Occupied and free leaves: all the known space.
    All,
}

impl LeafStates {
    /// The wire value: `StreamLeavesRequest`'s `(include_free, include_occupied)`.
    #[must_use]
    pub fn to_proto(self) -> (bool, bool) {
        match self {
            LeafStates::Occupied => (false, true),
            LeafStates::Free => (true, false),
            LeafStates::All => (true, true),
        }
    }
}

/// OctoMap's two file formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum MapFormat {
    /// `.bt`: max-likelihood (each known voxel free or occupied), compact.
    Bt,
    /// `.ot`: full log-odds.
    Ot,
    /// `.cmap`: Canopy's native map file: lossless, any depth (also maps grown past
    /// OctoMap's 16-level cube), with its sensor model; fast to write and read.
    Native,
}

impl MapFormat {
    /// The format named by a file's extension: `.bt`, `.ot` or `.cmap`, in any case; `None`
    /// for any other extension or none.
    #[must_use]
    pub fn from_path(path: &Path) -> Option<Self> {
        let ext = path.extension()?.to_str()?;
        if ext.eq_ignore_ascii_case("bt") {
            Some(MapFormat::Bt)
        } else if ext.eq_ignore_ascii_case("ot") {
            Some(MapFormat::Ot)
        } else if ext.eq_ignore_ascii_case("cmap") {
            Some(MapFormat::Native)
        } else {
            None
        }
    }

    /// The file extension, without the dot: `bt`, `ot` or `cmap`.
    #[must_use]
    pub fn extension(self) -> &'static str {
        match self {
            MapFormat::Bt => "bt",
            MapFormat::Ot => "ot",
            MapFormat::Native => "cmap",
        }
    }

    /// The wire value.
    #[must_use]
    pub fn to_proto(self) -> pb::MapFormat {
        match self {
            MapFormat::Bt => pb::MapFormat::Bt,
            MapFormat::Ot => pb::MapFormat::Ot,
            MapFormat::Native => pb::MapFormat::Native,
        }
    }

    /// From the wire value.
    ///
    /// # Errors
    /// [`ConvertError::UnknownEnum`] for `MAP_FORMAT_UNSPECIFIED` or an unknown value.
    pub fn from_proto(value: i32, field: &'static str) -> Result<Self, ConvertError> {
        match pb::MapFormat::try_from(value) {
            Ok(pb::MapFormat::Bt) => Ok(MapFormat::Bt),
            Ok(pb::MapFormat::Ot) => Ok(MapFormat::Ot),
            Ok(pb::MapFormat::Native) => Ok(MapFormat::Native),
            Ok(pb::MapFormat::Unspecified) | Err(_) => {
                Err(ConvertError::UnknownEnum { field, value })
            }
        }
    }
}

impl fmt::Display for MapFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.extension())
    }
}

/// Packs points as little-endian f32 `x, y, z` triples (12 bytes per point), in order.
#[must_use]
pub fn pack_points(points: &[[f32; 3]]) -> Vec<u8> {
    let mut out = Vec::with_capacity(points.len() * BYTES_PER_POINT);
    for p in points {
        for c in p {
            out.extend_from_slice(&c.to_le_bytes());
        }
    }
    out
}

/// Unpacks little-endian f32 `x, y, z` triples. Values are returned bit for bit, NaN and
/// infinities included (the server rejects those; the client does not judge them).
///
/// # Errors
/// [`ConvertError::PointsLength`] if `bytes.len()` is not a multiple of 12.
pub fn unpack_points(bytes: &[u8]) -> Result<Vec<[f32; 3]>, ConvertError> {
    if !bytes.len().is_multiple_of(BYTES_PER_POINT) {
        return Err(ConvertError::PointsLength { len: bytes.len() });
    }
    Ok(bytes
        .chunks_exact(BYTES_PER_POINT)
        .map(|c| {
            // `c` is exactly 12 bytes: three 4-byte little-endian floats.
            let f = |i: usize| f32::from_le_bytes([c[i], c[i + 1], c[i + 2], c[i + 3]]);
            [f(0), f(4), f(8)]
        })
        .collect())
}

/// `[x, y, z]` as a `Vec3`.
#[must_use]
pub fn vec3_to_proto(v: [f64; 3]) -> pb::Vec3 {
    let [x, y, z] = v;
    pb::Vec3 { x, y, z }
}

/// A `Vec3` as `[x, y, z]`.
#[must_use]
pub fn vec3_from_proto(v: &pb::Vec3) -> [f64; 3] {
    let pb::Vec3 { x, y, z } = *v;
    [x, y, z]
}

/// A box from its min and max corners (world frame, metres); the corners are sent as given,
/// unchecked (the server rejects inverted or non-finite boxes, naming the field).
#[must_use]
pub fn box_to_proto(min_world_m: [f64; 3], max_world_m: [f64; 3]) -> pb::Box {
    pb::Box {
        min_m: Some(vec3_to_proto(min_world_m)),
        max_m: Some(vec3_to_proto(max_world_m)),
    }
}

/// A box's `(min, max)` corners.
///
/// # Errors
/// [`ConvertError::Missing`] if a corner is absent.
pub fn box_from_proto(b: &pb::Box) -> Result<([f64; 3], [f64; 3]), ConvertError> {
    let min = b
        .min_m
        .as_ref()
        .ok_or(ConvertError::Missing { field: "min_m" })?;
    let max = b
        .max_m
        .as_ref()
        .ok_or(ConvertError::Missing { field: "max_m" })?;
    Ok((vec3_from_proto(min), vec3_from_proto(max)))
}

/// A recording pose as a `Pose` message (f32 widened to f64, exactly).
#[must_use]
pub fn pose_to_proto(pose: &Pose) -> pb::Pose {
    let [tx, ty, tz] = pose.translation_m.map(f64::from);
    let [w, x, y, z] = pose.rotation_wxyz.map(f64::from);
    pb::Pose {
        translation_m: Some(pb::Vec3 {
            x: tx,
            y: ty,
            z: tz,
        }),
        rotation: Some(pb::Quaternion { w, x, y, z }),
    }
}

/// Rounds one f64 to f32, refusing values that do not stay finite.
#[allow(clippy::cast_possible_truncation)] // the rounding is the point; the range is checked
fn to_f32(value: f64, field: &'static str) -> Result<f32, ConvertError> {
    let v = value as f32;
    if v.is_finite() {
        Ok(v)
    } else {
        Err(ConvertError::NotFiniteF32 { field, value })
    }
}

/// A `Pose` message as a recording pose, each component rounded to f32 (exact for poses
/// made by [`pose_to_proto`]). The quaternion is not normalised or checked for unit length.
///
/// # Errors
/// [`ConvertError::Missing`] without a translation or rotation;
/// [`ConvertError::NotFiniteF32`] for a NaN, infinite or out-of-f32-range component.
pub fn pose_from_proto(pose: &pb::Pose) -> Result<Pose, ConvertError> {
    let t = pose.translation_m.as_ref().ok_or(ConvertError::Missing {
        field: "sensor_to_world.translation_m",
    })?;
    let q = pose.rotation.as_ref().ok_or(ConvertError::Missing {
        field: "sensor_to_world.rotation",
    })?;
    Ok(Pose {
        translation_m: [
            to_f32(t.x, "sensor_to_world.translation_m.x")?,
            to_f32(t.y, "sensor_to_world.translation_m.y")?,
            to_f32(t.z, "sensor_to_world.translation_m.z")?,
        ],
        rotation_wxyz: [
            to_f32(q.w, "sensor_to_world.rotation.w")?,
            to_f32(q.x, "sensor_to_world.rotation.x")?,
            to_f32(q.y, "sensor_to_world.rotation.y")?,
            to_f32(q.z, "sensor_to_world.rotation.z")?,
        ],
    })
}

/// A recording frame as a `Frame` message: `sequence` is `frame.seq`, the points are packed
/// ([`pack_points`]) in the sensor frame, the pose is `sensor_to_world`, `timestamp_s` is 0
/// (recordings carry no capture time; [`MapClient::ingest`](super::MapClient::ingest)
/// stamps the send time), `max_range_m` is absent when `None` (the server's default), and
/// there is no idempotency key ([`MapClient::ingest`](super::MapClient::ingest) sets one).
#[must_use]
pub fn frame_to_proto(frame: &Frame, sensor_id: &str, max_range_m: Option<f64>) -> pb::Frame {
    pb::Frame {
        sensor_id: sensor_id.to_owned(),
        sequence: frame.seq,
        timestamp_s: 0.0,
        frame: Some(pb::frame::Frame::SensorToWorld(pose_to_proto(&frame.pose))),
        points_xyz_f32: pack_points(&frame.points_sensor),
        max_range_m,
        idempotency_key: None,
    }
}

/// A `Frame` message as a recording frame (the reverse of [`frame_to_proto`]; the sensor
/// id, timestamp and max range are dropped).
///
/// # Errors
/// [`ConvertError::WorldFrame`] for a frame with `origin_world_m`;
/// [`ConvertError::Missing`] without a pose; [`ConvertError::PointsLength`];
/// the errors of [`pose_from_proto`].
pub fn frame_from_proto(frame: &pb::Frame) -> Result<Frame, ConvertError> {
    let pose = match &frame.frame {
        Some(pb::frame::Frame::SensorToWorld(pose)) => pose_from_proto(pose)?,
        Some(pb::frame::Frame::OriginWorldM(_)) => return Err(ConvertError::WorldFrame),
        None => {
            return Err(ConvertError::Missing {
                field: "sensor_to_world",
            })
        }
    };
    Ok(Frame {
        seq: frame.sequence,
        pose,
        points_sensor: unpack_points(&frame.points_xyz_f32)?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample_frame() -> Frame {
        Frame {
            seq: 42,
            pose: Pose {
                translation_m: [1.5, -2.25, 1e-7],
                rotation_wxyz: [0.707_106_77, 0.0, 0.0, -0.707_106_77],
            },
            points_sensor: vec![
                [0.0, -0.0, 1.0],
                [f32::MAX, f32::MIN_POSITIVE, -3.5],
                [1e-40, 123_456.79, -0.1],
            ],
        }
    }

    #[test]
    fn points_round_trip_bit_for_bit() {
        let frame = sample_frame();
        let bytes = pack_points(&frame.points_sensor);
        assert_eq!(bytes.len(), frame.points_sensor.len() * BYTES_PER_POINT);
        let back = unpack_points(&bytes).expect("whole points");
        let bits =
            |v: &[[f32; 3]]| -> Vec<[u32; 3]> { v.iter().map(|p| p.map(f32::to_bits)).collect() };
        assert_eq!(bits(&back), bits(&frame.points_sensor));
    }

    #[test]
    fn packing_is_little_endian_xyz() {
        let bytes = pack_points(&[[1.0, 2.0, -0.5]]);
        let mut want = Vec::new();
        want.extend_from_slice(&1.0f32.to_le_bytes());
        want.extend_from_slice(&2.0f32.to_le_bytes());
        want.extend_from_slice(&(-0.5f32).to_le_bytes());
        assert_eq!(bytes, want);
        assert_eq!(&bytes[..4], &[0x00, 0x00, 0x80, 0x3f]);
    }

    #[test]
    fn nan_points_survive_unpacking() {
        let back = unpack_points(&pack_points(&[[f32::NAN, f32::INFINITY, 0.0]])).expect("ok");
        assert!(back[0][0].is_nan());
        assert_eq!(back[0][1], f32::INFINITY);
    }

    #[test]
    fn bad_point_lengths_are_errors() {
        assert_eq!(unpack_points(&[]), Ok(vec![]));
        for len in [1, 11, 13, 25] {
            assert_eq!(
                unpack_points(&vec![0u8; len]),
                Err(ConvertError::PointsLength { len })
            );
        }
    }

    #[test]
    fn frame_round_trip() {
        let frame = sample_frame();
        let msg = frame_to_proto(&frame, "lidar-front", Some(30.0));
        assert_eq!(msg.sensor_id, "lidar-front");
        assert_eq!(msg.sequence, 42);
        assert_eq!(msg.max_range_m, Some(30.0));
        assert_eq!(msg.points_xyz_f32.len(), 36);
        let Some(pb::frame::Frame::SensorToWorld(pose)) = &msg.frame else {
            panic!("the pose is sensor_to_world");
        };
        assert_eq!(pose.translation_m.as_ref().map(|t| t.x), Some(1.5));
        assert_eq!(frame_from_proto(&msg), Ok(frame.clone()));
        assert_eq!(frame_to_proto(&frame, "s", None).max_range_m, None);
    }

    #[test]
    fn pose_round_trip_and_errors() {
        let pose = sample_frame().pose;
        assert_eq!(pose_from_proto(&pose_to_proto(&pose)), Ok(pose));
        let mut msg = pose_to_proto(&pose);
        msg.rotation = None;
        assert_eq!(
            pose_from_proto(&msg),
            Err(ConvertError::Missing {
                field: "sensor_to_world.rotation"
            })
        );
        let mut msg = pose_to_proto(&pose);
        if let Some(t) = msg.translation_m.as_mut() {
            t.y = 1e300;
        }
        assert!(matches!(
            pose_from_proto(&msg),
            Err(ConvertError::NotFiniteF32 {
                field: "sensor_to_world.translation_m.y",
                ..
            })
        ));
    }

    #[test]
    fn world_frame_and_missing_pose_are_errors() {
        let mut msg = frame_to_proto(&sample_frame(), "s", None);
        msg.frame = Some(pb::frame::Frame::OriginWorldM(vec3_to_proto([0.0; 3])));
        assert_eq!(frame_from_proto(&msg), Err(ConvertError::WorldFrame));
        msg.frame = None;
        assert!(matches!(
            frame_from_proto(&msg),
            Err(ConvertError::Missing { .. })
        ));
    }

    #[test]
    fn format_from_extension() {
        let f = |p: &str| MapFormat::from_path(Path::new(p));
        assert_eq!(f("map.bt"), Some(MapFormat::Bt));
        assert_eq!(f("/tmp/x/map.OT"), Some(MapFormat::Ot));
        assert_eq!(f("dir.bt/map.Bt"), Some(MapFormat::Bt));
        assert_eq!(f("map.bt.gz"), None);
        assert_eq!(f("map"), None);
        assert_eq!(f(".bt"), None);
        assert_eq!(f("map.txt"), None);
        assert_eq!(MapFormat::Ot.extension(), "ot");
    }

    #[test]
    fn enums_round_trip_and_reject_unspecified() {
        for o in [Occupancy::Free, Occupancy::Occupied, Occupancy::Unknown] {
            assert_eq!(Occupancy::from_proto(o.to_proto() as i32, "s"), Ok(o));
        }
        for v in [0, 4, -1] {
            assert_eq!(
                Occupancy::from_proto(v, "states"),
                Err(ConvertError::UnknownEnum {
                    field: "states",
                    value: v
                })
            );
        }
        for m in [MapFormat::Bt, MapFormat::Ot] {
            assert_eq!(MapFormat::from_proto(m.to_proto() as i32, "f"), Ok(m));
        }
        assert!(MapFormat::from_proto(0, "f").is_err());
        assert_eq!(Occupancy::Occupied.to_string(), "occupied");
    }
}
