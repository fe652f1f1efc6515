//! Folders of scan files with a `poses.txt` (KITTI, PCD): [`FolderReader`], generic over
//! the [`FolderLayout`] that says where the scans are and how one is read.

use std::fs;
use std::iter::FusedIterator;
use std::marker::PhantomData;
use std::path::{Path, PathBuf};

use super::{read_poses, Frame, Pose, RecordingError, POSES_FILE};

/// Where a folder layout keeps its scans, and how one scan file is read.
pub trait FolderLayout {
    /// The extension of the scan files (`bin`, `pcd`).
    const EXTENSION: &'static str;

    /// The folder holding the scans of the recording folder `dir`.
    fn scan_dir(dir: &Path) -> PathBuf;

    /// Reads the points of one scan file (sensor frame, metres).
    ///
    /// # Errors
    /// Whatever is wrong with the file, naming it.
    fn read_points(path: &Path) -> Result<Vec<[f32; 3]>, RecordingError>;
}

/// Streaming reader of a recording folder: the scan files of layout `L` (sorted by file
/// name) with `dir/poses.txt`, line `i` being the pose of the `i`-th scan.
///
/// `open` lists the scans and reads `poses.txt` (small); each scan is read only when its
/// frame is requested. Frame `seq` is the zero-based scan index. The iterator ends after the
/// last scan or after the first error.
#[derive(Debug)]
pub struct FolderReader<L> {
    scans: Vec<PathBuf>,
    poses: Vec<Pose>,
    next: usize,
    failed: bool,
    layout: PhantomData<fn() -> L>,
}

impl<L: FolderLayout> FolderReader<L> {
    /// Opens a recording folder.
    ///
    /// # Errors
    /// [`RecordingError::Io`] if the scan folder or `poses.txt` cannot be read,
    /// [`RecordingError::BadPoseLine`] for a malformed pose line, and
    /// [`RecordingError::MissingPose`] if `poses.txt` has fewer lines than there are scans
    /// (extra lines are ignored).
    pub fn open(dir: &Path) -> Result<Self, RecordingError> {
        let scans = list_files(&L::scan_dir(dir), L::EXTENSION)?;
        let poses_path = dir.join(POSES_FILE);
        let file = fs::File::open(&poses_path).map_err(|e| RecordingError::io(&poses_path, e))?;
        let mut poses = read_poses(file, &poses_path)?;
        if let Some(scan) = scans.get(poses.len()) {
            return Err(RecordingError::MissingPose {
                path: poses_path,
                scan: scan.clone(),
                index: poses.len(),
                poses: poses.len(),
            });
        }
        poses.truncate(scans.len());
        Ok(FolderReader {
            scans,
            poses,
            next: 0,
            failed: false,
            layout: PhantomData,
        })
    }

    /// Number of scans.
    #[must_use]
    pub fn len(&self) -> usize {
        self.scans.len()
    }

    /// True if the folder holds no scans.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.scans.is_empty()
    }

    /// Total number of frames (always known).
    #[must_use]
    pub fn len_hint(&self) -> Option<usize> {
        Some(self.len())
    }

    /// The scan files, in frame order.
    #[must_use]
    pub fn scan_paths(&self) -> &[PathBuf] {
        &self.scans
    }

    /// The pose of each scan, in frame order.
    #[must_use]
    pub fn poses(&self) -> &[Pose] {
        &self.poses
    }

    /// Reads frame `index` (random access; does not move the iterator), or `None` if out of
    /// range.
    #[must_use]
    pub fn frame(&self, index: usize) -> Option<Result<Frame, RecordingError>> {
        let path = self.scans.get(index)?;
        let pose = *self.poses.get(index)?;
        Some(L::read_points(path).map(|points_sensor| Frame {
            seq: u64::try_from(index).unwrap_or(u64::MAX),
            pose,
            points_sensor,
        }))
    }

    /// Scans not yet read (0 after an error).
    fn remaining(&self) -> usize {
        if self.failed {
            0
        } else {
            self.scans.len().saturating_sub(self.next)
        }
    }
}

impl<L: FolderLayout> Iterator for FolderReader<L> {
    type Item = Result<Frame, RecordingError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        let item = self.frame(self.next)?;
        self.next = self.next.saturating_add(1);
        if item.is_err() {
            self.failed = true;
        }
        Some(item)
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        (0, Some(self.remaining()))
    }
}

impl<L: FolderLayout> FusedIterator for FolderReader<L> {}

/// Lists the regular files directly in `dir` whose extension is exactly `ext`, sorted by
/// file name (byte order).
pub(crate) fn list_files(dir: &Path, ext: &str) -> Result<Vec<PathBuf>, RecordingError> {
    let entries = fs::read_dir(dir).map_err(|e| RecordingError::io(dir, e))?;
    let mut files = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| RecordingError::io(dir, e))?;
        let path = entry.path();
        if path.extension().is_some_and(|e| e == ext) && path.is_file() {
            files.push(path);
        }
    }
    files.sort_by(|a, b| a.file_name().cmp(&b.file_name()));
    Ok(files)
}
