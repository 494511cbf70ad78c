//! `magvlaq serve`: the localiser behind HTTP (`POST /localize`, `GET /health`).

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};
use magvlaq_serve::{Backend, ServeConfig};
use magvlaq_train::localize::{Localization, LocalizeError, Localizer, QueryInput, MAX_K};

use super::localize::LocalizerArgs;

/// Seconds a stopping server waits for localisations still running.
const SHUTDOWN_GRACE: Duration = Duration::from_secs(5);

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
    let localizer = a.localizer.load()?;
    let cfg = ServeConfig {
        addr: a.addr,
        max_body_bytes: a.max_body_mib.saturating_mul(1 << 20),
        max_concurrent: a.max_concurrent,
        max_queued: a.max_queued,
        request_timeout: Duration::from_secs(a.timeout_s),
        default_k: a.k,
    };
    let backend: Arc<dyn Backend> = Arc::new(LocalizerBackend(localizer));
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build().context("starting tokio")?;
    let result = runtime.block_on(async move {
        let server = magvlaq_serve::bind(backend, cfg).await?;
        // The first stdout line names the address (scripts and tests read it).
        println!("listening on http://{}", server.local_addr());
        server.run(magvlaq_serve::shutdown_signal()).await
    });
    runtime.shutdown_timeout(SHUTDOWN_GRACE);
    result.context("serving")
}
