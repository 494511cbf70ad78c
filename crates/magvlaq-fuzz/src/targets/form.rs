//! The service's `POST /localize` form, through the real router with a fake backend: any
//! body must get a 2xx answer or a 4xx JSON error, never a 5xx or a panic.

use std::sync::Arc;

use axum::body::Body;
use axum::http::{header, Request};
use magvlaq_localize::{Hit, PositionEstimate, Timing};
use magvlaq_serve::{Backend, Localization, LocalizeError, QueryInput, ServeConfig};
use tower::ServiceExt;

use super::setup;
use crate::{FuzzError, Outcome, Target};

/// The multipart boundary the fuzzed bodies use.
const BOUNDARY: &str = "XyZ";
/// The largest `k` the fake backend offers.
const FAKE_MAX_K: usize = 8;

/// Answers every decoded query with one fixed hit.
struct FakeBackend;

impl Backend for FakeBackend {
    fn localize(&self, _query: QueryInput, k: usize) -> Result<Localization, LocalizeError> {
        let hit = Hit {
            rank: 1,
            row: 0,
            id: "t".into(),
            east: 0.0,
            north: 0.0,
            zone: "32N".into(),
            lat: 0.0,
            lon: 0.0,
            distance: 0.0,
        };
        Ok(Localization {
            estimate: PositionEstimate {
                east: 0.0,
                north: 0.0,
                zone: "32N".into(),
                lat: 0.0,
                lon: 0.0,
                support: 1,
                spread_m: 0.0,
            },
            hits: vec![hit; k.min(1)],
            search: "exact".into(),
            camera: true,
            lidar: false,
            timing: Timing::default(),
        })
    }

    fn describe(&self) -> serde_json::Value {
        serde_json::Value::Null
    }

    fn max_k(&self) -> usize {
        FAKE_MAX_K
    }
}

pub struct Form {
    runtime: tokio::runtime::Runtime,
    router: axum::Router,
}

impl Form {
    pub fn new() -> Result<Self, FuzzError> {
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| setup("form")(e.to_string()))?;
        // Small limits, so that the size checks are reached by small inputs too.
        let cfg = ServeConfig { max_images: 3, max_pixels: 4096, max_body_bytes: 1 << 20, ..ServeConfig::default() };
        let router = magvlaq_serve::router(Arc::new(FakeBackend), &cfg);
        Ok(Self { runtime, router })
    }
}

/// One form part.
fn part(name: &str, file: Option<&str>, bytes: &[u8]) -> Vec<u8> {
    let mut p = format!("--{BOUNDARY}\r\ncontent-disposition: form-data; name=\"{name}\"").into_bytes();
    if let Some(f) = file {
        p.extend_from_slice(format!("; filename=\"{f}\"").as_bytes());
    }
    p.extend_from_slice(b"\r\n\r\n");
    p.extend_from_slice(bytes);
    p.extend_from_slice(b"\r\n");
    p
}

/// A 4 x 3 PNG.
fn png() -> Vec<u8> {
    let img = image::RgbImage::from_fn(4, 3, |x, y| image::Rgb([x as u8 * 60, y as u8 * 80, 7]));
    let mut out = std::io::Cursor::new(Vec::new());
    let _ = img.write_to(&mut out, image::ImageFormat::Png);
    out.into_inner()
}

impl Target for Form {
    fn name(&self) -> &'static str {
        "form"
    }

    fn seeds(&self) -> Vec<Vec<u8>> {
        let scan: Vec<u8> = (0..40).flat_map(|i| (i as f32 * 0.5).to_le_bytes()).collect();
        let end = format!("--{BOUNDARY}--\r\n").into_bytes();
        let forms = [
            [part("image", Some("front.png"), &png()), part("points", Some("scan.bin"), &scan), part("k", None, b"3")]
                .concat(),
            [
                part("points", Some("scan.bin"), &scan),
                part("points_format", None, b"xyzi"),
                part("heading", None, b"1.5"),
            ]
            .concat(),
            [part("image", Some("a.png"), &png()), part("image", Some("b.png"), &png())].concat(),
        ];
        forms.into_iter().map(|f| [f, end.clone()].concat()).collect()
    }

    fn run(&mut self, input: &[u8]) -> Result<Outcome, String> {
        let request = Request::post("/localize")
            .header(header::CONTENT_TYPE, format!("multipart/form-data; boundary={BOUNDARY}"))
            .header(header::CONTENT_LENGTH, input.len())
            .body(Body::from(input.to_vec()))
            .map_err(|e| format!("building the request: {e}"))?;
        let router = self.router.clone();
        let (status, body) = self.runtime.block_on(async move {
            let response = router.oneshot(request).await.map_err(|e| format!("router: {e}"))?;
            let status = response.status();
            let body =
                axum::body::to_bytes(response.into_body(), usize::MAX).await.map_err(|e| format!("body: {e}"))?;
            Ok::<_, String>((status, body))
        })?;
        if !(status.is_success() || status.is_client_error()) {
            return Err(format!("HTTP {status} for a client's body: {}", String::from_utf8_lossy(&body)));
        }
        if serde_json::from_slice::<serde_json::Value>(&body).is_err() {
            return Err(format!("HTTP {status} with a body that is not JSON"));
        }
        Ok(if status.is_success() { Outcome::Accepted } else { Outcome::Refused })
    }
}
