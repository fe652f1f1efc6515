//! The write-ahead log's on-disk format: segment headers and records (frames, boxes
//! cleared).
//!
//! A segment file `wal-<V>.log` (V: the map version it starts after, 20 digits) is a
//! 16-byte header followed by records, all little-endian:
//!
//! ```text
//! header   0  [u8; 8]  magic "CNPYWAL1" (the 1 is the segment format version)
//!          8  u64      V: the map version before the first record
//! record   0  u32      payload length n (bytes)
//!          4  u32      CRC-32 (IEEE) of the payload
//!          8  [u8; n]  payload
//! payload  0  u8       payload format version (1)
//!          1  u8       pose kind: 1 world-frame points + origin, 2 sensor-frame points + pose
//!          2  u8       1 if a max range is given, else 0
//!          3  u8       0 (reserved)
//!          4  u64      the map version after applying this frame
//!         12  u64      the frame's sequence number
//!         20  f64      max range, metres (0 when none)
//!         28  u32      sensor id length s (bytes, UTF-8)
//!         32  u32      point count m
//!         36  [f32; 3] origin (kind 1), or [f32; 3] translation + [f32; 4] rotation w, x, y, z
//!                      (kind 2)
//!          .  [u8; s]  sensor id
//!          .  [f32; 3 * m] points, metres, in the frame the kind names
//! ```
//!
//! Payload format 2 adds a record kind, a box cleared ([`ClearRecord`]; byte 1 is the
//! record kind, and kinds 1 and 2 are frames laid out as in format 1):
//!
//! ```text
//! payload  0  u8       payload format version (2)
//!          1  u8       record kind 3: a box cleared
//!          2  u8       mode: 1 free, 2 unknown
//!          3  u8       0 (reserved)
//!          4  u64      the map version after applying this clear
//!         12  [f64; 3] the box's min corner x, y, z, world metres
//!         36  [f64; 3] its max corner
//! ```
//!
//! Payload format 3 adds a frame's idempotency key ([`FrameKey`], SPEC §8.4). A frame in
//! format 3 is laid out as in format 1, with byte 3 set to 1 and the key after the pose:
//!
//! ```text
//! payload  3  u8       1: an idempotency key follows the pose
//!          .  [u8; 16] the key's ingest session
//!          .  u64      the key's sequence within the session
//! ```
//!
//! Each record is written in the oldest format that holds it: frames without a key in
//! format 1, so a log without clears or keys stays readable by builds that know only format
//! 1, and one with a clear or a key is refused by them as a newer format
//! ([`newer_format`]), never taken for a torn tail.
//!
//! A record holds exactly what the service applied (the effective max range included), so
//! replaying it gives a bit-identical map.

use crate::map::{ClearMode, Scan, ScanPose};

/// Segment magic; the trailing digit is the segment format version.
pub const SEGMENT_MAGIC: &[u8; 8] = b"CNPYWAL1";
/// Bytes of a segment header.
pub const SEGMENT_HEADER_BYTES: usize = 16;
/// Bytes before a record's payload (length, CRC).
pub const RECORD_HEADER_BYTES: usize = 8;
/// The newest payload format this build reads (and writes, for frames with a key).
pub const PAYLOAD_VERSION: u8 = 3;
/// The payload format frames without a key are written in.
pub const FRAME_PAYLOAD_VERSION: u8 = 1;
/// The payload format of frames with an idempotency key.
pub const KEYED_FRAME_PAYLOAD_VERSION: u8 = 3;
/// Bytes of an idempotency key in a record.
const KEY_BYTES: usize = 24;
/// Offset of the map version inside a record (record header + payload offset 4).
const VERSION_AT: usize = RECORD_HEADER_BYTES + 4;
/// Payload bytes before the pose.
const FIXED_BYTES: usize = 36;
/// Payload bytes of a clear.
const CLEAR_BYTES: usize = 60;

const KIND_WORLD: u8 = 1;
const KIND_SENSOR: u8 = 2;
const KIND_CLEAR: u8 = 3;
const MODE_FREE: u8 = 1;
const MODE_UNKNOWN: u8 = 2;

/// Why bytes are not a whole, valid segment header or record.
#[non_exhaustive]
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RecordError {
    #[error("{0} bytes, shorter than the {SEGMENT_HEADER_BYTES}-byte header")]
    ShortSegmentHeader(usize),
    #[error("bad magic {:?}", String::from_utf8_lossy(.0))]
    BadMagic([u8; 8]),
    #[error("{0} bytes left, shorter than a record header")]
    ShortRecordHeader(usize),
    #[error("the record claims {claimed} payload bytes but only {left} are left")]
    Truncated { claimed: usize, left: usize },
    #[error("checksum mismatch (stored {stored:#010x}, computed {computed:#010x})")]
    Checksum { stored: u32, computed: u32 },
    #[error("payload of {0} bytes is too short")]
    ShortPayload(usize),
    #[error("unknown payload version {0}")]
    UnknownVersion(u8),
    #[error("unknown record kind {0}")]
    UnknownPoseKind(u8),
    #[error("unknown clear mode {0}")]
    UnknownClearMode(u8),
    #[error("bad flag bytes")]
    BadFlags,
    #[error("payload of {actual} bytes, but its fields describe {described}")]
    LengthMismatch { actual: usize, described: u64 },
    #[error("sensor id is not UTF-8: {0}")]
    SensorId(std::str::Utf8Error),
}

/// One logged change: a frame, or a box cleared.
#[derive(Debug, Clone, PartialEq)]
pub enum Record {
    Frame(FrameRecord),
    Clear(ClearRecord),
}

impl Record {
    /// [`FrameRecord::encode`] or [`ClearRecord::encode`].
    pub fn encode(&self) -> Vec<u8> {
        match self {
            Record::Frame(f) => f.encode(),
            Record::Clear(c) => c.encode(),
        }
    }
}

/// A box cleared ([`crate::map::clear`]), as logged: the validated box and the mode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClearRecord {
    pub min_m: [f64; 3],
    pub max_m: [f64; 3],
    pub mode: ClearMode,
}

impl ClearRecord {
    /// The whole record with map version 0 and no checksum yet ([`seal`] fills both in).
    pub fn encode(&self) -> Vec<u8> {
        let mut b = Vec::with_capacity(RECORD_HEADER_BYTES + CLEAR_BYTES);
        b.extend_from_slice(&(CLEAR_BYTES as u32).to_le_bytes());
        b.extend_from_slice(&0u32.to_le_bytes());
        b.push(2);
        b.push(KIND_CLEAR);
        b.push(match self.mode {
            ClearMode::Free => MODE_FREE,
            ClearMode::Unknown => MODE_UNKNOWN,
        });
        b.push(0);
        b.extend_from_slice(&0u64.to_le_bytes());
        for v in self.min_m.iter().chain(&self.max_m) {
            b.extend_from_slice(&v.to_le_bytes());
        }
        debug_assert_eq!(b.len(), RECORD_HEADER_BYTES + CLEAR_BYTES);
        b
    }

    /// The clear of a whole payload of format 2 and kind 3 (checksum already checked).
    fn decode(payload: &[u8]) -> Result<ClearRecord, RecordError> {
        if payload.len() != CLEAR_BYTES {
            return Err(RecordError::LengthMismatch {
                actual: payload.len(),
                described: CLEAR_BYTES as u64,
            });
        }
        let mode = match payload[2] {
            MODE_FREE => ClearMode::Free,
            MODE_UNKNOWN => ClearMode::Unknown,
            other => return Err(RecordError::UnknownClearMode(other)),
        };
        if payload[3] != 0 {
            return Err(RecordError::BadFlags);
        }
        let f = |i: usize| f64::from_bits(u64_at(payload, 12 + 8 * i));
        Ok(ClearRecord {
            min_m: [f(0), f(1), f(2)],
            max_m: [f(3), f(4), f(5)],
            mode,
        })
    }
}

/// A frame's idempotency key (SPEC §8.4): the client's ingest session and the frame's
/// number in it. Two frames with the same key are one frame sent twice.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct FrameKey {
    /// Random bytes the client made for its ingest session.
    pub session: [u8; 16],
    /// The frame's number within the session.
    pub sequence: u64,
}

impl std::fmt::Display for FrameKey {
    /// `<32 hex digits of the session>-<sequence>`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        for b in self.session {
            write!(f, "{b:02x}")?;
        }
        write!(f, "-{}", self.sequence)
    }
}

/// One accepted frame, as logged: enough to apply it again exactly.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameRecord {
    /// A label: never a key.
    pub sensor_id: String,
    /// A label, echoed in the acknowledgement.
    pub sequence: u64,
    /// The frame's idempotency key, when its client gave one.
    pub key: Option<FrameKey>,
    /// The scan as applied: its max range is the effective one (the server's default
    /// filled in).
    pub scan: Scan,
}

impl FrameRecord {
    /// The whole record (header and payload) with map version 0 and no checksum yet: the
    /// expensive part, done before taking any lock. [`seal`] fills both in.
    pub fn encode(&self) -> Vec<u8> {
        let pose_len = pose_bytes(self.pose_kind());
        let key_len = if self.key.is_some() { KEY_BYTES } else { 0 };
        let scan = &self.scan;
        let n = FIXED_BYTES + pose_len + key_len + self.sensor_id.len() + 12 * scan.points.len();
        let mut b = Vec::with_capacity(RECORD_HEADER_BYTES + n);
        b.extend_from_slice(&(n as u32).to_le_bytes());
        b.extend_from_slice(&0u32.to_le_bytes());
        b.push(if self.key.is_some() {
            KEYED_FRAME_PAYLOAD_VERSION
        } else {
            FRAME_PAYLOAD_VERSION
        });
        b.push(self.pose_kind());
        b.push(u8::from(scan.max_range_m.is_some()));
        b.push(u8::from(self.key.is_some()));
        b.extend_from_slice(&0u64.to_le_bytes());
        b.extend_from_slice(&self.sequence.to_le_bytes());
        b.extend_from_slice(&scan.max_range_m.unwrap_or(0.0).to_le_bytes());
        b.extend_from_slice(&(self.sensor_id.len() as u32).to_le_bytes());
        b.extend_from_slice(&(scan.points.len() as u32).to_le_bytes());
        let pose: Vec<f32> = match scan.pose {
            ScanPose::World { origin_m } => origin_m.to_vec(),
            ScanPose::Sensor {
                translation_m,
                rotation_wxyz,
            } => translation_m
                .iter()
                .chain(&rotation_wxyz)
                .copied()
                .collect(),
        };
        for v in pose {
            b.extend_from_slice(&v.to_le_bytes());
        }
        if let Some(key) = &self.key {
            b.extend_from_slice(&key.session);
            b.extend_from_slice(&key.sequence.to_le_bytes());
        }
        b.extend_from_slice(self.sensor_id.as_bytes());
        for p in &scan.points {
            for c in p {
                b.extend_from_slice(&c.to_le_bytes());
            }
        }
        debug_assert_eq!(b.len(), RECORD_HEADER_BYTES + n);
        b
    }

    fn pose_kind(&self) -> u8 {
        match self.scan.pose {
            ScanPose::World { .. } => KIND_WORLD,
            ScanPose::Sensor { .. } => KIND_SENSOR,
        }
    }
}

/// Writes the map version into a record from [`FrameRecord::encode`] or
/// [`ClearRecord::encode`] and checksums it.
pub fn seal(record: &mut [u8], map_version: u64) {
    record[VERSION_AT..VERSION_AT + 8].copy_from_slice(&map_version.to_le_bytes());
    let crc = crc32fast::hash(&record[RECORD_HEADER_BYTES..]);
    record[4..8].copy_from_slice(&crc.to_le_bytes());
}

/// A segment header for a segment starting after `start_version`.
pub fn segment_header(start_version: u64) -> [u8; SEGMENT_HEADER_BYTES] {
    let mut h = [0u8; SEGMENT_HEADER_BYTES];
    h[..8].copy_from_slice(SEGMENT_MAGIC);
    h[8..].copy_from_slice(&start_version.to_le_bytes());
    h
}

/// The start version of a segment's header, or why the header is not one.
pub fn parse_segment_header(bytes: &[u8]) -> Result<u64, RecordError> {
    let Some(magic) = bytes.get(..8) else {
        return Err(RecordError::ShortSegmentHeader(bytes.len()));
    };
    if bytes.len() < SEGMENT_HEADER_BYTES {
        return Err(RecordError::ShortSegmentHeader(bytes.len()));
    }
    if magic != SEGMENT_MAGIC {
        let mut m = [0u8; 8];
        m.copy_from_slice(magic);
        return Err(RecordError::BadMagic(m));
    }
    Ok(u64_at(bytes, 8))
}

fn pose_bytes(kind: u8) -> usize {
    if kind == KIND_WORLD {
        12
    } else {
        28
    }
}

fn u32_at(b: &[u8], at: usize) -> u32 {
    let mut a = [0u8; 4];
    a.copy_from_slice(&b[at..at + 4]);
    u32::from_le_bytes(a)
}

fn u64_at(b: &[u8], at: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    u64::from_le_bytes(a)
}

fn f32_at(b: &[u8], at: usize) -> f32 {
    f32::from_bits(u32_at(b, at))
}

/// A decoded record: the change, the map version after it, its total length in bytes.
#[derive(Debug, Clone, PartialEq)]
pub struct Decoded {
    pub record: Record,
    pub map_version: u64,
    pub len: usize,
}

/// Decodes the record at the start of `bytes`; `Err` says why it is not a whole, valid
/// record (too short, a bad checksum, a malformed payload).
pub fn decode(bytes: &[u8]) -> Result<Decoded, RecordError> {
    if bytes.len() < RECORD_HEADER_BYTES {
        return Err(RecordError::ShortRecordHeader(bytes.len()));
    }
    let n = u32_at(bytes, 0) as usize;
    let Some(payload) = bytes.get(RECORD_HEADER_BYTES..RECORD_HEADER_BYTES + n) else {
        return Err(RecordError::Truncated {
            claimed: n,
            left: bytes.len() - RECORD_HEADER_BYTES,
        });
    };
    // Cheap structural checks first, so that scanning for a valid record past a bad one
    // rarely computes a checksum.
    let p = shape(payload)?;
    let stored = u32_at(bytes, 4);
    let computed = crc32fast::hash(payload);
    if stored != computed {
        return Err(RecordError::Checksum { stored, computed });
    }
    let map_version = u64_at(payload, 4);
    let len = RECORD_HEADER_BYTES + n;
    let Some((kind, has_range, has_key, s, m)) = p else {
        return Ok(Decoded {
            record: Record::Clear(ClearRecord::decode(payload)?),
            map_version,
            len,
        });
    };
    let pose_at = FIXED_BYTES;
    let f = |i: usize| f32_at(payload, pose_at + 4 * i);
    let pose = if kind == KIND_WORLD {
        ScanPose::World {
            origin_m: [f(0), f(1), f(2)],
        }
    } else {
        ScanPose::Sensor {
            translation_m: [f(0), f(1), f(2)],
            rotation_wxyz: [f(3), f(4), f(5), f(6)],
        }
    };
    let key_at = pose_at + pose_bytes(kind);
    let key = has_key.then(|| {
        let mut session = [0u8; 16];
        session.copy_from_slice(&payload[key_at..key_at + 16]);
        FrameKey {
            session,
            sequence: u64_at(payload, key_at + 16),
        }
    });
    let id_at = key_at + if has_key { KEY_BYTES } else { 0 };
    let sensor_id = std::str::from_utf8(&payload[id_at..id_at + s])
        .map_err(RecordError::SensorId)?
        .to_owned();
    let points_at = id_at + s;
    let points = (0..m)
        .map(|i| {
            let at = points_at + 12 * i;
            [
                f32_at(payload, at),
                f32_at(payload, at + 4),
                f32_at(payload, at + 8),
            ]
        })
        .collect();
    let range = f64::from_bits(u64_at(payload, 20));
    Ok(Decoded {
        record: Record::Frame(FrameRecord {
            sensor_id,
            sequence: u64_at(payload, 12),
            key,
            scan: Scan {
                points,
                pose,
                max_range_m: has_range.then_some(range),
            },
        }),
        map_version,
        len,
    })
}

/// The payload format of the record at the start of `bytes` when it is whole, its
/// checksum is valid and its format is newer than [`PAYLOAD_VERSION`]: a record this build
/// cannot read but must not mistake for a torn one.
pub fn newer_format(bytes: &[u8]) -> Option<u8> {
    let n = u32_at(bytes.get(..RECORD_HEADER_BYTES)?, 0) as usize;
    let payload = bytes.get(RECORD_HEADER_BYTES..RECORD_HEADER_BYTES + n)?;
    let version = *payload.first()?;
    (version > PAYLOAD_VERSION && u32_at(bytes, 4) == crc32fast::hash(payload)).then_some(version)
}

/// A frame payload's kind, max-range flag, key flag, sensor id length and point count, if
/// its fixed fields are consistent with its length; `None` for a clear of the right length.
type Shape = Option<(u8, bool, bool, usize, usize)>;

fn shape(payload: &[u8]) -> Result<Shape, RecordError> {
    if payload.len() < FIXED_BYTES {
        return Err(RecordError::ShortPayload(payload.len()));
    }
    let version = payload[0];
    if !(FRAME_PAYLOAD_VERSION..=PAYLOAD_VERSION).contains(&version) {
        return Err(RecordError::UnknownVersion(version));
    }
    let kind = payload[1];
    if version >= 2 && kind == KIND_CLEAR {
        if payload.len() != CLEAR_BYTES {
            return Err(RecordError::LengthMismatch {
                actual: payload.len(),
                described: CLEAR_BYTES as u64,
            });
        }
        return Ok(None);
    }
    if kind != KIND_WORLD && kind != KIND_SENSOR {
        return Err(RecordError::UnknownPoseKind(kind));
    }
    // Only format 3 has keys, and a frame is in format 3 only with one.
    let has_key = version == KEYED_FRAME_PAYLOAD_VERSION;
    if payload[2] > 1 || payload[3] != u8::from(has_key) {
        return Err(RecordError::BadFlags);
    }
    let s = u32_at(payload, 28) as usize;
    let m = u32_at(payload, 32) as usize;
    let key_len = if has_key { KEY_BYTES } else { 0 };
    let described = (FIXED_BYTES + pose_bytes(kind) + key_len + s) as u64 + 12 * m as u64;
    if described != payload.len() as u64 {
        return Err(RecordError::LengthMismatch {
            actual: payload.len(),
            described,
        });
    }
    Ok(Some((kind, payload[2] == 1, has_key, s, m)))
}

/// Whether any valid record starts in `bytes` at an offset after 0 (used to tell a torn
/// tail, after which nothing valid follows, from corruption in the middle of a log).
pub fn valid_record_after(bytes: &[u8]) -> Option<usize> {
    (1..bytes.len()).find(|&at| decode(&bytes[at..]).is_ok())
}

#[cfg(test)]
pub(crate) mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    pub(crate) fn sample(i: u64) -> FrameRecord {
        let points = (0..(5 + i))
            .map(|k| [k as f32 * 0.3, 2.0 - k as f32, 1.5])
            .collect();
        let scan = if i.is_multiple_of(2) {
            Scan::world(points, [0.5, -1.0, 0.25 * i as f32])
        } else {
            Scan::sensor(points, [1.0, 2.0, 3.0], [0.5, 0.5, 0.5, 0.5])
        };
        FrameRecord {
            sensor_id: format!("lidar-{i}"),
            sequence: 100 + i,
            // Every other sample has a key (payload format 3).
            key: (i % 4 >= 2).then(|| FrameKey {
                session: [i as u8 ^ 0xa5; 16],
                sequence: 7 * i,
            }),
            scan: scan.with_max_range_m((i.is_multiple_of(3)).then_some(12.5)),
        }
    }

    /// A frame with a key is written in format 3 with its key, one without in format 1;
    /// a format-3 frame whose key flag is off, or a format-1 frame with it on, is refused.
    #[test]
    fn keys_are_kept_in_format_3_only() {
        for i in 0..8 {
            let f = sample(i);
            let mut b = f.encode();
            seal(&mut b, i);
            let want = if f.key.is_some() { 3 } else { 1 };
            assert_eq!(b[RECORD_HEADER_BYTES], want, "sample {i}");
            assert_eq!(decode(&b).unwrap().record, Record::Frame(f.clone()));
            let mut flipped = b.clone();
            flipped[RECORD_HEADER_BYTES + 3] ^= 1;
            seal(&mut flipped, i);
            assert_eq!(decode(&flipped), Err(RecordError::BadFlags), "sample {i}");
        }
        let key = FrameKey {
            session: [0xab; 16],
            sequence: 42,
        };
        assert_eq!(key.to_string(), format!("{}-42", "ab".repeat(16)));
    }

    #[test]
    fn a_record_round_trips() {
        for i in 0..6 {
            let f = sample(i);
            let mut b = f.encode();
            seal(&mut b, 40 + i);
            let d = decode(&b).unwrap();
            assert_eq!(d.record, Record::Frame(f));
            assert_eq!(d.map_version, 40 + i);
            assert_eq!(d.len, b.len());
        }
    }

    #[test]
    fn every_bit_flip_is_detected() {
        let mut b = sample(3).encode();
        seal(&mut b, 7);
        for bit in 0..b.len() * 8 {
            let mut c = b.clone();
            c[bit / 8] ^= 1 << (bit % 8);
            assert!(decode(&c).is_err(), "flip of bit {bit} went unnoticed");
        }
    }

    #[test]
    fn a_newer_format_is_recognised_not_taken_for_damage() {
        let mut b = sample(2).encode();
        seal(&mut b, 5);
        assert_eq!(newer_format(&b), None);
        b[RECORD_HEADER_BYTES] = PAYLOAD_VERSION + 1;
        let crc = crc32fast::hash(&b[RECORD_HEADER_BYTES..]);
        b[4..8].copy_from_slice(&crc.to_le_bytes());
        assert!(decode(&b).is_err());
        assert_eq!(newer_format(&b), Some(PAYLOAD_VERSION + 1));
        // A damaged newer record is damage, not a newer format.
        let last = b.len() - 1;
        b[last] ^= 1;
        assert_eq!(newer_format(&b), None);
        assert_eq!(newer_format(&b[..3]), None);
    }

    pub(crate) fn clear_sample(i: u64) -> ClearRecord {
        ClearRecord {
            min_m: [-1.25, 0.5 * i as f64, -0.05],
            max_m: [2.0, 0.5 * i as f64 + 3.0, 1.5],
            mode: if i.is_multiple_of(2) {
                ClearMode::Free
            } else {
                ClearMode::Unknown
            },
        }
    }

    /// A clear round-trips in payload format 2; frames are still written in format 1, and
    /// a frame in format 2 (kind byte 1 or 2) reads as the same frame.
    #[test]
    fn a_clear_round_trips_and_frames_keep_format_1() {
        for i in 0..4 {
            let c = clear_sample(i);
            let mut b = Record::Clear(c).encode();
            seal(&mut b, 9 + i);
            assert_eq!(b[RECORD_HEADER_BYTES], 2);
            let d = decode(&b).unwrap();
            assert_eq!(d.record, Record::Clear(c));
            assert_eq!((d.map_version, d.len), (9 + i, b.len()));
            assert_eq!(newer_format(&b), None);
        }
        let f = sample(1);
        assert!(f.key.is_none());
        let mut b = f.encode();
        assert_eq!(b[RECORD_HEADER_BYTES], FRAME_PAYLOAD_VERSION);
        b[RECORD_HEADER_BYTES] = 2;
        seal(&mut b, 4);
        assert_eq!(decode(&b).unwrap().record, Record::Frame(f));
        // A clear in format 1 does not exist.
        let mut c = Record::Clear(clear_sample(0)).encode();
        c[RECORD_HEADER_BYTES] = 1;
        seal(&mut c, 1);
        assert_eq!(decode(&c), Err(RecordError::UnknownPoseKind(KIND_CLEAR)));
        // An unknown mode is named.
        let mut c = Record::Clear(clear_sample(0)).encode();
        c[RECORD_HEADER_BYTES + 2] = 7;
        seal(&mut c, 1);
        assert_eq!(decode(&c), Err(RecordError::UnknownClearMode(7)));
    }

    #[test]
    fn every_bit_flip_and_truncation_of_a_clear_is_detected() {
        let mut b = Record::Clear(clear_sample(1)).encode();
        seal(&mut b, 3);
        for bit in 0..b.len() * 8 {
            let mut c = b.clone();
            c[bit / 8] ^= 1 << (bit % 8);
            assert!(decode(&c).is_err(), "flip of bit {bit} went unnoticed");
        }
        for n in 0..b.len() {
            assert!(decode(&b[..n]).is_err(), "prefix of {n} bytes accepted");
        }
    }

    #[test]
    fn every_truncation_is_detected() {
        let mut b = sample(1).encode();
        seal(&mut b, 1);
        for n in 0..b.len() {
            assert!(decode(&b[..n]).is_err(), "prefix of {n} bytes accepted");
        }
    }
}
