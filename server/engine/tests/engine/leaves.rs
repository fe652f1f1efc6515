//! The leaf walk in parts (`visit_leaves_from`) against the whole walk (`visit_leaves`):
//! parts of any budget, walked one after another, give the same leaves in the same order;
//! a walk resumed after the map changed reports the leaves of the new map from its cursor.

use std::num::NonZeroUsize;

use canopy_engine::map::{Key, LeafCursor, LeafInfo, OccupancyMap};
use proptest::prelude::*;

use super::{insert, point, scene};

const BUDGETS: [usize; 3] = [1, 7, 1000];

fn whole(map: &OccupancyMap, b: ([f64; 3], [f64; 3]), max_depth: Option<u32>) -> Vec<LeafInfo> {
    let mut out = Vec::new();
    map.visit_leaves(b.0, b.1, max_depth, |l| out.push(*l))
        .unwrap();
    out
}

/// The walk in parts of `budget` leaves each: the parts, and the cursor each ended at.
fn in_parts(
    map: &OccupancyMap,
    b: ([f64; 3], [f64; 3]),
    max_depth: Option<u32>,
    budget: usize,
) -> Vec<Vec<LeafInfo>> {
    let budget = NonZeroUsize::new(budget).unwrap();
    let mut parts = Vec::new();
    let mut cursor = None;
    loop {
        let mut part = Vec::new();
        cursor = map
            .visit_leaves_from(b.0, b.1, max_depth, cursor, budget, |l| part.push(*l))
            .unwrap();
        parts.push(part);
        if cursor.is_none() {
            return parts;
        }
    }
}

/// Parts of every budget against the whole walk: the same leaves in the same order, every
/// part but the last exactly `budget` leaves, the last at least one (unless none at all).
fn check_parts(
    map: &OccupancyMap,
    b: ([f64; 3], [f64; 3]),
    max_depth: Option<u32>,
) -> Result<(), TestCaseError> {
    let expected = whole(map, b, max_depth);
    for budget in BUDGETS {
        let parts = in_parts(map, b, max_depth, budget);
        let (last, full) = parts.split_last().unwrap();
        prop_assert!(
            full.iter().all(|p| p.len() == budget),
            "budget {}: a part before the last is not full",
            budget
        );
        prop_assert!(last.len() <= budget && (!last.is_empty() || expected.is_empty()));
        let joined: Vec<LeafInfo> = parts.concat();
        prop_assert_eq!(
            &joined,
            &expected,
            "budget {}, box {:?}, max depth {:?}",
            budget,
            b,
            max_depth
        );
    }
    Ok(())
}

/// The documented order: the Morton code of the key offset into the deepest tree.
fn morton(k: Key) -> u128 {
    let mut p = 0u128;
    for bit in 0..24 {
        for (axis, &c) in k.iter().enumerate() {
            let u = (i64::from(c) + (1 << 23)) as u128;
            p |= (u >> bit & 1) << (3 * bit + axis as u32);
        }
    }
    p
}

fn max_corner(l: &LeafInfo) -> Key {
    l.key_min.map(|c| c + l.edge_voxels as i32 - 1)
}

/// Walks `budget` leaves of `before`, then the rest on `after`: the rest must be exactly the
/// leaves of `after` that reach past the last leaf reported.
fn check_resume_after_change(
    before: &OccupancyMap,
    after: &OccupancyMap,
    budget: usize,
) -> Result<(), TestCaseError> {
    let all = ([-1e9; 3], [1e9; 3]);
    let mut first = Vec::new();
    let cursor: Option<LeafCursor> = before
        .visit_leaves_from(
            all.0,
            all.1,
            None,
            None,
            NonZeroUsize::new(budget).unwrap(),
            |l| first.push(*l),
        )
        .unwrap();
    let Some(cursor) = cursor else {
        return Ok(());
    };
    let last = morton(max_corner(first.last().unwrap()));
    let mut rest = Vec::new();
    let end = after
        .visit_leaves_from(all.0, all.1, None, Some(cursor), NonZeroUsize::MAX, |l| {
            rest.push(*l)
        })
        .unwrap();
    prop_assert!(end.is_none());
    let expected: Vec<LeafInfo> = whole(after, all, None)
        .into_iter()
        .filter(|l| morton(max_corner(l)) > last)
        .collect();
    prop_assert_eq!(rest, expected);
    Ok(())
}

fn a_box(c: [f32; 3], half: [f32; 3]) -> ([f64; 3], [f64; 3]) {
    (
        [0, 1, 2].map(|i| f64::from(c[i]) - f64::from(half[i].abs())),
        [0, 1, 2].map(|i| f64::from(c[i]) + f64::from(half[i].abs())),
    )
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

    /// Random maps (repeated passes saturate and prune), random boxes, cut at random depths.
    #[test]
    fn parts_match_the_whole_walk(
        sc in scene(),
        boxes in prop::collection::vec((point(3.5), point(2.5)), 1..4),
        depth in prop_oneof![Just(None), (1u32..=16).prop_map(Some)],
    ) {
        let mut map = OccupancyMap::new(sc.resolution).unwrap();
        for _ in 0..sc.passes {
            insert(&mut map, &sc.points, sc.origin, sc.max_range).unwrap();
        }
        check_parts(&map, ([-1e9; 3], [1e9; 3]), depth)?;
        for (c, half) in boxes {
            check_parts(&map, a_box(c, half), depth)?;
        }
    }

    /// A cursor stays valid while the map changes: more scans, and growth past 16 levels.
    #[test]
    fn a_resumed_walk_reports_the_changed_map_from_its_cursor(
        sc in scene(),
        more in prop::collection::vec(point(3.0), 1..60),
        far in prop::collection::vec([500.0f32..1200.0, -700.0f32..700.0, -3.0f32..3.0], 1..3),
        budget in 1usize..200,
    ) {
        let mut before = OccupancyMap::new(sc.resolution).unwrap();
        for _ in 0..sc.passes {
            insert(&mut before, &sc.points, sc.origin, sc.max_range).unwrap();
        }
        let mut after = before.clone();
        for _ in 0..3 {
            insert(&mut after, &more, sc.origin, sc.max_range).unwrap();
        }
        check_resume_after_change(&before, &after, budget)?;
        // Past the 16-level cube at any of the scenes' resolutions (0.05 m to 0.25 m).
        let scale = sc.resolution as f32 * 100.0;
        let far: Vec<[f32; 3]> = far.iter().map(|p| p.map(|c| c * scale)).collect();
        let mut grown = after.clone();
        insert(&mut grown, &far, sc.origin, None).unwrap();
        prop_assert!(grown.depth() > 16);
        check_resume_after_change(&before, &grown, budget)?;
    }
}

/// The walk in parts on a real map: the VLP-16 rotation at 0.1 m, whole and in a box, at
/// voxel level and cut at depth 12.
#[test]
fn parts_match_the_whole_walk_on_a_recording() {
    let data = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data");
    let graph = data.join("velodyne_vlp16").join("scans.graph");
    let mut map = OccupancyMap::new(0.1).unwrap();
    for frame in canopy_recording::open(&graph).unwrap() {
        let frame = frame.unwrap();
        insert(&mut map, &frame.points_world(), frame.origin_world(), None).unwrap();
    }
    let leaves = whole(&map, ([-1e9; 3], [1e9; 3]), None).len();
    assert!(leaves > 10_000, "only {leaves} leaves");
    for b in [([-1e9; 3], [1e9; 3]), ([-5.0, -3.0, -1.0], [4.0, 6.0, 1.5])] {
        for depth in [None, Some(12)] {
            check_parts(&map, b, depth).unwrap();
        }
    }
}
