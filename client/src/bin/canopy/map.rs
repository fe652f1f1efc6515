//! The commands on the whole map: `canopy info`, `export`, `import` and `reset`.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context as _;
use canopy_client::map_client::SnapshotLease;
use canopy_client::{MapClient, MapFormat, MapInfo};

use crate::args::finite_f64;

/// The format named by a map file's extension, or an error naming the path.
pub(crate) fn format_of(path: &Path) -> anyhow::Result<MapFormat> {
    MapFormat::from_path(path).with_context(|| {
        format!(
            "{}: cannot tell the map format: the name must end in .bt, .ot or .cmap",
            path.display()
        )
    })
}

/// Prints the map's description.
pub(crate) async fn info(client: &MapClient, out: &mut impl Write) -> anyhow::Result<()> {
    let info = client.info().await?;
    print_info(out, client.url(), &info)?;
    Ok(())
}

/// `canopy export`'s arguments.
#[derive(Debug, clap::Args)]
pub(crate) struct ExportArgs {
    /// Where to write the map: a path ending in .bt, .ot or .cmap.
    #[arg(long, value_name = "PATH")]
    pub(crate) out: PathBuf,
    /// Write only OctoMap's 16-level cube around this point (world metres), shifted near
    /// the origin by a whole number of voxels (printed, and in the file's comment line):
    /// a .bt or .ot file of a map of any size.
    #[arg(long, value_name = "X,Y,Z", value_parser = point, allow_hyphen_values = true)]
    pub(crate) window_centre: Option<[f64; 3]>,
}

/// A point written `X,Y,Z` (finite numbers).
fn point(s: &str) -> Result<[f64; 3], String> {
    let parts: Vec<&str> = s.split(',').collect();
    let [x, y, z] = parts[..] else {
        return Err(format!(
            "{s:?} is not X,Y,Z (three numbers, comma-separated)"
        ));
    };
    Ok([
        finite_f64(x.trim())?,
        finite_f64(y.trim())?,
        finite_f64(z.trim())?,
    ])
}

/// Downloads the map, or the window around `--window-centre`, into `--out` (format from
/// its extension); for a window, prints its shift and the voxels it left out.
pub(crate) async fn export(
    client: &MapClient,
    args: &ExportArgs,
    out: &mut impl Write,
) -> anyhow::Result<()> {
    let path = args.out.as_path();
    let format = format_of(path)?;
    let (bytes, window) = match args.window_centre {
        Some(centre) => {
            let w = client.export_window(format, centre).await?;
            (
                w.bytes,
                Some((w.shift_voxels, w.shift_m, w.left_out_voxels)),
            )
        }
        None => (client.export(format).await?, None),
    };
    std::fs::write(path, &bytes)
        .with_context(|| format!("{}: cannot write the map", path.display()))?;
    let v3 = |v: [f64; 3]| format!("[{}, {}, {}]", v[0], v[1], v[2]);
    writeln!(
        out,
        "wrote {} ({} bytes, {format})",
        path.display(),
        bytes.len()
    )?;
    if let Some(([x, y, z], shift_m, left_out)) = window {
        writeln!(
            out,
            "window shift     [{x}, {y}, {z}] voxels = {} m (window point = map point + shift)",
            v3(shift_m)
        )?;
        writeln!(
            out,
            "left out         {left_out} known voxels outside the window"
        )?;
    }
    Ok(())
}

/// Replaces the map with the file at `path` (format from its extension).
pub(crate) async fn import(
    client: &MapClient,
    path: &Path,
    out: &mut impl Write,
) -> anyhow::Result<()> {
    let format = format_of(path)?;
    let bytes =
        std::fs::read(path).with_context(|| format!("{}: cannot read the map", path.display()))?;
    let info = client.import(format, &bytes).await?;
    writeln!(out, "imported {} ({} bytes)", path.display(), bytes.len())?;
    print_info(out, client.url(), &info)?;
    Ok(())
}

/// Empties the map, with a new resolution if given.
pub(crate) async fn reset(
    client: &MapClient,
    resolution: Option<f64>,
    out: &mut impl Write,
) -> anyhow::Result<()> {
    let info = client.reset(resolution).await?;
    writeln!(out, "map reset: resolution {} m", info.resolution_m)?;
    Ok(())
}

fn print_info(out: &mut impl Write, url: &str, info: &MapInfo) -> std::io::Result<()> {
    let v3 = |v: [f64; 3]| format!("[{}, {}, {}]", v[0], v[1], v[2]);
    writeln!(out, "server           {url}")?;
    writeln!(out, "resolution_m     {}", info.resolution_m)?;
    writeln!(out, "tree_depth       {}", info.tree_depth)?;
    match info.bounds_world_m {
        Some((lo, hi)) => writeln!(out, "bounds_world_m   {} .. {}", v3(lo), v3(hi))?,
        None => writeln!(out, "bounds_world_m   (empty map)")?,
    }
    writeln!(out, "nodes            {}", info.nodes)?;
    writeln!(out, "leaves           {}", info.leaves)?;
    writeln!(out, "occupied_leaves  {}", info.occupied_leaves)?;
    writeln!(out, "memory_bytes     {}", info.memory_bytes)?;
    writeln!(out, "frames_ingested  {}", info.frames_ingested)?;
    writeln!(out, "map_version      {}", info.map_version)?;
    if let Some(r) = &info.replication {
        writeln!(out, "replica_of       {} (stream {})", r.map, r.stream)?;
        writeln!(out, "log_last_sequence {}", r.log_last_sequence)?;
        writeln!(out, "lag              {}", r.lag)?;
        let lease = match r.snapshot_lease {
            SnapshotLease::Held => "held (this replica writes the snapshots)",
            SnapshotLease::NotHeld => "not held",
        };
        writeln!(out, "snapshot_lease   {lease}")?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{parse, Command};

    #[test]
    fn export_import_reset() {
        let cli = parse(&["export", "--out", "map.ot"]).expect("parses");
        assert!(matches!(&cli.command,
            Command::Export(a) if a.out == Path::new("map.ot") && a.window_centre.is_none()));
        assert!(parse(&["export"]).is_err());
        let cli = parse(&[
            "export",
            "--out",
            "w.bt",
            "--window-centre",
            "-5000.5, 2,0.25",
        ])
        .expect("parses");
        assert!(matches!(&cli.command,
            Command::Export(a) if a.window_centre == Some([-5000.5, 2.0, 0.25])));
        for bad in ["1,2", "1,2,3,4", "1,nan,3", "1,x,3", "1,inf,3"] {
            let e = parse(&["export", "--out", "w.ot", "--window-centre", bad]);
            assert!(e.is_err(), "--window-centre {bad} was accepted");
        }
        let cli = parse(&["import", "map.bt"]).expect("parses");
        assert!(matches!(&cli.command, Command::Import { path } if path == Path::new("map.bt")));
        let cli = parse(&["reset"]).expect("parses");
        assert!(matches!(cli.command, Command::Reset { resolution: None }));
        let cli = parse(&["reset", "--resolution", "0.05"]).expect("parses");
        assert!(matches!(cli.command, Command::Reset { resolution: Some(r) } if r == 0.05));
        assert!(parse(&["reset", "--resolution", "0"]).is_err());
    }

    #[test]
    fn info_shows_the_replica_only_for_a_replica() {
        let mut info = MapInfo {
            resolution_m: 0.1,
            tree_depth: 16,
            bounds_world_m: None,
            nodes: 1,
            leaves: 1,
            occupied_leaves: 0,
            memory_bytes: 64,
            frames_ingested: 3,
            map_version: 17,
            replication: None,
            statistics_map_version: 17,
        };
        let mut text = Vec::new();
        print_info(&mut text, "http://a:1", &info).expect("prints");
        let text = String::from_utf8(text).expect("utf-8");
        assert!(text.contains("map_version      17\n"), "{text}");
        assert!(
            !text.contains("replica_of") && !text.contains("lag"),
            "{text}"
        );

        info.replication = Some(canopy_client::map_client::Replication {
            map: "yard".into(),
            stream: "CANOPY_yard".into(),
            log_last_sequence: 20,
            lag: 3,
            snapshot_lease: SnapshotLease::NotHeld,
        });
        let mut text = Vec::new();
        print_info(&mut text, "http://a:1", &info).expect("prints");
        let text = String::from_utf8(text).expect("utf-8");
        let tail: Vec<&str> = text
            .lines()
            .skip_while(|l| !l.starts_with("map_version"))
            .collect();
        assert_eq!(
            tail,
            [
                "map_version      17",
                "replica_of       yard (stream CANOPY_yard)",
                "log_last_sequence 20",
                "lag              3",
                "snapshot_lease   not held",
            ]
        );
    }

    #[test]
    fn format_from_extension() {
        assert_eq!(format_of(Path::new("out/map.bt")).ok(), Some(MapFormat::Bt));
        assert_eq!(format_of(Path::new("MAP.OT")).ok(), Some(MapFormat::Ot));
        assert_eq!(format_of(Path::new("m.cmap")).ok(), Some(MapFormat::Native));
        let err = format_of(Path::new("map.png")).expect_err("not a map format");
        assert!(err.to_string().contains("map.png"), "{err}");
        assert!(format_of(Path::new("map")).is_err());
    }
}
