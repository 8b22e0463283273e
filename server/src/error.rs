//! The API's error type and its one mapping to HTTP: RFC 9457 problem+json.
//!
//! Client errors carry their detail; server errors are logged with the request id and
//! answered with a generic detail, never internal text.

use axum::Json;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use utoipa::ToSchema;

/// An RFC 9457 problem document.
#[derive(Debug, Serialize, ToSchema)]
pub struct Problem {
    /// A URI reference identifying the problem type.
    #[serde(rename = "type")]
    pub kind: String,
    pub title: String,
    pub status: u16,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub detail: Option<String>,
    /// Every offending field, file or row, when there are several.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub errors: Vec<ProblemItem>,
}

/// One offending item of a problem.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct ProblemItem {
    /// Where: a JSON path, a file name, `file:row`, …
    pub location: String,
    pub reason: String,
}

#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    #[error("{what} not found")]
    NotFound { what: String },
    #[error("{detail}")]
    BadRequest {
        detail: String,
        errors: Vec<ProblemItem>,
    },
    #[error("{0}")]
    Conflict(String),
    #[error("service unavailable: {0}")]
    Unavailable(String),
    #[error(transparent)]
    Db(#[from] db::DbError),
    #[error(transparent)]
    Blob(#[from] blob::BlobError),
}

impl ApiError {
    pub fn not_found(what: impl Into<String>) -> Self {
        ApiError::NotFound { what: what.into() }
    }

    /// 422 with every offending item (at least one), the detail listing them all.
    pub fn invalid(errors: Vec<ProblemItem>) -> Self {
        let detail = errors
            .iter()
            .map(|e| format!("{}: {}", e.location, e.reason))
            .collect::<Vec<_>>()
            .join("; ");
        ApiError::BadRequest { detail, errors }
    }

    /// 422 for one offending item.
    pub fn invalid_at(location: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::invalid(vec![ProblemItem {
            location: location.into(),
            reason: reason.into(),
        }])
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let (status, slug, detail, errors) = match self {
            ApiError::NotFound { what } => (
                StatusCode::NOT_FOUND,
                "not-found",
                Some(format!("{what} not found")),
                vec![],
            ),
            ApiError::BadRequest { detail, errors } => (
                StatusCode::UNPROCESSABLE_ENTITY,
                "invalid-request",
                Some(detail),
                errors,
            ),
            ApiError::Conflict(d) => (StatusCode::CONFLICT, "conflict", Some(d), vec![]),
            // `component: cause`: the cause (a driver's message, a path, a host) goes to
            // the log; the answer names the component only.
            ApiError::Unavailable(d) => {
                tracing::warn!(detail = %d, "service unavailable");
                let component = d.split_once(": ").map_or(d.as_str(), |(c, _)| c);
                return unavailable(&format!("{component} unavailable"));
            }
            ApiError::Db(e) if e.is_transient() => {
                tracing::warn!(error = %e, "database out of reach");
                return unavailable("the database is out of reach");
            }
            ApiError::Db(e) => {
                tracing::error!(error = %e, "database error");
                (StatusCode::INTERNAL_SERVER_ERROR, "internal", None, vec![])
            }
            ApiError::Blob(e @ (blob::BlobError::Store(_) | blob::BlobError::Io { .. })) => {
                tracing::warn!(error = %e, "blob store failed");
                return unavailable("the blob store failed");
            }
            ApiError::Blob(e) => {
                tracing::error!(error = %e, "blob store error");
                (StatusCode::INTERNAL_SERVER_ERROR, "internal", None, vec![])
            }
        };
        problem_response(status, slug, detail, errors)
    }
}

/// The largest id the API takes (the document's `maximum`, which is a float there:
/// `i64::MAX` itself has no exact one). Database ids are sequences far below it.
pub const MAX_ID: i64 = 9_000_000_000_000_000_000;

/// A path segment that must be an integer id of `what` (`bundle`, `job`) in
/// `1..=MAX_ID`.
pub fn positive_id(raw: &str, what: &str) -> Result<i64, ApiError> {
    raw.parse::<i64>()
        .ok()
        .filter(|id| (1..=MAX_ID).contains(id))
        .ok_or_else(|| ApiError::BadRequest {
            detail: format!("{what} id {raw:?} is not an integer in 1..={MAX_ID}"),
            errors: vec![ProblemItem {
                location: "path.id".into(),
                reason: format!("not an integer in 1..={MAX_ID}"),
            }],
        })
}

/// `raw` as a `T`, or a 422 naming where it stopped fitting, under `at` (`body`,
/// `body.dataset`).
pub(crate) fn parse_at<T: serde::de::DeserializeOwned>(
    raw: &serde_json::Value,
    at: &str,
) -> Result<T, ApiError> {
    serde_path_to_error::deserialize(raw).map_err(|e| {
        let path = e.path().to_string();
        let location = if path == "." {
            at.to_owned()
        } else {
            format!("{at}.{path}")
        };
        ApiError::invalid_at(location, e.into_inner().to_string())
    })
}

/// What a resource run by one job is while it has no result: its job's state as
/// `queued`, `running`, `failed` (discarded, or no job) or `cancelled`.
pub(crate) fn job_phase(job: Option<&db::queue::JobRecord>) -> &'static str {
    use db::queue::JobState;
    match job.map(|j| j.state) {
        Some(JobState::Running) => "running",
        Some(JobState::Discarded) | None => "failed",
        Some(JobState::Cancelled) => "cancelled",
        // Available, scheduled, blocked: waiting. (Completed without a result cannot
        // happen: both are written in one transaction.)
        _ => "queued",
    }
}

/// 503 with `Retry-After`: a store behind the server is out of reach for now (no
/// internals in the answer; the log has them).
fn unavailable(what: &str) -> Response {
    let mut r = problem_response(
        StatusCode::SERVICE_UNAVAILABLE,
        "unavailable",
        Some(format!("{what}; try again shortly")),
        vec![],
    );
    r.headers_mut()
        .insert(header::RETRY_AFTER, HeaderValue::from_static("5"));
    r
}

/// Builds a problem+json response.
pub fn problem_response(
    status: StatusCode,
    slug: &str,
    detail: Option<String>,
    errors: Vec<ProblemItem>,
) -> Response {
    let body = Problem {
        kind: format!("https://squatwatch.invalid/problems/{slug}"),
        title: status.canonical_reason().unwrap_or("error").to_string(),
        status: status.as_u16(),
        detail,
        errors,
    };
    let mut resp = (status, Json(body)).into_response();
    resp.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/problem+json"),
    );
    resp
}

/// Longest bare error body carried over as a problem's detail, bytes.
const BARE_DETAIL_BYTES: usize = 1024;

/// Middleware: an error response that is not problem+json already (axum's extractor
/// rejections are text/plain, a 405 has no body) becomes one. A client error keeps its
/// text, bounded, as the detail (it is about the request: a query string that does not
/// parse, a method the route lacks); a server error gets none.
pub async fn problem_for_bare_errors(
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    let resp = next.run(req).await;
    let status = resp.status();
    let is_problem = resp
        .headers()
        .get(header::CONTENT_TYPE)
        .is_some_and(|v| v.as_bytes().starts_with(b"application/problem+json"));
    if !(status.is_client_error() || status.is_server_error()) || is_problem {
        return resp;
    }
    let (parts, body) = resp.into_parts();
    let text = axum::body::to_bytes(body, 64 * 1024)
        .await
        .unwrap_or_default();
    let detail = status.is_client_error().then(|| {
        let t = String::from_utf8_lossy(&text);
        let mut end = t.len().min(BARE_DETAIL_BYTES);
        while !t.is_char_boundary(end) {
            end -= 1;
        }
        t[..end].trim().to_owned()
    });
    let slug = status
        .canonical_reason()
        .unwrap_or("error")
        .to_ascii_lowercase()
        .replace(' ', "-");
    let mut out = problem_response(status, &slug, detail.filter(|d| !d.is_empty()), vec![]);
    // Keep what the route said beside its body (Allow, Retry-After, tus headers).
    for (name, value) in &parts.headers {
        if name != header::CONTENT_TYPE && name != header::CONTENT_LENGTH {
            out.headers_mut().insert(name.clone(), value.clone());
        }
    }
    out
}
