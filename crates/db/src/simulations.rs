//! WERAN simulations run as jobs (`migrations/0012_simulations.sql`): created with
//! their job in one transaction, completed with their summary and results prefix in
//! the job's completion transaction. Their state is their job's.

use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use sqlx::{PgConnection, PgExecutor};

use crate::DbError;
use crate::queue::{self, NewJob};

/// Job kind of a simulation.
pub const SIMULATE_KIND: &str = "simulate";
/// Attempts of a simulation's job: a solver failure is permanent (the job fails at
/// once); these are for a blob store or database out of reach.
pub const SIMULATE_MAX_ATTEMPTS: i32 = 5;

/// The arguments of a `simulate` job.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimulateJob {
    pub simulation_id: i64,
}

#[derive(Debug, Clone, sqlx::FromRow)]
pub struct SimulationRecord {
    pub id: i64,
    /// The scenario as submitted (checked before it was stored).
    pub scenario: Value,
    pub job_id: Option<i64>,
    pub owner_token_id: Option<i64>,
    pub created_at: DateTime<Utc>,
    pub finished_at: Option<DateTime<Utc>>,
    /// `weran::Summary` once done.
    pub summary: Option<Value>,
    /// The blob folder of its results once done.
    pub results_prefix: Option<String>,
}

/// The blobs of a simulation's results, under its [`results_prefix`]: the CSVs exactly
/// as `squatwatch simulate` writes them, and the same series and spectrum as JSON
/// columns.
pub const SERIES_CSV: &str = "series.csv";
pub const SERIES_JSON: &str = "series.json";
pub const SPECTRUM_CSV: &str = "spectrum.csv";
pub const SPECTRUM_JSON: &str = "spectrum.json";

/// The blob folder of simulation `id`'s results.
pub fn results_prefix(id: i64) -> String {
    format!("simulations/{id}")
}

/// Stores a simulation and queues its job, in the caller's transaction; its id and
/// the job's.
pub async fn create(
    tx: &mut PgConnection,
    scenario: &Value,
    owner_token_id: i64,
) -> Result<(i64, i64), DbError> {
    let (id,): (i64,) = sqlx::query_as(
        "INSERT INTO simulation (scenario, owner_token_id) VALUES ($1, $2) RETURNING id",
    )
    .bind(crate::storable_json(scenario).as_ref())
    .bind(owner_token_id)
    .fetch_one(&mut *tx)
    .await?;
    let job = NewJob::new(SIMULATE_KIND, json!(SimulateJob { simulation_id: id }))
        .unique_key(format!("{SIMULATE_KIND}:{id}"))
        .max_attempts(SIMULATE_MAX_ATTEMPTS);
    let job_id = queue::enqueue(tx, &job).await?;
    sqlx::query("UPDATE simulation SET job_id = $2 WHERE id = $1")
        .bind(id)
        .bind(job_id)
        .execute(&mut *tx)
        .await?;
    Ok((id, job_id))
}

pub async fn get(db: impl PgExecutor<'_>, id: i64) -> Result<Option<SimulationRecord>, DbError> {
    Ok(sqlx::query_as::<_, SimulationRecord>(
        "SELECT id, scenario, job_id, owner_token_id, created_at, finished_at, summary, \
                results_prefix FROM simulation WHERE id = $1",
    )
    .bind(id)
    .fetch_optional(db)
    .await?)
}

/// How many simulations had their Green's functions from each origin.
pub async fn green_origin_counts(db: impl PgExecutor<'_>) -> Result<Vec<(String, i64)>, DbError> {
    Ok(sqlx::query_as(
        "SELECT green_origin, count(*) FROM simulation WHERE green_origin IS NOT NULL \
          GROUP BY green_origin ORDER BY green_origin",
    )
    .fetch_all(db)
    .await?)
}

/// Records a simulation's results, in its job's completion transaction (a re-run
/// after a crash writes the same, once).
pub async fn complete(
    tx: &mut PgConnection,
    id: i64,
    summary: &Value,
    prefix: &str,
    green_origin: &str,
) -> Result<(), DbError> {
    sqlx::query(
        "UPDATE simulation SET summary = $2, results_prefix = $3, finished_at = now(), \
                green_origin = $4 WHERE id = $1",
    )
    .bind(id)
    .bind(crate::storable_json(summary).as_ref())
    .bind(prefix)
    .bind(green_origin)
    .execute(&mut *tx)
    .await?;
    Ok(())
}
