//! Parameter studies (`migrations/0013_studies.sql`): a study, one simulation per case,
//! each case's `simulate` job a member of one fan-out batch whose `study_reduce` job
//! builds the table once every case has ended (completed, failed or cancelled). A
//! study's progress is its cases' jobs'.

use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use sqlx::{PgConnection, PgExecutor, PgPool};

use crate::DbError;
use crate::queue::{self, JobState, NewJob};
use crate::simulations::{SIMULATE_KIND, SIMULATE_MAX_ATTEMPTS, SimulateJob};

/// Job kind that builds a study's table.
pub const REDUCE_KIND: &str = "study_reduce";

/// The arguments of a `study_reduce` job (the batch adds its `batch_id`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReduceJob {
    pub study_id: i64,
    #[serde(default)]
    pub batch_id: Option<i64>,
}

/// The blobs of a study's results, under its [`results_prefix`].
pub const TABLE_JSON: &str = "table.json";
pub const TABLE_CSV: &str = "table.csv";
pub const PLOTS_JSON: &str = "plots.json";

/// The blob folder of study `id`'s results.
pub fn results_prefix(id: i64) -> String {
    format!("studies/{id}")
}

#[derive(Debug, Clone, sqlx::FromRow)]
pub struct StudyRecord {
    pub id: i64,
    pub definition: Value,
    /// The axes' paths, in order.
    pub axes: Value,
    pub n_cases: i32,
    pub owner_token_id: Option<i64>,
    pub batch_id: Option<i64>,
    pub reduce_job_id: Option<i64>,
    pub created_at: DateTime<Utc>,
    pub finished_at: Option<DateTime<Utc>>,
    pub results_prefix: Option<String>,
}

impl StudyRecord {
    pub fn axis_names(&self) -> Vec<String> {
        serde_json::from_value(self.axes.clone()).unwrap_or_default()
    }
}

/// One case to create: its coordinates on the axes and its whole scenario.
#[derive(Debug, Clone)]
pub struct NewCase {
    pub coordinates: Vec<f64>,
    pub scenario: Value,
}

/// Stores a study and its cases and queues their batch, in the caller's transaction;
/// the study's id.
pub async fn create(
    tx: &mut PgConnection,
    definition: &Value,
    axes: &[String],
    cases: &[NewCase],
    owner_token_id: i64,
) -> Result<i64, DbError> {
    let n = i32::try_from(cases.len()).map_err(|_| DbError::Invalid("too many cases".into()))?;
    let (id,): (i64,) = sqlx::query_as(
        "INSERT INTO study (definition, axes, n_cases, owner_token_id) VALUES ($1, $2, $3, $4)
         RETURNING id",
    )
    .bind(crate::storable_json(definition).as_ref())
    .bind(json!(axes))
    .bind(n)
    .bind(owner_token_id)
    .fetch_one(&mut *tx)
    .await?;
    let scenarios: Vec<Value> = cases
        .iter()
        .map(|c| crate::storable_json(&c.scenario).into_owned())
        .collect();
    let coordinates: Vec<Value> = cases.iter().map(|c| json!(c.coordinates)).collect();
    let stored = sqlx::query(
        "INSERT INTO simulation (scenario, owner_token_id, study_id, case_index, coordinates)
         SELECT s, $2, $3, (i - 1)::integer, c
           FROM unnest($1::jsonb[], $4::jsonb[]) WITH ORDINALITY AS t(s, c, i)",
    )
    .bind(&scenarios)
    .bind(owner_token_id)
    .bind(id)
    .bind(&coordinates)
    .execute(&mut *tx)
    .await?;
    if stored.rows_affected() != cases.len() as u64 {
        return Err(DbError::Invalid(format!("study {id}: cases not stored")));
    }
    let sim_ids: Vec<i64> =
        sqlx::query_scalar("SELECT id FROM simulation WHERE study_id = $1 ORDER BY case_index")
            .bind(id)
            .fetch_all(&mut *tx)
            .await?;
    let members: Vec<NewJob> = sim_ids
        .iter()
        .map(|&s| {
            NewJob::new(SIMULATE_KIND, json!(SimulateJob { simulation_id: s }))
                .unique_key(format!("{SIMULATE_KIND}:{s}"))
                .max_attempts(SIMULATE_MAX_ATTEMPTS)
        })
        .collect();
    let reduce = NewJob::new(REDUCE_KIND, json!({ "study_id": id }))
        .unique_key(format!("{REDUCE_KIND}:{id}"))
        .max_attempts(SIMULATE_MAX_ATTEMPTS);
    let batch = queue::enqueue_batch(tx, &members, &reduce).await?;
    sqlx::query(
        "UPDATE simulation s SET job_id = t.job
           FROM unnest($1::bigint[], $2::bigint[]) AS t(sim, job) WHERE s.id = t.sim",
    )
    .bind(&sim_ids)
    .bind(&batch.member_ids)
    .execute(&mut *tx)
    .await?;
    sqlx::query("UPDATE study SET batch_id = $2, reduce_job_id = $3 WHERE id = $1")
        .bind(id)
        .bind(batch.batch_id)
        .bind(batch.reduce_job_id)
        .execute(&mut *tx)
        .await?;
    Ok(id)
}

pub async fn get(db: impl PgExecutor<'_>, id: i64) -> Result<Option<StudyRecord>, DbError> {
    Ok(sqlx::query_as::<_, StudyRecord>(
        "SELECT id, definition, axes, n_cases, owner_token_id, batch_id, reduce_job_id, \
                created_at, finished_at, results_prefix FROM study WHERE id = $1",
    )
    .bind(id)
    .fetch_optional(db)
    .await?)
}

/// How far a study's cases are.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct CaseCounts {
    pub total: i64,
    pub done: i64,
    pub failed: i64,
    pub cancelled: i64,
    pub running: i64,
    pub queued: i64,
}

pub async fn case_counts(db: impl PgExecutor<'_>, study_id: i64) -> Result<CaseCounts, DbError> {
    let rows: Vec<(JobState, i64)> = sqlx::query_as(
        "SELECT j.state, count(*) FROM simulation s JOIN job j ON j.id = s.job_id
          WHERE s.study_id = $1 GROUP BY j.state",
    )
    .bind(study_id)
    .fetch_all(db)
    .await?;
    let mut c = CaseCounts::default();
    for (state, n) in rows {
        c.total += n;
        match state {
            JobState::Completed => c.done += n,
            JobState::Discarded => c.failed += n,
            JobState::Cancelled => c.cancelled += n,
            JobState::Running => c.running += n,
            _ => c.queued += n,
        }
    }
    Ok(c)
}

/// How one case ended, for the study table.
#[derive(Debug, Clone, sqlx::FromRow)]
pub struct CaseRow {
    pub case_index: i32,
    pub coordinates: Value,
    pub summary: Option<Value>,
    pub job_state: Option<JobState>,
    /// The last error of its job.
    pub error: Option<String>,
}

/// Every case of a study, in order.
pub async fn cases(db: impl PgExecutor<'_>, study_id: i64) -> Result<Vec<CaseRow>, DbError> {
    Ok(sqlx::query_as::<_, CaseRow>(
        "SELECT s.case_index, s.coordinates, s.summary, j.state AS job_state,
                j.errors -> -1 ->> 'error' AS error
           FROM simulation s LEFT JOIN job j ON j.id = s.job_id
          WHERE s.study_id = $1 ORDER BY s.case_index",
    )
    .bind(study_id)
    .fetch_all(db)
    .await?)
}

/// A case as training reads it: its scenario and, once it ran, its ABA's recording.
#[derive(Debug, Clone, sqlx::FromRow)]
pub struct TrainingCase {
    pub simulation_id: i64,
    pub case_index: i32,
    /// The case's whole scenario (checked before it was queued).
    pub scenario: Value,
    /// Whether it ran to its end (its summary is stored).
    pub done: bool,
    #[sqlx(flatten)]
    pub aba: crate::simulations::AbaColumns,
    #[sqlx(flatten)]
    pub results: crate::simulations::ResultsAt,
}

/// Every case of a study with its scenario and recording, in order.
pub async fn training_cases(
    db: impl PgExecutor<'_>,
    study_id: i64,
) -> Result<Vec<TrainingCase>, DbError> {
    Ok(sqlx::query_as::<_, TrainingCase>(
        "SELECT id AS simulation_id, case_index, scenario, summary IS NOT NULL AS done, \
                aba_digest, aba_sample_rate_hz, aba_samples, aba_envelope_levels, \
                results_prefix, results_layout \
           FROM simulation WHERE study_id = $1 ORDER BY case_index",
    )
    .bind(study_id)
    .fetch_all(db)
    .await?)
}

/// Records that a study's table is built, in its reduce job's completion transaction.
pub async fn complete(tx: &mut PgConnection, id: i64, prefix: &str) -> Result<(), DbError> {
    sqlx::query("UPDATE study SET finished_at = now(), results_prefix = $2 WHERE id = $1")
        .bind(id)
        .bind(prefix)
        .execute(&mut *tx)
        .await?;
    Ok(())
}

/// Cancels a study: its table job and every case not ended yet.
pub async fn cancel(pool: &PgPool, study: &StudyRecord) -> Result<u64, DbError> {
    match study.batch_id {
        Some(b) => queue::cancel_batch(pool, b).await,
        None => Ok(0),
    }
}
