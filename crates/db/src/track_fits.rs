//! Track fits (`migrations/0015_track_fits.sql`): created with their `fit_track` job in
//! one transaction, completed with the fit and the fitted track in the job's completion
//! transaction. Their state is their job's.

use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use sqlx::{PgConnection, PgExecutor};

use crate::DbError;
use crate::queue::{self, NewJob};

/// Job kind of a fit.
pub const FIT_KIND: &str = "fit_track";

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FitJob {
    pub fit_id: i64,
}

#[derive(Debug, Clone, sqlx::FromRow)]
pub struct TrackFitRecord {
    pub id: i64,
    pub request: Value,
    pub measured: Value,
    pub job_id: Option<i64>,
    pub owner_token_id: Option<i64>,
    pub created_at: DateTime<Utc>,
    pub finished_at: Option<DateTime<Utc>>,
    pub result: Option<Value>,
    /// The fitted track (`weran::scenario::TrackSpec`) once done.
    pub track: Option<Value>,
}

/// Stores a fit and queues its job, in the caller's transaction; its id.
pub async fn create(
    tx: &mut PgConnection,
    request: &Value,
    measured: &Value,
    owner_token_id: i64,
) -> Result<i64, DbError> {
    let (id,): (i64,) = sqlx::query_as(
        "INSERT INTO track_fit (request, measured, owner_token_id) VALUES ($1, $2, $3) RETURNING id",
    )
    .bind(crate::storable_json(request).as_ref())
    .bind(measured)
    .bind(owner_token_id)
    .fetch_one(&mut *tx)
    .await?;
    let job = NewJob::new(FIT_KIND, json!(FitJob { fit_id: id }))
        .unique_key(format!("{FIT_KIND}:{id}"))
        .max_attempts(3);
    let job_id = queue::enqueue(tx, &job).await?;
    sqlx::query("UPDATE track_fit SET job_id = $2 WHERE id = $1")
        .bind(id)
        .bind(job_id)
        .execute(&mut *tx)
        .await?;
    Ok(id)
}

pub async fn get(db: impl PgExecutor<'_>, id: i64) -> Result<Option<TrackFitRecord>, DbError> {
    Ok(sqlx::query_as::<_, TrackFitRecord>(
        "SELECT id, request, measured, job_id, owner_token_id, created_at, finished_at, \
                result, track FROM track_fit WHERE id = $1",
    )
    .bind(id)
    .fetch_optional(db)
    .await?)
}

/// Records a fit's result and fitted track, in its job's completion transaction.
pub async fn complete(
    tx: &mut PgConnection,
    id: i64,
    result: &Value,
    track: &Value,
) -> Result<(), DbError> {
    sqlx::query("UPDATE track_fit SET result = $2, track = $3, finished_at = now() WHERE id = $1")
        .bind(id)
        .bind(result)
        .bind(track)
        .execute(&mut *tx)
        .await?;
    Ok(())
}
