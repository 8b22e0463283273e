//! Deadlines of every request but an upload's PATCH (whose body may stream for hours
//! and is bounded by its own idle time and minimum rate, `tus`): the body is read with
//! at most [`crate::Limits::request_body_idle`] between frames, else 408.

use axum::body::{Body, HttpBody};
use axum::extract::{Request, State};
use axum::http::StatusCode;
use axum::middleware::Next;
use axum::response::Response;
use futures_util::StreamExt;

use crate::AppState;
use crate::error::problem_response;

/// Largest body buffered here, bytes: axum's own default for JSON bodies.
const MAX_BODY_BYTES: usize = 2 << 20;

/// Reads the request's body with the idle limit between frames, then hands it on.
/// A request without a body (most are GETs: tiles, traces) passes through untouched.
pub(crate) async fn buffer_body(
    State(state): State<AppState>,
    req: Request,
    next: Next,
) -> Response {
    if req.body().size_hint().exact() == Some(0) {
        return next.run(req).await;
    }
    let (parts, body) = req.into_parts();
    let idle = state.limits.request_body_idle;
    let mut stream = body.into_data_stream();
    let mut buf = Vec::new();
    loop {
        match tokio::time::timeout(idle, stream.next()).await {
            Ok(None) => break,
            Ok(Some(Ok(frame))) => {
                if buf.len() + frame.len() > MAX_BODY_BYTES {
                    return problem_response(
                        StatusCode::PAYLOAD_TOO_LARGE,
                        "body-too-large",
                        Some(format!(
                            "a request body holds at most {MAX_BODY_BYTES} bytes"
                        )),
                        vec![],
                    );
                }
                buf.extend_from_slice(&frame);
            }
            Ok(Some(Err(e))) => {
                return problem_response(
                    StatusCode::BAD_REQUEST,
                    "body-unreadable",
                    Some(format!("the request body broke off: {e}")),
                    vec![],
                );
            }
            Err(_) => {
                return problem_response(
                    StatusCode::REQUEST_TIMEOUT,
                    "body-timeout",
                    Some(format!(
                        "the request body paused for longer than {idle:?}; send it whole"
                    )),
                    vec![],
                );
            }
        }
    }
    next.run(Request::from_parts(parts, Body::from(buf))).await
}
