//! Pictures of a map from above, drawn from the leaves that `StreamLeaves` returns
//! ([`crate::MapClient::stream_leaves`]); no map engine is involved.
//!
//! - **Top view** (the default): every pixel shows the highest occupied leaf above it,
//!   coloured by height on a viridis-like ramp (dark purple low, yellow high) from the
//!   lowest to the highest occupied leaf centre (2nd to 98th percentile, clamped beyond); free space, if asked for, is light grey where no
//!   occupied leaf is; unknown space is white.
//! - **Slice** ([`RenderOptions::slice_z_m`]): only the leaves whose z-extent holds the
//!   slice height; occupied dark, free light grey, unknown white.
//!
//! North (+y) is up and east (+x) is right. [`render_side_view`] draws the same leaves seen
//! from the side (x or y to the right, z up), and [`plan`] draws a planned corridor and
//! trajectory over both views. [`encode_png`] writes the picture as a PNG
//! with its own small encoder (8-bit palette image, zlib stream with fixed-Huffman deflate
//! and run-length matches), so the client needs no image library.
//!
//! ```
//! use canopy_client::render::{encode_png, render_top_view, RenderOptions};
//! use canopy_client::Leaf;
//!
//! let leaf = Leaf { min_world_m: [0.0, 0.0, 0.0], size_m: 1.0, depth: 16, logodds: 1.0, occupied: true };
//! let image = render_top_view(&[leaf], ([0.0; 3], [2.0, 1.0, 1.0]), &RenderOptions::default());
//! assert_eq!((image.width, image.height), (2, 1));
//! let mut png = Vec::new();
//! encode_png(&image, &mut png)?;
//! assert!(png.starts_with(b"\x89PNG\r\n\x1a\n"));
//! # Ok::<(), std::io::Error>(())
//! ```

pub mod plan;

use std::io::{self, Write};

use crate::map_client::Result;
use crate::{Leaf, LeafFilter, MapClient, MapInfo};

/// Longest image side, pixels, by default.
pub const DEFAULT_MAX_PX: u32 = 4096;

/// White: unknown space (and the background).
pub const UNKNOWN_RGB: [u8; 3] = [255, 255, 255];
/// Light grey: free space.
pub const FREE_RGB: [u8; 3] = [215, 215, 215];
/// Near black: occupied space in a slice.
pub const SLICE_OCCUPIED_RGB: [u8; 3] = [30, 30, 30];
/// Orange: corridor box outlines ([`plan`]).
pub const CORRIDOR_RGB: [u8; 3] = [255, 127, 0];
/// Red: the trajectory ([`plan`]).
pub const TRAJECTORY_RGB: [u8; 3] = [220, 0, 0];
/// Blue: the start marker ([`plan`]).
pub const START_RGB: [u8; 3] = [0, 0, 255];
/// Magenta: the goal marker ([`plan`]).
pub const GOAL_RGB: [u8; 3] = [255, 0, 255];

/// Palette index of [`UNKNOWN_RGB`].
const UNKNOWN: u8 = 0;
/// Palette index of [`FREE_RGB`].
const FREE: u8 = 1;
/// Palette index of [`SLICE_OCCUPIED_RGB`].
const SLICE_OCCUPIED: u8 = 2;
/// Palette index of [`CORRIDOR_RGB`].
const CORRIDOR: u8 = 3;
/// Palette index of [`TRAJECTORY_RGB`].
const TRAJECTORY: u8 = 4;
/// Palette index of [`START_RGB`].
const START: u8 = 5;
/// Palette index of [`GOAL_RGB`].
const GOAL: u8 = 6;
/// First palette index of the height ramp.
const RAMP_FIRST: u8 = 7;
/// Number of ramp entries (indices `RAMP_FIRST..=255`; odd, so that the ramp has a middle).
const RAMP_LEN: usize = 256 - RAMP_FIRST as usize;

/// Quantile of the occupied leaves' heights at the low (purple) end of the colour ramp.
pub const RAMP_LOW_QUANTILE: f64 = 0.02;
/// Quantile of the occupied leaves' heights at the high (yellow) end of the colour ramp.
pub const RAMP_HIGH_QUANTILE: f64 = 0.98;

/// How [`render_top_view`] draws.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderOptions {
    /// Pixel edge, metres. `None` (or a value that is not positive and finite): the
    /// smallest leaf's edge, i.e. the map resolution for voxel-level leaves. Either way it
    /// is enlarged where needed so that no side exceeds [`RenderOptions::max_px`].
    pub pixel_m: Option<f64>,
    /// Draw a horizontal slice at this height (metres, world frame) instead of the top
    /// view: only leaves with `min z <= slice_z_m < min z + size`.
    pub slice_z_m: Option<f64>,
    /// Draw free leaves (light grey); otherwise free leaves in the input are ignored.
    pub include_free: bool,
    /// Longest side of the image, pixels (at least 1; default [`DEFAULT_MAX_PX`]).
    pub max_px: u32,
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions {
            pixel_m: None,
            slice_z_m: None,
            include_free: false,
            max_px: DEFAULT_MAX_PX,
        }
    }
}

/// An 8-bit palette image: `pixels[row * width + column]` indexes `palette`. In a top view
/// row 0 is the northern (max y) edge and column 0 the western (min x) edge; in general,
/// columns run along world axis `axes[0]` and rows, bottom up, along `axes[1]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    /// Width, pixels (at least 1).
    pub width: u32,
    /// Height, pixels (at least 1).
    pub height: u32,
    /// Palette indices, row by row, `width * height` of them.
    pub pixels: Vec<u8>,
    /// RGB colours; 256 entries.
    pub palette: Vec<[u8; 3]>,
    /// Pixel edge used, metres.
    pub pixel_m: f64,
    /// World coordinates (metres) along `axes` of the image's bottom-left corner (the
    /// south-west corner in a top view).
    pub origin_world_m: [f64; 2],
    /// The world axes (0 x, 1 y, 2 z) of the columns and of the rows: `[0, 1]` in a top
    /// view, `[0, 2]` or `[1, 2]` in a side view.
    pub axes: [usize; 2],
    /// Heights (metres) mapped to the two ends of the colour ramp ([`RAMP_LOW_QUANTILE`] and
    /// [`RAMP_HIGH_QUANTILE`] of the occupied leaf centres), in a top or side view with
    /// occupied leaves; `None` otherwise.
    pub z_range_m: Option<(f64, f64)>,
}

impl Image {
    /// The colour of pixel (`column`, `row`), or `None` outside the image.
    #[must_use]
    pub fn rgb(&self, column: u32, row: u32) -> Option<[u8; 3]> {
        if column >= self.width || row >= self.height {
            return None;
        }
        let i = row as usize * self.width as usize + column as usize;
        let index = *self.pixels.get(i)?;
        self.palette.get(usize::from(index)).copied()
    }

    /// The pixel (column, row) holding the world point `p_m` (its coordinates along
    /// [`Image::axes`]), or `None` outside the image or for a non-finite point.
    #[must_use]
    pub fn pixel_of(&self, p_m: [f64; 3]) -> Option<(u32, u32)> {
        let (c, r) = self.pixel_coords(p_m)?;
        let inside =
            (0..i64::from(self.width)).contains(&c) && (0..i64::from(self.height)).contains(&r);
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        inside.then_some((c as u32, r as u32))
    }

    /// Like [`Image::pixel_of`], but unclipped: pixels outside the image have columns or
    /// rows below 0 or beyond the size. `None` for a non-finite point or one absurdly far
    /// (over 2^20 pixels) away, so that no line drawn is longer than a few million pixels.
    fn pixel_coords(&self, p_m: [f64; 3]) -> Option<(i64, i64)> {
        let [a, b] = self.axes;
        let (pa, pb) = (*p_m.get(a)?, *p_m.get(b)?);
        let column = ((pa - self.origin_world_m[0]) / self.pixel_m).floor();
        let south = ((pb - self.origin_world_m[1]) / self.pixel_m).floor();
        const FAR: f64 = (1u64 << 20) as f64;
        if !(column.abs() < FAR && south.abs() < FAR) {
            return None;
        }
        #[allow(clippy::cast_possible_truncation)]
        Some((column as i64, i64::from(self.height) - 1 - south as i64))
    }

    /// Sets pixel (`column`, `row`) to palette index `index`; pixels outside are ignored.
    fn set(&mut self, column: i64, row: i64, index: u8) {
        if (0..i64::from(self.width)).contains(&column)
            && (0..i64::from(self.height)).contains(&row)
        {
            #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
            let i = row as usize * self.width as usize + column as usize;
            if let Some(p) = self.pixels.get_mut(i) {
                *p = index;
            }
        }
    }

    /// Draws the outline of the box `(min, max)` (world metres, projected onto
    /// [`Image::axes`]) one pixel wide, clipped to the image.
    fn draw_box_outline(&mut self, b: ([f64; 3], [f64; 3]), index: u8) {
        // A box that ends on a pixel boundary ends in the pixel before it.
        let last = b.1.map(|v| v - 1e-9 * self.pixel_m);
        let (Some((c0, r0)), Some((c1, r1))) = (self.pixel_coords(b.0), self.pixel_coords(last))
        else {
            return;
        };
        let (c0, c1) = (c0.min(c1), c0.max(c1));
        let (r0, r1) = (r0.min(r1), r0.max(r1));
        let w = i64::from(self.width);
        let h = i64::from(self.height);
        for c in c0.max(-1)..=c1.min(w) {
            self.set(c, r0, index);
            self.set(c, r1, index);
        }
        for r in r0.max(-1)..=r1.min(h) {
            self.set(c0, r, index);
            self.set(c1, r, index);
        }
    }

    /// Draws straight lines through `points_m` (world metres, projected onto
    /// [`Image::axes`]), clipped to the image; non-finite points break the line.
    fn draw_polyline(&mut self, points_m: &[[f64; 3]], index: u8) {
        for w in points_m.windows(2) {
            if let (Some(a), Some(b)) = (self.pixel_coords(w[0]), self.pixel_coords(w[1])) {
                self.draw_line(a, b, index);
            }
        }
        if let [p] = points_m {
            if let Some((c, r)) = self.pixel_coords(*p) {
                self.set(c, r, index);
            }
        }
    }

    /// Bresenham's line from pixel `a` to pixel `b`, both ends included; only the part
    /// inside the image is walked.
    fn draw_line(&mut self, a: (i64, i64), b: (i64, i64), index: u8) {
        let (mut c, mut r) = a;
        let (dc, dr) = ((b.0 - a.0).abs(), -(b.1 - a.1).abs());
        let (sc, sr) = ((b.0 - a.0).signum(), (b.1 - a.1).signum());
        let mut err = dc + dr;
        let (w, h) = (i64::from(self.width), i64::from(self.height));
        // A line that never enters the image is skipped whole.
        if (a.0.max(b.0) < 0 || a.0.min(b.0) >= w) || (a.1.max(b.1) < 0 || a.1.min(b.1) >= h) {
            return;
        }
        loop {
            self.set(c, r, index);
            if (c, r) == b {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dr {
                err += dr;
                c += sc;
            }
            if e2 <= dc {
                err += dc;
                r += sr;
            }
        }
    }

    /// A filled square of `2 * half_px + 1` pixels centred on the world point `p_m`.
    fn draw_marker(&mut self, p_m: [f64; 3], half_px: i64, index: u8) {
        if let Some((c, r)) = self.pixel_coords(p_m) {
            for dr in -half_px..=half_px {
                for dc in -half_px..=half_px {
                    self.set(c + dc, r + dr, index);
                }
            }
        }
    }

    /// The image as packed RGB bytes, row by row.
    #[must_use]
    pub fn to_rgb(&self) -> Vec<u8> {
        self.pixels
            .iter()
            .flat_map(|&i| {
                self.palette
                    .get(usize::from(i))
                    .copied()
                    .unwrap_or(UNKNOWN_RGB)
            })
            .collect()
    }
}

/// Viridis, sampled at 0, 0.1, .., 1 (matplotlib's values).
const VIRIDIS: [[u8; 3]; 11] = [
    [0x44, 0x01, 0x54],
    [0x48, 0x24, 0x75],
    [0x41, 0x44, 0x87],
    [0x35, 0x5f, 0x8d],
    [0x2a, 0x78, 0x8e],
    [0x21, 0x91, 0x8c],
    [0x22, 0xa8, 0x84],
    [0x44, 0xbf, 0x70],
    [0x7a, 0xd1, 0x51],
    [0xbd, 0xdf, 0x26],
    [0xfd, 0xe7, 0x25],
];

/// The viridis-like colour at `t` in `[0, 1]` (clamped), interpolated linearly between
/// the table's samples.
#[must_use]
pub fn ramp_colour(t: f64) -> [u8; 3] {
    let t = if t.is_nan() { 0.0 } else { t.clamp(0.0, 1.0) };
    let x = t * (VIRIDIS.len() - 1) as f64;
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let i = (x.floor() as usize).min(VIRIDIS.len() - 2);
    let f = x - i as f64;
    let mut out = [0u8; 3];
    for (c, o) in out.iter_mut().enumerate() {
        let a = f64::from(VIRIDIS[i][c]);
        let b = f64::from(VIRIDIS[i + 1][c]);
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        {
            *o = (a + (b - a) * f).round().clamp(0.0, 255.0) as u8;
        }
    }
    out
}

/// The 256-entry palette: unknown, free, slice-occupied, the plan overlays, then the
/// height ramp.
fn palette() -> Vec<[u8; 3]> {
    let mut p = vec![
        UNKNOWN_RGB,
        FREE_RGB,
        SLICE_OCCUPIED_RGB,
        CORRIDOR_RGB,
        TRAJECTORY_RGB,
        START_RGB,
        GOAL_RGB,
    ];
    p.extend((0..RAMP_LEN).map(|i| ramp_colour(i as f64 / (RAMP_LEN - 1) as f64)));
    p
}

/// The palette index for height `z` on the ramp `z_lo..z_hi`.
fn ramp_index(z: f64, z_lo: f64, z_hi: f64) -> u8 {
    let t = if z_hi > z_lo {
        (z - z_lo) / (z_hi - z_lo)
    } else {
        0.5
    };
    let t = if t.is_nan() { 0.0 } else { t.clamp(0.0, 1.0) };
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let i = (t * (RAMP_LEN - 1) as f64).round() as u8;
    RAMP_FIRST + i
}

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
/// docs](self) for what the colours mean. Leaves outside `bounds` are clipped; leaves with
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

    let wanted = |l: &&Leaf| finite_leaf(l) && (l.occupied || options.include_free);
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

/// What [`render_map`] drew.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderedMap {
    /// The picture.
    pub image: Image,
    /// The map description it was drawn from (bounds, resolution, version).
    pub info: MapInfo,
    /// Leaves streamed from the server.
    pub leaves: usize,
    /// The coarsest depth asked of `StreamLeaves` (`None`: voxel level).
    pub coarsest_depth: Option<u32>,
}

/// The pixel edge (metres) a picture of a map with these bounds and resolution gets: the
/// asked-for pixel (or the resolution), enlarged so that no side exceeds `max_px`.
#[must_use]
pub fn pixel_size(bounds: ([f64; 3], [f64; 3]), resolution_m: f64, options: &RenderOptions) -> f64 {
    let asked = match options.pixel_m {
        Some(p) if p.is_finite() && p > 0.0 => p,
        _ => resolution_m,
    };
    let (lo, hi) = bounds;
    let longest = (hi[0] - lo[0]).max(hi[1] - lo[1]);
    let max_px = f64::from(options.max_px.max(1));
    if longest.is_finite() && longest / asked > max_px {
        longest / max_px
    } else {
        asked
    }
}

/// The coarsest depth to stream leaves at for a `pixel_m` picture: the depth whose node
/// edge is the largest power-of-two multiple of the resolution not over the pixel, so that
/// leaves are at most one pixel wide and not much smaller. `None`: voxel level.
#[must_use]
pub fn coarsest_depth_for(pixel_m: f64, resolution_m: f64, tree_depth: u32) -> Option<u32> {
    let ratio = pixel_m / resolution_m;
    if !(ratio.is_finite() && ratio >= 2.0) {
        return None;
    }
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let levels = ((ratio.log2() + 1e-9).floor() as u32).min(tree_depth.saturating_sub(1));
    (levels > 0).then(|| tree_depth - levels)
}

/// Fetches the map's description and its leaves (`StreamLeaves` over the map's bounds, at a
/// depth chosen by [`coarsest_depth_for`]; free leaves only if `options.include_free`; for a
/// slice, only a thin layer around the slice height) and draws them with
/// [`render_top_view`]. An empty map gives a 1 x 1 white picture.
///
/// # Errors
/// Any error of [`MapClient::info`] or [`MapClient::stream_leaves`].
pub async fn render_map(client: &MapClient, options: &RenderOptions) -> Result<RenderedMap> {
    let info = client.info().await?;
    let Some(bounds) = info.bounds_world_m else {
        let image = render_top_view(&[], ([0.0; 3], [0.0; 3]), options);
        return Ok(RenderedMap {
            image,
            info,
            leaves: 0,
            coarsest_depth: None,
        });
    };
    let pixel_m = pixel_size(bounds, info.resolution_m, options);
    let (mut lo, mut hi) = bounds;
    if let Some(z) = options.slice_z_m {
        let half = 0.25 * info.resolution_m;
        lo[2] = z - half;
        hi[2] = z + half;
    }
    let (leaves, coarsest_depth) =
        fetch_leaves(client, &info, (lo, hi), pixel_m, options.include_free).await?;
    let options = RenderOptions {
        pixel_m: Some(pixel_m),
        ..*options
    };
    let image = render_top_view(&leaves, bounds, &options);
    Ok(RenderedMap {
        image,
        info,
        leaves: leaves.len(),
        coarsest_depth,
    })
}

/// The occupied (and, if `include_free`, free) leaves overlapping `area`, streamed at the
/// depth [`coarsest_depth_for`] gives for `pixel_m` pictures of the map `info` describes;
/// and that depth.
async fn fetch_leaves(
    client: &MapClient,
    info: &MapInfo,
    area: ([f64; 3], [f64; 3]),
    pixel_m: f64,
    include_free: bool,
) -> Result<(Vec<Leaf>, Option<u32>)> {
    let coarsest_depth = coarsest_depth_for(pixel_m, info.resolution_m, info.tree_depth);
    let filter = LeafFilter {
        include_free,
        include_occupied: true,
        coarsest_depth,
    };
    let leaves = client.stream_leaves(area, filter).await?;
    Ok((leaves, coarsest_depth))
}

/// Writes `image` as a PNG (8-bit palette colour, no interlace) to `out`.
///
/// # Errors
/// Any error `out` returns; [`io::ErrorKind::InvalidInput`] if the image's pixel count is
/// not `width * height`, a side is 0, or the palette is empty or over 256 colours.
pub fn encode_png(image: &Image, mut out: impl Write) -> io::Result<()> {
    let (w, h) = (image.width as usize, image.height as usize);
    if w == 0 || h == 0 || image.pixels.len() != w * h {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!(
                "image: {} pixels for {} x {}",
                image.pixels.len(),
                image.width,
                image.height
            ),
        ));
    }
    if image.palette.is_empty() || image.palette.len() > 256 {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!("image.palette: {} colours (1 to 256)", image.palette.len()),
        ));
    }
    out.write_all(b"\x89PNG\r\n\x1a\n")?;
    let mut ihdr = Vec::with_capacity(13);
    ihdr.extend_from_slice(&image.width.to_be_bytes());
    ihdr.extend_from_slice(&image.height.to_be_bytes());
    // Bit depth 8, colour type 3 (palette), deflate, adaptive filtering, no interlace.
    ihdr.extend_from_slice(&[8, 3, 0, 0, 0]);
    write_chunk(&mut out, b"IHDR", &ihdr)?;
    let plte: Vec<u8> = image.palette.iter().flatten().copied().collect();
    write_chunk(&mut out, b"PLTE", &plte)?;
    // Each row: filter type 0 (none), then the indices.
    let mut raw = Vec::with_capacity((w + 1) * h);
    for row in image.pixels.chunks_exact(w) {
        raw.push(0);
        raw.extend_from_slice(row);
    }
    write_chunk(&mut out, b"IDAT", &zlib_compress(&raw))?;
    write_chunk(&mut out, b"IEND", &[])?;
    out.flush()
}

fn write_chunk(out: &mut impl Write, kind: &[u8; 4], data: &[u8]) -> io::Result<()> {
    let len = u32::try_from(data.len())
        .map_err(|_| io::Error::new(io::ErrorKind::InvalidInput, "PNG chunk over 4 GiB"))?;
    out.write_all(&len.to_be_bytes())?;
    out.write_all(kind)?;
    out.write_all(data)?;
    let mut crc = Crc32::new();
    crc.update(kind);
    crc.update(data);
    out.write_all(&crc.finish().to_be_bytes())
}

/// CRC-32 (ISO-HDLC, as PNG uses), table-driven.
struct Crc32 {
    table: [u32; 256],
    value: u32,
}

impl Crc32 {
    fn new() -> Self {
        let mut table = [0u32; 256];
        for (n, t) in (0u32..).zip(table.iter_mut()) {
            let mut c = n;
            for _ in 0..8 {
                c = if c & 1 != 0 {
                    0xEDB8_8320 ^ (c >> 1)
                } else {
                    c >> 1
                };
            }
            *t = c;
        }
        Crc32 {
            table,
            value: 0xFFFF_FFFF,
        }
    }

    fn update(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.value =
                self.table[((self.value ^ u32::from(b)) & 0xFF) as usize] ^ (self.value >> 8);
        }
    }

    fn finish(&self) -> u32 {
        self.value ^ 0xFFFF_FFFF
    }
}

/// Adler-32 of `bytes` (zlib's trailer).
fn adler32(bytes: &[u8]) -> u32 {
    const MOD: u32 = 65_521;
    let (mut a, mut b) = (1u32, 0u32);
    // 5552 bytes is the most that can be summed before `b` could overflow.
    for chunk in bytes.chunks(5552) {
        for &x in chunk {
            a += u32::from(x);
            b += a;
        }
        a %= MOD;
        b %= MOD;
    }
    (b << 16) | a
}

/// LSB-first bit writer for deflate.
struct BitWriter {
    out: Vec<u8>,
    acc: u64,
    bits: u32,
}

impl BitWriter {
    /// Appends the low `n` bits of `value`, least significant first.
    fn bits(&mut self, value: u32, n: u32) {
        self.acc |= u64::from(value) << self.bits;
        self.bits += n;
        while self.bits >= 8 {
            #[allow(clippy::cast_possible_truncation)]
            self.out.push(self.acc as u8);
            self.acc >>= 8;
            self.bits -= 8;
        }
    }

    /// Appends a Huffman code of `n` bits, most significant first.
    fn code(&mut self, code: u32, n: u32) {
        let reversed = code.reverse_bits() >> (32 - n);
        self.bits(reversed, n);
    }

    fn finish(mut self) -> Vec<u8> {
        if self.bits > 0 {
            #[allow(clippy::cast_possible_truncation)]
            self.out.push(self.acc as u8);
        }
        self.out
    }
}

/// Writes literal/length symbol `sym` (0..=287) with deflate's fixed Huffman code.
fn fixed_literal(w: &mut BitWriter, sym: u32) {
    match sym {
        0..=143 => w.code(0x30 + sym, 8),
        144..=255 => w.code(0x190 + sym - 144, 9),
        256..=279 => w.code(sym - 256, 7),
        _ => w.code(0xC0 + sym - 280, 8),
    }
}

/// Base lengths of the length symbols 257..=285.
const LENGTH_BASE: [u32; 29] = [
    3, 4, 5, 6, 7, 8, 9, 10, 11, 13, 15, 17, 19, 23, 27, 31, 35, 43, 51, 59, 67, 83, 99, 115, 131,
    163, 195, 227, 258,
];
/// Extra bits of the length symbols 257..=285.
const LENGTH_EXTRA: [u32; 29] = [
    0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3, 4, 4, 4, 4, 5, 5, 5, 5, 0,
];

/// Writes a match of `len` (3..=258) bytes at distance 1.
fn fixed_match(w: &mut BitWriter, len: u32) {
    let i = LENGTH_BASE.partition_point(|&b| b <= len) - 1;
    #[allow(clippy::cast_possible_truncation)]
    fixed_literal(w, 257 + i as u32);
    if LENGTH_EXTRA[i] > 0 {
        w.bits(len - LENGTH_BASE[i], LENGTH_EXTRA[i]);
    }
    // Distance symbol 0 (distance 1): fixed 5-bit code 0, no extra bits.
    w.code(0, 5);
}

/// A zlib stream of `data`: one fixed-Huffman deflate block where runs of a repeated byte
/// become distance-1 matches (maps are mostly long runs of one colour).
fn zlib_compress(data: &[u8]) -> Vec<u8> {
    let mut w = BitWriter {
        out: vec![0x78, 0x01],
        acc: 0,
        bits: 0,
    };
    // BFINAL = 1, BTYPE = 01 (fixed Huffman).
    w.bits(1, 1);
    w.bits(1, 2);
    let mut i = 0;
    while i < data.len() {
        let b = data[i];
        fixed_literal(&mut w, u32::from(b));
        i += 1;
        let mut run = data[i..].iter().take_while(|&&x| x == b).count();
        i += run;
        while run >= 3 {
            let len = run.min(258);
            // 258 - 2 would leave a 1- or 2-byte tail that a match cannot carry; that is
            // fine, the tail goes out as literals below.
            #[allow(clippy::cast_possible_truncation)]
            fixed_match(&mut w, len as u32);
            run -= len;
        }
        for _ in 0..run {
            fixed_literal(&mut w, u32::from(b));
        }
    }
    fixed_literal(&mut w, 256);
    let mut out = w.finish();
    out.extend_from_slice(&adler32(data).to_be_bytes());
    out
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn leaf(min: [f64; 3], size: f64, occupied: bool) -> Leaf {
        Leaf {
            min_world_m: min,
            size_m: size,
            depth: 16,
            logodds: if occupied { 1.0 } else { -1.0 },
            occupied,
        }
    }

    /// A minimal PNG reader for palette images written by `encode_png` (checks the
    /// signature, chunk CRCs, the zlib header and Adler-32; inflates stored and
    /// fixed-Huffman blocks). Returns (width, height, RGB bytes).
    fn decode_png(bytes: &[u8]) -> (u32, u32, Vec<u8>) {
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
        let mut pos = 8;
        let (mut width, mut height) = (0, 0);
        let mut palette = Vec::new();
        let mut idat = Vec::new();
        loop {
            let len = u32::from_be_bytes(bytes[pos..pos + 4].try_into().unwrap()) as usize;
            let kind = &bytes[pos + 4..pos + 8];
            let data = &bytes[pos + 8..pos + 8 + len];
            let crc = u32::from_be_bytes(bytes[pos + 8 + len..pos + 12 + len].try_into().unwrap());
            let mut c = Crc32::new();
            c.update(kind);
            c.update(data);
            assert_eq!(c.finish(), crc, "CRC of {:?}", std::str::from_utf8(kind));
            pos += 12 + len;
            match kind {
                b"IHDR" => {
                    width = u32::from_be_bytes(data[0..4].try_into().unwrap());
                    height = u32::from_be_bytes(data[4..8].try_into().unwrap());
                    assert_eq!(&data[8..], &[8, 3, 0, 0, 0]);
                }
                b"PLTE" => palette = data.chunks(3).map(<[u8]>::to_vec).collect(),
                b"IDAT" => idat.extend_from_slice(data),
                b"IEND" => break,
                other => panic!("unexpected chunk {other:?}"),
            }
        }
        assert_eq!((u16::from(idat[0]) << 8 | u16::from(idat[1])) % 31, 0);
        let raw = inflate(&idat[2..idat.len() - 4]);
        let adler = u32::from_be_bytes(idat[idat.len() - 4..].try_into().unwrap());
        assert_eq!(adler32(&raw), adler);
        let w = width as usize;
        assert_eq!(raw.len(), (w + 1) * height as usize);
        let mut rgb = Vec::new();
        for row in raw.chunks(w + 1) {
            assert_eq!(row[0], 0, "filter type");
            for &i in &row[1..] {
                rgb.extend_from_slice(&palette[usize::from(i)]);
            }
        }
        (width, height, rgb)
    }

    /// Inflates stored and fixed-Huffman deflate blocks.
    fn inflate(data: &[u8]) -> Vec<u8> {
        let mut bit = 0usize;
        let read = |bit: &mut usize, n: u32| -> u32 {
            let mut v = 0;
            for k in 0..n {
                let b = (data[*bit / 8] >> (*bit % 8)) & 1;
                v |= u32::from(b) << k;
                *bit += 1;
            }
            v
        };
        let mut out: Vec<u8> = Vec::new();
        loop {
            let last = read(&mut bit, 1);
            match read(&mut bit, 2) {
                1 => loop {
                    // Fixed Huffman literal/length: read MSB-first.
                    let mut code = 0u32;
                    let mut n = 0;
                    let sym = loop {
                        code = (code << 1) | read(&mut bit, 1);
                        n += 1;
                        match n {
                            7 if code <= 0x17 => break code + 256,
                            8 if (0x30..=0xBF).contains(&code) => break code - 0x30,
                            8 if (0xC0..=0xC7).contains(&code) => break code - 0xC0 + 280,
                            9 => break code - 0x190 + 144,
                            _ => {}
                        }
                    };
                    if sym < 256 {
                        out.push(u8::try_from(sym).unwrap());
                    } else if sym == 256 {
                        break;
                    } else {
                        let i = (sym - 257) as usize;
                        let len = LENGTH_BASE[i] + read(&mut bit, LENGTH_EXTRA[i]);
                        let mut dcode = 0;
                        for _ in 0..5 {
                            dcode = (dcode << 1) | read(&mut bit, 1);
                        }
                        assert_eq!(dcode, 0, "only distance 1 is written");
                        for _ in 0..len {
                            out.push(*out.last().unwrap());
                        }
                    }
                },
                0 => {
                    bit = bit.div_ceil(8) * 8;
                    let len = read(&mut bit, 16) as usize;
                    let nlen = read(&mut bit, 16) as usize;
                    assert_eq!(len ^ 0xFFFF, nlen);
                    let start = bit / 8;
                    out.extend_from_slice(&data[start..start + len]);
                    bit += len * 8;
                }
                t => panic!("block type {t}"),
            }
            if last == 1 {
                return out;
            }
        }
    }

    #[test]
    fn depth_follows_the_pixel_size() {
        assert_eq!(coarsest_depth_for(0.1, 0.1, 16), None);
        assert_eq!(coarsest_depth_for(0.19, 0.1, 16), None);
        assert_eq!(coarsest_depth_for(0.2, 0.1, 16), Some(15));
        assert_eq!(coarsest_depth_for(0.5, 0.1, 16), Some(14));
        assert_eq!(coarsest_depth_for(1e9, 0.1, 16), Some(1));
        let bounds = ([0.0; 3], [1000.0, 10.0, 1.0]);
        assert!(
            (pixel_size(bounds, 0.1, &RenderOptions::default()) - 1000.0 / 4096.0).abs() < 1e-12
        );
        let coarse = RenderOptions {
            pixel_m: Some(2.0),
            ..RenderOptions::default()
        };
        assert!((pixel_size(bounds, 0.1, &coarse) - 2.0).abs() < 1e-12);
    }

    #[test]
    fn checksums_match_known_values() {
        let mut c = Crc32::new();
        c.update(b"123456789");
        assert_eq!(c.finish(), 0xCBF4_3926);
        assert_eq!(adler32(b"Wikipedia"), 0x11E6_0398);
        assert_eq!(adler32(&[0xFF; 100_000]), {
            let (mut a, mut b) = (1u64, 0u64);
            for _ in 0..100_000 {
                a = (a + 255) % 65_521;
                b = (b + a) % 65_521;
            }
            u32::try_from((b << 16) | a).unwrap()
        });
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
            include_free: true,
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

        // Without include_free the free block stays unknown.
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
            include_free: true,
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

    #[test]
    fn png_round_trips_pixels_and_dimensions() {
        let bounds = ([0.0, 0.0, 0.0], [37.0, 23.0, 5.0]);
        let mut leaves = Vec::new();
        for i in 0..37 {
            for j in 0..23 {
                if (i * 7 + j * 3) % 5 != 0 {
                    let z = f64::from((i + j) % 6);
                    leaves.push(leaf([f64::from(i), f64::from(j), z], 1.0, (i + j) % 3 != 0));
                }
            }
        }
        let options = RenderOptions {
            pixel_m: Some(1.0),
            include_free: true,
            ..RenderOptions::default()
        };
        let image = render_top_view(&leaves, bounds, &options);
        let mut png = Vec::new();
        encode_png(&image, &mut png).unwrap();
        let (w, h, rgb) = decode_png(&png);
        assert_eq!((w, h), (37, 23));
        assert_eq!(rgb, image.to_rgb());

        // Long runs (a mostly empty map) compress to little.
        let blank = render_top_view(
            &[],
            ([0.0; 3], [1000.0, 1000.0, 1.0]),
            &RenderOptions {
                pixel_m: Some(1.0),
                ..RenderOptions::default()
            },
        );
        let mut png = Vec::new();
        encode_png(&blank, &mut png).unwrap();
        assert!(png.len() < 20_000, "{} bytes", png.len());
        let (w, h, rgb) = decode_png(&png);
        assert_eq!((w, h), (1000, 1000));
        assert!(rgb.iter().all(|&b| b == 255));
    }

    #[test]
    fn png_rejects_inconsistent_images() {
        let mut image = render_top_view(&[], ([0.0; 3], [2.0; 3]), &RenderOptions::default());
        image.pixels.pop();
        assert_eq!(
            encode_png(&image, Vec::new()).unwrap_err().kind(),
            io::ErrorKind::InvalidInput
        );
    }
}
