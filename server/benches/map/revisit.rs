//! The revisit section: many scans of the same enclosed space, mostly short rays.
//!
//! Built from the Ouster OS1-128 recording (`../shared/data/ouster_os1_128`, KITTI layout):
//! each scan's points farther than [`CUT_M`] from the sensor are dropped (not cut: a
//! dropped point gives no ray, so what is left are the short rays of the space around the
//! sensor), and the scans are replayed [`FRAMES`] times in turn, frame `k` at its scan's
//! pose moved by `k` small steps of a walking sensor: [`STEP_M`] along x and y and
//! [`STEP_YAW_DEG`] of yaw about the sensor each. Most rays then cross voxels that earlier
//! frames already made free. The same frames go to every engine: to Canopy as world
//! points, to the peers as a KITTI folder under `target/` (sensor-frame points, the
//! stepped poses), which their harnesses insert unchanged.

use std::fs;
use std::path::PathBuf;
use std::time::Instant;

use canopy_server::map::{InsertMode, OccupancyMap, RayWalk, Scan};

use super::peers::{work_dir, Peers, ALL};
use super::{data_dir, Scans};

/// Points farther than this from the sensor are dropped, metres.
pub(crate) const CUT_M: f32 = 30.0;
/// Frames replayed (the recording's scans in turn).
const FRAMES: usize = 30;
/// Per frame, the walk's step along x and along y, metres, and its yaw, degrees.
const STEP_M: f64 = 0.04;
const STEP_YAW_DEG: f64 = 0.5;

/// The frames, and the KITTI folder that holds them for the peers (removed when dropped).
pub(crate) struct Revisit {
    pub scans: Scans,
    pub kitti: PathBuf,
}

impl Drop for Revisit {
    fn drop(&mut self) {
        let _ = fs::remove_dir_all(&self.kitti);
    }
}

/// A KITTI pose (3×4, row-major) as rotation and translation.
fn pose(line: &str) -> Option<([[f64; 3]; 3], [f64; 3])> {
    let v: Vec<f64> = line
        .split_whitespace()
        .map(|s| s.parse().ok())
        .collect::<Option<_>>()?;
    if v.len() != 12 {
        return None;
    }
    let r = [[v[0], v[1], v[2]], [v[4], v[5], v[6]], [v[8], v[9], v[10]]];
    Some((r, [v[3], v[7], v[11]]))
}

/// Loads the Ouster recording's scans and poses, cuts and steps them (module docs), and
/// writes the peers' folder.
pub(crate) fn load_revisit() -> Result<Revisit, String> {
    let src = data_dir().join("ouster_os1_128");
    let poses = fs::read_to_string(src.join("poses.txt")).map_err(|e| e.to_string())?;
    let poses: Vec<_> = poses
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| pose(l).ok_or_else(|| format!("bad pose line {l:?}")))
        .collect::<Result<_, _>>()?;
    let mut clouds = Vec::new();
    for i in 0..poses.len() {
        let bin = src.join(format!("velodyne/{i:06}.bin"));
        let bytes = fs::read(&bin).map_err(|e| format!("{}: {e}", bin.display()))?;
        let cloud: Vec<[f32; 3]> = bytes
            .chunks_exact(16)
            .map(|c| {
                let f = |k: usize| f32::from_le_bytes([c[k], c[k + 1], c[k + 2], c[k + 3]]);
                [f(0), f(4), f(8)]
            })
            .filter(|p| {
                p.iter().all(|c| c.is_finite())
                    && p.iter().map(|c| c * c).sum::<f32>() <= CUT_M * CUT_M
            })
            .collect();
        clouds.push(cloud);
    }
    let kitti = work_dir().join(format!("ouster-revisit.{}", std::process::id()));
    let _ = fs::remove_dir_all(&kitti);
    fs::create_dir_all(kitti.join("velodyne")).map_err(|e| e.to_string())?;
    let mut text = String::new();
    let mut frames = Vec::new();
    for k in 0..FRAMES {
        let (r0, t0) = poses[k % poses.len()];
        let yaw = (STEP_YAW_DEG * k as f64).to_radians();
        let (s, c) = yaw.sin_cos();
        let rz = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]];
        let r: [[f64; 3]; 3] = std::array::from_fn(|i| {
            std::array::from_fn(|j| (0..3).map(|m| rz[i][m] * r0[m][j]).sum())
        });
        let t = [t0[0] + STEP_M * k as f64, t0[1] + STEP_M * k as f64, t0[2]];
        let cloud = &clouds[k % clouds.len()];
        let world: Vec<[f32; 3]> = cloud
            .iter()
            .map(|p| {
                std::array::from_fn(|i| {
                    ((0..3).map(|j| r[i][j] * f64::from(p[j])).sum::<f64>() + t[i]) as f32
                })
            })
            .collect();
        frames.push(Scan::world(world, t.map(|x| x as f32)));
        let mut bin = Vec::with_capacity(cloud.len() * 16);
        for p in cloud {
            for x in [p[0], p[1], p[2], 0.0] {
                bin.extend_from_slice(&x.to_le_bytes());
            }
        }
        fs::write(kitti.join(format!("velodyne/{k:06}.bin")), bin).map_err(|e| e.to_string())?;
        let row = |i: usize| {
            format!(
                "{:.12e} {:.12e} {:.12e} {:.12e}",
                r[i][0], r[i][1], r[i][2], t[i]
            )
        };
        text.push_str(&format!("{} {} {}\n", row(0), row(1), row(2)));
    }
    fs::write(kitti.join("poses.txt"), text).map_err(|e| e.to_string())?;
    let points = frames.iter().map(|f| f.points.len()).sum();
    Ok(Revisit {
        scans: Scans {
            name: "ouster_revisit",
            graph: src.join("scans.graph"),
            frames,
            points,
        },
        kitti,
    })
}

/// Seconds Canopy takes to insert every frame into one map from empty, on `threads`.
fn time_canopy(scans: &Scans, threads: usize, mode: InsertMode) -> f64 {
    let mut map = OccupancyMap::new(0.1).expect("map");
    map.set_threads(threads);
    let s = Instant::now();
    for scan in &scans.frames {
        map.insert_scan(scan, mode).expect("insert");
    }
    s.elapsed().as_secs_f64()
}

/// Canopy's and each peer's times for the whole replay, taking turns repetition by
/// repetition: Canopy's fastest mode first, then its AVX2 lane walk (where the fastest is
/// the AVX-512 one), then its early-terminating walk (one thread: it walks rays one by
/// one), then the peers' in [`ALL`]'s order.
pub(crate) fn time_revisit(
    r: &Revisit,
    peers: &Peers,
    reps: usize,
    threads: usize,
) -> Vec<Vec<f64>> {
    let mut times = vec![Vec::new(); 3 + ALL.len()];
    for _ in 0..reps {
        times[0].push(time_canopy(&r.scans, threads, InsertMode::fastest()));
        if RayWalk::Lanes4.available() && RayWalk::best() != RayWalk::Lanes4 {
            let avx2 = InsertMode::Update(RayWalk::Lanes4);
            times[1].push(time_canopy(&r.scans, threads, avx2));
        }
        times[2].push(time_canopy(&r.scans, 1, InsertMode::EarlyTermination));
        peers.each(&mut times[3..], |p| peers.insert(p, &r.kitti));
    }
    times
}
