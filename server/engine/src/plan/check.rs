//! The final check, the planner's last phase: the trajectory, sampled densely, against its
//! corridor, the map and the limits. Nothing that fails here is returned as a plan.

use super::bezier::derivative_control_points;
use super::probe::Probe;
use super::types::{Aabb, Trajectory};

/// What the check asks of a trajectory.
#[derive(Debug, Clone, Copy)]
pub(crate) struct CheckSpec<'a> {
    /// The region of each segment's robot centre (its corridor box shrunk by the radius).
    pub regions: &'a [Aabb],
    pub robot_radius_m: f64,
    pub v_max_mps: f64,
    pub a_max_mps2: f64,
    /// Largest distance between two consecutive samples, metres.
    pub spacing_m: f64,
    /// Largest time between two samples, seconds.
    pub max_dt_s: f64,
}

/// The first violation found.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Violation {
    pub t_s: f64,
    pub what: String,
}

/// Relative slack for the limits and absolute slack (metres) for the boxes: the QP's
/// solution is exact only to the solver's tolerance.
const LIMIT_SLACK: f64 = 1e-6;
const BOX_SLACK_M: f64 = 1e-6;

fn norm(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

/// Samples every segment (both ends included) at most `spacing_m` apart in space and
/// `max_dt_s` in time, and checks each sample:
/// inside its segment's region, the robot's box free in the map, speed and acceleration
/// within the limits. Returns the number of samples checked.
pub(crate) fn check(
    traj: &Trajectory,
    spec: &CheckSpec<'_>,
    probe: &mut Probe<'_>,
) -> Result<usize, Violation> {
    if traj.segments.len() != spec.regions.len() {
        return Err(Violation {
            t_s: 0.0,
            what: format!(
                "{} segments for {} corridor boxes",
                traj.segments.len(),
                spec.regions.len()
            ),
        });
    }
    let mut t0 = 0.0;
    let mut count = 0;
    for (seg, region) in traj.segments.iter().zip(spec.regions) {
        // The largest speed on the segment is at most the largest velocity control point
        // (convex hull), so this many samples are at most `spacing_m` apart.
        let v_bound = derivative_control_points(&seg.control_points_m, seg.duration_s, 1)
            .iter()
            .map(|v| norm(*v))
            .fold(0.0, f64::max);
        let by_space = (v_bound * seg.duration_s / spec.spacing_m).ceil();
        let by_time = (seg.duration_s / spec.max_dt_s).ceil();
        let n = by_space.max(by_time).clamp(1.0, 1e6) as usize;
        for j in 0..=n {
            let t = t0 + seg.duration_s * j as f64 / n as f64;
            let fail = |what: String| Violation { t_s: t, what };
            // Some for every t: the loop runs over the trajectory's segments.
            let Some(s) = traj.eval(t) else {
                return Err(fail("the trajectory has no segments".to_owned()));
            };
            count += 1;
            if !region.contains_point(s.position_m, BOX_SLACK_M) {
                return Err(fail(format!(
                    "position {:?} leaves its corridor box {region:?}",
                    s.position_m
                )));
            }
            let robot = Aabb::around(s.position_m, spec.robot_radius_m);
            if !probe.is_free(&robot) {
                return Err(fail(format!(
                    "the robot's box at {:?} is not free in the map",
                    s.position_m
                )));
            }
            let v = norm(s.velocity_mps);
            if v > spec.v_max_mps * (1.0 + LIMIT_SLACK) {
                return Err(fail(format!(
                    "speed {v} m/s exceeds v_max {}",
                    spec.v_max_mps
                )));
            }
            let a = norm(s.acceleration_mps2);
            if a > spec.a_max_mps2 * (1.0 + LIMIT_SLACK) {
                return Err(fail(format!(
                    "acceleration {a} m/s² exceeds a_max {}",
                    spec.a_max_mps2
                )));
            }
        }
        t0 += seg.duration_s;
    }
    Ok(count)
}
