//! The canonical tree (`map::canon`) against the naive walk ([`super::naive`]), one thread
//! and many. Here rather than beside `canon`: the naive walk reads the tree through the
//! modules built on `canon`, so a test there would close an import circle.

#![allow(clippy::unwrap_used)]

use std::num::NonZeroUsize;

use proptest::prelude::*;

use super::fixtures::{random_map, vlp16_map};
use super::naive;
use crate::map::canon::{cutoff_from, uniform, BrickCanon, PutOff};
use crate::map::key::half_span;
use crate::map::{InsertMode, Key, LeafCursor, OccupancyMap, Scan};

fn files(map: &OccupancyMap) -> [Vec<u8>; 4] {
    let (mut ot, mut bt, mut naive_ot, mut naive_bt) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    map.write_ot(&mut ot).unwrap();
    // The survey that keeps the bricks' records writes the same file, and its statistics
    // are the plain survey's.
    let kept = map.survey_for_ot();
    assert_eq!(
        kept.stats(),
        map.survey().stats(),
        "stats of the survey for .ot"
    );
    let mut again = Vec::new();
    kept.write_ot(&mut again).unwrap();
    assert!(again == ot, ".ot from the kept records differs");
    map.write_bt(&mut bt).unwrap();
    naive::write_ot(map, &mut naive_ot).unwrap();
    naive::write_bt(map, &mut naive_bt).unwrap();
    [ot, bt, naive_ot, naive_bt]
}

/// Every leaf (or node at the cut depth) of the box, in parts of `budget` leaves.
fn leaves(
    map: &OccupancyMap,
    min: [f64; 3],
    max: [f64; 3],
    max_depth: Option<u32>,
    budget: usize,
    fast: bool,
) -> Vec<(u32, Key, u64, u32)> {
    let mut out = Vec::new();
    let mut at: Option<LeafCursor> = None;
    let budget = NonZeroUsize::new(budget).unwrap_or(NonZeroUsize::MIN);
    loop {
        let f = |l: &crate::map::LeafInfo| {
            out.push((l.depth, l.key_min, l.edge_voxels, l.logodds.to_bits()))
        };
        let next = if fast {
            map.visit_leaves_from(min, max, max_depth, at, budget, f)
        } else {
            naive::visit_leaves_from(map, min, max, max_depth, at, budget, f)
        }
        .unwrap();
        match next {
            Some(c) => at = Some(c),
            None => return out,
        }
    }
}

/// The one-pass derivation against the naive walk: statistics, the `.bt` cutoff, both
/// files byte for byte (on one to three threads, with windows of a few bricks, so that
/// bricks are spliced across windows and threads), each brick's `.bt` part from its
/// masks against the one from its summaries, and leaf walks (whole, in a box,
/// cut at depths, in parts).
fn check(map: &mut OccupancyMap, what: &str) {
    let naive_stats = naive::stats(map);
    let naive_cutoff = naive::ml_cutoff(map);
    // The bricks are shared out as asked: one run per thread, each brick taken once.
    let bricks: Vec<PutOff> = (0..map.store.bricks.len() as u32)
        .filter(|&id| map.store.bricks[id as usize].is_some())
        .map(|id| PutOff {
            id,
            t: 0,
            lo: [0; 3],
            at: 0,
        })
        .collect();
    for threads in 1..=3 {
        let runs = map
            .store
            .take_bricks(&bricks, threads, || 0usize, |n, _, _, _| *n += 1);
        assert_eq!(runs.len(), threads.min(bricks.len()).max(1), "{what}: runs");
        assert_eq!(
            runs.iter().sum::<usize>(),
            bricks.len(),
            "{what}: bricks taken"
        );
    }
    for threads in 1..=3 {
        map.set_threads(threads);
        let what = format!("{what}, {threads} threads");
        assert_eq!(map.stats(), naive_stats, "{what}: stats");
        let depths = map.store.survey(&map.model, threads, false).ml_depths;
        assert_eq!(
            cutoff_from(&depths, map.store.depth),
            naive_cutoff,
            "{what}: .bt cutoff"
        );
        let [ot, bt, naive_ot, naive_bt] = files(map);
        assert!(ot == naive_ot, "{what}: .ot differs");
        assert!(bt == naive_bt, "{what}: .bt differs");
    }
    // Each brick's .bt part from its masks (and its uniform 4³ cubes) against the one
    // from its summaries, for both cutoffs a brick's part depends on.
    let mut canon = BrickCanon::new();
    let t = map.store.brick_depth();
    for brick in map.store.bricks.iter().flatten() {
        canon.fill(brick);
        let uniform4 = (0..8).fold(0u8, |m, c| m | u8::from(uniform(canon.s4[c])) << c);
        for (cutoff, u) in [(t + 1, None), (t + 2, Some(uniform4))] {
            let (mut masks, mut summaries) = (Vec::new(), Vec::new());
            let n = canon.write_bt_masks(u, &mut masks);
            assert_eq!(n, canon.write_bt(t, cutoff, &map.model, &mut summaries));
            assert!(
                masks == summaries,
                "{what}: brick {:?}, cutoff {cutoff}",
                brick.coord
            );
        }
    }
    let map = &*map;
    let reach = half_span(map.depth()) as f64 * map.resolution_m();
    let boxes = [
        ([-reach; 3], [reach; 3]),
        ([-0.75, -1.05, -0.33], [1.23, 0.71, 0.9]),
        ([0.35, -2.0, 0.1], [0.35, 3.0, 0.1]),
    ];
    for (min, max) in boxes {
        for max_depth in [None, Some(16), Some(15), Some(13), Some(11), Some(3)] {
            let want = leaves(map, min, max, max_depth, usize::MAX, false);
            let got = leaves(map, min, max, max_depth, usize::MAX, true);
            assert!(
                got == want,
                "{what}: leaves of {min:?}..{max:?} to {max_depth:?}"
            );
        }
    }
    let want = leaves(map, [-reach; 3], [reach; 3], None, 997, false);
    assert!(
        leaves(map, [-reach; 3], [reach; 3], None, 997, true) == want,
        "{what}: leaves in parts"
    );
}

/// A map of single voxels with values from a small set, so that 2³ and 4³ cubes come
/// out uniform, mixed, full and partly known.
fn voxel_map(seed: u64, values: u64, density: u64) -> OccupancyMap {
    let mut s = seed | 1;
    let mut next = move |n: u64| {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (s >> 33) % n.max(1)
    };
    let mut map = OccupancyMap::new(0.1).unwrap();
    let model = *map.model();
    let set = [model.clamp_min, model.clamp_max, 0.0, -0.4, 0.85];
    for z in -8..8 {
        for y in -8..8 {
            for x in -8..8 {
                if next(100) < density {
                    let v = set[next(values.clamp(1, 5)) as usize];
                    map.fill_keys([x, y, z], [x, y, z], v).unwrap();
                }
            }
        }
    }
    map
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

    /// Random maps (filled blocks of every size, then scans) and random voxel scenes
    /// (dense or sparse, one to five values) walk the same one pass as naively.
    #[test]
    fn one_pass_matches_the_naive_walk(
        seed in any::<u64>(),
        values in 1u64..6,
        density in prop::sample::select(vec![3u64, 40, 90, 100]),
    ) {
        check(&mut random_map(seed), &format!("random map {seed}"));
        check(&mut voxel_map(seed, values, density), &format!("voxels {seed} {values} {density}"));
    }
}

#[test]
fn empty_and_single_leaf_maps_match_the_naive_walk() {
    let mut map = OccupancyMap::new(0.1).unwrap();
    check(&mut map, "empty");
    map.fill_keys([0; 3], [63; 3], map.model().clamp_max)
        .unwrap();
    check(&mut map, "one block");
    map.fill_keys([5, 9, 60], [5, 9, 60], 0.5).unwrap();
    check(&mut map, "one block and a voxel");
}

/// The shared recordings, every frame at 0.1 m.
#[test]
fn recordings_match_the_naive_walk() {
    check(&mut vlp16_map(), "velodyne_vlp16");
    for name in ["octomap_scan", "ouster_os1_128"] {
        let graph = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../../shared/data")
            .join(name)
            .join("scans.graph");
        let mut map = OccupancyMap::new(0.1).unwrap();
        for frame in canopy_recording::open(&graph).unwrap() {
            let frame = frame.unwrap();
            let scan = Scan::world(frame.points_world(), frame.origin_world());
            map.insert_scan(&scan, InsertMode::fastest()).unwrap();
        }
        check(&mut map, name);
    }
}
