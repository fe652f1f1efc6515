//! The ROS 2 node's latency: the Ouster bag (three 1.7 MB clouds, 107k points each) and the
//! VLP-16 bag played from Python (Cyclone DDS) at 10 Hz, looped and restamped to the time
//! of publication, into `canopy-ros2` with its in-process server at 0.1 m; from each
//! cloud's stamp (its publication) to the server's acknowledgement of it (the node's own
//! measure, printed when it stops), p50 and p99, and the clouds dropped. Each setting runs
//! `ROUNDS` times, interleaved; medians.
//!
//! `cargo build --release -p canopy-ros2 -p canopy-server && cargo bench -p canopy-tests --bench ros2`
//! (`CANOPY_ROS2_CLOUDS`, default 150: clouds per run).

#![allow(clippy::unwrap_used)]

use canopy_tests::data_dir;
use canopy_tests::ros2::{peer, RosNode};

const ROUNDS: usize = 3;

/// The settings: a name, the recording, and the node's `-p` arguments.
const SETTINGS: [(&str, &str, &[&str]); 4] = [
    ("Ouster, best effort (default)", "ouster_os1_128", &[]),
    (
        "Ouster, reliable",
        "ouster_os1_128",
        &["cloud_in_reliable:=true"],
    ),
    (
        "Ouster, reliable, max_range 30 m",
        "ouster_os1_128",
        &["cloud_in_reliable:=true", "sensor_model.max_range:=30.0"],
    ),
    ("VLP-16, best effort (default)", "velodyne_vlp16", &[]),
];

#[derive(Debug, Default, Clone, Copy)]
struct Run {
    received: u64,
    ingested: u64,
    p50_ms: f64,
    p99_ms: f64,
}

/// The numbers of a node's summary line.
fn parse(summary: &str) -> Run {
    let after = |key: &str| -> f64 {
        let at = summary
            .find(key)
            .unwrap_or_else(|| panic!("{key:?} in {summary}"));
        let rest = &summary[at + key.len()..];
        let end = rest
            .find(|c: char| !(c.is_ascii_digit() || c == '.'))
            .unwrap_or(rest.len());
        rest[..end].parse().unwrap()
    };
    Run {
        received: after("clouds received ") as u64,
        ingested: after("ingested ") as u64,
        p50_ms: after("p50 "),
        p99_ms: after("p99 "),
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let clouds: usize = std::env::var("CANOPY_ROS2_CLOUDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(150);
    let bag = |rec: &str| {
        std::fs::read_dir(data_dir().join(rec).join("ros2/bag_sqlite3"))
            .unwrap()
            .map(|e| e.unwrap().path())
            .find(|p| p.extension().is_some_and(|e| e == "db3"))
            .unwrap()
    };
    // The Ouster bag has three clouds, the VLP-16 bag one.
    let loops = |rec: &str| {
        let per_loop = if rec == "ouster_os1_128" { 3 } else { 1 };
        clouds.div_ceil(per_loop)
    };
    let mut results: Vec<Vec<Run>> = vec![Vec::new(); SETTINGS.len()];
    for round in 0..ROUNDS {
        for (i, (name, rec, params)) in SETTINGS.iter().enumerate() {
            let domain = 90 + u16::try_from(i).unwrap();
            let mut args = vec![
                "--ros-args",
                "-r",
                "cloud_in:=/points",
                "-p",
                "frame_id:=odom",
                "-p",
                "resolution:=0.1",
            ];
            for p in *params {
                args.extend(["-p", p]);
            }
            let mut node = RosNode::start(domain, &args);
            let (bag, n) = (bag(rec), loops(rec).to_string());
            let out = peer(
                domain,
                &[
                    "play",
                    bag.to_str().unwrap(),
                    "--cloud-topic",
                    "/points",
                    "--rate",
                    "10",
                    "--loops",
                    &n,
                    "--restamp",
                    "--linger",
                    "3",
                ],
            );
            let played = String::from_utf8_lossy(&out.stdout).trim().to_owned();
            assert!(
                out.status.success(),
                "{played}\n{}",
                String::from_utf8_lossy(&out.stderr)
            );
            let run = parse(&node.stop());
            println!(
                "round {round} {name:<28} {played}; node received {}, ingested {}, p50 {:.1} ms, \
                 p99 {:.1} ms",
                run.received, run.ingested, run.p50_ms, run.p99_ms
            );
            results[i].push(run);
        }
    }
    println!("\n| setting | clouds published | received | ingested (dropped) | p50 | p99 |");
    println!("|---|---|---|---|---|---|");
    for ((name, _, _), runs) in SETTINGS.iter().zip(&results) {
        let sent = clouds;
        let received: Vec<f64> = runs.iter().map(|r| r.received as f64).collect();
        let ingested: Vec<f64> = runs.iter().map(|r| r.ingested as f64).collect();
        println!(
            "| {name} | {sent} | {} | {} ({}) | {:.1} ms | {:.1} ms |",
            median(received),
            median(ingested.clone()),
            clouds as f64 - median(ingested),
            median(runs.iter().map(|r| r.p50_ms).collect()),
            median(runs.iter().map(|r| r.p99_ms).collect()),
        );
    }
}
