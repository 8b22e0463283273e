//! Every way a bundle's ingest can end leaves the bundle final, with its reason, and
//! its uploads gone: besides the verdicts (the other tests), the job's own ends —
//! cancelled while queued or while running, discarded after its attempts or at once,
//! rescued from a dead worker on its last attempt, completed without a verdict. And a
//! control character, which once passed validation and failed every commit.

use std::time::Duration;

use axum::body::Body;
use axum::http::{Request, StatusCode};
use bundle::fixture::FixtureSpec;
use serde_json::{Value, json};

use crate::open::{eventually, job_state, opened, recording, send};
use crate::support::App;

/// Waits until the bundle is `failed` with a reason holding `why`, and until the
/// cleanup has removed its uploads: no upload rows, no blobs under `uploads/`, nothing
/// under its recording prefix. The bundle's view.
async fn failed(app: &App, bundle: i64, why: &str) -> Value {
    let t0 = std::time::Instant::now();
    let v = loop {
        let v = app.bundle(bundle).await;
        if v["state"] == "failed" {
            break v;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "bundle {bundle} did not fail: {v}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    let detail = v["problem"]["detail"].as_str().unwrap_or("");
    assert!(detail.contains(why), "{why:?} not in {v}");
    assert_eq!(v["problem"]["status"], 500, "{v}");
    let prefix = bundle::layout::prefix(bundle);
    let leftovers = || {
        crate::support::files(app.dir.path())
            .into_iter()
            .filter(|f| f.starts_with("uploads/") || f.starts_with(&prefix))
            .collect::<Vec<_>>()
    };
    eventually(
        "the cleanup removes the uploads",
        Duration::from_secs(30),
        || async {
            let rows: i64 = sqlx::query_scalar("SELECT count(*) FROM upload WHERE bundle_id = $1")
                .bind(bundle)
                .fetch_one(&app.db.pool)
                .await
                .expect("count");
            rows == 0 && leftovers().is_empty()
        },
    )
    .await;
    assert_eq!(db::trips::count_trips(&app.db.pool).await.expect("db"), 0);
    v
}

/// The bundle's ingest job.
async fn ingest_job(app: &App, bundle: i64) -> i64 {
    app.bundle(bundle).await["job_id"]
        .as_i64()
        .expect("the bundle has a job")
}

async fn cancel(app: &App, job: i64) {
    let (status, v) = app
        .post_json(&format!("/api/v1/jobs/{job}/cancel"), &json!({}))
        .await;
    assert_eq!(status, StatusCode::ACCEPTED, "{v}");
}

fn small() -> FixtureSpec {
    FixtureSpec {
        sample_rate_hz: 20_000,
        duration_s: 5.0,
        ..Default::default()
    }
}

/// A NUL in a trip.json string, or an escape in a CSV field, rejects the bundle at
/// validation, naming the field or row, instead of passing it and failing at every
/// commit (PostgreSQL cannot store U+0000) until the bundle hangs. A NUL in an
/// upload's metadata is refused at creation (422, not 500).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_control_character_rejects_the_bundle_where_it_is() {
    let app = App::new().await;
    let spec = small();
    let mut src = spec.build();
    let mut trip: Value = serde_json::from_str(&spec.trip_json()).expect("json");
    trip["vehicle"] = json!("SMW\u{0}");
    src.insert("trip.json", trip.to_string());
    src.insert(
        "position.csv",
        spec.position_csv().replacen(",5510,", ",5510\u{1b},", 1),
    );
    let b = app.submit(&src).await;
    let v = app.verdict(b).await;
    assert_eq!(v["state"], "rejected", "{v}");
    let items = v["problem"]["errors"].as_array().expect("errors");
    let at = |loc: &str| {
        items.iter().any(|i| {
            i["location"] == loc
                && i["reason"]
                    .as_str()
                    .is_some_and(|r| r.starts_with("control_character"))
        })
    };
    assert!(at("trip.json:vehicle"), "{v}");
    assert!(at("position.csv:2:line"), "{v}");

    let meta = "filename YWJhAC53YXY="; // "aba\0.wav"
    let r = app
        .call(
            Request::post("/api/v1/uploads")
                .header("tus-resumable", "1.0.0")
                .header("upload-length", "10")
                .header("upload-metadata", meta)
                .body(Body::empty())
                .expect("request"),
        )
        .await;
    assert_eq!(r.status(), StatusCode::UNPROCESSABLE_ENTITY);
    let body = crate::support::bytes(r).await;
    assert!(
        String::from_utf8_lossy(&body).contains("control character U+0000"),
        "{}",
        String::from_utf8_lossy(&body)
    );
    app.stop().await;
}

/// Cancelled before any worker took it, the ingest fails its bundle at once; cancelled
/// while it follows an open bundle, the bundle fails when the worker stops (its next
/// heartbeat), and the uploads take no more bytes (423).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_ingest_cancelled_queued_or_running_fails_its_bundle() {
    let mut app = App::without_worker().await;
    let queued = app.submit(&small().build()).await;
    cancel(&app, ingest_job(&app, queued).await).await;
    assert_eq!(app.bundle(queued).await["state"], "failed");

    // A worker on a 3 s lease: a cancellation reaches a running job within a second.
    app.start_worker_with(worker::Registry::standard(), Duration::from_secs(3))
        .await;
    failed(&app, queued, "the ingest was cancelled").await;

    let (_, src) = recording(20.0);
    let (files, running, job) = opened(&app, &src).await;
    let wav = files.iter().find(|f| f.is_wav()).expect("a WAV");
    send(&app, wav, 0, wav.data.len() / 2).await;
    eventually("the ingest runs", Duration::from_secs(30), || async {
        job_state(&app, job).await == "running"
    })
    .await;
    cancel(&app, job).await;
    failed(&app, running, "the ingest was cancelled").await;
    let r = app
        .patch(
            &format!("/api/v1/uploads/{}", wav.id),
            wav.data.len() / 2,
            Body::from(wav.data[wav.data.len() / 2..].to_vec()),
        )
        .await;
    // The upload is gone with the cleanup (404) or still locked (423): no bytes taken.
    assert!(
        matches!(r.status(), StatusCode::LOCKED | StatusCode::NOT_FOUND),
        "{}",
        r.status()
    );
    assert_eq!(job_state(&app, job).await, "cancelled");
    app.stop().await;
}

/// A bundle whose stored bytes cannot be read (the WAV's part deleted under it) fails
/// after the ingest's attempts, each a retry with backoff, with the last error; one
/// whose record the ingest cannot use fails at once (a permanent failure).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_ingest_discarded_after_its_attempts_or_at_once_fails_its_bundle() {
    let mut app = App::without_worker().await;
    let lost = app.submit(&small().build()).await;
    let parts: Vec<String> = sqlx::query_scalar(
        "SELECT p.blob_key FROM upload_part p JOIN upload u ON u.id = p.upload_id
          WHERE u.bundle_id = $1 AND u.role = 'wav'",
    )
    .bind(lost)
    .fetch_all(&app.db.pool)
    .await
    .expect("parts");
    for key in &parts {
        std::fs::remove_file(app.dir.path().join(key)).expect("delete the part");
    }
    let unreadable = app.submit(&small().build()).await;
    sqlx::query("UPDATE bundle SET parts = '[{\"not\": \"a part\"}]' WHERE id = $1")
        .bind(unreadable)
        .execute(&app.db.pool)
        .await
        .expect("parts");
    let config = worker::WorkerConfig {
        retry: db::queue::RetryPolicy {
            base: Duration::from_millis(5),
            ..Default::default()
        },
        ..App::worker_config()
    };
    let blobs = crate::support::blob_store(&app.dir);
    app.start_worker_on(worker::Registry::standard(), Some(blobs), config)
        .await;
    let v = failed(&app, lost, "failed 10 time(s)").await;
    let detail = v["problem"]["detail"].as_str().unwrap_or("");
    assert!(
        detail.contains("reading aba.wav") && detail.contains("not found"),
        "{v}"
    );
    let job = db::queue::get(&app.db.pool, v["job_id"].as_i64().expect("job"))
        .await
        .expect("db")
        .expect("job");
    assert_eq!(job.state, db::queue::JobState::Discarded);
    assert_eq!(job.error_history().len(), 10);
    failed(&app, unreadable, "failed 1 time(s); the last error: bundle").await;
    app.stop().await;
}

/// An ingest whose worker died on its last attempt (the lease expired) is discarded
/// by the rescue sweep, and one completed without a verdict (a bug of a job kind)
/// leaves no bundle hanging either: both bundles fail with the reason.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_ingest_rescued_on_its_last_attempt_or_ending_without_a_verdict_fails_its_bundle() {
    let mut app = App::without_worker().await;
    let dead = app.submit(&small().build()).await;
    let job = ingest_job(&app, dead).await;
    // As a worker killed during its last attempt leaves the job.
    sqlx::query(
        "UPDATE job SET state = 'running', attempt = max_attempts, worker_id = 'killed',
                        lease_token = gen_random_uuid(), lease_expires_at = now() - interval '1 s'
          WHERE id = $1",
    )
    .bind(job)
    .execute(&app.db.pool)
    .await
    .expect("job");
    let quiet = app.submit(&small().build()).await;
    let quiet_job = ingest_job(&app, quiet).await;
    sqlx::query("UPDATE job SET state = 'completed', finalized_at = now() WHERE id = $1")
        .bind(quiet_job)
        .execute(&app.db.pool)
        .await
        .expect("job");
    assert_eq!(app.bundle(quiet).await["state"], "failed");
    app.start_worker().await;
    failed(
        &app,
        dead,
        "lease expired: worker killed stopped heartbeating",
    )
    .await;
    failed(&app, quiet, "the ingest ended without a verdict").await;
    app.stop().await;
}

/// The depot CLI against the real `serve` and `work` binaries exits with each way its
/// bundle ends, and says why: accepted (0, the trip), rejected (3, every finding),
/// failed after the ingest's attempts (4, the last error), cancelled (4), and no
/// verdict before its deadline (5, the state kept: the rerun resumes and ends
/// accepted).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_cli_exits_with_the_reason_of_every_ending() {
    use crate::support::{get_json, post_json_to, serve, squatwatch, work};
    let bin = squatwatch();
    let db = crate::support::test_db().await;
    let dir = tempfile::tempdir().expect("tempdir");
    let (_server, port) = serve(&bin, &db.url, dir.path());
    let blobs = dir.path().join("blobs");
    let state = dir.path().join("state");
    // Each bundle its own files (another km0), so none is a duplicate of another.
    let folder = |name: &str, km0: f64, edit: &dyn Fn(&mut bundle::MemorySource)| {
        let spec = FixtureSpec { km0, ..small() };
        let mut src = spec.build();
        edit(&mut src);
        let path = dir.path().join(name);
        std::fs::create_dir_all(&path).expect("mkdir");
        for (f, bytes) in &src.files {
            std::fs::write(path.join(f), bytes).expect("write");
        }
        path
    };
    let command = |bundle: &std::path::Path, extra: &[&str]| {
        let mut c = std::process::Command::new(&bin);
        c.env("SQUATWATCH_TOKEN", crate::support::ADMIN)
            .arg("upload")
            .arg(bundle)
            .args(["--server", &format!("http://127.0.0.1:{port}")])
            .arg("--state-dir")
            .arg(&state)
            .args(extra)
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped());
        c
    };
    let run = |bundle: std::path::PathBuf, extra: Vec<&'static str>| {
        let mut c = command(&bundle, &extra);
        async move {
            let out = tokio::task::spawn_blocking(move || c.output().expect("upload"))
                .await
                .expect("join");
            let text = |b: &[u8]| String::from_utf8_lossy(b).into_owned();
            (out.status.code(), text(&out.stdout), text(&out.stderr))
        }
    };

    let good = work(&bin, &db.url, &blobs, &dir.path().join("good.log"), &[]);
    let (code, stdout, stderr) = run(folder("accepted", 12.0, &|_| {}), vec![]).await;
    assert_eq!(code, Some(0), "{stderr}");
    assert!(stdout.starts_with("trip "), "{stdout}");

    let negative = |src: &mut bundle::MemorySource| {
        let pos = String::from_utf8(src.files["position.csv"].clone()).expect("utf8");
        src.insert("position.csv", pos.replacen(",80.0,", ",-80.0,", 1));
    };
    let rejected = folder("rejected", 13.0, &negative);
    let (code, _, stderr) = run(rejected, vec![]).await;
    assert_eq!(code, Some(3), "{stderr}");
    assert!(
        stderr.contains("rejected") && stderr.contains("position.csv:"),
        "{stderr}"
    );
    drop(good);

    // A worker that cannot find the stored bytes (another blob folder).
    let blind = work(
        &bin,
        &db.url,
        &dir.path().join("elsewhere"),
        &dir.path().join("blind.log"),
        &["--retry-base-ms", "5"],
    );
    let (code, _, stderr) = run(folder("failed", 14.0, &|_| {}), vec![]).await;
    assert_eq!(code, Some(4), "{stderr}");
    assert!(
        stderr.contains("failed") && stderr.contains("failed 10 time(s)"),
        "{stderr}"
    );
    drop(blind);

    // No worker: the bundle waits, sealed, until its ingest is cancelled.
    let mut cli = command(&folder("cancelled", 15.0, &|_| {}), &[])
        .spawn()
        .expect("upload");
    let t0 = std::time::Instant::now();
    let job = loop {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "the bundle was never sealed"
        );
        let sealed = (1..=10).find_map(|id| {
            let (status, v) = get_json(port, &format!("/api/v1/bundles/{id}"));
            (status == 200 && v["state"] == "queued" && v["open"] == false)
                .then(|| v["job_id"].as_i64())
                .flatten()
        });
        if let Some(job) = sealed {
            break job;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    let (status, v) = post_json_to(port, &format!("/api/v1/jobs/{job}/cancel"), &json!({}));
    assert_eq!(status, 202, "{v}");
    let out = tokio::task::spawn_blocking(move || {
        let status = cli.wait().expect("wait");
        let mut err = String::new();
        std::io::Read::read_to_string(&mut cli.stderr.take().expect("stderr"), &mut err)
            .expect("stderr");
        (status.code(), err)
    })
    .await
    .expect("join");
    assert_eq!(out.0, Some(4), "{}", out.1);
    assert!(out.1.contains("the ingest was cancelled"), "{}", out.1);

    // No worker, a 3 s deadline: exit 5, the state kept; the rerun with a worker resumes.
    let late = folder("late", 16.0, &|_| {});
    let (code, _, stderr) = run(late.clone(), vec!["--deadline-min", "0.05"]).await;
    assert_eq!(code, Some(5), "{stderr}");
    assert!(
        stderr.contains("deadline") && stderr.contains("run the command again"),
        "{stderr}"
    );
    assert!(
        std::fs::read_dir(&state).expect("state").count() > 0,
        "the state is kept"
    );
    let _good = work(&bin, &db.url, &blobs, &dir.path().join("good2.log"), &[]);
    let (code, stdout, stderr) = run(late, vec![]).await;
    assert_eq!(code, Some(0), "{stderr}");
    assert!(stdout.starts_with("trip "), "{stdout}");
}
