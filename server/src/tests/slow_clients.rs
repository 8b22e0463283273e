//! Small and slow requests: the minimum PATCH size, the minimum PATCH rate, the PATCH
//! bodies received at once per token, and the body idle time of every other request.

use std::time::Duration;

use axum::body::{Body, Bytes};
use axum::http::{Request, StatusCode};
use futures_util::StreamExt;
use http_body_util::BodyExt;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tower::ServiceExt;

use super::{ADMIN, app, assert_problem, create_upload_at, fixture};
use crate::AppState;

/// Creates an upload of `length` bytes; its path.
async fn new_upload(state: &AppState, name: &str, length: u64) -> String {
    let (status, location, body) = create_upload_at(state, name, length).await;
    assert_eq!(status, StatusCode::CREATED, "{body}");
    location.expect("location")
}

fn patch(at: &str, offset: u64, content_length: Option<usize>, body: Body) -> Request<Body> {
    let mut r = Request::patch(at)
        .header("tus-resumable", "1.0.0")
        .header("content-type", "application/offset+octet-stream")
        .header("upload-offset", offset.to_string());
    if let Some(n) = content_length {
        r = r.header("content-length", n.to_string());
    }
    r.body(body).expect("request")
}

/// `n` frames of `frame` bytes, `gap` apart, with no Content-Length (chunked).
fn trickle(n: usize, frame: usize, gap: Duration) -> Body {
    Body::from_stream(futures_util::stream::iter(0..n).then(move |i| async move {
        if i > 0 {
            tokio::time::sleep(gap).await;
        }
        Ok::<_, std::io::Error>(Bytes::from(vec![b'x'; frame]))
    }))
}

async fn send(
    state: &AppState,
    req: Request<Body>,
) -> (StatusCode, axum::http::HeaderMap, Vec<u8>) {
    let resp = app(state).oneshot(req).await.expect("response");
    let (status, headers) = (resp.status(), resp.headers().clone());
    let body = resp.into_body().collect().await.expect("body").to_bytes();
    (status, headers, body.to_vec())
}

async fn offset_of(state: &AppState, at: &str) -> u64 {
    let (s, h, _) = send(
        state,
        Request::head(at)
            .header("tus-resumable", "1.0.0")
            .body(Body::empty())
            .expect("request"),
    )
    .await;
    assert_eq!(s, StatusCode::OK);
    h["upload-offset"]
        .to_str()
        .ok()
        .and_then(|v| v.parse().ok())
        .expect("offset")
}

/// A PATCH that does not complete its upload carries at least the minimum, declared
/// or streamed; the last one may be smaller. A refused one stores nothing.
#[tokio::test]
async fn a_patch_short_of_the_minimum_is_refused_unless_it_completes_the_upload() {
    let mut f = fixture().await;
    f.state.limits.min_patch_bytes = 1000;
    let at = new_upload(&f.state, "aba.wav", 2500).await;
    let (s, h, b) = send(&f.state, patch(&at, 0, Some(10), Body::from(vec![0u8; 10]))).await;
    let p = assert_problem(s, &h, &b, StatusCode::UNPROCESSABLE_ENTITY);
    assert_eq!(p["errors"][0]["location"], "header.Content-Length", "{p}");
    assert!(
        p["detail"].as_str().is_some_and(|d| d.contains("1000")),
        "{p}"
    );
    // Streamed without a length: refused when the body ends short.
    let (s, h, b) = send(
        &f.state,
        patch(&at, 0, None, trickle(3, 10, Duration::ZERO)),
    )
    .await;
    assert_problem(s, &h, &b, StatusCode::UNPROCESSABLE_ENTITY);
    assert_eq!(offset_of(&f.state, &at).await, 0);
    let parts: i64 = sqlx::query_scalar("SELECT count(*) FROM upload_part")
        .fetch_one(&f.db.pool)
        .await
        .expect("count");
    assert_eq!(parts, 0);
    for (offset, n) in [(0u64, 1000usize), (1000, 1000), (2000, 500)] {
        let (s, _, b) = send(
            &f.state,
            patch(&at, offset, Some(n), Body::from(vec![1u8; n])),
        )
        .await;
        assert_eq!(s, StatusCode::NO_CONTENT, "{}", String::from_utf8_lossy(&b));
    }
    assert_eq!(offset_of(&f.state, &at).await, 2500);
}

/// A body that averages less than the minimum rate after its grace is cut like a
/// broken connection: 204 with the offset of the bytes that arrived, all kept.
#[tokio::test]
async fn a_patch_body_below_the_minimum_rate_is_cut_and_keeps_its_bytes() {
    let mut f = fixture().await;
    f.state.limits.min_patch_bytes = 0;
    f.state.limits.min_patch_rate_bytes_per_s = 10_000;
    f.state.limits.patch_rate_grace = Duration::from_millis(300);
    let at = new_upload(&f.state, "aba.wav", 100_000).await;
    // 100 bytes every 50 ms: 2 kB/s for 2 s, unless cut.
    let started = std::time::Instant::now();
    let (s, h, _) = send(
        &f.state,
        patch(&at, 0, None, trickle(40, 100, Duration::from_millis(50))),
    )
    .await;
    assert_eq!(s, StatusCode::NO_CONTENT);
    let offset: u64 = h["upload-offset"]
        .to_str()
        .ok()
        .and_then(|v| v.parse().ok())
        .expect("offset");
    // Cut at the first frame after 300 ms: 7 frames when they come 50 ms apart, at
    // least 2 however late the scheduler delivers them; always well before the 40.
    assert!((200..=1500).contains(&offset), "cut at {offset} bytes");
    assert!(
        started.elapsed() < Duration::from_millis(1500),
        "{:?}",
        started.elapsed()
    );
    assert_eq!(offset_of(&f.state, &at).await, offset);
}

async fn read_response(s: &mut tokio::net::TcpStream) -> String {
    let mut buf = Vec::new();
    let mut chunk = [0u8; 4096];
    loop {
        let n = s.read(&mut chunk).await.expect("read");
        buf.extend_from_slice(&chunk[..n]);
        let text = String::from_utf8_lossy(&buf).to_string();
        if let Some(head_end) = text.find("\r\n\r\n") {
            let len: usize = text[..head_end]
                .lines()
                .find_map(|l| {
                    let (k, v) = l.split_once(':')?;
                    k.eq_ignore_ascii_case("content-length")
                        .then(|| v.trim().parse().ok())?
                })
                .unwrap_or(0);
            if buf.len() >= head_end + 4 + len {
                return text;
            }
        }
        assert!(n > 0, "connection closed: {text}");
    }
}

fn patch_head(at: &str, len: usize, token: &str) -> String {
    format!(
        "PATCH {at} HTTP/1.1\r\nHost: x\r\nTus-Resumable: 1.0.0\r\nUpload-Offset: 0\r\n\
         Authorization: Bearer {token}\r\n\
         Content-Type: application/offset+octet-stream\r\nContent-Length: {len}\r\n\r\n"
    )
}

/// One token sends at most its PATCH bodies at once: the next is answered 429 with
/// Retry-After while the first streams, and admitted once it ended; another token's
/// PATCH is not held back meanwhile.
#[tokio::test]
async fn a_token_past_its_patches_in_flight_is_answered_429_until_one_ends() {
    let mut f = fixture().await;
    f.state.limits.min_patch_bytes = 0;
    f.state.limits.max_patches_per_token = 1;
    let (a, b) = (
        new_upload(&f.state, "aba.wav", 1000).await,
        new_upload(&f.state, "aba2.wav", 1000).await,
    );
    const DEPOT: &str = "swt_test-depot";
    super::token_with(&f.db.pool, DEPOT, db::tokens::Role::Uploader, "depot").await;
    let created = app(&f.state)
        .oneshot(
            Request::post("/api/v1/uploads")
                .header("authorization", format!("Bearer {DEPOT}"))
                .header("tus-resumable", "1.0.0")
                .header("upload-length", "1000")
                .header("upload-metadata", "filename YWJhMy53YXY=")
                .body(Body::empty())
                .expect("request"),
        )
        .await
        .expect("response");
    assert_eq!(created.status(), StatusCode::CREATED);
    let c = created.headers()["location"]
        .to_str()
        .expect("location")
        .to_owned();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind");
    let addr = listener.local_addr().expect("addr");
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(crate::serve(listener, f.state.clone(), async {
        let _ = stopped.await;
    }));
    let mut slow = tokio::net::TcpStream::connect(addr).await.expect("connect");
    slow.write_all(patch_head(&a, 1000, ADMIN).as_bytes())
        .await
        .expect("write");
    slow.write_all(&[b'x'; 10]).await.expect("write");
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    while f.state.patches.in_flight() == 0 {
        assert!(
            std::time::Instant::now() < deadline,
            "the first PATCH never started"
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let mut depot = tokio::net::TcpStream::connect(addr).await.expect("connect");
    depot
        .write_all(patch_head(&c, 1000, DEPOT).as_bytes())
        .await
        .expect("write");
    depot.write_all(&[b'z'; 1000]).await.expect("write");
    let taken = read_response(&mut depot).await;
    assert!(taken.starts_with("HTTP/1.1 204"), "another token: {taken}");
    let mut other = tokio::net::TcpStream::connect(addr).await.expect("connect");
    other
        .write_all(patch_head(&b, 1000, ADMIN).as_bytes())
        .await
        .expect("write");
    other.write_all(&[b'y'; 1000]).await.expect("write");
    let refused = read_response(&mut other).await;
    assert!(refused.starts_with("HTTP/1.1 429"), "{refused}");
    assert!(
        refused.to_ascii_lowercase().contains("retry-after: 5"),
        "{refused}"
    );
    assert!(refused.contains("application/problem+json"), "{refused}");
    slow.write_all(&[b'x'; 990]).await.expect("write");
    let done = read_response(&mut slow).await;
    assert!(done.starts_with("HTTP/1.1 204"), "{done}");
    let mut again = tokio::net::TcpStream::connect(addr).await.expect("connect");
    again
        .write_all(patch_head(&b, 1000, ADMIN).as_bytes())
        .await
        .expect("write");
    again.write_all(&[b'y'; 1000]).await.expect("write");
    let taken = read_response(&mut again).await;
    assert!(taken.starts_with("HTTP/1.1 204"), "{taken}");
    assert_eq!(f.state.patches.in_flight(), 0);
    let _ = stop.send(());
    drop((slow, depot, other, again));
    let _ = tokio::time::timeout(Duration::from_secs(10), server).await;
}

/// A request body (other than a PATCH's) that pauses longer than the idle time is
/// answered with a problem, not held open.
#[tokio::test]
async fn a_request_body_that_stalls_is_answered_promptly() {
    let mut f = fixture().await;
    f.state.limits.request_body_idle = Duration::from_millis(200);
    let body = Body::from_stream(
        futures_util::stream::iter([Ok::<_, std::io::Error>(Bytes::from_static(b"{\"uploads\""))])
            .chain(futures_util::stream::pending()),
    );
    let req = Request::post("/api/v1/bundles")
        .header("content-type", "application/json")
        .body(body)
        .expect("request");
    let started = std::time::Instant::now();
    let (s, h, b) = tokio::time::timeout(Duration::from_secs(10), send(&f.state, req))
        .await
        .expect("answered");
    assert!(
        started.elapsed() < Duration::from_secs(3),
        "{:?}",
        started.elapsed()
    );
    assert_problem(s, &h, &b, StatusCode::REQUEST_TIMEOUT);
}

/// A body trickled within the idle time still meets the request's total deadline.
#[tokio::test]
async fn a_trickled_request_body_meets_the_total_deadline() {
    let mut f = fixture().await;
    f.state.limits.request_body_idle = Duration::from_millis(200);
    f.state.limits.request_deadline = Duration::from_millis(500);
    let req = Request::post("/api/v1/bundles")
        .header("content-type", "application/json")
        .body(trickle(100, 1, Duration::from_millis(50)))
        .expect("request");
    let started = std::time::Instant::now();
    let (s, h, b) = send(&f.state, req).await;
    assert!(
        started.elapsed() < Duration::from_secs(2),
        "{:?}",
        started.elapsed()
    );
    assert_problem(s, &h, &b, StatusCode::REQUEST_TIMEOUT);
}
