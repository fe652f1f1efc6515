//! `ClearBox` and `ProjectMap`: octomap_server's `clear_bbx` and `projected_map`.

use std::fmt;
use std::str::FromStr;

use canopy_proto::v1 as pb;

use super::{box_to_proto, ClientError, MapClient, Result, Versioned};

/// What [`MapClient::clear_box`] makes of the voxels of its box.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ClearTo {
    /// Known and free (at the clamping minimum log-odds), whether known before or not, so
    /// that [`MapClient::query_box`] of the box answers free afterwards. octomap_server's
    /// `clear_bbx` touches only voxels already known.
    Free,
    /// Unknown, as if never observed.
    Unknown,
}

impl ClearTo {
    /// The wire value.
    #[must_use]
    pub fn to_proto(self) -> pb::ClearMode {
        match self {
            ClearTo::Free => pb::ClearMode::Free,
            ClearTo::Unknown => pb::ClearMode::Unknown,
        }
    }
}

impl FromStr for ClearTo {
    type Err = String;
    /// `free` or `unknown`.
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "free" => Ok(ClearTo::Free),
            "unknown" => Ok(ClearTo::Unknown),
            other => Err(format!("{other:?}: use free or unknown")),
        }
    }
}

impl fmt::Display for ClearTo {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            ClearTo::Free => "free",
            ClearTo::Unknown => "unknown",
        })
    }
}

/// A cell of an [`OccupancyGrid`] that an occupied leaf covers.
pub const GRID_OCCUPIED: i8 = 100;
/// A cell that only free leaves cover.
pub const GRID_FREE: i8 = 0;
/// A cell that nothing known covers.
pub const GRID_UNKNOWN: i8 = -1;

/// A 2-D occupancy grid, as ROS `nav_msgs/OccupancyGrid` holds it ([`MapClient::project`]).
#[derive(Debug, Clone, PartialEq)]
pub struct OccupancyGrid {
    /// Cells per row (along x) and rows (along y).
    pub width: usize,
    pub height: usize,
    /// Cell edge, metres.
    pub resolution_m: f64,
    /// World x and y of the lower-left corner of cell (0, 0), metres.
    pub origin_m: [f64; 2],
    /// [`GRID_OCCUPIED`], [`GRID_FREE`] or [`GRID_UNKNOWN`], row-major from the bottom row
    /// (lowest y), each row from the lowest x.
    pub cells: Vec<i8>,
}

impl OccupancyGrid {
    /// The cell `x` cells right of and `y` rows above the lower-left one; `None` outside.
    #[must_use]
    pub fn cell(&self, x: usize, y: usize) -> Option<i8> {
        if x >= self.width {
            return None;
        }
        self.cells
            .get(y.checked_mul(self.width)?.checked_add(x)?)
            .copied()
    }

    /// A grid from the wire, checked: as many cells as `width * height`, each -1, 0 or 100,
    /// and a positive finite resolution.
    ///
    /// # Errors
    /// [`ClientError::BadResponse`] naming what is wrong.
    pub fn from_proto(r: pb::ProjectMapResponse) -> Result<Versioned<OccupancyGrid>> {
        const RPC: &str = "ProjectMap";
        let pb::ProjectMapResponse {
            width,
            height,
            resolution_m,
            origin_x_m,
            origin_y_m,
            cells,
            map_version,
        } = r;
        let (width, height) = (width as usize, height as usize);
        if width.checked_mul(height) != Some(cells.len()) {
            return Err(ClientError::bad_response(
                RPC,
                format!("{} cells for a grid of {width} by {height}", cells.len()),
            ));
        }
        let positive = resolution_m.is_finite() && resolution_m > 0.0;
        if !positive && !cells.is_empty() {
            return Err(ClientError::bad_response(
                RPC,
                format!("resolution_m {resolution_m} is not positive and finite"),
            ));
        }
        let cells: Vec<i8> = cells.into_iter().map(|b| b as i8).collect();
        if let Some(i) = cells
            .iter()
            .position(|c| ![GRID_OCCUPIED, GRID_FREE, GRID_UNKNOWN].contains(c))
        {
            return Err(ClientError::bad_response(
                RPC,
                format!("cells[{i}] is {}, not -1, 0 or 100", cells[i]),
            ));
        }
        Ok(Versioned {
            value: OccupancyGrid {
                width,
                height,
                resolution_m,
                origin_m: [origin_x_m, origin_y_m],
                cells,
            },
            map_version,
        })
    }
}

impl MapClient {
    /// Makes every voxel of the box `[min_world_m, max_world_m]` (those
    /// [`MapClient::query_box`] takes) free or unknown, as one change of the map; returns
    /// the number of voxels the box selects, with the map version after the clear (which
    /// raises the read floor, so that this client's reads see it). Resent to the next
    /// server on failover like any write: clearing twice leaves the same map.
    ///
    /// # Errors
    /// [`ClientError::Rpc`]: `InvalidArgument` naming the field for a non-finite or
    /// inverted box, or a box of more than 2^30 voxels.
    pub async fn clear_box(
        &self,
        min_world_m: [f64; 3],
        max_world_m: [f64; 3],
        to: ClearTo,
    ) -> Result<Versioned<u64>> {
        const RPC: &str = "ClearBox";
        let request = pb::ClearBoxRequest {
            r#box: Some(box_to_proto(min_world_m, max_world_m)),
            mode: to.to_proto() as i32,
        };
        let response = self
            .failover(RPC, |server| {
                let mut map = server.map.clone();
                async move { map.clear_box(request).await }
            })
            .await?
            .into_inner();
        self.raise_read_floor(response.map_version);
        Ok(Versioned {
            value: response.voxels,
            map_version: response.map_version,
        })
    }

    /// The 2-D occupancy grid of the height band `[min_z_m, max_z_m]` (world metres), as
    /// octomap_server's `projected_map`: a cell is occupied if an occupied leaf overlapping
    /// the band covers it, else free if a free one does, else unknown. The grid spans the
    /// x-y bounds of the map's known space; an empty map gives an empty grid.
    ///
    /// # Errors
    /// [`ClientError::Rpc`]: `InvalidArgument` naming `min_z_m` or `max_z_m` for a
    /// non-finite or inverted band, `ResourceExhausted` for a grid over the message limit;
    /// [`ClientError::BadResponse`] as [`OccupancyGrid::from_proto`].
    pub async fn project(&self, min_z_m: f64, max_z_m: f64) -> Result<Versioned<OccupancyGrid>> {
        const RPC: &str = "ProjectMap";
        let request = pb::ProjectMapRequest {
            min_z_m,
            max_z_m,
            min_map_version: self.read_floor(),
        };
        let response = self
            .failover(RPC, |server| {
                let mut map = server.map.clone();
                async move { map.project_map(request).await }
            })
            .await?
            .into_inner();
        OccupancyGrid::from_proto(response)
    }
}
