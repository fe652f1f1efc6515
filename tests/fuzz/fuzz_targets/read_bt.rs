//! `OccupancyMap::read_bt` on arbitrary bytes: an error is fine, a panic, abort or runaway
//! allocation is a finding. A map that reads must also write back.
#![no_main]

use canopy_server::map::OccupancyMap;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(map) = OccupancyMap::read_bt(data) {
        let mut out = Vec::new();
        map.write_bt(&mut out).expect("a map read from .bt writes back");
    }
});
