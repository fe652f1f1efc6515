//! The client's conversions of `canopy.v1` messages: the first byte picks a message type,
//! the rest is decoded with `prost::Message::decode` and, when it decodes, converted the
//! way `MapClient` converts replies. Conversion errors are fine; panics are findings, and
//! so are failed round-trip checks (`frame_to_proto` after `frame_from_proto` must give
//! the same points and pose).
#![no_main]

use canopy_client::map_client::{
    box_from_proto, frame_from_proto, frame_to_proto, pack_points, pose_from_proto,
    unpack_points, vec3_from_proto, MapFormat, MapInfo, Occupancy, PlanReply, PlanStatistics,
    PlanStatus,
};
use canopy_proto::v1 as pb;
use libfuzzer_sys::fuzz_target;
use prost::Message;

fn frame(bytes: &[u8]) {
    let Ok(msg) = pb::Frame::decode(bytes) else {
        return;
    };
    let Ok(f) = frame_from_proto(&msg) else {
        return;
    };
    assert!(pack_points(&f.points_sensor) == msg.points_xyz_f32, "points changed");
    let back = frame_to_proto(&f, &msg.sensor_id, msg.max_range_m);
    let again = frame_from_proto(&back).expect("frame_to_proto output converts back");
    assert_eq!(again.seq, f.seq);
    let bits = |p: [f32; 4]| p.map(f32::to_bits);
    assert_eq!(bits(again.pose.rotation_wxyz), bits(f.pose.rotation_wxyz));
    let t = |p: [f32; 3]| p.map(f32::to_bits);
    assert_eq!(t(again.pose.translation_m), t(f.pose.translation_m));
}

fn plan(bytes: &[u8], k: usize, t_s: f64) {
    let Ok(msg) = pb::PlanResponse::decode(bytes) else {
        return;
    };
    let Ok(reply) = PlanReply::try_from(msg) else {
        return;
    };
    let _ = reply.is_success();
    let _ = reply.eval(t_s, k);
    let _ = reply.eval(0.0, 0);
    let _ = reply.to_json().to_string();
    for s in &reply.segments {
        let _ = s.eval(t_s, k);
    }
}

fuzz_target!(|data: &[u8]| {
    let Some((&which, rest)) = data.split_first() else {
        return;
    };
    match which % 12 {
        0 => {
            if let Ok(ack) = pb::FrameAck::decode(rest) {
                let _ = (ack.sequence, ack.points_used, ack.map_version);
            }
        }
        1 => {
            if let Ok(info) = pb::MapInfo::decode(rest) {
                let _ = MapInfo::try_from(info);
            }
        }
        2 => {
            if let Ok(r) = pb::QueryBoxesResponse::decode(rest) {
                for &s in &r.states {
                    let _ = Occupancy::from_proto(s, "states");
                }
            }
        }
        3 => {
            if let Ok(batch) = pb::LeafBatch::decode(rest) {
                for leaf in &batch.leaves {
                    if let Some(c) = &leaf.min_world_m {
                        let _ = vec3_from_proto(c);
                    }
                }
            }
        }
        4 => {
            // One byte for the derivative order, eight for the evaluation time.
            if rest.len() >= 9 {
                let k = usize::from(rest[0] % 8);
                let mut t = [0u8; 8];
                t.copy_from_slice(&rest[1..9]);
                plan(&rest[9..], k, f64::from_le_bytes(t));
            } else {
                plan(rest, 0, 0.0);
            }
        }
        5 => frame(rest),
        6 => {
            if let Ok(p) = pb::Pose::decode(rest) {
                let _ = pose_from_proto(&p);
            }
        }
        7 => {
            if let Ok(b) = pb::Box::decode(rest) {
                let _ = box_from_proto(&b);
            }
        }
        8 => {
            if let Ok(s) = pb::PlanStatistics::decode(rest) {
                let s = PlanStatistics::from(s);
                let _ = s.range_queries();
            }
        }
        9 => {
            if let Ok(points) = unpack_points(rest) {
                assert!(pack_points(&points) == rest, "pack(unpack(x)) != x");
            }
        }
        10 => {
            if rest.len() >= 4 {
                let v = i32::from_le_bytes([rest[0], rest[1], rest[2], rest[3]]);
                let _ = Occupancy::from_proto(v, "state");
                let _ = MapFormat::from_proto(v, "format");
                let _ = PlanStatus::from_proto(v, "status");
            }
        }
        _ => {
            if let Ok(r) = pb::QueryPointsResponse::decode(rest) {
                for p in &r.points {
                    let _ = Occupancy::from_proto(p.state, "points.state");
                }
            }
        }
    }
});
