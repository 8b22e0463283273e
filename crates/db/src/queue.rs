//! The Postgres job queue.
//!
//! Life of a job: `available` → (claim) `running` → `completed` | back to `available`
//! with a backoff (failure with attempts left, expired lease, lease handed back) |
//! `discarded` (attempts exhausted) | `cancelled`. A batch's reduce job starts
//! `blocked` and is released by a trigger when its last member becomes final.
//!
//! Every transition out of `running` is conditioned on the lease token of the claim,
//! so a worker that lost its lease (crashed, paused, partitioned) cannot complete, fail
//! or release a job that another worker has since claimed: its statement matches no
//! row and, for completion, its whole transaction (with the job's results) rolls back.

use std::time::Duration;

use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use sqlx::{PgConnection, PgExecutor, PgPool};
use uuid::Uuid;

use crate::DbError;

/// The channel of `LISTEN`; payload is the queue name.
pub const NOTIFY_CHANNEL: &str = "squatwatch_job";

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, sqlx::Type)]
#[sqlx(type_name = "job_state", rename_all = "lowercase")]
#[serde(rename_all = "lowercase")]
pub enum JobState {
    Available,
    Running,
    Completed,
    Discarded,
    Cancelled,
    Blocked,
}

impl JobState {
    pub fn is_final(self) -> bool {
        matches!(self, Self::Completed | Self::Discarded | Self::Cancelled)
    }
}

/// A job to enqueue. `args` holds ids and blob keys, never payloads.
#[derive(Debug, Clone)]
pub struct NewJob {
    pub kind: String,
    pub queue: String,
    pub args: Value,
    pub priority: i16,
    pub max_attempts: i32,
    pub scheduled_at: Option<DateTime<Utc>>,
    pub unique_key: Option<String>,
}

impl NewJob {
    pub fn new(kind: impl Into<String>, args: Value) -> Self {
        NewJob {
            kind: kind.into(),
            queue: "default".into(),
            args,
            priority: 0,
            max_attempts: 5,
            scheduled_at: None,
            unique_key: None,
        }
    }
    pub fn queue(mut self, queue: impl Into<String>) -> Self {
        self.queue = queue.into();
        self
    }
    pub fn max_attempts(mut self, n: i32) -> Self {
        self.max_attempts = n;
        self
    }
    pub fn priority(mut self, p: i16) -> Self {
        self.priority = p;
        self
    }
    pub fn unique_key(mut self, key: impl Into<String>) -> Self {
        self.unique_key = Some(key.into());
        self
    }
    pub fn scheduled_at(mut self, at: DateTime<Utc>) -> Self {
        self.scheduled_at = Some(at);
        self
    }
}

/// One entry of a job's error history.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct JobError {
    pub attempt: i32,
    pub at: DateTime<Utc>,
    pub error: String,
}

/// A job row as stored.
#[derive(Debug, Clone, sqlx::FromRow, Serialize)]
pub struct JobRecord {
    pub id: i64,
    pub kind: String,
    pub queue: String,
    pub state: JobState,
    pub priority: i16,
    pub args: Value,
    pub attempt: i32,
    pub max_attempts: i32,
    pub scheduled_at: DateTime<Utc>,
    pub created_at: DateTime<Utc>,
    pub attempted_at: Option<DateTime<Utc>>,
    pub finalized_at: Option<DateTime<Utc>>,
    #[serde(skip)]
    pub lease_token: Option<Uuid>,
    pub lease_expires_at: Option<DateTime<Utc>>,
    pub heartbeat_at: Option<DateTime<Utc>>,
    pub worker_id: Option<String>,
    pub progress: Option<Value>,
    pub result: Option<Value>,
    pub errors: Value,
    pub unique_key: Option<String>,
    pub batch_id: Option<i64>,
    pub cancel_requested: bool,
}

impl JobRecord {
    pub fn error_history(&self) -> Vec<JobError> {
        serde_json::from_value(self.errors.clone()).unwrap_or_default()
    }
}

/// A claimed job: what a worker needs to run it and to prove its lease.
#[derive(Debug, Clone, sqlx::FromRow)]
pub struct ClaimedJob {
    pub id: i64,
    pub kind: String,
    pub queue: String,
    pub args: Value,
    pub attempt: i32,
    pub max_attempts: i32,
    pub lease_token: Uuid,
    pub batch_id: Option<i64>,
}

impl ClaimedJob {
    pub fn lease(&self) -> Lease {
        Lease {
            job_id: self.id,
            token: self.lease_token,
        }
    }
}

/// Proof of the current claim of a job.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Lease {
    pub job_id: i64,
    pub token: Uuid,
}

fn interval(d: Duration) -> sqlx::postgres::types::PgInterval {
    sqlx::postgres::types::PgInterval {
        months: 0,
        days: 0,
        microseconds: i64::try_from(d.as_micros()).unwrap_or(i64::MAX),
    }
}

/// Enqueues a job, inside the caller's transaction if given one (an enqueue in a
/// rolled-back transaction never becomes visible). With a unique key that an
/// unfinished job already holds, returns that job's id instead of inserting.
pub async fn enqueue(conn: &mut PgConnection, job: &NewJob) -> Result<i64, DbError> {
    insert_job(conn, job, "available").await
}

async fn insert_job(
    conn: &mut PgConnection,
    job: &NewJob,
    state: &'static str,
) -> Result<i64, DbError> {
    let inserted: Option<(i64,)> = sqlx::query_as(
        "INSERT INTO job (kind, queue, state, priority, args, max_attempts, scheduled_at, unique_key)
         VALUES ($1, $2, $3::job_state, $4, $5, $6, coalesce($7, now()), $8)
         ON CONFLICT (unique_key) WHERE unique_key IS NOT NULL AND state IN ('available', 'running', 'blocked')
         DO NOTHING
         RETURNING id",
    )
    .bind(&job.kind)
    .bind(&job.queue)
    .bind(state)
    .bind(job.priority)
    .bind(&job.args)
    .bind(job.max_attempts)
    .bind(job.scheduled_at)
    .bind(&job.unique_key)
    .fetch_optional(&mut *conn)
    .await?;
    if let Some((id,)) = inserted {
        return Ok(id);
    }
    let (id,): (i64,) = sqlx::query_as(
        "SELECT id FROM job WHERE unique_key = $1 AND state IN ('available', 'running', 'blocked')",
    )
    .bind(&job.unique_key)
    .fetch_one(&mut *conn)
    .await?;
    Ok(id)
}

/// [`enqueue`] for many jobs in one statement, each with a unique key: the ids in
/// `jobs`' order, a key already queued (or running, or blocked) giving that job's id, as
/// [`enqueue`] does. A thousand trips' processing is then one round trip, not a
/// thousand, inside the transaction that holds the activation lock.
pub async fn enqueue_unique_many(
    conn: &mut PgConnection,
    jobs: &[NewJob],
) -> Result<Vec<i64>, DbError> {
    if let Some(i) = jobs.iter().position(|j| j.unique_key.is_none()) {
        return Err(DbError::Invalid(format!(
            "enqueue_unique_many: job {i} has no unique key"
        )));
    }
    insert_available(conn, jobs, None).await
}

/// Inserts `jobs` as available, members of `batch_id` if given, in one statement: the
/// ids in `jobs`' order. A job whose unique key is already queued (or running, or
/// blocked) is not inserted and gives that job's id.
async fn insert_available(
    conn: &mut PgConnection,
    jobs: &[NewJob],
    batch_id: Option<i64>,
) -> Result<Vec<i64>, DbError> {
    let column = |f: fn(&NewJob) -> String| jobs.iter().map(f).collect::<Vec<String>>();
    let (kinds, queues) = (column(|j| j.kind.clone()), column(|j| j.queue.clone()));
    let priorities: Vec<i16> = jobs.iter().map(|j| j.priority).collect();
    let args: Vec<&Value> = jobs.iter().map(|j| &j.args).collect();
    let attempts: Vec<i32> = jobs.iter().map(|j| j.max_attempts).collect();
    let scheduled: Vec<Option<DateTime<Utc>>> = jobs.iter().map(|j| j.scheduled_at).collect();
    let keys: Vec<Option<String>> = jobs.iter().map(|j| j.unique_key.clone()).collect();
    // Each row draws its id before the insert, so an inserted row is found by it (a
    // keyless job has nothing else to be found by). The insert's own rows are not in
    // the statement's snapshot of `job`: a key is either inserted now (`ins`) or was
    // queued before (`old`), never both.
    let ids: Vec<(Option<i64>,)> = sqlx::query_as(
        "WITH input AS MATERIALIZED (
             SELECT i.*, nextval(pg_get_serial_sequence('job', 'id')) AS new_id
               FROM unnest($1::text[], $2::text[], $3::smallint[], $4::jsonb[],
                           $5::int[], $6::timestamptz[], $7::text[])
                    WITH ORDINALITY
                    AS i(kind, queue, priority, args, max_attempts, scheduled_at, unique_key, ord)
         ), ins AS (
             INSERT INTO job (id, kind, queue, state, priority, args, max_attempts,
                              scheduled_at, unique_key, batch_id)
             OVERRIDING SYSTEM VALUE
             SELECT new_id, kind, queue, 'available', priority, args, max_attempts,
                    coalesce(scheduled_at, now()), unique_key, $8
               FROM input ORDER BY ord
             ON CONFLICT (unique_key) WHERE unique_key IS NOT NULL AND state IN ('available', 'running', 'blocked')
             DO NOTHING
             RETURNING id
         )
         SELECT coalesce(ins.id, old.id)
           FROM input
           LEFT JOIN ins ON ins.id = input.new_id
           LEFT JOIN job old ON old.unique_key = input.unique_key
                            AND old.state IN ('available', 'running', 'blocked')
          ORDER BY input.ord",
    )
    .bind(&kinds)
    .bind(&queues)
    .bind(&priorities)
    .bind(&args)
    .bind(&attempts)
    .bind(&scheduled)
    .bind(&keys)
    .bind(batch_id)
    .fetch_all(&mut *conn)
    .await?;
    // A key another transaction queued and committed while this insert waited on it is
    // in neither (the statement's snapshot predates that commit); a new statement sees it.
    let missing: Vec<&String> = ids
        .iter()
        .zip(&keys)
        .filter_map(|((id,), key)| if id.is_none() { key.as_ref() } else { None })
        .collect();
    let mut late = std::collections::HashMap::new();
    if !missing.is_empty() {
        let rows: Vec<(String, i64)> = sqlx::query_as(
            "SELECT unique_key, id FROM job
              WHERE unique_key = ANY($1) AND state IN ('available', 'running', 'blocked')",
        )
        .bind(&missing)
        .fetch_all(&mut *conn)
        .await?;
        late.extend(rows);
    }
    ids.into_iter()
        .zip(&keys)
        .map(|((id,), key)| {
            id.or_else(|| key.as_ref().and_then(|k| late.get(k).copied()))
                .ok_or_else(|| {
                    DbError::Invalid(format!("job {key:?} was neither queued nor found"))
                })
        })
        .collect()
}

/// Enqueues many jobs in one statement (bulk loading, benchmarks). No unique keys.
pub async fn enqueue_many(
    conn: impl PgExecutor<'_>,
    kind: &str,
    queue: &str,
    args: &[Value],
) -> Result<u64, DbError> {
    let done = sqlx::query(
        "INSERT INTO job (kind, queue, args) SELECT $1, $2, a FROM unnest($3::jsonb[]) AS a",
    )
    .bind(kind)
    .bind(queue)
    .bind(args)
    .execute(conn)
    .await?;
    Ok(done.rows_affected())
}

/// Ids of a fan-out batch.
#[derive(Debug, Clone)]
pub struct BatchIds {
    pub batch_id: i64,
    pub reduce_job_id: i64,
    pub member_ids: Vec<i64>,
}

/// Enqueues a batch: `members` run in parallel; `reduce` stays `blocked` until every
/// member is final (completed, discarded or cancelled), then runs exactly once. The
/// reduce job's args gain `"batch_id"`.
pub async fn enqueue_batch(
    conn: &mut PgConnection,
    members: &[NewJob],
    reduce: &NewJob,
) -> Result<BatchIds, DbError> {
    if members.is_empty() {
        return Err(DbError::Invalid("a batch needs at least one member".into()));
    }
    let total = i32::try_from(members.len())
        .map_err(|_| DbError::Invalid("a batch has at most 2^31 members".into()))?;
    let reduce_job_id = insert_job(conn, reduce, "blocked").await?;
    let (batch_id,): (i64,) = sqlx::query_as(
        "INSERT INTO job_batch (reduce_job_id, total, remaining) VALUES ($1, $2, $2) RETURNING id",
    )
    .bind(reduce_job_id)
    .bind(total)
    .fetch_one(&mut *conn)
    .await?;
    sqlx::query(
        "UPDATE job SET args = args || jsonb_build_object('batch_id', $2::bigint) WHERE id = $1",
    )
    .bind(reduce_job_id)
    .bind(batch_id)
    .execute(&mut *conn)
    .await?;
    // One statement for every member: a thousand-case study is one round trip.
    let member_ids = insert_available(conn, members, Some(batch_id)).await?;
    Ok(BatchIds {
        batch_id,
        reduce_job_id,
        member_ids,
    })
}

/// Claims up to `limit` runnable jobs of `queues`, in priority then schedule order.
///
/// `FOR UPDATE SKIP LOCKED` in a materialised CTE makes concurrent claimers take
/// disjoint rows without waiting; the outer `UPDATE` gives each a fresh lease token.
///
/// Each queue is read by its own ordered scan of `job_runnable_idx` (`queue = q.name`
/// in a lateral subquery) and the heads are merged: with `queue = ANY($1)` PostgreSQL
/// 15 cannot use the index order and sorts every available row instead (16 ms per
/// claim with 20,000 queued, against 0.06 ms). With several queues a claim briefly
/// locks up to `limit` rows of each and keeps the `limit` first; the rest are
/// unlocked at its commit, untouched.
///
/// The claim commits with `synchronous_commit = off` (set for its own implicit
/// transaction only, when it updates a row): it is visible at once but does not wait
/// for its WAL flush (one fsync, several ms on this machine's disk, which
/// otherwise bounds both claim throughput and wake-up latency). This loses nothing
/// that matters: WAL is flushed in order, so any later durable commit (a completion,
/// a failure, a job's results) makes the claim durable first; and a claim lost in a
/// server crash leaves the job `available`, so it runs again (at-least-once) while
/// the lost lease token matches no row and the old run can complete nothing.
pub async fn claim(
    pool: &PgPool,
    queues: &[String],
    limit: u32,
    lease: Duration,
    worker_id: &str,
) -> Result<Vec<ClaimedJob>, DbError> {
    let jobs = sqlx::query_as::<_, ClaimedJob>(
        "WITH picked AS MATERIALIZED (
             SELECT c.id FROM unnest($1::text[]) AS q(name)
             CROSS JOIN LATERAL (
                 SELECT id, priority, scheduled_at FROM job
                  WHERE state = 'available' AND queue = q.name AND scheduled_at <= now()
                  ORDER BY priority, scheduled_at, id
                  LIMIT $2
                  FOR UPDATE SKIP LOCKED
             ) c
             ORDER BY c.priority, c.scheduled_at, c.id
             LIMIT $2
         )
         UPDATE job j
            SET state = 'running', attempt = j.attempt + 1, lease_token = gen_random_uuid(),
                lease_expires_at = now() + $3, heartbeat_at = now(), attempted_at = now(),
                worker_id = $4
           FROM picked
          WHERE j.id = picked.id
            -- Scoped to this statement's own transaction; read at its commit.
            AND set_config('synchronous_commit', 'off', true) IS NOT NULL
         RETURNING j.id, j.kind, j.queue, j.args, j.attempt, j.max_attempts, j.lease_token, j.batch_id",
    )
    .bind(queues)
    .bind(i64::from(limit))
    .bind(interval(lease))
    .bind(worker_id)
    .fetch_all(pool)
    .await?;
    Ok(jobs)
}

/// What a heartbeat learned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Heartbeat {
    /// The lease was extended; `cancel_requested` says whether to stop.
    Alive { cancel_requested: bool },
    /// No row matched: the lease expired and was rescued, or the job was finalised
    /// elsewhere. The job must stop and write nothing.
    LeaseLost,
}

/// Extends the lease and optionally records progress.
pub async fn heartbeat(
    pool: &PgPool,
    lease: Lease,
    lease_duration: Duration,
    progress: Option<&Value>,
) -> Result<Heartbeat, DbError> {
    let row: Option<(bool,)> = sqlx::query_as(
        "UPDATE job SET lease_expires_at = now() + $3, heartbeat_at = now(),
                        progress = coalesce($4, progress)
          WHERE id = $1 AND lease_token = $2 AND state = 'running'
         RETURNING cancel_requested",
    )
    .bind(lease.job_id)
    .bind(lease.token)
    .bind(interval(lease_duration))
    .bind(progress)
    .fetch_optional(pool)
    .await?;
    Ok(match row {
        Some((cancel_requested,)) => Heartbeat::Alive { cancel_requested },
        None => Heartbeat::LeaseLost,
    })
}

/// Marks the job completed inside the caller's transaction, which also holds the job's
/// results. Returns [`DbError::LeaseLost`] when the token is stale; the caller must then
/// roll back (dropping the transaction does), so the results vanish with it.
pub async fn complete(
    tx: &mut PgConnection,
    lease: Lease,
    result: Option<&Value>,
) -> Result<(), DbError> {
    let done = sqlx::query(
        "UPDATE job SET state = 'completed', finalized_at = now(), lease_token = NULL,
                        lease_expires_at = NULL, result = $3
          WHERE id = $1 AND lease_token = $2 AND state = 'running'",
    )
    .bind(lease.job_id)
    .bind(lease.token)
    .bind(result)
    .execute(&mut *tx)
    .await?;
    if done.rows_affected() == 1 {
        Ok(())
    } else {
        Err(DbError::LeaseLost {
            job_id: lease.job_id,
        })
    }
}

/// Completes many result-less jobs in one statement (the batched completer of the
/// worker, as in River). Returns the ids actually completed; the others had lost
/// their lease.
pub async fn complete_many(pool: &PgPool, leases: &[Lease]) -> Result<Vec<i64>, DbError> {
    let ids: Vec<i64> = leases.iter().map(|l| l.job_id).collect();
    let tokens: Vec<Uuid> = leases.iter().map(|l| l.token).collect();
    let rows: Vec<(i64,)> = sqlx::query_as(
        "UPDATE job j SET state = 'completed', finalized_at = now(), lease_token = NULL,
                          lease_expires_at = NULL
           FROM unnest($1::bigint[], $2::uuid[]) AS l(id, token)
          WHERE j.id = l.id AND j.lease_token = l.token AND j.state = 'running'
         RETURNING j.id",
    )
    .bind(&ids)
    .bind(&tokens)
    .fetch_all(pool)
    .await?;
    Ok(rows.into_iter().map(|(id,)| id).collect())
}

/// Retry policy: exponential backoff with jitter.
///
/// delay(attempt) = min(max, base · 2^(attempt−1)) · (1 + j), j uniform in
/// [−jitter, +jitter]. With jitter < 1/3 successive delays still strictly grow.
#[derive(Debug, Clone, Copy)]
pub struct RetryPolicy {
    pub base: Duration,
    pub max: Duration,
    pub jitter: f64,
}

impl Default for RetryPolicy {
    fn default() -> Self {
        RetryPolicy {
            base: Duration::from_secs(2),
            max: Duration::from_secs(3600),
            jitter: 0.1,
        }
    }
}

impl RetryPolicy {
    pub fn delay(&self, attempt: i32) -> Duration {
        let exp = attempt.saturating_sub(1).clamp(0, 40);
        let nominal = self.base.saturating_mul(1u32 << exp.min(31)).min(self.max);
        let j = self.jitter.clamp(0.0, 0.3);
        let factor = 1.0 + (rand::random::<f64>() * 2.0 - 1.0) * j;
        nominal.mul_f64(factor)
    }
}

/// What happened to a failed job.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FailOutcome {
    /// Scheduled again after the delay.
    Retrying { delay: Duration },
    /// Attempts exhausted (or a permanent error): discarded with its errors kept.
    Discarded,
    /// The lease was lost meanwhile; nothing changed.
    LeaseLost,
}

/// Records a failed attempt; retries after the policy's delay while attempts remain,
/// otherwise (or when `permanent`) discards the job. The error is appended to the
/// job's history either way.
pub async fn fail(
    pool: &PgPool,
    lease: Lease,
    attempt: i32,
    error: &str,
    permanent: bool,
    policy: &RetryPolicy,
) -> Result<FailOutcome, DbError> {
    let delay = policy.delay(attempt);
    let row: Option<(JobState,)> = sqlx::query_as(
        "UPDATE job SET
             state = CASE WHEN $5 OR attempt >= max_attempts THEN 'discarded'::job_state
                          ELSE 'available'::job_state END,
             scheduled_at = CASE WHEN $5 OR attempt >= max_attempts THEN scheduled_at
                                 ELSE now() + $4 END,
             finalized_at = CASE WHEN $5 OR attempt >= max_attempts THEN now() END,
             errors = errors || jsonb_build_array(jsonb_build_object(
                 'attempt', attempt, 'at', now(), 'error', $3::text)),
             lease_token = NULL, lease_expires_at = NULL
          WHERE id = $1 AND lease_token = $2 AND state = 'running'
         RETURNING state",
    )
    .bind(lease.job_id)
    .bind(lease.token)
    .bind(error)
    .bind(interval(delay))
    .bind(permanent)
    .fetch_optional(pool)
    .await?;
    Ok(match row {
        None => FailOutcome::LeaseLost,
        Some((JobState::Discarded,)) => FailOutcome::Discarded,
        Some(_) => FailOutcome::Retrying { delay },
    })
}

/// Hands a lease back without counting the attempt (graceful shutdown).
pub async fn release(pool: &PgPool, lease: Lease) -> Result<bool, DbError> {
    let done = sqlx::query(
        "UPDATE job SET state = 'available', attempt = greatest(attempt - 1, 0),
                        scheduled_at = now(), lease_token = NULL, lease_expires_at = NULL
          WHERE id = $1 AND lease_token = $2 AND state = 'running'",
    )
    .bind(lease.job_id)
    .bind(lease.token)
    .execute(pool)
    .await?;
    Ok(done.rows_affected() == 1)
}

/// What a cancellation request did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CancelOutcome {
    /// The job had not started (or was blocked): now cancelled.
    Cancelled,
    /// The job is running: its worker sees the flag at the next heartbeat and stops.
    Requested,
    /// The job was already final.
    AlreadyFinal,
    NotFound,
}

pub async fn cancel(pool: &PgPool, job_id: i64) -> Result<CancelOutcome, DbError> {
    let row: Option<(JobState,)> = sqlx::query_as(
        "WITH old AS (SELECT id, state FROM job WHERE id = $1 FOR UPDATE)
         UPDATE job j SET
             state = CASE WHEN old.state IN ('available', 'blocked') THEN 'cancelled'::job_state
                          ELSE j.state END,
             finalized_at = CASE WHEN old.state IN ('available', 'blocked') THEN now()
                                 ELSE j.finalized_at END,
             cancel_requested = j.cancel_requested OR old.state = 'running'
           FROM old
          WHERE j.id = old.id
         RETURNING old.state",
    )
    .bind(job_id)
    .fetch_optional(pool)
    .await?;
    Ok(match row {
        None => CancelOutcome::NotFound,
        Some((JobState::Available | JobState::Blocked,)) => CancelOutcome::Cancelled,
        Some((JobState::Running,)) => CancelOutcome::Requested,
        Some(_) => CancelOutcome::AlreadyFinal,
    })
}

/// Cancels a batch: its reduce job first (so that the members' ends do not release
/// it), then every member not final yet: waiting ones at once, running ones at their
/// next heartbeat. How many members were cancelled or asked to stop.
pub async fn cancel_batch(pool: &PgPool, batch_id: i64) -> Result<u64, DbError> {
    let mut tx = pool.begin().await?;
    sqlx::query(
        "UPDATE job SET state = 'cancelled', finalized_at = now()
          WHERE id = (SELECT reduce_job_id FROM job_batch WHERE id = $1)
            AND state IN ('available', 'blocked')",
    )
    .bind(batch_id)
    .execute(&mut *tx)
    .await?;
    sqlx::query(
        "UPDATE job SET cancel_requested = true
          WHERE id = (SELECT reduce_job_id FROM job_batch WHERE id = $1) AND state = 'running'",
    )
    .bind(batch_id)
    .execute(&mut *tx)
    .await?;
    let members = sqlx::query(
        "UPDATE job SET
             state = CASE WHEN state IN ('available', 'blocked') THEN 'cancelled'::job_state
                          ELSE state END,
             finalized_at = CASE WHEN state IN ('available', 'blocked') THEN now()
                                 ELSE finalized_at END,
             cancel_requested = cancel_requested OR state = 'running'
          WHERE batch_id = $1 AND state IN ('available', 'blocked', 'running')",
    )
    .bind(batch_id)
    .execute(&mut *tx)
    .await?;
    tx.commit().await?;
    Ok(members.rows_affected())
}

/// A running job that saw its cancel flag stops and is marked cancelled.
pub async fn acknowledge_cancel(pool: &PgPool, lease: Lease) -> Result<bool, DbError> {
    let done = sqlx::query(
        "UPDATE job SET state = 'cancelled', finalized_at = now(), lease_token = NULL,
                        lease_expires_at = NULL
          WHERE id = $1 AND lease_token = $2 AND state = 'running'",
    )
    .bind(lease.job_id)
    .bind(lease.token)
    .execute(pool)
    .await?;
    Ok(done.rows_affected() == 1)
}

/// Rescues running jobs whose lease expired (their worker died or hung): back to
/// `available` after the policy's delay for the attempt while attempts remain, as
/// after a failure (a job that kills its worker does not run again at once), else
/// `discarded`; a job whose cancellation was requested becomes `cancelled`. Returns
/// the number of rows rescued.
pub async fn rescue_expired(pool: &PgPool, policy: &RetryPolicy) -> Result<u64, DbError> {
    // RetryPolicy::delay in SQL: min(max, base · 2^(attempt−1)) · (1 + j), j uniform
    // in [−jitter, +jitter].
    let done = sqlx::query(
        "UPDATE job SET
             state = CASE WHEN cancel_requested THEN 'cancelled'::job_state
                          WHEN attempt >= max_attempts THEN 'discarded'::job_state
                          ELSE 'available'::job_state END,
             finalized_at = CASE WHEN cancel_requested OR attempt >= max_attempts THEN now() END,
             scheduled_at = now() + make_interval(secs =>
                 least($2::float8, $1::float8 * power(2::float8, least(greatest(attempt - 1, 0), 40)))
                 * (1 + $3::float8 * (2 * random() - 1))),
             errors = errors || jsonb_build_array(jsonb_build_object(
                 'attempt', attempt, 'at', now(),
                 'error', 'lease expired: worker ' || coalesce(worker_id, '?') || ' stopped heartbeating')),
             lease_token = NULL, lease_expires_at = NULL
          WHERE state = 'running' AND lease_expires_at < now()",
    )
    .bind(policy.base.as_secs_f64())
    .bind(policy.max.as_secs_f64())
    .bind(policy.jitter.clamp(0.0, 0.3))
    .execute(pool)
    .await?;
    Ok(done.rows_affected())
}

/// Deletes finished jobs older than the retention periods. Returns rows deleted.
pub async fn prune_finished(
    pool: &PgPool,
    completed_older_than: Duration,
    discarded_older_than: Duration,
) -> Result<u64, DbError> {
    let done = sqlx::query(
        "DELETE FROM job
          WHERE (state IN ('completed', 'cancelled') AND finalized_at < now() - $1)
             OR (state = 'discarded' AND finalized_at < now() - $2)",
    )
    .bind(interval(completed_older_than))
    .bind(interval(discarded_older_than))
    .execute(pool)
    .await?;
    Ok(done.rows_affected())
}

/// The job row, if it exists.
pub async fn get(conn: impl PgExecutor<'_>, job_id: i64) -> Result<Option<JobRecord>, DbError> {
    Ok(
        sqlx::query_as::<_, JobRecord>("SELECT * FROM job WHERE id = $1")
            .bind(job_id)
            .fetch_optional(conn)
            .await?,
    )
}

/// Counts of jobs per state, for metrics.
pub async fn state_counts(pool: &PgPool) -> Result<Vec<(JobState, i64)>, DbError> {
    Ok(
        sqlx::query_as("SELECT state, count(*) FROM job GROUP BY state ORDER BY state")
            .fetch_all(pool)
            .await?,
    )
}

/// The state of a batch.
#[derive(Debug, Clone, sqlx::FromRow, Serialize)]
pub struct BatchRecord {
    pub id: i64,
    pub reduce_job_id: i64,
    pub total: i32,
    pub remaining: i32,
    pub completed: i32,
    pub failed: i32,
}

pub async fn get_batch(pool: &PgPool, batch_id: i64) -> Result<Option<BatchRecord>, DbError> {
    Ok(sqlx::query_as::<_, BatchRecord>(
        "SELECT id, reduce_job_id, total, remaining, completed, failed FROM job_batch WHERE id = $1",
    )
    .bind(batch_id)
    .fetch_optional(pool)
    .await?)
}

/// Writes the diagnostic effect of the `sleep` job (inside its completion transaction).
pub async fn record_diagnostic_effect(
    tx: &mut PgConnection,
    job_id: i64,
    attempt: i32,
    worker_id: &str,
) -> Result<(), DbError> {
    sqlx::query("INSERT INTO diagnostic_effect (job_id, attempt, worker_id) VALUES ($1, $2, $3)")
        .bind(job_id)
        .bind(attempt)
        .bind(worker_id)
        .execute(tx)
        .await?;
    Ok(())
}

/// Number of diagnostic effects written per job id, for tests and checks.
pub async fn diagnostic_effect_counts(pool: &PgPool) -> Result<Vec<(i64, i64)>, DbError> {
    Ok(sqlx::query_as(
        "SELECT job_id, count(*) FROM diagnostic_effect GROUP BY job_id ORDER BY job_id",
    )
    .fetch_all(pool)
    .await?)
}
