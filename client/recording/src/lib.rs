//! Readers for recorded LiDAR scans: OctoMap `.graph` files, KITTI odometry folders,
//! folders of PCD files and (with the `rosbag` feature) ROS 2 bags, for Canopy's server
//! (`build-map`) and client (`canopy ingest`).
//!
//! Every reader streams [`Frame`]s one at a time (a frame's points are read only when the
//! frame is requested) and reports problems as a [`RecordingError`] that names the file and
//! the byte offset or line where the problem is. No input, however corrupt, makes a reader
//! panic or allocate much more memory than the input really holds.
//!
//! All readers are fused on error: after an iterator yields `Some(Err(_))` it yields `None`.
//! A reader that leaves out single messages without stopping (ROS 2 bags: a cloud without a
//! transform, ..) counts them in [`Recording::skips`].
//!
//! # Example
//!
//! Write a one-scan graph to memory and read it back; `recording::open(path)` works the same
//! on a file or folder.
//!
//! ```
//! use canopy_recording::{write_graph, Frame, GraphReader, Pose};
//!
//! let scan = Frame {
//!     seq: 0,
//!     pose: Pose { translation_m: [1.0, 2.0, 0.5], rotation_wxyz: [1.0, 0.0, 0.0, 0.0] },
//!     points_sensor: vec![[10.0, 0.0, 0.0], [0.0, -3.5, 1.25]],
//! };
//! let mut bytes = Vec::new();
//! write_graph(&mut bytes, std::slice::from_ref(&scan))?;
//!
//! let mut reader = GraphReader::new(bytes.as_slice())?;
//! assert_eq!(reader.len_hint(), Some(1));
//! let frame = reader.next().expect("one frame")?;
//! assert_eq!(frame, scan);
//! assert_eq!(frame.origin_world(), [1.0, 2.0, 0.5]);
//! assert_eq!(frame.points_world(), vec![[11.0, 2.0, 0.5], [1.0, -1.5, 1.75]]);
//! assert!(reader.next().is_none());
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

mod folder;
pub mod graph;
pub mod kitti;
pub mod lzf;
pub mod pcd;
#[cfg(feature = "rosbag")]
pub mod rosbag;
mod skips;
mod stream;

use std::fs::{self, File};
use std::io::Read;
use std::iter::FusedIterator;
use std::path::{Path, PathBuf};

pub use folder::{FolderLayout, FolderReader};
pub use graph::{write_graph, GraphReader};
pub use kitti::KittiReader;
pub use pcd::PcdFolderReader;
#[cfg(feature = "rosbag")]
pub use rosbag::BagReader;
pub use skips::{SkipCount, SkipReason, SkipSummary, Skips};

use stream::Counted;

/// Name used in errors for readers built from an anonymous in-memory stream.
pub const STREAM_NAME: &str = "<stream>";

/// Sensor-to-world pose: translation in metres, unit quaternion (w, x, y, z).
///
/// `world = rotation * p_sensor * rotation⁻¹ + translation`, with OctoMap's single-precision
/// quaternion arithmetic (see [`Pose::transform_point`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// Position of the sensor origin in the world frame, metres.
    pub translation_m: [f32; 3],
    /// Orientation of the sensor frame as a unit quaternion, in the order (w, x, y, z).
    pub rotation_wxyz: [f32; 4],
}

/// Quaternion as (u = w, x, y, z), as octomath stores it.
type Quat = [f32; 4];

/// octomath's `Quaternion::operator*` (OctoMap 1.9), term by term and in the same
/// evaluation order, in f32.
#[inline]
fn quat_mul(a: Quat, b: Quat) -> Quat {
    let [au, ax, ay, az] = a;
    let [bu, bx, by, bz] = b;
    [
        au * bu - ax * bx - ay * by - az * bz,
        ay * bz - by * az + au * bx + bu * ax,
        az * bx - bz * ax + au * by + bu * ay,
        ax * by - bx * ay + au * bz + bu * az,
    ]
}

/// octomath's `Quaternion::inv()`: the conjugate `(u, -x, -y, -z)` (no normalisation).
#[inline]
fn quat_inv(q: Quat) -> Quat {
    let [u, x, y, z] = q;
    [u, -x, -y, -z]
}

/// octomath's `Quaternion::rotate(v)`: `q * Quaternion(0, v) * q.inv()`, vector part.
#[inline]
fn quat_rotate(q: Quat, v: [f32; 3]) -> [f32; 3] {
    let [_, x, y, z] = quat_mul(quat_mul(q, [0.0, v[0], v[1], v[2]]), quat_inv(q));
    [x, y, z]
}

/// octomath's `Quaternion::normalized()`: the norm is the f64 sum of the f32 squares,
/// rounded to f32, and each component is divided by it in f32.
fn quat_normalized(q: Quat) -> Quat {
    let n: f64 = q.iter().map(|&c| f64::from(c * c)).sum();
    // The f64 -> f32 rounding is octomath's `(float) sqrt(n)`.
    #[allow(clippy::cast_possible_truncation)]
    let len = n.sqrt() as f32;
    if len > 0.0 {
        q.map(|c| c / len)
    } else {
        q
    }
}

#[inline]
fn add3(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

impl Pose {
    /// The identity pose: zero translation, rotation (1, 0, 0, 0).
    pub const IDENTITY: Pose = Pose {
        translation_m: [0.0; 3],
        rotation_wxyz: [1.0, 0.0, 0.0, 0.0],
    };

    /// Maps a point from the sensor frame to the world frame (metres in, metres out).
    ///
    /// Computed in f32 exactly as OctoMap's `Pose6D::transform` does:
    /// `world = q.rotate(p) + t`, where `q.rotate(p)` is the vector part of
    /// `(q * (0, p)) * q.inv()` with octomath's product formula and `inv() = (w, -x, -y, -z)`.
    /// With the identity rotation this is exactly `p + t` in f32 (for finite `p`). The
    /// quaternion is used as stored; it is not normalised here.
    #[must_use]
    pub fn transform_point(&self, p_sensor: [f32; 3]) -> [f32; 3] {
        add3(
            quat_rotate(self.rotation_wxyz, p_sensor),
            self.translation_m,
        )
    }

    /// The sensor origin exactly as OctoMap's `graph2tree` and
    /// `OccupancyOcTreeBase::insertPointCloud(const ScanNode&, ..)` compute it:
    /// `pose.transform(pose.inv().transform(pose.trans()))`, where `Pose6D::inv()` is
    /// `rot = rot.inv().normalized(); trans = rot.rotate(-trans)`.
    ///
    /// Mathematically this is [`Pose::translation_m`]; in f32 it can differ from it in the
    /// last bits when the rotation is not the identity. With the identity rotation it is
    /// exactly the translation.
    #[must_use]
    pub fn octomap_scan_origin(&self) -> [f32; 3] {
        let t = self.translation_m;
        let inv_rot = quat_normalized(quat_inv(self.rotation_wxyz));
        let inv_trans = quat_rotate(inv_rot, [-t[0], -t[1], -t[2]]);
        let origin_sensor = add3(quat_rotate(inv_rot, t), inv_trans);
        self.transform_point(origin_sensor)
    }

    /// Builds a pose from a 3x4 row-major sensor-to-world matrix `[R | t]` (one line of a
    /// KITTI `poses.txt`), translation in metres.
    ///
    /// The rotation block is converted to a quaternion in f64 (Shepperd's method, which picks
    /// the numerically best of the four formulas), normalised, given a non-negative `w`, and
    /// rounded to f32. An exact identity rotation block gives exactly (1, 0, 0, 0). The matrix
    /// is not validated here; [`read_poses`] checks that it is a rotation.
    #[must_use]
    #[allow(clippy::many_single_char_names, clippy::cast_possible_truncation)]
    pub fn from_matrix_3x4(m: &[f64; 12]) -> Pose {
        let [r00, r01, r02, tx, r10, r11, r12, ty, r20, r21, r22, tz] = *m;
        let trace = r00 + r11 + r22;
        let (w, x, y, z) = if trace > 0.0 {
            let s = (trace + 1.0).sqrt() * 2.0;
            (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
        } else if r00 > r11 && r00 > r22 {
            let s = (1.0 + r00 - r11 - r22).sqrt() * 2.0;
            ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
        } else if r11 > r22 {
            let s = (1.0 + r11 - r00 - r22).sqrt() * 2.0;
            ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
        } else {
            let s = (1.0 + r22 - r00 - r11).sqrt() * 2.0;
            ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)
        };
        let norm = (w * w + x * x + y * y + z * z).sqrt();
        let sign = if w < 0.0 { -1.0 } else { 1.0 };
        let k = if norm > 0.0 { sign / norm } else { sign };
        Pose {
            translation_m: [tx as f32, ty as f32, tz as f32],
            rotation_wxyz: [
                (w * k) as f32,
                (x * k) as f32,
                (y * k) as f32,
                (z * k) as f32,
            ],
        }
    }
}

impl Default for Pose {
    fn default() -> Self {
        Pose::IDENTITY
    }
}

/// One scan: its sequence number, sensor pose and points in the sensor frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Sequence number: the node id stored in a `.graph` file (OctoMap writes 0, 1, 2, ..),
    /// the zero-based index of the scan file (in name order) for KITTI and PCD folders, or
    /// the zero-based index of the message on the points topic for ROS 2 bags.
    pub seq: u64,
    /// Sensor-to-world pose of the scan.
    pub pose: Pose,
    /// Points in the sensor frame, metres.
    pub points_sensor: Vec<[f32; 3]>,
}

impl Frame {
    /// The sensor origin in the world frame, metres: the pose translation.
    #[must_use]
    pub fn origin_world(&self) -> [f32; 3] {
        self.pose.translation_m
    }

    /// The points in the world frame, metres: [`Pose::transform_point`] on each point.
    #[must_use]
    pub fn points_world(&self) -> Vec<[f32; 3]> {
        self.points_sensor
            .iter()
            .map(|&p| self.pose.transform_point(p))
            .collect()
    }
}

/// Everything that can go wrong reading a recording. Every variant names the file (or
/// [`STREAM_NAME`] for anonymous streams) and the byte offset or 1-based line where the
/// problem is; byte offsets count from the start of the file or stream.
#[non_exhaustive]
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    /// The operating system failed to open, list or read a file.
    #[error("{}: I/O error", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },

    /// The data ends before a field that the format requires.
    #[error("{}: truncated: data ends at byte offset {offset} while reading {field}", path.display())]
    Truncated {
        /// The file.
        path: PathBuf,
        /// Where the data ends (the file's length, for a file).
        offset: u64,
        /// What was being read.
        field: String,
    },

    /// A count or size field holds a value the rest of the file cannot satisfy.
    #[error("{}: byte offset {offset}: {field} = {count} is impossible: {reason}", path.display())]
    BadCount {
        /// The file.
        path: PathBuf,
        /// Where the count field starts.
        offset: u64,
        /// Which count.
        field: String,
        /// The value found.
        count: u64,
        /// Why it cannot be right.
        reason: String,
    },

    /// An OctoMap vector or quaternion is prefixed with the wrong element count.
    #[error(
        "{}: byte offset {offset}: {field} is {found}, expected {expected}",
        path.display()
    )]
    BadTupleSize {
        /// The file.
        path: PathBuf,
        /// Where the tuple-size field starts.
        offset: u64,
        /// Which tuple.
        field: String,
        /// The size OctoMap writes (3 for vectors, 4 for quaternions).
        expected: i32,
        /// The size found.
        found: i32,
    },

    /// A line of `poses.txt` is not 12 finite numbers forming `[R | t]` with `R` a rotation.
    #[error("{}: line {line}: {reason}", path.display())]
    BadPoseLine {
        /// The poses file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// 1-based field (number) on the line, if the problem is one number.
        field: Option<usize>,
        /// What is wrong.
        reason: String,
    },

    /// `poses.txt` has fewer pose lines than there are scans.
    #[error(
        "{}: missing pose for scan {} (scan index {index}): the file has only {poses} poses",
        path.display(),
        scan.display()
    )]
    MissingPose {
        /// The poses file.
        path: PathBuf,
        /// The first scan file without a pose.
        scan: PathBuf,
        /// Its zero-based index, which is also the line it needs (index + 1).
        index: usize,
        /// How many poses the file has.
        poses: usize,
    },

    /// A KITTI `.bin` scan is not a whole number of 16-byte (x, y, z, intensity) records.
    #[error(
        "{}: length {len} bytes is not a multiple of 16 (f32 x, y, z, intensity per point)",
        path.display()
    )]
    BadScanLength {
        /// The scan file.
        path: PathBuf,
        /// Its length in bytes.
        len: u64,
    },

    /// A PCD header line is malformed, missing or inconsistent with the others.
    #[error("{}: PCD header line {line}: {reason}", path.display())]
    PcdHeader {
        /// The PCD file.
        path: PathBuf,
        /// 1-based line number (comment lines count).
        line: usize,
        /// What is wrong.
        reason: String,
    },

    /// A PCD field this reader needs is missing or has a type it does not support.
    #[error("{}: PCD header line {line}: field {field}: {reason}", path.display())]
    PcdUnsupported {
        /// The PCD file.
        path: PathBuf,
        /// 1-based line number of the FIELDS/SIZE/TYPE/COUNT line at fault.
        line: usize,
        /// The field name (`x`, `y` or `z`).
        field: String,
        /// What is wrong.
        reason: String,
    },

    /// A line of `DATA ascii` point data is malformed.
    #[error("{}: PCD ascii data line {line}: {reason}", path.display())]
    PcdAsciiData {
        /// The PCD file.
        path: PathBuf,
        /// 1-based line number in the file.
        line: usize,
        /// What is wrong.
        reason: String,
    },

    /// The LZF stream of a `DATA binary_compressed` PCD file is corrupt.
    #[error("{}: byte offset {offset}: corrupt LZF data: {reason}", path.display())]
    Lzf {
        /// The PCD file.
        path: PathBuf,
        /// Offset of the offending LZF control byte (or of the stream end).
        offset: u64,
        /// What is wrong.
        reason: String,
    },

    /// A ROS 2 bag cannot be read as a recording: its `metadata.yaml`, its topics (no
    /// usable points topic), or its transforms (none, or no fixed frame).
    #[error("{}: ROS 2 bag: {reason}", path.display())]
    Bag {
        /// The bag folder or file (or its `metadata.yaml`).
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },

    /// An MCAP file is corrupt or truncated.
    #[error("{}: MCAP: before byte offset {offset}: {reason}", path.display())]
    Mcap {
        /// The MCAP file.
        path: PathBuf,
        /// Bytes read from the file when the problem was found (it lies before).
        offset: u64,
        /// What the MCAP reader found.
        reason: String,
    },

    /// A rosbag2 SQLite3 file cannot be read (not a database, corrupt, truncated, or without
    /// rosbag2's tables).
    #[error("{}: SQLite: {reason}", path.display())]
    Sqlite {
        /// The `.db3` file.
        path: PathBuf,
        /// SQLite's message, with what was being read.
        reason: String,
    },

    /// [`open`] found nothing it recognises at the path.
    #[error("{}: not a recording: {reason}", path.display())]
    NotARecording {
        /// The path given to [`open`].
        path: PathBuf,
        /// What was found instead.
        reason: String,
    },
}

impl RecordingError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        RecordingError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

/// Which layout a [`Recording`] was opened as.
#[non_exhaustive]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RecordingKind {
    /// An OctoMap `.graph` file.
    Graph,
    /// A KITTI odometry folder (`velodyne/*.bin` + `poses.txt`).
    Kitti,
    /// A folder of `*.pcd` files + `poses.txt`.
    PcdFolder,
    /// A ROS 2 bag: a rosbag2 folder, or one `.mcap` or `.db3` file.
    RosBag,
}

/// How [`open_with`] reads a ROS 2 bag (other layouts ignore it). The defaults pick the
/// only `PointCloud2` topic and the tf tree's root; the `rosbag` module's docs give the
/// semantics.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct BagOptions {
    /// The `sensor_msgs/msg/PointCloud2` topic (default: the bag's only one).
    pub points_topic: Option<String>,
    /// The frame the poses are given in (default: the root of the tf tree).
    pub fixed_frame: Option<String>,
    /// Take the dynamic transform from this `nav_msgs/msg/Odometry` topic instead of `/tf`
    /// (`/tf_static` still links its `child_frame_id` to the clouds' frame).
    pub odom_topic: Option<String>,
}

#[derive(Debug)]
enum Inner {
    Graph(GraphReader<File>),
    Kitti(KittiReader),
    Pcd(PcdFolderReader),
    #[cfg(feature = "rosbag")]
    Bag(Box<BagReader>),
}

/// A recording opened by [`open`]: an iterator over its frames, read one at a time.
///
/// Yields `Ok(frame)` for each frame in order; on a problem it yields one `Err` and then
/// ends.
#[derive(Debug)]
pub struct Recording {
    inner: Inner,
}

impl Recording {
    /// Total number of frames, if the header or file list tells it (all current layouts do).
    #[must_use]
    pub fn len_hint(&self) -> Option<usize> {
        match &self.inner {
            Inner::Graph(r) => r.len_hint(),
            Inner::Kitti(r) => r.len_hint(),
            Inner::Pcd(r) => r.len_hint(),
            #[cfg(feature = "rosbag")]
            Inner::Bag(r) => r.len_hint(),
        }
    }

    /// What the reader left out so far without stopping, a handle that keeps growing as
    /// the recording is iterated: take it before handing the recording on. Only ROS 2 bags
    /// skip (clouds without a pose, ..); for the other layouts it stays empty.
    #[must_use]
    pub fn skips(&self) -> Skips {
        match &self.inner {
            #[cfg(feature = "rosbag")]
            Inner::Bag(r) => r.skips(),
            _ => Skips::default(),
        }
    }

    /// The layout this recording was opened as.
    #[must_use]
    pub fn kind(&self) -> RecordingKind {
        match &self.inner {
            Inner::Graph(_) => RecordingKind::Graph,
            Inner::Kitti(_) => RecordingKind::Kitti,
            Inner::Pcd(_) => RecordingKind::PcdFolder,
            #[cfg(feature = "rosbag")]
            Inner::Bag(_) => RecordingKind::RosBag,
        }
    }
}

impl Iterator for Recording {
    type Item = Result<Frame, RecordingError>;

    fn next(&mut self) -> Option<Self::Item> {
        match &mut self.inner {
            Inner::Graph(r) => r.next(),
            Inner::Kitti(r) => r.next(),
            Inner::Pcd(r) => r.next(),
            #[cfg(feature = "rosbag")]
            Inner::Bag(r) => r.next(),
        }
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        match &self.inner {
            Inner::Graph(r) => r.size_hint(),
            Inner::Kitti(r) => r.size_hint(),
            Inner::Pcd(r) => r.size_hint(),
            #[cfg(feature = "rosbag")]
            Inner::Bag(r) => r.size_hint(),
        }
    }
}

impl FusedIterator for Recording {}

impl From<GraphReader<File>> for Recording {
    fn from(r: GraphReader<File>) -> Self {
        Recording {
            inner: Inner::Graph(r),
        }
    }
}

impl From<KittiReader> for Recording {
    fn from(r: KittiReader) -> Self {
        Recording {
            inner: Inner::Kitti(r),
        }
    }
}

impl From<PcdFolderReader> for Recording {
    fn from(r: PcdFolderReader) -> Self {
        Recording {
            inner: Inner::Pcd(r),
        }
    }
}

#[cfg(feature = "rosbag")]
impl From<BagReader> for Recording {
    fn from(r: BagReader) -> Self {
        Recording {
            inner: Inner::Bag(Box::new(r)),
        }
    }
}

/// Opens a recording, detecting its layout:
/// - a file whose name ends in `.graph` (any case): an OctoMap scan graph ([`GraphReader`]);
/// - a directory containing a `velodyne/` directory and a `poses.txt` file: KITTI odometry
///   layout ([`KittiReader`]);
/// - a directory containing at least one `*.pcd` file and a `poses.txt` file: a PCD folder
///   ([`PcdFolderReader`]);
/// - a directory containing `metadata.yaml`, or a file whose name ends in `.mcap` or `.db3`:
///   a ROS 2 bag (`BagReader`, with the `rosbag` feature), read with the default
///   [`BagOptions`].
///
/// Only headers and file lists are read here (and a bag's transforms); points are read as
/// frames are requested.
///
/// # Errors
/// [`RecordingError::NotARecording`] if the path matches none of the layouts, or any error
/// of the chosen reader's `open`.
pub fn open(path: &Path) -> Result<Recording, RecordingError> {
    open_with(path, &BagOptions::default())
}

/// [`open`], reading a ROS 2 bag with `bag` options.
///
/// # Errors
/// As [`open`].
pub fn open_with(path: &Path, bag: &BagOptions) -> Result<Recording, RecordingError> {
    let meta = fs::metadata(path).map_err(|e| RecordingError::io(path, e))?;
    let not_a_recording = |reason: &str| RecordingError::NotARecording {
        path: path.to_path_buf(),
        reason: reason.to_owned(),
    };
    let has_ext = |e: &str| path.extension().is_some_and(|x| x.eq_ignore_ascii_case(e));
    let is_bag = if meta.is_file() {
        has_ext("mcap") || has_ext("db3")
    } else {
        meta.is_dir() && path.join("metadata.yaml").is_file()
    };
    if is_bag {
        return open_bag(path, bag);
    }
    if meta.is_file() {
        if has_ext("graph") {
            return Ok(GraphReader::open(path)?.into());
        }
        return Err(not_a_recording(
            "a file whose name ends in none of .graph, .mcap and .db3",
        ));
    }
    if !meta.is_dir() {
        return Err(not_a_recording("neither a file nor a directory"));
    }
    let has_poses = path.join(POSES_FILE).is_file();
    if path.join("velodyne").is_dir() {
        if has_poses {
            return Ok(KittiReader::open(path)?.into());
        }
        return Err(not_a_recording(
            "a directory with velodyne/ but no poses.txt",
        ));
    }
    let has_pcd = !folder::list_files(path, "pcd")?.is_empty();
    match (has_pcd, has_poses) {
        (true, true) => Ok(PcdFolderReader::open(path)?.into()),
        (true, false) => Err(not_a_recording(
            "a directory with .pcd files but no poses.txt",
        )),
        _ => Err(not_a_recording(
            "a directory with neither velodyne/ + poses.txt, *.pcd + poses.txt nor a ROS 2 \
             bag's metadata.yaml",
        )),
    }
}

#[cfg(feature = "rosbag")]
fn open_bag(path: &Path, options: &BagOptions) -> Result<Recording, RecordingError> {
    Ok(BagReader::open(path, options)?.into())
}

#[cfg(not(feature = "rosbag"))]
fn open_bag(path: &Path, _options: &BagOptions) -> Result<Recording, RecordingError> {
    Err(RecordingError::NotARecording {
        path: path.to_path_buf(),
        reason: "a ROS 2 bag, which this build cannot read (canopy-client's `rosbag` \
                 feature is off)"
            .to_owned(),
    })
}

/// File name of the pose list in KITTI and PCD folders.
pub(crate) const POSES_FILE: &str = "poses.txt";

/// Longest accepted line in `poses.txt`, bytes.
const MAX_POSE_LINE: usize = 64 * 1024;

/// Largest accepted deviation of `R Rᵀ` from the identity in a pose line.
const ROTATION_TOLERANCE: f64 = 1e-3;

/// Parses a KITTI-style pose list: one line per scan, 12 whitespace-separated numbers, the
/// 3x4 row-major sensor-to-world matrix `[R | t]` (translation in metres).
///
/// Each number must parse as a finite f64, and `R` must be a proper rotation (`R Rᵀ` within
/// 1e-3 of the identity, positive determinant). Whitespace-only lines are allowed only at the
/// end of the file. `path` is used only in errors.
///
/// # Errors
/// [`RecordingError::BadPoseLine`] naming the 1-based line (and field) at fault, or
/// [`RecordingError::Io`].
pub fn read_poses<R: Read>(reader: R, path: &Path) -> Result<Vec<Pose>, RecordingError> {
    let mut src = Counted::new(reader);
    let mut poses = Vec::new();
    let mut buf = Vec::new();
    let mut line = 0usize;
    let mut first_blank: Option<usize> = None;
    let bad = |line: usize, field: Option<usize>, reason: String| RecordingError::BadPoseLine {
        path: path.to_path_buf(),
        line,
        field,
        reason,
    };
    loop {
        line += 1;
        let bad_line = |reason: &str| bad(line, None, reason.to_owned());
        let Some(text) = src.text_line(MAX_POSE_LINE, &mut buf, path, bad_line)? else {
            break;
        };
        if text.trim().is_empty() {
            first_blank.get_or_insert(line);
            continue;
        }
        if let Some(blank) = first_blank {
            return Err(bad(
                blank,
                None,
                "empty line before the last pose (every line must be one scan's pose)".to_owned(),
            ));
        }
        poses.push(parse_pose_line(text).map_err(|(field, reason)| bad(line, field, reason))?);
    }
    Ok(poses)
}

/// Parses one non-empty pose line; the error is (1-based field, reason).
fn parse_pose_line(text: &str) -> Result<Pose, (Option<usize>, String)> {
    let mut m = [0f64; 12];
    let mut count = 0usize;
    for (i, token) in text.split_whitespace().enumerate() {
        let Some(slot) = m.get_mut(i) else {
            count = i + 1;
            continue;
        };
        count = i + 1;
        match token.parse::<f64>() {
            Ok(v) if v.is_finite() => *slot = v,
            Ok(_) => {
                return Err((
                    Some(i + 1),
                    format!("field {}: {token:?} is not a finite number", i + 1),
                ))
            }
            Err(_) => {
                return Err((
                    Some(i + 1),
                    format!("field {}: {token:?} is not a number", i + 1),
                ))
            }
        }
    }
    if count != 12 {
        return Err((
            None,
            format!("expected 12 numbers (3x4 row-major [R | t]), found {count}"),
        ));
    }
    check_rotation(&m).map_err(|reason| (None, reason))?;
    Ok(Pose::from_matrix_3x4(&m))
}

/// Checks that the rotation block of a 3x4 row-major matrix is a proper rotation.
fn check_rotation(m: &[f64; 12]) -> Result<(), String> {
    let [r00, r01, r02, _, r10, r11, r12, _, r20, r21, r22, _] = *m;
    let rows = [[r00, r01, r02], [r10, r11, r12], [r20, r21, r22]];
    let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let mut worst = 0f64;
    for (i, &a) in rows.iter().enumerate() {
        for (j, &b) in rows.iter().enumerate() {
            let target = if i == j { 1.0 } else { 0.0 };
            worst = worst.max((dot(a, b) - target).abs());
        }
    }
    let det = r00 * (r11 * r22 - r12 * r21) - r01 * (r10 * r22 - r12 * r20)
        + r02 * (r10 * r21 - r11 * r20);
    if worst > ROTATION_TOLERANCE || det <= 0.0 {
        return Err(format!(
            "the 3x3 block is not a rotation (max |R Rᵀ - I| = {worst:.3e}, det = {det:.6})"
        ));
    }
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    const IDENTITY_3X4: [f64; 12] = [1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1., 0.];

    #[test]
    fn identity_matrix_gives_identity_quaternion() {
        let mut m = IDENTITY_3X4;
        m[3] = 1.5;
        m[7] = -2.0;
        m[11] = 0.09;
        let p = Pose::from_matrix_3x4(&m);
        assert_eq!(p.rotation_wxyz, [1.0, 0.0, 0.0, 0.0]);
        assert_eq!(p.translation_m, [1.5, -2.0, 0.09_f64 as f32]);
    }

    #[test]
    fn identity_rotation_is_exact_addition() {
        let pose = Pose {
            translation_m: [0.1, -7.3, 1e-3],
            rotation_wxyz: [1.0, 0.0, 0.0, 0.0],
        };
        for p in [[1.0f32, 2.0, 3.0], [0.3, -0.7, 1e7], [-1e-30, 5.5, 123.456]] {
            let w = pose.transform_point(p);
            assert_eq!(w, [p[0] + 0.1, p[1] + -7.3, p[2] + 1e-3]);
        }
        assert_eq!(pose.octomap_scan_origin(), pose.translation_m);
    }

    #[test]
    fn rotation_about_z_by_90_degrees() {
        let h = std::f64::consts::FRAC_1_SQRT_2;
        // Rz(90°): x -> y, y -> -x.
        let m = [0., -1., 0., 10., 1., 0., 0., 20., 0., 0., 1., 30.];
        let pose = Pose::from_matrix_3x4(&m);
        let q = pose.rotation_wxyz;
        assert!((f64::from(q[0]) - h).abs() < 1e-7 && (f64::from(q[3]) - h).abs() < 1e-7);
        let w = pose.transform_point([1.0, 0.0, 0.0]);
        assert!((w[0] - 10.0).abs() < 1e-5 && (w[1] - 21.0).abs() < 1e-5);
        assert!((w[2] - 30.0).abs() < 1e-5);
        let o = pose.octomap_scan_origin();
        for (a, b) in o.iter().zip(pose.translation_m) {
            assert!((a - b).abs() < 1e-4);
        }
    }

    #[test]
    fn all_shepperd_branches_round_trip() {
        // Rotations by 180° about x, y and z hit the three non-trace branches.
        let mats = [
            [1., 0., 0., 0., 0., -1., 0., 0., 0., 0., -1., 0.],
            [-1., 0., 0., 0., 0., 1., 0., 0., 0., 0., -1., 0.],
            [-1., 0., 0., 0., 0., -1., 0., 0., 0., 0., 1., 0.],
        ];
        for m in mats {
            let pose = Pose::from_matrix_3x4(&m);
            for (i, axis) in [[1.0f32, 0., 0.], [0., 1., 0.], [0., 0., 1.]]
                .iter()
                .enumerate()
            {
                let w = pose.transform_point(*axis);
                for k in 0..3 {
                    // Column i of R.
                    let expected = m[k * 4 + i] as f32;
                    assert!((w[k] - expected).abs() < 1e-6, "{m:?} {i} {k}");
                }
            }
        }
    }

    #[test]
    fn octomath_product_order() {
        // i * j = k in Hamilton's convention, which octomath follows.
        let k = quat_mul([0., 1., 0., 0.], [0., 0., 1., 0.]);
        assert_eq!(k, [0., 0., 0., 1.]);
    }

    #[test]
    fn poses_errors_name_line_and_field() {
        let text = "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 abc\n";
        let err = read_poses(text.as_bytes(), Path::new("p.txt")).unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("p.txt") && msg.contains("line 2") && msg.contains("field 12"));
        assert!(matches!(
            err,
            RecordingError::BadPoseLine {
                line: 2,
                field: Some(12),
                ..
            }
        ));

        let err = read_poses("1 0 0 0 0 1 0 0 0 0 1\n".as_bytes(), Path::new("p")).unwrap_err();
        assert!(err.to_string().contains("found 11"), "{err}");

        let err = read_poses("2 0 0 0 0 1 0 0 0 0 1 0\n".as_bytes(), Path::new("p")).unwrap_err();
        assert!(err.to_string().contains("not a rotation"), "{err}");

        let err = read_poses("1 0 0 0 0 1 0 0 0 0 1 inf\n".as_bytes(), Path::new("p")).unwrap_err();
        assert!(err.to_string().contains("finite"), "{err}");

        let text = "1 0 0 0 0 1 0 0 0 0 1 0\n\n1 0 0 0 0 1 0 0 0 0 1 0\n";
        let err = read_poses(text.as_bytes(), Path::new("p")).unwrap_err();
        assert!(
            matches!(err, RecordingError::BadPoseLine { line: 2, .. }),
            "{err}"
        );

        let text = "1 0 0 0 0 1 0 0 0 0 1 0\r\n  \n\n";
        assert_eq!(
            read_poses(text.as_bytes(), Path::new("p")).unwrap().len(),
            1
        );
    }
}
