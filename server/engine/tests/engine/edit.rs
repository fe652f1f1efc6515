//! Direct voxel writes (`fill_keys`, `fill_box`) against a hash-map reference, and the tree
//! they leave behind against the canonical one read back from a file.

use canopy_engine::map::reference::ReferenceMap;
use canopy_engine::map::{MapError, OccupancyMap};
use proptest::prelude::*;

use super::voxels;

/// A box of voxel keys set to one value.
#[derive(Debug, Clone)]
pub(crate) struct Fill {
    pub(crate) lo: [i32; 3],
    pub(crate) size: [i32; 3],
    pub(crate) value: f32,
}

/// Fills starting within `extent` voxels of the origin, at most `max_size` on a side, of a
/// few values (so that bricks and nodes prune) or any.
pub(crate) fn fill_in(extent: i32, max_size: i32) -> impl Strategy<Value = Fill> {
    (
        prop::array::uniform3(-extent..extent),
        prop::array::uniform3(1i32..max_size),
        prop_oneof![
            Just(-2.0f32),
            Just(-0.4),
            Just(0.0),
            Just(0.85),
            Just(3.5),
            Just(10.0),
            -3.0f32..4.0
        ],
    )
        .prop_map(|(lo, size, value)| Fill { lo, size, value })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn fills_match_a_voxel_reference(fills in prop::collection::vec(fill_in(24, 20), 1..8),
                                     boxes in prop::collection::vec((prop::array::uniform3(-30i64..30), prop::array::uniform3(0i64..24)), 16)) {
        let mut map = OccupancyMap::new(0.1).unwrap();
        let mut reference = ReferenceMap::new(0.1).unwrap();
        let (cmin, cmax) = (map.model().clamp_min, map.model().clamp_max);
        for f in &fills {
            let hi = std::array::from_fn(|i| f.lo[i] + f.size[i] - 1);
            let n = map.fill_keys(f.lo, hi, f.value).unwrap();
            prop_assert_eq!(n, f.size.iter().map(|&s| s as u64).product::<u64>());
            for x in f.lo[0]..=hi[0] {
                for y in f.lo[1]..=hi[1] {
                    for z in f.lo[2]..=hi[2] {
                        reference.voxels.insert([x, y, z], f.value.clamp(cmin, cmax));
                    }
                }
            }
        }
        let ours = voxels(&map);
        prop_assert_eq!(ours.len(), reference.voxels.len());
        for (k, v) in &reference.voxels {
            prop_assert_eq!(ours.get(k).map(|w| w.to_bits()), Some(v.to_bits()), "voxel {:?}", k);
        }
        for (lo, size) in &boxes {
            let hi = std::array::from_fn(|i| lo[i] + size[i]);
            prop_assert_eq!(map.query_keys(*lo, hi), reference.query_keys(*lo, hi));
        }
        // The tree is the canonical one: reading its own file back gives the same nodes.
        let mut bytes = Vec::new();
        map.write_ot(&mut bytes).unwrap();
        let back = OccupancyMap::read_ot(bytes.as_slice()).unwrap();
        prop_assert_eq!(back.stats().nodes, map.stats().nodes);
        prop_assert_eq!(back.stats().leaves, map.stats().leaves);
        let mut again = Vec::new();
        back.write_ot(&mut again).unwrap();
        prop_assert!(again == bytes);
    }
}

#[test]
fn a_filled_volume_prunes_to_few_nodes() {
    let mut map = OccupancyMap::new(0.1).unwrap();
    // 12.8 m cube aligned to a depth-9 node: one pruned leaf at the end.
    let n = map.fill_box([0.0; 3], [12.8; 3], -2.0).unwrap();
    assert_eq!(n, 128 * 128 * 128);
    let s = map.stats();
    assert_eq!(s.leaves, 1, "{s:?}");
    assert_eq!(s.nodes, 10);
}

#[test]
fn bad_fills_are_errors() {
    let mut map = OccupancyMap::new(0.1).unwrap();
    assert!(matches!(
        map.fill_keys([0; 3], [1; 3], f32::NAN),
        Err(MapError::NonFinite {
            field: "logodds",
            ..
        })
    ));
    assert!(matches!(
        map.fill_keys([0, 5, 0], [1, 4, 1], 1.0),
        Err(MapError::InvertedBox { axis: 'y', .. })
    ));
    assert!(matches!(
        map.fill_box([0.0; 3], [1.0, f64::INFINITY, 1.0], 1.0),
        Err(MapError::NonFinite { .. })
    ));
    assert!(matches!(
        map.fill_box([0.0; 3], [1e9, 1.0, 1.0], 1.0),
        Err(MapError::OutOfBounds { field: "max_m", .. })
    ));
    assert!(map.is_empty());
}
