//! `OccupancyMap::read_native` on arbitrary bytes: an error is fine, a panic, abort or
//! runaway allocation is a finding. An accepted input must write back with `write_native`
//! to a file that reads as the same map with the same meta, and whose second write gives
//! the same bytes.
#![no_main]

use canopy_server::map::OccupancyMap;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok((first, meta)) = OccupancyMap::read_native(data) else {
        return;
    };
    let mut bytes1 = Vec::new();
    first
        .write_native(&mut bytes1, meta)
        .expect("a map read from a native file writes back");
    let (second, meta2) =
        OccupancyMap::read_native(&bytes1[..]).expect("write_native output reads back");
    assert_eq!(meta2, meta, "meta changed on a native round trip");
    assert_eq!(second.depth(), first.depth());
    assert_eq!(
        second.count_differing_voxels(&first),
        Some(0),
        "voxels changed on a native round trip"
    );
    let mut bytes2 = Vec::new();
    second
        .write_native(&mut bytes2, meta)
        .expect("second write_native");
    assert!(bytes1 == bytes2, "native bytes changed on a second round trip");
});
