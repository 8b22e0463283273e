//! The stores behind the system failing for a while: PostgreSQL restarted (`pg_ctl
//! stop` / `start` of a private cluster) in the middle of an ingest and of an open
//! bundle's follow, and the S3 store cutting its connections mid-transfer and then
//! answering 503, while a real `squatwatch work` process reads a bundle. Each fault
//! costs retries, never the bundle: it is accepted once, its recording stored sample
//! for sample as the fixture's closed form, and nothing is left behind.

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use axum::body::Body;
use bundle::fixture::FixtureSpec;
use db::embedded::{Durability, EmbeddedPostgres};
use serde_json::json;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

use crate::open::{eventually, opened, send};
use crate::support::{
    App, Kill, blob_store, files, recording_keys, squatwatch, stored_samples_are, work_command,
};

/// Longer than the pool's 10 s wait for a connection, so the database's absence
/// reaches the jobs as errors, not only as a pause.
const OUTAGE: Duration = Duration::from_secs(12);

/// 30 s of 6 channels at 20 kHz (14 MB): a debug-build worker converts it in about a
/// second, long enough to be caught mid-way.
fn long() -> FixtureSpec {
    FixtureSpec {
        sample_rate_hz: 20_000,
        duration_s: 30.0,
        channels: 6,
        ..Default::default()
    }
}

/// `squatwatch work` with short leases, rescues and retry delays, and `env`.
fn worker(bin: &Path, db_url: &str, blobs: &Path, log: &Path, env: &[(&str, String)]) -> Kill {
    let mut c = work_command(bin, db_url, blobs, log);
    c.args([
        "--lease-s",
        "2",
        "--rescue-s",
        "0.2",
        "--retry-base-ms",
        "200",
    ]);
    for (k, v) in env {
        c.env(k, v);
    }
    Kill(c.spawn().expect("squatwatch work"))
}

/// The accepted bundle's trip is the fixture, once, and the cleanup left no upload.
async fn accepted_once(app: &App, bundle: i64, spec: &FixtureSpec, blobs: &blob::BlobStore) {
    let v = app.verdict(bundle).await;
    assert_eq!(v["state"], "accepted", "{v}");
    app.only_trip(&v).await;
    stored_samples_are(blobs, &bundle::layout::prefix(bundle), spec).await;
}

/// Attempts the bundle's ingest took.
async fn attempts(app: &App, bundle: i64) -> (i32, String) {
    let job = app.bundle(bundle).await["job_id"].as_i64().expect("job");
    let j = db::queue::get(&app.db.pool, job)
        .await
        .expect("db")
        .expect("job");
    eprintln!(
        "bundle {bundle}: {} attempt(s), errors {}",
        j.attempt, j.errors
    );
    (j.attempt, j.errors.to_string())
}

/// Stops the cluster for [`OUTAGE`] and starts it again on the same port.
async fn restart(pg: EmbeddedPostgres, dir: &Path) -> EmbeddedPostgres {
    let dir = dir.to_path_buf();
    tokio::task::spawn_blocking(move || {
        pg.stop().expect("pg_ctl stop");
        std::thread::sleep(OUTAGE);
        EmbeddedPostgres::start(&dir, Durability::Throwaway).expect("pg_ctl start")
    })
    .await
    .expect("join")
}

/// PostgreSQL restarted while a worker process converts a sealed bundle, and while it
/// follows an open one: each bundle is accepted once and whole.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn postgres_restarted_mid_ingest_and_mid_follow_loses_and_duplicates_nothing() {
    let bin = squatwatch();
    let pg_root = tempfile::tempdir().expect("tempdir");
    let pg_dir = pg_root.path().join("pg");
    let mut pg = {
        let d = pg_dir.clone();
        tokio::task::spawn_blocking(move || EmbeddedPostgres::start(&d, Durability::Throwaway))
            .await
            .expect("join")
            .expect("a private cluster")
    };
    db::ensure_database(&pg.url("postgres"), "outages")
        .await
        .expect("database");
    let url = pg.url("outages");
    let pool = db::connect(&url, 10).await.expect("migrated");
    crate::support::add_admin(&pool).await;
    let db = db::testing::TestDb {
        pool,
        url: url.clone(),
        name: "outages".into(),
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let blobs = blob_store(&dir);
    let app = App::on(db, dir, blobs.clone());
    let _worker = worker(
        &bin,
        &url,
        app.dir.path(),
        &pg_root.path().join("work.log"),
        &[],
    );

    // Mid-ingest: down once the conversion has written its first blobs.
    let spec = long();
    let sealed = app.submit(&spec.build()).await;
    let recording = app.dir.path().join(bundle::layout::prefix(sealed));
    eventually("the conversion runs", Duration::from_secs(60), || async {
        files(&recording).iter().any(|f| f.contains('#'))
    })
    .await;
    pg = restart(pg, &pg_dir).await;
    accepted_once(&app, sealed, &spec, &blobs).await;
    let (n, errors) = attempts(&app, sealed).await;
    assert!(n >= 2, "the outage cost no attempt: {errors}");

    // Mid-follow: the WAV half sent, the ingest following it.
    let spec = FixtureSpec {
        km0: 30.0,
        ..long()
    };
    let src = spec.build();
    let (files_sent, open, _) = opened(&app, &src).await;
    let wav = files_sent.iter().find(|f| f.is_wav()).expect("a WAV");
    let half = wav.data.len() / 2;
    send(&app, wav, 0, half).await;
    let following = app.dir.path().join(bundle::layout::prefix(open));
    eventually("the ingest follows", Duration::from_secs(60), || async {
        files(&following).iter().any(|f| f.contains('#'))
    })
    .await;
    pg = restart(pg, &pg_dir).await;
    // The server answers again once its pool reconnects.
    let t0 = Instant::now();
    loop {
        let r = app
            .patch(
                &format!("/api/v1/uploads/{}", wav.id),
                half,
                Body::from(wav.data[half..].to_vec()),
            )
            .await;
        if r.status().is_success() {
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(30), "{}", r.status());
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let (status, v) = app
        .post_json(&format!("/api/v1/bundles/{open}/seal"), &json!({}))
        .await;
    assert_eq!(status, axum::http::StatusCode::ACCEPTED, "{v}");
    accepted_once(&app, open, &spec, &blobs).await;
    let (n, errors) = attempts(&app, open).await;
    assert!(n >= 2, "the outage cost no attempt: {errors}");

    // Nothing but the two recordings.
    let mut want = recording_keys(&bundle::layout::prefix(sealed), 6, long().n_frames() as u64);
    want.extend(recording_keys(
        &bundle::layout::prefix(open),
        6,
        spec.n_frames() as u64,
    ));
    want.sort();
    assert_eq!(files(app.dir.path()), want);
    app.db.pool.close().await;
    let _ = tokio::task::spawn_blocking(move || pg.stop()).await;
}

/// A TCP proxy before the S3 test server that, once it has relayed `trigger` bytes of
/// answers, drops every connection (transfers cut mid-way) and then answers every
/// request `503 Slow Down` until it is told to recover.
struct FaultyS3 {
    port: u16,
    tripped: Arc<AtomicBool>,
    recovered: Arc<AtomicBool>,
}

impl FaultyS3 {
    async fn start(upstream: std::net::SocketAddr, trigger: u64) -> Self {
        let listener = tokio::net::TcpListener::bind(("127.0.0.1", 0))
            .await
            .expect("bind");
        let port = listener.local_addr().expect("addr").port();
        let tripped = Arc::new(AtomicBool::new(false));
        let recovered = Arc::new(AtomicBool::new(false));
        let relayed = Arc::new(AtomicU64::new(0));
        let (cut, _) = tokio::sync::broadcast::channel::<()>(1);
        let (t, r) = (tripped.clone(), recovered.clone());
        tokio::spawn(async move {
            loop {
                let Ok((client, _)) = listener.accept().await else {
                    return;
                };
                let (tripped, recovered, relayed, cut) =
                    (t.clone(), r.clone(), relayed.clone(), cut.clone());
                tokio::spawn(async move {
                    let refusing =
                        tripped.load(Ordering::Relaxed) && !recovered.load(Ordering::Relaxed);
                    if refusing {
                        slow_down(client).await;
                        return;
                    }
                    let Ok(server) = tokio::net::TcpStream::connect(upstream).await else {
                        return;
                    };
                    let (mut cr, mut cw) = client.into_split();
                    let (mut sr, mut sw) = server.into_split();
                    let mut dropped = cut.subscribe();
                    let up = tokio::io::copy(&mut cr, &mut sw);
                    let down = async {
                        let mut buf = vec![0u8; 64 << 10];
                        loop {
                            let n = match sr.read(&mut buf).await {
                                Ok(0) | Err(_) => return,
                                Ok(n) => n,
                            };
                            if cw.write_all(&buf[..n]).await.is_err() {
                                return;
                            }
                            let total = relayed.fetch_add(n as u64, Ordering::Relaxed) + n as u64;
                            if total >= trigger && !tripped.swap(true, Ordering::Relaxed) {
                                let _ = cut.send(());
                                return;
                            }
                        }
                    };
                    tokio::select! {
                        _ = up => {}
                        _ = down => {}
                        _ = dropped.recv() => {}
                    }
                });
            }
        });
        FaultyS3 {
            port,
            tripped,
            recovered,
        }
    }
}

/// Reads a request's head and answers as S3 does when it sheds load.
async fn slow_down(mut client: tokio::net::TcpStream) {
    let mut head = Vec::new();
    let mut byte = [0u8; 1];
    while !head.ends_with(b"\r\n\r\n") {
        match client.read(&mut byte).await {
            Ok(1) => head.push(byte[0]),
            _ => return,
        }
    }
    let body = "<Error><Code>SlowDown</Code><Message>test outage</Message></Error>";
    let answer = format!(
        "HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/xml\r\n\
         Content-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    );
    let _ = client.write_all(answer.as_bytes()).await;
    // The request's body, if any, is read and dropped, so that closing does not reset
    // the connection under the client before it has read the answer.
    let _ = client.shutdown().await;
    let mut sink = vec![0u8; 64 << 10];
    let drain = async { while matches!(client.read(&mut sink).await, Ok(n) if n > 0) {} };
    let _ = tokio::time::timeout(Duration::from_secs(5), drain).await;
}

/// The S3 store cuts a worker process's transfers mid-way (4 MB into the bundle's
/// reads), then answers 503 until the ingest has failed an attempt (the S3 client's own
/// retries of each request exhausted): the ingest retries and the bundle is accepted
/// once and whole, with the uploads and nothing else but its recording left in the
/// bucket. (Before source errors were typed, the cut read made the WAV "unreadable"
/// and the bundle was rejected.)
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "needs the S3 test server that scripts/test starts"]
async fn s3_faults_while_a_bundle_is_read_cost_retries_not_the_bundle() {
    let endpoint = std::env::var("SQUATWATCH_TEST_S3_ENDPOINT")
        .expect("SQUATWATCH_TEST_S3_ENDPOINT (scripts/test sets it)");
    let addr: std::net::SocketAddr = endpoint
        .trim_start_matches("http://")
        .parse()
        .expect("host:port");
    // A bucket of this test's own.
    let bucket = format!("outage-{}", uuid::Uuid::new_v4().simple());
    let mut s = std::net::TcpStream::connect(addr).expect("connect");
    std::io::Write::write_all(
        &mut s,
        format!("PUT /{bucket} HTTP/1.1\r\nHost: {addr}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n")
            .as_bytes(),
    )
    .expect("create bucket");
    let mut answer = String::new();
    std::io::Read::read_to_string(&mut s, &mut answer).expect("answer");
    assert!(answer.starts_with("HTTP/1.1 200"), "{answer}");
    let s3 = |endpoint: &str| blob::BlobConfig::S3 {
        bucket: bucket.clone(),
        endpoint: Some(endpoint.to_owned()),
        region: "us-east-1".into(),
        access_key_id: Some("test".into()),
        secret_access_key: Some("test".into()),
        allow_http: true,
    };
    let blobs = blob::BlobStore::open(&s3(&endpoint)).expect("s3");
    let db = crate::support::test_db().await;
    let url = db.url.clone();
    let app = App::on(db, tempfile::tempdir().expect("tempdir"), blobs.clone());
    let proxy = FaultyS3::start(addr, 4 << 20).await;

    let bin = squatwatch();
    let env = [
        ("S3_BUCKET", bucket.clone()),
        ("S3_ENDPOINT", format!("http://127.0.0.1:{}", proxy.port)),
        ("S3_ALLOW_HTTP", "true".into()),
        ("AWS_ACCESS_KEY_ID", "test".into()),
        ("AWS_SECRET_ACCESS_KEY", "test".into()),
    ];
    let log = app.dir.path().join("work.log");
    let _worker = worker(&bin, &url, app.dir.path(), &log, &env);
    let spec = long();
    let b = app.submit(&spec.build()).await;
    // The store recovers once the fault has cost the ingest an attempt.
    eventually(
        "the fault fails an attempt",
        Duration::from_secs(200),
        || async {
            let job = app.bundle(b).await["job_id"].as_i64();
            let failed = match job {
                Some(j) => db::queue::get(&app.db.pool, j)
                    .await
                    .expect("db")
                    .is_some_and(|j| !j.error_history().is_empty()),
                None => false,
            };
            assert_ne!(app.bundle(b).await["state"], "rejected");
            failed
        },
    )
    .await;
    assert!(proxy.tripped.load(Ordering::Relaxed));
    proxy.recovered.store(true, Ordering::Relaxed);
    accepted_once(&app, b, &spec, &blobs).await;
    let (n, errors) = attempts(&app, b).await;
    assert!(n >= 2, "the fault cost no attempt: {errors}");
    let prefix = bundle::layout::prefix(b);
    assert_eq!(
        blobs.keys("uploads").await.expect("list"),
        Vec::<String>::new()
    );
    assert_eq!(
        blobs.keys("recordings").await.expect("list"),
        recording_keys(&prefix, spec.channels, spec.n_frames() as u64)
    );
}
