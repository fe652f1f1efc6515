//! `canopy render`: the map from above (or a slice) as a PNG: a figure with a title, axes
//! in metres, a legend and a scale bar, or (`--plain`) the bare picture.

use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context as _;
use canopy_client::render::{self, FreeSpace, RenderOptions};
use canopy_client::MapClient;

use crate::args::{finite_f64, positive_f64};
use crate::ms;

#[derive(Debug, clap::Args)]
#[command(allow_negative_numbers = true)]
pub(crate) struct RenderArgs {
    /// Where to write the picture (PNG).
    #[arg(long, value_name = "PATH")]
    pub(crate) out: PathBuf,
    /// Draw a horizontal slice at this height (metres) instead of the top view: occupied
    /// dark, free light grey (free space is always fetched for a slice).
    #[arg(long, value_name = "Z", value_parser = finite_f64, allow_hyphen_values = true)]
    pub(crate) slice_z: Option<f64>,
    /// Pixel edge, metres (default: for a figure, what makes the map's longest side about
    /// 1200 pixels; with --plain, the map resolution), enlarged to fit --max-px.
    #[arg(long, value_name = "M", value_parser = positive_f64)]
    pub(crate) pixel: Option<f64>,
    /// Write the bare picture, one pixel per pixel edge: no title, axes, legend or scale.
    #[arg(long)]
    pub(crate) plain: bool,
    /// Draw free space in light grey (top view).
    #[arg(long)]
    pub(crate) free: bool,
    /// Longest side of the picture, pixels.
    #[arg(long, value_name = "N", default_value_t = render::DEFAULT_MAX_PX, value_parser = clap::value_parser!(u32).range(1..=32768))]
    pub(crate) max_px: u32,
}

/// Draws the map, writes the PNG and prints what it shows.
pub(crate) async fn run(
    client: &MapClient,
    args: &RenderArgs,
    out: &mut impl Write,
) -> anyhow::Result<()> {
    let start = Instant::now();
    let pixel_m = match (args.pixel, args.plain) {
        (Some(p), _) => Some(p),
        (None, true) => None,
        (None, false) => {
            let info = client.info().await?;
            info.bounds_world_m
                .map(|b| render::figure_pixel_m(b, info.resolution_m))
        }
    };
    let options = RenderOptions {
        pixel_m,
        slice_z_m: args.slice_z,
        // A slice always shows free space.
        free_space: match args.free || args.slice_z.is_some() {
            false => FreeSpace::Hidden,
            true => FreeSpace::Shown,
        },
        max_px: args.max_px,
    };
    let rendered = render::render_map(client, &options).await?;
    let figure = (!args.plain).then(|| {
        let title = format!("Canopy map on {}", client.url());
        render::map_figure(&rendered, &options, &title).image
    });
    let mut png = Vec::new();
    render::encode_png(figure.as_ref().unwrap_or(&rendered.image), &mut png)
        .context("encoding the PNG")?;
    std::fs::write(&args.out, &png)
        .with_context(|| format!("{}: cannot write the picture", args.out.display()))?;
    let image = &rendered.image;
    let (w, h) = figure
        .as_ref()
        .map_or((image.width, image.height), |f| (f.width, f.height));
    writeln!(
        out,
        "wrote {} ({w} x {h} px, map at {:.3} m/px, {} bytes) from {} leaves in {:.0} ms",
        args.out.display(),
        image.pixel_m,
        png.len(),
        rendered.leaves,
        ms(start.elapsed())
    )?;
    match (args.slice_z, image.z_range_m) {
        (Some(z), _) => writeln!(out, "slice at z = {z} m")?,
        (None, Some((lo, hi))) => writeln!(
            out,
            "colour: height {lo:.2} m (purple) .. {hi:.2} m (yellow)"
        )?,
        (None, None) => writeln!(out, "no occupied voxels")?,
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{parse, Command};

    #[test]
    fn render_takes_its_options() {
        let cli = parse(&[
            "render",
            "--out",
            "m.png",
            "--slice-z",
            "-1.5",
            "--pixel",
            "0.2",
        ])
        .expect("parses");
        let Command::Render(args) = cli.command else {
            panic!("not render");
        };
        assert_eq!(args.out, PathBuf::from("m.png"));
        assert_eq!(args.slice_z, Some(-1.5));
        assert_eq!(args.pixel, Some(0.2));
        assert!(!args.free && !args.plain);
        assert_eq!(args.max_px, render::DEFAULT_MAX_PX);
        assert!(parse(&["render", "--out", "m.png", "--pixel", "0"]).is_err());
        assert!(parse(&["render"]).is_err());
    }
}
