//! Pictures of a plan ([`crate::MapClient::plan`]): the map's occupied leaves seen from
//! above (x right, y up) and from the side (x or y right, z up), side by side, with the
//! corridor boxes drawn as orange outlines, the trajectory as a red line, the start as a
//! blue and the goal as a magenta square. The map's colours are those of
//! [`super::render_top_view`]; both views share one scale and one height ramp.
//!
//! ```
//! use canopy_client::render::plan::{render_plan_views, PlanOverlay};
//! use canopy_client::render::{encode_png, RenderOptions};
//!
//! let overlay = PlanOverlay {
//!     corridor: vec![([0.0, 0.0, 0.0], [4.0, 2.0, 2.0])],
//!     trajectory_m: vec![[0.5, 1.0, 1.0], [3.5, 1.0, 1.0]],
//!     start_m: [0.5, 1.0, 1.0],
//!     goal_m: [3.5, 1.0, 1.0],
//! };
//! let options = RenderOptions { pixel_m: Some(0.1), ..RenderOptions::default() };
//! let picture = render_plan_views(&[], &overlay, None, &options);
//! let mut png = Vec::new();
//! encode_png(&picture.side_by_side(), &mut png)?;
//! assert!(png.starts_with(b"\x89PNG"));
//! # Ok::<(), std::io::Error>(())
//! ```

use super::figure::{compose, Figure, Panel};
use super::map::fetch_leaves;
use super::palette::{palette, CORRIDOR, GOAL, INK, START, TRAJECTORY, UNKNOWN};
use super::{fit_pixel_m, pixel_size, render_side_view, render_top_view, Image, RenderOptions};
use crate::map_client::BoxM;
use crate::map_client::Result;
use crate::{Leaf, MapClient, MapInfo, PlanReply, PlanRequest};

/// White columns between the two views.
pub const GAP_PX: u32 = 8;
/// Least half edge of the start and goal markers, pixels (they are 0.1 m across where
/// that is more, up to [`MARKER_MAX_HALF_PX`]).
pub const MARKER_HALF_PX: u32 = 2;
/// Most half edge of the start and goal markers, pixels.
pub const MARKER_MAX_HALF_PX: u32 = 7;
/// Least margin around the plan, metres.
pub const MARGIN_M: f64 = 2.0;
/// With no pixel edge asked for, the two views together are about this wide (pixels)...
pub const FIGURE_VIEWS_WIDTH_PX: u32 = 1100;
/// ...and at most this high.
pub const FIGURE_VIEWS_HEIGHT_PX: u32 = 800;

/// What is drawn over the map.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanOverlay {
    /// Corridor boxes, outlined.
    pub corridor: Vec<BoxM>,
    /// The trajectory as a polyline (e.g. the reply's sample positions), world metres.
    pub trajectory_m: Vec<[f64; 3]>,
    /// Start marker, world metres.
    pub start_m: [f64; 3],
    /// Goal marker, world metres.
    pub goal_m: [f64; 3],
}

impl PlanOverlay {
    /// The reply's corridor and sampled trajectory, with the request's start and goal
    /// (so that a failed plan still shows where it was asked to go).
    #[must_use]
    pub fn new(request: &PlanRequest, reply: &PlanReply) -> Self {
        PlanOverlay {
            corridor: reply.corridor.clone(),
            trajectory_m: reply.samples.iter().map(|s| s.position_m).collect(),
            start_m: request.start.position_m,
            goal_m: request.goal.position_m,
        }
    }

    /// The box holding every finite point of the overlay, or `None` if none is finite.
    #[must_use]
    pub fn extent(&self) -> Option<BoxM> {
        let points = self
            .corridor
            .iter()
            .flat_map(|b| [b.0, b.1])
            .chain(self.trajectory_m.iter().copied())
            .chain([self.start_m, self.goal_m])
            .filter(|p| p.iter().all(|v| v.is_finite()));
        points.fold(None, |acc: Option<BoxM>, p| match acc {
            None => Some((p, p)),
            Some((lo, hi)) => Some((
                std::array::from_fn(|i| lo[i].min(p[i])),
                std::array::from_fn(|i| hi[i].max(p[i])),
            )),
        })
    }

    /// The horizontal world axis of the side view: x (0) when start and goal lie further
    /// apart in x than in y, else y (1).
    #[must_use]
    pub fn side_axis(&self) -> usize {
        let d = |i: usize| (self.goal_m[i] - self.start_m[i]).abs();
        if d(1) > d(0) {
            1
        } else {
            0
        }
    }
}

/// The two views of a plan.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanPicture {
    /// From above: x right, y up.
    pub top: Image,
    /// From the side: [`PlanPicture::side_axis`] right, z up.
    pub side: Image,
    /// The horizontal world axis of the side view (0 x, 1 y).
    pub side_axis: usize,
}

impl PlanPicture {
    /// Both views in one image: the top view from column 0, then [`GAP_PX`] white columns,
    /// then the side view, both aligned at the top; white below the shorter one. The
    /// image's geometry fields (`pixel_m`, `origin_world_m`, `axes`, `z_range_m`) are the
    /// top view's.
    #[must_use]
    pub fn side_by_side(&self) -> Image {
        let (top, side) = (&self.top, &self.side);
        let width = top.width + GAP_PX + side.width;
        let height = top.height.max(side.height);
        let mut pixels = vec![UNKNOWN; width as usize * height as usize];
        for (view, offset) in [(top, 0usize), (side, (top.width + GAP_PX) as usize)] {
            let w = view.width as usize;
            for (r, row) in view.pixels.chunks_exact(w).enumerate() {
                let start = r * width as usize + offset;
                if let Some(dst) = pixels.get_mut(start..start + w) {
                    dst.copy_from_slice(row);
                }
            }
        }
        Image {
            width,
            height,
            pixels,
            palette: palette(),
            ..top.clone()
        }
    }

    /// The side view's first column in [`PlanPicture::side_by_side`].
    #[must_use]
    pub fn side_column(&self) -> u32 {
        self.top.width + GAP_PX
    }

    /// Both views as a [`Figure`]: under `title` (its first line large), each with axes in
    /// metres and a caption, a legend for the colours drawn and a scale bar.
    #[must_use]
    pub fn figure(&self, title: &[String]) -> Figure {
        let side = match self.side_axis {
            1 => "Side view, y-z (looking along -x)",
            _ => "Side view, x-z (looking along +y)",
        };
        let panels = [
            Panel {
                view: &self.top,
                caption: "Top view, x-y: the highest occupied voxel",
            },
            Panel {
                view: &self.side,
                caption: side,
            },
        ];
        compose(title, &panels)
    }
}

/// The pixel edge, metres, that makes a picture of the views of `bounds` about
/// [`FIGURE_VIEWS_WIDTH_PX`] wide (top and side view together, the side view along
/// `side_axis`) and at most [`FIGURE_VIEWS_HEIGHT_PX`] high; see [`fit_pixel_m`].
#[must_use]
pub fn figure_pixel_m(bounds: BoxM, side_axis: usize, resolution_m: f64) -> f64 {
    let e = |i: usize| (bounds.1[i] - bounds.0[i]).max(0.0);
    let wide = (e(0) + e(side_axis.min(1))) / f64::from(FIGURE_VIEWS_WIDTH_PX);
    let high = e(1).max(e(2)) / f64::from(FIGURE_VIEWS_HEIGHT_PX);
    fit_pixel_m(wide.max(high), resolution_m)
}

/// The area a plan picture shows: the overlay's extent (the map's bounds when the overlay
/// has no finite point), grown by a margin of [`MARGIN_M`] or 5 % of the longest side,
/// whichever is more. A plan over a large map shows its own neighbourhood.
#[must_use]
pub fn view_bounds(overlay: &PlanOverlay, map_bounds: Option<BoxM>) -> BoxM {
    let (lo, hi) = overlay
        .extent()
        .or(map_bounds)
        .unwrap_or(([0.0; 3], [0.0; 3]));
    let longest = (0..3).map(|i| hi[i] - lo[i]).fold(0.0_f64, f64::max);
    let margin = (0.05 * longest).max(MARGIN_M);
    (lo.map(|v| v - margin), hi.map(|v| v + margin))
}

/// Draws the plan over `leaves` (see the [module docs](self)), over
/// [`view_bounds`]`(overlay, map_bounds)`. Both views get the pixel edge
/// [`super::pixel_size`] gives for the top view's area (when `options.pixel_m` is `None`,
/// [`figure_pixel_m`] for the smallest leaf's edge, or 0.1 m, as the resolution).
/// `options.slice_z_m` is ignored. The trajectory is drawn about 3 cm wide and the
/// corridor outlines 2 cm (at least a pixel), the markers 0.1 m across (at least
/// `2 * MARKER_HALF_PX + 1` pixels), with a black rim where they are at least 9 pixels
/// across.
#[must_use]
pub fn render_plan_views(
    leaves: &[Leaf],
    overlay: &PlanOverlay,
    map_bounds: Option<BoxM>,
    options: &RenderOptions,
) -> PlanPicture {
    let bounds = view_bounds(overlay, map_bounds);
    let smallest = leaves
        .iter()
        .map(|l| l.size_m)
        .filter(|s| s.is_finite() && *s > 0.0)
        .fold(f64::INFINITY, f64::min);
    let fallback = if smallest.is_finite() { smallest } else { 0.1 };
    let side_axis = overlay.side_axis();
    let options = RenderOptions {
        pixel_m: Some(pixel_size(
            bounds,
            fallback,
            &RenderOptions {
                pixel_m: options
                    .pixel_m
                    .or_else(|| Some(figure_pixel_m(bounds, side_axis, fallback))),
                ..*options
            },
        )),
        slice_z_m: None,
        ..*options
    };
    let mut top = render_top_view(leaves, bounds, &options);
    let mut side = render_side_view(leaves, bounds, side_axis, &options);
    for view in [&mut top, &mut side] {
        let p = view.pixel_m;
        let width = |m: f64| {
            #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
            let w = (m / p).round().clamp(1.0, 16.0) as u32;
            w
        };
        for b in &overlay.corridor {
            view.draw_box_outline(*b, width(0.02), CORRIDOR);
        }
        view.draw_polyline(&overlay.trajectory_m, width(0.03), TRAJECTORY);
        #[allow(clippy::cast_possible_truncation)]
        let half = ((0.05 / p).round() as i64)
            .clamp(i64::from(MARKER_HALF_PX), i64::from(MARKER_MAX_HALF_PX));
        for (at, index) in [(overlay.start_m, START), (overlay.goal_m, GOAL)] {
            // A rim where the marker is large enough to show one.
            if half >= 4 {
                view.draw_marker(at, half + 1, INK);
            }
            view.draw_marker(at, half, index);
        }
    }
    PlanPicture {
        top,
        side,
        side_axis,
    }
}

/// What [`render_plan`] drew.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderedPlan {
    /// The two views.
    pub picture: PlanPicture,
    /// The map description the leaves were read with.
    pub info: MapInfo,
    /// Leaves streamed from the server.
    pub leaves: usize,
}

/// Fetches the map's description and the occupied leaves (free ones too if
/// `options.free_space` shows them) in the area of the picture, and draws the plan over them
/// with [`render_plan_views`].
///
/// # Errors
/// Any error of [`MapClient::info`] or [`MapClient::stream_leaves`].
pub async fn render_plan(
    client: &MapClient,
    overlay: &PlanOverlay,
    options: &RenderOptions,
) -> Result<RenderedPlan> {
    let info = client.info().await?;
    let bounds = view_bounds(overlay, info.bounds_world_m);
    let asked = RenderOptions {
        pixel_m: options.pixel_m.or_else(|| {
            Some(figure_pixel_m(
                bounds,
                overlay.side_axis(),
                info.resolution_m,
            ))
        }),
        ..*options
    };
    let pixel_m = pixel_size(bounds, info.resolution_m, &asked);
    // Only where the map has leaves: a box beyond the map's key range is refused.
    let area = info.bounds_world_m.and_then(|(lo, hi)| {
        let a: BoxM = (
            std::array::from_fn(|i| lo[i].max(bounds.0[i])),
            std::array::from_fn(|i| hi[i].min(bounds.1[i])),
        );
        (0..3).all(|i| a.0[i] <= a.1[i]).then_some(a)
    });
    let leaves = match area {
        Some(area) => {
            fetch_leaves(client, &info, area, pixel_m, options.free_space)
                .await?
                .0
        }
        None => Vec::new(),
    };
    let options = RenderOptions {
        pixel_m: Some(pixel_m),
        ..*options
    };
    let picture = render_plan_views(&leaves, overlay, info.bounds_world_m, &options);
    Ok(RenderedPlan {
        picture,
        info,
        leaves: leaves.len(),
    })
}

#[cfg(test)]
mod tests {
    use super::super::{
        encode_png, ramp_colour, CORRIDOR_RGB, GOAL_RGB, START_RGB, TRAJECTORY_RGB, UNKNOWN_RGB,
    };
    use super::*;

    fn occupied(min: [f64; 3], size: f64) -> Leaf {
        Leaf {
            min_world_m: min,
            size_m: size,
            depth: 16,
            logodds: 2.0,
            occupied: true,
        }
    }

    /// A 10 x 4 x 5 m room (the map's bounds; only the plan's area is drawn) at 1 m pixels,
    /// a 3 m pillar at x, y in [5, 6) x [2, 3), a corridor box each side of it (z 0..4) and
    /// a straight trajectory along y = 0.5, z = 1.5.
    fn picture() -> PlanPicture {
        let leaves = [
            occupied([5.0, 2.0, 0.0], 1.0),
            occupied([5.0, 2.0, 1.0], 1.0),
            occupied([5.0, 2.0, 2.0], 1.0),
        ];
        let overlay = PlanOverlay {
            corridor: vec![
                ([0.0, 0.0, 0.0], [5.0, 2.0, 4.0]),
                ([4.0, 0.0, 0.0], [10.0, 2.0, 4.0]),
            ],
            trajectory_m: vec![[0.5, 0.5, 1.5], [9.5, 0.5, 1.5]],
            start_m: [0.5, 0.5, 1.5],
            goal_m: [9.5, 0.5, 1.5],
        };
        let options = RenderOptions {
            pixel_m: Some(1.0),
            ..RenderOptions::default()
        };
        render_plan_views(
            &leaves,
            &overlay,
            Some(([0.0; 3], [10.0, 4.0, 5.0])),
            &options,
        )
    }

    /// The colour of the pixel holding world point `p` in `view`.
    fn at(view: &Image, p: [f64; 3]) -> Option<[u8; 3]> {
        let (c, r) = view.pixel_of(p)?;
        view.rgb(c, r)
    }

    #[test]
    fn views_share_a_scale_and_the_side_view_is_x_z() {
        let p = picture();
        // The corridor's 10 m (x) by 2 m (y) by 4 m (z), and a 2 m margin all round.
        assert_eq!((p.top.width, p.top.height), (14, 6));
        assert_eq!((p.side.width, p.side.height), (14, 8));
        assert_eq!((p.side_axis, p.top.axes, p.side.axes), (0, [0, 1], [0, 2]));
        assert_eq!(p.top.origin_world_m, [-2.0, -2.0]);
        assert_eq!(p.side.origin_world_m, [-2.0, -2.0]);
        // The pillar seen from above is its top (the ramp's high end); from the side, its
        // top voxel has the same colour; unknown above it.
        assert_eq!(at(&p.top, [5.5, 2.5, 0.0]), Some(ramp_colour(1.0)));
        assert_eq!(at(&p.side, [5.5, 0.0, 2.5]), Some(ramp_colour(1.0)));
        assert_eq!(at(&p.side, [5.5, 0.0, 4.5]), Some(UNKNOWN_RGB));
        assert_eq!(p.top.z_range_m, Some((0.5, 2.5)));
    }

    #[test]
    fn trajectory_boxes_and_markers_are_drawn() {
        let p = picture();
        for view in [&p.top, &p.side] {
            // Every pixel on the line between the markers is the trajectory's.
            for x in 3..7 {
                let x = f64::from(x) + 0.5;
                assert_eq!(at(view, [x, 0.5, 1.5]), Some(TRAJECTORY_RGB), "x = {x}");
            }
            assert_eq!(at(view, [0.5, 0.5, 1.5]), Some(START_RGB));
            assert_eq!(at(view, [9.5, 0.5, 1.5]), Some(GOAL_RGB));
        }
        // From above: the boxes meet at the pixel column x in [4, 5) (the first box's last,
        // the second's first); their y = 2 m edge is the row y in [1, 2); inside and beyond
        // them nothing is drawn.
        assert_eq!(at(&p.top, [4.5, 1.5, 0.0]), Some(CORRIDOR_RGB));
        assert_eq!(
            at(&p.top, [4.5, 0.5, 0.0]),
            Some(TRAJECTORY_RGB),
            "drawn last"
        );
        assert_eq!(at(&p.top, [6.5, 1.5, 0.0]), Some(CORRIDOR_RGB));
        assert_eq!(at(&p.top, [6.5, 2.5, 0.0]), Some(UNKNOWN_RGB));
        // From the side: z edges at rows z in [3, 4) and [0, 1); the inside is empty.
        assert_eq!(at(&p.side, [6.5, 0.0, 3.5]), Some(CORRIDOR_RGB));
        assert_eq!(at(&p.side, [6.5, 0.0, 0.5]), Some(CORRIDOR_RGB));
        assert_eq!(at(&p.side, [6.5, 0.0, 2.5]), Some(UNKNOWN_RGB));
    }

    #[test]
    fn side_by_side_places_both_views() {
        let p = picture();
        let image = p.side_by_side();
        assert_eq!((image.width, image.height), (14 + GAP_PX + 14, 8));
        for r in 0..p.top.height {
            for c in 0..p.top.width {
                assert_eq!(image.rgb(c, r), p.top.rgb(c, r));
            }
        }
        for r in 0..p.side.height {
            for c in 0..p.side.width {
                assert_eq!(image.rgb(p.side_column() + c, r), p.side.rgb(c, r));
            }
        }
        assert_eq!(image.rgb(14, 0), Some(UNKNOWN_RGB), "the gap");
        assert_eq!(image.rgb(0, 7), Some(UNKNOWN_RGB), "below the top view");
        let mut png = Vec::new();
        assert!(encode_png(&image, &mut png).is_ok());
        assert!(png.len() > 60);
    }

    #[test]
    fn the_figure_frames_both_views() {
        let p = picture();
        let fig = p.figure(&["A plan".into()]);
        assert_eq!(fig.panels.len(), 2);
        let (top, side) = (&fig.panels[0], &fig.panels[1]);
        assert_eq!((top.width, top.height), (p.top.width, p.top.height));
        assert_eq!((side.width, side.height), (p.side.width, p.side.height));
        assert_eq!(top.row, side.row, "top-aligned");
        assert!(side.column > top.column + top.width);
        // Both views are copied whole (grid dots only on unknown space).
        for (place, view) in [(top, &p.top), (side, &p.side)] {
            for r in 0..view.height {
                for c in 0..view.width {
                    let shown = view.rgb(c, r);
                    if shown != Some(UNKNOWN_RGB) {
                        assert_eq!(fig.image.rgb(place.column + c, place.row + r), shown);
                    }
                }
            }
        }
        // The figure finds world points where its top view shows them.
        assert_eq!(at(&fig.image, [9.5, 0.5, 1.5]), Some(GOAL_RGB));
        assert_eq!(at(&fig.image, [5.5, 2.5, 0.0]), Some(ramp_colour(1.0)));
    }

    #[test]
    fn a_failed_plan_shows_its_ends() {
        let overlay = PlanOverlay {
            corridor: vec![],
            trajectory_m: vec![],
            start_m: [0.0, 0.0, 0.0],
            goal_m: [0.0, 20.0, 1.0],
        };
        assert_eq!(overlay.side_axis(), 1);
        let p = render_plan_views(&[], &overlay, None, &RenderOptions::default());
        assert_eq!(p.side.axes, [1, 2]);
        assert_eq!(at(&p.top, [0.0, 0.0, 0.0]), Some(START_RGB));
        assert_eq!(at(&p.side, [0.0, 20.0, 1.0]), Some(GOAL_RGB));
    }

    #[test]
    fn odd_input_does_not_panic() {
        let overlay = PlanOverlay {
            corridor: vec![([f64::NAN; 3], [1.0; 3]), ([1e300; 3], [-1e300; 3])],
            trajectory_m: vec![[f64::INFINITY, 0.0, 0.0], [1e300, 0.0, 0.0], [-1e300; 3]],
            start_m: [f64::NAN; 3],
            goal_m: [0.0, 20.0, 1.0],
        };
        let p = render_plan_views(&[], &overlay, None, &RenderOptions::default());
        let max = RenderOptions::default().max_px;
        assert!(p.top.width <= max && p.side.height <= max);
        assert!(encode_png(&p.side_by_side(), Vec::new()).is_ok());
    }
}
