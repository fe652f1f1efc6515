//! The `canopy` binary against a real server on 127.0.0.1:0 serving a synthetic world.
//!
//! Cargo gives a test only its own crate's binaries, so the `canopy` binary is found next
//! to this test's executable: `cargo test --workspace` builds it (for the client crate's
//! own tests) before any test runs.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use canopy_client::{MapClient, MapFormat};
use canopy_server::plan::worlds::walls_with_doors;
use canopy_server::service::ServiceConfig;
use canopy_tests::workspace_binary;

use crate::service::{bounded, Server};

fn canopy_binary() -> PathBuf {
    workspace_binary("canopy", "canopy-client")
}

/// Runs `canopy --server <url> <args>` off the runtime (the server keeps serving).
async fn canopy(url: &str, args: &[&str]) -> Output {
    let mut command = Command::new(canopy_binary());
    command.arg("--server").arg(url).args(args);
    tokio::task::spawn_blocking(move || command.output().expect("run canopy"))
        .await
        .unwrap()
}

fn png_ok(path: &Path) -> usize {
    let png = std::fs::read(path).expect("the picture was written");
    assert!(png.starts_with(b"\x89PNG\r\n\x1a\n"));
    png.len()
}

fn num(v: f64) -> String {
    format!("{v}")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn canopy_plan_prints_json_and_a_summary_and_draws_the_plan() {
    bounded(async {
        let world = walls_with_doors(2, 0.1, 2).unwrap();
        let server = Server::start(ServiceConfig::default()).await;
        let url = format!("http://{}", server.addr);
        let client = MapClient::connect(&url).await.unwrap();
        let mut ot = Vec::new();
        world.map.write_ot(&mut ot).unwrap();
        client.import(MapFormat::Ot, &ot).await.unwrap();
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("plan.png");
        let (s, g) = (world.start_m, world.goal_m);
        let (sx, sy, sz, gx, gy, gz) = (
            num(s[0]),
            num(s[1]),
            num(s[2]),
            num(g[0]),
            num(g[1]),
            num(g[2]),
        );
        let out_s = out.to_str().unwrap().to_owned();
        let plan_args = |json: bool| {
            let mut a = vec![
                "plan", "--from", &sx, &sy, &sz, "--to", &gx, &gy, &gz, "--radius", "0.25",
                "--vmax", "1.5", "--out", &out_s,
            ];
            if json {
                a.push("--json");
            }
            a.into_iter().map(str::to_owned).collect::<Vec<_>>()
        };

        // --json: stdout is the reply alone; its trajectory starts and ends where asked.
        let args = plan_args(true);
        let run = canopy(&url, &args.iter().map(String::as_str).collect::<Vec<_>>()).await;
        let stdout = String::from_utf8_lossy(&run.stdout);
        let stderr = String::from_utf8_lossy(&run.stderr);
        assert!(run.status.success(), "{stdout}\n{stderr}");
        let json: serde_json::Value = serde_json::from_str(&stdout).expect("stdout is JSON alone");
        assert_eq!(json["status"], "SUCCESS", "{json}");
        let segments = json["segments"].as_array().unwrap();
        assert!(!segments.is_empty());
        assert_eq!(
            segments[0]["control_points_m"].as_array().map(Vec::len),
            Some(6)
        );
        let first = &segments[0]["control_points_m"][0];
        let last_seg = &segments[segments.len() - 1]["control_points_m"];
        let last = &last_seg[last_seg.as_array().unwrap().len() - 1];
        for i in 0..3 {
            assert!((first[i].as_f64().unwrap() - s[i]).abs() < 1e-6);
            assert!((last[i].as_f64().unwrap() - g[i]).abs() < 1e-6);
        }
        assert!(json["stats"]["path_queries"].as_u64().unwrap() > 0);
        assert!(png_ok(&out) > 1000);
        assert!(stderr.contains("wrote"), "{stderr}");

        // The summary.
        std::fs::remove_file(&out).unwrap();
        let args = plan_args(false);
        let run = canopy(&url, &args.iter().map(String::as_str).collect::<Vec<_>>()).await;
        let stdout = String::from_utf8_lossy(&run.stdout);
        assert!(run.status.success(), "{stdout}");
        for want in [
            "status        SUCCESS",
            "corridor boxes",
            "range queries",
            "wrote",
        ] {
            assert!(stdout.contains(want), "{want:?} missing from:\n{stdout}");
        }
        png_ok(&out);

        // A goal inside a wall: the status and message, exit code 1.
        let run = canopy(
            &url,
            &[
                "plan", "--from", &sx, &sy, &sz, "--to", "10", "0.35", "1", "--out", &out_s,
            ],
        )
        .await;
        let stdout = String::from_utf8_lossy(&run.stdout);
        let stderr = String::from_utf8_lossy(&run.stderr);
        assert_eq!(run.status.code(), Some(1), "{stdout}\n{stderr}");
        assert!(stdout.contains("GOAL_BLOCKED"), "{stdout}");
        assert!(stderr.contains("goal is blocked"), "{stderr}");

        // Bad arguments never reach the server.
        let run = canopy(&url, &["plan", "--from", "0", "0", "--to", "1", "1", "1"]).await;
        assert_eq!(run.status.code(), Some(2));
        server.stop().await;
    })
    .await;
}
