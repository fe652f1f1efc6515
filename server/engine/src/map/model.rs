//! The sensor model: log-odds updates and clamping bounds (the [map
//! docs](crate::map#sensor-model)).

use super::MapError;

/// Log-odds of a probability, computed in f64 and stored as f32 (as OctoMap does).
pub fn logodds(probability: f64) -> f32 {
    (probability / (1.0 - probability)).ln() as f32
}

/// Probability of a log-odds value.
pub fn probability(logodds: f32) -> f64 {
    1.0 - 1.0 / (1.0 + f64::from(logodds).exp())
}

/// Occupancy update parameters, all in log-odds.
///
/// The defaults are OctoMap's: hit 0.7, miss 0.4, clamping [0.1192, 0.971], threshold 0.5.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorModel {
    /// Added to a voxel that holds a ray's end point (> 0).
    pub hit: f32,
    /// Added to a voxel that a ray passes through (< 0).
    pub miss: f32,
    /// Lower clamping bound.
    pub clamp_min: f32,
    /// Upper clamping bound.
    pub clamp_max: f32,
    /// A known voxel is occupied when its log-odds is `>=` this, free otherwise.
    pub occupancy_threshold: f32,
}

impl Default for SensorModel {
    fn default() -> Self {
        Self {
            hit: logodds(0.7),
            miss: logodds(0.4),
            clamp_min: logodds(0.1192),
            clamp_max: logodds(0.971),
            occupancy_threshold: logodds(0.5),
        }
    }
}

impl SensorModel {
    /// Builds a model from probabilities, checking that they describe a usable model:
    /// `0 < clamp_min <= miss < threshold < hit <= clamp_max < 1` is not required, but
    /// `hit > 0.5`, `miss < 0.5` and `clamp_min < clamp_max` are, all within (0, 1).
    pub fn from_probabilities(
        hit: f64,
        miss: f64,
        clamp_min: f64,
        clamp_max: f64,
        occupancy_threshold: f64,
    ) -> Result<Self, MapError> {
        for (field, p) in [
            ("hit", hit),
            ("miss", miss),
            ("clamp_min", clamp_min),
            ("clamp_max", clamp_max),
            ("occupancy_threshold", occupancy_threshold),
        ] {
            if !(p > 0.0 && p < 1.0) {
                return Err(MapError::InvalidModel {
                    field,
                    reason: "probability must lie in (0, 1)",
                });
            }
        }
        if hit <= 0.5 {
            return Err(MapError::InvalidModel {
                field: "hit",
                reason: "must be above 0.5",
            });
        }
        if miss >= 0.5 {
            return Err(MapError::InvalidModel {
                field: "miss",
                reason: "must be below 0.5",
            });
        }
        if clamp_min >= clamp_max {
            return Err(MapError::InvalidModel {
                field: "clamp_min",
                reason: "must be below clamp_max",
            });
        }
        Ok(Self {
            hit: logodds(hit),
            miss: logodds(miss),
            clamp_min: logodds(clamp_min),
            clamp_max: logodds(clamp_max),
            occupancy_threshold: logodds(occupancy_threshold),
        })
    }

    /// One voxel update: add, then clamp (f32 arithmetic; [voxel update](crate::map#voxel-update)).
    #[inline]
    pub fn update(&self, value: f32, delta: f32) -> f32 {
        let v = value + delta;
        if v < self.clamp_min {
            self.clamp_min
        } else if v > self.clamp_max {
            self.clamp_max
        } else {
            v
        }
    }

    /// Whether a known voxel with this log-odds counts as occupied.
    #[inline]
    pub fn is_occupied(&self, value: f32) -> bool {
        value >= self.occupancy_threshold
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_have_octomaps_bits() {
        let m = SensorModel::default();
        assert_eq!(m.hit.to_bits(), 0x3F58_E883);
        assert_eq!(m.miss.to_bits(), 0xBECF_991F);
        assert_eq!(m.clamp_min.to_bits(), 0xC000_0075);
        assert_eq!(m.clamp_max.to_bits(), 0x4060_B4BA);
        assert_eq!(m.occupancy_threshold.to_bits(), 0);
    }

    #[test]
    fn bad_probabilities_are_refused() {
        assert!(SensorModel::from_probabilities(f64::NAN, 0.4, 0.12, 0.97, 0.5).is_err());
        assert!(SensorModel::from_probabilities(0.4, 0.4, 0.12, 0.97, 0.5).is_err());
        assert!(SensorModel::from_probabilities(0.7, 0.4, 0.97, 0.12, 0.5).is_err());
    }
}
