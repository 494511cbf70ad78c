//! Test support: a fake backend, a server on a loopback port driven by a background tokio
//! runtime, and request builders.

#![allow(dead_code)]

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use magvlaq_localize::{Hit, PositionEstimate, Timing};
use magvlaq_serve::{Backend, Localization, LocalizeError, QueryInput, ServeConfig};
use reqwest::blocking::multipart::{Form, Part};

/// Largest k the fake accepts.
pub const FAKE_MAX_K: usize = 20;
/// How long the harness waits for the server to start or stop.
const START_STOP_TIMEOUT: Duration = Duration::from_secs(10);
/// How long the runtime may keep orphaned blocking jobs when the harness stops.
const RUNTIME_SHUTDOWN_TIMEOUT: Duration = Duration::from_secs(2);
/// Client timeout: a hung server fails the test instead of hanging it.
pub const CLIENT_TIMEOUT: Duration = Duration::from_secs(10);

/// What the fake does when asked to localise.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    Ok,
    Internal,
    BadInput,
    Panic,
}

/// What the fake saw of one query.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Seen {
    /// `(width, height)` per image.
    pub images: Vec<(u32, u32)>,
    pub points: Option<usize>,
    pub k: usize,
    /// The heading as given, in milliradians (f64 is not Eq).
    pub heading_mrad: Option<i64>,
}

/// A backend that answers a fixed localisation after an optional delay.
pub struct Fake {
    pub mode: Mode,
    pub delay: Duration,
    pub running: AtomicUsize,
    pub max_running: AtomicUsize,
    pub calls: AtomicUsize,
    pub seen: Mutex<Vec<Seen>>,
}

impl Fake {
    pub fn new(mode: Mode, delay: Duration) -> Arc<Self> {
        Arc::new(Self {
            mode,
            delay,
            running: AtomicUsize::new(0),
            max_running: AtomicUsize::new(0),
            calls: AtomicUsize::new(0),
            seen: Mutex::new(Vec::new()),
        })
    }

    pub fn seen(&self) -> Vec<Seen> {
        self.seen.lock().map(|s| s.clone()).unwrap_or_default()
    }
}

/// Decrements the running count even when the fake panics.
struct RunningGuard<'a>(&'a AtomicUsize);

impl Drop for RunningGuard<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

impl Backend for Fake {
    fn localize(&self, query: QueryInput, k: usize) -> Result<Localization, LocalizeError> {
        let now = self.running.fetch_add(1, Ordering::SeqCst) + 1;
        let _guard = RunningGuard(&self.running);
        self.max_running.fetch_max(now, Ordering::SeqCst);
        self.calls.fetch_add(1, Ordering::SeqCst);
        if let Ok(mut seen) = self.seen.lock() {
            seen.push(Seen {
                images: query.images.iter().map(|im| (im.width(), im.height())).collect(),
                points: query.points.as_ref().map(Vec::len),
                k,
                heading_mrad: query.heading.map(|h| (h * 1000.0).round() as i64),
            });
        }
        std::thread::sleep(self.delay);
        match self.mode {
            Mode::Ok => Ok(fixed_localization(k, !query.images.is_empty(), query.points.is_some())),
            Mode::Internal => Err(LocalizeError::Internal("the index is on fire".into())),
            Mode::BadInput => Err(LocalizeError::bad("query", "too dark to see")),
            Mode::Panic => panic!("fake backend panic (expected by the test)"),
        }
    }

    fn describe(&self) -> serde_json::Value {
        serde_json::json!({ "backend": "fake", "index_rows": 1234, "status": "must not override" })
    }

    fn max_k(&self) -> usize {
        FAKE_MAX_K
    }
}

/// A fixed answer with `k` hits.
pub fn fixed_localization(k: usize, camera: bool, lidar: bool) -> Localization {
    let hits = (0..k)
        .map(|i| Hit {
            rank: i + 1,
            row: 100 + i,
            id: format!("tile-{i}"),
            east: 690_000.0 + i as f64,
            north: 5_335_000.5 - i as f64,
            zone: "32N".into(),
            lat: 48.1 + 1e-5 * i as f64,
            lon: 11.5 - 1e-5 * i as f64,
            distance: 0.25 * i as f32,
        })
        .collect();
    Localization {
        estimate: PositionEstimate {
            east: 690_000.25,
            north: 5_335_000.125,
            zone: "32N".into(),
            lat: 48.100_001,
            lon: 11.499_999,
            support: 3,
            spread_m: 4.5,
        },
        hits,
        search: "exact".into(),
        camera,
        lidar,
        timing: Timing { embed_ms: 12.5, search_ms: 0.75 },
    }
}

/// A server on `127.0.0.1:<free port>` run by a tokio runtime on a background thread;
/// shut down gracefully on drop.
pub struct TestServer {
    pub addr: std::net::SocketAddr,
    shutdown: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<JoinHandle<Result<(), String>>>,
}

impl TestServer {
    pub fn start(backend: Arc<dyn Backend>, cfg: ServeConfig) -> Self {
        let (addr_tx, addr_rx) = mpsc::channel();
        let (shutdown_tx, shutdown_rx) = tokio::sync::oneshot::channel::<()>();
        let thread = std::thread::spawn(move || -> Result<(), String> {
            let runtime = tokio::runtime::Builder::new_multi_thread()
                .worker_threads(2)
                .enable_all()
                .build()
                .map_err(|e| e.to_string())?;
            let result = runtime.block_on(async move {
                let server = match magvlaq_serve::bind(backend, cfg).await {
                    Ok(server) => server,
                    Err(e) => {
                        let _ = addr_tx.send(Err(e.to_string()));
                        return Err(e.to_string());
                    }
                };
                let _ = addr_tx.send(Ok(server.local_addr()));
                server
                    .run(async move {
                        let _ = shutdown_rx.await;
                    })
                    .await
                    .map_err(|e| e.to_string())
            });
            runtime.shutdown_timeout(RUNTIME_SHUTDOWN_TIMEOUT);
            result
        });
        let addr = match addr_rx.recv_timeout(START_STOP_TIMEOUT) {
            Ok(Ok(addr)) => addr,
            Ok(Err(e)) => panic!("server failed to start: {e}"),
            Err(e) => panic!("server did not start: {e}"),
        };
        Self { addr, shutdown: Some(shutdown_tx), thread: Some(thread) }
    }

    pub fn url(&self, path: &str) -> String {
        format!("http://{}{}", self.addr, path)
    }

    /// Stops the server and returns what `run` returned.
    pub fn stop(mut self) -> Result<(), String> {
        self.stop_inner()
    }

    fn stop_inner(&mut self) -> Result<(), String> {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
        match self.thread.take() {
            Some(t) => t.join().map_err(|_| "server thread panicked".to_string())?,
            None => Ok(()),
        }
    }
}

impl Drop for TestServer {
    fn drop(&mut self) {
        let _ = self.stop_inner();
    }
}

/// A blocking client with a timeout and no connection reuse surprises.
pub fn client() -> reqwest::blocking::Client {
    reqwest::blocking::Client::builder().timeout(CLIENT_TIMEOUT).build().expect("client builds")
}

/// A `w`×`h` PNG.
pub fn png(w: u32, h: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 7) as u8, (y * 13) as u8, 99]));
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).expect("PNG encodes");
    out.into_inner()
}

/// `n` float32 records of `floats` values each, little-endian.
pub fn points(n: usize, floats: usize) -> Vec<u8> {
    (0..n * floats).flat_map(|i| (i as f32 * 0.5).to_le_bytes()).collect()
}

/// A binary part with a file name.
pub fn file_part(bytes: Vec<u8>, name: &str) -> Part {
    Part::bytes(bytes).file_name(name.to_string())
}

/// A form with one small image and a 10-point KITTI scan.
pub fn valid_form() -> Form {
    Form::new().part("image", file_part(png(8, 4), "front.png")).part("points", file_part(points(10, 4), "scan.bin"))
}

/// Parses an error answer and checks its shape: `{"error": non-empty string, "status": code}`.
pub fn error_json(response: reqwest::blocking::Response, expected: u16) -> String {
    let status = response.status().as_u16();
    let ctype = response.headers().get("content-type").and_then(|v| v.to_str().ok()).unwrap_or("").to_string();
    let text = response.text().expect("body reads");
    assert_eq!(status, expected, "status (body: {text})");
    assert!(ctype.starts_with("application/json"), "content type {ctype:?} (body: {text})");
    let v: serde_json::Value = serde_json::from_str(&text).expect("error body is JSON");
    assert_eq!(v["status"].as_u64(), Some(u64::from(expected)), "status field in {text}");
    let message = v["error"].as_str().expect("error field is a string").to_string();
    assert!(!message.is_empty(), "empty error message");
    message
}
