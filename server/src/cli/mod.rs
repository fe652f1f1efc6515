//! The commands of `canopy-server`, one module each.

mod build_map;
mod serve;

use anyhow::{bail, Result};
use canopy_server::map::NATIVE_EXTENSION;
use clap::{Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(name = "canopy-server", version, about = "Canopy mapping server")]
pub(crate) struct Cli {
    #[command(subcommand)]
    command: Command,
}

// Parsed once at start: the size of the `Serve` variant does not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand, Debug)]
enum Command {
    /// Build a map offline from a recording, like OctoMap's graph2tree.
    BuildMap(build_map::Args),
    /// Serve one shared map over gRPC (canopy.v1.MapService, canopy.v1.PlannerService, health,
    /// reflection).
    Serve(serve::Args),
}

impl Cli {
    /// Runs the command given.
    pub(crate) fn run(self) -> Result<()> {
        match self.command {
            Command::BuildMap(args) => build_map::run(args),
            Command::Serve(args) => serve::run(args),
        }
    }
}

/// A map file's format.
#[derive(Clone, Copy, Debug)]
enum Format {
    Ot,
    Bt,
    /// Canopy's native map file.
    Native,
}

/// The format `path`'s extension names.
fn format_of(path: &std::path::Path) -> Result<Format> {
    match path.extension().and_then(|e| e.to_str()) {
        Some("ot") => Ok(Format::Ot),
        Some("bt") => Ok(Format::Bt),
        Some(NATIVE_EXTENSION) => Ok(Format::Native),
        _ => bail!(
            "--output {}: extension must be .ot, .bt or .{NATIVE_EXTENSION}",
            path.display()
        ),
    }
}
