//! One LiDAR scan, as the engine, the write-ahead log and the service all take it.

use std::borrow::Cow;

/// Where a scan's points are given and where the sensor saw them from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ScanPose {
    /// Points in the world frame, seen from this origin (world frame, metres).
    World { origin_m: [f32; 3] },
    /// Points in the sensor frame, and the sensor-to-world pose: translation (metres) and
    /// unit quaternion (w, x, y, z). Points are moved into the world frame in f32, as OctoMap
    /// does, and the translation is the rays' origin.
    Sensor {
        translation_m: [f32; 3],
        rotation_wxyz: [f32; 4],
    },
}

/// One scan: its points, their frame and the range cut of its rays.
///
/// ```
/// use canopy_engine::map::{Scan, ScanPose};
/// let scan = Scan::world(vec![[2.0, 0.0, 0.0]], [0.0, 0.0, 0.0]).with_max_range_m(Some(10.0));
/// assert_eq!(scan.pose, ScanPose::World { origin_m: [0.0; 3] });
/// assert_eq!(scan.origin_world(), [0.0; 3]);
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Scan {
    /// Metres, in the frame [`Scan::pose`] names. Points with a NaN or infinite coordinate
    /// are skipped (and counted) by insertion.
    pub points: Vec<[f32; 3]>,
    pub pose: ScanPose,
    /// Rays longer than this (metres) are cut there and give no occupied update; `None`:
    /// unlimited. Must be > 0.
    pub max_range_m: Option<f64>,
}

impl Scan {
    /// World-frame points seen from `origin_m`, with no range cut.
    pub fn world(points: Vec<[f32; 3]>, origin_m: [f32; 3]) -> Scan {
        Scan {
            points,
            pose: ScanPose::World { origin_m },
            max_range_m: None,
        }
    }

    /// Sensor-frame points with the sensor-to-world pose, with no range cut.
    pub fn sensor(points: Vec<[f32; 3]>, translation_m: [f32; 3], rotation_wxyz: [f32; 4]) -> Scan {
        Scan {
            points,
            pose: ScanPose::Sensor {
                translation_m,
                rotation_wxyz,
            },
            max_range_m: None,
        }
    }

    /// The scan with this range cut.
    pub fn with_max_range_m(self, max_range_m: Option<f64>) -> Scan {
        Scan {
            max_range_m,
            ..self
        }
    }

    /// Where the rays start, in the world frame.
    pub fn origin_world(&self) -> [f32; 3] {
        match self.pose {
            ScanPose::World { origin_m } => origin_m,
            ScanPose::Sensor { translation_m, .. } => translation_m,
        }
    }

    /// The points in the world frame: borrowed for a world-frame scan, transformed into
    /// `buffer` (emptied first) for a sensor-frame one.
    pub(crate) fn points_world<'a>(&'a self, buffer: &'a mut Vec<[f32; 3]>) -> &'a [[f32; 3]] {
        match self.pose {
            ScanPose::World { .. } => &self.points,
            ScanPose::Sensor {
                translation_m,
                rotation_wxyz,
            } => {
                buffer.clear();
                buffer.extend(
                    self.points
                        .iter()
                        .map(|&p| transform(rotation_wxyz, translation_m, p)),
                );
                buffer
            }
        }
    }

    /// The points in the world frame (a copy only for a sensor-frame scan).
    pub fn to_world(&self) -> Cow<'_, [[f32; 3]]> {
        match self.pose {
            ScanPose::World { .. } => Cow::Borrowed(&self.points),
            ScanPose::Sensor { .. } => {
                let mut buffer = Vec::with_capacity(self.points.len());
                self.points_world(&mut buffer);
                Cow::Owned(buffer)
            }
        }
    }
}

/// Sensor-to-world transform in f32, as OctoMap's `pose6d::transform`:
/// `q * (0, p) * q^-1 + t` with the quaternion product expanded.
pub(crate) fn transform(q: [f32; 4], t: [f32; 3], p: [f32; 3]) -> [f32; 3] {
    let mul = |a: [f32; 4], b: [f32; 4]| -> [f32; 4] {
        [
            a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
            a[2] * b[3] - b[2] * a[3] + a[0] * b[1] + b[0] * a[1],
            a[3] * b[1] - b[3] * a[1] + a[0] * b[2] + b[0] * a[2],
            a[1] * b[2] - b[1] * a[2] + a[0] * b[3] + b[0] * a[3],
        ]
    };
    let inv = [q[0], -q[1], -q[2], -q[3]];
    let r = mul(mul(q, [0.0, p[0], p[1], p[2]]), inv);
    [r[1] + t[0], r[2] + t[1], r[3] + t[2]]
}
