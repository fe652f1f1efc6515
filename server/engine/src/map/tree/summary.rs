//! [`Summary`]: what a subtree holds over its known voxels (min, max, all known), how
//! summaries fold into their parent's, and the rules read off one (max likelihood, `.bt`).

use crate::map::model::SensorModel;

/// What a subtree holds (over its known voxels).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Summary {
    pub min: f32,
    pub max: f32,
    /// Every voxel below is known.
    pub full: bool,
}

impl Summary {
    /// Max-likelihood reduction of a subtree with this summary: `Some(occupied)` when all of
    /// it is known and on one side of the threshold.
    pub(crate) fn ml_uniform(self, model: &SensorModel) -> Option<bool> {
        if !self.full {
            None
        } else if self.min >= model.occupancy_threshold {
            Some(true)
        } else if self.max < model.occupancy_threshold {
            Some(false)
        } else {
            None
        }
    }

    /// How a child with this summary shows in its parent's `.bt` bytes: `Some(occupied)` for
    /// a leaf of the max-likelihood tree, `None` for a node with children there (`t`: the
    /// child's depth; `cutoff`: the `.bt` cutoff, see `canon::cutoff_from`).
    #[inline]
    pub(crate) fn bt_leaf(
        self,
        leaf: bool,
        t: u32,
        cutoff: u32,
        model: &SensorModel,
    ) -> Option<bool> {
        if leaf {
            Some(model.is_occupied(self.max))
        } else if t >= cutoff {
            self.ml_uniform(model)
        } else {
            None
        }
    }

    pub const NONE: Summary = Summary {
        min: f32::INFINITY,
        max: f32::NEG_INFINITY,
        full: false,
    };

    /// The summary of a pruned leaf of value `v`.
    pub fn leaf(v: f32) -> Summary {
        Summary {
            min: v,
            max: v,
            full: true,
        }
    }
}

/// The summaries of a node's children folded in child order, as
/// [`Octree::refresh_inner`](super::Octree::refresh_inner) folds them, with how many are full.
#[derive(Clone, Copy)]
pub(super) struct Folded {
    pub(super) summary: Summary,
    pub(super) full: u8,
}

impl Default for Folded {
    fn default() -> Folded {
        Folded {
            summary: Summary::NONE,
            full: 0,
        }
    }
}

impl Folded {
    pub(super) fn add(&mut self, s: Summary) {
        self.summary.min = self.summary.min.min(s.min);
        self.summary.max = self.summary.max.max(s.max);
        self.full += u8::from(s.full);
    }
}

/// The least and greatest of `values` (infinities for none), or `None` if one is not
/// finite: one pass in eight lanes, and bit for bit what the sequential `f32::min` and
/// `f32::max` fold of [`Brick::apply`] gives. (Equal values other than zeros have equal
/// bits, so only a zero extreme, +0 or -0 by the order of the fold, needs the fold itself.)
pub(crate) fn extremes(values: &[f32]) -> Option<(f32, f32)> {
    let mut lo = [f32::INFINITY; 8];
    let mut hi = [f32::NEG_INFINITY; 8];
    // Bit 31 set once an exponent is all ones (an infinity or a NaN).
    let mut odd = [0u32; 8];
    let chunks = values.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for i in 0..8 {
            lo[i] = lo[i].min(c[i]);
            hi[i] = hi[i].max(c[i]);
            odd[i] |= (c[i].to_bits() & 0x7f80_0000) + 0x0080_0000;
        }
    }
    for (i, &v) in rest.iter().enumerate() {
        lo[i] = lo[i].min(v);
        hi[i] = hi[i].max(v);
        odd[i] |= (v.to_bits() & 0x7f80_0000) + 0x0080_0000;
    }
    if odd.iter().fold(0, |a, &o| a | o) >> 31 != 0 {
        return None;
    }
    let min = lo.iter().fold(f32::INFINITY, |a, &v| a.min(v));
    let max = hi.iter().fold(f32::NEG_INFINITY, |a, &v| a.max(v));
    if min == 0.0 || max == 0.0 {
        return Some(
            values
                .iter()
                .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| {
                    (a.min(v), b.max(v))
                }),
        );
    }
    Some((min, max))
}
