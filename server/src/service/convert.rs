//! Proto messages to engine values and back, validated once here.
//!
//! Every function that takes a message destructures it fully, so a field added to the proto
//! breaks the build until it is handled. A rejected value gives `InvalidArgument` (or
//! `ResourceExhausted` for a frame over the point cap) whose message starts with the
//! field's path, e.g. `frame.points_xyz_f32: length 13 is not a multiple of 12`.

use std::fmt::{self, Display};
use std::time::Duration;

use canopy_proto::v1 as pb;
use tonic::Status;

use super::status;
use crate::map::{BoxState, Grid, LeafInfo, MapStats, RayHit, Scan, ScanPose, SensorModel};
use crate::plan::{
    Aabb, Objective, Plan, PlanFailure, PlanRequest, PlanStats, Sample, Segment, State, Trajectory,
};
use crate::store::FrameRecord;

/// `parent.name`, a field's path: written out only when an error names it, so that a valid
/// batch of a thousand boxes formats no strings.
#[derive(Debug, Clone, Copy)]
struct Member<'a, F>(F, &'a str);

impl<F: Display> Display for Member<'_, F> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}.{}", self.0, self.1)
    }
}

/// `name[index]`, an element of a repeated field (see [`Member`]).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Item(pub &'static str, pub usize);

impl Display for Item {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}[{}]", self.0, self.1)
    }
}

/// How far a rotation's norm may stray from 1.
pub(crate) const QUATERNION_NORM_TOLERANCE: f64 = 1e-3;

fn invalid(field: impl Display, what: impl Display) -> Status {
    Status::invalid_argument(format!("{field}: {what}"))
}

/// A required message field.
fn required<T>(v: Option<T>, field: impl Display + Copy) -> Result<T, Status> {
    v.ok_or_else(|| invalid(field, "missing"))
}

fn finite(v: f64, field: impl Display + Copy) -> Result<f64, Status> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(invalid(field, format_args!("must be finite, got {v}")))
    }
}

/// A finite f64 that also fits in f32 (the engine's point precision).
fn finite_f32(v: f64, field: impl Display + Copy) -> Result<f32, Status> {
    let f = finite(v, field)? as f32;
    if f.is_finite() {
        Ok(f)
    } else {
        Err(invalid(field, format_args!("{v} does not fit in f32")))
    }
}

/// A required vector, each coordinate checked by `each` under its own field name.
fn coords<F: Display + Copy, T>(
    v: Option<pb::Vec3>,
    field: F,
    each: impl Fn(f64, Member<'static, F>) -> Result<T, Status>,
) -> Result<[T; 3], Status> {
    let pb::Vec3 { x, y, z } = required(v, field)?;
    Ok([
        each(x, Member(field, "x"))?,
        each(y, Member(field, "y"))?,
        each(z, Member(field, "z"))?,
    ])
}

/// A required vector with finite coordinates, metres.
pub(crate) fn vec3(v: Option<pb::Vec3>, field: impl Display + Copy) -> Result<[f64; 3], Status> {
    coords(v, field, finite)
}

/// [`vec3`] in f32.
pub(crate) fn vec3_f32(
    v: Option<pb::Vec3>,
    field: impl Display + Copy,
) -> Result<[f32; 3], Status> {
    coords(v, field, finite_f32)
}

/// A required unit quaternion (w, x, y, z): finite, norm 1 within
/// [`QUATERNION_NORM_TOLERANCE`]. Used as given, not renormalised (as OctoMap does).
pub(crate) fn quaternion(
    q: Option<pb::Quaternion>,
    field: impl Display + Copy,
) -> Result<[f32; 4], Status> {
    let pb::Quaternion { w, x, y, z } = required(q, field)?;
    let wxyz = [
        finite_f32(w, Member(field, "w"))?,
        finite_f32(x, Member(field, "x"))?,
        finite_f32(y, Member(field, "y"))?,
        finite_f32(z, Member(field, "z"))?,
    ];
    let norm = (w * w + x * x + y * y + z * z).sqrt();
    if (norm - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
        return Err(invalid(
            field,
            format_args!(
                "not a unit quaternion: norm {norm} (must be 1 within {QUATERNION_NORM_TOLERANCE})"
            ),
        ));
    }
    Ok(wxyz)
}

/// A box's min and max corners, metres, with `min <= max` on every axis.
pub(crate) fn box_m(
    b: Option<pb::Box>,
    field: impl Display + Copy,
) -> Result<([f64; 3], [f64; 3]), Status> {
    let pb::Box { min_m, max_m } = required(b, field)?;
    let min = vec3(min_m, Member(field, "min_m"))?;
    let max = vec3(max_m, Member(field, "max_m"))?;
    for (axis, name) in ["x", "y", "z"].iter().enumerate() {
        if min[axis] > max[axis] {
            return Err(invalid(
                field,
                format_args!(
                    "inverted on axis {name}: min_m.{name} {} > max_m.{name} {}",
                    min[axis], max[axis]
                ),
            ));
        }
    }
    Ok((min, max))
}

/// Why a frame was rejected, before it is turned into a status.
#[derive(Debug)]
pub(crate) enum FrameError {
    Invalid(Status),
    /// More points than the cap: `ResourceExhausted`.
    TooLarge(Status),
}

impl From<Status> for FrameError {
    fn from(s: Status) -> Self {
        FrameError::Invalid(s)
    }
}

impl From<FrameError> for Status {
    fn from(e: FrameError) -> Status {
        match e {
            FrameError::Invalid(s) | FrameError::TooLarge(s) => s,
        }
    }
}

/// Validates a frame into the record the log keeps: a frame of reference, 1 to `max_points`
/// finite points packed as 12-byte little-endian f32 triples, a finite timestamp and a max
/// range that is absent, 0 (the server's default: `None` here) or finite and > 0.
pub(crate) fn frame_record(f: pb::Frame, max_points: usize) -> Result<FrameRecord, FrameError> {
    let pb::Frame {
        sensor_id,
        sequence,
        timestamp_s,
        frame,
        points_xyz_f32,
        max_range_m,
    } = f;
    finite(timestamp_s, "frame.timestamp_s")?;
    let frame = match frame {
        Some(pb::frame::Frame::SensorToWorld(pb::Pose {
            translation_m,
            rotation,
        })) => ScanPose::Sensor {
            translation_m: vec3_f32(translation_m, "frame.sensor_to_world.translation_m")?,
            rotation_wxyz: quaternion(rotation, "frame.sensor_to_world.rotation")?,
        },
        Some(pb::frame::Frame::OriginWorldM(v)) => ScanPose::World {
            origin_m: vec3_f32(Some(v), "frame.origin_world_m")?,
        },
        None => {
            return Err(invalid(
                "frame.frame",
                "missing: set sensor_to_world or origin_world_m",
            )
            .into())
        }
    };
    let max_range_m = match max_range_m {
        None => None,
        Some(0.0) => None,
        Some(r) if r.is_finite() && r > 0.0 => Some(r),
        Some(r) => {
            return Err(invalid(
                "frame.max_range_m",
                format_args!("must be finite and > 0 (or 0 for the server's default), got {r}"),
            )
            .into())
        }
    };
    let points = points(&points_xyz_f32, max_points)?;
    Ok(FrameRecord {
        sensor_id,
        sequence,
        scan: Scan {
            points,
            pose: frame,
            max_range_m,
        },
    })
}

/// Unpacks `frame.points_xyz_f32`.
fn points(bytes: &[u8], max_points: usize) -> Result<Vec<[f32; 3]>, FrameError> {
    const FIELD: &str = "frame.points_xyz_f32";
    let (n, rest) = (bytes.len() / 12, bytes.len() % 12);
    if rest != 0 {
        return Err(invalid(
            FIELD,
            format_args!("length {} is not a multiple of 12", bytes.len()),
        )
        .into());
    }
    if n == 0 {
        return Err(invalid(FIELD, "empty frame: no points").into());
    }
    if n > max_points {
        return Err(FrameError::TooLarge(Status::resource_exhausted(format!(
            "{FIELD}: {n} points exceed the limit of {max_points} per frame"
        ))));
    }
    let mut out = Vec::with_capacity(n);
    for (i, c) in bytes.chunks_exact(12).enumerate() {
        let f = |o: usize| f32::from_le_bytes([c[o], c[o + 1], c[o + 2], c[o + 3]]);
        let p = [f(0), f(4), f(8)];
        if let Some(axis) = p.iter().position(|v| !v.is_finite()) {
            return Err(invalid(
                FIELD,
                format_args!(
                    "point {i} has a non-finite coordinate ({} = {})",
                    ["x", "y", "z"][axis],
                    p[axis]
                ),
            )
            .into());
        }
        out.push(p);
    }
    Ok(out)
}

/// A validated ray cast.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct RayCast {
    pub origin_m: [f32; 3],
    /// Non-zero, any length.
    pub direction: [f32; 3],
    /// Finite, > 0.
    pub max_range_m: f64,
    pub ignore_unknown: bool,
}

pub(crate) fn ray(r: pb::Ray, field: impl Display + Copy) -> Result<RayCast, Status> {
    let pb::Ray {
        origin_world_m,
        direction_world,
        max_range_m,
        ignore_unknown,
    } = r;
    let origin_m = vec3_f32(origin_world_m, Member(field, "origin_world_m"))?;
    let direction = vec3_f32(direction_world, Member(field, "direction_world"))?;
    if direction == [0.0; 3] {
        return Err(invalid(
            Member(field, "direction_world"),
            "must be non-zero",
        ));
    }
    if !(max_range_m.is_finite() && max_range_m > 0.0) {
        return Err(invalid(
            Member(field, "max_range_m"),
            format_args!("must be finite and > 0, got {max_range_m}"),
        ));
    }
    Ok(RayCast {
        origin_m,
        direction,
        max_range_m,
        ignore_unknown,
    })
}

/// An OctoMap file format.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Format {
    /// `.bt`: max-likelihood.
    Bt,
    /// `.ot`: full log-odds.
    Ot,
}

/// A `MapFormat` given as prost's raw `i32`: BT or OT; unspecified and unknown values are
/// rejected.
pub(crate) fn format(v: i32, field: impl Display + Copy) -> Result<Format, Status> {
    match pb::MapFormat::try_from(v) {
        Ok(pb::MapFormat::Bt) => Ok(Format::Bt),
        Ok(pb::MapFormat::Ot) => Ok(Format::Ot),
        Ok(pb::MapFormat::Unspecified) => Err(invalid(
            field,
            "MAP_FORMAT_UNSPECIFIED: choose MAP_FORMAT_BT or MAP_FORMAT_OT",
        )),
        Err(_) => Err(invalid(field, format_args!("unknown MapFormat value {v}"))),
    }
}

impl From<Format> for pb::MapFormat {
    fn from(f: Format) -> Self {
        match f {
            Format::Bt => pb::MapFormat::Bt,
            Format::Ot => pb::MapFormat::Ot,
        }
    }
}

/// Leaves per batch when the request says 0.
pub(crate) const DEFAULT_LEAF_BATCH: usize = 4096;
/// The largest batch a client may ask for (about 3 MB encoded).
pub(crate) const MAX_LEAF_BATCH: usize = 65_536;

/// A validated `StreamLeaves` request.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct LeavesQuery {
    pub min_m: [f64; 3],
    pub max_m: [f64; 3],
    pub include_free: bool,
    pub include_occupied: bool,
    /// `None`: voxel level.
    pub max_depth: Option<u32>,
    pub batch: usize,
}

pub(crate) fn leaves_query(r: pb::StreamLeavesRequest) -> Result<LeavesQuery, Status> {
    let pb::StreamLeavesRequest {
        r#box,
        include_free,
        include_occupied,
        max_depth,
        batch_size,
    } = r;
    let (min_m, max_m) = box_m(r#box, "box")?;
    if !include_free && !include_occupied {
        return Err(invalid(
            "include_free",
            "include_free and include_occupied are both false: nothing to stream",
        ));
    }
    let batch = match batch_size as usize {
        0 => DEFAULT_LEAF_BATCH,
        n if n <= MAX_LEAF_BATCH => n,
        n => {
            return Err(invalid(
                "batch_size",
                format_args!("{n} exceeds the limit of {MAX_LEAF_BATCH}"),
            ))
        }
    };
    Ok(LeavesQuery {
        min_m,
        max_m,
        include_free,
        include_occupied,
        max_depth: (max_depth != 0).then_some(max_depth),
        batch,
    })
}

/// `ResetMap`'s resolution: `None` keeps the current one (the request says 0).
pub(crate) fn reset_resolution(r: pb::ResetMapRequest) -> Result<Option<f64>, Status> {
    let pb::ResetMapRequest { resolution_m } = r;
    if resolution_m == 0.0 {
        Ok(None)
    } else if resolution_m.is_finite() && resolution_m > 0.0 {
        Ok(Some(resolution_m))
    } else {
        Err(invalid(
            "resolution_m",
            format_args!(
                "must be finite and > 0 (or 0 to keep the current one), got {resolution_m}"
            ),
        ))
    }
}

// Engine values to proto messages.

fn pb_vec3(v: [f64; 3]) -> pb::Vec3 {
    pb::Vec3 {
        x: v[0],
        y: v[1],
        z: v[2],
    }
}

pub(crate) fn occupancy(s: BoxState) -> pb::Occupancy {
    match s {
        BoxState::Occupied => pb::Occupancy::Occupied,
        BoxState::Unknown => pb::Occupancy::Unknown,
        BoxState::Free => pb::Occupancy::Free,
    }
}

/// A voxel's state from its log-odds (`None`: unknown).
pub(crate) fn point_state(logodds: Option<f32>, model: &SensorModel) -> pb::PointState {
    let (state, logodds) = match logodds {
        None => (pb::Occupancy::Unknown, 0.0),
        Some(l) if model.is_occupied(l) => (pb::Occupancy::Occupied, l),
        Some(l) => (pb::Occupancy::Free, l),
    };
    pb::PointState {
        state: state.into(),
        logodds,
    }
}

pub(crate) fn ray_result(hit: RayHit) -> pb::RayResult {
    let (kind, centre, distance_m) = match hit {
        RayHit::Occupied {
            centre_m,
            distance_m,
            ..
        } => (pb::ray_result::Kind::Occupied, Some(centre_m), distance_m),
        RayHit::Unknown {
            centre_m,
            distance_m,
            ..
        } => (pb::ray_result::Kind::Unknown, Some(centre_m), distance_m),
        RayHit::Clear => (pb::ray_result::Kind::Clear, None, 0.0),
    };
    pb::RayResult {
        kind: kind.into(),
        voxel_centre_world_m: centre.map(pb_vec3),
        distance_m,
    }
}

/// A leaf: its min corner and edge in metres (key `k` covers `[k, k + 1) * resolution`).
pub(crate) fn leaf(l: &LeafInfo, grid: &Grid, model: &SensorModel) -> pb::Leaf {
    let res = grid.resolution_m();
    pb::Leaf {
        min_world_m: Some(pb_vec3(l.key_min.map(|k| f64::from(k) * res))),
        size_m: l.edge_voxels as f64 * res,
        depth: l.depth,
        logodds: l.logodds,
        occupied: model.is_occupied(l.logodds),
    }
}

pub(crate) fn map_info(s: &MapStats, frames_ingested: u64, map_version: u64) -> pb::MapInfo {
    pb::MapInfo {
        resolution_m: s.resolution_m,
        tree_depth: s.depth,
        bounds_world: s.bounds_m.map(|(lo, hi)| pb::Box {
            min_m: Some(pb_vec3(lo)),
            max_m: Some(pb_vec3(hi)),
        }),
        nodes: s.nodes,
        leaves: s.leaves,
        occupied_leaves: s.occupied_leaves,
        memory_bytes: s.memory_bytes,
        frames_ingested,
        map_version,
    }
}

// The planner (`PlannerService`).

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

/// A required limit: finite and > 0.
fn positive(v: f64, field: impl Display + Copy) -> Result<f64, Status> {
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        Err(invalid(
            field,
            format_args!("must be finite and > 0, got {v}"),
        ))
    }
}

/// A value whose 0 means the default (`None`); otherwise finite and > 0.
fn positive_or_default(v: f64, field: impl Display + Copy) -> Result<Option<f64>, Status> {
    if v == 0.0 {
        Ok(None)
    } else if v.is_finite() && v > 0.0 {
        Ok(Some(v))
    } else {
        Err(invalid(
            field,
            format_args!("must be finite and > 0 (or 0 for the default), got {v}"),
        ))
    }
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
    Ok(PlanRequest {
        start,
        goal,
        robot_radius_m,
        v_max_mps: positive(v_max_mps, "v_max_mps")?,
        a_max_mps2: positive(a_max_mps2, "a_max_mps2")?,
        cell_size_m: positive_or_default(cell_size_m, "cell_size_m")?,
        allow_unknown,
        bounds,
        node_budget,
        deadline: (deadline_ms != 0).then(|| Duration::from_millis(u64::from(deadline_ms))),
        degree,
        objective,
        max_box_m: positive_or_default(max_box_m, "max_box_m")?.unwrap_or(defaults.max_box_m),
        sample_interval_s,
        max_qp_attempts: defaults.max_qp_attempts,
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

/// The answer to a plan made on map version `map_version`: a success, or a planning
/// failure as its status and message (with the statistics gathered until then). A request
/// the engine found invalid is `InvalidArgument` ([`status::plan_status`]).
pub(crate) fn plan_response(
    result: Result<Plan, PlanFailure>,
    map_version: u64,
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
                stats,
            } = plan;
            let Trajectory { segments } = trajectory;
            Ok(pb::PlanResponse {
                status: pb::PlanStatus::Success.into(),
                message: format!(
                    "checked trajectory of {} segments through {} corridor boxes: {length_m:.2} m in {duration_s:.2} s",
                    segments.len(),
                    corridor.len()
                ),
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
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(points: Vec<u8>) -> pb::Frame {
        pb::Frame {
            frame: Some(pb::frame::Frame::OriginWorldM(pb::Vec3::default())),
            points_xyz_f32: points,
            ..Default::default()
        }
    }

    fn message(r: Result<FrameRecord, FrameError>) -> String {
        match r {
            Ok(_) => String::from("accepted"),
            Err(e) => Status::from(e).message().to_owned(),
        }
    }

    #[test]
    fn rejects_bad_points_naming_the_field() {
        assert_eq!(
            message(frame_record(frame(vec![0; 13]), 10)),
            "frame.points_xyz_f32: length 13 is not a multiple of 12"
        );
        assert!(message(frame_record(frame(vec![]), 10)).contains("empty"));
        let nan: Vec<u8> = [1.0f32, f32::NAN, 0.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        assert!(message(frame_record(frame(nan), 10))
            .contains("point 0 has a non-finite coordinate (y"));
        assert!(matches!(
            frame_record(frame(vec![0; 24]), 1),
            Err(FrameError::TooLarge(_))
        ));
        assert_eq!(message(frame_record(frame(vec![0; 24]), 2)), "accepted");
    }

    #[test]
    fn rejects_bad_quaternions_and_boxes() {
        let q = |w: f64| {
            Some(pb::Quaternion {
                w,
                ..Default::default()
            })
        };
        assert!(quaternion(q(1.0005), "r").is_ok());
        assert!(quaternion(q(1.01), "r").is_err());
        assert!(quaternion(q(f64::NAN), "r").is_err());
        let v = |x: f64| Some(pb::Vec3 { x, y: 0.0, z: 0.0 });
        let b = |lo: f64, hi: f64| {
            Some(pb::Box {
                min_m: v(lo),
                max_m: v(hi),
            })
        };
        assert!(box_m(b(0.0, 0.0), "b").is_ok());
        let e = box_m(b(1.0, 0.0), "boxes[2]")
            .err()
            .map(|s| s.message().to_owned());
        assert_eq!(
            e.as_deref(),
            Some("boxes[2]: inverted on axis x: min_m.x 1 > max_m.x 0")
        );
        assert!(format(7, "format").is_err());
        assert!(format(0, "format").is_err());
        assert_eq!(format(2, "format").ok(), Some(Format::Ot));
    }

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

/// Property tests: every conversion at the edge either refuses its input with a status
/// naming a field, or returns values that satisfy the contract the engine relies on.
#[cfg(test)]
mod properties {
    use proptest::prelude::*;

    use super::*;

    /// Mostly ordinary numbers, with the values that break naive code mixed in.
    fn number() -> impl Strategy<Value = f64> {
        prop_oneof![
            6 => -1e4f64..1e4,
            1 => Just(f64::NAN),
            1 => Just(f64::INFINITY),
            1 => Just(f64::NEG_INFINITY),
            1 => Just(1e300),
            1 => Just(-0.0),
        ]
    }

    fn vec3() -> impl Strategy<Value = Option<pb::Vec3>> {
        prop::option::weighted(0.9, (number(), number(), number()))
            .prop_map(|o| o.map(|(x, y, z)| pb::Vec3 { x, y, z }))
    }

    fn frame() -> impl Strategy<Value = pb::Frame> {
        let quaternion = prop_oneof![
            Just((1.0, 0.0, 0.0, 0.0)),
            (number(), number(), number(), number()),
        ];
        let pose = (vec3(), prop::option::of(quaternion)).prop_map(|(t, q)| {
            pb::frame::Frame::SensorToWorld(pb::Pose {
                translation_m: t,
                rotation: q.map(|(w, x, y, z)| pb::Quaternion { w, x, y, z }),
            })
        });
        let origin = vec3().prop_map(|v| pb::frame::Frame::OriginWorldM(v.unwrap_or_default()));
        let point_bytes = prop_oneof![
            // Whole points, some of them NaN or infinite as f32.
            prop::collection::vec(
                prop_oneof![8 => -100f32..100.0, 1 => Just(f32::NAN), 1 => Just(f32::INFINITY)],
                0..60
            )
            .prop_map(|v| v.iter().flat_map(|c| c.to_le_bytes()).collect::<Vec<u8>>()),
            // Arbitrary bytes (often not a multiple of 12).
            prop::collection::vec(any::<u8>(), 0..80),
        ];
        (
            prop::option::of(prop_oneof![pose, origin]),
            point_bytes,
            prop::option::of(number()),
        )
            .prop_map(|(frame, points_xyz_f32, max_range_m)| pb::Frame {
                sensor_id: "s".into(),
                sequence: 1,
                timestamp_s: 0.0,
                frame,
                points_xyz_f32,
                max_range_m,
            })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(2000))]

        #[test]
        fn frames_are_refused_with_a_field_or_valid(f in frame(), cap in 1usize..30) {
            let bytes = f.points_xyz_f32.len();
            match frame_record(f, cap) {
                Ok(FrameRecord { scan: s, .. }) => {
                    prop_assert_eq!(s.points.len() * 12, bytes);
                    prop_assert!(!s.points.is_empty() && s.points.len() <= cap);
                    prop_assert!(s.points.iter().flatten().all(|c| c.is_finite()));
                    match s.pose {
                        ScanPose::Sensor { translation_m, rotation_wxyz } => {
                            prop_assert!(translation_m.iter().all(|c| c.is_finite()));
                            let n: f32 = rotation_wxyz.iter().map(|c| c * c).sum::<f32>().sqrt();
                            prop_assert!((n - 1.0).abs() < 1e-3, "norm {}", n);
                        }
                        ScanPose::World { origin_m } => {
                            prop_assert!(origin_m.iter().all(|c| c.is_finite()));
                        }
                    }
                    if let Some(r) = s.max_range_m {
                        prop_assert!(r.is_finite() && r > 0.0);
                    }
                }
                Err(e) => {
                    let status = Status::from(e);
                    prop_assert!(
                        matches!(status.code(), tonic::Code::InvalidArgument | tonic::Code::ResourceExhausted),
                        "{:?}", status
                    );
                    prop_assert!(!status.message().is_empty());
                }
            }
        }

        #[test]
        fn boxes_are_refused_with_a_field_or_ordered(
            min in vec3(), max in vec3(), present in any::<bool>()
        ) {
            let b = present.then_some(pb::Box { min_m: min, max_m: max });
            match box_m(b, "boxes[0]") {
                Ok((lo, hi)) => {
                    for i in 0..3 {
                        prop_assert!(lo[i].is_finite() && hi[i].is_finite() && lo[i] <= hi[i]);
                    }
                }
                Err(status) => {
                    prop_assert_eq!(status.code(), tonic::Code::InvalidArgument);
                    prop_assert!(status.message().starts_with("boxes[0]"), "{}", status.message());
                }
            }
        }
    }
}
