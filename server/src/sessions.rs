//! Browser sessions: a page logs in with an API token and then acts as that token by
//! cookie, since `<img>` tile requests and `EventSource` cannot send a header. The
//! session cookie is HttpOnly and SameSite=Strict (Secure over TLS); state-changing
//! requests carry the CSRF token of the `sw_csrf` cookie in `X-CSRF-Token`
//! (`access::gate` checks it, and the Origin).

use axum::Json;
use axum::extract::State;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use chrono::{DateTime, Utc};
use db::tokens::Role;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::access::{self, CSRF_COOKIE, Caller, ClientAddr, LoggedIn, SESSION_COOKIE};
use crate::{ApiError, AppState, auth};

/// The route of logging in (POST), the session's caller (GET) and logging out
/// (DELETE).
pub(crate) const LOGIN_ROUTE: &str = "/api/v1/session";

/// Logging in.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct LoginRequest {
    /// An API token's secret (`swt_…`).
    pub token: String,
}

/// Who a request acts as.
#[derive(Debug, Serialize, ToSchema)]
pub struct SessionView {
    pub token_id: i64,
    pub label: String,
    /// viewer, uploader, engineer or admin.
    #[schema(value_type = String)]
    pub role: Role,
    /// `session` (a browser's cookie) or `bearer` (an Authorization header).
    pub via: String,
    /// When the session ends at the latest (`None` for a bearer token).
    pub expires_at: Option<DateTime<Utc>>,
}

impl SessionView {
    fn of(c: &Caller) -> Self {
        SessionView {
            token_id: c.token_id,
            label: c.label.clone(),
            role: c.role,
            via: if c.session_id.is_some() {
                "session"
            } else {
                "bearer"
            }
            .into(),
            expires_at: c.session_expires_at,
        }
    }
}

/// Logs in with a token: sets the session cookie (HttpOnly) and the CSRF cookie
/// (which the page's scripts send back in `X-CSRF-Token`). Failures count towards the
/// client address's throttle.
#[utoipa::path(post, path = "/api/v1/session", request_body = LoginRequest, responses(
    (status = 201, body = SessionView, description = "logged in; Set-Cookie: sw_session (HttpOnly, SameSite=Strict), sw_csrf"),
    (status = 401, body = crate::Problem, content_type = "application/problem+json", description = "the token is unknown, revoked or expired"),
    (status = 429, body = crate::Problem, content_type = "application/problem+json", description = "too many failed authentications from this address; Retry-After says when to try again"),
))]
pub async fn log_in(
    State(state): State<AppState>,
    ClientAddr(client): ClientAddr,
    headers: HeaderMap,
    body: Result<Json<LoginRequest>, axum::extract::rejection::JsonRejection>,
) -> Result<Response, Response> {
    let policy = state.access.failed_auth;
    if let Err(wait) = state.failed_auth.check(policy, client) {
        return Err(access::throttled(wait));
    }
    let Json(req) =
        body.map_err(|e| ApiError::invalid_at("body", e.body_text()).into_response())?;
    let token = db::tokens::authenticate(&state.pool, &auth::secret_sha256(req.token.trim()))
        .await
        .map_err(|e| ApiError::Db(e).into_response())?;
    let Some(token) = token else {
        state.failed_auth.fail(policy, client);
        return Err(access::unauthenticated(
            "the token is unknown, revoked or expired",
        ));
    };
    let secret = auth::mint_secret();
    let csrf = auth::mint_secret();
    let lifetime = state.access.session_lifetime;
    let expires_at =
        Utc::now() + chrono::Duration::from_std(lifetime).unwrap_or(chrono::Duration::hours(12));
    let session_id = db::sessions::open(
        &state.pool,
        &db::sessions::NewSession {
            token_id: token.id,
            secret_sha256: auth::secret_sha256(&secret),
            csrf_sha256: auth::secret_sha256(&csrf),
            expires_at,
        },
    )
    .await
    .map_err(|e| ApiError::Db(e).into_response())?;
    let caller = Caller {
        token_id: token.id,
        label: token.label.clone(),
        role: token.role,
        session_id: Some(session_id),
        session_expires_at: Some(expires_at),
    };
    let secure = access::over_tls(&state.access, &headers);
    let max_age = lifetime.as_secs();
    let mut r = (StatusCode::CREATED, Json(SessionView::of(&caller))).into_response();
    let h = r.headers_mut();
    append_cookie(h, &cookie(SESSION_COOKIE, &secret, max_age, true, secure));
    append_cookie(h, &cookie(CSRF_COOKIE, &csrf, max_age, false, secure));
    r.extensions_mut().insert(LoggedIn(caller));
    Ok(r)
}

/// Who this request acts as: the session's token, or the bearer token.
#[utoipa::path(get, path = "/api/v1/session", responses(
    (status = 200, body = SessionView),
))]
pub async fn who_am_i(caller: Caller) -> Json<SessionView> {
    Json(SessionView::of(&caller))
}

/// Logs out: the session ends at once (its cookie no longer works anywhere) and the
/// cookies are cleared. A bearer token is not a session: revoke it instead.
#[utoipa::path(delete, path = "/api/v1/session", responses(
    (status = 204, description = "logged out; the cookies are cleared"),
))]
pub async fn log_out(
    State(state): State<AppState>,
    caller: Caller,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    if let Some(id) = caller.session_id {
        db::sessions::end(&state.pool, id).await?;
        state.remembered.forget_session(id);
    }
    let secure = access::over_tls(&state.access, &headers);
    let mut r = StatusCode::NO_CONTENT.into_response();
    let h = r.headers_mut();
    append_cookie(h, &cookie(SESSION_COOKIE, "", 0, true, secure));
    append_cookie(h, &cookie(CSRF_COOKIE, "", 0, false, secure));
    Ok(r)
}

/// A `Set-Cookie` value: the whole site, same-site requests only.
fn cookie(name: &str, value: &str, max_age_s: u64, http_only: bool, secure: bool) -> String {
    let mut c = format!("{name}={value}; Path=/; Max-Age={max_age_s}; SameSite=Strict");
    if http_only {
        c.push_str("; HttpOnly");
    }
    if secure {
        c.push_str("; Secure");
    }
    c
}

fn append_cookie(h: &mut HeaderMap, c: &str) {
    // Secrets are base64url: always a valid header value.
    if let Ok(v) = HeaderValue::from_str(c) {
        h.append(header::SET_COOKIE, v);
    }
}
