//! Canopy's client library: [`MapClient`], a typed async client for the `canopy.v1` mapping
//! and planning services, the [`recording`] readers that feed it, [`render`]ed pictures
//! of maps and plans, and [`nav_map`] files (ROS `map_server`'s PGM and YAML) of 2-D grids.
//! It links no map engine, unless the opt-in feature `mirror` adds `mirror::MapMirror`, a
//! local copy of a box of the map kept current by the server.
//!
//! ```no_run
//! use canopy_client::{recording, IngestOptions, MapClient, Occupancy};
//!
//! # async fn demo() -> Result<(), Box<dyn std::error::Error>> {
//! let client = MapClient::connect("http://127.0.0.1:50051").await?;
//! let frames = recording::open("scans.graph".as_ref())?;
//! let summary = client.ingest(frames, &IngestOptions::default(), |_ack| {}).await?;
//! println!("{} frames, {:.0} points/s", summary.frames, summary.points_per_s());
//! let state = client.query_box([0.0, 0.0, 0.0], [1.0, 1.0, 1.0]).await?;
//! assert!(matches!(state, Occupancy::Free | Occupancy::Occupied | Occupancy::Unknown));
//! # Ok(())
//! # }
//! ```
//!
//! The [`recording`] readers stream recorded LiDAR scans as [`recording::Frame`]s (sensor
//! pose plus points in the sensor frame) from four layouts:
//!
//! - OctoMap scan graphs (`*.graph`), bit-compatible with OctoMap's `ScanGraph::readBinary`;
//! - KITTI odometry folders (`velodyne/NNNNNN.bin` + `poses.txt`);
//! - folders of PCD files (`*.pcd` + `poses.txt`; ascii, binary and binary_compressed);
//! - ROS 2 bags (rosbag2 folders, `.mcap` and `.db3` files: `sensor_msgs/msg/PointCloud2`
//!   posed through `/tf`), with the `rosbag` feature (on with `cli`, the default).
//!
//! [`recording::open`] detects the layout. Frames are read one at a time, every error names
//! the file and the byte offset or line at fault, and no input makes a reader panic.
//!
//! # Example
//!
//! Write a one-scan graph to memory and read it back; `recording::open(path)` works the same
//! on a file or folder.
//!
//! ```
//! use canopy_client::recording::{write_graph, Frame, GraphReader, Pose};
//!
//! let scan = Frame {
//!     seq: 0,
//!     pose: Pose { translation_m: [1.0, 2.0, 0.5], rotation_wxyz: [1.0, 0.0, 0.0, 0.0] },
//!     points_sensor: vec![[10.0, 0.0, 0.0], [0.0, -3.5, 1.25]],
//! };
//! let mut bytes = Vec::new();
//! write_graph(&mut bytes, std::slice::from_ref(&scan))?;
//!
//! let mut reader = GraphReader::new(bytes.as_slice())?;
//! assert_eq!(reader.len_hint(), Some(1));
//! let frame = reader.next().expect("one frame")?;
//! assert_eq!(frame, scan);
//! assert_eq!(frame.origin_world(), [1.0, 2.0, 0.5]);
//! assert_eq!(frame.points_world(), vec![[11.0, 2.0, 0.5], [1.0, -1.5, 1.75]]);
//! assert!(reader.next().is_none());
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod load;
pub mod map_client;
#[cfg(feature = "mirror")]
pub mod mirror;
pub mod nav_map;
pub mod recording;
pub mod render;

pub use map_client::{
    error_chain, Ack, BearerToken, BezierSegment, ClientError, ConnectOptions, IngestOptions,
    IngestSession, IngestSummary, KinematicState, Leaf, LeafFilter, LeafStates, MapClient,
    MapFormat, MapInfo, Objective, Occupancy, PlanReply, PlanRequest, PlanStatistics, PlanStatus,
    Ray, RayResult, TrajectorySample, UnknownSpace, Versioned, VoxelState,
};
