//! The plan messages' conversions, Bézier evaluation and JSON.

use serde_json::json;

use super::*;

fn close(a: [f64; 3], b: [f64; 3], tol: f64) -> bool {
    (0..3).all(|i| (a[i] - b[i]).abs() <= tol)
}

#[test]
fn bezier_eval_matches_the_polynomial_and_its_derivatives() {
    // x(t) = t^3 on [0, 2] as a cubic Bézier: control points 0, 0, 0, 8 in x.
    let s = BezierSegment {
        duration_s: 2.0,
        control_points_m: vec![
            [0.0, 1.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 1.0, 0.0],
            [8.0, 1.0, 0.0],
        ],
    };
    for t in [0.0, 0.3, 1.0, 1.7, 2.0] {
        assert!(
            close(s.eval(t, 0), [t * t * t, 1.0, 0.0], 1e-12),
            "x at {t}"
        );
        assert!(
            close(s.eval(t, 1), [3.0 * t * t, 0.0, 0.0], 1e-12),
            "v at {t}"
        );
        assert!(close(s.eval(t, 2), [6.0 * t, 0.0, 0.0], 1e-12), "a at {t}");
        assert!(close(s.eval(t, 3), [6.0, 0.0, 0.0], 1e-12), "j at {t}");
    }
    assert_eq!(s.eval(1.0, 4), [0.0; 3]);
    assert_eq!(s.eval(-1.0, 0), s.eval(0.0, 0), "clamped");
    let reply = PlanReply {
        status: PlanStatus::Success,
        message: String::new(),
        path_cells: vec![],
        corridor: vec![([0.0; 3], [1.0; 3]); 2],
        segments: vec![s.clone(), s],
        samples: vec![],
        length_m: 0.0,
        duration_s: 4.0,
        map_version: 0,
        stats: PlanStatistics::default(),
        plan_id: None,
        reuse: None,
        output: Some(PlanOutput::Trajectory),
    };
    assert!(close(
        reply.eval(3.0, 0).unwrap_or_default(),
        [1.0, 1.0, 0.0],
        1e-12
    ));
    assert!(close(
        reply.eval(9.0, 0).unwrap_or_default(),
        [8.0, 1.0, 0.0],
        1e-12
    ));
}

#[test]
fn request_defaults_go_as_zero_and_zero_somes_are_refused() {
    let mut r = PlanRequest::new([0.0; 3], [1.0, 2.0, 3.0]);
    let m = r.to_proto().expect("valid");
    assert_eq!(
        (m.cell_size_m, m.node_budget, m.degree, m.deadline_ms),
        (0.0, 0, 0, 0)
    );
    assert_eq!(m.objective, pb::Objective::MinimumJerk as i32);
    assert_eq!(m.goal.and_then(|g| g.position_m).map(|p| p.z), Some(3.0));
    r.deadline = Some(Duration::from_micros(1500));
    assert_eq!(r.to_proto().map(|m| m.deadline_ms).ok(), Some(2));
    r.degree = Some(0);
    assert!(matches!(
        r.to_proto(),
        Err(ClientError::InvalidArgument {
            field: "degree",
            ..
        })
    ));
    r.degree = Some(9);
    assert_eq!(
        r.to_proto().map(|m| m.degree).ok(),
        Some(9),
        "sent as given"
    );
    r.deadline = Some(Duration::ZERO);
    assert!(r.to_proto().is_err());
}

#[test]
fn replies_convert_and_bad_ones_are_refused() {
    let v = |x: f64| Some(vec3_to_proto([x, 0.0, 0.0]));
    let ok = pb::PlanResponse {
        status: pb::PlanStatus::Success.into(),
        message: "ok".into(),
        path_cells: vec![box_to_proto([0.0; 3], [1.0; 3])],
        corridor: vec![box_to_proto([0.0; 3], [2.0; 3])],
        segments: vec![pb::BezierSegment {
            duration_s: 1.0,
            control_points_m: vec![vec3_to_proto([0.0; 3]), vec3_to_proto([1.0; 3])],
        }],
        samples: vec![pb::TrajectorySample {
            t_s: 0.0,
            position_m: v(0.0),
            velocity_mps: v(1.0),
            acceleration_mps2: v(0.0),
        }],
        length_m: 1.7,
        duration_s: 1.0,
        map_version: 7,
        stats: Some(pb::PlanStatistics {
            path_queries: 3,
            ..Default::default()
        }),
        plan_id: Some(4),
        reuse: Some(pb::CorridorReuse {
            outcome: pb::ReuseOutcome::Partial.into(),
            boxes_reused: 2,
            boxes_offered: 5,
            queries: 3,
        }),
        output: pb::PlanOutput::Trajectory.into(),
    };
    let reply = PlanReply::try_from(ok.clone()).expect("valid");
    assert!(reply.is_success());
    assert_eq!(reply.corridor, vec![([0.0; 3], [2.0; 3])]);
    assert_eq!(reply.samples[0].velocity_mps, [1.0, 0.0, 0.0]);
    let j = reply.to_json();
    assert_eq!(j["status"], "SUCCESS");
    assert_eq!(j["map_version"], 7);
    assert_eq!(j["corridor"][0]["max_m"], json!([2.0, 2.0, 2.0]));
    assert_eq!(
        j["segments"][0]["control_points_m"][1],
        json!([1.0, 1.0, 1.0])
    );
    assert_eq!(j["stats"]["path_queries"], 3);
    assert_eq!(
        (j["plan_id"].as_u64(), j["output"].as_str()),
        (Some(4), Some("TRAJECTORY"))
    );
    assert_eq!(j["reuse"]["outcome"], "PARTIAL");
    assert_eq!(reply.reuse.map(|u| u.boxes_reused), Some(2));

    // A corridor-only plan has boxes and no segments; one with segments is refused.
    let mut corridor = ok.clone();
    corridor.output = pb::PlanOutput::Corridor.into();
    corridor.segments.clear();
    corridor.samples.clear();
    let reply = PlanReply::try_from(corridor.clone()).expect("valid");
    assert_eq!(reply.output, Some(PlanOutput::Corridor));
    let mut bad = corridor.clone();
    bad.segments = ok.segments.clone();
    assert!(PlanReply::try_from(bad).is_err());
    let mut bad = ok.clone();
    bad.output = 0;
    assert!(
        PlanReply::try_from(bad).is_err(),
        "a success says what it computed"
    );
    let mut bad = ok.clone();
    if let Some(r) = bad.reuse.as_mut() {
        r.outcome = 0;
    }
    assert!(PlanReply::try_from(bad).is_err());

    let mut bad = ok.clone();
    bad.corridor.push(box_to_proto([0.0; 3], [1.0; 3]));
    assert!(matches!(
        PlanReply::try_from(bad),
        Err(ConvertError::Inconsistent {
            field: "corridor",
            ..
        })
    ));
    let mut bad = ok.clone();
    bad.status = 0;
    assert!(PlanReply::try_from(bad).is_err());
    let mut bad = ok.clone();
    bad.stats = None;
    assert!(PlanReply::try_from(bad).is_err());
    // A failure carries no trajectory.
    let failed = pb::PlanResponse {
        status: pb::PlanStatus::NoPath.into(),
        message: "no path".into(),
        stats: Some(pb::PlanStatistics::default()),
        ..Default::default()
    };
    let reply = PlanReply::try_from(failed).expect("valid");
    assert_eq!(reply.status, PlanStatus::NoPath);
    assert_eq!(reply.to_json()["status"], "NO_PATH");
}
