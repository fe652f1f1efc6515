//! [`MapMirror`]: a local copy of a box of the server's map, kept current by
//! `SubscribeChanges` (feature `mirror`, which links the engine, `canopy-engine`).
//!
//! The mirror holds an engine [`OccupancyMap`] of the bricks (8×8×8 voxels) that overlap its
//! box, with exactly the server's voxel values (f32 log-odds bits, known or unknown) at the
//! map version it reports ([`MapMirror::version`]); outside those bricks it knows nothing.
//! Queries ([`MapMirror::query_box`], [`MapMirror::logodds_at`], anything through
//! [`MapMirror::with_map`], the planner through [`MapMirror::plan`]) are answered locally,
//! under a read lock, in about a microsecond instead of a round trip.
//!
//! A background task applies the stream: the messages of one version are gathered and
//! applied at once, so a reader never sees half a version; a full state (at the start,
//! after a reset, an import, a box clear, or a resync) is built aside and swapped in. When
//! the stream ends (the server restarts, the mirror fell behind and got `ABORTED`, the
//! connection broke), the task subscribes again with the full state, waiting 50 ms and
//! doubling up to 2 s between failed tries, so the mirror converges again on its own;
//! [`MapMirror::resyncs`] counts those, [`MapMirror::last_error`] says why.
//!
//! ```no_run
//! use canopy_client::{mirror::MapMirror, MapClient};
//! # async fn demo() -> Result<(), Box<dyn std::error::Error>> {
//! let client = MapClient::connect("http://127.0.0.1:50051").await?;
//! let mirror = MapMirror::start(&client, [-20.0, -20.0, -3.0], [20.0, 20.0, 3.0]).await?;
//! let state = mirror.query_box([1.0, 1.0, 0.0], [1.5, 1.5, 0.5])?;
//! println!("{state:?} at map version {}", mirror.version());
//! # Ok(())
//! # }
//! ```

use std::sync::{Arc, Mutex, PoisonError, RwLock};
use std::time::Duration;

use canopy_engine::map::{BoxState, BrickContent, BrickCoord, MapError, OccupancyMap, SensorModel};
use canopy_engine::plan::{Plan, PlanFailure, PlanRequest};
use canopy_proto::v1 as pb;
use pb::subscribe_changes_request::Start;
use tokio::sync::watch;
use tonic::Streaming;

use crate::map_client::{ClientError, MapClient};

const RPC: &str = "SubscribeChanges";
const FIRST_RETRY: Duration = Duration::from_millis(50);
const LAST_RETRY: Duration = Duration::from_secs(2);

/// Errors of [`MapMirror`].
#[derive(Debug, thiserror::Error)]
pub enum MirrorError {
    /// Subscribing failed, or the stream broke the API's contract.
    #[error(transparent)]
    Client(#[from] ClientError),
    /// A query the engine refused (a NaN coordinate, an inverted box).
    #[error(transparent)]
    Map(#[from] MapError),
    /// [`MapMirror::wait_for_version`] gave up.
    #[error("the mirror holds map version {held}, not yet {wanted}, after waiting {waited:?}")]
    Timeout {
        /// The version waited for.
        wanted: u64,
        /// The version held.
        held: u64,
        /// How long was waited.
        waited: Duration,
    },
}

/// What the mirror holds.
#[derive(Debug)]
struct Held {
    map: OccupancyMap,
    version: u64,
}

#[derive(Debug)]
struct Shared {
    held: RwLock<Held>,
    /// The version held, published after each applied version.
    version: watch::Sender<u64>,
    resyncs: Mutex<(u64, Option<String>)>,
}

/// A local copy of a box of the server's map (see the module docs). Dropping it stops
/// its task.
#[derive(Debug)]
pub struct MapMirror {
    shared: Arc<Shared>,
    task: tokio::task::JoinHandle<()>,
}

impl Drop for MapMirror {
    fn drop(&mut self) {
        self.task.abort();
    }
}

impl MapMirror {
    /// Subscribes to the changes of the box `[min_world_m, max_world_m]` (full state first)
    /// and returns once the full state is applied.
    ///
    /// # Errors
    /// [`ClientError::Rpc`] for a refused subscription (`InvalidArgument` naming the field
    /// for a NaN or inverted box), [`ClientError::BadResponse`] for a malformed stream.
    pub async fn start(
        client: &MapClient,
        min_world_m: [f64; 3],
        max_world_m: [f64; 3],
    ) -> Result<MapMirror, MirrorError> {
        let request = pb::SubscribeChangesRequest {
            r#box: Some(crate::map_client::box_to_proto(min_world_m, max_world_m)),
            start: Some(Start::FullState(pb::FullState {})),
            max_bricks_per_message: 0,
        };
        let mut stream = subscribe(client, &request).await?;
        let (held, first) = loop {
            let parts = next_version(&mut stream).await?;
            if let Some(fresh) = apply(None, parts)? {
                break fresh;
            }
        };
        let shared = Arc::new(Shared {
            version: watch::Sender::new(first),
            held: RwLock::new(held),
            resyncs: Mutex::new((0, None)),
        });
        let task = tokio::spawn(follow(client.clone(), request, stream, Arc::clone(&shared)));
        Ok(MapMirror { shared, task })
    }

    /// The map version the mirror holds.
    pub fn version(&self) -> u64 {
        *self.shared.version.borrow()
    }

    /// Waits until the mirror holds version `min` or later, at most `wait`; returns the
    /// version held.
    ///
    /// # Errors
    /// [`MirrorError::Timeout`] naming both versions.
    pub async fn wait_for_version(&self, min: u64, wait: Duration) -> Result<u64, MirrorError> {
        let mut rx = self.shared.version.subscribe();
        let reached = tokio::time::timeout(wait, rx.wait_for(|&v| v >= min)).await;
        match reached {
            Ok(Ok(v)) => Ok(*v),
            _ => Err(MirrorError::Timeout {
                wanted: min,
                held: self.version(),
                waited: wait,
            }),
        }
    }

    /// Runs `f` on the local map (under its read lock) with the version it is at.
    pub fn with_map<T>(&self, f: impl FnOnce(&OccupancyMap, u64) -> T) -> T {
        let held = self
            .shared
            .held
            .read()
            .unwrap_or_else(PoisonError::into_inner);
        f(&held.map, held.version)
    }

    /// The state of a box, answered locally (as the server's `QueryBoxes` would at
    /// [`Self::version`], inside the mirrored bricks).
    ///
    /// # Errors
    /// [`MirrorError::Map`] for a NaN coordinate or an inverted box.
    pub fn query_box(&self, min_m: [f64; 3], max_m: [f64; 3]) -> Result<BoxState, MirrorError> {
        self.with_map(|map, _| map.query_box(min_m, max_m))
            .map_err(Into::into)
    }

    /// The log-odds of the voxel holding a point (`None`: unknown), answered locally.
    ///
    /// # Errors
    /// [`MirrorError::Map`] for a NaN coordinate.
    pub fn logodds_at(&self, point_m: [f64; 3]) -> Result<Option<f32>, MirrorError> {
        self.with_map(|map, _| map.logodds_at(point_m))
            .map_err(Into::into)
    }

    /// Plans on the local map with the engine's planner (no call to the server).
    ///
    /// # Errors
    /// The planner's failure.
    pub fn plan(&self, request: &PlanRequest) -> Result<Plan, PlanFailure> {
        self.with_map(|map, _| canopy_engine::plan::plan(map, request))
    }

    /// How many times the mirror subscribed again (after its first subscription).
    pub fn resyncs(&self) -> u64 {
        lock(&self.shared.resyncs).0
    }

    /// Why the stream last ended, if it did.
    pub fn last_error(&self) -> Option<String> {
        lock(&self.shared.resyncs).1.clone()
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

async fn subscribe(
    client: &MapClient,
    request: &pb::SubscribeChangesRequest,
) -> Result<Streaming<pb::MapChange>, ClientError> {
    client
        .raw()
        .subscribe_changes(*request)
        .await
        .map(tonic::Response::into_inner)
        .map_err(ClientError::rpc(RPC))
}

fn bad(reason: impl Into<String>) -> ClientError {
    ClientError::BadResponse {
        rpc: RPC,
        reason: reason.into(),
    }
}

/// The messages of one version.
async fn next_version(
    stream: &mut Streaming<pb::MapChange>,
) -> Result<Vec<pb::MapChange>, ClientError> {
    let mut parts: Vec<pb::MapChange> = Vec::new();
    loop {
        let m = stream
            .message()
            .await
            .map_err(ClientError::rpc(RPC))?
            .ok_or_else(|| bad("the stream ended"))?;
        if let Some(first) = parts.first() {
            if m.map_version != first.map_version || m.full_state.is_some() {
                return Err(bad(format!(
                    "a message of version {} inside version {}'s",
                    m.map_version, first.map_version
                )));
            }
        }
        let more = m.more;
        parts.push(m);
        if !more {
            return Ok(parts);
        }
    }
}

/// Applies one version's messages to `held`: a full state gives a new map (returned with
/// its version); a change is applied in place. `held` `None`: only a full state is taken.
fn apply(
    held: Option<&mut Held>,
    parts: Vec<pb::MapChange>,
) -> Result<Option<(Held, u64)>, ClientError> {
    let version = parts.first().map_or(0, |m| m.map_version);
    let start = parts.first().and_then(|m| m.full_state);
    let mut fresh = match start {
        Some(s) => {
            let model = SensorModel {
                hit: s.hit_logodds,
                miss: s.miss_logodds,
                clamp_min: s.clamp_min_logodds,
                clamp_max: s.clamp_max_logodds,
                occupancy_threshold: s.occupancy_threshold_logodds,
            };
            let map = OccupancyMap::with_model(s.resolution_m, model)
                .map_err(|e| bad(format!("full_state.resolution_m: {e}")))?;
            Some(Held { map, version })
        }
        None => None,
    };
    let target = match (&mut fresh, held) {
        (Some(f), _) => f,
        (None, Some(h)) => h,
        (None, None) => return Ok(None),
    };
    for m in parts {
        for b in m.bricks {
            let c = brick_coord(b.coord.as_ref(), "bricks.coord")?;
            let content = match b.content {
                None => BrickContent::Unknown,
                Some(pb::voxel_brick::Content::UniformLogodds(v)) => BrickContent::Uniform(v),
                Some(pb::voxel_brick::Content::Voxels(v)) => voxels(&v)?,
            };
            target
                .map
                .set_brick(c, &content)
                .map_err(|e| bad(format!("bricks: {e}")))?;
        }
        for block in m.blocks {
            let lo = brick_coord(block.min.as_ref(), "blocks.min")?;
            let hi = brick_coord(block.max.as_ref(), "blocks.max")?;
            let content = BrickContent::Uniform(block.logodds);
            for z in lo[2]..=hi[2] {
                for y in lo[1]..=hi[1] {
                    for x in lo[0]..=hi[0] {
                        target
                            .map
                            .set_brick([x, y, z], &content)
                            .map_err(|e| bad(format!("blocks: {e}")))?;
                    }
                }
            }
        }
    }
    target.version = version;
    Ok(fresh.map(|f| (f, version)))
}

fn brick_coord(c: Option<&pb::BrickCoord>, field: &str) -> Result<BrickCoord, ClientError> {
    let c = c.ok_or_else(|| bad(format!("{field}: missing")))?;
    Ok([c.x, c.y, c.z])
}

fn voxels(v: &pb::BrickVoxels) -> Result<BrickContent, ClientError> {
    if v.known_mask.len() != 64 || !v.logodds_f32.len().is_multiple_of(4) {
        return Err(bad(format!(
            "bricks.voxels: {} mask bytes (64 expected) and {} log-odds bytes (a multiple of 4)",
            v.known_mask.len(),
            v.logodds_f32.len()
        )));
    }
    let mut known = [0u64; 8];
    for (w, bytes) in known.iter_mut().zip(v.known_mask.chunks_exact(8)) {
        let mut b = [0u8; 8];
        b.copy_from_slice(bytes);
        *w = u64::from_le_bytes(b);
    }
    let values = v
        .logodds_f32
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    Ok(BrickContent::Voxels { known, values })
}

/// The background task: applies the stream, and subscribes again (full state) whenever
/// it ends.
async fn follow(
    client: MapClient,
    request: pb::SubscribeChangesRequest,
    mut stream: Streaming<pb::MapChange>,
    shared: Arc<Shared>,
) {
    let mut retry = FIRST_RETRY;
    loop {
        let ended = run(&mut stream, &shared).await;
        {
            let mut r = lock(&shared.resyncs);
            r.0 += 1;
            r.1 = Some(crate::map_client::error_chain(&ended));
        }
        loop {
            match subscribe(&client, &request).await {
                Ok(s) => {
                    stream = s;
                    retry = FIRST_RETRY;
                    break;
                }
                Err(e) => {
                    lock(&shared.resyncs).1 = Some(crate::map_client::error_chain(&e));
                    tokio::time::sleep(retry).await;
                    retry = (retry * 2).min(LAST_RETRY);
                }
            }
        }
    }
}

/// Applies versions until the stream fails; returns why.
async fn run(stream: &mut Streaming<pb::MapChange>, shared: &Shared) -> ClientError {
    loop {
        let parts = match next_version(stream).await {
            Ok(p) => p,
            Err(e) => return e,
        };
        let full = parts.first().is_some_and(|m| m.full_state.is_some());
        let version = if full {
            // Built aside, then swapped in.
            match apply(None, parts) {
                Ok(Some((fresh, version))) => {
                    *shared.held.write().unwrap_or_else(PoisonError::into_inner) = fresh;
                    version
                }
                Ok(None) => continue,
                Err(e) => return e,
            }
        } else {
            let mut held = shared.held.write().unwrap_or_else(PoisonError::into_inner);
            let version = parts.first().map_or(held.version, |m| m.map_version);
            if let Err(e) = apply(Some(&mut held), parts) {
                return e;
            }
            version
        };
        shared.version.send_replace(version);
    }
}
