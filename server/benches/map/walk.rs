//! The walk section and the walk's floor: scan updates computed apart from the map.

use std::time::Instant;

use canopy_server::map::reference;
use canopy_server::map::{OccupancyMap, RayWalk, ScanWalker};

use crate::common::median;

use super::{ms, Scans};

/// Seconds to compute the scan updates of every frame of a recording with `walk`.
fn time_updates(scans: &Scans, walk: RayWalk) -> f64 {
    let grid = *OccupancyMap::new(0.1).expect("map").grid();
    let mut walker = ScanWalker::new(walk).expect("walker");
    let s = Instant::now();
    for scan in &scans.frames {
        let update = walker.compute(&grid, scan, &mut || {}).expect("update");
        assert_eq!(update.walk(), walk, "the {walk} walk did not run");
        walker.recycle(std::hint::black_box(update));
    }
    s.elapsed().as_secs_f64()
}

/// The service's walk (scan updates computed apart from the map): one ray at a time
/// against the lane walks this CPU has (eight rays in AVX-512, four in AVX2), runs
/// alternating.
pub(crate) fn walk_bench(all: &[Scans], reps: usize, out: &mut impl FnMut(String)) {
    out("### Scan updates computed apart from the map (the service's walk), 0.1 m\n".into());
    let walks: Vec<(RayWalk, &str)> = [
        (RayWalk::Lanes8, "8 lanes (AVX-512)"),
        (RayWalk::Lanes4, "4 lanes (AVX2)"),
    ]
    .into_iter()
    .filter(|(w, _)| w.available())
    .collect();
    if walks.is_empty() {
        out("This CPU has no lanes: only the scalar walk runs.\n".into());
        return;
    }
    let mut head = String::from("| recording | scalar walk |");
    let mut rule = String::from("|---|---|");
    for (_, name) in &walks {
        head.push_str(&format!(" {name} | scalar / {name} |"));
        rule.push_str("---|---|");
    }
    out(head);
    out(rule);
    for scans in all {
        let r = if scans.name == "ouster_os1_128" {
            reps.min(3)
        } else {
            reps * 3
        };
        let mut times = vec![Vec::new(); walks.len() + 1];
        for _ in 0..r {
            times[0].push(time_updates(scans, RayWalk::Scalar));
            for (i, (w, _)) in walks.iter().enumerate() {
                times[i + 1].push(time_updates(scans, *w));
            }
        }
        let scalar = median(&times[0]);
        let mut row = format!("| {} | {} |", scans.name, ms(scalar));
        for t in &times[1..] {
            let m = median(t);
            row.push_str(&format!(" {} | {:.2}x |", ms(m), scalar / m));
        }
        out(row);
    }
    out(String::new());
}

/// A recording's voxel steps and its fastest walk's time per step.
pub(crate) struct Floor {
    pub(crate) name: &'static str,
    pub(crate) scans: usize,
    pub(crate) steps: u64,
    pub(crate) walk: RayWalk,
    pub(crate) ns_per_step: f64,
}

/// The voxel steps of the recording's rays: each ray's exact walk steps from voxel to voxel,
/// from the origin's to the end's. `reference::ray_keys` (the naive walk) lists the
/// origin's voxel and each one stepped into before the end's: as many keys as steps.
pub(crate) fn voxel_steps(scans: &Scans) -> u64 {
    let grid = *OccupancyMap::new(0.1).expect("map").grid();
    scans
        .frames
        .iter()
        .map(|f| {
            let o = f.origin_world();
            f.points
                .iter()
                .map(|p| reference::ray_keys(&grid, o, *p).len() as u64)
                .sum::<u64>()
        })
        .sum()
}

/// Per recording, its voxel steps and the best nanoseconds per step measured: the fastest
/// repetition of the fastest walk, the walks this CPU has alternating, repetition by
/// repetition (as in the walk section). The best, not the median: a floor is what the walk
/// can reach, and this machine's noise only ever adds time.
pub(crate) fn walk_floors(all: &[Scans], reps: usize) -> Vec<Floor> {
    let walks: Vec<RayWalk> = RayWalk::ALL.into_iter().filter(|w| w.available()).collect();
    all.iter()
        .map(|scans| {
            let steps = voxel_steps(scans);
            let r = if scans.name == "ouster_os1_128" {
                reps.min(3)
            } else {
                reps
            };
            let mut times = vec![Vec::new(); walks.len()];
            for _ in 0..r {
                for (t, w) in times.iter_mut().zip(&walks) {
                    t.push(time_updates(scans, *w));
                }
            }
            let (walk, secs) = walks
                .iter()
                .zip(&times)
                .map(|(w, t)| (*w, t.iter().copied().fold(f64::INFINITY, f64::min)))
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .unwrap_or((RayWalk::Scalar, f64::NAN));
            Floor {
                name: scans.name,
                scans: scans.frames.len(),
                steps,
                walk,
                ns_per_step: secs * 1e9 / steps.max(1) as f64,
            }
        })
        .collect()
}
