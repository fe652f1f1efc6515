//! ROS 2 bags (rosbag2) as recordings: one frame per `sensor_msgs/msg/PointCloud2` message,
//! posed through tf.
//!
//! # Input
//! A rosbag2 folder (its `metadata.yaml` names the storage, `mcap` or `sqlite3`, and the
//! files in `relative_file_paths`, read in that order), or a single `.mcap` or `.db3` file.
//! MCAP files are read front to back with the `mcap` crate's streaming reader (chunks
//! uncompressed, zstd or lz4; chunk CRCs checked before a chunk's messages are used; no
//! record over 1 GiB); SQLite3 files with `rusqlite`, opened read-only and immutable, in
//! `(timestamp, id)` order. Messages must be plain CDR (`cdr`), decoded with
//! `cdr-encoding`. Bags compressed as a whole (`compression_mode` FILE or MESSAGE) are
//! refused: `ros2 bag convert` writes an uncompressed copy.
//!
//! # Frames
//! The points topic is [`BagOptions::points_topic`], by default the bag's only
//! `PointCloud2` topic (none or several is an error at open). Its fields `x`, `y` and `z`
//! are found by name and read at their offset, datatype (INT8 .. FLOAT64, converted to f32)
//! and count (the first element), in the cloud's byte order, with any padding in
//! `point_step` and `row_step`; points with a NaN or infinite coordinate are left out and
//! counted. [`Frame::seq`] is the message's 0-based index on the points topic, in storage
//! order; its points are in the cloud's `header.frame_id`.
//!
//! # Poses
//! The pose of a cloud is the transform from its `header.frame_id` to the fixed frame
//! ([`BagOptions::fixed_frame`], by default the root of the tf tree: the one frame that is a
//! parent and nobody's child; none or several is an error at open) at the cloud's
//! `header.stamp`. It chains the `/tf_static` links (valid at all times) and the `/tf` links,
//! each dynamic link interpolated between its two samples nearest the stamp (translation
//! linearly, rotation by slerp along the shorter arc; exact at a sample's stamp, never
//! extrapolated), all in f64 and rounded to the f32 [`Pose`] at the end (quaternion
//! normalised, `w >= 0`). Frames in two branches are joined through their common root. With
//! [`BagOptions::odom_topic`], the `nav_msgs/msg/Odometry` messages of that topic take the
//! place of `/tf`: each is the dynamic link `header.frame_id <- child_frame_id`, and
//! `/tf_static` links `child_frame_id` to the clouds' frame.
//!
//! tf messages may come after the clouds they pose (a recorder writes the transform at and
//! after a scan's stamp), so the reader makes **two passes**: at open, one pass over the
//! whole bag reads every tf (or odometry) message into memory (88 bytes per transform
//! sample, as a unit test checks) and counts the clouds; then each frame is read from the
//! storage as it is requested (one cloud in memory at a time).
//!
//! # Problems
//! A storage the crates refuse (a truncated file, a corrupt chunk, a broken database) is a
//! [`RecordingError`] naming the file and, for MCAP, the byte offset read so far; the
//! iterator ends after it. Anything wrong with one message is a counted skip, reported by
//! [`BagReader::skips`] with the first example of each [`SkipReason`] naming the message (its
//! index on its topic) and the topic: a cloud that does not decode, whose fields or steps
//! disagree with its data length, or whose transform cannot be found (a missing link, a
//! stamp outside the dynamic tf, a NaN quaternion, a tf loop); a tf message that does not
//! decode or a transform the tree refuses. A skip never stops the replay.
//!
//! # Live topics
//! The same decoding and tf rules serve a live ROS 2 node (`canopy-ros2`): [`CloudSeed`]
//! decodes a cloud from a DDS sample, and [`LiveTf`] is the tf tree fed message by message,
//! with tf2's cache time and its time 0. The message types are public for it.

mod cloud;
mod live;
mod msg;
mod storage;
mod tf;

use std::path::Path;
use std::sync::Arc;

use super::{BagOptions, Frame, Pose, RecordingError, SkipReason, Skips};
pub use cloud::CloudPoints;
pub use live::{CloudSeed, LiveTf, TF_CACHE};
pub use msg::{Header, Quaternion, TfMessage, Time, Transform, TransformStamped, Vector3};
use storage::{McapCursor, McapSource, SqliteFile, StorageFile, Topic};
use tf::{Iso, Kind, Origin, TfBuffer};

/// The tf topics.
const TF: &str = "/tf";
const TF_STATIC: &str = "/tf_static";

/// Longest `metadata.yaml` read, bytes.
const MAX_METADATA: u64 = 16 << 20;

/// One message of a bag could not be decoded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct MessageError(String);

/// A decoded `sensor_msgs/msg/PointCloud2`.
#[derive(Debug, Clone, PartialEq)]
pub struct DecodedCloud {
    /// `header.frame_id`: the frame of the points.
    pub frame_id: String,
    /// `header.stamp`, nanoseconds since the epoch.
    pub stamp_ns: i64,
    /// Its x, y, z points.
    pub points: CloudPoints,
}

/// Decodes one serialized `sensor_msgs/msg/PointCloud2` message (CDR with its encapsulation
/// header, as stored in a bag) as the bag reader does.
///
/// # Errors
/// [`MessageError`] saying what is wrong: the CDR, or fields and steps that disagree with
/// the data length.
pub fn decode_point_cloud(message: &[u8]) -> Result<DecodedCloud, MessageError> {
    let cloud: msg::PointCloud2<'_> = msg::decode(message).map_err(MessageError)?;
    let points = cloud::decode_points(&cloud).map_err(MessageError)?;
    Ok(DecodedCloud {
        frame_id: cloud.header.frame_id,
        stamp_ns: cloud.header.stamp.as_nanos(),
        points,
    })
}

/// The storage files of a bag path: a folder with `metadata.yaml`, or one `.mcap` or `.db3`
/// file.
fn storage_files(path: &Path) -> Result<Vec<StorageFile>, RecordingError> {
    let bad = |reason: String| RecordingError::Bag {
        path: path.to_path_buf(),
        reason,
    };
    let ext = |p: &Path, e: &str| p.extension().is_some_and(|x| x.eq_ignore_ascii_case(e));
    if path.is_file() {
        if ext(path, "mcap") {
            return Ok(vec![StorageFile::Mcap(McapSource::File(
                path.to_path_buf(),
            ))]);
        }
        if ext(path, "db3") {
            return Ok(vec![StorageFile::Sqlite(path.to_path_buf())]);
        }
        return Err(bad("a bag file must end in .mcap or .db3".to_owned()));
    }
    let meta_path = path.join("metadata.yaml");
    let len = std::fs::metadata(&meta_path)
        .map_err(|e| RecordingError::io(&meta_path, e))?
        .len();
    if len > MAX_METADATA {
        return Err(bad(format!("metadata.yaml is {len} bytes, over 16 MiB")));
    }
    let text =
        std::fs::read_to_string(&meta_path).map_err(|e| RecordingError::io(&meta_path, e))?;
    let meta_bad = |reason: String| RecordingError::Bag {
        path: meta_path.clone(),
        reason,
    };
    let docs = yaml_rust2::YamlLoader::load_from_str(&text)
        .map_err(|e| meta_bad(format!("not YAML: {e}")))?;
    let info = docs
        .first()
        .map(|d| &d["rosbag2_bagfile_information"])
        .filter(|i| !i.is_badvalue())
        .ok_or_else(|| meta_bad("no rosbag2_bagfile_information".to_owned()))?;
    let mode = info["compression_mode"].as_str().unwrap_or("");
    if !mode.is_empty() && !mode.eq_ignore_ascii_case("none") {
        return Err(meta_bad(format!(
            "compression_mode {mode:?}: compressed bags are not read; `ros2 bag convert` \
             writes an uncompressed copy"
        )));
    }
    let storage = info["storage_identifier"].as_str().unwrap_or("");
    let files = info["relative_file_paths"]
        .as_vec()
        .ok_or_else(|| meta_bad("no relative_file_paths list".to_owned()))?;
    let mut out = Vec::with_capacity(files.len());
    for f in files {
        let Some(name) = f.as_str() else {
            return Err(meta_bad(format!(
                "relative_file_paths: {f:?} is not a string"
            )));
        };
        let file = path.join(name);
        out.push(match storage {
            "mcap" => StorageFile::Mcap(McapSource::File(file)),
            "sqlite3" => StorageFile::Sqlite(file),
            other => {
                return Err(meta_bad(format!(
                    "storage_identifier {other:?}: only mcap and sqlite3 are read"
                )))
            }
        });
    }
    if out.is_empty() {
        return Err(meta_bad("relative_file_paths is empty".to_owned()));
    }
    Ok(out)
}

/// The tf pass: every transform of the tf topics into the buffer.
struct TfPass<'a> {
    tf: TfBuffer,
    skips: &'a Skips,
    /// Topic name -> its messages so far (indices continue across files).
    index: std::collections::HashMap<Arc<str>, u64>,
    odom_topic: Option<&'a str>,
}

/// Whether the tf pass reads topic `name`: `/tf_static`, and `/tf` or the odometry topic.
fn tf_wants(odom_topic: Option<&str>, name: &str) -> bool {
    match odom_topic {
        Some(odom) => name == odom || name == TF_STATIC,
        None => name == TF || name == TF_STATIC,
    }
}

impl TfPass<'_> {
    fn wants(&self, name: &str) -> bool {
        tf_wants(self.odom_topic, name)
    }

    /// Reads one message of a tf topic; `Err` for a topic of the wrong type (fatal).
    fn absorb(&mut self, topic: &Topic, index: u64, data: &[u8]) -> Result<(), String> {
        let is_odom = self.odom_topic == Some(&*topic.name);
        let want_type = if is_odom {
            msg::ODOMETRY
        } else {
            msg::TF_MESSAGE
        };
        if topic.type_name != want_type {
            return Err(format!(
                "topic {} has type {:?}, not {want_type}",
                topic.name, topic.type_name
            ));
        }
        let origin = Origin {
            topic: topic.name.clone(),
            index,
        };
        let kind = if &*topic.name == TF_STATIC {
            Kind::Static
        } else {
            Kind::Dynamic
        };
        let decoded: Result<Vec<(msg::Header, String, msg::Transform)>, String> = if is_odom {
            msg::decode::<msg::Odometry>(data).map(|o| vec![(o.header, o.child_frame_id, o.pose)])
        } else {
            msg::decode::<msg::TfMessage>(data).map(|m| {
                m.transforms
                    .into_iter()
                    .map(|t| (t.header, t.child_frame_id, t.transform))
                    .collect()
            })
        };
        let transforms = match decoded {
            Ok(t) => t,
            Err(e) => {
                self.skips
                    .record(SkipReason::TfUndecodable, || format!("{origin}: {e}"));
                return Ok(());
            }
        };
        for (header, child, t) in transforms {
            if let Err(e) = self.tf.insert_ros(&header, &child, &t, kind, &origin) {
                self.skips
                    .record(SkipReason::TfRefused, || format!("{origin}: {e}"));
            }
        }
        Ok(())
    }

    fn next_index(&mut self, topic: &Arc<str>) -> u64 {
        let i = self.index.entry(topic.clone()).or_insert(0);
        let this = *i;
        *i += 1;
        this
    }
}

/// Where the points pass is.
enum Stream {
    Mcap {
        files: Vec<McapSource>,
        next_file: usize,
        // Boxed: the MCAP reader's state is large.
        cursor: Option<Box<McapCursor>>,
    },
    Sqlite {
        files: Vec<SqliteFile>,
        next_file: usize,
        ids: std::vec::IntoIter<i64>,
        file: Option<usize>,
    },
}

impl std::fmt::Debug for Stream {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Stream::Mcap { next_file, .. } => write!(f, "Mcap(next file {next_file})"),
            Stream::Sqlite { next_file, .. } => write!(f, "Sqlite(next file {next_file})"),
        }
    }
}

/// Streaming reader of a ROS 2 bag: one [`Frame`] per point cloud that decodes and has a
/// pose (see the [module docs](self)).
#[derive(Debug)]
pub struct BagReader {
    points_topic: Arc<str>,
    fixed_frame: String,
    tf: TfBuffer,
    stream: Stream,
    skips: Skips,
    /// Clouds on the points topic.
    total: u64,
    /// Clouds read so far (decoded or skipped).
    index: u64,
    done: bool,
}

impl BagReader {
    /// Opens a bag folder or a `.mcap` / `.db3` file and reads its tf (see the module docs).
    ///
    /// # Errors
    /// [`RecordingError::Bag`] for a bag without a usable points topic (none, several, or
    /// not `sensor_msgs/msg/PointCloud2` in CDR), without transforms or a fixed frame, or
    /// with an unreadable `metadata.yaml`; [`RecordingError::Mcap`],
    /// [`RecordingError::Sqlite`] or [`RecordingError::Io`] for storage that cannot be read.
    pub fn open(path: &Path, options: &BagOptions) -> Result<BagReader, RecordingError> {
        Self::from_files(path, storage_files(path)?, options)
    }

    /// A reader of an MCAP file held in memory (`name` is used in errors).
    ///
    /// # Errors
    /// As [`BagReader::open`].
    pub fn from_mcap_bytes(
        name: &Path,
        bytes: Vec<u8>,
        options: &BagOptions,
    ) -> Result<BagReader, RecordingError> {
        let source = McapSource::Bytes {
            name: name.to_path_buf(),
            bytes: bytes.into(),
        };
        Self::from_files(name, vec![StorageFile::Mcap(source)], options)
    }

    fn from_files(
        path: &Path,
        files: Vec<StorageFile>,
        options: &BagOptions,
    ) -> Result<BagReader, RecordingError> {
        let bag_error = |reason: String| RecordingError::Bag {
            path: path.to_path_buf(),
            reason,
        };
        let skips = Skips::default();
        let mut pass = TfPass {
            tf: TfBuffer::default(),
            skips: &skips,
            index: std::collections::HashMap::new(),
            odom_topic: options.odom_topic.as_deref(),
        };
        let mut topics: Vec<Topic> = Vec::new();
        let merge =
            |topics: &mut Vec<Topic>, t: &Topic| match topics.iter_mut().find(|x| x.name == t.name)
            {
                Some(x) => x.count += t.count,
                None => topics.push(t.clone()),
            };
        let mut mcap_files = Vec::new();
        let mut sqlite_files = Vec::new();
        for file in files {
            match file {
                StorageFile::Mcap(source) => {
                    let mut cursor = McapCursor::open(&source)?;
                    let odom = options.odom_topic.as_deref();
                    let mut wants = |t: &Topic| tf_wants(odom, &t.name);
                    while let Some((ti, data)) = cursor.next_message(&mut wants)? {
                        let Some(topic) = cursor.topics().get(ti).cloned() else {
                            continue;
                        };
                        let index = pass.next_index(&topic.name);
                        pass.absorb(&topic, index, &data).map_err(&bag_error)?;
                    }
                    for t in cursor.topics() {
                        merge(&mut topics, t);
                    }
                    mcap_files.push(source);
                }
                StorageFile::Sqlite(p) => {
                    let db = SqliteFile::open(&p)?;
                    let names: Vec<Topic> = db.topics().cloned().collect();
                    for topic in &names {
                        if !pass.wants(&topic.name) {
                            continue;
                        }
                        let mut fatal = None;
                        let base = pass.index.get(&topic.name).copied().unwrap_or(0);
                        db.for_each(&topic.name, &mut |i, data| {
                            if fatal.is_none() {
                                if let Err(e) = pass.absorb(topic, base + i, data) {
                                    fatal = Some(e);
                                }
                            }
                        })?;
                        pass.index.insert(topic.name.clone(), base + topic.count);
                        if let Some(e) = fatal {
                            return Err(bag_error(e));
                        }
                    }
                    for t in &names {
                        merge(&mut topics, t);
                    }
                    sqlite_files.push(db);
                }
            }
        }
        let tf = pass.tf;

        // The points topic.
        let clouds: Vec<&Topic> = topics
            .iter()
            .filter(|t| t.type_name == msg::POINT_CLOUD2)
            .collect();
        let points = match &options.points_topic {
            Some(name) => {
                let Some(t) = topics.iter().find(|t| &*t.name == name.as_str()) else {
                    let names: Vec<&str> = clouds.iter().map(|t| &*t.name).collect();
                    return Err(bag_error(format!(
                        "no topic {name} (PointCloud2 topics: {names:?})"
                    )));
                };
                t
            }
            None => match clouds.as_slice() {
                [one] => *one,
                [] => {
                    let all: Vec<String> = topics
                        .iter()
                        .map(|t| format!("{} ({})", t.name, t.type_name))
                        .collect();
                    return Err(bag_error(format!(
                        "no {} topic (topics: {all:?})",
                        msg::POINT_CLOUD2
                    )));
                }
                several => {
                    let names: Vec<&str> = several.iter().map(|t| &*t.name).collect();
                    return Err(bag_error(format!(
                        "several {} topics {names:?}: choose one with --points-topic",
                        msg::POINT_CLOUD2
                    )));
                }
            },
        };
        if points.type_name != msg::POINT_CLOUD2 {
            return Err(bag_error(format!(
                "topic {} has type {:?}: point clouds are read from {} topics",
                points.name,
                points.type_name,
                msg::POINT_CLOUD2
            )));
        }
        if points.encoding != "cdr" {
            return Err(bag_error(format!(
                "topic {} is serialized as {:?}, not cdr",
                points.name, points.encoding
            )));
        }

        // The fixed frame.
        if tf.is_empty() {
            let from = match &options.odom_topic {
                Some(odom) => format!("{odom} or {TF_STATIC}"),
                None => format!("{TF} or {TF_STATIC}"),
            };
            return Err(bag_error(format!(
                "no transforms on {from}: the clouds cannot be posed"
            )));
        }
        let fixed_frame = match &options.fixed_frame {
            Some(f) if tf.knows(f) => f.clone(),
            Some(f) => {
                return Err(bag_error(format!(
                    "fixed frame {f:?} is not in the tf tree (its roots: {:?})",
                    tf.roots()
                )))
            }
            None => match tf.roots().as_slice() {
                [root] => root.clone(),
                [] => {
                    return Err(bag_error(
                        "the tf tree has no root (every frame has a parent: a loop): give \
                         --fixed-frame"
                            .to_owned(),
                    ))
                }
                roots => {
                    return Err(bag_error(format!(
                        "the tf tree has several roots {roots:?}: choose one with --fixed-frame"
                    )))
                }
            },
        };

        let points_topic = points.name.clone();
        let total = points.count;
        let stream = if sqlite_files.is_empty() {
            Stream::Mcap {
                files: mcap_files,
                next_file: 0,
                cursor: None,
            }
        } else {
            Stream::Sqlite {
                files: sqlite_files,
                next_file: 0,
                ids: Vec::new().into_iter(),
                file: None,
            }
        };
        Ok(BagReader {
            points_topic,
            fixed_frame,
            tf,
            stream,
            skips,
            total,
            index: 0,
            done: false,
        })
    }

    /// Point clouds on the points topic (frames, unless some are skipped).
    #[must_use]
    pub fn len_hint(&self) -> Option<usize> {
        usize::try_from(self.total).ok()
    }

    /// The points topic read.
    #[must_use]
    pub fn points_topic(&self) -> &str {
        &self.points_topic
    }

    /// The frame poses are given in.
    #[must_use]
    pub fn fixed_frame(&self) -> &str {
        &self.fixed_frame
    }

    /// What was left out so far; a clone keeps growing as the reader is iterated.
    #[must_use]
    pub fn skips(&self) -> Skips {
        self.skips.clone()
    }

    /// The next message of the points topic, `None` at the end of the bag.
    fn next_message(&mut self) -> Result<Option<Vec<u8>>, RecordingError> {
        let topic = self.points_topic.clone();
        match &mut self.stream {
            Stream::Mcap {
                files,
                next_file,
                cursor,
            } => loop {
                if let Some(c) = cursor {
                    let mut want = |t: &Topic| t.name == topic;
                    if let Some((_, data)) = c.next_message(&mut want)? {
                        return Ok(Some(data));
                    }
                }
                let Some(source) = files.get(*next_file) else {
                    return Ok(None);
                };
                *next_file += 1;
                *cursor = Some(Box::new(McapCursor::open(source)?));
            },
            Stream::Sqlite {
                files,
                next_file,
                ids,
                file,
            } => loop {
                if let Some(db) = file.and_then(|i| files.get(i)) {
                    if let Some(id) = ids.next() {
                        return db.message(id).map(Some);
                    }
                }
                let Some(db) = files.get(*next_file) else {
                    return Ok(None);
                };
                *ids = db.message_ids(&topic)?.into_iter();
                *file = Some(*next_file);
                *next_file += 1;
            },
        }
    }

    /// The frame of cloud `index`, or why it is skipped.
    fn frame(&self, index: u64, data: &[u8]) -> Result<Frame, (SkipReason, String)> {
        let cloud: msg::PointCloud2<'_> =
            msg::decode(data).map_err(|e| (SkipReason::CloudUndecodable, e))?;
        let points = cloud::decode_points(&cloud).map_err(|e| (SkipReason::CloudLayout, e))?;
        let stamp = cloud.header.stamp.as_nanos();
        let iso = self
            .tf
            .lookup(&self.fixed_frame, &cloud.header.frame_id, stamp)
            .map_err(|e| {
                (
                    SkipReason::CloudNoTransform,
                    format!(
                        "{:?} -> {:?} at {}.{:09} s: {e}",
                        cloud.header.frame_id,
                        self.fixed_frame,
                        cloud.header.stamp.sec,
                        cloud.header.stamp.nanosec
                    ),
                )
            })?;
        self.skips.nonfinite(points.nonfinite);
        Ok(Frame {
            seq: index,
            pose: pose_f32(&iso),
            points_sensor: points.points_sensor,
        })
    }
}

/// The f64 transform as an f32 [`Pose`]: quaternion normalised with `w >= 0`.
#[allow(clippy::cast_possible_truncation)]
fn pose_f32(iso: &Iso) -> Pose {
    let q = iso.q;
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let k = if q[0] < 0.0 { -1.0 / n } else { 1.0 / n };
    Pose {
        translation_m: iso.t.map(|c| c as f32),
        rotation_wxyz: q.map(|c| (c * k) as f32),
    }
}

impl Iterator for BagReader {
    type Item = Result<Frame, RecordingError>;

    fn next(&mut self) -> Option<Self::Item> {
        while !self.done {
            let data = match self.next_message() {
                Ok(Some(data)) => data,
                Ok(None) => {
                    self.done = true;
                    return None;
                }
                Err(e) => {
                    self.done = true;
                    return Some(Err(e));
                }
            };
            let index = self.index;
            self.index += 1;
            match self.frame(index, &data) {
                Ok(frame) => return Some(Ok(frame)),
                Err((reason, why)) => self.skips.record(reason, || {
                    format!("message {index} on {}: {why}", self.points_topic)
                }),
            }
        }
        None
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        let left = usize::try_from(self.total.saturating_sub(self.index)).ok();
        (0, if self.done { Some(0) } else { left })
    }
}

impl std::iter::FusedIterator for BagReader {}

#[cfg(test)]
mod tests;
