//! Pictures of a map from above, drawn from the leaves that `StreamLeaves` returns
//! ([`crate::MapClient::stream_leaves`]); no map engine is involved.
//!
//! - **Top view** (the default): every pixel shows the highest occupied leaf above it,
//!   coloured by height on a viridis-like ramp (dark purple low, yellow high) from the
//!   lowest to the highest occupied leaf centre (2nd to 98th percentile, clamped beyond);
//!   free space, if asked for, is light grey where no occupied leaf is; unknown space is
//!   white.
//! - **Slice** ([`RenderOptions::slice_z_m`]): only the leaves whose z-extent holds the
//!   slice height; occupied dark, free light grey, unknown white.
//!
//! North (+y) is up and east (+x) is right. [`render_side_view`] draws the same leaves seen
//! from the side (x or y to the right, z up), and [`plan`] draws a planned corridor and
//! trajectory over both views. [`encode_png`] writes the picture as an 8-bit palette PNG.
//!
//! [`figure`] frames views for people: a title, axes in metres, a legend for the colours
//! and a scale bar, with text in a small built-in bitmap [`font`] ([`map_figure`],
//! [`plan::PlanPicture::figure`]).
//!
//! The parts: [`Image`] and its drawing primitives (`image`), the colours (`palette`), the
//! views (`view`), pictures of a map on a server ([`render_map`], `map`), PNG output
//! (`encode`), plans ([`plan`]) and figures ([`figure`], [`font`]).
//!
//! ```
//! use canopy_client::render::{encode_png, render_top_view, RenderOptions};
//! use canopy_client::Leaf;
//!
//! let leaf = Leaf {
//!     min_world_m: [0.0, 0.0, 0.0],
//!     size_m: 1.0,
//!     depth: 16,
//!     logodds: 1.0,
//!     occupied: true,
//! };
//! let image = render_top_view(&[leaf], ([0.0; 3], [2.0, 1.0, 1.0]), &RenderOptions::default());
//! assert_eq!((image.width, image.height), (2, 1));
//! let mut png = Vec::new();
//! encode_png(&image, &mut png)?;
//! assert!(png.starts_with(b"\x89PNG\r\n\x1a\n"));
//! # Ok::<(), std::io::Error>(())
//! ```

pub mod figure;
pub mod font;
pub mod plan;

mod encode;
mod image;
mod map;
mod palette;
mod view;

pub use encode::encode_png;
pub use image::Image;
pub use map::{
    coarsest_depth_for, figure_pixel_m, fit_pixel_m, map_figure, pixel_size, render_map,
    RenderedMap, FIGURE_VIEW_PX,
};
pub use palette::{
    ramp_colour, CORRIDOR_RGB, FREE_RGB, GOAL_RGB, GRID_RGB, INK_RGB, RAMP_HIGH_QUANTILE,
    RAMP_LOW_QUANTILE, SLICE_OCCUPIED_RGB, START_RGB, TRAJECTORY_RGB, UNKNOWN_RGB,
};
pub use view::{render_side_view, render_top_view};

/// Longest image side, pixels, by default.
pub const DEFAULT_MAX_PX: u32 = 4096;

/// Whether a picture shows free space. Occupied leaves are always drawn and unknown space is
/// white either way.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum FreeSpace {
    /// Free leaves are not drawn (nor fetched by [`render_map`]): free space looks unknown.
    /// The default.
    #[default]
    Hidden,
    /// Free leaves are drawn light grey where no occupied leaf is.
    Shown,
}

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
    /// Whether free leaves are drawn (light grey) or ignored. Default [`FreeSpace::Hidden`].
    pub free_space: FreeSpace,
    /// Longest side of the image, pixels (at least 1; default [`DEFAULT_MAX_PX`]).
    pub max_px: u32,
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions {
            pixel_m: None,
            slice_z_m: None,
            free_space: FreeSpace::Hidden,
            max_px: DEFAULT_MAX_PX,
        }
    }
}
