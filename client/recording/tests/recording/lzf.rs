//! LZF and `binary_compressed` PCD against bytes written by real encoders: liblzf's
//! `lzf_compress` and PCL's PCD writer (`client/recording/tests/fixtures/README.md` says how).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};

use canopy_recording::{lzf, pcd};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

fn read(name: &str) -> Vec<u8> {
    let path = fixture(name);
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

#[test]
fn liblzf_streams_decode_to_their_inputs() {
    for (name, compressible) in [("text", true), ("random", false), ("far", true)] {
        let raw = read(&format!("lzf/{name}.raw"));
        let packed = read(&format!("lzf/{name}.lzf"));
        // The fixtures cover what they claim: back-references, or literal runs only.
        assert_eq!(packed.len() < raw.len(), compressible, "{name}");
        let decoded =
            lzf::decompress(&packed, raw.len()).unwrap_or_else(|e| panic!("{name}.lzf: {e}"));
        assert!(decoded == raw, "{name}.lzf does not decode to {name}.raw");
        assert!(lzf::decompress(&packed, raw.len() - 1).is_err(), "{name}");
        assert!(lzf::decompress(&packed, raw.len() + 1).is_err(), "{name}");
        assert!(
            lzf::decompress(&packed[..packed.len() - 1], raw.len()).is_err(),
            "{name}"
        );
        let expansion = raw.len() as u64;
        assert!(
            expansion <= packed.len() as u64 * lzf::MAX_EXPANSION,
            "{name}"
        );
    }
}

#[test]
fn pcl_binary_and_binary_compressed_match_their_ascii_source() {
    let ascii = pcd::read_pcd_file(&fixture("pcd/cloud_ascii.pcd")).unwrap();
    // 300 points on a 20 x 15 grid, two of them "no return" (NaN).
    assert_eq!(ascii.len(), 298);
    assert_eq!(ascii[0], [0.0, 0.0, -0.5]);
    // Point 17 is dropped, so grid point 20 (the second row's first) is the 20th.
    assert_eq!(ascii[19], [0.0, 0.125, 1.5]);
    for name in ["cloud_binary.pcd", "cloud_binary_compressed.pcd"] {
        let points = pcd::read_pcd_file(&fixture(&format!("pcd/{name}")))
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        assert!(points == ascii, "{name} differs from cloud_ascii.pcd");
    }
}
