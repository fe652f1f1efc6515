//! Voxel keys and the key grid (the [map docs](crate::map#keys-and-extent)).
//!
//! A voxel key is an `i32` per axis: `k = floor(c / res)`, computed as `floor(inv * c)` in
//! f64 with `inv = 1 / res`. OctoMap stores `k + 32768` as a u16; Canopy keeps the signed
//! key so that the root can grow past OctoMap's 16 levels without changing any key.

/// A voxel key: signed voxel index per axis.
pub type Key = [i32; 3];

/// The deepest tree Canopy builds: keys then lie in `[-2^23, 2^23)`, about ±838 km at
/// 0.1 m (brick coordinates then pack into 21 bits per axis).
pub const MAX_DEPTH: u32 = 24;

/// OctoMap's tree depth; maps of this depth are byte-compatible with OctoMap's files.
pub const OCTOMAP_DEPTH: u32 = 16;

/// Resolution and its reciprocal, the two numbers every key computation needs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Grid {
    resolution_m: f64,
    inv: f64,
}

impl Grid {
    /// A grid of cubic voxels with edge `resolution_m`; `None` unless finite and > 0.
    pub fn new(resolution_m: f64) -> Option<Self> {
        (resolution_m.is_finite() && resolution_m > 0.0).then(|| Self {
            resolution_m,
            inv: 1.0 / resolution_m,
        })
    }

    /// Voxel edge length in metres.
    #[inline]
    pub fn resolution_m(&self) -> f64 {
        self.resolution_m
    }

    /// Key of one coordinate, or `None` when it lies outside the deepest tree (or is not
    /// finite).
    #[inline]
    pub fn key_axis(&self, c: f64) -> Option<i32> {
        let s = (self.inv * c).floor();
        let half = f64::from(1u32 << (MAX_DEPTH - 1));
        (s >= -half && s < half).then_some(s as i32)
    }

    /// Key of a point, or `None` when any coordinate is outside the deepest tree.
    #[inline]
    pub fn key(&self, p: [f32; 3]) -> Option<Key> {
        Some([
            self.key_axis(f64::from(p[0]))?,
            self.key_axis(f64::from(p[1]))?,
            self.key_axis(f64::from(p[2]))?,
        ])
    }

    /// Centre of a voxel along one axis, in metres: `(k + 0.5) * res`.
    #[inline]
    pub fn centre_axis(&self, k: i32) -> f64 {
        (f64::from(k) + 0.5) * self.resolution_m
    }

    /// Centre of a voxel, in metres.
    #[inline]
    pub fn centre(&self, k: Key) -> [f64; 3] {
        [
            self.centre_axis(k[0]),
            self.centre_axis(k[1]),
            self.centre_axis(k[2]),
        ]
    }

    /// The smallest key whose voxel overlaps `(c, +inf)` on one axis; used for the lower
    /// end of a box. `None` when out of the deepest tree.
    pub(crate) fn box_lo(&self, c: f64) -> i64 {
        (self.inv * c).floor() as i64
    }

    /// The largest key whose voxel overlaps `(-inf, c)`; for a box's upper end.
    pub(crate) fn box_hi(&self, c: f64) -> i64 {
        ((self.inv * c).ceil() as i64) - 1
    }
}

/// Half the key span of a tree of `depth` levels: keys lie in `[-half, half)`.
#[inline]
pub fn half_span(depth: u32) -> i64 {
    1i64 << (depth - 1)
}

/// Whether a key lies inside a tree of `depth` levels.
#[inline]
pub fn in_tree(k: Key, depth: u32) -> bool {
    let h = half_span(depth);
    k.iter().all(|&c| i64::from(c) >= -h && i64::from(c) < h)
}

/// Child offset of index `i` (x in bit 0, y in bit 1, z in bit 2).
#[inline]
pub(crate) fn child_offset(i: usize) -> [i64; 3] {
    [(i & 1) as i64, (i >> 1 & 1) as i64, (i >> 2 & 1) as i64]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_match_octomap_rounding() {
        let g = Grid::new(0.1).expect("grid");
        assert_eq!(g.key_axis(0.0), Some(0));
        assert_eq!(g.key_axis(-0.0001), Some(-1));
        assert_eq!(g.key_axis(0.3), Some(3)); // 0.3 * 10 = 3.0000000000000004
        assert_eq!(g.key_axis(3276.7), Some(32767));
        assert_eq!(g.key_axis(f64::NAN), None);
        assert_eq!(g.key_axis(1e30), None);
        assert!(Grid::new(0.0).is_none());
        assert!(Grid::new(f64::NAN).is_none());
    }
}
