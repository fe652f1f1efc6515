//! [`Brick`]: 512 voxels at depth `D - 3`, values plus one known mask per z-slice; the scan
//! scratch beside it ([`Hot`], [`Marks`]) and the brick coordinates and Morton codes.

use super::{Summary, BRICK_SHIFT, ROOT};
use crate::map::key::Key;
use crate::map::model::SensorModel;

/// 8×8×8 voxels. Index `x | y << 3 | z << 6` (local coordinates). Only known voxels
/// hold a value: voxel `i` is at `values[rank(i)]`, so a sparsely seen brick stays small.
#[derive(Debug, Clone)]
pub(crate) struct Brick {
    /// Log-odds of the known voxels, in index order.
    pub values: Vec<f32>,
    pub known: [u64; 8],
    /// Known and occupied.
    pub occ: [u64; 8],
    pub summary: Summary,
    /// Brick coordinate: voxel key >> 3.
    pub coord: Key,
    pub parent: u32,
    pub pos: u8,
}

/// What one scan does to a brick's voxels.
#[derive(Clone, Copy)]
pub(crate) struct BrickUpdate<'a> {
    /// Voxels to miss (already without the hits).
    pub free: &'a [u64; 8],
    /// Voxels to hit.
    pub occ: &'a [u64; 8],
}

impl Brick {
    pub(in crate::map) fn new(coord: Key, parent: u32, pos: u8) -> Brick {
        Brick {
            values: Vec::new(),
            known: [0; 8],
            occ: [0; 8],
            summary: Summary::NONE,
            coord,
            parent,
            pos,
        }
    }

    /// Position of voxel `i` in `values` (whether or not it is known).
    #[inline]
    pub fn rank(&self, i: usize) -> usize {
        let w = i >> 6;
        let below = self.known[..w]
            .iter()
            .map(|k| k.count_ones() as usize)
            .sum::<usize>();
        below + (self.known[w] & ((1u64 << (i & 63)) - 1)).count_ones() as usize
    }

    /// Log-odds of voxel `i`, if known.
    #[inline]
    pub fn value(&self, i: usize) -> Option<f32> {
        self.is_known(i).then(|| self.values[self.rank(i)])
    }

    /// Sets voxel `i` (known from now on).
    pub fn set(&mut self, i: usize, v: f32) {
        let r = self.rank(i);
        if self.is_known(i) {
            self.values[r] = v;
        } else {
            self.values.insert(r, v);
            self.known[i >> 6] |= 1 << (i & 63);
        }
    }

    /// Recomputes the masks and the summary from values and `known`; writes the
    /// saturated-free mask (known and at clamp min: a miss changes nothing) into `hot`.
    pub fn refresh(&mut self, model: &SensorModel, hot: &mut Hot) {
        self.apply(
            BrickUpdate {
                free: &[0; 8],
                occ: &[0; 8],
            },
            model,
            hot,
            &mut Vec::with_capacity(self.values.len()),
        );
    }

    /// Whether [`Self::apply`] of `up` would change nothing: every miss falls on a voxel
    /// at clamp min (`hot`'s saturated mask) and every hit on a known voxel at clamp max.
    /// Costs a few word operations, plus one rank per hit, instead of a pass over every
    /// known voxel.
    pub fn unchanged_by(&self, up: BrickUpdate<'_>, model: &SensorModel, hot: &Hot) -> bool {
        if (0..8).any(|z| up.free[z] & !hot.words[z][0] != 0) {
            return false;
        }
        let mut below = 0usize;
        for z in 0..8 {
            let (occ, known) = (up.occ[z], self.known[z]);
            if occ & !known != 0 {
                return false;
            }
            let mut bits = occ;
            while bits != 0 {
                let b = bits.trailing_zeros();
                bits &= bits - 1;
                let r = below + (known & ((1u64 << b) - 1)).count_ones() as usize;
                if self.values[r] < model.clamp_max {
                    return false;
                }
            }
            below += known.count_ones() as usize;
        }
        true
    }

    /// Applies one scan's misses and hits (each voxel at most once; [scan
    /// insertion](crate::map#scan-insertion) step 3) and recomputes masks and summary in the same
    /// pass. Returns how many voxels changed value or became known.
    pub fn apply(
        &mut self,
        up: BrickUpdate<'_>,
        model: &SensorModel,
        hot: &mut Hot,
        out: &mut Vec<f32>,
    ) -> usize {
        out.clear();
        let mut j = 0;
        let mut changed = 0;
        let mut min = f32::INFINITY;
        let mut max = f32::NEG_INFINITY;
        let mut full = true;
        // A voxel seen for the first time starts at 0.0 (map docs, "Voxel update"), so its new
        // value is one of two constants.
        let fresh_hit = model.update(0.0, model.hit);
        let fresh_miss = model.update(0.0, model.miss);
        for z in 0..8 {
            let old = self.known[z];
            let (free, occ) = (up.free[z], up.occ[z]);
            let known = old | free | occ;
            full &= known == u64::MAX;
            if old == 0 {
                // Fast path: every voxel of this slice is new.
                let mut bits = known;
                while bits != 0 {
                    let b = bits.trailing_zeros();
                    bits &= bits - 1;
                    out.push(if occ >> b & 1 == 1 {
                        fresh_hit
                    } else {
                        fresh_miss
                    });
                }
                changed += known.count_ones() as usize;
                let (h, m) = (occ, known & !occ);
                let mut sat = 0;
                let mut occupied = 0;
                for (mask, v) in [(h, fresh_hit), (m, fresh_miss)] {
                    if mask != 0 {
                        min = min.min(v);
                        max = max.max(v);
                        if v <= model.clamp_min {
                            sat |= mask;
                        }
                        if model.is_occupied(v) {
                            occupied |= mask;
                        }
                    }
                }
                self.known[z] = known;
                hot.words[z][0] = sat;
                self.occ[z] = occupied;
                continue;
            }
            let mut sat = 0u64;
            let mut occupied = 0u64;
            let mut bits = known;
            while bits != 0 {
                let b = bits.trailing_zeros();
                bits &= bits - 1;
                let m = 1u64 << b;
                let v = if old & m != 0 {
                    j += 1;
                    self.values[j - 1]
                } else {
                    0.0
                };
                let w = if occ & m != 0 {
                    model.update(v, model.hit)
                } else if free & m != 0 {
                    model.update(v, model.miss)
                } else {
                    v
                };
                changed += usize::from(w != v || old & m == 0);
                out.push(w);
                min = min.min(w);
                max = max.max(w);
                sat |= u64::from(w <= model.clamp_min) << b;
                occupied |= u64::from(model.is_occupied(w)) << b;
            }
            self.known[z] = known;
            hot.words[z][0] = sat;
            self.occ[z] = occupied;
        }
        if out.len() == self.values.len() {
            self.values.copy_from_slice(out);
        } else {
            self.values.clear();
            self.values.reserve_exact(out.len());
            self.values.extend_from_slice(out);
        }
        self.summary = Summary { min, max, full };
        changed
    }

    /// A brick read from a file: `values` are the log-odds of the voxels set in `known`, in
    /// index order (as many as `known` has ones), and `(min, max)` their [`extremes`].
    /// Computes the masks and the summary as [`Self::refresh`] does, without changing a
    /// value; returns the brick, unplaced (`parent` [`ROOT`]), and its walk masks (the
    /// saturated-free mask per slice) unless they are all zero.
    pub fn loaded(
        coord: Key,
        known: [u64; 8],
        values: Vec<f32>,
        (min, max): (f32, f32),
        model: &SensorModel,
    ) -> (Brick, Option<Hot>) {
        let mut hot = Hot::default();
        let mut occ = [0u64; 8];
        // Most voxels are neither occupied nor at clamp min: the masks need a pass over the
        // bits only in slices that hold one that is.
        let marked = |w: f32| w <= model.clamp_min || model.is_occupied(w);
        let mut rest = if min <= model.clamp_min || model.is_occupied(max) {
            values.as_slice()
        } else {
            &[]
        };
        for z in 0..8 {
            let (here, next) = rest.split_at(rest.len().min(known[z].count_ones() as usize));
            rest = next;
            if !here.iter().any(|&w| marked(w)) {
                continue;
            }
            let mut bits = known[z];
            let (mut sat, mut occupied) = (0u64, 0u64);
            for &w in here {
                let b = bits.trailing_zeros();
                bits &= bits.wrapping_sub(1);
                sat |= u64::from(w <= model.clamp_min) << b;
                occupied |= u64::from(model.is_occupied(w)) << b;
            }
            hot.words[z][0] = sat;
            occ[z] = occupied;
        }
        let brick = Brick {
            values,
            known,
            occ,
            summary: Summary {
                min,
                max,
                full: known == [u64::MAX; 8],
            },
            coord,
            parent: ROOT,
            pos: 0,
        };
        let saturated = min <= model.clamp_min;
        (brick, saturated.then_some(hot))
    }

    #[inline]
    pub fn is_known(&self, i: usize) -> bool {
        self.known[i >> 6] >> (i & 63) & 1 == 1
    }
}

/// What the ray walk touches of a brick, kept apart from its values so that it is dense
/// in memory (two cache lines): per z-slice the saturated-free mask and the scan's free
/// marks side by side.
#[derive(Debug, Clone, Copy, Default)]
#[repr(align(64))]
pub(crate) struct Hot {
    /// `[z][0]`: known and at clamp min; `[z][1]`: marked free in this scan.
    pub words: [[u64; 2]; 8],
}

/// Per brick: the scan's occupied marks and whether it is on the touched list.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Marks {
    pub occ: [u64; 8],
    pub touched: bool,
}

/// "No neighbour known" in [`Octree::nbr`].
pub(crate) const NO_BRICK: u32 = u32::MAX;

/// A brick coordinate packed into a u64 for the hash index (21 bits per axis, which holds
/// every brick of a [`super::key::MAX_DEPTH`]-level tree).
#[inline]
pub(crate) fn pack(c: Key) -> u64 {
    const M: u64 = (1 << 21) - 1;
    (c[0] as u64 & M) | (c[1] as u64 & M) << 21 | (c[2] as u64 & M) << 42
}

/// Bit `i` of `v` (below 2^21) at bit `3 i`.
#[inline]
pub(super) fn spread(v: u64) -> u64 {
    let mut v = v & 0x1f_ffff;
    v = (v | v << 32) & 0x001f_0000_0000_ffff;
    v = (v | v << 16) & 0x001f_0000_ff00_00ff;
    v = (v | v << 8) & 0x100f_00f0_0f00_f00f;
    v = (v | v << 4) & 0x10c3_0c30_c30c_30c3;
    v = (v | v << 2) & 0x1249_2492_4924_9249;
    v
}

/// Local index of a voxel key inside its brick.
#[inline]
pub(crate) fn local_index(k: Key) -> usize {
    ((k[0] & 7) | (k[1] & 7) << 3 | (k[2] & 7) << 6) as usize
}

/// Brick coordinate of a voxel key.
#[inline]
pub(crate) fn brick_coord(k: Key) -> Key {
    [
        k[0] >> BRICK_SHIFT,
        k[1] >> BRICK_SHIFT,
        k[2] >> BRICK_SHIFT,
    ]
}
