//! `canopy render`: the map from above (or a slice) as a PNG.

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
    /// Pixel edge, metres (default: the map resolution, enlarged to fit --max-px).
    #[arg(long, value_name = "M", value_parser = positive_f64)]
    pub(crate) pixel: Option<f64>,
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
    let options = RenderOptions {
        pixel_m: args.pixel,
        slice_z_m: args.slice_z,
        // A slice always shows free space.
        free_space: match args.free || args.slice_z.is_some() {
            false => FreeSpace::Hidden,
            true => FreeSpace::Shown,
        },
        max_px: args.max_px,
    };
    let start = Instant::now();
    let rendered = render::render_map(client, &options).await?;
    let mut png = Vec::new();
    render::encode_png(&rendered.image, &mut png).context("encoding the PNG")?;
    std::fs::write(&args.out, &png)
        .with_context(|| format!("{}: cannot write the picture", args.out.display()))?;
    let image = &rendered.image;
    writeln!(
        out,
        "wrote {} ({} x {} px at {:.3} m/px, {} bytes) from {} leaves in {:.0} ms",
        args.out.display(),
        image.width,
        image.height,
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
        assert!(!args.free);
        assert_eq!(args.max_px, render::DEFAULT_MAX_PX);
        assert!(parse(&["render", "--out", "m.png", "--pixel", "0"]).is_err());
        assert!(parse(&["render"]).is_err());
    }
}
