//! Replanning: what of a previous plan's corridor a new plan keeps (see [the planner's
//! design](super), section *Replanning*).
//!
//! The previous corridor is a chain of boxes that were free when it was planned. From the
//! last box whose centre region (the box shrunk by the robot radius) holds the new start,
//! each box is asked again with a box query, in order; the free ones up to the first that
//! is not are kept, and so are none after a box whose centre region holds the goal. Kept
//! boxes still chain (consecutive boxes' centre regions overlap, as when they were grown),
//! they are free in the current map, and the start lies in the first: the trajectory can
//! use them as they are.

use super::probe::Probe;
use super::types::Aabb;

/// What became of the previous corridor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReuseOutcome {
    /// The start lies in none of its boxes' centre regions: planned from scratch.
    StartOutside,
    /// The box holding the start is no longer free (or leaves the bounds): planned from
    /// scratch.
    Blocked,
    /// Some boxes were kept, and the rest planned from the last of them.
    Partial,
    /// The boxes up to the one holding the goal were kept: no path search.
    Whole,
    /// Boxes were kept, but no path went on from them: planned from scratch.
    Abandoned,
}

/// What a plan reused of the previous corridor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Reuse {
    pub outcome: ReuseOutcome,
    /// Boxes kept (the first ones of the new corridor).
    pub boxes_reused: usize,
    /// Boxes of the previous corridor from the one holding the start on.
    pub boxes_offered: usize,
    /// Box queries spent re-checking them.
    pub queries: u64,
}

/// The kept boxes and, for a partial reuse, the point the path search goes on from.
#[derive(Debug, Clone)]
pub(crate) struct Kept {
    pub boxes: Vec<Aabb>,
    pub junction: Option<[f64; 3]>,
}

/// Re-checks `previous` for a plan from `start` to `goal` (see the module docs). `bounds`
/// is the region the corridor must stay in; `cell_m` the fine search cell, which a partial
/// reuse's junction keeps clear of the last kept box's centre-region walls where it can.
pub(crate) fn reuse(
    previous: &[Aabb],
    start: [f64; 3],
    goal: [f64; 3],
    robot_radius_m: f64,
    cell_m: f64,
    bounds: &Aabb,
    probe: &mut Probe<'_>,
) -> (Reuse, Kept) {
    let r = robot_radius_m;
    let before = probe.queries;
    let centre_region = |b: &Aabb| b.inflated(-r);
    let Some(k) = previous
        .iter()
        .rposition(|b| centre_region(b).contains_point(start, 1e-9))
    else {
        let reuse = Reuse {
            outcome: ReuseOutcome::StartOutside,
            boxes_reused: 0,
            boxes_offered: 0,
            queries: 0,
        };
        let kept = Kept {
            boxes: Vec::new(),
            junction: None,
        };
        return (reuse, kept);
    };
    let mut boxes = Vec::new();
    let mut whole = false;
    for b in &previous[k..] {
        if !(bounds.contains(b) && probe.is_free(b)) {
            break;
        }
        boxes.push(*b);
        if centre_region(b).contains_point(goal, 0.0) {
            whole = true;
            break;
        }
    }
    let outcome = match (boxes.last(), whole) {
        (None, _) => ReuseOutcome::Blocked,
        (Some(_), true) => ReuseOutcome::Whole,
        (Some(_), false) => ReuseOutcome::Partial,
    };
    let junction = match (outcome, boxes.last()) {
        (ReuseOutcome::Partial, Some(last)) => {
            // The point of the last box's centre region nearest the goal, a cell inside
            // its walls where the region is wide enough (else its middle on that axis).
            let c = centre_region(last);
            Some(std::array::from_fn(|i| {
                let (lo, hi) = (c.min_m[i] + cell_m, c.max_m[i] - cell_m);
                if lo <= hi {
                    goal[i].clamp(lo, hi)
                } else {
                    0.5 * (c.min_m[i] + c.max_m[i])
                }
            }))
        }
        _ => None,
    };
    let reuse = Reuse {
        outcome,
        boxes_reused: boxes.len(),
        boxes_offered: previous.len() - k,
        queries: probe.queries - before,
    };
    (reuse, Kept { boxes, junction })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;
    use crate::map::{OccupancyMap, UnknownSpace};

    #[test]
    fn free_boxes_from_the_start_are_kept_up_to_the_first_blocked_one() {
        let mut map = OccupancyMap::new(0.1).unwrap();
        map.fill_box([0.0, 0.0, 0.0], [22.0, 4.0, 3.0], -2.0)
            .unwrap();
        let corridor: Vec<Aabb> = (0..5)
            .map(|i| {
                let x = 4.0 * f64::from(i);
                Aabb::new([x, 0.5, 0.5], [x + 5.0, 3.5, 2.5])
            })
            .collect();
        let bounds = Aabb::new([-1.0; 3], [23.0, 5.0, 4.0]);
        let r = 0.3;
        let run = |map: &OccupancyMap, start: [f64; 3], goal: [f64; 3]| {
            let mut probe = Probe::new(map, UnknownSpace::Blocked);
            reuse(&corridor, start, goal, r, 0.2, &bounds, &mut probe)
        };
        // All free, the goal in the last box: whole, from the box holding the start on.
        let (u, kept) = run(&map, [6.0, 2.0, 1.5], [19.0, 2.0, 1.5]);
        assert_eq!(u.outcome, ReuseOutcome::Whole);
        assert_eq!((u.boxes_reused, u.boxes_offered), (4, 4));
        assert_eq!(kept.boxes, corridor[1..].to_vec());
        assert_eq!(u.queries, 4);
        // The goal in box 2: kept up to it.
        let (u, _) = run(&map, [1.0, 2.0, 1.5], [10.5, 2.0, 1.5]);
        assert_eq!((u.outcome, u.boxes_reused), (ReuseOutcome::Whole, 3));
        // An obstacle in box 3: boxes 1 and 2 kept, the search goes on from inside box 2.
        map.fill_box([13.5, 1.5, 1.0], [14.0, 2.0, 1.5], 3.5)
            .unwrap();
        let (u, kept) = run(&map, [6.0, 2.0, 1.5], [19.0, 2.0, 1.5]);
        assert_eq!((u.outcome, u.boxes_reused), (ReuseOutcome::Partial, 2));
        let j = kept.junction.unwrap();
        assert!(
            corridor[2].inflated(-r - 0.2).contains_point(j, 1e-9),
            "{j:?}"
        );
        // The start's own box blocked; the start outside every box.
        let (u, _) = run(&map, [15.0, 2.0, 1.5], [19.0, 2.0, 1.5]);
        assert_eq!((u.outcome, u.boxes_reused), (ReuseOutcome::Blocked, 0));
        let (u, _) = run(&map, [6.0, 3.9, 1.5], [19.0, 2.0, 1.5]);
        assert_eq!(u.outcome, ReuseOutcome::StartOutside);
    }
}
