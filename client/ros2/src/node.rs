//! The node: the server connection (in-process or `--server`), the DDS entities, and the
//! tasks that join them.
//!
//! - **Names.** The node is `octomap_server` unless `-r __node:=NAME` says otherwise, in
//!   `__ns` (default `/`). Relative names (`cloud_in`, the map topics) resolve in the
//!   namespace after remapping; the services are private (`~/clear_bbx`, `~/reset`: under
//!   the node's name). The DDS names are ROS 2's (`rt/…`, `rq/…Request`, `rr/…Reply`).
//! - **Services** follow the request/reply mapping of the RMW that `RMW_IMPLEMENTATION`
//!   names: Cyclone DDS's for `rmw_cyclonedds_cpp`, else the RPC-over-DDS "enhanced" one of
//!   Fast DDS (ROS 2's default) and Connext.
//! - **Ingest.** Frames go to the server over `IngestScans` with a window of 4, each call an
//!   ingest session of its own (new random id, frames numbered from 0 in it) of at most
//!   [`FRAMES_PER_CALL`] frames; the frame's `seq` is the cloud's number at this node, its
//!   sensor id the node's full name. A call the server fails loses the clouds it had not
//!   acknowledged (counted, `not_acknowledged`, each once); the next cloud starts a new
//!   call, so the node maps on when the server is back.

use std::collections::HashMap;
use std::sync::atomic::Ordering;
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime};

use anyhow::{bail, Context as _, Result};
use canopy_client::map_client::ClearTo;
use canopy_client::recording::rosbag::{CloudSeed, DecodedCloud, MessageError, TfMessage};
use canopy_client::{BearerToken, ConnectOptions, IngestOptions, MapClient};
use canopy_server::map::{logodds, SensorModel};
use canopy_server::service::{self, ServiceConfig};
use futures_util::StreamExt as _;
use ros2_client::qos::{Durability, History, WhenFull};
use ros2_client::{
    Context, ContextOptions, MessageInfo, MessageTypeName, Name, NodeName, NodeOptions, QosProfile,
    ServiceMapping, ServiceTypeName,
};
use tracing::{debug, info, warn};

use crate::args::{Cli, RosArgs};
use crate::intake::{Intake, Outgoing, RETRY};
use crate::metrics::{Dropped, Metrics};
use crate::msgs::{BoundingBoxQueryRequest, Empty, MarkerArray, OccupancyGrid, Octomap};
use crate::params::Params;
use crate::publish::MapTopics;

/// The node's name unless remapped: octomap_server's, so that launch files and service
/// callers find it where they found octomap_server.
pub(crate) const DEFAULT_NODE_NAME: &str = "octomap_server";

/// Frames in one `IngestScans` call (one ingest session) before the next call starts.
pub(crate) const FRAMES_PER_CALL: usize = 10_000;

/// Clouds posed and waiting for the server.
const QUEUE: usize = 16;

/// The node's names: its namespace and name, and the remappings.
#[derive(Debug, Clone)]
struct Names {
    namespace: String,
    node: String,
    remaps: std::collections::BTreeMap<String, String>,
}

impl Names {
    /// The absolute name of a topic or service name, after remapping.
    fn resolve(&self, name: &str) -> String {
        let name = self.remaps.get(name).map_or(name, String::as_str);
        if name.starts_with('/') {
            return name.to_owned();
        }
        let ns = self.namespace.trim_end_matches('/');
        if let Some(private) = name.strip_prefix("~/") {
            return format!("{ns}/{}/{private}", self.node);
        }
        format!("{ns}/{name}")
    }

    fn dds_name(&self, name: &str) -> Result<Name> {
        let full = self.resolve(name);
        Name::parse(&full).map_err(|e| anyhow::anyhow!("name {name:?} ({full}): {e:?}"))
    }

    fn full_node_name(&self) -> String {
        format!("{}/{}", self.namespace.trim_end_matches('/'), self.node)
    }
}

/// The domain id from `ROS_DOMAIN_ID` (0 when unset or empty).
fn domain_id() -> Result<u16> {
    match std::env::var("ROS_DOMAIN_ID") {
        Ok(s) if !s.trim().is_empty() => s
            .trim()
            .parse::<u16>()
            .ok()
            .filter(|d| *d <= 232)
            .with_context(|| format!("ROS_DOMAIN_ID {s:?} is not a domain id (0 to 232)")),
        _ => Ok(0),
    }
}

fn service_mapping() -> ServiceMapping {
    match std::env::var("RMW_IMPLEMENTATION").as_deref() {
        Ok("rmw_cyclonedds_cpp") => ServiceMapping::Cyclone,
        _ => ServiceMapping::Enhanced,
    }
}

/// The in-process server's task and its stop signal.
type Embedded = (
    tokio::task::JoinHandle<Result<(), service::ServeError>>,
    tokio::sync::oneshot::Sender<()>,
);

/// The server: in-process on `--listen`, or the `--server` replicas.
struct Server {
    client: MapClient,
    embedded: Option<Embedded>,
}

async fn server(cli: &Cli, params: &Params) -> Result<Server> {
    let token = cli
        .token_file
        .as_deref()
        .map(BearerToken::from_file)
        .transpose()
        .context("--token-file")?;
    if cli.server.is_empty() {
        let listener = tokio::net::TcpListener::bind(cli.listen)
            .await
            .with_context(|| format!("--listen {}", cli.listen))?;
        let addr = listener.local_addr().context("the listener's address")?;
        #[allow(clippy::cast_possible_truncation)]
        let config = ServiceConfig {
            resolution_m: params.resolution_m,
            model: SensorModel {
                hit: logodds(params.prob_hit),
                miss: logodds(params.prob_miss),
                clamp_min: logodds(params.prob_min),
                clamp_max: logodds(params.prob_max),
                ..SensorModel::default()
            },
            auth_token: token.clone(),
            max_points_per_frame: params.max_points,
            ..ServiceConfig::default()
        };
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let task = tokio::spawn(service::serve(listener, config, async {
            let _ = stop_rx.await;
        }));
        // The same line as `canopy-server serve`, on stdout, for scripts and tests.
        println!("listening on {addr}");
        let options = ConnectOptions {
            token,
            ..ConnectOptions::default()
        };
        let client = MapClient::connect_with(&format!("http://{addr}"), &options)
            .await
            .context("connecting to the in-process server")?;
        return Ok(Server {
            client,
            embedded: Some((task, stop_tx)),
        });
    }
    let options = ConnectOptions {
        token,
        ..ConnectOptions::default()
    };
    let client = MapClient::connect_any(&cli.server, &options)
        .await
        .context("--server")?;
    let info = client.info().await.context("GetMapInfo")?;
    if params.resolution_given && (info.resolution_m - params.resolution_m).abs() > 1e-12 {
        warn!(
            "parameter resolution {} differs from the server's {} m: the server's is used",
            params.resolution_m, info.resolution_m
        );
    }
    if params.model_given {
        warn!(
            "parameters sensor_model.hit/miss/min/max apply to the in-process server only: \
             the server's own sensor model is used"
        );
    }
    Ok(Server {
        client,
        embedded: None,
    })
}

/// Streams the posed clouds to the server until the node stops.
async fn ingest(
    client: MapClient,
    frames: Receiver<Outgoing>,
    params: Params,
    sensor_id: String,
    metrics: Arc<Metrics>,
) {
    let frames = Arc::new(Mutex::new(frames));
    // The clouds handed to the current call and not yet acknowledged, with the call's
    // number: a call's reader thread may outlive a failed call by one cloud, which it must
    // not hand to a call that is gone (under the same lock, so each such cloud is counted
    // once, here or by the failure).
    let published: Arc<Mutex<(u64, HashMap<u64, SystemTime>)>> = Arc::default();
    let options = IngestOptions {
        sensor_id,
        max_range_m: params.max_range_m,
        ..IngestOptions::default()
    };
    for call_number in 0u64.. {
        if let Ok(mut p) = published.lock() {
            p.0 = call_number;
        }
        let (rx, sent, m) = (
            Arc::clone(&frames),
            Arc::clone(&published),
            Arc::clone(&metrics),
        );
        let call = std::iter::from_fn(move || loop {
            let out = match rx.lock().ok()?.recv_timeout(Duration::from_millis(100)) {
                Ok(out) => out,
                Err(RecvTimeoutError::Timeout) => {
                    if sent.lock().ok()?.0 != call_number {
                        return None;
                    }
                    continue;
                }
                Err(RecvTimeoutError::Disconnected) => return None,
            };
            let mut sent = sent.lock().ok()?;
            if sent.0 != call_number {
                warn!("cloud {} dropped: its ingest call failed", out.frame.seq);
                m.count_drop(Dropped::NotAcknowledged);
                return None;
            }
            sent.1.insert(out.frame.seq, out.published);
            return Some(Ok(out.frame));
        })
        .take(FRAMES_PER_CALL);
        let on_ack = |ack: &canopy_client::Ack| {
            metrics.clouds_ingested.fetch_add(1, Ordering::Relaxed);
            let at = published
                .lock()
                .ok()
                .and_then(|mut p| p.1.remove(&ack.sequence));
            if let Some(at) = at {
                let latency = SystemTime::now().duration_since(at).unwrap_or_default();
                metrics.observe_latency(latency);
                debug!(
                    "cloud {} acknowledged: map version {}, {} ms after its publication, {} ms \
                     after its send, applied in {:.1} ms",
                    ack.sequence,
                    ack.map_version,
                    latency.as_millis(),
                    ack.latency.as_millis(),
                    ack.apply_time_s * 1e3
                );
            }
        };
        match client.ingest(call, &options, on_ack).await {
            Ok(summary) if (summary.frames as usize) < FRAMES_PER_CALL => return,
            Ok(_) => {}
            Err(e) => {
                let lost = published
                    .lock()
                    .map(|mut p| {
                        p.0 = call_number + 1;
                        p.1.drain().count()
                    })
                    .unwrap_or(0);
                warn!("ingest failed, {lost} clouds not acknowledged: {e}");
                for _ in 0..lost {
                    metrics.count_drop(Dropped::NotAcknowledged);
                }
                tokio::time::sleep(Duration::from_millis(500)).await;
            }
        }
    }
}

/// Answers `~/clear_bbx` and `~/reset` until the node stops.
async fn services(
    clear: ros2_client::Server<BoundingBoxQueryRequest, Empty>,
    reset: ros2_client::Server<Empty, Empty>,
    client: MapClient,
    metrics: Arc<Metrics>,
) {
    loop {
        tokio::select! {
            request = clear.async_receive_request() => match request {
                Ok((id, req)) => {
                    metrics.service_calls.fetch_add(1, Ordering::Relaxed);
                    let (min, max) = ([req.min.x, req.min.y, req.min.z], [req.max.x, req.max.y, req.max.z]);
                    match client.clear_box(min, max, ClearTo::Free).await {
                        Ok(v) => info!("clear_bbx {min:?} .. {max:?}: {} voxels, map version {}", v.value, v.map_version),
                        Err(e) => {
                            metrics.service_errors.fetch_add(1, Ordering::Relaxed);
                            warn!("clear_bbx {min:?} .. {max:?} failed: {e}");
                        }
                    }
                    if let Err(e) = clear.async_send_response(id, Empty::default()).await {
                        warn!("clear_bbx: the reply was not sent: {e:?}");
                    }
                }
                Err(e) => {
                    metrics.service_errors.fetch_add(1, Ordering::Relaxed);
                    warn!("clear_bbx: a request that does not decode: {e:?}");
                }
            },
            request = reset.async_receive_request() => match request {
                Ok((id, _)) => {
                    metrics.service_calls.fetch_add(1, Ordering::Relaxed);
                    match client.reset(None).await {
                        Ok(i) => info!("reset: the map is empty, version {}", i.map_version),
                        Err(e) => {
                            metrics.service_errors.fetch_add(1, Ordering::Relaxed);
                            warn!("reset failed: {e}");
                        }
                    }
                    if let Err(e) = reset.async_send_response(id, Empty::default()).await {
                        warn!("reset: the reply was not sent: {e:?}");
                    }
                }
                Err(e) => {
                    metrics.service_errors.fetch_add(1, Ordering::Relaxed);
                    warn!("reset: a request that does not decode: {e:?}");
                }
            },
        }
    }
}

/// SIGINT or SIGTERM.
async fn stop_signal() {
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending().await,
        }
    };
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        () = term => {}
    }
}

fn cloud_message(
    metrics: &Metrics,
    intake: &mut Intake,
    item: Result<(Result<DecodedCloud, MessageError>, MessageInfo), impl std::fmt::Debug>,
) {
    let n = metrics.clouds_received.fetch_add(1, Ordering::Relaxed);
    match item {
        Ok((Ok(cloud), info)) => {
            // RustDDS gives no source timestamp for Cyclone's samples: then the cloud's stamp.
            let published = info
                .source_timestamp()
                .map(|t| t.to_nanos())
                .or(Some(cloud.stamp_ns))
                .and_then(|ns| u64::try_from(ns).ok())
                .map_or_else(SystemTime::now, |ns| {
                    SystemTime::UNIX_EPOCH + Duration::from_nanos(ns)
                });
            debug!(
                "cloud {n} received {} ms after its publication (source timestamp {:?}), {} points",
                SystemTime::now()
                    .duration_since(published)
                    .unwrap_or_default()
                    .as_millis(),
                info.source_timestamp().map(|t| t.to_nanos()),
                cloud.points.points_sensor.len()
            );
            intake.cloud(n, cloud, published);
        }
        Ok((Err(e), _)) => {
            warn!("cloud {n} dropped: {e}");
            metrics.count_drop(Dropped::Layout);
        }
        Err(e) => {
            warn!("cloud {n} dropped: not a sensor_msgs/PointCloud2: {e:?}");
            metrics.count_drop(Dropped::Undecodable);
        }
    }
}

fn tf_message(
    metrics: &Metrics,
    intake: &mut Intake,
    item: Result<(TfMessage, MessageInfo), impl std::fmt::Debug>,
    is_static: bool,
    index: u64,
) {
    match item {
        Ok((m, _)) => {
            metrics
                .transforms_received
                .fetch_add(m.transforms.len() as u64, Ordering::Relaxed);
            for refused in intake.tf.absorb(&m, is_static, index) {
                warn!("transform refused: {refused}");
                metrics.transforms_refused.fetch_add(1, Ordering::Relaxed);
            }
            intake.resolve();
        }
        Err(e) => {
            warn!("tf message dropped: not a tf2_msgs/TFMessage: {e:?}");
            metrics.tf_undecodable.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// Runs the node until SIGINT or SIGTERM.
///
/// # Errors
/// Bad parameters, a server that cannot be started or reached, DDS entities that cannot be
/// made; nothing after the start (input problems are warnings).
pub(crate) async fn run(cli: Cli, ros: RosArgs) -> Result<()> {
    let params = Params::from_values(&ros.params, |w| warn!("{w}"))?;
    let names = Names {
        namespace: ros.namespace.clone().unwrap_or_else(|| "/".to_owned()),
        node: ros
            .node_name
            .clone()
            .unwrap_or_else(|| DEFAULT_NODE_NAME.to_owned()),
        remaps: ros.remaps.clone(),
    };
    if !names.namespace.starts_with('/') {
        bail!("__ns {:?}: a namespace starts with /", names.namespace);
    }
    let metrics = Arc::new(Metrics::default());
    let metrics_listener = match cli.metrics_listen {
        Some(addr) => Some(
            tokio::net::TcpListener::bind(addr)
                .await
                .with_context(|| format!("--metrics-listen {addr}"))?,
        ),
        None => None,
    };
    let Server { client, embedded } = server(&cli, &params).await?;

    let domain = domain_id()?;
    let context = Context::with_options(ContextOptions::new().domain_id(domain))
        .map_err(|e| anyhow::anyhow!("DDS participant in domain {domain}: {e:?}"))?;
    let node_name = NodeName::new(&names.namespace, &names.node)
        .map_err(|e| anyhow::anyhow!("node name {:?}: {e:?}", names.node))?;
    let mut node = context
        .new_node(node_name, NodeOptions::new().enable_rosout(true))
        .map_err(|e| anyhow::anyhow!("ROS node: {e:?}"))?;
    let spinner = node
        .spinner()
        .map_err(|e| anyhow::anyhow!("ROS node spinner: {e:?}"))?;
    tokio::spawn(spinner.spin());

    let dds = |e: ros2_client::CreateError| anyhow::anyhow!("DDS: {e:?}");
    let cloud_qos = if params.cloud_in_reliable {
        QosProfile::subscription_default().reliability_reliable(WhenFull::DEFAULT)
    } else {
        QosProfile::subscription_default()
    }
    .history(History::KeepLast { depth: 5 });
    let cloud_topic = node
        .create_topic(
            &names.dds_name("cloud_in")?,
            MessageTypeName::new("sensor_msgs", "PointCloud2"),
            &cloud_qos,
        )
        .map_err(dds)?;
    let clouds = node
        .create_subscription::<Result<DecodedCloud, MessageError>>(&cloud_topic, None)
        .map_err(dds)?;
    let tf_qos = QosProfile::subscription_default()
        .reliability_reliable(WhenFull::DEFAULT)
        .history(History::KeepLast { depth: 100 });
    let static_qos = tf_qos.clone().durability(Durability::TransientLocal);
    let tf_type = || MessageTypeName::new("tf2_msgs", "TFMessage");
    let tf_topic = node
        .create_topic(&names.dds_name("/tf")?, tf_type(), &tf_qos)
        .map_err(dds)?;
    let static_topic = node
        .create_topic(&names.dds_name("/tf_static")?, tf_type(), &static_qos)
        .map_err(dds)?;
    let tf = node
        .create_subscription::<TfMessage>(&tf_topic, None)
        .map_err(dds)?;
    let tf_static = node
        .create_subscription::<TfMessage>(&static_topic, None)
        .map_err(dds)?;

    let latched = QosProfile::publisher_default()
        .durability(Durability::TransientLocal)
        .history(History::KeepLast { depth: 1 });
    let octomap_type = || MessageTypeName::new("octomap_msgs", "Octomap");
    let topic = |name: &str, type_name: MessageTypeName| {
        node.create_topic(&names.dds_name(name)?, type_name, &latched)
            .map_err(dds)
    };
    let binary_topic = topic("octomap_binary", octomap_type())?;
    let full_topic = topic("octomap_full", octomap_type())?;
    let grid_topic = topic(
        "projected_map",
        MessageTypeName::new("nav_msgs", "OccupancyGrid"),
    )?;
    let markers_topic = topic(
        "occupied_cells_vis_array",
        MessageTypeName::new("visualization_msgs", "MarkerArray"),
    )?;
    let topics = MapTopics {
        binary: node
            .create_publisher::<Octomap>(&binary_topic, None)
            .map_err(dds)?,
        full: node
            .create_publisher::<Octomap>(&full_topic, None)
            .map_err(dds)?,
        grid: node
            .create_publisher::<OccupancyGrid>(&grid_topic, None)
            .map_err(dds)?,
        markers: node
            .create_publisher::<MarkerArray>(&markers_topic, None)
            .map_err(dds)?,
    };

    let service_qos = QosProfile::publisher_default()
        .reliability_reliable(WhenFull::DEFAULT)
        .history(History::KeepLast { depth: 10 });
    let clear = node
        .create_server::<BoundingBoxQueryRequest, Empty>(
            service_mapping(),
            &names.dds_name("~/clear_bbx")?,
            &ServiceTypeName::new("octomap_msgs", "BoundingBoxQuery"),
            service_qos.clone(),
            service_qos.clone(),
        )
        .map_err(dds)?;
    let reset = node
        .create_server::<Empty, Empty>(
            service_mapping(),
            &names.dds_name("~/reset")?,
            &ServiceTypeName::new("std_srvs", "Empty"),
            service_qos.clone(),
            service_qos,
        )
        .map_err(dds)?;
    info!(
        "node {} in ROS domain {domain}: clouds from {}, maps in frame {:?}",
        names.full_node_name(),
        names.resolve("cloud_in"),
        params.frame_id
    );

    // Printed once every DDS entity exists: scripts and tests wait for it.
    if let Some(listener) = metrics_listener {
        let bound = listener.local_addr().context("the metrics address")?;
        println!("metrics on {bound}");
        tokio::spawn(crate::metrics::serve(listener, Arc::clone(&metrics)));
    }
    let node = Arc::new(node);
    let (to_server, from_intake) = std::sync::mpsc::sync_channel::<Outgoing>(QUEUE);
    let mut intake = Intake::new(
        params.frame_id.clone(),
        params.tf_timeout,
        params.max_points,
        to_server,
        Arc::clone(&metrics),
    );
    let ingest_task = tokio::spawn(ingest(
        client.clone(),
        from_intake,
        params.clone(),
        names.full_node_name(),
        Arc::clone(&metrics),
    ));
    let publish_task = tokio::spawn(crate::publish::run(
        Arc::clone(&node),
        topics,
        client.clone(),
        params.clone(),
        Arc::clone(&metrics),
    ));
    let services_task = tokio::spawn(services(clear, reset, client.clone(), Arc::clone(&metrics)));

    let mut cloud_stream = std::pin::pin!(clouds.async_stream_seed(CloudSeed));
    let mut tf_stream = std::pin::pin!(tf.async_stream());
    let mut static_stream = std::pin::pin!(tf_static.async_stream());
    let (mut tf_index, mut static_index) = (0u64, 0u64);
    let mut retry = tokio::time::interval(RETRY);
    retry.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut stop = std::pin::pin!(stop_signal());
    loop {
        tokio::select! {
            () = &mut stop => break,
            Some(item) = cloud_stream.next() => cloud_message(&metrics, &mut intake, item),
            Some(item) = tf_stream.next() => {
                tf_message(&metrics, &mut intake, item, false, tf_index);
                tf_index += 1;
            }
            Some(item) = static_stream.next() => {
                tf_message(&metrics, &mut intake, item, true, static_index);
                static_index += 1;
            }
            _ = retry.tick(), if intake.waiting() > 0 => intake.resolve(),
        }
    }

    // Stop: the clouds already posed go to the server first.
    info!("stopping");
    publish_task.abort();
    services_task.abort();
    drop(intake);
    if tokio::time::timeout(Duration::from_secs(10), ingest_task)
        .await
        .is_err()
    {
        warn!("the clouds still queued were not all acknowledged within 10 s");
    }
    info!("{}", metrics.summary());
    // The summary, on stdout, for scripts and the benchmark.
    println!("summary: {}", metrics.summary());
    if let Some((task, stop)) = embedded {
        let _ = stop.send(());
        match tokio::time::timeout(Duration::from_secs(10), task).await {
            Ok(Ok(Ok(()))) => {}
            Ok(Ok(Err(e))) => warn!("the in-process server: {e}"),
            Ok(Err(e)) => warn!("the in-process server's task: {e}"),
            Err(_) => warn!("the in-process server did not stop within 10 s"),
        }
    }
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn names_resolve_as_ros_resolves_them() {
        let mut names = Names {
            namespace: "/".to_owned(),
            node: "octomap_server".to_owned(),
            remaps: [("cloud_in".to_owned(), "/points".to_owned())].into(),
        };
        assert_eq!(names.resolve("cloud_in"), "/points");
        assert_eq!(names.resolve("octomap_binary"), "/octomap_binary");
        assert_eq!(names.resolve("~/reset"), "/octomap_server/reset");
        names.namespace = "/robot1".to_owned();
        names.remaps.clear();
        assert_eq!(names.resolve("cloud_in"), "/robot1/cloud_in");
        assert_eq!(
            names.resolve("~/clear_bbx"),
            "/robot1/octomap_server/clear_bbx"
        );
        assert_eq!(names.resolve("/tf"), "/tf");
        assert_eq!(names.full_node_name(), "/robot1/octomap_server");
    }
}
