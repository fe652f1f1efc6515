//! One brick's canonical subtree: [`BrickCanon`], derived from the brick's voxels (Morton
//! tables, uniform and known sub-cubes), and walked like the tree above it.

use std::ops::ControlFlow;

use super::{CanonNode, CanonVisit, Kids};
use crate::map::key::child_offset;
use crate::map::model::SensorModel;
use crate::map::tree::{Brick, Summary, BRICK_VOXELS};

/// Morton index inside a brick of each raster index `x | y << 3 | z << 6`: bits `3l`, `3l + 1`,
/// `3l + 2` hold bit `l` of x, y and z, so bits 0-2 are the child index inside a 2³ cube,
/// bits 3-5 that of the 2³ cube inside its 4³ cube and bits 6-8 that of the 4³ cube.
static MORTON: [u16; BRICK_VOXELS] = morton_table();

const fn morton_table() -> [u16; BRICK_VOXELS] {
    let mut t = [0u16; BRICK_VOXELS];
    let mut i = 0;
    while i < BRICK_VOXELS {
        let (x, y, z) = (i & 7, i >> 3 & 7, i >> 6);
        let mut m = 0;
        let mut l = 0;
        while l < 3 {
            m |=
                (x >> l & 1) << (3 * l) | (y >> l & 1) << (3 * l + 1) | (z >> l & 1) << (3 * l + 2);
            l += 1;
        }
        t[i] = m as u16;
        i += 1;
    }
    t
}

/// One `.ot` record: a node's log-odds (f32, little-endian) and its child mask.
#[inline]
pub(crate) fn ot_record(v: f32, mask: u8) -> [u8; 5] {
    let b = v.to_le_bytes();
    [b[0], b[1], b[2], b[3], mask]
}

/// Whether a summary is that of a canonical leaf: all known, one value.
#[inline]
pub(crate) fn uniform(s: Summary) -> bool {
    s.full && s.min == s.max
}

/// Whether a summary covers any known voxel.
#[inline]
pub(super) fn known(s: Summary) -> bool {
    s.min <= s.max
}

/// One brick's canonical sub-tree, derived bottom-up in one pass (see the module docs).
pub(crate) struct BrickCanon {
    /// Per 2³ cube (Morton index `>> 3`): its known voxels, bit `i` the child `i`.
    known2: [u8; 64],
    /// Per 2³ cube: its occupied voxels (the brick's `occ` mask), likewise.
    occ2: [u8; 64],
    /// Summaries of the 2³ cubes (Morton index `>> 3`).
    s2: [Summary; 64],
    /// Summaries of the 4³ cubes (Morton index `>> 6`).
    pub(crate) s4: [Summary; 8],
    /// The brick's own (as it stores it).
    pub(crate) s8: Summary,
    /// Log-odds in Morton order (stale where not known), filled only for walks that read
    /// values ([`Self::fill_exact`]).
    vals: [f32; BRICK_VOXELS],
}

/// Morton index of a 2³ cube from its coordinates (0 to 3) inside the brick.
#[inline]
const fn morton2(cx: usize, cy: usize, cz: usize) -> usize {
    (cx & 1) | (cy & 1) << 1 | (cz & 1) << 2 | (cx >> 1) << 3 | (cy >> 1) << 4 | (cz >> 1) << 5
}

/// Bit `i` of `b` at bit `2 i`.
#[inline]
fn spread8(b: u8) -> u16 {
    let mut x = u16::from(b);
    x = (x | x << 4) & 0x0f0f;
    x = (x | x << 2) & 0x3333;
    (x | x << 1) & 0x5555
}

/// Morton index of each 2³ cube of a brick from its raster index `cx | cy << 2 | cz << 4`.
static MORTON2: [u8; 64] = morton2_table();

const fn morton2_table() -> [u8; 64] {
    let mut t = [0u8; 64];
    let mut r = 0;
    while r < 64 {
        let (cx, cy, cz) = (r & 3, r >> 2 & 3, r >> 4);
        t[r] = morton2(cx, cy, cz) as u8;
        r += 1;
    }
    t
}

/// Per 2x2 block of an 8x8 layer of voxels (`w`: bit `x | y << 3`), its four bits
/// gathered into a nibble (bits: `(x, y)`, `(x + 1, y)`, `(x, y + 1)`, `(x + 1, y + 1)`),
/// nibble `cx | cy << 2` of the result for the block at `(2 cx, 2 cy)`.
#[inline]
fn block_nibbles(w: u64) -> u64 {
    const EVEN_ROWS: u64 = 0x00ff_00ff_00ff_00ff;
    // Each 16-bit lane holds one pair of rows: bit pairs of the low row to nibble bits 0-1,
    // those of the high row to nibble bits 2-3.
    let spread = |b: u64| -> u64 {
        let t = (b | b << 4) & 0x0f0f_0f0f_0f0f_0f0f;
        (t | t << 2) & 0x3333_3333_3333_3333
    };
    spread(w & EVEN_ROWS) | spread(w >> 8 & EVEN_ROWS) << 2
}

/// The eight nibbles of `x`'s low half, each in the low half of a byte.
#[inline]
fn nibbles_to_bytes(x: u64) -> u64 {
    let t = x & 0xffff_ffff;
    let t = (t | t << 16) & 0x0000_ffff_0000_ffff;
    let t = (t | t << 8) & 0x00ff_00ff_00ff_00ff;
    (t | t << 4) & 0x0f0f_0f0f_0f0f_0f0f
}

/// Per 2³ cube of a pair of layers (`w0` below `w1`), raster index `cx | cy << 2`: its
/// eight bits as a byte, child `i` (x bit 0, y bit 1, z bit 2) in bit `i`.
#[inline]
fn cube_bytes(w0: u64, w1: u64) -> [u8; 16] {
    let (a, b) = (block_nibbles(w0), block_nibbles(w1));
    let lo = nibbles_to_bytes(a) | nibbles_to_bytes(b) << 4;
    let hi = nibbles_to_bytes(a >> 32) | nibbles_to_bytes(b >> 32) << 4;
    let mut out = [0u8; 16];
    out[..8].copy_from_slice(&lo.to_le_bytes());
    out[8..].copy_from_slice(&hi.to_le_bytes());
    out
}

impl BrickCanon {
    pub(crate) fn new() -> Box<BrickCanon> {
        Box::new(BrickCanon {
            known2: [0; 64],
            occ2: [0; 64],
            s2: [Summary::NONE; 64],
            s4: [Summary::NONE; 8],
            s8: Summary::NONE,
            vals: [0.0; BRICK_VOXELS],
        })
    }

    /// Derives `brick`'s sub-tree, replacing the previous one, for walks that count: the
    /// masks from the brick's bit masks by shifts, and exact summaries of the full 2³ cubes
    /// only (each one's eight values are four adjacent pairs, found by rank). A partly known
    /// cube gets min -inf and max +inf: known, not full, so never a leaf and never one side
    /// of a threshold, which is all that counting asks of it. [`Self::fill_exact`] makes
    /// them exact for walks that read values.
    pub(crate) fn fill(&mut self, brick: &Brick) {
        let mut base = [0usize; 9];
        for z in 0..8 {
            base[z + 1] = base[z] + brick.known[z].count_ones() as usize;
        }
        let rank = |z: usize, bit: u32| -> usize {
            base[z] + (brick.known[z] & ((1u64 << bit) - 1)).count_ones() as usize
        };
        let pair = |r: usize| -> [f32; 2] {
            match brick.values.get(r..r + 2) {
                Some(&[a, b]) => [a, b],
                // A brick holds one value per known voxel; a short one reads as 0.
                _ => [0.0; 2],
            }
        };
        self.fill_masks(brick);
        for cz in 0..4 {
            let (z0, z1) = (2 * cz, 2 * cz + 1);
            for cy in 0..4 {
                for cx in 0..4 {
                    let p = (2 * cx + 16 * cy) as u32;
                    let k = morton2(cx, cy, cz);
                    self.s2[k] = match self.known2[k] {
                        0 => Summary::NONE,
                        0xff => {
                            let v = [
                                pair(rank(z0, p)),
                                pair(rank(z0, p + 8)),
                                pair(rank(z1, p)),
                                pair(rank(z1, p + 8)),
                            ];
                            let (mut min, mut max) = (v[0][0], v[0][0]);
                            for x in v.iter().flatten() {
                                min = min.min(*x);
                                max = max.max(*x);
                            }
                            Summary {
                                min,
                                max,
                                full: true,
                            }
                        }
                        _ => Summary {
                            min: f32::NEG_INFINITY,
                            max: f32::INFINITY,
                            full: false,
                        },
                    };
                }
            }
        }
        self.fold_s4();
    }

    /// Only the 2³ cubes' known and occupied masks, from the brick's bit masks: what the
    /// `.bt` body needs when its cutoff is above the 4³ cubes' depth
    /// ([`Self::write_bt_masks`]). No value is read.
    pub(crate) fn fill_masks(&mut self, brick: &Brick) {
        for cz in 0..4 {
            let (z0, z1) = (2 * cz, 2 * cz + 1);
            let known = cube_bytes(brick.known[z0], brick.known[z1]);
            let occ = cube_bytes(brick.occ[z0], brick.occ[z1]);
            for (r, (&k, &o)) in known.iter().zip(&occ).enumerate() {
                let m = usize::from(MORTON2[16 * cz + r]);
                self.known2[m] = k;
                self.occ2[m] = o & k;
            }
        }
        self.s8 = brick.summary;
    }

    /// Appends the brick's `.bt` body (the brick at depth `t` has children in the
    /// max-likelihood tree) to `out` and counts its child entries, from the masks alone
    /// ([`Self::fill_masks`]), for a cutoff of at most `t + 2` (every cutoff: it is at most
    /// the tree's depth - 1). Below `t + 2` all nodes are judged by
    /// the max-likelihood reduction, and for a cube with all voxels known that is whether
    /// its occupied mask is empty or full: a uniform cube (a leaf) gives the same two bits.
    /// With a cutoff of `t + 2` (`uniform4` given: which 4³ cubes are uniform, as
    /// [`Survey::uniform4`] holds them) the 4³ cubes are leaves only when uniform, and a
    /// uniform cube's voxels are all occupied or all free.
    pub(crate) fn write_bt_masks(&self, uniform4: Option<u8>, out: &mut Vec<u8>) -> u64 {
        let state = |known: &[u8], occ: &[u8]| -> u16 {
            if known.iter().all(|&k| k == 0) {
                0
            } else if known.iter().any(|&k| k != 0xff) {
                0b11
            } else if occ.iter().all(|&o| o == 0) {
                0b01
            } else if occ.iter().all(|&o| o == 0xff) {
                0b10
            } else {
                0b11
            }
        };
        let mut count = 0u64;
        let mut bits = 0u16;
        let states: [u16; 8] = std::array::from_fn(|c| {
            let r = 8 * c..8 * c + 8;
            let ml = state(&self.known2[r.clone()], &self.occ2[r]);
            match uniform4 {
                Some(u) if ml != 0 && u >> c & 1 == 0 => 0b11,
                _ => ml,
            }
        });
        for (c, &st) in states.iter().enumerate() {
            bits |= st << (2 * c);
            count += u64::from(st != 0);
        }
        out.extend_from_slice(&bits.to_le_bytes());
        for (c, &st) in states.iter().enumerate() {
            if st != 0b11 {
                continue;
            }
            let mut bits = 0u16;
            let mut inner = 0u8;
            for k in 0..8 {
                let i = 8 * c + k;
                let st = state(&self.known2[i..=i], &self.occ2[i..=i]);
                bits |= st << (2 * k);
                count += u64::from(st != 0);
                inner |= u8::from(st == 0b11) << k;
            }
            out.extend_from_slice(&bits.to_le_bytes());
            for k in 0..8 {
                if inner >> k & 1 == 0 {
                    continue;
                }
                let i = 8 * c + k;
                let (kb, ob) = (self.known2[i], self.occ2[i]);
                count += u64::from(kb.count_ones());
                out.extend_from_slice(&(spread8(kb & !ob) | spread8(ob) << 1).to_le_bytes());
            }
        }
        count
    }

    /// The 4³ summaries from the 2³ ones.
    fn fold_s4(&mut self) {
        for c in 0..8 {
            let mut s4 = Summary {
                full: true,
                ..Summary::NONE
            };
            for s in &self.s2[8 * c..8 * c + 8] {
                s4.min = s4.min.min(s.min);
                s4.max = s4.max.max(s.max);
                s4.full &= s.full;
            }
            self.s4[c] = s4;
        }
    }

    /// Derives `brick`'s sub-tree for walks that read values, in one pass over its voxels:
    /// the masks as [`Self::fill`] does, the values in Morton order and every summary
    /// exact, with each value read once.
    pub(crate) fn fill_exact(&mut self, brick: &Brick) {
        self.fill_masks(brick);
        let mut values = brick.values.iter();
        for (z, &word) in brick.known.iter().enumerate() {
            let mut bits = word;
            while bits != 0 {
                let b = bits.trailing_zeros() as usize;
                bits &= bits - 1;
                // A brick holds one value per known voxel; a short one reads as 0.
                self.vals[usize::from(MORTON[z << 6 | b])] = values.next().copied().unwrap_or(0.0);
            }
        }
        for (k, (s2, v)) in self
            .s2
            .iter_mut()
            .zip(self.vals.chunks_exact(8))
            .enumerate()
        {
            let kb = self.known2[k];
            if kb == 0 {
                *s2 = Summary::NONE;
                continue;
            }
            // Branch-free over the eight children: the unknown ones (stale values) count
            // as the folds' identities.
            let (mut min, mut max) = (f32::INFINITY, f32::NEG_INFINITY);
            for (i, &x) in v.iter().enumerate() {
                let on = kb >> i & 1 == 1;
                min = min.min(if on { x } else { f32::INFINITY });
                max = max.max(if on { x } else { f32::NEG_INFINITY });
            }
            *s2 = Summary {
                min,
                max,
                full: kb == 0xff,
            };
        }
        self.fold_s4();
    }

    /// Summary of the node `idx` at `level` below the brick (0: the brick, 1: a 4³ cube,
    /// 2: a 2³ cube, 3: a voxel; `idx` the Morton index shifted to that level). Voxels
    /// need [`Self::fill_exact`].
    #[inline]
    pub(super) fn summary(&self, level: u8, idx: usize) -> Summary {
        match level {
            0 => self.s8,
            1 => self.s4[idx & 7],
            2 => self.s2[idx & 63],
            _ => {
                let m = idx & (BRICK_VOXELS - 1);
                if self.known2[m >> 3] >> (m & 7) & 1 == 1 {
                    Summary::leaf(self.vals[m])
                } else {
                    Summary::NONE
                }
            }
        }
    }

    /// Which children of node `idx` at `level` exist (bit `i`: child `i`).
    #[inline]
    fn child_mask(&self, level: u8, idx: usize) -> u8 {
        match level {
            0 => (0..8).fold(0, |m, c| m | u8::from(known(self.s4[c])) << c),
            1 => {
                let c = idx & 7;
                (0..8).fold(0, |m, k| m | u8::from(self.known2[8 * c + k] != 0) << k)
            }
            2 => self.known2[idx & 63],
            _ => 0,
        }
    }

    /// Whether node `idx` at `level` is a leaf of the canonical tree. The brick itself
    /// never is: a stored brick is not uniform (those are pruned into leaves).
    #[inline]
    pub(super) fn is_leaf(&self, level: u8, idx: usize) -> bool {
        match level {
            0 => false,
            1 | 2 => uniform(self.summary(level, idx)),
            _ => true,
        }
    }

    /// Appends the brick's `.ot` records (pre-order: log-odds and child mask) to `out`.
    /// Needs [`Self::fill_exact`].
    pub(crate) fn write_ot(&self, out: &mut Vec<u8>) {
        // At most 1 + 8 + 64 + 512 records of five bytes: reserved once, so that each
        // record is a plain store.
        out.reserve(5 * (1 + 8 + 64 + BRICK_VOXELS));
        let mut put = |v: f32, mask: u8| out.extend_from_slice(&ot_record(v, mask));
        put(self.s8.max, self.child_mask(0, 0));
        for c in 0..8 {
            let s = self.s4[c];
            if !known(s) {
                continue;
            }
            if uniform(s) {
                put(s.max, 0);
                continue;
            }
            put(s.max, self.child_mask(1, c));
            for k in 8 * c..8 * c + 8 {
                let s = self.s2[k];
                if !known(s) {
                    continue;
                }
                if uniform(s) {
                    put(s.max, 0);
                    continue;
                }
                let byte = self.known2[k];
                put(s.max, byte);
                let mut bits = byte;
                while bits != 0 {
                    let i = bits.trailing_zeros() as usize;
                    bits &= bits - 1;
                    put(self.vals[8 * k + i], 0);
                }
            }
        }
    }

    /// Appends the brick's `.bt` body (the brick at depth `t` has children in the
    /// max-likelihood tree) to `out` and counts its child entries, from its summaries: the
    /// reference the tests hold [`Self::write_bt_masks`] to.
    #[cfg(test)]
    pub(crate) fn write_bt(
        &self,
        t: u32,
        cutoff: u32,
        model: &SensorModel,
        out: &mut Vec<u8>,
    ) -> u64 {
        let state = |s: Summary, depth: u32| -> u16 {
            if !known(s) {
                0
            } else {
                match s.bt_leaf(uniform(s), depth, cutoff, model) {
                    Some(false) => 0b01,
                    Some(true) => 0b10,
                    None => 0b11,
                }
            }
        };
        let mut count = 0u64;
        let mut bits = 0u16;
        for c in 0..8 {
            bits |= state(self.s4[c], t + 1) << (2 * c);
        }
        count += u64::from(self.child_mask(0, 0).count_ones());
        out.extend_from_slice(&bits.to_le_bytes());
        for c in 0..8 {
            if state(self.s4[c], t + 1) != 0b11 {
                continue;
            }
            let mut bits = 0u16;
            for k in 0..8 {
                bits |= state(self.s2[8 * c + k], t + 2) << (2 * k);
            }
            count += u64::from(self.child_mask(1, c).count_ones());
            out.extend_from_slice(&bits.to_le_bytes());
            for k in 8 * c..8 * c + 8 {
                if state(self.s2[k], t + 2) != 0b11 {
                    continue;
                }
                // Voxels are leaves: free 01, occupied 10.
                let (kb, ob) = (self.known2[k], self.occ2[k]);
                let bits = spread8(kb & !ob) | spread8(ob) << 1;
                count += u64::from(kb.count_ones());
                out.extend_from_slice(&bits.to_le_bytes());
            }
        }
        count
    }

    /// Node, leaf and occupied-leaf counts of the brick's canonical sub-tree (the brick
    /// included), from the summaries alone.
    pub(super) fn counts(&self, model: &SensorModel) -> (u64, u64, u64) {
        let (mut nodes, mut leaves, mut occupied) = (1u64, 0u64, 0u64);
        for c in 0..8 {
            let s = self.s4[c];
            if !known(s) {
                continue;
            }
            nodes += 1;
            if uniform(s) {
                leaves += 1;
                occupied += u64::from(model.is_occupied(s.max));
                continue;
            }
            for k in 8 * c..8 * c + 8 {
                let s = self.s2[k];
                if !known(s) {
                    continue;
                }
                nodes += 1;
                if uniform(s) {
                    leaves += 1;
                    occupied += u64::from(model.is_occupied(s.max));
                    continue;
                }
                let n = u64::from(self.known2[k].count_ones());
                nodes += n;
                leaves += n;
                occupied += u64::from(self.occ2[k].count_ones());
            }
        }
        (nodes, leaves, occupied)
    }

    /// Whether some non-leaf node at each level of the brick (0: the brick, 1: 4³ cubes,
    /// 2: 2³ cubes) passes `test`.
    pub(super) fn inner_levels(&self, test: impl Fn(Summary) -> bool) -> [bool; 3] {
        let mut has = [test(self.s8), false, false];
        for c in 0..8 {
            let s = self.s4[c];
            if !known(s) || uniform(s) {
                continue;
            }
            has[1] |= test(s);
            for &s in &self.s2[8 * c..8 * c + 8] {
                if known(s) && !uniform(s) {
                    has[2] |= test(s);
                }
            }
        }
        has
    }

    /// Walks the brick's sub-tree in pre-order from the brick (at depth `t`, lowest key
    /// `lo`), as [`Octree::walk_canonical`] does.
    pub(super) fn walk<V: CanonVisit>(
        &self,
        level: u8,
        idx: usize,
        t: u32,
        lo: [i64; 3],
        edge: i64,
        v: &mut V,
    ) -> ControlFlow<()> {
        let leaf = self.is_leaf(level, idx);
        let children = if leaf { 0 } else { self.child_mask(level, idx) };
        let node = CanonNode {
            t,
            lo,
            edge,
            summary: self.summary(level, idx),
            children,
            leaf,
            kids: Kids::Canon {
                canon: self,
                level: level + 1,
                first: idx << 3,
            },
        };
        if !v.node(&node)? || children == 0 {
            return ControlFlow::Continue(());
        }
        let half = edge / 2;
        for i in 0..8 {
            if children >> i & 1 == 1 {
                let off = child_offset(i);
                let clo = [0, 1, 2].map(|a| lo[a] + off[a] * half);
                self.walk(level + 1, idx << 3 | i, t + 1, clo, half, v)?;
            }
        }
        ControlFlow::Continue(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The 2³ cubes' bytes from shifts of whole layers against the voxels' own bits.
    #[test]
    fn cube_bytes_hold_each_cubes_voxels() {
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        for _ in 0..200 {
            let mut next = || {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                x
            };
            let (w0, w1) = (next(), next() & next());
            let bytes = cube_bytes(w0, w1);
            for (r, &byte) in bytes.iter().enumerate() {
                let (cx, cy) = (r & 3, r >> 2);
                for i in 0..8 {
                    let (vx, vy) = (2 * cx + (i & 1), 2 * cy + (i >> 1 & 1));
                    let w = if i >> 2 == 0 { w0 } else { w1 };
                    assert_eq!(
                        byte >> i & 1,
                        (w >> (vx | vy << 3) & 1) as u8,
                        "cube {r}, child {i}"
                    );
                }
            }
        }
    }

    #[test]
    fn morton_table_is_a_permutation_with_the_child_order() {
        let mut seen = [false; BRICK_VOXELS];
        for (i, &m) in MORTON.iter().enumerate() {
            let m = usize::from(m);
            assert!(!seen[m]);
            seen[m] = true;
            let (x, y, z) = (i & 7, i >> 3 & 7, i >> 6);
            for l in 0..3 {
                let child = (m >> (3 * l)) & 7;
                assert_eq!(child, (x >> l & 1) | (y >> l & 1) << 1 | (z >> l & 1) << 2);
            }
        }
    }
}
