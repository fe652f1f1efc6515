//! Round trip of `.ot` files: every input that `read_ot` accepts must write back with
//! `write_ot` and read again as the same map; a second write must give the same bytes.
//!
//! The header's `res` is printed with 6 significant digits (as OctoMap's `ostream` does),
//! so the re-read map can have a rounded resolution; voxels are compared only when the
//! resolution survived, the bytes always.
#![no_main]

use canopy_server::map::OccupancyMap;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(first) = OccupancyMap::read_ot(data) else {
        return;
    };
    let mut bytes1 = Vec::new();
    first.write_ot(&mut bytes1).expect("a map read from .ot writes back");
    let second = OccupancyMap::read_ot(&bytes1[..]).expect("write_ot output reads back");
    if second.resolution_m() == first.resolution_m() {
        assert_eq!(
            second.count_differing_voxels(&first),
            Some(0),
            "voxels changed on a .ot round trip"
        );
    }
    let mut bytes2 = Vec::new();
    second.write_ot(&mut bytes2).expect("second write_ot");
    assert!(bytes1 == bytes2, ".ot bytes changed on a second round trip");
    let third = OccupancyMap::read_ot(&bytes2[..]).expect("second write_ot output reads back");
    assert_eq!(third.count_differing_voxels(&second), Some(0));
});
