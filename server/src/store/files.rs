//! The data folder's files: snapshot and segment names, listing them, stamping and reading
//! a snapshot, and syncing the folder.

use std::fs::{self, File, OpenOptions};
use std::io::{self, Write};
use std::path::{Path, PathBuf};

use super::{io_err, StoreError};
use crate::map::{
    set_native_meta, NativeMeta, OccupancyMap, SensorModel, NATIVE_EXTENSION, NATIVE_HEADER_BYTES,
};

pub(super) fn snapshot_name(version: u64, frames: u64) -> String {
    format!("snapshot-{version:020}-{frames:020}.{NATIVE_EXTENSION}")
}

/// Writes the map version and frame count into the header of a prepared snapshot (whose
/// version was not known when it was written), and syncs it.
pub(super) fn stamp(tmp: &Path, version: u64, frames: u64) -> Result<(), StoreError> {
    use std::io::{Read, Seek};
    let mut file = OpenOptions::new()
        .read(true)
        .write(true)
        .open(tmp)
        .map_err(io_err(tmp))?;
    let mut header = [0u8; NATIVE_HEADER_BYTES];
    file.read_exact(&mut header).map_err(io_err(tmp))?;
    let meta = NativeMeta {
        map_version: version,
        frames,
    };
    set_native_meta(&mut header, meta).map_err(|source| StoreError::Snapshot {
        path: tmp.to_owned(),
        source,
    })?;
    file.seek(io::SeekFrom::Start(0))
        .and_then(|_| file.write_all(&header))
        .and_then(|()| file.sync_data())
        .map_err(io_err(tmp))
}

pub(super) fn segment_name(start: u64) -> String {
    format!("wal-{start:020}.log")
}

/// The (version, frames) of a snapshot file name (native, or `.ot` as older builds wrote
/// them), `None` if it is not one.
pub(super) fn parse_snapshot_name(name: &str) -> Option<(u64, u64)> {
    let rest = name.strip_prefix("snapshot-")?;
    let rest = rest
        .strip_suffix(&format!(".{NATIVE_EXTENSION}"))
        .or_else(|| rest.strip_suffix(".ot"))?;
    let (v, f) = rest.split_once('-')?;
    Some((v.parse().ok()?, f.parse().ok()?))
}

pub(super) fn parse_segment_name(name: &str) -> Option<u64> {
    name.strip_prefix("wal-")?
        .strip_suffix(".log")?
        .parse()
        .ok()
}

/// A snapshot's map: a native file, with the sensor model the map was built with, or an
/// `.ot` file of an older build, which holds no model and is read with `model`.
pub(super) fn read_snapshot(path: &Path, model: SensorModel) -> Result<OccupancyMap, StoreError> {
    let file = io::BufReader::new(File::open(path).map_err(io_err(path))?);
    let snapshot = |source| StoreError::Snapshot {
        path: path.to_owned(),
        source,
    };
    if path.extension().is_some_and(|e| e == "ot") {
        return OccupancyMap::read_ot_with_model(file, model).map_err(snapshot);
    }
    let (map, _) = OccupancyMap::read_native(file).map_err(snapshot)?;
    if *map.model() != model {
        tracing::warn!(
            path = %path.display(),
            "the snapshot's sensor model differs from the configured one: serving the map \
             with the model it was built with (a reset or import takes the configured one)"
        );
    }
    Ok(map)
}

pub(super) fn sync_dir(dir: &Path) -> Result<(), StoreError> {
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(io_err(dir))
}

/// The directory's snapshots (version, frames, path) and segments (start, path), sorted.
pub(super) type Listing = (Vec<(u64, u64, PathBuf)>, Vec<(u64, PathBuf)>);

pub(super) fn list(dir: &Path) -> Result<Listing, StoreError> {
    let mut snapshots = Vec::new();
    let mut segments = Vec::new();
    for entry in fs::read_dir(dir).map_err(io_err(dir))? {
        let entry = entry.map_err(io_err(dir))?;
        let path = entry.path();
        let Some(name) = entry.file_name().to_str().map(str::to_owned) else {
            continue;
        };
        if let Some((v, f)) = parse_snapshot_name(&name) {
            snapshots.push((v, f, path));
        } else if let Some(s) = parse_segment_name(&name) {
            segments.push((s, path));
        } else if name.ends_with(".tmp") {
            // An unfinished snapshot: never renamed, so never complete.
            tracing::info!(path = %path.display(), "removing an unfinished snapshot");
            fs::remove_file(&path).map_err(io_err(&path))?;
        }
    }
    snapshots.sort();
    segments.sort();
    Ok((snapshots, segments))
}
