//! PCD point clouds (Point Cloud Library format, v0.7) and folders of them.
//!
//! Supported: header lines `VERSION`, `FIELDS`, `SIZE`, `TYPE`, `COUNT`, `WIDTH`, `HEIGHT`,
//! `VIEWPOINT`, `POINTS` and `DATA` (the last header line), `#` comment lines, and
//! `DATA ascii`, `DATA binary` and `DATA binary_compressed`. Fields `x`, `y` and `z` are
//! required, each `TYPE F`, `SIZE 4` or `8`, `COUNT 1`; all other fields (any type, size and
//! count) are skipped. Binary data is little-endian.
//!
//! - `binary`: `POINTS` records of the fields in `FIELDS` order (array of structures).
//! - `binary_compressed`: u32 compressed size, u32 uncompressed size, then an LZF stream
//!   that decompresses to `POINTS * record size` bytes laid out field by field (all points'
//!   values of the first field, then of the second, ...). As in PCL's reader, padding fields
//!   named `_` are not part of this layout (nor of its record size).
//!
//! Points with a non-finite coordinate (PCL's marker for "no return" in non-dense clouds) are
//! dropped. `VIEWPOINT` is checked for 7 numbers but not applied: poses come from
//! `poses.txt`.

use std::fs::File;
use std::iter::FusedIterator;
use std::path::{Path, PathBuf};

use super::stream::Counted;
use super::{Frame, Pose, RecordingError, ScanFolder, POSES_FILE, STREAM_NAME};

/// Longest accepted header line, bytes.
const MAX_HEADER_LINE: usize = 64 * 1024;
/// Longest accepted `DATA ascii` line, bytes.
const MAX_DATA_LINE: usize = 1024 * 1024;
/// Largest number of points reserved up front; vectors grow as points are really read.
const MAX_RESERVE_POINTS: usize = 1 << 16;
/// An LZF stream cannot expand by more than this factor (a 3-byte back-reference yields at
/// most 264 bytes).
const LZF_MAX_RATIO: u64 = 88;

/// Streaming reader of a folder of PCD files: `dir/*.pcd` (sorted by file name) with
/// `dir/poses.txt`, line `i` being the pose of the `i`-th file.
///
/// Each file is read only when its frame is requested. Frame `seq` is the zero-based file
/// index. The iterator ends after the last file or after the first error.
#[derive(Debug)]
pub struct PcdFolderReader {
    folder: ScanFolder,
}

impl PcdFolderReader {
    /// Opens a PCD folder.
    ///
    /// # Errors
    /// [`RecordingError::Io`] if the folder or `poses.txt` cannot be read,
    /// [`RecordingError::BadPoseLine`] for a malformed pose line, and
    /// [`RecordingError::MissingPose`] if `poses.txt` has fewer lines than there are PCD
    /// files (extra lines are ignored).
    pub fn open(dir: &Path) -> Result<Self, RecordingError> {
        let folder = ScanFolder::open(dir, "pcd", &dir.join(POSES_FILE))?;
        Ok(PcdFolderReader { folder })
    }

    /// Number of PCD files.
    #[must_use]
    pub fn len(&self) -> usize {
        self.folder.scans.len()
    }

    /// True if the folder holds no `.pcd` files.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.folder.scans.is_empty()
    }

    /// Total number of frames (always known).
    #[must_use]
    pub fn len_hint(&self) -> Option<usize> {
        Some(self.len())
    }

    /// The PCD files, in frame order.
    #[must_use]
    pub fn scan_paths(&self) -> &[PathBuf] {
        &self.folder.scans
    }

    /// The pose of each file, in frame order.
    #[must_use]
    pub fn poses(&self) -> &[Pose] {
        &self.folder.poses
    }

    /// Reads frame `index` (random access; does not move the iterator), or `None` if out of
    /// range.
    #[must_use]
    pub fn frame(&self, index: usize) -> Option<Result<Frame, RecordingError>> {
        self.folder.frame(index, read_pcd_file)
    }
}

impl Iterator for PcdFolderReader {
    type Item = Result<Frame, RecordingError>;

    fn next(&mut self) -> Option<Self::Item> {
        self.folder.next_frame(read_pcd_file)
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        (0, Some(self.folder.remaining()))
    }
}

impl FusedIterator for PcdFolderReader {}

/// Reads the x, y, z of every finite point of a PCD file (sensor frame, metres).
///
/// # Errors
/// As [`read_pcd_from`], with file offsets.
pub fn read_pcd_file(path: &Path) -> Result<Vec<[f32; 3]>, RecordingError> {
    let file = File::open(path).map_err(|e| RecordingError::io(path, e))?;
    read_pcd_from(file, path)
}

/// Reads the x, y, z of every finite point of a PCD stream (named [`STREAM_NAME`] in
/// errors). Offsets in errors count from the stream start.
///
/// # Errors
/// As [`read_pcd_from`].
pub fn read_pcd<R: std::io::Read>(reader: R) -> Result<Vec<[f32; 3]>, RecordingError> {
    read_pcd_from(reader, Path::new(STREAM_NAME))
}

/// Reads the x, y, z of every finite point of a PCD stream, naming it `path` in errors.
///
/// # Errors
/// [`RecordingError::PcdHeader`] for a malformed or inconsistent header line,
/// [`RecordingError::PcdUnsupported`] if x, y or z is missing or not `F` 4/8 with count 1,
/// [`RecordingError::PcdAsciiData`] for a malformed ascii data line,
/// [`RecordingError::Truncated`] if the data ends early, [`RecordingError::BadCount`] if the
/// compressed block's sizes contradict the header, [`RecordingError::Lzf`] for a corrupt
/// LZF stream, or [`RecordingError::Io`].
pub fn read_pcd_from<R: std::io::Read>(
    reader: R,
    path: &Path,
) -> Result<Vec<[f32; 3]>, RecordingError> {
    let mut src = Counted::new(reader);
    let mut line = 0usize;
    let header = read_header(&mut src, path, &mut line)?;
    match header.data {
        DataKind::Ascii => read_ascii(&mut src, path, &header, line),
        DataKind::Binary => read_binary(&mut src, path, &header),
        DataKind::BinaryCompressed => read_compressed(&mut src, path, &header),
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum DataKind {
    Ascii,
    Binary,
    BinaryCompressed,
}

#[derive(Debug, Clone)]
struct FieldSpec {
    /// Bytes per element.
    size: u64,
    /// Elements per point.
    count: u64,
    /// Named `_`: padding, which PCL leaves out of `binary_compressed` data.
    padding: bool,
}

/// Where x, y or z is within a point.
#[derive(Debug, Clone, Copy)]
struct Coord {
    /// Index into `Header::fields`.
    field: usize,
    /// True for 8-byte values.
    wide: bool,
}

#[derive(Debug)]
struct Header {
    fields: Vec<FieldSpec>,
    xyz: [Coord; 3],
    points: u64,
    /// Bytes per point in `binary_compressed` data: the sum of size * count over all fields
    /// but padding ones.
    compressed_record: u64,
    data: DataKind,
}

/// A header value with the 1-based line it was on.
type AtLine<T> = Option<(usize, T)>;

#[derive(Debug, Default)]
struct HeaderLines {
    version: AtLine<()>,
    fields: AtLine<Vec<String>>,
    sizes: AtLine<Vec<u64>>,
    types: AtLine<Vec<u8>>,
    counts: AtLine<Vec<u64>>,
    width: AtLine<u64>,
    height: AtLine<u64>,
    viewpoint: AtLine<()>,
    points: AtLine<u64>,
}

fn set_once<T>(
    slot: &mut AtLine<T>,
    line: usize,
    key: &str,
    value: T,
    err: &impl Fn(usize, String) -> RecordingError,
) -> Result<(), RecordingError> {
    if let Some((first, _)) = slot {
        return Err(err(line, format!("{key} repeated (first on line {first})")));
    }
    *slot = Some((line, value));
    Ok(())
}

fn read_header<R: std::io::Read>(
    src: &mut Counted<R>,
    path: &Path,
    line: &mut usize,
) -> Result<Header, RecordingError> {
    let err = |line: usize, reason: String| RecordingError::PcdHeader {
        path: path.to_path_buf(),
        line,
        reason,
    };
    let mut h = HeaderLines::default();
    let mut buf = Vec::new();
    loop {
        buf.clear();
        let cap = u64::try_from(MAX_HEADER_LINE).unwrap_or(u64::MAX);
        let n = src
            .read_line(cap, &mut buf)
            .map_err(|e| RecordingError::io(path, e))?;
        if n == 0 {
            return Err(RecordingError::Truncated {
                path: path.to_path_buf(),
                offset: src.offset(),
                field: "the PCD header (no DATA line)".to_owned(),
            });
        }
        *line += 1;
        let l = *line;
        if buf.len() >= MAX_HEADER_LINE && !buf.ends_with(b"\n") {
            return Err(err(l, "header line is longer than 64 KiB".to_owned()));
        }
        let Ok(text) = std::str::from_utf8(&buf) else {
            return Err(err(l, "header line is not UTF-8 text".to_owned()));
        };
        let text = text.trim();
        if text.is_empty() || text.starts_with('#') {
            continue;
        }
        let mut tokens = text.split_whitespace();
        let key = tokens.next().unwrap_or_default();
        let values: Vec<&str> = tokens.collect();
        let need_values = |what: &str| {
            if values.is_empty() {
                Err(err(l, format!("{key} has no values ({what} expected)")))
            } else {
                Ok(())
            }
        };
        let positive = |token: &str| -> Result<u64, RecordingError> {
            match token.parse::<u64>() {
                Ok(v) if v > 0 => Ok(v),
                _ => Err(err(
                    l,
                    format!("{key}: {token:?} is not a positive integer"),
                )),
            }
        };
        let single = |what: &str| -> Result<u64, RecordingError> {
            match values.as_slice() {
                [v] => v
                    .parse::<u64>()
                    .map_err(|_| err(l, format!("{key}: {v:?} is not a {what}"))),
                _ => Err(err(
                    l,
                    format!("{key} needs exactly one value, found {}", values.len()),
                )),
            }
        };
        match key {
            "VERSION" => set_once(&mut h.version, l, key, (), &err)?,
            "FIELDS" => {
                need_values("field names")?;
                let names = values.iter().map(|s| (*s).to_owned()).collect();
                set_once(&mut h.fields, l, key, names, &err)?;
            }
            "SIZE" => {
                need_values("byte sizes")?;
                let sizes = values
                    .iter()
                    .map(|t| positive(t))
                    .collect::<Result<_, _>>()?;
                set_once(&mut h.sizes, l, key, sizes, &err)?;
            }
            "TYPE" => {
                need_values("types")?;
                let mut types = Vec::with_capacity(values.len());
                for t in &values {
                    match *t {
                        "F" | "I" | "U" => types.push(t.as_bytes().first().copied().unwrap_or(0)),
                        _ => return Err(err(l, format!("TYPE: {t:?} is not F, I or U"))),
                    }
                }
                set_once(&mut h.types, l, key, types, &err)?;
            }
            "COUNT" => {
                need_values("element counts")?;
                let counts = values
                    .iter()
                    .map(|t| positive(t))
                    .collect::<Result<_, _>>()?;
                set_once(&mut h.counts, l, key, counts, &err)?;
            }
            "WIDTH" => {
                let v = single("non-negative integer")?;
                set_once(&mut h.width, l, key, v, &err)?;
            }
            "HEIGHT" => {
                let v = single("non-negative integer")?;
                set_once(&mut h.height, l, key, v, &err)?;
            }
            "POINTS" => {
                let v = single("non-negative integer")?;
                set_once(&mut h.points, l, key, v, &err)?;
            }
            "VIEWPOINT" => {
                let ok = values.len() == 7 && values.iter().all(|v| v.parse::<f64>().is_ok());
                if !ok {
                    return Err(err(
                        l,
                        "VIEWPOINT needs 7 numbers (tx ty tz qw qx qy qz)".to_owned(),
                    ));
                }
                set_once(&mut h.viewpoint, l, key, (), &err)?;
            }
            "DATA" => {
                let data = match values.as_slice() {
                    ["ascii"] => DataKind::Ascii,
                    ["binary"] => DataKind::Binary,
                    ["binary_compressed"] => DataKind::BinaryCompressed,
                    _ => {
                        return Err(err(
                            l,
                            format!(
                                "DATA {:?} is not supported (ascii, binary or binary_compressed)",
                                values.join(" ")
                            ),
                        ))
                    }
                };
                return finish_header(h, data, l, path);
            }
            _ => return Err(err(l, format!("unknown header keyword {key:?}"))),
        }
    }
}

/// Checks the collected header lines for consistency once `DATA` is reached.
fn finish_header(
    h: HeaderLines,
    data: DataKind,
    data_line: usize,
    path: &Path,
) -> Result<Header, RecordingError> {
    let err = |line: usize, reason: String| RecordingError::PcdHeader {
        path: path.to_path_buf(),
        line,
        reason,
    };
    let (fields_line, names) = h
        .fields
        .ok_or_else(|| err(data_line, "no FIELDS line before DATA".to_owned()))?;
    let n = names.len();
    let (size_line, sizes) = h
        .sizes
        .ok_or_else(|| err(data_line, "no SIZE line before DATA".to_owned()))?;
    let (type_line, types) = h
        .types
        .ok_or_else(|| err(data_line, "no TYPE line before DATA".to_owned()))?;
    let (count_line, counts) = h.counts.unwrap_or((fields_line, vec![1; n]));
    for (key, line, len) in [
        ("SIZE", size_line, sizes.len()),
        ("TYPE", type_line, types.len()),
        ("COUNT", count_line, counts.len()),
    ] {
        if len != n {
            return Err(err(
                line,
                format!("{key} has {len} values but FIELDS names {n} fields"),
            ));
        }
    }
    let (width_line, width) = h
        .width
        .ok_or_else(|| err(data_line, "no WIDTH line before DATA".to_owned()))?;
    let (height_line, height) = h.height.unwrap_or((width_line, 1));
    let wh = width
        .checked_mul(height)
        .ok_or_else(|| err(height_line, "WIDTH * HEIGHT overflows".to_owned()))?;
    let points = match h.points {
        Some((line, p)) if p != wh => {
            return Err(err(
                line,
                format!("POINTS {p} differs from WIDTH * HEIGHT = {width} * {height} = {wh}"),
            ))
        }
        _ => wh,
    };

    let mut fields = Vec::with_capacity(n);
    let mut record = 0u64;
    let mut compressed_record = 0u64;
    for ((name, &size), &count) in names.iter().zip(&sizes).zip(&counts) {
        let bytes = size
            .checked_mul(count)
            .ok_or_else(|| err(size_line, "the point record size overflows".to_owned()))?;
        record = record
            .checked_add(bytes)
            .ok_or_else(|| err(size_line, "the point record size overflows".to_owned()))?;
        let padding = name == "_";
        if !padding {
            // Cannot overflow: compressed_record <= record.
            compressed_record = compressed_record.saturating_add(bytes);
        }
        fields.push(FieldSpec {
            size,
            count,
            padding,
        });
    }

    let unsupported = |line: usize, field: &str, reason: String| RecordingError::PcdUnsupported {
        path: path.to_path_buf(),
        line,
        field: field.to_owned(),
        reason,
    };
    let mut xyz = [Coord {
        field: 0,
        wide: false,
    }; 3];
    for (slot, axis) in xyz.iter_mut().zip(["x", "y", "z"]) {
        let mut found = names.iter().enumerate().filter(|(_, name)| *name == axis);
        let Some((i, _)) = found.next() else {
            return Err(unsupported(
                fields_line,
                axis,
                "required field is missing from FIELDS".to_owned(),
            ));
        };
        if found.next().is_some() {
            return Err(unsupported(
                fields_line,
                axis,
                "appears more than once in FIELDS".to_owned(),
            ));
        }
        if types.get(i) != Some(&b'F') {
            return Err(unsupported(
                type_line,
                axis,
                "TYPE must be F (floating point)".to_owned(),
            ));
        }
        let wide = match sizes.get(i) {
            Some(4) => false,
            Some(8) => true,
            _ => {
                return Err(unsupported(
                    size_line,
                    axis,
                    "SIZE must be 4 or 8".to_owned(),
                ))
            }
        };
        if counts.get(i) != Some(&1) {
            return Err(unsupported(count_line, axis, "COUNT must be 1".to_owned()));
        }
        *slot = Coord { field: i, wide };
    }
    Ok(Header {
        fields,
        xyz,
        points,
        compressed_record,
        data,
    })
}

fn reserve_for(points: u64) -> usize {
    usize::try_from(points).map_or(MAX_RESERVE_POINTS, |p| p.min(MAX_RESERVE_POINTS))
}

fn push_finite(points: &mut Vec<[f32; 3]>, p: [f32; 3]) {
    if p.iter().all(|c| c.is_finite()) {
        points.push(p);
    }
}

#[allow(clippy::cast_possible_truncation)]
fn decode(bytes: [u8; 8], wide: bool) -> f32 {
    if wide {
        f64::from_le_bytes(bytes) as f32
    } else {
        let [a, b, c, d, ..] = bytes;
        f32::from_le_bytes([a, b, c, d])
    }
}

fn read_ascii<R: std::io::Read>(
    src: &mut Counted<R>,
    path: &Path,
    h: &Header,
    mut line: usize,
) -> Result<Vec<[f32; 3]>, RecordingError> {
    let err = |line: usize, reason: String| RecordingError::PcdAsciiData {
        path: path.to_path_buf(),
        line,
        reason,
    };
    // Token index of the first element of each field.
    let mut starts = Vec::with_capacity(h.fields.len());
    let mut tokens = 0u64;
    for f in &h.fields {
        starts.push(tokens);
        tokens = tokens.saturating_add(f.count);
    }
    let coord_tokens = h
        .xyz
        .map(|c| (starts.get(c.field).copied().unwrap_or(u64::MAX), c.wide));
    let mut points = Vec::with_capacity(reserve_for(h.points));
    let mut buf = Vec::new();
    let mut read = 0u64;
    while read < h.points {
        buf.clear();
        let cap = u64::try_from(MAX_DATA_LINE).unwrap_or(u64::MAX);
        let n = src
            .read_line(cap, &mut buf)
            .map_err(|e| RecordingError::io(path, e))?;
        if n == 0 {
            return Err(RecordingError::Truncated {
                path: path.to_path_buf(),
                offset: src.offset(),
                field: format!("PCD ascii point {read} of {}", h.points),
            });
        }
        line += 1;
        if buf.len() >= MAX_DATA_LINE && !buf.ends_with(b"\n") {
            return Err(err(line, "line is longer than 1 MiB".to_owned()));
        }
        let Ok(text) = std::str::from_utf8(&buf) else {
            return Err(err(line, "line is not UTF-8 text".to_owned()));
        };
        let text = text.trim();
        if text.is_empty() {
            continue;
        }
        let mut p = [0f32; 3];
        let mut found = 0u64;
        for (k, token) in text.split_whitespace().enumerate() {
            let k = u64::try_from(k).unwrap_or(u64::MAX);
            found = k.saturating_add(1);
            for (axis, &(at, wide)) in coord_tokens.iter().enumerate() {
                if at != k {
                    continue;
                }
                let value = if wide {
                    #[allow(clippy::cast_possible_truncation)]
                    token.parse::<f64>().map(|v| v as f32).ok()
                } else {
                    token.parse::<f32>().ok()
                };
                let name = ["x", "y", "z"].get(axis).copied().unwrap_or("?");
                let value = value
                    .ok_or_else(|| err(line, format!("field {name}: {token:?} is not a number")))?;
                if let Some(slot) = p.get_mut(axis) {
                    *slot = value;
                }
            }
        }
        if found != tokens {
            return Err(err(
                line,
                format!("expected {tokens} values (point {read}), found {found}"),
            ));
        }
        read += 1;
        push_finite(&mut points, p);
    }
    Ok(points)
}

/// One step of a binary point record.
#[derive(Debug, Clone, Copy)]
enum Seg {
    Skip(u64),
    Coord { axis: usize, wide: bool },
}

fn read_binary<R: std::io::Read>(
    src: &mut Counted<R>,
    path: &Path,
    h: &Header,
) -> Result<Vec<[f32; 3]>, RecordingError> {
    let mut segs: Vec<Seg> = Vec::with_capacity(h.fields.len());
    for (i, f) in h.fields.iter().enumerate() {
        if let Some(axis) = h.xyz.iter().position(|c| c.field == i) {
            segs.push(Seg::Coord {
                axis,
                wide: f.size == 8,
            });
        } else {
            // size * count fits: the record size was computed with checked arithmetic.
            let bytes = f.size.saturating_mul(f.count);
            match segs.last_mut() {
                Some(Seg::Skip(n)) => *n = n.saturating_add(bytes),
                _ => segs.push(Seg::Skip(bytes)),
            }
        }
    }
    let truncated = |src: &Counted<R>, i: u64| RecordingError::Truncated {
        path: path.to_path_buf(),
        offset: src.offset(),
        field: format!("PCD binary point {i} of {}", h.points),
    };
    let mut points = Vec::with_capacity(reserve_for(h.points));
    // Every record holds x, y and z, so each iteration consumes at least 12 bytes and a
    // bogus POINTS count ends at the end of the stream.
    for i in 0..h.points {
        let mut p = [0f32; 3];
        for seg in &segs {
            match *seg {
                Seg::Skip(n) => {
                    let got = src.skip(n).map_err(|e| RecordingError::io(path, e))?;
                    if got < n {
                        return Err(truncated(src, i));
                    }
                }
                Seg::Coord { axis, wide } => {
                    let mut bytes = [0u8; 8];
                    let want = if wide { 8 } else { 4 };
                    let slice = bytes.get_mut(..want).unwrap_or_default();
                    let got = src.fill(slice).map_err(|e| RecordingError::io(path, e))?;
                    if got < want {
                        return Err(truncated(src, i));
                    }
                    if let Some(slot) = p.get_mut(axis) {
                        *slot = decode(bytes, wide);
                    }
                }
            }
        }
        push_finite(&mut points, p);
    }
    Ok(points)
}

fn read_compressed<R: std::io::Read>(
    src: &mut Counted<R>,
    path: &Path,
    h: &Header,
) -> Result<Vec<[f32; 3]>, RecordingError> {
    let sizes_offset = src.offset();
    let sizes = src
        .array::<8>()
        .map_err(|e| RecordingError::io(path, e))?
        .map_err(|_| RecordingError::Truncated {
            path: path.to_path_buf(),
            offset: src.offset(),
            field: "the binary_compressed sizes (u32 compressed, u32 uncompressed)".to_owned(),
        })?;
    let [c0, c1, c2, c3, u0, u1, u2, u3] = sizes;
    let compressed = u32::from_le_bytes([c0, c1, c2, c3]);
    let uncompressed = u32::from_le_bytes([u0, u1, u2, u3]);
    let bad_count =
        |offset: u64, field: &str, count: u64, reason: String| RecordingError::BadCount {
            path: path.to_path_buf(),
            offset,
            field: field.to_owned(),
            count,
            reason,
        };
    let expected = h.points.checked_mul(h.compressed_record);
    if expected != Some(u64::from(uncompressed)) {
        let described = expected.map_or_else(
            || "more than u64::MAX bytes".to_owned(),
            |e| format!("{e} bytes"),
        );
        return Err(bad_count(
            sizes_offset.saturating_add(4),
            "the uncompressed size",
            u64::from(uncompressed),
            format!(
                "the header describes {} points of {} bytes = {described}",
                h.points, h.compressed_record
            ),
        ));
    }
    let data_offset = src.offset();
    let mut comp = Vec::new();
    let got = src
        .read_up_to(u64::from(compressed), &mut comp)
        .map_err(|e| RecordingError::io(path, e))?;
    if u64::try_from(got).ok() != Some(u64::from(compressed)) {
        return Err(RecordingError::Truncated {
            path: path.to_path_buf(),
            offset: src.offset(),
            field: format!("the binary_compressed data ({compressed} bytes declared)"),
        });
    }
    if u64::from(uncompressed) > u64::from(compressed).saturating_mul(LZF_MAX_RATIO) {
        return Err(bad_count(
            sizes_offset.saturating_add(4),
            "the uncompressed size",
            u64::from(uncompressed),
            format!("LZF cannot expand {compressed} bytes that far"),
        ));
    }
    let out_len = usize::try_from(uncompressed).map_err(|_| {
        bad_count(
            sizes_offset.saturating_add(4),
            "the uncompressed size",
            u64::from(uncompressed),
            "does not fit in memory".to_owned(),
        )
    })?;
    let raw = lzf_decompress(&comp, out_len).map_err(|e| RecordingError::Lzf {
        path: path.to_path_buf(),
        offset: data_offset.saturating_add(u64::try_from(e.offset).unwrap_or(u64::MAX)),
        reason: e.reason,
    })?;

    // Field j's block starts at points * (bytes per point of the fields before j). Every
    // offset below is < raw.len() = points * record, so usize arithmetic cannot overflow.
    let n = usize::try_from(h.points).unwrap_or(0);
    let mut block_starts = Vec::with_capacity(h.fields.len());
    let mut before = 0usize;
    for f in &h.fields {
        block_starts.push(before.saturating_mul(n));
        if f.padding {
            continue;
        }
        let bytes = usize::try_from(f.size.saturating_mul(f.count)).unwrap_or(usize::MAX);
        before = before.saturating_add(bytes);
    }
    let blocks = h.xyz.map(|c| {
        let start = block_starts.get(c.field).copied().unwrap_or(usize::MAX);
        (start, if c.wide { 8usize } else { 4 }, c.wide)
    });
    let mut points = Vec::with_capacity(n.min(MAX_RESERVE_POINTS));
    for i in 0..n {
        let mut p = [0f32; 3];
        for (slot, &(start, size, wide)) in p.iter_mut().zip(&blocks) {
            let at = start.saturating_add(i.saturating_mul(size));
            let Some(src_bytes) = raw.get(at..at.saturating_add(size)) else {
                // Unreachable: the decompressed length was checked against the header.
                return Err(RecordingError::Lzf {
                    path: path.to_path_buf(),
                    offset: data_offset,
                    reason: "decompressed data is shorter than the header describes".to_owned(),
                });
            };
            let mut bytes = [0u8; 8];
            for (d, s) in bytes.iter_mut().zip(src_bytes) {
                *d = *s;
            }
            *slot = decode(bytes, wide);
        }
        push_finite(&mut points, p);
    }
    Ok(points)
}

/// A corrupt LZF stream: where and why.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("byte {offset} of the LZF stream: {reason}")]
pub struct LzfError {
    /// Offset in the compressed input of the offending control byte (or of its end).
    pub offset: usize,
    /// What is wrong.
    pub reason: String,
}

/// Decompresses an LZF stream (liblzf's format, as PCL's `binary_compressed` uses) that must
/// decompress to exactly `out_len` bytes.
///
/// Format: a control byte `c`; if `c < 32`, `c + 1` literal bytes follow; otherwise it is a
/// back-reference of length `(c >> 5) + 2` (if `c >> 5 == 7`, the next byte is added to the
/// length) and offset `((c & 31) << 8) + next byte + 1` back from the end of the output;
/// overlapping copies repeat bytes.
///
/// Never reads outside `input`, never writes more than `out_len` bytes, and never refers
/// before the start of the output.
///
/// # Errors
/// [`LzfError`] naming the control byte of the first bad instruction, or the end of the
/// input if the output is shorter than `out_len`.
pub fn lzf_decompress(input: &[u8], out_len: usize) -> Result<Vec<u8>, LzfError> {
    let mut out: Vec<u8> = Vec::with_capacity(out_len);
    let mut ip = 0usize;
    let fail = |offset: usize, reason: String| LzfError { offset, reason };
    while let Some(&ctrl) = input.get(ip) {
        let at = ip;
        ip += 1;
        if ctrl < 32 {
            let len = usize::from(ctrl) + 1;
            let Some(lit) = input.get(ip..ip.saturating_add(len)) else {
                return Err(fail(
                    at,
                    format!(
                        "literal run of {len} bytes passes the end of the input ({} bytes)",
                        input.len()
                    ),
                ));
            };
            if len > out_len - out.len() {
                return Err(fail(
                    at,
                    format!("output would exceed the declared {out_len} bytes"),
                ));
            }
            out.extend_from_slice(lit);
            ip += len;
        } else {
            let mut len = usize::from(ctrl >> 5);
            if len == 7 {
                let Some(&extra) = input.get(ip) else {
                    return Err(fail(at, "back-reference length byte is missing".to_owned()));
                };
                len += usize::from(extra);
                ip += 1;
            }
            len += 2;
            let Some(&low) = input.get(ip) else {
                return Err(fail(at, "back-reference offset byte is missing".to_owned()));
            };
            ip += 1;
            let distance = (usize::from(ctrl & 0x1f) << 8) + usize::from(low) + 1;
            if distance > out.len() {
                return Err(fail(
                    at,
                    format!(
                        "back-reference {distance} bytes back, but only {} bytes are decoded",
                        out.len()
                    ),
                ));
            }
            if len > out_len - out.len() {
                return Err(fail(
                    at,
                    format!("output would exceed the declared {out_len} bytes"),
                ));
            }
            let start = out.len() - distance;
            for k in start..start + len {
                // `k < out.len()` always holds: out grows by one byte per step.
                let Some(&b) = out.get(k) else {
                    return Err(fail(at, "back-reference outside the output".to_owned()));
                };
                out.push(b);
            }
        }
    }
    if out.len() != out_len {
        return Err(fail(
            input.len(),
            format!(
                "stream ends after {} decompressed bytes, {out_len} declared",
                out.len()
            ),
        ));
    }
    Ok(out)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn lzf_literals_and_references() {
        // "abc" literal, then a 6-byte overlapping copy from 3 back: "abcabcabc".
        let input = [2, b'a', b'b', b'c', 4 << 5, 2];
        assert_eq!(lzf_decompress(&input, 9).unwrap(), b"abcabcabc");
        // Long reference: length 7 + 3 + 2 = 12 from 1 back.
        let input = [0, b'z', 7 << 5, 3, 0];
        assert_eq!(lzf_decompress(&input, 13).unwrap(), vec![b'z'; 13]);
        assert!(lzf_decompress(&[], 0).unwrap().is_empty());
    }

    #[test]
    fn lzf_rejects_corruption() {
        let e = lzf_decompress(&[5, 1, 2], 6).unwrap_err();
        assert_eq!(e.offset, 0);
        let e = lzf_decompress(&[0, 1, 1 << 5, 5], 10).unwrap_err();
        assert_eq!(e.offset, 2, "{e}");
        assert!(e.reason.contains("back"), "{e}");
        let e = lzf_decompress(&[0, 1, 7 << 5], 10).unwrap_err();
        assert!(e.reason.contains("length byte"), "{e}");
        let e = lzf_decompress(&[0, 1, 1 << 5], 10).unwrap_err();
        assert!(e.reason.contains("offset byte"), "{e}");
        let e = lzf_decompress(&[1, 1, 2], 1).unwrap_err();
        assert!(e.reason.contains("exceed"), "{e}");
        let e = lzf_decompress(&[0, 1, 1 << 5, 0], 2).unwrap_err();
        assert!(e.reason.contains("exceed"), "{e}");
        let e = lzf_decompress(&[0, 1], 2).unwrap_err();
        assert_eq!(e.offset, 2);
        // Every prefix of a valid stream fails cleanly.
        let input = [2, b'a', b'b', b'c', 7 << 5, 1, 2, 0, b'x'];
        let full = lzf_decompress(&input, 14).unwrap();
        assert_eq!(full, b"abcabcabcabcax");
        for cut in 0..input.len() {
            assert!(lzf_decompress(&input[..cut], 14).is_err());
        }
    }

    #[test]
    fn header_errors() {
        let cases: &[(&str, &str)] = &[
            (
                "FIELDS x y z\nSIZE 4 4\nTYPE F F F\nWIDTH 1\nDATA ascii\n",
                "line 2",
            ),
            (
                "FIELDS x y\nSIZE 4 4\nTYPE F F\nWIDTH 1\nDATA ascii\n",
                "field z",
            ),
            (
                "FIELDS x y z\nSIZE 4 4 4\nTYPE F F I\nWIDTH 1\nDATA ascii\n",
                "line 3",
            ),
            (
                "FIELDS x y z\nSIZE 4 4 2\nTYPE F F F\nWIDTH 1\nDATA ascii\n",
                "SIZE must",
            ),
            (
                "FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1\nDATA foo\n",
                "line 5",
            ),
            (
                "FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nDATA ascii\n",
                "no WIDTH",
            ),
            (
                "FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 2\nPOINTS 3\nDATA ascii\n",
                "line 5",
            ),
            ("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1\n", "no DATA"),
            ("FIELDS x y z\nSIZE 4 4 4\nBOGUS 1\n", "line 3"),
            (
                "FIELDS x x y z\nSIZE 4 4 4 4\nTYPE F F F F\nWIDTH 1\nDATA ascii\n",
                "more than",
            ),
            (
                "FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 2 1\nWIDTH 1\nDATA ascii\n",
                "line 4",
            ),
            ("FIELDS x y z\nFIELDS x y z\n", "repeated"),
            ("FIELDS x y z\nSIZE 4 0 4\n", "positive"),
        ];
        for (text, needle) in cases {
            let err = read_pcd(text.as_bytes()).unwrap_err();
            assert!(err.to_string().contains(needle), "{text:?}: {err}");
        }
    }

    #[test]
    fn padding_fields_are_in_binary_records_but_not_in_compressed_planes() {
        let header = |data: &str| {
            format!(
                "FIELDS x _ y z\nSIZE 4 1 4 8\nTYPE F U F F\nCOUNT 1 3 1 1\nWIDTH 2\n\
                 HEIGHT 1\nPOINTS 2\nDATA {data}\n"
            )
        };
        let pts = [[1.0f32, 2.0, 3.0], [-4.0, 5.5, 0.125]];
        let mut binary = header("binary").into_bytes();
        for p in &pts {
            binary.extend_from_slice(&p[0].to_le_bytes());
            binary.extend_from_slice(&[0xaa; 3]);
            binary.extend_from_slice(&p[1].to_le_bytes());
            binary.extend_from_slice(&f64::from(p[2]).to_le_bytes());
        }
        assert_eq!(read_pcd(binary.as_slice()).unwrap(), pts.to_vec());

        let mut planes = Vec::new();
        for p in &pts {
            planes.extend_from_slice(&p[0].to_le_bytes());
        }
        for p in &pts {
            planes.extend_from_slice(&p[1].to_le_bytes());
        }
        for p in &pts {
            planes.extend_from_slice(&f64::from(p[2]).to_le_bytes());
        }
        assert_eq!(planes.len(), 32);
        let mut lzf = vec![31];
        lzf.extend_from_slice(&planes);
        let mut compressed = header("binary_compressed").into_bytes();
        compressed.extend_from_slice(&33u32.to_le_bytes());
        compressed.extend_from_slice(&32u32.to_le_bytes());
        compressed.extend_from_slice(&lzf);
        assert_eq!(read_pcd(compressed.as_slice()).unwrap(), pts.to_vec());
    }

    #[test]
    fn ascii_with_skipped_fields_and_nan() {
        let text = "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z normal rgb\nSIZE 4 8 4 4 4\n\
                    TYPE F F F F U\nCOUNT 1 1 1 3 1\nWIDTH 3\nHEIGHT 1\n\
                    VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 3\nDATA ascii\n\
                    1 2 3 0 0 1 255\nnan nan nan 0 0 1 0\n\n-1.5 0.25 1e-3 0 0 1 7\n";
        let pts = read_pcd(text.as_bytes()).unwrap();
        assert_eq!(pts, vec![[1.0, 2.0, 3.0], [-1.5, 0.25, 1e-3]]);
        let err = read_pcd(text.replace("0.25", "zz").as_bytes()).unwrap_err();
        assert!(err.to_string().contains("line 15"), "{err}");
        let err = read_pcd(text.replace(" 7\n", "\n").as_bytes()).unwrap_err();
        assert!(err.to_string().contains("found 6"), "{err}");
    }
}
