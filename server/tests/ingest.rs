//! The HTTP API end to end (in-process router), a real Postgres and a real worker: tus
//! uploads, bundle verdicts, tiles and traces of trip ingest, and WERAN simulations.

mod support {
    use std::io::{Read, Write};
    use std::net::TcpStream;
    use std::time::Duration;

    use axum::Router;
    use axum::body::Body;
    use axum::http::{Request, Response, StatusCode};
    use base64::Engine;
    use base64::engine::general_purpose::STANDARD as B64;
    use bundle::MemorySource;
    use http_body_util::BodyExt;
    use serde_json::Value;
    use sha2::{Digest, Sha256};
    use tower::ServiceExt;

    /// The secret of the admin token of every [`test_db`].
    pub const ADMIN: &str = "swt_test-admin";

    pub fn admin_bearer() -> String {
        format!("Bearer {ADMIN}")
    }

    /// A fresh test database holding the [`ADMIN`] token.
    pub async fn test_db() -> db::testing::TestDb {
        let db = db::testing::TestDb::new().await.expect("test database");
        add_admin(&db.pool).await;
        db
    }

    /// Stores the [`ADMIN`] token.
    pub async fn add_admin(pool: &db::PgPool) {
        db::tokens::create(
            pool,
            &db::tokens::NewToken {
                label: "test admin",
                role: db::tokens::Role::Admin,
                secret_sha256: server::auth::secret_sha256(ADMIN),
                created_by: "test",
                expires_at: None,
            },
        )
        .await
        .expect("admin token");
    }

    pub struct App {
        pub db: db::testing::TestDb,
        pub dir: tempfile::TempDir,
        pub router: Router,
        worker: Option<worker::Worker>,
    }

    impl App {
        pub async fn new() -> Self {
            let mut app = Self::without_worker().await;
            app.start_worker().await;
            app
        }

        /// The server alone; the jobs wait for [`App::start_worker`] or another process.
        pub async fn without_worker() -> Self {
            let db = test_db().await;
            let dir = tempfile::tempdir().expect("tempdir");
            let blobs = blob_store(&dir);
            Self::on(db, dir, blobs)
        }

        /// The server alone on this database (made by [`test_db`], so it holds the
        /// [`ADMIN`] token) and blob store (`dir` holds a local one).
        pub fn on(db: db::testing::TestDb, dir: tempfile::TempDir, blobs: blob::BlobStore) -> Self {
            let mut state = server::AppState::new(db.pool.clone(), blobs);
            // These tests split small files into PATCHes of a few bytes to exercise
            // resumption; the minimum PATCH size has its own test in the server's.
            state.limits.min_patch_bytes = 0;
            let router = server::router(state);
            App {
                db,
                dir,
                router,
                worker: None,
            }
        }

        /// An in-process worker on the app's database and blob folder.
        pub async fn start_worker(&mut self) {
            let lease = worker::WorkerConfig::default().lease;
            self.start_worker_with(worker::Registry::standard(), lease)
                .await;
        }

        /// The server and a worker whose ingest gives up following an open bundle
        /// after `stall` without a new byte, on a 3 s lease (a cancellation reaches a
        /// running job within a second).
        pub async fn with_follow_stall(stall: Duration) -> Self {
            Self::with_follow(worker::ingest::FollowPolicy {
                stall,
                ..Default::default()
            })
            .await
        }

        /// The server and a worker whose ingest follows open bundles by `policy`.
        pub async fn with_follow(policy: worker::ingest::FollowPolicy) -> Self {
            let mut app = Self::without_worker().await;
            let mut registry = worker::Registry::standard();
            registry.register(
                worker::ingest::INGEST_KIND,
                worker::ingest::Ingest { follow: policy },
            );
            app.start_worker_with(registry, Duration::from_secs(3))
                .await;
            app
        }

        pub async fn start_worker_with(&mut self, registry: worker::Registry, lease: Duration) {
            let config = worker::WorkerConfig {
                lease,
                ..Self::worker_config()
            };
            self.start_worker_on(registry, Some(blob_store(&self.dir)), config)
                .await;
        }

        /// The tests' worker settings: quick polls and rescues, two jobs at once.
        pub fn worker_config() -> worker::WorkerConfig {
            worker::WorkerConfig {
                poll_interval: Duration::from_millis(50),
                rescue_interval: Duration::from_millis(200),
                concurrency: 2,
                ..Default::default()
            }
        }

        /// A worker with these settings and this blob store (or none).
        pub async fn start_worker_on(
            &mut self,
            registry: worker::Registry,
            blobs: Option<blob::BlobStore>,
            config: worker::WorkerConfig,
        ) {
            let worker = worker::Worker::start(self.db.pool.clone(), blobs, registry, config)
                .await
                .expect("worker");
            self.worker = Some(worker);
        }

        pub async fn stop(mut self) {
            if let Some(w) = self.worker.take() {
                w.shutdown().await;
            }
        }

        /// A request as a client holding [`ADMIN`] sends it: with the admin's bearer
        /// token unless it carries credentials of its own.
        pub async fn call(&self, mut req: Request<Body>) -> Response<Body> {
            let h = req.headers_mut();
            if !h.contains_key("authorization") && !h.contains_key("cookie") {
                h.insert("authorization", admin_bearer().parse().expect("header"));
            }
            self.router.clone().oneshot(req).await.expect("infallible")
        }

        pub async fn json(&self, req: Request<Body>) -> (StatusCode, Value) {
            let r = self.call(req).await;
            let status = r.status();
            let bytes = r.into_body().collect().await.expect("body").to_bytes();
            (
                status,
                serde_json::from_slice(&bytes).unwrap_or(Value::Null),
            )
        }

        /// tus creation; returns the upload path.
        pub async fn create_upload(&self, name: &str, len: usize, sha: Option<&[u8]>) -> String {
            let mut meta = format!("filename {}", B64.encode(name));
            if let Some(d) = sha {
                meta.push_str(&format!(",sha256 {}", B64.encode(hex::encode(d))));
            }
            let r = self
                .call(
                    Request::post("/api/v1/uploads")
                        .header("tus-resumable", "1.0.0")
                        .header("upload-length", len.to_string())
                        .header("upload-metadata", meta)
                        .body(Body::empty())
                        .expect("request"),
                )
                .await;
            assert_eq!(r.status(), StatusCode::CREATED, "creating {name}");
            r.headers()["location"].to_str().expect("ascii").to_owned()
        }

        pub async fn patch(&self, path: &str, offset: usize, body: Body) -> Response<Body> {
            self.call(
                Request::patch(path)
                    .header("tus-resumable", "1.0.0")
                    .header("upload-offset", offset.to_string())
                    .header("content-type", "application/offset+octet-stream")
                    .body(body)
                    .expect("request"),
            )
            .await
        }

        pub async fn head_offset(&self, path: &str) -> usize {
            let r = self
                .call(
                    Request::head(path)
                        .header("tus-resumable", "1.0.0")
                        .body(Body::empty())
                        .expect("request"),
                )
                .await;
            assert_eq!(r.status(), StatusCode::OK);
            r.headers()["upload-offset"]
                .to_str()
                .expect("ascii")
                .parse()
                .expect("number")
        }

        /// Uploads one file whole, with its SHA-256 in the metadata.
        pub async fn upload(&self, name: &str, data: &[u8]) -> String {
            let sha = Sha256::digest(data);
            let path = self.create_upload(name, data.len(), Some(&sha)).await;
            if !data.is_empty() {
                let r = self.patch(&path, 0, Body::from(data.to_vec())).await;
                assert_eq!(r.status(), StatusCode::NO_CONTENT, "patching {name}");
            }
            path.rsplit('/').next().expect("id").to_owned()
        }

        /// Uploads every file of `src` and creates the bundle; returns its id.
        pub async fn submit(&self, src: &MemorySource) -> i64 {
            let mut ids = Vec::new();
            for (name, data) in &src.files {
                ids.push(self.upload(name, data).await);
            }
            self.create_bundle(&ids).await
        }

        pub async fn submit_tar(&self, tar: &[u8]) -> i64 {
            let id = self.upload("bundle.tar", tar).await;
            self.create_bundle(&[id]).await
        }

        pub async fn create_bundle(&self, ids: &[String]) -> i64 {
            self.create_bundle_view(ids).await["id"]
                .as_i64()
                .expect("bundle id")
        }

        /// `POST /api/v1/bundles`, which must answer 202; returns the bundle view.
        pub async fn create_bundle_view(&self, ids: &[String]) -> Value {
            let (status, v) = self
                .json(
                    Request::post("/api/v1/bundles")
                        .header("content-type", "application/json")
                        .body(Body::from(
                            serde_json::json!({ "uploads": ids }).to_string(),
                        ))
                        .expect("request"),
                )
                .await;
            assert_eq!(status, StatusCode::ACCEPTED, "{v}");
            v
        }

        /// `POST` of a JSON body; the status and the answer.
        pub async fn post_json(&self, uri: &str, body: &Value) -> (StatusCode, Value) {
            self.json(
                Request::post(uri)
                    .header("content-type", "application/json")
                    .body(Body::from(body.to_string()))
                    .expect("request"),
            )
            .await
        }

        /// The bundle as `GET /api/v1/bundles/{id}` shows it.
        pub async fn bundle(&self, id: i64) -> Value {
            let (status, v) = self
                .json(
                    Request::get(format!("/api/v1/bundles/{id}"))
                        .body(Body::empty())
                        .expect("request"),
                )
                .await;
            assert_eq!(status, StatusCode::OK, "{v}");
            v
        }

        /// Polls the bundle until its verdict and the cleanup of its uploads.
        pub async fn verdict(&self, id: i64) -> Value {
            for _ in 0..600 {
                let (_, v) = self
                    .json(
                        Request::get(format!("/api/v1/bundles/{id}"))
                            .body(Body::empty())
                            .expect("request"),
                    )
                    .await;
                let state = v["state"].as_str().unwrap_or("");
                if matches!(state, "accepted" | "rejected" | "duplicate" | "failed") {
                    // Wait for ingest_cleanup to remove the uploads.
                    for _ in 0..400 {
                        if db::uploads::count_uploads(&self.db.pool)
                            .await
                            .expect("count")
                            == 0
                        {
                            return v;
                        }
                        tokio::time::sleep(Duration::from_millis(25)).await;
                    }
                    panic!("uploads of bundle {id} were not cleaned up");
                }
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            panic!("bundle {id} got no verdict");
        }

        /// The one trip with the accepted bundle's content digest (the bundle as `GET`
        /// shows it): a bundle is accepted once.
        pub async fn only_trip(&self, v: &Value) -> i64 {
            let trips: Vec<i64> = sqlx::query_scalar("SELECT id FROM trip WHERE digest = $1")
                .bind(v["digest"].as_str().expect("digest"))
                .fetch_all(&self.db.pool)
                .await
                .expect("trips");
            assert_eq!(trips, [v["trip_id"].as_i64().expect("trip id")], "{v}");
            trips[0]
        }

        /// Files left in the blob store (any key).
        pub fn blob_files(&self) -> Vec<String> {
            fn walk(dir: &std::path::Path, out: &mut Vec<String>) {
                if let Ok(rd) = std::fs::read_dir(dir) {
                    for e in rd.flatten() {
                        let p = e.path();
                        if p.is_dir() {
                            walk(&p, out);
                        } else {
                            out.push(p.display().to_string());
                        }
                    }
                }
            }
            let mut v = Vec::new();
            walk(self.dir.path(), &mut v);
            v
        }

        pub async fn get(&self, uri: &str, etag: Option<&str>) -> Response<Body> {
            let mut b = Request::get(uri);
            if let Some(e) = etag {
                b = b.header("if-none-match", e);
            }
            self.call(b.body(Body::empty()).expect("request")).await
        }
    }

    pub fn blob_store(dir: &tempfile::TempDir) -> blob::BlobStore {
        blob::BlobStore::open(&blob::BlobConfig::Local {
            root: dir.path().to_path_buf(),
            direct_io: true,
        })
        .expect("blob store")
    }

    /// The `squatwatch` binary of this test's profile, built first. It is built by the
    /// same invocation that `cargo nextest run --workspace` makes, so that the features
    /// unify as they did for this test and nothing is compiled a second time (a
    /// `cargo build -p squatwatch` would rebuild sqlx, reqwest and the rest with
    /// another feature set: twice the disk, which a CI machine may not have).
    pub fn squatwatch() -> std::path::PathBuf {
        // Without the package variables cargo set for this test: build scripts that read
        // them (ring's) would otherwise run again and rebuild their dependents.
        let mut cargo = std::process::Command::new(env!("CARGO"));
        for (k, _) in std::env::vars() {
            if k.starts_with("CARGO_PKG_") || k == "CARGO_MANIFEST_DIR" || k == "CARGO_CRATE_NAME" {
                cargo.env_remove(k);
            }
        }
        let status = cargo
            .args(["test", "--workspace", "--no-run", "--quiet"])
            .status()
            .expect("cargo test --no-run");
        assert!(status.success());
        let exe = std::env::current_exe().expect("test exe");
        // target/<profile>/deps/ingest-… → target/<profile>/squatwatch
        exe.parent()
            .and_then(|p| p.parent())
            .map(|p| p.join("squatwatch"))
            .expect("target dir")
    }

    /// `squatwatch serve` on the test's database, with its blobs under `dir/blobs` and
    /// its log in `dir/serve.log`, once it listens; its port.
    pub fn serve(bin: &std::path::Path, db_url: &str, dir: &std::path::Path) -> (Kill, u16) {
        // A port the system has just handed out, not one derived from the pid: that
        // range overlaps the ephemeral ports other tests' connections use.
        let port = std::net::TcpListener::bind(("127.0.0.1", 0))
            .and_then(|l| l.local_addr())
            .map(|a| a.port())
            .expect("free port");
        let log_path = dir.join("serve.log");
        let mut server = Kill(
            std::process::Command::new(bin)
                .arg("serve")
                .arg("--database-url")
                .arg(db_url)
                .arg("--blob-dir")
                .arg(dir.join("blobs"))
                .arg("--data-dir")
                .arg(dir)
                .arg("--bind")
                .arg(format!("127.0.0.1:{port}"))
                .stdout(std::process::Stdio::null())
                .stderr(std::fs::File::create(&log_path).expect("serve log"))
                .spawn()
                .expect("serve"),
        );
        let start = std::time::Instant::now();
        while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
            let log = || std::fs::read_to_string(&log_path).unwrap_or_default();
            if let Ok(Some(status)) = server.0.try_wait() {
                panic!("server exited ({status}) before listening:\n{}", log());
            }
            assert!(
                start.elapsed() < Duration::from_secs(60),
                "server did not listen within 60 s:\n{}",
                log()
            );
            std::thread::sleep(Duration::from_millis(100));
        }
        (server, port)
    }

    /// Truth: the fixture's closed-form samples × scale, against every stored sample of
    /// the recording under `prefix` (f32 storage: relative error ≤ 2^-24 of |v| ≤ 0.5).
    /// Returns the channels read.
    pub async fn stored_samples_are(
        blobs: &blob::BlobStore,
        prefix: &str,
        spec: &bundle::fixture::FixtureSpec,
    ) -> Vec<Vec<f32>> {
        let mut channels = Vec::new();
        for ch in 0..spec.channels {
            let raw = blobs
                .get(&format!("{prefix}/ch{ch}.f32"))
                .await
                .expect("sample blob");
            let x = bundle::store::read_samples(&raw, 0, spec.n_frames() as u64).expect("decode");
            for (i, &v) in x.iter().enumerate() {
                let want = spec.wav_value(ch, i) * spec.scale();
                assert!(
                    (f64::from(v) - want).abs() < 1e-7,
                    "ch{ch}[{i}]: {v} vs {want}"
                );
            }
            channels.push(x);
        }
        channels
    }

    /// One HTTP/1.1 request with a streamed body from `body(offset, buf)`; returns the
    /// status and response headers.
    pub fn request(
        port: u16,
        head: &str,
        len: u64,
        mut body: impl FnMut(u64, &mut [u8]),
    ) -> (u16, String) {
        let mut s = TcpStream::connect(("127.0.0.1", port)).expect("connect");
        let auth = if head.to_ascii_lowercase().contains("\r\nauthorization:") {
            String::new()
        } else {
            format!("Authorization: {}\r\n", admin_bearer())
        };
        write!(
            s,
            "{head}{auth}Content-Length: {len}\r\nConnection: close\r\n\r\n"
        )
        .expect("head");
        let mut buf = vec![0u8; 1 << 20];
        let mut at = 0u64;
        while at < len {
            let n = (len - at).min(buf.len() as u64) as usize;
            body(at, &mut buf[..n]);
            s.write_all(&buf[..n]).expect("body");
            at += n as u64;
        }
        let mut resp = String::new();
        s.read_to_string(&mut resp).expect("response");
        (status_of(&resp), resp)
    }

    /// The `location` of every entry of a problem's `errors`.
    pub fn error_locations(problem: &Value) -> Vec<&str> {
        problem["errors"]
            .as_array()
            .expect("errors")
            .iter()
            .filter_map(|e| e["location"].as_str())
            .collect()
    }

    /// The status code of a raw HTTP/1.1 response (0 if there is none).
    fn status_of(resp: &str) -> u16 {
        resp.split_whitespace()
            .nth(1)
            .and_then(|c| c.parse().ok())
            .unwrap_or(0)
    }

    /// A response header's value.
    pub fn header<'a>(resp: &'a str, name: &str) -> Option<&'a str> {
        resp.lines()
            .find(|l| l.to_ascii_lowercase().starts_with(&format!("{name}:")))
            .map(|l| l[name.len() + 1..].trim())
    }

    /// tus creation of an upload of `len` bytes named `name`; its path.
    pub fn create_upload(port: u16, name: &str, len: u64) -> String {
        let meta = format!("filename {}", B64.encode(name));
        let (st, resp) = request(
            port,
            &format!(
                "POST /api/v1/uploads HTTP/1.1\r\nHost: x\r\nTus-Resumable: 1.0.0\r\n\
                 Upload-Length: {len}\r\nUpload-Metadata: {meta}\r\n"
            ),
            0,
            |_, _| {},
        );
        assert_eq!(st, 201, "{resp}");
        header(&resp, "location").expect("location").to_owned()
    }

    /// A PATCH of `body` at `offset` sent as curl sends a large body: with `Expect:
    /// 100-continue`, the body only once the server asks for it, so a PATCH refused
    /// before its body is read is answered without a reset connection. The status and
    /// the response.
    pub fn patch_expecting(port: u16, path: &str, offset: u64, body: &[u8]) -> (u16, String) {
        let mut s = TcpStream::connect(("127.0.0.1", port)).expect("connect");
        write!(
            s,
            "PATCH {path} HTTP/1.1\r\nHost: x\r\nTus-Resumable: 1.0.0\r\nUpload-Offset: {offset}\r\n\
             Authorization: {}\r\n\
             Content-Type: application/offset+octet-stream\r\nContent-Length: {}\r\n\
             Expect: 100-continue\r\nConnection: close\r\n\r\n",
            admin_bearer(),
            body.len()
        )
        .expect("head");
        let mut first = Vec::new();
        let mut byte = [0u8; 1];
        while !first.ends_with(b"\r\n\r\n") {
            if s.read(&mut byte).expect("response") == 0 {
                break;
            }
            first.push(byte[0]);
        }
        let mut resp = String::from_utf8_lossy(&first).into_owned();
        if resp.starts_with("HTTP/1.1 100") {
            s.write_all(body).expect("body");
            resp.clear();
        }
        let mut rest = String::new();
        s.read_to_string(&mut rest).expect("response");
        resp.push_str(&rest);
        (status_of(&resp), resp)
    }

    /// The upload's offset (tus `HEAD`).
    pub fn head_offset(port: u16, path: &str) -> u64 {
        let (st, resp) = request(
            port,
            &format!("HEAD {path} HTTP/1.1\r\nHost: x\r\nTus-Resumable: 1.0.0\r\n"),
            0,
            |_, _| {},
        );
        assert_eq!(st, 200, "{resp}");
        header(&resp, "upload-offset")
            .and_then(|v| v.parse().ok())
            .expect("Upload-Offset")
    }

    /// `GET` of a JSON document from a server process.
    pub fn get_json(port: u16, path: &str) -> (u16, Value) {
        let (st, resp) = request(
            port,
            &format!("GET {path} HTTP/1.1\r\nHost: x\r\n"),
            0,
            |_, _| {},
        );
        let body = resp.split_once("\r\n\r\n").map_or("", |(_, b)| b);
        (st, serde_json::from_str(body).unwrap_or(Value::Null))
    }

    /// `POST` of a JSON body to a server process.
    pub fn post_json_to(port: u16, path: &str, body: &Value) -> (u16, Value) {
        let text = body.to_string();
        let (st, resp) = request(
            port,
            &format!("POST {path} HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"),
            text.len() as u64,
            |at, buf| {
                let at = at as usize;
                buf.copy_from_slice(&text.as_bytes()[at..at + buf.len()]);
            },
        );
        let answer = resp.split_once("\r\n\r\n").map_or("", |(_, b)| b);
        (st, serde_json::from_str(answer).unwrap_or(Value::Null))
    }

    /// The command of `squatwatch work` on the database at `db_url` and the local blob
    /// folder `blobs`, its log appended to `log`.
    pub fn work_command(
        bin: &std::path::Path,
        db_url: &str,
        blobs: &std::path::Path,
        log: &std::path::Path,
    ) -> std::process::Command {
        let mut c = std::process::Command::new(bin);
        c.arg("work")
            .arg("--database-url")
            .arg(db_url)
            .arg("--blob-dir")
            .arg(blobs)
            .arg("--data-dir")
            .arg(blobs.with_extension("worker-data"))
            .stdout(std::process::Stdio::null())
            .stderr(
                std::fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(log)
                    .expect("worker log"),
            );
        c
    }

    /// [`work_command`] with `extra` arguments, started.
    pub fn work(
        bin: &std::path::Path,
        db_url: &str,
        blobs: &std::path::Path,
        log: &std::path::Path,
        extra: &[&str],
    ) -> Kill {
        Kill(
            work_command(bin, db_url, blobs, log)
                .args(extra)
                .spawn()
                .expect("squatwatch work"),
        )
    }

    /// Every file below `dir`, relative to it, sorted.
    pub fn files(dir: &std::path::Path) -> Vec<String> {
        fn walk(base: &std::path::Path, d: &std::path::Path, out: &mut Vec<String>) {
            for e in std::fs::read_dir(d).into_iter().flatten().flatten() {
                let p = e.path();
                if p.is_dir() {
                    walk(base, &p, out);
                } else if let Ok(r) = p.strip_prefix(base) {
                    out.push(r.display().to_string());
                }
            }
        }
        let mut v = Vec::new();
        walk(dir, dir, &mut v);
        v.sort();
        v
    }

    /// The blob keys the store layout defines for a recording of `n_frames` frames of
    /// `channels` channels under `prefix` (`docs/recording-store.md`).
    pub fn recording_keys(prefix: &str, channels: usize, n_frames: u64) -> Vec<String> {
        let n_stft = (n_frames - 1024) / 256 + 1;
        let mut keys = Vec::new();
        for ch in 0..channels {
            keys.push(bundle::layout::sample_key(prefix, ch));
            keys.extend(
                (1..=bundle::store::n_levels(n_frames))
                    .map(|l| bundle::layout::envelope_key(prefix, ch, l)),
            );
            keys.extend(
                (0..bundle::layout::n_levels(n_stft, bundle::layout::BASE_FRAMES))
                    .map(|k| bundle::layout::spectro_key(prefix, ch, k)),
            );
        }
        keys.sort();
        keys
    }

    /// A child process killed (SIGKILL) and reaped when dropped.
    pub struct Kill(pub std::process::Child);
    impl Drop for Kill {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }

    pub async fn bytes(r: Response<Body>) -> Vec<u8> {
        r.into_body()
            .collect()
            .await
            .expect("body")
            .to_bytes()
            .to_vec()
    }
}

#[path = "ingest/bundles.rs"]
mod bundles;
#[path = "ingest/crash.rs"]
mod crash;
#[path = "ingest/endings.rs"]
mod endings;
#[path = "ingest/limits.rs"]
mod limits;
#[path = "ingest/open.rs"]
mod open;
#[path = "ingest/outages.rs"]
mod outages;
#[path = "ingest/patches.rs"]
mod patches;
#[path = "ingest/rss.rs"]
mod rss;
#[path = "ingest/simulations.rs"]
mod simulations;
#[path = "ingest/studies.rs"]
mod studies;
#[path = "ingest/tiles.rs"]
mod tiles;
#[path = "ingest/track_fits.rs"]
mod track_fits;
#[path = "ingest/tus.rs"]
mod tus;
