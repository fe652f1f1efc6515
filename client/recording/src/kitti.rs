//! KITTI odometry layout: `velodyne/NNNNNN.bin` scans with a `poses.txt`.
//!
//! Each `.bin` is a sequence of 16-byte records, f32 little-endian x, y, z (metres, sensor
//! frame) and intensity (ignored). Line `i` (1-based) of `poses.txt` is the 3x4 row-major
//! sensor-to-world matrix of the `i`-th scan in file-name order.

use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

use super::stream::Counted;
use super::{FolderLayout, FolderReader, RecordingError};

/// Bytes per point record.
const RECORD: usize = 16;
/// Records decoded per read.
const CHUNK_RECORDS: usize = 4096;

/// The KITTI odometry layout: `dir/velodyne/*.bin` scans with `dir/poses.txt`.
#[derive(Debug, Clone, Copy)]
pub struct Kitti;

impl FolderLayout for Kitti {
    const EXTENSION: &'static str = "bin";

    fn scan_dir(dir: &Path) -> PathBuf {
        dir.join("velodyne")
    }

    fn read_points(path: &Path) -> Result<Vec<[f32; 3]>, RecordingError> {
        read_scan_file(path)
    }
}

/// Streaming reader of a KITTI odometry folder (see [`FolderReader`]).
pub type KittiReader = FolderReader<Kitti>;

/// Reads one KITTI `.bin` scan file.
///
/// # Errors
/// [`RecordingError::BadScanLength`] if the file length is not a multiple of 16 (checked
/// before reading), or [`RecordingError::Io`].
pub fn read_scan_file(path: &Path) -> Result<Vec<[f32; 3]>, RecordingError> {
    let file = File::open(path).map_err(|e| RecordingError::io(path, e))?;
    let len = file
        .metadata()
        .map_err(|e| RecordingError::io(path, e))?
        .len();
    if len % 16 != 0 {
        return Err(RecordingError::BadScanLength {
            path: path.to_path_buf(),
            len,
        });
    }
    read_scan(file, path)
}

/// Reads a KITTI scan (f32 LE x, y, z, intensity records) from a stream to its end,
/// returning x, y, z of every record, sensor frame, metres. `path` is used only in errors.
///
/// # Errors
/// [`RecordingError::BadScanLength`] (with the stream's length) if the stream does not end on
/// a record boundary, or [`RecordingError::Io`].
pub fn read_scan<R: Read>(reader: R, path: &Path) -> Result<Vec<[f32; 3]>, RecordingError> {
    let mut src = Counted::new(reader);
    let mut buf = vec![0u8; RECORD * CHUNK_RECORDS];
    let mut points = Vec::new();
    loop {
        let got = src
            .fill(&mut buf)
            .map_err(|e| RecordingError::io(path, e))?;
        let mut rest = buf.get(..got).unwrap_or_default();
        while let Some((rec, tail)) = rest.split_first_chunk::<RECORD>() {
            rest = tail;
            let [x0, x1, x2, x3, y0, y1, y2, y3, z0, z1, z2, z3, ..] = *rec;
            points.push([
                f32::from_le_bytes([x0, x1, x2, x3]),
                f32::from_le_bytes([y0, y1, y2, y3]),
                f32::from_le_bytes([z0, z1, z2, z3]),
            ]);
        }
        if !rest.is_empty() {
            return Err(RecordingError::BadScanLength {
                path: path.to_path_buf(),
                len: src.offset(),
            });
        }
        if got < buf.len() {
            return Ok(points);
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn reads_records_and_rejects_partial_ones() {
        let mut bytes = Vec::new();
        for v in [1.0f32, 2.0, 3.0, 0.5, -1.0, -2.0, -3.0, 0.0] {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        let pts = read_scan(bytes.as_slice(), Path::new("a.bin")).unwrap();
        assert_eq!(pts, vec![[1.0, 2.0, 3.0], [-1.0, -2.0, -3.0]]);
        bytes.push(0);
        let err = read_scan(bytes.as_slice(), Path::new("a.bin")).unwrap_err();
        assert!(
            matches!(err, RecordingError::BadScanLength { len: 33, .. }),
            "{err}"
        );
        assert!(read_scan(&[][..], Path::new("e.bin")).unwrap().is_empty());
    }

    #[test]
    fn exact_chunk_multiple() {
        let bytes = vec![0u8; RECORD * CHUNK_RECORDS * 2];
        let pts = read_scan(bytes.as_slice(), Path::new("a.bin")).unwrap();
        assert_eq!(pts.len(), CHUNK_RECORDS * 2);
    }
}
