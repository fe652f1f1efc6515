//! The web viewer in a real browser: a server holding a recorded map (frames ingested over
//! gRPC) with `http_listener` and a bearer token, and Debian's `chromium` started headless
//! on `/?token=…`, driven over the DevTools protocol (a websocket on
//! `--remote-debugging-port`, spoken by the small client below: nothing to install at test
//! time). The page must draw exactly `GetMapInfo`'s occupied leaves on a canvas that is not
//! blank, list the plans made, and show a newly ingested frame within a second.
//!
//! `CANOPY_VIEWER_SCREENSHOTS=DIR` also writes each screenshot to DIR (the pictures in
//! `server/benches/README.md`); the first paint times are printed (`--nocapture`).

use std::io::{BufRead as _, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use canopy_proto::v1 as pb;
use canopy_proto::v1::map_service_client::MapServiceClient;
use canopy_proto::v1::planner_service_client::PlannerServiceClient;
use canopy_server::service::{BearerToken, ServiceConfig};
use serde_json::{json, Value};
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;

use crate::service::{bounded, recording_frames, v3, Server};

const TOKEN: &str = "viewer-test-token";
const WIDTH: u32 = 1280;
const HEIGHT: u32 = 800;
/// The left panel's width in CSS pixels (index.html) and a margin: the canvas is judged
/// right of it.
const PANEL_PX: u32 = 300;

/// One browser at a time: two software renderers at once would only slow each other.
static BROWSER: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// The gRPC clients' interceptor, which adds the token.
type AddToken = fn(tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status>;
type Authed = InterceptedService<Channel, AddToken>;

fn with_token(mut r: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
    let value = format!("Bearer {TOKEN}")
        .parse()
        .map_err(|_| tonic::Status::internal("token"))?;
    r.metadata_mut().insert("authorization", value);
    Ok(r)
}

/// A server holding `name`'s frames (all but the last `held` of them, cut in `parts` per
/// scan), with the viewer on its own port; the frames held back.
async fn serve_recording(
    name: &str,
    sensor: &str,
    parts: usize,
    held: usize,
) -> (Server, SocketAddr, MapServiceClient<Authed>, Vec<pb::Frame>) {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let http = listener.local_addr().unwrap();
    let server = Server::start(ServiceConfig {
        http_listener: Some(Arc::new(listener)),
        auth_token: Some(BearerToken::new(TOKEN).unwrap()),
        ..ServiceConfig::default()
    })
    .await;
    let mut client =
        MapServiceClient::with_interceptor(server.channel().await, with_token as AddToken)
            .max_decoding_message_size(64 << 20)
            .max_encoding_message_size(64 << 20);
    let mut frames = recording_frames(name, sensor, parts);
    assert!(frames.len() > held, "{name}: {} frames", frames.len());
    let rest = frames.split_off(frames.len() - held);
    let (acks, end) = ingest_authed(&mut client, frames).await;
    assert!(end.is_none(), "{end:?}");
    assert!(!acks.is_empty());
    (server, http, client, rest)
}

async fn ingest_authed(
    client: &mut MapServiceClient<Authed>,
    frames: Vec<pb::Frame>,
) -> (Vec<pb::FrameAck>, Option<tonic::Status>) {
    let mut acks = Vec::new();
    let mut stream = match client.ingest_scans(tokio_stream::iter(frames)).await {
        Ok(r) => r.into_inner(),
        Err(s) => return (acks, Some(s)),
    };
    loop {
        match stream.message().await {
            Ok(Some(ack)) => acks.push(ack),
            Ok(None) => return (acks, None),
            Err(s) => return (acks, Some(s)),
        }
    }
}

/// `GetMapInfo` once the background count of its statistics has caught up with the map
/// (the viewer's `/api/info` answers from the same count).
async fn map_info(client: &mut MapServiceClient<Authed>) -> pb::MapInfo {
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    loop {
        let info = client
            .get_map_info(pb::GetMapInfoRequest::default())
            .await
            .unwrap()
            .into_inner();
        if info.statistics_map_version == info.map_version {
            return info;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "statistics stuck at version {} of {}",
            info.statistics_map_version,
            info.map_version
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// One plain HTTP/1.1 GET; the status code, headers and body.
fn http_get(addr: SocketAddr, path: &str, headers: &str) -> (u16, String, Vec<u8>) {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n{headers}\r\n"
    )
    .unwrap();
    // DevTools' server keeps the connection open: read the body's announced length.
    let mut answer = Vec::new();
    let mut chunk = [0u8; 8192];
    let end = loop {
        if let Some(end) = answer.windows(4).position(|w| w == b"\r\n\r\n") {
            break end;
        }
        let n = s.read(&mut chunk).unwrap();
        assert!(n > 0, "the connection closed before the head ended");
        answer.extend_from_slice(&chunk[..n]);
    };
    let head = String::from_utf8(answer[..end].to_vec()).unwrap();
    let code = head.split(' ').nth(1).unwrap().parse().unwrap();
    let length = head.lines().find_map(|l| {
        let (k, v) = l.split_once(':')?;
        k.eq_ignore_ascii_case("content-length")
            .then(|| v.trim().parse::<usize>().unwrap())
    });
    let mut body = answer.split_off(end + 4);
    match length {
        Some(n) => {
            while body.len() < n {
                let got = s.read(&mut chunk).unwrap();
                assert!(
                    got > 0,
                    "the connection closed {} bytes into {n}",
                    body.len()
                );
                body.extend_from_slice(&chunk[..got]);
            }
            body.truncate(n);
        }
        None => {
            s.read_to_end(&mut body).unwrap();
        }
    }
    (code, head, body)
}

/// Debian's chromium, headless, on `url`, its DevTools on an ephemeral port; killed on drop.
struct Browser {
    child: Child,
    _profile: tempfile::TempDir,
    devtools: SocketAddr,
}

impl Browser {
    fn start(url: &str) -> Browser {
        let profile = tempfile::tempdir().unwrap();
        let mut child = Command::new("chromium")
            .args([
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                // Software WebGL (SwiftShader), which newer releases only give when asked.
                "--enable-unsafe-swiftshader",
                "--disable-quic",
                "--no-first-run",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--hide-scrollbars",
                "--remote-debugging-address=127.0.0.1",
                "--remote-debugging-port=0",
            ])
            .arg(format!("--window-size={WIDTH},{HEIGHT}"))
            .arg(format!("--user-data-dir={}", profile.path().display()))
            .arg(url)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("chromium (apt-get install chromium; see .ci/run)");
        // Chromium says where DevTools listen on stderr; the rest is drained and dropped.
        let stderr = child.stderr.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                if let Some(rest) = line.strip_prefix("DevTools listening on ws://") {
                    let _ = tx.send(rest.split('/').next().unwrap_or("").to_owned());
                }
            }
        });
        let devtools = rx
            .recv_timeout(Duration::from_secs(60))
            .expect("chromium printed its DevTools address")
            .parse()
            .unwrap();
        Browser {
            child,
            _profile: profile,
            devtools,
        }
    }

    /// A DevTools session on the (only) page.
    fn page(&self) -> Cdp {
        let (code, _, list) = http_get(self.devtools, "/json/list", "");
        assert_eq!(code, 200);
        let list: Value = serde_json::from_slice(&list).unwrap();
        let url = list
            .as_array()
            .unwrap()
            .iter()
            .find(|t| t["type"] == "page")
            .and_then(|t| t["webSocketDebuggerUrl"].as_str())
            .unwrap_or_else(|| panic!("no page in {list}"))
            .to_owned();
        let path = url.split_once("//").unwrap().1.split_once('/').unwrap().1;
        Cdp::connect(self.devtools, &format!("/{path}"))
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A DevTools protocol session over a websocket (RFC 6455: text frames, masked from the
/// client; no extensions).
struct Cdp {
    ws: TcpStream,
    next_id: u64,
}

impl Cdp {
    fn connect(addr: SocketAddr, path: &str) -> Cdp {
        let mut ws = TcpStream::connect(addr).unwrap();
        ws.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
        write!(
            ws,
            "GET {path} HTTP/1.1\r\nHost: {addr}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
             Sec-WebSocket-Key: Y2Fub3B5LXZpZXdlci10ZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
        )
        .unwrap();
        let mut head = Vec::new();
        let mut byte = [0u8; 1];
        while !head.ends_with(b"\r\n\r\n") {
            ws.read_exact(&mut byte).unwrap();
            head.push(byte[0]);
        }
        let head = String::from_utf8_lossy(&head);
        assert!(
            head.starts_with("HTTP/1.1 101"),
            "websocket upgrade refused: {head}"
        );
        Cdp { ws, next_id: 1 }
    }

    fn send(&mut self, text: &str) {
        let data = text.as_bytes();
        let mut frame = vec![0x81u8];
        match data.len() {
            n if n < 126 => frame.push(0x80 | n as u8),
            n if n <= 0xffff => {
                frame.push(0x80 | 126);
                frame.extend_from_slice(&(n as u16).to_be_bytes());
            }
            n => {
                frame.push(0x80 | 127);
                frame.extend_from_slice(&(n as u64).to_be_bytes());
            }
        }
        let mask = [0x5a, 0x17, 0xc3, 0x8e];
        frame.extend_from_slice(&mask);
        frame.extend(data.iter().enumerate().map(|(i, b)| b ^ mask[i % 4]));
        self.ws.write_all(&frame).unwrap();
    }

    /// The next whole text message (fragments joined; pings answered).
    fn receive(&mut self) -> String {
        let mut message = Vec::new();
        loop {
            let mut h = [0u8; 2];
            self.ws.read_exact(&mut h).unwrap();
            let (fin, opcode) = (h[0] & 0x80 != 0, h[0] & 0x0f);
            let mut len = u64::from(h[1] & 0x7f);
            if len == 126 {
                let mut b = [0u8; 2];
                self.ws.read_exact(&mut b).unwrap();
                len = u64::from(u16::from_be_bytes(b));
            } else if len == 127 {
                let mut b = [0u8; 8];
                self.ws.read_exact(&mut b).unwrap();
                len = u64::from_be_bytes(b);
            }
            let mut mask = [0u8; 4];
            if h[1] & 0x80 != 0 {
                self.ws.read_exact(&mut mask).unwrap();
            }
            let mut payload = vec![0u8; usize::try_from(len).unwrap()];
            self.ws.read_exact(&mut payload).unwrap();
            if h[1] & 0x80 != 0 {
                payload
                    .iter_mut()
                    .enumerate()
                    .for_each(|(i, b)| *b ^= mask[i % 4]);
            }
            match opcode {
                0x0..=0x2 => message.extend_from_slice(&payload),
                0x8 => panic!("DevTools closed the websocket"),
                0x9 => {
                    let mut pong = vec![0x8a, 0x80 | payload.len() as u8, 0, 0, 0, 0];
                    pong.extend_from_slice(&payload);
                    self.ws.write_all(&pong).unwrap();
                    continue;
                }
                _ => continue,
            }
            if fin {
                return String::from_utf8(message).unwrap();
            }
        }
    }

    /// Calls `method` and returns its result (events before it are skipped).
    fn call(&mut self, method: &str, params: Value) -> Value {
        let id = self.next_id;
        self.next_id += 1;
        self.send(&json!({ "id": id, "method": method, "params": params }).to_string());
        loop {
            let m: Value = serde_json::from_str(&self.receive()).unwrap();
            if m["id"] == id {
                assert!(m.get("error").is_none(), "{method}: {m}");
                return m["result"].clone();
            }
        }
    }

    /// The value of a JavaScript expression in the page.
    fn eval(&mut self, expression: &str) -> Value {
        let r = self.call(
            "Runtime.evaluate",
            json!({ "expression": expression, "returnByValue": true }),
        );
        r["result"]["value"].clone()
    }

    /// The page's state (`<body>`'s data attributes, main.js).
    fn state(&mut self) -> Value {
        self.eval("JSON.stringify(document.body.dataset)")
            .as_str()
            .map_or(Value::Null, |s| serde_json::from_str(s).unwrap())
    }

    /// Polls the page's state until `done` says so, at most `limit`; the state then.
    fn until(&mut self, limit: Duration, what: &str, done: impl Fn(&Value) -> bool) -> Value {
        let start = Instant::now();
        loop {
            let s = self.state();
            if done(&s) {
                return s;
            }
            assert!(start.elapsed() < limit, "{what}: not within {limit:?}: {s}");
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// A PNG screenshot of the viewport.
    fn screenshot(&mut self) -> Vec<u8> {
        let r = self.call("Page.captureScreenshot", json!({ "format": "png" }));
        base64(r["data"].as_str().unwrap())
    }
}

/// Standard base64 with padding (DevTools' screenshots).
fn base64(text: &str) -> Vec<u8> {
    let value = |c: u8| -> u32 {
        match c {
            b'A'..=b'Z' => u32::from(c - b'A'),
            b'a'..=b'z' => u32::from(c - b'a') + 26,
            b'0'..=b'9' => u32::from(c - b'0') + 52,
            b'+' => 62,
            b'/' => 63,
            _ => panic!("not base64: {c}"),
        }
    };
    let mut out = Vec::with_capacity(text.len() / 4 * 3);
    for chunk in text.as_bytes().chunks(4) {
        let n = chunk.iter().filter(|&&c| c != b'=').count();
        let v = chunk[..n]
            .iter()
            .enumerate()
            .fold(0u32, |v, (i, &c)| v | value(c) << (18 - 6 * i));
        out.extend_from_slice(&v.to_be_bytes()[1..n]);
    }
    out
}

/// The standard deviation of the luminance right of the panel, and the distinct colours
/// there.
fn canvas_spread(png_bytes: &[u8]) -> (f64, usize) {
    let decoder = png::Decoder::new(std::io::Cursor::new(png_bytes));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    let channels = info.color_type.samples();
    assert!(channels >= 3, "{:?}", info.color_type);
    let (w, h) = (info.width, info.height);
    assert!(w > PANEL_PX * 2 && h > 100, "{w}x{h}");
    let mut colours = std::collections::HashSet::new();
    let (mut sum, mut sum2, mut n) = (0.0, 0.0, 0.0);
    for y in 0..h {
        for x in PANEL_PX..w {
            let o = y as usize * info.line_size + x as usize * channels;
            let (r, g, b) = (buf[o], buf[o + 1], buf[o + 2]);
            colours.insert([r, g, b]);
            let l = 0.2126 * f64::from(r) + 0.7152 * f64::from(g) + 0.0722 * f64::from(b);
            sum += l;
            sum2 += l * l;
            n += 1.0;
        }
    }
    let mean = sum / n;
    ((sum2 / n - mean * mean).max(0.0).sqrt(), colours.len())
}

fn save(png_bytes: &[u8], name: &str) {
    if let Some(dir) = std::env::var_os("CANOPY_VIEWER_SCREENSHOTS") {
        let path = std::path::Path::new(&dir).join(name);
        std::fs::write(&path, png_bytes).unwrap();
        println!("screenshot: {}", path.display());
    }
}

fn number(state: &Value, key: &str) -> Option<f64> {
    state[key].as_str()?.parse().ok()
}

/// Loads the page on the server's map until it has drawn the map at `version`; checks the
/// count drawn against `GetMapInfo` and that the canvas is not blank. The session, and
/// the first paint in milliseconds.
fn load_and_check(http: SocketAddr, info: &pb::MapInfo, shot: &str) -> (Browser, Cdp, f64) {
    let browser = Browser::start(&format!("http://{http}/?token={TOKEN}"));
    let mut page = browser.page();
    let version = info.map_version as f64;
    let s = page.until(Duration::from_secs(120), "first paint", |s| {
        number(s, "mapVersion") == Some(version)
            && s.get("firstPaintMs").is_some()
            && s["state"] == "ready"
    });
    assert_eq!(
        number(&s, "voxels"),
        Some(info.occupied_leaves as f64),
        "the voxels drawn are GetMapInfo's occupied leaves: {s}"
    );
    assert_eq!(
        number(&s, "occupiedLeaves"),
        Some(info.occupied_leaves as f64),
        "{s}"
    );
    // The token went from the address bar to the tab's storage.
    assert_eq!(page.eval("location.search"), "", "{s}");
    let paint = number(&s, "firstPaintMs").unwrap();
    println!(
        "{shot}: first paint {paint:.0} ms after navigation start, of which fetching the \
         voxels + building the mesh {} ms",
        s["refreshMs"]
    );
    let png_bytes = page.screenshot();
    save(&png_bytes, shot);
    let (spread, colours) = canvas_spread(&png_bytes);
    assert!(
        spread > 4.0 && colours > 50,
        "the canvas looks blank: luminance spread {spread:.2}, {colours} colours"
    );
    (browser, page, paint)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn viewer_draws_the_vlp16_map_follows_frames_and_shows_plans() {
    let _one = BROWSER.lock().await;
    bounded(async {
        let (server, http, mut client, held) =
            serve_recording("velodyne_vlp16", "vlp16", 8, 1).await;
        // The page and script are open; the data needs the token.
        let (code, head, page) = tokio::task::spawn_blocking(move || http_get(http, "/", ""))
            .await
            .unwrap();
        assert_eq!(code, 200, "{head}");
        assert!(String::from_utf8_lossy(&page).contains("viewer.js"));
        for headers in ["", "Authorization: Bearer wrong\r\n"] {
            let (code, _, body) =
                tokio::task::spawn_blocking(move || http_get(http, "/api/info", headers))
                    .await
                    .unwrap();
            assert_eq!(code, 401, "{}", String::from_utf8_lossy(&body));
        }

        // A plan, so that the page has one to list and draw: the first of a few goals
        // around the sensor that succeeds, else the last tried.
        let mut planner =
            PlannerServiceClient::with_interceptor(server.channel().await, with_token as AddToken);
        let mut plans_made = 0;
        for k in 0..8 {
            let a = f64::from(k) * std::f64::consts::FRAC_PI_4;
            let r = planner
                .plan(pb::PlanRequest {
                    start: Some(pb::KinematicState {
                        position_m: Some(v3([0.0, 0.0, 0.3])),
                        ..Default::default()
                    }),
                    goal: Some(pb::KinematicState {
                        position_m: Some(v3([4.0 * a.cos(), 4.0 * a.sin(), 0.3])),
                        ..Default::default()
                    }),
                    robot_radius_m: 0.2,
                    v_max_mps: 2.0,
                    a_max_mps2: 2.0,
                    allow_unknown: true,
                    ..Default::default()
                })
                .await
                .unwrap()
                .into_inner();
            plans_made += 1;
            if r.status == pb::PlanStatus::Success as i32 {
                break;
            }
        }

        let info = map_info(&mut client).await;
        assert!(info.occupied_leaves > 1000, "{info:?}");
        let (browser, mut page, paint) =
            tokio::task::block_in_place(|| load_and_check(http, &info, "viewer-vlp16.png"));
        println!(
            "first paint, VLP-16 map ({} occupied voxels): {paint:.0} ms",
            info.occupied_leaves
        );
        let s = tokio::task::block_in_place(|| {
            page.until(Duration::from_secs(10), "plans listed", |s| {
                number(s, "plans") == Some(f64::from(plans_made))
            })
        });
        assert_eq!(s["state"], "ready");

        // A new frame: the page shows its version and the new count within a second.
        let (acks, end) = ingest_authed(&mut client, held).await;
        assert!(end.is_none(), "{end:?}");
        let acked = Instant::now();
        let version = acks.last().unwrap().map_version;
        let s = tokio::task::block_in_place(|| {
            page.until(Duration::from_secs(1), "the new frame shown", |s| {
                number(s, "mapVersion") == Some(version as f64)
            })
        });
        let shown = acked.elapsed();
        assert!(
            shown < Duration::from_secs(1),
            "shown {shown:?} after the ack"
        );
        println!(
            "new frame shown {:.0} ms after its ack (the page's voxel fetch + mesh build: {} ms)",
            shown.as_secs_f64() * 1e3,
            s["refreshMs"]
        );
        let after = map_info(&mut client).await;
        assert_eq!(after.map_version, version, "no other writer");
        assert_ne!(
            after.occupied_leaves, info.occupied_leaves,
            "the frame changed the map"
        );
        assert_eq!(
            number(&s, "voxels"),
            Some(after.occupied_leaves as f64),
            "{s}"
        );
        drop(page);
        drop(browser);
        server.stop().await;
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn viewer_draws_the_ouster_map() {
    let _one = BROWSER.lock().await;
    bounded(async {
        let (server, http, mut client, _) = serve_recording("ouster_os1_128", "os1", 1, 0).await;
        let info = map_info(&mut client).await;
        let (browser, page, paint) =
            tokio::task::block_in_place(|| load_and_check(http, &info, "viewer-ouster.png"));
        println!(
            "first paint, Ouster OS1-128 map ({} occupied voxels): {paint:.0} ms",
            info.occupied_leaves
        );
        drop(page);
        drop(browser);
        server.stop().await;
    })
    .await;
}

#[test]
fn base64_decodes_padding() {
    assert_eq!(base64("Y2Fub3B5"), b"canopy");
    assert_eq!(base64("Y2Fub3A="), b"canop");
    assert_eq!(base64("Y2Fubw=="), b"cano");
}
