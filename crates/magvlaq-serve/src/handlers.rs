//! The route handlers, the JSON fallbacks and the request log.

use std::sync::Arc;
use std::time::Duration;

use axum::body::Body;
use axum::extract::{FromRequest, Request, State};
use axum::http::{header, request::Parts, HeaderMap, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::Json;
use magvlaq_localize::{DecodeLimits, Localization, LocalizeError, QueryInput};
use tokio::time::Instant;

use crate::api_error::ApiError;
use crate::body::{self, BodyError};
use crate::form::{self, LocalizeForm};
use crate::gate::Gate;
use crate::{Backend, ServeConfig};

/// The only request body type `POST /localize` accepts.
const MULTIPART_FORM_DATA: &str = "multipart/form-data";
/// Longest time spent draining the body of a request refused before it was read.
const REFUSED_DRAIN_TIMEOUT: Duration = Duration::from_secs(5);

/// What every handler shares.
pub(crate) struct AppState {
    backend: Arc<dyn Backend>,
    gate: Gate,
    max_body_bytes: usize,
    max_concurrent: usize,
    max_queued: usize,
    request_timeout: Duration,
    default_k: usize,
    limits: DecodeLimits,
    header_timeout: Duration,
}

impl AppState {
    pub fn new(backend: Arc<dyn Backend>, cfg: &ServeConfig) -> Self {
        Self {
            backend,
            gate: Gate::new(cfg.max_concurrent, cfg.max_queued),
            max_body_bytes: cfg.max_body_bytes,
            max_concurrent: cfg.max_concurrent.max(1),
            max_queued: cfg.max_queued,
            request_timeout: cfg.request_timeout,
            default_k: cfg.default_k,
            limits: DecodeLimits { max_images: cfg.max_images, max_pixels: cfg.max_pixels },
            header_timeout: cfg.header_timeout,
        }
    }
}

type Shared = State<Arc<AppState>>;

/// `GET /health`.
pub(crate) async fn health(State(app): Shared) -> Response {
    let mut doc = serde_json::Map::new();
    match app.backend.describe() {
        serde_json::Value::Object(map) => doc.extend(map),
        serde_json::Value::Null => {}
        other => {
            doc.insert("backend".to_string(), other);
        }
    }
    let own = serde_json::json!({
        "status": "ok",
        "version": env!("CARGO_PKG_VERSION"),
        "in_flight": app.gate.in_flight(),
        "queued": app.gate.queued(),
        "max_concurrent": app.max_concurrent,
        "max_queued": app.max_queued,
        "max_body_bytes": app.max_body_bytes,
        "max_k": app.backend.max_k(),
        "default_k": app.default_k.clamp(1, app.backend.max_k().max(1)),
        "request_timeout_s": app.request_timeout.as_secs_f64(),
        "header_timeout_s": app.header_timeout.as_secs_f64(),
        "max_images": app.limits.max_images,
        "max_pixels": app.limits.max_pixels,
    });
    if let serde_json::Value::Object(own) = own {
        doc.extend(own);
    }
    Json(serde_json::Value::Object(doc)).into_response()
}

/// Unknown route: JSON 404.
pub(crate) async fn not_found(request: Request) -> Response {
    ApiError::new(StatusCode::NOT_FOUND, format!("no route {}", request.uri().path())).into_response()
}

/// Known route, wrong method: JSON 405.
pub(crate) async fn method_not_allowed(request: Request) -> Response {
    ApiError::new(
        StatusCode::METHOD_NOT_ALLOWED,
        format!("{} is not allowed on {}", request.method(), request.uri().path()),
    )
    .into_response()
}

/// One log line per request: method, path, status, milliseconds.
pub(crate) async fn log_request(request: Request, next: Next) -> Response {
    let start = std::time::Instant::now();
    let method = request.method().clone();
    let path = request.uri().path().to_string();
    let response = next.run(request).await;
    let status = response.status().as_u16();
    let ms = start.elapsed().as_secs_f64() * 1e3;
    if response.status().is_server_error() {
        tracing::warn!(%method, %path, status, ms = format_args!("{ms:.1}"), "request");
    } else {
        tracing::info!(%method, %path, status, ms = format_args!("{ms:.1}"), "request");
    }
    response
}

/// The announced `Content-Length`, if any and parseable.
fn content_length(headers: &HeaderMap) -> Option<u64> {
    headers.get(header::CONTENT_LENGTH)?.to_str().ok()?.trim().parse().ok()
}

/// Whether the request says its body is `multipart/form-data`.
fn is_multipart(headers: &HeaderMap) -> bool {
    headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.split(';').next())
        .is_some_and(|mime| mime.trim().eq_ignore_ascii_case(MULTIPART_FORM_DATA))
}

/// `POST /localize`.
pub(crate) async fn localize(State(app): Shared, request: Request) -> Response {
    match localize_inner(&app, request).await {
        Ok(localization) => Json(localization).into_response(),
        Err(e) => e.into_response(),
    }
}

/// Whether the client waits for `100 Continue` before sending its body (curl does for
/// large uploads): such a body need not be drained, it was never sent.
fn expects_continue(headers: &HeaderMap) -> bool {
    headers
        .get(header::EXPECT)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.trim().eq_ignore_ascii_case("100-continue"))
}

/// Refuses a request whose body was not read, after draining up to `max_body_bytes` of it
/// (for at most [`REFUSED_DRAIN_TIMEOUT`]) so the client gets to read the answer; a client
/// waiting for `100 Continue` is answered at once.
async fn refuse(app: &AppState, parts: &Parts, body: &mut Body, deadline: Instant, error: ApiError) -> ApiError {
    if !expects_continue(&parts.headers) {
        let drain_deadline = deadline.min(Instant::now() + REFUSED_DRAIN_TIMEOUT);
        body::drain(body, app.max_body_bytes, drain_deadline).await;
    }
    error
}

async fn localize_inner(app: &AppState, request: Request) -> Result<Localization, ApiError> {
    let deadline = Instant::now() + app.request_timeout;
    let (parts, mut body) = request.into_parts();
    if !is_multipart(&parts.headers) {
        let error = ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            format!("the body must be {MULTIPART_FORM_DATA} (fields: image, points, points_format, k)"),
        );
        return Err(refuse(app, &parts, &mut body, deadline, error).await);
    }
    let expected = content_length(&parts.headers);
    let too_large = || {
        ApiError::new(StatusCode::PAYLOAD_TOO_LARGE, format!("the body is over the {}-byte limit", app.max_body_bytes))
    };
    // Announced far over the limit: answer at once rather than drain it.
    let limit = u64::try_from(app.max_body_bytes).unwrap_or(u64::MAX);
    if expected.is_some_and(|n| n > limit.saturating_mul(2)) {
        return Err(too_large());
    }
    let Some(admitted) = app.gate.try_admit() else {
        let error = ApiError::overloaded(format!(
            "overloaded: {} localisations running and {} waiting; retry later",
            app.gate.in_flight(),
            app.gate.queued()
        ));
        return Err(refuse(app, &parts, &mut body, deadline, error).await);
    };
    let bytes = match body::read_limited(&mut body, app.max_body_bytes, expected, deadline).await {
        Ok(bytes) => bytes,
        Err(BodyError::TooLarge) => {
            // The body is flowing already (any `100 Continue` was sent): drain the rest.
            drop(admitted);
            body::drain(&mut body, app.max_body_bytes, deadline.min(Instant::now() + REFUSED_DRAIN_TIMEOUT)).await;
            return Err(too_large());
        }
        Err(BodyError::Timeout) => {
            return Err(ApiError::new(StatusCode::REQUEST_TIMEOUT, "timed out receiving the request body"))
        }
        Err(BodyError::Failed(e)) => return Err(ApiError::bad_request(format!("cannot read the request body: {e}"))),
    };
    let form = parse_form(app, parts, bytes).await?;
    let limits = app.limits;
    let Some(running) = app.gate.run(admitted, deadline).await else {
        return Err(ApiError::overloaded("timed out waiting for a free localisation worker; retry later"));
    };
    let backend = Arc::clone(&app.backend);
    let job = tokio::task::spawn_blocking(move || {
        // Held until the backend returns, even if the request has given up.
        let _running = running;
        run_query(backend.as_ref(), &form, &limits)
    });
    match tokio::time::timeout_at(deadline, job).await {
        Ok(Ok(Ok(localization))) => Ok(localization),
        Ok(Ok(Err(e))) if e.is_bad_input() => Err(ApiError::bad_request(e.to_string())),
        Ok(Ok(Err(e))) => {
            tracing::error!("localisation failed: {e}");
            Err(ApiError::internal(format!("localisation failed: {e}")))
        }
        Ok(Err(join)) => {
            let what = if join.is_panic() { "the localiser panicked" } else { "the localisation was cancelled" };
            tracing::error!("{what}: {join}");
            Err(ApiError::internal(format!("internal error: {what}")))
        }
        Err(_) => Err(ApiError::new(
            StatusCode::GATEWAY_TIMEOUT,
            format!("the localisation took longer than {:.1} s", app.request_timeout.as_secs_f64()),
        )),
    }
}

/// Parses the in-memory body as the multipart form.
async fn parse_form(app: &AppState, parts: Parts, bytes: Vec<u8>) -> Result<LocalizeForm, ApiError> {
    let request = Request::from_parts(parts, Body::from(bytes));
    let multipart = axum::extract::Multipart::from_request(request, &())
        .await
        .map_err(|e| ApiError::bad_request(format!("malformed multipart request: {}", e.body_text())))?;
    let form = form::parse(multipart, app.backend.max_k(), app.default_k, app.limits.max_images).await?;
    // Image sizes from their headers: a request over the pixel budget is refused before any
    // decoding (which runs on a worker).
    app.limits.check(&form.images).map_err(|e| ApiError::bad_request(e.to_string()))?;
    Ok(form)
}

/// Decodes the query and localises it (on a blocking thread).
fn run_query(backend: &dyn Backend, form: &LocalizeForm, limits: &DecodeLimits) -> Result<Localization, LocalizeError> {
    let points = form.points.as_ref().map(|(label, bytes)| (label.as_str(), bytes.as_slice(), form.point_format));
    let mut query = QueryInput::decode(&form.images, points, limits)?;
    query.heading = form.heading;
    backend.localize(query, form.k)
}
