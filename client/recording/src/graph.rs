//! OctoMap scan graphs (`.graph`, as written by `ScanGraph::writeBinary`).
//!
//! Layout (little-endian, as in OctoMap 1.9's `ScanGraph.cpp`, `Pointcloud.cpp`,
//! `Pose6D.cpp`, `Vector3.cpp` and `Quaternion.cpp`):
//!
//! ```text
//! u32 node_count
//! node_count times:                       ScanNode::readBinary
//!     u32 point_count                     Pointcloud::readBinary
//!     point_count times: i32 3, f64 x, f64 y, f64 z          (Vector3::readBinary)
//!     i32 3, f64 tx, f64 ty, f64 tz       Pose6D: translation (Vector3::readBinary)
//!     i32 4, f64 w, f64 x, f64 y, f64 z   Pose6D: rotation (Quaternion::readBinary)
//!     u32 id
//! u32 edge_count
//! edge_count times: u32 first_id, u32 second_id, pose (as above), f64 weight
//! ```
//!
//! OctoMap stores every value as f32 (`(float) val`); this reader casts the same way. OctoMap
//! ignores the i32 tuple sizes; this reader requires them to be 3 and 4 so that a corrupt
//! file is reported rather than misread. Edges are not read: reading stops after the last
//! node.

use std::fs::File;
use std::io::{self, Read, Write};
use std::iter::FusedIterator;
use std::path::{Path, PathBuf};

use super::stream::Counted;
use super::{Frame, Pose, RecordingError, STREAM_NAME};

/// Bytes of one point: i32 tuple size + 3 f64.
const POINT_BYTES: u64 = 4 + 3 * 8;
/// Bytes of a pose: (i32 + 3 f64) + (i32 + 4 f64).
const POSE_BYTES: u64 = 4 + 3 * 8 + 4 + 4 * 8;
/// Smallest possible node: point count, pose, id.
const MIN_NODE_BYTES: u64 = 4 + POSE_BYTES + 4;
/// Largest number of points reserved up front when the stream length is unknown; the
/// vector grows as points are really read.
const MAX_RESERVE_POINTS: usize = 1 << 16;
/// Points read in one piece (about 112 KiB).
const POINT_BATCH: u32 = 4096;

const AXES: [&str; 3] = ["x", "y", "z"];
const QUAT: [&str; 4] = ["w", "x", "y", "z"];

/// What is being read, for error messages (formatted only on error).
#[derive(Debug, Clone, Copy)]
enum Loc {
    NodeCount,
    PointCount { node: u32 },
    PointSize { node: u32, point: u32 },
    Coord { node: u32, point: u32, axis: usize },
    TransSize { node: u32 },
    Trans { node: u32, axis: usize },
    RotSize { node: u32 },
    Rot { node: u32, comp: usize },
    Id { node: u32 },
}

impl std::fmt::Display for Loc {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let axis = |i: usize| AXES.get(i).copied().unwrap_or("?");
        match *self {
            Loc::NodeCount => write!(f, "the node count"),
            Loc::PointCount { node } => write!(f, "the point count of node {node}"),
            Loc::PointSize { node, point } => write!(f, "node {node} point {point} tuple size"),
            Loc::Coord {
                node,
                point,
                axis: a,
            } => {
                write!(f, "node {node} point {point} {}", axis(a))
            }
            Loc::TransSize { node } => write!(f, "node {node} pose translation tuple size"),
            Loc::Trans { node, axis: a } => write!(f, "node {node} pose translation {}", axis(a)),
            Loc::RotSize { node } => write!(f, "node {node} pose rotation tuple size"),
            Loc::Rot { node, comp } => write!(
                f,
                "node {node} pose rotation {}",
                QUAT.get(comp).copied().unwrap_or("?")
            ),
            Loc::Id { node } => write!(f, "node {node} id"),
        }
    }
}

/// Streaming reader of an OctoMap `.graph` file: an iterator yielding one [`Frame`] per
/// scan node, reading each node's points only when it is requested.
///
/// Each frame's `seq` is the node's stored id, `pose` its pose (f32, as OctoMap reads it) and
/// `points_sensor` its points (f64 in the file, rounded to f32 as OctoMap does). The iterator
/// ends after `node_count` frames or after the first error.
///
/// When the stream length is known ([`GraphReader::open`], or `total_len` in
/// [`GraphReader::with_source`]), every count is checked against the bytes that remain, so a
/// corrupt count is an error before any allocation; otherwise allocations are capped and grow
/// only as data is really read.
#[derive(Debug)]
pub struct GraphReader<R> {
    src: Counted<R>,
    path: PathBuf,
    total_len: Option<u64>,
    node_count: u32,
    nodes_read: u32,
    failed: bool,
    /// The bytes of the batch of points being parsed.
    buf: Vec<u8>,
}

impl GraphReader<File> {
    /// Opens a `.graph` file and reads its node count. Offsets in errors are file offsets.
    ///
    /// # Errors
    /// [`RecordingError::Io`] if the file cannot be opened; [`RecordingError::Truncated`] or
    /// [`RecordingError::BadCount`] if the node count is missing or cannot fit in the file.
    pub fn open(path: &Path) -> Result<Self, RecordingError> {
        let file = File::open(path).map_err(|e| RecordingError::io(path, e))?;
        let len = file
            .metadata()
            .map_err(|e| RecordingError::io(path, e))?
            .len();
        Self::with_source(file, path, Some(len))
    }
}

impl<R: Read> GraphReader<R> {
    /// Reads a graph from an arbitrary stream (named [`STREAM_NAME`] in errors, length
    /// unknown) and reads its node count. Offsets in errors count from the stream start.
    ///
    /// # Errors
    /// As [`GraphReader::with_source`].
    pub fn new(reader: R) -> Result<Self, RecordingError> {
        Self::with_source(reader, STREAM_NAME, None)
    }

    /// Reads a graph from `reader`, naming it `path` in errors. If `total_len` is given it
    /// must be the stream's length in bytes; counts are then checked against it.
    ///
    /// # Errors
    /// [`RecordingError::Truncated`] if the stream is shorter than the node count,
    /// [`RecordingError::BadCount`] if the count cannot fit in `total_len`, or
    /// [`RecordingError::Io`].
    pub fn with_source(
        reader: R,
        path: impl Into<PathBuf>,
        total_len: Option<u64>,
    ) -> Result<Self, RecordingError> {
        let mut r = GraphReader {
            src: Counted::new(reader),
            path: path.into(),
            total_len,
            node_count: 0,
            nodes_read: 0,
            failed: false,
            buf: Vec::new(),
        };
        let count = r.read_u32(Loc::NodeCount)?;
        r.check_fits(0, Loc::NodeCount, count, MIN_NODE_BYTES, 0)?;
        r.node_count = count;
        Ok(r)
    }

    /// The number of scan nodes the header declares.
    #[must_use]
    pub fn node_count(&self) -> u32 {
        self.node_count
    }

    /// Total number of frames: the declared node count.
    #[must_use]
    pub fn len_hint(&self) -> Option<usize> {
        usize::try_from(self.node_count).ok()
    }

    /// Bytes consumed from the stream so far.
    #[must_use]
    pub fn offset(&self) -> u64 {
        self.src.offset()
    }

    /// If the length is known, checks that `count` items of `item_bytes` plus `extra` bytes
    /// fit in what remains of the stream.
    fn check_fits(
        &self,
        field_offset: u64,
        loc: Loc,
        count: u32,
        item_bytes: u64,
        extra: u64,
    ) -> Result<(), RecordingError> {
        let Some(total) = self.total_len else {
            return Ok(());
        };
        let remaining = total.saturating_sub(self.src.offset());
        // u32 * small constant + small constant cannot overflow u64.
        let need = u64::from(count)
            .saturating_mul(item_bytes)
            .saturating_add(extra);
        if need > remaining {
            return Err(RecordingError::BadCount {
                path: self.path.clone(),
                offset: field_offset,
                field: loc.to_string(),
                count: u64::from(count),
                reason: format!("needs at least {need} more bytes but only {remaining} remain"),
            });
        }
        Ok(())
    }

    fn read_bytes<const N: usize>(&mut self, loc: Loc) -> Result<[u8; N], RecordingError> {
        match self.src.array::<N>() {
            Ok(Ok(b)) => Ok(b),
            Ok(Err(_)) => Err(RecordingError::Truncated {
                path: self.path.clone(),
                offset: self.src.offset(),
                field: loc.to_string(),
            }),
            Err(e) => Err(RecordingError::io(&self.path, e)),
        }
    }

    fn read_u32(&mut self, loc: Loc) -> Result<u32, RecordingError> {
        self.read_bytes::<4>(loc).map(u32::from_le_bytes)
    }

    /// Reads an f64 and rounds it to f32, as OctoMap's `(float) val`.
    #[allow(clippy::cast_possible_truncation)]
    fn read_f64_as_f32(&mut self, loc: Loc) -> Result<f32, RecordingError> {
        self.read_bytes::<8>(loc)
            .map(|b| f64::from_le_bytes(b) as f32)
    }

    fn expect_tuple(&mut self, loc: Loc, expected: i32) -> Result<(), RecordingError> {
        let offset = self.src.offset();
        let found = self.read_bytes::<4>(loc).map(i32::from_le_bytes)?;
        if found != expected {
            return Err(RecordingError::BadTupleSize {
                path: self.path.clone(),
                offset,
                field: loc.to_string(),
                expected,
                found,
            });
        }
        Ok(())
    }

    /// Reads the next batch of a node's points (from `*point` on, of `n`) in one piece and
    /// parses it in place: what reading them field by field would give, errors included
    /// (a bad tuple size at its point's offset; a stream that ends inside a point as
    /// truncation of the field it ends in).
    #[allow(clippy::cast_possible_truncation)]
    fn read_points(
        &mut self,
        node: u32,
        point: &mut u32,
        n: u32,
        points: &mut Vec<[f32; 3]>,
    ) -> Result<(), RecordingError> {
        let batch = (n - *point).min(POINT_BATCH);
        let start = self.src.offset();
        self.buf.clear();
        let got = self
            .src
            .read_up_to(u64::from(batch) * POINT_BYTES, &mut self.buf)
            .map_err(|e| RecordingError::io(&self.path, e))?;
        let whole = got / POINT_BYTES as usize;
        let f = |b: &[u8], at: usize| -> f32 {
            let mut a = [0u8; 8];
            if let Some(s) = b.get(at..at + 8) {
                a.copy_from_slice(s);
            }
            f64::from_le_bytes(a) as f32
        };
        let tuple = |b: &[u8]| -> i32 {
            let mut a = [0u8; 4];
            if let Some(s) = b.get(..4) {
                a.copy_from_slice(s);
            }
            i32::from_le_bytes(a)
        };
        let chunks = self.buf.chunks(POINT_BYTES as usize);
        for (i, c) in chunks.enumerate() {
            let p = *point;
            let at = start + i as u64 * POINT_BYTES;
            if c.len() >= 4 && tuple(c) != 3 {
                return Err(RecordingError::BadTupleSize {
                    path: self.path.clone(),
                    offset: at,
                    field: Loc::PointSize { node, point: p }.to_string(),
                    expected: 3,
                    found: tuple(c),
                });
            }
            if i >= whole {
                // The stream ended inside this point.
                let field = if c.len() < 4 {
                    Loc::PointSize { node, point: p }
                } else {
                    Loc::Coord {
                        node,
                        point: p,
                        axis: (c.len() - 4) / 8,
                    }
                };
                return Err(RecordingError::Truncated {
                    path: self.path.clone(),
                    offset: self.src.offset(),
                    field: field.to_string(),
                });
            }
            points.push([f(c, 4), f(c, 12), f(c, 20)]);
            *point += 1;
        }
        if whole < batch as usize {
            // The stream ended on a point boundary.
            return Err(RecordingError::Truncated {
                path: self.path.clone(),
                offset: self.src.offset(),
                field: Loc::PointSize {
                    node,
                    point: *point,
                }
                .to_string(),
            });
        }
        Ok(())
    }

    fn read_node(&mut self, node: u32) -> Result<Frame, RecordingError> {
        let count_offset = self.src.offset();
        let n = self.read_u32(Loc::PointCount { node })?;
        self.check_fits(
            count_offset,
            Loc::PointCount { node },
            n,
            POINT_BYTES,
            POSE_BYTES + 4,
        )?;
        let reserve = usize::try_from(n).map_or(MAX_RESERVE_POINTS, |n| n.min(MAX_RESERVE_POINTS));
        let mut points = Vec::with_capacity(reserve);
        let mut point = 0u32;
        while point < n {
            self.read_points(node, &mut point, n, &mut points)?;
        }
        self.expect_tuple(Loc::TransSize { node }, 3)?;
        let mut t = [0f32; 3];
        for (axis, c) in t.iter_mut().enumerate() {
            *c = self.read_f64_as_f32(Loc::Trans { node, axis })?;
        }
        self.expect_tuple(Loc::RotSize { node }, 4)?;
        let mut q = [0f32; 4];
        for (comp, c) in q.iter_mut().enumerate() {
            *c = self.read_f64_as_f32(Loc::Rot { node, comp })?;
        }
        let id = self.read_u32(Loc::Id { node })?;
        Ok(Frame {
            seq: u64::from(id),
            pose: Pose {
                translation_m: t,
                rotation_wxyz: q,
            },
            points_sensor: points,
        })
    }
}

impl<R: Read> Iterator for GraphReader<R> {
    type Item = Result<Frame, RecordingError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed || self.nodes_read >= self.node_count {
            return None;
        }
        let item = self.read_node(self.nodes_read);
        match item {
            Ok(_) => self.nodes_read = self.nodes_read.saturating_add(1),
            Err(_) => self.failed = true,
        }
        Some(item)
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        if self.failed {
            return (0, Some(0));
        }
        let left = self.node_count.saturating_sub(self.nodes_read);
        (0, usize::try_from(left).ok())
    }
}

impl<R: Read> FusedIterator for GraphReader<R> {}

/// Writes `frames` as an OctoMap `.graph` stream (the layout in the [module docs](self)),
/// with each frame's `seq` as its node id and no edges. Values are written as f64, so
/// [`GraphReader`] reads them back bit-identically.
///
/// Writes many small pieces: pass a buffered writer.
///
/// # Errors
/// `InvalidInput` if there are more than `u32::MAX` frames or points in a frame, or a `seq`
/// exceeds `u32::MAX`; otherwise any error of `w`.
pub fn write_graph<W: Write>(mut w: W, frames: &[Frame]) -> io::Result<()> {
    let too_big = |what: &str| io::Error::new(io::ErrorKind::InvalidInput, what.to_owned());
    let count = u32::try_from(frames.len()).map_err(|_| too_big("more than u32::MAX frames"))?;
    w.write_all(&count.to_le_bytes())?;
    let vector = |w: &mut W, v: &[f32]| -> io::Result<()> {
        let n = i32::try_from(v.len()).map_err(|_| too_big("tuple too long"))?;
        w.write_all(&n.to_le_bytes())?;
        for &c in v {
            w.write_all(&f64::from(c).to_le_bytes())?;
        }
        Ok(())
    };
    for frame in frames {
        let n = u32::try_from(frame.points_sensor.len())
            .map_err(|_| too_big("more than u32::MAX points in a frame"))?;
        w.write_all(&n.to_le_bytes())?;
        for p in &frame.points_sensor {
            vector(&mut w, p)?;
        }
        vector(&mut w, &frame.pose.translation_m)?;
        vector(&mut w, &frame.pose.rotation_wxyz)?;
        let id = u32::try_from(frame.seq).map_err(|_| too_big("seq exceeds u32::MAX"))?;
        w.write_all(&id.to_le_bytes())?;
    }
    w.write_all(&0u32.to_le_bytes())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn sample() -> Vec<Frame> {
        vec![
            Frame {
                seq: 0,
                pose: Pose::IDENTITY,
                points_sensor: vec![[1.0, 2.0, 3.0], [-4.5, 0.25, 1e-3]],
            },
            Frame {
                seq: 1,
                pose: Pose {
                    translation_m: [1.0, 0.0, -0.5],
                    rotation_wxyz: [0.0, 0.0, 0.0, 1.0],
                },
                points_sensor: vec![],
            },
        ]
    }

    #[test]
    fn round_trip() {
        let mut bytes = Vec::new();
        write_graph(&mut bytes, &sample()).unwrap();
        // 4 + node0 (4 + 2*28 + 64 + 4) + node1 (4 + 64 + 4) + 4 edges
        assert_eq!(bytes.len(), 4 + 128 + 72 + 4);
        let r = GraphReader::new(bytes.as_slice()).unwrap();
        assert_eq!(r.len_hint(), Some(2));
        let frames: Vec<Frame> = r.collect::<Result<_, _>>().unwrap();
        assert_eq!(frames, sample());
    }

    #[test]
    fn huge_counts_with_known_length_are_rejected_before_allocating() {
        let bytes = u32::MAX.to_le_bytes();
        let err = GraphReader::with_source(&bytes[..], "g.graph", Some(4)).unwrap_err();
        assert!(
            matches!(err, RecordingError::BadCount { offset: 0, .. }),
            "{err}"
        );

        let mut bytes = 1u32.to_le_bytes().to_vec();
        bytes.extend_from_slice(&u32::MAX.to_le_bytes());
        bytes.extend_from_slice(&[0; 68]);
        let len = bytes.len() as u64;
        let mut r = GraphReader::with_source(bytes.as_slice(), "g.graph", Some(len)).unwrap();
        let err = r.next().unwrap().unwrap_err();
        assert!(
            matches!(err, RecordingError::BadCount { offset: 4, .. }),
            "{err}"
        );
        assert!(err.to_string().contains("byte offset 4"), "{err}");
        assert!(r.next().is_none(), "fused after an error");
    }

    #[test]
    fn huge_point_count_on_stream_is_truncation() {
        let mut bytes = 1u32.to_le_bytes().to_vec();
        bytes.extend_from_slice(&u32::MAX.to_le_bytes());
        let err = GraphReader::new(bytes.as_slice())
            .unwrap()
            .next()
            .unwrap()
            .unwrap_err();
        assert!(
            matches!(err, RecordingError::Truncated { offset: 8, .. }),
            "{err}"
        );
        assert!(
            err.to_string().contains("node 0 point 0 tuple size"),
            "{err}"
        );
    }
}
