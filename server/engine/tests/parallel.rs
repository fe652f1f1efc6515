//! A scan's update walked on several threads against the one-thread walk: for 1 to 8
//! threads the update is `==` the one-thread update and the map it makes is the same,
//! voxel for voxel and byte for byte in `.ot`, on the three recordings and on random
//! scenes, for every walk this CPU runs.

#![allow(clippy::unwrap_used)]

use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};

use canopy_engine::map::{
    BoxState, Grid, InsertMode, OccupancyMap, RayWalk, Scan, ScanUpdate, ScanWalker,
    MIN_SHARE_RAYS, PAUSE_RAYS,
};
use proptest::prelude::*;

mod common;
use common::scene::{point, scene};

/// Every walk this CPU runs; those it lacks are reported as skipped.
fn walks(test: &str) -> Vec<RayWalk> {
    RayWalk::ALL
        .into_iter()
        .filter(|w| {
            let have = w.available();
            if !have {
                eprintln!("{test}: SKIPPED for the {w} walk: this CPU lacks it");
            }
            have
        })
        .collect()
}

/// The update of `scan` by `walk` on up to `threads` threads, `min_share` rays at least
/// per thread; also how many threads the walker split it across.
fn compute(
    walk: RayWalk,
    threads: usize,
    min_share: usize,
    grid: &Grid,
    scan: &Scan,
) -> (ScanUpdate, usize) {
    let mut walker = ScanWalker::new(walk).unwrap().with_threads(threads);
    walker.set_min_share(min_share);
    let update = walker.compute(grid, scan, &mut || {}).unwrap();
    assert_eq!(update.walk(), walk);
    // Every point of these scans is usable.
    let used = walker.threads_for(scan.points.len());
    (update, used)
}

/// The map of `scans` inserted one after the other by `walker`'s updates, each with the
/// bricks it would not change set aside first (as the service applies frames).
fn apply_all(walker: &mut ScanWalker, resolution: f64, scans: &[Scan]) -> OccupancyMap {
    let mut map = OccupancyMap::new(resolution).unwrap();
    let grid = *map.grid();
    for scan in scans {
        let mut update = walker.compute(&grid, scan, &mut || {}).unwrap();
        update.set_aside_unchanged(|check| check(&map));
        map.apply_update(&update).unwrap();
        walker.recycle(update);
    }
    map
}

fn ot(map: &OccupancyMap) -> Vec<u8> {
    let mut out = Vec::new();
    map.write_ot(&mut out).unwrap();
    out
}

/// Two maps hold the same voxels and write the same `.ot` bytes (`b_ot`: those of `b`).
fn assert_same_map(a: &OccupancyMap, b: &OccupancyMap, b_ot: &[u8], context: &str) {
    assert_eq!(
        a.count_differing_voxels(b),
        Some(0),
        "{context}: the maps differ"
    );
    assert!(ot(a) == b_ot, "{context}: the .ot files differ");
}

/// The frames of a recording in `../shared/data`, as world-frame scans.
fn recording(name: &str) -> Vec<Scan> {
    let graph = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data")
        .join(name)
        .join("scans.graph");
    canopy_recording::open(&graph)
        .unwrap()
        .map(|f| {
            let f = f.unwrap();
            Scan::world(f.points_world(), f.origin_world())
        })
        .collect()
}

/// On every frame of the three recordings (with and without a max range), for 1 to 8
/// threads (shares of the default size, and shares of at least one ray so that all 8
/// threads run), the update is the one-thread update and applies to the same map. The
/// maps are built frame after frame, so the set-aside check runs on the later frames, and
/// the VLP-16 rotation is inserted a second time into its own map.
#[test]
fn threaded_updates_equal_the_one_thread_update_on_recordings() {
    let test = "threaded_updates_equal_the_one_thread_update_on_recordings";
    let grid = *OccupancyMap::new(0.1).unwrap().grid();
    let walk = RayWalk::best();
    for name in ["velodyne_vlp16", "octomap_scan", "ouster_os1_128"] {
        let mut frames = recording(name);
        if name == "velodyne_vlp16" {
            frames.push(frames[0].clone());
        }
        // The Ouster's three frames are large: without a max range only.
        let ranges: &[Option<f64>] = if name == "ouster_os1_128" {
            &[None]
        } else {
            &[None, Some(7.5)]
        };
        for &range in ranges {
            let scans: Vec<Scan> = frames
                .iter()
                .map(|s| s.clone().with_max_range_m(range))
                .collect();
            let ones: Vec<ScanUpdate> = scans
                .iter()
                .map(|s| compute(walk, 1, MIN_SHARE_RAYS, &grid, s).0)
                .collect();
            let mut one_map = OccupancyMap::new(0.1).unwrap();
            for s in &scans {
                one_map.insert_scan(s, InsertMode::Update(walk)).unwrap();
            }
            let one_ot = ot(&one_map);
            for threads in 1..=8 {
                for min_share in [MIN_SHARE_RAYS, 1] {
                    let context = format!("{name}, {threads} threads, shares of {min_share}+ rays, max range {range:?}");
                    for (s, one) in scans.iter().zip(&ones) {
                        let (update, used) = compute(walk, threads, min_share, &grid, s);
                        assert!(update == *one, "{context}: the update differs");
                        if min_share == 1 {
                            assert_eq!(used, threads, "{context}");
                        }
                    }
                }
                // Applied: shares of one ray and up here, of the default size by insert_scan.
                let mut walker = ScanWalker::new(walk).unwrap().with_threads(threads);
                walker.set_min_share(1);
                let map = apply_all(&mut walker, 0.1, &scans);
                assert_same_map(
                    &map,
                    &one_map,
                    &one_ot,
                    &format!("{name}, {threads} threads, max range {range:?}"),
                );
                let mut map = OccupancyMap::new(0.1).unwrap();
                map.set_threads(threads);
                for s in &scans {
                    map.insert_scan(s, InsertMode::Update(walk)).unwrap();
                }
                assert_same_map(
                    &map,
                    &one_map,
                    &one_ot,
                    &format!("{name}, insert_scan on {threads} threads, max range {range:?}"),
                );
            }
        }
        eprintln!("{test}: {name} checked with the {walk} walk");
    }
}

/// A hit of one thread's share wins over a miss of another's in the same voxel: the second
/// ray passes through the voxel where the first ends.
#[test]
fn a_hit_in_one_share_wins_over_a_miss_in_another() {
    let origin = [0.05f32, 0.05, 0.05];
    let points = vec![[1.05f32, 0.05, 0.05], [2.05, 0.05, 0.05]];
    for walk in walks("a_hit_in_one_share_wins_over_a_miss_in_another") {
        for points in [points.clone(), points.iter().rev().copied().collect()] {
            let scan = Scan::world(points, origin);
            let mut map = OccupancyMap::new(0.1).unwrap();
            let grid = *map.grid();
            let (update, used) = compute(walk, 2, 1, &grid, &scan);
            assert_eq!(used, 2);
            map.apply_update(&update).unwrap();
            let at = |x: f64| map.query_box([x, 0.05, 0.05], [x, 0.05, 0.05]).unwrap();
            assert_eq!(at(1.05), BoxState::Occupied, "{walk}");
            assert_eq!(at(1.55), BoxState::Free, "{walk}");
            assert_eq!(at(2.05), BoxState::Occupied, "{walk}");
            assert!(update == compute(walk, 1, 1, &grid, &scan).0);
        }
    }
}

/// `compute_shared` calls its hook on every thread, once per `PAUSE_RAYS` rays of each
/// share; `compute` only on the calling thread's share. Pausing changes nothing.
#[test]
fn every_share_pauses_per_rays() {
    let mut s = 7u64;
    let mut next = move || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((s >> 33) as f32) / (1u64 << 31) as f32 * 6.0 - 3.0
    };
    let n: usize = 20_000;
    let points: Vec<[f32; 3]> = (0..n).map(|_| [next(), next(), next()]).collect();
    let scan = Scan::world(points, [0.01, 0.02, 0.03]);
    let grid = *OccupancyMap::new(0.1).unwrap().grid();
    for walk in walks("every_share_pauses_per_rays") {
        let (one, _) = compute(walk, 1, 1, &grid, &scan);
        for threads in 1..=4 {
            let share = n.div_ceil(threads);
            let per_share: Vec<usize> = (0..n)
                .step_by(share)
                .map(|a| (n.min(a + share) - a) / PAUSE_RAYS)
                .collect();
            let mut walker = ScanWalker::new(walk).unwrap().with_threads(threads);
            let pauses = AtomicUsize::new(0);
            let update = walker
                .compute_shared(&grid, &scan, &|| {
                    pauses.fetch_add(1, Ordering::Relaxed);
                })
                .unwrap();
            assert_eq!(
                pauses.into_inner(),
                per_share.iter().sum::<usize>(),
                "{walk}, {threads}"
            );
            assert!(update == one);
            let mut mine = 0;
            let update = walker.compute(&grid, &scan, &mut || mine += 1).unwrap();
            assert_eq!(mine, per_share[0], "{walk}, {threads}");
            assert!(update == one);
        }
    }
}

/// A scan of a few hundred points is walked on the calling thread alone.
#[test]
fn small_scans_get_one_thread() {
    let walker = ScanWalker::best().with_threads(8);
    assert_eq!(walker.threads_for(300), 1);
    assert_eq!(walker.threads_for(MIN_SHARE_RAYS * 2 - 1), 1);
    assert_eq!(walker.threads_for(MIN_SHARE_RAYS * 2), 2);
    assert_eq!(walker.threads_for(MIN_SHARE_RAYS * 100), 8);
    assert_eq!(ScanWalker::best().with_threads(0).threads(), 1);
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(128))]

    /// On random scenes, for 1 to 8 threads (shares of one ray and up) and every walk, the
    /// update is the one-thread update and the map after `passes` insertions (the later
    /// ones with bricks set aside) is the one-thread map.
    #[test]
    fn threaded_updates_equal_the_one_thread_update(sc in scene(), second in prop::collection::vec(point(3.0), 1..60)) {
        let grid = *OccupancyMap::new(sc.resolution).unwrap().grid();
        let scans = [
            Scan::world(sc.points.clone(), sc.origin).with_max_range_m(sc.max_range),
            Scan::world(second, sc.origin).with_max_range_m(sc.max_range),
        ];
        for walk in walks("threaded_updates_equal_the_one_thread_update") {
            let mut one_map = OccupancyMap::new(sc.resolution).unwrap();
            for pass in 0..sc.passes {
                one_map.insert_scan(&scans[pass % 2], InsertMode::Update(walk)).unwrap();
            }
            for threads in 1..=8 {
                for scan in &scans {
                    let (one, _) = compute(walk, 1, 1, &grid, scan);
                    let (update, _) = compute(walk, threads, 1, &grid, scan);
                    prop_assert!(update == one, "{} walk, {} threads: the update differs", walk, threads);
                }
                let mut walker = ScanWalker::new(walk).unwrap().with_threads(threads);
                walker.set_min_share(1);
                let passes: Vec<Scan> = (0..sc.passes).map(|p| scans[p % 2].clone()).collect();
                let map = apply_all(&mut walker, sc.resolution, &passes);
                prop_assert_eq!(map.count_differing_voxels(&one_map), Some(0));
                prop_assert!(ot(&map) == ot(&one_map), "{} walk, {} threads: the .ot files differ", walk, threads);
            }
        }
    }
}
