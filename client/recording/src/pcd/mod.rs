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
//!   ([`super::lzf`]) that decompresses to `POINTS * record size` bytes laid out field by
//!   field (all points'
//!   values of the first field, then of the second, ...). As in PCL's reader, padding fields
//!   named `_` are not part of this layout (nor of its record size).
//!
//! Points with a non-finite coordinate (PCL's marker for "no return" in non-dense clouds) are
//! dropped. `VIEWPOINT` is checked for 7 numbers but not applied: poses come from
//! `poses.txt`.

mod decode;
mod header;

use std::fs::File;
use std::path::{Path, PathBuf};

use super::stream::Counted;
use super::{FolderLayout, FolderReader, RecordingError, STREAM_NAME};
use header::DataKind;

/// A folder of PCD files: `dir/*.pcd` with `dir/poses.txt`.
#[derive(Debug, Clone, Copy)]
pub struct PcdFolder;

impl FolderLayout for PcdFolder {
    const EXTENSION: &'static str = "pcd";

    fn scan_dir(dir: &Path) -> PathBuf {
        dir.to_path_buf()
    }

    fn read_points(path: &Path) -> Result<Vec<[f32; 3]>, RecordingError> {
        read_pcd_file(path)
    }
}

/// Streaming reader of a folder of PCD files (see [`FolderReader`]).
pub type PcdFolderReader = FolderReader<PcdFolder>;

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
    let header = header::read_header(&mut src, path, &mut line)?;
    match header.data {
        DataKind::Ascii => decode::read_ascii(&mut src, path, &header, line),
        DataKind::Binary => decode::read_binary(&mut src, path, &header),
        DataKind::BinaryCompressed => decode::read_compressed(&mut src, path, &header),
    }
}
