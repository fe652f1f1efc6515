//! Voxel-by-voxel comparison of two maps, without expanding pruned leaves.

use super::query::NodeRef;
use super::tree::{Octree, Slot};
use super::OccupancyMap;

/// A node of one map during the comparison: stored, or a virtual child of a leaf.
#[derive(Clone, Copy)]
enum Side {
    Absent,
    Node(NodeRef),
    /// Inside a leaf of this value.
    Uniform(f32),
}

impl OccupancyMap {
    /// Number of voxels whose state differs between the two maps: known in one and not the
    /// other, or known in both with log-odds that are not bit-identical. `None` for maps of
    /// different depths or resolutions, whose voxels do not pair up.
    pub fn count_differing_voxels(&self, other: &OccupancyMap) -> Option<u64> {
        if self.store.depth != other.store.depth || self.resolution_m() != other.resolution_m() {
            return None;
        }
        let d = self.store.depth;
        Some(diff(
            &self.store,
            &other.store,
            side(&self.store, NodeRef::Slot(self.store.root)),
            side(&other.store, NodeRef::Slot(other.store.root)),
            d,
        ))
    }
}

fn side(store: &Octree, n: NodeRef) -> Side {
    match n {
        NodeRef::Slot(Slot::Empty) => Side::Absent,
        NodeRef::Slot(Slot::Leaf(v)) => Side::Uniform(v),
        _ => match store.node_children(n) {
            None => Side::Uniform(store.node_summary(n).max),
            Some(_) => Side::Node(n),
        },
    }
}

fn children(store: &Octree, s: Side) -> [Side; 8] {
    match s {
        Side::Absent => [Side::Absent; 8],
        Side::Uniform(v) => [Side::Uniform(v); 8],
        Side::Node(n) => store
            .node_children(n)
            .unwrap_or([None; 8])
            .map(|c| c.map_or(Side::Absent, |c| side(store, c))),
    }
}

/// Known voxels below a side.
fn known_voxels(store: &Octree, s: Side, levels: u32) -> u64 {
    match s {
        Side::Absent => 0,
        Side::Uniform(_) => 1u64 << (3 * levels),
        Side::Node(_) => children(store, s)
            .iter()
            .map(|&c| known_voxels(store, c, levels - 1))
            .sum(),
    }
}

/// `levels`: how many levels lie below this node (its edge is 2^levels voxels).
fn diff(a: &Octree, b: &Octree, sa: Side, sb: Side, levels: u32) -> u64 {
    match (sa, sb) {
        (Side::Absent, Side::Absent) => 0,
        (Side::Uniform(x), Side::Uniform(y)) => {
            if x.to_bits() == y.to_bits() {
                0
            } else {
                1u64 << (3 * levels)
            }
        }
        (Side::Absent, s) => known_voxels(b, s, levels),
        (s, Side::Absent) => known_voxels(a, s, levels),
        _ => {
            let ca = children(a, sa);
            let cb = children(b, sb);
            (0..8).map(|i| diff(a, b, ca[i], cb[i], levels - 1)).sum()
        }
    }
}
