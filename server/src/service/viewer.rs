//! The web viewer (`serve --http-listen ADDR`): a page that draws the shared map in 3-D,
//! its script, and the data it draws, served over HTTP/1.1 by [`super::http::serve_http`]
//! next to `/metrics`.
//!
//! Routes (`GET` and `HEAD`; other methods get 405):
//! - `/`: the page (`server/viewer/src/index.html`); `/viewer.js`: its script, three.js and
//!   the viewer bundled into one file that is checked in (`server/viewer/dist/viewer.js`,
//!   rebuilt as `server/viewer/README.md` says) and compiled into the binary;
//!   `/three-license.txt`: three.js's licence. Nothing is fetched from elsewhere at run
//!   time, and the page's content security policy allows only its own origin.
//! - `/api/version`: `{"map_version":V,"plans_made":P}`, the map version as last
//!   published (no lock taken) and the plans made since start; the page polls it and
//!   refetches what changed.
//! - `/api/info`: `GetMapInfo`'s answer as JSON, made by the same code, so the numbers are
//!   the same (`occupied_leaves` is the count of occupied voxels the page draws).
//! - `/api/voxels?state=occupied|free&max=N`: the map's leaves in that state, binary
//!   (below), walked in parts of at most [`HOLD_LEAVES`] leaves, each under one short
//!   read-lock hold as `StreamLeaves` does, so that frames are applied between parts.
//!   At most `max` leaves (default and limit [`MAX_LEAVES`]); the answer says when more
//!   were left out. Counts against `--max-streams` while it is read.
//! - `/api/plans`: the last [`PLANS_SHOWN`](super::recent_plans::PLANS_SHOWN) plans made
//!   by `PlannerService.Plan`, newest first, as JSON: status, message, map version,
//!   length, duration, corridor boxes, the A* path's cell centres and the sampled
//!   trajectory.
//!
//! Auth: with a token (`--auth-token-file`), `/api/*` need `Authorization: Bearer <token>`
//! and answer 401 without it; the page and its script hold no map data and stay open, as
//! `/metrics` does. The page takes the token from `/?token=<token>` once, keeps it in the
//! tab's `sessionStorage`, removes it from the address bar and sends it as that header;
//! without one it asks for it. The listener is plain HTTP: keep it on a private address
//! or behind a TLS proxy.
//!
//! The voxel format, little-endian: a 40-byte header, then one 16-byte record per leaf.
//!
//! | offset | type | what |
//! |---|---|---|
//! | 0 | `[u8; 4]` | `CNVX` |
//! | 4 | `u32` | format version, 1 |
//! | 8 | `u64` | map version when the walk began |
//! | 16 | `u64` | map version when it ended (the same unless frames came meanwhile) |
//! | 24 | `f64` | resolution, metres |
//! | 32 | `u32` | leaves that follow |
//! | 36 | `u32` | flags: bit 0, leaves were left out (`max` reached) |
//! | 40 + 16 i | `[i32; 3]`, `u32` | leaf `i`: its lowest voxel key, its edge in voxels |
//!
//! A leaf's centre is `(key + edge / 2) * resolution` on each axis, its edge
//! `edge * resolution` metres.

use std::sync::{Arc, OnceLock};

use canopy_proto::v1 as pb;
use http_body_util::Full;
use hyper::body::Bytes;
use hyper::header::{HeaderValue, CACHE_CONTROL, CONTENT_TYPE};
use hyper::{HeaderMap, Response, StatusCode, Uri};
use serde_json::{json, Value};
use tonic::Status;

use super::convert::{LeafStates, LeavesQuery};
use super::recent_plans::RecentPlans;
use super::server::MapServer;
use super::state::blocking;
use super::streams::{LeafWalk, HOLD_LEAVES};
use super::BearerToken;
use canopy_proto::auth::Refusal;

/// The page.
const PAGE: &str = include_str!("../../viewer/src/index.html");
/// The bundled script (three.js and the viewer).
const SCRIPT: &str = include_str!("../../viewer/dist/viewer.js");
/// three.js's licence, which its bundled copy needs.
const THREE_LICENSE: &str = include_str!("../../viewer/dist/three-LICENSE.txt");

/// Most leaves one `/api/voxels` answer holds (16 bytes each: 64 MiB).
pub(crate) const MAX_LEAVES: usize = 4 << 20;
/// Bytes before the first leaf record.
const HEADER_BYTES: usize = 40;
/// Half the edge of the box walked, metres: beyond the deepest tree at any resolution.
const WORLD_M: f64 = 1e12;
/// Who may load the data: only this origin, nothing from elsewhere.
const CSP: &str =
    "default-src 'self'; style-src 'self' 'unsafe-inline'; img-src 'self' data:; object-src 'none'";

/// What the HTTP endpoint needs to serve the viewer: the map once it is recovered, and
/// the token the data needs. Clones share the map.
#[derive(Debug, Clone)]
pub(crate) struct Viewer {
    map: Arc<OnceLock<MapServer>>,
    token: Option<BearerToken>,
}

impl Viewer {
    pub(crate) fn new(token: Option<BearerToken>) -> Self {
        Self {
            map: Arc::default(),
            token,
        }
    }

    /// Serves `map` from now on (until then, the data routes answer 503).
    pub(crate) fn install(&self, map: MapServer) {
        let _ = self.map.set(map);
    }

    /// Whether `path` is one of the viewer's routes.
    pub(crate) fn routes(path: &str) -> bool {
        matches!(
            path,
            "/" | "/index.html"
                | "/viewer.js"
                | "/three-license.txt"
                | "/api/version"
                | "/api/info"
                | "/api/voxels"
                | "/api/plans"
        )
    }

    /// The answer to a `GET` (or `HEAD`) of one of [`Self::routes`].
    pub(crate) async fn answer(&self, uri: &Uri, headers: &HeaderMap) -> Response<Full<Bytes>> {
        let page = |body: &'static str, kind: &'static str| {
            let mut r = Response::new(Full::new(Bytes::from_static(body.as_bytes())));
            let h = r.headers_mut();
            h.insert(CONTENT_TYPE, HeaderValue::from_static(kind));
            h.insert(CACHE_CONTROL, HeaderValue::from_static("no-cache"));
            h.insert("content-security-policy", HeaderValue::from_static(CSP));
            h.insert(
                "x-content-type-options",
                HeaderValue::from_static("nosniff"),
            );
            r
        };
        match uri.path() {
            "/" | "/index.html" => return page(PAGE, "text/html; charset=utf-8"),
            "/viewer.js" => return page(SCRIPT, "text/javascript; charset=utf-8"),
            "/three-license.txt" => return page(THREE_LICENSE, "text/plain; charset=utf-8"),
            _ => {}
        }
        if let Some(token) = &self.token {
            if let Err(why) = check_bearer(token, headers) {
                return text(StatusCode::UNAUTHORIZED, why);
            }
        }
        let Some(map) = self.map.get() else {
            return text(
                StatusCode::SERVICE_UNAVAILABLE,
                "the map is being recovered: retry once it is ready\n",
            );
        };
        let answered = match uri.path() {
            "/api/version" => Ok(json_response(&json!({
                "map_version": map.lock.version(),
                "plans_made": map.plans.made(),
            }))),
            "/api/info" => map.info(false).await.map(|i| json_response(&info_json(&i))),
            "/api/voxels" => match voxels_query(uri.query().unwrap_or("")) {
                Ok((state, max)) => voxels(map, state, max).await.map(|body| {
                    let mut r = Response::new(Full::new(Bytes::from(body)));
                    r.headers_mut().insert(
                        CONTENT_TYPE,
                        HeaderValue::from_static("application/octet-stream"),
                    );
                    r
                }),
                Err(why) => return text(StatusCode::BAD_REQUEST, &why),
            },
            "/api/plans" => Ok(json_response(&plans_json(&map.plans))),
            _ => return text(StatusCode::NOT_FOUND, "not found\n"),
        };
        answered.unwrap_or_else(|s| {
            let code = match s.code() {
                tonic::Code::ResourceExhausted | tonic::Code::Unavailable => {
                    StatusCode::SERVICE_UNAVAILABLE
                }
                tonic::Code::InvalidArgument => StatusCode::BAD_REQUEST,
                _ => StatusCode::INTERNAL_SERVER_ERROR,
            };
            text(code, &format!("{}\n", s.message()))
        })
    }
}

/// A plain-text answer.
fn text(status: StatusCode, body: &str) -> Response<Full<Bytes>> {
    let mut r = Response::new(Full::new(Bytes::from(body.to_owned())));
    *r.status_mut() = status;
    r.headers_mut().insert(
        CONTENT_TYPE,
        HeaderValue::from_static("text/plain; charset=utf-8"),
    );
    r
}

fn json_response(v: &Value) -> Response<Full<Bytes>> {
    let mut r = Response::new(Full::new(Bytes::from(v.to_string())));
    r.headers_mut()
        .insert(CONTENT_TYPE, HeaderValue::from_static("application/json"));
    r.headers_mut()
        .insert(CACHE_CONTROL, HeaderValue::from_static("no-store"));
    r
}

/// `Authorization: Bearer <token>`, checked by the gRPC service's parser
/// ([`BearerToken::check_header`]); the error says what was wrong, never what was sent.
fn check_bearer(token: &BearerToken, headers: &HeaderMap) -> Result<(), &'static str> {
    let value = headers
        .get(hyper::header::AUTHORIZATION)
        .map(|v| v.as_bytes());
    token.check_header(value).map_err(|refusal| match refusal {
        Refusal::Missing => "missing bearer token: send `Authorization: Bearer <token>`\n",
        Refusal::NotBearer => "invalid authorization header: expected `Bearer <token>`\n",
        Refusal::WrongToken => "invalid bearer token\n",
    })
}

/// Which leaves `/api/voxels` sends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Wanted {
    Occupied,
    Free,
}

/// `state` and `max` of `/api/voxels`; the error names the parameter.
fn voxels_query(query: &str) -> Result<(Wanted, usize), String> {
    let mut state = Wanted::Occupied;
    let mut max = MAX_LEAVES;
    for pair in query.split('&').filter(|p| !p.is_empty()) {
        let (k, v) = pair.split_once('=').unwrap_or((pair, ""));
        match k {
            "state" => {
                state = match v {
                    "occupied" => Wanted::Occupied,
                    "free" => Wanted::Free,
                    _ => return Err(format!("state: {v:?} is neither occupied nor free\n")),
                }
            }
            "max" => {
                max = match v.parse::<usize>() {
                    Ok(n) if (1..=MAX_LEAVES).contains(&n) => n,
                    _ => {
                        return Err(format!(
                            "max: {v:?} is not a number of leaves from 1 to {MAX_LEAVES}\n"
                        ))
                    }
                }
            }
            // Ignored, e.g. a cache buster.
            _ => {}
        }
    }
    Ok((state, max))
}

/// The leaves in `state`, at most `max`, in the voxel format (module docs), walked by the
/// service's leaf walk ([`LeafWalk`], as `StreamLeaves` walks them) over the whole map.
async fn voxels(map: &MapServer, state: Wanted, max: usize) -> Result<Vec<u8>, Status> {
    let permit = map.streams.open("viewer /api/voxels")?;
    let lock = map.lock.clone();
    blocking(move || {
        let _permit = permit;
        let mut out = vec![0u8; HEADER_BYTES];
        let mut walk = LeafWalk::new(LeavesQuery {
            min_m: [-WORLD_M; 3],
            max_m: [WORLD_M; 3],
            states: match state {
                Wanted::Occupied => LeafStates::Occupied,
                Wanted::Free => LeafStates::Free,
            },
            max_depth: None,
            batch: HOLD_LEAVES,
        });
        let mut first: Option<(u64, f64)> = None;
        let mut last_version = 0;
        let mut count = 0usize;
        let mut left_out = false;
        while let Some(part) = walk.next_leaves(&lock)? {
            let resolution = part.grid.resolution_m();
            let (_, res0) = *first.get_or_insert((part.map_version, resolution));
            if res0 != resolution {
                return Err(Status::unavailable(
                    "the map was replaced by one of another resolution while it was read: retry",
                ));
            }
            last_version = part.map_version;
            for l in &part.leaves {
                if count == max {
                    left_out = true;
                    break;
                }
                count += 1;
                for k in l.key_min {
                    out.extend_from_slice(&k.to_le_bytes());
                }
                let edge = u32::try_from(l.edge_voxels).unwrap_or(u32::MAX);
                out.extend_from_slice(&edge.to_le_bytes());
            }
            if left_out {
                break;
            }
        }
        let (first_version, resolution) = first.unwrap_or((last_version, 0.0));
        out[0..4].copy_from_slice(b"CNVX");
        out[4..8].copy_from_slice(&1u32.to_le_bytes());
        out[8..16].copy_from_slice(&first_version.to_le_bytes());
        out[16..24].copy_from_slice(&last_version.to_le_bytes());
        out[24..32].copy_from_slice(&resolution.to_le_bytes());
        let n = u32::try_from(count).unwrap_or(u32::MAX);
        out[32..36].copy_from_slice(&n.to_le_bytes());
        out[36..40].copy_from_slice(&u32::from(left_out).to_le_bytes());
        Ok(out)
    })
    .await
}

fn xyz(v: Option<pb::Vec3>) -> Value {
    v.map_or(Value::Null, |v| json!([v.x, v.y, v.z]))
}

fn box_json(b: &pb::Box) -> Value {
    json!({ "min": xyz(b.min_m), "max": xyz(b.max_m) })
}

/// `GetMapInfo`'s answer, field for field.
fn info_json(i: &pb::MapInfo) -> Value {
    json!({
        "resolution_m": i.resolution_m,
        "tree_depth": i.tree_depth,
        "bounds_world": i.bounds_world.as_ref().map_or(Value::Null, box_json),
        "nodes": i.nodes,
        "leaves": i.leaves,
        "occupied_leaves": i.occupied_leaves,
        "memory_bytes": i.memory_bytes,
        "frames_ingested": i.frames_ingested,
        "map_version": i.map_version,
        "replication": i.replication.as_ref().map_or(Value::Null, |r| json!({
            "map": r.map,
            "stream": r.stream,
            "log_last_sequence": r.log_last_sequence,
            "lag": r.lag,
            "snapshot_lease": r.snapshot_lease,
        })),
    })
}

/// `/api/plans`: the recent plans, newest first, and how many were made.
fn plans_json(plans: &RecentPlans) -> Value {
    let (made, last) = plans.newest_first();
    let plans: Vec<Value> = last
        .iter()
        .map(|(n, p)| {
            let status = pb::PlanStatus::try_from(p.status)
                .map_or("PLAN_STATUS_UNSPECIFIED", |s| s.as_str_name());
            let centre = |b: &pb::Box| match (b.min_m, b.max_m) {
                (Some(lo), Some(hi)) => json!([
                    (lo.x + hi.x) / 2.0,
                    (lo.y + hi.y) / 2.0,
                    (lo.z + hi.z) / 2.0
                ]),
                _ => Value::Null,
            };
            json!({
                "number": n,
                "status": status,
                "message": p.message,
                "map_version": p.map_version,
                "length_m": p.length_m,
                "duration_s": p.duration_s,
                "corridor": p.corridor.iter().map(box_json).collect::<Vec<_>>(),
                "path": p.path_cells.iter().map(centre).collect::<Vec<_>>(),
                "trajectory": p.samples.iter().map(|s| xyz(s.position_m)).collect::<Vec<_>>(),
            })
        })
        .collect();
    json!({ "plans_made": made, "plans": plans })
}

#[cfg(test)]
mod tests {
    use super::super::recent_plans::PLANS_SHOWN;
    use super::*;

    #[test]
    fn voxel_queries_name_the_bad_parameter() {
        assert_eq!(voxels_query(""), Ok((Wanted::Occupied, MAX_LEAVES)));
        assert_eq!(
            voxels_query("state=free&max=10&t=3"),
            Ok((Wanted::Free, 10))
        );
        for (q, field) in [
            ("state=all", "state:"),
            ("max=0", "max:"),
            ("max=x", "max:"),
            ("max=99999999999", "max:"),
        ] {
            let e = voxels_query(q).expect_err(q);
            assert!(e.starts_with(field), "{q}: {e}");
        }
    }

    #[test]
    fn bearer_tokens_are_checked() {
        let token = BearerToken::new("s3cret").expect("valid");
        let with = |v: Option<&'static str>| {
            let mut h = HeaderMap::new();
            if let Some(v) = v {
                h.insert(hyper::header::AUTHORIZATION, HeaderValue::from_static(v));
            }
            check_bearer(&token, &h)
        };
        assert_eq!(with(Some("Bearer s3cret")), Ok(()));
        assert_eq!(with(Some("bearer s3cret")), Ok(()));
        for (v, want) in [
            (None, "missing"),
            (Some("Bearer s3cre"), "invalid bearer token"),
            (Some("Basic s3cret"), "invalid authorization"),
        ] {
            let e = with(v).expect_err("refused");
            assert!(e.starts_with(want), "{v:?}: {e}");
            assert!(!e.contains("s3cre"), "{v:?}: {e}");
        }
    }

    #[test]
    fn plans_keep_the_last_few_newest_first() {
        let plans = RecentPlans::default();
        for v in 1..=(PLANS_SHOWN as u64 + 3) {
            plans.record(&pb::PlanResponse {
                map_version: v,
                ..Default::default()
            });
        }
        assert_eq!(plans.made(), PLANS_SHOWN as u64 + 3);
        let j = plans_json(&plans);
        let listed = j["plans"].as_array().expect("plans");
        assert_eq!(listed.len(), PLANS_SHOWN);
        assert_eq!(listed[0]["map_version"], PLANS_SHOWN as u64 + 3);
        assert_eq!(listed[PLANS_SHOWN - 1]["number"], 4);
    }
}
