//! The subcommands, thin shells over the library crates.

use std::path::Path;

use anyhow::Context;
use db::embedded::{Durability, EmbeddedPostgres};

use crate::config::{
    Command, ContactArgs, DbAction, DbArgs, EnqueueArgs, ServeArgs, SimulateArgs, StoreArgs,
    WorkArgs, read_text,
};

/// Name of the application database inside the embedded cluster.
const DATABASE: &str = "squatwatch";

pub fn run(command: Command) -> anyhow::Result<()> {
    match command {
        // Pure computations need no runtime.
        Command::Simulate(a) => simulate(&a),
        Command::Study(a) => block_on(crate::study::run(a)),
        Command::Contact(a) => contact(&a),
        Command::Up(a) => block_on(crate::up::up(a)),
        Command::Serve(a) => block_on(serve(a)),
        Command::Work(a) => block_on(work(a)),
        Command::Db(a) => block_on(db_command(a)),
        Command::Enqueue(a) => block_on(enqueue(a)),
        Command::Token(a) => block_on(crate::token::run(a)),
        Command::Upload(a) => block_on(crate::upload::run(a)),
        Command::Synth(a) => crate::synth::synth(&a),
        Command::Train(a) => crate::detection::train(&a),
        Command::Detect(a) => crate::detection::detect(&a),
        Command::Evaluate(a) => crate::detection::evaluate(&a),
    }
}

fn block_on(f: impl std::future::Future<Output = anyhow::Result<()>>) -> anyhow::Result<()> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")?
        .block_on(f)
}

/// The database to use: `DATABASE_URL`, else the embedded cluster (started or
/// attached). Returns the URL and the cluster when this call started it.
pub async fn resolve_database(
    store: &StoreArgs,
) -> anyhow::Result<(String, Option<EmbeddedPostgres>)> {
    if let Some(url) = &store.database_url {
        return Ok((url.clone(), None));
    }
    let dir = store.cluster_dir();
    let pg = tokio::task::spawn_blocking(move || EmbeddedPostgres::start(&dir, Durability::Full))
        .await??;
    db::ensure_database(&pg.url("postgres"), DATABASE).await?;
    let url = pg.url(DATABASE);
    tracing::info!(port = pg.port(), data = %pg.data_dir().display(), started = pg.started_here, "embedded PostgreSQL");
    Ok((url, pg.started_here.then_some(pg)))
}

/// The server's pool: a few connections kept open for the requests of a quiet spell,
/// more opened under load.
pub const SERVER_POOL: db::PoolSize = db::PoolSize { max: 20, min: 4 };

pub async fn open_stores(
    url: &str,
    store: &StoreArgs,
    size: db::PoolSize,
) -> anyhow::Result<(db::PgPool, blob::BlobStore)> {
    let pool = db::connect_sized(url, size)
        .await
        .context("cannot open the database")?;
    let blobs =
        blob::BlobStore::open(&store.blob_config()).context("cannot open the blob store")?;
    Ok((pool, blobs))
}

pub async fn shutdown_signal() {
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = term => {}
    }
}

/// Completes when `parent` is no longer our parent (it died, even by SIGKILL, and we
/// were re-parented); never without one. Without this a killed `up` would leave its
/// workers running on a database that is gone.
async fn parent_gone(parent: Option<i32>) {
    let Some(parent) = parent else {
        return std::future::pending().await;
    };
    loop {
        if nix::unistd::getppid().as_raw() != parent {
            return;
        }
        tokio::time::sleep(std::time::Duration::from_millis(500)).await;
    }
}

async fn stop_cluster(pg: Option<EmbeddedPostgres>) -> anyhow::Result<()> {
    if let Some(pg) = pg {
        tokio::task::spawn_blocking(move || pg.stop()).await??;
        tracing::info!("embedded PostgreSQL stopped");
    }
    Ok(())
}

async fn serve(a: ServeArgs) -> anyhow::Result<()> {
    let limits = a.upload_limits()?;
    let access = a.access.policy()?;
    let (url, pg) = resolve_database(&a.store).await?;
    let (pool, blobs) = open_stores(&url, &a.store, SERVER_POOL).await?;
    let listener = tokio::net::TcpListener::bind(&a.bind)
        .await
        .with_context(|| format!("cannot listen on {}", a.bind))?;
    tracing::info!(url = %format!("http://{}", listener.local_addr()?), "serving");
    let mut state = server::AppState::new(pool, blobs);
    state.limits = limits;
    state.access = access;
    server::serve(listener, state, shutdown_signal()).await?;
    stop_cluster(pg).await
}

/// A worker's Green's functions kept in memory: 128 of the default track's (0.5 MB).
const GREEN_MEMORY_BYTES: usize = 64 << 20;

async fn work(a: WorkArgs) -> anyhow::Result<()> {
    let config = a.work.to_config()?;
    let (url, pg) = resolve_database(&a.store).await?;
    // Connections kept open: one per job slot (its queries, or the advisory lock of a
    // Green's function it waits for) and the claims' and heartbeats', up to 16 (they
    // are opened one after another at start).
    let conns = u32::try_from(config.concurrency)
        .unwrap_or(64)
        .saturating_add(4);
    let size = db::PoolSize {
        max: conns,
        min: conns.min(16),
    };
    let (pool, blobs) = open_stores(&url, &a.store, size).await?;
    let green = a
        .green_cache
        .clone()
        .unwrap_or_else(|| a.store.data_dir.join("green-cache"));
    let registry = worker::Registry::standard_with(worker::detection::Settings {
        // Green's functions from this process's recent entries, this machine's disk
        // cache, then the store every worker shares through the blob store.
        green: std::sync::Arc::new(
            worker::green::GreenStore::shared(
                Some(green),
                blobs.clone(),
                pool.clone(),
                tokio::runtime::Handle::current(),
            )
            .with_memory(GREEN_MEMORY_BYTES),
        ),
        sites: detect::sites::SiteParams {
            tolerance_m: a.site_tolerance_m,
        }
        .validate()
        .context("--site-tolerance-m")?,
    });
    let w = worker::Worker::start(pool, Some(blobs), registry, config).await?;
    tracing::info!(worker_id = w.worker_id(), "worker started");
    tokio::select! {
        () = shutdown_signal() => {}
        () = parent_gone(a.parent_pid) => tracing::warn!("the supervising `up` process is gone; stopping"),
    }
    tracing::info!("worker stopping");
    w.shutdown().await;
    stop_cluster(pg).await
}

async fn db_command(a: DbArgs) -> anyhow::Result<()> {
    match a.action {
        DbAction::Start(store) => {
            let dir = store.cluster_dir();
            let pg = tokio::task::spawn_blocking(move || {
                EmbeddedPostgres::start(&dir, Durability::Full)
            })
            .await??;
            db::ensure_database(&pg.url("postgres"), DATABASE).await?;
            db::connect(&pg.url(DATABASE), 1).await?;
            println!("{}", pg.url(DATABASE));
        }
        DbAction::Stop(store) => {
            let dir = store.cluster_dir();
            tokio::task::spawn_blocking(move || -> anyhow::Result<()> {
                // Attaching is how we learn whether it runs; then stop it.
                let pg = EmbeddedPostgres::start(&dir, Durability::Full)?;
                pg.stop()?;
                Ok(())
            })
            .await??;
            println!("stopped");
        }
    }
    Ok(())
}

async fn enqueue(a: EnqueueArgs) -> anyhow::Result<()> {
    let args: serde_json::Value =
        serde_json::from_str(&a.args).context("--args is not valid JSON")?;
    let (url, _pg) = resolve_database(&a.store).await?;
    let pool = db::connect(&url, 2).await?;
    if a.count == 1 {
        let mut conn = pool.acquire().await?;
        let id = db::queue::enqueue(
            &mut conn,
            &db::queue::NewJob::new(&a.kind, args).queue(&a.queue),
        )
        .await?;
        println!("{id}");
    } else {
        let all = vec![args; a.count];
        let n = db::queue::enqueue_many(&pool, &a.kind, &a.queue, &all).await?;
        println!("{n}");
    }
    Ok(())
}

fn contact(a: &ContactArgs) -> anyhow::Result<()> {
    let text = read_text(&a.case)?;
    let case = contact::ContactCase::from_json_str(&text)
        .with_context(|| format!("{}: invalid contact case", a.case.display()))?;
    let result = contact::run_case(&case)
        .with_context(|| format!("{}: contact solve failed", a.case.display()))?;
    println!("{}", serde_json::to_string_pretty(&result)?);
    Ok(())
}

fn simulate(a: &SimulateArgs) -> anyhow::Result<()> {
    let text = read_text(&a.scenario)?;
    let scenario = weran::Scenario::from_json_str(&text)
        .with_context(|| format!("{}: invalid scenario", a.scenario.display()))?;
    let valid = scenario
        .validate(&weran::RunLimits::default())
        .with_context(|| format!("{}: invalid scenario", a.scenario.display()))?;
    let green = cached_green_functions(&a.green.cache_dir, &valid.green_inputs())?;
    let sim = weran::simulate(&valid, &green).context("simulation failed")?;
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create {}", a.out.display()))?;
    let summary = sim.summary();
    write_file(&a.out.join("summary.json"), |w| {
        serde_json::to_writer_pretty(&mut *w, &summary)?;
        writeln!(w)?;
        Ok(())
    })?;
    write_file(&a.out.join("series.csv"), |w| Ok(sim.write_series_csv(w)?))?;
    write_file(&a.out.join("spectrum.csv"), |w| {
        Ok(sim.write_spectrum_csv(w)?)
    })?;
    write_file(&a.out.join("spectrogram.csv"), |w| {
        Ok(sim.write_spectrogram_csv(w)?)
    })?;
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(())
}

use std::io::Write;

/// Writes `path` through a temporary file and a rename, so a failed run never leaves
/// a half-written output behind.
pub(crate) fn write_file(
    path: &Path,
    body: impl FnOnce(&mut std::io::BufWriter<std::fs::File>) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    let tmp = path.with_extension("partial");
    let file =
        std::fs::File::create(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
    let mut w = std::io::BufWriter::new(file);
    body(&mut w).with_context(|| format!("writing {}", path.display()))?;
    w.flush()?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}

/// The Green's functions of `inputs` from this machine's cache in `cache_dir`, computed
/// and stored there on a miss (`worker::green`).
pub fn cached_green_functions(
    cache_dir: &Path,
    inputs: &weran::GreenInputs,
) -> anyhow::Result<weran::GreenFunctions> {
    use synth::GreenSource;
    worker::green::GreenStore::disk(cache_dir)
        .green(inputs)
        .map_err(|e| anyhow::anyhow!("computing Green's functions: {e}"))
}
