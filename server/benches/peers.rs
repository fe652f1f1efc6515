//! The peer engines, Bonxai and DUFOMap, run beside Canopy in the map bench.
//!
//! Neither is part of the project and neither is copied into it. Both come from
//! `../shared/peers` (from the repository root), which holds Bonxai's source snapshot
//! (MPL-2.0, with its licence) and one harness per peer that inserts a KITTI folder
//! (`velodyne/*.bin` + `poses.txt`, as in `../shared/data/<recording>/`) and prints the
//! seconds spent inside the peer's insertion call as `insert_s=...`:
//!
//! - Bonxai: `harness/bonxai_kitti.cpp` and Bonxai's `probabilistic_map.cpp` are compiled
//!   once with `g++ -O3 -march=native` into the bench's temp dir under `target/`. The
//!   binary's name carries a hash of every source and header file and of the flags, so an
//!   edited snapshot or new flags build a new binary and an unchanged one is reused.
//! - DUFOMap: the PyPI package `dufomap` (pinned) is installed once into a venv under
//!   `target/`, and `harness/dufomap_kitti.py` runs in it, with 1 or 2 threads.
//!
//! Each harness run is its own process, so the bench can interleave them with Canopy's and
//! OctoMap's repetitions. When something is missing (the snapshot, `g++`, Eigen, Python, or
//! pip cannot install the package) [`Peers::prepare`] keeps the reason and that peer's
//! columns print `-`; the bench never fails for a peer.
//!
//! The harnesses insert a folder once, scan after scan. For saturated space the bench
//! makes KITTI folders that list the recording's scans several times over (symbolic links
//! to the same `.bin` files, `poses.txt` repeated), so the harness, unchanged, inserts the
//! recording pass after pass into one map ([`Repeated`]).

use std::fs;
use std::io::ErrorKind;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

/// The DUFOMap release installed from PyPI.
const DUFOMAP_VERSION: &str = "1.1.1";
/// Bonxai's compiler flags (`../shared/peers/README.md`'s build line).
const BONXAI_FLAGS: [&str; 4] = ["-O3", "-march=native", "-DNDEBUG", "-std=c++17"];
const EIGEN_DIR: &str = "/usr/include/eigen3";

/// One peer column.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Peer {
    Bonxai,
    Dufomap { threads: u32 },
}

/// The peer columns, in table order.
pub const ALL: [Peer; 3] = [
    Peer::Bonxai,
    Peer::Dufomap { threads: 1 },
    Peer::Dufomap { threads: 2 },
];

impl Peer {
    /// The column's name.
    pub fn name(self) -> String {
        match self {
            Peer::Bonxai => "Bonxai".to_owned(),
            Peer::Dufomap { threads: 1 } => "DUFOMap 1 thread".to_owned(),
            Peer::Dufomap { threads } => format!("DUFOMap {threads} threads"),
        }
    }
}

/// What the bench can run: the Bonxai binary and the venv's Python, or why not.
pub struct Peers {
    bonxai: Result<PathBuf, String>,
    python: Result<PathBuf, String>,
    shared: PathBuf,
}

/// `../shared/peers` from the repository root.
fn shared_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/peers")
}

/// Where the binary, the venv and the repeated folders go (under `target/`).
pub fn work_dir() -> PathBuf {
    option_env!("CARGO_TARGET_TMPDIR")
        .map(PathBuf::from)
        .unwrap_or_else(std::env::temp_dir)
        .join("peers")
}

/// FNV-1a, 64 bits: a hash that stays the same across Rust releases, for the binary's name.
fn fnv1a(hash: &mut u64, bytes: &[u8]) {
    for &b in bytes {
        *hash ^= u64::from(b);
        *hash = hash.wrapping_mul(0x0100_0000_01b3);
    }
}

/// Every file under `dir`, sorted, so the hash does not depend on directory order.
fn files_under(dir: &Path, out: &mut Vec<PathBuf>) -> Result<(), String> {
    let entries = fs::read_dir(dir).map_err(|e| format!("cannot list {}: {e}", dir.display()))?;
    let mut paths: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).collect();
    paths.sort();
    for p in paths {
        if p.is_dir() {
            files_under(&p, out)?;
        } else {
            out.push(p);
        }
    }
    Ok(())
}

/// The last lines of a tool's stderr, for a reason that fits a table note.
fn tail(bytes: &[u8], lines: usize) -> String {
    let text = String::from_utf8_lossy(bytes);
    let all: Vec<&str> = text.lines().collect();
    all[all.len().saturating_sub(lines)..].join("\n")
}

/// Runs a build step; `what` names it in errors, `missing` says what to install when its
/// program is not found.
fn run_tool(cmd: &mut Command, what: &str, missing: &str) -> Result<(), String> {
    let out = cmd.stdin(Stdio::null()).output().map_err(|e| {
        if e.kind() == ErrorKind::NotFound {
            format!("{what}: {:?} not found ({missing})", cmd.get_program())
        } else {
            format!("{what}: cannot run it: {e}")
        }
    })?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "{what} failed ({}): {}",
            out.status,
            tail(&out.stderr, 6)
        ))
    }
}

/// Compiles Bonxai's harness once; returns the binary, or why it cannot.
fn build_bonxai(shared: &Path) -> Result<PathBuf, String> {
    let harness = shared.join("harness/bonxai_kitti.cpp");
    let bonxai = shared.join("bonxai");
    let map_src = bonxai.join("bonxai_map/src/probabilistic_map.cpp");
    let includes = [
        bonxai.join("bonxai_core/include"),
        bonxai.join("bonxai_map/include"),
    ];
    for p in [&harness, &map_src] {
        if !p.is_file() {
            return Err(format!("{} not found", p.display()));
        }
    }
    if !Path::new(EIGEN_DIR).join("Eigen/Geometry").is_file() {
        return Err(format!(
            "Eigen is missing ({EIGEN_DIR}/Eigen/Geometry): apt-get install -y libeigen3-dev"
        ));
    }
    let mut sources = vec![harness.clone(), map_src.clone()];
    for inc in &includes {
        files_under(inc, &mut sources)?;
    }
    let mut hash = 0xcbf2_9ce4_8422_2325u64;
    for flag in BONXAI_FLAGS {
        fnv1a(&mut hash, flag.as_bytes());
        fnv1a(&mut hash, &[0]);
    }
    for src in &sources {
        let bytes = fs::read(src).map_err(|e| format!("cannot read {}: {e}", src.display()))?;
        fnv1a(
            &mut hash,
            src.strip_prefix(shared)
                .unwrap_or(src)
                .as_os_str()
                .as_encoded_bytes(),
        );
        fnv1a(&mut hash, &(bytes.len() as u64).to_le_bytes());
        fnv1a(&mut hash, &bytes);
    }
    let dir = work_dir();
    fs::create_dir_all(&dir).map_err(|e| format!("cannot create {}: {e}", dir.display()))?;
    let bin = dir.join(format!("bonxai_kitti-{hash:016x}"));
    if bin.is_file() {
        return Ok(bin);
    }
    let tmp = dir.join(format!(
        "bonxai_kitti-{hash:016x}.{}.tmp",
        std::process::id()
    ));
    eprintln!("peers: compiling Bonxai's harness into {}", bin.display());
    let mut cmd = Command::new("g++");
    cmd.args(BONXAI_FLAGS).arg(format!("-I{EIGEN_DIR}"));
    for inc in &includes {
        cmd.arg(format!("-I{}", inc.display()));
    }
    cmd.arg(&harness).arg(&map_src).arg("-o").arg(&tmp);
    if let Err(e) = run_tool(&mut cmd, "g++", "install g++") {
        let _ = fs::remove_file(&tmp);
        return Err(e);
    }
    fs::rename(&tmp, &bin).map_err(|e| {
        let _ = fs::remove_file(&tmp);
        format!("cannot move the built binary to {}: {e}", bin.display())
    })?;
    Ok(bin)
}

/// Makes the venv with `dufomap` once; returns its Python, or why it cannot.
fn prepare_dufomap(shared: &Path) -> Result<PathBuf, String> {
    let harness = shared.join("harness/dufomap_kitti.py");
    if !harness.is_file() {
        return Err(format!("{} not found", harness.display()));
    }
    let venv = work_dir().join(format!("venv-dufomap-{DUFOMAP_VERSION}"));
    let python = venv.join("bin/python");
    let ready = venv.join("installed");
    if ready.is_file() && python.is_file() {
        return Ok(python);
    }
    eprintln!(
        "peers: installing dufomap=={DUFOMAP_VERSION} into {}",
        venv.display()
    );
    run_tool(
        Command::new("python3").arg("-m").arg("venv").arg(&venv),
        "python3 -m venv",
        "install python3 and its venv module",
    )?;
    run_tool(
        Command::new(venv.join("bin/pip"))
            .args(["install", "--quiet"])
            .arg(format!("dufomap=={DUFOMAP_VERSION}")),
        &format!("pip install dufomap=={DUFOMAP_VERSION}"),
        "the venv has no pip",
    )?;
    run_tool(
        Command::new(&python).args(["-c", "from dufomap import dufomap"]),
        "importing dufomap in the venv",
        "the venv has no python",
    )?;
    fs::write(&ready, DUFOMAP_VERSION)
        .map_err(|e| format!("cannot write {}: {e}", ready.display()))?;
    Ok(python)
}

/// The `insert_s=` figure of a harness's stdout.
fn parse_insert_s(stdout: &str) -> Result<f64, String> {
    let token = stdout
        .split_whitespace()
        .find_map(|t| t.strip_prefix("insert_s="))
        .ok_or_else(|| format!("no insert_s= in the harness output `{}`", stdout.trim()))?;
    let s: f64 = token
        .parse()
        .map_err(|_| format!("cannot parse insert_s={token}"))?;
    if s.is_finite() && s >= 0.0 {
        Ok(s)
    } else {
        Err(format!("bad insert_s={token}"))
    }
}

impl Peers {
    /// Builds Bonxai's harness and DUFOMap's venv where they are missing.
    pub fn prepare() -> Peers {
        let shared = shared_dir();
        let (bonxai, python) = if shared.is_dir() {
            (build_bonxai(&shared), prepare_dufomap(&shared))
        } else {
            let why = format!("{} not found", shared.display());
            (Err(why.clone()), Err(why))
        };
        for (name, r) in [("Bonxai", &bonxai), ("DUFOMap", &python)] {
            if let Err(e) = r {
                eprintln!("{name} comparison skipped: {e}");
            }
        }
        Peers {
            bonxai,
            python,
            shared,
        }
    }

    /// No peers (`--no-peers`).
    pub fn off() -> Peers {
        let why = || Err("--no-peers".to_owned());
        Peers {
            bonxai: why(),
            python: why(),
            shared: shared_dir(),
        }
    }

    /// Whether `peer` can run here.
    pub fn has(&self, peer: Peer) -> bool {
        match peer {
            Peer::Bonxai => self.bonxai.is_ok(),
            Peer::Dufomap { .. } => self.python.is_ok(),
        }
    }

    /// A line per peer that cannot run, saying why (empty when both run).
    pub fn skipped(&self) -> Vec<String> {
        [("Bonxai", &self.bonxai), ("DUFOMap", &self.python)]
            .into_iter()
            .filter_map(|(name, r)| r.as_ref().err().map(|e| format!("{name} skipped: {e}")))
            .collect()
    }

    /// Seconds `peer`'s harness spends inserting the KITTI folder `kitti` at 0.1 m, in one
    /// process of its own.
    pub fn insert(&self, peer: Peer, kitti: &Path) -> Result<f64, String> {
        let mut cmd = match peer {
            Peer::Bonxai => {
                let bin = self.bonxai.as_ref().map_err(Clone::clone)?;
                let mut c = Command::new(bin);
                c.arg(kitti).args(["0.1", "1e6"]);
                c
            }
            Peer::Dufomap { threads } => {
                let python = self.python.as_ref().map_err(Clone::clone)?;
                let mut c = Command::new(python);
                c.arg(self.shared.join("harness/dufomap_kitti.py"))
                    .arg(kitti)
                    .args(["--threads", &threads.to_string(), "--res", "0.1"]);
                c
            }
        };
        let out = cmd
            .stdin(Stdio::null())
            .output()
            .map_err(|e| format!("cannot run {}'s harness: {e}", peer.name()))?;
        if !out.status.success() {
            return Err(format!(
                "{}'s harness failed ({}): {}",
                peer.name(),
                out.status,
                tail(&out.stderr, 6)
            ));
        }
        parse_insert_s(&String::from_utf8_lossy(&out.stdout))
    }
}

impl Peers {
    /// Seconds of one pass in saturated space: one run on `five` (the recording 5 times
    /// over) and one on `ten` (10 times), and the mean of passes 6-10, (ten - five) / 5.
    pub fn sixth_pass(&self, peer: Peer, five: &Repeated, ten: &Repeated) -> Result<f64, String> {
        if five.passes != 5 || ten.passes != 10 {
            return Err("sixth_pass wants the 5- and 10-pass folders".to_owned());
        }
        let a = self.insert(peer, &five.dir)?;
        let b = self.insert(peer, &ten.dir)?;
        Ok((b - a) / 5.0)
    }

    /// `run` once for every peer that can run; each figure goes onto its column's list
    /// (`times[i]` for [`ALL`]`[i]`). A failed run prints why and adds nothing.
    pub fn each(&self, times: &mut [Vec<f64>], mut run: impl FnMut(Peer) -> Result<f64, String>) {
        for (t, peer) in times.iter_mut().zip(ALL) {
            if self.has(peer) {
                match run(peer) {
                    Ok(s) => t.push(s),
                    Err(e) => eprintln!("{} run failed: {e}", peer.name()),
                }
            }
        }
    }
}

/// A KITTI folder under `target/` listing a recording's scans `passes` times over; removed
/// when dropped.
pub struct Repeated {
    dir: PathBuf,
    passes: usize,
}

impl Repeated {
    /// Links `kitti`'s scans `passes` times into a new folder, with the poses repeated.
    pub fn new(kitti: &Path, name: &str, passes: usize) -> Result<Repeated, String> {
        let poses_path = kitti.join("poses.txt");
        let poses = fs::read_to_string(&poses_path)
            .map_err(|e| format!("cannot read {}: {e}", poses_path.display()))?;
        let poses: Vec<&str> = poses.lines().filter(|l| !l.trim().is_empty()).collect();
        let scans_dir = kitti.join("velodyne");
        let mut scans = Vec::new();
        for e in fs::read_dir(&scans_dir)
            .map_err(|e| format!("cannot list {}: {e}", scans_dir.display()))?
        {
            let p = e
                .map_err(|e| format!("cannot list {}: {e}", scans_dir.display()))?
                .path();
            if p.extension().is_some_and(|x| x == "bin") {
                scans.push(p);
            }
        }
        scans.sort();
        let n = scans.len().min(poses.len());
        if n == 0 {
            return Err(format!("{} holds no scan with a pose", kitti.display()));
        }
        let dir = work_dir().join(format!("{name}-x{passes}.{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        let folder = Repeated { dir, passes };
        let velodyne = folder.dir.join("velodyne");
        fs::create_dir_all(&velodyne)
            .map_err(|e| format!("cannot create {}: {e}", velodyne.display()))?;
        let mut text = String::new();
        for pass in 0..passes {
            for (i, scan) in scans[..n].iter().enumerate() {
                let target = fs::canonicalize(scan)
                    .map_err(|e| format!("cannot resolve {}: {e}", scan.display()))?;
                let link = velodyne.join(format!("{:06}.bin", pass * n + i));
                std::os::unix::fs::symlink(&target, &link)
                    .map_err(|e| format!("cannot link {}: {e}", link.display()))?;
                text.push_str(poses[i]);
                text.push('\n');
            }
        }
        let poses_out = folder.dir.join("poses.txt");
        fs::write(&poses_out, text)
            .map_err(|e| format!("cannot write {}: {e}", poses_out.display()))?;
        Ok(folder)
    }
}

impl Drop for Repeated {
    fn drop(&mut self) {
        let _ = fs::remove_dir_all(&self.dir);
    }
}
