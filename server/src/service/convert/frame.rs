//! A frame of `IngestScans`: its points, its frame of reference and max range, validated
//! into the log record it becomes (a [`FrameRecord`] holding the engine's [`Scan`]).

use canopy_proto::v1 as pb;
use tonic::Status;

use super::{finite, invalid, quaternion, vec3_f32};
use crate::map::{Scan, ScanPose};
use crate::store::{FrameKey, FrameRecord};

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

/// Validates a frame into its log record: a frame of reference, 1 to `max_points` finite
/// points packed as 12-byte little-endian f32 triples, a finite timestamp and a max range
/// that is absent or 0 (then `default_max_range_m`, the server's) or finite and > 0.
pub(crate) fn frame_record(
    f: pb::Frame,
    max_points: usize,
    default_max_range_m: Option<f64>,
) -> Result<FrameRecord, FrameError> {
    let pb::Frame {
        sensor_id,
        sequence,
        timestamp_s,
        frame,
        points_xyz_f32,
        max_range_m,
        idempotency_key,
    } = f;
    finite(timestamp_s, "frame.timestamp_s")?;
    let key = idempotency_key.map(frame_key).transpose()?;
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
        key,
        scan: Scan {
            points,
            pose: frame,
            max_range_m: max_range_m.or(default_max_range_m),
        },
    })
}

/// Validates `frame.idempotency_key`: a session of exactly 16 bytes.
fn frame_key(k: pb::IdempotencyKey) -> Result<FrameKey, Status> {
    let pb::IdempotencyKey {
        session_id,
        sequence,
    } = k;
    let session: [u8; 16] = session_id.as_slice().try_into().map_err(|_| {
        invalid(
            "frame.idempotency_key.session_id",
            format_args!("must be 16 bytes, got {}", session_id.len()),
        )
    })?;
    Ok(FrameKey { session, sequence })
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
            message(frame_record(frame(vec![0; 13]), 10, None)),
            "frame.points_xyz_f32: length 13 is not a multiple of 12"
        );
        assert!(message(frame_record(frame(vec![]), 10, None)).contains("empty"));
        let nan: Vec<u8> = [1.0f32, f32::NAN, 0.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        assert!(message(frame_record(frame(nan), 10, None))
            .contains("point 0 has a non-finite coordinate (y"));
        assert!(matches!(
            frame_record(frame(vec![0; 24]), 1, None),
            Err(FrameError::TooLarge(_))
        ));
        assert_eq!(
            message(frame_record(frame(vec![0; 24]), 2, None)),
            "accepted"
        );
    }

    #[test]
    fn a_key_needs_a_16_byte_session() {
        let keyed = |session_id: Vec<u8>| pb::Frame {
            idempotency_key: Some(pb::IdempotencyKey {
                session_id,
                sequence: 9,
            }),
            ..frame(vec![0; 12])
        };
        assert_eq!(
            message(frame_record(keyed(vec![1; 15]), 2, None)),
            "frame.idempotency_key.session_id: must be 16 bytes, got 15"
        );
        let record = frame_record(keyed(vec![7; 16]), 2, None).expect("a valid frame");
        assert_eq!(
            record.key,
            Some(FrameKey {
                session: [7; 16],
                sequence: 9
            })
        );
        let keyless = frame_record(frame(vec![0; 12]), 2, None).expect("a valid frame");
        assert_eq!(keyless.key, None);
    }
}

/// Property tests: a frame is refused with a status naming a field, or its values satisfy
/// the contract the engine relies on.
#[cfg(test)]
mod properties {
    use proptest::prelude::*;

    use super::super::strategies::{number, vec3};
    use super::*;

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
                idempotency_key: None,
            })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(2000))]

        #[test]
        fn frames_are_refused_with_a_field_or_valid(f in frame(), cap in 1usize..30) {
            let bytes = f.points_xyz_f32.len();
            match frame_record(f, cap, None) {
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
    }
}
