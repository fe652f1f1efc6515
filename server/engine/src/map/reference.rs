//! A plain reference model, for tests and benchmarks only: voxel values in a hash map, filled by a
//! direct transcription of the [scan insertion](crate::map#scan-insertion) rules (ray keys into
//! sets, then one update per voxel) and queried by brute force. It shares no code with the engine's
//! fast paths except the key grid and the sensor model.
//!
//! Also the native file reader's first version ([`read_native_naive`]), the reference for its
//! bottom-up build: it parses and checks the file with the reader's own code and differs only
//! in how it places the records.

use std::collections::{HashMap, HashSet};
use std::io::Read;

use super::edit::ClearMode;
use super::key::{half_span, Grid, Key};
use super::model::SensorModel;
use super::native::{read_with, BrickRecord, LeafRecord, Place};
use super::project::{Projection, CELL_FREE, CELL_OCCUPIED, CELL_UNKNOWN};
use super::query::BoxState;
use super::tree::{pack, Found, Octree, BRICK_SHIFT};
use super::{FileError, MapError, NativeMeta, OccupancyMap};

/// Voxel log-odds in a hash map; see the module docs.
#[derive(Debug, Clone)]
pub struct ReferenceMap {
    pub grid: Grid,
    pub model: SensorModel,
    pub voxels: HashMap<Key, f32>,
}

/// The voxels of the ray from `o` to `e` ([the exact walk](crate::map#the-exact-walk)): key(o)
/// first, key(e) never; empty when both share a voxel.
pub fn ray_keys(grid: &Grid, o: [f32; 3], e: [f32; 3]) -> Vec<Key> {
    let (Some(ko), Some(ke)) = (grid.key(o), grid.key(e)) else {
        return Vec::new();
    };
    if ko == ke {
        return Vec::new();
    }
    let res = grid.resolution_m();
    let mut out = vec![ko];
    let mut dir = [e[0] - o[0], e[1] - o[1], e[2] - o[2]];
    let len = (f64::from(dir[0] * dir[0] + dir[1] * dir[1] + dir[2] * dir[2])).sqrt() as f32;
    for d in dir.iter_mut() {
        *d /= len;
    }
    let mut step = [0i32; 3];
    let mut t_max = [f64::MAX; 3];
    let mut t_delta = [f64::MAX; 3];
    for i in 0..3 {
        step[i] = if dir[i] > 0.0 {
            1
        } else if dir[i] < 0.0 {
            -1
        } else {
            0
        };
        if step[i] != 0 {
            let mut border = grid.centre_axis(ko[i]);
            border += f64::from((f64::from(step[i]) * res * 0.5) as f32);
            t_max[i] = (border - f64::from(o[i])) / f64::from(dir[i]);
            t_delta[i] = res / f64::from(dir[i]).abs();
        }
    }
    let mut k = ko;
    loop {
        let dim = if t_max[0] < t_max[1] {
            if t_max[0] < t_max[2] {
                0
            } else {
                2
            }
        } else if t_max[1] < t_max[2] {
            1
        } else {
            2
        };
        k[dim] += step[dim];
        t_max[dim] += t_delta[dim];
        if k == ke {
            break;
        }
        let dist = t_max[0].min(t_max[1]).min(t_max[2]);
        if dist > f64::from(len) {
            break;
        }
        out.push(k);
    }
    out
}

impl ReferenceMap {
    /// An empty map with the default sensor model.
    pub fn new(resolution_m: f64) -> Option<Self> {
        Some(Self {
            grid: Grid::new(resolution_m)?,
            model: SensorModel::default(),
            voxels: HashMap::new(),
        })
    }

    /// Every known voxel of `map`, each leaf expanded voxel by voxel (keep it small: a
    /// pruned leaf of edge `e` gives `e^3` entries). Errors: none for a valid map (the
    /// leaf walk's own).
    pub fn from_map(map: &OccupancyMap) -> Result<Self, MapError> {
        let reach = half_span(map.depth()) as f64 * map.resolution_m();
        let mut voxels = HashMap::new();
        map.visit_leaves([-reach; 3], [reach; 3], None, |leaf| {
            let e = leaf.edge_voxels as i32;
            let [x0, y0, z0] = leaf.key_min;
            for z in z0..z0 + e {
                for y in y0..y0 + e {
                    for x in x0..x0 + e {
                        voxels.insert([x, y, z], leaf.logodds);
                    }
                }
            }
        })?;
        Ok(Self {
            grid: *map.grid(),
            model: *map.model(),
            voxels,
        })
    }

    /// [Scan insertion](crate::map#scan-insertion), step by step. Non-finite points are skipped.
    pub fn insert_scan(&mut self, points: &[[f32; 3]], origin: [f32; 3], max_range: Option<f64>) {
        let mut free: HashSet<Key> = HashSet::new();
        let mut occ: HashSet<Key> = HashSet::new();
        for p in points {
            if !p.iter().all(|c| c.is_finite()) {
                continue;
            }
            let d = [p[0] - origin[0], p[1] - origin[1], p[2] - origin[2]];
            let dist = f64::from(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            match max_range {
                Some(r) if dist > r => {
                    let l = dist as f32;
                    let e = [0, 1, 2].map(|i| origin[i] + d[i] / l * r as f32);
                    free.extend(ray_keys(&self.grid, origin, e));
                }
                _ => {
                    free.extend(ray_keys(&self.grid, origin, *p));
                    if let Some(k) = self.grid.key(*p) {
                        occ.insert(k);
                    }
                }
            }
        }
        for k in free.difference(&occ) {
            let v = self.voxels.get(k).copied().unwrap_or(0.0);
            self.voxels
                .insert(*k, self.model.update(v, self.model.miss));
        }
        for k in &occ {
            let v = self.voxels.get(k).copied().unwrap_or(0.0);
            self.voxels.insert(*k, self.model.update(v, self.model.hit));
        }
    }

    /// Brute force over every voxel of an inclusive key range.
    pub fn query_keys(&self, lo: [i64; 3], hi: [i64; 3]) -> BoxState {
        let mut unknown = false;
        for x in lo[0]..=hi[0] {
            for y in lo[1]..=hi[1] {
                for z in lo[2]..=hi[2] {
                    match self.voxels.get(&[x as i32, y as i32, z as i32]) {
                        Some(&v) if self.model.is_occupied(v) => return BoxState::Occupied,
                        Some(_) => {}
                        None => unknown = true,
                    }
                }
            }
        }
        if unknown {
            BoxState::Unknown
        } else {
            BoxState::Free
        }
    }
}

impl ReferenceMap {
    /// [`OccupancyMap::clear_box`] over the inclusive key range `[lo, hi]`, voxel by voxel:
    /// each voxel of the range set to clamp min ([`ClearMode::Free`]), or each known voxel
    /// in it removed ([`ClearMode::Unknown`]).
    pub fn clear_keys(&mut self, lo: [i64; 3], hi: [i64; 3], mode: ClearMode) {
        let inside = |k: &Key| (0..3).all(|i| (lo[i]..=hi[i]).contains(&i64::from(k[i])));
        match mode {
            ClearMode::Unknown => self.voxels.retain(|k, _| !inside(k)),
            ClearMode::Free => {
                for x in lo[0]..=hi[0] {
                    for y in lo[1]..=hi[1] {
                        for z in lo[2]..=hi[2] {
                            let k = [x as i32, y as i32, z as i32];
                            self.voxels.insert(k, self.model.clamp_min);
                        }
                    }
                }
            }
        }
    }

    /// [`OccupancyMap::project`] by brute force over the voxels: the x-y bounds of every
    /// known voxel; each voxel with its z key in `[z_lo, z_hi]` marks its cell occupied, or
    /// free where the cell is not occupied.
    pub fn project_keys(&self, z_lo: i64, z_hi: i64) -> Projection {
        let mut lo = [i64::MAX; 2];
        let mut hi = [i64::MIN; 2];
        for k in self.voxels.keys() {
            for i in 0..2 {
                lo[i] = lo[i].min(i64::from(k[i]));
                hi[i] = hi[i].max(i64::from(k[i]) + 1);
            }
        }
        if self.voxels.is_empty() {
            return Projection {
                width: 0,
                height: 0,
                key_min: [0; 2],
                cells: Vec::new(),
            };
        }
        let (width, height) = ((hi[0] - lo[0]) as usize, (hi[1] - lo[1]) as usize);
        let mut cells = vec![CELL_UNKNOWN; width * height];
        for (k, &v) in &self.voxels {
            if !(z_lo..=z_hi).contains(&i64::from(k[2])) {
                continue;
            }
            let at =
                (i64::from(k[1]) - lo[1]) as usize * width + (i64::from(k[0]) - lo[0]) as usize;
            if self.model.is_occupied(v) {
                cells[at] = CELL_OCCUPIED;
            } else if cells[at] == CELL_UNKNOWN {
                cells[at] = CELL_FREE;
            }
        }
        Projection {
            width,
            height,
            key_min: lo,
            cells,
        }
    }

    /// An engine map holding exactly these voxels, written one by one
    /// ([`OccupancyMap::fill_keys`], which keeps the tree canonical after each).
    pub fn to_map(&self) -> Result<OccupancyMap, MapError> {
        let mut map = OccupancyMap::with_model(self.grid.resolution_m(), self.model)?;
        for (k, &v) in &self.voxels {
            map.fill_keys(*k, *k, v)?;
        }
        Ok(map)
    }
}

/// [`OccupancyMap::read_native`] the first way it was written, as the reference for the
/// reader's bottom-up build: each record is placed through the engine's generic tree
/// building (walking down from the root; overlaps found by looking up what is already
/// there), then every summary is recomputed (`Octree::rebuild_summaries`). It does not
/// need the records in depth-first order: where the reader refuses a file for its order,
/// this reads the map the records describe.
///
/// Errors: as [`OccupancyMap::read_native`]'s, except for records out of order.
pub fn read_native_naive(r: impl Read) -> Result<(OccupancyMap, NativeMeta), FileError> {
    read_with::<OneByOne>(r)
}

/// [`read_native_naive`]'s placement.
struct OneByOne {
    store: Octree,
    model: SensorModel,
}

impl Place for OneByOne {
    fn new(store: Octree, model: SensorModel) -> OneByOne {
        OneByOne { store, model }
    }

    fn brick(&mut self, rec: BrickRecord) -> Result<(), FileError> {
        if self.store.index.contains_key(&pack(rec.coord)) {
            return Err(FileError::Corrupt {
                offset: rec.at,
                reason: format!("brick {:?} appears twice", rec.coord),
            });
        }
        let key = rec.coord.map(|c| c << BRICK_SHIFT);
        let b = self.store.materialize_absent(key, &self.model);
        let brick = self.store.brick_mut(b);
        brick.values = rec.values;
        brick.known = rec.known;
        Ok(())
    }

    fn leaf(&mut self, rec: LeafRecord) -> Result<(), FileError> {
        let t = rec.depth;
        if !matches!(self.store.descend(rec.key), Found::Empty { depth } if depth <= t) {
            return Err(FileError::Corrupt {
                offset: rec.at,
                reason: format!(
                    "the depth-{t} leaf at {:?} overlaps another leaf or a brick",
                    rec.key
                ),
            });
        }
        self.store.set_region(rec.key, t, rec.value, &self.model);
        Ok(())
    }

    fn finish(mut self) -> Octree {
        self.store.rebuild_summaries(&self.model);
        self.store
    }
}

/// The canonical tree walked the naive way: every node's summary and children recomputed
/// from the voxels by `Octree::node_summary` and `Octree::node_children` wherever they
/// are asked for. The first versions of the statistics, the `.ot`/`.bt` writers and the leaf
/// walk, kept as the references of their one-pass versions (`map::canon`).
pub mod naive {
    use std::io::{self, BufWriter, Write};
    use std::num::NonZeroUsize;
    use std::ops::ControlFlow;

    use crate::map::key::child_offset;
    use crate::map::key::{half_span, Key};
    use crate::map::octomap_file::{header_text, io_err, BT_MAGIC, OT_MAGIC};
    use crate::map::query::{position, NodeRef};
    use crate::map::tree::{Octree, Slot};
    use crate::map::{
        FileError, LeafCursor, LeafInfo, MapError, MapStats, OccupancyMap, SensorModel,
    };

    /// [`OccupancyMap::stats`], walking every canonical node.
    pub fn stats(map: &OccupancyMap) -> MapStats {
        let mut nodes = 0u64;
        let mut leaves = 0u64;
        let mut occupied = 0u64;
        let mut bmin = [i64::MAX; 3];
        let mut bmax = [i64::MIN; 3];
        let d = map.store.depth;
        let h = half_span(d);
        let mut stack = vec![(NodeRef::Slot(map.store.root), 0u32, [-h; 3])];
        while let Some((node, t, lo)) = stack.pop() {
            if node == NodeRef::Slot(Slot::Empty) {
                continue;
            }
            nodes += 1;
            let edge = 1i64 << (d - t);
            match map.store.node_children(node) {
                None => {
                    leaves += 1;
                    let v = map.store.node_summary(node).max;
                    occupied += u64::from(map.model.is_occupied(v));
                    for i in 0..3 {
                        bmin[i] = bmin[i].min(lo[i]);
                        bmax[i] = bmax[i].max(lo[i] + edge);
                    }
                }
                Some(children) => {
                    let half = edge / 2;
                    for (i, c) in children.iter().enumerate() {
                        if let Some(c) = c {
                            let off = child_offset(i);
                            stack.push((*c, t + 1, [0, 1, 2].map(|a| lo[a] + off[a] * half)));
                        }
                    }
                }
            }
        }
        let res = map.resolution_m();
        MapStats {
            resolution_m: res,
            depth: d,
            nodes,
            leaves,
            occupied_leaves: occupied,
            memory_bytes: (map.store.memory_bytes() + std::mem::size_of::<OccupancyMap>()) as u64,
            stored_inner_nodes: map.store.live_nodes() as u64,
            stored_bricks: map.store.live_bricks() as u64,
            bounds_m: (leaves > 0)
                .then(|| (bmin.map(|k| k as f64 * res), bmax.map(|k| k as f64 * res))),
        }
    }

    /// [`OccupancyMap::write_ot`], node by node.
    pub fn write_ot(map: &OccupancyMap, mut w: impl Write) -> Result<(), FileError> {
        map.check_writable()?;
        let root = (map.store.root != Slot::Empty).then_some(NodeRef::Slot(map.store.root));
        let mut count = 0u64;
        if let Some(root) = root {
            write_ot_node(&map.store, root, &mut io::sink(), &mut count).map_err(io_err)?;
        }
        w.write_all(header_text(OT_MAGIC, count, map.resolution_m()).as_bytes())
            .map_err(io_err)?;
        let mut out = BufWriter::with_capacity(1 << 16, &mut w);
        if let Some(root) = root {
            write_ot_node(&map.store, root, &mut out, &mut 0).map_err(io_err)?;
        }
        out.flush().map_err(io_err)?;
        drop(out);
        w.flush().map_err(io_err)
    }

    fn write_ot_node(
        store: &Octree,
        node: NodeRef,
        out: &mut impl Write,
        count: &mut u64,
    ) -> io::Result<()> {
        *count += 1;
        let value = store.node_summary(node).max.to_le_bytes();
        let children = store.node_children(node).unwrap_or([None; 8]);
        let mask = (0..8).fold(0u8, |m, i| m | u8::from(children[i].is_some()) << i);
        out.write_all(&[value[0], value[1], value[2], value[3], mask])?;
        for c in children.iter().flatten() {
            write_ot_node(store, *c, out, count)?;
        }
        Ok(())
    }

    /// The `.bt` cutoff (`cutoff_from` in the engine's `canon`), node by node.
    pub fn ml_cutoff(map: &OccupancyMap) -> u32 {
        let (store, model) = (&map.store, &map.model);
        let d = store.depth;
        let mut has = vec![false; d as usize + 1];
        let mut stack = vec![(NodeRef::Slot(store.root), 0u32)];
        while let Some((node, t)) = stack.pop() {
            let Some(children) = store.node_children(node) else {
                continue;
            };
            if t >= 1 && !has[t as usize] && store.node_summary(node).ml_uniform(model).is_some() {
                has[t as usize] = true;
            }
            for c in children.iter().flatten() {
                stack.push((*c, t + 1));
            }
        }
        for t in (1..d).rev() {
            if !has[t as usize] {
                return t;
            }
        }
        1
    }

    /// [`OccupancyMap::write_bt`], node by node.
    pub fn write_bt(map: &OccupancyMap, mut w: impl Write) -> Result<(), FileError> {
        map.check_writable()?;
        let root = (map.store.root != Slot::Empty).then_some(NodeRef::Slot(map.store.root));
        let ctx = BtWriter {
            store: &map.store,
            model: &map.model,
            cutoff: root.map_or(0, |_| ml_cutoff(map)),
        };
        let mut count = 0u64;
        if let Some(root) = root {
            count = 1;
            ctx.node(root, 0, &mut io::sink(), &mut count)
                .map_err(io_err)?;
        }
        w.write_all(header_text(BT_MAGIC, count, map.resolution_m()).as_bytes())
            .map_err(io_err)?;
        let mut out = BufWriter::with_capacity(1 << 16, &mut w);
        if let Some(root) = root {
            ctx.node(root, 0, &mut out, &mut 0).map_err(io_err)?;
        }
        out.flush().map_err(io_err)?;
        drop(out);
        w.flush().map_err(io_err)
    }

    struct BtWriter<'a> {
        store: &'a Octree,
        model: &'a SensorModel,
        cutoff: u32,
    }

    impl BtWriter<'_> {
        fn node(
            &self,
            node: NodeRef,
            t: u32,
            out: &mut impl Write,
            count: &mut u64,
        ) -> io::Result<()> {
            let children = self.store.node_children(node).unwrap_or([None; 8]);
            let mut bytes = [0u8; 2];
            let mut inner = [None; 8];
            for (i, c) in children.iter().enumerate() {
                let Some(c) = *c else { continue };
                *count += 1;
                let s = self.store.node_summary(c);
                let grand = self.store.node_children(c);
                let leaf_state = match grand {
                    None => Some(self.model.is_occupied(s.max)),
                    Some(_) if t + 1 >= self.cutoff => s.ml_uniform(self.model),
                    Some(_) => None,
                };
                let bits = match leaf_state {
                    Some(false) => 0b01,
                    Some(true) => 0b10,
                    None => {
                        inner[i] = Some(c);
                        0b11
                    }
                };
                bytes[i / 4] |= bits << (2 * (i % 4));
            }
            out.write_all(&bytes)?;
            for c in inner.iter().flatten() {
                self.node(*c, t + 1, out, count)?;
            }
            Ok(())
        }
    }

    /// [`OccupancyMap::visit_leaves_from`], node by node.
    pub fn visit_leaves_from(
        map: &OccupancyMap,
        min: [f64; 3],
        max: [f64; 3],
        max_depth: Option<u32>,
        cursor: Option<LeafCursor>,
        budget: NonZeroUsize,
        f: impl FnMut(&LeafInfo),
    ) -> Result<Option<LeafCursor>, MapError> {
        let (lo, hi) = map.box_keys(min, max)?;
        let d = map.store.depth;
        let h = half_span(d);
        let mut walk = LeafWalk {
            map,
            lo,
            hi,
            max_depth: max_depth.unwrap_or(d).min(d),
            resume: cursor.map(|c| c.position()),
            left: budget.get(),
            last_max: None,
            f,
        };
        let root = NodeRef::Slot(map.store.root);
        Ok(match walk.visit(root, 0, [-h; 3]) {
            ControlFlow::Continue(()) => None,
            ControlFlow::Break(()) => walk
                .last_max
                .map(|k| LeafCursor::at_position(position(k) + 1)),
        })
    }

    struct LeafWalk<'a, F> {
        map: &'a OccupancyMap,
        lo: [i64; 3],
        hi: [i64; 3],
        max_depth: u32,
        resume: Option<u128>,
        left: usize,
        last_max: Option<Key>,
        f: F,
    }

    impl<F: FnMut(&LeafInfo)> LeafWalk<'_, F> {
        fn visit(&mut self, node: NodeRef, t: u32, node_lo: [i64; 3]) -> ControlFlow<()> {
            let store = &self.map.store;
            let edge = 1i64 << (store.depth - t);
            let (lo, hi) = (self.lo, self.hi);
            if !(0..3).all(|i| node_lo[i] <= hi[i] && node_lo[i] + edge > lo[i]) {
                return ControlFlow::Continue(());
            }
            let node_max = || node_lo.map(|c| (c + edge - 1) as i32);
            if let Some(p) = self.resume {
                if position(node_max()) < p {
                    return ControlFlow::Continue(());
                }
                if position(node_lo.map(|c| c as i32)) >= p {
                    self.resume = None;
                }
            }
            let s = store.node_summary(node);
            if s.min > s.max {
                return ControlFlow::Continue(());
            }
            let children = if t < self.max_depth {
                store.node_children(node)
            } else {
                None
            };
            match children {
                None => {
                    if self.left == 0 {
                        return ControlFlow::Break(());
                    }
                    self.left -= 1;
                    self.last_max = Some(node_max());
                    (self.f)(&LeafInfo {
                        depth: t,
                        key_min: node_lo.map(|c| c as i32),
                        edge_voxels: edge as u64,
                        logodds: s.max,
                        is_leaf: true,
                    });
                }
                Some(children) => {
                    let half = edge / 2;
                    for (i, c) in children.iter().enumerate() {
                        if let Some(c) = c {
                            let off = child_offset(i);
                            let clo = [0, 1, 2].map(|a| node_lo[a] + off[a] * half);
                            self.visit(*c, t + 1, clo)?;
                        }
                    }
                }
            }
            ControlFlow::Continue(())
        }
    }
}
