//! `sensor_msgs/msg/PointCloud2` to sensor-frame points.

use super::msg::{PointCloud2, PointField};

/// A `PointField` datatype (`sensor_msgs/msg/PointField` constants 1..=8).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Datatype {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Datatype {
    fn from_ros(code: u8) -> Option<Datatype> {
        Some(match code {
            1 => Datatype::I8,
            2 => Datatype::U8,
            3 => Datatype::I16,
            4 => Datatype::U16,
            5 => Datatype::I32,
            6 => Datatype::U32,
            7 => Datatype::F32,
            8 => Datatype::F64,
            _ => return None,
        })
    }

    /// Bytes per element.
    fn size(self) -> usize {
        match self {
            Datatype::I8 | Datatype::U8 => 1,
            Datatype::I16 | Datatype::U16 => 2,
            Datatype::I32 | Datatype::U32 | Datatype::F32 => 4,
            Datatype::F64 => 8,
        }
    }
}

/// Where one coordinate lies in a point record.
#[derive(Debug, Clone, Copy)]
struct Coordinate {
    offset: usize,
    datatype: Datatype,
}

impl Coordinate {
    /// The coordinate of the record `point` (at least `offset + size` bytes, as checked by
    /// [`layout`]) as f32: integers convert exactly or to the nearest f32, an f64 rounds to
    /// the nearest f32 (a finite f64 beyond f32's range becomes infinite).
    #[allow(clippy::cast_possible_truncation, clippy::cast_precision_loss)]
    fn read(self, point: &[u8], big_endian: bool) -> Option<f32> {
        let bytes = point.get(self.offset..self.offset + self.datatype.size())?;
        macro_rules! num {
            ($t:ty) => {{
                let raw = bytes.try_into().ok()?;
                if big_endian {
                    <$t>::from_be_bytes(raw)
                } else {
                    <$t>::from_le_bytes(raw)
                }
            }};
        }
        Some(match self.datatype {
            Datatype::I8 => f32::from(num!(i8)),
            Datatype::U8 => f32::from(num!(u8)),
            Datatype::I16 => f32::from(num!(i16)),
            Datatype::U16 => f32::from(num!(u16)),
            Datatype::I32 => num!(i32) as f32,
            Datatype::U32 => num!(u32) as f32,
            Datatype::F32 => num!(f32),
            Datatype::F64 => num!(f64) as f32,
        })
    }
}

/// The points of one cloud: the finite ones, and how many were not.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CloudPoints {
    /// Finite points in the cloud's frame, metres, in data order (row by row).
    pub points_sensor: Vec<[f32; 3]>,
    /// Points with a NaN or infinite coordinate (after conversion to f32), left out.
    pub nonfinite: u64,
}

/// Finds field `name` and checks that it fits in `point_step`.
fn coordinate(fields: &[PointField], name: &str, point_step: u64) -> Result<Coordinate, String> {
    let Some(field) = fields.iter().find(|f| f.name == name) else {
        let names: Vec<&str> = fields.iter().map(|f| f.name.as_str()).collect();
        return Err(format!("no field {name:?} (fields: {names:?})"));
    };
    let Some(datatype) = Datatype::from_ros(field.datatype) else {
        return Err(format!(
            "field {name:?}: datatype {} is not a PointField datatype (1 INT8 .. 8 FLOAT64)",
            field.datatype
        ));
    };
    if field.count == 0 {
        return Err(format!("field {name:?}: count is 0"));
    }
    // The point uses the first of `count` elements; all of them must fit in the record.
    let end = u64::from(field.offset) + datatype.size() as u64 * u64::from(field.count);
    if end > point_step {
        return Err(format!(
            "field {name:?}: offset {} + {} x {} bytes ends at byte {end}, past point_step {point_step}",
            field.offset,
            field.count,
            datatype.size()
        ));
    }
    let offset = usize::try_from(field.offset).map_err(|_| format!("field {name:?}: offset"))?;
    Ok(Coordinate { offset, datatype })
}

/// The checked layout of a cloud: x, y, z and the steps, all consistent with the data.
struct Layout {
    xyz: [Coordinate; 3],
    point_step: usize,
    row_step: usize,
    width: usize,
    height: usize,
}

/// Checks fields and steps against the data length: `x`, `y` and `z` fields with a valid
/// datatype, `count >= 1`, inside `point_step`; `width * point_step <= row_step`; and
/// `height * row_step` equal to the data length.
fn layout(cloud: &PointCloud2<'_>) -> Result<Layout, String> {
    let point_step = u64::from(cloud.point_step);
    let xyz = [
        coordinate(&cloud.fields, "x", point_step)?,
        coordinate(&cloud.fields, "y", point_step)?,
        coordinate(&cloud.fields, "z", point_step)?,
    ];
    let (width, height, row_step) = (
        u64::from(cloud.width),
        u64::from(cloud.height),
        u64::from(cloud.row_step),
    );
    let row_bytes = width * point_step;
    if row_bytes > row_step {
        return Err(format!(
            "width {width} x point_step {point_step} = {row_bytes} bytes exceeds row_step {row_step}"
        ));
    }
    let len = cloud.data.len() as u64;
    if height * row_step != len {
        return Err(format!(
            "height {height} x row_step {row_step} = {} bytes, but data holds {len} bytes",
            height * row_step
        ));
    }
    // Every size is now at most the data length, which is a usize.
    let size = |v: u64| usize::try_from(v).map_err(|_| format!("{v} does not fit in memory"));
    Ok(Layout {
        xyz,
        point_step: size(point_step)?,
        row_step: size(row_step)?,
        width: size(width)?,
        height: size(height)?,
    })
}

/// Decodes the x, y and z fields of a cloud, by name, whatever their offset, datatype
/// (INT8 .. FLOAT64), count (the first element is used) and byte order (`is_bigendian`),
/// with any padding in `point_step` and `row_step`.
///
/// # Errors
/// A sentence naming the field or step at fault when the layout disagrees with itself or
/// with the data length (see [`layout`]); nothing is decoded then.
pub(crate) fn decode_points(cloud: &PointCloud2<'_>) -> Result<CloudPoints, String> {
    let l = layout(cloud)?;
    let big = cloud.is_bigendian;
    // Bounded by the data length: width * point_step <= row_step, and point_step >= 1.
    let mut out = CloudPoints {
        points_sensor: Vec::with_capacity(l.width * l.height),
        nonfinite: 0,
    };
    for r in 0..l.height {
        let start = r * l.row_step;
        let row = cloud
            .data
            .get(start..start + l.width * l.point_step)
            .ok_or_else(|| format!("row {r} is outside the data"))?;
        for record in row.chunks_exact(l.point_step) {
            let [x, y, z] = l.xyz;
            let (Some(x), Some(y), Some(z)) = (
                x.read(record, big),
                y.read(record, big),
                z.read(record, big),
            ) else {
                return Err("a field is outside its point record".to_owned());
            };
            if x.is_finite() && y.is_finite() && z.is_finite() {
                out.points_sensor.push([x, y, z]);
            } else {
                out.nonfinite += 1;
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::cast_possible_truncation)]
mod tests {
    use super::*;
    use crate::rosbag::msg::{Header, Time};

    /// A datatype code and how the naive writer encodes a value (in f64) of that type.
    fn encode(code: u8, v: f64, big: bool) -> Vec<u8> {
        macro_rules! bytes {
            ($x:expr) => {
                if big {
                    $x.to_be_bytes().to_vec()
                } else {
                    $x.to_le_bytes().to_vec()
                }
            };
        }
        match code {
            1 => bytes!(v as i8),
            2 => bytes!(v as u8),
            3 => bytes!(v as i16),
            4 => bytes!(v as u16),
            5 => bytes!(v as i32),
            6 => bytes!(v as u32),
            7 => bytes!(v as f32),
            8 => bytes!(v),
            _ => unreachable!(),
        }
    }

    const SIZES: [usize; 9] = [0, 1, 1, 2, 2, 4, 4, 4, 8];

    /// Lays out `points` naively: each coordinate `k` at `offsets[k]` with `codes[k]` and
    /// `counts[k]` elements (the rest filled with 0x5a), records of `point_step` bytes,
    /// rows of `width` records padded to `row_step` with 0xa5.
    #[allow(clippy::too_many_arguments)]
    fn cloud_bytes(
        points: &[[f64; 3]],
        width: usize,
        codes: [u8; 3],
        offsets: [usize; 3],
        counts: [u32; 3],
        point_step: usize,
        row_step: usize,
        big: bool,
    ) -> Vec<u8> {
        let height = points.len() / width;
        let mut data = vec![0xa5u8; row_step * height];
        for (i, p) in points.iter().enumerate() {
            let (r, c) = (i / width, i % width);
            let rec = r * row_step + c * point_step;
            data[rec..rec + point_step].fill(0x5a);
            for k in 0..3 {
                let b = encode(codes[k], p[k], big);
                let at = rec + offsets[k];
                data[at..at + b.len()].copy_from_slice(&b);
                let _ = counts;
            }
        }
        data
    }

    fn fields(codes: [u8; 3], offsets: [usize; 3], counts: [u32; 3]) -> Vec<PointField> {
        ["x", "y", "z"]
            .iter()
            .enumerate()
            .map(|(k, n)| PointField {
                name: (*n).to_owned(),
                offset: offsets[k] as u32,
                datatype: codes[k],
                count: counts[k],
            })
            .collect()
    }

    fn cloud<'a>(
        data: &'a [u8],
        f: Vec<PointField>,
        (width, height): (u32, u32),
        (point_step, row_step): (u32, u32),
        big: bool,
    ) -> PointCloud2<'a> {
        PointCloud2 {
            header: Header {
                stamp: Time { sec: 1, nanosec: 2 },
                frame_id: "lidar".to_owned(),
            },
            height,
            width,
            fields: f,
            is_bigendian: big,
            point_step,
            row_step,
            data,
            is_dense: false,
        }
    }

    /// The naive reference: what each coordinate should decode to.
    fn expected(code: u8, v: f64) -> f32 {
        match code {
            1 => f32::from(v as i8),
            2 => f32::from(v as u8),
            3 => f32::from(v as i16),
            4 => f32::from(v as u16),
            5 => (v as i32) as f32,
            6 => (v as u32) as f32,
            7 => v as f32,
            _ => v as f32,
        }
    }

    #[test]
    fn every_datatype_and_byte_order_with_padding_and_counts() {
        let mut seed = 0x2545_f491_4f6c_dd1du64;
        let mut next = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            seed
        };
        let mut cases = 0;
        for code in 1..=8u8 {
            for big in [false, true] {
                // Mixed types: x of `code`, y and z of the next two codes.
                let codes = [code, code % 8 + 1, (code + 1) % 8 + 1];
                let counts = [1 + (next() % 3) as u32, 1, 2];
                let mut offsets = [0usize; 3];
                let mut at = (next() % 3) as usize; // leading padding
                for k in [2usize, 0, 1] {
                    offsets[k] = at;
                    at += SIZES[codes[k] as usize] * counts[k] as usize + (next() % 2) as usize;
                }
                let point_step = at + (next() % 4) as usize;
                let width = 1 + (next() % 7) as usize;
                let height = 1 + (next() % 4) as usize;
                let row_step = width * point_step + (next() % 5) as usize;
                let points: Vec<[f64; 3]> = (0..width * height)
                    .map(|_| {
                        [0, 1, 2].map(|k| {
                            let v = (next() % 200) as f64 - 60.0 + 0.25;
                            if SIZES[codes[k] as usize] == 1 || codes[k] == 4 || codes[k] == 6 {
                                v.abs()
                            } else {
                                v
                            }
                        })
                    })
                    .collect();
                let data = cloud_bytes(
                    &points, width, codes, offsets, counts, point_step, row_step, big,
                );
                let c = cloud(
                    &data,
                    fields(codes, offsets, counts),
                    (width as u32, height as u32),
                    (point_step as u32, row_step as u32),
                    big,
                );
                let got = decode_points(&c).unwrap();
                let want: Vec<[f32; 3]> = points
                    .iter()
                    .map(|p| [0, 1, 2].map(|k| expected(codes[k], p[k])))
                    .collect();
                assert_eq!(got.points_sensor, want, "codes {codes:?} big {big}");
                assert_eq!(got.nonfinite, 0);
                cases += 1;
            }
        }
        assert_eq!(cases, 16);
    }

    #[test]
    fn nonfinite_points_are_counted_and_left_out() {
        let pts = [
            [1.0, 2.0, 3.0],
            [f64::NAN, 0.0, 0.0],
            [0.0, f64::INFINITY, 0.0],
            [4.0, 5.0, 6.0],
            [0.0, 0.0, 1e300], // finite f64, infinite f32
        ];
        let codes = [8, 8, 8];
        let data = cloud_bytes(&pts, 5, codes, [0, 8, 16], [1; 3], 24, 120, false);
        let c = cloud(
            &data,
            fields(codes, [0, 8, 16], [1; 3]),
            (5, 1),
            (24, 120),
            false,
        );
        let got = decode_points(&c).unwrap();
        assert_eq!(got.points_sensor, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
        assert_eq!(got.nonfinite, 3);
    }

    #[test]
    fn layouts_that_disagree_with_the_data_are_refused() {
        let codes = [7, 7, 7];
        let offs = [0, 4, 8];
        let pts = [[1.0, 2.0, 3.0]; 6];
        let data = cloud_bytes(&pts, 3, codes, offs, [1; 3], 16, 48, false);
        let ok = cloud(&data, fields(codes, offs, [1; 3]), (3, 2), (16, 48), false);
        assert_eq!(decode_points(&ok).unwrap().points_sensor.len(), 6);
        let bad = |c: PointCloud2<'_>, needle: &str| {
            let e = decode_points(&c).unwrap_err();
            assert!(e.contains(needle), "{e}");
        };
        // Data length.
        bad(
            cloud(
                &data[..95],
                fields(codes, offs, [1; 3]),
                (3, 2),
                (16, 48),
                false,
            ),
            "data holds 95 bytes",
        );
        bad(
            cloud(&data, fields(codes, offs, [1; 3]), (3, 3), (16, 48), false),
            "height 3 x row_step 48",
        );
        // Row step shorter than a row.
        bad(
            cloud(&data, fields(codes, offs, [1; 3]), (4, 2), (16, 48), false),
            "exceeds row_step 48",
        );
        // A field past point_step, by offset or by count.
        bad(
            cloud(
                &data,
                fields(codes, [0, 4, 13], [1; 3]),
                (3, 2),
                (16, 48),
                false,
            ),
            "field \"z\": offset 13",
        );
        bad(
            cloud(
                &data,
                fields(codes, offs, [1, 1, 3]),
                (3, 2),
                (16, 48),
                false,
            ),
            "past point_step 16",
        );
        bad(
            cloud(
                &data,
                fields([7, 9, 7], offs, [1; 3]),
                (3, 2),
                (16, 48),
                false,
            ),
            "datatype 9",
        );
        bad(
            cloud(
                &data,
                fields(codes, offs, [0, 1, 1]),
                (3, 2),
                (16, 48),
                false,
            ),
            "count is 0",
        );
        let mut no_y = fields(codes, offs, [1; 3]);
        no_y[1].name = "intensity".to_owned();
        bad(
            cloud(&data, no_y, (3, 2), (16, 48), false),
            "no field \"y\"",
        );
        // Huge dimensions with no data allocate nothing.
        bad(
            cloud(
                &[],
                fields(codes, offs, [1; 3]),
                (u32::MAX, u32::MAX),
                (16, u32::MAX),
                false,
            ),
            "exceeds row_step",
        );
        let empty = cloud(
            &[],
            fields(codes, offs, [1; 3]),
            (0, u32::MAX),
            (16, 0),
            false,
        );
        assert!(decode_points(&empty).unwrap().points_sensor.is_empty());
    }
}
