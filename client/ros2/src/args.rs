//! The command line: the node's own options, then ROS 2's `--ros-args` section.
//!
//! `canopy-ros2 [OPTIONS] [--ros-args ARGS.. [--]]`, as `ros2 run` and launch files start a
//! node. In the ROS section: `-p NAME:=VALUE` / `--param` (the value read as YAML, as ROS
//! reads it), `--params-file FILE`, `-r FROM:=TO` / `--remap` (topic and service names, and
//! `__node` / `__name` and `__ns`), and `--log-level [NAME:=]LEVEL`; the flags ROS's own
//! logging takes (`--enable-rosout-logs` and the like) are accepted and change nothing.
//! Parameters and files apply in the order given, the later winning.
//!
//! A parameters file is ROS 2's YAML: a map from node names (`octomap_server`,
//! `/ns/octomap_server`, the wildcard `/**`) to `ros__parameters`, whose nested maps name
//! parameters with dots (`sensor_model: {hit: 0.7}` is `sensor_model.hit`). Entries for
//! other nodes are left alone.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context as _, Result};
use yaml_rust2::{Yaml, YamlLoader};

/// The node's own options (before `--ros-args`).
#[derive(Debug, clap::Parser)]
#[command(name = "canopy-ros2", version)]
pub(crate) struct Cli {
    /// Feed this Canopy server (several replicas of one map comma-separated: calls fail
    /// over to the next). Without it the node starts a server in-process.
    #[arg(long, value_name = "URL[,URL..]", value_delimiter = ',')]
    pub(crate) server: Vec<String>,

    /// Send the bearer token in this file with every call (trailing whitespace dropped).
    #[arg(long, value_name = "FILE")]
    pub(crate) token_file: Option<PathBuf>,

    /// Where the in-process server (no --server) takes gRPC calls from other clients (the
    /// `canopy` CLI, planners); it prints `listening on ADDR`.
    #[arg(
        long,
        value_name = "ADDR",
        default_value = "127.0.0.1:0",
        conflicts_with = "server"
    )]
    pub(crate) listen: SocketAddr,

    /// Serve the node's Prometheus metrics at http://ADDR/metrics (it prints `metrics on
    /// ADDR`).
    #[arg(long, value_name = "ADDR")]
    pub(crate) metrics_listen: Option<SocketAddr>,
}

/// What the `--ros-args` section says.
#[derive(Debug, Default, Clone, PartialEq)]
pub(crate) struct RosArgs {
    /// Parameter values, by name, after every file and `-p` in order.
    pub(crate) params: BTreeMap<String, Yaml>,
    /// Name remappings (`cloud_in` -> `/points`), without the node and namespace ones.
    pub(crate) remaps: BTreeMap<String, String>,
    /// `__node` / `__name`.
    pub(crate) node_name: Option<String>,
    /// `__ns`.
    pub(crate) namespace: Option<String>,
    /// `--log-level`: the tracing filter it gives (`info`, `debug`, ..).
    pub(crate) log_level: Option<String>,
}

/// Splits the command line into the node's own arguments (with the program name) and the
/// ROS sections (each `--ros-args` up to `--` or the end).
pub(crate) fn split(args: Vec<String>) -> (Vec<String>, Vec<String>) {
    let mut own = Vec::new();
    let mut ros = Vec::new();
    let mut in_ros = false;
    for a in args {
        match a.as_str() {
            "--ros-args" => in_ros = true,
            "--" if in_ros => in_ros = false,
            _ if in_ros => ros.push(a),
            _ => own.push(a),
        }
    }
    (own, ros)
}

/// `NAME:=VALUE`.
fn assignment<'a>(flag: &str, text: &'a str) -> Result<(&'a str, &'a str)> {
    match text.split_once(":=") {
        Some((name, value)) if !name.is_empty() => Ok((name, value)),
        _ => bail!("{flag} {text:?}: expected NAME:=VALUE"),
    }
}

/// A value as ROS reads `-p NAME:=VALUE`: YAML (`5`, `0.5`, `true`, `map`, `[1, 2]`); text
/// that is not YAML stays a string.
fn yaml_value(text: &str) -> Yaml {
    match YamlLoader::load_from_str(text) {
        Ok(mut docs) if docs.len() == 1 => docs.pop().unwrap_or(Yaml::Null),
        _ => Yaml::String(text.to_owned()),
    }
}

impl RosArgs {
    /// Reads the ROS sections for the node `node_name` (the default name; `__node` in the
    /// same arguments replaces it for the parameters files, wherever it comes).
    ///
    /// # Errors
    /// An unknown ROS argument, a malformed assignment, an unreadable or malformed
    /// parameters file, naming the argument or the file.
    pub(crate) fn parse(args: &[String], default_node: &str) -> Result<RosArgs> {
        let mut out = RosArgs::default();
        // Files and parameters in order, applied once the node's name is known.
        let mut sources: Vec<Source> = Vec::new();
        let mut it = args.iter();
        while let Some(flag) = it.next() {
            let mut value = |what: &str| {
                it.next()
                    .cloned()
                    .with_context(|| format!("{flag} needs {what}"))
            };
            match flag.as_str() {
                "-p" | "--param" => {
                    let text = value("NAME:=VALUE")?;
                    let (name, v) = assignment(flag, &text)?;
                    sources.push(Source::Param(name.to_owned(), yaml_value(v)));
                }
                "--params-file" => sources.push(Source::File(PathBuf::from(value("a file")?))),
                "-r" | "--remap" => {
                    let text = value("FROM:=TO")?;
                    let (from, to) = assignment(flag, &text)?;
                    // A node-qualified rule (`octomap_server:cloud_in:=..`) applies to the
                    // node of that name; this process has one node.
                    let from = from.rsplit_once(':').map_or(from, |(_, f)| f);
                    match from {
                        "__node" | "__name" => out.node_name = Some(to.to_owned()),
                        "__ns" => out.namespace = Some(to.to_owned()),
                        _ => {
                            out.remaps.insert(from.to_owned(), to.to_owned());
                        }
                    }
                }
                "--log-level" => {
                    let text = value("a level")?;
                    let level = text.rsplit_once(":=").map_or(text.as_str(), |(_, l)| l);
                    out.log_level = Some(match level.to_ascii_lowercase().as_str() {
                        "fatal" => "error".to_owned(),
                        other => other.to_owned(),
                    });
                }
                "--enable-rosout-logs"
                | "--disable-rosout-logs"
                | "--enable-stdout-logs"
                | "--disable-stdout-logs"
                | "--enable-external-lib-logs"
                | "--disable-external-lib-logs" => {}
                "-e" | "--enclave" | "--log-config-file" => {
                    value("a value")?;
                }
                other => bail!(
                    "--ros-args: unknown argument {other:?} (known: -p, --param, --params-file, \
                     -r, --remap, --log-level)"
                ),
            }
        }
        let node = out.node_name.as_deref().unwrap_or(default_node).to_owned();
        let namespace = out.namespace.clone().unwrap_or_default();
        for source in sources {
            match source {
                Source::Param(name, v) => {
                    out.params.insert(name, v);
                }
                Source::File(path) => {
                    let params = params_file(&path, &namespace, &node)?;
                    out.params.extend(params);
                }
            }
        }
        Ok(out)
    }
}

enum Source {
    Param(String, Yaml),
    File(PathBuf),
}

/// Whether a parameters file's top-level key names this node: `/**`, `name`, `/name` or
/// `/ns/name` (`/**/name` too).
fn names_node(key: &str, namespace: &str, node: &str) -> bool {
    let ns = namespace.trim_matches('/');
    let full = if ns.is_empty() {
        node.to_owned()
    } else {
        format!("{ns}/{node}")
    };
    let key = key.trim_start_matches('/');
    key == "**" || key == node || key == full || key == format!("**/{node}")
}

/// The parameters a ROS 2 parameters file gives node `node`, flattened with dots.
fn params_file(path: &Path, namespace: &str, node: &str) -> Result<BTreeMap<String, Yaml>> {
    let shown = path.display();
    let text = std::fs::read_to_string(path).with_context(|| format!("--params-file {shown}"))?;
    let docs = YamlLoader::load_from_str(&text)
        .map_err(|e| anyhow::anyhow!("--params-file {shown}: not YAML: {e}"))?;
    let mut out = BTreeMap::new();
    let Some(doc) = docs.first() else {
        return Ok(out);
    };
    let Some(top) = doc.as_hash() else {
        bail!("--params-file {shown}: the top level is not a map of node names");
    };
    for (key, entry) in top {
        let Some(key) = key.as_str() else {
            bail!("--params-file {shown}: top-level key {key:?} is not a node name");
        };
        if !names_node(key, namespace, node) {
            continue;
        }
        let params = &entry["ros__parameters"];
        if params.is_badvalue() {
            bail!("--params-file {shown}: {key:?} has no ros__parameters");
        }
        flatten(params, "", &mut out).with_context(|| format!("--params-file {shown}: {key}"))?;
    }
    Ok(out)
}

fn flatten(value: &Yaml, prefix: &str, out: &mut BTreeMap<String, Yaml>) -> Result<()> {
    let Some(map) = value.as_hash() else {
        bail!("ros__parameters is not a map");
    };
    for (k, v) in map {
        let Some(k) = k.as_str() else {
            bail!("parameter name {k:?} is not a string");
        };
        let name = if prefix.is_empty() {
            k.to_owned()
        } else {
            format!("{prefix}.{k}")
        };
        if v.as_hash().is_some() {
            flatten(v, &name, out)?;
        } else {
            out.insert(name, v.clone());
        }
    }
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn strings(a: &[&str]) -> Vec<String> {
        a.iter().map(|s| (*s).to_owned()).collect()
    }

    #[test]
    fn the_ros_section_is_split_off() {
        let (own, ros) = split(strings(&[
            "canopy-ros2",
            "--server",
            "http://a:1",
            "--ros-args",
            "-p",
            "resolution:=0.05",
            "--",
            "--token-file",
            "t",
        ]));
        assert_eq!(
            own,
            strings(&["canopy-ros2", "--server", "http://a:1", "--token-file", "t"])
        );
        assert_eq!(ros, strings(&["-p", "resolution:=0.05"]));
    }

    #[test]
    fn params_files_and_flags_apply_in_order() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("params.yaml");
        std::fs::write(
            &file,
            "/**:\n  ros__parameters:\n    frame_id: odom\n\
             mapper:\n  ros__parameters:\n    resolution: 0.2\n    sensor_model:\n      hit: 0.8\n\
             other:\n  ros__parameters:\n    resolution: 9.0\n",
        )
        .unwrap();
        let f = file.display().to_string();
        let args = strings(&[
            "-p",
            "resolution:=0.05",
            "--params-file",
            &f,
            "-r",
            "cloud_in:=/points",
            "-r",
            "__node:=mapper",
            "-p",
            "frame_id:=map",
            "--log-level",
            "DEBUG",
        ]);
        let ros = RosArgs::parse(&args, "octomap_server").unwrap();
        assert_eq!(ros.params["resolution"], Yaml::Real("0.2".into()));
        assert_eq!(ros.params["sensor_model.hit"], Yaml::Real("0.8".into()));
        assert_eq!(ros.params["frame_id"], Yaml::String("map".into()));
        assert_eq!(ros.remaps["cloud_in"], "/points");
        assert_eq!(ros.node_name.as_deref(), Some("mapper"));
        assert_eq!(ros.log_level.as_deref(), Some("debug"));
    }

    #[test]
    fn bad_ros_arguments_are_named() {
        let e = RosArgs::parse(&strings(&["-p", "resolution"]), "n").unwrap_err();
        assert!(e.to_string().contains("NAME:=VALUE"), "{e}");
        let e = RosArgs::parse(&strings(&["--frobnicate"]), "n").unwrap_err();
        assert!(e.to_string().contains("--frobnicate"), "{e}");
        let e = RosArgs::parse(&strings(&["--params-file", "/nonexistent.yaml"]), "n").unwrap_err();
        assert!(format!("{e:#}").contains("/nonexistent.yaml"), "{e:#}");
    }
}
