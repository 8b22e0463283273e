//! The worker: claims jobs from the Postgres queue and runs them.
//!
//! One [`Worker`] runs up to `concurrency` jobs at a time. A producer task claims jobs
//! when slots are free and it is woken: by a `NOTIFY` on [`db::queue::NOTIFY_CHANNEL`],
//! by a finished job, or by the poll interval (notifications are lost while the
//! listener reconnects, so polling is the fallback, not the mechanism). Each running job
//! has a heartbeat task on tokio that extends its lease every third of the lease and
//! relays cancellation; CPU-heavy job bodies run in `spawn_blocking` with a
//! [`CancelFlag`]. Jobs without results are completed by a batching completer (one
//! `UPDATE` for all the completions that queued up while the previous one ran, as in
//! River); jobs with results complete in the transaction that writes them.

pub mod detection;
pub mod green;
pub mod ingest;
pub mod jobs;
pub mod simulation;
pub mod study;
pub mod track_fit;

use std::collections::HashMap;
use std::panic::AssertUnwindSafe;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use db::queue::{self, ClaimedJob, FailOutcome, Heartbeat, Lease, RetryPolicy};
use db::{DbError, PgConnection, PgPool};
use futures_util::FutureExt;
use futures_util::future::BoxFuture;
use serde_json::Value;
use tokio::sync::{Notify, Semaphore, mpsc, oneshot, watch};

/// Set when the job must stop: cancellation requested, lease lost, or shutdown.
#[derive(Debug, Clone, Default)]
pub struct CancelFlag(Arc<AtomicBool>);

impl CancelFlag {
    pub fn is_set(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }
    pub fn set(&self) {
        self.0.store(true, Ordering::Relaxed);
    }
    /// The raw flag, for pure crates that take `&AtomicBool`.
    pub fn as_atomic(&self) -> &AtomicBool {
        &self.0
    }
}

/// What a job body sees.
#[derive(Debug)]
pub struct JobContext {
    pub job: ClaimedJob,
    pub pool: PgPool,
    pub blobs: Option<blob::BlobStore>,
    pub worker_id: String,
    pub cancel: CancelFlag,
    progress: Arc<Mutex<Option<Value>>>,
}

impl JobContext {
    /// Records progress; the next heartbeat stores it.
    pub fn set_progress(&self, progress: Value) {
        if let Ok(mut p) = self.progress.lock() {
            *p = Some(progress);
        }
    }
}

/// Writes a job's results in its completion transaction.
pub trait CommitResults: Send {
    /// Runs inside the transaction that also marks the job completed; returns the
    /// job's `result` summary.
    fn commit<'c>(
        self: Box<Self>,
        tx: &'c mut PgConnection,
    ) -> BoxFuture<'c, Result<Option<Value>, DbError>>;
}

/// How a job body ended successfully.
pub enum Completion {
    /// Nothing to write; completed by the batching completer.
    Done,
    /// Results to write atomically with the completion.
    Commit(Box<dyn CommitResults>),
}

impl std::fmt::Debug for Completion {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Completion::Done => f.write_str("Done"),
            Completion::Commit(_) => f.write_str("Commit(..)"),
        }
    }
}

/// How a job body failed.
#[derive(Debug, Clone, thiserror::Error)]
pub enum JobFailure {
    /// Retried with backoff while attempts remain.
    #[error("{0}")]
    Retryable(String),
    /// Never retried (bad arguments, invalid input): discarded at once.
    #[error("{0}")]
    Permanent(String),
    /// The body saw its cancel flag and stopped.
    #[error("stopped: cancelled")]
    Stopped,
}

/// A job kind's implementation.
pub trait JobHandler: Send + Sync + 'static {
    fn run(&self, ctx: Arc<JobContext>) -> BoxFuture<'static, Result<Completion, JobFailure>>;
}

/// Job kinds by name.
#[derive(Default, Clone)]
pub struct Registry {
    handlers: HashMap<String, Arc<dyn JobHandler>>,
}

impl std::fmt::Debug for Registry {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_list().entries(self.handlers.keys()).finish()
    }
}

impl Registry {
    pub fn register(&mut self, kind: &str, handler: impl JobHandler) -> &mut Self {
        self.handlers.insert(kind.to_string(), Arc::new(handler));
        self
    }
    /// Every job kind of the product.
    /// Every job kind, with the default detection settings.
    pub fn standard() -> Self {
        Self::standard_with(detection::Settings::default())
    }

    /// Every job kind; the detection jobs with these settings (e.g. Green's functions
    /// from an on-disk cache).
    pub fn standard_with(detection: detection::Settings) -> Self {
        let mut r = Registry::default();
        jobs::register_all(&mut r, detection);
        r
    }
}

/// Worker settings.
#[derive(Debug, Clone)]
pub struct WorkerConfig {
    pub worker_id: String,
    pub queues: Vec<String>,
    pub concurrency: usize,
    pub lease: Duration,
    pub poll_interval: Duration,
    pub rescue_interval: Duration,
    pub retry: RetryPolicy,
    /// How long SIGTERM waits for running jobs before handing their leases back.
    pub shutdown_grace: Duration,
    /// Finished jobs older than this are deleted by housekeeping.
    pub retention: Duration,
}

impl Default for WorkerConfig {
    fn default() -> Self {
        WorkerConfig {
            worker_id: default_worker_id(),
            queues: vec!["default".into()],
            concurrency: 4,
            lease: Duration::from_secs(30),
            poll_interval: Duration::from_secs(1),
            rescue_interval: Duration::from_secs(5),
            retry: RetryPolicy::default(),
            shutdown_grace: Duration::from_secs(20),
            retention: Duration::from_secs(7 * 24 * 3600),
        }
    }
}

pub fn default_worker_id() -> String {
    let host = std::fs::read_to_string("/etc/hostname")
        .map(|h| h.trim().to_string())
        .unwrap_or_else(|_| "host".into());
    format!(
        "{host}-{}-{}",
        std::process::id(),
        &uuid::Uuid::new_v4().simple().to_string()[..6]
    )
}

struct Shared {
    pool: PgPool,
    blobs: Option<blob::BlobStore>,
    registry: Registry,
    config: WorkerConfig,
    slots: Arc<Semaphore>,
    wake: Notify,
    completer: mpsc::UnboundedSender<CompleterMsg>,
    running: Mutex<HashMap<i64, (Lease, CancelFlag)>>,
}

/// A running worker; [`Worker::shutdown`] stops it gracefully.
pub struct Worker {
    shared: Arc<Shared>,
    stop: watch::Sender<bool>,
    tasks: Vec<tokio::task::JoinHandle<()>>,
    completer_task: tokio::task::JoinHandle<()>,
}

impl std::fmt::Debug for Worker {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Worker")
            .field("worker_id", &self.shared.config.worker_id)
            .finish()
    }
}

impl Worker {
    /// Starts the producer, listener, completer and housekeeping tasks.
    pub async fn start(
        pool: PgPool,
        blobs: Option<blob::BlobStore>,
        registry: Registry,
        config: WorkerConfig,
    ) -> Result<Self, DbError> {
        let (completer_tx, completer_rx) = mpsc::unbounded_channel();
        let shared = Arc::new(Shared {
            slots: Arc::new(Semaphore::new(config.concurrency.max(1))),
            pool,
            blobs,
            registry,
            config,
            wake: Notify::new(),
            completer: completer_tx,
            running: Mutex::new(HashMap::new()),
        });
        let (stop, stop_rx) = watch::channel(false);
        let listener = db::listen_for_jobs(&shared.pool).await?;
        let completer_task = tokio::spawn(completer(shared.pool.clone(), completer_rx));
        let tasks = vec![
            tokio::spawn(listen(shared.clone(), listener, stop_rx.clone())),
            tokio::spawn(produce(shared.clone(), stop_rx.clone())),
            tokio::spawn(housekeeping(shared.clone(), stop_rx)),
        ];
        Ok(Worker {
            shared,
            stop,
            tasks,
            completer_task,
        })
    }

    pub fn worker_id(&self) -> &str {
        &self.shared.config.worker_id
    }

    /// Stops claiming, waits up to the grace period for running jobs, then cancels the
    /// rest and hands their leases back, and flushes pending completions.
    pub async fn shutdown(self) {
        let _ = self.stop.send(true);
        for t in self.tasks {
            let _ = t.await;
        }
        let all = u32::try_from(self.shared.config.concurrency.max(1)).unwrap_or(u32::MAX);
        let drained = tokio::time::timeout(
            self.shared.config.shutdown_grace,
            self.shared.slots.acquire_many(all),
        )
        .await;
        if drained.is_err() {
            let left: Vec<(Lease, CancelFlag)> = self
                .shared
                .running
                .lock()
                .map(|m| m.values().cloned().collect())
                .unwrap_or_default();
            for (lease, cancel) in left {
                // Handed back first: a job that sees its flag before the lease is back
                // would record itself cancelled (and its bundle failed).
                match queue::release(&self.shared.pool, lease).await {
                    Ok(_) => tracing::info!(job_id = lease.job_id, "lease handed back at shutdown"),
                    Err(e) => {
                        tracing::warn!(job_id = lease.job_id, error = %e, "could not hand back lease")
                    }
                }
                cancel.set();
            }
        }
        // Every completion queued so far is written before the flush is acknowledged.
        let (ack, done) = oneshot::channel();
        if self.shared.completer.send(CompleterMsg::Flush(ack)).is_ok() {
            let _ = done.await;
        }
        self.completer_task.abort();
    }
}

async fn listen(
    shared: Arc<Shared>,
    mut listener: db::PgListener,
    mut stop: watch::Receiver<bool>,
) {
    loop {
        tokio::select! {
            _ = stop.changed() => return,
            n = listener.recv() => match n {
                Ok(note) => {
                    if shared.config.queues.iter().any(|q| q == note.payload()) {
                        shared.wake.notify_one();
                    }
                }
                Err(e) => {
                    // The listener reconnects on the next recv; notifications sent
                    // meanwhile are lost, so claim anyway.
                    tracing::warn!(error = %e, "job listener lost its connection");
                    shared.wake.notify_one();
                    tokio::time::sleep(Duration::from_millis(200)).await;
                }
            }
        }
    }
}

async fn produce(shared: Arc<Shared>, mut stop: watch::Receiver<bool>) {
    loop {
        if *stop.borrow() {
            return;
        }
        let free = shared.slots.available_permits();
        let mut claimed_any = false;
        if free > 0 {
            let limit = u32::try_from(free).unwrap_or(u32::MAX);
            match queue::claim(
                &shared.pool,
                &shared.config.queues,
                limit,
                shared.config.lease,
                &shared.config.worker_id,
            )
            .await
            {
                Ok(jobs) => {
                    claimed_any = !jobs.is_empty();
                    // A full batch means more may be waiting: claim again at once.
                    let full = jobs.len() == free;
                    for job in jobs {
                        spawn_job(&shared, job);
                    }
                    if full {
                        tokio::task::yield_now().await;
                        continue;
                    }
                }
                Err(e) => {
                    tracing::warn!(error = %e, "claiming jobs failed");
                    tokio::time::sleep(Duration::from_millis(500)).await;
                }
            }
        }
        if claimed_any && shared.slots.available_permits() > 0 {
            continue;
        }
        tokio::select! {
            _ = stop.changed() => return,
            _ = shared.wake.notified() => {}
            _ = tokio::time::sleep(shared.config.poll_interval) => {}
        }
    }
}

fn spawn_job(shared: &Arc<Shared>, job: ClaimedJob) {
    let Ok(permit) = shared.slots.clone().try_acquire_owned() else {
        // Cannot happen (we claimed at most the free slots); hand the job back.
        let pool = shared.pool.clone();
        let lease = job.lease();
        tokio::spawn(async move {
            let _ = queue::release(&pool, lease).await;
        });
        return;
    };
    let shared = shared.clone();
    tokio::spawn(async move {
        run_job(&shared, job).await;
        drop(permit);
        shared.wake.notify_one();
    });
}

async fn run_job(shared: &Arc<Shared>, job: ClaimedJob) {
    let lease = job.lease();
    let attempt = job.attempt;
    let cancel = CancelFlag::default();
    let lost = Arc::new(AtomicBool::new(false));
    let progress = Arc::new(Mutex::new(None));
    if let Ok(mut m) = shared.running.lock() {
        m.insert(lease.job_id, (lease, cancel.clone()));
    }
    let Some(handler) = shared.registry.handlers.get(&job.kind).cloned() else {
        let msg = format!("unknown job kind {:?}", job.kind);
        finish_failed(shared, lease, attempt, &JobFailure::Permanent(msg)).await;
        forget(shared, lease.job_id);
        return;
    };
    let ctx = Arc::new(JobContext {
        job,
        pool: shared.pool.clone(),
        blobs: shared.blobs.clone(),
        worker_id: shared.config.worker_id.clone(),
        cancel: cancel.clone(),
        progress: progress.clone(),
    });
    let beat = tokio::spawn(heartbeat_loop(
        shared.pool.clone(),
        lease,
        shared.config.lease,
        cancel.clone(),
        lost.clone(),
        progress,
    ));
    let outcome = AssertUnwindSafe(handler.run(ctx)).catch_unwind().await;
    beat.abort();
    let outcome = match outcome {
        Ok(o) => o,
        Err(panic) => {
            let msg = panic
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "panic".into());
            Err(JobFailure::Retryable(format!("job panicked: {msg}")))
        }
    };
    if lost.load(Ordering::Relaxed) {
        tracing::warn!(job_id = lease.job_id, "lease lost; result dropped");
    } else {
        match outcome {
            Ok(Completion::Done) => {
                let _ = shared.completer.send(CompleterMsg::Complete(lease));
            }
            Ok(Completion::Commit(results)) => {
                if let Err(e) = commit(&shared.pool, lease, results).await {
                    match e {
                        DbError::LeaseLost { .. } => {
                            tracing::warn!(
                                job_id = lease.job_id,
                                "lease lost at completion; rolled back"
                            )
                        }
                        other => {
                            let f = JobFailure::Retryable(format!("writing results: {other}"));
                            finish_failed(shared, lease, attempt, &f).await;
                        }
                    }
                }
            }
            Err(JobFailure::Stopped) if cancel.is_set() => {
                let _ = queue::acknowledge_cancel(&shared.pool, lease).await;
            }
            Err(f) => finish_failed(shared, lease, attempt, &f).await,
        }
    }
    forget(shared, lease.job_id);
}

fn forget(shared: &Shared, job_id: i64) {
    if let Ok(mut m) = shared.running.lock() {
        m.remove(&job_id);
    }
}

async fn commit(
    pool: &PgPool,
    lease: Lease,
    results: Box<dyn CommitResults>,
) -> Result<(), DbError> {
    let mut tx = pool.begin().await?;
    let summary = results.commit(&mut tx).await?;
    queue::complete(&mut tx, lease, summary.as_ref()).await?;
    tx.commit().await?;
    Ok(())
}

async fn finish_failed(shared: &Shared, lease: Lease, attempt: i32, failure: &JobFailure) {
    let permanent = matches!(failure, JobFailure::Permanent(_));
    match queue::fail(
        &shared.pool,
        lease,
        attempt,
        &failure.to_string(),
        permanent,
        &shared.config.retry,
    )
    .await
    {
        Ok(FailOutcome::Retrying { delay }) => {
            tracing::info!(job_id = lease.job_id, attempt, ?delay, error = %failure, "job failed; will retry")
        }
        Ok(FailOutcome::Discarded) => {
            tracing::warn!(job_id = lease.job_id, attempt, error = %failure, "job discarded")
        }
        Ok(FailOutcome::LeaseLost) => {}
        Err(e) => tracing::error!(job_id = lease.job_id, error = %e, "recording a failure failed"),
    }
}

async fn heartbeat_loop(
    pool: PgPool,
    lease: Lease,
    lease_duration: Duration,
    cancel: CancelFlag,
    lost: Arc<AtomicBool>,
    progress: Arc<Mutex<Option<Value>>>,
) {
    let period = lease_duration / 3;
    loop {
        tokio::time::sleep(period).await;
        let p = progress.lock().ok().and_then(|mut p| p.take());
        match queue::heartbeat(&pool, lease, lease_duration, p.as_ref()).await {
            Ok(Heartbeat::Alive { cancel_requested }) => {
                if cancel_requested {
                    cancel.set();
                }
            }
            Ok(Heartbeat::LeaseLost) => {
                lost.store(true, Ordering::Relaxed);
                cancel.set();
                return;
            }
            Err(e) => tracing::warn!(job_id = lease.job_id, error = %e, "heartbeat failed"),
        }
    }
}

enum CompleterMsg {
    Complete(Lease),
    Flush(oneshot::Sender<()>),
}

/// Completes result-less jobs in batches: whatever queued up while the previous
/// statement ran goes into the next one.
async fn completer(pool: PgPool, mut rx: mpsc::UnboundedReceiver<CompleterMsg>) {
    let mut batch = Vec::with_capacity(256);
    let mut flushes = Vec::new();
    while let Some(first) = rx.recv().await {
        let mut next = Some(first);
        while let Some(msg) = next.take() {
            match msg {
                CompleterMsg::Complete(l) => batch.push(l),
                CompleterMsg::Flush(ack) => flushes.push(ack),
            }
            if batch.len() < 1000 {
                next = rx.try_recv().ok();
            }
        }
        if !batch.is_empty() {
            complete_with_retries(&pool, &batch).await;
            batch.clear();
        }
        for ack in flushes.drain(..) {
            let _ = ack.send(());
        }
    }
}

async fn complete_with_retries(pool: &PgPool, batch: &[Lease]) {
    for tries in 1..=5u64 {
        match queue::complete_many(pool, batch).await {
            Ok(_) => return,
            Err(e) => {
                tracing::warn!(error = %e, tries, "batch completion failed; retrying");
                tokio::time::sleep(Duration::from_millis(100 * tries)).await;
            }
        }
    }
    // The leases expire and the rescuer re-runs these jobs (at least once).
    tracing::error!(
        jobs = batch.len(),
        "batch completion failed; leases will expire"
    );
}

async fn housekeeping(shared: Arc<Shared>, mut stop: watch::Receiver<bool>) {
    let mut last_prune = std::time::Instant::now();
    loop {
        tokio::select! {
            _ = stop.changed() => return,
            _ = tokio::time::sleep(shared.config.rescue_interval) => {}
        }
        match queue::rescue_expired(&shared.pool, &shared.config.retry).await {
            Ok(0) => {}
            Ok(n) => {
                tracing::warn!(jobs = n, "rescued jobs with expired leases");
                shared.wake.notify_one();
            }
            Err(e) => tracing::warn!(error = %e, "rescue sweep failed"),
        }
        if last_prune.elapsed() > Duration::from_secs(600) {
            last_prune = std::time::Instant::now();
            let r = shared.config.retention;
            if let Err(e) = queue::prune_finished(&shared.pool, r, r * 4).await {
                tracing::warn!(error = %e, "pruning finished jobs failed");
            }
            if let Some(blobs) = &shared.blobs {
                match ingest::sweep_orphans(&shared.pool, blobs, ingest::ORPHAN_AGE).await {
                    Ok(d) if !d.is_empty() => {
                        tracing::warn!(prefixes = ?d, "deleted orphaned ingest output");
                    }
                    Ok(_) => {}
                    Err(e) => tracing::warn!(error = %e, "sweeping orphaned ingest output failed"),
                }
            }
        }
    }
}
