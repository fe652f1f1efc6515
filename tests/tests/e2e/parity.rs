//! OctoMap parity on every real recording: the map Canopy builds from a scan graph must be
//! the map OctoMap's `graph2tree` builds, voxel for voxel and byte for byte.

use std::fs::File;
use std::io::BufReader;

use canopy_client::recording;
use canopy_server::map::{InsertMode, OccupancyMap, Scan};
use canopy_tests::{data_dir, graph2tree, RECORDINGS};

/// What `canopy-server build-map` does: stream the recording's frames into the engine.
fn build(input: &std::path::Path) -> OccupancyMap {
    let mut map = OccupancyMap::new(0.1).unwrap();
    for frame in recording::open(input).unwrap() {
        let frame = frame.unwrap();
        let scan = Scan::world(frame.points_world(), frame.origin_world());
        map.insert_scan(&scan, InsertMode::fastest()).unwrap();
    }
    map
}

fn parity(name: &str) {
    let dir = tempfile::tempdir().unwrap();
    let graph = data_dir().join(name).join("scans.graph");
    let (ref_bt, ref_ot) = graph2tree(&graph, dir.path(), 0.1);
    let ours = build(&graph);

    // Voxel by voxel: OctoMap's full-probability map read back with Canopy's reader.
    let theirs = OccupancyMap::read_ot(BufReader::new(File::open(&ref_ot).unwrap())).unwrap();
    let differing = ours.count_differing_voxels(&theirs).unwrap();
    let (a, b) = (ours.stats(), theirs.stats());
    println!(
        "{name}: {} nodes, {} leaves; OctoMap {} nodes, {} leaves; {differing} differing voxels",
        a.nodes, a.leaves, b.nodes, b.leaves
    );
    assert_eq!(differing, 0, "{name}: voxels differ from OctoMap's map");
    assert_eq!((a.nodes, a.leaves), (b.nodes, b.leaves));

    // Byte for byte: Canopy's .ot and .bt against graph2tree's files.
    let mut ot = Vec::new();
    ours.write_ot(&mut ot).unwrap();
    assert!(
        ot == std::fs::read(&ref_ot).unwrap(),
        "{name}: .ot bytes differ"
    );
    let mut bt = Vec::new();
    ours.write_bt(&mut bt).unwrap();
    assert!(
        bt == std::fs::read(&ref_bt).unwrap(),
        "{name}: .bt bytes differ"
    );

    // OctoMap's .bt read back: the same occupancy everywhere (values become the clamps).
    let ml = OccupancyMap::read_bt(BufReader::new(File::open(&ref_bt).unwrap())).unwrap();
    let mut bt2 = Vec::new();
    ml.write_bt(&mut bt2).unwrap();
    assert!(bt2 == bt, "{name}: .bt read and written again differs");
}

#[test]
fn velodyne_vlp16_matches_octomap() {
    parity(RECORDINGS[0]);
}

#[test]
fn octomap_scan_matches_octomap() {
    parity(RECORDINGS[1]);
}

#[test]
fn ouster_os1_128_matches_octomap() {
    parity(RECORDINGS[2]);
}

/// The KITTI layout describes the same rays as the graph. OctoMap's scan gives the same
/// world points to the bit, so the same map. The other two store their poses as matrices
/// whose f32 rotation moves points by up to 6e-8 m (VLP-16) and 3e-5 m (Ouster), so a
/// handful of voxels on key boundaries may differ.
#[test]
fn kitti_layout_gives_the_graphs_map() {
    for name in RECORDINGS {
        let dir = data_dir().join(name);
        let from_graph = build(&dir.join("scans.graph"));
        let from_kitti = build(&dir);
        let differing = from_graph.count_differing_voxels(&from_kitti).unwrap();
        let known = from_graph.stats().leaves;
        println!("{name}: {differing} voxels differ between the graph and KITTI layouts");
        if name != "octomap_scan" {
            assert!(
                differing * 10_000 < known,
                "{name}: {differing} differing voxels"
            );
        } else {
            assert_eq!(differing, 0, "{name}");
        }
    }
}
