//! magvlaq-serve: the HTTP localisation service behind `magvlaq serve`.
//!
//! The service is generic over a [`Backend`] (in production the trained localiser, in tests
//! a fake) and exposes two routes:
//!
//! * `POST /localize` — `multipart/form-data` with one or more `image` fields (PNG/JPEG
//!   bytes, placed side by side in the order given), an optional `points` field (float32
//!   little-endian records), an optional `points_format` text field (`xyz`, `xyzi` or
//!   `nuscenes5`; default `xyzi`, i.e. a KITTI velodyne `.bin`) and an optional `k` text
//!   field (`1..=max_k`). Answers `200` with the [`Localization`] JSON, the same document as
//!   `magvlaq localize --json`.
//! * `GET /health` — `200` with `{"status": "ok", "in_flight": n, "queued": m, ...}` merged
//!   with [`Backend::describe`].
//!
//! Every error is a JSON document `{"error": "...", "status": N}`: `400` for a malformed
//! request (including more than [`ServeConfig::max_images`] images or more than
//! [`ServeConfig::max_pixels`] pixels in all, read from the image headers before decoding), `413` for a body over [`ServeConfig::max_body_bytes`], `415` for a body that is
//! not `multipart/form-data`, `404`/`405` for an unknown route or method, `500` when the
//! backend fails or panics, `503` (with `Retry-After`) when the wait queue is full or a
//! request waited too long for a worker, `504` when a localisation outran
//! [`ServeConfig::request_timeout`], and `408` when the client was too slow sending its body.
//!
//! ```text
//! curl -F image=@front.png -F points=@scan.bin -F k=5 http://127.0.0.1:8080/localize
//! ```
//!
//! Localisations run on tokio's blocking pool, at most [`ServeConfig::max_concurrent`] at
//! once, with at most [`ServeConfig::max_queued`] more requests admitted and waiting; the
//! bound holds even for localisations whose request has already timed out, because the
//! worker keeps its permits until the backend returns.
//!
//! Connections are HTTP/1.1. A connection that has not sent a whole request head within
//! [`ServeConfig::header_timeout`] is closed, and so is a keep-alive connection idle for as
//! long; on shutdown the server stops accepting, lets the requests in progress finish for at
//! most [`ServeConfig::shutdown_grace`], then closes what is left.

mod api_error;
mod body;
mod form;
mod gate;
mod handlers;

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use axum::extract::DefaultBodyLimit;
use axum::routing::{get, post};
use axum::Router;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::service::TowerToHyperService;
pub use magvlaq_data::types::PointFormat;
pub use magvlaq_localize::{
    DecodeLimits, Localization, LocalizeError, QueryInput, DEFAULT_MAX_IMAGES, DEFAULT_MAX_PIXELS,
};
use tokio::net::TcpStream;
use tokio::sync::watch;
use tokio::task::JoinSet;

/// Default [`ServeConfig::max_body_bytes`]: 64 MiB.
pub const DEFAULT_MAX_BODY_BYTES: usize = 64 * 1024 * 1024;
/// Default [`ServeConfig::max_concurrent`].
pub const DEFAULT_MAX_CONCURRENT: usize = 2;
/// Default [`ServeConfig::max_queued`].
pub const DEFAULT_MAX_QUEUED: usize = 16;
/// Default [`ServeConfig::request_timeout`].
pub const DEFAULT_REQUEST_TIMEOUT: Duration = Duration::from_secs(60);
/// Default [`ServeConfig::header_timeout`].
pub const DEFAULT_HEADER_TIMEOUT: Duration = Duration::from_secs(10);
/// Default [`ServeConfig::shutdown_grace`].
pub const DEFAULT_SHUTDOWN_GRACE: Duration = Duration::from_secs(10);
/// Pause after an accept error that is not the peer's (e.g. out of file descriptors).
const ACCEPT_ERROR_PAUSE: Duration = Duration::from_secs(1);
/// Default [`ServeConfig::default_k`].
pub const DEFAULT_K: usize = 10;
/// Default [`ServeConfig::addr`]: loopback only.
pub const DEFAULT_ADDR: SocketAddr = SocketAddr::new(std::net::IpAddr::V4(std::net::Ipv4Addr::LOCALHOST), 8080);

/// What the service localises with.
///
/// [`Backend::localize`] is called on a blocking thread (tokio's blocking pool), never on
/// the async runtime; [`Backend::describe`] and [`Backend::max_k`] are called on the
/// runtime and must be cheap (no I/O, no model work).
pub trait Backend: Send + Sync + 'static {
    /// Localises one decoded query, returning the `k` best tiles. Blocking and CPU-bound.
    /// A [`LocalizeError::BadInput`] becomes HTTP 400, a [`LocalizeError::Internal`] 500; a
    /// panic is caught and becomes 500 too.
    fn localize(&self, query: QueryInput, k: usize) -> Result<Localization, LocalizeError>;

    /// JSON for `GET /health` (index rows, model hash, ...). An object is merged into
    /// `{"status": "ok", ...}` (the server's own keys win); any other value is placed under
    /// `"backend"`.
    fn describe(&self) -> serde_json::Value;

    /// Largest `k` a request may ask for (at least 1).
    fn max_k(&self) -> usize;
}

/// How the service listens and how much it accepts.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServeConfig {
    /// Where to listen; port 0 picks a free port (see [`Server::local_addr`]).
    pub addr: SocketAddr,
    /// Largest request body accepted; larger bodies get 413.
    pub max_body_bytes: usize,
    /// Localisations running at once (at least 1).
    pub max_concurrent: usize,
    /// Requests admitted and waiting beyond those running; more get 503 with `Retry-After`.
    pub max_queued: usize,
    /// Deadline for a whole `POST /localize` (receiving the body, waiting for a worker and
    /// localising); past it the request gets 408, 503 or 504 depending on the stage.
    pub request_timeout: Duration,
    /// `k` when the request has no `k` field (capped at [`Backend::max_k`]).
    pub default_k: usize,
    /// Images one request may carry; more get 400.
    pub max_images: usize,
    /// Pixels over all images of one request (read from the headers, before decoding);
    /// more get 400.
    pub max_pixels: u64,
    /// Longest wait for a whole request head, and longest idle time of a keep-alive
    /// connection between requests; then the connection is closed.
    pub header_timeout: Duration,
    /// After the shutdown signal: longest wait for the requests in progress before the
    /// remaining connections are closed.
    pub shutdown_grace: Duration,
}

impl Default for ServeConfig {
    fn default() -> Self {
        Self {
            addr: DEFAULT_ADDR,
            max_body_bytes: DEFAULT_MAX_BODY_BYTES,
            max_concurrent: DEFAULT_MAX_CONCURRENT,
            max_queued: DEFAULT_MAX_QUEUED,
            request_timeout: DEFAULT_REQUEST_TIMEOUT,
            default_k: DEFAULT_K,
            max_images: DEFAULT_MAX_IMAGES,
            max_pixels: DEFAULT_MAX_PIXELS,
            header_timeout: DEFAULT_HEADER_TIMEOUT,
            shutdown_grace: DEFAULT_SHUTDOWN_GRACE,
        }
    }
}

impl ServeConfig {
    /// The defaults, listening on `addr`.
    pub fn new(addr: SocketAddr) -> Self {
        Self { addr, ..Self::default() }
    }

    /// Refuses settings the service cannot work with (zero workers, zero body limit, zero
    /// timeouts, zero default `k`, no image or pixel allowed).
    pub fn validate(&self) -> Result<(), ServeError> {
        let bad = |what: &str| Err(ServeError::Config(what.to_string()));
        if self.max_concurrent == 0 {
            return bad("max_concurrent must be at least 1");
        }
        if self.max_body_bytes == 0 {
            return bad("max_body_bytes must be at least 1");
        }
        if self.request_timeout.is_zero() {
            return bad("request_timeout must be positive");
        }
        if self.default_k == 0 {
            return bad("default_k must be at least 1");
        }
        if self.max_images == 0 || self.max_pixels == 0 {
            return bad("max_images and max_pixels must be at least 1");
        }
        if self.header_timeout.is_zero() {
            return bad("header_timeout must be positive");
        }
        Ok(())
    }
}

/// Why the service could not start or stopped.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// The configuration is unusable.
    #[error("invalid serve configuration: {0}")]
    Config(String),
    /// The address could not be bound.
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        addr: SocketAddr,
        #[source]
        source: std::io::Error,
    },
    /// The listener failed while serving.
    #[error("server I/O error: {0}")]
    Io(#[from] std::io::Error),
}

/// The service's routes (`POST /localize`, `GET /health`, JSON 404/405 fallbacks) with
/// request logging, ready to be served or embedded. A `max_concurrent` of 0 is treated as 1;
/// use [`ServeConfig::validate`] to refuse it instead.
pub fn router(backend: Arc<dyn Backend>, cfg: &ServeConfig) -> Router {
    let state = Arc::new(handlers::AppState::new(backend, cfg));
    Router::new()
        .route("/localize", post(handlers::localize))
        .route("/health", get(handlers::health))
        .method_not_allowed_fallback(handlers::method_not_allowed)
        .fallback(handlers::not_found)
        // The handler enforces `max_body_bytes` itself while reading; this limit only has to
        // let the already-bounded body through the multipart parser.
        .layer(DefaultBodyLimit::max(cfg.max_body_bytes.max(1)))
        .layer(axum::middleware::from_fn(handlers::log_request))
        .with_state(state)
}

/// A bound, not yet running server: [`bind`] it, read [`Server::local_addr`], then
/// [`Server::run`] it until a shutdown future completes.
pub struct Server {
    listener: tokio::net::TcpListener,
    addr: SocketAddr,
    router: Router,
    header_timeout: Duration,
    shutdown_grace: Duration,
}

impl Server {
    /// The address actually bound (the real port when the configuration asked for port 0).
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// Serves until `shutdown` completes, then stops accepting, lets the requests in
    /// progress finish for at most [`ServeConfig::shutdown_grace`] (idle connections close
    /// at once), closes the connections still open and returns.
    ///
    /// A localisation whose request already timed out or was cut off keeps running on its
    /// blocking thread until the backend returns; dropping the tokio runtime waits for it,
    /// so a caller that must exit promptly should use `Runtime::shutdown_timeout`.
    pub async fn run(self, shutdown: impl Future<Output = ()> + Send + 'static) -> Result<(), ServeError> {
        let Server { listener, addr, router, header_timeout, shutdown_grace } = self;
        let (stop_tx, stop_rx) = watch::channel(false);
        let mut connections = JoinSet::new();
        let mut shutdown = std::pin::pin!(shutdown);
        tracing::info!(%addr, "serving");
        loop {
            tokio::select! {
                () = &mut shutdown => break,
                accepted = listener.accept() => match accepted {
                    Ok((tcp, _peer)) => {
                        connections.spawn(serve_connection(tcp, router.clone(), header_timeout, stop_rx.clone()));
                    }
                    Err(e) if is_peer_error(&e) => tracing::debug!("accept: {e}"),
                    Err(e) => {
                        tracing::warn!("accept failed ({e}); pausing {} s", ACCEPT_ERROR_PAUSE.as_secs());
                        tokio::time::sleep(ACCEPT_ERROR_PAUSE).await;
                    }
                },
                Some(_) = connections.join_next(), if !connections.is_empty() => {}
            }
        }
        drop(listener);
        // Every connection finishes its request in progress (if any) and closes.
        let _ = stop_tx.send(true);
        let open = connections.len();
        let drained = tokio::time::timeout(shutdown_grace, async { while connections.join_next().await.is_some() {} })
            .await
            .is_ok();
        if !drained {
            tracing::warn!(
                "{} of {open} connections still open {:.1} s after the shutdown signal; closing them",
                connections.len(),
                shutdown_grace.as_secs_f64()
            );
            connections.shutdown().await;
        }
        tracing::info!(%addr, "server stopped");
        Ok(())
    }
}

/// Whether an accept error is the peer's doing (the listener itself is fine).
fn is_peer_error(e: &std::io::Error) -> bool {
    use std::io::ErrorKind::{ConnectionAborted, ConnectionRefused, ConnectionReset};
    matches!(e.kind(), ConnectionAborted | ConnectionRefused | ConnectionReset)
}

/// Serves one HTTP/1.1 connection until it closes, its head or idle timeout fires, or the
/// stop signal asks it to finish the request in progress and close.
async fn serve_connection(tcp: TcpStream, router: Router, header_timeout: Duration, mut stop: watch::Receiver<bool>) {
    // Small JSON answers: do not wait for Nagle.
    if let Err(e) = tcp.set_nodelay(true) {
        tracing::debug!("cannot set TCP_NODELAY: {e}");
    }
    let mut builder = hyper::server::conn::http1::Builder::new();
    builder.timer(TokioTimer::new()).header_read_timeout(header_timeout);
    let connection = builder.serve_connection(TokioIo::new(tcp), TowerToHyperService::new(router));
    let mut connection = std::pin::pin!(connection);
    tokio::select! {
        result = connection.as_mut() => {
            if let Err(e) = result {
                tracing::debug!("connection ended: {e}");
            }
        }
        () = async {
            // The guard `wait_for` returns must not live across the drain below.
            let _ = stop.wait_for(|stopping| *stopping).await;
        } => {
            connection.as_mut().graceful_shutdown();
            if let Err(e) = connection.await {
                tracing::debug!("connection ended while stopping: {e}");
            }
        }
    }
}

/// Validates `cfg` and binds `cfg.addr` (port 0 allowed).
pub async fn bind(backend: Arc<dyn Backend>, cfg: ServeConfig) -> Result<Server, ServeError> {
    cfg.validate()?;
    let listener =
        tokio::net::TcpListener::bind(cfg.addr).await.map_err(|source| ServeError::Bind { addr: cfg.addr, source })?;
    let addr = listener.local_addr().map_err(|source| ServeError::Bind { addr: cfg.addr, source })?;
    let router = router(backend, &cfg);
    Ok(Server { listener, addr, router, header_timeout: cfg.header_timeout, shutdown_grace: cfg.shutdown_grace })
}

/// [`bind`] then [`Server::run`]: serves on `cfg.addr` until `shutdown` completes.
pub async fn serve(
    backend: Arc<dyn Backend>,
    cfg: ServeConfig,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServeError> {
    bind(backend, cfg).await?.run(shutdown).await
}

/// Completes on Ctrl-C or (on Unix) SIGTERM: the shutdown future for the CLI. If a signal
/// handler cannot be installed it is logged and that signal is ignored.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        if let Err(e) = tokio::signal::ctrl_c().await {
            tracing::warn!("cannot listen for Ctrl-C: {e}");
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(e) => {
                tracing::warn!("cannot listen for SIGTERM: {e}");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        () = ctrl_c => tracing::info!("Ctrl-C received, shutting down"),
        () = term => tracing::info!("SIGTERM received, shutting down"),
    }
}
