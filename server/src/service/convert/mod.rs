//! Proto messages to engine values and back, validated once here.
//!
//! Every function that takes a message destructures it fully, so a field added to the proto
//! breaks the build until it is handled. A rejected value gives `InvalidArgument` (or
//! `ResourceExhausted` for a frame over the point cap) whose message starts with the
//! field's path, e.g. `frame.points_xyz_f32: length 13 is not a multiple of 12`.
//!
//! By concept: [`frame`] (a frame of `IngestScans`), [`query`] (the batched queries and
//! `StreamLeaves`), [`map`] (map files, `ResetMap`, `MapInfo`), [`edit`] (`ClearBox`,
//! `ProjectMap`) and [`plan`] (the planner); the shared field checks are here.

mod edit;
mod frame;
mod map;
mod plan;
mod query;

use std::fmt::{self, Display};

use canopy_proto::v1 as pb;
use tonic::Status;

pub(crate) use edit::{clear_request, project_band, projection};
pub(crate) use frame::frame_record;
pub(crate) use map::{
    export_request, export_window, format, map_info, reset_resolution, ExportRequest, Format,
};
pub(crate) use plan::{plan_request, plan_response};
pub(crate) use query::{
    leaf, leaves_query, occupancy, point_state, ray, ray_result, LeafStates, LeavesQuery,
};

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

// Engine values to proto messages.

fn pb_vec3(v: [f64; 3]) -> pb::Vec3 {
    pb::Vec3 {
        x: v[0],
        y: v[1],
        z: v[2],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
    }
}

/// Proptest strategies for proto messages, shared by the property tests of each concept.
#[cfg(test)]
mod strategies {
    use canopy_proto::v1 as pb;
    use proptest::prelude::*;

    /// Mostly ordinary numbers, with the values that break naive code mixed in.
    pub(super) fn number() -> impl Strategy<Value = f64> {
        prop_oneof![
            6 => -1e4f64..1e4,
            1 => Just(f64::NAN),
            1 => Just(f64::INFINITY),
            1 => Just(f64::NEG_INFINITY),
            1 => Just(1e300),
            1 => Just(-0.0),
        ]
    }

    pub(super) fn vec3() -> impl Strategy<Value = Option<pb::Vec3>> {
        prop::option::weighted(0.9, (number(), number(), number()))
            .prop_map(|o| o.map(|(x, y, z)| pb::Vec3 { x, y, z }))
    }
}

/// Property tests: every conversion at the edge either refuses its input with a status
/// naming a field, or returns values that satisfy the contract the engine relies on.
#[cfg(test)]
mod properties {
    use proptest::prelude::*;

    use super::strategies::vec3;
    use super::*;

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(2000))]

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
