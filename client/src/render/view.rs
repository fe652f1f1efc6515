//! Leaves projected onto a pixel grid: the top view, a slice, and the side view.

use super::palette::{
    palette, ramp_index, FREE, RAMP_HIGH_QUANTILE, RAMP_LOW_QUANTILE, SLICE_OCCUPIED, UNKNOWN,
};
use super::{FreeSpace, Image, RenderOptions};
use crate::Leaf;

/// The pixel grid of an image being drawn: columns along world axis `axes[0]`, rows
/// (counted from the bottom) along `axes[1]`.
struct Grid {
    origin: [f64; 2],
    pixel_m: f64,
    width: u32,
    height: u32,
    axes: [usize; 2],
}

impl Grid {
    /// The first and last pixel (columns, or rows counted from the south) that the span
    /// `[a, a + s)` overlaps, clipped to `0..n`; `None` if it misses the image.
    fn span(&self, a: f64, s: f64, origin: f64, n: u32) -> Option<(u32, u32)> {
        // The small margins keep a leaf that ends on a pixel edge out of the next pixel.
        let first = ((a - origin) / self.pixel_m + 1e-9).floor();
        let last = ((a + s - origin) / self.pixel_m - 1e-9).ceil() - 1.0;
        let n = f64::from(n);
        if last < 0.0 || first >= n || last < first {
            return None;
        }
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        Some((first.max(0.0) as u32, last.min(n - 1.0) as u32))
    }

    /// Calls `f` with the index of every pixel the leaf's projection overlaps.
    fn each_pixel(&self, leaf: &Leaf, mut f: impl FnMut(usize)) {
        let [a, b] = self.axes;
        let Some((c0, c1)) =
            self.span(leaf.min_world_m[a], leaf.size_m, self.origin[0], self.width)
        else {
            return;
        };
        let Some((s0, s1)) = self.span(
            leaf.min_world_m[b],
            leaf.size_m,
            self.origin[1],
            self.height,
        ) else {
            return;
        };
        for south in s0..=s1 {
            let row = (self.height - 1 - south) as usize;
            for column in c0..=c1 {
                f(row * self.width as usize + column as usize);
            }
        }
    }
}

fn finite_leaf(l: &Leaf) -> bool {
    l.min_world_m.iter().all(|v| v.is_finite()) && l.size_m.is_finite() && l.size_m > 0.0
}

/// Draws `leaves` seen from above over the area `bounds` (`(min, max)` corners, world
/// frame, metres; only x and y are used to size the picture). See the [module
/// docs](super) for what the colours mean. Leaves outside `bounds` are clipped; leaves with
/// non-finite corners or non-positive sizes are skipped. An empty or non-finite `bounds`
/// gives a 1 x 1 white image.
#[must_use]
pub fn render_top_view(
    leaves: &[Leaf],
    bounds: ([f64; 3], [f64; 3]),
    options: &RenderOptions,
) -> Image {
    render_view(leaves, bounds, options, [0, 1])
}

/// Draws `leaves` seen from the side over `bounds`: world axis `horizontal_axis` (0 for x,
/// 1 for y; anything else is taken as x) to the right, z up. Each pixel shows the highest
/// occupied leaf projected onto it, coloured by height as in [`render_top_view`] (so the
/// two views share one colour scale); free leaves, if asked for, are light grey where no
/// occupied leaf is. [`RenderOptions::slice_z_m`] is ignored.
#[must_use]
pub fn render_side_view(
    leaves: &[Leaf],
    bounds: ([f64; 3], [f64; 3]),
    horizontal_axis: usize,
    options: &RenderOptions,
) -> Image {
    let options = RenderOptions {
        slice_z_m: None,
        ..*options
    };
    let axis = if horizontal_axis == 1 { 1 } else { 0 };
    render_view(leaves, bounds, &options, [axis, 2])
}

/// [`render_top_view`] along any two world axes: columns along `axes[0]`, rows (bottom up)
/// along `axes[1]`; both must be below 3.
fn render_view(
    leaves: &[Leaf],
    bounds: ([f64; 3], [f64; 3]),
    options: &RenderOptions,
    axes: [usize; 2],
) -> Image {
    let (lo, hi) = bounds;
    let [a, b] = axes;
    let finite = lo.iter().chain(hi.iter()).all(|v| v.is_finite());
    let (extent_x, extent_y) = if finite {
        ((hi[a] - lo[a]).max(0.0), (hi[b] - lo[b]).max(0.0))
    } else {
        (0.0, 0.0)
    };
    let max_px = f64::from(options.max_px.max(1));
    let default_pixel = leaves
        .iter()
        .filter(|l| finite_leaf(l))
        .map(|l| l.size_m)
        .fold(f64::INFINITY, f64::min);
    let mut pixel_m = match options.pixel_m {
        Some(p) if p.is_finite() && p > 0.0 => p,
        _ if default_pixel.is_finite() => default_pixel,
        _ => 1.0,
    };
    let longest = extent_x.max(extent_y);
    if longest / pixel_m > max_px {
        pixel_m = longest / max_px;
    }
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let side = |extent: f64| ((extent / pixel_m - 1e-9).ceil().clamp(1.0, max_px)) as u32;
    let (width, height) = (side(extent_x), side(extent_y));
    let origin = if finite { [lo[a], lo[b]] } else { [0.0, 0.0] };
    let mut image = Image {
        width,
        height,
        pixels: vec![UNKNOWN; width as usize * height as usize],
        palette: palette(),
        pixel_m,
        origin_world_m: origin,
        axes,
        z_range_m: None,
    };
    if !finite {
        return image;
    }

    let grid = Grid {
        origin,
        pixel_m,
        width,
        height,
        axes,
    };

    let free_shown = match options.free_space {
        FreeSpace::Hidden => false,
        FreeSpace::Shown => true,
    };
    let wanted = |l: &&Leaf| finite_leaf(l) && (l.occupied || free_shown);
    if let Some(z) = options.slice_z_m {
        let mut cells = std::mem::take(&mut image.pixels);
        for leaf in leaves.iter().filter(wanted) {
            let z0 = leaf.min_world_m[2];
            if !(z0 <= z && z < z0 + leaf.size_m) {
                continue;
            }
            let value = if leaf.occupied { SLICE_OCCUPIED } else { FREE };
            grid.each_pixel(leaf, |i| {
                if let Some(p) = cells.get_mut(i) {
                    if *p != SLICE_OCCUPIED {
                        *p = value;
                    }
                }
            });
        }
        image.pixels = cells;
        return image;
    }

    // The highest occupied leaf centre per pixel (above it in a top view, projected onto
    // it in a side view), then colours.
    let centre_z = |l: &Leaf| l.min_world_m[2] + 0.5 * l.size_m;
    let mut heights: Vec<f64> = leaves
        .iter()
        .filter(|l| finite_leaf(l) && l.occupied)
        .map(centre_z)
        .collect();
    heights.sort_by(f64::total_cmp);
    // The ramp spans the 2nd to the 98th percentile, so that a few stray high or low
    // returns do not squeeze everything else into one colour.
    let at = |q: f64| {
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let i = (q * heights.len().saturating_sub(1) as f64).round() as usize;
        heights.get(i).copied()
    };
    let (z_lo, z_hi) = match (at(RAMP_LOW_QUANTILE), at(RAMP_HIGH_QUANTILE)) {
        (Some(lo), Some(hi)) => (lo, hi),
        _ => (f64::INFINITY, f64::NEG_INFINITY),
    };
    let mut top = vec![f64::NEG_INFINITY; image.pixels.len()];
    let mut cells = std::mem::take(&mut image.pixels);
    for leaf in leaves.iter().filter(wanted) {
        if leaf.occupied {
            let z = centre_z(leaf);
            grid.each_pixel(leaf, |i| {
                if let Some(t) = top.get_mut(i) {
                    *t = t.max(z);
                }
            });
        } else {
            grid.each_pixel(leaf, |i| {
                if let Some(p) = cells.get_mut(i) {
                    *p = FREE;
                }
            });
        }
    }
    for (p, &z) in cells.iter_mut().zip(&top) {
        if z > f64::NEG_INFINITY {
            *p = ramp_index(z, z_lo, z_hi);
        }
    }
    image.pixels = cells;
    if z_lo <= z_hi {
        image.z_range_m = Some((z_lo, z_hi));
    }
    image
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::render::{ramp_colour, FREE_RGB, SLICE_OCCUPIED_RGB, UNKNOWN_RGB};

    /// A voxel-level leaf (log-odds 1 occupied, -1 free).
    pub(crate) fn leaf(min: [f64; 3], size: f64, occupied: bool) -> Leaf {
        Leaf {
            min_world_m: min,
            size_m: size,
            depth: 16,
            logodds: if occupied { 1.0 } else { -1.0 },
            occupied,
        }
    }

    #[test]
    fn top_view_draws_highest_occupied_leaf_per_pixel() {
        // 4 x 2 m area at 1 m pixels.
        let bounds = ([0.0, 0.0, 0.0], [4.0, 2.0, 3.0]);
        let leaves = [
            leaf([0.0, 0.0, 0.0], 1.0, true),  // low, south-west
            leaf([0.0, 0.0, 2.0], 1.0, true),  // high, same pixel: wins
            leaf([1.0, 1.0, 0.0], 1.0, true),  // low, north
            leaf([2.0, 0.0, 0.0], 2.0, false), // free 2 x 2 block, east half
            leaf([3.0, 1.0, 1.0], 1.0, true),  // mid, north-east over the free block
        ];
        let options = RenderOptions {
            pixel_m: Some(1.0),
            free_space: FreeSpace::Shown,
            ..RenderOptions::default()
        };
        let image = render_top_view(&leaves, bounds, &options);
        assert_eq!((image.width, image.height), (4, 2));
        assert_eq!(image.z_range_m, Some((0.5, 2.5)));
        let low = ramp_colour(0.0);
        let mid = ramp_colour(0.5);
        let high = ramp_colour(1.0);
        // Row 0 is north (y in [1, 2)).
        assert_eq!(image.rgb(0, 0), Some(UNKNOWN_RGB));
        assert_eq!(image.rgb(1, 0), Some(low));
        assert_eq!(image.rgb(2, 0), Some(FREE_RGB));
        assert_eq!(image.rgb(3, 0), Some(mid));
        assert_eq!(image.rgb(0, 1), Some(high));
        assert_eq!(image.rgb(1, 1), Some(UNKNOWN_RGB));
        assert_eq!(image.rgb(2, 1), Some(FREE_RGB));
        assert_eq!(image.rgb(3, 1), Some(FREE_RGB));
        assert_eq!(image.rgb(4, 0), None);

        // With free space hidden the free block stays unknown.
        let image = render_top_view(&leaves, bounds, &RenderOptions::default());
        assert_eq!((image.width, image.height), (4, 2), "pixel = smallest leaf");
        assert_eq!(image.rgb(2, 1), Some(UNKNOWN_RGB));
        assert_eq!(image.rgb(3, 0), Some(mid));
    }

    #[test]
    fn slice_keeps_only_leaves_at_the_height() {
        let bounds = ([0.0, 0.0, 0.0], [2.0, 1.0, 2.0]);
        let leaves = [
            leaf([0.0, 0.0, 0.0], 1.0, true),  // below the slice
            leaf([0.0, 0.0, 1.0], 1.0, false), // at the slice, free
            leaf([1.0, 0.0, 0.0], 2.0, true),  // a 2 m block spans the slice (clipped in y)
        ];
        let options = RenderOptions {
            pixel_m: Some(1.0),
            slice_z_m: Some(1.5),
            free_space: FreeSpace::Shown,
            ..RenderOptions::default()
        };
        let image = render_top_view(&leaves, bounds, &options);
        assert_eq!((image.width, image.height), (2, 1));
        assert_eq!(image.rgb(0, 0), Some(FREE_RGB));
        assert_eq!(image.rgb(1, 0), Some(SLICE_OCCUPIED_RGB));
        assert_eq!(image.z_range_m, None);
    }

    #[test]
    fn pixel_size_is_capped_and_small_leaves_still_show() {
        let bounds = ([-50.0, -10.0, 0.0], [50.0, 10.0, 1.0]);
        let leaves = [leaf([10.0, 0.0, 0.0], 0.1, true)];
        let options = RenderOptions {
            max_px: 100,
            ..RenderOptions::default()
        };
        let image = render_top_view(&leaves, bounds, &options);
        assert_eq!((image.width, image.height), (100, 20));
        assert!((image.pixel_m - 1.0).abs() < 1e-12);
        // x = 10 m is column 60; y = 0 is south row 10, i.e. row 9 from the top.
        assert_eq!(image.rgb(60, 9), Some(ramp_colour(0.5)));
        let coloured = image.pixels.iter().filter(|&&p| p != UNKNOWN).count();
        assert_eq!(coloured, 1);
    }

    #[test]
    fn degenerate_input_gives_a_small_image() {
        let image = render_top_view(&[], ([0.0; 3], [0.0; 3]), &RenderOptions::default());
        assert_eq!((image.width, image.height), (1, 1));
        let nan = render_top_view(
            &[leaf([f64::NAN, 0.0, 0.0], 1.0, true)],
            ([f64::NAN; 3], [1.0; 3]),
            &RenderOptions::default(),
        );
        assert_eq!(nan.rgb(0, 0), Some(UNKNOWN_RGB));
    }
}
