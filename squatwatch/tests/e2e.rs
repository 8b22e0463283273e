//! End to end: the real `squatwatch` binary as separate processes, on a real Postgres.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use db::queue::{self, JobState, NewJob};
use db::testing::TestDb;
use serde_json::json;

const BIN: &str = env!("CARGO_BIN_EXE_squatwatch");

/// Kills the child when the test ends, however it ends.
struct Proc(Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A temporary folder for `squatwatch --data-dir` (itself or its `data` subfolder).
/// When the postgres user cannot reach it, the embedded cluster lives outside it
/// (`db::embedded::CLUSTER_LOCATION_FILE` says where): dropping this also stops that
/// cluster, should a killed `up` have left it running, and removes it.
struct DataDir(tempfile::TempDir);

impl DataDir {
    fn new() -> Self {
        Self(tempfile::tempdir().expect("tmp"))
    }
    fn path(&self) -> &Path {
        self.0.path()
    }
}

impl Drop for DataDir {
    fn drop(&mut self) {
        for data in [self.path().to_path_buf(), self.path().join("data")] {
            let note = data.join("pg").join(db::embedded::CLUSTER_LOCATION_FILE);
            let Ok(location) = std::fs::read_to_string(note) else {
                continue;
            };
            let cluster = Path::new(location.trim());
            let pgdata = cluster.join("pgdata");
            if pgdata.join("postmaster.pid").exists()
                && let Ok(bin) = db::embedded::locate_binaries()
            {
                let _ = Command::new("runuser")
                    .args(["-u", "postgres", "--"])
                    .arg(bin.join("pg_ctl"))
                    .args(["stop", "-m", "immediate", "-D"])
                    .arg(&pgdata)
                    .output();
            }
            let _ = std::fs::remove_dir_all(cluster);
        }
    }
}

fn worker_process(url: &str, data_dir: &Path, extra: &[&str]) -> Proc {
    let child = Command::new(BIN)
        .arg("work")
        .arg("--data-dir")
        .arg(data_dir)
        .args([
            "--lease-s",
            "1.5",
            "--rescue-s",
            "0.3",
            "--poll-ms",
            "200",
            "--concurrency",
            "2",
        ])
        .args(extra)
        .env("DATABASE_URL", url)
        .env("SQUATWATCH_LOG", "warn")
        .stdin(Stdio::null())
        .spawn()
        .expect("spawn worker");
    Proc(child)
}

async fn wait_until<F, Fut>(what: &str, timeout: Duration, mut f: F)
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = bool>,
{
    let deadline = Instant::now() + timeout;
    while !f().await {
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_killed_mid_job_is_rescued_and_the_job_writes_its_results_once() {
    let t = TestDb::new().await.expect("db");
    let data = DataDir::new();
    let mut conn = t.pool.acquire().await.expect("conn");
    let id = queue::enqueue(
        &mut conn,
        &NewJob::new("sleep", json!({"ms": 2500, "effect": true})),
    )
    .await
    .expect("enqueue");

    let mut first = worker_process(&t.url, data.path(), &[]);
    let pool = t.pool.clone();
    wait_until(
        "the first worker to claim the job",
        Duration::from_secs(30),
        || {
            let pool = pool.clone();
            async move {
                let job = queue::get(&pool, id).await.expect("get").expect("job");
                job.state == JobState::Running
            }
        },
    )
    .await;
    let victim = queue::get(&t.pool, id).await.expect("get").expect("job");
    let victim_worker = victim.worker_id.clone().expect("worker id");
    assert!(
        victim_worker.contains(&format!("-{}-", first.0.id())),
        "{victim_worker}"
    );
    // SIGKILL: no chance to hand the lease back.
    first.0.kill().expect("kill");
    let _ = first.0.wait();

    let _second = worker_process(&t.url, data.path(), &[]);
    let pool = t.pool.clone();
    wait_until(
        "the rescued job to complete",
        Duration::from_secs(60),
        || {
            let pool = pool.clone();
            async move {
                let job = queue::get(&pool, id).await.expect("get").expect("job");
                job.state == JobState::Completed
            }
        },
    )
    .await;
    let job = queue::get(&t.pool, id).await.expect("get").expect("job");
    assert_eq!(job.attempt, 2, "re-run once after the rescue");
    assert_ne!(job.worker_id.as_deref(), Some(victim_worker.as_str()));
    let history = job.error_history();
    assert_eq!(history.len(), 1);
    assert!(
        history[0].error.contains("lease expired"),
        "{}",
        history[0].error
    );
    let effects = queue::diagnostic_effect_counts(&t.pool)
        .await
        .expect("effects");
    assert_eq!(effects, vec![(id, 1)], "results written exactly once");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_lets_a_worker_finish_its_running_job() {
    let t = TestDb::new().await.expect("db");
    let data = DataDir::new();
    let mut conn = t.pool.acquire().await.expect("conn");
    let id = queue::enqueue(
        &mut conn,
        &NewJob::new("sleep", json!({"ms": 1500, "effect": true})),
    )
    .await
    .expect("enqueue");
    let mut w = worker_process(&t.url, data.path(), &["--shutdown-grace-s", "20"]);
    let pool = t.pool.clone();
    wait_until("the job to start", Duration::from_secs(30), || {
        let pool = pool.clone();
        async move {
            queue::get(&pool, id)
                .await
                .expect("get")
                .expect("job")
                .state
                == JobState::Running
        }
    })
    .await;
    let pid = nix::unistd::Pid::from_raw(i32::try_from(w.0.id()).expect("pid"));
    nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM).expect("sigterm");
    let status = tokio::task::spawn_blocking(move || {
        let s = w.0.wait();
        (s, w)
    })
    .await
    .expect("join")
    .0
    .expect("wait");
    assert!(status.success(), "worker exit status {status}");
    let job = queue::get(&t.pool, id).await.expect("get").expect("job");
    assert_eq!((job.state, job.attempt), (JobState::Completed, 1));
}

/// A minimal HTTP/1.1 GET (the tests need no client library): status and body.
fn http_get(addr: &str, path: &str) -> std::io::Result<(u16, String)> {
    http(addr, "GET", path)
}

/// One request on a fresh connection: (status, body). tus requests carry
/// `Tus-Resumable`; for `HEAD` the body is the response's header block.
fn http(addr: &str, method: &str, path: &str) -> std::io::Result<(u16, String)> {
    http_with(addr, method, path, "", "")
}

/// A request with extra header lines (each ending in CRLF) and a body.
fn http_with(
    addr: &str,
    method: &str,
    path: &str,
    headers: &str,
    body: &str,
) -> std::io::Result<(u16, String)> {
    let mut s = TcpStream::connect(addr)?;
    s.set_read_timeout(Some(Duration::from_secs(10)))?;
    write!(
        s,
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nTus-Resumable: 1.0.0\r\nConnection: close\r\n{headers}Content-Length: {}\r\n\r\n{body}",
        body.len()
    )?;
    let mut bytes = Vec::new();
    s.read_to_end(&mut bytes)?;
    let split = bytes
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .unwrap_or(bytes.len());
    let head = String::from_utf8_lossy(&bytes[..split]).into_owned();
    let raw_body = bytes.get(split + 4..).unwrap_or(&[]);
    let status = head
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    let chunked = head
        .to_ascii_lowercase()
        .contains("transfer-encoding: chunked");
    // Binary bodies (PNG tiles) are returned lossily; tests check their magic bytes.
    let body = if chunked {
        String::from_utf8_lossy(&dechunk(raw_body)).into_owned()
    } else {
        String::from_utf8_lossy(raw_body).into_owned()
    };
    Ok((status, if method == "HEAD" { head } else { body }))
}

/// The payload of a chunked HTTP/1.1 body (RFC 9112 §7.1: hex size, CRLF, data, CRLF).
fn dechunk(mut body: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    while let Some(eol) = body.windows(2).position(|w| w == b"\r\n") {
        let size = String::from_utf8_lossy(&body[..eol]);
        let n = usize::from_str_radix(size.split(';').next().unwrap_or("").trim(), 16).unwrap_or(0);
        let rest = &body[eol + 2..];
        if n == 0 || rest.len() < n {
            break;
        }
        out.extend_from_slice(&rest[..n]);
        body = rest[n..].strip_prefix(b"\r\n").unwrap_or(&rest[n..]);
    }
    out
}

fn free_port() -> u16 {
    std::net::TcpListener::bind(("127.0.0.1", 0))
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("free port")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn up_starts_the_whole_system_on_its_embedded_defaults_and_stops_cleanly() {
    let data = DataDir::new();
    let addr = format!("127.0.0.1:{}", free_port());
    let child = up_command(
        data.path(),
        &addr,
        &["--workers", "2", "--no-demo", "--no-default-model"],
    )
    .stdout(Stdio::piped())
    .spawn()
    .expect("spawn up");
    let mut up = Proc(child);
    let a = addr.clone();
    wait_until("readyz", Duration::from_secs(120), || {
        let a = a.clone();
        async move { matches!(http_get(&a, "/readyz"), Ok((200, _))) }
    })
    .await;
    assert_eq!(http_get(&addr, "/livez").expect("livez").0, 200);
    let (status, doc) = http_get(&addr, "/api/openapi.json").expect("openapi");
    assert_eq!(status, 200);
    let doc: serde_json::Value = serde_json::from_str(&doc).expect("openapi is JSON");
    assert!(doc["paths"]["/api/v1/jobs/{id}"].is_object());
    assert_eq!(http_get(&addr, "/api/docs/").expect("docs").0, 200);

    // Worker *processes* run the queue: enqueue with the CLI, watch it complete via the API.
    let out = Command::new(BIN)
        .arg("enqueue")
        .arg("--data-dir")
        .arg(data.path())
        .args(["sleep", "--args", r#"{"ms": 50, "effect": true}"#])
        .env_remove("DATABASE_URL")
        .output()
        .expect("enqueue");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let id: i64 = String::from_utf8_lossy(&out.stdout)
        .trim()
        .parse()
        .expect("job id");
    let a = addr.clone();
    wait_until("the job to complete", Duration::from_secs(60), || {
        let a = a.clone();
        async move {
            http_get(&a, &format!("/api/v1/jobs/{id}"))
                .ok()
                .and_then(|(_, b)| serde_json::from_str::<serde_json::Value>(&b).ok())
                .is_some_and(|j| j["state"] == "completed")
        }
    })
    .await;
    let (status, body) = http_get(&addr, "/metrics").expect("metrics");
    assert_eq!(status, 200);
    assert!(
        body.contains("squatwatch_jobs{state=\"completed\"} 1"),
        "{body}"
    );

    // SIGTERM: server, workers and the embedded cluster all stop.
    let pid = nix::unistd::Pid::from_raw(i32::try_from(up.0.id()).expect("pid"));
    nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM).expect("sigterm");
    let status = tokio::task::spawn_blocking(move || {
        let s = up.0.wait();
        (s, up)
    })
    .await
    .expect("join")
    .0
    .expect("wait");
    assert!(status.success(), "up exit status {status}");
    assert!(TcpStream::connect(&addr).is_err(), "server still listening");
    // The cluster is in the data folder, or where its location note says.
    let cluster = std::fs::read_to_string(
        data.path()
            .join("pg")
            .join(db::embedded::CLUSTER_LOCATION_FILE),
    )
    .map_or_else(|_| data.path().join("pg"), |l| l.trim().into());
    assert!(
        cluster.join("pgdata/PG_VERSION").exists(),
        "no cluster at {}",
        cluster.display()
    );
    let pg_pid = cluster.join("pgdata/postmaster.pid");
    assert!(
        !pg_pid.exists(),
        "embedded PostgreSQL still running ({})",
        pg_pid.display()
    );
}

/// `squatwatch up` on `data` at `addr` with these arguments, on its embedded defaults,
/// quiet.
fn up_command(data: &Path, addr: &str, args: &[&str]) -> Command {
    let mut c = Command::new(BIN);
    c.arg("up")
        .arg("--data-dir")
        .arg(data)
        .args(["--bind", addr])
        .args(args)
        .env_remove("DATABASE_URL")
        .env("SQUATWATCH_LOG", "warn")
        .stdout(Stdio::null())
        .stdin(Stdio::null());
    c
}

fn start_up(data: &Path, addr: &str) -> Proc {
    Proc(
        up_command(data, addr, &["--workers", "2"])
            .spawn()
            .expect("spawn up"),
    )
}

async fn stop(up: Proc) {
    let pid = nix::unistd::Pid::from_raw(i32::try_from(up.0.id()).expect("pid"));
    nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM).expect("sigterm");
    let status = tokio::task::spawn_blocking(move || {
        let mut up = up;
        (up.0.wait(), up)
    })
    .await
    .expect("join")
    .0
    .expect("wait");
    assert!(status.success(), "up exit status {status}");
}

fn trips(addr: &str) -> Vec<serde_json::Value> {
    http_get(addr, "/api/v1/trips")
        .ok()
        .filter(|(s, _)| *s == 200)
        .and_then(|(_, b)| serde_json::from_str::<serde_json::Value>(&b).ok())
        .and_then(|v| v["trips"].as_array().cloned())
        .unwrap_or_default()
}

/// Truth: the demo campaign file (3 runs) and the trip API. One `up` on an empty data
/// folder ends with the three demo trips ingested — 6 channels, ground-truth defects,
/// tiles served; a second start reuses the cached bundles and creates no second copy.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn up_loads_the_demo_campaign_on_the_first_start_and_not_again() {
    let demo: serde_json::Value =
        serde_json::from_str(include_str!("../../docs/examples/demo-campaign.json"))
            .expect("demo JSON");
    let runs = demo["runs"].as_array().expect("runs").len();
    let len = |k: &str| demo[k].as_array().map_or(0, Vec::len) as u64;
    // defects.csv: every squat, each joint in both rails, every weld.
    let n_defects = len("squats")
        + demo["random_squats"]["count"].as_u64().unwrap_or(0)
        + 2 * len("joints")
        + len("welds");
    let data = DataDir::new();
    let addr = format!("127.0.0.1:{}", free_port());
    let started = Instant::now();
    let up = start_up(data.path(), &addr);
    let a = addr.clone();
    wait_until("the demo trips", Duration::from_secs(600), || {
        let a = a.clone();
        async move { trips(&a).len() >= runs }
    })
    .await;
    eprintln!(
        "demo campaign loaded {:.1} s after the start",
        started.elapsed().as_secs_f64()
    );
    let list = trips(&addr);
    assert_eq!(list.len(), runs);
    for t in &list {
        assert_eq!(t["n_channels"], 6, "{t}");
        assert_eq!(t["line"], "5510", "{t}");
        assert_eq!(t["n_defects"].as_u64(), Some(n_defects), "{t}");
        assert_eq!(t["n_warnings"], 0, "{t}");
    }
    let id = list[0]["id"].as_i64().expect("id");
    let (status, body) = http_get(&addr, &format!("/api/v1/trips/{id}")).expect("trip");
    assert_eq!(status, 200, "{body}");
    let (status, png) = http_get(
        &addr,
        &format!("/api/v1/trips/{id}/channels/0/tiles/0/0.png"),
    )
    .expect("tile");
    assert_eq!(status, 200);
    assert!(png.contains("PNG"), "not a PNG");
    // The uploader writes its marker once it has seen the last verdict.
    let demo_dir = data.path().join("demo");
    wait_until("the demo marker", Duration::from_secs(30), || {
        let d = demo_dir.clone();
        async move {
            std::fs::read_dir(&d).is_ok_and(|r| {
                r.filter_map(Result::ok)
                    .any(|e| e.path().join("loaded").is_file())
            })
        }
    })
    .await;
    // The default model (docs/examples/default-model.json) trains in the background,
    // activates itself, and every demo trip is processed with it.
    let started = Instant::now();
    let a = addr.clone();
    wait_until(
        "the default model active",
        Duration::from_secs(1200),
        || {
            let a = a.clone();
            async move {
                let v = get_json(&a, "/api/v1/models");
                let m = &v["models"][0];
                assert_ne!(m["state"], "failed", "{v}");
                m["state"] == "active"
            }
        },
    )
    .await;
    eprintln!(
        "default model active {:.1} s later",
        started.elapsed().as_secs_f64()
    );
    let models = get_json(&addr, "/api/v1/models")["models"].clone();
    assert_eq!(models.as_array().map(Vec::len), Some(1), "{models}");
    assert_eq!(models[0]["name"], "default");
    let model = models[0]["id"].clone();
    for t in trips(&addr) {
        let path = format!("/api/v1/trips/{}/detections", t["id"]);
        let a = addr.clone();
        wait_until("a demo trip processed", Duration::from_secs(300), || {
            let (a, path) = (a.clone(), path.clone());
            async move { get_json(&a, &path)["processing"]["state"] == "processed" }
        })
        .await;
        let v = get_json(&addr, &path);
        assert_eq!(v["processing"]["model_id"], model, "{v}");
    }
    stop(up).await;

    let up = start_up(data.path(), &addr);
    let a = addr.clone();
    wait_until("the server again", Duration::from_secs(120), || {
        let a = a.clone();
        async move { matches!(http_get(&a, "/readyz"), Ok((200, _))) }
    })
    .await;
    tokio::time::sleep(Duration::from_secs(3)).await;
    assert_eq!(trips(&addr).len(), runs, "a second start made new trips");
    let models = get_json(&addr, "/api/v1/models")["models"].clone();
    assert_eq!(
        models.as_array().map(Vec::len),
        Some(1),
        "a second default model: {models}"
    );
    stop(up).await;
}

/// The upload URL the CLI saved for `file` in its state folder, if any.
fn saved_upload(state: &Path, file: &str) -> Option<String> {
    let entry = std::fs::read_dir(state)
        .ok()?
        .filter_map(Result::ok)
        .find(|e| e.path().extension().is_some_and(|x| x == "json"))?;
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(entry.path()).ok()?).ok()?;
    v["uploads"][file][1].as_str().map(str::to_owned)
}

/// The bundle id the CLI's state file holds (an open bundle, once the WAVs are being
/// sent).
fn saved_bundle(state: &Path) -> Option<i64> {
    let entry = std::fs::read_dir(state)
        .ok()?
        .filter_map(Result::ok)
        .find(|e| e.path().extension().is_some_and(|x| x == "json"))?;
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(entry.path()).ok()?).ok()?;
    v["bundle_id"].as_i64()
}

/// The server's offset of an upload (tus `HEAD`); `None` once it is gone.
fn upload_offset(addr: &str, url: &str) -> Option<u64> {
    let path = url.split_once(addr).map_or(url, |(_, p)| p);
    let (status, head) = http(addr, "HEAD", path).ok()?;
    if status != 200 {
        return None;
    }
    head.lines()
        .find_map(|l| {
            l.to_ascii_lowercase()
                .strip_prefix("upload-offset:")
                .map(str::to_owned)
        })
        .and_then(|v| v.trim().parse().ok())
}

/// Truth: the bundle's content digest computed here by the `bundle` crate, and the
/// server's offsets. The depot CLI killed (SIGKILL) in the middle of the WAV resumes
/// on its next run from the server's offset of the same upload (that upload becomes
/// the trip's: it is cleaned up with the bundle) and seals the bundle it had opened,
/// whose ingest followed the upload; the trip holds exactly the local files.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_upload_cli_killed_mid_file_resumes_where_it_stopped() {
    let data = DataDir::new();
    let addr = format!("127.0.0.1:{}", free_port());
    // The switches by environment, as docker-compose sets them.
    let up = Proc(
        up_command(&data.path().join("data"), &addr, &["--workers", "1"])
            .env("SQUATWATCH_NO_DEMO", "true")
            .env("SQUATWATCH_NO_DEFAULT_MODEL", "true")
            .spawn()
            .expect("spawn up"),
    );
    let a = addr.clone();
    wait_until("the server", Duration::from_secs(120), || {
        let a = a.clone();
        async move { matches!(http_get(&a, "/readyz"), Ok((200, _))) }
    })
    .await;
    // 200 s of 6 channels at 20 kHz, float32: 96 MB, sent in 1 MiB chunks.
    let src = bundle::fixture::FixtureSpec {
        sample_rate_hz: 20_000,
        duration_s: 200.0,
        channels: 6,
        ..Default::default()
    }
    .build();
    let folder = data.path().join("bundle");
    std::fs::create_dir_all(&folder).expect("mkdir");
    for (name, bytes) in &src.files {
        std::fs::write(folder.join(name), bytes).expect("write");
    }
    let wav_len = src.files["aba.wav"].len() as u64;
    let state = data.path().join("state");
    let cli = || {
        let mut c = Command::new(BIN);
        c.arg("upload")
            .arg(&folder)
            .args(["--server", &format!("http://{addr}"), "--chunk-mb", "1"])
            .arg("--state-dir")
            .arg(&state)
            .stdin(Stdio::null())
            .stderr(Stdio::null());
        c
    };
    let mut first = Proc(cli().stdout(Stdio::null()).spawn().expect("upload"));
    let deadline = Instant::now() + Duration::from_secs(120);
    let (url, at_kill) = loop {
        assert!(Instant::now() < deadline, "the upload never got going");
        if let Some(url) = saved_upload(&state, "aba.wav")
            && let Some(o) = upload_offset(&addr, &url)
            && o >= 2 << 20
        {
            first.0.kill().expect("SIGKILL");
            let _ = first.0.wait();
            let at_kill = upload_offset(&addr, &url).unwrap_or(0);
            break (url, at_kill);
        }
        assert!(
            first.0.try_wait().expect("wait").is_none(),
            "the CLI ended before it could be killed"
        );
        std::thread::sleep(Duration::from_millis(2));
    };
    assert!(
        at_kill > 0 && at_kill < wav_len,
        "killed at {at_kill} of {wav_len}"
    );
    let opened = saved_bundle(&state).expect("the bundle was opened before the WAV");

    let mut again = cli();
    let out = tokio::task::spawn_blocking(move || again.output().expect("upload again"))
        .await
        .expect("join");
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(out.status.success(), "second run: {stdout}");
    let trip: i64 = stdout
        .trim()
        .strip_prefix("trip ")
        .and_then(|t| t.split_whitespace().next())
        .and_then(|t| t.parse().ok())
        .unwrap_or_else(|| panic!("no trip id in {stdout:?}"));
    let (status, body) = http_get(&addr, &format!("/api/v1/trips/{trip}")).expect("trip");
    assert_eq!(status, 200, "{body}");
    let v: serde_json::Value = serde_json::from_str(&body).expect("json");
    let want = bundle::validate_bundle(&mut src.clone(), |_, _| Ok(())).expect("valid");
    assert_eq!(v["digest"].as_str(), Some(want.digest.as_str()), "{v}");
    assert_eq!(trips(&addr).len(), 1);
    let (_, body) = http_get(&addr, &format!("/api/v1/bundles/{opened}")).expect("bundle");
    let b: serde_json::Value = serde_json::from_str(&body).expect("json");
    assert_eq!(
        (b["state"].as_str(), b["trip_id"].as_i64()),
        (Some("accepted"), Some(trip)),
        "{b}"
    );
    // The killed run's upload was continued, not replaced: it belongs to the bundle
    // and is removed with its other uploads once the verdict is in.
    let a = addr.clone();
    wait_until(
        "the continued upload's cleanup",
        Duration::from_secs(30),
        || {
            let (a, u) = (a.clone(), url.clone());
            async move { upload_offset(&a, &u).is_none() }
        },
    )
    .await;
    stop(up).await;
}

/// A small labelled campaign for the detection tests: three deep squats placed by hand,
/// random ones, a joint and welds, run twice (both directions, both orientations).
fn detection_campaign() -> serde_json::Value {
    json!({
        "format": "squatwatch-campaign/1", "name": "e2e-detect", "seed": 4242,
        "line": "7001", "start_km": 20.0, "length_m": 900,
        "contact": "hertz", "lateral_channels": false,
        "track_sections": [{"start_m": 0, "pad_stiffness_mn_per_m": 400, "sleeper_spacing_m": 0.6}],
        "geometry": {"start_lat_deg": 50.1, "start_lon_deg": 8.6, "heading_deg": 45},
        "squats": [
            {"id": "S1", "position_m": 150.0, "rail": "right", "depth_mm": 1.3, "length_mm": 50, "width_mm": 40},
            {"id": "S2", "position_m": 420.0, "rail": "left", "depth_mm": 1.2, "length_mm": 45, "width_mm": 35},
            {"id": "S3", "position_m": 700.0, "rail": "right", "depth_mm": 1.4, "length_mm": 55, "width_mm": 45}
        ],
        "random_squats": {"count": 10, "depth_mm": [0.3, 1.2], "length_mm": [20, 60], "min_spacing_m": 30},
        "joints": [{"id": "J1", "position_m": 560.0}],
        "welds": [
            {"id": "W1", "position_m": 300.0, "rail": "left", "height_mm": 0.2, "length_mm": 40},
            {"id": "W2", "position_m": 800.0, "rail": "right", "height_mm": 0.25, "length_mm": 50}
        ],
        "runs": [
            {"recorded_at": "2026-05-01T08:00:00Z", "travel": "increasing", "orientation": "forward", "cruise_speed_kmh": 80},
            {"recorded_at": "2026-05-02T08:00:00Z", "travel": "decreasing", "orientation": "reverse", "cruise_speed_kmh": 110}
        ]
    })
}

fn json_of(
    addr: &str,
    method: &str,
    path: &str,
    body: &serde_json::Value,
) -> (u16, serde_json::Value) {
    let text = body.to_string();
    let (status, out) = http_with(
        addr,
        method,
        path,
        "Content-Type: application/json\r\n",
        if body.is_null() { "" } else { &text },
    )
    .expect("request");
    (
        status,
        serde_json::from_str(&out).unwrap_or(serde_json::Value::String(out)),
    )
}

fn get_json(addr: &str, path: &str) -> serde_json::Value {
    json_of(addr, "GET", path, &serde_json::Value::Null).1
}

/// Truths: the campaign's ground truth (where its deep squats are), the API's own
/// contract (CSV rows = JSON detections, problem+json naming the field), and
/// determinism (the same model on the same trip gives the same detections). A campaign
/// is uploaded, trained on, processed and mapped end to end by real worker processes;
/// reprocessing keeps the old detections until the new ones replace them whole.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_campaign_is_uploaded_trained_on_processed_and_its_detections_served() {
    let data = DataDir::new();
    let addr = format!("127.0.0.1:{}", free_port());
    let up = Proc(
        up_command(
            &data.path().join("data"),
            &addr,
            &["--workers", "2", "--no-demo", "--no-default-model"],
        )
        .spawn()
        .expect("spawn up"),
    );
    let campaign = detection_campaign();
    let cfile = data.path().join("campaign.json");
    std::fs::write(&cfile, campaign.to_string()).expect("campaign");
    let bundles = data.path().join("bundles");
    let status = Command::new(BIN)
        .arg("synth")
        .arg(&cfile)
        .arg("--out")
        .arg(&bundles)
        .arg("--cache-dir")
        .arg(data.path().join("green"))
        .env("SQUATWATCH_LOG", "warn")
        .status()
        .expect("synth");
    assert!(status.success());
    let a = addr.clone();
    wait_until("readyz", Duration::from_secs(120), || {
        let a = a.clone();
        async move { http_get(&a, "/readyz").is_ok_and(|(s, _)| s == 200) }
    })
    .await;
    // Before any model: nothing requested, and processing on demand needs a model.
    let mut dirs: Vec<_> = std::fs::read_dir(&bundles)
        .expect("bundles")
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| p.is_dir())
        .collect();
    dirs.sort();
    assert_eq!(dirs.len(), 2);
    for d in &dirs {
        let st = Command::new(BIN)
            .arg("upload")
            .arg(d)
            .args(["--server", &format!("http://{addr}")])
            .arg("--state-dir")
            .arg(data.path().join("upload-state"))
            .env("SQUATWATCH_LOG", "warn")
            .status()
            .expect("upload");
        assert!(st.success(), "upload {}", d.display());
    }
    let list = trips(&addr);
    assert_eq!(list.len(), 2);
    let ids: Vec<i64> = list.iter().map(|t| t["id"].as_i64().expect("id")).collect();
    let t0 = ids[0];
    let v = get_json(&addr, &format!("/api/v1/trips/{t0}/detections"));
    assert_eq!(v["processing"]["state"], "not_requested", "{v}");
    let (s, v) = json_of(
        &addr,
        "POST",
        &format!("/api/v1/trips/{t0}/process"),
        &json!({}),
    );
    assert_eq!(s, 409, "{v}");

    // Bad datasets: 422 naming the field, nothing created.
    let bad = [
        (
            json!({"format": "squatwatch-dataset/1", "name": "x"}),
            "body.dataset.trips",
        ),
        (
            json!({"format": "squatwatch-dataset/1", "name": "x", "trips": [t0, 999_999]}),
            "body.dataset.trips[1]",
        ),
        (
            json!({"format": "squatwatch-dataset/1", "name": "x", "campaigns": [{"format": "squatwatch-campaign/1", "length_m": -5}]}),
            "body.dataset.campaigns[0]",
        ),
        (
            json!({"format": "squatwatch-dataset/2", "name": "x", "trips": [t0]}),
            "body.dataset.format",
        ),
    ];
    for (dataset, field) in bad {
        let (s, v) = json_of(
            &addr,
            "POST",
            "/api/v1/models",
            &json!({"dataset": dataset}),
        );
        assert_eq!(s, 422, "{v}");
        let named = v["errors"]
            .as_array()
            .is_some_and(|e| e.iter().any(|i| i["location"] == field));
        assert!(named, "{field} not named: {v}");
    }
    assert_eq!(get_json(&addr, "/api/v1/models")["models"], json!([]));
    let (s, v) = json_of(
        &addr,
        "POST",
        "/api/v1/models/77/activate",
        &serde_json::Value::Null,
    );
    assert_eq!(s, 404, "{v}");

    // Train on both trips.
    let (s, m) = json_of(
        &addr,
        "POST",
        "/api/v1/models",
        &json!({"dataset": {"format": "squatwatch-dataset/1", "name": "e2e", "trips": ids}}),
    );
    assert_eq!(s, 202, "{m}");
    let model = m["id"].as_i64().expect("model id");
    let (s, v) = json_of(
        &addr,
        "POST",
        &format!("/api/v1/models/{model}/activate"),
        &serde_json::Value::Null,
    );
    let state = get_json(&addr, &format!("/api/v1/models/{model}"))["state"].clone();
    if state == "training" {
        assert_eq!(s, 409, "activating a model in training: {v}");
    }
    let a = addr.clone();
    wait_until("the model trained", Duration::from_secs(600), || {
        let a = a.clone();
        async move {
            let st = get_json(&a, &format!("/api/v1/models/{model}"))["state"].clone();
            assert_ne!(st, "failed", "training failed");
            st == "ready" || st == "active"
        }
    })
    .await;
    let m = get_json(&addr, &format!("/api/v1/models/{model}"));
    assert!(
        m["provenance"]["patches_per_class"]["squat"].as_u64() > Some(0),
        "{m}"
    );
    assert!(m["report"]["threshold"].as_f64().is_some(), "{m}");
    eprintln!("model {model}: provenance {}", m["provenance"]);
    let (s, v) = json_of(
        &addr,
        "POST",
        &format!("/api/v1/models/{model}/activate"),
        &serde_json::Value::Null,
    );
    assert_eq!(s, 200, "{v}");
    assert_eq!(v["trips_queued"], 2, "{v}");
    let processed = |a: String, t: i64| async move {
        let v = get_json(&a, &format!("/api/v1/trips/{t}/detections"));
        assert_ne!(v["processing"]["state"], "failed", "{v}");
        v["processing"]["state"] == "processed"
    };
    for &t in &ids {
        wait_until("the trip processed", Duration::from_secs(300), || {
            processed(addr.clone(), t)
        })
        .await;
    }

    // Every deep squat placed by hand is found on its rail, on every trip.
    let start_km = campaign["start_km"].as_f64().expect("km");
    for &t in &ids {
        let v = get_json(&addr, &format!("/api/v1/trips/{t}/detections"));
        let dets = v["detections"].as_array().expect("detections");
        eprintln!(
            "trip {t}: {} detections, {}",
            dets.len(),
            v["processing"]["summary"]
        );
        for sq in campaign["squats"].as_array().expect("squats") {
            let km = start_km + sq["position_m"].as_f64().expect("pos") / 1000.0;
            let found = dets.iter().any(|d| {
                d["kind"] == "squat"
                    && d["rail"] == sq["rail"]
                    && (d["km"].as_f64().unwrap_or(0.0) - km).abs() <= 0.0005
                    && d["model_id"] == model
            });
            assert!(found, "trip {t}: squat {} not detected: {dets:?}", sq["id"]);
        }
        let (s, csv) = http_with(
            &addr,
            "GET",
            &format!("/api/v1/trips/{t}/detections"),
            "Accept: text/csv\r\n",
            "",
        )
        .expect("csv");
        assert_eq!(s, 200);
        let mut lines = csv.lines();
        assert_eq!(
            lines.next(),
            Some(
                "trip_id,channel,t_s,line,track,km,rail,kind,probability,peak_aba_m_per_s2,site_id"
            )
        );
        assert_eq!(lines.count(), dets.len());
    }

    // The squat map: each deep squat is one site of its rail, detected by both trips
    // (opposite directions and orientations), with a size estimate.
    let map = get_json(&addr, "/api/v1/lines/7001/sites");
    let site_list = map["sites"].as_array().expect("sites").clone();
    let mut s1_site = 0;
    for sq in campaign["squats"].as_array().expect("squats") {
        let km = start_km + sq["position_m"].as_f64().expect("pos") / 1000.0;
        let here: Vec<_> = site_list
            .iter()
            .filter(|s| {
                s["rail"] == sq["rail"] && (s["km"].as_f64().unwrap_or(0.0) - km).abs() <= 0.001
            })
            .collect();
        assert_eq!(here.len(), 1, "squat {}: sites {here:?}", sq["id"]);
        let s = here[0];
        assert_eq!(
            (
                s["kind"].as_str(),
                s["passes_over"].as_i64(),
                s["passes_detected"].as_i64()
            ),
            (Some("squat"), Some(2), Some(2)),
            "{s}"
        );
        assert!(s["depth_mm"].as_f64().is_some_and(|d| d > 0.0), "{s}");
        assert!(s["lat"].as_f64().is_some(), "{s}");
        if sq["id"] == "S1" {
            s1_site = s["id"].as_i64().expect("id");
        }
    }
    for t in &ids {
        let v = get_json(&addr, &format!("/api/v1/trips/{t}/detections"));
        for d in v["detections"].as_array().expect("detections") {
            assert!(
                d["site_id"].as_i64().is_some(),
                "a detection without its site: {d}"
            );
        }
    }
    let (s, csv) =
        http_with(&addr, "GET", "/api/v1/lines/7001/sites?format=csv", "", "").expect("csv");
    assert_eq!(s, 200);
    assert_eq!(csv.lines().count(), site_list.len() + 1);
    let geo = get_json(&addr, "/api/v1/lines/7001/sites?format=geojson");
    assert_eq!(
        geo["features"].as_array().map(Vec::len),
        Some(site_list.len()),
        "{geo}"
    );
    let section = get_json(
        &addr,
        "/api/v1/lines/7001/sites?from_km=20.1&to_km=20.5&kind=squat",
    );
    for s in section["sites"].as_array().expect("sites") {
        let km = s["km"].as_f64().expect("km");
        assert!((20.1..=20.5).contains(&km) && s["kind"] == "squat", "{s}");
    }
    for (path, status, field) in [
        (
            "/api/v1/lines/7001/sites?from_km=21&to_km=20",
            422,
            "query.from_km",
        ),
        ("/api/v1/lines/7001/sites?kind=crack", 422, "query.kind"),
        (
            "/api/v1/lines/7001/sites?since=yesterday",
            422,
            "query.since",
        ),
        ("/api/v1/lines/9999/sites", 404, ""),
    ] {
        let (s, v) = json_of(&addr, "GET", path, &serde_json::Value::Null);
        assert_eq!(s, status, "{path}: {v}");
        if !field.is_empty() {
            assert_eq!(v["errors"][0]["location"], field, "{v}");
        }
    }
    // The offline protocol on the first trip's CSV against its bundle's ground truth:
    // every deep squat was found above, so the severe ones' row counts all passages.
    let first = *ids.iter().min().expect("a trip");
    let (_, csv) = http_with(
        &addr,
        "GET",
        &format!("/api/v1/trips/{first}/detections?format=csv"),
        "",
        "",
    )
    .expect("csv");
    let csv_path = data.path().join("detections.csv");
    std::fs::write(&csv_path, csv).expect("write");
    let evaluate = |extra: &[&str]| {
        Command::new(BIN)
            .arg("evaluate")
            .arg("--detections")
            .arg(&csv_path)
            .arg("--truth")
            .arg(dirs[0].join("defects.csv"))
            .args(extra)
            .env("SQUATWATCH_LOG", "warn")
            .output()
            .expect("evaluate")
    };
    let out = evaluate(&[]);
    let report = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{report} {}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        report.contains("squat severe") && report.contains("false alarms"),
        "{report}"
    );
    let out = evaluate(&["--free-km", "20.5:20.1"]);
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("--free-km"),
        "names the option"
    );

    // Verdicts: bad ones refused; a rejection changes the next training set.
    let (s, v) = json_of(
        &addr,
        "PUT",
        "/api/v1/sites/999999/verdict",
        &json!({"verdict": "confirmed"}),
    );
    assert_eq!(s, 404, "{v}");
    let verdict_path = format!("/api/v1/sites/{s1_site}/verdict");
    let (s, v) = json_of(&addr, "PUT", &verdict_path, &json!({"verdict": "maybe"}));
    assert_eq!(
        (s, v["errors"][0]["location"].as_str()),
        (422, Some("body.verdict")),
        "{v}"
    );
    let (s, v) = json_of(
        &addr,
        "PUT",
        &verdict_path,
        &json!({"verdict": "rejected", "comment": "a weld repair"}),
    );
    assert_eq!((s, v["verdict"].as_str()), (200, Some("rejected")), "{v}");
    let detail = get_json(&addr, &format!("/api/v1/sites/{s1_site}"));
    assert_eq!(
        detail["passes"].as_array().map(Vec::len),
        Some(2),
        "{detail}"
    );
    let (s, m2) = json_of(
        &addr,
        "POST",
        "/api/v1/models",
        &json!({"dataset": {"format": "squatwatch-dataset/1", "name": "e2e-verdicts", "trips": ids}}),
    );
    assert_eq!(s, 202, "{m2}");
    let model2 = m2["id"].as_i64().expect("id");
    let a = addr.clone();
    wait_until("the second model trained", Duration::from_secs(600), || {
        let a = a.clone();
        async move {
            let st = get_json(&a, &format!("/api/v1/models/{model2}"))["state"].clone();
            assert_ne!(st, "failed");
            st == "ready"
        }
    })
    .await;
    let p2 = get_json(&addr, &format!("/api/v1/models/{model2}"))["provenance"].clone();
    let squats = |p: &serde_json::Value| p["patches_per_class"]["squat"].as_i64().unwrap_or(0);
    // S1 is on the right rail: two axles per trip passed it.
    assert_eq!(squats(&m["provenance"]) - squats(&p2), 4, "{p2}");
    for t in p2["trips"].as_array().expect("trips") {
        assert_eq!(t["verdicts"]["defects_rejected"], 1, "{t}");
    }

    // Reprocessing: the old detections stay until the new ones replace them whole.
    let before = get_json(&addr, &format!("/api/v1/trips/{t0}/detections"))["detections"].clone();
    let (s, v) = json_of(
        &addr,
        "POST",
        &format!("/api/v1/trips/{t0}/process"),
        &json!({"model_id": model}),
    );
    assert_eq!(s, 202, "{v}");
    let mid = get_json(&addr, &format!("/api/v1/trips/{t0}/detections"));
    if mid["processing"]["state"] != "processed" {
        assert_eq!(
            mid["detections"], before,
            "detections changed before the commit"
        );
    }
    wait_until("the trip reprocessed", Duration::from_secs(300), || {
        processed(addr.clone(), t0)
    })
    .await;
    let after = get_json(&addr, &format!("/api/v1/trips/{t0}/detections"))["detections"].clone();
    assert_eq!(after, before, "the same model on the same trip");
    stop(up).await;
}
