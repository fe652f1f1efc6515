//! Durability: snapshots and the write-ahead log, in one data directory.
//!
//! The directory holds
//! - `snapshot-<V>-<F>.cmap`: the map at map version V (20 digits) holding F frames (20
//!   digits, the frame count since the map was created, reset or imported), as a native map
//!   file ([`crate::map::native`]: any depth, so maps grown past OctoMap's 16-level cube are
//!   kept too; V and F are in its header as well). Recovery also reads the
//!   `snapshot-<V>-<F>.ot` files of older builds;
//!   written to `<name>.tmp`, synced, renamed and the directory synced, so a file with the
//!   final name is always complete;
//! - `wal-<V>.log`: the changes applied after map version V (frames and boxes cleared), one
//!   record each, in apply order (the format: [`record`]).
//!
//! Recovery ([`Store::open`]) loads the newest snapshot, then replays every record after its
//! version in order. A torn or corrupt record at the end of the last segment (a crash while
//! it was written) is reported, cut off and never applied; a bad record followed by valid
//! ones is an error. After a snapshot at version V the older snapshots and every segment
//! before `wal-<V>.log` are deleted.
//!
//! Concurrency contract (the service keeps it): [`Store::append`] and the rotating calls
//! ([`Store::rotate`], [`Store::install_snapshot`]) are made while holding the lock that
//! orders changes to the map, so the log order is the apply order; [`Store::sync`] is
//! called after releasing it, and one `fsync` covers every record appended before it
//! (group commit).

mod files;
pub mod record;
mod segments;

use std::fs::{self, File, OpenOptions};
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use crate::map::{FileError, MapError, NativeMeta, OccupancyMap, SensorModel, NATIVE_EXTENSION};
use files::{list, read_snapshot, snapshot_name, stamp, sync_dir};
use record::SEGMENT_HEADER_BYTES;
pub use record::{ClearRecord, FrameKey, FrameRecord, Record, RecordError};
use segments::{create_segment, replay_segment};

/// What is written to the data directory.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Durability {
    /// Nothing: the data directory is neither read nor written.
    None,
    /// Periodic snapshots only: a crash loses the frames since the last one.
    Snapshot,
    /// Every frame is logged and acknowledged only once its record is synced (the default).
    #[default]
    Wal,
}

impl std::str::FromStr for Durability {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "none" => Ok(Durability::None),
            "snapshot" => Ok(Durability::Snapshot),
            "wal" => Ok(Durability::Wal),
            other => Err(format!(
                "unknown durability {other:?}: use none, snapshot or wal"
            )),
        }
    }
}

/// Where and how to keep the map.
#[derive(Debug, Clone, PartialEq)]
pub struct StoreConfig {
    /// The data directory (created if missing).
    pub dir: PathBuf,
    /// Snapshot or log (not [`Durability::None`], which needs no store).
    pub durability: Durability,
    /// Take a snapshot after this many frames since the last; `None`: not by count.
    pub snapshot_every_frames: Option<u64>,
    /// Take a snapshot when a frame arrives this long after the last snapshot; `None`: not by
    /// time.
    pub snapshot_every: Option<Duration>,
}

/// Errors of the store. Each names the file, and the byte offset where one applies.
#[non_exhaustive]
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: io::Error,
    },
    #[error("{}: bad segment header: {reason}", path.display())]
    BadHeader { path: PathBuf, reason: RecordError },
    #[error(
        "{}: corrupt record at byte {offset} ({reason}), followed by a valid record at byte \
         {next}: not a torn tail, refusing to drop the records after it",
        path.display()
    )]
    Corrupt {
        path: PathBuf,
        offset: u64,
        next: u64,
        reason: RecordError,
    },
    /// A whole record with a valid checksum in a payload format newer than this build's:
    /// written by a newer Canopy. Refused rather than cut off, so a rollback cannot drop
    /// acknowledged frames.
    #[error(
        "{}: the record at byte {offset} has payload format {version}, newer than this build reads ({supported}); run the newer build or restore a backup",
        path.display()
    )]
    NewerFormat {
        path: PathBuf,
        offset: u64,
        version: u8,
        supported: u8,
    },
    #[error("{}: bad record at byte {offset} ({reason}) in a segment that is not the last", path.display())]
    BadRecordInOlderSegment {
        path: PathBuf,
        offset: u64,
        reason: RecordError,
    },
    #[error(
        "{}: the record at byte {offset} is for map version {found}, expected {expected}",
        path.display()
    )]
    OutOfOrder {
        path: PathBuf,
        offset: u64,
        found: u64,
        expected: u64,
    },
    #[error("{}: the segment starts after version {start}, but recovery reached only {reached}", path.display())]
    Gap {
        path: PathBuf,
        start: u64,
        reached: u64,
    },
    #[error("{}: {source}", path.display())]
    Snapshot {
        path: PathBuf,
        #[source]
        source: FileError,
    },
    #[error("{}: replaying the record at byte {offset}: {source}", path.display())]
    Replay {
        path: PathBuf,
        offset: u64,
        #[source]
        source: MapError,
    },
    #[error("{}: {reason}", path.display())]
    BadName { path: PathBuf, reason: String },
    #[error("the write-ahead log failed ({0}); frames are refused until a snapshot succeeds")]
    Broken(String),
    /// The map for a directory that holds none could not be made.
    #[error("the initial map: {0}")]
    InitialMap(MapError),
}

fn io_err(path: &Path) -> impl FnOnce(io::Error) -> StoreError + '_ {
    move |source| StoreError::Io {
        path: path.to_owned(),
        source,
    }
}

/// The state recovered from the data directory.
#[derive(Debug)]
pub struct Recovered {
    pub map: OccupancyMap,
    /// Frames in the map since it was created, reset or imported.
    pub frames: u64,
    /// The map version.
    pub version: u64,
    /// Records replayed from the log.
    pub replayed: u64,
    /// The idempotency keys of the frames replayed from the log, with the map version each
    /// frame gave: retries of these are duplicates (the service's duplicate window starts
    /// again for them at recovery). Keys of frames older than the snapshot are not kept.
    pub keys: Vec<(FrameKey, u64)>,
    /// Whether the directory held a map (else `map` is the initial one).
    pub existed: bool,
}

/// Where a record's sync stands: wait for this with [`Store::sync`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Ticket(u64);

/// The open data directory (see the module docs).
#[derive(Debug)]
pub struct Store {
    dir: PathBuf,
    config: StoreConfig,
    wal: Option<Wal>,
    /// Map version and time of the last snapshot.
    last_snapshot: Mutex<(u64, Instant)>,
    snapshotting: AtomicBool,
    tmp_counter: AtomicU64,
}

/// The log being appended to.
#[derive(Debug)]
struct Wal {
    state: Mutex<WalState>,
    /// Held by the one thread writing and syncing the pending records.
    sync_lock: Mutex<()>,
}

#[derive(Debug)]
struct WalState {
    file: Arc<File>,
    path: PathBuf,
    /// Records appended and not yet written.
    pending: Vec<u8>,
    /// Bytes of the segment written (header included).
    written: u64,
    /// Records appended since the store opened; tickets count them.
    appended: u64,
    /// Records known to be on disk.
    synced: u64,
    /// Why the log stopped taking records (a failed write or sync).
    broken: Option<String>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

impl Store {
    /// Opens (creating if needed) the data directory and recovers its map; `initial` gives
    /// the map of a directory that holds none (which is then snapshotted at once, so that
    /// its resolution is fixed). Maps are read with `model`.
    ///
    /// Errors: I/O; an unreadable snapshot; a log corrupt before its tail, with a gap, or
    /// out of order. A torn tail is cut off with a warning.
    pub fn open(
        config: StoreConfig,
        model: SensorModel,
        initial: impl FnOnce() -> Result<OccupancyMap, MapError>,
    ) -> Result<(Store, Recovered), StoreError> {
        let dir = config.dir.clone();
        fs::create_dir_all(&dir).map_err(io_err(&dir))?;
        let (snapshots, segments) = list(&dir)?;
        let existed = !snapshots.is_empty() || !segments.is_empty();
        let (mut map, mut frames, mut version) = match snapshots.last() {
            Some((v, f, path)) => {
                let map = read_snapshot(path, model)?;
                tracing::info!(path = %path.display(), version = v, frames = f, "loaded snapshot");
                (map, *f, *v)
            }
            None => (initial().map_err(StoreError::InitialMap)?, 0, 0),
        };
        let mut replayed = 0u64;
        let mut keys = Vec::new();
        let mut tail: Option<(u64, PathBuf, u64)> = None;
        for (i, (start, path)) in segments.iter().enumerate() {
            let last = i + 1 == segments.len();
            let r = replay_segment(path, last, &mut map, &mut version, &mut frames, &mut keys)?;
            if r.start != *start {
                return Err(StoreError::BadName {
                    path: path.clone(),
                    reason: format!("the header says it starts after version {}", r.start),
                });
            }
            replayed += r.applied;
            if last {
                tail = Some((*start, path.clone(), r.valid_len));
            }
        }
        if replayed > 0 {
            tracing::info!(records = replayed, version, frames, "replayed the log");
        }
        let mut store = Store {
            dir: dir.clone(),
            config: config.clone(),
            wal: None,
            last_snapshot: Mutex::new((version, Instant::now())),
            snapshotting: AtomicBool::new(false),
            tmp_counter: AtomicU64::new(0),
        };
        // A directory without a snapshot gets one at once (it fixes the resolution); the
        // log of an earlier run in `wal` mode is folded into one when not logging now.
        if snapshots.is_empty() || (config.durability != Durability::Wal && !segments.is_empty()) {
            store.write_snapshot(&map, version, frames)?;
        }
        if config.durability == Durability::Wal {
            // Append to the last segment if it is still there, else start one.
            let (file, path, written) = match tail.filter(|(_, p, _)| p.exists()) {
                Some((_, path, len)) => {
                    let file = OpenOptions::new()
                        .append(true)
                        .open(&path)
                        .map_err(io_err(&path))?;
                    (file, path, len)
                }
                None => {
                    let (file, path) = create_segment(&dir, version)?;
                    (file, path, SEGMENT_HEADER_BYTES as u64)
                }
            };
            store.wal = Some(Wal {
                state: Mutex::new(WalState {
                    file: Arc::new(file),
                    path,
                    pending: Vec::new(),
                    written,
                    appended: 0,
                    synced: 0,
                    broken: None,
                }),
                sync_lock: Mutex::new(()),
            });
        }
        Ok((
            store,
            Recovered {
                map,
                frames,
                version,
                replayed,
                existed,
                keys,
            },
        ))
    }

    /// The data directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Whether frames are logged.
    pub fn logs_frames(&self) -> bool {
        self.wal.is_some()
    }

    /// Why the log refuses records, if it does.
    pub fn broken(&self) -> Option<String> {
        self.wal
            .as_ref()
            .and_then(|w| lock(&w.state).broken.clone())
    }

    /// Appends a record from [`Record::encode`] for the change (a frame, a box cleared) that
    /// made `map_version` (buffered; call under the map's write lock). `None` when changes
    /// are not logged.
    pub fn append(
        &self,
        mut record: Vec<u8>,
        map_version: u64,
    ) -> Result<Option<Ticket>, StoreError> {
        let Some(wal) = &self.wal else {
            return Ok(None);
        };
        record::seal(&mut record, map_version);
        let mut s = lock(&wal.state);
        if let Some(why) = &s.broken {
            return Err(StoreError::Broken(why.clone()));
        }
        s.pending.extend_from_slice(&record);
        s.appended += 1;
        Ok(Some(Ticket(s.appended)))
    }

    /// Returns once the record of `ticket` is on disk: writes and syncs every record
    /// appended so far, unless another call already did (call outside the map's lock).
    pub fn sync(&self, ticket: Ticket) -> Result<(), StoreError> {
        let Some(wal) = &self.wal else {
            return Ok(());
        };
        let _one = lock(&wal.sync_lock);
        let (buf, file, path, upto, at) = {
            let mut s = lock(&wal.state);
            if s.synced >= ticket.0 {
                return Ok(());
            }
            if let Some(why) = &s.broken {
                return Err(StoreError::Broken(why.clone()));
            }
            (
                std::mem::take(&mut s.pending),
                Arc::clone(&s.file),
                s.path.clone(),
                s.appended,
                s.written,
            )
        };
        let result = (&*file)
            .write_all(&buf)
            .and_then(|()| file.sync_data())
            .map_err(io_err(&path));
        let mut s = lock(&wal.state);
        match result {
            Ok(()) => {
                s.written = at + buf.len() as u64;
                s.synced = upto;
                Ok(())
            }
            Err(e) => {
                // Cut a partial write so that later records cannot follow garbage; the
                // records not written are dropped and their frames never acknowledged.
                let _ = file.set_len(at);
                s.pending.clear();
                s.broken = Some(e.to_string());
                tracing::error!(error = %e, "write-ahead log failed; refusing frames until a snapshot succeeds");
                Err(e)
            }
        }
    }

    /// Writes and syncs what is pending (graceful shutdown).
    pub fn flush(&self) -> Result<(), StoreError> {
        match &self.wal {
            Some(wal) => {
                let t = lock(&wal.state).appended;
                self.sync(Ticket(t))
            }
            None => Ok(()),
        }
    }

    /// Whether a periodic snapshot is due at `version` (and none is being taken); if so the
    /// caller must take it ([`Store::rotate`] then [`Store::write_snapshot`]) and then call
    /// [`Store::snapshot_done`].
    pub fn snapshot_due(&self, version: u64) -> bool {
        let (last_v, last_t) = *lock(&self.last_snapshot);
        let by_frames = self
            .config
            .snapshot_every_frames
            .is_some_and(|n| version.saturating_sub(last_v) >= n);
        let by_time = self
            .config
            .snapshot_every
            .is_some_and(|d| version > last_v && last_t.elapsed() >= d);
        (by_frames || by_time)
            && self
                .snapshotting
                .compare_exchange(false, true, Ordering::AcqRel, Ordering::Acquire)
                .is_ok()
    }

    /// Ends a snapshot started after [`Store::snapshot_due`].
    pub fn snapshot_done(&self) {
        self.snapshotting.store(false, Ordering::Release);
    }

    /// Starts a new segment after `version` (call under a lock that keeps appends out):
    /// the pending records are written and synced to the old one first.
    pub fn rotate(&self, version: u64) -> Result<(), StoreError> {
        let Some(wal) = &self.wal else {
            return Ok(());
        };
        let _one = lock(&wal.sync_lock);
        let mut s = lock(&wal.state);
        if s.broken.is_none() && !s.pending.is_empty() {
            let buf = std::mem::take(&mut s.pending);
            let path = s.path.clone();
            (&*s.file)
                .write_all(&buf)
                .and_then(|()| s.file.sync_data())
                .map_err(io_err(&path))?;
            s.written += buf.len() as u64;
        }
        let (file, path) = create_segment(&self.dir, version)?;
        s.file = Arc::new(file);
        s.path = path;
        s.pending.clear();
        s.written = SEGMENT_HEADER_BYTES as u64;
        s.synced = s.appended;
        Ok(())
    }

    /// Writes `map` (at `version`, holding `frames` frames) as a snapshot — temporary file,
    /// sync, rename, directory sync — and then deletes older snapshots and segments.
    pub fn write_snapshot(
        &self,
        map: &OccupancyMap,
        version: u64,
        frames: u64,
    ) -> Result<PathBuf, StoreError> {
        let meta = NativeMeta {
            map_version: version,
            frames,
        };
        let tmp = self.write_tmp(map, meta)?;
        self.finish_snapshot(tmp, version, frames)
    }

    /// The first half of a snapshot: `map` written and synced to a temporary file, which
    /// [`Store::install_snapshot`] later stamps with its map version and renames.
    pub fn prepare_snapshot(&self, map: &OccupancyMap) -> Result<PathBuf, StoreError> {
        self.write_tmp(map, NativeMeta::default())
    }

    /// `map` as a native map file with `meta`, written and synced to a temporary file.
    fn write_tmp(&self, map: &OccupancyMap, meta: NativeMeta) -> Result<PathBuf, StoreError> {
        let n = self.tmp_counter.fetch_add(1, Ordering::Relaxed);
        let tmp = self.dir.join(format!(
            "snapshot-{}-{n}.{NATIVE_EXTENSION}.tmp",
            std::process::id()
        ));
        let file = File::create(&tmp).map_err(io_err(&tmp))?;
        let mut w = io::BufWriter::new(file);
        let written = map
            .write_native(&mut w, meta)
            .map_err(|source| StoreError::Snapshot {
                path: tmp.clone(),
                source,
            })
            .and_then(|()| {
                w.into_inner()
                    .map_err(|e| e.into_error())
                    .and_then(|f| f.sync_all())
                    .map_err(io_err(&tmp))
            });
        if let Err(e) = written {
            let _ = fs::remove_file(&tmp);
            return Err(e);
        }
        Ok(tmp)
    }

    fn finish_snapshot(
        &self,
        tmp: PathBuf,
        version: u64,
        frames: u64,
    ) -> Result<PathBuf, StoreError> {
        let path = self.dir.join(snapshot_name(version, frames));
        if let Err(e) = fs::rename(&tmp, &path) {
            let _ = fs::remove_file(&tmp);
            return Err(StoreError::Io { path, source: e });
        }
        sync_dir(&self.dir)?;
        *lock(&self.last_snapshot) = (version, Instant::now());
        tracing::info!(path = %path.display(), version, frames, "snapshot written");
        // What is left over is harmless: recovery skips what the snapshot supersedes.
        if let Err(e) = self.delete_before(version) {
            tracing::warn!(error = %e, "could not delete superseded files");
        }
        Ok(path)
    }

    /// Makes a replaced map (reset, import) durable: call under the map's write lock with
    /// a file from [`Store::prepare_snapshot`] and the version the replacement makes. The
    /// log is synced, the snapshot renamed into place, and a new segment started.
    pub fn install_snapshot(
        &self,
        tmp: PathBuf,
        version: u64,
        frames: u64,
    ) -> Result<PathBuf, StoreError> {
        if let Some(wal) = &self.wal {
            // The pending records are superseded by the snapshot, but keep the old segment
            // whole in case the rename fails.
            let _one = lock(&wal.sync_lock);
            let mut s = lock(&wal.state);
            if s.broken.is_none() && !s.pending.is_empty() {
                let buf = std::mem::take(&mut s.pending);
                let path = s.path.clone();
                let r = (&*s.file)
                    .write_all(&buf)
                    .and_then(|()| s.file.sync_data())
                    .map_err(io_err(&path));
                if let Err(e) = r {
                    let _ = fs::remove_file(&tmp);
                    return Err(e);
                }
                s.written += buf.len() as u64;
                s.synced = s.appended;
            }
        }
        if let Err(e) = stamp(&tmp, version, frames) {
            let _ = fs::remove_file(&tmp);
            return Err(e);
        }
        let path = self.finish_snapshot(tmp, version, frames)?;
        if let Some(wal) = &self.wal {
            let started = {
                let _one = lock(&wal.sync_lock);
                let mut s = lock(&wal.state);
                match create_segment(&self.dir, version) {
                    Ok((file, seg)) => {
                        s.file = Arc::new(file);
                        s.path = seg;
                        s.pending.clear();
                        s.written = SEGMENT_HEADER_BYTES as u64;
                        s.synced = s.appended;
                        s.broken = None;
                        true
                    }
                    Err(e) => {
                        // The replacement is durable (the snapshot is in place); frames wait
                        // for a snapshot that can also start a segment.
                        tracing::error!(error = %e, "could not start a segment after a snapshot");
                        s.broken = Some(e.to_string());
                        false
                    }
                }
            };
            // The segment just replaced was still current when the snapshot deleted what
            // it supersedes, so it was kept: delete it now. Left, it would be replayed
            // (every record skipped) at each start, and a torn tail in it (a failed write
            // whose cut also failed) would fail recovery as a bad older segment.
            if started {
                if let Err(e) = self.delete_before(version) {
                    tracing::warn!(error = %e, "could not delete superseded files");
                }
            }
        }
        Ok(path)
    }

    /// Deletes snapshots before `version` and segments that start before it.
    fn delete_before(&self, version: u64) -> Result<(), StoreError> {
        let (snapshots, segments) = list(&self.dir)?;
        for (v, _, path) in snapshots {
            if v < version {
                fs::remove_file(&path).map_err(io_err(&path))?;
            }
        }
        let current = self.wal.as_ref().map(|w| lock(&w.state).path.clone());
        for (start, path) in segments {
            if start < version && Some(&path) != current.as_ref() {
                fs::remove_file(&path).map_err(io_err(&path))?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests;
