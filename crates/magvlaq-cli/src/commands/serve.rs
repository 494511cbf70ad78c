//! `magvlaq serve`: the localiser behind HTTP (`POST /localize`, `GET /health`).

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};
use magvlaq_localize::{Localization, LocalizeError, Localizer, QueryInput, MAX_K};
use magvlaq_serve::{Backend, ServeConfig};

use super::localize::LocalizerArgs;

/// How long a stopped server's runtime waits for localisations still running on its
/// blocking threads (their requests were answered or cut off already).
const RUNTIME_SHUTDOWN_GRACE: Duration = Duration::from_secs(5);
/// Default `--max-megapixels` (the library's default pixel budget).
const DEFAULT_MAX_MEGAPIXELS: f64 = magvlaq_serve::DEFAULT_MAX_PIXELS as f64 / PIXELS_PER_MEGAPIXEL;
/// Pixels in a megapixel.
const PIXELS_PER_MEGAPIXEL: f64 = 1e6;

/// Options of `magvlaq serve`.
#[derive(clap::Args, Debug)]
pub struct ServeArgs {
    #[command(flatten)]
    pub localizer: LocalizerArgs,
    /// Address to listen on (port 0 picks a free one; the first line printed names it).
    #[arg(long, default_value = "127.0.0.1:8080")]
    pub addr: SocketAddr,
    /// Largest request body, MiB.
    #[arg(long, default_value_t = 64)]
    pub max_body_mib: usize,
    /// Localisations running at once.
    #[arg(long, default_value_t = magvlaq_serve::DEFAULT_MAX_CONCURRENT)]
    pub max_concurrent: usize,
    /// Requests waiting beyond those; more are answered 503 with Retry-After.
    #[arg(long, default_value_t = magvlaq_serve::DEFAULT_MAX_QUEUED)]
    pub max_queued: usize,
    /// Deadline of one request, seconds.
    #[arg(long, default_value_t = 60)]
    pub timeout_s: u64,
    /// k when a request gives none.
    #[arg(long, default_value_t = 10)]
    pub k: usize,
    /// Images one request may carry.
    #[arg(long, default_value_t = magvlaq_serve::DEFAULT_MAX_IMAGES)]
    pub max_images: usize,
    /// Megapixels over all images of one request (read from the image headers before decoding).
    #[arg(long, default_value_t = DEFAULT_MAX_MEGAPIXELS)]
    pub max_megapixels: f64,
    /// Seconds a connection may take to send a request head, and may stay idle between requests.
    #[arg(long, default_value_t = magvlaq_serve::DEFAULT_HEADER_TIMEOUT.as_secs())]
    pub header_timeout_s: u64,
    /// Seconds the server waits for requests in progress after Ctrl-C or SIGTERM.
    #[arg(long, default_value_t = magvlaq_serve::DEFAULT_SHUTDOWN_GRACE.as_secs())]
    pub shutdown_grace_s: u64,
}

/// The localiser as the service's backend.
struct LocalizerBackend(Localizer);

impl Backend for LocalizerBackend {
    fn localize(&self, query: QueryInput, k: usize) -> Result<Localization, LocalizeError> {
        self.0.localize(&query, k)
    }

    fn describe(&self) -> serde_json::Value {
        let s = self.0.index().schema();
        serde_json::json!({
            "index": self.0.index().dir().display().to_string(),
            "rows": s.rows,
            "dim": s.dim,
            "dtype": s.dtype,
            "hnsw": self.0.index().has_hnsw(),
            "map_types": s.map_types,
            "model_hash": s.model.hash,
        })
    }

    fn max_k(&self) -> usize {
        MAX_K.min(self.0.index().len()).max(1)
    }
}

/// Runs `magvlaq serve` until Ctrl-C or SIGTERM.
pub fn run(a: &ServeArgs) -> Result<()> {
    if !(a.max_megapixels.is_finite() && a.max_megapixels > 0.0) {
        anyhow::bail!("--max-megapixels must be a positive number, got {}", a.max_megapixels);
    }
    let localizer = a.localizer.load()?;
    let cfg = ServeConfig {
        addr: a.addr,
        max_body_bytes: a.max_body_mib.saturating_mul(1 << 20),
        max_concurrent: a.max_concurrent,
        max_queued: a.max_queued,
        request_timeout: Duration::from_secs(a.timeout_s),
        default_k: a.k,
        max_images: a.max_images,
        // Rounded down to whole pixels; at least one.
        max_pixels: ((a.max_megapixels * PIXELS_PER_MEGAPIXEL) as u64).max(1),
        header_timeout: Duration::from_secs(a.header_timeout_s),
        shutdown_grace: Duration::from_secs(a.shutdown_grace_s),
    };
    let backend: Arc<dyn Backend> = Arc::new(LocalizerBackend(localizer));
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build().context("starting tokio")?;
    let result = runtime.block_on(async move {
        let server = magvlaq_serve::bind(backend, cfg).await?;
        // The first stdout line names the address (scripts and tests read it).
        println!("listening on http://{}", server.local_addr());
        server.run(magvlaq_serve::shutdown_signal()).await
    });
    runtime.shutdown_timeout(RUNTIME_SHUTDOWN_GRACE);
    result.context("serving")
}
