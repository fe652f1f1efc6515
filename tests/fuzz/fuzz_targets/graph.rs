//! OctoMap `.graph` reader on arbitrary bytes, every frame iterated, both with an unknown
//! stream length (`GraphReader::new`) and with the length known (`with_source`, as
//! `GraphReader::open` does for files).
#![no_main]

use canopy_recording::GraphReader;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(reader) = GraphReader::new(data) {
        for frame in reader {
            if frame.is_err() {
                break;
            }
        }
    }
    let len = Some(data.len() as u64);
    if let Ok(reader) = GraphReader::with_source(data, "fuzz.graph", len) {
        let mut n = 0usize;
        let mut failed = false;
        let mut reader = reader;
        for frame in reader.by_ref() {
            n += 1;
            if frame.is_err() {
                failed = true;
                break;
            }
        }
        // Fused after an error.
        if failed {
            assert!(reader.next().is_none(), "reader not fused after an error");
        }
        assert!(n <= data.len(), "more frames than bytes");
    }
});
