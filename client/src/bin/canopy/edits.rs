//! octomap_server's services: `canopy clear-box` and `canopy project`.

use std::io::Write;
use std::path::PathBuf;

use anyhow::Context as _;
use canopy_client::map_client::ClearTo;
use canopy_client::{nav_map, MapClient};

use crate::args::finite_f64;

/// `canopy clear-box`'s arguments.
#[derive(Debug, clap::Args)]
pub(crate) struct ClearBoxArgs {
    /// The box's min corner X Y Z, metres (world frame).
    #[arg(long, num_args = 3, value_names = ["X", "Y", "Z"], required = true, value_parser = finite_f64, allow_hyphen_values = true)]
    pub(crate) min: Vec<f64>,
    /// The box's max corner X Y Z, metres.
    #[arg(long, num_args = 3, value_names = ["X", "Y", "Z"], required = true, value_parser = finite_f64, allow_hyphen_values = true)]
    pub(crate) max: Vec<f64>,
    /// What the box's voxels become: free (known, even where unknown before) or unknown.
    #[arg(long, value_name = "free|unknown", default_value = "free")]
    pub(crate) to: ClearTo,
}

/// `canopy project`'s arguments.
#[derive(Debug, clap::Args)]
pub(crate) struct ProjectArgs {
    /// The height band's bottom, metres.
    #[arg(long, value_name = "Z", value_parser = finite_f64, allow_hyphen_values = true)]
    pub(crate) min_z: f64,
    /// The height band's top, metres.
    #[arg(long, value_name = "Z", value_parser = finite_f64, allow_hyphen_values = true)]
    pub(crate) max_z: f64,
    /// The map's YAML (e.g. map.yaml); the PGM image is written beside it (map.pgm).
    #[arg(long, value_name = "PATH")]
    pub(crate) out: PathBuf,
}

/// `[x, y, z]` from the three values clap collected.
fn point(v: &[f64], what: &str) -> anyhow::Result<[f64; 3]> {
    match v {
        [x, y, z] => Ok([*x, *y, *z]),
        _ => anyhow::bail!("--{what} takes three numbers X Y Z"),
    }
}

/// Clears the box; prints the voxels cleared and the map version after it.
pub(crate) async fn clear_box(
    client: &MapClient,
    args: &ClearBoxArgs,
    out: &mut impl Write,
) -> anyhow::Result<()> {
    let (min, max) = (point(&args.min, "min")?, point(&args.max, "max")?);
    let cleared = client.clear_box(min, max, args.to).await?;
    writeln!(
        out,
        "cleared {} voxels to {} (map version {})",
        cleared.value, args.to, cleared.map_version
    )?;
    Ok(())
}

/// Projects the band and writes the map_server pair; prints what it wrote.
pub(crate) async fn project(
    client: &MapClient,
    args: &ProjectArgs,
    out: &mut impl Write,
) -> anyhow::Result<()> {
    let grid = client.project(args.min_z, args.max_z).await?;
    let pgm = nav_map::save(&grid.value, &args.out)
        .with_context(|| format!("--out {}", args.out.display()))?;
    let g = &grid.value;
    writeln!(
        out,
        "{} x {} cells of {} m, origin ({}, {}) (map version {}): wrote {} and {}",
        g.width,
        g.height,
        g.resolution_m,
        g.origin_m[0],
        g.origin_m[1],
        grid.map_version,
        args.out.display(),
        pgm.display()
    )?;
    Ok(())
}
