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
    Fixture {
        db,
        _blob_dir: blob_dir,
        state,
    }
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
    let resp = router(state.clone()).oneshot(req).await.expect("response");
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
