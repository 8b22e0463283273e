//! The job kinds. Each is idempotent: running it again after a crash re-creates the
//! same results, and its results are written in its completion transaction.

use std::sync::Arc;
use std::time::Duration;

use db::{DbError, PgConnection};
use futures_util::future::BoxFuture;
use serde::Deserialize;
use serde_json::Value;

use crate::{CommitResults, Completion, JobContext, JobFailure, JobHandler, Registry};

pub fn register_all(r: &mut Registry, detection: crate::detection::Settings) {
    r.register("noop", Noop).register("sleep", Sleep);
    crate::ingest::register(r);
    crate::simulation::register(r, detection.green.clone());
    crate::study::register(r);
    crate::track_fit::register(r);
    crate::detection::register(r, detection);
}

/// Does nothing: for queue tests and the throughput benchmark.
#[derive(Debug)]
pub struct Noop;

impl JobHandler for Noop {
    fn run(&self, _ctx: Arc<JobContext>) -> BoxFuture<'static, Result<Completion, JobFailure>> {
        Box::pin(async { Ok(Completion::Done) })
    }
}

/// Arguments of the diagnostic `sleep` job.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SleepArgs {
    /// How long the body runs, in milliseconds (checking its cancel flag meanwhile).
    #[serde(default)]
    ms: u64,
    /// Fail the first `fail_attempts` attempts (retry tests).
    #[serde(default)]
    fail_attempts: i32,
    /// Write a `diagnostic_effect` row in the completion transaction.
    #[serde(default)]
    effect: bool,
    /// Spin on the CPU in `spawn_blocking` instead of sleeping on tokio.
    #[serde(default)]
    cpu: bool,
    /// Anything else a caller wants to carry (e.g. batch ids).
    #[serde(default, rename = "batch_id")]
    _batch_id: Option<i64>,
}

/// Sleeps, optionally fails, optionally writes a diagnostic effect: the test job.
#[derive(Debug)]
pub struct Sleep;

struct Effect {
    job_id: i64,
    attempt: i32,
    worker_id: String,
}

impl CommitResults for Effect {
    fn commit<'c>(
        self: Box<Self>,
        tx: &'c mut PgConnection,
    ) -> BoxFuture<'c, Result<Option<Value>, DbError>> {
        Box::pin(async move {
            db::queue::record_diagnostic_effect(tx, self.job_id, self.attempt, &self.worker_id)
                .await?;
            Ok(Some(serde_json::json!({ "attempt": self.attempt })))
        })
    }
}

impl JobHandler for Sleep {
    fn run(&self, ctx: Arc<JobContext>) -> BoxFuture<'static, Result<Completion, JobFailure>> {
        Box::pin(async move {
            let args: SleepArgs = serde_json::from_value(ctx.job.args.clone())
                .map_err(|e| JobFailure::Permanent(format!("sleep: bad args: {e}")))?;
            let total = Duration::from_millis(args.ms);
            if args.cpu {
                let cancel = ctx.cancel.clone();
                let finished = tokio::task::spawn_blocking(move || {
                    let start = std::time::Instant::now();
                    while start.elapsed() < total {
                        if cancel.is_set() {
                            return false;
                        }
                        std::hint::spin_loop();
                    }
                    true
                })
                .await
                .map_err(|e| JobFailure::Retryable(format!("sleep: {e}")))?;
                if !finished {
                    return Err(JobFailure::Stopped);
                }
            } else {
                let start = tokio::time::Instant::now();
                while start.elapsed() < total {
                    if ctx.cancel.is_set() {
                        return Err(JobFailure::Stopped);
                    }
                    let left = total.saturating_sub(start.elapsed());
                    tokio::time::sleep(left.min(Duration::from_millis(20))).await;
                    ctx.set_progress(serde_json::json!({
                        "fraction": (start.elapsed().as_secs_f64() / total.as_secs_f64()).min(1.0)
                    }));
                }
            }
            if ctx.job.attempt <= args.fail_attempts {
                return Err(JobFailure::Retryable(format!(
                    "sleep: failing attempt {} of the first {} on purpose",
                    ctx.job.attempt, args.fail_attempts
                )));
            }
            if args.effect {
                Ok(Completion::Commit(Box::new(Effect {
                    job_id: ctx.job.id,
                    attempt: ctx.job.attempt,
                    worker_id: ctx.worker_id.clone(),
                })))
            } else {
                Ok(Completion::Done)
            }
        })
    }
}
