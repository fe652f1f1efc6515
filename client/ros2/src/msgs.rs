//! The ROS 2 messages and services the node publishes and serves, as serde types in field
//! order (Humble and later), serialized to CDR by `ros2-client`. The inbound ones
//! (`PointCloud2`, `TFMessage`) are the bag reader's, from `canopy-recording`.

use canopy_recording::rosbag::{Header, Quaternion, Vector3};
use ros2_client::Message;
use serde::{Deserialize, Serialize};

/// `octomap_msgs/msg/Octomap`: `data` is the tree data of a `.bt` (`binary`) or `.ot` file,
/// after the file's text header, as OctoMap's `writeBinaryData` / `writeData` give it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct Octomap {
    pub(crate) header: Header,
    pub(crate) binary: bool,
    pub(crate) id: String,
    pub(crate) resolution: f64,
    #[serde(with = "serde_bytes")]
    pub(crate) data: Vec<u8>,
}
impl Message for Octomap {}

/// `geometry_msgs/msg/Pose`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub(crate) struct Pose {
    pub(crate) position: Vector3,
    pub(crate) orientation: Quaternion,
}

impl Pose {
    pub(crate) const IDENTITY: Pose = Pose {
        position: Vector3 {
            x: 0.0,
            y: 0.0,
            z: 0.0,
        },
        orientation: Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        },
    };
}

/// `nav_msgs/msg/MapMetaData`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct MapMetaData {
    pub(crate) map_load_time: canopy_recording::rosbag::Time,
    pub(crate) resolution: f32,
    pub(crate) width: u32,
    pub(crate) height: u32,
    pub(crate) origin: Pose,
}

/// `nav_msgs/msg/OccupancyGrid`: row-major from the lowest y, -1 unknown, 0 free, 100
/// occupied.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct OccupancyGrid {
    pub(crate) header: Header,
    pub(crate) info: MapMetaData,
    #[serde(with = "serde_bytes")]
    pub(crate) data: Vec<u8>,
}
impl Message for OccupancyGrid {}

/// `std_msgs/msg/ColorRGBA`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub(crate) struct ColorRgba {
    pub(crate) r: f32,
    pub(crate) g: f32,
    pub(crate) b: f32,
    pub(crate) a: f32,
}

/// `builtin_interfaces/msg/Duration`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub(crate) struct RosDuration {
    pub(crate) sec: i32,
    pub(crate) nanosec: u32,
}

/// `sensor_msgs/msg/CompressedImage`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct CompressedImage {
    pub(crate) header: Header,
    pub(crate) format: String,
    #[serde(with = "serde_bytes")]
    pub(crate) data: Vec<u8>,
}

/// `visualization_msgs/msg/UVCoordinate`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub(crate) struct UvCoordinate {
    pub(crate) u: f32,
    pub(crate) v: f32,
}

/// `visualization_msgs/msg/MeshFile`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct MeshFile {
    pub(crate) filename: String,
    #[serde(with = "serde_bytes")]
    pub(crate) data: Vec<u8>,
}

/// `visualization_msgs/msg/Marker` (Humble's fields, textures and mesh files included).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct Marker {
    pub(crate) header: Header,
    pub(crate) ns: String,
    pub(crate) id: i32,
    pub(crate) type_: i32,
    pub(crate) action: i32,
    pub(crate) pose: Pose,
    pub(crate) scale: Vector3,
    pub(crate) color: ColorRgba,
    pub(crate) lifetime: RosDuration,
    pub(crate) frame_locked: bool,
    pub(crate) points: Vec<Vector3>,
    pub(crate) colors: Vec<ColorRgba>,
    pub(crate) texture_resource: String,
    pub(crate) texture: CompressedImage,
    pub(crate) uv_coordinates: Vec<UvCoordinate>,
    pub(crate) text: String,
    pub(crate) mesh_resource: String,
    pub(crate) mesh_file: MeshFile,
    pub(crate) mesh_use_embedded_materials: bool,
}

/// `Marker.type` CUBE_LIST.
pub(crate) const CUBE_LIST: i32 = 6;
/// `Marker.action` ADD (and MODIFY).
pub(crate) const ADD: i32 = 0;
/// `Marker.action` DELETE.
pub(crate) const DELETE: i32 = 2;

/// `visualization_msgs/msg/MarkerArray`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct MarkerArray {
    pub(crate) markers: Vec<Marker>,
}
impl Message for MarkerArray {}

/// `octomap_msgs/srv/BoundingBoxQuery` request: the box's corners in the map frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct BoundingBoxQueryRequest {
    pub(crate) min: Vector3,
    pub(crate) max: Vector3,
}
impl Message for BoundingBoxQueryRequest {}

/// An empty ROS 2 message (a service's empty request or response) on the wire: IDL gives
/// it one placeholder byte.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub(crate) struct Empty {
    pub(crate) structure_needs_at_least_one_member: u8,
}
impl Message for Empty {}
