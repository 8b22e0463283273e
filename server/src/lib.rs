//! The squatwatch HTTP API (axum): the only crate that knows HTTP.
//!
//! - `/livez` (process up), `/readyz` (database and blob store reachable),
//!   `/metrics` (Prometheus text);
//! - every route's role is declared in `routes.rs` and enforced by [`access`];
//! - `/api/v1/…` — versioned API, documented at `/api/openapi.json` and browsable at
//!   `/api/docs` (Swagger UI served from the binary: no CDN);
//! - errors are RFC 9457 problem+json ([`error`]); every response carries an
//!   `x-request-id`, which is also on every log line of the request.

pub mod access;
mod audit;
pub mod auth;
mod bundles;
mod detections;
pub mod error;
mod jobs;
mod metrics;
mod models;
mod openapi;
mod request_deadline;
mod routes;
mod sessions;
mod simulations;
mod sites;
mod studies;
mod tiles;
mod tokens;
mod track_fits;
mod trips;
mod tus;
mod upload_admission;
mod upload_hash;
mod web;

use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::Router;
use axum::extract::{MatchedPath, Request, State};
use axum::http::{HeaderName, Method, StatusCode};
use axum::middleware::{self, Next};
use axum::response::Response;
use tower_http::catch_panic::CatchPanicLayer;
use tower_http::request_id::{MakeRequestUuid, PropagateRequestIdLayer, SetRequestIdLayer};
use tower_http::timeout::TimeoutLayer;
use tower_http::trace::TraceLayer;
use utoipa_swagger_ui::SwaggerUi;

pub use error::{ApiError, Problem, ProblemItem};
pub use openapi::openapi;
pub use tus::MAX_UPLOAD_BYTES;

/// What every handler can reach.
#[derive(Debug, Clone)]
pub struct AppState {
    pub pool: db::PgPool,
    pub blobs: blob::BlobStore,
    pub limits: Limits,
    pub access: access::AccessPolicy,
    metrics: Arc<metrics::HttpMetrics>,
    failed_auth: Arc<access::throttle::FailedAuth>,
    remembered: Arc<access::remembered::RememberedCredentials>,
    tiles: Arc<tiles::TileCaches>,
    patches: Arc<upload_admission::PatchAdmission>,
}

impl AppState {
    pub fn new(pool: db::PgPool, blobs: blob::BlobStore) -> Self {
        AppState {
            pool,
            blobs,
            limits: Limits::default(),
            access: access::AccessPolicy::default(),
            metrics: Arc::new(metrics::HttpMetrics::default()),
            failed_auth: Arc::default(),
            remembered: Arc::default(),
            tiles: Arc::default(),
            patches: Arc::default(),
        }
    }
}

/// Bounds on what requests may cost the server.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// Parts (PATCH bodies, each a blob and a row) an upload may have; past it only a
    /// PATCH that completes the upload is taken.
    pub max_parts_per_upload: i64,
    /// Bytes all uploads not yet cleaned up may declare together (`None`: no quota).
    pub quota_bytes: Option<u64>,
    /// A local blob folder keeps at least this much free beside what the uploads are
    /// owed, bytes.
    pub min_free_bytes: u64,
    /// A PATCH that does not complete its upload carries at least this many bytes
    /// (one whose connection breaks keeps what arrived).
    pub min_patch_bytes: u64,
    /// After its first [`Limits::patch_rate_grace`], a PATCH body that averages
    /// less than this is cut as if interrupted (the bytes that arrived are kept).
    pub min_patch_rate_bytes_per_s: u64,
    pub patch_rate_grace: Duration,
    /// PATCH bodies received at once, in all and with one API token; past them a
    /// PATCH is answered 429 with Retry-After.
    pub max_patches_in_flight: usize,
    pub max_patches_per_token: usize,
    /// Every other request is answered within this (408 past it), and its body may
    /// pause at most `request_body_idle` between bytes.
    pub request_deadline: Duration,
    pub request_body_idle: Duration,
    /// Cases a study may have.
    pub max_study_cases: usize,
}

impl Default for Limits {
    /// 100 000 parts: a 64 GiB tar in 1 MiB PATCHes with room for 30 000
    /// interruptions; no quota; 1 GiB free; PATCHes of at least 1 MiB, averaging at
    /// least 16 KiB/s after their first minute (a GSM link does 30 KiB/s); 64 PATCH
    /// bodies at once (each holds up to ~6 MiB: two 1 MiB write buffers and the hash
    /// batches), 16 with one token (the CLI sends one at a time); 30 s per other
    /// request, its body pausing at most 10 s; 10 000 cases per study.
    fn default() -> Self {
        Self {
            max_parts_per_upload: 100_000,
            quota_bytes: None,
            min_free_bytes: 1 << 30,
            min_patch_bytes: 1 << 20,
            min_patch_rate_bytes_per_s: 16 << 10,
            patch_rate_grace: Duration::from_secs(60),
            max_patches_in_flight: 64,
            max_patches_per_token: 16,
            request_deadline: Duration::from_secs(30),
            request_body_idle: Duration::from_secs(10),
            max_study_cases: 10_000,
        }
    }
}

static REQUEST_ID: HeaderName = HeaderName::from_static("x-request-id");

/// The whole application router: the operations of [`routes`], each behind its
/// access check ([`access::gate`]), the API's deadlines, the frontend and the API
/// browser.
pub fn router(state: AppState) -> Router {
    let ops = routes::operations();
    let mut table = access::AccessTable::new();
    for o in &ops {
        table
            .entry(o.path)
            .or_default()
            .insert(o.method.clone(), o.access);
    }
    let (bounded, unbounded): (Vec<_>, Vec<_>) = ops.into_iter().partition(|o| o.has_deadline());
    let mut routed = Router::new();
    for o in bounded {
        routed = routed.route(o.path, o.route);
    }
    // Every API request but an upload's PATCH (whose body may stream for hours,
    // bounded by its own idle time and minimum rate) is answered within the deadline,
    // and its body may not pause longer than the idle time (`request_deadline`).
    routed = routed
        .route_layer(middleware::from_fn_with_state(
            state.clone(),
            request_deadline::buffer_body,
        ))
        // Outside the body's buffering: the deadline covers its reading too.
        .route_layer(TimeoutLayer::with_status_code(
            StatusCode::REQUEST_TIMEOUT,
            state.limits.request_deadline,
        ));
    for o in unbounded {
        routed = routed.route(o.path, o.route);
    }
    // Outermost of the routes: nothing is read or buffered for a caller not allowed.
    let gate = access::Gate {
        state: state.clone(),
        table: Arc::new(table),
    };
    let routed = routed.route_layer(middleware::from_fn_with_state(gate, access::gate));
    Router::new()
        .merge(routed)
        .merge(web::routes())
        .merge(SwaggerUi::new("/api/docs").url("/api/openapi.json", openapi()))
        .fallback(not_found)
        .layer(middleware::from_fn(error::problem_for_bare_errors))
        .layer(middleware::from_fn_with_state(state.clone(), record_metrics))
        .layer(CatchPanicLayer::custom(panic_response))
        .layer(PropagateRequestIdLayer::new(REQUEST_ID.clone()))
        .layer(
            TraceLayer::new_for_http().make_span_with(|req: &Request| {
                let id = req
                    .headers()
                    .get(&REQUEST_ID)
                    .and_then(|v| v.to_str().ok())
                    .unwrap_or("-");
                // The path only: a query string is the client's text (no secret is
                // ever taken from one, but nothing of it needs to be in the log).
                tracing::info_span!("request", request_id = %id, method = %req.method(), path = %req.uri().path())
            }),
        )
        .layer(SetRequestIdLayer::new(REQUEST_ID.clone(), MakeRequestUuid))
        .with_state(state)
}

async fn record_metrics(State(state): State<AppState>, req: Request, next: Next) -> Response {
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_string())
        .unwrap_or_else(|| "unmatched".into());
    // The method string is the client's: only the standard ones become series, so no
    // request can add one (a series lives as long as the server).
    let method = match *req.method() {
        Method::GET
        | Method::HEAD
        | Method::POST
        | Method::PUT
        | Method::PATCH
        | Method::DELETE
        | Method::OPTIONS => req.method().as_str(),
        _ => "other",
    }
    .to_owned();
    let start = Instant::now();
    let resp = next.run(req).await;
    state
        .metrics
        .observe(&method, &route, resp.status().as_u16(), start.elapsed());
    resp
}

fn panic_response(_: Box<dyn std::any::Any + Send + 'static>) -> Response {
    tracing::error!("handler panicked");
    error::problem_response(StatusCode::INTERNAL_SERVER_ERROR, "internal", None, vec![])
}

async fn not_found(uri: axum::http::Uri) -> ApiError {
    ApiError::not_found(format!("route {}", uri.path()))
}

/// Liveness: the process answers.
#[utoipa::path(get, path = "/livez", responses((status = 200, description = "alive")))]
async fn livez() -> &'static str {
    "ok"
}

/// Readiness: the database and the blob store are reachable.
#[utoipa::path(get, path = "/readyz", responses(
    (status = 200, description = "ready"),
    (status = 503, description = "a dependency is unreachable", body = Problem, content_type = "application/problem+json")
))]
async fn readyz(State(state): State<AppState>) -> Result<&'static str, ApiError> {
    let timeout = Duration::from_secs(3);
    match tokio::time::timeout(timeout, db::ping(&state.pool)).await {
        Ok(Ok(())) => {}
        Ok(Err(e)) => return Err(ApiError::Unavailable(format!("database: {e}"))),
        Err(_) => return Err(ApiError::Unavailable("database: timed out".into())),
    }
    match tokio::time::timeout(timeout, state.blobs.ping()).await {
        Ok(Ok(())) => Ok("ready"),
        Ok(Err(e)) => Err(ApiError::Unavailable(format!("blob store: {e}"))),
        Err(_) => Err(ApiError::Unavailable("blob store: timed out".into())),
    }
}

/// Serves the router until `shutdown` resolves.
pub async fn serve(
    listener: tokio::net::TcpListener,
    state: AppState,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    use axum::serve::ListenerExt;
    // TCP_NODELAY on every connection: `axum::serve` leaves Nagle's algorithm on, and a
    // streamed answer's small last segment then waits for the client's delayed ACK
    // (40 ms on Linux): the squat map's latency doubled on one request in ten.
    let listener = listener.tap_io(|tcp| {
        if let Err(e) = tcp.set_nodelay(true) {
            tracing::warn!(error = %e, "cannot set TCP_NODELAY");
        }
    });
    // The peer's address reaches the handlers (per-client limits).
    axum::serve(
        listener,
        router(state).into_make_service_with_connect_info::<std::net::SocketAddr>(),
    )
    .with_graceful_shutdown(shutdown)
    .await
}

#[cfg(test)]
mod tests;
