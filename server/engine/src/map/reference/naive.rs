//! The canonical tree walked the naive way: every node's summary and children recomputed
//! from the voxels by `Octree::node_summary` and `Octree::node_children` wherever they
//! are asked for. The first versions of the statistics, the `.ot`/`.bt` writers and the leaf
//! walk, kept as the references of their one-pass versions (`map::canon`).

use std::io::{self, BufWriter, Write};
use std::num::NonZeroUsize;
use std::ops::ControlFlow;

use crate::map::key::child_offset;
use crate::map::key::{half_span, Key};
use crate::map::octomap_file::{header_text, io_err, BT_MAGIC, OT_MAGIC};
use crate::map::query::{position, NodeRef};
use crate::map::tree::{Octree, Slot};
use crate::map::{FileError, LeafCursor, LeafInfo, MapError, MapStats, OccupancyMap, SensorModel};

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
    fn node(&self, node: NodeRef, t: u32, out: &mut impl Write, count: &mut u64) -> io::Result<()> {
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
