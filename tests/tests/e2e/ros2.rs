//! The ROS 2 node (`canopy-ros2`, RustDDS) against a second DDS implementation: Eclipse
//! Cyclone DDS's Python binding (`tests/ros2/peer.py`) publishes the shared ROS 2 bags'
//! clouds and tf with ROS 2's topic and type names, listens to the map topics, and calls
//! the services over ROS 2's request and reply topics. Each test has a ROS domain of its
//! own, so tests running at once do not hear each other.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use canopy_client::map_client::OccupancyGrid;
use canopy_client::recording;
use canopy_client::{LeafFilter, MapClient, MapFormat, Occupancy};
use canopy_server::map::OccupancyMap;
use canopy_tests::ros2::{peer, peer_spawn, summary_count, RosNode};
use canopy_tests::{data_dir, graph2tree, Process};

use crate::octomap_services::{canopy, read_map_pair};

fn bag(rec: &str) -> PathBuf {
    let dir = data_dir().join(rec).join("ros2").join("bag_sqlite3");
    std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|e| e == "db3"))
        .unwrap()
}

fn text(o: &std::process::Output) -> String {
    format!(
        "{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// Plays a bag's clouds on `/points` in `domain`, and asserts that it ran.
fn play(domain: u16, rec: &str) {
    let bag = bag(rec);
    let out = peer(
        domain,
        &["play", bag.to_str().unwrap(), "--cloud-topic", "/points"],
    );
    assert!(out.status.success(), "peer.py play: {}", text(&out));
}

/// A node in `domain` feeding the server at `url`: clouds on `/points` (reliable), posed in
/// `odom`, waiting up to 5 s for tf (the tests share two cores), with `extra` ROS arguments.
fn remote_node(domain: u16, url: &str, extra: &[&str]) -> RosNode {
    let mut args = vec![
        "--server",
        url,
        "--ros-args",
        "-p",
        "frame_id:=odom",
        "-r",
        "cloud_in:=/points",
        "-p",
        "cloud_in_reliable:=true",
        "-p",
        "tf_timeout:=5.0",
    ];
    args.extend_from_slice(extra);
    RosNode::start(domain, &args)
}

/// Polls `done` every 100 ms for up to `secs` seconds.
async fn wait_for<F: std::future::Future<Output = bool>>(
    secs: u64,
    what: &str,
    mut done: impl FnMut() -> F,
) {
    let end = Instant::now() + Duration::from_secs(secs);
    while Instant::now() < end {
        if done().await {
            return;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    panic!("not within {secs} s: {what}");
}

async fn wait_for_frames(client: &MapClient, n: u64) {
    wait_for(60, &format!("{n} frames ingested"), || async {
        client.info().await.is_ok_and(|i| i.frames_ingested >= n)
    })
    .await;
}

/// The tree data of a `.bt` or `.ot` file (after its `data` line).
fn tree_data(file: &[u8]) -> &[u8] {
    let at = file.windows(6).position(|w| w == b"\ndata\n").unwrap();
    &file[at + 6..]
}

fn read(dir: &Path, name: &str) -> Option<Vec<u8>> {
    std::fs::read(dir.join(name)).ok()
}

fn grid_from(dir: &Path) -> Option<OccupancyGrid> {
    let meta: serde_json::Value = serde_json::from_slice(&read(dir, "projected_map.json")?).ok()?;
    let cells = read(dir, "projected_map.bin")?;
    Some(OccupancyGrid {
        width: meta["width"].as_u64()? as usize,
        height: meta["height"].as_u64()? as usize,
        resolution_m: meta["resolution"].as_f64()?,
        origin_m: [meta["origin"][0].as_f64()?, meta["origin"][1].as_f64()?],
        cells: cells.into_iter().map(|b| b as i8).collect(),
    })
}

/// The same grid, up to the f32 the message carries its resolution in.
fn same_grid(a: &OccupancyGrid, b: &OccupancyGrid) -> bool {
    a.width == b.width
        && a.height == b.height
        && (a.resolution_m - b.resolution_m).abs() < 1e-6
        && (0..2).all(|k| (a.origin_m[k] - b.origin_m[k]).abs() < 1e-6)
        && a.cells == b.cells
}

/// The Ouster bag (three 1.7 MB clouds, tf with a static mount) played from Python into a
/// node feeding a `canopy-server`: the map is within 0.01 % of the voxels of OctoMap's
/// `graph2tree` map of the same recording; `octomap_binary` and `octomap_full`, received in
/// Python, hold the tree data of the server's `.bt` and `.ot` exports byte for byte;
/// `projected_map` is `ProjectMap`'s grid and the one `canopy project` writes; the markers
/// carry every occupied leaf.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bag_played_over_dds_maps_as_graph2tree_and_the_map_topics_match_the_server() {
    const DOMAIN: u16 = 61;
    let dir = tempfile::tempdir().unwrap();
    let server = Process::serve(&["--resolution".to_owned(), "0.1".to_owned()]);
    let mut node = remote_node(DOMAIN, &server.url, &["-p", "publish_rate:=4.0"]);
    let out = dir.path().join("topics");
    let _listener = peer_spawn(
        DOMAIN,
        &["listen", out.to_str().unwrap(), "--seconds", "120"],
    );
    play(DOMAIN, "ouster_os1_128");
    let client = MapClient::connect(&server.url).await.unwrap();
    wait_for_frames(&client, 3).await;

    // The topics catch up with the map.
    let bt = client.export(MapFormat::Bt).await.unwrap();
    let ot = client.export(MapFormat::Ot).await.unwrap();
    let grid = client.project(-100.0, 100.0).await.unwrap().value;
    wait_for(60, "the map topics carry the final map", || {
        let out = out.clone();
        let (bt, ot, grid) = (&bt, &ot, &grid);
        async move {
            read(&out, "octomap_binary.bin").is_some_and(|d| d == tree_data(bt))
                && read(&out, "octomap_full.bin").is_some_and(|d| d == tree_data(ot))
                && grid_from(&out).is_some_and(|g| same_grid(&g, grid))
        }
    })
    .await;
    let meta: serde_json::Value =
        serde_json::from_slice(&read(&out, "octomap_binary.json").unwrap()).unwrap();
    assert_eq!(meta["id"], "OcTree");
    assert_eq!(meta["frame_id"], "odom");
    assert_eq!(meta["resolution"], 0.1);

    // projected_map is what `canopy project` writes.
    let yaml = dir.path().join("floor.yaml");
    let run = canopy(
        &server.url,
        &[
            "project",
            "--min-z",
            "-100",
            "--max-z",
            "100",
            "--out",
            yaml.to_str().unwrap(),
        ],
    )
    .await;
    assert!(run.status.success(), "{}", text(&run));
    let from_files = read_map_pair(&yaml);
    assert!(same_grid(&from_files, &grid_from(&out).unwrap()));

    // The markers: every occupied leaf once, by depth.
    let info = client.info().await.unwrap();
    let markers: serde_json::Value =
        serde_json::from_slice(&read(&out, "occupied_cells_vis_array.json").unwrap()).unwrap();
    let points: u64 = markers["markers"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["points"].as_u64().unwrap())
        .sum();
    assert_eq!(points, info.occupied_leaves, "{markers}");
    let leaves = client
        .stream_leaves(info.bounds_world_m.unwrap(), LeafFilter::default())
        .await
        .unwrap();
    let voxels = leaves.iter().filter(|l| l.depth == info.tree_depth).count() as u64;
    assert_eq!(markers["markers"][16]["points"].as_u64(), Some(voxels));

    // Against OctoMap's map of the same recording.
    let (_, ref_ot) = graph2tree(
        &data_dir().join("ouster_os1_128").join("scans.graph"),
        dir.path(),
        0.1,
    );
    let theirs = OccupancyMap::read_ot(std::fs::File::open(ref_ot).unwrap()).unwrap();
    let ours = OccupancyMap::read_ot(ot.as_slice()).unwrap();
    let differing = ours.count_differing_voxels(&theirs).unwrap();
    let known = theirs.stats().leaves;
    println!("ouster over DDS: {differing} of {known} voxels differ from graph2tree's map");
    assert!(differing * 10_000 <= known, "{differing} of {known}");

    let summary = node.stop();
    assert!(summary.contains("received 3, ingested 3"), "{summary}");
}

/// The services from Python, over ROS 2's request and reply topics (rmw_cyclonedds's
/// mapping), on a node with its in-process server: `~/clear_bbx` makes a box of the
/// VLP-16 map free, `~/reset` empties the map; box queries see both.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn clear_bbx_and_reset_from_python_change_the_map() {
    const DOMAIN: u16 = 62;
    let node = RosNode::start(
        DOMAIN,
        &[
            "--ros-args",
            "-r",
            "__node:=mapper",
            "-p",
            "frame_id:=odom",
            "-p",
            "resolution:=0.1",
            "-r",
            "cloud_in:=/points",
            "-p",
            "tf_timeout:=5.0",
        ],
    );
    let client = MapClient::connect(&node.process.url).await.unwrap();
    play(DOMAIN, "velodyne_vlp16");
    wait_for_frames(&client, 1).await;

    // A box around the sensor, 4 m wide: known, partly occupied, before the clear.
    let (lo, hi) = ([-2.0, -2.0, -1.0], [2.0, 2.0, 1.0]);
    let before = client.query_box(lo, hi).await.unwrap();
    assert_ne!(
        before,
        Occupancy::Free,
        "the box should hold something first"
    );
    let call = peer(
        DOMAIN,
        &[
            "call",
            "clear_bbx",
            "-2",
            "-2",
            "-1",
            "2",
            "2",
            "1",
            "--node",
            "/mapper",
        ],
    );
    assert!(call.status.success(), "clear_bbx: {}", text(&call));
    assert!(text(&call).contains("reply"));
    assert_eq!(client.query_box(lo, hi).await.unwrap(), Occupancy::Free);

    let call = peer(DOMAIN, &["call", "reset", "--node", "/mapper"]);
    assert!(call.status.success(), "reset: {}", text(&call));
    let info = client.info().await.unwrap();
    assert_eq!(info.leaves, 0, "{info:?}");
    assert_eq!(client.query_box(lo, hi).await.unwrap(), Occupancy::Unknown);
    assert_eq!(node.counter("canopy_ros2_service_calls_total"), 2);
    assert_eq!(node.counter("canopy_ros2_service_errors_total"), 0);
}

/// Bad clouds from Python: no x field, a data buffer shorter than its rows, a frame with no
/// transform, a NaN pose, more points than `max_points`. Each is a warning naming the
/// problem and a counted drop; the good cloud after them is mapped.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_clouds_and_transforms_are_warned_counted_and_the_node_keeps_mapping() {
    const DOMAIN: u16 = 63;
    let mut node = RosNode::start(
        DOMAIN,
        &["--ros-args", "-p", "tf_timeout:=0.5", "-p", "max_points:=4"],
    );
    let client = MapClient::connect(&node.process.url).await.unwrap();
    let out = peer(DOMAIN, &["bad", "--linger", "2"]);
    assert!(out.status.success(), "peer.py bad: {}", text(&out));
    wait_for_frames(&client, 1).await;
    let dropped = |reason: &str| {
        node.counter(&format!(
            "canopy_ros2_clouds_dropped_total{{reason=\"{reason}\"}}"
        ))
    };
    wait_for(20, "every bad cloud counted", || async {
        dropped("no_transform") == 1
    })
    .await;
    assert_eq!(node.counter("canopy_ros2_clouds_received_total"), 6);
    assert_eq!(dropped("layout"), 2);
    assert_eq!(dropped("too_big"), 1);
    assert_eq!(dropped("bad_transform"), 1);
    assert_eq!(node.counter("canopy_ros2_clouds_ingested_total"), 1);
    let summary = node.stop();
    let output = node.process.output();
    for says in [
        "cloud 0 dropped: no field \"x\"",
        "cloud 1 dropped: height 1 x row_step 48 = 48 bytes, but data holds 30 bytes",
        "cloud 2 dropped: no transform \"nowhere\"",
        "cloud 3 dropped: its transform \"nan\"",
        "cloud 4 dropped: 5 points, over max_points 4",
        "non-finite",
    ] {
        assert!(output.contains(says), "no warning says {says:?}:\n{output}");
    }
    assert!(summary.contains("ingested 1"), "{summary}");
}

/// Two nodes, each with its robot on a ROS domain of its own, feed one server: the VLP-16
/// robot's cloud and the Ouster robot's three are all in the map.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_nodes_feed_one_server_and_both_robots_are_in_the_map() {
    const DOMAINS: [u16; 2] = [64, 65];
    const RECS: [&str; 2] = ["velodyne_vlp16", "ouster_os1_128"];
    let server = Process::serve(&["--resolution".to_owned(), "0.1".to_owned()]);
    let nodes = [
        remote_node(DOMAINS[0], &server.url, &["-r", "__node:=robot1"]),
        remote_node(DOMAINS[1], &server.url, &["-r", "__node:=robot2"]),
    ];
    let players: Vec<_> = DOMAINS
        .iter()
        .zip(RECS)
        .map(|(&d, rec)| std::thread::spawn(move || play(d, rec)))
        .collect();
    for p in players {
        p.join().unwrap();
    }
    let client = MapClient::connect(&server.url).await.unwrap();
    wait_for_frames(&client, 4).await;
    assert_eq!(nodes[0].counter("canopy_ros2_clouds_ingested_total"), 1);
    assert_eq!(nodes[1].counter("canopy_ros2_clouds_ingested_total"), 3);

    // Each robot's measured points (its bag's end points, in the world) are known in the map.
    for rec in RECS {
        let points: Vec<[f64; 3]> = recording::open(&bag(rec))
            .unwrap()
            .flat_map(|f| f.unwrap().points_world())
            .step_by(997)
            .map(|p| p.map(f64::from))
            .collect();
        assert!(points.len() > 20, "{rec}");
        let states = client.query_points(&points).await.unwrap();
        let unknown = states
            .iter()
            .filter(|s| s.state == Occupancy::Unknown)
            .count();
        assert_eq!(
            unknown,
            0,
            "{rec}: {unknown} of {} points unknown",
            points.len()
        );
    }
}

/// An empty request or reply on the wire (IDL's placeholder byte).
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
struct Empty {
    structure_needs_at_least_one_member: u8,
}
impl ros2_client::Message for Empty {}

/// The "enhanced" request/reply mapping (Fast DDS's, ROS 2's default RMW, which the node
/// uses unless `RMW_IMPLEMENTATION` names Cyclone DDS), called by a `ros2-client` client of
/// that mapping: `~/reset` empties the map. (The same DDS implementation on both sides:
/// Cyclone DDS's Python binding cannot speak this mapping.)
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reset_over_the_enhanced_service_mapping_empties_the_map() {
    use ros2_client::qos::{History, WhenFull};
    use ros2_client::{
        Context, ContextOptions, Name, NodeName, NodeOptions, QosProfile, ServiceMapping,
        ServiceTypeName,
    };
    const DOMAIN: u16 = 66;
    let node = RosNode::start_with_rmw(DOMAIN, "rmw_fastrtps_cpp", &["--ros-args"]);
    let client = MapClient::connect(&node.process.url).await.unwrap();
    let frames = recording::open(&data_dir().join("velodyne_vlp16").join("scans.graph")).unwrap();
    let summary = client
        .ingest(frames, &canopy_client::IngestOptions::default(), |_| {})
        .await
        .unwrap();
    let info = client.info().await.unwrap();
    assert!(
        summary.frames == 1 && info.leaves > 0,
        "{summary:?} {info:?}"
    );

    let context = Context::with_options(ContextOptions::new().domain_id(DOMAIN)).unwrap();
    let mut caller = context
        .new_node(NodeName::new("/", "caller").unwrap(), NodeOptions::new())
        .unwrap();
    tokio::spawn(caller.spinner().unwrap().spin());
    let qos = QosProfile::publisher_default()
        .reliability_reliable(WhenFull::DEFAULT)
        .history(History::KeepLast { depth: 10 });
    let reset = caller
        .create_client::<Empty, Empty>(
            ServiceMapping::Enhanced,
            &Name::new("/octomap_server", "reset").unwrap(),
            &ServiceTypeName::new("std_srvs", "Empty"),
            qos.clone(),
            qos,
        )
        .unwrap();
    tokio::time::timeout(Duration::from_secs(30), reset.wait_for_service(&caller))
        .await
        .expect("the node's reset service within 30 s");
    tokio::time::timeout(
        Duration::from_secs(30),
        reset.async_call_service(Empty::default()),
    )
    .await
    .expect("a reply within 30 s")
    .unwrap();
    assert_eq!(client.info().await.unwrap().leaves, 0);
    assert_eq!(node.counter("canopy_ros2_service_calls_total"), 1);
}

/// The server killed under a node and started again at its address while a robot publishes
/// at 10 Hz: the clouds of the failed ingest calls are counted (`not_acknowledged`), every
/// cloud received is either acknowledged or counted as dropped, and the node maps on into
/// the new server.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_restart_under_the_node_costs_only_unacknowledged_clouds() {
    const DOMAIN: u16 = 67;
    let mut server = Process::serve(&["--resolution".to_owned(), "0.1".to_owned()]);
    let addr = server.url.trim_start_matches("http://").to_owned();
    let mut node = remote_node(DOMAIN, &server.url, &[]);
    let bag = bag("velodyne_vlp16");
    let mut player = peer_spawn(
        DOMAIN,
        &[
            "play",
            bag.to_str().unwrap(),
            "--cloud-topic",
            "/points",
            "--rate",
            "10",
            "--loops",
            "80",
            "--restamp",
        ],
    );
    wait_for(60, "10 clouds acknowledged", || async {
        node.counter("canopy_ros2_clouds_ingested_total") >= 10
    })
    .await;
    server.kill();
    tokio::time::sleep(Duration::from_millis(500)).await;
    let server = Process::serve_on(&addr, &["--resolution".to_owned(), "0.1".to_owned()]);
    assert!(player.0.wait().unwrap().success(), "peer.py play failed");
    let client = MapClient::connect(&server.url).await.unwrap();
    wait_for_frames(&client, 1).await;

    let summary = node.stop();
    println!("{summary}");
    let count = |key: &str| summary_count(&summary, key);
    let dropped: u64 = [
        "undecodable",
        "layout",
        "too_big",
        "no_transform",
        "bad_transform",
        "queue_full",
        "not_acknowledged",
    ]
    .iter()
    .map(|r| count(&format!("dropped {r} ")))
    .sum();
    assert_eq!(count("clouds received "), 80, "{summary}");
    assert!(
        count("dropped not_acknowledged ") > 0,
        "the kill cost no cloud? {summary}"
    );
    assert_eq!(
        count("clouds received "),
        count("ingested ") + dropped,
        "{summary}"
    );
}
