//! PCD reader (`DATA ascii`, `binary` and `binary_compressed`) on arbitrary bytes, plus the
//! LZF decompressor on its own (output length from the first two bytes).
#![no_main]

use canopy_recording::{lzf, pcd::read_pcd};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(points) = read_pcd(data) {
        assert!(
            points.iter().flatten().all(|c| c.is_finite()),
            "a non-finite point was returned"
        );
    }
    if let [a, b, rest @ ..] = data {
        let out_len = usize::from(u16::from_le_bytes([*a, *b]));
        if let Ok(out) = lzf::decompress(rest, out_len) {
            assert_eq!(out.len(), out_len);
        }
    }
});
