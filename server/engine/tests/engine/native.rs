//! The native map file: round trips of every kind of map (empty, small, pruned, grown past
//! OctoMap's cube, real recordings', random ones) give the same voxels, depth, model and `.ot`
//! bytes, and the reader's bottom-up build the same map as its first, one-record-at-a-time
//! version (`reference::read_native_naive`), also on crafted files that the writer would not
//! write; every prefix and every bit flip of a small file, and records out of order, are
//! errors naming their offset.

use std::path::Path;
use std::time::Instant;

use canopy_engine::map::reference::read_native_naive;
use canopy_engine::map::{
    FileError, InsertMode, NativeMeta, OccupancyMap, Scan, SensorModel, NATIVE_EXTENSION,
    NATIVE_MAGIC, NATIVE_VERSION,
};
use proptest::prelude::*;

use super::edit::fill_in;
use super::{dense_scene, insert, small_map};

fn native(map: &OccupancyMap, meta: NativeMeta) -> Vec<u8> {
    let mut out = Vec::new();
    map.write_native(&mut out, meta).unwrap();
    out
}

fn ot(map: &OccupancyMap) -> Vec<u8> {
    let mut out = Vec::new();
    map.write_ot(&mut out).unwrap();
    out
}

/// Writes, reads back and checks that nothing changed: voxels, depth, resolution, model,
/// meta, the native bytes of the copy and, within 16 levels, the `.ot` bytes. Returns
/// the file.
fn round_trip(map: &OccupancyMap, context: &str) -> Vec<u8> {
    let meta = NativeMeta {
        map_version: 0x0123_4567_89ab_cdef,
        frames: 42,
    };
    let file = native(map, meta);
    assert_eq!(file[..8], NATIVE_MAGIC, "{context}");
    let (back, back_meta) = OccupancyMap::read_native(&file[..])
        .unwrap_or_else(|e| panic!("{context}: the file does not read back: {e}"));
    assert_eq!(back_meta, meta, "{context}");
    assert_eq!(back.depth(), map.depth(), "{context}");
    assert_eq!(back.resolution_m(), map.resolution_m(), "{context}");
    let bits = |m: &SensorModel| {
        [
            m.hit,
            m.miss,
            m.clamp_min,
            m.clamp_max,
            m.occupancy_threshold,
        ]
        .map(f32::to_bits)
    };
    assert_eq!(bits(back.model()), bits(map.model()), "{context}");
    assert_eq!(back.count_differing_voxels(map), Some(0), "{context}");
    assert_eq!(back.stats().nodes, map.stats().nodes, "{context}");
    assert!(
        native(&back, meta) == file,
        "{context}: native bytes changed"
    );
    if map.depth() == 16 {
        assert!(ot(&back) == ot(map), "{context}: .ot bytes changed");
    }
    same_as_naive(&file, context);
    file
}

/// Reads `file` with the reader and with the naive reference and checks that both give the
/// same map: voxels, node counts, native and (within 16 levels) `.ot` bytes. Returns the map.
fn same_as_naive(file: &[u8], context: &str) -> OccupancyMap {
    let (fast, meta) = OccupancyMap::read_native(file)
        .unwrap_or_else(|e| panic!("{context}: the reader refuses the file: {e}"));
    let (naive, naive_meta) = read_native_naive(file)
        .unwrap_or_else(|e| panic!("{context}: the naive reader refuses the file: {e}"));
    assert_eq!(meta, naive_meta, "{context}");
    assert_eq!(fast.depth(), naive.depth(), "{context}");
    assert_eq!(
        fast.count_differing_voxels(&naive),
        Some(0),
        "{context}: the readers' voxels differ"
    );
    let (a, b) = (fast.stats(), naive.stats());
    assert_eq!(
        (
            a.nodes,
            a.leaves,
            a.occupied_leaves,
            a.stored_inner_nodes,
            a.stored_bricks
        ),
        (
            b.nodes,
            b.leaves,
            b.occupied_leaves,
            b.stored_inner_nodes,
            b.stored_bricks
        ),
        "{context}: the readers' trees differ"
    );
    assert!(
        native(&fast, meta) == native(&naive, meta),
        "{context}: the readers' maps write different native bytes"
    );
    if fast.depth() == 16 {
        assert!(
            ot(&fast) == ot(&naive),
            "{context}: the readers' maps write different .ot bytes"
        );
    }
    fast
}

#[test]
fn constants_name_the_format() {
    assert_eq!(NATIVE_EXTENSION, "cmap");
    assert_eq!(&NATIVE_MAGIC, b"CNPYMAP\n");
    assert_eq!(NATIVE_VERSION, 1);
}

#[test]
fn empty_maps_round_trip() {
    let file = round_trip(&OccupancyMap::new(0.1).unwrap(), "empty at 0.1 m");
    assert_eq!(file.len(), 80, "an empty map is its header");
    let model = SensorModel::from_probabilities(0.8, 0.3, 0.05, 0.99, 0.6).unwrap();
    round_trip(
        &OccupancyMap::with_model(0.037, model).unwrap(),
        "empty, own model",
    );
    let (back, meta) = OccupancyMap::read_native(&file[..]).unwrap();
    assert!(back.is_empty());
    assert_eq!(meta.frames, 42);
}

#[test]
fn small_maps_round_trip() {
    round_trip(&small_map(), "small map");
    let model = SensorModel::from_probabilities(0.9, 0.45, 0.2, 0.8, 0.55).unwrap();
    let mut map = OccupancyMap::with_model(0.05, model).unwrap();
    insert(&mut map, &[[1.0, 0.5, -0.25]], [0.0; 3], None).unwrap();
    round_trip(&map, "one ray, own model");
    let mut map = OccupancyMap::new(0.1).unwrap();
    map.fill_keys([3, -4, 5], [3, -4, 5], 1.5).unwrap();
    round_trip(&map, "one voxel");
}

/// Pruned leaves at brick level and far above it, beside partly known bricks.
#[test]
fn maps_with_pruned_leaves_round_trip() {
    let mut map = OccupancyMap::new(0.1).unwrap();
    // 256³ voxels aligned to a depth-8 node: one leaf, edge 256.
    map.fill_keys([0; 3], [255; 3], -1.0).unwrap();
    // Uniform bricks (leaves at brick level) and ragged ones around them.
    map.fill_keys([-40, -3, -17], [-1, 20, 9], 2.0).unwrap();
    let stats = map.stats();
    assert!(stats.leaves > 100 && stats.stored_bricks > 10, "{stats:?}");
    round_trip(&map, "fills");
    let mut pts = dense_scene(11, 4000);
    pts.push([1.6, 0.05, 0.05]);
    for _ in 0..5 {
        insert(&mut map, &pts, [-0.3, 0.2, 0.1], None).unwrap();
    }
    round_trip(&map, "fills and saturated scans");
}

/// A map grown past OctoMap's cube, which `.ot` cannot hold, reads back whole.
#[test]
fn grown_maps_round_trip() {
    let mut map = OccupancyMap::new(0.1).unwrap();
    let origin = [5_000.0f32, -4_990.0, 12.0];
    let pts: Vec<[f32; 3]> = dense_scene(5, 3000)
        .iter()
        .map(|p| {
            [
                p[0] * 4.0 + origin[0],
                p[1] * 4.0 + origin[1],
                p[2] + origin[2],
            ]
        })
        .collect();
    for _ in 0..3 {
        insert(&mut map, &pts, origin, None).unwrap();
    }
    insert(&mut map, &[[1.0, 2.0, 3.0]], [0.0; 3], None).unwrap();
    assert!(map.depth() >= 17, "depth {}", map.depth());
    assert!(matches!(
        map.write_ot(Vec::new()),
        Err(FileError::TooDeep { .. })
    ));
    round_trip(&map, "5 km from the origin");

    let mut map = OccupancyMap::new(0.1).unwrap();
    let far = [
        [300_000.0f32, -200_000.0, 5.0],
        [299_990.0, -199_995.0, 6.0],
    ];
    insert(&mut map, &far, [299_995.0, -199_999.0, 5.0], None).unwrap();
    map.fill_keys([-64, -64, -64], [63, 63, 63], -2.0).unwrap();
    assert!(map.depth() >= 22, "depth {}", map.depth());
    round_trip(&map, "300 km from the origin");
}

/// A recording's map at 0.1 m, and its frame count.
fn recording_map(name: &str) -> (OccupancyMap, u64) {
    let graph = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data")
        .join(name)
        .join("scans.graph");
    let mut map = OccupancyMap::new(0.1).unwrap();
    let mut frames = 0u64;
    for frame in canopy_recording::open(&graph).unwrap() {
        let frame = frame.unwrap();
        let scan = Scan::world(frame.points_world(), frame.origin_world());
        map.insert_scan(&scan, InsertMode::fastest()).unwrap();
        frames += 1;
    }
    (map, frames)
}

/// The Ouster recording's map (74 thousand bricks), read by both readers.
#[test]
fn ouster_map_round_trips() {
    let (map, _) = recording_map("ouster_os1_128");
    assert!(map.stats().stored_bricks > 50_000, "{:?}", map.stats());
    round_trip(&map, "Ouster");
}

/// The VLP-16 recording's map; prints sizes and times against `.ot` (not asserted).
#[test]
fn recording_map_round_trips() {
    let (map, frames) = recording_map("velodyne_vlp16");
    let meta = NativeMeta {
        map_version: frames,
        frames,
    };
    let file = round_trip(&map, "VLP-16");

    let best = |f: &mut dyn FnMut()| {
        (0..5)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64() * 1e3
            })
            .fold(f64::INFINITY, f64::min)
    };
    let ot_bytes = ot(&map);
    let w_native = best(&mut || drop(native(&map, meta)));
    let r_native = best(&mut || drop(OccupancyMap::read_native(&file[..]).unwrap()));
    let w_ot = best(&mut || drop(ot(&map)));
    let r_ot = best(&mut || drop(OccupancyMap::read_ot(&ot_bytes[..]).unwrap()));
    let stats = map.stats();
    println!(
        "VLP-16 map ({frames} frames, {} bricks, {} nodes): native {} bytes, write \
         {w_native:.1} ms, read {r_native:.1} ms; .ot {} bytes, write {w_ot:.1} ms, read \
         {r_ot:.1} ms (best of 5)",
        stats.stored_bricks,
        stats.nodes,
        file.len(),
        ot_bytes.len(),
    );
}

/// A small file with bricks and leaves in both sections.
fn small_file() -> Vec<u8> {
    let mut map = OccupancyMap::new(0.1).unwrap();
    map.fill_keys([0; 3], [15; 3], -1.5).unwrap();
    map.fill_keys([-16, 0, 0], [-1, 7, 7], 0.5).unwrap();
    insert(
        &mut map,
        &[[0.45, -0.3, 0.2], [-0.2, 0.3, -0.1]],
        [0.0; 3],
        None,
    )
    .unwrap();
    let stats = map.stats();
    assert!(stats.stored_bricks >= 2, "{stats:?}");
    let file = native(&map, NativeMeta::default());
    let leaves = u64::from_le_bytes(file[48..56].try_into().unwrap());
    assert!(leaves >= 2, "{leaves} leaves");
    file
}

/// The offset an error names, checking that its message says it.
fn offset_of(e: &FileError) -> u64 {
    let offset = match e {
        FileError::Truncated { offset, .. }
        | FileError::Corrupt { offset, .. }
        | FileError::BadHeader { offset, .. }
        | FileError::Io { offset, .. } => *offset,
        other => panic!("unexpected error {other}"),
    };
    let text = e.to_string();
    assert!(text.contains(&format!("at byte {offset}")), "{text}");
    offset
}

#[test]
fn every_prefix_is_truncated() {
    let file = small_file();
    for cut in 0..file.len() {
        match OccupancyMap::read_native(&file[..cut]) {
            Err(e @ FileError::Truncated { .. }) => {
                assert!(offset_of(&e) as usize <= cut, "cut at {cut}: {e}")
            }
            Err(e) => panic!("cut at {cut}: unexpected error {e}"),
            Ok(_) => panic!("cut at {cut}: a truncated file was accepted"),
        }
    }
}

#[test]
fn every_bit_flip_is_an_error() {
    let file = small_file();
    for bit in 0..file.len() * 8 {
        let mut bad = file.clone();
        bad[bit / 8] ^= 1 << (bit % 8);
        match OccupancyMap::read_native(&bad[..]) {
            Ok(_) => panic!("flip of bit {bit} (byte {}) was accepted", bit / 8),
            Err(e) => assert!(offset_of(&e) as usize <= file.len(), "bit {bit}: {e}"),
        }
    }
}

/// Recomputes the header checksum after an edit.
fn reseal_header(file: &mut [u8]) {
    let crc = crc32fast::hash(&file[..76]);
    file[76..80].copy_from_slice(&crc.to_le_bytes());
}

/// Recomputes the checksum of the block at `at` after an edit.
fn reseal_block(file: &mut [u8], at: usize) {
    let n = u32::from_le_bytes(file[at + 4..at + 8].try_into().unwrap()) as usize;
    let crc = crc32fast::hash(&file[at..at + 8 + n]);
    file[at + 8 + n..at + 12 + n].copy_from_slice(&crc.to_le_bytes());
}

fn corrupt_at(bytes: &[u8]) -> (u64, String) {
    match OccupancyMap::read_native(bytes) {
        Err(e @ FileError::Corrupt { .. }) => (offset_of(&e), e.to_string()),
        other => panic!("expected a corrupt-file error, got {other:?}"),
    }
}

#[test]
fn wrong_magic_version_and_damage_are_named() {
    let file = small_file();
    // Another format, or a newer version of this one (with a valid checksum).
    let map = small_map();
    for other in [ot(&map), b"hello, world".to_vec()] {
        match OccupancyMap::read_native(&other[..]) {
            Err(e @ FileError::BadHeader { offset: 0, .. }) => {
                assert!(e.to_string().contains("not a Canopy map file"), "{e}")
            }
            other => panic!("expected a bad magic, got {other:?}"),
        }
    }
    assert!(matches!(
        OccupancyMap::read_ot(&file[..]),
        Err(FileError::BadMagic { .. })
    ));
    let mut newer = file.clone();
    newer[8..12].copy_from_slice(&2u32.to_le_bytes());
    reseal_header(&mut newer);
    match OccupancyMap::read_native(&newer[..]) {
        Err(e @ FileError::BadHeader { offset: 8, .. }) => {
            assert!(e.to_string().contains("version 2"), "{e}")
        }
        other => panic!("expected a version error, got {other:?}"),
    }
    // A depth, resolution or model value the engine cannot hold, with valid checksums.
    for (at, bytes) in [
        (12, 25u32.to_le_bytes().to_vec()),
        (12, 15u32.to_le_bytes().to_vec()),
        (16, (-0.1f64).to_le_bytes().to_vec()),
        (64, f32::NAN.to_le_bytes().to_vec()),
    ] {
        let mut bad = file.clone();
        bad[at..at + bytes.len()].copy_from_slice(&bytes);
        reseal_header(&mut bad);
        match OccupancyMap::read_native(&bad[..]) {
            Err(e @ FileError::BadHeader { .. }) => assert_eq!(offset_of(&e), at as u64),
            other => panic!("field at {at}: expected a bad header, got {other:?}"),
        }
    }
    // Bytes after the end.
    let mut longer = file.clone();
    longer.push(0);
    assert_eq!(corrupt_at(&longer).0, file.len() as u64);
    // A length field that lies: no allocation of it, an error at the field.
    let mut lying = file.clone();
    lying[84..88].copy_from_slice(&u32::MAX.to_le_bytes());
    assert_eq!(corrupt_at(&lying).0, 84);
    let mut lying = file.clone();
    lying[84..88].copy_from_slice(&(1u32 << 20).to_le_bytes());
    assert!(matches!(
        OccupancyMap::read_native(&lying[..]),
        Err(FileError::Truncated { offset: 88, .. })
    ));
    // A checksum mismatch names the block.
    let mut flipped = file.clone();
    flipped[100] ^= 4;
    let (at, text) = corrupt_at(&flipped);
    assert_eq!(at, 80);
    assert!(
        text.contains("checksum mismatch in a brick block"),
        "{text}"
    );
}

/// Records that pass their checksums but cannot be part of a map are refused, with the
/// offset of the record.
#[test]
fn impossible_records_are_refused() {
    let file = small_file();
    let bricks = u64::from_le_bytes(file[40..48].try_into().unwrap()) as usize;
    // The small file holds one brick block at 80 and one leaf block after it.
    let brick_block_len = u32::from_le_bytes(file[84..88].try_into().unwrap()) as usize;
    let leaf_block = 80 + 12 + brick_block_len;
    assert_eq!(
        u32::from_le_bytes(file[80..84].try_into().unwrap()) as usize,
        bricks,
        "one brick block"
    );
    let first_leaf = leaf_block + 8;
    let edit = |at: usize, bytes: &[u8], block: usize| {
        let mut bad = file.clone();
        bad[at..at + bytes.len()].copy_from_slice(bytes);
        reseal_block(&mut bad, block);
        corrupt_at(&bad)
    };
    // A brick outside the tree, a brick without known voxels, a NaN value.
    let (at, text) = edit(88, &(1i32 << 20).to_le_bytes(), 80);
    assert_eq!((at, text.contains("outside")), (88, true), "{text}");
    let (at, text) = edit(100, &[0u8; 64], 80);
    assert_eq!((at, text.contains("no known voxel")), (100, true), "{text}");
    let (at, _) = edit(164, &f32::NAN.to_le_bytes(), 80);
    assert_eq!(at, 164);
    // The second brick made a copy of the first.
    let first = 76
        + 4 * {
            let mut n = 0;
            for z in 0..8 {
                let w = u64::from_le_bytes(file[100 + 8 * z..108 + 8 * z].try_into().unwrap());
                n += w.count_ones() as usize;
            }
            n
        };
    let second = 88 + first;
    let coord: Vec<u8> = file[88..100].to_vec();
    let (at, text) = edit(second, &coord, 80);
    assert_eq!(
        (at as usize, text.contains("twice")),
        (second, true),
        "{text}"
    );
    // A leaf below brick level, a misaligned leaf, a leaf over a brick.
    let (at, _) = edit(first_leaf + 12, &14u32.to_le_bytes(), leaf_block);
    assert_eq!(at as usize, first_leaf + 12);
    let key = i32::from_le_bytes(file[first_leaf..first_leaf + 4].try_into().unwrap());
    let (at, text) = edit(first_leaf, &(key + 1).to_le_bytes(), leaf_block);
    assert_eq!(
        (at as usize, text.contains("corner")),
        (first_leaf, true),
        "{text}"
    );
    let mut over = Vec::new();
    for a in 0..3 {
        let c = i32::from_le_bytes(file[88 + 4 * a..92 + 4 * a].try_into().unwrap());
        over.extend_from_slice(&(c << 3).to_le_bytes());
    }
    over.extend_from_slice(&13u32.to_le_bytes());
    let (at, text) = edit(first_leaf, &over, leaf_block);
    assert_eq!(
        (at as usize, text.contains("overlaps")),
        (first_leaf, true),
        "{text}"
    );
}

/// A writer that takes `left` bytes, then fails.
struct FailingWriter {
    left: usize,
}

impl std::io::Write for FailingWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        if self.left == 0 {
            return Err(std::io::Error::other("disk full"));
        }
        let n = buf.len().min(self.left);
        self.left -= n;
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// A reader that hands out one byte per call.
struct Trickle<'a>(&'a [u8]);

impl std::io::Read for Trickle<'_> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        match (self.0.split_first(), buf.first_mut()) {
            (Some((&b, rest)), Some(out)) => {
                *out = b;
                self.0 = rest;
                Ok(1)
            }
            _ => Ok(0),
        }
    }
}

/// Streams: a writer's failure names the offset of the write that failed; a reader that
/// gives one byte at a time reads the same map.
#[test]
fn streams_fail_and_trickle_cleanly() {
    let map = small_map();
    let file = native(&map, NativeMeta::default());
    assert!(file.len() > 1 << 16, "{} bytes: one block only", file.len());
    for left in [0, 79, 80, 81, 70_000, file.len() - 1] {
        match map.write_native(FailingWriter { left }, NativeMeta::default()) {
            Err(FileError::Io { offset, .. }) => {
                assert!(offset as usize <= left, "{left}: offset {offset}")
            }
            other => panic!("{left} bytes of room: expected an I/O error, got {other:?}"),
        }
    }
    let (back, _) = OccupancyMap::read_native(Trickle(&file)).unwrap();
    assert_eq!(back.count_differing_voxels(&map), Some(0));
}

/// Damage with the checksums recomputed (as a crafted file would carry) reaches the
/// record checks: it never panics, and a file that still reads is a map that writes back
/// to a file reading as the same map.
#[test]
fn resealed_damage_never_panics() {
    let file = small_file();
    let mut blocks = Vec::new();
    let mut at = 80;
    while at < file.len() {
        let n = u32::from_le_bytes(file[at + 4..at + 8].try_into().unwrap()) as usize;
        blocks.push((at, n));
        at += 12 + n;
    }
    let mut s = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = move || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (s >> 33) as usize
    };
    let (mut read, mut refused) = (0, 0);
    for _ in 0..3000 {
        let mut bad = file.clone();
        let target = next() % (blocks.len() + 1);
        for _ in 0..1 + next() % 4 {
            let (i, bit) = match target.checked_sub(1).map(|b| blocks[b]) {
                None => (12 + next() % 64, next() % 8),
                Some((at, n)) => (at + 8 + next() % n, next() % 8),
            };
            bad[i] ^= 1 << bit;
        }
        match target.checked_sub(1).map(|b| blocks[b]) {
            None => reseal_header(&mut bad),
            Some((at, _)) => reseal_block(&mut bad, at),
        }
        match OccupancyMap::read_native(&bad[..]) {
            Ok((map, meta)) => {
                read += 1;
                let again = native(&map, meta);
                let (back, _) = OccupancyMap::read_native(&again[..]).unwrap();
                assert_eq!(back.count_differing_voxels(&map), Some(0));
                assert!(native(&back, meta) == again, "native bytes changed");
            }
            Err(e) => {
                refused += 1;
                offset_of(&e);
            }
        }
    }
    assert!(read > 0 && refused > 0, "{read} read, {refused} refused");
}

/// Swaps the records `[a, b)` and `[b, c)` of a file and reseals the block at `block`.
fn swapped(file: &[u8], (a, b, c): (usize, usize, usize), block: usize) -> Vec<u8> {
    let mut out = file.to_vec();
    out[a..c].copy_from_slice(&[&file[b..c], &file[a..b]].concat());
    reseal_block(&mut out, block);
    out
}

/// Bytes of the brick record at `at` (76 fixed bytes and its values).
fn brick_len(file: &[u8], at: usize) -> usize {
    let known: u32 = (0..8)
        .map(|z| {
            let w = u64::from_le_bytes(file[at + 12 + 8 * z..at + 20 + 8 * z].try_into().unwrap());
            w.count_ones()
        })
        .sum();
    76 + 4 * known as usize
}

/// Records out of the tree's depth-first order: the reader refuses them at the offset of
/// the first record out of place (its bottom-up build depends on the order), while the naive
/// reference, which places records one at a time, reads the same map as from the file in
/// order. So the order check is what stands between a shuffled file and a wrong map.
#[test]
fn records_out_of_order_are_refused() {
    let file = small_file();
    let (map, _) = OccupancyMap::read_native(&file[..]).unwrap();
    let brick_block_len = u32::from_le_bytes(file[84..88].try_into().unwrap()) as usize;
    let leaf_block = 80 + 12 + brick_block_len;
    let first = 88;
    let second = first + brick_len(&file, first);
    let third = second + brick_len(&file, second);
    let leaf = leaf_block + 8;
    for (what, bad, at) in [
        (
            "two bricks",
            swapped(&file, (first, second, third), 80),
            first + (third - second),
        ),
        (
            "two leaves",
            swapped(&file, (leaf, leaf + 20, leaf + 40), leaf_block),
            leaf + 20,
        ),
    ] {
        let (offset, text) = corrupt_at(&bad);
        assert_eq!(offset as usize, at, "{what}: {text}");
        assert!(text.contains("depth-first order"), "{what}: {text}");
        let (naive, _) = read_native_naive(&bad[..]).unwrap();
        assert_eq!(naive.count_differing_voxels(&map), Some(0), "{what}");
    }
}

/// A tiny xorshift generator for the crafted files.
struct Rng(u64);

impl Rng {
    fn below(&mut self, n: u64) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0 % n
    }
}

/// What a crafted file holds, in the tree's depth-first order.
#[derive(Default)]
struct Records {
    /// Brick coordinate, known mask, values.
    bricks: Vec<([i32; 3], [u64; 8], Vec<f32>)>,
    /// Lowest voxel key, depth, value.
    leaves: Vec<([i32; 3], u32, f32)>,
}

const DEPTH: u32 = 16;
const BRICK_DEPTH: u32 = DEPTH - 3;

/// Random records below the node at depth `t` whose lowest offset key (key + 2^15) is `u`:
/// values from a few, so that uniform bricks and eight equal sibling leaves (which the
/// writer would have pruned) are common.
fn craft(rng: &mut Rng, t: u32, u: [i64; 3], out: &mut Records) {
    const VALUES: [f32; 3] = [-1.25, 0.5, 2.0];
    let key = u.map(|c| (c - (1 << (DEPTH - 1))) as i32);
    let value = |rng: &mut Rng| VALUES[rng.below(3) as usize];
    let pick = rng.below(10);
    if t == BRICK_DEPTH {
        match pick {
            0..=1 => {}
            2..=3 => out.leaves.push((key, t, value(rng))),
            _ => {
                let full = rng.below(3) == 0;
                let known: [u64; 8] = std::array::from_fn(|_| {
                    if full {
                        u64::MAX
                    } else {
                        rng.0 ^= rng.0 << 13;
                        rng.0 ^= rng.0 >> 7;
                        rng.0 ^= rng.0 << 17;
                        rng.0 & rng.0.rotate_left(23)
                    }
                });
                let n = known.iter().map(|w| w.count_ones()).sum::<u32>();
                if n == 0 {
                    return;
                }
                let one = value(rng);
                let values = (0..n)
                    .map(|_| if full { one } else { value(rng) })
                    .collect();
                out.bricks.push((key.map(|c| c >> 3), known, values));
            }
        }
        return;
    }
    match pick {
        0..=1 => {}
        2 => out.leaves.push((key, t, value(rng))),
        3 => {
            let v = value(rng);
            spelled_out(rng, t, u, v, out);
        }
        _ => {
            let half = 1i64 << (DEPTH - t - 1);
            for i in 0..8 {
                let c = [0, 1, 2].map(|a| u[a] + ((i >> a) & 1) as i64 * half);
                craft(rng, t + 1, c, out);
            }
        }
    }
}

/// The node at depth `t` with lowest offset key `u`, all of it `v`, written as its eight
/// children (each a leaf, spelled out in turn, or a whole brick): what a leaf of depth `t`
/// would be after pruning.
fn spelled_out(rng: &mut Rng, t: u32, u: [i64; 3], v: f32, out: &mut Records) {
    let half = 1i64 << (DEPTH - t - 1);
    for i in 0..8 {
        let c = [0, 1, 2].map(|a| u[a] + ((i >> a) & 1) as i64 * half);
        let key = c.map(|c| (c - (1 << (DEPTH - 1))) as i32);
        match (t + 1 == BRICK_DEPTH, rng.below(2)) {
            (true, 0) => out
                .bricks
                .push((key.map(|c| c >> 3), [u64::MAX; 8], vec![v; 512])),
            (false, 0) => spelled_out(rng, t + 1, c, v, out),
            _ => out.leaves.push((key, t + 1, v)),
        }
    }
}

/// A native file of `records` with a valid header and checksums (blocks of 50 records).
fn encode(records: &Records) -> Vec<u8> {
    let model = SensorModel::default();
    let mut h = Vec::new();
    h.extend_from_slice(&NATIVE_MAGIC);
    h.extend_from_slice(&NATIVE_VERSION.to_le_bytes());
    h.extend_from_slice(&DEPTH.to_le_bytes());
    h.extend_from_slice(&0.1f64.to_le_bytes());
    h.extend_from_slice(&7u64.to_le_bytes());
    h.extend_from_slice(&3u64.to_le_bytes());
    h.extend_from_slice(&(records.bricks.len() as u64).to_le_bytes());
    h.extend_from_slice(&(records.leaves.len() as u64).to_le_bytes());
    for v in [
        model.hit,
        model.miss,
        model.clamp_min,
        model.clamp_max,
        model.occupancy_threshold,
    ] {
        h.extend_from_slice(&v.to_bits().to_le_bytes());
    }
    h.extend_from_slice(&[0; 4]);
    reseal_header(&mut h);
    let mut blocks = |payloads: Vec<Vec<u8>>| {
        for chunk in payloads.chunks(50) {
            let at = h.len();
            let body = chunk.concat();
            h.extend_from_slice(&(chunk.len() as u32).to_le_bytes());
            h.extend_from_slice(&(body.len() as u32).to_le_bytes());
            h.extend_from_slice(&body);
            h.extend_from_slice(&[0; 4]);
            reseal_block(&mut h, at);
        }
    };
    blocks(
        records
            .bricks
            .iter()
            .map(|(c, known, values)| {
                let mut r = Vec::new();
                c.iter().for_each(|v| r.extend_from_slice(&v.to_le_bytes()));
                known
                    .iter()
                    .for_each(|w| r.extend_from_slice(&w.to_le_bytes()));
                values
                    .iter()
                    .for_each(|v| r.extend_from_slice(&v.to_le_bytes()));
                r
            })
            .collect(),
    );
    blocks(
        records
            .leaves
            .iter()
            .map(|(k, t, v)| {
                let mut r = Vec::new();
                k.iter().for_each(|c| r.extend_from_slice(&c.to_le_bytes()));
                r.extend_from_slice(&t.to_le_bytes());
                r.extend_from_slice(&v.to_le_bytes());
                r
            })
            .collect(),
    );
    h
}

/// Crafted files in the depth-first order but not canonical (uniform bricks, eight equal
/// sibling leaves, pruned nodes up several levels): both readers prune them to the same
/// map. Some of the subtrees sit at the tree's corners, some in the middle.
#[test]
fn crafted_files_read_as_the_naive_reader_reads_them() {
    let mut rng = Rng(0x2545_f491_4f6c_dd1d);
    let (mut pruned, mut leaves, mut bricks) = (0, 0, 0);
    for case in 0..300 {
        let mut records = Records::default();
        // One or two subtrees 1 to 3 levels above the bricks, in increasing order.
        let top = BRICK_DEPTH - 1 - rng.below(3) as u32;
        let edge = 1i64 << (DEPTH - top);
        let cells = 1i64 << top;
        let mut starts: Vec<i64> = (0..1 + rng.below(2))
            .map(|_| match rng.below(3) {
                0 => 0,
                1 => cells - 1,
                _ => rng.below(cells as u64) as i64,
            })
            .collect();
        starts.sort_unstable();
        starts.dedup();
        for s in starts {
            // The same cell on every axis, so that the cells' order is their depth-first one.
            craft(&mut rng, top, [s * edge; 3], &mut records);
        }
        let file = encode(&records);
        let map = same_as_naive(&file, &format!("crafted file {case}"));
        if native(
            &map,
            NativeMeta {
                map_version: 7,
                frames: 3,
            },
        ) != file
        {
            pruned += 1;
        }
        leaves += records.leaves.len();
        bricks += records.bricks.len();
    }
    assert!(
        pruned > 50 && leaves > 1000 && bricks > 1000,
        "{pruned} files pruned, {leaves} leaves, {bricks} bricks"
    );
}

/// A root that is one leaf, written as such or as its eight children (which prune into it).
#[test]
fn a_root_leaf_reads_as_the_naive_reader_reads_it() {
    let h = 1i32 << (DEPTH - 1);
    let mut root = Records::default();
    root.leaves.push(([-h; 3], 0, -1.25));
    let mut children = Records::default();
    for i in 0..8 {
        let key = [0, 1, 2].map(|a| -h + ((i >> a) & 1) * h);
        children.leaves.push((key, 1, -1.25));
    }
    let a = same_as_naive(&encode(&root), "a root leaf");
    let b = same_as_naive(&encode(&children), "eight equal leaves under the root");
    assert_eq!(a.count_differing_voxels(&b), Some(0));
    assert_eq!((a.stats().nodes, b.stats().nodes), (1, 1));
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(40))]

    /// Random maps (fills of a few values, so that bricks and nodes prune; rays; sometimes
    /// grown to 17 levels or more by a fill far out) round-trip, and both readers read the
    /// same map from their files.
    #[test]
    fn random_maps_read_as_the_naive_reader_reads_them(
        fills in prop::collection::vec(fill_in(40, 40), 1..10),
        rays in prop::collection::vec(prop::array::uniform3(-6.0f32..6.0), 0..200),
        far in prop_oneof![Just(None), (1i32..400).prop_map(|k| Some(k * 1000))],
    ) {
        let mut map = OccupancyMap::new(0.1).unwrap();
        for f in &fills {
            let hi = std::array::from_fn(|i| f.lo[i] + f.size[i] - 1);
            map.fill_keys(f.lo, hi, f.value).unwrap();
        }
        insert(&mut map, &rays, [0.3, -0.2, 0.1], None).unwrap();
        if let Some(k) = far {
            map.fill_keys([k, -k, 5], [k + 9, -k + 9, 20], -1.0).unwrap();
        }
        round_trip(&map, &format!("{} fills, {} rays, far {far:?}", fills.len(), rays.len()));
    }
}
