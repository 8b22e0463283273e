//! Open bundles (`docs/upload.md`): the ingest follows the uploads as they arrive, the
//! seal checks the client's digests, and a bundle whose uploads stall or whose seal
//! does not come is ingested whole once it is sealed.

use std::time::Duration;

use axum::body::Body;
use axum::http::{Request, StatusCode};
use bundle::MemorySource;
use bundle::fixture::FixtureSpec;
use serde_json::{Value, json};
use sha2::{Digest, Sha256};

use crate::support::App;

/// Long enough that each channel's samples reach the store in several writes before
/// the recording ends: 20 kHz, 4 channels, two segments (`duration_s` 20: 6.4 MB).
pub(crate) fn recording(duration_s: f64) -> (FixtureSpec, MemorySource) {
    let spec = FixtureSpec {
        sample_rate_hz: 20_000,
        duration_s,
        segments: 2,
        ..Default::default()
    };
    let src = spec.build();
    (spec, src)
}

/// A bundle file as uploaded: name, upload id, content.
pub(crate) struct File {
    pub name: String,
    pub id: String,
    pub data: Vec<u8>,
}

impl File {
    pub fn is_wav(&self) -> bool {
        self.name.ends_with(".wav")
    }
}

/// Creates an upload per file, without declared digests (as the depot CLI does), the
/// small files first.
async fn create_uploads(app: &App, src: &MemorySource) -> Vec<File> {
    let mut files = Vec::new();
    for (name, data) in &src.files {
        let path = app.create_upload(name, data.len(), None).await;
        files.push(File {
            name: name.clone(),
            id: path.rsplit('/').next().expect("id").to_owned(),
            data: data.clone(),
        });
    }
    files.sort_by_key(|f| (f.is_wav(), f.name.clone()));
    files
}

/// Sends bytes `[from, to)` of the file.
pub(crate) async fn send(app: &App, f: &File, from: usize, to: usize) {
    let r = app
        .patch(
            &format!("/api/v1/uploads/{}", f.id),
            from,
            Body::from(f.data[from..to].to_vec()),
        )
        .await;
    assert_eq!(r.status(), StatusCode::NO_CONTENT, "{} at {from}", f.name);
}

async fn send_whole(app: &App, f: &File) {
    send(app, f, 0, f.data.len()).await;
}

/// The files' SHA-256s by upload id, as a client computes them.
fn digests(files: &[File]) -> Value {
    files
        .iter()
        .map(|f| (f.id.clone(), json!(hex::encode(Sha256::digest(&f.data)))))
        .collect::<serde_json::Map<_, _>>()
        .into()
}

async fn open_bundle(app: &App, files: &[File], sha256: Value) -> (StatusCode, Value) {
    let ids: Vec<&str> = files.iter().map(|f| f.id.as_str()).collect();
    app.post_json(
        "/api/v1/bundles",
        &json!({ "uploads": ids, "sha256": sha256, "open": true }),
    )
    .await
}

/// Creates the uploads, sends the small files whole and opens the bundle, as the
/// depot CLI does: the files, the bundle id and its ingest job.
pub(crate) async fn opened(app: &App, src: &MemorySource) -> (Vec<File>, i64, i64) {
    let files = create_uploads(app, src).await;
    for f in files.iter().filter(|f| !f.is_wav()) {
        send_whole(app, f).await;
    }
    let (status, v) = open_bundle(app, &files, json!({})).await;
    assert_eq!(status, StatusCode::ACCEPTED, "{v}");
    assert_eq!(v["open"], true);
    let id = v["id"].as_i64().expect("bundle id");
    let job = v["job_id"].as_i64().expect("job id");
    (files, id, job)
}

async fn seal(app: &App, bundle: i64, sha256: Value) -> (StatusCode, Value) {
    app.post_json(
        &format!("/api/v1/bundles/{bundle}/seal"),
        &json!({ "sha256": sha256 }),
    )
    .await
}

/// Bytes under the bundle's recording prefix, unfinished writes' staging files included.
fn recording_bytes(app: &App, bundle: i64) -> u64 {
    let dir = app.dir.path().join(bundle::layout::prefix(bundle));
    std::fs::read_dir(dir)
        .map(|rd| {
            rd.flatten()
                .filter_map(|e| e.metadata().ok())
                .map(|m| m.len())
                .sum()
        })
        .unwrap_or(0)
}

pub(crate) async fn job_state(app: &App, job: i64) -> String {
    let (_, v) = app
        .json(
            Request::get(format!("/api/v1/jobs/{job}"))
                .body(Body::empty())
                .expect("request"),
        )
        .await;
    v["state"].as_str().unwrap_or("").to_owned()
}

/// Waits until `f` holds, at most `timeout`.
pub(crate) async fn eventually<F, Fut>(what: &str, timeout: Duration, mut f: F)
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = bool>,
{
    let t0 = std::time::Instant::now();
    while !f().await {
        assert!(t0.elapsed() < timeout, "{what}: not within {timeout:?}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// tus termination of an upload no bundle names.
async fn terminate(app: &App, path: &str) {
    let r = app
        .call(
            Request::delete(path)
                .header("tus-resumable", "1.0.0")
                .body(Body::empty())
                .expect("request"),
        )
        .await;
    assert_eq!(r.status(), StatusCode::NO_CONTENT);
}

async fn ingest_jobs(app: &App) -> i64 {
    sqlx::query_scalar("SELECT count(*) FROM job WHERE kind = 'ingest'")
        .fetch_one(&app.db.pool)
        .await
        .expect("count")
}

/// The accepted trip holds the fixture: every sample against the generator's closed
/// form, and the content digest against an in-process validation of the same files.
async fn assert_trip_is(app: &App, v: &Value, spec: &FixtureSpec, src: &MemorySource) {
    assert_eq!(v["state"], "accepted", "{v}");
    let truth = bundle::validate_bundle(&mut src.clone(), |_, _| Ok(())).expect("valid fixture");
    assert_eq!(v["digest"], truth.digest.as_str());
    let trip_id = v["trip_id"].as_i64().expect("trip id");
    let trip = db::trips::get_trip(&app.db.pool, trip_id)
        .await
        .expect("db")
        .expect("trip");
    assert_eq!(trip.n_frames as usize, spec.n_frames());
    let blobs = crate::support::blob_store(&app.dir);
    crate::support::stored_samples_are(&blobs, &trip.blob_prefix, spec).await;
}

/// The ingest starts when the bundle opens and converts the WAVs as they arrive: part
/// of the recording is in the store before the last byte is sent, and the one ingest
/// commits the trip after the seal.
#[tokio::test]
async fn an_open_bundle_is_converted_while_its_wavs_arrive() {
    let app = App::new().await;
    let (spec, src) = recording(20.0);
    let (files, id, _) = opened(&app, &src).await;
    let wavs: Vec<&File> = files.iter().filter(|f| f.is_wav()).collect();
    assert_eq!(wavs.len(), 2);
    for (k, f) in wavs.iter().enumerate() {
        let n = f.data.len();
        for piece in 0..10 {
            if k + 1 == wavs.len() && piece == 9 {
                eventually(
                    "samples stored before the last byte",
                    Duration::from_secs(30),
                    || async { recording_bytes(&app, id) > 0 },
                )
                .await;
                assert_eq!(app.bundle(id).await["state"], "validating");
            }
            send(&app, f, n * piece / 10, n * (piece + 1) / 10).await;
        }
    }
    let (status, v) = seal(&app, id, digests(&files)).await;
    assert_eq!(status, StatusCode::ACCEPTED, "{v}");
    assert_eq!(v["open"], false);
    let v = app.verdict(id).await;
    assert_trip_is(&app, &v, &spec, &src).await;
    assert_eq!(
        ingest_jobs(&app).await,
        1,
        "the ingest that followed committed"
    );
    app.stop().await;
}

/// The bundle's following ingest gave up: it waits, still open, for its seal, with
/// nothing kept.
async fn assert_waits_for_its_seal(app: &App, id: i64) {
    let b = app.bundle(id).await;
    assert_eq!(
        (
            b["state"].as_str(),
            b["job_id"].as_i64(),
            b["open"].as_bool()
        ),
        (Some("queued"), None, Some(true)),
        "{b}"
    );
    assert_eq!(
        recording_bytes(app, id),
        0,
        "nothing kept of the stopped ingest"
    );
}

/// Uploads that stall, or a seal that does not come after the last byte: the ingest
/// stops following and keeps nothing, the bundle waits for its seal, and the seal
/// queues an ingest that reads the uploads whole.
#[tokio::test]
async fn an_open_bundle_left_waiting_is_ingested_whole_after_its_seal() {
    let app = App::with_follow_stall(Duration::from_millis(300)).await;
    // Two bundles, different recordings: stalled mid-WAV, and complete but unsealed.
    for (duration_s, stop_at_half) in [(10.0, true), (11.0, false)] {
        let (spec, src) = recording(duration_s);
        let (files, id, first_job) = opened(&app, &src).await;
        let wav = files.iter().find(|f| f.is_wav()).expect("wav");
        let half = wav.data.len() / 2;
        send(&app, wav, 0, half).await;
        if !stop_at_half {
            send(&app, wav, half, wav.data.len()).await;
            for f in files.iter().filter(|f| f.is_wav()).skip(1) {
                send_whole(&app, f).await;
            }
        }
        eventually(
            "the following ingest gives up",
            Duration::from_secs(30),
            || async { job_state(&app, first_job).await == "completed" },
        )
        .await;
        assert_waits_for_its_seal(&app, id).await;
        if stop_at_half {
            send(&app, wav, half, wav.data.len()).await;
            for f in files.iter().filter(|f| f.is_wav()).skip(1) {
                send_whole(&app, f).await;
            }
        }
        let (status, v) = seal(&app, id, digests(&files)).await;
        assert_eq!(status, StatusCode::ACCEPTED, "{v}");
        let second_job = v["job_id"].as_i64().expect("a job queued by the seal");
        assert_ne!(second_job, first_job);
        let v = app.verdict(id).await;
        assert_trip_is(&app, &v, &spec, &src).await;
    }
    app.stop().await;
}

/// A client that trickles bytes (each within the stall time, too few per window) holds
/// the following ingest for one window only: it gives up, keeps nothing, and the seal
/// ingests the bundle whole.
#[tokio::test]
async fn an_open_bundle_trickled_below_the_minimum_rate_is_not_followed() {
    let app = App::with_follow(worker::ingest::FollowPolicy {
        stall: Duration::from_secs(20),
        rate_window: Duration::from_millis(600),
        min_rate_bytes_per_s: 1 << 20,
        deadline: Duration::from_secs(3600),
    })
    .await;
    let (spec, src) = recording(10.0);
    let (files, id, job) = opened(&app, &src).await;
    let wav = files.iter().find(|f| f.is_wav()).expect("wav");
    // 2 kB every 100 ms: 20 kB/s, each piece well within the stall time.
    let started = std::time::Instant::now();
    let mut at = 0;
    while job_state(&app, job).await != "completed" {
        assert!(
            started.elapsed() < Duration::from_secs(15),
            "the ingest still follows a trickle after {:?}",
            started.elapsed()
        );
        send(&app, wav, at, at + 2000).await;
        at += 2000;
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert_waits_for_its_seal(&app, id).await;
    send(&app, wav, at, wav.data.len()).await;
    for f in files.iter().filter(|f| f.is_wav()).skip(1) {
        send_whole(&app, f).await;
    }
    let (status, v) = seal(&app, id, digests(&files)).await;
    assert_eq!(status, StatusCode::ACCEPTED, "{v}");
    let v = app.verdict(id).await;
    assert_trip_is(&app, &v, &spec, &src).await;
    app.stop().await;
}

/// A client digest that differs from the bytes received rejects the bundle at its
/// seal with that file named, and nothing but the rejection is left: no trip, no
/// upload, no blob of the ingest that followed.
#[tokio::test]
async fn a_digest_mismatch_at_the_seal_rejects_the_bundle_and_leaves_only_the_rejection() {
    let app = App::with_follow_stall(Duration::from_secs(20)).await;
    let (_, src) = recording(10.0);
    let (files, id, job) = opened(&app, &src).await;
    for f in files.iter().filter(|f| f.is_wav()) {
        send_whole(&app, f).await;
    }
    let damaged = files.iter().rfind(|f| f.is_wav()).expect("wav");
    let mut claims = digests(&files);
    claims[damaged.id.as_str()] = json!(hex::encode(Sha256::digest(b"other bytes")));
    let (status, p) = seal(&app, id, claims).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{p}");
    let errors = p["errors"].as_array().expect("errors");
    assert_eq!(errors.len(), 1, "{p}");
    assert_eq!(errors[0]["location"], damaged.name.as_str());
    assert!(
        errors[0]["reason"]
            .as_str()
            .unwrap_or("")
            .starts_with("digest_mismatch"),
        "{p}"
    );
    let v = app.verdict(id).await;
    assert_eq!(v["state"], "rejected");
    assert_eq!(v["issues"][0]["reason"]["code"], "digest_mismatch");
    eventually(
        "the following ingest ends",
        Duration::from_secs(30),
        || async {
            matches!(
                job_state(&app, job).await.as_str(),
                "completed" | "cancelled"
            )
        },
    )
    .await;
    assert_eq!(db::trips::count_trips(&app.db.pool).await.expect("db"), 0);
    assert_eq!(
        app.blob_files(),
        Vec::<String>::new(),
        "job {}",
        job_state(&app, job).await
    );
    app.stop().await;
}

/// The seal is refused (409, the bundle stays open) until every byte is in; a sealed
/// bundle's uploads take no more bytes; sealing again answers the same bundle. Open
/// bundles are of separate files, with digests only for complete uploads.
#[tokio::test]
async fn a_bundle_seals_once_every_byte_is_in_and_then_takes_no_more() {
    let app = App::new().await;
    let (spec, src) = recording(10.0);
    let files = create_uploads(&app, &src).await;
    for f in files.iter().filter(|f| !f.is_wav()) {
        send_whole(&app, f).await;
    }
    let wav = files.iter().find(|f| f.is_wav()).expect("wav");
    let (status, p) = open_bundle(&app, &files, json!({ (wav.id.clone()): "00".repeat(32) })).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{p}");
    assert_eq!(p["errors"][0]["location"], format!("sha256.{}", wav.id));
    let tar = app.create_upload("bundle.tar", 1024, None).await;
    let tar_id = tar.rsplit('/').next().expect("id");
    let (status, p) = app
        .post_json(
            "/api/v1/bundles",
            &json!({ "uploads": [tar_id], "open": true }),
        )
        .await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{p}");
    assert_eq!(p["errors"][0]["location"], "open");
    terminate(&app, &tar).await;

    let (status, v) = open_bundle(&app, &files, json!({})).await;
    assert_eq!(status, StatusCode::ACCEPTED, "{v}");
    let id = v["id"].as_i64().expect("id");
    let half = wav.data.len() / 2;
    send(&app, wav, 0, half).await;
    let (status, p) = seal(&app, id, digests(&files)).await;
    assert_eq!(status, StatusCode::CONFLICT, "{p}");
    assert!(
        p["detail"].as_str().unwrap_or("").contains(&wav.name),
        "{p}"
    );
    assert_eq!(app.bundle(id).await["open"], true);
    send(&app, wav, half, wav.data.len()).await;
    for f in files.iter().filter(|f| f.is_wav()).skip(1) {
        send_whole(&app, f).await;
    }
    let (status, first) = seal(&app, id, digests(&files)).await;
    assert_eq!(status, StatusCode::ACCEPTED, "{first}");
    let (status, again) = seal(&app, id, digests(&files)).await;
    assert_eq!(status, StatusCode::ACCEPTED, "{again}");
    assert_eq!(
        (again["id"].as_i64(), again["open"].as_bool()),
        (Some(id), Some(false))
    );
    let r = app
        .patch(
            &format!("/api/v1/uploads/{}", wav.id),
            wav.data.len(),
            Body::from(vec![0u8]),
        )
        .await;
    assert_eq!(r.status(), StatusCode::LOCKED);
    let v = app.verdict(id).await;
    assert_trip_is(&app, &v, &spec, &src).await;
    app.stop().await;
}

/// An open bundle not sealed before one of its uploads expires can never be sealed:
/// the expiry sweep rejects it, naming the upload, and its ingest stops and keeps
/// nothing.
#[tokio::test]
async fn an_open_bundle_not_sealed_before_its_uploads_expire_is_rejected() {
    let app = App::with_follow_stall(Duration::from_secs(20)).await;
    let (_, src) = recording(10.0);
    let (files, id, job) = opened(&app, &src).await;
    let wav = files.iter().find(|f| f.is_wav()).expect("wav");
    send(&app, wav, 0, wav.data.len() / 3).await;
    // Time passes: the first WAV's upload expires (the clock is the database's).
    sqlx::query("UPDATE upload SET expires_at = now() - interval '1 second' WHERE id = $1::uuid")
        .bind(&wav.id)
        .execute(&app.db.pool)
        .await
        .expect("expire");
    // The sweep runs with every upload creation.
    let other = app.create_upload("position.csv", 10, None).await;
    terminate(&app, &other).await;
    let v = app.verdict(id).await;
    assert_eq!(v["state"], "rejected", "{v}");
    assert_eq!(v["issues"][0]["file"], wav.name.as_str());
    assert_eq!(v["issues"][0]["reason"]["code"], "not_sealed");
    eventually(
        "the following ingest ends",
        Duration::from_secs(30),
        || async {
            matches!(
                job_state(&app, job).await.as_str(),
                "completed" | "cancelled"
            )
        },
    )
    .await;
    assert_eq!(recording_bytes(&app, id), 0);
    app.stop().await;
}

/// The state file of a CLI run: the bundle id and each file's upload id.
fn cli_state(state: &std::path::Path) -> Option<(i64, Vec<uuid::Uuid>)> {
    let entry = std::fs::read_dir(state)
        .ok()?
        .flatten()
        .find(|e| e.path().extension().is_some_and(|x| x == "json"))?;
    let v: Value = serde_json::from_slice(&std::fs::read(entry.path()).ok()?).ok()?;
    let ids = v["uploads"]
        .as_object()?
        .values()
        .filter_map(|u| u[1].as_str()?.rsplit('/').next()?.parse().ok())
        .collect();
    Some((v["bundle_id"].as_i64()?, ids))
}

/// Expires the bundle's trip.json upload (complete, so only the bundle's deadline
/// moves), then creates an upload, which runs the sweep that rejects the bundle.
async fn expire_and_sweep(db: &db::testing::TestDb, port: u16, bundle_id: i64) {
    sqlx::query(
        "UPDATE upload SET expires_at = now() - interval '1 second'
          WHERE bundle_id = $1 AND role = 'trip'",
    )
    .bind(bundle_id)
    .execute(&db.pool)
    .await
    .expect("expire");
    let mut http = std::net::TcpStream::connect(("127.0.0.1", port)).expect("connect");
    std::io::Write::write_all(
        &mut http,
        format!(
            "POST /api/v1/uploads HTTP/1.1\r\nHost: x\r\nTus-Resumable: 1.0.0\r\nUpload-Length: 1\r\n\
             Upload-Metadata: filename dHJpcC5qc29u\r\nAuthorization: {}\r\nContent-Length: 0\r\n\
             Connection: close\r\n\r\n",
            crate::support::admin_bearer()
        )
        .as_bytes(),
    )
    .expect("request");
    let mut answer = String::new();
    std::io::Read::read_to_string(&mut http, &mut answer).expect("answer");
    assert!(answer.starts_with("HTTP/1.1 201"), "{answer}");
    let b = db::bundles::get(&db.pool, bundle_id)
        .await
        .expect("db")
        .expect("bundle");
    assert_eq!(b.state, db::bundles::BundleState::Rejected);
}

/// Waits until the running CLI has opened its bundle and sent 2 MiB of WAV; the bundle.
async fn opened_and_sending(
    db: &db::testing::TestDb,
    state: &std::path::Path,
    cli: &mut std::process::Child,
) -> i64 {
    let t0 = std::time::Instant::now();
    loop {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "the upload never got going"
        );
        if let Some((b, ids)) = cli_state(state) {
            let mut sent = 0;
            for id in &ids {
                if let Some(u) = db::uploads::get_upload(&db.pool, *id).await.expect("db")
                    && u.role == "wav"
                {
                    sent += u.offset;
                }
            }
            if sent >= 2 << 20 {
                return b;
            }
        }
        assert!(
            cli.try_wait().expect("wait").is_none(),
            "the CLI ended before the bundle could be decided under it"
        );
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
}

/// The depot CLI against the real `serve` binary, its open bundle rejected (an upload
/// expired) while it sends the WAVs, and while it was away (killed): it stops at the
/// locked upload, or at once on the rerun, instead of retrying; reports the rejection
/// (exit status 3) within a second; and forgets the bundle, so the next run starts
/// afresh.
#[tokio::test]
async fn the_cli_reports_an_open_bundle_decided_under_it() {
    let bin = crate::support::squatwatch();
    let db = crate::support::test_db().await;
    let dir = tempfile::tempdir().expect("tempdir");
    let (_server, port) = crate::support::serve(&bin, &db.url, dir.path());
    // 300 s: 96 MB of WAV, long enough to be caught mid-way.
    let (_, src) = recording(300.0);
    let folder = dir.path().join("bundle");
    std::fs::create_dir_all(&folder).expect("mkdir");
    for (name, bytes) in &src.files {
        std::fs::write(folder.join(name), bytes).expect("write");
    }
    let state = dir.path().join("state");
    let cli = || {
        let mut c = std::process::Command::new(&bin);
        c.env("SQUATWATCH_TOKEN", crate::support::ADMIN)
            .arg("upload")
            .arg(&folder)
            .args([
                "--server",
                &format!("http://127.0.0.1:{port}"),
                "--chunk-mb",
                "1",
            ])
            .arg("--state-dir")
            .arg(&state)
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::null());
        c
    };
    let spawn = || {
        cli()
            .stderr(std::process::Stdio::piped())
            .spawn()
            .expect("upload")
    };
    // It exits with the rejection within a second (its first retry would wait 2 s),
    // and without its state file.
    let reports_rejection =
        async |cli: std::process::Child, since: std::time::Instant, bundle_id: i64| {
            let out = tokio::task::spawn_blocking(move || cli.wait_with_output().expect("wait"))
                .await
                .expect("join");
            assert!(
                since.elapsed() < Duration::from_secs(1),
                "{:?}",
                since.elapsed()
            );
            let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
            assert_eq!(out.status.code(), Some(3), "{stderr}");
            assert!(
                stderr.contains(&format!("bundle {bundle_id} rejected"))
                    && stderr.contains("not_sealed"),
                "{stderr}"
            );
            assert!(cli_state(&state).is_none(), "the state file is removed");
        };

    // During the run: the next PATCH is refused (423), and the CLI reports the verdict.
    let mut running = spawn();
    let first = opened_and_sending(&db, &state, &mut running).await;
    expire_and_sweep(&db, port, first).await;
    reports_rejection(running, std::time::Instant::now(), first).await;

    // While away: killed mid-WAV, the bundle decided, then run again.
    let mut killed = spawn();
    let second = opened_and_sending(&db, &state, &mut killed).await;
    assert_ne!(second, first);
    let _ = killed.kill();
    let _ = killed.wait();
    expire_and_sweep(&db, port, second).await;
    reports_rejection(spawn(), std::time::Instant::now(), second).await;
}
