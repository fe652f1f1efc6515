//! Windows: OctoMap's 16-level cube cut out of a map of any depth, shifted near the origin,
//! so that a map grown past OctoMap's cube (say, poses 5 km from the origin) can still be
//! written as an OctoMap `.bt`/`.ot` file.
//!
//! - **Shift.** Every voxel key moves by the same whole number of voxels per axis:
//!   window key = map key + shift, window point = map point + shift × resolution. On each
//!   axis the shift is the multiple of [`WINDOW_SHIFT_STEP`] (1024 voxels) nearest to the
//!   centre's voxel key `k = floor(c / res)`, negated: `-floor((k + 512) / 1024) × 1024`.
//!   So the centre's voxel lands within 512 voxels of the origin (in `[-512, 511]`), the
//!   cube (keys `[-2^15, 2^15)`) reaches at least 32256 voxels from it on every side, and
//!   the map's nodes of up to 1024 voxels keep their shape: the window's tree is no larger
//!   than that part of the map's. A centre within 512 voxels of the origin gives a zero
//!   shift; the window of a 16-level map is then the whole map.
//! - **Voxels.** The window holds exactly the map's known voxels whose shifted keys lie in
//!   the cube, with their log-odds bit for bit, as OctoMap's canonical (pruned) tree. A
//!   pruned leaf that straddles the cube's border is cut at it.
//! - **Left out.** [`MapWindow::left_out_voxels`] counts the known voxels outside the cube
//!   (at the map's resolution: a pruned leaf counts as every voxel it covers).
//! - **File.** [`MapWindow::write_ot`] and [`MapWindow::write_bt`] write the window as the
//!   map's own writers do, with one more comment line after the first (which OctoMap's
//!   readers, and Canopy's, skip): `# canopy window: shift_voxels X Y Z shift_m X Y Z
//!   left_out_voxels N`.
//!
//! Building a window copies the window's part of the map (in the engine's storage); the
//! map itself is only read.

use std::io::{self, Write};

use super::key::child_offset;
use super::key::{half_span, Key, OCTOMAP_DEPTH};
use super::octomap_file::FileError;
use super::query::NodeRef;
use super::tree::{Octree, Slot};
use super::{MapError, OccupancyMap, SensorModel};

/// The window's shift is a multiple of this many voxels on every axis (see the module
/// docs).
pub const WINDOW_SHIFT_STEP: i64 = 1024;

/// A map's window: OctoMap's 16-level cube around a centre, shifted near the origin (see
/// the [module docs](self)).
#[derive(Debug, Clone)]
pub struct MapWindow {
    map: OccupancyMap,
    shift_voxels: [i64; 3],
    left_out_voxels: u64,
}

impl MapWindow {
    /// The window as a 16-level map, in the shifted frame.
    pub fn map(&self) -> &OccupancyMap {
        &self.map
    }

    /// Voxels added to every key, per axis (multiples of [`WINDOW_SHIFT_STEP`]).
    pub fn shift_voxels(&self) -> [i64; 3] {
        self.shift_voxels
    }

    /// The shift in metres: `shift_voxels × resolution`, in f64.
    pub fn shift_m(&self) -> [f64; 3] {
        let res = self.map.resolution_m();
        self.shift_voxels.map(|s| s as f64 * res)
    }

    /// Known voxels of the map outside the window, which the window leaves out; saturates
    /// at `u64::MAX` (only a region of more than 2^64 known voxels reaches it).
    pub fn left_out_voxels(&self) -> u64 {
        self.left_out_voxels
    }

    /// The comment line the files carry (without its end of line).
    pub fn comment(&self) -> String {
        let [x, y, z] = self.shift_voxels;
        let [mx, my, mz] = self.shift_m();
        format!(
            "# canopy window: shift_voxels {x} {y} {z} shift_m {mx} {my} {mz} \
             left_out_voxels {}",
            self.left_out_voxels
        )
    }

    /// Writes the window as an OctoMap `.ot` file, with [`Self::comment`] as its second
    /// line.
    pub fn write_ot(&self, w: impl Write) -> Result<(), FileError> {
        self.map.write_ot(AfterFirstLine::new(w, self.comment()))
    }

    /// Writes the window as an OctoMap `.bt` file, with [`Self::comment`] as its second
    /// line.
    pub fn write_bt(&self, w: impl Write) -> Result<(), FileError> {
        self.map.write_bt(AfterFirstLine::new(w, self.comment()))
    }
}

impl OccupancyMap {
    /// The shift of the window around `centre_m` (world metres), in voxels per axis (see
    /// the [window docs](crate::map::window)).
    ///
    /// Errors: a non-finite coordinate ([`MapError::NonFinite`] naming `window_centre_m.x`,
    /// `.y` or `.z`), or a centre outside the deepest tree Canopy builds.
    pub fn window_shift(&self, centre_m: [f64; 3]) -> Result<[i64; 3], MapError> {
        const FIELDS: [&str; 3] = [
            "window_centre_m.x",
            "window_centre_m.y",
            "window_centre_m.z",
        ];
        let mut shift = [0i64; 3];
        for a in 0..3 {
            let c = centre_m[a];
            if !c.is_finite() {
                return Err(MapError::NonFinite {
                    field: FIELDS[a],
                    value: c,
                });
            }
            let k = self.grid.key_axis(c).ok_or(MapError::OutOfBounds {
                field: FIELDS[a],
                limit_m: half_span(super::MAX_DEPTH) as f64 * self.resolution_m(),
            })?;
            let step = WINDOW_SHIFT_STEP;
            shift[a] = -(i64::from(k) + step / 2).div_euclid(step) * step;
        }
        Ok(shift)
    }

    /// The window around `centre_m` (world metres): OctoMap's 16-level cube, shifted near
    /// the origin, holding exactly this map's voxels there (see the
    /// [window docs](crate::map::window)). Works for a map of any depth.
    ///
    /// Errors: as [`Self::window_shift`].
    pub fn window(&self, centre_m: [f64; 3]) -> Result<MapWindow, MapError> {
        let shift = self.window_shift(centre_m)?;
        let model = self.model;
        let mut out = OccupancyMap::with_model(self.resolution_m(), model)?;
        let h = half_span(OCTOMAP_DEPTH);
        let d = self.store.depth;
        let hd = half_span(d);
        let mut left_out = 0u128;
        let mut stack = vec![(NodeRef::Slot(self.store.root), 0u32, [-hd; 3])];
        while let Some((node, t, lo)) = stack.pop() {
            if node == NodeRef::Slot(Slot::Empty) {
                continue;
            }
            let edge = 1i64 << (d - t);
            let Some(children) = self.store.node_children(node) else {
                // A leaf: its shifted cube, cut at the window's border.
                let value = self.store.node_summary(node).max;
                let clo: [i64; 3] = std::array::from_fn(|a| (lo[a] + shift[a]).max(-h));
                let chi: [i64; 3] = std::array::from_fn(|a| (lo[a] + shift[a] + edge).min(h) - 1);
                let inside: u128 = (0..3)
                    .map(|a| (chi[a] - clo[a] + 1).max(0) as u128)
                    .product();
                let whole = (edge as u128).pow(3);
                left_out += whole - inside;
                if inside == whole && clo.iter().all(|&c| (c + h).rem_euclid(edge) == 0) {
                    // Inside and aligned (every leaf of up to 1024 voxels, the shift being
                    // a multiple of that): the same node in the window's tree.
                    let k: Key = clo.map(|c| c as i32);
                    out.store
                        .set_region(k, OCTOMAP_DEPTH - (d - t), value, &model);
                } else if inside > 0 {
                    fill(&mut out.store, &model, clo, chi, value);
                }
                continue;
            };
            let half = edge / 2;
            for (i, c) in children.iter().enumerate() {
                if let Some(c) = c {
                    let off = child_offset(i);
                    stack.push((*c, t + 1, std::array::from_fn(|a| lo[a] + off[a] * half)));
                }
            }
        }
        out.store.rebuild_summaries(&model);
        Ok(MapWindow {
            map: out,
            shift_voxels: shift,
            left_out_voxels: u64::try_from(left_out).unwrap_or(u64::MAX),
        })
    }
}

/// Sets every voxel of the inclusive key box `[lo, hi]` (inside a 16-level tree) to `value`,
/// as the fewest aligned nodes: those inside the box whose parents are not.
fn fill(store: &mut Octree, model: &SensorModel, lo: [i64; 3], hi: [i64; 3], value: f32) {
    let h = half_span(OCTOMAP_DEPTH);
    let mut stack = vec![(0u32, [-h; 3])];
    while let Some((t, nlo)) = stack.pop() {
        let edge = 1i64 << (OCTOMAP_DEPTH - t);
        if (0..3).any(|a| nlo[a] > hi[a] || nlo[a] + edge - 1 < lo[a]) {
            continue;
        }
        if (0..3).all(|a| nlo[a] >= lo[a] && nlo[a] + edge - 1 <= hi[a]) {
            // Keys of a 16-level tree fit in i32.
            let k: Key = nlo.map(|c| c as i32);
            store.set_region(k, t, value, model);
            continue;
        }
        let half = edge / 2;
        for i in 0..8 {
            let off = child_offset(i);
            stack.push((t + 1, std::array::from_fn(|a| nlo[a] + off[a] * half)));
        }
    }
}

/// A writer that inserts one line after the first end of line it passes on.
struct AfterFirstLine<W> {
    inner: W,
    /// The line to insert (with its end of line), until it is written.
    line: Option<Vec<u8>>,
}

impl<W> AfterFirstLine<W> {
    fn new(inner: W, line: String) -> Self {
        let mut line = line.into_bytes();
        line.push(b'\n');
        Self {
            inner,
            line: Some(line),
        }
    }
}

impl<W: Write> Write for AfterFirstLine<W> {
    fn write(&mut self, data: &[u8]) -> io::Result<usize> {
        let Some(line) = &self.line else {
            return self.inner.write(data);
        };
        match data.iter().position(|&b| b == b'\n') {
            None => {
                self.inner.write_all(data)?;
                Ok(data.len())
            }
            Some(i) => {
                self.inner.write_all(&data[..=i])?;
                self.inner.write_all(line)?;
                self.line = None;
                Ok(i + 1)
            }
        }
    }

    fn flush(&mut self) -> io::Result<()> {
        self.inner.flush()
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use std::collections::HashMap;

    use super::*;
    use crate::map::reference::ReferenceMap;
    use crate::map::reference::SplitMix64;
    use crate::map::{InsertMode, Scan, MAX_DEPTH};

    /// `rays` rays from `origin` to points up to `radius` metres away.
    fn scan(origin: [f32; 3], radius: f64, rays: usize, seed: u64) -> Scan {
        let mut rng = SplitMix64::new(seed);
        let points = (0..rays)
            .map(|_| std::array::from_fn(|a| origin[a] + rng.uniform(-radius, radius) as f32))
            .collect();
        Scan::world(points, origin)
    }

    /// Every known voxel of a map, by key, as log-odds bits: the naive expansion of its
    /// leaves.
    fn voxels(map: &OccupancyMap) -> HashMap<[i64; 3], u32> {
        let reference = ReferenceMap::from_map(map).unwrap();
        let voxels = reference.voxels.into_iter();
        voxels
            .map(|(k, v)| (k.map(i64::from), v.to_bits()))
            .collect()
    }

    fn file_of(
        window: &MapWindow,
        write: fn(&MapWindow, &mut Vec<u8>) -> Result<(), FileError>,
    ) -> Vec<u8> {
        let mut bytes = Vec::new();
        write(window, &mut bytes).unwrap();
        bytes
    }

    /// The file's lines but the second (the window comment).
    fn without_comment(file: &[u8]) -> Vec<u8> {
        let first = file.iter().position(|&b| b == b'\n').unwrap() + 1;
        let second = first + file[first..].iter().position(|&b| b == b'\n').unwrap() + 1;
        [&file[..first], &file[second..]].concat()
    }

    /// A 17-level map (scans 5 km out, boxes across the window's border and beyond it):
    /// the window file read back holds exactly the map's voxels inside the cube, shifted,
    /// and the left-out count is the naive count of the others.
    #[test]
    fn window_voxels_are_the_maps_voxels_shifted() {
        let mut map = OccupancyMap::new(0.1).unwrap();
        let origin = [5000.3f32, 20.1, 1.7];
        for seed in 0..2 {
            map.insert_scan(&scan(origin, 25.0, 1500, seed), InsertMode::fastest())
                .unwrap();
        }
        let centre = origin.map(f64::from);
        let shift = map.window_shift(centre).unwrap();
        let kc = map.grid().key(origin).unwrap();
        // The first key past the window's +x border, and a box across it, one beyond it.
        let border = (half_span(OCTOMAP_DEPTH) - shift[0]) as i32;
        map.fill_keys(
            [border - 20, kc[1] - 5, kc[2] - 5],
            [border + 19, kc[1] + 5, kc[2] + 5],
            1.5,
        )
        .unwrap();
        map.fill_keys(
            [border + 5000, kc[1], kc[2]],
            [border + 5003, kc[1] + 3, kc[2] + 3],
            -1.0,
        )
        .unwrap();
        assert!(map.depth() > OCTOMAP_DEPTH, "depth {}", map.depth());

        let window = map.window(centre).unwrap();
        assert_eq!(window.shift_voxels(), shift);
        assert!(shift.iter().all(|s| s % WINDOW_SHIFT_STEP == 0));
        assert!((0..3).all(|a| (i64::from(kc[a]) + shift[a]).abs() <= WINDOW_SHIFT_STEP / 2));

        let h = half_span(OCTOMAP_DEPTH);
        let mut expected = HashMap::new();
        let mut left_out = 0u64;
        for (k, v) in voxels(&map) {
            let s: [i64; 3] = std::array::from_fn(|a| k[a] + shift[a]);
            if s.iter().all(|&c| (-h..h).contains(&c)) {
                expected.insert(s, v);
            } else {
                left_out += 1;
            }
        }
        assert_eq!(left_out, 20 * 11 * 11 + 4 * 4 * 4);
        assert_eq!(window.left_out_voxels(), left_out);

        let ot = file_of(&window, |w, out| w.write_ot(out));
        let comment = format!("{}\n", window.comment());
        assert!(
            ot[ot.iter().position(|&b| b == b'\n').unwrap() + 1..].starts_with(comment.as_bytes())
        );
        let back = OccupancyMap::read_ot(ot.as_slice()).unwrap();
        assert_eq!(back.depth(), OCTOMAP_DEPTH);
        assert!(
            voxels(&back) == expected,
            "the window's voxels differ from the map's"
        );
        // The tree is the canonical one: written again, the same file.
        let mut again = Vec::new();
        back.write_ot(&mut again).unwrap();
        assert_eq!(again, without_comment(&ot));

        // The .bt window is the window map's own .bt.
        let bt = file_of(&window, |w, out| w.write_bt(out));
        let mut plain = Vec::new();
        window.map().write_bt(&mut plain).unwrap();
        assert_eq!(without_comment(&bt), plain);
        assert!(OccupancyMap::read_bt(bt.as_slice()).is_ok());
    }

    /// A pruned leaf far larger than the shift step (2^16 voxels on a side) is cut at the
    /// window's border: the window holds exactly the part inside.
    #[test]
    fn big_leaves_are_cut_at_the_border() {
        let mut map = OccupancyMap::new(0.25).unwrap();
        while map.depth() < 18 {
            map.store.grow();
        }
        let model = map.model;
        map.store.set_region([0, 0, 0], 2, model.clamp_max, &model);
        map.store.rebuild_summaries(&model);
        assert_eq!(map.stats().leaves, 1);
        let centre = [60_000.0 * 0.25 + 0.1, 0.1, 0.1];
        let window = map.window(centre).unwrap();
        // 60000 is nearest to 59 × 1024.
        assert_eq!(window.shift_voxels(), [-60_416, 0, 0]);
        assert_eq!(window.shift_m(), [-15_104.0, 0.0, 0.0]);
        // Inside: x in [27648, 65535], y and z in [0, 32767].
        let inside = 37_888u64 * 32_768 * 32_768;
        assert_eq!(window.left_out_voxels(), (1u64 << 48) - inside);
        let w = window.map();
        let mut known = 0u64;
        let reach = 32_768.0 * 0.25;
        w.visit_leaves([-reach; 3], [reach; 3], None, |l| {
            assert_eq!(l.logodds, model.clamp_max);
            known += l.edge_voxels.pow(3);
        })
        .unwrap();
        assert_eq!(known, inside);
        let at = |k: Key| w.voxel_logodds(k);
        assert_eq!(at([-32_768, 0, 0]), Some(model.clamp_max));
        assert_eq!(at([5_119, 32_767, 32_767]), Some(model.clamp_max));
        assert_eq!(at([5_120, 0, 0]), None);
        assert_eq!(at([0, -1, 0]), None);
    }

    /// A 16-level map's window around the origin is the whole map, unshifted: its files are
    /// the map's own but for the comment line.
    #[test]
    fn a_window_at_the_origin_is_the_whole_map() {
        let mut map = OccupancyMap::new(0.1).unwrap();
        map.insert_scan(&scan([0.3, -0.2, 0.1], 20.0, 800, 7), InsertMode::fastest())
            .unwrap();
        let window = map.window([0.3, -0.2, 0.1]).unwrap();
        assert_eq!(window.shift_voxels(), [0; 3]);
        assert_eq!(window.left_out_voxels(), 0);
        assert_eq!(
            window.comment(),
            "# canopy window: shift_voxels 0 0 0 shift_m 0 0 0 left_out_voxels 0"
        );
        let (mut ot, mut bt) = (Vec::new(), Vec::new());
        map.write_ot(&mut ot).unwrap();
        map.write_bt(&mut bt).unwrap();
        assert_eq!(without_comment(&file_of(&window, |w, o| w.write_ot(o))), ot);
        assert_eq!(without_comment(&file_of(&window, |w, o| w.write_bt(o))), bt);
    }

    #[test]
    fn bad_centres_are_refused_naming_the_axis() {
        let map = OccupancyMap::new(0.1).unwrap();
        let e = map.window([0.0, f64::NAN, 0.0]).unwrap_err();
        assert!(e.to_string().contains("window_centre_m.y"), "{e}");
        let e = map.window([0.0, 0.0, f64::INFINITY]).unwrap_err();
        assert!(e.to_string().contains("window_centre_m.z"), "{e}");
        let far = 2.0 * half_span(MAX_DEPTH) as f64 * 0.1;
        let e = map.window([far, 0.0, 0.0]).unwrap_err();
        assert!(
            matches!(
                e,
                MapError::OutOfBounds {
                    field: "window_centre_m.x",
                    ..
                }
            ),
            "{e}"
        );
    }
}
