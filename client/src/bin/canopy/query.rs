//! `canopy query box|point`: the state of a box, or of the voxel holding a point.

use std::io::Write;

use canopy_client::MapClient;
use clap::Subcommand;

use crate::args::finite_f64;

// Coordinates take `allow_hyphen_values` as well as the command's `allow_negative_numbers`:
// clap's negative-number test does not know exponents (`-1e-3`).
#[derive(Debug, PartialEq, Subcommand)]
pub(crate) enum Query {
    /// Print `occupied`, `free` or `unknown` for the box [X0 Y0 Z0] - [X1 Y1 Z1] (metres).
    #[command(allow_negative_numbers = true)]
    Box {
        /// Min corner x, metres.
        #[arg(value_name = "X0", value_parser = finite_f64, allow_hyphen_values = true)]
        x0: f64,
        /// Min corner y, metres.
        #[arg(value_name = "Y0", value_parser = finite_f64, allow_hyphen_values = true)]
        y0: f64,
        /// Min corner z, metres.
        #[arg(value_name = "Z0", value_parser = finite_f64, allow_hyphen_values = true)]
        z0: f64,
        /// Max corner x, metres.
        #[arg(value_name = "X1", value_parser = finite_f64, allow_hyphen_values = true)]
        x1: f64,
        /// Max corner y, metres.
        #[arg(value_name = "Y1", value_parser = finite_f64, allow_hyphen_values = true)]
        y1: f64,
        /// Max corner z, metres.
        #[arg(value_name = "Z1", value_parser = finite_f64, allow_hyphen_values = true)]
        z1: f64,
    },
    /// Print the state and log-odds of the voxel holding the point X Y Z (metres), as
    /// `<state> logodds=<value>`.
    #[command(allow_negative_numbers = true)]
    Point {
        /// x, metres.
        #[arg(value_name = "X", value_parser = finite_f64, allow_hyphen_values = true)]
        x: f64,
        /// y, metres.
        #[arg(value_name = "Y", value_parser = finite_f64, allow_hyphen_values = true)]
        y: f64,
        /// z, metres.
        #[arg(value_name = "Z", value_parser = finite_f64, allow_hyphen_values = true)]
        z: f64,
    },
}

/// Asks the map and prints the answer.
pub(crate) async fn run(
    client: &MapClient,
    query: Query,
    out: &mut impl Write,
) -> anyhow::Result<()> {
    match query {
        Query::Box {
            x0,
            y0,
            z0,
            x1,
            y1,
            z1,
        } => {
            let state = client.query_box([x0, y0, z0], [x1, y1, z1]).await?;
            writeln!(out, "{state}")?;
        }
        Query::Point { x, y, z } => {
            let voxel = client.query_point([x, y, z]).await?;
            writeln!(out, "{} logodds={}", voxel.state, voxel.logodds)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{parse, Command};
    use canopy_client::map_client::DEFAULT_SERVER_URL;

    #[test]
    fn query_box_takes_negative_coordinates() {
        let cli =
            parse(&["query", "box", "-1.5", "-2", "-.25", "1", "2e0", "-1e-1"]).expect("parses");
        assert_eq!(cli.server, [DEFAULT_SERVER_URL]);
        let Command::Query(query) = cli.command else {
            panic!("not a query: {:?}", cli.command);
        };
        let corners = Query::Box {
            x0: -1.5,
            y0: -2.0,
            z0: -0.25,
            x1: 1.0,
            y1: 2.0,
            z1: -0.1,
        };
        assert_eq!(query, corners);
    }

    #[test]
    fn query_point_and_global_server() {
        let cli = parse(&[
            "query",
            "point",
            "-3",
            "0",
            "-1e-3",
            "--server",
            "http://h:1",
        ])
        .expect("parses");
        assert_eq!(cli.server, ["http://h:1"]);
        assert!(matches!(
            cli.command,
            Command::Query(Query::Point { x, y: _, z }) if x == -3.0 && z == -1e-3
        ));
        let cli = parse(&["--server", "10.0.0.2:50051", "info"]).expect("parses");
        assert_eq!(cli.server, ["10.0.0.2:50051"]);
        assert!(matches!(cli.command, Command::Info));
    }

    #[test]
    fn bad_query_arguments_are_rejected() {
        for args in [
            &["query", "box", "0", "0", "0", "1", "1"][..],
            &["query", "box", "0", "0", "0", "1", "1", "1", "1"],
            &["query", "box", "0", "0", "0", "1", "1", "x"],
            &["query", "box", "0", "0", "0", "1", "1", "nan"],
            &["query", "point", "0", "inf", "0"],
            &["query", "point", "0", "0"],
            &["query"],
            &[],
        ] {
            assert!(parse(args).is_err(), "{args:?} should not parse");
        }
    }
}
