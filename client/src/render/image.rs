//! [`Image`]: an 8-bit palette raster placed in the world (pixel edge, origin, axes), and
//! the primitives that draw on it (box outlines, polylines, markers).

use super::palette::UNKNOWN_RGB;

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
    /// Heights (metres) mapped to the two ends of the colour ramp
    /// ([`RAMP_LOW_QUANTILE`](super::RAMP_LOW_QUANTILE) and
    /// [`RAMP_HIGH_QUANTILE`](super::RAMP_HIGH_QUANTILE) of the occupied leaf centres), in a top or
    /// side view with occupied leaves; `None` otherwise.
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
    pub(super) fn set(&mut self, column: i64, row: i64, index: u8) {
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
    /// [`Image::axes`]) `width_px` pixels wide (at least 1; the outermost pixels of the
    /// box, then inwards), clipped to the image.
    pub(super) fn draw_box_outline(&mut self, b: ([f64; 3], [f64; 3]), width_px: u32, index: u8) {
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
        for k in 0..i64::from(width_px.max(1)) {
            let (c0, c1, r0, r1) = (c0 + k, c1 - k, r0 + k, r1 - k);
            if c0 > c1 || r0 > r1 {
                break;
            }
            for c in c0.max(-1)..=c1.min(w) {
                self.set(c, r0, index);
                self.set(c, r1, index);
            }
            for r in r0.max(-1)..=r1.min(h) {
                self.set(c0, r, index);
                self.set(c1, r, index);
            }
        }
    }

    /// Draws straight lines through `points_m` (world metres, projected onto
    /// [`Image::axes`]), clipped to the image; non-finite points break the line. Each
    /// pixel of the line is a square of `width_px` pixels (at least 1) around it.
    pub(super) fn draw_polyline(&mut self, points_m: &[[f64; 3]], width_px: u32, index: u8) {
        for w in points_m.windows(2) {
            if let (Some(a), Some(b)) = (self.pixel_coords(w[0]), self.pixel_coords(w[1])) {
                self.draw_line(a, b, width_px, index);
            }
        }
        if let [p] = points_m {
            if let Some((c, r)) = self.pixel_coords(*p) {
                self.set_square(c, r, width_px, index);
            }
        }
    }

    /// Sets the square of `width_px` pixels (at least 1) whose centre (or, for an even
    /// width, the pixel right of and below its centre) is (`column`, `row`).
    fn set_square(&mut self, column: i64, row: i64, width_px: u32, index: u8) {
        let w = i64::from(width_px.max(1));
        for dr in 0..w {
            for dc in 0..w {
                self.set(column + dc - w / 2, row + dr - w / 2, index);
            }
        }
    }

    /// Bresenham's line from pixel `a` to pixel `b`, both ends included; only the part
    /// inside the image is walked.
    fn draw_line(&mut self, a: (i64, i64), b: (i64, i64), width_px: u32, index: u8) {
        let (mut c, mut r) = a;
        let (dc, dr) = ((b.0 - a.0).abs(), -(b.1 - a.1).abs());
        let (sc, sr) = ((b.0 - a.0).signum(), (b.1 - a.1).signum());
        let mut err = dc + dr;
        let (w, h) = (i64::from(self.width), i64::from(self.height));
        // A line that never enters the image (nor its brush) is skipped whole.
        let m = i64::from(width_px);
        if (a.0.max(b.0) < -m || a.0.min(b.0) >= w + m)
            || (a.1.max(b.1) < -m || a.1.min(b.1) >= h + m)
        {
            return;
        }
        loop {
            self.set_square(c, r, width_px, index);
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
    pub(super) fn draw_marker(&mut self, p_m: [f64; 3], half_px: i64, index: u8) {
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
