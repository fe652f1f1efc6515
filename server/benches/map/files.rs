//! The files section: native `.cmap` against `.ot`, and recovery from either snapshot.

use std::time::Instant;

use canopy_server::map::reference::read_native_naive;
use canopy_server::map::{InsertMode, NativeMeta, OccupancyMap, Scan};
use canopy_server::store::{Durability, Store, StoreConfig};

use crate::common::median;

use super::{build, ms, Scans};

/// Seconds `f` takes; what it returns is dropped after the clock stops.
fn timed<T>(f: impl FnOnce() -> T) -> f64 {
    let s = Instant::now();
    let out = std::hint::black_box(f());
    let e = s.elapsed().as_secs_f64();
    drop(out);
    e
}

/// A map's row of the files table and of the recovery table.
struct FileRow {
    name: String,
    depth: u32,
    native_len: usize,
    ot_len: Option<usize>,
    /// Per repetition, seconds: native write, .ot write, native read, the first native
    /// reader's read, .ot read, recovery from a native snapshot, from an .ot one.
    times: [Vec<f64>; 7],
}

/// Write and read times and sizes of a map as a native `.cmap` file and as OctoMap's `.ot`
/// (where it fits), in memory, and recovery times of a data directory whose snapshot is
/// either file; the things compared alternate, repetition by repetition.
fn file_row(name: &str, map: &OccupancyMap, reps: usize) -> FileRow {
    let meta = NativeMeta::default();
    let mut native = Vec::new();
    map.write_native(&mut native, meta).expect("write native");
    let fits = map.depth() == 16;
    let mut ot = Vec::new();
    if fits {
        map.write_ot(&mut ot).expect("write ot");
    }
    // Two data directories holding the same map, as a native snapshot and as an older
    // build's .ot one (which recovery still reads).
    let dirs = [(&native, "cmap"), (&ot, "ot")].map(|(file, ext)| {
        let dir = tempfile::tempdir().expect("temporary data directory");
        let path = dir
            .path()
            .join(format!("snapshot-{:020}-{:020}.{ext}", 1, 1));
        std::fs::write(path, file).expect("write the snapshot");
        dir
    });
    let recover = |dir: &tempfile::TempDir| {
        let config = StoreConfig {
            dir: dir.path().to_owned(),
            durability: Durability::Snapshot,
            snapshot_every_frames: None,
            snapshot_every: None,
        };
        Store::open(config, *map.model(), || OccupancyMap::new(0.1)).expect("recover")
    };
    let mut times: [Vec<f64>; 7] = Default::default();
    for _ in 0..reps {
        times[0].push(timed(|| {
            let mut b = Vec::with_capacity(native.len());
            map.write_native(&mut b, meta).expect("write native");
            b
        }));
        if fits {
            times[1].push(timed(|| {
                let mut b = Vec::with_capacity(ot.len());
                map.write_ot(&mut b).expect("write ot");
                b
            }));
        }
        times[2].push(timed(|| {
            OccupancyMap::read_native(native.as_slice()).expect("read native")
        }));
        times[3].push(timed(|| {
            read_native_naive(native.as_slice()).expect("read native (first reader)")
        }));
        times[5].push(timed(|| recover(&dirs[0])));
        if fits {
            times[4].push(timed(|| {
                OccupancyMap::read_ot(ot.as_slice()).expect("read ot")
            }));
            times[6].push(timed(|| recover(&dirs[1])));
        }
    }
    FileRow {
        name: name.to_owned(),
        depth: map.depth(),
        native_len: native.len(),
        ot_len: fits.then_some(ot.len()),
        times,
    }
}

/// Native map files against `.ot`: every recording's map, and a 45-scan map (the VLP-16
/// rotation at 45 poses 2 m apart), also 5 km out (grown past 16 levels).
pub(crate) fn files_bench(all: &[Scans], reps: usize, out: &mut impl FnMut(String)) {
    let mut rows: Vec<FileRow> = all
        .iter()
        .map(|scans| file_row(scans.name, &build(scans), reps))
        .collect();
    if let Some(vlp) = all.iter().find(|s| s.name == "velodyne_vlp16") {
        for (name, base) in [
            ("vlp16 at 45 poses", 0.0f32),
            ("the same, 5 km out", 5000.0),
        ] {
            let mut map = OccupancyMap::new(0.1).expect("map");
            for i in 0..45 {
                let shift = [base + 2.0 * i as f32, 0.3 * i as f32, 0.0];
                let moved = |p: [f32; 3]| [p[0] + shift[0], p[1] + shift[1], p[2] + shift[2]];
                for scan in &vlp.frames {
                    let points = scan.points.iter().map(|&p| moved(p)).collect();
                    let scan = Scan::world(points, moved(scan.origin_world()));
                    map.insert_scan(&scan, InsertMode::fastest())
                        .expect("insert");
                }
            }
            rows.push(file_row(name, &map, reps.min(5)));
        }
    }
    let ratio = |a: &[f64], b: &[f64]| {
        if a.is_empty() || b.is_empty() {
            "-".to_owned()
        } else {
            format!("{:.1}x", median(a) / median(b))
        }
    };
    let med = |t: &[f64]| {
        if t.is_empty() {
            "-".to_owned()
        } else {
            ms(median(t))
        }
    };
    out(
        "### Map files: native `.cmap` against OctoMap's `.ot`, in memory
"
        .into(),
    );
    out("Medians; the things compared alternate, repetition by repetition. Read times stop when the map is read (freeing it is not counted). \"first reader\": the native reader's first version, placing records one at a time (`reference::read_native_naive`).\n".into());
    out("| map | depth | native size | .ot size | native write | .ot write | .ot / native | native read | first reader | first / native | .ot read | .ot / native |".into());
    out("|---|---|---|---|---|---|---|---|---|---|---|---|".into());
    for r in &rows {
        let t = &r.times;
        out(format!(
            "| {} | {} | {:.1} MB | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            r.name,
            r.depth,
            r.native_len as f64 / 1e6,
            r.ot_len.map_or("too deep".to_owned(), |l| format!(
                "{:.1} MB",
                l as f64 / 1e6
            )),
            med(&t[0]),
            med(&t[1]),
            ratio(&t[1], &t[0]),
            med(&t[2]),
            med(&t[3]),
            ratio(&t[3], &t[2]),
            med(&t[4]),
            ratio(&t[4], &t[2]),
        ));
    }
    out(String::new());
    out(
        "### Recovery: `Store::open` of a data directory whose snapshot is native or `.ot`\n"
            .into(),
    );
    out("The same map as `snapshot-1-1.cmap` or as `snapshot-1-1.ot` (an older build's, which recovery still reads), no log; the file in the page cache. Medians, the two alternating.\n".into());
    out("| map | native snapshot | .ot snapshot | .ot / native |".into());
    out("|---|---|---|---|".into());
    for r in &rows {
        let t = &r.times;
        out(format!(
            "| {} | {} | {} | {} |",
            r.name,
            med(&t[5]),
            med(&t[6]),
            ratio(&t[6], &t[5]),
        ));
    }
    out(String::new());
}
