//! OctoMap windows of a grown map (issue 15, part 2): a real VLP-16 sweep ingested over gRPC
//! in parts, with poses 5 km from the origin, grows the map past OctoMap's cube; the window
//! exported around them must be, byte for byte (but for its comment line), the map
//! OctoMap's `graph2tree` builds from the same rays moved near the origin by the returned
//! shift, and OctoMap's own tools must read it.
//!
//! Exactness: rays 5 km out and near the origin round alike only where every coordinate and
//! difference is exact in f32. So the points and origins are quantized to 2^-10 m (exact in
//! f32 below 8 km), the poses have identity rotations, the resolution is 0.125 m and the
//! shift is a multiple of 1024 voxels (128 m): every sum the ray walk does is then the same
//! number in both frames.

use std::collections::HashMap;
use std::path::Path;
use std::process::Command;

use canopy_client::map_client::WindowExport;
use canopy_client::recording::{self, write_graph, Frame, Pose, RecordingError};
use canopy_client::{IngestOptions, MapClient, MapFormat};
use canopy_server::map::reference::ReferenceMap;
use canopy_server::map::{OccupancyMap, OCTOMAP_DEPTH};
use canopy_server::service::ServiceConfig;
use canopy_tests::{data_dir, graph2tree, octomap_tool, workspace_binary};
use tonic::Code;

use crate::service::{bounded, Server};

const RES: f64 = 0.125;
/// Where the sweep is moved: about 5 km out (exact in f32 at 2^-10 m).
const FAR_M: [f32; 3] = [5000.0, -1200.5, 30.25];
/// Frames: the VLP-16 sweep cut into this many parts, each seen from its own origin.
const PARTS: usize = 3;

/// `v` rounded to a multiple of 2^-10.
fn quantize(v: f32) -> f32 {
    ((f64::from(v) * 1024.0).round() / 1024.0) as f32
}

/// The VLP-16 sweep as [`PARTS`] identity-rotation frames: its quantized world points,
/// each part seen from the quantized sensor origin moved by `[0.5, -0.25, 0.125] × i` m
/// (so that the parts' rays cross) and then by `offset` (metres).
fn frames(offset: [f32; 3]) -> Vec<Frame> {
    let path = data_dir().join("velodyne_vlp16/scans.graph");
    let sweep = recording::open(&path).unwrap().next().unwrap().unwrap();
    let o = sweep.origin_world().map(quantize);
    let points: Vec<[f32; 3]> = sweep
        .points_world()
        .iter()
        .map(|p| p.map(quantize))
        .collect();
    points
        .chunks(points.len().div_ceil(PARTS))
        .enumerate()
        .map(|(i, part)| {
            let step = [0.5, -0.25, 0.125].map(|s: f32| s * i as f32);
            let origin: [f32; 3] = std::array::from_fn(|a| o[a] + step[a]);
            Frame {
                seq: i as u64,
                pose: Pose {
                    translation_m: std::array::from_fn(|a| origin[a] + offset[a]),
                    rotation_wxyz: [1.0, 0.0, 0.0, 0.0],
                },
                points_sensor: part
                    .iter()
                    .map(|p| std::array::from_fn(|a| p[a] - origin[a]))
                    .collect(),
            }
        })
        .collect()
}

/// The file without its second line (the window comment).
fn without_comment(file: &[u8]) -> Vec<u8> {
    let first = file.iter().position(|&b| b == b'\n').unwrap() + 1;
    let second = first + file[first..].iter().position(|&b| b == b'\n').unwrap() + 1;
    [&file[..first], &file[second..]].concat()
}

/// Every known voxel of a map, by key, as log-odds bits.
fn voxels(map: &OccupancyMap) -> HashMap<[i32; 3], u32> {
    let reference = ReferenceMap::from_map(map).unwrap();
    let voxels = reference.voxels.into_iter();
    voxels.map(|(k, v)| (k, v.to_bits())).collect()
}

/// OctoMap's `convert_octree IN OUT.ot`: OctoMap reads the file and writes it as `.ot`.
fn convert_octree(input: &Path, output: &Path) -> Vec<u8> {
    octomap_tool("convert_octree", &[input.as_ref(), output.as_ref()]);
    std::fs::read(output).unwrap()
}

async fn window(client: &MapClient, format: MapFormat, centre: [f64; 3]) -> WindowExport {
    client.export_window(format, centre).await.unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_window_of_a_grown_map_is_octomaps_map_of_the_shifted_rays() {
    bounded(async {
        let server = Server::start(ServiceConfig::default()).await;
        let url = format!("http://{}", server.addr);
        let client = MapClient::connect(&url).await.unwrap();
        client.reset(Some(RES)).await.unwrap();
        let far = frames(FAR_M);
        let stream: Vec<Result<Frame, RecordingError>> = far.iter().cloned().map(Ok).collect();
        let summary = client
            .ingest(stream, &IngestOptions::default(), |_| {})
            .await
            .unwrap();
        assert_eq!(summary.frames, PARTS as u64);
        let info = client.info().await.unwrap();
        assert!(info.tree_depth > OCTOMAP_DEPTH, "depth {}", info.tree_depth);

        let centre = far[0].pose.translation_m.map(f64::from);
        let ot = window(&client, MapFormat::Ot, centre).await;
        let bt = window(&client, MapFormat::Bt, centre).await;
        let shift = ot.shift_voxels;
        println!(
            "window around {centre:?} of a {}-level map: shift {shift:?} voxels = {:?} m, \
             {} voxels left out; .ot {} bytes, .bt {} bytes",
            info.tree_depth,
            ot.shift_m,
            ot.left_out_voxels,
            ot.bytes.len(),
            bt.bytes.len()
        );
        assert_eq!((bt.shift_voxels, bt.shift_m), (shift, ot.shift_m));
        for a in 0..3 {
            assert_eq!(shift[a] % 1024, 0, "axis {a}: {shift:?}");
            assert_eq!(ot.shift_m[a], shift[a] as f64 * RES);
            let k = (centre[a] / RES).floor() as i64 + shift[a];
            assert!(
                (-512..512).contains(&k),
                "axis {a}: the centre lands at key {k}"
            );
        }
        // The sweep reaches less than 4 km: all of it is inside the window.
        assert_eq!((ot.left_out_voxels, bt.left_out_voxels), (0, 0));
        let comment = format!(
            "# canopy window: shift_voxels {} {} {} shift_m {} {} {} left_out_voxels 0\n",
            shift[0], shift[1], shift[2], ot.shift_m[0], ot.shift_m[1], ot.shift_m[2]
        );
        let second_line = |f: &[u8]| {
            let s = String::from_utf8_lossy(f);
            s.split_inclusive('\n')
                .nth(1)
                .unwrap_or_default()
                .to_owned()
        };
        assert_eq!(second_line(&ot.bytes), comment);
        assert_eq!(second_line(&bt.bytes), comment);

        // OctoMap's map of the same rays, moved near the origin by the shift.
        let dir = tempfile::tempdir().unwrap();
        let shift_f32 = ot.shift_m.map(|s| s as f32);
        let near = frames(std::array::from_fn(|a| FAR_M[a] + shift_f32[a]));
        let graph = dir.path().join("near.graph");
        write_graph(std::fs::File::create(&graph).unwrap(), &near).unwrap();
        let (ref_bt, ref_ot) = graph2tree(&graph, dir.path(), RES);

        let theirs = OccupancyMap::read_ot(std::fs::read(&ref_ot).unwrap().as_slice()).unwrap();
        let ours = OccupancyMap::read_ot(ot.bytes.as_slice()).unwrap();
        let differing = ours.count_differing_voxels(&theirs).unwrap();
        println!(
            "{} leaves in the window, OctoMap {}; {differing} differing voxels",
            ours.stats().leaves,
            theirs.stats().leaves
        );
        assert_eq!(differing, 0, "the window differs from OctoMap's map");
        assert!(
            without_comment(&ot.bytes) == std::fs::read(&ref_ot).unwrap(),
            ".ot bytes differ from graph2tree's (but for the comment line)"
        );
        assert!(
            without_comment(&bt.bytes) == std::fs::read(&ref_bt).unwrap(),
            ".bt bytes differ from graph2tree's (but for the comment line)"
        );

        // OctoMap's own tools read the window files (the comment line included) into the
        // tree they read from graph2tree's files.
        for (name, bytes, reference) in [("w.ot", &ot.bytes, &ref_ot), ("w.bt", &bt.bytes, &ref_bt)]
        {
            let path = dir.path().join(name);
            std::fs::write(&path, bytes).unwrap();
            let mine = convert_octree(&path, &dir.path().join(format!("{name}.conv.ot")));
            let theirs = convert_octree(reference, &dir.path().join(format!("{name}.ref.ot")));
            assert!(mine == theirs, "{name}: OctoMap reads a different tree");
        }
        octomap_tool(
            "compare_octrees",
            &[dir.path().join("w.ot").as_ref(), ref_ot.as_ref()],
        );

        // A centre 4.1 km along x from the sweep: the window's +x border cuts it. It
        // holds exactly the first window's voxels inside it, moved by the shifts' difference,
        // and counts the others as left out.
        let edge_centre = [centre[0] - 4100.0, centre[1], centre[2]];
        let cut = window(&client, MapFormat::Ot, edge_centre).await;
        let full = voxels(&ours);
        let d: [i64; 3] = std::array::from_fn(|a| cut.shift_voxels[a] - shift[a]);
        let mut expected = HashMap::new();
        let mut left_out = 0u64;
        for (k, v) in &full {
            let s: [i64; 3] = std::array::from_fn(|a| i64::from(k[a]) + d[a]);
            if s.iter().all(|c| (-32_768..32_768).contains(c)) {
                expected.insert(s.map(|c| c as i32), *v);
            } else {
                left_out += 1;
            }
        }
        println!(
            "window at 4.1 km: shift {:?}, {} of {} voxels left out",
            cut.shift_voxels,
            cut.left_out_voxels,
            full.len()
        );
        assert!(
            left_out > 0 && !expected.is_empty(),
            "the border does not cut the sweep"
        );
        assert_eq!(cut.left_out_voxels, left_out);
        let cut_map = OccupancyMap::read_ot(cut.bytes.as_slice()).unwrap();
        assert!(
            voxels(&cut_map) == expected,
            "the cut window's voxels differ"
        );

        // `canopy export --window-centre` prints the shift and writes the same file.
        let cli = dir.path().join("cli.bt");
        let centre_arg = format!("{},{},{}", centre[0], centre[1], centre[2]);
        let out = Command::new(workspace_binary("canopy", "canopy-client"))
            .args(["--server", &url, "export", "--out"])
            .arg(&cli)
            .args(["--window-centre", &centre_arg])
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "{stdout}{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let printed = format!(
            "window shift     [{}, {}, {}] voxels = [{}, {}, {}] m",
            shift[0], shift[1], shift[2], ot.shift_m[0], ot.shift_m[1], ot.shift_m[2]
        );
        assert!(stdout.contains(&printed), "{stdout}");
        assert!(
            stdout.contains("left out         0 known voxels"),
            "{stdout}"
        );
        assert!(std::fs::read(&cli).unwrap() == bt.bytes);

        // Bad input: a non-finite centre names its axis; a native file takes no window;
        // without a centre the grown map is still refused as .ot.
        let e = client
            .export_window(MapFormat::Ot, [0.0, f64::NAN, 0.0])
            .await
            .unwrap_err();
        assert_eq!(e.code(), Some(Code::InvalidArgument), "{e}");
        assert!(e.to_string().contains("window_centre_m.y"), "{e}");
        let e = client
            .export_window(MapFormat::Native, centre)
            .await
            .unwrap_err();
        assert_eq!(e.code(), Some(Code::InvalidArgument), "{e}");
        assert!(e.to_string().contains("window_centre_m"), "{e}");
        let e = client.export(MapFormat::Ot).await.unwrap_err();
        assert_eq!(e.code(), Some(Code::FailedPrecondition), "{e}");
        server.stop().await;
    })
    .await;
}
