//! Pictures of a map on a server: the pixel edge and the tree depth to stream its leaves at,
//! and [`render_map`], which fetches them and draws the top view.

use super::figure::{compose, Figure, Panel};
use super::{render_top_view, FreeSpace, Image, RenderOptions};
use crate::map_client::Result;
use crate::{Leaf, LeafFilter, LeafStates, MapClient, MapInfo};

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

/// Longest side, pixels, of the view in a figure of a map when no pixel edge is asked for
/// ([`figure_pixel_m`]).
pub const FIGURE_VIEW_PX: u32 = 1200;

/// The pixel edge, metres, for pixels of at least `ideal_m`: the resolution divided by the
/// largest whole number that keeps the pixel at least `ideal_m` (so that each voxel is a
/// square of whole pixels), or `ideal_m` itself where that is coarser than the resolution.
/// A value that is not finite and positive stands for the resolution.
#[must_use]
pub fn fit_pixel_m(ideal_m: f64, resolution_m: f64) -> f64 {
    let res = if resolution_m.is_finite() && resolution_m > 0.0 {
        resolution_m
    } else {
        0.1
    };
    if !(ideal_m.is_finite() && ideal_m > 0.0) {
        return res;
    }
    if ideal_m >= res {
        return ideal_m;
    }
    let k = (res / ideal_m + 1e-9).floor().max(1.0);
    res / k
}

/// The pixel edge, metres, that makes the longest side of a picture of `bounds` (x and y)
/// about [`FIGURE_VIEW_PX`] pixels; see [`fit_pixel_m`].
#[must_use]
pub fn figure_pixel_m(bounds: ([f64; 3], [f64; 3]), resolution_m: f64) -> f64 {
    let (lo, hi) = bounds;
    let longest = (hi[0] - lo[0]).max(hi[1] - lo[1]);
    fit_pixel_m(longest / f64::from(FIGURE_VIEW_PX), resolution_m)
}

/// A [`Figure`] of what [`render_map`] drew with `options`: `title` (one line, large),
/// then a line with the map's resolution, version, occupied leaves and the pixel edge, the
/// view with axes in metres, a legend and a scale bar.
#[must_use]
pub fn map_figure(rendered: &RenderedMap, options: &RenderOptions, title: &str) -> Figure {
    let info = &rendered.info;
    let what = match options.slice_z_m {
        Some(z) => format!("Slice at z = {z} m"),
        None => "Top view, x-y: the highest occupied voxel".to_owned(),
    };
    let lines = [
        title.to_owned(),
        format!(
            "{} m voxels, map version {}, {} occupied leaves; {:.3} m per pixel",
            info.resolution_m, info.map_version, info.occupied_leaves, rendered.image.pixel_m
        ),
    ];
    let panel = Panel {
        view: &rendered.image,
        caption: &what,
    };
    compose(&lines, &[panel])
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
/// depth chosen by [`coarsest_depth_for`]; free leaves only if `options.free_space` shows
/// them; for a slice, only a thin layer around the slice height) and draws them with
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
        fetch_leaves(client, &info, (lo, hi), pixel_m, options.free_space).await?;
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

/// The occupied (and, if `free_space` shows them, free) leaves overlapping `area`, streamed
/// at the depth [`coarsest_depth_for`] gives for `pixel_m` pictures of the map `info`
/// describes; and that depth.
pub(super) async fn fetch_leaves(
    client: &MapClient,
    info: &MapInfo,
    area: ([f64; 3], [f64; 3]),
    pixel_m: f64,
    free_space: FreeSpace,
) -> Result<(Vec<Leaf>, Option<u32>)> {
    let coarsest_depth = coarsest_depth_for(pixel_m, info.resolution_m, info.tree_depth);
    let filter = LeafFilter {
        states: match free_space {
            FreeSpace::Hidden => LeafStates::Occupied,
            FreeSpace::Shown => LeafStates::All,
        },
        coarsest_depth,
    };
    let leaves = client.stream_leaves(area, filter).await?;
    Ok((leaves, coarsest_depth))
}

#[cfg(test)]
mod tests {
    use super::*;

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
    fn figure_pixels_fit_whole_voxels() {
        // Finer than a voxel: the resolution over a whole number, never finer than asked.
        assert!((fit_pixel_m(0.013, 0.1) - 0.1 / 7.0).abs() < 1e-15);
        assert!((fit_pixel_m(0.05, 0.1) - 0.05).abs() < 1e-15);
        assert!((fit_pixel_m(0.1, 0.1) - 0.1).abs() < 1e-15);
        // Coarser: as asked.
        assert!((fit_pixel_m(0.175, 0.1) - 0.175).abs() < 1e-15);
        assert!((fit_pixel_m(f64::NAN, 0.2) - 0.2).abs() < 1e-15);
        assert!((fit_pixel_m(0.01, 0.0) - 0.01).abs() < 1e-15);
        // The VLP-16 map's bounds: its 209.5 m long side is 1200 pixels.
        let bounds = ([-43.8, -102.2, -3.6], [104.9, 107.3, 12.2]);
        let p = figure_pixel_m(bounds, 0.1);
        assert!((209.5 / p - f64::from(FIGURE_VIEW_PX)).abs() < 1e-9);
        // A 12 m room at 0.05 m voxels: 0.01 m pixels (5 per voxel), at most 1200 of them.
        let p = figure_pixel_m(([0.0; 3], [12.0, 8.0, 3.0]), 0.05);
        assert!((p - 0.01).abs() < 1e-15 && 12.0 / p <= 1200.0 + 1e-9);
    }
}
