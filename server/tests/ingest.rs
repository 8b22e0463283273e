//! Trip ingest through the real HTTP API (in-process router), a real Postgres and a
//! real worker: tus uploads, bundle verdicts, tiles and traces.

mod support {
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
            let db = db::testing::TestDb::new().await.expect("test database");
            let dir = tempfile::tempdir().expect("tempdir");
            let router = server::router(server::AppState::new(db.pool.clone(), blob_store(&dir)));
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
            let mut app = Self::without_worker().await;
            let mut registry = worker::Registry::standard();
            registry.register(
                worker::ingest::INGEST_KIND,
                worker::ingest::Ingest {
                    follow_stall: stall,
                },
            );
            app.start_worker_with(registry, Duration::from_secs(3))
                .await;
            app
        }

        pub async fn start_worker_with(&mut self, registry: worker::Registry, lease: Duration) {
            let worker = worker::Worker::start(
                self.db.pool.clone(),
                Some(blob_store(&self.dir)),
                registry,
                worker::WorkerConfig {
                    poll_interval: Duration::from_millis(50),
                    rescue_interval: Duration::from_millis(200),
                    concurrency: 2,
                    lease,
                    ..Default::default()
                },
            )
            .await
            .expect("worker");
            self.worker = Some(worker);
        }

        pub async fn stop(mut self) {
            if let Some(w) = self.worker.take() {
                w.shutdown().await;
            }
        }

        pub async fn call(&self, req: Request<Body>) -> Response<Body> {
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
                if matches!(state, "accepted" | "rejected" | "duplicate") {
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
        let status = std::process::Command::new(env!("CARGO"))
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
#[path = "ingest/open.rs"]
mod open;
#[path = "ingest/rss.rs"]
mod rss;
#[path = "ingest/tiles.rs"]
mod tiles;
#[path = "ingest/tus.rs"]
mod tus;
