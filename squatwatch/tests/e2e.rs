//! End to end: the real `squatwatch` binary as separate processes, on a real Postgres.

mod common;

use std::net::TcpStream;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::*;
use db::queue::{self, JobState, NewJob};
use db::testing::TestDb;
use serde_json::json;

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

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn up_starts_the_whole_system_on_its_embedded_defaults_and_stops_cleanly() {
    let data = DataDir::new();
    let addr = format!("127.0.0.1:{}", free_port());
    let mut child = up_command(
        data.path(),
        &addr,
        &["--workers", "2", "--no-demo", "--no-default-model"],
    )
    .stdout(Stdio::piped())
    .spawn()
    .expect("spawn up");
    // Standard output: the URL, then the admin token made on this first start.
    let stdout = child.stdout.take().expect("stdout");
    let printed = std::thread::spawn(move || {
        use std::io::BufRead;
        std::io::BufReader::new(stdout)
            .lines()
            .map_while(Result::ok)
            .take(3)
            .collect::<Vec<_>>()
    });
    let mut up = Proc(child);
    let a = addr.clone();
    wait_until("readyz", Duration::from_secs(120), || {
        let a = a.clone();
        async move { matches!(http_get(&a, "/readyz"), Ok((200, _))) }
    })
    .await;
    // Before a token is used: the API wants one.
    assert_eq!(http_get(&addr, "/api/v1/trips").expect("trips").0, 401);
    let printed = printed.join().expect("stdout lines");
    assert!(
        printed[0].contains(&format!("http://{addr}")),
        "{printed:?}"
    );
    assert!(printed[1].contains("admin token"), "{printed:?}");
    let shown = printed[2].trim();
    assert!(shown.starts_with("swt_"), "{printed:?}");
    let kept = use_admin_token_of(data.path()).await;
    assert_eq!(kept, shown, "the printed token is the one kept");
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(data.path().join("admin-token"))
            .expect("token file")
            .permissions()
            .mode();
        assert_eq!(mode & 0o777, 0o600, "the token file is the owner's alone");
    }
    let (status, body) = http_get(&addr, "/api/v1/tokens").expect("tokens");
    assert_eq!(status, 200, "the printed token is an admin's: {body}");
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
    use_admin_token_of(data.path()).await;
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
    use_admin_token_of(&data.path().join("data")).await;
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
        // No token given: the CLI finds `data/admin-token`, which `up` made.
        c.current_dir(data.path())
            .env_remove("SQUATWATCH_TOKEN")
            .env_remove("SQUATWATCH_TOKEN_FILE")
            .arg("upload")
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
