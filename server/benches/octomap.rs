//! Reference numbers from Debian's OctoMap (`liboctomap-dev`).
//!
//! `octomap_bench.cpp` (next to this file) is compiled once with the system
//! `g++` into cargo's bench temp dir and driven as a child process; its
//! stdout is one `key value ...` record per line (see the header of the
//! `.cpp` for the format).

use std::fs;
use std::io::ErrorKind;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::SystemTime;

/// The C++ source, embedded so that editing it also rebuilds the bench.
const SOURCE: &str = include_str!("octomap_bench.cpp");
const SOURCE_NAME: &str = "octomap_bench.cpp";
const BINARY_NAME: &str = "octomap_bench";
const OCTOMAP_HEADER: &str = "/usr/include/octomap/octomap.h";

/// Where the source copy, the binary and the box files go.
fn work_dir() -> PathBuf {
    option_env!("CARGO_TARGET_TMPDIR")
        .map(PathBuf::from)
        .unwrap_or_else(std::env::temp_dir)
}

/// A file name nobody else (other processes, other calls) is using.
fn unique_name(stem: &str, ext: &str) -> String {
    static COUNTER: AtomicUsize = AtomicUsize::new(0);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    format!("{stem}.{}.{n}.{ext}", std::process::id())
}

fn mtime(path: &Path) -> Option<SystemTime> {
    fs::metadata(path).and_then(|m| m.modified()).ok()
}

/// Writes `contents` to `path` through a temp file and a rename, so that a
/// concurrent reader never sees a half-written file.
fn write_atomically(path: &Path, contents: &str) -> Result<(), String> {
    let dir = path.parent().unwrap_or_else(|| Path::new("."));
    let tmp = dir.join(unique_name("octomap_src", "tmp"));
    fs::write(&tmp, contents).map_err(|e| format!("cannot write {}: {e}", tmp.display()))?;
    fs::rename(&tmp, path).map_err(|e| {
        let _ = fs::remove_file(&tmp);
        format!("cannot rename {} to {}: {e}", tmp.display(), path.display())
    })
}

/// Compiles octomap_bench.cpp once (`g++ -O2 -std=c++17 ... -loctomap
/// -loctomath`) into `CARGO_TARGET_TMPDIR` (or the system temp dir when
/// cargo did not set it), rebuilding only if the .cpp is newer than the
/// binary. The .cpp is mirrored into that directory and rewritten only when
/// its contents change, so the timestamps compare like the real file's.
/// Returns `Err` saying why when g++ or liboctomap-dev is missing.
#[allow(dead_code)]
pub fn build() -> Result<PathBuf, String> {
    let dir = work_dir();
    fs::create_dir_all(&dir).map_err(|e| format!("cannot create {}: {e}", dir.display()))?;
    let src = dir.join(SOURCE_NAME);
    let bin = dir.join(BINARY_NAME);

    let up_to_date_copy = fs::read_to_string(&src).is_ok_and(|s| s == SOURCE);
    if !up_to_date_copy {
        write_atomically(&src, SOURCE)?;
    }
    if let (Some(src_time), Some(bin_time)) = (mtime(&src), mtime(&bin)) {
        if src_time <= bin_time {
            return Ok(bin);
        }
    }

    let tmp_bin = dir.join(unique_name(BINARY_NAME, "bin"));
    let output = Command::new("g++")
        .args(["-O2", "-std=c++17"])
        .arg(&src)
        .arg("-o")
        .arg(&tmp_bin)
        .args(["-loctomap", "-loctomath"])
        .output()
        .map_err(|e| {
            if e.kind() == ErrorKind::NotFound {
                "g++ not found: install g++ to compare against OctoMap".to_string()
            } else {
                format!("cannot run g++: {e}")
            }
        })?;
    if !output.status.success() {
        let _ = fs::remove_file(&tmp_bin);
        let stderr = String::from_utf8_lossy(&output.stderr);
        return Err(if Path::new(OCTOMAP_HEADER).exists() {
            format!("g++ failed to build {}:\n{stderr}", src.display())
        } else {
            format!("liboctomap-dev is missing ({OCTOMAP_HEADER} not found); g++ said:\n{stderr}")
        });
    }
    fs::rename(&tmp_bin, &bin).map_err(|e| {
        let _ = fs::remove_file(&tmp_bin);
        format!("cannot move the built binary to {}: {e}", bin.display())
    })?;
    Ok(bin)
}

/// Runs the binary and returns its stdout, or `Err` with its stderr.
fn run(bin: &Path, args: &[&std::ffi::OsStr]) -> Result<String, String> {
    let Output {
        status,
        stdout,
        stderr,
    } = Command::new(bin)
        .args(args)
        .output()
        .map_err(|e| format!("cannot run {}: {e}", bin.display()))?;
    if !status.success() {
        return Err(format!(
            "{} failed ({status}):\n{}",
            bin.display(),
            String::from_utf8_lossy(&stderr)
        ));
    }
    String::from_utf8(stdout).map_err(|e| format!("{} wrote non-UTF-8 output: {e}", bin.display()))
}

fn parse<T: std::str::FromStr>(token: &str, line: &str) -> Result<T, String> {
    token
        .parse()
        .map_err(|_| format!("cannot parse `{token}` in octomap_bench output line `{line}`"))
}

/// OctoMap's timings and statistics for inserting a scan graph.
#[allow(dead_code)]
#[derive(Debug, Clone)]
pub struct InsertResult {
    /// Seconds per pass over all scans, `[rep][pass]`.
    pub pass_seconds: Vec<Vec<f64>>,
    /// `OcTree::memoryUsage()` after pass 1 of rep 1.
    pub memory_bytes: u64,
    /// `OcTree::size()` after pass 1 of rep 1.
    pub nodes: u64,
    /// `OcTree::getNumLeafNodes()` after pass 1 of rep 1.
    pub leaves: u64,
}

/// Inserts every scan of `graph` into a fresh `OcTree(resolution)` `passes`
/// times, like graph2tree does, and repeats that `reps` times.
#[allow(dead_code)]
pub fn insert(
    bin: &Path,
    graph: &Path,
    resolution: f64,
    passes: usize,
    reps: usize,
) -> Result<InsertResult, String> {
    if passes == 0 || reps == 0 {
        return Err("passes and reps must be at least 1".to_string());
    }
    if !(resolution.is_finite() && resolution > 0.0) {
        return Err(format!("bad resolution {resolution}"));
    }
    let res = resolution.to_string();
    let passes_s = passes.to_string();
    let reps_s = reps.to_string();
    let stdout = run(
        bin,
        &[
            "insert".as_ref(),
            graph.as_os_str(),
            res.as_ref(),
            passes_s.as_ref(),
            reps_s.as_ref(),
        ],
    )?;

    let mut seconds: Vec<Vec<Option<f64>>> = vec![vec![None; passes]; reps];
    let (mut memory_bytes, mut nodes, mut leaves) = (None, None, None);
    for line in stdout.lines() {
        let t: Vec<&str> = line.split_whitespace().collect();
        match t.as_slice() {
            ["insert", "rep", r, "pass", p, "seconds", s] => {
                let r: usize = parse(r, line)?;
                let p: usize = parse(p, line)?;
                let s: f64 = parse(s, line)?;
                let slot = r
                    .checked_sub(1)
                    .and_then(|r| seconds.get_mut(r))
                    .and_then(|row| p.checked_sub(1).and_then(|p| row.get_mut(p)))
                    .ok_or_else(|| format!("unexpected rep/pass in `{line}`"))?;
                *slot = Some(s);
            }
            ["memory_bytes", n] => memory_bytes = Some(parse(n, line)?),
            ["nodes", n] => nodes = Some(parse(n, line)?),
            ["leaves", n] => leaves = Some(parse(n, line)?),
            _ => {}
        }
    }
    let pass_seconds = seconds
        .into_iter()
        .map(|row| row.into_iter().collect::<Option<Vec<f64>>>())
        .collect::<Option<Vec<Vec<f64>>>>()
        .ok_or("octomap_bench did not report every pass")?;
    let missing = |what: &str| format!("octomap_bench did not report {what}");
    Ok(InsertResult {
        pass_seconds,
        memory_bytes: memory_bytes.ok_or_else(|| missing("memory_bytes"))?,
        nodes: nodes.ok_or_else(|| missing("nodes"))?,
        leaves: leaves.ok_or_else(|| missing("leaves"))?,
    })
}

/// OctoMap's answers and median times for box queries.
/// Answers: 0 free, 1 unknown, 2 occupied.
#[allow(dead_code)]
#[derive(Debug, Clone)]
pub struct QueryResult {
    /// Per box, by `search()` on every finest voxel overlapping the box.
    pub answers: Vec<u8>,
    /// Per box, median nanoseconds over the reps for `answers`.
    pub ns_median: Vec<f64>,
    /// Per box, by walking `begin_leafs_bbx` over the box's voxel range.
    pub leaf_answers: Vec<u8>,
    /// Per box, median nanoseconds over the reps for `leaf_answers`.
    pub leaf_ns_median: Vec<f64>,
}

/// Writes the boxes (`(min, max)` in metres) to a temp file under
/// `CARGO_TARGET_TMPDIR` and runs the query mode on the `.ot` map.
#[allow(dead_code)]
pub fn query(
    bin: &Path,
    map_ot: &Path,
    boxes: &[([f64; 3], [f64; 3])],
    reps: usize,
) -> Result<QueryResult, String> {
    if reps == 0 {
        return Err("reps must be at least 1".to_string());
    }
    let mut text = String::new();
    for (min, max) in boxes {
        if min.iter().chain(max).any(|v| !v.is_finite()) {
            return Err(format!("non-finite box {min:?} {max:?}"));
        }
        // `Display` for f64 is the shortest exact round-trip form, never
        // exponent notation, so strtod reads back the same value.
        text.push_str(&format!(
            "{} {} {} {} {} {}\n",
            min[0], min[1], min[2], max[0], max[1], max[2]
        ));
    }
    let dir = work_dir();
    fs::create_dir_all(&dir).map_err(|e| format!("cannot create {}: {e}", dir.display()))?;
    let boxes_path = dir.join(unique_name("octomap_boxes", "txt"));
    fs::write(&boxes_path, text)
        .map_err(|e| format!("cannot write {}: {e}", boxes_path.display()))?;
    let reps_s = reps.to_string();
    let out = run(
        bin,
        &[
            "query".as_ref(),
            map_ot.as_os_str(),
            boxes_path.as_os_str(),
            reps_s.as_ref(),
        ],
    );
    let _ = fs::remove_file(&boxes_path);
    let stdout = out?;

    let n = boxes.len();
    let mut search: Vec<Option<(u8, f64)>> = vec![None; n];
    let mut leafs: Vec<Option<(u8, f64)>> = vec![None; n];
    for line in stdout.lines() {
        let t: Vec<&str> = line.split_whitespace().collect();
        let (table, i, a, x) = match t.as_slice() {
            ["query", "box", i, "answer", a, "ns_median", x] => (&mut search, i, a, x),
            ["leafquery", "box", i, "answer", a, "ns_median", x] => (&mut leafs, i, a, x),
            _ => continue,
        };
        let i: usize = parse(i, line)?;
        let a: u8 = parse(a, line)?;
        let x: f64 = parse(x, line)?;
        if a > 2 {
            return Err(format!("unexpected answer in `{line}`"));
        }
        let slot = table
            .get_mut(i)
            .ok_or_else(|| format!("unexpected box index in `{line}`"))?;
        *slot = Some((a, x));
    }
    let split = |table: Vec<Option<(u8, f64)>>, what: &str| {
        table
            .into_iter()
            .collect::<Option<Vec<(u8, f64)>>>()
            .map(|v| v.into_iter().unzip::<u8, f64, Vec<u8>, Vec<f64>>())
            .ok_or_else(|| format!("octomap_bench did not report every box for {what}"))
    };
    let (answers, ns_median) = split(search, "query")?;
    let (leaf_answers, leaf_ns_median) = split(leafs, "leafquery")?;
    Ok(QueryResult {
        answers,
        ns_median,
        leaf_answers,
        leaf_ns_median,
    })
}
