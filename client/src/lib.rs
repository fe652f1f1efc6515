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
//! [`recording`] is the crate `canopy-recording` (the readers of OctoMap `.graph` files,
//! KITTI and PCD folders and ROS 2 bags), re-exported so that a client needs one
//! dependency; ROS 2 bags come with the feature `rosbag` (on with `cli`, the default).

pub mod load;
pub mod map_client;
#[cfg(feature = "mirror")]
pub mod mirror;
pub mod nav_map;
/// The recording readers: the crate `canopy-recording`.
pub use canopy_recording as recording;
pub mod render;

pub use map_client::{
    error_chain, Ack, BearerToken, BezierSegment, ClientError, ConnectOptions, IngestOptions,
    IngestSession, IngestSummary, KinematicState, Leaf, LeafFilter, LeafStates, MapClient,
    MapFormat, MapInfo, Objective, Occupancy, PlanReply, PlanRequest, PlanStatistics, PlanStatus,
    Ray, RayResult, TrajectorySample, UnknownSpace, Versioned, VoxelState,
};
