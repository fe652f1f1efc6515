//! The PCD data sections after the header: `ascii`, `binary` and `binary_compressed`.

use std::path::Path;

use super::header::Header;
use crate::lzf;
use crate::stream::Counted;
use crate::RecordingError;

/// Longest accepted `DATA ascii` line, bytes.
const MAX_DATA_LINE: usize = 1024 * 1024;
/// Largest number of points reserved up front; vectors grow as points are really read.
const MAX_RESERVE_POINTS: usize = 1 << 16;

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

/// Reads `DATA ascii` points: one line per point, values separated by whitespace;
/// `line` is the number of the header's last line.
pub(super) fn read_ascii<R: std::io::Read>(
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
        line += 1;
        let bad_line = |reason: &str| err(line, reason.to_owned());
        let Some(text) = src.text_line(MAX_DATA_LINE, &mut buf, path, bad_line)? else {
            return Err(RecordingError::Truncated {
                path: path.to_path_buf(),
                offset: src.offset(),
                field: format!("PCD ascii point {read} of {}", h.points),
            });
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

/// Reads `DATA binary` points: `POINTS` records of the fields in `FIELDS` order.
pub(super) fn read_binary<R: std::io::Read>(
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

/// Reads `DATA binary_compressed` points: the two sizes, then an LZF stream of the
/// fields' planes.
pub(super) fn read_compressed<R: std::io::Read>(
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
    if u64::from(uncompressed) > u64::from(compressed).saturating_mul(lzf::MAX_EXPANSION) {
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
    let raw = lzf::decompress(&comp, out_len).map_err(|e| RecordingError::Lzf {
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

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use crate::pcd::read_pcd;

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
