//! Write-ahead log segments: creating one, scanning one for its valid records (a torn tail
//! is cut, damage before it is an error naming the byte offset), and replaying it.

use std::fs::{self, File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use super::files::{parse_segment_name, segment_name, sync_dir};
use super::record::{self, FrameKey, Record, RecordError, SEGMENT_HEADER_BYTES};
use super::{io_err, StoreError};
use crate::map::{OccupancyMap, ScanWalker};

pub(super) fn create_segment(dir: &Path, start: u64) -> Result<(File, PathBuf), StoreError> {
    let path = dir.join(segment_name(start));
    let mut file = OpenOptions::new()
        .create(true)
        .truncate(true)
        .write(true)
        .open(&path)
        .map_err(io_err(&path))?;
    file.write_all(&record::segment_header(start))
        .and_then(|()| file.sync_all())
        .map_err(io_err(&path))?;
    sync_dir(dir)?;
    let file = OpenOptions::new()
        .append(true)
        .open(&path)
        .map_err(io_err(&path))?;
    Ok((file, path))
}

/// What replaying one segment did.
#[derive(Debug)]
pub(super) struct Replayed {
    pub(super) start: u64,
    pub(super) applied: u64,
    /// Bytes of the segment that hold valid records (the file is cut to this).
    pub(super) valid_len: u64,
}

/// Replays a segment's records after `version` into `map`. Only the `last` segment may end
/// in a torn record, which is cut off (the file truncated) and reported.
pub(super) fn replay_segment(
    path: &Path,
    last: bool,
    map: &mut OccupancyMap,
    version: &mut u64,
    frames: &mut u64,
    keys: &mut Vec<(FrameKey, u64)>,
) -> Result<Replayed, StoreError> {
    let bytes = fs::read(path).map_err(io_err(path))?;
    let scan = scan_segment(path, &bytes, last)?;
    if scan.start > *version {
        return Err(StoreError::Gap {
            path: path.to_owned(),
            start: scan.start,
            reached: *version,
        });
    }
    let mut applied = 0;
    let mut walker = ScanWalker::best();
    for (offset, d) in scan.records {
        if d.map_version <= *version {
            // Superseded by the snapshot (a segment left by a crash before its deletion).
            continue;
        }
        if d.map_version != *version + 1 {
            return Err(StoreError::OutOfOrder {
                path: path.to_owned(),
                offset,
                found: d.map_version,
                expected: *version + 1,
            });
        }
        let replay = |source| StoreError::Replay {
            path: path.to_owned(),
            offset,
            source,
        };
        match &d.record {
            Record::Frame(frame) => {
                let update = walker
                    .compute(map.grid(), &frame.scan, &mut || {})
                    .map_err(replay)?;
                map.apply_update(&update).map_err(replay)?;
                walker.recycle(update);
                *frames += 1;
                if let Some(key) = frame.key {
                    keys.push((key, d.map_version));
                }
            }
            Record::Clear(c) => {
                map.clear_box(c.min_m, c.max_m, c.mode).map_err(replay)?;
            }
        }
        *version += 1;
        applied += 1;
    }
    if let Some((offset, reason)) = scan.torn {
        tracing::warn!(
            path = %path.display(),
            offset,
            reason = %reason,
            "torn record at the end of the write-ahead log: cut off, not applied"
        );
        let f = OpenOptions::new()
            .write(true)
            .open(path)
            .map_err(io_err(path))?;
        let cut = if offset < SEGMENT_HEADER_BYTES as u64 {
            // A torn header: write it again.
            f.set_len(0)
                .and_then(|()| (&f).write_all(&record::segment_header(scan.start)))
                .map_err(io_err(path))?;
            SEGMENT_HEADER_BYTES as u64
        } else {
            f.set_len(offset).map_err(io_err(path))?;
            offset
        };
        f.sync_all().map_err(io_err(path))?;
        return Ok(Replayed {
            start: scan.start,
            applied,
            valid_len: cut,
        });
    }
    Ok(Replayed {
        start: scan.start,
        applied,
        valid_len: bytes.len() as u64,
    })
}

/// A segment's valid records and, if it ends in one, where its torn tail starts and why.
#[derive(Debug)]
pub(super) struct SegmentScan {
    pub(super) start: u64,
    pub(super) records: Vec<(u64, record::Decoded)>,
    pub(super) torn: Option<(u64, RecordError)>,
}

/// Reads a segment's records. A bad record followed by a valid one is
/// [`StoreError::Corrupt`]; one followed by nothing valid is a torn tail (an error unless
/// `last`).
pub(super) fn scan_segment(
    path: &Path,
    bytes: &[u8],
    last: bool,
) -> Result<SegmentScan, StoreError> {
    let start = match record::parse_segment_header(bytes) {
        Ok(s) => s,
        // A crash while the header was written: the name holds the start.
        Err(reason) if last && bytes.len() < SEGMENT_HEADER_BYTES => {
            let start = path
                .file_name()
                .and_then(|n| n.to_str())
                .and_then(parse_segment_name)
                .ok_or_else(|| StoreError::BadHeader {
                    path: path.to_owned(),
                    reason: reason.clone(),
                })?;
            return Ok(SegmentScan {
                start,
                records: Vec::new(),
                torn: Some((0, reason)),
            });
        }
        Err(reason) => {
            return Err(StoreError::BadHeader {
                path: path.to_owned(),
                reason,
            })
        }
    };
    let mut records = Vec::new();
    let mut at = SEGMENT_HEADER_BYTES;
    while at < bytes.len() {
        match record::decode(&bytes[at..]) {
            Ok(d) => {
                let len = d.len;
                records.push((at as u64, d));
                at += len;
            }
            Err(reason) => {
                if let Some(version) = record::newer_format(&bytes[at..]) {
                    return Err(StoreError::NewerFormat {
                        path: path.to_owned(),
                        offset: at as u64,
                        version,
                        supported: record::PAYLOAD_VERSION,
                    });
                }
                if let Some(next) = record::valid_record_after(&bytes[at..]) {
                    return Err(StoreError::Corrupt {
                        path: path.to_owned(),
                        offset: at as u64,
                        next: (at + next) as u64,
                        reason,
                    });
                }
                if !last {
                    return Err(StoreError::BadRecordInOlderSegment {
                        path: path.to_owned(),
                        offset: at as u64,
                        reason,
                    });
                }
                return Ok(SegmentScan {
                    start,
                    records,
                    torn: Some((at as u64, reason)),
                });
            }
        }
    }
    Ok(SegmentScan {
        start,
        records,
        torn: None,
    })
}
