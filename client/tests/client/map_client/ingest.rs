//! Ingest against the mock: the window, pacing, the message limit, and the error paths.

use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use canopy_client::map_client::{frame_from_proto, frame_to_proto};
use canopy_client::recording::RecordingError;
use canopy_client::{ClientError, IngestOptions};

use super::{frames, ok_frames, start, State};

#[tokio::test]
async fn ingest_respects_the_window_and_matches_acks() {
    for window in [1usize, 4] {
        let (client, state) = start(State {
            ack_delay: Duration::from_millis(5),
            ..State::default()
        })
        .await;
        let sent = frames(20, 7);
        let options = IngestOptions {
            window,
            sensor_id: "lidar".into(),
            max_range_m: Some(25.0),
            ..IngestOptions::default()
        };
        let mut seen = Vec::new();
        let summary = client
            .ingest(ok_frames(sent.clone()), &options, |ack| {
                seen.push(ack.sequence)
            })
            .await
            .unwrap();
        assert_eq!(summary.frames, 20);
        assert_eq!(summary.points, 140);
        assert_eq!(summary.points_used, 120);
        assert_eq!(summary.points_skipped, 20);
        assert_eq!(seen, (0..20).collect::<Vec<_>>());
        assert_eq!(summary.acks.last().unwrap().map_version, 20);
        assert!(summary.acks.iter().all(|a| a.sensor_id == "lidar"));
        assert!(summary.latency_quantile(0.5).unwrap() >= Duration::from_millis(5));
        let max = state.max_in_flight.load(Ordering::SeqCst);
        assert_eq!(
            max, window as u64,
            "window {window}: {max} frames in flight at most"
        );
        // The server got exactly the frames, packed and posed as sent.
        let got = state.frames.lock().unwrap().clone();
        assert_eq!(got.len(), 20);
        for (msg, frame) in got.iter().zip(&sent) {
            assert_eq!(frame_from_proto(msg).unwrap(), *frame);
            assert_eq!(msg.sensor_id, "lidar");
            assert_eq!(msg.max_range_m, Some(25.0));
            assert!(msg.timestamp_s > 1.6e9, "timestamp {}", msg.timestamp_s);
        }
    }
}

#[tokio::test]
async fn ingest_paces_to_the_rate() {
    let (client, _state) = start(State::default()).await;
    let options = IngestOptions {
        rate_hz: Some(50.0),
        ..IngestOptions::default()
    };
    let start = Instant::now();
    let summary = client
        .ingest(ok_frames(frames(11, 3)), &options, |_| {})
        .await
        .unwrap();
    // Frame 10 is due 200 ms after the start.
    assert!(
        start.elapsed() >= Duration::from_millis(200),
        "{:?}",
        start.elapsed()
    );
    assert!(start.elapsed() < Duration::from_secs(5));
    assert_eq!(summary.frames, 11);
}

#[tokio::test]
async fn a_frame_of_400k_points_fits_the_message_limit() {
    let (client, state) = start(State::default()).await;
    let summary = client
        .ingest(
            ok_frames(frames(1, 400_000)),
            &IngestOptions::default(),
            |_| {},
        )
        .await
        .unwrap();
    assert_eq!(summary.points, 400_000);
    assert_eq!(
        state.frames.lock().unwrap()[0].points_xyz_f32.len(),
        4_800_000
    );
}

#[tokio::test]
async fn recording_errors_come_after_the_frames_before_them() {
    let (client, state) = start(State::default()).await;
    let source =
        ok_frames(frames(3, 2)).chain(std::iter::once(Err(RecordingError::NotARecording {
            path: "bad.graph".into(),
            reason: "test".into(),
        })));
    let err = client
        .ingest(source, &IngestOptions::default(), |_| {})
        .await
        .unwrap_err();
    assert!(
        matches!(err, ClientError::Recording { frames_sent: 3, .. }),
        "{err:?}"
    );
    assert!(err.to_string().contains("bad.graph"), "{err}");
    assert_eq!(state.acked.load(Ordering::SeqCst), 3);
}

#[tokio::test]
async fn a_rejected_frame_fails_the_ingest_with_the_status() {
    let (client, _state) = start(State {
        reject_sequence: Some(5),
        ..State::default()
    })
    .await;
    let err = client
        .ingest(ok_frames(frames(50, 2)), &IngestOptions::default(), |_| {})
        .await
        .unwrap_err();
    assert_eq!(err.code(), Some(tonic::Code::InvalidArgument), "{err:?}");
    let text = err.to_string();
    assert!(
        text.starts_with("IngestScans: InvalidArgument: frame 5: points_xyz_f32"),
        "{text}"
    );
}

#[tokio::test]
async fn an_ack_stream_ending_early_is_a_bad_response() {
    let (client, _state) = start(State {
        ack_at_most: Some(3),
        ..State::default()
    })
    .await;
    let result = tokio::time::timeout(
        Duration::from_secs(10),
        client.ingest(ok_frames(frames(20, 2)), &IngestOptions::default(), |_| {}),
    )
    .await
    .expect("no hang");
    let err = result.unwrap_err();
    assert!(matches!(err, ClientError::BadResponse { .. }), "{err:?}");
    assert!(err.to_string().contains("after 3 frames"), "{err}");
}

#[tokio::test]
async fn invalid_ingest_options_send_nothing() {
    let (client, state) = start(State::default()).await;
    let options = IngestOptions {
        window: 0,
        ..IngestOptions::default()
    };
    let err = client
        .ingest(ok_frames(frames(2, 2)), &options, |_| {})
        .await
        .unwrap_err();
    assert!(
        matches!(
            err,
            ClientError::InvalidArgument {
                field: "window",
                ..
            }
        ),
        "{err:?}"
    );
    assert_eq!(state.received.load(Ordering::SeqCst), 0);
}

#[test]
fn frame_to_proto_is_what_ingest_sends() {
    let frame = &frames(1, 2)[0];
    let msg = frame_to_proto(frame, "s", None);
    assert_eq!(frame_from_proto(&msg).unwrap(), *frame);
}

#[tokio::test]
async fn ingest_can_be_spawned() {
    let (client, _state) = start(State::default()).await;
    // Load generators run many ingests as tasks: the future must be Send + 'static.
    let task = tokio::spawn(async move {
        client
            .ingest(ok_frames(frames(3, 2)), &IngestOptions::default(), |_| {})
            .await
    });
    assert_eq!(task.await.unwrap().unwrap().frames, 3);
}
