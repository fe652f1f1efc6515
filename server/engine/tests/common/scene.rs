//! The random scenes the engine's proptests draw: a resolution, a sensor origin, points
//! around it, a max range and a number of passes. Shared by the engine's test targets
//! (`parallel` and `engine`, which include this file by path).

use proptest::prelude::*;

/// A random scene.
#[derive(Debug, Clone)]
pub struct Scene {
    pub resolution: f64,
    pub origin: [f32; 3],
    pub points: Vec<[f32; 3]>,
    pub max_range: Option<f64>,
    pub passes: usize,
}

/// A point in the cube of half-edge `extent` metres around the origin.
pub fn point(extent: f32) -> impl Strategy<Value = [f32; 3]> {
    let c = -extent..extent;
    [c.clone(), c.clone(), c]
}

prop_compose! {
    /// Up to 119 points within 3 m of a sensor within 1 m of the origin.
    pub fn scene()(
        resolution in prop_oneof![Just(0.1), Just(0.25), Just(0.05), Just(0.2)],
        origin in point(1.0),
        points in prop::collection::vec(point(3.0), 1..120),
        max_range in prop_oneof![Just(None), (0.5f64..4.0).prop_map(Some)],
        passes in 1usize..7,
    ) -> Scene {
        Scene { resolution, origin, points, max_range, passes }
    }
}
