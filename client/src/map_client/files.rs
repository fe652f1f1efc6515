//! [`MapClient`]'s whole-map calls: export (whole, or OctoMap's cube around a point), import
//! and reset.

use canopy_proto::v1 as pb;
use tokio_stream::StreamExt as _;

use super::{
    bad, vec3_from_proto, vec3_to_proto, ClientError, MapClient, MapFormat, MapInfo, Result,
    WindowExport, IMPORT_CHUNK_BYTES,
};

impl MapClient {
    /// The whole map as a file in `format` (the bytes of a `.bt`, `.ot` or `.cmap` file).
    /// An export that fails over in mid-stream starts again on the next server.
    ///
    /// # Errors
    /// [`ClientError::Rpc`] (e.g. `FailedPrecondition` for a map grown past OctoMap's
    /// bounds, in `.bt`/`.ot`).
    pub async fn export(&self, format: MapFormat) -> Result<Vec<u8>> {
        self.export_file(format, None).await.map(|(bytes, _)| bytes)
    }

    /// OctoMap's 16-level cube around `centre_world_m`, shifted near the origin by a whole
    /// number of voxels, as a `.bt` or `.ot` file (`format`): a map of any depth can be
    /// exported this way. The server picks the shift (a multiple of 1024 voxels per axis,
    /// see `ExportMapRequest.window_centre_m` in the proto) and says it, and how many known
    /// voxels lie outside the cube, in the reply and in the file's second (comment) line.
    ///
    /// # Errors
    /// [`ClientError::Rpc`] (`InvalidArgument` for a non-finite centre, naming the axis, or
    /// for [`MapFormat::Native`]); [`ClientError::BadResponse`] for a reply without the
    /// window's description.
    pub async fn export_window(
        &self,
        format: MapFormat,
        centre_world_m: [f64; 3],
    ) -> Result<WindowExport> {
        let (bytes, window) = self.export_file(format, Some(centre_world_m)).await?;
        let missing = |what: &str| {
            ClientError::bad_response(
                "ExportMap",
                format!("the first chunk of a window export has no {what}"),
            )
        };
        let pb::ExportWindow {
            shift_voxels,
            shift_m,
            left_out_voxels,
        } = window.ok_or_else(|| missing("window"))?;
        let pb::VoxelOffset { x, y, z } =
            shift_voxels.ok_or_else(|| missing("window.shift_voxels"))?;
        let shift_m = shift_m.ok_or_else(|| missing("window.shift_m"))?;
        Ok(WindowExport {
            bytes,
            shift_voxels: [x, y, z],
            shift_m: vec3_from_proto(&shift_m),
            left_out_voxels,
        })
    }

    /// The file of one `ExportMap` call, and the window its first chunk describes.
    async fn export_file(
        &self,
        format: MapFormat,
        centre_world_m: Option<[f64; 3]>,
    ) -> Result<(Vec<u8>, Option<pb::ExportWindow>)> {
        const RPC: &str = "ExportMap";
        let request = pb::ExportMapRequest {
            min_map_version: self.read_floor(),
            format: format.to_proto().into(),
            window_centre_m: centre_world_m.map(vec3_to_proto),
        };
        self.failover(RPC, |server| {
            let mut map = server.map.clone();
            async move {
                let mut chunks = map.export_map(request).await?.into_inner();
                let mut out = Vec::new();
                let mut window = None;
                let mut first = true;
                while let Some(chunk) = chunks.next().await {
                    let chunk = chunk?;
                    if std::mem::take(&mut first) {
                        window = chunk.window;
                    }
                    out.extend_from_slice(&chunk.data);
                }
                Ok((out, window))
            }
        })
        .await
    }

    /// Replaces the map with the OctoMap file `bytes` (`.bt` or `.ot` per `format`), sent
    /// in [`IMPORT_CHUNK_BYTES`] chunks. Returns the new map's description; its version
    /// raises the read floor.
    ///
    /// # Errors
    /// [`ClientError::Rpc`] (e.g. `InvalidArgument` for a corrupt file, naming the byte
    /// offset); [`ClientError::BadResponse`] as for [`MapClient::info`].
    pub async fn import(&self, format: MapFormat, bytes: &[u8]) -> Result<MapInfo> {
        const RPC: &str = "ImportMap";
        let mut chunks: Vec<pb::FileChunk> = bytes
            .chunks(IMPORT_CHUNK_BYTES)
            .map(|data| pb::FileChunk {
                format: pb::MapFormat::Unspecified.into(),
                data: data.to_vec(),
                window: None,
            })
            .collect();
        match chunks.first_mut() {
            Some(chunk) => chunk.format = format.to_proto().into(),
            // An empty file still says its format (the server rejects it as truncated).
            None => chunks.push(pb::FileChunk {
                format: format.to_proto().into(),
                data: Vec::new(),
                window: None,
            }),
        }
        let response = self
            .failover(RPC, |server| {
                let mut map = server.map.clone();
                let chunks = chunks.clone();
                async move { map.import_map(tokio_stream::iter(chunks)).await }
            })
            .await?
            .into_inner();
        self.raise_read_floor(response.map_version);
        MapInfo::try_from(response).map_err(|e| bad(RPC, &e))
    }

    /// Empties the map, at a new resolution (metres) if given, else at the current one.
    /// Returns the new map's description; its version raises the read floor.
    ///
    /// # Errors
    /// [`ClientError::InvalidArgument`] for a resolution that is not positive and finite
    /// (nothing is sent); [`ClientError::Rpc`]; [`ClientError::BadResponse`] as for
    /// [`MapClient::info`].
    pub async fn reset(&self, resolution_m: Option<f64>) -> Result<MapInfo> {
        const RPC: &str = "ResetMap";
        if let Some(r) = resolution_m {
            if !(r.is_finite() && r > 0.0) {
                return Err(ClientError::InvalidArgument {
                    field: "resolution_m",
                    reason: format!("{r} is not a positive finite resolution"),
                });
            }
        }
        // 0 on the wire means "keep the current resolution".
        let request = pb::ResetMapRequest {
            resolution_m: resolution_m.unwrap_or(0.0),
        };
        let response = self
            .failover(RPC, |server| {
                let mut map = server.map.clone();
                async move { map.reset_map(request).await }
            })
            .await?
            .into_inner();
        self.raise_read_floor(response.map_version);
        MapInfo::try_from(response).map_err(|e| bad(RPC, &e))
    }
}
