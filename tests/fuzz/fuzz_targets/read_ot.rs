//! `OccupancyMap::read_ot` on arbitrary bytes: an error is fine, a panic, abort or runaway
//! allocation is a finding.
#![no_main]

use canopy_server::map::OccupancyMap;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = OccupancyMap::read_ot(data);
});
