//! Canopy's native map file (`.cmap`): every map the engine holds, at any depth, written and
//! read close to memory speed.
//!
//! OctoMap's `.bt`/`.ot` files hold only its 16-level cube ([`FileError::TooDeep`]) and
//! spell the tree out node by node. A native file holds what the engine stores (the
//! octree over 8×8×8 bricks of the [map docs](crate::map#the-tree-and-pruning)): the bricks,
//! each with its known mask and the values of its known voxels only, then the pruned leaves
//! above brick level. Reading builds the tree bottom-up in one pass: the records come in the
//! tree's depth-first order, so each inner node is made on the way down to its first record
//! and summarized once the last record below it is placed (`Octree::build_sorted`);
//! each brick's masks and summary are computed as it is read.
//!
//! All numbers are little-endian:
//!
//! ```text
//! header   0  [u8; 8]   magic "CNPYMAP\n" (NATIVE_MAGIC)
//!          8  u32       format version (NATIVE_VERSION, 1)
//!         12  u32       depth D: tree levels, 16 (OctoMap's) to 24 (MAX_DEPTH)
//!         16  f64       resolution, metres
//!         24  u64       map version (the caller's: the service's version of the map)
//!         32  u64       frames ingested (the caller's)
//!         40  u64       B: bricks in the brick section
//!         48  u64       L: leaves in the leaf section
//!         56  u32       sensor model, f32 log-odds bits: hit
//!         60  u32         miss
//!         64  u32         clamp min
//!         68  u32         clamp max
//!         72  u32         occupancy threshold
//!         76  u32       CRC-32 (IEEE) of header bytes 0..76
//! block    0  u32       r: records in the block (at least 1)
//!          4  u32       n: payload bytes (at most MAX_BLOCK_BYTES, 1 MiB)
//!          8  [u8; n]   r records
//!        8+n  u32       CRC-32 of block bytes 0..8+n
//! brick    0  [i32; 3]  brick coordinate: voxel key >> 3 on x, y, z
//!         12  [u64; 8]  known mask: bit x + 8y of word z (local coordinates)
//!         76  [f32; k]  log-odds of the known voxels in index order x | y << 3 | z << 6;
//!                       k = ones in the mask, 1 to 512
//! leaf     0  [i32; 3]  lowest voxel key of a pruned node
//!         12  u32       its depth t, 0 to D - 3 (D - 3: a uniform brick); edge 2^(D-t)
//!         16  f32       log-odds of every voxel below it
//! ```
//!
//! A file is the 80-byte header, blocks of brick records until `B` bricks, blocks of leaf
//! records until `L` leaves, then the end of the stream. Bricks and leaves each follow the
//! tree's depth-first child order, so one map always gives the same bytes; a reader refuses
//! records out of that order. This writer
//! writes a block once its payload reaches 64 KiB, so that it streams with a small buffer;
//! a reader never holds more than one block (at most 1 MiB), whatever a length field says.
//!
//! Every byte is covered by a checksum (the magic and version are checked first, so that
//! another format or a newer version is named as such), and the counts in the header say
//! where the file ends, so a torn, damaged or extended file is a [`FileError`]
//! naming the byte offset, never a different map: a wrong magic or an unknown version is
//! [`FileError::BadHeader`] at byte 0 or 8, a short file [`FileError::Truncated`], a
//! checksum mismatch, an impossible field (a key outside the tree, a misaligned leaf, a
//! non-finite value, a record overlapping another or out of order) or bytes after the end
//! [`FileError::Corrupt`].

use std::io::{self, Read, Write};

use super::key::child_offset;
use super::key::{half_span, Key, MAX_DEPTH, OCTOMAP_DEPTH};
use super::octomap_file::Counted;
use super::tree::{extremes, Brick, Hot, Octree, Slot, Summary, BRICK_SHIFT};
use super::{FileError, OccupancyMap, SensorModel};

/// The first 8 bytes of a native map file.
pub const NATIVE_MAGIC: [u8; 8] = *b"CNPYMAP\n";
/// The format version this build writes and reads.
pub const NATIVE_VERSION: u32 = 1;
/// The file name extension of a native map file, without the dot (as
/// [`std::path::Path::extension`] gives it).
pub const NATIVE_EXTENSION: &str = "cmap";
/// The largest block payload a reader accepts, in bytes.
pub const MAX_BLOCK_BYTES: usize = 1 << 20;

const HEADER_BYTES: usize = 80;
/// Header bytes the header checksum covers.
const HEADER_CRC_AT: usize = 76;
/// Where the sensor model starts in the header.
const MODEL_AT: usize = 56;
const BLOCK_HEADER_BYTES: usize = 8;
/// A block is written once its payload reaches this many bytes.
const BLOCK_TARGET_BYTES: usize = 1 << 16;
/// Bytes of a brick record before its values.
const BRICK_FIXED_BYTES: usize = 76;
const LEAF_BYTES: usize = 20;

/// What a native file records about the map besides its voxels: numbers the caller keeps
/// with it (the service's map version and frame count), returned as they were written.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct NativeMeta {
    /// The version of the map when it was written.
    pub map_version: u64,
    /// Frames ingested into the map when it was written.
    pub frames: u64,
}

/// Bytes of a native file's header, which [`set_native_meta`] rewrites.
pub const NATIVE_HEADER_BYTES: usize = HEADER_BYTES;

/// Rewrites the [`NativeMeta`] in the header of a native file (its first
/// [`NATIVE_HEADER_BYTES`] bytes) and the header's checksum, leaving the map as it is: for a
/// file written before its map version was known (a snapshot prepared outside the lock).
///
/// Errors: [`FileError::Truncated`] for a short header, [`FileError::BadHeader`] for one
/// that is not a valid native header of this version (wrong magic or version, bad checksum).
pub fn set_native_meta(header: &mut [u8], meta: NativeMeta) -> Result<(), FileError> {
    let Some(h) = header.get_mut(..HEADER_BYTES) else {
        return Err(FileError::Truncated {
            offset: header.len() as u64,
            what: "the 80-byte header",
        });
    };
    let bad = |offset: u64, reason: &str| FileError::BadHeader {
        offset,
        reason: reason.to_owned(),
    };
    if h[..8] != NATIVE_MAGIC {
        return Err(bad(0, "not a Canopy map file header"));
    }
    if u32_at(h, 8) != NATIVE_VERSION {
        return Err(bad(8, "a format version this build does not write"));
    }
    if crc32fast::hash(&h[..HEADER_CRC_AT]) != u32_at(h, HEADER_CRC_AT) {
        return Err(bad(HEADER_CRC_AT as u64, "header checksum mismatch"));
    }
    h[24..32].copy_from_slice(&meta.map_version.to_le_bytes());
    h[32..40].copy_from_slice(&meta.frames.to_le_bytes());
    let crc = crc32fast::hash(&h[..HEADER_CRC_AT]);
    h[HEADER_CRC_AT..].copy_from_slice(&crc.to_le_bytes());
    Ok(())
}

/// A pruned leaf as the writer lists it: lowest voxel key, depth, value.
type PrunedLeaf = (Key, u32, f32);

impl OccupancyMap {
    /// Writes the map as a native Canopy map file (lossless, any depth; see the
    /// [format](crate::map::native)), with `meta` in its header.
    ///
    /// The file is written block by block (about 64 KiB each); besides one block, the
    /// only copy is a list of the bricks (4 bytes each) and the pruned leaves (20 bytes
    /// each) in file order.
    ///
    /// Errors: the writer's ([`FileError::Io`], with the offset of the header or block it
    /// was writing).
    pub fn write_native(&self, w: impl Write, meta: NativeMeta) -> Result<(), FileError> {
        let store = &self.store;
        let mut bricks = Vec::with_capacity(store.live_bricks());
        let mut leaves = Vec::new();
        let h = half_span(store.depth) as i32;
        collect(store, store.root, 0, [-h; 3], &mut bricks, &mut leaves);

        let mut out = Output {
            inner: w,
            offset: 0,
        };
        out.put(&self.native_header(meta, bricks.len() as u64, leaves.len() as u64))?;
        let mut block = Block::new();
        for &b in &bricks {
            block.add_brick(store.brick(b));
            if block.is_full() {
                block.write_to(&mut out)?;
            }
        }
        if block.records > 0 {
            block.write_to(&mut out)?;
        }
        for &leaf in &leaves {
            block.add_leaf(leaf);
            if block.is_full() {
                block.write_to(&mut out)?;
            }
        }
        if block.records > 0 {
            block.write_to(&mut out)?;
        }
        out.inner.flush().map_err(|source| FileError::Io {
            offset: out.offset,
            source,
        })
    }

    fn native_header(&self, meta: NativeMeta, bricks: u64, leaves: u64) -> [u8; HEADER_BYTES] {
        let m = &self.model;
        let mut h = [0u8; HEADER_BYTES];
        h[..8].copy_from_slice(&NATIVE_MAGIC);
        h[8..12].copy_from_slice(&NATIVE_VERSION.to_le_bytes());
        h[12..16].copy_from_slice(&self.store.depth.to_le_bytes());
        h[16..24].copy_from_slice(&self.resolution_m().to_le_bytes());
        h[24..32].copy_from_slice(&meta.map_version.to_le_bytes());
        h[32..40].copy_from_slice(&meta.frames.to_le_bytes());
        h[40..48].copy_from_slice(&bricks.to_le_bytes());
        h[48..56].copy_from_slice(&leaves.to_le_bytes());
        let model = [
            m.hit,
            m.miss,
            m.clamp_min,
            m.clamp_max,
            m.occupancy_threshold,
        ];
        for (i, v) in model.iter().enumerate() {
            let at = MODEL_AT + 4 * i;
            h[at..at + 4].copy_from_slice(&v.to_bits().to_le_bytes());
        }
        let crc = crc32fast::hash(&h[..HEADER_CRC_AT]);
        h[HEADER_CRC_AT..].copy_from_slice(&crc.to_le_bytes());
        h
    }

    /// Reads a native Canopy map file (see the [format](crate::map::native)): the map,
    /// with its depth, resolution and sensor model, and the [`NativeMeta`] it was written
    /// with. The file must be the whole stream: bytes after its end are an error.
    ///
    /// Besides the map and one block (at most [`MAX_BLOCK_BYTES`]), reading holds a list of
    /// the records' places in the tree (32 bytes per brick, 16 per leaf) until the tree is
    /// built from it.
    ///
    /// Errors: [`FileError::BadHeader`] for a wrong magic (at byte 0), a format version
    /// this build does not read (at byte 8) or an invalid header field;
    /// [`FileError::Truncated`] for a short file; [`FileError::Corrupt`] for a checksum
    /// mismatch, an impossible record (also one overlapping another, or out of the
    /// depth-first order) or trailing bytes; [`FileError::Io`] for the reader's errors.
    /// Each names the byte offset.
    pub fn read_native(r: impl Read) -> Result<(OccupancyMap, NativeMeta), FileError> {
        read_with::<Loader>(r)
    }
}

/// Where a native file's records go, once checked field by field: [`Loader`] builds the
/// tree bottom-up from them; the test reference (`reference::read_native_naive`) places
/// them one at a time.
pub(super) trait Place {
    /// Takes the empty tree of the file's depth.
    fn new(store: Octree, model: SensorModel) -> Self;
    fn brick(&mut self, rec: BrickRecord) -> Result<(), FileError>;
    fn leaf(&mut self, rec: LeafRecord) -> Result<(), FileError>;
    /// The tree, every summary computed and everything prunable pruned.
    fn finish(self) -> Octree;
}

/// A brick record whose fields are valid on their own.
pub(super) struct BrickRecord {
    /// The record's offset in the stream.
    pub at: u64,
    pub coord: Key,
    pub known: [u64; 8],
    /// As many finite values as `known` has ones.
    pub values: Vec<f32>,
    /// Their least and greatest ([`extremes`]).
    pub extremes: (f32, f32),
}

/// A leaf record whose fields are valid on their own: the corner of a node of the tree at
/// depth 0 to `D - 3`, a finite value.
pub(super) struct LeafRecord {
    /// The record's offset in the stream.
    pub at: u64,
    pub key: Key,
    pub depth: u32,
    pub value: f32,
}

/// Reads a native file ([`OccupancyMap::read_native`]), its records going to a `P`.
pub(super) fn read_with<P: Place>(r: impl Read) -> Result<(OccupancyMap, NativeMeta), FileError> {
    let mut r = Counted {
        inner: r,
        offset: 0,
    };
    let mut h = [0u8; HEADER_BYTES];
    r.exact(&mut h[..12], "the magic and format version")?;
    if h[..8] != NATIVE_MAGIC {
        return Err(FileError::BadHeader {
            offset: 0,
            reason: format!(
                "not a Canopy map file: it starts with \"{}\", not the magic \"{}\"",
                h[..8].escape_ascii(),
                NATIVE_MAGIC.escape_ascii()
            ),
        });
    }
    let version = u32_at(&h, 8);
    if version != NATIVE_VERSION {
        return Err(FileError::BadHeader {
            offset: 8,
            reason: format!(
                "Canopy map format version {version}; this build reads version \
                     {NATIVE_VERSION}"
            ),
        });
    }
    r.exact(&mut h[12..], "the header")?;
    check_crc(
        &h[..HEADER_CRC_AT],
        u32_at(&h, HEADER_CRC_AT),
        0,
        "the header",
    )?;
    let bad = |offset: u64, reason: String| FileError::BadHeader { offset, reason };
    let depth = u32_at(&h, 12);
    if !(OCTOMAP_DEPTH..=MAX_DEPTH).contains(&depth) {
        return Err(bad(
            12,
            format!("depth {depth} outside {OCTOMAP_DEPTH}..={MAX_DEPTH}"),
        ));
    }
    let mut model = [0f32; 5];
    for (i, v) in model.iter_mut().enumerate() {
        let at = MODEL_AT + 4 * i;
        *v = f32::from_bits(u32_at(&h, at));
        if !v.is_finite() {
            return Err(bad(
                at as u64,
                format!("sensor model value {v} is not finite"),
            ));
        }
    }
    let [hit, miss, clamp_min, clamp_max, occupancy_threshold] = model;
    let model = SensorModel {
        hit,
        miss,
        clamp_min,
        clamp_max,
        occupancy_threshold,
    };
    let resolution_m = f64::from_le_bytes(bytes_at(&h, 16));
    let mut map =
        OccupancyMap::with_model(resolution_m, model).map_err(|e| bad(16, e.to_string()))?;
    while map.store.depth < depth {
        map.store.grow();
    }
    let meta = NativeMeta {
        map_version: u64_at(&h, 24),
        frames: u64_at(&h, 32),
    };
    let (bricks, leaves) = (u64_at(&h, 40), u64_at(&h, 48));

    let mut buf = Vec::new();
    let mut place = P::new(std::mem::replace(&mut map.store, Octree::new(depth)), model);
    read_blocks(&mut r, &mut buf, bricks, &BRICKS, |block| {
        block.bricks(depth, &mut place)
    })?;
    read_blocks(&mut r, &mut buf, leaves, &LEAVES, |block| {
        block.leaves(depth, &mut place)
    })?;
    r.end()?;
    map.store = place.finish();
    Ok((map, meta))
}

/// Depth-first, in child order: the bricks' ids and the pruned leaves.
fn collect(
    store: &Octree,
    slot: Slot,
    t: u32,
    lo: Key,
    bricks: &mut Vec<u32>,
    leaves: &mut Vec<PrunedLeaf>,
) {
    match slot {
        Slot::Empty => {}
        Slot::Leaf(v) => leaves.push((lo, t, v)),
        Slot::Brick(b) => bricks.push(b),
        Slot::Inner(n) => {
            let half = 1i64 << (store.depth - t - 1);
            for (i, &child) in store.nodes[n as usize].children.iter().enumerate() {
                let off = child_offset(i);
                let clo = [0, 1, 2].map(|a| (i64::from(lo[a]) + off[a] * half) as i32);
                collect(store, child, t + 1, clo, bricks, leaves);
            }
        }
    }
}

/// A block being filled: the 8 header bytes (filled in by [`Self::write_to`]), then records.
struct Block {
    buf: Vec<u8>,
    records: u32,
}

impl Block {
    fn new() -> Block {
        let mut buf = Vec::with_capacity(BLOCK_TARGET_BYTES + BRICK_FIXED_BYTES + 2048 + 16);
        buf.resize(BLOCK_HEADER_BYTES, 0);
        Block { buf, records: 0 }
    }

    fn is_full(&self) -> bool {
        self.buf.len() - BLOCK_HEADER_BYTES >= BLOCK_TARGET_BYTES
    }

    fn add_brick(&mut self, brick: &Brick) {
        let start = self.buf.len();
        self.buf
            .resize(start + BRICK_FIXED_BYTES + 4 * brick.values.len(), 0);
        let (fixed, values) = self.buf[start..].split_at_mut(BRICK_FIXED_BYTES);
        let (coord, known) = fixed.split_at_mut(12);
        for (out, c) in coord.chunks_exact_mut(4).zip(brick.coord) {
            out.copy_from_slice(&c.to_le_bytes());
        }
        for (out, k) in known.chunks_exact_mut(8).zip(brick.known) {
            out.copy_from_slice(&k.to_le_bytes());
        }
        for (out, v) in values.chunks_exact_mut(4).zip(&brick.values) {
            out.copy_from_slice(&v.to_le_bytes());
        }
        self.records += 1;
    }

    fn add_leaf(&mut self, (key, t, v): PrunedLeaf) {
        for c in key {
            self.buf.extend_from_slice(&c.to_le_bytes());
        }
        self.buf.extend_from_slice(&t.to_le_bytes());
        self.buf.extend_from_slice(&v.to_le_bytes());
        self.records += 1;
    }

    /// Fills in the header and checksum, writes the block and starts the next one.
    fn write_to<W: Write>(&mut self, out: &mut Output<W>) -> Result<(), FileError> {
        let n = (self.buf.len() - BLOCK_HEADER_BYTES) as u32;
        self.buf[..4].copy_from_slice(&self.records.to_le_bytes());
        self.buf[4..8].copy_from_slice(&n.to_le_bytes());
        let crc = crc32fast::hash(&self.buf);
        self.buf.extend_from_slice(&crc.to_le_bytes());
        out.put(&self.buf)?;
        self.buf.truncate(BLOCK_HEADER_BYTES);
        self.records = 0;
        Ok(())
    }
}

/// A writer that counts the bytes written, for the offset of an error.
struct Output<W> {
    inner: W,
    offset: u64,
}

impl<W: Write> Output<W> {
    fn put(&mut self, bytes: &[u8]) -> Result<(), FileError> {
        self.inner
            .write_all(bytes)
            .map_err(|source| FileError::Io {
                offset: self.offset,
                source,
            })?;
        self.offset += bytes.len() as u64;
        Ok(())
    }
}

impl<R: Read> Counted<R> {
    /// Checks that the stream ends here.
    fn end(&mut self) -> Result<(), FileError> {
        let mut one = [0u8; 1];
        loop {
            return match self.inner.read(&mut one) {
                Ok(0) => Ok(()),
                Ok(_) => Err(FileError::Corrupt {
                    offset: self.offset,
                    reason: "bytes after the end of the map".into(),
                }),
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                Err(source) => Err(FileError::Io {
                    offset: self.offset,
                    source,
                }),
            };
        }
    }
}

/// What the error messages call a section's parts.
struct Section {
    header: &'static str,
    block: &'static str,
}

const BRICKS: Section = Section {
    header: "a brick block's header",
    block: "a brick block",
};
const LEAVES: Section = Section {
    header: "a leaf block's header",
    block: "a leaf block",
};

/// A block's payload, its checksum checked: `records` records from stream offset `at`.
struct Payload<'a> {
    bytes: &'a [u8],
    records: u32,
    at: u64,
}

/// Reads blocks until `total` records were read, checking each block's checksum before
/// `parse` sees its payload.
fn read_blocks<R: Read>(
    r: &mut Counted<R>,
    buf: &mut Vec<u8>,
    total: u64,
    section: &Section,
    mut parse: impl FnMut(Payload<'_>) -> Result<(), FileError>,
) -> Result<(), FileError> {
    let mut done = 0u64;
    while done < total {
        let at = r.offset;
        let mut head = [0u8; BLOCK_HEADER_BYTES];
        r.exact(&mut head, section.header)?;
        let records = u32_at(&head, 0);
        let n = u32_at(&head, 4) as usize;
        if n > MAX_BLOCK_BYTES {
            return Err(FileError::Corrupt {
                offset: at + 4,
                reason: format!(
                    "{} of {n} bytes, over the limit of {MAX_BLOCK_BYTES}",
                    section.block
                ),
            });
        }
        buf.clear();
        buf.resize(n + 4, 0);
        r.exact(buf, section.block)?;
        let mut crc = crc32fast::Hasher::new();
        crc.update(&head);
        crc.update(&buf[..n]);
        let (stored, computed) = (u32_at(buf, n), crc.finalize());
        if stored != computed {
            return Err(checksum_error(
                at,
                r.offset,
                section.block,
                stored,
                computed,
            ));
        }
        let left = total - done;
        if records == 0 || u64::from(records) > left {
            return Err(FileError::Corrupt {
                offset: at,
                reason: format!(
                    "{} of {records} records where {left} are left to read",
                    section.block
                ),
            });
        }
        parse(Payload {
            bytes: &buf[..n],
            records,
            at: at + BLOCK_HEADER_BYTES as u64,
        })?;
        done += u64::from(records);
    }
    Ok(())
}

fn check_crc(bytes: &[u8], stored: u32, at: u64, what: &str) -> Result<(), FileError> {
    let computed = crc32fast::hash(bytes);
    if stored == computed {
        Ok(())
    } else {
        let end = at + bytes.len() as u64 + 4;
        Err(checksum_error(at, end, what, stored, computed))
    }
}

fn checksum_error(at: u64, end: u64, what: &str, stored: u32, computed: u32) -> FileError {
    FileError::Corrupt {
        offset: at,
        reason: format!(
            "checksum mismatch in {what} (bytes {at}..{end}): stored {stored:#010x}, \
             computed {computed:#010x}"
        ),
    }
}

impl Payload<'_> {
    /// Checks the fields of the block's brick records (of a `depth`-level tree) and hands each
    /// to `place`.
    fn bricks(self, depth: u32, place: &mut impl Place) -> Result<(), FileError> {
        let Payload { bytes, records, at } = self;
        // Brick coordinates lie in [-lim, lim).
        let lim = half_span(depth) >> BRICK_SHIFT;
        let corrupt = |offset: u64, reason: String| FileError::Corrupt { offset, reason };
        let mut p = 0usize;
        for _ in 0..records {
            let rec = at + p as u64;
            let Some(fixed) = bytes.get(p..p + BRICK_FIXED_BYTES) else {
                return Err(corrupt(rec, "a brick record runs past its block".into()));
            };
            let coord: Key = [0, 1, 2].map(|a| u32_at(fixed, 4 * a) as i32);
            let known: [u64; 8] = std::array::from_fn(|z| u64_at(fixed, 12 + 8 * z));
            if coord
                .iter()
                .any(|&c| i64::from(c) < -lim || i64::from(c) >= lim)
            {
                return Err(corrupt(
                    rec,
                    format!("brick {coord:?} lies outside a {depth}-level tree"),
                ));
            }
            let k = known.iter().map(|w| w.count_ones() as usize).sum::<usize>();
            if k == 0 {
                return Err(corrupt(rec + 12, "a brick with no known voxel".into()));
            }
            let start = p + BRICK_FIXED_BYTES;
            let Some(raw) = bytes.get(start..start + 4 * k) else {
                return Err(corrupt(rec, "a brick record runs past its block".into()));
            };
            let values: Vec<f32> = raw
                .as_chunks::<4>()
                .0
                .iter()
                .map(|&c| f32::from_le_bytes(c))
                .collect();
            let Some(extremes) = extremes(&values) else {
                let i = values.iter().position(|v| !v.is_finite()).unwrap_or(0);
                return Err(corrupt(
                    at + (start + 4 * i) as u64,
                    format!("log-odds {} is not finite", values[i]),
                ));
            };
            place.brick(BrickRecord {
                at: rec,
                coord,
                known,
                values,
                extremes,
            })?;
            p = start + 4 * k;
        }
        if p != bytes.len() {
            return Err(FileError::Corrupt {
                offset: at + p as u64,
                reason: format!("{} bytes after the block's last brick", bytes.len() - p),
            });
        }
        Ok(())
    }

    /// Checks the fields of the block's leaf records (of a `depth`-level tree) and hands each
    /// to `place`.
    fn leaves(self, depth: u32, place: &mut impl Place) -> Result<(), FileError> {
        let Payload { bytes, records, at } = self;
        if bytes.len() != records as usize * LEAF_BYTES {
            return Err(FileError::Corrupt {
                offset: at,
                reason: format!(
                    "a leaf block of {} bytes for {records} leaves of {LEAF_BYTES} bytes",
                    bytes.len()
                ),
            });
        }
        let h = half_span(depth);
        let bd = depth - BRICK_SHIFT;
        let corrupt = |offset: u64, reason: String| FileError::Corrupt { offset, reason };
        for (i, rec) in bytes.chunks_exact(LEAF_BYTES).enumerate() {
            let off = at + (i * LEAF_BYTES) as u64;
            let key: Key = [0, 1, 2].map(|a| u32_at(rec, 4 * a) as i32);
            let t = u32_at(rec, 12);
            let value = f32::from_bits(u32_at(rec, 16));
            if t > bd {
                return Err(corrupt(
                    off + 12,
                    format!("a pruned leaf at depth {t}, below brick level {bd}"),
                ));
            }
            let edge = 1i64 << (depth - t);
            let placed = key.iter().all(|&c| {
                let u = i64::from(c) + h;
                (0..2 * h).contains(&u) && u % edge == 0
            });
            if !placed {
                return Err(corrupt(
                    off,
                    format!("key {key:?} is not the corner of a depth-{t} node of the tree"),
                ));
            }
            if !value.is_finite() {
                return Err(corrupt(off + 16, format!("log-odds {value} is not finite")));
            }
            place.leaf(LeafRecord {
                at: off,
                key,
                depth: t,
                value,
            })?;
        }
        Ok(())
    }
}

/// The reader's builder. The writer lists bricks and leaves each in the tree's depth-first
/// child order, so their Morton codes ([`Octree::brick_morton`]) increase: the loader checks
/// that (a record out of that order, or overlapping another, is [`FileError::Corrupt`] at
/// its offset) and then builds the tree bottom-up in one pass over both lists
/// ([`Octree::build_sorted`]), each brick's masks and summary computed as it is read.
struct Loader {
    store: Octree,
    model: SensorModel,
    /// Per brick record, in file order: its Morton code, its slot (a uniform brick
    /// already pruned into a leaf) and the slot's summary.
    bricks: Vec<(u64, Slot, Summary)>,
    /// The walk masks of the bricks that have any.
    masks: Vec<(u32, Hot)>,
    /// Per leaf record: the Morton code of its lowest brick, its depth and value.
    leaves: Vec<(u64, u32, f32)>,
    /// The codes of the last leaf's bricks, `start..end`.
    last_leaf: Option<(u64, u64)>,
    /// The first brick not below the last leaf's codes.
    next_brick: usize,
}

impl Place for Loader {
    fn new(store: Octree, model: SensorModel) -> Loader {
        Loader {
            store,
            model,
            bricks: Vec::new(),
            masks: Vec::new(),
            leaves: Vec::new(),
            last_leaf: None,
            next_brick: 0,
        }
    }

    fn brick(&mut self, rec: BrickRecord) -> Result<(), FileError> {
        let m = self.store.brick_morton(rec.coord);
        if let Some(&(last, ..)) = self.bricks.last() {
            if m <= last {
                let reason = if m == last {
                    format!("brick {:?} appears twice", rec.coord)
                } else {
                    format!(
                        "brick {:?} comes after a brick that follows it in the tree's \
                         depth-first order",
                        rec.coord
                    )
                };
                return Err(FileError::Corrupt {
                    offset: rec.at,
                    reason,
                });
            }
        }
        let (brick, hot) =
            Brick::loaded(rec.coord, rec.known, rec.values, rec.extremes, &self.model);
        let mut s = brick.summary;
        let slot = if s.full && s.min == s.max {
            s = Summary::leaf(s.min);
            Slot::Leaf(s.min)
        } else {
            let b = self.store.add_unplaced_brick(brick);
            if let Some(hot) = hot {
                self.masks.push((b, hot));
            }
            Slot::Brick(b)
        };
        self.bricks.push((m, slot, s));
        Ok(())
    }

    fn leaf(&mut self, rec: LeafRecord) -> Result<(), FileError> {
        let LeafRecord {
            at,
            key,
            depth: t,
            value,
        } = rec;
        let bd = self.store.brick_depth();
        let start = self.store.brick_morton(key.map(|c| c >> BRICK_SHIFT));
        let end = start + (1u64 << (3 * (bd - t.min(bd))));
        let corrupt = |reason: String| FileError::Corrupt { offset: at, reason };
        let overlaps = || {
            corrupt(format!(
                "the depth-{t} leaf at {key:?} overlaps another leaf or a brick"
            ))
        };
        if let Some((last_start, last_end)) = self.last_leaf {
            if start < last_end {
                return Err(if end > last_start {
                    overlaps()
                } else {
                    corrupt(format!(
                        "the depth-{t} leaf at {key:?} comes after a leaf that follows it in \
                         the tree's depth-first order"
                    ))
                });
            }
        }
        while self
            .bricks
            .get(self.next_brick)
            .is_some_and(|&(m, ..)| m < start)
        {
            self.next_brick += 1;
        }
        if self
            .bricks
            .get(self.next_brick)
            .is_some_and(|&(m, ..)| m < end)
        {
            return Err(overlaps());
        }
        self.last_leaf = Some((start, end));
        self.leaves.push((start, t, value));
        Ok(())
    }

    fn finish(self) -> Octree {
        let Loader {
            mut store,
            bricks,
            masks,
            leaves,
            ..
        } = self;
        store.add_walk_state(masks);
        let bd = store.brick_depth();
        let mut bricks = bricks.into_iter().peekable();
        let mut leaves = leaves.into_iter().peekable();
        // The two lists merged by code: the tree's depth-first order.
        let items = std::iter::from_fn(|| {
            let brick_first = match (bricks.peek(), leaves.peek()) {
                (Some(b), Some(l)) => b.0 < l.0,
                (b, _) => b.is_some(),
            };
            if brick_first {
                bricks.next().map(|(m, slot, s)| (m, bd, slot, s))
            } else {
                leaves
                    .next()
                    .map(|(m, t, v)| (m, t, Slot::Leaf(v), Summary::leaf(v)))
            }
        });
        store.build_sorted(items);
        store
    }
}

fn bytes_at<const N: usize>(b: &[u8], at: usize) -> [u8; N] {
    let mut a = [0u8; N];
    a.copy_from_slice(&b[at..at + N]);
    a
}

fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(bytes_at(b, at))
}

fn u64_at(b: &[u8], at: usize) -> u64 {
    u64::from_le_bytes(bytes_at(b, at))
}
