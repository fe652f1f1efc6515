//! Seeded synthetic worlds for planner tests and benchmarks: random forests of cylinders
//! and boxes in a 40 m × 40 m × 5 m volume (the size of the Btraj benchmark), and halls
//! split by walls with doors. Space inside the volume is known (free or occupied), space
//! outside it is unknown.
//!
//! Test support, not public API: compiled only for the crate's own tests and with the
//! `test-support` feature, which the crate's benches and integration tests and the
//! end-to-end tests crate enable.

use crate::map::{MapError, OccupancyMap};

use super::types::Aabb;
pub use crate::map::reference::SplitMix64;

/// A vertical obstacle standing on the floor, full height.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Obstacle {
    Cylinder { centre_m: [f64; 2], radius_m: f64 },
    Block { min_m: [f64; 2], max_m: [f64; 2] },
}

impl Obstacle {
    /// Whether the obstacle's footprint comes within `clearance_m` of point `p` (square
    /// clearance, matching the robot's square footprint).
    pub fn near(&self, p: [f64; 2], clearance_m: f64) -> bool {
        match *self {
            Obstacle::Cylinder { centre_m, radius_m } => {
                // Distance from the cylinder's axis to the square around p.
                let dx = ((p[0] - centre_m[0]).abs() - clearance_m).max(0.0);
                let dy = ((p[1] - centre_m[1]).abs() - clearance_m).max(0.0);
                dx * dx + dy * dy < radius_m * radius_m
            }
            Obstacle::Block { min_m, max_m } => {
                (0..2).all(|i| p[i] + clearance_m > min_m[i] && p[i] - clearance_m < max_m[i])
            }
        }
    }
}

/// A synthetic world: its map and what went into it.
#[derive(Debug, Clone)]
pub struct World {
    pub map: OccupancyMap,
    /// The known volume.
    pub volume: Aabb,
    pub obstacles: Vec<Obstacle>,
    /// A start and a goal, kept clear of obstacles.
    pub start_m: [f64; 3],
    pub goal_m: [f64; 3],
}

/// Log-odds written for free and occupied space (the default model's clamps).
const FREE: f32 = -2.0;
const OCCUPIED: f32 = 3.5;

fn paint(map: &mut OccupancyMap, volume: &Aabb, obstacles: &[Obstacle]) {
    // Generated boxes are finite, ordered and small, so the fills cannot fail.
    let _ = map.fill_box(volume.min_m, volume.max_m, FREE);
    let res = map.resolution_m();
    let (z0, z1) = (volume.min_m[2], volume.max_m[2]);
    for o in obstacles {
        match *o {
            Obstacle::Block { min_m, max_m } => {
                let _ = map.fill_box([min_m[0], min_m[1], z0], [max_m[0], max_m[1], z1], OCCUPIED);
            }
            Obstacle::Cylinder { centre_m, radius_m } => {
                // One x-column of voxels at a time: the y-extent of the disc at the
                // column's nearest x (so every voxel the disc touches is painted).
                let mut x = ((centre_m[0] - radius_m) / res).floor() * res;
                while x < centre_m[0] + radius_m {
                    let nearest = (centre_m[0]).clamp(x, x + res);
                    let dx = nearest - centre_m[0];
                    let h = (radius_m * radius_m - dx * dx).max(0.0).sqrt();
                    let _ = map.fill_box(
                        [x, centre_m[1] - h, z0],
                        [x + res, centre_m[1] + h, z1],
                        OCCUPIED,
                    );
                    x += res;
                }
            }
        }
    }
}

/// A random forest (seeded): `cylinders` cylinders of radius 0.3–0.8 m and `blocks`
/// blocks of 0.6–2 m, full height, in a 40 × 40 × 5 m volume at `resolution_m`; start
/// and goal near opposite corners (about 50 m apart) at 1–4 m height, with 1.5 m of
/// clearance from every obstacle.
pub fn forest(
    seed: u64,
    resolution_m: f64,
    cylinders: usize,
    blocks: usize,
) -> Result<World, MapError> {
    let mut rng = SplitMix64::new(seed);
    let volume = Aabb::new([-20.0, -20.0, 0.0], [20.0, 20.0, 5.0]);
    let start_m = [
        rng.uniform(-18.5, -17.0),
        rng.uniform(-18.5, -17.0),
        rng.uniform(1.0, 4.0),
    ];
    let goal_m = [
        rng.uniform(17.0, 18.5),
        rng.uniform(17.0, 18.5),
        rng.uniform(1.0, 4.0),
    ];
    let mut obstacles = Vec::with_capacity(cylinders + blocks);
    let mut tries = 0;
    while obstacles.len() < cylinders + blocks && tries < 100 * (cylinders + blocks) {
        tries += 1;
        let c = [rng.uniform(-20.0, 20.0), rng.uniform(-20.0, 20.0)];
        let o = if obstacles.len() < cylinders {
            Obstacle::Cylinder {
                centre_m: c,
                radius_m: rng.uniform(0.3, 0.8),
            }
        } else {
            let (w, d) = (rng.uniform(0.6, 2.0), rng.uniform(0.6, 2.0));
            Obstacle::Block {
                min_m: [c[0] - 0.5 * w, c[1] - 0.5 * d],
                max_m: [c[0] + 0.5 * w, c[1] + 0.5 * d],
            }
        };
        let clear = |p: [f64; 3]| !o.near([p[0], p[1]], 1.5);
        if clear(start_m) && clear(goal_m) {
            obstacles.push(o);
        }
    }
    let mut map = OccupancyMap::new(resolution_m)?;
    paint(&mut map, &volume, &obstacles);
    Ok(World {
        map,
        volume,
        obstacles,
        start_m,
        goal_m,
    })
}

/// A 30 × 10 × 4 m hall split by `walls` walls 0.4 m thick, each with one door of
/// 1.2 m × 2 m at a random place (seeded); start and goal at the two ends.
pub fn walls_with_doors(seed: u64, resolution_m: f64, walls: usize) -> Result<World, MapError> {
    let mut rng = SplitMix64::new(seed);
    let volume = Aabb::new([0.0, 0.0, 0.0], [30.0, 10.0, 4.0]);
    let mut obstacles = Vec::new();
    let mut doors = Vec::new();
    for w in 0..walls {
        let x = 30.0 * (w + 1) as f64 / (walls + 1) as f64;
        let y = rng.uniform(0.5, 8.3);
        let z = rng.uniform(0.0, 2.0);
        doors.push(Aabb::new([x - 0.2, y, z], [x + 0.2, y + 1.2, z + 2.0]));
        obstacles.push(Obstacle::Block {
            min_m: [x - 0.2, 0.0],
            max_m: [x + 0.2, 10.0],
        });
    }
    let mut map = OccupancyMap::new(resolution_m)?;
    paint(&mut map, &volume, &obstacles);
    for d in &doors {
        let _ = map.fill_box(d.min_m, d.max_m, FREE);
    }
    Ok(World {
        map,
        volume,
        obstacles,
        start_m: [1.5, rng.uniform(1.5, 8.5), rng.uniform(1.0, 3.0)],
        goal_m: [28.5, rng.uniform(1.5, 8.5), rng.uniform(1.0, 3.0)],
    })
}

/// Naive solvability of a forest for a robot of half edge `radius_m` flying at a fixed
/// height: breadth-first search over the `step_m` grid of robot positions in the volume
/// whose square footprint clears every obstacle. Independent of the planner; obstacles
/// are full height, so the plane decides for the whole volume.
pub fn forest_is_solvable(world: &World, radius_m: f64, step_m: f64) -> bool {
    let v = &world.volume;
    let nx = ((v.max_m[0] - v.min_m[0]) / step_m) as i64;
    let ny = ((v.max_m[1] - v.min_m[1]) / step_m) as i64;
    let at = |i: i64, j: i64| {
        [
            v.min_m[0] + (i as f64 + 0.5) * step_m,
            v.min_m[1] + (j as f64 + 0.5) * step_m,
        ]
    };
    let free = |p: [f64; 2]| {
        p[0] - radius_m >= v.min_m[0]
            && p[0] + radius_m <= v.max_m[0]
            && p[1] - radius_m >= v.min_m[1]
            && p[1] + radius_m <= v.max_m[1]
            && world.obstacles.iter().all(|o| !o.near(p, radius_m))
    };
    let cell = |p: [f64; 3]| {
        (
            ((p[0] - v.min_m[0]) / step_m) as i64,
            ((p[1] - v.min_m[1]) / step_m) as i64,
        )
    };
    let (s, g) = (cell(world.start_m), cell(world.goal_m));
    let mut seen = vec![false; (nx * ny) as usize];
    let mut queue = std::collections::VecDeque::from([s]);
    seen[(s.0 * ny + s.1) as usize] = true;
    while let Some((i, j)) = queue.pop_front() {
        if (i, j) == g {
            return true;
        }
        for (di, dj) in [(1, 0), (-1, 0), (0, 1), (0, -1)] {
            let (a, b) = (i + di, j + dj);
            if a < 0 || b < 0 || a >= nx || b >= ny || seen[(a * ny + b) as usize] {
                continue;
            }
            seen[(a * ny + b) as usize] = true;
            if free(at(a, b)) {
                queue.push_back((a, b));
            }
        }
    }
    false
}

/// Up to `n` seeded random points inside `region` where the robot (a cube of half edge
/// `radius_m`) is in known free space; gives up after `100 * n` tries. For choosing starts
/// and goals in maps built from recordings.
pub fn free_points(
    map: &OccupancyMap,
    region: &Aabb,
    radius_m: f64,
    n: usize,
    seed: u64,
) -> Vec<[f64; 3]> {
    let mut rng = SplitMix64::new(seed);
    let mut out = Vec::with_capacity(n);
    for _ in 0..100 * n {
        if out.len() == n {
            break;
        }
        let p: [f64; 3] = std::array::from_fn(|i| rng.uniform(region.min_m[i], region.max_m[i]));
        let b = Aabb::around(p, radius_m);
        if map.query_box(b.min_m, b.max_m) == Ok(crate::map::BoxState::Free) {
            out.push(p);
        }
    }
    out
}
