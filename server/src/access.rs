//! Who may call what (`docs/access.md`). Every route's [`Access`] is declared once, in
//! `routes.rs`; [`gate`] enforces it on every request: it finds the caller (a bearer
//! token, or a browser session whose state-changing requests carry the CSRF token),
//! throttles failed authentications per client address, checks the role, hands the
//! handler its [`Caller`], and appends every state-changing request of a known caller,
//! and every login, to the audit log.

pub(crate) mod remembered;
pub(crate) mod throttle;

use std::collections::HashMap;
use std::net::{IpAddr, SocketAddr};
use std::sync::Arc;
use std::time::Duration;

use axum::extract::{ConnectInfo, FromRequestParts, MatchedPath, Request, State};
use axum::http::request::Parts;
use axum::http::{HeaderMap, HeaderValue, Method, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use db::tokens::{Role, TokenRecord};

use crate::error::problem_response;
use crate::{AppState, auth};
use remembered::Remembered;
pub use throttle::ThrottlePolicy;

/// Who may call an operation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// Anyone (health, tus discovery, logging in).
    Open,
    /// A caller whose role includes this one.
    Role(Role),
    /// `/metrics`: as [`AccessPolicy::metrics`] says.
    Metrics,
}

/// Who may read `/metrics`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum MetricsAccess {
    /// Anyone who reaches the port (a scraper on a private network).
    Open,
    /// Any valid token or session (a scraper sends `Authorization: Bearer`).
    #[default]
    Token,
    /// Not served (404).
    Off,
}

/// How requests are authenticated.
#[derive(Debug, Clone, Copy)]
pub struct AccessPolicy {
    pub metrics: MetricsAccess,
    /// Believe `X-Forwarded-For` (its last address is the client) and
    /// `X-Forwarded-Proto` (`https` makes cookies `Secure`): only behind a proxy that
    /// sets both.
    pub trust_proxy: bool,
    /// Mark cookies `Secure` whatever the request says (the server is reached over
    /// TLS only).
    pub secure_cookies: bool,
    /// A browser session lasts this long from its login.
    pub session_lifetime: Duration,
    pub failed_auth: ThrottlePolicy,
}

impl Default for AccessPolicy {
    /// Metrics for token holders, no proxy, 12 h sessions (a working day).
    fn default() -> Self {
        Self {
            metrics: MetricsAccess::Token,
            trust_proxy: false,
            secure_cookies: false,
            session_lifetime: Duration::from_secs(12 * 3600),
            failed_auth: ThrottlePolicy::default(),
        }
    }
}

/// The session cookie (HttpOnly: scripts never see it).
pub const SESSION_COOKIE: &str = "sw_session";
/// The CSRF cookie: readable by the page's scripts, which echo it in [`CSRF_HEADER`]
/// on every state-changing request (a cross-site page can neither read it nor set the
/// header).
pub const CSRF_COOKIE: &str = "sw_csrf";
pub const CSRF_HEADER: &str = "x-csrf-token";

/// The authenticated caller of a request.
#[derive(Debug, Clone)]
pub struct Caller {
    pub token_id: i64,
    pub label: String,
    pub role: Role,
    /// The browser session it came through (`None`: a bearer token).
    pub session_id: Option<i64>,
    pub session_expires_at: Option<chrono::DateTime<chrono::Utc>>,
}

impl Caller {
    fn of(t: &TokenRecord) -> Self {
        Caller {
            token_id: t.id,
            label: t.label.clone(),
            role: t.role,
            session_id: None,
            session_expires_at: None,
        }
    }

    /// Whether it may see and change an upload or a bundle made by `owner`: its own,
    /// or anyone's for an engineer or an admin.
    pub fn may_touch(&self, owner: Option<i64>) -> bool {
        self.role.includes(Role::Engineer) || owner == Some(self.token_id)
    }
}

impl<S: Send + Sync> FromRequestParts<S> for Caller {
    type Rejection = Response;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, Self::Rejection> {
        parts
            .extensions
            .get::<Caller>()
            .cloned()
            .ok_or_else(|| unauthenticated("authentication required"))
    }
}

/// The client's address: the connection's peer, or behind a trusted proxy the last
/// address of `X-Forwarded-For`; `None` in an in-process router. [`gate`] sets it.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ClientAddr(pub Option<IpAddr>);

impl<S: Send + Sync> FromRequestParts<S> for ClientAddr {
    type Rejection = std::convert::Infallible;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, Self::Rejection> {
        Ok(parts
            .extensions
            .get::<ClientAddr>()
            .copied()
            .unwrap_or_else(|| ClientAddr(peer(parts.extensions.get()))))
    }
}

fn peer(info: Option<&ConnectInfo<SocketAddr>>) -> Option<IpAddr> {
    info.map(|ConnectInfo(a)| a.ip())
}

fn client_addr(policy: &AccessPolicy, req: &Request) -> Option<IpAddr> {
    if policy.trust_proxy
        && let Some(ip) = req
            .headers()
            .get_all("x-forwarded-for")
            .iter()
            .filter_map(|v| v.to_str().ok())
            .flat_map(|v| v.split(','))
            .next_back()
            .and_then(|a| a.trim().parse().ok())
    {
        return Some(ip);
    }
    peer(req.extensions().get())
}

/// Whether the request reached the server over TLS (cookies then get `Secure`).
pub(crate) fn over_tls(policy: &AccessPolicy, headers: &HeaderMap) -> bool {
    policy.secure_cookies
        || (policy.trust_proxy
            && headers
                .get("x-forwarded-proto")
                .is_some_and(|v| v.as_bytes().eq_ignore_ascii_case(b"https")))
}

fn changes_state(m: &Method) -> bool {
    !matches!(*m, Method::GET | Method::HEAD | Method::OPTIONS)
}

/// Each operation's access: by route template, then method.
pub(crate) type AccessTable = HashMap<&'static str, HashMap<Method, Access>>;

/// What [`gate`] needs: the application and the route table.
#[derive(Clone)]
pub(crate) struct Gate {
    pub state: AppState,
    pub table: Arc<AccessTable>,
}

/// A login's outcome, which the login handler leaves on its response for the audit
/// log (the gate does not know the token of an `Open` route's caller).
#[derive(Debug, Clone)]
pub(crate) struct LoggedIn(pub Caller);

/// Middleware on every routed request: access, caller, audit.
pub(crate) async fn gate(State(gate): State<Gate>, mut req: Request, next: Next) -> Response {
    let Some(route) = req.extensions().get::<MatchedPath>().map(|p| p.as_str()) else {
        return next.run(req).await;
    };
    let Some((&route, methods)) = gate.table.get_key_value(route) else {
        return next.run(req).await;
    };
    let method = req.method().clone();
    let state = &gate.state;
    let access = match access_of(methods, &method) {
        Some(Access::Metrics) => match state.access.metrics {
            MetricsAccess::Open => Access::Open,
            MetricsAccess::Token => Access::Role(Role::Viewer),
            MetricsAccess::Off => {
                return crate::error::ApiError::not_found("route /metrics").into_response();
            }
        },
        Some(a) => a,
        None => return method_not_allowed(methods, route),
    };
    let client = client_addr(&state.access, &req);
    req.extensions_mut().insert(ClientAddr(client));
    // What an audit event names, kept only for a request that may be one (reads, most
    // requests, are never audited).
    let audit = changes_state(&method).then(|| {
        let request_id = req
            .headers()
            .get("x-request-id")
            .and_then(|v| v.to_str().ok())
            .map(str::to_owned);
        (req.uri().path().to_owned(), request_id)
    });
    let presented = has_credentials(req.headers());
    // Who the caller is, and the answer when it may not go on.
    let (caller, refusal) = match access {
        Access::Open | Access::Metrics => (None, None),
        Access::Role(needed) => match identify(state, req.headers(), &method, client).await {
            Ok(c) if c.role.includes(needed) => (Some(c), None),
            Ok(c) => {
                let detail = format!(
                    "this needs the role {} or above; the token {:?} is {}",
                    needed.as_str(),
                    c.label,
                    c.role.as_str()
                );
                let r = problem_response(StatusCode::FORBIDDEN, "forbidden", Some(detail), vec![]);
                (Some(c), Some(r))
            }
            Err(Refused::Throttled(r)) => return r,
            Err(Refused::Other(r)) => (None, Some(r)),
        },
    };
    let resp = match refusal {
        Some(r) => r,
        None => {
            if let Some(c) = &caller {
                req.extensions_mut().insert(c.clone());
            }
            next.run(req).await
        }
    };
    let actor = caller.or_else(|| resp.extensions().get::<LoggedIn>().map(|l| l.0.clone()));
    let is_login = route == crate::sessions::LOGIN_ROUTE && method == Method::POST;
    // Recorded: a state-changing request of a known caller, one with credentials that
    // did not hold, and every login; not one without any credentials (nobody to name)
    // nor a throttled one (a flood would write a row each).
    let throttled = actor.is_none() && resp.status() == StatusCode::TOO_MANY_REQUESTS;
    let Some((target, request_id)) = audit else {
        return resp;
    };
    if throttled || !(actor.is_some() || presented || is_login) {
        return resp;
    }
    let event = db::audit::NewEvent {
        actor_token_id: actor.as_ref().map(|c| c.token_id),
        actor_label: actor.as_ref().map(|c| c.label.as_str()),
        client_addr: client.map(|a| a.to_string()),
        method: method.as_str(),
        route,
        target: &target,
        status: resp.status().as_u16(),
        request_id: request_id.as_deref(),
    };
    // The answer stays what the handler said even when the log cannot be written (the
    // change happened or not regardless; a 5xx would make the client repeat it): the
    // server's log says so.
    if let Err(e) = db::audit::append(&state.pool, &event).await {
        tracing::error!(error = %e, %method, route, target, status = event.status,
            actor = ?event.actor_token_id, "audit event not written");
    }
    resp
}

fn access_of(methods: &HashMap<Method, Access>, method: &Method) -> Option<Access> {
    methods.get(method).copied().or_else(|| {
        // axum answers HEAD with the GET handler.
        (*method == Method::HEAD)
            .then(|| methods.get(&Method::GET).copied())
            .flatten()
    })
}

fn method_not_allowed(methods: &HashMap<Method, Access>, route: &str) -> Response {
    let mut names: Vec<&str> = methods.keys().map(Method::as_str).collect();
    names.sort_unstable();
    let mut r = problem_response(
        StatusCode::METHOD_NOT_ALLOWED,
        "method-not-allowed",
        Some(format!("{route} takes {}", names.join(", "))),
        vec![],
    );
    if let Ok(v) = HeaderValue::from_str(&names.join(", ")) {
        r.headers_mut().insert(header::ALLOW, v);
    }
    r
}

fn has_credentials(h: &HeaderMap) -> bool {
    h.contains_key(header::AUTHORIZATION) || cookie(h, SESSION_COOKIE).is_some()
}

/// The value of cookie `name` in the request's `Cookie` headers.
pub(crate) fn cookie<'a>(h: &'a HeaderMap, name: &str) -> Option<&'a str> {
    h.get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .filter_map(|kv| kv.trim().split_once('='))
        .find(|(k, _)| *k == name)
        .map(|(_, v)| v)
}

enum Refused {
    /// The client address has failed too often: no lookup was made.
    Throttled(Response),
    Other(Response),
}

/// The caller of `req`: its bearer token (preferred), else its session cookie. A
/// session's state-changing request must carry the session's CSRF token and, if the
/// browser names one, the server's own origin.
async fn identify(
    state: &AppState,
    h: &HeaderMap,
    method: &Method,
    client: Option<IpAddr>,
) -> Result<Caller, Refused> {
    let bearer = h.get(header::AUTHORIZATION);
    let session = cookie(h, SESSION_COOKIE);
    if bearer.is_none() && session.is_none() {
        return Err(Refused::Other(unauthenticated(
            "authentication required: send Authorization: Bearer <token>, or log in",
        )));
    }
    let policy = state.access.failed_auth;
    if let Err(wait) = state.failed_auth.check(policy, client) {
        return Err(Refused::Throttled(throttled(wait)));
    }
    let fail = |detail: &str| {
        state.failed_auth.fail(policy, client);
        Refused::Other(unauthenticated(detail))
    };
    if let Some(v) = bearer {
        let Some(secret) = v
            .to_str()
            .ok()
            .and_then(|v| v.split_once(' '))
            .filter(|(scheme, _)| scheme.eq_ignore_ascii_case("bearer"))
            .map(|(_, s)| s.trim())
        else {
            return Err(fail("Authorization must be `Bearer <token>`"));
        };
        let digest = auth::secret_sha256(secret);
        if let Some(r) = state.remembered.get(&digest) {
            return Ok(r.caller);
        }
        return match db::tokens::authenticate(&state.pool, &digest).await {
            Ok(Some(t)) => {
                let caller = Caller::of(&t);
                let r = Remembered {
                    caller: caller.clone(),
                    csrf_sha256: None,
                };
                state.remembered.put(digest, r, t.expires_at);
                Ok(caller)
            }
            Ok(None) => Err(fail("the token is unknown, revoked or expired")),
            Err(e) => Err(Refused::Other(crate::ApiError::Db(e).into_response())),
        };
    }
    let digest = auth::secret_sha256(session.unwrap_or_default());
    let (caller, csrf) = match state.remembered.get(&digest) {
        Some(Remembered {
            caller,
            csrf_sha256: Some(csrf),
        }) => (caller, csrf),
        _ => {
            let s = match db::sessions::authenticate(&state.pool, &digest).await {
                Ok(Some(s)) => s,
                Ok(None) => return Err(fail("the session has ended or expired: log in again")),
                Err(e) => return Err(Refused::Other(crate::ApiError::Db(e).into_response())),
            };
            let mut c = Caller::of(&s.token);
            c.session_id = Some(s.id);
            c.session_expires_at = Some(s.expires_at);
            let until = match s.token.expires_at {
                Some(t) if t < s.expires_at => t,
                _ => s.expires_at,
            };
            let r = Remembered {
                caller: c.clone(),
                csrf_sha256: Some(s.csrf_sha256),
            };
            state.remembered.put(digest, r, Some(until));
            (c, s.csrf_sha256)
        }
    };
    if changes_state(method) {
        csrf_check(h, &csrf).map_err(Refused::Other)?;
    }
    Ok(caller)
}

/// A session's state-changing request: `X-CSRF-Token` is the session's, and `Origin`,
/// when the browser sends one, is this server's (`Host`).
fn csrf_check(h: &HeaderMap, csrf_sha256: &[u8; 32]) -> Result<(), Response> {
    let forbidden = |detail: &str| {
        problem_response(
            StatusCode::FORBIDDEN,
            "csrf",
            Some(detail.to_owned()),
            vec![],
        )
    };
    if let Some(origin) = h.get(header::ORIGIN) {
        let host = h.get(header::HOST).and_then(|v| v.to_str().ok());
        let origin_host = origin
            .to_str()
            .ok()
            .and_then(|o| o.split_once("://"))
            .map(|(_, rest)| rest);
        if host.is_none() || origin_host != host {
            return Err(forbidden("a cross-site request: Origin is not this server"));
        }
    }
    let sent = h.get(CSRF_HEADER).and_then(|v| v.to_str().ok());
    match sent {
        Some(t) if auth::digests_equal(&auth::secret_sha256(t), csrf_sha256) => Ok(()),
        _ => Err(forbidden(
            "a state-changing request of a session must carry X-CSRF-Token (the sw_csrf cookie)",
        )),
    }
}

/// 401 with the challenge (RFC 6750).
pub(crate) fn unauthenticated(detail: &str) -> Response {
    let mut r = problem_response(
        StatusCode::UNAUTHORIZED,
        "unauthenticated",
        Some(detail.to_owned()),
        vec![],
    );
    r.headers_mut().insert(
        header::WWW_AUTHENTICATE,
        HeaderValue::from_static("Bearer realm=\"squatwatch\""),
    );
    r
}

/// 429: too many failed authentications from this address.
pub(crate) fn throttled(wait: Duration) -> Response {
    let secs = wait.as_secs_f64().ceil().max(1.0) as u64;
    let mut r = problem_response(
        StatusCode::TOO_MANY_REQUESTS,
        "too-many-failed-authentications",
        Some(format!(
            "too many failed authentications from this address; try again in {secs} s"
        )),
        vec![],
    );
    r.headers_mut()
        .insert(header::RETRY_AFTER, HeaderValue::from(secs));
    r
}
