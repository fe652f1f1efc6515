//! A replica's connection to its map's JetStream log ([`crate::replica`]) and what it knows
//! of it: its place in the log, the counts of frames applied for their acknowledgements,
//! and the walks of frames it published; and the load of the newest snapshot it starts
//! from. What a replica does with the log is [`super::replication`]'s.

use std::collections::{BTreeMap, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering::Relaxed};
use std::sync::{Arc, Condvar, Mutex, PoisonError};
use std::time::{Duration, Instant};

use canopy_proto::v1 as pb;

use super::walkers::Walked;
use crate::map::{InsertStats, OccupancyMap};
use crate::replica::{patiently, Log, LogError, ReplicaConfig};
use crate::store::FrameRecord;

/// Counts of frames applied recently, kept for their acknowledgements.
const KEPT_COUNTS: usize = 4096;

/// The counts of one applied frame, for its acknowledgement.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct FrameCounts {
    pub(super) points_used: u64,
    pub(super) points_skipped: u64,
    pub(super) apply_time_s: f64,
}

/// A replica's connection to its map's log, and what it knows of it.
#[derive(Debug)]
pub(crate) struct Replication {
    pub(super) log: Log,
    pub(super) config: ReplicaConfig,
    /// Counts of recently applied frames, by sequence.
    counts: Mutex<BTreeMap<u64, FrameCounts>>,
    /// The last sequence known to be in the stream.
    last_known: AtomicU64,
    /// Whether this replica holds the snapshot lease.
    pub(super) lease_held: AtomicBool,
    /// Frames this replica published, walked while JetStream stores them.
    pub(super) walks: Walks,
}

/// Frames walked by their publisher while JetStream stores them, so that the follower,
/// when the frame comes back from the stream, only applies the update. The update is a
/// function of the grid and the frame alone, so it is the one the follower would make; a
/// walk is used only for a frame equal to the one delivered, on the grid of the map, else
/// the follower walks the frame itself.
#[derive(Debug, Default)]
pub(super) struct Walks {
    slots: Mutex<VecDeque<WalkSlot>>,
    done: Condvar,
}

#[derive(Debug)]
struct WalkSlot {
    record: Arc<FrameRecord>,
    /// `None` while the walk runs.
    walked: Option<Option<Walked>>,
}

/// Walks kept at most (the oldest, never taken, are dropped first).
const KEPT_WALKS: usize = 16;
/// How long the follower waits for a walk in progress before walking the frame itself.
const WALK_WAIT: Duration = Duration::from_secs(2);

impl Walks {
    /// Notes that `record` is being walked.
    pub(super) fn start(&self, record: Arc<FrameRecord>) {
        let mut slots = lock(&self.slots);
        slots.push_back(WalkSlot {
            record,
            walked: None,
        });
        while slots.len() > KEPT_WALKS {
            slots.pop_front();
        }
    }

    /// The walk of `record` (`None`: it failed).
    pub(super) fn finish(&self, record: &Arc<FrameRecord>, walked: Option<Walked>) {
        let mut slots = lock(&self.slots);
        if let Some(slot) = slots.iter_mut().find(|s| Arc::ptr_eq(&s.record, record)) {
            slot.walked = Some(walked);
        }
        self.done.notify_all();
    }

    /// The walk of a frame equal to `record`, waiting for it while it runs; `None`: no
    /// such walk.
    pub(super) fn take(&self, record: &FrameRecord) -> Option<Walked> {
        let key = |r: &FrameRecord| (r.key, r.sensor_id.clone(), r.sequence);
        let mut slots = lock(&self.slots);
        let deadline = Instant::now() + WALK_WAIT;
        loop {
            let i = slots.iter().position(|s| key(&s.record) == key(record))?;
            if slots[i].walked.is_some() {
                let slot = slots.remove(i)?;
                return slot.walked.flatten().filter(|_| *slot.record == *record);
            }
            let left = deadline.checked_duration_since(Instant::now())?;
            slots = self
                .done
                .wait_timeout(slots, left)
                .unwrap_or_else(PoisonError::into_inner)
                .0;
        }
    }
}

/// A frame's walk slot, marked failed when dropped while armed ([`Walks::finish`]).
pub(super) struct PendingWalk {
    pub(super) r: Arc<Replication>,
    pub(super) record: Arc<FrameRecord>,
    pub(super) armed: bool,
}

impl Drop for PendingWalk {
    fn drop(&mut self) {
        if self.armed {
            self.r.walks.finish(&self.record, None);
        }
    }
}

impl Replication {
    pub(crate) fn new(log: Log, config: ReplicaConfig, last_known: u64) -> Self {
        Self {
            log,
            config,
            counts: Mutex::default(),
            last_known: AtomicU64::new(last_known),
            lease_held: AtomicBool::new(false),
            walks: Walks::default(),
        }
    }

    /// The replica's place in the log, for `GetMapInfo`.
    pub(crate) fn info(&self, version: u64) -> pb::Replication {
        let last = self.last_known.load(Relaxed).max(version);
        pb::Replication {
            map: self.config.map.clone(),
            stream: self.log.stream_name().to_owned(),
            log_last_sequence: last,
            lag: last - version,
            snapshot_lease: self.lease_held.load(Relaxed),
        }
    }

    /// The stream is known to hold messages up to `last`.
    pub(crate) fn saw_last(&self, last: u64) {
        self.last_known.fetch_max(last, Relaxed);
    }

    /// Keeps the counts of the frame applied at `sequence`, for its acknowledgement.
    pub(super) fn keep_counts(&self, sequence: u64, stats: &InsertStats, apply_time: Duration) {
        let mut counts = lock(&self.counts);
        counts.insert(
            sequence,
            FrameCounts {
                points_used: stats.points_used as u64,
                points_skipped: (stats.points_nonfinite + stats.points_out_of_bounds) as u64,
                apply_time_s: apply_time.as_secs_f64(),
            },
        );
        while counts.len() > KEPT_COUNTS {
            counts.pop_first();
        }
    }

    /// The counts of the frame applied at `sequence` (zero once forgotten).
    pub(super) fn counts(&self, sequence: u64) -> FrameCounts {
        lock(&self.counts)
            .get(&sequence)
            .copied()
            .unwrap_or_default()
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

/// Loads the newest snapshot of the map's log (none: `initial`), for
/// [`follow`](super::replication::follow) to continue from. Returns the map, its frame count
/// and version (the snapshot's sequence). The snapshot is streamed from the object store
/// into the map reader, never held whole. While JetStream cannot answer (no quorum, an
/// election), it waits and tries again.
pub(crate) async fn bootstrap(
    log: &Log,
    initial: impl FnOnce() -> Result<OccupancyMap, crate::map::MapError>,
) -> Result<(OccupancyMap, u64, u64), super::ServeError> {
    let loaded = patiently("load the newest snapshot", || async {
        let Some(snapshot) = log.newest_snapshot().await? else {
            return Ok(None);
        };
        let start = Instant::now();
        let sequence = snapshot.sequence;
        let reader = tokio_util::io::SyncIoBridge::new(snapshot.reader);
        let read = tokio::task::spawn_blocking(move || {
            OccupancyMap::read_native(std::io::BufReader::with_capacity(1 << 20, reader))
        })
        .await
        .map_err(|e| LogError::Nats {
            what: "read a snapshot",
            reason: e.to_string(),
        })?;
        match read {
            Ok((map, meta)) => {
                tracing::info!(
                    sequence,
                    frames = meta.frames,
                    load_s = start.elapsed().as_secs_f64(),
                    "loaded the newest snapshot of the log"
                );
                Ok(Some((map, meta.frames, sequence)))
            }
            // The object store's stream broke off mid-file: read it again.
            Err(e @ crate::map::FileError::Io { .. }) => Err(LogError::Nats {
                what: "read a snapshot",
                reason: e.to_string(),
            }),
            Err(e) => Err(LogError::BadMessage {
                stream: log.stream_name().to_owned(),
                sequence,
                reason: format!("snapshot: {e}"),
            }),
        }
    })
    .await?;
    match loaded {
        Some(loaded) => Ok(loaded),
        None => {
            let state = patiently("read the stream's state", || log.stream_state()).await?;
            if state.first_sequence > 1 {
                return Err(super::ServeError::Replication(LogError::Gap {
                    stream: log.stream_name().to_owned(),
                    expected: 1,
                    got: state.first_sequence,
                }));
            }
            Ok((initial()?, 0, 0))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::ScanWalker;
    use crate::store::record::tests::sample;
    use crate::store::FrameRecord;

    fn walked(record: &FrameRecord) -> Walked {
        let map = OccupancyMap::new(0.1).expect("a valid resolution");
        let mut walker = ScanWalker::best();
        let update = walker
            .compute(map.grid(), &record.scan, &mut || {})
            .expect("a valid scan");
        (walker, update)
    }

    /// A walk is handed over once, only for an equal frame; one in progress is waited for.
    #[test]
    fn a_publishers_walk_is_taken_once_and_only_for_the_same_frame() {
        let walks = Walks::default();
        let (a, b) = (Arc::new(sample(0)), Arc::new(sample(1)));
        walks.start(Arc::clone(&a));
        walks.finish(&a, Some(walked(&a)));
        assert!(walks.take(&b).is_none(), "no walk of another frame");
        assert!(walks.take(&a).is_some());
        assert!(walks.take(&a).is_none(), "taken once");

        // The same sensor and sequence with other points: not this walk.
        let mut other = sample(0);
        other.scan.points.push([9.0, 9.0, 9.0]);
        walks.start(Arc::clone(&a));
        walks.finish(&a, Some(walked(&a)));
        assert!(walks.take(&other).is_none());

        // A walk still running is waited for.
        walks.start(Arc::clone(&b));
        std::thread::scope(|scope| {
            let taker = scope.spawn(|| walks.take(&b).is_some());
            std::thread::sleep(Duration::from_millis(50));
            walks.finish(&b, Some(walked(&b)));
            assert!(
                taker.join().expect("the taker ran"),
                "the finished walk is taken"
            );
        });
    }
}
