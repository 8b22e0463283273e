//! The router in-process (`oneshot`) on a real database and blob folder.

use axum::body::Body;
use axum::http::{Request, StatusCode};
use http_body_util::BodyExt;
use serde_json::{Value, json};
use tower::ServiceExt;

use crate::{AppState, router};

struct Fixture {
    db: db::testing::TestDb,
    _blob_dir: tempfile::TempDir,
    state: AppState,
}

async fn fixture() -> Fixture {
    let db = db::testing::TestDb::new().await.expect("db");
    let blob_dir = tempfile::tempdir().expect("tmp");
    let blobs = blob::BlobStore::open(&blob::BlobConfig::Local {
        root: blob_dir.path().to_path_buf(),
        direct_io: true,
    })
    .expect("blobs");
    let state = AppState::new(db.pool.clone(), blobs);
    token_with(&db.pool, ADMIN, db::tokens::Role::Admin, "test admin").await;
    Fixture {
        db,
        _blob_dir: blob_dir,
        state,
    }
}

/// The secret of the admin token in every fixture's database (each test has its own).
pub(crate) const ADMIN: &str = "swt_test-admin";

/// Stores a token whose secret is `secret`; its id.
pub(crate) async fn token_with(
    pool: &db::PgPool,
    secret: &str,
    role: db::tokens::Role,
    label: &str,
) -> i64 {
    db::tokens::create(
        pool,
        &db::tokens::NewToken {
            label,
            role,
            secret_sha256: crate::auth::secret_sha256(secret),
            created_by: "test",
            expires_at: None,
        },
    )
    .await
    .expect("token")
    .id
}

/// The router as a client holding [`ADMIN`] sees it: a request without
/// `Authorization` (or a session cookie) is sent with the admin's bearer token.
pub(crate) fn app(state: &AppState) -> axum::Router {
    router(state.clone()).layer(axum::middleware::map_request(
        |mut req: Request<Body>| async move {
            let h = req.headers_mut();
            if !h.contains_key("authorization") && !h.contains_key("cookie") {
                h.insert(
                    "authorization",
                    format!("Bearer {ADMIN}").parse().expect("header"),
                );
            }
            req
        },
    ))
}

async fn call(
    state: &AppState,
    method: &str,
    uri: &str,
) -> (StatusCode, axum::http::HeaderMap, Vec<u8>) {
    let req = Request::builder()
        .method(method)
        .uri(uri)
        .header("x-request-id", "test-req-1")
        .body(Body::empty())
        .expect("request");
    respond(app(state), req).await
}

/// `req` through `router`: the answer's status, headers and whole body.
pub(crate) async fn respond(
    router: axum::Router,
    req: Request<Body>,
) -> (StatusCode, axum::http::HeaderMap, Vec<u8>) {
    let resp = router.oneshot(req).await.expect("response");
    let status = resp.status();
    let headers = resp.headers().clone();
    let body = resp
        .into_body()
        .collect()
        .await
        .expect("body")
        .to_bytes()
        .to_vec();
    (status, headers, body)
}

fn json_of(body: &[u8]) -> Value {
    serde_json::from_slice(body).expect("json body")
}

fn assert_problem(
    status: StatusCode,
    headers: &axum::http::HeaderMap,
    body: &[u8],
    want: StatusCode,
) -> Value {
    assert_eq!(status, want);
    assert_eq!(headers["content-type"], "application/problem+json");
    let p = json_of(body);
    assert_eq!(p["status"], want.as_u16());
    assert!(p["type"].is_string() && p["title"].is_string());
    p
}

#[tokio::test]
async fn health_endpoints_report_the_dependencies() {
    let f = fixture().await;
    let (s, h, _) = call(&f.state, "GET", "/livez").await;
    assert_eq!(s, StatusCode::OK);
    assert_eq!(
        h["x-request-id"], "test-req-1",
        "the client's request id is propagated"
    );
    assert_eq!(call(&f.state, "GET", "/readyz").await.0, StatusCode::OK);

    // The database gone: not ready, with a problem document that names it.
    f.db.pool.close().await;
    let (s, h, b) = call(&f.state, "GET", "/readyz").await;
    let p = assert_problem(s, &h, &b, StatusCode::SERVICE_UNAVAILABLE);
    assert!(
        p["detail"].as_str().unwrap_or("").starts_with("database"),
        "{p}"
    );
}

#[tokio::test]
async fn readyz_fails_when_the_blob_store_is_unwritable() {
    let f = fixture().await;
    let root = f._blob_dir.path().to_path_buf();
    std::fs::remove_dir_all(&root).expect("rm");
    std::fs::write(&root, b"not a folder").expect("file in its place");
    let (s, h, b) = call(&f.state, "GET", "/readyz").await;
    let p = assert_problem(s, &h, &b, StatusCode::SERVICE_UNAVAILABLE);
    assert!(
        p["detail"].as_str().unwrap_or("").starts_with("blob store"),
        "{p}"
    );
    std::fs::remove_file(&root).expect("cleanup");
}

#[tokio::test]
async fn jobs_can_be_read_and_cancelled_and_bad_ids_are_problems() {
    let f = fixture().await;
    let mut conn = f.db.pool.acquire().await.expect("conn");
    let id = db::queue::enqueue(
        &mut conn,
        &db::queue::NewJob::new("sleep", json!({"ms": 1})),
    )
    .await
    .expect("enqueue");
    let (s, _, b) = call(&f.state, "GET", &format!("/api/v1/jobs/{id}")).await;
    assert_eq!(s, StatusCode::OK);
    let j = json_of(&b);
    assert_eq!(
        (j["id"].as_i64(), j["state"].as_str(), j["kind"].as_str()),
        (Some(id), Some("available"), Some("sleep"))
    );
    assert!(
        j.get("lease_token").is_none(),
        "lease tokens never leave the server"
    );

    let (s, _, b) = call(&f.state, "POST", &format!("/api/v1/jobs/{id}/cancel")).await;
    assert_eq!(s, StatusCode::ACCEPTED);
    assert_eq!(json_of(&b)["outcome"], "cancelled");
    let (s, h, b) = call(&f.state, "POST", &format!("/api/v1/jobs/{id}/cancel")).await;
    assert_problem(s, &h, &b, StatusCode::CONFLICT);

    let (s, h, b) = call(&f.state, "GET", "/api/v1/jobs/999999").await;
    assert_problem(s, &h, &b, StatusCode::NOT_FOUND);
    let (s, h, b) = call(&f.state, "GET", "/api/v1/jobs/abc").await;
    let p = assert_problem(s, &h, &b, StatusCode::UNPROCESSABLE_ENTITY);
    assert_eq!(p["errors"][0]["location"], "path.id");
    let (s, h, b) = call(&f.state, "GET", "/no/such/route").await;
    assert_problem(s, &h, &b, StatusCode::NOT_FOUND);
}

#[tokio::test]
async fn metrics_are_prometheus_text_with_jobs_and_requests() {
    let f = fixture().await;
    let mut conn = f.db.pool.acquire().await.expect("conn");
    for _ in 0..3 {
        db::queue::enqueue(&mut conn, &db::queue::NewJob::new("noop", json!({})))
            .await
            .expect("e");
    }
    call(&f.state, "GET", "/livez").await;
    let (s, h, b) = call(&f.state, "GET", "/metrics").await;
    assert_eq!(s, StatusCode::OK);
    assert!(
        h["content-type"]
            .to_str()
            .unwrap_or("")
            .starts_with("text/plain; version=0.0.4")
    );
    let text = String::from_utf8(b).expect("utf8");
    assert!(
        text.contains("squatwatch_jobs{state=\"available\"} 3"),
        "{text}"
    );
    assert!(
        text.contains(
            "squatwatch_http_requests_total{method=\"GET\",route=\"/livez\",status=\"200\"} 1"
        ),
        "{text}"
    );
    // A made-up method string is counted as `other`, never as a series of its own.
    for k in 0..20 {
        call(&f.state, &format!("BREW{k}"), "/livez").await;
    }
    let (_, _, b) = call(&f.state, "GET", "/metrics").await;
    let text = String::from_utf8(b).expect("utf8");
    assert!(!text.contains("BREW"), "{text}");
    assert!(
        text.contains("squatwatch_http_requests_total{method=\"other\","),
        "{text}"
    );
    // Every sample line is `name{labels} number` (a property of the text format).
    for line in text.lines().filter(|l| !l.starts_with('#')) {
        let value = line.rsplit(' ').next().unwrap_or("");
        assert!(value.parse::<f64>().is_ok(), "bad sample line {line:?}");
    }
}

#[tokio::test]
async fn the_openapi_document_and_api_browser_are_served_from_the_binary() {
    let f = fixture().await;
    let (s, _, b) = call(&f.state, "GET", "/api/openapi.json").await;
    assert_eq!(s, StatusCode::OK);
    let doc = json_of(&b);
    assert!(doc["openapi"].as_str().unwrap_or("").starts_with('3'));
    for path in [
        "/livez",
        "/readyz",
        "/api/v1/jobs/{id}",
        "/api/v1/jobs/{id}/cancel",
    ] {
        assert!(
            doc["paths"][path].is_object(),
            "{path} missing from the OpenAPI document"
        );
    }
    let (s, _, b) = call(&f.state, "GET", "/api/docs/").await;
    assert_eq!(s, StatusCode::OK);
    let html = String::from_utf8_lossy(&b);
    assert!(html.contains("swagger"), "API browser page");
    assert!(
        !html.contains("cdn.") && !html.contains("unpkg"),
        "no CDN: assets come from the binary"
    );
}

#[tokio::test]
async fn the_frontend_is_served_from_the_binary() {
    let f = fixture().await;
    let (s, h, b) = call(&f.state, "GET", "/").await;
    assert_eq!(s, StatusCode::OK);
    assert!(
        h["content-type"]
            .to_str()
            .unwrap_or("")
            .starts_with("text/html")
    );
    let html = String::from_utf8_lossy(&b);
    // Every asset the page references is served (no external URLs).
    for asset in ["/assets/app.js", "/assets/style.css"] {
        assert!(html.contains(asset), "{asset} not referenced");
        assert_eq!(
            call(&f.state, "GET", asset).await.0,
            StatusCode::OK,
            "{asset}"
        );
    }
    assert!(
        !html.contains("http://") && !html.contains("https://"),
        "no external assets"
    );
}

/// Truth: rows written independently with SQL. The catalogue lists them newest first,
/// pages by `before` without gaps or repeats, and names every bad parameter.
#[tokio::test]
async fn trips_are_listed_newest_first_in_pages_and_bad_parameters_are_problems() {
    let f = fixture().await;
    for i in 0..3 {
        sqlx::query(
            "INSERT INTO trip (digest, bundle_id, vehicle, sample_rate_hz, orientation, n_frames,
                               duration_s, blob_prefix, trip_json, file_sha256)
             VALUES ($1, 1, 'SMW', 20000, 'forward', 20000, 1.0, 'p', '{}', '[]')",
        )
        .bind(format!("digest-{i}"))
        .execute(&f.db.pool)
        .await
        .expect("insert trip");
    }
    let ids: Vec<i64> = sqlx::query_scalar("SELECT id FROM trip ORDER BY id DESC")
        .fetch_all(&f.db.pool)
        .await
        .expect("ids");
    let (s, _, b) = call(&f.state, "GET", "/api/v1/trips?limit=2").await;
    assert_eq!(s, StatusCode::OK);
    let page = json_of(&b);
    let got: Vec<i64> = page["trips"]
        .as_array()
        .expect("trips")
        .iter()
        .filter_map(|t| t["id"].as_i64())
        .collect();
    assert_eq!(got, ids[..2]);
    assert_eq!(page["next_before"].as_i64(), Some(ids[1]));
    let (s, _, b) = call(
        &f.state,
        "GET",
        &format!("/api/v1/trips?limit=2&before={}", ids[1]),
    )
    .await;
    assert_eq!(s, StatusCode::OK);
    let page = json_of(&b);
    assert_eq!(page["trips"][0]["id"].as_i64(), Some(ids[2]));
    assert_eq!(page["trips"].as_array().map(Vec::len), Some(1));
    assert!(page["next_before"].is_null());

    let (s, h, b) = call(&f.state, "GET", "/api/v1/trips?limit=0&colour=red").await;
    let p = assert_problem(s, &h, &b, StatusCode::UNPROCESSABLE_ENTITY);
    let locations: Vec<&str> = p["errors"]
        .as_array()
        .expect("errors")
        .iter()
        .filter_map(|e| e["location"].as_str())
        .collect();
    assert_eq!(locations, ["query.limit", "query.colour"]);
}

/// Past the part limit only a PATCH declared to complete the upload is taken, so tiny
/// PATCHes cannot make a blob and a row per byte without end.
#[tokio::test]
async fn past_the_part_limit_only_a_completing_patch_is_taken() {
    let mut f = fixture().await;
    f.state.limits.max_parts_per_upload = 2;
    f.state.limits.min_patch_bytes = 0;
    let app = app(&f.state);
    let send = |req: Request<Body>| {
        let app = app.clone();
        async move { app.oneshot(req).await.expect("response") }
    };
    let created = send(
        Request::post("/api/v1/uploads")
            .header("tus-resumable", "1.0.0")
            .header("upload-length", "10")
            .header("upload-metadata", "filename dHJpcC5qc29u")
            .body(Body::empty())
            .expect("request"),
    )
    .await;
    assert_eq!(created.status(), StatusCode::CREATED);
    let at = created.headers()["location"]
        .to_str()
        .expect("ascii")
        .to_owned();
    let patch = |offset: usize, bytes: &'static [u8]| {
        Request::patch(at.as_str())
            .header("tus-resumable", "1.0.0")
            .header("content-type", "application/offset+octet-stream")
            .header("upload-offset", offset.to_string())
            .header("content-length", bytes.len().to_string())
            .body(Body::from(bytes))
            .expect("request")
    };
    assert_eq!(send(patch(0, b"{")).await.status(), StatusCode::NO_CONTENT);
    assert_eq!(send(patch(1, b"}")).await.status(), StatusCode::NO_CONTENT);
    let refused = send(patch(2, b" ")).await;
    assert_eq!(refused.status(), StatusCode::PAYLOAD_TOO_LARGE);
    let body = refused
        .into_body()
        .collect()
        .await
        .expect("body")
        .to_bytes();
    assert!(
        json_of(&body)["detail"]
            .as_str()
            .is_some_and(|d| d.contains("2 parts") && d.contains("8 bytes"))
    );
    // Nothing of the refused PATCH was stored; the completing one is taken.
    assert_eq!(
        send(patch(2, b"        ")).await.status(),
        StatusCode::NO_CONTENT
    );
    let parts: i64 = sqlx::query_scalar("SELECT count(*) FROM upload_part")
        .fetch_one(&f.db.pool)
        .await
        .expect("count");
    assert_eq!(parts, 3);
}

async fn create_upload(state: &AppState, length: u64) -> (StatusCode, Value) {
    create_upload_named(state, "aba.wav", length).await
}

async fn create_upload_named(state: &AppState, name: &str, length: u64) -> (StatusCode, Value) {
    let (status, _, body) = create_upload_at(state, name, length).await;
    (status, body)
}

/// Creates an upload: the status, its Location (if created) and the body.
async fn create_upload_at(
    state: &AppState,
    name: &str,
    length: u64,
) -> (StatusCode, Option<String>, Value) {
    use base64::Engine;
    let meta = format!(
        "filename {}",
        base64::engine::general_purpose::STANDARD.encode(name)
    );
    let resp = app(state)
        .oneshot(
            Request::post("/api/v1/uploads")
                .header("tus-resumable", "1.0.0")
                .header("upload-length", length.to_string())
                .header("upload-metadata", meta)
                .body(Body::empty())
                .expect("request"),
        )
        .await
        .expect("response");
    let status = resp.status();
    let location = resp
        .headers()
        .get("location")
        .and_then(|v| v.to_str().ok())
        .map(str::to_owned);
    let body = resp.into_body().collect().await.expect("body").to_bytes();
    (
        status,
        location,
        serde_json::from_slice(&body).unwrap_or(Value::Null),
    )
}

async fn upload_rows(f: &Fixture) -> i64 {
    sqlx::query_scalar("SELECT count(*) FROM upload")
        .fetch_one(&f.db.pool)
        .await
        .expect("count")
}

/// An upload past the quota, or one that would leave the blob folder below its
/// free-space floor, is refused with 507 before a row or byte is stored.
#[tokio::test]
async fn uploads_past_the_quota_or_the_free_space_floor_are_refused_with_507() {
    let mut f = fixture().await;
    f.state.limits.quota_bytes = Some(1000);
    f.state.limits.min_free_bytes = 0;
    assert_eq!(create_upload(&f.state, 600).await.0, StatusCode::CREATED);
    assert_eq!(create_upload(&f.state, 400).await.0, StatusCode::CREATED);
    let (s, p) = create_upload(&f.state, 1).await;
    assert_eq!(s, StatusCode::INSUFFICIENT_STORAGE, "{p}");
    assert!(
        p["detail"].as_str().is_some_and(|d| d.contains("1000")),
        "{p}"
    );
    assert_eq!(upload_rows(&f).await, 2);

    // The floor: uploads are taken while what they are owed fits in the folder's free
    // space (statvfs) above the floor. Owed bytes are declared, not written, so the
    // free space stays put but for other processes' writes (the slack).
    f.state.limits.quota_bytes = None;
    f.state.limits.min_free_bytes = 0;
    let owed_before: u64 = 1000;
    let free = f
        .state
        .blobs
        .available_bytes()
        .expect("statvfs")
        .expect("local");
    let chunk = (free / 4).min(crate::MAX_UPLOAD_BYTES);
    let slack = 1u64 << 30;
    let mut taken = 0u64;
    let refused = loop {
        let (s, p) = create_upload_named(&f.state, "run.tar", chunk).await;
        if s != StatusCode::CREATED {
            break (s, p);
        }
        taken += 1;
        assert!(taken < 10_000, "never refused");
    };
    assert_eq!(refused.0, StatusCode::INSUFFICIENT_STORAGE, "{}", refused.1);
    assert_eq!(
        refused.1["type"], "https://squatwatch.invalid/problems/insufficient-storage",
        "{}",
        refused.1
    );
    let owed = owed_before + taken * chunk;
    assert!(owed <= free + slack, "{owed} owed, {free} free");
    assert!(
        owed + chunk > free.saturating_sub(slack),
        "{owed} owed, {free} free"
    );
    assert_eq!(
        upload_rows(&f).await,
        2 + i64::try_from(taken).expect("small")
    );
}

/// axum's own refusals (a query string that does not parse: text/plain; a method the
/// route lacks: no body) reach the client as problem+json like every other error.
#[tokio::test]
async fn extractor_rejections_and_wrong_methods_are_problems() {
    let f = fixture().await;
    let (s, h, b) = call(
        &f.state,
        "GET",
        "/api/v1/trips/1/channels/0/tiles/0/0?cmap=plaid",
    )
    .await;
    let p = assert_problem(s, &h, &b, StatusCode::BAD_REQUEST);
    assert!(
        p["detail"].as_str().is_some_and(|d| d.contains("cmap")),
        "{p}"
    );
    let (s, h, b) = call(&f.state, "DELETE", "/livez").await;
    assert_problem(s, &h, &b, StatusCode::METHOD_NOT_ALLOWED);
    assert!(h.get("allow").is_some(), "{h:?}");
}

/// The whole-file hashers kept between PATCHes are bounded: none for an upload without
/// bytes, and at most `MAX_HASHERS` (an evicted one costs a re-read at completion).
#[tokio::test]
async fn the_running_hashers_kept_in_memory_are_bounded() {
    let f = fixture().await;
    for _ in 0..3 {
        assert_eq!(create_upload(&f.state, 100).await.0, StatusCode::CREATED);
    }
    assert_eq!(crate::upload_hash::hashers_kept(), 0);
    for _ in 0..5000 {
        crate::upload_hash::put_hasher(uuid::Uuid::new_v4(), 1, sha2::Sha256::default());
    }
    assert_eq!(crate::upload_hash::hashers_kept(), 4096);
}

mod access;
mod slow_clients;
