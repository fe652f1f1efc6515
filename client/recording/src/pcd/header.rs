//! The PCD header: keyword lines up to `DATA`, checked for consistency into a [`Header`].

use std::path::Path;

use crate::stream::Counted;
use crate::RecordingError;

/// Longest accepted header line, bytes.
const MAX_HEADER_LINE: usize = 64 * 1024;

/// How the points follow the header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum DataKind {
    /// `DATA ascii`.
    Ascii,
    /// `DATA binary`.
    Binary,
    /// `DATA binary_compressed`.
    BinaryCompressed,
}

/// One field of `FIELDS`, with its `SIZE` and `COUNT`.
#[derive(Debug, Clone)]
pub(super) struct FieldSpec {
    /// Bytes per element.
    pub(super) size: u64,
    /// Elements per point.
    pub(super) count: u64,
    /// Named `_`: padding, which PCL leaves out of `binary_compressed` data.
    pub(super) padding: bool,
}

/// Where x, y or z is within a point.
#[derive(Debug, Clone, Copy)]
pub(super) struct Coord {
    /// Index into `Header::fields`.
    pub(super) field: usize,
    /// True for 8-byte values.
    pub(super) wide: bool,
}

/// A checked header: the fields, where x, y and z are, the point count and the data layout.
#[derive(Debug)]
pub(super) struct Header {
    /// The fields, in `FIELDS` order.
    pub(super) fields: Vec<FieldSpec>,
    /// Where x, y and z are.
    pub(super) xyz: [Coord; 3],
    /// `WIDTH * HEIGHT` (and `POINTS`, which must agree).
    pub(super) points: u64,
    /// Bytes per point in `binary_compressed` data: the sum of size * count over all fields
    /// but padding ones.
    pub(super) compressed_record: u64,
    /// The `DATA` line.
    pub(super) data: DataKind,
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

/// Reads header lines up to and including `DATA`, counting them in `line`, and checks
/// them.
pub(super) fn read_header<R: std::io::Read>(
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
        *line += 1;
        let l = *line;
        let bad_line = |reason: &str| err(l, format!("header {reason}"));
        let Some(text) = src.text_line(MAX_HEADER_LINE, &mut buf, path, bad_line)? else {
            return Err(RecordingError::Truncated {
                path: path.to_path_buf(),
                offset: src.offset(),
                field: "the PCD header (no DATA line)".to_owned(),
            });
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
        // One or more positive integers (`what` they are, for the error without any).
        let positives = |what: &str| -> Result<Vec<u64>, RecordingError> {
            need_values(what)?;
            values.iter().map(|t| positive(t)).collect()
        };
        // Exactly one non-negative integer.
        let count = || -> Result<u64, RecordingError> {
            match values.as_slice() {
                [v] => v
                    .parse::<u64>()
                    .map_err(|_| err(l, format!("{key}: {v:?} is not a non-negative integer"))),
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
                let sizes = positives("byte sizes")?;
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
                let counts = positives("element counts")?;
                set_once(&mut h.counts, l, key, counts, &err)?;
            }
            "WIDTH" => set_once(&mut h.width, l, key, count()?, &err)?,
            "HEIGHT" => set_once(&mut h.height, l, key, count()?, &err)?,
            "POINTS" => set_once(&mut h.points, l, key, count()?, &err)?,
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

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use crate::pcd::read_pcd;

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
}
