//! The fault-injection test, in the manner of Jepsen: a replicated map under random faults,
//! a recorded history of every call and its outcome, and a checker.
//!
//! Three `nats-server` nodes of the pinned release (`deploy/nats-server.version`), three
//! `canopy-server --nats` replicas of one map (the stream on all three nodes), three
//! writers (writer `w` ingests through replica `w`, with the other two as its failover
//! list) and a reader that queries with `min_map_version` set to the highest version
//! acknowledged so far: a random replica first, then the others in turn on an error or no
//! answer in 1 s, as a client with a failover list would. Every connection the faults act on goes through a
//! [`Proxy`] that the test drives: each route between two nodes (one per direction), each
//! replica's connection to each node, and each client's connection to a replica (so that a
//! replica restarted on a new port keeps its address).
//!
//! The nemesis does one fault at a time, picked at random (seeded): kill -9 a NATS node
//! (the stream's leader half the time) and restart it; SIGSTOP a node, then SIGCONT; the
//! same for a replica; kill -9 a replica and start it again wiped (a replica keeps no state
//! of its own: it bootstraps from the newest snapshot and the stream after it); cut every route of one node (a partition)
//! or delay them; cut one replica off from NATS. Each lasts 1–4 s, with 0.5–2 s of calm
//! between. One node at a time is faulty, so a quorum of NATS nodes is always up.
//!
//! Each frame's outcome is recorded: acknowledged with a version, refused (an error
//! status), or unknown (the connection broke). At the end, with every fault healed, the
//! checker ([`canopy_tests::check`]) reads the whole stream and proves: every acknowledged
//! frame is in it exactly once, at the version acknowledged; no frame (and no idempotency
//! key) is in it twice; every read with `min_map_version = v` was answered at v or later.
//! Then every replica's map must be byte-identical (`.ot`) to the engine fed the stream's
//! records in order. The replicas snapshot every 500 messages, as a fleet's would, with
//! `--nats-keep-log`, so that the stream is never purged and keeps every record for the
//! checker.
//!
//! `CANOPY_FAULT_SEED` replays a run (default 1225; `random` for one from the clock; the
//! seed is printed first, and in every failure),
//! `CANOPY_FAULT_SECONDS` sets its length (default 25), and `CANOPY_FAULT_KINDS=leader`
//! makes every fault a kill of the stream's leader (kept down 10 s), for the bench's
//! unavailability figures (`server/benches/README.md`); `none` runs the same load without
//! faults.

use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use canopy_client::recording::{Frame, RecordingError};
use canopy_client::{ConnectOptions, IngestOptions, MapClient};
use canopy_proto::v1 as pb;
use canopy_server::map::OccupancyMap;
use canopy_server::plan::worlds::SplitMix64;
use canopy_server::replica::{Entry, Log, ReplicaConfig};
use canopy_tests::{
    check, signal, FrameLabel, Outcome, Proxy, ProxyMode, Read, StoredFrame, Write,
};
use canopy_tests::{Nats, NatsBinary};
use pb::map_service_client::MapServiceClient;

use crate::replication::{a_box, ot_at, reached_or_dump};
use canopy_tests::{apply_scan, parts, stream_frame, Process};

const NODES: usize = 3;
const REPLICAS: usize = 3;
/// Frames per ingest call (one ingest session each).
const BATCH: u64 = 8;
const MAP: &str = "faults";

/// Which faults the nemesis picks from.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Kinds {
    All,
    /// Only kills of the stream's leader (for the unavailability figures).
    Leader,
    /// No fault: the same load, for the baseline.
    None,
}

#[derive(Debug, Clone, Copy)]
enum Fault {
    KillNode { node: usize, leader: bool },
    PauseNode(usize),
    PauseReplica(usize),
    WipeReplica(usize),
    PartitionNode(usize),
    DelayNode(usize, Duration),
    IsolateReplica(usize),
}

/// The system under test and every proxy the nemesis drives.
struct Cluster {
    nats: Nats,
    /// (from, to, proxy) for each route, one per direction.
    routes: Vec<(usize, usize, Proxy)>,
    /// `links[r][n]`: replica `r`'s connection to node `n`.
    links: Vec<Vec<Proxy>>,
    /// `fronts[r]`: the clients' connection to replica `r`.
    fronts: Vec<Proxy>,
    replicas: Vec<Process>,
}

fn local(port: u16) -> SocketAddr {
    SocketAddr::from(([127, 0, 0, 1], port))
}

fn addr_of(url: &str) -> SocketAddr {
    url.trim_start_matches("http://").parse().unwrap()
}

impl Cluster {
    async fn start() -> Cluster {
        let mut builder = Nats::builder(NODES).binary(NatsBinary::Current);
        let mut routes = Vec::new();
        for from in 0..NODES {
            for to in (0..NODES).filter(|&t| t != from) {
                let p = Proxy::start(local(builder.cluster_port(to))).await.unwrap();
                builder = builder.route(from, to, p.addr().port());
                routes.push((from, to, p));
            }
        }
        let mut links = Vec::new();
        for _ in 0..REPLICAS {
            let mut l = Vec::new();
            for n in 0..NODES {
                l.push(Proxy::start(local(builder.client_port(n))).await.unwrap());
            }
            links.push(l);
        }
        let nats = tokio::task::block_in_place(|| builder.start());
        let mut cluster = Cluster {
            nats,
            routes,
            links,
            fronts: Vec::new(),
            replicas: Vec::new(),
        };
        for r in 0..REPLICAS {
            let p = cluster.start_replica(r);
            cluster
                .fronts
                .push(Proxy::start(addr_of(&p.url)).await.unwrap());
            cluster.replicas.push(p);
        }
        cluster
    }

    /// Replica `r`'s process (not yet in `replicas`), through its links.
    fn start_replica(&self, r: usize) -> Process {
        let urls: Vec<String> = self.links[r]
            .iter()
            .map(|p| format!("nats://{}", p.addr()))
            .collect();
        let args = [
            "--nats",
            &urls.join(","),
            "--map",
            MAP,
            // Routes and clients see no advertised addresses here, so the cluster's size
            // cannot be learnt: say it.
            "--nats-replicas",
            "3",
            // Snapshots, so that a replica restarted wiped starts from the newest one
            // instead of replaying the whole stream; the stream is kept whole for the
            // checker.
            "--snapshot-every-frames",
            "500",
            "--nats-keep-log",
        ]
        .map(str::to_owned);
        tokio::task::block_in_place(|| Process::serve(&args))
    }

    fn front_url(&self, r: usize) -> String {
        format!("http://{}", self.fronts[r].addr())
    }

    /// Direct URLs of the nodes (no proxy), for the test's own reads of the stream.
    fn direct_urls(&self) -> Vec<String> {
        self.nats.urls()
    }

    /// The stream leader's node, if a running node can tell within 2 s.
    async fn leader(&self) -> Option<usize> {
        let ask = async {
            let running = self.nats.nodes.iter().find(|n| n.pid().is_some())?;
            let client = async_nats::connect(running.url()).await.ok()?;
            let js = async_nats::jetstream::new(client);
            let mut stream = js.get_stream(format!("CANOPY_{MAP}")).await.ok()?;
            let info = stream.info().await.ok()?;
            let name = info.cluster.as_ref()?.leader.clone()?;
            self.nats.nodes.iter().position(|n| n.name() == name)
        };
        tokio::time::timeout(Duration::from_secs(2), ask)
            .await
            .ok()
            .flatten()
    }

    fn node_routes(&self, node: usize) -> impl Iterator<Item = &Proxy> {
        self.routes
            .iter()
            .filter(move |(f, t, _)| *f == node || *t == node)
            .map(|(_, _, p)| p)
    }

    fn inject(&mut self, fault: Fault) {
        match fault {
            Fault::KillNode { node, .. } => self.nats.nodes[node].kill(),
            Fault::PauseNode(n) => self.nats.nodes[n].pause(),
            Fault::PauseReplica(r) => signal(self.replicas[r].child.id(), "STOP"),
            Fault::WipeReplica(r) => self.replicas[r].kill(),
            Fault::PartitionNode(n) => self.node_routes(n).for_each(|p| p.set_mode(ProxyMode::Cut)),
            Fault::DelayNode(n, d) => self
                .node_routes(n)
                .for_each(|p| p.set_mode(ProxyMode::Delay(d))),
            Fault::IsolateReplica(r) => self.links[r]
                .iter()
                .for_each(|p| p.set_mode(ProxyMode::Cut)),
        }
    }

    fn heal(&mut self, fault: Fault) {
        match fault {
            Fault::KillNode { node, .. } => {
                tokio::task::block_in_place(|| self.nats.nodes[node].start())
            }
            Fault::PauseNode(n) => self.nats.nodes[n].resume(),
            Fault::PauseReplica(r) => signal(self.replicas[r].child.id(), "CONT"),
            Fault::WipeReplica(r) => {
                let p = self.start_replica(r);
                self.fronts[r].set_target(addr_of(&p.url));
                self.replicas[r] = p;
            }
            Fault::PartitionNode(n) | Fault::DelayNode(n, _) => {
                self.node_routes(n)
                    .for_each(|p| p.set_mode(ProxyMode::Pass));
            }
            Fault::IsolateReplica(r) => self.links[r]
                .iter()
                .for_each(|p| p.set_mode(ProxyMode::Pass)),
        }
    }
}

struct Settings {
    seed: u64,
    run: Duration,
    kinds: Kinds,
}

impl Settings {
    fn from_env() -> Settings {
        let var = |name: &str| std::env::var(name).ok().filter(|v| !v.is_empty());
        // CI runs one fixed seed (the faults' order is replayed, their timing is the
        // machine's); `CANOPY_FAULT_SEED=random` takes one from the clock.
        let seed = match var("CANOPY_FAULT_SEED").as_deref() {
            None => 1225,
            Some("random") => std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(1, |d| d.as_nanos() as u64),
            Some(s) => s
                .parse()
                .expect("CANOPY_FAULT_SEED: an integer or `random`"),
        };
        let seconds: u64 = var("CANOPY_FAULT_SECONDS")
            .map_or(25, |s| s.parse().expect("CANOPY_FAULT_SECONDS: an integer"));
        let kinds = match var("CANOPY_FAULT_KINDS").as_deref() {
            None | Some("all") => Kinds::All,
            Some("leader") => Kinds::Leader,
            Some("none") => Kinds::None,
            Some(other) => panic!("CANOPY_FAULT_KINDS={other}: all, leader or none"),
        };
        Settings {
            seed,
            run: Duration::from_secs(seconds),
            kinds,
        }
    }
}

fn below(rng: &mut SplitMix64, n: u64) -> u64 {
    rng.next_u64() % n
}

fn millis(rng: &mut SplitMix64, lo: u64, hi: u64) -> Duration {
    Duration::from_millis(lo + below(rng, hi - lo))
}

/// What the nemesis did: each fault with its start and end (seconds since the start).
#[derive(Debug, Default)]
struct FaultLog {
    faults: Vec<(Fault, f64, f64)>,
    /// For each kill of the stream's leader, seconds until the stream info named another.
    elections: Vec<f64>,
}

async fn nemesis(
    cluster: Arc<tokio::sync::Mutex<Cluster>>,
    settings: &Settings,
    start: Instant,
) -> FaultLog {
    let mut rng = SplitMix64::new(settings.seed);
    let mut log = FaultLog::default();
    if settings.kinds == Kinds::None {
        tokio::time::sleep(settings.run).await;
        return log;
    }
    while start.elapsed() < settings.run {
        let calm = if settings.kinds == Kinds::Leader {
            millis(&mut rng, 3000, 5000)
        } else {
            millis(&mut rng, 500, 2000)
        };
        tokio::time::sleep(calm).await;
        let mut c = cluster.lock().await;
        let fault = match (settings.kinds, below(&mut rng, 7)) {
            (Kinds::Leader, _) | (_, 0) => {
                let leader = settings.kinds == Kinds::Leader || rng.next_u64().is_multiple_of(2);
                let asked = if leader { c.leader().await } else { None };
                match asked {
                    Some(node) => Fault::KillNode { node, leader: true },
                    None => Fault::KillNode {
                        node: below(&mut rng, NODES as u64) as usize,
                        leader: false,
                    },
                }
            }
            (_, 1) => Fault::PauseNode(below(&mut rng, NODES as u64) as usize),
            (_, 2) => Fault::PauseReplica(below(&mut rng, REPLICAS as u64) as usize),
            (_, 3) => Fault::WipeReplica(below(&mut rng, REPLICAS as u64) as usize),
            (_, 4) => Fault::PartitionNode(below(&mut rng, NODES as u64) as usize),
            (_, 5) => Fault::DelayNode(
                below(&mut rng, NODES as u64) as usize,
                millis(&mut rng, 20, 300),
            ),
            _ => Fault::IsolateReplica(below(&mut rng, REPLICAS as u64) as usize),
        };
        let from = start.elapsed().as_secs_f64();
        let injected = Instant::now();
        c.inject(fault);
        let lasts = if settings.kinds == Kinds::Leader {
            // Down long enough for the other two to elect a leader without it.
            Duration::from_secs(10)
        } else {
            millis(&mut rng, 1000, 4000)
        };
        if let Fault::KillNode { node, leader: true } = fault {
            // How long NATS itself takes to elect another leader, as its stream info says.
            while injected.elapsed() < lasts {
                if c.leader().await.is_some_and(|n| n != node) {
                    log.elections.push(injected.elapsed().as_secs_f64());
                    break;
                }
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        }
        drop(c);
        tokio::time::sleep(lasts.saturating_sub(injected.elapsed())).await;
        cluster.lock().await.heal(fault);
        let to = start.elapsed().as_secs_f64();
        println!("nemesis: {fault:?} from {from:.1} s to {to:.1} s");
        log.faults.push((fault, from, to));
    }
    log
}

/// Everything the clients saw.
#[derive(Debug, Default)]
struct History {
    writes: Vec<Write>,
    reads: Vec<Read>,
    /// Each acknowledgement's (time since the start, latency).
    acks: Vec<(f64, Duration)>,
}

/// The frame labelled (`writer`, `seq`): a part of the VLP-16 rotation, moved (within a
/// few hundred metres); writer 0's every 25th frame is OctoMap's whole scan instead, over
/// 1 MB, which goes through the object store.
fn frame(parts: &[Frame], big: &Frame, writer: usize, seq: u64) -> Frame {
    if writer == 0 && seq % 25 == 24 {
        return Frame { seq, ..big.clone() };
    }
    let j = (seq * REPLICAS as u64 + writer as u64) % 1000;
    Frame {
        seq,
        ..stream_frame(parts, j)
    }
}

#[allow(clippy::too_many_arguments)]
async fn writer(
    w: usize,
    client: MapClient,
    start: Instant,
    stop: Arc<AtomicBool>,
    history: Arc<Mutex<History>>,
    floor: Arc<AtomicU64>,
    parts: Arc<Vec<Frame>>,
    big: Arc<Frame>,
) {
    let options = IngestOptions {
        sensor_id: format!("w{w}"),
        ..IngestOptions::default()
    };
    let mut next = 0;
    while !stop.load(Ordering::Relaxed) {
        let seqs: Vec<u64> = (next..next + BATCH).collect();
        next += BATCH;
        let frames: Vec<Result<Frame, RecordingError>> = seqs
            .iter()
            .map(|&s| Ok(frame(&parts, &big, w, s)))
            .collect();
        let invoked = start.elapsed().as_secs_f64();
        let mut acked: HashMap<u64, (u64, f64)> = HashMap::new();
        let result = client
            .ingest(frames, &options, |a| {
                let now = start.elapsed().as_secs_f64();
                acked.insert(a.sequence, (a.map_version, now));
                floor.fetch_max(a.map_version, Ordering::Relaxed);
                history.lock().unwrap().acks.push((now, a.latency));
            })
            .await;
        let completed = start.elapsed().as_secs_f64();
        {
            let mut h = history.lock().unwrap();
            for seq in seqs {
                let (outcome, done) = match (acked.get(&seq), &result) {
                    (Some(&(version, at)), _) => (Outcome::Acked { version }, at),
                    // A broken connection (an `Unknown` status naming HTTP/2, or a
                    // `Cancelled` one naming a closed connection) is no refusal: the
                    // frame's fate is unknown.
                    (None, Err(e)) if e.status().is_some_and(|s| !broke_off(s)) => (
                        Outcome::Refused {
                            status: e.to_string(),
                        },
                        completed,
                    ),
                    (None, Err(e)) => (Outcome::Unknown { why: e.to_string() }, completed),
                    (None, Ok(_)) => (
                        Outcome::Unknown {
                            why: "the call ended without its acknowledgement".into(),
                        },
                        completed,
                    ),
                };
                h.writes.push(Write {
                    writer: w,
                    frame: FrameLabel {
                        sensor: options.sensor_id.clone(),
                        sequence: seq,
                    },
                    invoked_s: invoked,
                    completed_s: done,
                    outcome,
                    // One node at a time is faulty: a quorum is always up.
                    quorum_up: true,
                });
            }
        }
        if result.is_err() {
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    }
}

/// Queries a random replica with the highest version acknowledged so far as the floor.
async fn reader(
    urls: Vec<String>,
    start: Instant,
    stop: Arc<AtomicBool>,
    history: Arc<Mutex<History>>,
    floor: Arc<AtomicU64>,
    seed: u64,
) {
    let mut rng = SplitMix64::new(seed ^ 0x5EAD);
    while !stop.load(Ordering::Relaxed) {
        let first = below(&mut rng, urls.len() as u64) as usize;
        let min_version = floor.load(Ordering::Relaxed);
        let invoked_s = start.elapsed().as_secs_f64();
        // A random replica first; on an error or no answer in 1 s, the next, as a client
        // with a failover list would: at most one try of each.
        let mut tried = (first, Err(String::new()));
        for i in 0..urls.len() {
            let replica = (first + i) % urls.len();
            let outcome = read_once(urls[replica].clone(), min_version).await;
            let answered = outcome.is_ok();
            tried = (replica, outcome);
            if answered {
                break;
            }
        }
        let (replica, outcome) = tried;
        history.lock().unwrap().reads.push(Read {
            reader: 0,
            replica,
            min_version,
            invoked_s,
            completed_s: start.elapsed().as_secs_f64(),
            outcome,
        });
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// One QueryBoxes of the test's box with `min_map_version`, on a fresh connection to `url`:
/// the version answered, or the error (no answer within 1 s is one).
async fn read_once(url: String, min_version: u64) -> Result<u64, String> {
    let call = async move {
        let mut raw = MapServiceClient::connect(url)
            .await
            .map_err(|e| e.to_string())?;
        let request = pb::QueryBoxesRequest {
            boxes: vec![a_box()],
            min_map_version: min_version,
        };
        raw.query_boxes(request)
            .await
            .map(|r| r.into_inner().map_version)
            .map_err(|s| s.to_string())
    };
    tokio::time::timeout(Duration::from_secs(1), call)
        .await
        .unwrap_or_else(|_| Err("no answer in 1 s".into()))
}

/// Every record in the stream, as the checker sees it, and the engine's `.ot` of them fed
/// in order.
async fn read_stream(urls: Vec<String>) -> (Vec<StoredFrame>, Vec<u8>) {
    let config = ReplicaConfig {
        stream_replicas: Some(NODES),
        ..ReplicaConfig::new(urls, MAP)
    };
    let log = Log::open(&config).await.unwrap();
    let last = log.last_sequence().await.unwrap();
    let mut follower = log.follow(1).await.unwrap();
    let mut stored = Vec::new();
    let mut map = OccupancyMap::new(0.1).unwrap();
    while (stored.len() as u64) < last {
        let d = tokio::time::timeout(Duration::from_secs(30), follower.next())
            .await
            .expect("the stream's records within 30 s")
            .expect("a record")
            .unwrap();
        let Entry::Frame(f) = d.entry else {
            panic!("record {}: not a frame: {:?}", d.sequence, d.entry)
        };
        apply_scan(&mut map, &f.scan);
        stored.push(StoredFrame {
            version: d.sequence,
            frame: FrameLabel {
                sensor: f.sensor_id,
                sequence: f.sequence,
            },
            key: f.key.map(|k| k.to_string()),
        });
    }
    let mut ot = Vec::new();
    map.write_ot(&mut ot).unwrap();
    (stored, ot)
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

/// The time from each kill of the stream's leader to the first acknowledgement of a frame
/// sent after it (frames in flight at the kill may have been stored before it).
fn unavailability(log: &FaultLog, acks: &[(f64, Duration)]) -> Vec<f64> {
    log.faults
        .iter()
        .filter(|(f, _, _)| matches!(f, Fault::KillNode { leader: true, .. }))
        .filter_map(|&(_, from, _)| {
            acks.iter()
                .filter(|&&(at, latency)| at - latency.as_secs_f64() > from)
                .map(|&(at, _)| at)
                .reduce(f64::min)
                .map(|at| at - from)
        })
        .collect()
}

/// Random faults, a recorded history and a checker (see the module docs). Runs against
/// the pinned `nats-server` release.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn no_acknowledged_frame_is_lost_or_applied_twice_under_random_faults() {
    let settings = Settings::from_env();
    let seed = settings.seed;
    println!(
        "fault-injection seed {seed} (CANOPY_FAULT_SEED={seed} replays it), {} s, faults {:?}",
        settings.run.as_secs(),
        settings.kinds
    );
    let limit = settings.run + Duration::from_secs(300);
    tokio::time::timeout(limit, run(settings))
        .await
        .unwrap_or_else(|_| panic!("seed {seed}: the run exceeded {limit:?}"));
}

async fn run(settings: Settings) {
    let seed = settings.seed;
    let cluster = Cluster::start().await;
    let front_urls: Vec<String> = (0..REPLICAS).map(|r| cluster.front_url(r)).collect();
    let direct = cluster.direct_urls();
    let mut clients = Vec::new();
    for w in 0..REPLICAS {
        // Writer w's replica first, then the others.
        let urls: Vec<String> = (0..REPLICAS)
            .map(|i| front_urls[(w + i) % REPLICAS].clone())
            .collect();
        let client = MapClient::connect_any(&urls, &ConnectOptions::default())
            .await
            .unwrap();
        client
            .wait_until_serving(Duration::from_secs(60))
            .await
            .unwrap();
        clients.push(client);
    }
    let cluster = Arc::new(tokio::sync::Mutex::new(cluster));
    let history = Arc::new(Mutex::new(History::default()));
    let stop = Arc::new(AtomicBool::new(false));
    let floor = Arc::new(AtomicU64::new(0));
    let parts = Arc::new(parts());
    let big = {
        let path = canopy_tests::data_dir().join("octomap_scan/scans.graph");
        let f = canopy_client::recording::open(&path)
            .unwrap()
            .next()
            .unwrap()
            .unwrap();
        Arc::new(f)
    };
    let start = Instant::now();
    let mut tasks = Vec::new();
    for (w, client) in clients.into_iter().enumerate() {
        tasks.push(tokio::spawn(writer(
            w,
            client,
            start,
            Arc::clone(&stop),
            Arc::clone(&history),
            Arc::clone(&floor),
            Arc::clone(&parts),
            Arc::clone(&big),
        )));
    }
    tasks.push(tokio::spawn(reader(
        front_urls.clone(),
        start,
        Arc::clone(&stop),
        Arc::clone(&history),
        Arc::clone(&floor),
        seed,
    )));
    let faults = nemesis(Arc::clone(&cluster), &settings, start).await;
    let faulted_s = start.elapsed().as_secs_f64();
    stop.store(true, Ordering::Relaxed);
    for t in tasks {
        t.await.unwrap();
    }
    let (stored, want) = read_stream(direct).await;
    let last = stored.last().map_or(0, |s| s.version);
    // Every client task has ended.
    let h = std::mem::take(&mut *history.lock().unwrap());
    let verdict = check(&h.writes, &h.reads, &stored);
    println!("seed {seed}: {verdict}");
    let mut failed_reads = std::collections::BTreeMap::<String, usize>::new();
    for r in &h.reads {
        if let Err(e) = &r.outcome {
            *failed_reads
                .entry(e.chars().take(80).collect())
                .or_default() += 1;
        }
    }
    let mut failed_reads: Vec<_> = failed_reads.into_iter().collect();
    failed_reads.sort_by_key(|(_, n)| std::cmp::Reverse(*n));
    for (e, n) in failed_reads.iter().take(5) {
        println!("seed {seed}: {n} reads failed on every replica, the last with: {e}");
    }

    let mut latencies: Vec<f64> = h.acks.iter().map(|(_, l)| l.as_secs_f64()).collect();
    latencies.sort_by(f64::total_cmp);
    let mut down = unavailability(&faults, &h.acks);
    down.sort_by(f64::total_cmp);
    let mut elections = faults.elections.clone();
    elections.sort_by(f64::total_cmp);
    println!(
        "seed {seed}: {} faults in {faulted_s:.1} s; {} acks, {:.1} frames/s; ack latency \
         p50 {:.3} s, p99 {:.3} s, max {:.3} s; leader kills {}: first ack after p50 {:.2} s, \
         worst {:.2} s; a new leader named after p50 {:.2} s, worst {:.2} s ({} seen); \
         writes refused {}, unknown {}",
        faults.faults.len(),
        h.acks.len(),
        h.acks.len() as f64 / faulted_s,
        quantile(&latencies, 0.5),
        quantile(&latencies, 0.99),
        latencies.last().copied().unwrap_or(f64::NAN),
        down.len(),
        quantile(&down, 0.5),
        down.last().copied().unwrap_or(f64::NAN),
        quantile(&elections, 0.5),
        elections.last().copied().unwrap_or(f64::NAN),
        elections.len(),
        verdict.refused,
        verdict.unknown,
    );
    assert!(verdict.is_valid(), "seed {seed}: {verdict}");
    assert!(verdict.acked > 0, "seed {seed}: nothing was acknowledged");
    let c = cluster.lock().await;
    for (r, replica) in c.replicas.iter().enumerate() {
        for (n, what) in warnings(&replica.output()).iter().take(8) {
            println!("seed {seed}: replica {r} (since its last start) warned {n} times: {what}");
        }
    }
    for r in 0..REPLICAS {
        let url = c.front_url(r);
        reached_or_dump(&c.replicas[r], last).await;
        assert!(
            ot_at(&url, last).await == want,
            "seed {seed}: replica {r} differs from the engine fed the stream"
        );
    }
}

/// A process's `WARN` and `ERROR` lines by message (their fields left out), most frequent
/// first: what a replica met during the run.
fn warnings(output: &str) -> Vec<(usize, String)> {
    let mut by_message = std::collections::BTreeMap::<String, usize>::new();
    for line in output.lines() {
        let Some(level) = ["WARN", "ERROR"].into_iter().find(|l| line.contains(l)) else {
            continue;
        };
        let after = line.split_once(": ").map_or(line, |(_, m)| m);
        let message: Vec<&str> = after
            .split(' ')
            .take_while(|word| !word.contains('='))
            .collect();
        *by_message
            .entry(format!("{level} {}", message.join(" ")))
            .or_default() += 1;
    }
    let mut out: Vec<(usize, String)> = by_message.into_iter().map(|(m, n)| (n, m)).collect();
    out.sort_by_key(|(n, _)| std::cmp::Reverse(*n));
    out
}

/// Whether an ingest call's status says its connection broke (an `Unknown` status naming
/// HTTP/2, or a `Cancelled` one naming a closed connection), leaving its frames' fate
/// unknown, rather than a refusal.
fn broke_off(s: &tonic::Status) -> bool {
    let text = match std::error::Error::source(s) {
        Some(cause) => format!("{}: {}", s.message(), canopy_proto::error_chain(cause)),
        None => s.message().to_owned(),
    };
    (s.code() == tonic::Code::Unknown && text.starts_with("h2 protocol error"))
        || (s.code() == tonic::Code::Cancelled && text.contains("connection closed"))
}
