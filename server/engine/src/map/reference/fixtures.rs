//! Maps the engine's unit tests check against the reference: small random ones and a
//! recording's.

#![allow(clippy::unwrap_used)]

use crate::map::{InsertMode, Key, OccupancyMap, Scan};

/// A small random map (about ±3 m at 0.1 m): uniform blocks written directly (so that
/// pruned leaves of several sizes exist, free and occupied) and a few scans over them.
pub(crate) fn random_map(seed: u64) -> OccupancyMap {
    let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    let mut next = move |n: u64| {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (s >> 33) % n
    };
    let mut map = OccupancyMap::new(0.1).unwrap();
    let model = *map.model();
    for _ in 0..next(4) + 1 {
        let edge = [1i32, 2, 4, 8, 16][next(5) as usize];
        let lo: Key = std::array::from_fn(|_| (next(4) as i32 - 2) * 16);
        let hi = lo.map(|c| c + edge * 2 - 1);
        let v = match next(3) {
            0 => model.clamp_min,
            1 => model.clamp_max,
            _ => next(100) as f32 / 25.0 - 2.0,
        };
        map.fill_keys(lo, hi, v).unwrap();
    }
    for _ in 0..next(3) {
        let origin = [0, 1, 2].map(|_| next(40) as f32 / 10.0 - 2.0);
        let points: Vec<[f32; 3]> = (0..next(200) + 1)
            .map(|_| [0, 1, 2].map(|_| next(60) as f32 / 10.0 - 3.0))
            .collect();
        map.insert_scan(&Scan::world(points, origin), InsertMode::fastest())
            .unwrap();
    }
    map
}

/// The VLP-16 recording's map (every frame, 0.1 m).
pub(crate) fn vlp16_map() -> OccupancyMap {
    let graph = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data/velodyne_vlp16/scans.graph");
    let mut map = OccupancyMap::new(0.1).unwrap();
    for frame in canopy_recording::open(&graph).unwrap() {
        let frame = frame.unwrap();
        let scan = Scan::world(frame.points_world(), frame.origin_world());
        map.insert_scan(&scan, InsertMode::fastest()).unwrap();
    }
    map
}
