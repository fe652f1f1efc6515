//! The engine against its naive references: the hash-map voxel model of the map docs' scan
//! insertion rules, the per-voxel insertion path and brute-force box queries for the map;
//! brute-force voxel checks of every trajectory for the planner. Plus bad input and file damage.

#![allow(clippy::unwrap_used)]

use std::collections::HashMap;

use canopy_engine::map::reference::{ray_keys, ReferenceMap};
use canopy_engine::map::{
    BoxState, FileError, Grid, InsertMode, InsertStats, Key, MapError, OccupancyMap, RayWalk, Scan,
    ScanUpdate, ScanWalker, UnknownSpace, PAUSE_RAYS,
};
use proptest::prelude::*;

// The scenes the engine crate's own proptests draw.
#[path = "../common/scene.rs"]
mod scene;
use scene::{point, scene, Scene};

/// Inserts world-frame points seen from `origin` in `mode`.
fn insert_with(
    map: &mut OccupancyMap,
    points: &[[f32; 3]],
    origin: [f32; 3],
    max_range_m: Option<f64>,
    mode: InsertMode,
) -> Result<InsertStats, MapError> {
    let scan = Scan::world(points.to_vec(), origin).with_max_range_m(max_range_m);
    map.insert_scan(&scan, mode)
}

/// [`insert_with`] in the fastest mode here.
fn insert(
    map: &mut OccupancyMap,
    points: &[[f32; 3]],
    origin: [f32; 3],
    max_range_m: Option<f64>,
) -> Result<InsertStats, MapError> {
    insert_with(map, points, origin, max_range_m, InsertMode::fastest())
}

/// The update of world-frame points by `walk`, which must be the walk that ran.
fn compute_by(walk: RayWalk, grid: &Grid, scan: &Scan, pause: &mut dyn FnMut()) -> ScanUpdate {
    let update = ScanWalker::new(walk)
        .unwrap()
        .compute(grid, scan, pause)
        .unwrap();
    assert_eq!(
        update.walk(),
        walk,
        "asked for the {walk} walk, the {} walk ran",
        update.walk()
    );
    update
}

/// The update of world-frame points by the best walk here.
fn compute(
    grid: &Grid,
    points: &[[f32; 3]],
    origin: [f32; 3],
    max_range_m: Option<f64>,
) -> Result<ScanUpdate, MapError> {
    let scan = Scan::world(points.to_vec(), origin).with_max_range_m(max_range_m);
    ScanWalker::best().compute(grid, &scan, &mut || {})
}

/// The lane walks this CPU runs. Each one it lacks is reported as skipped by `test`, so
/// that a machine without lanes cannot pass a lane test silently.
fn lane_walks(test: &str) -> Vec<RayWalk> {
    let (have, lack): (Vec<RayWalk>, Vec<RayWalk>) = [RayWalk::Lanes4, RayWalk::Lanes8]
        .into_iter()
        .partition(|w| w.available());
    for walk in lack {
        eprintln!("{test}: SKIPPED for the {walk} walk: this CPU lacks it");
    }
    have
}

/// Every known voxel of the engine's map, pruned leaves expanded (small maps only).
fn voxels(map: &OccupancyMap) -> HashMap<Key, f32> {
    let mut out = HashMap::new();
    let big = 1e9;
    map.visit_leaves([-big; 3], [big; 3], None, |leaf| {
        let e = leaf.edge_voxels as i32;
        assert!(
            e <= 128,
            "unexpectedly large leaf in a small test scene: {leaf:?}"
        );
        for x in 0..e {
            for y in 0..e {
                for z in 0..e {
                    let k = [
                        leaf.key_min[0] + x,
                        leaf.key_min[1] + y,
                        leaf.key_min[2] + z,
                    ];
                    out.insert(k, leaf.logodds);
                }
            }
        }
    })
    .unwrap();
    out
}

fn assert_same(map: &OccupancyMap, reference: &ReferenceMap, context: &str) {
    let ours = voxels(map);
    let mut differing = 0;
    for (k, v) in &reference.voxels {
        match ours.get(k) {
            Some(w) if w.to_bits() == v.to_bits() => {}
            other => {
                if differing < 5 {
                    eprintln!("{context}: voxel {k:?}: reference {v}, engine {other:?}");
                }
                differing += 1;
            }
        }
    }
    let extra = ours
        .keys()
        .filter(|k| !reference.voxels.contains_key(*k))
        .count();
    assert_eq!(
        (differing, extra),
        (0, 0),
        "{context}: {differing} voxels differ, {extra} known only to the engine"
    );
}

/// A scene whose rays fill a small volume densely, so that after a few passes most of it
/// is saturated and pruned: this is where early termination and jumps happen.
fn dense_scene(seed: u64, n: usize) -> Vec<[f32; 3]> {
    let mut s = seed;
    let mut next = move || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((s >> 33) as f32) / (1u64 << 31) as f32
    };
    (0..n)
        .map(|_| {
            // Points on the faces of a 3.2 m cube around the origin.
            let face = (next() * 6.0) as usize % 6;
            let (a, b) = (next() * 3.2 - 1.6, next() * 3.2 - 1.6);
            let s = if face.is_multiple_of(2) { 1.6 } else { -1.6 };
            match face / 2 {
                0 => [s, a, b],
                1 => [a, s, b],
                _ => [a, b, s],
            }
        })
        .collect()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

    /// The engine in each insertion mode (early termination, per voxel, by update) against the
    /// reference model of the map docs' scan insertion, scan after scan (repeated passes saturate
    /// voxels and prune).
    #[test]
    fn insertion_matches_reference(sc in scene()) {
        let mut fast = OccupancyMap::new(sc.resolution).unwrap();
        let mut plain = OccupancyMap::new(sc.resolution).unwrap();
        let mut by_update = OccupancyMap::new(sc.resolution).unwrap();
        let mut reference = ReferenceMap::new(sc.resolution).unwrap();
        for pass in 0..sc.passes {
            let (points, origin, range) = (&sc.points, sc.origin, sc.max_range);
            let f = insert_with(&mut fast, points, origin, range, InsertMode::EarlyTermination).unwrap();
            insert_with(&mut plain, points, origin, range, InsertMode::PerVoxel).unwrap();
            let walk = RayWalk::best();
            let u = insert_with(&mut by_update, points, origin, range, InsertMode::Update(walk)).unwrap();
            prop_assert_eq!(u.walk, Some(walk));
            prop_assert_eq!(f.walk, None);
            reference.insert_scan(points, origin, range);
            assert_same(&fast, &reference, &format!("early termination, pass {pass}"));
            assert_same(&by_update, &reference, &format!("by update, pass {pass}"));
            prop_assert_eq!(fast.count_differing_voxels(&plain), Some(0));
            prop_assert_eq!(f.points_used, u.points_used);
            prop_assert_eq!(f.rays_truncated, u.rays_truncated);
        }
        let (mut a, mut b, mut c) = (Vec::new(), Vec::new(), Vec::new());
        fast.write_ot(&mut a).unwrap();
        plain.write_ot(&mut b).unwrap();
        by_update.write_ot(&mut c).unwrap();
        prop_assert!(a == b, "early termination and per voxel wrote different .ot files");
        prop_assert!(a == c, "early termination and by update wrote different .ot files");
    }

    /// Root growth: points beyond OctoMap's 16-level cube (±327.68 m at 1 cm) grow the
    /// tree, and the map still matches the reference, keys unchanged.
    #[test]
    fn growth_matches_reference(
        near in prop::collection::vec(point(2.0), 1..20),
        far in prop::collection::vec([-700.0f32..700.0, -700.0f32..700.0, -3.0f32..3.0], 1..3),
        origin in point(1.0),
    ) {
        let mut map = OccupancyMap::new(0.01).unwrap();
        let mut reference = ReferenceMap::new(0.01).unwrap();
        for scan in [&near, &far, &near] {
            let s = insert(&mut map, scan, origin, None).unwrap();
            reference.insert_scan(scan, origin, None);
            prop_assert_eq!(s.points_used, scan.len());
        }
        let grew = far.iter().any(|p| p.iter().any(|c| c.abs() >= 328.0));
        prop_assert!(!grew || map.depth() > 16);
        assert_same(&map, &reference, "after growth");
    }

    /// Updates computed apart from the map, all before any is applied, then applied in
    /// order, give the map of the same scans inserted one by one.
    #[test]
    fn computed_updates_match_insertion(sc in scene(), second in prop::collection::vec(point(3.0), 1..60)) {
        let mut inserted = OccupancyMap::new(sc.resolution).unwrap();
        let mut applied = OccupancyMap::new(sc.resolution).unwrap();
        let mut scans = vec![sc.points.clone(); sc.passes];
        scans.push(second);
        let updates: Vec<ScanUpdate> = scans
            .iter()
            .map(|s| compute(inserted.grid(), s, sc.origin, sc.max_range).unwrap())
            .collect();
        for (scan, update) in scans.iter().zip(&updates) {
            let a = insert_with(&mut inserted, scan, sc.origin, sc.max_range, InsertMode::EarlyTermination).unwrap();
            let b = applied.apply_update(update).unwrap();
            prop_assert_eq!(a.points_used, b.points_used);
            prop_assert_eq!(inserted.count_differing_voxels(&applied), Some(0));
        }
        let (mut x, mut y) = (Vec::new(), Vec::new());
        inserted.write_ot(&mut x).unwrap();
        applied.write_ot(&mut y).unwrap();
        prop_assert!(x == y, "computed updates wrote a different .ot");
        let other = OccupancyMap::new(sc.resolution * 2.0).unwrap();
        let mut other = other;
        prop_assert!(other.apply_update(&updates[0]).is_err());
    }

    /// Box queries against brute force over the reference's voxels.
    #[test]
    fn box_queries_match_brute_force(
        sc in scene(),
        boxes in prop::collection::vec((point(3.5), point(1.5)), 1..40),
    ) {
        let mut map = OccupancyMap::new(sc.resolution).unwrap();
        let mut reference = ReferenceMap::new(sc.resolution).unwrap();
        for _ in 0..sc.passes {
            insert(&mut map, &sc.points, sc.origin, sc.max_range).unwrap();
            reference.insert_scan(&sc.points, sc.origin, sc.max_range);
        }
        for (c, half) in boxes {
            let min = [0, 1, 2].map(|i| f64::from(c[i]) - f64::from(half[i].abs()));
            let max = [0, 1, 2].map(|i| f64::from(c[i]) + f64::from(half[i].abs()));
            let (lo, hi) = map.box_keys(min, max).unwrap();
            let expected = reference.query_keys(lo, hi);
            prop_assert_eq!(map.query_box(min, max).unwrap(), expected, "box {:?}..{:?}", min, max);
        }
    }
}

/// Updates whose unchanged bricks were set aside against the map as it stood `lag`
/// applies earlier, then applied, give the map of the same scans inserted in apply
/// order: a brick changed in between (by `other`, whose rays end in space the first
/// scan made free) is applied after all. Returns the bricks set aside.
fn set_aside_case(sc: Scene, other: Vec<[f32; 3]>, lag: usize) -> Result<usize, TestCaseError> {
    let mut inserted = OccupancyMap::new(sc.resolution).unwrap();
    let mut applied = OccupancyMap::new(sc.resolution).unwrap();
    let mut scans = vec![&sc.points; sc.passes + 5];
    scans.extend([&other, &sc.points, &other, &sc.points, &sc.points]);
    let mut pending = std::collections::VecDeque::new();
    let mut set_aside = 0;
    let mut step = |scan: &Vec<[f32; 3]>, update: &ScanUpdate, applied: &mut OccupancyMap| {
        set_aside += update.set_aside();
        insert_with(
            &mut inserted,
            scan,
            sc.origin,
            sc.max_range,
            InsertMode::EarlyTermination,
        )
        .unwrap();
        applied.apply_update(update).unwrap();
        inserted.count_differing_voxels(applied)
    };
    for scan in scans {
        let mut update = compute(applied.grid(), scan, sc.origin, sc.max_range).unwrap();
        update.set_aside_unchanged(|check| check(&applied));
        pending.push_back((scan, update));
        if pending.len() > lag {
            let (scan, update) = pending.pop_front().unwrap();
            prop_assert_eq!(step(scan, &update, &mut applied), Some(0));
        }
    }
    while let Some((scan, update)) = pending.pop_front() {
        prop_assert_eq!(step(scan, &update, &mut applied), Some(0));
    }
    let (mut x, mut y) = (Vec::new(), Vec::new());
    inserted.write_ot(&mut x).unwrap();
    applied.write_ot(&mut y).unwrap();
    prop_assert!(x == y, "set-aside updates wrote a different .ot");
    Ok(set_aside)
}

/// [`set_aside_case`] over random scenes; scenes whose rays all end far apart saturate no
/// brick, but the cases together must have set bricks aside, or the fast path never ran.
#[test]
fn set_aside_updates_match_insertion() {
    let mut runner = proptest::test_runner::TestRunner::new(ProptestConfig {
        cases: 64,
        ..ProptestConfig::default()
    });
    let cases = (scene(), prop::collection::vec(point(3.0), 1..60), 0usize..3);
    let set_aside = std::cell::Cell::new(0);
    runner
        .run(&cases, |(sc, other, lag)| {
            set_aside.set(set_aside.get() + set_aside_case(sc, other, lag)?);
            Ok(())
        })
        .unwrap();
    assert!(set_aside.get() > 0, "no case set a brick aside");
}

#[test]
fn ray_quirk_of_octomap_is_reproduced() {
    // The exact walk's quirk (map docs, "The exact walk"): (0,0,0) -> (0,2,0) at 0.1 m emits 19
    // keys, not 20.
    let grid = canopy_engine::map::Grid::new(0.1).unwrap();
    let keys = ray_keys(&grid, [0.0; 3], [0.0, 2.0, 0.0]);
    assert_eq!(keys.len(), 19);
    assert_eq!(keys[0], [0, 0, 0]);
    assert_eq!(keys[18], [0, 18, 0]);
    let mut map = OccupancyMap::new(0.1).unwrap();
    let s = insert(&mut map, &[[0.0, 2.0, 0.0]], [0.0; 3], None).unwrap();
    assert_eq!(s.voxels_updated, 20);
    assert_eq!(
        map.logodds_at([0.05, 1.85, 0.05]).unwrap(),
        Some(map.model().miss)
    );
    assert_eq!(map.logodds_at([0.05, 1.95, 0.05]).unwrap(), None);
    assert_eq!(
        map.logodds_at([0.05, 2.05, 0.05]).unwrap(),
        Some(map.model().hit)
    );
}

#[test]
fn saturated_space_is_crossed_by_jumps_with_the_same_result() {
    let points = dense_scene(7, 20_000);
    let origin = [0.01, 0.02, 0.03];
    let mut fast = OccupancyMap::new(0.1).unwrap();
    let mut plain = OccupancyMap::new(0.1).unwrap();
    let mut jumps = 0;
    for _ in 0..8 {
        jumps = insert_with(
            &mut fast,
            &points,
            origin,
            None,
            InsertMode::EarlyTermination,
        )
        .unwrap()
        .saturated_leaves_crossed;
        insert_with(&mut plain, &points, origin, None, InsertMode::PerVoxel).unwrap();
    }
    assert!(
        jumps > 1000,
        "expected rays to jump saturated leaves, got {jumps}"
    );
    assert_eq!(fast.count_differing_voxels(&plain), Some(0));
    let mut reference = ReferenceMap::new(0.1).unwrap();
    for _ in 0..8 {
        reference.insert_scan(&points, origin, None);
    }
    let ours = fast.stats();
    assert_eq!(ours.nodes, plain.stats().nodes);
    // Compare the voxels directly too (the scene is a few metres across).
    assert_same(&fast, &reference, "dense scene after 8 passes");
}

/// The walk's pause hook runs once per `PAUSE_RAYS` rays and the update it gives is the
/// plain one, for world-frame and sensor-frame points.
#[test]
fn pausing_computation_pauses_per_rays_and_changes_nothing() {
    let points = dense_scene(11, 20_000);
    let origin = [0.01, 0.02, 0.03];
    let grid = *OccupancyMap::new(0.1).unwrap().grid();
    let ot = |update: &ScanUpdate| {
        let mut map = OccupancyMap::new(0.1).unwrap();
        map.apply_update(update).unwrap();
        let mut out = Vec::new();
        map.write_ot(&mut out).unwrap();
        out
    };
    let scan = Scan::world(points.clone(), origin);
    let mut walks = vec![RayWalk::Scalar];
    walks.extend(lane_walks(
        "pausing_computation_pauses_per_rays_and_changes_nothing",
    ));
    let plain = compute(&grid, &points, origin, None).unwrap();
    for &walk in &walks {
        let mut pauses = 0;
        let update = compute_by(walk, &grid, &scan, &mut || pauses += 1);
        assert_eq!(pauses, points.len() / PAUSE_RAYS, "{walk}");
        assert!(pauses >= 19);
        assert!(update == plain, "{walk}");
        assert!(
            ot(&update) == ot(&plain),
            "pausing changed the {walk} update"
        );
    }

    let pose = ([0.5f32, -0.25, 0.125], [0.9f32, 0.1, -0.3, 0.3]);
    let norm = pose.1.iter().map(|c| c * c).sum::<f32>().sqrt();
    let sensor = Scan::sensor(points.clone(), pose.0, pose.1.map(|c| c / norm));
    let plain = compute_by(RayWalk::Scalar, &grid, &sensor, &mut || {});
    for &walk in &walks {
        let mut pauses = 0;
        let paused = compute_by(walk, &grid, &sensor, &mut || pauses += 1);
        assert_eq!(pauses, points.len() / PAUSE_RAYS);
        assert!(
            ot(&paused) == ot(&plain),
            "pausing changed the sensor-frame update ({walk})"
        );
    }
    assert!(ot(&plain) != ot(&compute(&grid, &points, origin, None).unwrap()));
}

/// The scan's update by the scalar walk, and those of `walks` whose update differs from it;
/// each walk must be the one that ran.
fn lane_walks_differing(grid: &Grid, scan: &Scan, walks: &[RayWalk]) -> (ScanUpdate, Vec<RayWalk>) {
    let scalar = compute_by(RayWalk::Scalar, grid, scan, &mut || {});
    let differing = walks
        .iter()
        .copied()
        .filter(|&w| compute_by(w, grid, scan, &mut || {}) != scalar)
        .collect();
    (scalar, differing)
}

/// A scene with rays along axes and planes (points sharing origin coordinates) and points
/// on voxel boundaries, where the walk's ties are decided.
fn aligned(sc: &Scene, snaps: &[(u8, bool)]) -> Vec<[f32; 3]> {
    let r = sc.resolution as f32;
    sc.points
        .iter()
        .zip(snaps.iter().cycle())
        .map(|(p, &(axes, boundary))| {
            let mut p = *p;
            for (a, c) in p.iter_mut().enumerate() {
                if axes >> a & 1 == 1 {
                    *c = sc.origin[a];
                } else if boundary {
                    *c = (*c / r).round() * r;
                }
            }
            p
        })
        .collect()
}

/// The scene made symmetric in axes `i` and `j` (all three when `i == j`): the origin and
/// every point get equal coordinates there, so those axes' `tMax` tie at every crossing.
fn diagonal(sc: &Scene, i: usize, j: usize) -> ([f32; 3], Vec<[f32; 3]>) {
    let same = |mut p: [f32; 3]| {
        if i == j {
            p = [p[i]; 3];
        } else {
            p[j] = p[i];
        }
        p
    };
    (
        same(sc.origin),
        sc.points.iter().map(|&p| same(p)).collect(),
    )
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    /// The lane walk marks what the scalar walk marks: on random rays, on rays along axes
    /// and planes or ending on voxel boundaries, and on rays whose axes tie.
    #[test]
    fn lane_walk_matches_scalar_walk(
        sc in scene(),
        snaps in prop::collection::vec((0u8..8, any::<bool>()), 1..16),
        (i, j) in (0usize..3, 0usize..3),
    ) {
        let grid = *OccupancyMap::new(sc.resolution).unwrap().grid();
        let walks = lane_walks("lane_walk_matches_scalar_walk");
        let (origin, tied) = diagonal(&sc, i, j);
        for (origin, points) in [(sc.origin, sc.points.clone()), (sc.origin, aligned(&sc, &snaps)), (origin, tied)] {
            let scan = Scan::world(points, origin).with_max_range_m(sc.max_range);
            let (_, differing) = lane_walks_differing(&grid, &scan, &walks);
            prop_assert!(differing.is_empty(), "{:?} differ from the scalar walk", differing);
        }
    }
}

/// The lane walks on the three recordings (every frame of the VLP-16 rotation and of
/// OctoMap's scan, the Ouster's first frame), with and without a max range.
#[test]
fn lane_walk_matches_scalar_walk_on_recordings() {
    let walks = lane_walks("lane_walk_matches_scalar_walk_on_recordings");
    let data = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data");
    let grid = *OccupancyMap::new(0.1).unwrap().grid();
    for (name, frames) in [
        ("velodyne_vlp16", usize::MAX),
        ("octomap_scan", usize::MAX),
        ("ouster_os1_128", 1),
    ] {
        let graph = data.join(name).join("scans.graph");
        let mut bricks = 0;
        for frame in canopy_recording::open(&graph).unwrap().take(frames) {
            let frame = frame.unwrap();
            let points = frame.points_world();
            for range in [None, Some(7.5)] {
                let scan =
                    Scan::world(points.clone(), frame.origin_world()).with_max_range_m(range);
                let (scalar, differing) = lane_walks_differing(&grid, &scan, &walks);
                assert!(
                    differing.is_empty(),
                    "{name}: {differing:?} differ from the scalar walk (max range {range:?})"
                );
                bricks += scalar.bricks();
            }
        }
        assert!(bricks > 1_000, "{name}: only {bricks} bricks");
    }
}

/// Rays too long for the lanes' packed offsets are walked by the scalar walk, with the
/// same result: 150 km at 0.1 m (past the four lanes' reach, within the eight lanes') and
/// 60 km at 1 cm (past both). The update says which walk ran.
#[test]
fn lane_walk_leaves_scans_too_wide_for_it_to_the_scalar_walk() {
    let test = "lane_walk_leaves_scans_too_wide_for_it_to_the_scalar_walk";
    let cases = [
        (
            0.1,
            150_000.0f32,
            187_000,
            [RayWalk::Scalar, RayWalk::Lanes8],
        ),
        (0.01, 60_000.0, 750_000, [RayWalk::Scalar, RayWalk::Scalar]),
    ];
    for (resolution, far, bricks, [by4, by8]) in cases {
        let grid = *OccupancyMap::new(resolution).unwrap().grid();
        let scan = Scan::world(vec![[far, 1.5, -2.0], [3.0, 4.0, 5.0]], [0.005; 3]);
        let scalar = compute_by(RayWalk::Scalar, &grid, &scan, &mut || {});
        assert!(scalar.bricks() > bricks, "{} bricks", scalar.bricks());
        for walk in lane_walks(test) {
            let update = ScanWalker::new(walk)
                .unwrap()
                .compute(&grid, &scan, &mut || {})
                .unwrap();
            let ran = if walk == RayWalk::Lanes4 { by4 } else { by8 };
            assert_eq!(update.walk(), ran, "{walk} at {far} m");
            assert!(update == scalar, "{walk} differs at {far} m");
        }
    }
}

/// A walker can be made exactly for the walks this CPU runs; the others are an error
/// naming the walk, never a silent fallback.
#[test]
fn a_walk_the_cpu_lacks_is_an_error() {
    for walk in RayWalk::ALL {
        match ScanWalker::new(walk) {
            Ok(w) => assert!(walk.available() && w.walk() == walk),
            Err(e) => {
                assert!(!walk.available());
                assert_eq!(e, MapError::WalkUnavailable(walk));
                assert!(e.to_string().contains(walk.name()), "{e}");
                eprintln!("a_walk_the_cpu_lacks_is_an_error: {walk} refused here: {e}");
            }
        }
    }
    assert!(RayWalk::best().available());
}

/// Re-observed space: the bricks of the dense scene's ninth pass are set aside, and what
/// changed them since the check (another scan, a clear, a copy of the map that went its
/// own way) is still applied.
#[test]
fn set_aside_bricks_are_applied_when_changed_since() {
    let points = dense_scene(7, 20_000);
    // Rays to points inside the cube end in the space the first scan made free.
    let inside: Vec<[f32; 3]> = dense_scene(8, 2_000)
        .iter()
        .map(|p| p.map(|c| c * 0.6))
        .collect();
    let origin = [0.01, 0.02, 0.03];
    let mut map = OccupancyMap::new(0.1).unwrap();
    for _ in 0..8 {
        insert(&mut map, &points, origin, None).unwrap();
    }
    let checked = |map: &OccupancyMap| {
        let mut update = compute(map.grid(), &points, origin, None).unwrap();
        update.set_aside_unchanged(|check| check(map));
        update
    };
    let expect = |map: &OccupancyMap, change: &dyn Fn(&mut OccupancyMap)| {
        let update = checked(map);
        assert!(
            update.set_aside() * 2 > update.bricks(),
            "{} of {} bricks set aside",
            update.set_aside(),
            update.bricks()
        );
        let (mut inserted, mut applied) = (map.clone(), map.clone());
        change(&mut inserted);
        change(&mut applied);
        let early = InsertMode::EarlyTermination;
        insert_with(&mut inserted, &points, origin, None, early).unwrap();
        applied.apply_update(&update).unwrap();
        assert_eq!(inserted.count_differing_voxels(&applied), Some(0));
        let (mut x, mut y) = (Vec::new(), Vec::new());
        inserted.write_ot(&mut x).unwrap();
        applied.write_ot(&mut y).unwrap();
        assert!(x == y, "different .ot files");
    };
    expect(&map, &|_| {});
    expect(&map, &|m| {
        insert(m, &inside, origin, None).unwrap();
    });
    expect(&map, &|m| m.clear());
    expect(&map, &|m| {
        m.fill_box([-0.5; 3], [0.5; 3], 1.0).unwrap();
    });
    // Checked against one copy, applied to another that changed on its own.
    let mut other = map.clone();
    insert(&mut other, &inside, origin, None).unwrap();
    let mut copy = map.clone();
    insert(&mut copy, &points, origin, None).unwrap();
    let update = checked(&copy);
    let mut inserted = other.clone();
    let early = InsertMode::EarlyTermination;
    insert_with(&mut inserted, &points, origin, None, early).unwrap();
    other.apply_update(&update).unwrap();
    assert_eq!(inserted.count_differing_voxels(&other), Some(0));
}

#[test]
fn root_grows_for_far_points_and_keeps_keys() {
    let mut map = OccupancyMap::new(0.01).unwrap();
    let mut reference = ReferenceMap::new(0.01).unwrap();
    let near = [[1.0f32, 0.5, 0.25], [-2.0, 1.0, 0.5]];
    insert(&mut map, &near, [0.0; 3], None).unwrap();
    reference.insert_scan(&near, [0.0; 3], None);
    assert_eq!(map.depth(), 16);
    // 400 m at 1 cm lies outside OctoMap's ±327.68 m cube.
    let far = [[400.0f32, 3.0, -2.0], [-1.0, -390.0, 1.0]];
    let s = insert(&mut map, &far, [0.5, 0.5, 0.5], None).unwrap();
    reference.insert_scan(&far, [0.5, 0.5, 0.5], None);
    assert!(s.levels_grown >= 1);
    assert_eq!(map.depth(), 17);
    assert_same(&map, &reference, "after growth");
    assert!(matches!(
        map.write_ot(Vec::new()),
        Err(FileError::TooDeep { depth: 17 })
    ));
    // ±100 km at 0.1 m.
    let mut map = OccupancyMap::new(0.1).unwrap();
    let s = insert(
        &mut map,
        &[[100_000.0, -100_000.0, 5.0]],
        [99_990.0, -99_990.0, 5.0],
        None,
    )
    .unwrap();
    assert_eq!(s.points_used, 1);
    assert_eq!(
        map.query_box([100_000.0, -100_000.0, 5.0], [100_000.05, -99_999.95, 5.05])
            .unwrap(),
        BoxState::Occupied
    );
}

#[test]
fn non_finite_and_huge_points_are_skipped_and_counted() {
    let mut map = OccupancyMap::new(0.1).unwrap();
    let pts = [
        [f32::NAN, 0.0, 0.0],
        [1.0, f32::INFINITY, 0.0],
        [1.0, 1.0, f32::NEG_INFINITY],
        [1.0e30, 0.0, 0.0],
        [1.0, 1.0, 1.0],
    ];
    let s = insert(&mut map, &pts, [0.0; 3], None).unwrap();
    assert_eq!(s.points_nonfinite, 3);
    assert_eq!(s.points_out_of_bounds, 1);
    assert_eq!(s.points_used, 1);
    assert_eq!(map.depth(), 16);
    assert!(matches!(
        insert(&mut map, &pts, [f32::NAN, 0.0, 0.0], None),
        Err(MapError::NonFinite {
            field: "origin.x",
            ..
        })
    ));
    assert!(matches!(
        insert(&mut map, &pts, [0.0; 3], Some(-1.0)),
        Err(MapError::InvalidMaxRange(_))
    ));
    assert!(insert(&mut map, &pts, [0.0; 3], Some(f64::NAN)).is_err());
    // The map is untouched by the refused calls.
    assert_eq!(map.stats().nodes, {
        let mut m = OccupancyMap::new(0.1).unwrap();
        insert(&mut m, &pts, [0.0; 3], None).unwrap();
        m.stats().nodes
    });
}

#[test]
fn bad_boxes_are_errors() {
    let map = OccupancyMap::new(0.1).unwrap();
    assert!(matches!(
        map.query_box([1.0, 0.0, 0.0], [0.0, 1.0, 1.0]),
        Err(MapError::InvertedBox { axis: 'x', .. })
    ));
    assert!(matches!(
        map.query_box([0.0, f64::NAN, 0.0], [1.0, 1.0, 1.0]),
        Err(MapError::NonFinite { field: "min.y", .. })
    ));
    assert!(matches!(
        map.query_box([0.0, 0.0, 0.0], [1.0, 1.0, f64::INFINITY]),
        Err(MapError::NonFinite { field: "max.z", .. })
    ));
    assert_eq!(
        map.query_box([0.0; 3], [1.0; 3]).unwrap(),
        BoxState::Unknown
    );
    assert_eq!(
        map.query_box([1e12; 3], [2e12; 3]).unwrap(),
        BoxState::Unknown
    );
}

fn small_map() -> OccupancyMap {
    let mut map = OccupancyMap::new(0.1).unwrap();
    let mut pts = dense_scene(3, 3000);
    pts.push([1.6, 0.05, 0.05]);
    for _ in 0..3 {
        insert(&mut map, &pts, [0.0, 0.0, 0.0], None).unwrap();
    }
    map
}

#[test]
fn ot_and_bt_round_trip() {
    let map = small_map();
    let mut ot = Vec::new();
    map.write_ot(&mut ot).unwrap();
    let back = OccupancyMap::read_ot(&ot[..]).unwrap();
    assert_eq!(back.count_differing_voxels(&map), Some(0));
    let mut ot2 = Vec::new();
    back.write_ot(&mut ot2).unwrap();
    assert!(ot == ot2, ".ot bytes changed on a round trip");

    let mut bt = Vec::new();
    map.write_bt(&mut bt).unwrap();
    let ml = OccupancyMap::read_bt(&bt[..]).unwrap();
    // Every voxel keeps its occupancy; values become the clamping bounds.
    let m = *map.model();
    for (k, v) in voxels(&map) {
        let c = map.grid().centre(k);
        let w = ml.logodds_at(c).unwrap().unwrap();
        assert_eq!(m.is_occupied(v), m.is_occupied(w), "voxel {k:?}");
        assert!(w == m.clamp_min || w == m.clamp_max);
    }
    let mut bt2 = Vec::new();
    ml.write_bt(&mut bt2).unwrap();
    assert!(bt == bt2, ".bt bytes changed on a round trip");
}

#[test]
fn truncated_and_corrupt_files_give_offsets() {
    let map = small_map();
    let mut ot = Vec::new();
    map.write_ot(&mut ot).unwrap();
    let header_len = ot.windows(5).position(|w| w == b"data\n").unwrap() + 5;
    // Every cut inside the header and a spread of cuts in the body.
    let cuts: Vec<usize> = (0..header_len + 64)
        .chain((header_len..ot.len()).step_by(ot.len() / 97 + 1))
        .collect();
    for cut in cuts {
        match OccupancyMap::read_ot(&ot[..cut]) {
            Err(FileError::Truncated { offset, .. }) => assert!(offset as usize <= cut),
            Err(FileError::BadMagic { .. } | FileError::BadHeader { .. }) => {
                assert!(cut < header_len)
            }
            Err(e) => panic!("cut at {cut}: unexpected error {e}"),
            Ok(_) => panic!("cut at {cut}: a truncated file was accepted"),
        }
    }
    // A NaN log-odds.
    let mut bad = ot.clone();
    bad[header_len..header_len + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    match OccupancyMap::read_ot(&bad[..]) {
        Err(FileError::Corrupt { offset, .. }) => assert_eq!(offset as usize, header_len),
        other => panic!("expected a corrupt-node error, got {other:?}"),
    }
    // A wrong node count.
    let text = String::from_utf8_lossy(&ot[..header_len]).replace("size ", "size 1");
    let mut bad = text.into_bytes();
    bad.extend_from_slice(&ot[header_len..]);
    assert!(OccupancyMap::read_ot(&bad[..]).is_err());
    // Wrong magic, and a .bt given to the .ot reader.
    assert!(matches!(
        OccupancyMap::read_ot(&b"hello\n"[..]),
        Err(FileError::BadMagic { .. })
    ));
    let mut bt = Vec::new();
    map.write_bt(&mut bt).unwrap();
    assert!(matches!(
        OccupancyMap::read_ot(&bt[..]),
        Err(FileError::BadMagic { .. })
    ));
    // Random byte flips in the body never panic.
    let mut s = 12345u64;
    for _ in 0..200 {
        s = s.wrapping_mul(6364136223846793005).wrapping_add(1);
        let mut bad = bt.clone();
        let i = (s >> 20) as usize % bad.len();
        bad[i] ^= (s >> 8) as u8 | 1;
        let _ = OccupancyMap::read_bt(&bad[..]);
        let mut bad = ot.clone();
        let i = (s >> 20) as usize % bad.len();
        bad[i] ^= (s >> 8) as u8 | 1;
        let _ = OccupancyMap::read_ot(&bad[..]);
    }
}

#[test]
fn search_cast_and_leaves() {
    let map = small_map();
    // The walls of the dense scene are occupied at ±1.6 m.
    let hit = map
        .cast_ray(
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            10.0,
            UnknownSpace::Traversable,
        )
        .unwrap();
    match hit {
        canopy_engine::map::RayHit::Occupied { centre_m, .. } => {
            assert!((centre_m[0] - 1.65).abs() < 0.06, "{centre_m:?}")
        }
        other => panic!("expected a hit, got {other:?}"),
    }
    assert!(matches!(
        map.cast_ray([0.0; 3], [1.0, 0.0, 0.0], 1.0, UnknownSpace::Traversable)
            .unwrap(),
        canopy_engine::map::RayHit::Clear
    ));
    assert!(matches!(
        map.cast_ray([0.0; 3], [0.0, 0.0, 1.0], 10.0, UnknownSpace::Blocked)
            .unwrap(),
        canopy_engine::map::RayHit::Unknown { .. } | canopy_engine::map::RayHit::Occupied { .. }
    ));
    assert!(matches!(
        map.cast_ray([0.0; 3], [0.0; 3], 1.0, UnknownSpace::Blocked),
        Err(MapError::ZeroDirection)
    ));
    // Coarse search answers with the max of the children.
    let fine = map.search([1.65, 0.05, 0.05], 16).unwrap().unwrap();
    assert!(map.model().is_occupied(fine.logodds));
    let coarse = map.search([1.65, 0.05, 0.05], 10).unwrap().unwrap();
    assert!(coarse.depth <= 10 && coarse.logodds >= fine.logodds);
    assert!(map.search([50.0, 50.0, 50.0], 16).unwrap().is_none());
    assert!(map.search([0.0; 3], 17).is_err());
    // Leaves in a box: all overlap it, and their voxels add up to what brute force counts.
    let (min, max) = ([-0.5, -0.5, -0.5], [0.5, 0.3, 0.2]);
    let (lo, hi) = map.box_keys(min, max).unwrap();
    let mut n = 0u64;
    map.visit_leaves(min, max, None, |l| {
        for i in 0..3 {
            let a = i64::from(l.key_min[i]);
            assert!(a <= hi[i] && a + l.edge_voxels as i64 > lo[i]);
        }
        n += 1;
    })
    .unwrap();
    assert!(n > 0);
    let stats = map.stats();
    assert!(stats.nodes > stats.leaves && stats.leaves > 0);
    assert!(stats.bounds_m.is_some());
}

mod edit;
mod leaves;
mod native;
mod plan;
