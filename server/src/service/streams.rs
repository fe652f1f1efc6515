//! The streaming reads, `StreamLeaves` and `ExportMap`, in bounded memory.
//!
//! - `StreamLeaves` walks the map in parts ([`OccupancyMap::visit_leaves_from`]), each
//!   under one short read-lock hold of at most [`HOLD_LEAVES`] leaves, and sends each part
//!   as one `LeafBatch` carrying the map version it was read at. Frames are applied between
//!   parts, so later batches may see a newer map (the engine's cursor stays valid).
//! - `ExportMap` writes the file into a [`ChunkWriter`], which sends fixed-size chunks as
//!   they fill. The map's read lock is held until the file is written: writers wait for
//!   the export, and a client that reads slowly makes them wait longer. A window export
//!   holds it only while it copies the window out of the map.
//!
//! Each stream sends through a channel of a few messages, so a slow reader holds at most
//! those in the server's memory (besides HTTP/2's flow-control window). At most
//! `max_streams` of both kinds are open at once ([`StreamSlots`]).

use std::io::{self, Write};
use std::num::NonZeroUsize;
use std::sync::Arc;

use canopy_proto::v1 as pb;
use tokio::sync::{mpsc, OwnedSemaphorePermit, Semaphore};
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::{Stream, StreamExt};
use tonic::Status;

use super::convert::{self, ExportRequest, Format, LeavesQuery};
use super::state::{blocking, MapLock};
use super::status;
use crate::map::{Grid, LeafCursor, LeafInfo, MapWindow, NativeMeta, OccupancyMap, SensorModel};

/// Leaf batches queued per `StreamLeaves` call, besides the one being sent.
const LEAF_QUEUE: usize = 2;
/// File chunks queued per `ExportMap` call, besides the one being sent.
const EXPORT_QUEUE: usize = 2;
/// Bytes per `ExportMap` chunk (the last one may be shorter).
pub(super) const EXPORT_CHUNK_BYTES: usize = 1 << 20;
/// Most leaves one read-lock hold of a `StreamLeaves` call walks, matching the filter or
/// not (a few milliseconds): a filter that few leaves pass sends shorter batches rather
/// than hold the lock longer. As many as the largest batch a client may ask for.
pub(super) const HOLD_LEAVES: usize = 65_536;

/// The open `StreamLeaves` and `ExportMap` calls: one permit each, at most `max`.
#[derive(Debug, Clone)]
pub(super) struct StreamSlots {
    permits: Arc<Semaphore>,
    max: usize,
}

impl StreamSlots {
    pub(super) fn new(max: usize) -> Self {
        Self {
            permits: Arc::new(Semaphore::new(max.min(Semaphore::MAX_PERMITS))),
            max,
        }
    }

    /// A permit for one stream of `call`, held until the stream ends; `ResourceExhausted`
    /// naming the flag when `max` are open.
    pub(super) fn open(&self, call: &str) -> Result<OwnedSemaphorePermit, Status> {
        Arc::clone(&self.permits).try_acquire_owned().map_err(|_| {
            Status::resource_exhausted(format!(
                "{call}: {} leaf and export streams are open, the limit (--max-streams)",
                self.max
            ))
        })
    }
}

/// Where a `StreamLeaves` walk stands.
#[derive(Debug, Clone, Copy)]
enum Progress {
    Start,
    From(LeafCursor),
    Done,
}

/// One part of a leaf walk: the leaves that passed the filter, and the map they were read
/// from.
#[derive(Debug)]
pub(super) struct Leaves {
    pub(super) leaves: Vec<LeafInfo>,
    pub(super) grid: Grid,
    pub(super) model: SensorModel,
    pub(super) map_version: u64,
}

/// A `StreamLeaves` call's walk over the map, one batch at a time.
#[derive(Debug)]
pub(super) struct LeafWalk {
    q: LeavesQuery,
    progress: Progress,
}

impl LeafWalk {
    pub(super) fn new(q: LeavesQuery) -> Self {
        Self {
            q,
            progress: Progress::Start,
        }
    }

    /// The next leaves: under one read-lock hold, leaves are walked until `q.batch` pass the
    /// filter, the walk ends or [`HOLD_LEAVES`] were walked (so a part may hold none). `None` once
    /// the walk has ended. Call on the blocking pool. The one leaf walk of the service:
    /// `StreamLeaves` converts each part to a [`pb::LeafBatch`] ([`LeafWalk::next_batch`]), the
    /// viewer's `/api/voxels` to its voxel records.
    ///
    /// Errors (first part only): `max_depth` beyond the tree's depth; a bad box.
    pub(super) fn next_leaves(&mut self, lock: &MapLock) -> Result<Option<Leaves>, Status> {
        let q = self.q;
        let mut at = match self.progress {
            Progress::Start => None,
            Progress::From(c) => Some(c),
            Progress::Done => return Ok(None),
        };
        let shared = lock.read();
        let map = &shared.map;
        if let (Progress::Start, Some(depth)) = (self.progress, q.max_depth) {
            if depth > map.depth() {
                return Err(Status::invalid_argument(format!(
                    "max_depth: {depth} exceeds the tree depth {}",
                    map.depth()
                )));
            }
        }
        let model = *map.model();
        let mut kept: Vec<LeafInfo> = Vec::new();
        let mut walked = 0;
        loop {
            let want = (q.batch - kept.len()).min(HOLD_LEAVES - walked);
            let Some(budget) = NonZeroUsize::new(want) else {
                break;
            };
            at = map
                .visit_leaves_from(q.min_m, q.max_m, q.max_depth, at, budget, |l| {
                    walked += 1;
                    if q.states.includes(model.is_occupied(l.logodds)) {
                        kept.push(*l);
                    }
                })
                .map_err(|e| status::engine("box", e))?;
            if at.is_none() {
                break;
            }
        }
        let (grid, map_version) = (*map.grid(), shared.version);
        drop(shared);
        self.progress = at.map_or(Progress::Done, Progress::From);
        Ok(Some(Leaves {
            leaves: kept,
            grid,
            model,
            map_version,
        }))
    }

    /// The next [`pb::LeafBatch`] ([`LeafWalk::next_leaves`], converted after the lock is
    /// released); `None` when no leaf passed.
    fn next_batch(&mut self, lock: &MapLock) -> Result<Option<pb::LeafBatch>, Status> {
        let part = self.next_leaves(lock)?.filter(|p| !p.leaves.is_empty());
        Ok(part.map(|part| pb::LeafBatch {
            leaves: part
                .leaves
                .iter()
                .map(|l| convert::leaf(l, &part.grid, &part.model))
                .collect(),
            map_version: part.map_version,
        }))
    }

    /// Reads the first batch (its errors are the call's), then streams the rest from a task
    /// that reads each batch once the channel has room; stops when the client goes away.
    /// `permit` is held until the stream is dropped (sent to its end, or the client gone).
    pub(super) async fn stream(
        mut self,
        lock: MapLock,
        permit: OwnedSemaphorePermit,
    ) -> Result<impl Stream<Item = Result<pb::LeafBatch, Status>>, Status> {
        let first_lock = lock.clone();
        let (walk, mut batch) = blocking(move || {
            let batch = self.next_batch(&first_lock)?;
            Ok((self, batch))
        })
        .await?;
        let (tx, rx) = mpsc::channel(LEAF_QUEUE);
        let mut walk = walk;
        tokio::spawn(async move {
            loop {
                if let Some(b) = batch.take() {
                    if tx.send(Ok(b)).await.is_err() {
                        return;
                    }
                }
                if matches!(walk.progress, Progress::Done) {
                    return;
                }
                let lock = lock.clone();
                match blocking(move || {
                    let batch = walk.next_batch(&lock)?;
                    Ok((walk, batch))
                })
                .await
                {
                    Ok((w, b)) => (walk, batch) = (w, b),
                    Err(e) => {
                        let _ = tx.send(Err(e)).await;
                        return;
                    }
                }
            }
        });
        Ok(holding(permit, ReceiverStream::new(rx)))
    }
}

/// The chunks of an `ExportMap` file: the map written in `format` on the blocking pool,
/// under the read lock, into a [`ChunkWriter`]; or, with a window centre, the window built
/// under the read lock and written after it, described in the first chunk. The first
/// chunk, or the error met before it, is awaited here, so that an unwritable map fails the
/// call itself. `permit` is held until the stream is dropped.
pub(super) async fn export(
    lock: MapLock,
    request: ExportRequest,
    permit: OwnedSemaphorePermit,
) -> Result<impl Stream<Item = Result<pb::FileChunk, Status>>, Status> {
    let (tx, mut rx) = mpsc::channel(EXPORT_QUEUE);
    let format = request.format;
    tokio::task::spawn_blocking(move || {
        let mut out = ChunkWriter::new(tx.clone(), format);
        let written = match request.window_centre_m {
            None => {
                let shared = lock.read();
                let meta = NativeMeta {
                    map_version: shared.version,
                    frames: shared.frames_ingested,
                };
                write(&shared.map, format, meta, &mut out)
            }
            Some(centre) => {
                let window = lock.read().map.window(centre);
                window
                    .map_err(|e| status::engine("window_centre_m", e))
                    .and_then(|w| write_window(&w, format, &mut out))
            }
        };
        let sent =
            written.and_then(|()| out.finish().map_err(|e| Status::unavailable(e.to_string())));
        match sent {
            Ok(()) => tracing::debug!(bytes = out.written, "exported"),
            // A client that went away is no error of ours.
            Err(_) if tx.is_closed() => tracing::debug!("export abandoned by the client"),
            Err(e) => {
                let _ = tx.blocking_send(Err(e));
            }
        }
    });
    let first = match rx.recv().await {
        Some(Ok(chunk)) => chunk,
        Some(Err(e)) => return Err(e),
        None => return Err(Status::internal("the export worker ended without a chunk")),
    };
    let rest = ReceiverStream::new(rx);
    Ok(holding(permit, tokio_stream::once(Ok(first)).chain(rest)))
}

/// `stream`, holding `permit` until it is dropped: what a stream has queued for its client
/// counts against the limit until the client has read it or gone away.
fn holding<S: Stream>(permit: OwnedSemaphorePermit, stream: S) -> impl Stream<Item = S::Item> {
    stream.map(move |item| {
        let _held = &permit;
        item
    })
}

/// Writes the map as a `format` file (a native one with `meta` in its header).
fn write(
    map: &OccupancyMap,
    format: Format,
    meta: NativeMeta,
    out: &mut ChunkWriter,
) -> Result<(), Status> {
    match format {
        Format::Bt => map.write_bt(out),
        Format::Ot => map.write_ot(out),
        Format::Native => map.write_native(out, meta),
    }
    .map_err(|e| status::engine("map", e))
}

/// Writes a window as a `format` file (`.bt` or `.ot`), described in the first chunk.
fn write_window(w: &MapWindow, format: Format, out: &mut ChunkWriter) -> Result<(), Status> {
    out.window = Some(convert::export_window(w));
    match format {
        Format::Bt => w.write_bt(out),
        Format::Ot => w.write_ot(out),
        Format::Native => {
            return Err(Status::invalid_argument(
                "window_centre_m: a native file holds any map whole",
            ))
        }
    }
    .map_err(|e| status::engine("map", e))
}

/// An `impl Write` that sends what is written as `ExportMap` chunks of
/// [`EXPORT_CHUNK_BYTES`], blocking while the channel is full (use it on the blocking
/// pool). The first chunk names the format. A write after the client went away fails with
/// `BrokenPipe`.
pub(super) struct ChunkWriter {
    tx: mpsc::Sender<Result<pb::FileChunk, Status>>,
    buf: Vec<u8>,
    /// Set until the first chunk is sent.
    format: Option<Format>,
    /// A window export's description, for the first chunk.
    window: Option<pb::ExportWindow>,
    /// Bytes sent so far.
    written: u64,
}

impl ChunkWriter {
    pub(super) fn new(tx: mpsc::Sender<Result<pb::FileChunk, Status>>, format: Format) -> Self {
        Self {
            tx,
            buf: Vec::with_capacity(EXPORT_CHUNK_BYTES),
            format: Some(format),
            window: None,
            written: 0,
        }
    }

    /// Sends the buffered bytes as one chunk (none when empty, unless nothing was sent
    /// yet: even an empty file says its format).
    fn send(&mut self) -> io::Result<()> {
        if self.buf.is_empty() && self.format.is_none() {
            return Ok(());
        }
        let format = self
            .format
            .take()
            .map_or(pb::MapFormat::Unspecified, pb::MapFormat::from);
        let data = std::mem::replace(&mut self.buf, Vec::with_capacity(EXPORT_CHUNK_BYTES));
        self.written += data.len() as u64;
        let chunk = pb::FileChunk {
            format: format.into(),
            data,
            window: self.window.take(),
        };
        self.tx
            .blocking_send(Ok(chunk))
            .map_err(|_| io::Error::new(io::ErrorKind::BrokenPipe, "the client went away"))
    }

    /// Sends what is left.
    pub(super) fn finish(&mut self) -> io::Result<()> {
        self.send()
    }
}

impl Write for ChunkWriter {
    fn write(&mut self, data: &[u8]) -> io::Result<usize> {
        let n = data.len().min(EXPORT_CHUNK_BYTES - self.buf.len());
        self.buf.extend_from_slice(&data[..n]);
        if self.buf.len() == EXPORT_CHUNK_BYTES {
            self.send()?;
        }
        Ok(n)
    }

    /// Sends the buffered bytes as a (possibly short) chunk.
    fn flush(&mut self) -> io::Result<()> {
        if self.buf.is_empty() {
            return Ok(());
        }
        self.send()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Chunks of exactly [`EXPORT_CHUNK_BYTES`] but the last, the format in the first only,
    /// the bytes in order.
    #[test]
    fn chunk_writer_sends_fixed_size_chunks_in_order() {
        let (tx, mut rx) = mpsc::channel(16);
        let len = 2 * EXPORT_CHUNK_BYTES + 17;
        let file: Vec<u8> = (0..len).map(|i| (i % 251) as u8).collect();
        let mut out = ChunkWriter::new(tx, Format::Ot);
        for piece in file.chunks(100_000) {
            out.write_all(piece).expect("room in the channel");
        }
        out.finish().expect("room in the channel");
        drop(out);
        let mut chunks = Vec::new();
        while let Some(c) = rx.blocking_recv() {
            chunks.push(c.expect("no error sent"));
        }
        let sizes: Vec<usize> = chunks.iter().map(|c| c.data.len()).collect();
        assert_eq!(sizes, [EXPORT_CHUNK_BYTES, EXPORT_CHUNK_BYTES, 17]);
        let formats: Vec<i32> = chunks.iter().map(|c| c.format).collect();
        let (ot, none) = (pb::MapFormat::Ot as i32, pb::MapFormat::Unspecified as i32);
        assert_eq!(formats, [ot, none, none]);
        let data: Vec<u8> = chunks.iter().flat_map(|c| c.data.iter().copied()).collect();
        assert_eq!(data, file);
    }

    /// An empty file is still one chunk naming the format; a client gone is `BrokenPipe`.
    #[test]
    fn chunk_writer_edges() {
        let (tx, mut rx) = mpsc::channel(1);
        let mut out = ChunkWriter::new(tx, Format::Bt);
        out.finish().expect("room in the channel");
        let first = rx.blocking_recv().expect("a chunk").expect("no error");
        assert_eq!(first.format, pb::MapFormat::Bt as i32);
        assert!(first.data.is_empty());
        drop(rx);
        let e = out
            .write_all(&vec![0; EXPORT_CHUNK_BYTES])
            .expect_err("nobody reads");
        assert_eq!(e.kind(), io::ErrorKind::BrokenPipe);
    }
}
