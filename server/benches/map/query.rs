//! The box-query section: `query_box` against point lookups, leaf iteration and OctoMap.

use std::path::PathBuf;
use std::time::Instant;

use canopy_server::map::{BoxState, OccupancyMap};
use canopy_server::plan::worlds::SplitMix64;

use crate::common::median;
use crate::octomap;

use super::{build, ns, Scans};

/// Box state by checking every finest voxel with a point lookup (the naive reference).
fn query_by_points(map: &OccupancyMap, min: [f64; 3], max: [f64; 3]) -> BoxState {
    let (lo, hi) = map.box_keys(min, max).expect("box");
    let mut unknown = false;
    for x in lo[0]..=hi[0] {
        for y in lo[1]..=hi[1] {
            for z in lo[2]..=hi[2] {
                match map.voxel_logodds([x as i32, y as i32, z as i32]) {
                    Some(v) if map.model().is_occupied(v) => return BoxState::Occupied,
                    Some(_) => {}
                    None => unknown = true,
                }
            }
        }
    }
    if unknown {
        BoxState::Unknown
    } else {
        BoxState::Free
    }
}

/// Box state by iterating the leaves that overlap the box.
fn query_by_leaves(map: &OccupancyMap, min: [f64; 3], max: [f64; 3]) -> BoxState {
    let (lo, hi) = map.box_keys(min, max).expect("box");
    let want: u64 = (0..3).map(|i| (hi[i] - lo[i] + 1) as u64).product();
    let mut occupied = false;
    let mut covered = 0u64;
    map.visit_leaves(min, max, None, |l| {
        occupied |= map.model().is_occupied(l.logodds);
        let mut vol = 1u64;
        for i in 0..3 {
            let a = i64::from(l.key_min[i]).max(lo[i]);
            let b = (i64::from(l.key_min[i]) + l.edge_voxels as i64 - 1).min(hi[i]);
            vol *= (b - a + 1).max(0) as u64;
        }
        covered += vol;
    })
    .expect("box");
    if occupied {
        BoxState::Occupied
    } else if covered < want {
        BoxState::Unknown
    } else {
        BoxState::Free
    }
}

/// Median nanoseconds of `f` over `reps` calls, with its answer.
fn time_ns(reps: usize, mut f: impl FnMut() -> BoxState) -> (f64, BoxState) {
    let mut t = Vec::with_capacity(reps);
    let mut answer = BoxState::Free;
    for _ in 0..reps {
        let s = Instant::now();
        answer = std::hint::black_box(f());
        t.push(s.elapsed().as_nanos() as f64);
    }
    (median(&t), answer)
}

pub(crate) fn query_bench(
    scans: &Scans,
    bin: &Option<PathBuf>,
    quick: bool,
    out: &mut impl FnMut(String),
) {
    let map = build(scans);
    // Box centres: random known leaves of the map, so the boxes sit in observed space.
    let mut centres = Vec::new();
    map.visit_leaves([-1e4; 3], [1e4; 3], None, |l| {
        if l.edge_voxels == 1 {
            centres.push(map.grid().centre(l.key_min));
        }
    })
    .expect("leaves");
    let mut rng = SplitMix64::new(42);
    let n = if quick { 60 } else { 200 };
    let picks: Vec<[f64; 3]> = (0..n)
        .map(|_| centres[(rng.next_u64() % centres.len() as u64) as usize])
        .collect();
    let ot = std::env::temp_dir().join(format!("canopy-bench-{}.ot", std::process::id()));
    let wrote = std::fs::File::create(&ot)
        .ok()
        .and_then(|f| map.write_ot(std::io::BufWriter::new(f)).ok())
        .is_some();

    out("### Box queries on the Ouster map (median per box)\n".into());
    out(format!(
        "{n} boxes per size, centred on random known voxels. Point lookups and leaf iteration are the naive methods on Canopy's own map; OctoMap's columns run the same two methods in OctoMap on the same map (read from the .ot Canopy wrote, which is byte-identical to OctoMap's).\n"
    ));
    out("| cube | Canopy query_box | every voxel by point lookup | ratio | leaves in the box | ratio | OctoMap per-voxel search | ratio | OctoMap leaf iterator | ratio | answers occ/unk/free |".into());
    out("|---|---|---|---|---|---|---|---|---|---|---|".into());
    for edge in [0.5f64, 2.0, 8.0] {
        let boxes: Vec<([f64; 3], [f64; 3])> = picks
            .iter()
            .map(|c| (c.map(|v| v - edge / 2.0), c.map(|v| v + edge / 2.0)))
            .collect();
        let (mut fast, mut points, mut leaves) = (Vec::new(), Vec::new(), Vec::new());
        let mut counts = [0usize; 3];
        let slow_reps = if edge > 4.0 { 1 } else { 3 };
        for (min, max) in &boxes {
            let (t, a) = time_ns(101, || map.query_box(*min, *max).expect("box"));
            let (tp, ap) = time_ns(slow_reps, || query_by_points(&map, *min, *max));
            let (tl, al) = time_ns(slow_reps.max(3), || query_by_leaves(&map, *min, *max));
            assert_eq!(a, ap, "box {min:?}..{max:?}: query_box vs point lookups");
            assert_eq!(a, al, "box {min:?}..{max:?}: query_box vs leaves");
            counts[match a {
                BoxState::Occupied => 0,
                BoxState::Unknown => 1,
                BoxState::Free => 2,
            }] += 1;
            fast.push(t);
            points.push(tp);
            leaves.push(tl);
        }
        let (f, p, l) = (median(&fast), median(&points), median(&leaves));
        let octo = if wrote {
            bin.as_ref()
                .and_then(|b| match octomap::query(b, &ot, &boxes, 3) {
                    Ok(r) => Some(r),
                    Err(e) => {
                        eprintln!("OctoMap query failed: {e}");
                        None
                    }
                })
        } else {
            None
        };
        if let Some(r) = &octo {
            for (i, (min, max)) in boxes.iter().enumerate() {
                let a = map.query_box(*min, *max).expect("box");
                let code = match a {
                    BoxState::Free => 0,
                    BoxState::Unknown => 1,
                    BoxState::Occupied => 2,
                };
                assert_eq!(
                    r.answers[i], code,
                    "OctoMap disagrees on box {min:?}..{max:?}"
                );
            }
        }
        let om = octo.as_ref().map(|r| median(&r.ns_median));
        let ol = octo.as_ref().map(|r| median(&r.leaf_ns_median));
        out(format!(
            "| {edge} m | {} | {} | {:.0}x | {} | {:.0}x | {} | {} | {} | {} | {}/{}/{} |",
            ns(f),
            ns(p),
            p / f,
            ns(l),
            l / f,
            om.map_or("-".into(), ns),
            om.map_or("-".into(), |o| format!("{:.0}x", o / f)),
            ol.map_or("-".into(), ns),
            ol.map_or("-".into(), |o| format!("{:.0}x", o / f)),
            counts[0],
            counts[1],
            counts[2],
        ));
    }
    let _ = std::fs::remove_file(&ot);
    out(String::new());
}
