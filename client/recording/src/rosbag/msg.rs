//! The ROS 2 messages a bag recording (and a live node) needs, as serde types decoded from
//! CDR by `cdr-encoding` (or by a DDS library's deserializer).
//!
//! Each struct lists the message's fields in definition order (Humble), up to the last one
//! this reader uses: CDR is not self-describing, and the decoder stops after that field, so
//! `nav_msgs/msg/Odometry`'s covariances and twist are never read.

use byteorder::{BigEndian, LittleEndian};
use serde::{Deserialize, Serialize};

/// `builtin_interfaces/msg/Time`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    /// Nanoseconds since the epoch (negative seconds are allowed, as ROS allows them).
    #[must_use]
    pub fn as_nanos(self) -> i64 {
        i64::from(self.sec) * 1_000_000_000 + i64::from(self.nanosec)
    }
}

/// `std_msgs/msg/Header`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

/// `sensor_msgs/msg/PointField`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[cfg_attr(test, derive(serde::Serialize))]
pub(crate) struct PointField {
    pub(crate) name: String,
    pub(crate) offset: u32,
    pub(crate) datatype: u8,
    pub(crate) count: u32,
}

/// `sensor_msgs/msg/PointCloud2`, its data borrowed from the message bytes.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[cfg_attr(test, derive(serde::Serialize))]
pub(crate) struct PointCloud2<'a> {
    pub(crate) header: Header,
    pub(crate) height: u32,
    pub(crate) width: u32,
    pub(crate) fields: Vec<PointField>,
    pub(crate) is_bigendian: bool,
    pub(crate) point_step: u32,
    pub(crate) row_step: u32,
    #[serde(borrow)]
    pub(crate) data: &'a [u8],
    pub(crate) is_dense: bool,
}

/// `geometry_msgs/msg/Vector3` and `geometry_msgs/msg/Point` (the same layout).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// `geometry_msgs/msg/Quaternion`: (x, y, z, w), as ROS orders it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

/// `geometry_msgs/msg/Transform` and, with the same layout, `geometry_msgs/msg/Pose`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Transform {
    pub translation: Vector3,
    pub rotation: Quaternion,
}

/// `geometry_msgs/msg/TransformStamped`: `transform` maps `child_frame_id` coordinates into
/// `header.frame_id` (the parent).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TransformStamped {
    pub header: Header,
    pub child_frame_id: String,
    pub transform: Transform,
}

/// `tf2_msgs/msg/TFMessage`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TfMessage {
    pub transforms: Vec<TransformStamped>,
}

/// `nav_msgs/msg/Odometry` up to `pose.pose` (the covariance and the twist follow, unread).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[cfg_attr(test, derive(serde::Serialize))]
pub(crate) struct Odometry {
    pub(crate) header: Header,
    pub(crate) child_frame_id: String,
    pub(crate) pose: Transform,
}

/// The ROS 2 type names this reader decodes.
pub(crate) const POINT_CLOUD2: &str = "sensor_msgs/msg/PointCloud2";
pub(crate) const TF_MESSAGE: &str = "tf2_msgs/msg/TFMessage";
pub(crate) const ODOMETRY: &str = "nav_msgs/msg/Odometry";

/// Decodes one serialized ROS 2 message: the 4-byte encapsulation header (representation
/// `CDR_BE` = 0x0000 or `CDR_LE` = 0x0001, two option bytes), then the CDR body in that byte
/// order, aligned from the body's first byte. Trailing bytes (fields past the last one `T`
/// lists, or padding) are ignored.
///
/// # Errors
/// A sentence saying what is wrong: a short buffer, another representation (XCDR2, PL_CDR),
/// or the CDR decoder's error.
pub(crate) fn decode<'a, T: Deserialize<'a>>(bytes: &'a [u8]) -> Result<T, String> {
    let Some((header, body)) = bytes.split_first_chunk::<4>() else {
        return Err(format!(
            "{} bytes: too short for the 4-byte CDR encapsulation header",
            bytes.len()
        ));
    };
    let result = match [header[0], header[1]] {
        [0, 0] => cdr_encoding::from_bytes::<T, BigEndian>(body),
        [0, 1] => cdr_encoding::from_bytes::<T, LittleEndian>(body),
        [a, b] => {
            return Err(format!(
                "CDR encapsulation 0x{a:02x}{b:02x} is not plain CDR (0x0000 big-endian or \
                 0x0001 little-endian)"
            ))
        }
    };
    result
        .map(|(value, _consumed)| value)
        .map_err(|e| format!("CDR: {e}"))
}

/// Serializes a message as ROS 2 does (little-endian `CDR_LE` header, then the body), for
/// the tests' own bags.
#[cfg(test)]
pub(crate) fn encode<T: serde::Serialize>(value: &T, big_endian: bool) -> Vec<u8> {
    let (header, body) = if big_endian {
        ([0u8, 0, 0, 0], cdr_encoding::to_vec::<T, BigEndian>(value))
    } else {
        (
            [0u8, 1, 0, 0],
            cdr_encoding::to_vec::<T, LittleEndian>(value),
        )
    };
    let mut out = header.to_vec();
    out.extend(body.unwrap_or_default());
    out
}
