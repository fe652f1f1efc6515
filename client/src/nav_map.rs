//! ROS `map_server` / nav2 map files: a 2-D [`OccupancyGrid`] as a binary PGM image and the
//! YAML file that describes it, in the format nav2's `map_server` loads and its
//! `map_saver` writes in `trinary` mode.
//!
//! - The image is a binary PGM (`P5`, 8-bit, maxval 255), one pixel per cell, its top row
//!   the grid's highest row (largest y): occupied cells [`PGM_OCCUPIED`] (0, black), free
//!   [`PGM_FREE`] (254), unknown [`PGM_UNKNOWN`] (205, grey), as `map_saver` writes them.
//! - The YAML gives `image` (the PGM's file name, relative to the YAML's folder),
//!   `resolution` (metres per cell), `origin: [x, y, 0.0]` (the lower-left corner of the
//!   bottom-left pixel, no yaw), `negate: 0`, `occupied_thresh`, `free_thresh` and
//!   `mode: trinary`.
//!
//! A loader computes each pixel's occupancy `p = (255 - value) / 255` and, in `trinary`
//! mode, makes a cell occupied where `p > occupied_thresh`, free where `p < free_thresh`,
//! else unknown. [`OCCUPIED_THRESH`] is nav2's default, 0.65. [`FREE_THRESH`] is 0.196, the
//! value of ROS 1's `map_saver`, not nav2's default of 0.25: the grey 205 has
//! `p = 50 / 255 = 0.19608`, which 0.25 would load as free, turning every unknown cell
//! into free space for the planner; with 0.196 it loads as unknown, and the pair loads back
//! to exactly the grid written.

use std::io::{self, Write};
use std::path::{Path, PathBuf};

use crate::map_client::{OccupancyGrid, GRID_FREE, GRID_OCCUPIED};

/// The pixel of an occupied cell.
pub const PGM_OCCUPIED: u8 = 0;
/// The pixel of a free cell.
pub const PGM_FREE: u8 = 254;
/// The pixel of an unknown cell.
pub const PGM_UNKNOWN: u8 = 205;
/// The YAML's `occupied_thresh` (nav2's default).
pub const OCCUPIED_THRESH: f64 = 0.65;
/// The YAML's `free_thresh` (ROS 1 `map_saver`'s; see the [module docs](self) for why not
/// nav2's 0.25).
pub const FREE_THRESH: f64 = 0.196;

/// Why a map pair could not be written.
#[non_exhaustive]
#[derive(Debug, thiserror::Error)]
pub enum NavMapError {
    /// The grid has no cells (an empty map): there is no image to write.
    #[error("the grid is empty (the map holds nothing known): no image to write")]
    Empty,
    /// The YAML path has no file name to derive the image's from.
    #[error("{}: not a file name for the map's YAML", .0.display())]
    BadPath(PathBuf),
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: io::Error,
    },
}

/// The pixel of a cell value (-1, 0 or 100; anything else as unknown).
#[must_use]
pub fn pixel(cell: i8) -> u8 {
    match cell {
        GRID_OCCUPIED => PGM_OCCUPIED,
        GRID_FREE => PGM_FREE,
        _ => PGM_UNKNOWN,
    }
}

/// Writes `grid` as a binary PGM, top row first (the grid's highest y).
///
/// # Errors
/// `InvalidInput` when the grid does not hold `width * height` cells; the writer's.
pub fn write_pgm(grid: &OccupancyGrid, mut w: impl Write) -> io::Result<()> {
    if grid.width.checked_mul(grid.height) != Some(grid.cells.len()) {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!(
                "{} cells for a grid of {} by {}",
                grid.cells.len(),
                grid.width,
                grid.height
            ),
        ));
    }
    write!(w, "P5\n{} {}\n255\n", grid.width, grid.height)?;
    if grid.width == 0 {
        return Ok(());
    }
    for cells in grid.cells.chunks(grid.width).rev() {
        let row: Vec<u8> = cells.iter().map(|&c| pixel(c)).collect();
        w.write_all(&row)?;
    }
    Ok(())
}

/// The YAML describing `grid`'s image, the file `image` beside it.
#[must_use]
pub fn map_yaml(grid: &OccupancyGrid, image: &str) -> String {
    // A JSON string is a YAML double-quoted scalar: any file name is quoted safely.
    let image = serde_json::Value::from(image).to_string();
    format!(
        "image: {image}\nmode: trinary\nresolution: {:?}\norigin: [{:?}, {:?}, 0.0]\n\
         negate: 0\noccupied_thresh: {OCCUPIED_THRESH:?}\nfree_thresh: {FREE_THRESH:?}\n",
        grid.resolution_m, grid.origin_m[0], grid.origin_m[1]
    )
}

/// Writes the pair: the YAML at `yaml_path` and the image beside it, named after it with
/// the extension `.pgm` (`map.yaml` gives `map.pgm`). Returns the image's path.
///
/// # Errors
/// [`NavMapError::Empty`] for a grid without cells, [`NavMapError::BadPath`] for a path
/// without a file name, [`NavMapError::Io`] naming the file.
pub fn save(grid: &OccupancyGrid, yaml_path: &Path) -> Result<PathBuf, NavMapError> {
    if grid.cells.is_empty() {
        return Err(NavMapError::Empty);
    }
    let Some(stem) = yaml_path.file_stem().filter(|s| !s.is_empty()) else {
        return Err(NavMapError::BadPath(yaml_path.to_owned()));
    };
    let mut name = stem.to_owned();
    name.push(".pgm");
    let pgm = yaml_path.with_file_name(&name);
    let io_err = |path: &Path| {
        let path = path.to_owned();
        move |source| NavMapError::Io { path, source }
    };
    let file = std::fs::File::create(&pgm).map_err(io_err(&pgm))?;
    let mut w = io::BufWriter::new(file);
    write_pgm(grid, &mut w)
        .and_then(|()| w.flush())
        .map_err(io_err(&pgm))?;
    let yaml = map_yaml(grid, &name.to_string_lossy());
    std::fs::write(yaml_path, yaml).map_err(io_err(yaml_path))?;
    Ok(pgm)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;
    use crate::map_client::GRID_UNKNOWN;

    fn grid() -> OccupancyGrid {
        OccupancyGrid {
            width: 3,
            height: 2,
            resolution_m: 0.1,
            origin_m: [-1.5, 2.0],
            cells: vec![
                GRID_OCCUPIED,
                GRID_FREE,
                GRID_UNKNOWN,
                GRID_FREE,
                GRID_FREE,
                GRID_OCCUPIED,
            ],
        }
    }

    /// The top image row is the grid's last row; each pixel loads back, by the loader's
    /// trinary rule with these thresholds, to its cell.
    #[test]
    fn the_image_is_top_row_first_and_loads_back_to_the_grid() {
        let g = grid();
        let mut b = Vec::new();
        write_pgm(&g, &mut b).unwrap();
        let header = b"P5\n3 2\n255\n";
        assert_eq!(&b[..header.len()], header);
        let pixels = &b[header.len()..];
        assert_eq!(pixels, [254, 254, 0, 0, 254, 205]);
        let load = |v: u8| {
            let p = (255.0 - f64::from(v)) / 255.0;
            if p > OCCUPIED_THRESH {
                GRID_OCCUPIED
            } else if p < FREE_THRESH {
                GRID_FREE
            } else {
                GRID_UNKNOWN
            }
        };
        for y in 0..2 {
            for x in 0..3 {
                assert_eq!(
                    load(pixels[(1 - y) * 3 + x]),
                    g.cells[y * 3 + x],
                    "({x}, {y})"
                );
            }
        }
        // nav2's default free_thresh would load the unknown grey as free.
        assert!((255.0 - f64::from(PGM_UNKNOWN)) / 255.0 < 0.25);
    }

    #[test]
    fn the_yaml_names_the_image_and_the_origin() {
        let y = map_yaml(&grid(), "my \"map\".pgm");
        assert!(y.contains("image: \"my \\\"map\\\".pgm\"\n"), "{y}");
        assert!(y.contains("origin: [-1.5, 2.0, 0.0]\n"), "{y}");
        assert!(
            y.contains("resolution: 0.1\n") && y.contains("mode: trinary\n"),
            "{y}"
        );
    }

    #[test]
    fn an_empty_grid_or_a_bad_path_is_refused() {
        let mut g = grid();
        let dir = tempfile::tempdir().unwrap();
        assert!(matches!(
            save(&g, &dir.path().join("..")),
            Err(NavMapError::BadPath(_))
        ));
        g.cells.clear();
        assert!(matches!(
            save(&g, &dir.path().join("m.yaml")),
            Err(NavMapError::Empty)
        ));
    }
}
