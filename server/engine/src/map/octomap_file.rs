//! OctoMap's `.ot` (full log-odds) and `.bt` (max-likelihood) files, byte for byte
//! ([file formats](crate::map#file-formats)). Readers take `impl Read`, writers `impl Write`.
//!
//! `.ot` body: pre-order over every node, each as its f32 little-endian log-odds and a
//! one-byte child mask (bit i: child i exists). `.bt` body: pre-order over the nodes that
//! have children, each as two bytes holding two bits per child (00 absent, 01 free leaf,
//! 10 occupied leaf, 11 has children; child i in bits 2(i mod 4) and 2(i mod 4)+1 of byte
//! i/4).

use std::io::{self, BufRead, BufReader, Read, Write};
use std::ops::ControlFlow;

use super::canon::{
    cutoff_from, ot_record, BrickCanon, CanonNode, CanonVisit, KeptOt, PutOff, Spliced,
};
use super::key::child_offset;
use super::key::{half_span, Key, OCTOMAP_DEPTH};
use super::tree::{Brick, Octree, Slot};
use super::{MapSurvey, OccupancyMap, SensorModel};

pub(crate) const OT_MAGIC: &str = "# Octomap OcTree file";
pub(crate) const BT_MAGIC: &str = "# Octomap OcTree binary file";
const COMMENT: &str = "# (feel free to add / change comments, but leave the first line as it is!)";
/// The longest header Canopy reads before calling the file corrupt.
const MAX_HEADER_BYTES: u64 = 64 * 1024;

/// A file that could not be read or written. Offsets count bytes from the start of the
/// stream.
#[derive(Debug, thiserror::Error)]
pub enum FileError {
    #[error("I/O error at byte {offset}: {source}")]
    Io {
        offset: u64,
        #[source]
        source: io::Error,
    },
    #[error("not an OctoMap {expected} file: the first line must start with {magic:?}")]
    BadMagic {
        expected: &'static str,
        magic: &'static str,
    },
    #[error("bad header at byte {offset}: {reason}")]
    BadHeader { offset: u64, reason: String },
    #[error("tree type {0:?} is not supported (only OcTree)")]
    UnsupportedId(String),
    #[error("file truncated at byte {offset} while reading {what}")]
    Truncated { offset: u64, what: &'static str },
    #[error("corrupt node at byte {offset}: {reason}")]
    Corrupt { offset: u64, reason: String },
    #[error("header says {header} nodes but the data holds {read}")]
    SizeMismatch { header: u64, read: u64 },
    #[error(
        "the map is {depth} levels deep (it grew past OctoMap's 16-level cube); \
         .bt/.ot files hold only 16 levels"
    )]
    TooDeep { depth: u32 },
}

/// A reader that counts the bytes it has handed out (also the native file's).
pub(super) struct Counted<R> {
    pub(super) inner: R,
    pub(super) offset: u64,
}

impl<R: Read> Counted<R> {
    pub(super) fn exact(&mut self, buf: &mut [u8], what: &'static str) -> Result<(), FileError> {
        match self.inner.read_exact(buf) {
            Ok(()) => {
                self.offset += buf.len() as u64;
                Ok(())
            }
            Err(e) if e.kind() == io::ErrorKind::UnexpectedEof => Err(FileError::Truncated {
                offset: self.offset,
                what,
            }),
            Err(source) => Err(FileError::Io {
                offset: self.offset,
                source,
            }),
        }
    }
}

impl<R: BufRead> Counted<R> {
    /// One header line, without its end of line; `None` at end of stream.
    fn line(&mut self) -> Result<Option<String>, FileError> {
        let mut buf = Vec::new();
        let limit = MAX_HEADER_BYTES.saturating_sub(self.offset);
        let n = (&mut self.inner)
            .take(limit)
            .read_until(b'\n', &mut buf)
            .map_err(|source| FileError::Io {
                offset: self.offset,
                source,
            })?;
        if n == 0 {
            if limit == 0 {
                return Err(FileError::BadHeader {
                    offset: self.offset,
                    reason: format!("no `data` line within {MAX_HEADER_BYTES} bytes"),
                });
            }
            return Ok(None);
        }
        self.offset += n as u64;
        while buf.last().is_some_and(|&c| c == b'\n' || c == b'\r') {
            buf.pop();
        }
        Ok(Some(String::from_utf8_lossy(&buf).into_owned()))
    }
}

/// What a file header says.
#[derive(Debug)]
struct Header {
    resolution_m: f64,
    size: u64,
}

fn read_header<R: BufRead>(
    r: &mut Counted<R>,
    magic: &'static str,
    expected: &'static str,
) -> Result<Header, FileError> {
    let first = r.line()?.unwrap_or_default();
    if !first.starts_with(magic) {
        return Err(FileError::BadMagic { expected, magic });
    }
    let mut id = None;
    let mut size = None;
    let mut res = None;
    loop {
        let at = r.offset;
        let Some(line) = r.line()? else {
            return Err(FileError::Truncated {
                offset: r.offset,
                what: "the header (no `data` line)",
            });
        };
        let line = line.trim();
        if line.starts_with('#') || line.is_empty() {
            continue;
        }
        let mut words = line.split_whitespace();
        let keyword = words.next().unwrap_or_default();
        let value = words.next();
        let bad = |reason: String| FileError::BadHeader { offset: at, reason };
        match keyword {
            "data" => break,
            "id" => id = value.map(str::to_owned),
            "size" => {
                size = Some(
                    value
                        .and_then(|v| v.parse::<u64>().ok())
                        .ok_or_else(|| bad(format!("bad size {value:?}")))?,
                )
            }
            "res" => {
                let v = value
                    .and_then(|v| v.parse::<f64>().ok())
                    .filter(|v| v.is_finite() && *v > 0.0)
                    .ok_or_else(|| bad(format!("bad res {value:?}")))?;
                res = Some(v);
            }
            other => return Err(bad(format!("unknown header keyword {other:?}"))),
        }
    }
    if let Some(id) = id {
        if id != "OcTree" {
            return Err(FileError::UnsupportedId(id));
        }
    } else if magic == OT_MAGIC {
        return Err(FileError::BadHeader {
            offset: r.offset,
            reason: "missing `id` line".into(),
        });
    }
    let resolution_m = res.ok_or_else(|| FileError::BadHeader {
        offset: r.offset,
        reason: "missing `res` line".into(),
    })?;
    let size = size.ok_or_else(|| FileError::BadHeader {
        offset: r.offset,
        reason: "missing `size` line".into(),
    })?;
    Ok(Header { resolution_m, size })
}

/// Formats like a C++ `ostream` at its default precision (`%g`, 6 significant digits).
fn format_g6(x: f64) -> String {
    if x == 0.0 {
        return "0".into();
    }
    let sci = format!("{x:.5e}");
    let (mantissa, exp) = sci.split_once('e').unwrap_or((&sci, "0"));
    let exp: i32 = exp.parse().unwrap_or(0);
    let trim = |s: &str| -> String {
        if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.').to_owned()
        } else {
            s.to_owned()
        }
    };
    if !(-4..6).contains(&exp) {
        let sign = if exp < 0 { '-' } else { '+' };
        format!("{}e{}{:02}", trim(mantissa), sign, exp.abs())
    } else {
        trim(&format!("{:.*}", (5 - exp) as usize, x))
    }
}

pub(crate) fn header_text(magic: &str, size: u64, res: f64) -> String {
    format!(
        "{magic}\n{COMMENT}\n#\nid OcTree\nsize {size}\nres {}\ndata\n",
        format_g6(res)
    )
}

pub(crate) fn io_err(source: io::Error) -> FileError {
    FileError::Io { offset: 0, source }
}

impl OccupancyMap {
    pub(crate) fn check_writable(&self) -> Result<(), FileError> {
        if self.store.depth != OCTOMAP_DEPTH {
            return Err(FileError::TooDeep {
                depth: self.store.depth,
            });
        }
        Ok(())
    }

    /// Writes the map as an OctoMap `.ot` file (lossless): [`Self::survey`], then
    /// [`MapSurvey::write_ot`].
    ///
    /// Errors: a map grown past 16 levels ([`FileError::TooDeep`]), or the writer's.
    pub fn write_ot(&self, w: impl Write) -> Result<(), FileError> {
        self.check_writable()?;
        self.survey().write_ot(w)
    }

    /// Writes the map as an OctoMap `.bt` file: every leaf reduced to free or occupied,
    /// then pruned the way OctoMap's `writeBinary` prunes (see `canon::cutoff_from`).
    /// [`Self::survey`], then [`MapSurvey::write_bt`].
    pub fn write_bt(&self, w: impl Write) -> Result<(), FileError> {
        self.check_writable()?;
        self.survey().write_bt(w)
    }

    /// Reads an OctoMap `.ot` file (an `OcTree`) into a map with the default sensor model.
    pub fn read_ot(r: impl Read) -> Result<OccupancyMap, FileError> {
        Self::read_ot_with_model(r, SensorModel::default())
    }

    /// Reads an OctoMap `.ot` file into a map with the given sensor model.
    pub fn read_ot_with_model(r: impl Read, model: SensorModel) -> Result<OccupancyMap, FileError> {
        read_file(r, model, OT_MAGIC, ".ot", 0, read_ot_node)
    }

    /// Reads an OctoMap `.bt` file: free leaves get clamp min, occupied ones clamp max.
    pub fn read_bt(r: impl Read) -> Result<OccupancyMap, FileError> {
        Self::read_bt_with_model(r, SensorModel::default())
    }

    /// Reads an OctoMap `.bt` file into a map with the given sensor model.
    pub fn read_bt_with_model(r: impl Read, model: SensorModel) -> Result<OccupancyMap, FileError> {
        // The root is not written as a node of its own in .bt: count it here.
        read_file(r, model, BT_MAGIC, ".bt", 1, read_bt_node)
    }
}

impl MapSurvey<'_> {
    /// Writes the map as an OctoMap `.ot` file (lossless, as [`OccupancyMap::write_ot`]).
    ///
    /// The header's node count is the survey's. The body is one more walk, in pre-order,
    /// that streams it in 256 KiB chunks: the nodes above brick level on this thread, each
    /// window of bricks derived and written on the map's threads
    /// ([`OccupancyMap::set_threads`]) and spliced in where the walk met them. The body is
    /// never held whole, unless the survey kept the bricks' records
    /// ([`OccupancyMap::survey_for_ot`]): then the walk copies them out, deriving nothing.
    ///
    /// Errors: a map grown past 16 levels ([`FileError::TooDeep`]), or the writer's.
    pub fn write_ot(&self, mut w: impl Write) -> Result<(), FileError> {
        let map = self.map;
        map.check_writable()?;
        w.write_all(header_text(OT_MAGIC, self.survey.nodes, map.resolution_m()).as_bytes())
            .map_err(io_err)?;
        let mut out = Chunks::new(&mut w);
        if let Some(kept) = &self.survey.ot {
            let mut body = KeptOtBody {
                out: &mut out,
                kept,
                part: 0,
                next: 0,
            };
            let _ = map.store.walk_canonical(&mut body);
            out.finish().map_err(io_err)?;
            return w.flush().map_err(io_err);
        }
        let write = |brick: &Brick, canon: &mut BrickCanon, _: &PutOff, out: &mut Vec<u8>| {
            canon.fill_exact(brick);
            canon.write_ot(out);
            0
        };
        let mut body = OtBody {
            out: Spliced::new(&map.store, map.threads, write, |b: &[u8]| out.put(b)),
        };
        if map.store.walk_canonical(&mut body).is_continue() {
            let _ = body.out.flush();
        }
        out.finish().map_err(io_err)?;
        w.flush().map_err(io_err)
    }

    /// Writes the map as an OctoMap `.bt` file (as [`OccupancyMap::write_bt`]).
    ///
    /// The cutoff comes from the survey. One walk writes the body into memory while
    /// counting its nodes (the bricks on the map's threads, as for [`Self::write_ot`]),
    /// then the header and the body go out. A brick's part of the body comes from its bit
    /// masks and the survey's note of its uniform 4³ cubes: no value is read. The body is two bytes per
    /// node with children of the pruned tree, a fraction of the map's own memory.
    pub fn write_bt(&self, mut w: impl Write) -> Result<(), FileError> {
        let map = self.map;
        map.check_writable()?;
        let (model, cutoff) = (
            &map.model,
            cutoff_from(&self.survey.ml_depths, map.store.depth),
        );
        let uniform4 = &self.survey.uniform4;
        // The cutoff is at most depth - 1, two below the bricks' depth: from the masks and
        // the uniform 4³ cubes alone.
        let write = |brick: &Brick, canon: &mut BrickCanon, p: &PutOff, out: &mut Vec<u8>| {
            canon.fill_masks(brick);
            let u = (cutoff > p.t + 1).then(|| uniform4.get(p.id as usize).copied().unwrap_or(0));
            canon.write_bt_masks(u, out)
        };
        let mut out = Vec::new();
        let mut body = BtBody {
            model,
            cutoff,
            out: Spliced::new(&map.store, map.threads, write, |b: &[u8]| {
                out.extend_from_slice(b);
                ControlFlow::Continue(())
            }),
            count: 0,
        };
        // The root is not written as a node of its own, but counts as one.
        if map.store.root != Slot::Empty {
            body.count = 1;
            let _ = map.store.walk_canonical(&mut body);
            let _ = body.out.flush();
        }
        let count = body.count + body.out.count;
        w.write_all(header_text(BT_MAGIC, count, map.resolution_m()).as_bytes())
            .map_err(io_err)?;
        w.write_all(&out).map_err(io_err)?;
        w.flush().map_err(io_err)
    }
}

/// The reader of one node (and its subtree) of a file body.
type NodeReader<R> = fn(
    &mut Counted<BufReader<R>>,
    &mut Octree,
    &SensorModel,
    u32,
    Key,
    &mut u64,
    u64,
) -> Result<(), FileError>;

/// Header, body from the root, node count check, then summaries and pruning.
fn read_file<R: Read>(
    r: R,
    model: SensorModel,
    magic: &'static str,
    kind: &'static str,
    root_count: u64,
    read_node: NodeReader<R>,
) -> Result<OccupancyMap, FileError> {
    let mut r = Counted {
        inner: BufReader::with_capacity(1 << 16, r),
        offset: 0,
    };
    let header = read_header(&mut r, magic, kind)?;
    let mut map = new_map(&header, model, r.offset)?;
    let mut read = 0u64;
    if header.size > 0 {
        let h = half_span(OCTOMAP_DEPTH) as i32;
        read = root_count;
        read_node(
            &mut r,
            &mut map.store,
            &model,
            0,
            [-h; 3],
            &mut read,
            header.size,
        )?;
    }
    if read != header.size {
        return Err(FileError::SizeMismatch {
            header: header.size,
            read,
        });
    }
    map.store.rebuild_summaries(&model);
    Ok(map)
}

fn new_map(header: &Header, model: SensorModel, offset: u64) -> Result<OccupancyMap, FileError> {
    OccupancyMap::with_model(header.resolution_m, model).map_err(|e| FileError::BadHeader {
        offset,
        reason: e.to_string(),
    })
}

/// The chunk the `.ot` writer streams its body in.
const WRITE_CHUNK_BYTES: usize = 1 << 18;

/// A writer that gathers small pieces into large chunks (one `write_all` per chunk) and
/// keeps the first error, so that a walk can stop on it.
struct Chunks<W: Write> {
    w: W,
    buf: Vec<u8>,
    err: Option<io::Error>,
}

impl<W: Write> Chunks<W> {
    fn new(w: W) -> Chunks<W> {
        Chunks {
            w,
            buf: Vec::with_capacity(WRITE_CHUNK_BYTES + 64),
            err: None,
        }
    }

    #[inline]
    fn put(&mut self, bytes: &[u8]) -> ControlFlow<()> {
        self.buf.extend_from_slice(bytes);
        if self.buf.len() < WRITE_CHUNK_BYTES {
            return ControlFlow::Continue(());
        }
        match self.w.write_all(&self.buf) {
            Ok(()) => {
                self.buf.clear();
                ControlFlow::Continue(())
            }
            Err(e) => {
                self.err = Some(e);
                ControlFlow::Break(())
            }
        }
    }

    /// Writes what is left; the first error, if any.
    fn finish(mut self) -> io::Result<()> {
        if let Some(e) = self.err.take() {
            return Err(e);
        }
        self.w.write_all(&self.buf)
    }
}

/// The `.ot` body: every node in pre-order, its log-odds and its child mask.
struct OtBody<'a, B, K> {
    out: Spliced<'a, B, K>,
}

impl<B, K> CanonVisit for OtBody<'_, B, K>
where
    B: Fn(&Brick, &mut BrickCanon, &PutOff, &mut Vec<u8>) -> u64 + Sync,
    K: FnMut(&[u8]) -> ControlFlow<()>,
{
    #[inline]
    fn node(&mut self, n: &CanonNode<'_>) -> ControlFlow<(), bool> {
        self.out
            .top
            .extend_from_slice(&ot_record(n.summary.max, n.children));
        ControlFlow::Continue(true)
    }

    /// A brick's records, written with the others of its window.
    fn brick(
        &mut self,
        id: u32,
        _brick: &Brick,
        _canon: &mut BrickCanon,
        t: u32,
        lo: [i64; 3],
    ) -> Option<ControlFlow<()>> {
        Some(self.out.put_off(id, t, lo))
    }
}

/// The `.ot` body from the records a survey kept of each brick ([`Survey::ot`]): the nodes
/// above brick level as [`OtBody`] writes them, each brick's records copied out where the
/// walk meets it. A brick the survey did not keep (never, since the map is borrowed and the
/// walk the same) is derived by the walk itself.
struct KeptOtBody<'a, W: Write> {
    out: &'a mut Chunks<W>,
    kept: &'a [KeptOt],
    /// The run of bricks, and the brick in it, that the walk meets next.
    part: usize,
    next: usize,
}

impl<W: Write> CanonVisit for KeptOtBody<'_, W> {
    #[inline]
    fn node(&mut self, n: &CanonNode<'_>) -> ControlFlow<(), bool> {
        self.out.put(&ot_record(n.summary.max, n.children))?;
        ControlFlow::Continue(true)
    }

    fn brick(
        &mut self,
        id: u32,
        _brick: &Brick,
        _canon: &mut BrickCanon,
        _t: u32,
        _lo: [i64; 3],
    ) -> Option<ControlFlow<()>> {
        while self
            .kept
            .get(self.part)
            .is_some_and(|k| self.next >= k.ends.len())
        {
            (self.part, self.next) = (self.part + 1, 0);
        }
        let k = self.kept.get(self.part)?;
        let (kid, end) = *k.ends.get(self.next)?;
        if kid != id {
            return None;
        }
        let start = match self.next {
            0 => 0,
            i => k.ends.get(i - 1).map_or(0, |e| e.1),
        };
        self.next += 1;
        Some(self.out.put(&k.bytes[start..end]))
    }
}

/// The `.bt` body: the nodes with children in the max-likelihood tree, in pre-order, each
/// as its children's two-bit states.
struct BtBody<'a, B, K> {
    model: &'a SensorModel,
    cutoff: u32,
    out: Spliced<'a, B, K>,
    count: u64,
}

impl<B, K> CanonVisit for BtBody<'_, B, K>
where
    B: Fn(&Brick, &mut BrickCanon, &PutOff, &mut Vec<u8>) -> u64 + Sync,
    K: FnMut(&[u8]) -> ControlFlow<()>,
{
    fn node(&mut self, n: &CanonNode<'_>) -> ControlFlow<(), bool> {
        // The parent wrote this node as a leaf: nothing of its own.
        if n.t > 0
            && n.summary
                .bt_leaf(n.leaf, n.t, self.cutoff, self.model)
                .is_some()
        {
            return ControlFlow::Continue(false);
        }
        let mut bytes = [0u8; 2];
        // Above the cutoff a stored child has children here too: its summary (in a brick
        // all over the heap) is not read.
        let above = n.t + 1 < self.cutoff;
        for i in 0..8 {
            if above && n.kid_is_stored(i) {
                self.count += 1;
                bytes[i / 4] |= 0b11 << (2 * (i % 4));
                continue;
            }
            let Some((s, leaf)) = n.kid(i) else { continue };
            self.count += 1;
            let bits = match s.bt_leaf(leaf, n.t + 1, self.cutoff, self.model) {
                Some(false) => 0b01,
                Some(true) => 0b10,
                None => 0b11,
            };
            bytes[i / 4] |= bits << (2 * (i % 4));
        }
        self.out.top.extend_from_slice(&bytes);
        ControlFlow::Continue(true)
    }

    /// A brick's body (from its summaries and masks), written with the others of its
    /// window.
    fn brick(
        &mut self,
        id: u32,
        brick: &Brick,
        _canon: &mut BrickCanon,
        t: u32,
        lo: [i64; 3],
    ) -> Option<ControlFlow<()>> {
        // Written by its parent as a leaf of the max-likelihood tree: nothing of its own.
        // (Above the cutoff it has children, and its summary is not read.)
        if t >= self.cutoff
            && brick
                .summary
                .bt_leaf(false, t, self.cutoff, self.model)
                .is_some()
        {
            return Some(ControlFlow::Continue(()));
        }
        Some(self.out.put_off(id, t, lo))
    }
}

fn child_key(lo: Key, t: u32, i: usize) -> Key {
    let half = 1i64 << (OCTOMAP_DEPTH - t - 1);
    let off = child_offset(i);
    [0, 1, 2].map(|a| (i64::from(lo[a]) + off[a] * half) as i32)
}

fn read_ot_node<R: BufRead>(
    r: &mut Counted<R>,
    store: &mut Octree,
    model: &SensorModel,
    t: u32,
    lo: Key,
    read: &mut u64,
    size: u64,
) -> Result<(), FileError> {
    let at = r.offset;
    *read += 1;
    if *read > size {
        return Err(FileError::Corrupt {
            offset: at,
            reason: format!("more nodes than the header's size {size}"),
        });
    }
    let mut buf = [0u8; 5];
    r.exact(&mut buf, "a node")?;
    let value = f32::from_le_bytes([buf[0], buf[1], buf[2], buf[3]]);
    if !value.is_finite() {
        return Err(FileError::Corrupt {
            offset: at,
            reason: format!("log-odds {value} is not finite"),
        });
    }
    let mask = buf[4];
    if mask == 0 {
        store.set_region(lo, t, value, model);
        return Ok(());
    }
    if t == OCTOMAP_DEPTH {
        return Err(FileError::Corrupt {
            offset: at + 4,
            reason: "a voxel-level node has children".into(),
        });
    }
    for i in 0..8 {
        if mask >> i & 1 == 1 {
            read_ot_node(r, store, model, t + 1, child_key(lo, t, i), read, size)?;
        }
    }
    Ok(())
}

fn read_bt_node<R: BufRead>(
    r: &mut Counted<R>,
    store: &mut Octree,
    model: &SensorModel,
    t: u32,
    lo: Key,
    read: &mut u64,
    size: u64,
) -> Result<(), FileError> {
    let at = r.offset;
    let mut buf = [0u8; 2];
    r.exact(&mut buf, "a node's child bits")?;
    if t == OCTOMAP_DEPTH {
        return Err(FileError::Corrupt {
            offset: at,
            reason: "a voxel-level node has children".into(),
        });
    }
    let mut inner = Vec::new();
    for i in 0..8 {
        let bits = buf[i / 4] >> (2 * (i % 4)) & 0b11;
        if bits == 0 {
            continue;
        }
        *read += 1;
        if *read > size {
            return Err(FileError::Corrupt {
                offset: at,
                reason: format!("more nodes than the header's size {size}"),
            });
        }
        let k = child_key(lo, t, i);
        match bits {
            0b01 => store.set_region(k, t + 1, model.clamp_min, model),
            0b10 => store.set_region(k, t + 1, model.clamp_max, model),
            _ => inner.push(k),
        }
    }
    for k in inner {
        read_bt_node(r, store, model, t + 1, k, read, size)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resolution_prints_like_cpp() {
        assert_eq!(format_g6(0.1), "0.1");
        assert_eq!(format_g6(0.05), "0.05");
        assert_eq!(format_g6(0.2), "0.2");
        assert_eq!(format_g6(1.0), "1");
        assert_eq!(format_g6(0.123456789), "0.123457");
        assert_eq!(format_g6(0.00001), "1e-05");
        assert_eq!(format_g6(1234567.0), "1.23457e+06");
    }
}
