//! Access control: every route's declared role enforced, tokens, sessions and CSRF,
//! ownership, throttling, the audit log, and secrets kept out of logs and answers.

use std::time::Duration;

use axum::body::Body;
use axum::http::{Method, Request, StatusCode};
use db::tokens::Role;
use serde_json::{Value, json};

use super::{ADMIN, fixture, json_of, token_with};
use crate::access::Access;
use crate::{AppState, router};

/// The secret of a token of each role (and `ADMIN` for the admin).
fn secret_of(role: Role) -> &'static str {
    match role {
        Role::Viewer => "swt_test-viewer",
        Role::Uploader => "swt_test-uploader",
        Role::Engineer => "swt_test-engineer",
        Role::Admin => ADMIN,
    }
}

/// Stores a token of every role but admin (the fixture has that one).
async fn tokens_of_every_role(pool: &db::PgPool) {
    for r in [Role::Viewer, Role::Uploader, Role::Engineer] {
        token_with(pool, secret_of(r), r, r.as_str()).await;
    }
}

/// One request through the bare router (no credentials added): status, headers, body.
async fn send(
    state: &AppState,
    req: Request<Body>,
) -> (StatusCode, axum::http::HeaderMap, Vec<u8>) {
    super::respond(router(state.clone()), req).await
}

fn request(method: &Method, uri: &str, bearer: Option<&str>) -> Request<Body> {
    let mut b = Request::builder().method(method.clone()).uri(uri);
    if let Some(t) = bearer {
        b = b.header("authorization", format!("Bearer {t}"));
    }
    b.body(Body::empty()).expect("request")
}

/// A concrete path for a route template: every parameter a value of its kind.
fn concrete(template: &str) -> String {
    template
        .replace(
            "/uploads/{id}",
            "/uploads/00000000-0000-4000-8000-000000000000",
        )
        // Not a token of this test's (1 is the admin's own, which it would revoke).
        .replace("/tokens/{id}", "/tokens/999999")
        .replace("{id}", "1")
        .replace("{trip}", "1")
        .replace("{ch}", "0")
        .replace("{z}", "0")
        .replace("{x}", "0")
        .replace("{line}", "L1")
}

fn role_below(r: Role) -> Option<Role> {
    Role::ALL.iter().rev().copied().find(|&lower| lower < r)
}

/// Every operation of the router (which is built from `routes::operations()`): no
/// credentials → 401 with the Bearer challenge; the role below its own → 403; its own
/// role → neither. An open one answers without credentials. Any other method on its
/// path reaches no handler (405), and the OpenAPI document lists the same operations
/// with the same requirement: a route added anywhere without a declared role fails
/// here.
#[tokio::test]
async fn every_route_enforces_the_role_it_declares() {
    let f = fixture().await;
    tokens_of_every_role(&f.db.pool).await;
    let ops = crate::routes::operations();
    assert!(ops.len() >= 30, "{} operations", ops.len());
    for op in &ops {
        let uri = concrete(op.path);
        let what = format!("{} {}", op.method, op.path);
        let needed = match op.access {
            Access::Open => {
                let (s, _, _) = send(&f.state, request(&op.method, &uri, None)).await;
                assert!(
                    s != StatusCode::UNAUTHORIZED && s != StatusCode::FORBIDDEN,
                    "{what}: open, but {s}"
                );
                continue;
            }
            // Default metrics access: any token.
            Access::Metrics => Role::Viewer,
            Access::Role(r) => r,
        };
        let (s, h, b) = send(&f.state, request(&op.method, &uri, None)).await;
        assert_eq!(s, StatusCode::UNAUTHORIZED, "{what} without credentials");
        assert_eq!(
            h["www-authenticate"], "Bearer realm=\"squatwatch\"",
            "{what}"
        );
        if op.method != Method::HEAD {
            assert_eq!(json_of(&b)["status"], 401, "{what}: a problem");
        }
        if let Some(lower) = role_below(needed) {
            let (s, _, _) = send(&f.state, request(&op.method, &uri, Some(secret_of(lower)))).await;
            assert_eq!(s, StatusCode::FORBIDDEN, "{what} as {}", lower.as_str());
        }
        let (s, _, b) = send(&f.state, request(&op.method, &uri, Some(secret_of(needed)))).await;
        assert!(
            s != StatusCode::UNAUTHORIZED && s != StatusCode::FORBIDDEN,
            "{what} as {}: {s} {}",
            needed.as_str(),
            String::from_utf8_lossy(&b)
        );
    }
    // No method beyond the declared ones reaches a handler.
    let all = [
        Method::GET,
        Method::HEAD,
        Method::POST,
        Method::PUT,
        Method::PATCH,
        Method::DELETE,
        Method::OPTIONS,
    ];
    for path in ops.iter().map(|o| o.path) {
        for m in &all {
            let declared = ops.iter().any(|o| {
                o.path == path
                    && (o.method == *m || (*m == Method::HEAD && o.method == Method::GET))
            });
            if declared {
                continue;
            }
            let (s, h, _) = send(&f.state, request(m, &concrete(path), Some(ADMIN))).await;
            assert_eq!(s, StatusCode::METHOD_NOT_ALLOWED, "{m} {path}");
            assert!(h.contains_key("allow"), "{m} {path}: Allow");
        }
    }
    // The document states the same operations and requirements.
    let doc = serde_json::to_value(crate::openapi()).expect("document");
    let mut documented = Vec::new();
    for (path, item) in doc["paths"].as_object().expect("paths") {
        for (m, op) in item.as_object().expect("item") {
            let Ok(method) = Method::from_bytes(m.to_ascii_uppercase().as_bytes()) else {
                continue;
            };
            let routed = crate::openapi::routed_path(path);
            let declared = ops
                .iter()
                .find(|o| o.path == routed && o.method == method)
                .unwrap_or_else(|| panic!("{m} {path} is documented but not routed"));
            let schemes: Vec<&str> = op["security"]
                .as_array()
                .unwrap_or_else(|| panic!("{m} {path}: no security requirement"))
                .iter()
                .flat_map(|r| r.as_object().into_iter().flat_map(|o| o.keys()))
                .map(String::as_str)
                .collect();
            match declared.access {
                Access::Open => assert!(schemes.is_empty(), "{m} {path}: open"),
                Access::Role(r) => {
                    assert_eq!(schemes, ["bearer", "session"], "{m} {path}");
                    let d = op["description"].as_str().unwrap_or("");
                    assert!(
                        d.contains(&format!("Role: `{}`", r.as_str())),
                        "{m} {path}: {d}"
                    );
                    assert!(
                        op["responses"]["401"].is_object() && op["responses"]["403"].is_object()
                    );
                }
                Access::Metrics => panic!("/metrics is not in the API document"),
            }
            documented.push((method, routed));
        }
    }
    for o in &ops {
        if o.access != Access::Metrics {
            assert!(
                documented
                    .iter()
                    .any(|(m, p)| *m == o.method && p == o.path),
                "{} {} is routed but not documented",
                o.method,
                o.path
            );
        }
    }
}

/// A revoked or expired token is refused; a working one has its use recorded.
#[tokio::test]
async fn revoked_and_expired_tokens_are_refused_and_use_is_recorded() {
    let f = fixture().await;
    let (revoked, revoked_secret) =
        crate::auth::issue(&f.db.pool, "old", Role::Viewer, "test", None)
            .await
            .expect("token");
    db::tokens::revoke(&f.db.pool, revoked.id)
        .await
        .expect("revoke");
    let past = chrono::Utc::now() - chrono::Duration::seconds(1);
    let (_, expired_secret) =
        crate::auth::issue(&f.db.pool, "expired", Role::Viewer, "test", Some(past))
            .await
            .expect("token");
    let (live, live_secret) = crate::auth::issue(&f.db.pool, "live", Role::Viewer, "test", None)
        .await
        .expect("token");
    assert!(live.last_used_at.is_none());
    for (what, secret) in [("revoked", &revoked_secret), ("expired", &expired_secret)] {
        let (s, _, _) = send(
            &f.state,
            request(&Method::GET, "/api/v1/trips", Some(secret)),
        )
        .await;
        assert_eq!(s, StatusCode::UNAUTHORIZED, "{what}");
    }
    let before = chrono::Utc::now();
    let (s, _, _) = send(
        &f.state,
        request(&Method::GET, "/api/v1/trips", Some(&live_secret)),
    )
    .await;
    assert_eq!(s, StatusCode::OK);
    let listed = db::tokens::list(&f.db.pool).await.expect("list");
    let used = listed.iter().find(|t| t.id == live.id).expect("listed");
    assert!(
        used.last_used_at
            .is_some_and(|t| t >= before - chrono::Duration::seconds(1))
    );
    // Revoked elsewhere (the CLI, another server) after use: refused within the time a
    // success is remembered.
    db::tokens::revoke(&f.db.pool, live.id)
        .await
        .expect("revoke");
    tokio::time::sleep(crate::access::remembered::REMEMBER + Duration::from_millis(100)).await;
    let (s, _, _) = send(
        &f.state,
        request(&Method::GET, "/api/v1/trips", Some(&live_secret)),
    )
    .await;
    assert_eq!(s, StatusCode::UNAUTHORIZED, "revoked elsewhere");
    // A malformed Authorization is refused as such.
    let req = Request::get("/api/v1/trips")
        .header("authorization", format!("Basic {live_secret}"))
        .body(Body::empty())
        .expect("request");
    assert_eq!(send(&f.state, req).await.0, StatusCode::UNAUTHORIZED);
}

/// What a login answered: its cookies (`name` → whole Set-Cookie value).
fn set_cookies(h: &axum::http::HeaderMap) -> Vec<(String, String)> {
    h.get_all("set-cookie")
        .iter()
        .map(|v| {
            let v = v.to_str().expect("ascii").to_owned();
            (v.split('=').next().unwrap_or("").to_owned(), v)
        })
        .collect()
}

fn cookie_value(set_cookie: &str) -> &str {
    set_cookie
        .split(';')
        .next()
        .and_then(|kv| kv.split_once('='))
        .map(|(_, v)| v)
        .unwrap_or("")
}

async fn log_in(
    state: &AppState,
    secret: &str,
    extra: &[(&str, &str)],
) -> (StatusCode, axum::http::HeaderMap, Vec<u8>) {
    let mut b = Request::post("/api/v1/session").header("content-type", "application/json");
    for (k, v) in extra {
        b = b.header(*k, *v);
    }
    send(
        state,
        b.body(Body::from(json!({ "token": secret }).to_string()))
            .expect("request"),
    )
    .await
}

/// A login sets an HttpOnly, SameSite=Strict session cookie and a script-readable CSRF
/// cookie (Secure only over TLS); the session reads, writes only with the CSRF token
/// and from its own origin, and stops working at log-out.
#[tokio::test]
async fn sessions_have_safe_cookies_refuse_cross_site_writes_and_end_at_logout() {
    let mut f = fixture().await;
    tokens_of_every_role(&f.db.pool).await;
    let (s, h, b) = log_in(&f.state, secret_of(Role::Engineer), &[]).await;
    assert_eq!(s, StatusCode::CREATED, "{}", String::from_utf8_lossy(&b));
    assert_eq!(json_of(&b)["role"], "engineer");
    assert_eq!(json_of(&b)["via"], "session");
    let cookies = set_cookies(&h);
    let session = &cookies
        .iter()
        .find(|(n, _)| n == "sw_session")
        .expect("session cookie")
        .1;
    let csrf = &cookies
        .iter()
        .find(|(n, _)| n == "sw_csrf")
        .expect("csrf cookie")
        .1;
    for flag in ["HttpOnly", "SameSite=Strict", "Path=/", "Max-Age=43200"] {
        assert!(session.contains(flag), "{session}: {flag}");
    }
    assert!(!session.contains("Secure"), "plain HTTP: {session}");
    assert!(
        !csrf.contains("HttpOnly") && csrf.contains("SameSite=Strict"),
        "{csrf}"
    );
    let (sv, cv) = (
        cookie_value(session).to_owned(),
        cookie_value(csrf).to_owned(),
    );
    assert_ne!(sv, cv);
    let cookie = format!("sw_session={sv}; sw_csrf={cv}");
    let with = |method: Method, uri: &str, headers: &[(&str, &str)]| {
        let mut b = Request::builder()
            .method(method)
            .uri(uri)
            .header("cookie", &cookie)
            .header("host", "sw.example");
        for (k, v) in headers {
            b = b.header(*k, *v);
        }
        b.body(Body::empty()).expect("request")
    };
    // Reads need no CSRF token.
    let (s, _, b) = send(&f.state, with(Method::GET, "/api/v1/session", &[])).await;
    assert_eq!(s, StatusCode::OK);
    assert_eq!(json_of(&b)["label"], "engineer");
    // A write without the CSRF token, with a wrong one, or from another origin: 403.
    let cancel = "/api/v1/jobs/999/cancel";
    for (what, headers) in [
        ("no token", vec![]),
        ("a wrong token", vec![("x-csrf-token", "swt_wrong")]),
        (
            "another origin",
            vec![
                ("x-csrf-token", cv.as_str()),
                ("origin", "https://evil.example"),
            ],
        ),
    ] {
        let (s, _, b) = send(&f.state, with(Method::POST, cancel, &headers)).await;
        assert_eq!(
            s,
            StatusCode::FORBIDDEN,
            "{what}: {}",
            String::from_utf8_lossy(&b)
        );
        assert_eq!(
            json_of(&b)["type"],
            "https://squatwatch.invalid/problems/csrf",
            "{what}"
        );
    }
    // With it, from its own origin: the handler answers (no such job).
    let (s, _, _) = send(
        &f.state,
        with(
            Method::POST,
            cancel,
            &[("x-csrf-token", &cv), ("origin", "http://sw.example")],
        ),
    )
    .await;
    assert_eq!(s, StatusCode::NOT_FOUND);
    // Log out: the cookies are cleared and the session is refused from then on.
    let (s, h, _) = send(
        &f.state,
        with(Method::DELETE, "/api/v1/session", &[("x-csrf-token", &cv)]),
    )
    .await;
    assert_eq!(s, StatusCode::NO_CONTENT);
    assert!(set_cookies(&h).iter().all(|(_, v)| v.contains("Max-Age=0")));
    let (s, _, _) = send(&f.state, with(Method::GET, "/api/v1/session", &[])).await;
    assert_eq!(s, StatusCode::UNAUTHORIZED);
    // A bad token does not log in.
    let (s, h, _) = log_in(&f.state, "swt_nope", &[]).await;
    assert_eq!(s, StatusCode::UNAUTHORIZED);
    assert!(set_cookies(&h).is_empty());
    // Behind a trusted proxy that says https, the cookies are Secure.
    f.state.access.trust_proxy = true;
    let (_, h, _) = log_in(
        &f.state,
        secret_of(Role::Viewer),
        &[("x-forwarded-proto", "https")],
    )
    .await;
    assert!(
        set_cookies(&h).iter().all(|(_, v)| v.contains("; Secure")),
        "{h:?}"
    );
    // A session ends with its token's revocation.
    let (_, h, _) = log_in(&f.state, secret_of(Role::Viewer), &[]).await;
    let sv = cookie_value(&set_cookies(&h)[0].1).to_owned();
    let viewer = db::tokens::list(&f.db.pool)
        .await
        .expect("list")
        .into_iter()
        .find(|t| t.label == "viewer")
        .expect("viewer");
    db::tokens::revoke(&f.db.pool, viewer.id)
        .await
        .expect("revoke");
    let req = Request::get("/api/v1/trips")
        .header("cookie", format!("sw_session={sv}"))
        .body(Body::empty())
        .expect("request");
    assert_eq!(send(&f.state, req).await.0, StatusCode::UNAUTHORIZED);
}

fn tus(method: Method, uri: &str, bearer: &str) -> axum::http::request::Builder {
    Request::builder()
        .method(method)
        .uri(uri)
        .header("authorization", format!("Bearer {bearer}"))
        .header("tus-resumable", "1.0.0")
}

/// An uploader sees and changes only its own uploads and bundles: another's answers
/// 404 like an id that does not exist; an engineer sees all; an uploader cannot
/// cancel a job.
#[tokio::test]
async fn an_uploader_cannot_see_or_touch_another_uploaders_work() {
    let mut f = fixture().await;
    f.state.limits.min_patch_bytes = 0;
    let (a, b) = ("swt_test-depot-a", "swt_test-depot-b");
    token_with(&f.db.pool, a, Role::Uploader, "depot a").await;
    token_with(&f.db.pool, b, Role::Uploader, "depot b").await;
    token_with(
        &f.db.pool,
        secret_of(Role::Engineer),
        Role::Engineer,
        "engineer",
    )
    .await;
    // Any bytes: nothing here reads them (no worker runs).
    let file = b"{\"format\": \"smw-trip/1\"}".to_vec();
    let (s, h, _) = send(
        &f.state,
        tus(Method::POST, "/api/v1/uploads", a)
            .header("upload-length", file.len().to_string())
            .header("upload-metadata", "filename dHJpcC5qc29u")
            .body(Body::empty())
            .expect("request"),
    )
    .await;
    assert_eq!(s, StatusCode::CREATED);
    let at = h["location"].to_str().expect("location").to_owned();
    let patch = |who: &str| {
        tus(Method::PATCH, &at, who)
            .header("upload-offset", "0")
            .header("content-type", "application/offset+octet-stream")
            .body(Body::from(file.clone()))
            .expect("request")
    };
    // B: HEAD, PATCH and DELETE of A's upload are 404, and change nothing.
    for req in [
        tus(Method::HEAD, &at, b)
            .body(Body::empty())
            .expect("request"),
        patch(b),
        tus(Method::DELETE, &at, b)
            .body(Body::empty())
            .expect("request"),
    ] {
        let m = req.method().clone();
        assert_eq!(
            send(&f.state, req).await.0,
            StatusCode::NOT_FOUND,
            "{m} as B"
        );
    }
    assert_eq!(
        send(&f.state, patch(a)).await.0,
        StatusCode::NO_CONTENT,
        "A's own PATCH"
    );
    let upload_id = at.rsplit('/').next().expect("id").to_owned();
    // B cannot bundle it; A can.
    let bundle_req = |who: &str| {
        Request::post("/api/v1/bundles")
            .header("authorization", format!("Bearer {who}"))
            .header("content-type", "application/json")
            .body(Body::from(json!({ "uploads": [upload_id] }).to_string()))
            .expect("request")
    };
    let (s, _, body) = send(&f.state, bundle_req(b)).await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(
        String::from_utf8_lossy(&body).contains("not found"),
        "{}",
        String::from_utf8_lossy(&body)
    );
    let (s, _, body) = send(&f.state, bundle_req(a)).await;
    assert_eq!(
        s,
        StatusCode::ACCEPTED,
        "{}",
        String::from_utf8_lossy(&body)
    );
    let view: Value = json_of(&body);
    let bundle = format!("/api/v1/bundles/{}", view["id"]);
    let get = |who: &str| request(&Method::GET, &bundle, Some(who));
    assert_eq!(
        send(&f.state, get(b)).await.0,
        StatusCode::NOT_FOUND,
        "B reads A's bundle"
    );
    assert_eq!(
        send(&f.state, get(a)).await.0,
        StatusCode::OK,
        "A reads its own"
    );
    assert_eq!(
        send(&f.state, get(secret_of(Role::Engineer))).await.0,
        StatusCode::OK,
        "an engineer reads all"
    );
    let seal = Request::post(format!("{bundle}/seal"))
        .header("authorization", format!("Bearer {b}"))
        .header("content-type", "application/json")
        .body(Body::from("{\"sha256\":{}}"))
        .expect("request");
    assert_eq!(
        send(&f.state, seal).await.0,
        StatusCode::NOT_FOUND,
        "B seals A's bundle"
    );
    // Its ingest job: readable by anyone with a token, cancelled by engineers only.
    let job = view["job_id"].as_i64().expect("job id");
    let cancel = format!("/api/v1/jobs/{job}/cancel");
    assert_eq!(
        send(&f.state, request(&Method::POST, &cancel, Some(a)))
            .await
            .0,
        StatusCode::FORBIDDEN
    );
    assert_eq!(
        send(
            &f.state,
            request(&Method::GET, &format!("/api/v1/jobs/{job}"), Some(b))
        )
        .await
        .0,
        StatusCode::OK
    );
}

/// After `burst` failed authentications from one address every request with
/// credentials from it is answered 429 with Retry-After, even with a good token, until
/// a failure is forgiven; then the good token works again.
#[tokio::test]
async fn failed_authentications_are_throttled_per_address_and_recover() {
    let mut f = fixture().await;
    f.state.access.failed_auth = crate::access::ThrottlePolicy {
        burst: 3,
        refill: Duration::from_millis(600),
    };
    let from = |ip: [u8; 4], bearer: &str| {
        let mut r = request(&Method::GET, "/api/v1/trips", Some(bearer));
        r.extensions_mut()
            .insert(axum::extract::ConnectInfo(std::net::SocketAddr::from((
                ip, 4000,
            ))));
        r
    };
    let (attacker, other) = ([10, 0, 0, 9], [10, 0, 0, 10]);
    for i in 0..3 {
        assert_eq!(
            send(&f.state, from(attacker, "swt_guess")).await.0,
            StatusCode::UNAUTHORIZED,
            "guess {i}"
        );
    }
    for bearer in ["swt_guess", ADMIN] {
        let (s, h, b) = send(&f.state, from(attacker, bearer)).await;
        assert_eq!(
            s,
            StatusCode::TOO_MANY_REQUESTS,
            "{}",
            String::from_utf8_lossy(&b)
        );
        let wait: u64 = h["retry-after"]
            .to_str()
            .expect("ascii")
            .parse()
            .expect("seconds");
        assert!((1..=1).contains(&wait), "Retry-After {wait}");
    }
    // A login from there is throttled too; another address is not affected.
    let mut login = Request::post("/api/v1/session")
        .header("content-type", "application/json")
        .body(Body::from(json!({ "token": ADMIN }).to_string()))
        .expect("request");
    login
        .extensions_mut()
        .insert(axum::extract::ConnectInfo(std::net::SocketAddr::from((
            attacker, 4001,
        ))));
    assert_eq!(send(&f.state, login).await.0, StatusCode::TOO_MANY_REQUESTS);
    assert_eq!(send(&f.state, from(other, ADMIN)).await.0, StatusCode::OK);
    tokio::time::sleep(Duration::from_millis(700)).await;
    assert_eq!(
        send(&f.state, from(attacker, ADMIN)).await.0,
        StatusCode::OK,
        "recovered"
    );
}

/// Admins make, list and revoke tokens through the API: a new secret works at once and
/// is never listed; a revoked one is refused. State-changing requests and logins are in
/// the audit log, which only admins read.
#[tokio::test]
async fn admins_manage_tokens_and_read_the_audit_log() {
    let f = fixture().await;
    let post = |uri: &str, bearer: &str, body: Value| {
        Request::post(uri)
            .header("authorization", format!("Bearer {bearer}"))
            .header("content-type", "application/json")
            .header("x-request-id", "req-make-token")
            .body(Body::from(body.to_string()))
            .expect("request")
    };
    let (s, _, b) = send(
        &f.state,
        post(
            "/api/v1/tokens",
            ADMIN,
            json!({"label": "depot Fulda", "role": "uploader", "expires_in_days": 30}),
        ),
    )
    .await;
    assert_eq!(s, StatusCode::CREATED, "{}", String::from_utf8_lossy(&b));
    let made = json_of(&b);
    let secret = made["secret"].as_str().expect("secret").to_owned();
    assert!(secret.starts_with("swt_"));
    assert_eq!(made["token"]["role"], "uploader");
    assert_eq!(made["token"]["created_by"], format!("token 1 (test admin)"));
    // Bad fields are each named.
    let (s, _, b) = send(
        &f.state,
        post(
            "/api/v1/tokens",
            ADMIN,
            json!({"label": " ", "role": "root", "expires_in_days": -1}),
        ),
    )
    .await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY);
    let locations: Vec<String> = json_of(&b)["errors"]
        .as_array()
        .expect("errors")
        .iter()
        .map(|e| e["location"].as_str().unwrap_or("").to_owned())
        .collect();
    assert_eq!(
        locations,
        ["body.label", "body.role", "body.expires_in_days"]
    );
    // The new token works at once, but not for admin routes.
    let (s, _, _) = send(
        &f.state,
        request(&Method::GET, "/api/v1/trips", Some(&secret)),
    )
    .await;
    assert_eq!(s, StatusCode::OK);
    let (s, _, _) = send(
        &f.state,
        request(&Method::GET, "/api/v1/tokens", Some(&secret)),
    )
    .await;
    assert_eq!(s, StatusCode::FORBIDDEN);
    let (s, _, b) = send(
        &f.state,
        request(&Method::GET, "/api/v1/tokens", Some(ADMIN)),
    )
    .await;
    assert_eq!(s, StatusCode::OK);
    assert!(
        !String::from_utf8_lossy(&b).contains(&secret),
        "a listing holds no secret"
    );
    assert_eq!(json_of(&b)["tokens"].as_array().map(Vec::len), Some(2));
    let id = made["token"]["id"].as_i64().expect("id");
    let del = Request::delete(format!("/api/v1/tokens/{id}"))
        .header("authorization", format!("Bearer {ADMIN}"))
        .body(Body::empty())
        .expect("request");
    let (s, _, b) = send(&f.state, del).await;
    assert_eq!(s, StatusCode::OK);
    assert!(json_of(&b)["revoked_at"].is_string());
    let (s, _, _) = send(
        &f.state,
        request(&Method::GET, "/api/v1/trips", Some(&secret)),
    )
    .await;
    assert_eq!(s, StatusCode::UNAUTHORIZED);
    // A failed login, a refused write (the revoked token) and the admin's writes.
    let _ = log_in(&f.state, "swt_wrong", &[]).await;
    let (s, _, _) = send(
        &f.state,
        request(&Method::POST, "/api/v1/jobs/1/cancel", Some(&secret)),
    )
    .await;
    assert_eq!(s, StatusCode::UNAUTHORIZED);
    let (s, _, b) = send(
        &f.state,
        request(&Method::GET, "/api/v1/audit?limit=10", Some(ADMIN)),
    )
    .await;
    assert_eq!(s, StatusCode::OK);
    let page = json_of(&b);
    let events: Vec<(String, String, i64, Option<i64>)> = page["events"]
        .as_array()
        .expect("events")
        .iter()
        .map(|e| {
            (
                e["method"].as_str().unwrap_or("").to_owned(),
                e["route"].as_str().unwrap_or("").to_owned(),
                e["status"].as_i64().unwrap_or(0),
                e["actor_token_id"].as_i64(),
            )
        })
        .collect();
    let want: Vec<(String, String, i64, Option<i64>)> = vec![
        ("POST".into(), "/api/v1/jobs/{id}/cancel".into(), 401, None),
        ("POST".into(), "/api/v1/session".into(), 401, None),
        ("DELETE".into(), "/api/v1/tokens/{id}".into(), 200, Some(1)),
        ("POST".into(), "/api/v1/tokens".into(), 422, Some(1)),
        ("POST".into(), "/api/v1/tokens".into(), 201, Some(1)),
    ];
    assert_eq!(events, want, "newest first");
    assert_eq!(page["events"][4]["request_id"], "req-make-token");
    assert_eq!(page["events"][2]["target"], format!("/api/v1/tokens/{id}"));
    // Pages: two at a time, then the rest.
    let (_, _, b) = send(
        &f.state,
        request(&Method::GET, "/api/v1/audit?limit=2", Some(ADMIN)),
    )
    .await;
    let first = json_of(&b);
    let next = first["next_before_id"].as_i64().expect("a next page");
    let (_, _, b) = send(
        &f.state,
        request(
            &Method::GET,
            &format!("/api/v1/audit?limit=10&before_id={next}"),
            Some(ADMIN),
        ),
    )
    .await;
    assert_eq!(json_of(&b)["events"].as_array().map(Vec::len), Some(3));
    assert!(json_of(&b)["next_before_id"].is_null());
}

/// No secret presented or made reaches a log line, and no error answer repeats a
/// presented one (the log is captured at TRACE, every target).
#[tokio::test]
async fn secrets_never_reach_the_log_or_an_error_answer() {
    use std::io::Write;
    use std::sync::{Arc, Mutex};
    #[derive(Clone, Default)]
    struct Capture(Arc<Mutex<Vec<u8>>>);
    impl Write for Capture {
        fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
            self.0.lock().expect("lock").extend_from_slice(b);
            Ok(b.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }
    let log = Capture::default();
    let writer = log.clone();
    // nextest runs each test in its own process: this subscriber sees only this test.
    tracing_subscriber::fmt()
        .with_max_level(tracing::Level::TRACE)
        .with_writer(move || writer.clone())
        .try_init()
        .expect("the only subscriber of this process");
    let f = fixture().await;
    let guess = "swt_guessed-secret-0123456789";
    let mut answers = Vec::new();
    let mut presented = vec![ADMIN.to_owned(), guess.to_owned()];
    for bearer in [guess, ADMIN] {
        for uri in ["/api/v1/trips", "/api/v1/jobs/abc", "/api/v1/tokens/0"] {
            answers.push(
                send(&f.state, request(&Method::GET, uri, Some(bearer)))
                    .await
                    .2,
            );
        }
    }
    answers.push(log_in(&f.state, guess, &[]).await.2);
    let (_, h, b) = log_in(&f.state, ADMIN, &[]).await;
    answers.push(b);
    for (_, c) in set_cookies(&h) {
        presented.push(cookie_value(&c).to_owned());
    }
    let req = Request::post("/api/v1/tokens")
        .header("authorization", format!("Bearer {ADMIN}"))
        .header("content-type", "application/json")
        .body(Body::from(
            json!({"label": "x", "role": "viewer"}).to_string(),
        ))
        .expect("request");
    let made = json_of(&send(&f.state, req).await.2);
    let new_secret = made["secret"].as_str().expect("secret").to_owned();
    presented.push(new_secret.clone());
    let (s, _, b) = send(
        &f.state,
        request(&Method::GET, "/api/v1/trips", Some(&new_secret)),
    )
    .await;
    assert_eq!(s, StatusCode::OK, "{}", String::from_utf8_lossy(&b));
    let text = String::from_utf8_lossy(&log.0.lock().expect("lock")).into_owned();
    assert!(
        text.contains("/api/v1/trips"),
        "the log was captured: {text}"
    );
    for secret in &presented {
        assert!(!text.contains(secret.as_str()), "{secret} in the log");
        for a in &answers {
            assert!(
                !String::from_utf8_lossy(a).contains(secret.as_str()),
                "{secret} in an answer"
            );
        }
    }
}

/// A session stops working when its lifetime is over, whatever its cookie says.
#[tokio::test]
async fn a_session_expires_after_its_lifetime() {
    let mut f = fixture().await;
    f.state.access.session_lifetime = Duration::from_secs(1);
    let (s, h, _) = log_in(&f.state, ADMIN, &[]).await;
    assert_eq!(s, StatusCode::CREATED);
    let cookies = set_cookies(&h);
    assert!(
        cookies.iter().all(|(_, v)| v.contains("Max-Age=1;")),
        "{cookies:?}"
    );
    let sv = cookie_value(&cookies[0].1).to_owned();
    let whoami = || {
        Request::get("/api/v1/session")
            .header("cookie", format!("sw_session={sv}"))
            .body(Body::empty())
            .expect("request")
    };
    assert_eq!(send(&f.state, whoami()).await.0, StatusCode::OK);
    tokio::time::sleep(Duration::from_millis(1200)).await;
    assert_eq!(send(&f.state, whoami()).await.0, StatusCode::UNAUTHORIZED);
}

/// `/metrics` as configured: any token by default, anyone when open, nobody (404) when
/// off.
#[tokio::test]
async fn metrics_are_served_as_the_switch_says() {
    use crate::access::MetricsAccess;
    let mut f = fixture().await;
    let get = |bearer: Option<&str>| request(&Method::GET, "/metrics", bearer);
    assert_eq!(send(&f.state, get(None)).await.0, StatusCode::UNAUTHORIZED);
    assert_eq!(send(&f.state, get(Some(ADMIN))).await.0, StatusCode::OK);
    f.state.access.metrics = MetricsAccess::Open;
    assert_eq!(send(&f.state, get(None)).await.0, StatusCode::OK);
    f.state.access.metrics = MetricsAccess::Off;
    for bearer in [None, Some(ADMIN)] {
        assert_eq!(send(&f.state, get(bearer)).await.0, StatusCode::NOT_FOUND);
    }
}
