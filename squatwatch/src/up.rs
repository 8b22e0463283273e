//! `squatwatch up`: the whole system on one machine.
//!
//! Database (embedded unless `DATABASE_URL`), migrations, blob folder, the HTTP server
//! in this process and `--workers` worker *processes* (`squatwatch work`), so the
//! queue is exercised exactly as in production. A worker that dies is restarted. On
//! Ctrl-C or SIGTERM: the server stops accepting, workers get SIGTERM (they finish or
//! hand back their jobs), then the embedded cluster is stopped.
//!
//! Unless `--no-demo`, the demo campaign (`docs/examples/demo-campaign.json`) is
//! generated once into `<data>/demo/`, uploaded through the public upload API like any
//! depot's bundle and ingested by the workers, so a new user sees trips at once.
//!
//! On the first start (or when the token in `<data>/admin-token` no longer works) a
//! local admin token is made, printed once beside the URL and kept in
//! `<data>/admin-token` (mode 0600), where `squatwatch upload` finds it by default.
//! The demo is loaded with an uploader token of its own.
//!
//! Unless `--no-default-model`, a first start (no model in the database) queues the
//! training of the default detector from `docs/examples/default-model.json`, to be
//! activated when trained: every trip, the demo's included, is then processed with it.

use std::time::Duration;

use anyhow::Context;
use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;
use tokio::process::{Child, Command};
use tokio::sync::watch;

use db::tokens::Role;

use crate::commands::{SERVER_POOL, open_stores, resolve_database, shutdown_signal};
use crate::config::UpArgs;

pub async fn up(a: UpArgs) -> anyhow::Result<()> {
    // Reject bad settings before starting anything.
    a.work.to_config()?;
    let access = a.access.policy()?;
    let (url, pg) = resolve_database(&a.store).await?;
    let (pool, blobs) = open_stores(&url, &a.store, SERVER_POOL).await?;
    let listener = tokio::net::TcpListener::bind(&a.bind)
        .await
        .with_context(|| format!("cannot listen on {}", a.bind))?;
    let addr = listener.local_addr()?;

    let (stop_tx, stop_rx) = watch::channel(false);
    let mut supervisors = Vec::new();
    for i in 0..a.workers {
        supervisors.push(tokio::spawn(supervise_worker(
            i,
            url.clone(),
            a.clone(),
            stop_rx.clone(),
        )));
    }

    if !a.no_default_model {
        queue_default_model(&pool).await?;
    }
    let admin = local_admin_token(&pool, &a.store.data_dir).await?;
    println!("squatwatch is up: http://{addr}  (API browser: http://{addr}/api/docs)");
    match admin {
        LocalAdmin::Made { secret, path } => println!(
            "local admin token (shown once; kept in {}, which `squatwatch upload` reads):\n  {secret}",
            path.display()
        ),
        LocalAdmin::Kept { path } => println!("local admin token: in {}", path.display()),
    }
    if !a.no_demo {
        tokio::spawn(load_demo(addr, pool.clone(), a.store.data_dir.clone()));
    }
    let mut state = server::AppState::new(pool, blobs);
    state.access = access;
    let server = tokio::spawn(server::serve(listener, state, shutdown_signal()));
    let served = server.await;
    tracing::info!("stopping workers");
    let _ = stop_tx.send(true);
    for s in supervisors {
        let _ = s.await;
    }
    if let Some(pg) = pg {
        tokio::task::spawn_blocking(move || pg.stop()).await??;
        tracing::info!("embedded PostgreSQL stopped");
    }
    served??;
    Ok(())
}

/// Generates (first start only) and uploads the demo campaign; a marker file records
/// that it was ingested. Failures are logged: the system runs without demo data.
async fn load_demo(addr: std::net::SocketAddr, pool: db::PgPool, data_dir: std::path::PathBuf) {
    let bundles = match crate::synth::demo_bundles(&data_dir).await {
        Ok(b) => b,
        Err(e) => {
            tracing::warn!(error = format!("{e:#}"), "demo campaign not generated");
            return;
        }
    };
    let Some(marker) = crate::synth::demo_marker(&bundles) else {
        return;
    };
    if marker.is_file() {
        return;
    }
    tracing::info!(bundles = bundles.len(), "loading the demo campaign");
    // The demo arrives as a depot's upload would: with an uploader token, which
    // expires a day later.
    let token = match make_token(
        &pool,
        "demo loader (squatwatch up)",
        Role::Uploader,
        Some(1.0),
    )
    .await
    {
        Ok(t) => t,
        Err(e) => {
            tracing::warn!(
                error = format!("{e:#}"),
                "demo not loaded: no uploader token"
            );
            return;
        }
    };
    for b in &bundles {
        let args = crate::config::UploadArgs {
            bundle: b.clone(),
            client: crate::config::ServerArgs {
                server: format!("http://{addr}"),
                token: Some(token.clone()),
                token_file: data_dir.join(ADMIN_TOKEN_FILE),
            },
            chunk_mb: 16,
            chunk_checksum: false,
            state_dir: Some(data_dir.join("demo").join("upload-state")),
            // A demo bundle is converted within seconds; one that is not by then
            // will not be.
            deadline_min: 10.0,
        };
        if let Err(e) = crate::upload::run(args).await {
            tracing::warn!(bundle = %b.display(), error = format!("{e:#}"), "demo bundle not loaded");
            return;
        }
    }
    if let Err(e) = std::fs::write(&marker, b"ingested\n") {
        tracing::warn!(error = %e, "cannot write the demo marker");
    }
    tracing::info!("demo campaign loaded");
}

/// The local admin token's file in the data folder.
pub const ADMIN_TOKEN_FILE: &str = "admin-token";

/// What [`local_admin_token`] found.
enum LocalAdmin {
    /// A new token: its secret, to be printed this once, and where it is kept.
    Made {
        secret: String,
        path: std::path::PathBuf,
    },
    /// The token in the file works.
    Kept { path: std::path::PathBuf },
}

/// The local admin token of `<data_dir>/admin-token`: kept when it still
/// authenticates as an admin, otherwise made anew (a first start, a fresh database,
/// a revoked token) and written there with mode 0600.
async fn local_admin_token(
    pool: &db::PgPool,
    data_dir: &std::path::Path,
) -> anyhow::Result<LocalAdmin> {
    let path = data_dir.join(ADMIN_TOKEN_FILE);
    if let Ok(s) = std::fs::read_to_string(&path) {
        let hash = server::auth::secret_sha256(s.trim());
        if let Some(t) = db::tokens::authenticate(pool, &hash).await?
            && t.role == Role::Admin
        {
            return Ok(LocalAdmin::Kept { path });
        }
    }
    let secret = make_token(pool, "local admin (squatwatch up)", Role::Admin, None).await?;
    std::fs::create_dir_all(data_dir)
        .with_context(|| format!("cannot make {}", data_dir.display()))?;
    write_private(&path, &format!("{secret}\n"))
        .with_context(|| format!("cannot write the admin token to {}", path.display()))?;
    Ok(LocalAdmin::Made { secret, path })
}

/// Makes a token on the database directly; its secret.
async fn make_token(
    pool: &db::PgPool,
    label: &str,
    role: Role,
    expires_days: Option<f64>,
) -> anyhow::Result<String> {
    let expires_at = expires_days
        .map(db::tokens::expiry_after_days)
        .transpose()
        .map_err(|e| anyhow::anyhow!(e))?;
    let (_, secret) = server::auth::issue(pool, label, role, "squatwatch up", expires_at).await?;
    Ok(secret)
}

/// Writes `text` to `path` readable by its owner only: to a temporary file made with
/// mode 0600, renamed over the old one (no moment with the secret world-readable or
/// half-written).
fn write_private(path: &std::path::Path, text: &str) -> std::io::Result<()> {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let tmp = path.with_extension("tmp");
    let _ = std::fs::remove_file(&tmp);
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(&tmp)?;
    f.write_all(text.as_bytes())?;
    f.sync_all()?;
    std::fs::rename(&tmp, path)
}

/// The default model's dataset (`docs/examples/default-model.json`).
pub const DEFAULT_MODEL_DATASET: &str = include_str!("../../docs/examples/default-model.json");

/// Queues the default model's training when no model reads this build's features (a
/// first start, or the first after the feature definition changed: older models
/// cannot be applied, and the new one replaces them when trained).
async fn queue_default_model(pool: &db::PgPool) -> anyhow::Result<()> {
    let version = i32::try_from(detect::features::FEATURE_VERSION).unwrap_or(i32::MAX);
    if db::models::any_of_feature_version(pool, version).await? {
        return Ok(());
    }
    let def: detect::dataset::DatasetDef =
        serde_json::from_str(DEFAULT_MODEL_DATASET).context("docs/examples/default-model.json")?;
    if let Some(i) = def.issues().first() {
        anyhow::bail!(
            "docs/examples/default-model.json: `{}`: {}",
            i.field,
            i.reason
        );
    }
    let new = db::models::NewModel {
        name: def.name.clone(),
        feature_version: version,
        dataset: serde_json::to_value(&def)?,
        activate_when_ready: true,
    };
    let mut tx = pool.begin().await?;
    let id = db::models::create(&mut tx, &new).await?;
    tx.commit().await?;
    tracing::info!(
        model = id,
        "training the default detector model in the background"
    );
    Ok(())
}

fn spawn_worker(url: &str, a: &UpArgs) -> anyhow::Result<Child> {
    let exe = std::env::current_exe().context("cannot locate the squatwatch binary")?;
    let mut cmd = Command::new(exe);
    cmd.arg("work")
        .arg("--data-dir")
        .arg(&a.store.data_dir)
        .args(a.work.to_args())
        .env("DATABASE_URL", url)
        .arg(format!("--parent-pid={}", std::process::id()))
        .kill_on_drop(true);
    if let Some(dir) = &a.store.blob_dir {
        cmd.arg("--blob-dir").arg(dir);
    }
    cmd.arg(format!("--blob-direct-io={}", a.store.blob_direct_io));
    cmd.spawn().context("cannot start a worker process")
}

async fn supervise_worker(index: usize, url: String, a: UpArgs, mut stop: watch::Receiver<bool>) {
    loop {
        let mut child = match spawn_worker(&url, &a) {
            Ok(c) => c,
            Err(e) => {
                tracing::error!(worker = index, error = %e, "cannot start worker");
                return;
            }
        };
        tracing::info!(worker = index, pid = child.id(), "worker process started");
        tokio::select! {
            status = child.wait() => {
                tracing::warn!(worker = index, ?status, "worker process exited; restarting in 1 s");
                tokio::select! {
                    _ = tokio::time::sleep(Duration::from_secs(1)) => continue,
                    _ = stop.changed() => return,
                }
            }
            _ = stop.changed() => {
                if let Some(pid) = child.id().and_then(|p| i32::try_from(p).ok()) {
                    let _ = kill(Pid::from_raw(pid), Signal::SIGTERM);
                }
                let grace = Duration::from_secs_f64(a.work.shutdown_grace_s + 5.0);
                if tokio::time::timeout(grace, child.wait()).await.is_err() {
                    tracing::warn!(worker = index, "worker did not stop in time; killing it");
                    let _ = child.kill().await;
                }
                return;
            }
        }
    }
}
