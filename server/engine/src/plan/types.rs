//! Value types shared by the planner's phases: boxes, states, Bézier segments.

/// An axis-aligned box in world metres, closed: `[min, max]` on each axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aabb {
    pub min_m: [f64; 3],
    pub max_m: [f64; 3],
}

impl Aabb {
    /// The box with the given corners (not checked; see [`Self::is_valid`]).
    pub fn new(min_m: [f64; 3], max_m: [f64; 3]) -> Aabb {
        Aabb { min_m, max_m }
    }

    /// The cube of half edge `half_m` centred on `c`.
    pub fn around(c: [f64; 3], half_m: f64) -> Aabb {
        Aabb {
            min_m: std::array::from_fn(|i| c[i] - half_m),
            max_m: std::array::from_fn(|i| c[i] + half_m),
        }
    }

    /// Finite and `min <= max` on every axis.
    pub fn is_valid(&self) -> bool {
        (0..3).all(|i| {
            self.min_m[i].is_finite() && self.max_m[i].is_finite() && self.min_m[i] <= self.max_m[i]
        })
    }

    /// Grown by `d_m` on every side (shrunk when `d_m < 0`; may become inverted).
    pub fn inflated(&self, d_m: f64) -> Aabb {
        Aabb {
            min_m: std::array::from_fn(|i| self.min_m[i] - d_m),
            max_m: std::array::from_fn(|i| self.max_m[i] + d_m),
        }
    }

    /// Whether `p` lies in the box, allowing `tol_m` outside.
    pub fn contains_point(&self, p: [f64; 3], tol_m: f64) -> bool {
        (0..3).all(|i| p[i] >= self.min_m[i] - tol_m && p[i] <= self.max_m[i] + tol_m)
    }

    /// Whether `other` lies inside this box.
    pub fn contains(&self, other: &Aabb) -> bool {
        (0..3).all(|i| other.min_m[i] >= self.min_m[i] && other.max_m[i] <= self.max_m[i])
    }

    /// The intersection, if the boxes meet (it may be flat).
    pub fn intersection(&self, other: &Aabb) -> Option<Aabb> {
        let b = Aabb {
            min_m: std::array::from_fn(|i| self.min_m[i].max(other.min_m[i])),
            max_m: std::array::from_fn(|i| self.max_m[i].min(other.max_m[i])),
        };
        b.is_valid().then_some(b)
    }

    /// Centre point.
    pub fn centre(&self) -> [f64; 3] {
        std::array::from_fn(|i| 0.5 * (self.min_m[i] + self.max_m[i]))
    }

    /// Edge lengths.
    pub fn size(&self) -> [f64; 3] {
        std::array::from_fn(|i| self.max_m[i] - self.min_m[i])
    }
}

/// A kinematic state in the world frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct State {
    pub position_m: [f64; 3],
    pub velocity_mps: [f64; 3],
    pub acceleration_mps2: [f64; 3],
}

impl State {
    /// At rest at `p`.
    pub fn at_rest(position_m: [f64; 3]) -> State {
        State {
            position_m,
            ..State::default()
        }
    }
}

/// What the trajectory QP minimises.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Objective {
    /// The integral of squared jerk (third derivative). The default.
    #[default]
    MinimumJerk,
    /// The integral of squared snap (fourth derivative).
    MinimumSnap,
}

/// One Bézier segment: `degree + 1` control points in world metres, over local time
/// `[0, duration_s]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Segment {
    pub duration_s: f64,
    pub control_points_m: Vec<[f64; 3]>,
}

/// A piecewise Bézier trajectory; segment `i` starts when segment `i - 1` ends.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Trajectory {
    pub segments: Vec<Segment>,
}

/// Position, velocity and acceleration at one time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// Seconds from the trajectory's start.
    pub t_s: f64,
    pub position_m: [f64; 3],
    pub velocity_mps: [f64; 3],
    pub acceleration_mps2: [f64; 3],
}
