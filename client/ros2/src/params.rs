//! The node's parameters, as octomap_server names them, with Canopy's few additions.
//!
//! | parameter | default | meaning |
//! |---|---|---|
//! | `resolution` | 0.05 | voxel edge, metres (the in-process server's; a remote server keeps its own) |
//! | `frame_id` | `map` | the fixed frame: clouds are posed into it, maps are published in it |
//! | `sensor_model.max_range` | -1 | rays longer than this are cut, metres; negative: no limit |
//! | `sensor_model.hit` / `.miss` | 0.7 / 0.4 | hit and miss probabilities (in-process server) |
//! | `sensor_model.min` / `.max` | 0.12 / 0.97 | clamping probabilities (in-process server) |
//! | `occupancy_min_z` / `occupancy_max_z` | -100 / 100 | height band of `projected_map` and of the markers, metres |
//! | `publish_rate` | 1.0 | the most map publications a second (maps are published on change only) |
//! | `tf_timeout` | 0.5 | how long a cloud waits for its transform, seconds, before it is dropped |
//! | `cloud_in_reliable` | false | subscribe to `cloud_in` reliably (matches reliable publishers only) instead of best effort (matches every publisher, as sensor-data QoS does) |
//! | `max_markers` | 1000000 | the most cells `occupied_cells_vis_array` carries |
//! | `max_points` | 1000000 | clouds with more points are dropped with a warning (the server's default frame limit: a frame over a server's limit would fail its whole ingest call) |
//!
//! octomap_server's other parameters (`base_frame_id`, `filter_ground`, `pointcloud_min_z`,
//! `color.*`, ..) are accepted with a warning that they change nothing; an unknown name
//! gets a warning too. A value of the wrong type or out of range is an error naming the
//! parameter.

use std::collections::BTreeMap;
use std::time::Duration;

use anyhow::{bail, Result};
use yaml_rust2::Yaml;

/// octomap_server parameters this node takes and ignores.
const IGNORED: &[&str] = &[
    "base_frame_id",
    "height_map",
    "colored_map",
    "color_factor",
    "filter_ground",
    "filter_speckles",
    "ground_filter.distance",
    "ground_filter.angle",
    "ground_filter.plane_distance",
    "pointcloud_min_z",
    "pointcloud_max_z",
    "sensor_model.occupancy_threshold",
    "compress_map",
    "incremental_2D_projection",
    "latch",
    "use_height_map",
    "use_colored_map",
    "max_depth",
    "use_sim_time",
];

/// The parameters, checked.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Params {
    pub(crate) resolution_m: f64,
    /// Whether `resolution` was given (a remote server's own resolution is then checked).
    pub(crate) resolution_given: bool,
    pub(crate) frame_id: String,
    pub(crate) max_range_m: Option<f64>,
    pub(crate) prob_hit: f64,
    pub(crate) prob_miss: f64,
    pub(crate) prob_min: f64,
    pub(crate) prob_max: f64,
    /// Whether any `sensor_model.hit/miss/min/max` was given.
    pub(crate) model_given: bool,
    pub(crate) occupancy_min_z: f64,
    pub(crate) occupancy_max_z: f64,
    pub(crate) publish_period: Duration,
    pub(crate) tf_timeout: Duration,
    pub(crate) cloud_in_reliable: bool,
    pub(crate) max_markers: usize,
    pub(crate) max_points: usize,
}

impl Default for Params {
    fn default() -> Self {
        Params {
            resolution_m: 0.05,
            resolution_given: false,
            frame_id: "map".to_owned(),
            max_range_m: None,
            prob_hit: 0.7,
            prob_miss: 0.4,
            prob_min: 0.12,
            prob_max: 0.97,
            model_given: false,
            occupancy_min_z: -100.0,
            occupancy_max_z: 100.0,
            publish_period: Duration::from_secs(1),
            tf_timeout: Duration::from_millis(500),
            cloud_in_reliable: false,
            max_markers: 1_000_000,
            max_points: 1_000_000,
        }
    }
}

fn number(name: &str, v: &Yaml) -> Result<f64> {
    match v {
        Yaml::Real(_) => v
            .as_f64()
            .ok_or_else(|| anyhow::anyhow!("parameter {name}: {v:?} is not a number")),
        #[allow(clippy::cast_precision_loss)]
        Yaml::Integer(i) => Ok(*i as f64),
        _ => bail!("parameter {name}: {v:?} is not a number"),
    }
}

fn finite(name: &str, v: &Yaml) -> Result<f64> {
    let x = number(name, v)?;
    if !x.is_finite() {
        bail!("parameter {name}: {x} is not finite");
    }
    Ok(x)
}

fn positive(name: &str, v: &Yaml) -> Result<f64> {
    let x = finite(name, v)?;
    if x <= 0.0 {
        bail!("parameter {name}: {x} is not positive");
    }
    Ok(x)
}

fn probability(name: &str, v: &Yaml) -> Result<f64> {
    let x = finite(name, v)?;
    if !(x > 0.0 && x < 1.0) {
        bail!("parameter {name}: {x} is not a probability strictly between 0 and 1");
    }
    Ok(x)
}

impl Params {
    /// The parameters from their values; `warn` gets a sentence for each parameter that
    /// changes nothing.
    ///
    /// # Errors
    /// A value of the wrong type or out of range, naming the parameter.
    pub(crate) fn from_values(
        values: &BTreeMap<String, Yaml>,
        mut warn: impl FnMut(String),
    ) -> Result<Params> {
        let mut p = Params::default();
        for (name, v) in values {
            match name.as_str() {
                "resolution" => {
                    p.resolution_m = positive(name, v)?;
                    p.resolution_given = true;
                }
                "frame_id" => match v.as_str() {
                    Some(s) if !s.is_empty() => p.frame_id = s.to_owned(),
                    _ => bail!("parameter frame_id: {v:?} is not a frame name"),
                },
                "sensor_model.max_range" => {
                    let r = finite(name, v)?;
                    p.max_range_m = (r > 0.0).then_some(r);
                }
                "sensor_model.hit" => {
                    p.prob_hit = probability(name, v)?;
                    p.model_given = true;
                }
                "sensor_model.miss" => {
                    p.prob_miss = probability(name, v)?;
                    p.model_given = true;
                }
                "sensor_model.min" => {
                    p.prob_min = probability(name, v)?;
                    p.model_given = true;
                }
                "sensor_model.max" => {
                    p.prob_max = probability(name, v)?;
                    p.model_given = true;
                }
                "occupancy_min_z" => p.occupancy_min_z = finite(name, v)?,
                "occupancy_max_z" => p.occupancy_max_z = finite(name, v)?,
                "publish_rate" => {
                    p.publish_period = Duration::from_secs_f64(1.0 / positive(name, v)?);
                }
                "tf_timeout" => {
                    let s = finite(name, v)?;
                    if s < 0.0 {
                        bail!("parameter tf_timeout: {s} is negative");
                    }
                    p.tf_timeout = Duration::from_secs_f64(s);
                }
                "cloud_in_reliable" => match v.as_bool() {
                    Some(b) => p.cloud_in_reliable = b,
                    None => bail!("parameter cloud_in_reliable: {v:?} is not true or false"),
                },
                "max_markers" | "max_points" => {
                    let Some(n) = v.as_i64().and_then(|n| usize::try_from(n).ok()) else {
                        bail!("parameter {name}: {v:?} is not a count");
                    };
                    if name == "max_points" {
                        p.max_points = n;
                    } else {
                        p.max_markers = n;
                    }
                }
                n if IGNORED.contains(&n) || n.starts_with("color") => {
                    warn(format!(
                        "parameter {n} is octomap_server's and changes nothing here"
                    ));
                }
                n => warn(format!("parameter {n} is unknown and changes nothing")),
            }
        }
        if p.occupancy_min_z > p.occupancy_max_z {
            bail!(
                "parameters occupancy_min_z {} and occupancy_max_z {}: the band is inverted",
                p.occupancy_min_z,
                p.occupancy_max_z
            );
        }
        if p.prob_min > p.prob_max {
            bail!(
                "parameters sensor_model.min {} and sensor_model.max {}: min is above max",
                p.prob_min,
                p.prob_max
            );
        }
        if p.prob_hit <= 0.5 || p.prob_miss >= 0.5 {
            bail!(
                "parameters sensor_model.hit {} and sensor_model.miss {}: a hit must be above \
                 0.5 and a miss below",
                p.prob_hit,
                p.prob_miss
            );
        }
        Ok(p)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn values(pairs: &[(&str, Yaml)]) -> BTreeMap<String, Yaml> {
        pairs
            .iter()
            .map(|(k, v)| ((*k).to_owned(), v.clone()))
            .collect()
    }

    #[test]
    fn octomap_server_names_are_read_and_checked() {
        let mut warnings = Vec::new();
        let p = Params::from_values(
            &values(&[
                ("resolution", Yaml::Integer(1)),
                ("sensor_model.max_range", Yaml::Real("-1.0".into())),
                ("sensor_model.hit", Yaml::Real("0.8".into())),
                ("occupancy_min_z", Yaml::Real("0.5".into())),
                ("filter_ground", Yaml::Boolean(true)),
                ("frobs", Yaml::Integer(1)),
            ]),
            |w| warnings.push(w),
        )
        .unwrap();
        assert_eq!(p.resolution_m, 1.0);
        assert_eq!(p.max_range_m, None);
        assert_eq!(p.prob_hit, 0.8);
        assert!(p.model_given && p.resolution_given);
        assert_eq!(p.occupancy_min_z, 0.5);
        assert_eq!(warnings.len(), 2, "{warnings:?}");
        for (name, v, says) in [
            ("resolution", Yaml::String("x".into()), "not a number"),
            ("resolution", Yaml::Real("-0.1".into()), "not positive"),
            ("sensor_model.hit", Yaml::Real("1.5".into()), "probability"),
            ("occupancy_max_z", Yaml::Real("-200".into()), "inverted"),
            ("frame_id", Yaml::Integer(3), "frame"),
            ("max_points", Yaml::Integer(-1), "not a count"),
        ] {
            let e = Params::from_values(&values(&[(name, v)]), |_| {}).unwrap_err();
            assert!(e.to_string().contains(says), "{name}: {e}");
            assert!(e.to_string().contains(name), "{name}: {e}");
        }
    }
}
