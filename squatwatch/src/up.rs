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
//! Unless `--no-default-model`, a first start (no model in the database) queues the
//! training of the default detector from `docs/examples/default-model.json`, to be
//! activated when trained: every trip, the demo's included, is then processed with it.

use std::time::Duration;

use anyhow::Context;
use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;
use tokio::process::{Child, Command};
use tokio::sync::watch;

use crate::commands::{open_stores, resolve_database, shutdown_signal};
use crate::config::UpArgs;

pub async fn up(a: UpArgs) -> anyhow::Result<()> {
    let (url, pg) = resolve_database(&a.store).await?;
    let (pool, blobs) = open_stores(&url, &a.store, 20).await?;
    a.work.to_config()?; // reject bad worker settings before starting anything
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
    println!("squatwatch is up: http://{addr}  (API browser: http://{addr}/api/docs)");
    if !a.no_demo {
        tokio::spawn(load_demo(addr, a.store.data_dir.clone()));
    }
    let server = tokio::spawn(server::serve(
        listener,
        server::AppState::new(pool, blobs),
        shutdown_signal(),
    ));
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
async fn load_demo(addr: std::net::SocketAddr, data_dir: std::path::PathBuf) {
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
    for b in &bundles {
        let args = crate::config::UploadArgs {
            bundle: b.clone(),
            server: format!("http://{addr}"),
            token: None,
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
