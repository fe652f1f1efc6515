//! Figures a person can read: views ([`Image`]s placed in the world) side by side, each
//! framed with axes in metres (ticks at round values, labelled, and a dotted grid over
//! unknown space), under a title, with a legend for the colours that are drawn and a scale
//! bar. Text is drawn with the built-in [`font`](super::font).
//!
//! ```
//! use canopy_client::render::figure::{compose, Panel};
//! use canopy_client::render::{render_top_view, RenderOptions};
//!
//! let view = render_top_view(&[], ([0.0; 3], [20.0, 10.0, 1.0]), &RenderOptions {
//!     pixel_m: Some(0.05),
//!     ..RenderOptions::default()
//! });
//! let panel = Panel { view: &view, caption: "From above" };
//! let figure = compose(&["An empty map".into()], &[panel]);
//! assert!(figure.image.width > view.width && figure.image.height > view.height);
//! let bar = figure.scale_bar.expect("a scale bar");
//! assert_eq!(f64::from(bar.length_px), (bar.length_m / 0.05).round());
//! ```

use super::font::{text_size, Direction};
use super::palette::{
    palette, CORRIDOR, FREE, GOAL, GRID, INK, RAMP_FIRST, RAMP_LEN, SLICE_OCCUPIED, START,
    TRAJECTORY, UNKNOWN,
};
use super::Image;

/// Image pixels per font pixel for labels and captions.
pub const TEXT_SCALE: u32 = 2;
/// Image pixels per font pixel for a title's first line.
pub const TITLE_SCALE: u32 = 3;
/// Length of a tick mark outside the frame, pixels.
pub const TICK_PX: u32 = 6;
/// Least distance between two ticks, pixels.
pub const MIN_TICK_GAP_PX: f64 = 90.0;
/// Blank border round the figure, pixels.
pub const MARGIN_PX: u32 = 20;
/// Height of the colour ramp in the legend, pixels.
pub const RAMP_PX: u32 = 160;

/// Space between two panels, and between the panels and the legend, pixels.
const GAP_PX: u32 = 28;
/// Text line height at [`TEXT_SCALE`]: the glyph cell and some air.
const LINE_PX: u32 = 9 * TEXT_SCALE + 8;
/// Legend swatch size, pixels.
const SWATCH: (u32, u32) = (30, 16);

/// A view to place in a figure, with a caption above it.
#[derive(Debug, Clone, Copy)]
pub struct Panel<'a> {
    /// The view; its axes, pixel edge and origin give the axes of the panel.
    pub view: &'a Image,
    /// One line above the view.
    pub caption: &'a str,
}

/// Where a view landed in a figure and which ticks its axes got.
#[derive(Debug, Clone, PartialEq)]
pub struct PanelPlace {
    /// The figure column of the view's first column.
    pub column: u32,
    /// The figure row of the view's first row.
    pub row: u32,
    /// The view's width, pixels.
    pub width: u32,
    /// The view's height, pixels.
    pub height: u32,
    /// Tick values, metres, along the view's `axes[0]` (bottom) and `axes[1]` (left).
    pub ticks_m: [Vec<f64>; 2],
}

/// The scale bar under the first panel.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScaleBar {
    /// What its label says, metres.
    pub length_m: f64,
    /// Its length, pixels: `length_m` over the pixel edge, rounded.
    pub length_px: u32,
    /// The figure column of its first pixel.
    pub column: u32,
    /// The figure row of its top.
    pub row: u32,
}

/// What [`compose`] drew.
#[derive(Debug, Clone, PartialEq)]
pub struct Figure {
    /// The figure. Its geometry fields are the first panel's, shifted so that
    /// [`Image::pixel_of`] finds a world point where the first panel shows it.
    pub image: Image,
    /// Where each panel went, in order.
    pub panels: Vec<PanelPlace>,
    /// The scale bar; `None` without panels.
    pub scale_bar: Option<ScaleBar>,
}

/// The smallest of 1, 2 or 5 times a power of ten that is at least `x` (`x` finite and
/// positive; 1 otherwise).
#[must_use]
pub fn nice_at_least(x: f64) -> f64 {
    if !(x.is_finite() && x > 0.0) {
        return 1.0;
    }
    let p = 10f64.powf(x.log10().floor());
    [1.0, 2.0, 5.0, 10.0]
        .into_iter()
        .map(|m| m * p)
        .find(|v| *v >= x * (1.0 - 1e-12))
        .unwrap_or(10.0 * p)
}

/// The largest of 1, 2 or 5 times a power of ten that is at most `x` (`x` finite and
/// positive; 1 otherwise).
#[must_use]
pub fn nice_at_most(x: f64) -> f64 {
    if !(x.is_finite() && x > 0.0) {
        return 1.0;
    }
    let p = 10f64.powf(x.log10().floor());
    [10.0, 5.0, 2.0, 1.0]
        .into_iter()
        .map(|m| m * p)
        .find(|v| *v <= x * (1.0 + 1e-12))
        .unwrap_or(p)
}

/// The tick spacing, metres, for pixels of `pixel_m`: the smallest round value
/// ([`nice_at_least`]) at least `min_gap_px` pixels long.
#[must_use]
pub fn tick_step_m(pixel_m: f64, min_gap_px: f64) -> f64 {
    nice_at_least(pixel_m * min_gap_px)
}

/// The multiples of `step_m` in `[lo_m, hi_m]`, ascending (none for an empty or
/// non-finite span, or a step that is not positive; at most 10,000).
#[must_use]
pub fn ticks_m(lo_m: f64, hi_m: f64, step_m: f64) -> Vec<f64> {
    if !(lo_m.is_finite() && hi_m.is_finite() && step_m.is_finite() && step_m > 0.0) {
        return Vec::new();
    }
    let first = (lo_m / step_m - 1e-9).ceil();
    let last = (hi_m / step_m + 1e-9).floor();
    if !(last >= first && last - first < 10_000.0) {
        return Vec::new();
    }
    #[allow(clippy::cast_possible_truncation)]
    let (first, last) = (first as i64, last as i64);
    #[allow(clippy::cast_precision_loss)]
    (first..=last).map(|k| k as f64 * step_m).collect()
}

/// A tick label: `value_m` with as many decimals as `step_m` needs ("-10", "2.5", "0.05").
#[must_use]
pub fn tick_label(value_m: f64, step_m: f64) -> String {
    let decimals = if step_m.is_finite() && step_m > 0.0 {
        (-(step_m.log10() + 1e-9).floor()).clamp(0.0, 6.0)
    } else {
        0.0
    };
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let d = decimals as usize;
    // + 0.0 turns -0.0 into 0.
    let text = format!("{:.d$}", value_m + 0.0);
    if text.trim_start_matches(['-', '0', '.']).is_empty() {
        format!("{:.d$}", 0.0)
    } else {
        text
    }
}

/// A length for a label: "5 m", "0.5 m", "2.35 m" (two decimals at most, no trailing
/// zeros).
fn metres(v: f64) -> String {
    let s = format!("{:.2}", v + 0.0);
    let s = s.trim_end_matches('0').trim_end_matches('.');
    format!("{s} m")
}

/// The name of world axis `a`.
fn axis_name(a: usize) -> &'static str {
    match a {
        0 => "x (m)",
        1 => "y (m)",
        _ => "z (m)",
    }
}

fn px(n: u32) -> i64 {
    i64::from(n)
}

fn width_of(text: &str, scale: u32) -> u32 {
    text_size(text, scale).0
}

/// The glyph cell height at `scale`.
fn cell_h(scale: u32) -> u32 {
    text_size("", scale).1
}

/// A panel's axes, worked out before it is drawn.
struct Axes {
    /// Tick values along the bottom and the left.
    ticks: [Vec<f64>; 2],
    /// Their labels.
    labels: [Vec<String>; 2],
    /// Pixels left of the frame: the turned axis name, the labels and the ticks.
    left: u32,
    /// Pixels right of the frame for the last label's overhang.
    right: u32,
}

impl Axes {
    fn of(view: &Image) -> Axes {
        let p = view.pixel_m;
        let step = tick_step_m(p, MIN_TICK_GAP_PX);
        let span = |i: usize, n: u32| {
            let lo = view.origin_world_m[i];
            ticks_m(lo, lo + f64::from(n) * p, step)
        };
        let ticks = [span(0, view.width), span(1, view.height)];
        let labels = [0, 1].map(|i| ticks[i].iter().map(|&v| tick_label(v, step)).collect());
        let widest = |l: &Vec<String>| l.iter().map(|s| width_of(s, TEXT_SCALE)).max();
        let left_labels: &Vec<String> = &labels[1];
        let label_w = widest(left_labels).unwrap_or(0);
        let right = widest(&labels[0]).unwrap_or(0) / 2 + 8;
        Axes {
            left: cell_h(TEXT_SCALE) + 10 + label_w + 6 + TICK_PX,
            right,
            ticks,
            labels,
        }
    }
}

/// A block's size round a view: (width, height) including caption, axes and labels.
fn block_size(view: &Image, axes: &Axes) -> (u32, u32) {
    let w = axes.left + 1 + view.width + 1 + axes.right;
    let h = LINE_PX + 6 + 1 + view.height + 1 + below_frame();
    (w, h)
}

/// Rows below a panel's frame: ticks, labels and the axis name.
fn below_frame() -> u32 {
    TICK_PX + 6 + cell_h(TEXT_SCALE) + 8 + cell_h(TEXT_SCALE) + 4
}

/// What the legend lists: the colours used in `views`, in a fixed order, with labels.
fn legend_items(views: &[&Image]) -> Vec<(u8, &'static str)> {
    let used = |i: u8| views.iter().any(|v| v.pixels.contains(&i));
    let mut items = Vec::new();
    if used(SLICE_OCCUPIED) {
        items.push((SLICE_OCCUPIED, "occupied (in the slice)"));
    }
    if used(FREE) {
        items.push((FREE, "free (seen empty)"));
    }
    items.push((UNKNOWN, "unknown (never seen)"));
    for (i, label) in [
        (CORRIDOR, "corridor box"),
        (TRAJECTORY, "trajectory"),
        (START, "start"),
        (GOAL, "goal"),
    ] {
        if used(i) {
            items.push((i, label));
        }
    }
    items
}

/// The legend's size, pixels, and the labels of the ramp (top to bottom), if any.
struct Legend {
    items: Vec<(u8, &'static str)>,
    ramp: Option<[String; 3]>,
    width: u32,
    height: u32,
}

const RAMP_HEADING: [&str; 2] = ["occupied, colour", "= height (z):"];

impl Legend {
    fn of(views: &[&Image]) -> Legend {
        let items = legend_items(views);
        let ramp = views
            .first()
            .and_then(|v| v.z_range_m)
            .map(|(lo, hi)| [metres(hi), metres(0.5 * (lo + hi)), metres(lo)]);
        let item_w = items
            .iter()
            .map(|(_, l)| SWATCH.0 + 10 + width_of(l, TEXT_SCALE))
            .max()
            .unwrap_or(0);
        let mut width = item_w;
        let mut height = items.len() as u32 * LINE_PX;
        if let Some(labels) = &ramp {
            let label_w = labels
                .iter()
                .map(|s| width_of(s, TEXT_SCALE))
                .max()
                .unwrap_or(0);
            let heading_w = RAMP_HEADING.iter().map(|s| width_of(s, TEXT_SCALE)).max();
            width = width
                .max(SWATCH.0 + 10 + label_w)
                .max(heading_w.unwrap_or(0));
            height += 2 * LINE_PX + RAMP_PX + cell_h(TEXT_SCALE) + 16;
        }
        Legend {
            items,
            ramp,
            width,
            height,
        }
    }

    /// Draws the legend with its top-left corner at (`x`, `y`).
    fn draw(&self, image: &mut Image, x: i64, y: i64) {
        let mut y = y;
        let th = px(cell_h(TEXT_SCALE));
        if let Some(labels) = &self.ramp {
            for line in RAMP_HEADING {
                image.draw_text(x, y, line, TEXT_SCALE, Direction::Right, INK);
                y += px(LINE_PX);
            }
            y += th / 2;
            let (w, h) = (px(SWATCH.0), px(RAMP_PX));
            for r in 0..h {
                // The top row is the ramp's high end.
                #[allow(clippy::cast_precision_loss)]
                let t = 1.0 - r as f64 / (h - 1) as f64;
                #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
                let index = RAMP_FIRST + (t * (RAMP_LEN - 1) as f64).round() as u8;
                for c in 0..w {
                    image.set(x + c, y + r, index);
                }
            }
            outline(image, x - 1, y - 1, w + 2, h + 2, INK);
            for (k, label) in (0i64..).zip(labels) {
                let row = y + k * (h - 1) / 2;
                for c in 0..6 {
                    image.set(x + w + 1 + c, row, INK);
                }
                image.draw_text(
                    x + w + 10,
                    row - th / 2,
                    label,
                    TEXT_SCALE,
                    Direction::Right,
                    INK,
                );
            }
            y += h + th / 2 + 16;
        }
        for &(index, label) in &self.items {
            let (w, h) = (px(SWATCH.0), px(SWATCH.1));
            let top = y + (th - h) / 2;
            match index {
                TRAJECTORY => {
                    for r in h / 2 - 1..=h / 2 + 1 {
                        for c in 0..w {
                            image.set(x + c, top + r, index);
                        }
                    }
                }
                CORRIDOR => {
                    outline(image, x, top, w, h, index);
                    outline(image, x + 1, top + 1, w - 2, h - 2, index);
                }
                START | GOAL => {
                    let (cx, cy) = (x + w / 2, top + h / 2);
                    for r in -6..=6 {
                        for c in -6..=6 {
                            let edge = r == -6 || r == 6 || c == -6 || c == 6;
                            image.set(cx + c, cy + r, if edge { INK } else { index });
                        }
                    }
                }
                _ => {
                    for r in 0..h {
                        for c in 0..w {
                            image.set(x + c, top + r, index);
                        }
                    }
                    outline(image, x - 1, top - 1, w + 2, h + 2, INK);
                }
            }
            image.draw_text(x + w + 10, y, label, TEXT_SCALE, Direction::Right, INK);
            y += px(LINE_PX);
        }
    }
}

/// A one-pixel rectangle outline with top-left (`x`, `y`) and size `w` x `h`.
fn outline(image: &mut Image, x: i64, y: i64, w: i64, h: i64, index: u8) {
    for c in x..x + w {
        image.set(c, y, index);
        image.set(c, y + h - 1, index);
    }
    for r in y..y + h {
        image.set(x, r, index);
        image.set(x + w - 1, r, index);
    }
}

/// The column (or row, counted from the south) in a view of the pixel holding `value_m`
/// along an axis that starts at `origin_m`, for pixels of `pixel_m`: the same sum as
/// [`Image::pixel_of`] does.
fn pixel_index(value_m: f64, origin_m: f64, pixel_m: f64) -> i64 {
    #[allow(clippy::cast_possible_truncation)]
    let i = ((value_m - origin_m) / pixel_m).floor() as i64;
    i
}

/// Draws `panels` side by side, top-aligned, under `title` (its first line large), with
/// the legend on the right and a scale bar under the first panel. Each panel gets a frame,
/// ticks every [`tick_step_m`] metres at least [`MIN_TICK_GAP_PX`] apart along both of its
/// axes, labelled in metres, a dotted grid at the ticks over unknown space, and the names
/// of its axes. The legend lists the colours the panels use (the height ramp, with its
/// ends in metres, when the first panel has one). The tick at value `v` marks the pixel
/// that holds `v`, as [`Image::pixel_of`] finds it.
#[must_use]
pub fn compose(title: &[String], panels: &[Panel<'_>]) -> Figure {
    let views: Vec<&Image> = panels.iter().map(|p| p.view).collect();
    let axes: Vec<Axes> = views.iter().map(|v| Axes::of(v)).collect();
    let legend = Legend::of(&views);
    let blocks: Vec<(u32, u32)> = views
        .iter()
        .zip(&axes)
        .map(|(v, a)| block_size(v, a))
        .collect();
    let title_h: u32 = title
        .iter()
        .enumerate()
        .map(|(i, _)| {
            if i == 0 {
                cell_h(TITLE_SCALE) + 12
            } else {
                LINE_PX
            }
        })
        .sum();
    let title_w = title
        .iter()
        .enumerate()
        .map(|(i, l)| width_of(l, if i == 0 { TITLE_SCALE } else { TEXT_SCALE }))
        .max()
        .unwrap_or(0);
    let panels_w: u32 = blocks.iter().map(|b| b.0).sum::<u32>()
        + GAP_PX * u32::try_from(blocks.len().saturating_sub(1)).unwrap_or(0);
    let panels_h = blocks.iter().map(|b| b.1).max().unwrap_or(0);
    let scale_h = if views.is_empty() {
        0
    } else {
        cell_h(TEXT_SCALE) + 24
    };
    let content_w = panels_w + GAP_PX + legend.width;
    let width = 2 * MARGIN_PX + content_w.max(title_w);
    let body_top = MARGIN_PX + title_h + 8;
    let height = body_top + panels_h.max(legend.height + LINE_PX) + scale_h + MARGIN_PX;

    let mut image = Image {
        width,
        height,
        pixels: vec![UNKNOWN; width as usize * height as usize],
        palette: palette(),
        pixel_m: views.first().map_or(1.0, |v| v.pixel_m),
        origin_world_m: [0.0; 2],
        axes: views.first().map_or([0, 1], |v| v.axes),
        z_range_m: views.first().and_then(|v| v.z_range_m),
    };

    // The title.
    let mut y = px(MARGIN_PX);
    for (i, line) in title.iter().enumerate() {
        let scale = if i == 0 { TITLE_SCALE } else { TEXT_SCALE };
        image.draw_text(px(MARGIN_PX), y, line, scale, Direction::Right, INK);
        y += px(if i == 0 {
            cell_h(TITLE_SCALE) + 12
        } else {
            LINE_PX
        });
    }

    let mut places = Vec::new();
    let mut x = px(MARGIN_PX);
    let th = px(cell_h(TEXT_SCALE));
    for ((panel, a), block) in panels.iter().zip(&axes).zip(&blocks) {
        let view = panel.view;
        let top = px(body_top);
        image.draw_text(
            x + px(a.left),
            top,
            panel.caption,
            TEXT_SCALE,
            Direction::Right,
            INK,
        );
        let (vx, vy) = (x + px(a.left) + 1, top + px(LINE_PX) + 6 + 1);
        let (vw, vh) = (px(view.width), px(view.height));
        for (r, row) in (0i64..).zip(view.pixels.chunks_exact(view.width as usize)) {
            for (c, &p) in (0i64..).zip(row) {
                image.set(vx + c, vy + r, p);
            }
        }
        outline(&mut image, vx - 1, vy - 1, vw + 2, vh + 2, INK);
        let p = view.pixel_m;
        // Bottom axis: ticks, a dotted grid line over unknown space, labels, the name.
        for (v, label) in a.ticks[0].iter().zip(&a.labels[0]) {
            let c = vx + pixel_index(*v, view.origin_world_m[0], p);
            for k in 0..px(TICK_PX) {
                image.set(c, vy + vh + 1 + k, INK);
            }
            for r in (0..vh).filter(|r| r % 4 == 0) {
                grid_dot(&mut image, c, vy + r);
            }
            let lw = px(width_of(label, TEXT_SCALE));
            let ly = vy + vh + 1 + px(TICK_PX) + 6;
            image.draw_text(c - lw / 2, ly, label, TEXT_SCALE, Direction::Right, INK);
        }
        let name = axis_name(view.axes[0]);
        let name_y = vy + vh + 1 + px(TICK_PX) + 6 + th + 8;
        let nw = px(width_of(name, TEXT_SCALE));
        image.draw_text(
            vx + vw / 2 - nw / 2,
            name_y,
            name,
            TEXT_SCALE,
            Direction::Right,
            INK,
        );
        // Left axis.
        for (v, label) in a.ticks[1].iter().zip(&a.labels[1]) {
            let south = pixel_index(*v, view.origin_world_m[1], p);
            let r = vy + vh - 1 - south;
            for k in 0..px(TICK_PX) {
                image.set(vx - 2 - k, r, INK);
            }
            for c in (0..vw).filter(|c| c % 4 == 0) {
                grid_dot(&mut image, vx + c, r);
            }
            let lw = px(width_of(label, TEXT_SCALE));
            let lx = vx - 2 - px(TICK_PX) - 6 - lw;
            image.draw_text(lx, r - th / 2, label, TEXT_SCALE, Direction::Right, INK);
        }
        let name = axis_name(view.axes[1]);
        let nw = px(width_of(name, TEXT_SCALE));
        image.draw_text(
            x,
            vy + vh / 2 + nw / 2,
            name,
            TEXT_SCALE,
            Direction::Up,
            INK,
        );
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        places.push(PanelPlace {
            column: vx as u32,
            row: vy as u32,
            width: view.width,
            height: view.height,
            ticks_m: a.ticks.clone(),
        });
        x += px(block.0 + GAP_PX);
    }

    // The legend, right of the panels, level with the frames' tops.
    let legend_x = px(MARGIN_PX + panels_w + GAP_PX);
    legend.draw(&mut image, legend_x, px(body_top + LINE_PX + 6));

    // The scale bar under the first panel.
    let scale_bar = views.first().zip(places.first()).map(|(view, place)| {
        let width_m = f64::from(view.width) * view.pixel_m;
        let length_m = nice_at_most(width_m / 4.0);
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let length_px = (length_m / view.pixel_m).round().max(1.0) as u32;
        let column = place.column;
        let row = body_top + panels_h + 8;
        let (bx, by) = (px(column), px(row));
        for c in 0..px(length_px) {
            for r in 0..6 {
                image.set(bx + c, by + r + 6, INK);
            }
        }
        for r in 0..12 {
            image.set(bx, by + r, INK);
            image.set(bx + px(length_px) - 1, by + r, INK);
        }
        let label = format!("{} (scale)", metres(length_m));
        image.draw_text(
            bx + px(length_px) + 12,
            by,
            &label,
            TEXT_SCALE,
            Direction::Right,
            INK,
        );
        ScaleBar {
            length_m,
            length_px,
            column,
            row,
        }
    });

    // Geo-reference the figure by its first panel.
    if let (Some(view), Some(place)) = (views.first(), places.first()) {
        let p = view.pixel_m;
        let below = f64::from(height - place.row - view.height);
        image.origin_world_m = [
            view.origin_world_m[0] - f64::from(place.column) * p,
            view.origin_world_m[1] - below * p,
        ];
    }
    Figure {
        image,
        panels: places,
        scale_bar,
    }
}

/// A grid dot at (`column`, `row`) where the figure shows unknown space.
fn grid_dot(image: &mut Image, column: i64, row: i64) {
    let (Ok(c), Ok(r)) = (u32::try_from(column), u32::try_from(row)) else {
        return;
    };
    if c < image.width && r < image.height {
        let i = r as usize * image.width as usize + c as usize;
        if image.pixels.get(i) == Some(&UNKNOWN) {
            image.set(column, row, GRID);
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::render::view::tests::leaf;
    use crate::render::{
        render_top_view, FreeSpace, RenderOptions, FREE_RGB, INK_RGB, TRAJECTORY_RGB, UNKNOWN_RGB,
    };

    /// A 20 x 15 m view from (-3.33, 1.72) at 0.05 m pixels (400 x 300), free space in
    /// the western half, one occupied voxel. No round value falls on a pixel edge, where
    /// rounding could put it either side.
    fn view() -> Image {
        let mut leaves = vec![leaf([4.0, 8.0, 0.0], 0.1, true)];
        for i in 0..10 {
            for j in 0..15 {
                leaves.push(leaf(
                    [-3.33 + f64::from(i), 1.72 + f64::from(j), 0.0],
                    1.0,
                    false,
                ));
            }
        }
        let options = RenderOptions {
            pixel_m: Some(0.05),
            free_space: FreeSpace::Shown,
            ..RenderOptions::default()
        };
        render_top_view(&leaves, ([-3.33, 1.72, 0.0], [16.67, 16.72, 1.0]), &options)
    }

    fn figure(view: &Image) -> Figure {
        compose(
            &["A title".into(), "and a second line".into()],
            &[Panel {
                view,
                caption: "caption",
            }],
        )
    }

    fn is_ink(image: &Image, c: i64, r: i64) -> bool {
        let (Ok(c), Ok(r)) = (u32::try_from(c), u32::try_from(r)) else {
            return false;
        };
        image.rgb(c, r) == Some(INK_RGB)
    }

    #[test]
    fn round_values() {
        for (x, least, most) in [
            (4.5, 5.0, 2.0),
            (1.0, 1.0, 1.0),
            (0.013, 0.02, 0.01),
            (7.0, 10.0, 5.0),
            (250.0, 500.0, 200.0),
        ] {
            assert!((nice_at_least(x) - least).abs() < 1e-12, "{x}");
            assert!((nice_at_most(x) - most).abs() < 1e-12, "{x}");
        }
        assert_eq!(nice_at_least(f64::NAN), 1.0);
        assert_eq!(nice_at_most(-1.0), 1.0);
        assert_eq!(ticks_m(-3.3, 16.7, 5.0), vec![0.0, 5.0, 10.0, 15.0]);
        assert_eq!(ticks_m(-10.0, -10.0, 5.0), vec![-10.0]);
        assert!(ticks_m(0.0, 1e12, 1e-6).is_empty());
        assert!(ticks_m(1.0, 0.0, 1.0).is_empty());
        assert_eq!(tick_label(-10.0, 5.0), "-10");
        assert_eq!(tick_label(-0.0, 1.0), "0");
        assert_eq!(tick_label(2.5, 0.5), "2.5");
        assert_eq!(tick_label(-0.05, 0.05), "-0.05");
        assert_eq!(tick_label(0.0, 0.2), "0.0");
        assert_eq!(metres(20.0), "20 m");
        assert_eq!(metres(-2.55), "-2.55 m");
    }

    #[test]
    fn ticks_mark_round_metres_where_the_view_shows_them() {
        let view = view();
        let fig = figure(&view);
        let place = &fig.panels[0];
        assert_eq!((place.width, place.height), (400, 300));
        // 90 px at 0.05 m is 4.5 m: ticks every 5 m.
        assert_eq!(place.ticks_m[0], vec![0.0, 5.0, 10.0, 15.0]);
        assert_eq!(place.ticks_m[1], vec![5.0, 10.0, 15.0]);
        let (x0, y0) = (i64::from(place.column), i64::from(place.row));
        let (w, h) = (i64::from(place.width), i64::from(place.height));
        let image = &fig.image;
        for &v in &place.ticks_m[0] {
            // The figure's geometry finds the tick's pixel as the view does.
            let (c, _) = image.pixel_of([v, 9.0, 0.0]).unwrap();
            let (vc, _) = view.pixel_of([v, 9.0, 0.0]).unwrap();
            assert_eq!(i64::from(c), x0 + i64::from(vc), "x = {v}");
            let c = i64::from(c);
            for k in 0..i64::from(TICK_PX) {
                assert!(is_ink(image, c, y0 + h + 1 + k), "x tick {v}, row {k}");
                assert!(!is_ink(image, c - 1, y0 + h + 1 + k), "x tick {v} is 1 px");
                assert!(!is_ink(image, c + 1, y0 + h + 1 + k), "x tick {v} is 1 px");
            }
            assert!(!is_ink(image, c, y0 + h + 1 + i64::from(TICK_PX)));
        }
        for &v in &place.ticks_m[1] {
            let (_, r) = image.pixel_of([0.0, v, 0.0]).unwrap();
            let (_, vr) = view.pixel_of([0.0, v, 0.0]).unwrap();
            assert_eq!(i64::from(r), y0 + i64::from(vr), "y = {v}");
            let r = i64::from(r);
            for k in 0..i64::from(TICK_PX) {
                assert!(is_ink(image, x0 - 2 - k, r), "y tick {v}");
                assert!(!is_ink(image, x0 - 2 - k, r - 1), "y tick {v} is 1 px");
            }
        }
        // The frame round the view, and the view itself inside it.
        for c in x0 - 1..=x0 + w {
            assert!(is_ink(image, c, y0 - 1) && is_ink(image, c, y0 + h));
        }
        for r in 0..view.height {
            for c in 0..view.width {
                let inside = image.rgb(place.column + c, place.row + r);
                let shown = view.rgb(c, r);
                // Grid dots are drawn on unknown space only.
                if shown != Some(UNKNOWN_RGB) {
                    assert_eq!(inside, shown, "view pixel ({c}, {r})");
                }
            }
        }
    }

    #[test]
    fn tick_labels_are_drawn_centred_under_their_ticks() {
        let view = view();
        let fig = figure(&view);
        let place = &fig.panels[0];
        let image = &fig.image;
        let (c, _) = image.pixel_of([10.0, 9.0, 0.0]).unwrap();
        let (w, h) = text_size("10", TEXT_SCALE);
        let left = i64::from(c) - i64::from(w) / 2;
        let top = i64::from(place.row + place.height) + 1 + i64::from(TICK_PX) + 6;
        // The label, drawn alone on a blank image one pixel larger all round.
        let mut alone = Image {
            width: w + 2,
            height: h + 2,
            pixels: vec![UNKNOWN; ((w + 2) * (h + 2)) as usize],
            ..image.clone()
        };
        alone.draw_text(1, 1, "10", TEXT_SCALE, Direction::Right, INK);
        for r in 0..h + 2 {
            for col in 0..w + 2 {
                let (fc, fr) = (left - 1 + i64::from(col), top - 1 + i64::from(r));
                assert_eq!(
                    is_ink(image, fc, fr),
                    alone.rgb(col, r) == Some(INK_RGB),
                    "label pixel ({col}, {r})"
                );
            }
        }
    }

    #[test]
    fn the_scale_bar_is_as_long_as_it_says() {
        for pixel_m in [0.05, 0.0125, 0.175, 1.0] {
            let view = render_top_view(
                &[],
                ([0.0; 3], [30.0, 5.0, 1.0]),
                &RenderOptions {
                    pixel_m: Some(pixel_m),
                    max_px: 100_000,
                    ..RenderOptions::default()
                },
            );
            let fig = figure(&view);
            let bar = fig.scale_bar.unwrap();
            let width_m = f64::from(view.width) * pixel_m;
            assert!(bar.length_m <= width_m / 4.0 + 1e-9, "{pixel_m}");
            assert!((nice_at_most(bar.length_m) - bar.length_m).abs() < 1e-12);
            assert_eq!(f64::from(bar.length_px), (bar.length_m / pixel_m).round());
            // The thick part of the bar is a run of exactly length_px ink pixels.
            let row = i64::from(bar.row) + 8;
            let c0 = i64::from(bar.column);
            let run = (c0..).take_while(|&c| is_ink(&fig.image, c, row)).count();
            assert_eq!(run, bar.length_px as usize, "{pixel_m}");
            assert!(!is_ink(&fig.image, c0 - 1, row));
            assert_eq!(fig.scale_bar.unwrap().column, fig.panels[0].column);
        }
    }

    #[test]
    fn the_legend_lists_the_colours_drawn() {
        let view = view();
        let count = |image: &Image, rgb: [u8; 3]| {
            (0..image.height)
                .flat_map(|r| (0..image.width).map(move |c| (c, r)))
                .filter(|&(c, r)| image.rgb(c, r) == Some(rgb))
                .count()
        };
        let fig = figure(&view);
        // A free swatch in the legend; no trajectory anywhere.
        assert!(count(&fig.image, FREE_RGB) > count(&view, FREE_RGB));
        assert_eq!(count(&fig.image, TRAJECTORY_RGB), 0);
        let mut with_line = view.clone();
        with_line.draw_polyline(&[[0.0, 5.0, 0.0], [10.0, 5.0, 0.0]], 1, TRAJECTORY);
        let fig = figure(&with_line);
        assert!(count(&fig.image, TRAJECTORY_RGB) > count(&with_line, TRAJECTORY_RGB));
        // The height ramp's ends are labelled.
        assert_eq!(fig.image.z_range_m, view.z_range_m);
        assert!(fig.image.width >= 400 + 2 * MARGIN_PX && fig.image.height > 300);
    }

    #[test]
    fn no_panels_gives_just_the_title() {
        let fig = compose(&["only a title".into()], &[]);
        assert!(fig.scale_bar.is_none() && fig.panels.is_empty());
        assert!(fig.image.pixels.contains(&INK));
        assert!(crate::render::encode_png(&fig.image, Vec::new()).is_ok());
    }
}
