//! The planner (`PlannerService`): a `PlanRequest` validated into the engine's request, and
//! a plan or a planning failure converted back.

use std::fmt::Display;
use std::time::Duration;

use canopy_proto::v1 as pb;
use tonic::Status;

use super::{box_m, invalid, pb_vec3, required, vec3, Member};
use crate::plan::{
    Aabb, Objective, Plan, PlanFailure, PlanOutput, PlanRequest, PlanStats, Reuse, ReuseOutcome,
    Sample, Segment, State, Trajectory, UnknownSpace,
};
use crate::service::status;

/// The smallest `sample_interval_s` accepted, seconds: 1 ms keeps the answer of a long
/// trajectory within the message limit (a 100 s trajectory is 100,000 samples, ~12 MB).
pub(crate) const MIN_SAMPLE_INTERVAL_S: f64 = 1e-3;

/// A required kinematic state: a finite position, and a finite velocity and acceleration
/// that are zero when absent.
fn kinematic_state(
    s: Option<pb::KinematicState>,
    field: impl Display + Copy,
) -> Result<State, Status> {
    let pb::KinematicState {
        position_m,
        velocity_mps,
        acceleration_mps2,
    } = required(s, field)?;
    let zero_if_absent = |v: Option<pb::Vec3>, name: &str| match v {
        None => Ok([0.0; 3]),
        Some(v) => vec3(Some(v), Member(field, name)),
    };
    Ok(State {
        position_m: vec3(position_m, Member(field, "position_m"))?,
        velocity_mps: zero_if_absent(velocity_mps, "velocity_mps")?,
        acceleration_mps2: zero_if_absent(acceleration_mps2, "acceleration_mps2")?,
    })
}

/// `v` if finite and > 0; else an error naming `field`, `or` saying what else it may be.
fn finite_positive(v: f64, field: impl Display + Copy, or: &str) -> Result<f64, Status> {
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        Err(invalid(
            field,
            format_args!("must be finite and > 0{or}, got {v}"),
        ))
    }
}

/// A required limit: finite and > 0.
fn positive(v: f64, field: impl Display + Copy) -> Result<f64, Status> {
    finite_positive(v, field, "")
}

/// A value whose 0 means the default (`None`); otherwise finite and > 0.
fn positive_or_default(v: f64, field: impl Display + Copy) -> Result<Option<f64>, Status> {
    (v != 0.0)
        .then(|| finite_positive(v, field, " (or 0 for the default)"))
        .transpose()
}

/// Validates a `PlanRequest` into the engine's request. Absent or zero optional fields take
/// [`PlanRequest::new`]'s defaults. What depends on the map (cell size against the
/// resolution, start and goal inside the bounds) the engine checks.
pub(crate) fn plan_request(r: pb::PlanRequest) -> Result<PlanRequest, Status> {
    let pb::PlanRequest {
        start,
        goal,
        robot_radius_m,
        v_max_mps,
        a_max_mps2,
        cell_size_m,
        allow_unknown,
        bounds_world,
        node_budget,
        deadline_ms,
        degree,
        objective,
        max_box_m,
        sample_interval_s,
        // Waited for by the handler.
        min_map_version: _,
        // Looked up by the handler (its corridor store).
        previous_plan_id: _,
        output,
    } = r;
    let start = kinematic_state(start, "start")?;
    let goal = kinematic_state(goal, "goal")?;
    let defaults = PlanRequest::new(start.position_m, goal.position_m);
    if !(robot_radius_m.is_finite() && robot_radius_m >= 0.0) {
        return Err(invalid(
            "robot_radius_m",
            format_args!("must be finite and >= 0, got {robot_radius_m}"),
        ));
    }
    let bounds = match bounds_world {
        None => None,
        Some(b) => {
            let (lo, hi) = box_m(Some(b), "bounds_world")?;
            Some(Aabb::new(lo, hi))
        }
    };
    let node_budget = match node_budget {
        0 => defaults.node_budget,
        n => usize::try_from(n).map_err(|_| {
            invalid(
                "node_budget",
                format_args!("{n} does not fit this server's address size"),
            )
        })?,
    };
    let degree = match degree {
        0 => defaults.degree,
        d @ 5..=7 => d as usize,
        d => {
            return Err(invalid(
                "degree",
                format_args!("must be 5, 6 or 7 (or 0 for 5), got {d}"),
            ))
        }
    };
    let objective = match pb::Objective::try_from(objective) {
        Ok(pb::Objective::Unspecified | pb::Objective::MinimumJerk) => Objective::MinimumJerk,
        Ok(pb::Objective::MinimumSnap) => Objective::MinimumSnap,
        Err(_) => {
            return Err(invalid(
                "objective",
                format_args!("unknown Objective value {objective}"),
            ))
        }
    };
    let sample_interval_s = match positive_or_default(sample_interval_s, "sample_interval_s")? {
        None => defaults.sample_interval_s,
        Some(dt) if dt >= MIN_SAMPLE_INTERVAL_S => dt,
        Some(dt) => {
            return Err(invalid(
                "sample_interval_s",
                format_args!("must be at least {MIN_SAMPLE_INTERVAL_S} s, got {dt}"),
            ))
        }
    };
    let output = match pb::PlanOutput::try_from(output) {
        Ok(pb::PlanOutput::Unspecified | pb::PlanOutput::Trajectory) => PlanOutput::Trajectory,
        Ok(pb::PlanOutput::Corridor) => PlanOutput::Corridor,
        Err(_) => {
            return Err(invalid(
                "output",
                format_args!("unknown PlanOutput value {output}"),
            ))
        }
    };
    let unknown_space = match allow_unknown {
        false => UnknownSpace::Blocked,
        true => UnknownSpace::Traversable,
    };
    Ok(PlanRequest {
        start,
        goal,
        robot_radius_m,
        v_max_mps: positive(v_max_mps, "v_max_mps")?,
        a_max_mps2: positive(a_max_mps2, "a_max_mps2")?,
        cell_size_m: positive_or_default(cell_size_m, "cell_size_m")?,
        unknown_space,
        bounds,
        node_budget,
        deadline: (deadline_ms != 0).then(|| Duration::from_millis(u64::from(deadline_ms))),
        degree,
        objective,
        max_box_m: positive_or_default(max_box_m, "max_box_m")?.unwrap_or(defaults.max_box_m),
        sample_interval_s,
        max_qp_attempts: defaults.max_qp_attempts,
        output,
        previous_corridor: None,
    })
}

fn pb_box(b: &Aabb) -> pb::Box {
    pb::Box {
        min_m: Some(pb_vec3(b.min_m)),
        max_m: Some(pb_vec3(b.max_m)),
    }
}

/// Mean time per query, nanoseconds (0 without queries).
fn mean_ns(total: Duration, queries: u64) -> f64 {
    if queries == 0 {
        0.0
    } else {
        total.as_secs_f64() * 1e9 / queries as f64
    }
}

pub(crate) fn plan_statistics(s: &PlanStats) -> pb::PlanStatistics {
    let PlanStats {
        path_queries,
        path_query_time,
        cells_expanded,
        path_cell_m,
        path_search: _,
        reuse_time: _,
        corridor_queries,
        corridor_query_time,
        check_queries,
        qp_solves,
        time_scale,
        path_time,
        corridor_time,
        qp_time,
        check_time,
        total_time,
    } = *s;
    pb::PlanStatistics {
        path_queries,
        corridor_queries,
        check_queries,
        cells_expanded,
        path_cell_m,
        qp_solves,
        time_scale,
        path_time_s: path_time.as_secs_f64(),
        corridor_time_s: corridor_time.as_secs_f64(),
        qp_time_s: qp_time.as_secs_f64(),
        check_time_s: check_time.as_secs_f64(),
        total_time_s: total_time.as_secs_f64(),
        path_query_time_s: path_query_time.as_secs_f64(),
        corridor_query_time_s: corridor_query_time.as_secs_f64(),
        mean_path_query_ns: mean_ns(path_query_time, path_queries),
        mean_corridor_query_ns: mean_ns(corridor_query_time, corridor_queries),
    }
}

fn bezier_segment(s: Segment) -> pb::BezierSegment {
    let Segment {
        duration_s,
        control_points_m,
    } = s;
    pb::BezierSegment {
        duration_s,
        control_points_m: control_points_m.into_iter().map(pb_vec3).collect(),
    }
}

fn trajectory_sample(s: &Sample) -> pb::TrajectorySample {
    let Sample {
        t_s,
        position_m,
        velocity_mps,
        acceleration_mps2,
    } = *s;
    pb::TrajectorySample {
        t_s,
        position_m: Some(pb_vec3(position_m)),
        velocity_mps: Some(pb_vec3(velocity_mps)),
        acceleration_mps2: Some(pb_vec3(acceleration_mps2)),
    }
}

fn pb_output(o: PlanOutput) -> pb::PlanOutput {
    match o {
        PlanOutput::Trajectory => pb::PlanOutput::Trajectory,
        PlanOutput::Corridor => pb::PlanOutput::Corridor,
    }
}

/// The wire form of what a plan reused.
pub(crate) fn corridor_reuse(u: &Reuse) -> pb::CorridorReuse {
    let Reuse {
        outcome,
        boxes_reused,
        boxes_offered,
        queries,
    } = *u;
    let outcome = match outcome {
        ReuseOutcome::StartOutside => pb::ReuseOutcome::StartOutside,
        ReuseOutcome::Blocked => pb::ReuseOutcome::Blocked,
        ReuseOutcome::Partial => pb::ReuseOutcome::Partial,
        ReuseOutcome::Whole => pb::ReuseOutcome::Whole,
        ReuseOutcome::Abandoned => pb::ReuseOutcome::Abandoned,
    };
    let count = |n: usize| u32::try_from(n).unwrap_or(u32::MAX);
    pb::CorridorReuse {
        outcome: outcome.into(),
        boxes_reused: count(boxes_reused),
        boxes_offered: count(boxes_offered),
        queries,
    }
}

/// The answer to a plan made on map version `map_version`: a success (with its id), or a
/// planning failure as its status and message (with the statistics gathered until then).
/// A request the engine found invalid is `InvalidArgument` ([`status::plan_status`]).
pub(crate) fn plan_response(
    result: Result<Plan, PlanFailure>,
    map_version: u64,
    plan_id: u64,
) -> Result<pb::PlanResponse, Status> {
    match result {
        Ok(plan) => {
            let Plan {
                path_cells,
                corridor,
                trajectory,
                samples,
                length_m,
                duration_s,
                output,
                reuse,
                stats,
            } = plan;
            let Trajectory { segments } = trajectory;
            let message = match output {
                PlanOutput::Trajectory => format!(
                    "checked trajectory of {} segments through {} corridor boxes: {length_m:.2} m in {duration_s:.2} s",
                    segments.len(),
                    corridor.len()
                ),
                PlanOutput::Corridor => format!(
                    "corridor of {} boxes along {} path cells (no trajectory asked)",
                    corridor.len(),
                    path_cells.len()
                ),
            };
            Ok(pb::PlanResponse {
                status: pb::PlanStatus::Success.into(),
                message,
                plan_id: Some(plan_id),
                reuse: reuse.as_ref().map(corridor_reuse),
                output: pb_output(output).into(),
                path_cells: path_cells.iter().map(pb_box).collect(),
                corridor: corridor.iter().map(pb_box).collect(),
                segments: segments.into_iter().map(bezier_segment).collect(),
                samples: samples.iter().map(trajectory_sample).collect(),
                length_m,
                duration_s,
                map_version,
                stats: Some(plan_statistics(&stats)),
            })
        }
        Err(PlanFailure { error, stats }) => Ok(pb::PlanResponse {
            status: status::plan_status(&error)?.into(),
            message: error.to_string(),
            path_cells: Vec::new(),
            corridor: Vec::new(),
            segments: Vec::new(),
            samples: Vec::new(),
            length_m: 0.0,
            duration_s: 0.0,
            map_version,
            stats: Some(plan_statistics(&stats)),
            plan_id: None,
            reuse: None,
            output: pb::PlanOutput::Unspecified.into(),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan_message() -> pb::PlanRequest {
        let state = |x: f64| {
            Some(pb::KinematicState {
                position_m: Some(pb_vec3([x, 0.0, 1.0])),
                velocity_mps: None,
                acceleration_mps2: None,
            })
        };
        pb::PlanRequest {
            start: state(0.0),
            goal: state(5.0),
            robot_radius_m: 0.2,
            v_max_mps: 1.0,
            a_max_mps2: 1.0,
            ..Default::default()
        }
    }

    fn plan_error(m: pb::PlanRequest) -> String {
        match plan_request(m) {
            Ok(_) => String::from("accepted"),
            Err(e) => e.message().to_owned(),
        }
    }

    #[test]
    fn plan_requests_take_defaults_for_zeros() {
        let r = plan_request(plan_message()).unwrap_or_else(|e| panic!("{e}"));
        let d = PlanRequest::new([0.0, 0.0, 1.0], [5.0, 0.0, 1.0]);
        assert_eq!(r.start, d.start);
        assert_eq!(r.goal.velocity_mps, [0.0; 3]);
        assert_eq!((r.cell_size_m, r.bounds, r.deadline), (None, None, None));
        assert_eq!(
            (r.node_budget, r.degree, r.objective),
            (d.node_budget, 5, Objective::MinimumJerk)
        );
        assert_eq!(
            (r.max_box_m, r.sample_interval_s),
            (d.max_box_m, d.sample_interval_s)
        );
        let mut m = plan_message();
        m.degree = 7;
        m.objective = pb::Objective::MinimumSnap.into();
        m.deadline_ms = 20;
        m.cell_size_m = 0.3;
        let r = plan_request(m).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!((r.degree, r.objective), (7, Objective::MinimumSnap));
        assert_eq!(
            (r.deadline, r.cell_size_m),
            (Some(Duration::from_millis(20)), Some(0.3))
        );
    }

    #[test]
    fn bad_plan_requests_name_the_field() {
        let with = |f: fn(&mut pb::PlanRequest)| {
            let mut m = plan_message();
            f(&mut m);
            plan_error(m)
        };
        assert_eq!(with(|m| m.start = None), "start: missing");
        assert!(with(|m| m.goal = Some(pb::KinematicState::default()))
            .starts_with("goal.position_m: missing"));
        assert!(with(|m| {
            if let Some(s) = m.start.as_mut() {
                s.acceleration_mps2 = Some(pb_vec3([0.0, f64::NAN, 0.0]));
            }
        })
        .starts_with("start.acceleration_mps2.y: must be finite"));
        assert!(with(|m| m.robot_radius_m = -1.0).starts_with("robot_radius_m"));
        assert!(with(|m| m.v_max_mps = 0.0).starts_with("v_max_mps"));
        assert!(with(|m| m.a_max_mps2 = f64::INFINITY).starts_with("a_max_mps2"));
        assert!(with(|m| m.cell_size_m = f64::NAN).starts_with("cell_size_m"));
        assert!(with(|m| m.max_box_m = -2.0).starts_with("max_box_m"));
        assert!(with(|m| m.sample_interval_s = 1e-4).starts_with("sample_interval_s"));
        assert!(with(|m| m.degree = 4).starts_with("degree: must be 5, 6 or 7"));
        assert!(with(|m| m.degree = 9).starts_with("degree"));
        assert_eq!(
            with(|m| m.objective = 9),
            "objective: unknown Objective value 9"
        );
        assert!(with(|m| {
            m.bounds_world = Some(pb::Box {
                min_m: Some(pb_vec3([1.0, 0.0, 0.0])),
                max_m: Some(pb_vec3([0.0, 1.0, 1.0])),
            })
        })
        .starts_with("bounds_world: inverted on axis x"));
        assert_eq!(with(|m| m.robot_radius_m = 0.0), "accepted");
    }

    #[test]
    fn planning_failures_are_statuses_and_invalid_requests_are_errors() {
        let stats = PlanStats {
            path_queries: 4,
            path_query_time: Duration::from_micros(8),
            ..PlanStats::default()
        };
        let failure = |error| PlanFailure {
            error,
            stats: Box::new(stats),
        };
        let r = plan_response(
            Err(failure(crate::plan::PlanError::NoPath { expanded: 9 })),
            3,
            1,
        )
        .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(r.status, pb::PlanStatus::NoPath as i32);
        assert_eq!(r.map_version, 3);
        assert!(r.message.contains("9 cells expanded"), "{}", r.message);
        let s = r.stats.unwrap_or_default();
        assert_eq!(s.path_queries, 4);
        assert!((s.mean_path_query_ns - 2000.0).abs() < 1e-6);
        let e = plan_response(
            Err(failure(crate::plan::PlanError::InvalidRequest {
                field: "bounds",
                reason: "must be finite".into(),
            })),
            3,
            1,
        )
        .err()
        .map(|s| (s.code(), s.message().to_owned()));
        assert_eq!(
            e,
            Some((
                tonic::Code::InvalidArgument,
                "bounds_world: must be finite".into()
            ))
        );
    }
}
