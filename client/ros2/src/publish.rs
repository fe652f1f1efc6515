//! The map out: `octomap_binary`, `octomap_full`, `projected_map` and
//! `occupied_cells_vis_array`, latched (reliable, transient local, the last one kept), each
//! published when the map's version has changed since its last publication and someone
//! subscribes, at most once a `publish_rate` period.
//!
//! - `octomap_binary` / `octomap_full`: the server's `.bt` / `.ot` export, its text header
//!   cut off (the message's `id` and `resolution` carry it), as octomap_server's
//!   `binaryMapToMsg` / `fullMapToMsg` fill `data`.
//! - `projected_map`: `ProjectMap` of the band `[occupancy_min_z, occupancy_max_z]`, the
//!   grid `canopy project` writes.
//! - `occupied_cells_vis_array`: one `CUBE_LIST` marker per tree depth (id = depth, as
//!   octomap_server numbers them), the centres of the occupied leaves of that size whose
//!   centre lies in the band; depths without cells get a DELETE.
//!
//! **A map too big for one message.** The export and the grid are single gRPC replies,
//! limited by the server's message size (64 MiB by default): a map over it is not
//! published on that topic (a warning names the topic and the server's error, and
//! `canopy_ros2_maps_not_published_total` counts it) while the other topics go on. The
//! markers carry at most `max_markers` cells: past that the first ones in the server's
//! order are sent, with a warning.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::SystemTime;

use anyhow::{bail, Context as _, Result};
use canopy_client::recording::rosbag::{Header, Time, Vector3};
use canopy_client::{LeafFilter, MapClient, MapFormat};
use ros2_client::{Node, Publisher};
use tracing::warn;

use crate::metrics::Metrics;
use crate::msgs::{
    ColorRgba, CompressedImage, MapMetaData, Marker, MarkerArray, MeshFile, OccupancyGrid, Octomap,
    Pose, RosDuration, ADD, CUBE_LIST, DELETE,
};
use crate::params::Params;

/// The four map publishers.
pub(crate) struct MapTopics {
    pub(crate) binary: Publisher<Octomap>,
    pub(crate) full: Publisher<Octomap>,
    pub(crate) grid: Publisher<OccupancyGrid>,
    pub(crate) markers: Publisher<MarkerArray>,
}

impl std::fmt::Debug for MapTopics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MapTopics").finish_non_exhaustive()
    }
}

/// `now` as a ROS time.
pub(crate) fn ros_now() -> Time {
    let d = SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .unwrap_or_default();
    Time {
        sec: i32::try_from(d.as_secs()).unwrap_or(i32::MAX),
        nanosec: d.subsec_nanos(),
    }
}

/// A `.bt` or `.ot` file's id, resolution and tree data (what follows its `data` line).
///
/// # Errors
/// A header without `id`, `res` or `data`, naming what is missing.
pub(crate) fn tree_data(file: &[u8]) -> Result<(String, f64, &[u8])> {
    let mut rest = file;
    let (mut id, mut res) = (None, None);
    loop {
        let Some(end) = rest.iter().position(|&b| b == b'\n') else {
            bail!("the map file's header has no `data` line");
        };
        let line = String::from_utf8_lossy(rest.get(..end).unwrap_or_default());
        let line = line.trim();
        rest = rest.get(end + 1..).unwrap_or_default();
        if line == "data" {
            break;
        }
        if let Some(v) = line.strip_prefix("id ") {
            id = Some(v.trim().to_owned());
        } else if let Some(v) = line.strip_prefix("res ") {
            res = v.trim().parse::<f64>().ok();
        }
    }
    match (id, res) {
        (Some(id), Some(res)) => Ok((id, res, rest)),
        _ => bail!("the map file's header lacks its id or res line"),
    }
}

fn header(frame_id: &str) -> Header {
    Header {
        stamp: ros_now(),
        frame_id: frame_id.to_owned(),
    }
}

async fn octomap(client: &MapClient, format: MapFormat, frame_id: &str) -> Result<Octomap> {
    let file = client.export(format).await.context("ExportMap")?;
    let (id, resolution, data) = tree_data(&file)?;
    Ok(Octomap {
        header: header(frame_id),
        binary: format == MapFormat::Bt,
        id,
        resolution,
        data: data.to_vec(),
    })
}

async fn grid(client: &MapClient, params: &Params) -> Result<OccupancyGrid> {
    let g = client
        .project(params.occupancy_min_z, params.occupancy_max_z)
        .await
        .context("ProjectMap")?
        .value;
    #[allow(clippy::cast_possible_truncation)]
    Ok(OccupancyGrid {
        header: header(&params.frame_id),
        info: MapMetaData {
            map_load_time: ros_now(),
            resolution: g.resolution_m as f32,
            width: u32::try_from(g.width).context("grid width")?,
            height: u32::try_from(g.height).context("grid height")?,
            origin: Pose {
                position: Vector3 {
                    x: g.origin_m[0],
                    y: g.origin_m[1],
                    z: 0.0,
                },
                ..Pose::IDENTITY
            },
        },
        data: g.cells.iter().map(|&c| c.to_ne_bytes()[0]).collect(),
    })
}

fn marker(frame_id: &str, depth: usize, size_m: f64, points: Vec<Vector3>) -> Marker {
    let header = header(frame_id);
    Marker {
        header: header.clone(),
        ns: "map".to_owned(),
        id: i32::try_from(depth).unwrap_or(i32::MAX),
        type_: CUBE_LIST,
        action: if points.is_empty() { DELETE } else { ADD },
        pose: Pose::IDENTITY,
        scale: Vector3 {
            x: size_m,
            y: size_m,
            z: size_m,
        },
        // octomap_server's default colour (blue), opaque.
        color: ColorRgba {
            r: 0.0,
            g: 0.0,
            b: 1.0,
            a: 1.0,
        },
        lifetime: RosDuration { sec: 0, nanosec: 0 },
        frame_locked: false,
        points,
        colors: Vec::new(),
        texture_resource: String::new(),
        texture: CompressedImage {
            header,
            format: String::new(),
            data: Vec::new(),
        },
        uv_coordinates: Vec::new(),
        text: String::new(),
        mesh_resource: String::new(),
        mesh_file: MeshFile {
            filename: String::new(),
            data: Vec::new(),
        },
        mesh_use_embedded_materials: false,
    }
}

async fn markers(client: &MapClient, params: &Params) -> Result<MarkerArray> {
    let info = client.info().await.context("GetMapInfo")?;
    let depths = info.tree_depth as usize + 1;
    let mut by_depth: Vec<(f64, Vec<Vector3>)> = vec![(0.0, Vec::new()); depths];
    for (d, entry) in by_depth.iter_mut().enumerate() {
        let shift = u32::try_from(info.tree_depth as usize - d).unwrap_or(0);
        entry.0 = info.resolution_m * f64::from(1u32 << shift.min(31));
    }
    if let Some(bounds) = info.bounds_world_m {
        let leaves = client
            .stream_leaves(bounds, LeafFilter::default())
            .await
            .context("StreamLeaves")?;
        let mut kept = 0usize;
        for leaf in &leaves {
            let half = leaf.size_m / 2.0;
            let c = leaf.min_world_m.map(|m| m + half);
            if c[2] < params.occupancy_min_z || c[2] > params.occupancy_max_z {
                continue;
            }
            if kept == params.max_markers {
                warn!(
                    "occupied_cells_vis_array: {} occupied leaves, only the first {} are sent \
                     (parameter max_markers)",
                    leaves.len(),
                    params.max_markers
                );
                break;
            }
            if let Some(entry) = by_depth.get_mut(leaf.depth as usize) {
                entry.0 = leaf.size_m;
                entry.1.push(Vector3 {
                    x: c[0],
                    y: c[1],
                    z: c[2],
                });
                kept += 1;
            }
        }
    }
    Ok(MarkerArray {
        markers: by_depth
            .into_iter()
            .enumerate()
            .map(|(d, (size, points))| marker(&params.frame_id, d, size, points))
            .collect(),
    })
}

/// Which topic, for the bookkeeping.
#[derive(Debug, Clone, Copy)]
enum Topic {
    Binary,
    Full,
    Grid,
    Markers,
}

impl Topic {
    const ALL: [Topic; 4] = [Topic::Binary, Topic::Full, Topic::Grid, Topic::Markers];

    fn name(self) -> &'static str {
        match self {
            Topic::Binary => "octomap_binary",
            Topic::Full => "octomap_full",
            Topic::Grid => "projected_map",
            Topic::Markers => "occupied_cells_vis_array",
        }
    }
}

/// Makes and publishes one topic's message.
async fn publish(
    topic: Topic,
    topics: &MapTopics,
    client: &MapClient,
    params: &Params,
) -> Result<()> {
    let sent = match topic {
        Topic::Binary => topics
            .binary
            .async_publish(octomap(client, MapFormat::Bt, &params.frame_id).await?)
            .await
            .map_err(|e| e.to_string()),
        Topic::Full => topics
            .full
            .async_publish(octomap(client, MapFormat::Ot, &params.frame_id).await?)
            .await
            .map_err(|e| e.to_string()),
        Topic::Grid => topics
            .grid
            .async_publish(grid(client, params).await?)
            .await
            .map_err(|e| e.to_string()),
        Topic::Markers => topics
            .markers
            .async_publish(markers(client, params).await?)
            .await
            .map_err(|e| e.to_string()),
    };
    sent.map_err(|e| anyhow::anyhow!("DDS write: {e}"))
}

fn subscribers(topic: Topic, topics: &MapTopics, node: &Node) -> usize {
    match topic {
        Topic::Binary => topics.binary.get_subscription_count(node),
        Topic::Full => topics.full.get_subscription_count(node),
        Topic::Grid => topics.grid.get_subscription_count(node),
        Topic::Markers => topics.markers.get_subscription_count(node),
    }
}

/// Publishes each topic whose last publication is older than the map, once a period, for
/// as long as the node runs.
pub(crate) async fn run(
    node: Arc<Node>,
    topics: MapTopics,
    client: MapClient,
    params: Params,
    metrics: Arc<Metrics>,
) {
    let mut published: [Option<u64>; 4] = [None; 4];
    let mut tick = tokio::time::interval(params.publish_period);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tick.tick().await;
        // Constant time on the server (the map version is exact; the sizes may lag).
        let version = match client.info_counted().await {
            Ok(info) => info.map_version,
            Err(e) => {
                warn!("map topics: GetMapInfo failed: {e}");
                continue;
            }
        };
        for (i, topic) in Topic::ALL.into_iter().enumerate() {
            if published[i] == Some(version) || subscribers(topic, &topics, &node) == 0 {
                continue;
            }
            match publish(topic, &topics, &client, &params).await {
                Ok(()) => {
                    metrics.maps_published.fetch_add(1, Ordering::Relaxed);
                }
                Err(e) => {
                    warn!(
                        "{}: map version {version} not published: {e:#}",
                        topic.name()
                    );
                    metrics.maps_not_published.fetch_add(1, Ordering::Relaxed);
                }
            }
            // Not tried again until the map changes.
            published[i] = Some(version);
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn the_file_header_is_cut_off() {
        let file = b"# Octomap OcTree binary file\n# comment\nid OcTree\nsize 3\nres 0.1\ndata\n\x01\n\x02";
        let (id, res, data) = tree_data(file).unwrap();
        assert_eq!(
            (id.as_str(), res, data),
            ("OcTree", 0.1, &b"\x01\n\x02"[..])
        );
        assert!(tree_data(b"id OcTree\nres 0.1\n").is_err());
        assert!(tree_data(b"id OcTree\ndata\n").is_err());
    }
}
