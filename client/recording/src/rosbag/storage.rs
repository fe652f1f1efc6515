//! The two rosbag2 storages: MCAP files (through the `mcap` crate's streaming reader) and
//! SQLite3 files (through `rusqlite`), behind one interface: a list of topics, a pass over
//! the messages of some topics, and a stream of one topic's messages.

use std::collections::HashMap;
use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};

use crate::RecordingError;

/// One topic of a bag.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct Topic {
    pub(crate) name: Arc<str>,
    /// The ROS type name, e.g. `sensor_msgs/msg/PointCloud2` (MCAP: the channel's schema
    /// name; empty for a channel without a schema).
    pub(crate) type_name: String,
    /// The serialization format (`cdr` in ROS 2 bags).
    pub(crate) encoding: String,
    /// Messages on it.
    pub(crate) count: u64,
}

/// One storage file and how to read it.
#[derive(Debug, Clone)]
pub(crate) enum StorageFile {
    /// An MCAP file, read from the start to the end, or its bytes.
    Mcap(McapSource),
    /// A SQLite3 file of rosbag2's schema (tables `topics` and `messages`).
    Sqlite(PathBuf),
}

#[derive(Debug, Clone)]
pub(crate) enum McapSource {
    File(PathBuf),
    Bytes { name: PathBuf, bytes: Arc<[u8]> },
}

impl McapSource {
    fn path(&self) -> &Path {
        match self {
            McapSource::File(p) | McapSource::Bytes { name: p, .. } => p,
        }
    }
}

/// Longest MCAP record (or decompressed chunk) accepted, bytes: a bound on what one corrupt
/// length field can make the reader buffer. 1 GiB holds any real chunk or point cloud.
const MCAP_RECORD_LIMIT: usize = 1 << 30;

/// Bytes read from an MCAP file at a time: the reader's buffer grows only as data arrives.
const MCAP_READ: usize = 1 << 20;

/// A streaming pass over an MCAP file's messages.
pub(crate) struct McapCursor {
    path: PathBuf,
    source: Box<dyn Read + Send>,
    reader: LinearReader,
    /// Bytes fed to the reader so far: errors say the problem is before this offset.
    offset: u64,
    /// Schema id -> ROS type name (schema name) of the schemas seen so far.
    schemas: HashMap<u16, String>,
    /// Channel id -> index in `topics`.
    channels: HashMap<u16, usize>,
    topics: Vec<Topic>,
    done: bool,
}

impl std::fmt::Debug for McapCursor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("McapCursor")
            .field("path", &self.path)
            .field("offset", &self.offset)
            .field("topics", &self.topics)
            .finish_non_exhaustive()
    }
}

impl McapCursor {
    pub(crate) fn open(source: &McapSource) -> Result<McapCursor, RecordingError> {
        let path = source.path().to_path_buf();
        let read: Box<dyn Read + Send> = match source {
            McapSource::File(p) => Box::new(File::open(p).map_err(|e| RecordingError::io(p, e))?),
            McapSource::Bytes { bytes, .. } => Box::new(std::io::Cursor::new(bytes.clone())),
        };
        let options = LinearReaderOptions::default()
            .with_record_length_limit(MCAP_RECORD_LIMIT)
            .with_prevalidate_chunk_crcs(true)
            .with_validate_data_section_crc(true);
        Ok(McapCursor {
            path,
            source: read,
            reader: LinearReader::new_with_options(options),
            offset: 0,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            topics: Vec::new(),
            done: false,
        })
    }

    fn error(&self, reason: impl Into<String>) -> RecordingError {
        RecordingError::Mcap {
            path: self.path.clone(),
            offset: self.offset,
            reason: reason.into(),
        }
    }

    /// The topics seen so far (all of them once the pass has ended), with the messages
    /// counted so far.
    pub(crate) fn topics(&self) -> &[Topic] {
        &self.topics
    }

    /// The next message: (index in `topics`, its data) if `want(topic)`; messages of other
    /// topics are counted and skipped. `None` at the end of the file.
    ///
    /// # Errors
    /// [`RecordingError::Mcap`] for a file the MCAP reader refuses (bad magic, a record cut
    /// short, a chunk whose CRC or compression fails, a record over 1 GiB), a message on a
    /// channel no Channel record defined, and I/O errors. The pass is over after an error.
    pub(crate) fn next_message(
        &mut self,
        want: &mut dyn FnMut(&Topic) -> bool,
    ) -> Result<Option<(usize, Vec<u8>)>, RecordingError> {
        if self.done {
            return Ok(None);
        }
        let result = self.step(want);
        if !matches!(result, Ok(Some(_))) {
            self.done = true;
        }
        result
    }

    fn step(
        &mut self,
        want: &mut dyn FnMut(&Topic) -> bool,
    ) -> Result<Option<(usize, Vec<u8>)>, RecordingError> {
        loop {
            let event = match self.reader.next_event() {
                None => return Ok(None),
                Some(Err(e)) => {
                    let reason = format!("{e}");
                    return Err(self.error(reason));
                }
                Some(Ok(event)) => event,
            };
            match event {
                LinearReadEvent::ReadRequest(need) => {
                    let buf = self.reader.insert(need.clamp(1, MCAP_READ));
                    let got = loop {
                        match self.source.read(buf) {
                            Ok(n) => break n,
                            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                            Err(e) => return Err(RecordingError::io(&self.path, e)),
                        }
                    };
                    self.reader.notify_read(got);
                    self.offset += got as u64;
                }
                LinearReadEvent::Record { opcode, data } => {
                    let record = match mcap::parse_record(opcode, data) {
                        Ok(r) => r,
                        Err(e) => {
                            let reason = format!("record with opcode 0x{opcode:02x}: {e}");
                            return Err(self.error(reason));
                        }
                    };
                    match record {
                        mcap::records::Record::Schema { header, .. } => {
                            self.schemas.insert(header.id, header.name);
                        }
                        mcap::records::Record::Channel(c) => {
                            let type_name = if c.schema_id == 0 {
                                String::new()
                            } else {
                                match self.schemas.get(&c.schema_id) {
                                    Some(n) => n.clone(),
                                    None => {
                                        let reason = format!(
                                            "channel {} ({}) names schema {}, which no Schema \
                                             record defined before it",
                                            c.id, c.topic, c.schema_id
                                        );
                                        return Err(self.error(reason));
                                    }
                                }
                            };
                            let topic = Topic {
                                name: Arc::from(c.topic.as_str()),
                                type_name,
                                encoding: c.message_encoding,
                                count: 0,
                            };
                            // Channels of one topic (several files, or a writer that
                            // repeats them) share its index.
                            let index = match self.topics.iter().position(|t| t.name == topic.name)
                            {
                                Some(i) => i,
                                None => {
                                    self.topics.push(topic);
                                    self.topics.len() - 1
                                }
                            };
                            self.channels.insert(c.id, index);
                        }
                        mcap::records::Record::Message { header, data } => {
                            let Some(&index) = self.channels.get(&header.channel_id) else {
                                let reason = format!(
                                    "a message names channel {}, which no Channel record \
                                     defined before it",
                                    header.channel_id
                                );
                                return Err(self.error(reason));
                            };
                            let Some(topic) = self.topics.get_mut(index) else {
                                return Err(self.error("channel table"));
                            };
                            topic.count += 1;
                            if want(topic) {
                                return Ok(Some((index, data.into_owned())));
                            }
                        }
                        _ => {}
                    }
                }
            }
        }
    }
}

/// A SQLite3 bag file, opened read-only and immutable (no journal, no lock files: bags in
/// read-only folders open).
pub(crate) struct SqliteFile {
    path: PathBuf,
    conn: rusqlite::Connection,
    /// (topic id, topic).
    topics: Vec<(i64, Topic)>,
}

impl std::fmt::Debug for SqliteFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SqliteFile")
            .field("path", &self.path)
            .field("topics", &self.topics)
            .finish_non_exhaustive()
    }
}

/// `path` as an SQLite URI path: everything but unreserved characters and `/`
/// percent-encoded.
fn uri_path(path: &Path) -> String {
    let mut out = String::new();
    for b in path.as_os_str().as_encoded_bytes() {
        if b.is_ascii_alphanumeric() || b"/-._~".contains(b) {
            out.push(char::from(*b));
        } else {
            out.push_str(&format!("%{b:02X}"));
        }
    }
    out
}

impl SqliteFile {
    pub(crate) fn open(path: &Path) -> Result<SqliteFile, RecordingError> {
        use rusqlite::OpenFlags;
        // SQLite opens a missing file as an empty database: check it exists first.
        std::fs::metadata(path).map_err(|e| RecordingError::io(path, e))?;
        let abs = std::path::absolute(path).map_err(|e| RecordingError::io(path, e))?;
        let uri = format!("file:{}?immutable=1", uri_path(&abs));
        let flags = OpenFlags::SQLITE_OPEN_READ_ONLY
            | OpenFlags::SQLITE_OPEN_URI
            | OpenFlags::SQLITE_OPEN_NO_MUTEX;
        let sql_error = |e: rusqlite::Error| RecordingError::Sqlite {
            path: path.to_path_buf(),
            reason: e.to_string(),
        };
        let conn = rusqlite::Connection::open_with_flags(uri, flags).map_err(sql_error)?;
        let mut file = SqliteFile {
            path: path.to_path_buf(),
            conn,
            topics: Vec::new(),
        };
        file.topics = file.read_topics().map_err(sql_error)?;
        Ok(file)
    }

    fn error(&self, what: &str, e: &rusqlite::Error) -> RecordingError {
        RecordingError::Sqlite {
            path: self.path.clone(),
            reason: format!("{what}: {e}"),
        }
    }

    fn read_topics(&self) -> rusqlite::Result<Vec<(i64, Topic)>> {
        let mut counts: HashMap<i64, u64> = HashMap::new();
        let mut stmt = self
            .conn
            .prepare("SELECT topic_id, COUNT(*) FROM messages GROUP BY topic_id")?;
        let rows = stmt.query_map([], |r| Ok((r.get::<_, i64>(0)?, r.get::<_, i64>(1)?)))?;
        for row in rows {
            let (id, n) = row?;
            counts.insert(id, u64::try_from(n).unwrap_or(0));
        }
        let mut stmt = self
            .conn
            .prepare("SELECT id, name, type, serialization_format FROM topics ORDER BY id")?;
        let rows = stmt.query_map([], |r| {
            let id: i64 = r.get(0)?;
            let name: String = r.get(1)?;
            Ok((
                id,
                Topic {
                    name: Arc::from(name.as_str()),
                    type_name: r.get(2)?,
                    encoding: r.get(3)?,
                    count: 0,
                },
            ))
        })?;
        let mut topics = Vec::new();
        for row in rows {
            let (id, mut topic) = row?;
            topic.count = counts.get(&id).copied().unwrap_or(0);
            topics.push((id, topic));
        }
        Ok(topics)
    }

    pub(crate) fn topics(&self) -> impl Iterator<Item = &Topic> {
        self.topics.iter().map(|(_, t)| t)
    }

    fn topic_id(&self, name: &str) -> Option<i64> {
        self.topics
            .iter()
            .find(|(_, t)| &*t.name == name)
            .map(|(id, _)| *id)
    }

    /// Every message of topic `name` in (timestamp, id) order, passed to `visit` with its
    /// 0-based index on the topic.
    pub(crate) fn for_each(
        &self,
        name: &str,
        visit: &mut dyn FnMut(u64, &[u8]),
    ) -> Result<(), RecordingError> {
        let Some(id) = self.topic_id(name) else {
            return Ok(());
        };
        let what = format!("reading the messages of {name}");
        let mut stmt = self
            .conn
            .prepare("SELECT data FROM messages WHERE topic_id = ?1 ORDER BY timestamp, id")
            .map_err(|e| self.error(&what, &e))?;
        let mut rows = stmt.query([id]).map_err(|e| self.error(&what, &e))?;
        let mut index = 0u64;
        while let Some(row) = rows.next().map_err(|e| self.error(&what, &e))? {
            let data = row
                .get_ref(0)
                .and_then(|v| v.as_blob().map_err(Into::into))
                .map_err(|e| self.error(&format!("{what}, message {index}"), &e))?;
            visit(index, data);
            index += 1;
        }
        Ok(())
    }

    /// The row ids of topic `name`'s messages in (timestamp, id) order.
    pub(crate) fn message_ids(&self, name: &str) -> Result<Vec<i64>, RecordingError> {
        let Some(id) = self.topic_id(name) else {
            return Ok(Vec::new());
        };
        let what = format!("listing the messages of {name}");
        let mut stmt = self
            .conn
            .prepare("SELECT id FROM messages WHERE topic_id = ?1 ORDER BY timestamp, id")
            .map_err(|e| self.error(&what, &e))?;
        let rows = stmt
            .query_map([id], |r| r.get::<_, i64>(0))
            .map_err(|e| self.error(&what, &e))?;
        rows.collect::<Result<Vec<i64>, _>>()
            .map_err(|e| self.error(&what, &e))
    }

    /// The data of message row `id`.
    pub(crate) fn message(&self, id: i64) -> Result<Vec<u8>, RecordingError> {
        self.conn
            .query_row("SELECT data FROM messages WHERE id = ?1", [id], |r| {
                r.get::<_, Vec<u8>>(0)
            })
            .map_err(|e| self.error(&format!("reading message row {id}"), &e))
    }
}
