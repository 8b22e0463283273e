//! A trip's processing and its detections (`migrations/0008_detection.sql`).
//!
//! * [`request`] queues a `process_trip` job and makes it the one whose result counts
//!   (`trip_processing.job_id`); an older job still running then commits nothing.
//! * [`is_current`] then [`replace`] run in the job's completion transaction and
//!   replace the trip's detections as a whole (with their sites, `db::sites`): a crash
//!   before it leaves the previous ones.
//! * A job that ends without its commit (discarded, cancelled) records the failure on
//!   the request (trigger `detection_job_ended`).

use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use sqlx::{PgConnection, PgExecutor};

use crate::DbError;
use crate::queue::{self, NewJob};

/// Job kind that processes a trip.
pub const PROCESS_KIND: &str = "process_trip";
/// Attempts of a processing job (faults of the stores retry).
pub const PROCESS_MAX_ATTEMPTS: i32 = 5;

/// The arguments of a `process_trip` job.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProcessJob {
    pub trip_id: i64,
    pub model_id: i64,
}

fn process_job(trip_id: i64, model_id: i64) -> NewJob {
    NewJob::new(PROCESS_KIND, json!(ProcessJob { trip_id, model_id }))
        .unique_key(format!("{PROCESS_KIND}:{trip_id}:{model_id}"))
        .max_attempts(PROCESS_MAX_ATTEMPTS)
}

/// Makes `job_ids[i]` the processing request of `trip_ids[i]` whose result counts.
async fn record_requests(
    tx: &mut PgConnection,
    trip_ids: &[i64],
    job_ids: &[i64],
    model_id: i64,
) -> Result<(), DbError> {
    sqlx::query(
        "INSERT INTO trip_processing (trip_id, job_id, requested_model_id)
         SELECT trip_id, job_id, $3 FROM unnest($1::bigint[], $2::bigint[]) AS r(trip_id, job_id)
         ON CONFLICT (trip_id) DO UPDATE
            SET job_id = EXCLUDED.job_id, requested_model_id = EXCLUDED.requested_model_id,
                requested_at = now(), failure = NULL",
    )
    .bind(trip_ids)
    .bind(job_ids)
    .bind(model_id)
    .execute(&mut *tx)
    .await?;
    Ok(())
}

/// Queues the processing of `trip_id` with `model_id`; returns the job id.
pub async fn request(tx: &mut PgConnection, trip_id: i64, model_id: i64) -> Result<i64, DbError> {
    let job_id = queue::enqueue(tx, &process_job(trip_id, model_id)).await?;
    record_requests(tx, &[trip_id], &[job_id], model_id).await?;
    Ok(job_id)
}

/// Queues every trip's processing with `model_id` in three statements whatever the
/// number of trips; returns how many.
pub async fn request_all(tx: &mut PgConnection, model_id: i64) -> Result<u64, DbError> {
    let trips: Vec<i64> = sqlx::query_scalar("SELECT id FROM trip ORDER BY id")
        .fetch_all(&mut *tx)
        .await?;
    if trips.is_empty() {
        return Ok(0);
    }
    let jobs: Vec<NewJob> = trips.iter().map(|&t| process_job(t, model_id)).collect();
    let job_ids = queue::enqueue_unique_many(tx, &jobs).await?;
    record_requests(tx, &trips, &job_ids, model_id).await?;
    Ok(trips.len() as u64)
}

/// Queues a new trip's processing with the active model, if there is one (in the
/// transaction that accepts the trip).
pub async fn request_with_active(
    tx: &mut PgConnection,
    trip_id: i64,
) -> Result<Option<i64>, DbError> {
    // Shared with other new trips, exclusive with an activation: a trip accepted while
    // a model is activated is either seen by the activation's reprocessing or sees the
    // new model here.
    sqlx::query("SELECT pg_advisory_xact_lock_shared($1)")
        .bind(crate::models::ACTIVATION_LOCK)
        .execute(&mut *tx)
        .await?;
    match crate::models::active(&mut *tx).await? {
        Some(model_id) => Ok(Some(request(tx, trip_id, model_id).await?)),
        None => Ok(None),
    }
}

/// A detection, SI.
#[derive(Debug, Clone, PartialEq, sqlx::FromRow, Serialize)]
pub struct Detection {
    pub channel: i32,
    pub t_s: f64,
    pub line: String,
    pub track: Option<String>,
    pub chainage_m: f64,
    /// `left` or `right`.
    pub rail: String,
    /// `squat`, `insulated_joint` or `weld`.
    pub kind: String,
    pub probability: f64,
    pub defect_score: f64,
    pub peak_aba_m_per_s2: f64,
    pub speed_m_s: f64,
    pub confirmed: bool,
    /// Interpolated from the trip's fixes, when they carry coordinates.
    pub lat_deg: Option<f64>,
    pub lon_deg: Option<f64>,
    /// A squat's estimated size and the σ of its logarithm.
    pub depth_m: Option<f64>,
    pub depth_ln_sd: Option<f64>,
    pub length_m: Option<f64>,
    pub length_ln_sd: Option<f64>,
    /// The defect site it belongs to (`db::sites`).
    pub site_id: Option<i64>,
}

/// A processing's result.
#[derive(Debug, Clone)]
pub struct Processed {
    pub model_id: i64,
    /// Counts, coverage, timings.
    pub summary: Value,
    pub detections: Vec<Detection>,
}

/// Whether job `job_id` is the one whose result counts for the trip (its request is the
/// latest); locks the trip's processing row until the transaction ends. Called first in
/// the job's completion transaction.
pub async fn is_current(tx: &mut PgConnection, trip_id: i64, job_id: i64) -> Result<bool, DbError> {
    let current: Option<(i64,)> =
        sqlx::query_as("SELECT job_id FROM trip_processing WHERE trip_id = $1 FOR UPDATE")
            .bind(trip_id)
            .fetch_optional(&mut *tx)
            .await?;
    Ok(current.map(|(j,)| j) == Some(job_id))
}

/// Replaces the trip's detections with `p`'s, in the completion transaction of the
/// current job ([`is_current`], which the caller checked); returns the job's result
/// summary.
pub async fn replace(tx: &mut PgConnection, trip_id: i64, p: &Processed) -> Result<Value, DbError> {
    sqlx::query("DELETE FROM trip_detection WHERE trip_id = $1")
        .bind(trip_id)
        .execute(&mut *tx)
        .await?;
    // One statement per 5 000 rows (arrays bound as parameters).
    for (k, chunk) in p.detections.chunks(5000).enumerate() {
        let seq0 = i32::try_from(k * 5000).unwrap_or(i32::MAX);
        let col = |f: &dyn Fn(&Detection) -> f64| chunk.iter().map(f).collect::<Vec<f64>>();
        let opt = |f: &dyn Fn(&Detection) -> Option<f64>| chunk.iter().map(f).collect::<Vec<_>>();
        sqlx::query(
            "INSERT INTO trip_detection (trip_id, seq, model_id, channel, t_s, line, track,
                                         chainage_m, rail, kind, probability, defect_score,
                                         peak_aba_m_per_s2, speed_m_s, confirmed, lat_deg,
                                         lon_deg, depth_m, depth_ln_sd, length_m, length_ln_sd,
                                         site_id)
             SELECT $1, $2 + d.o::int - 1, $3, d.channel, d.t_s, d.line, d.track, d.chainage_m,
                    d.rail, d.kind, d.probability, d.defect_score, d.peak, d.speed, d.confirmed,
                    d.lat, d.lon, d.depth, d.depth_sd, d.length, d.length_sd, d.site
               FROM unnest($4::int[], $5::float8[], $6::text[], $7::text[], $8::float8[],
                           $9::text[], $10::text[], $11::float8[], $12::float8[],
                           $13::float8[], $14::float8[], $15::bool[], $16::float8[],
                           $17::float8[], $18::float8[], $19::float8[], $20::float8[],
                           $21::float8[], $22::int8[])
                    WITH ORDINALITY AS d(channel, t_s, line, track, chainage_m, rail, kind,
                                         probability, defect_score, peak, speed, confirmed,
                                         lat, lon, depth, depth_sd, length, length_sd, site, o)",
        )
        .bind(trip_id)
        .bind(seq0)
        .bind(p.model_id)
        .bind(chunk.iter().map(|d| d.channel).collect::<Vec<_>>())
        .bind(col(&|d| d.t_s))
        .bind(chunk.iter().map(|d| d.line.clone()).collect::<Vec<_>>())
        .bind(chunk.iter().map(|d| d.track.clone()).collect::<Vec<_>>())
        .bind(col(&|d| d.chainage_m))
        .bind(chunk.iter().map(|d| d.rail.clone()).collect::<Vec<_>>())
        .bind(chunk.iter().map(|d| d.kind.clone()).collect::<Vec<_>>())
        .bind(col(&|d| d.probability))
        .bind(col(&|d| d.defect_score))
        .bind(col(&|d| d.peak_aba_m_per_s2))
        .bind(col(&|d| d.speed_m_s))
        .bind(chunk.iter().map(|d| d.confirmed).collect::<Vec<_>>())
        .bind(opt(&|d| d.lat_deg))
        .bind(opt(&|d| d.lon_deg))
        .bind(opt(&|d| d.depth_m))
        .bind(opt(&|d| d.depth_ln_sd))
        .bind(opt(&|d| d.length_m))
        .bind(opt(&|d| d.length_ln_sd))
        .bind(chunk.iter().map(|d| d.site_id).collect::<Vec<_>>())
        .execute(&mut *tx)
        .await?;
    }
    sqlx::query(
        "UPDATE trip_processing
            SET model_id = $2, processed_at = now(), summary = $3, failure = NULL
          WHERE trip_id = $1",
    )
    .bind(trip_id)
    .bind(p.model_id)
    .bind(crate::storable_json(&p.summary).as_ref())
    .execute(&mut *tx)
    .await?;
    Ok(json!({ "state": "processed", "detections": p.detections.len() }))
}

/// A trip's processing as stored.
#[derive(Debug, Clone, PartialEq, sqlx::FromRow, Serialize)]
pub struct ProcessingRecord {
    pub trip_id: i64,
    pub job_id: i64,
    pub requested_model_id: i64,
    pub requested_at: DateTime<Utc>,
    pub failure: Option<String>,
    pub model_id: Option<i64>,
    pub processed_at: Option<DateTime<Utc>>,
    pub summary: Option<Value>,
}

pub async fn processing(
    conn: impl PgExecutor<'_>,
    trip_id: i64,
) -> Result<Option<ProcessingRecord>, DbError> {
    Ok(sqlx::query_as::<_, ProcessingRecord>(
        "SELECT trip_id, job_id, requested_model_id, requested_at, failure, model_id,
                processed_at, summary
           FROM trip_processing WHERE trip_id = $1",
    )
    .bind(trip_id)
    .fetch_optional(conn)
    .await?)
}

/// A stored detection, SI.
#[derive(Debug, Clone, PartialEq, sqlx::FromRow, Serialize)]
pub struct DetectionRecord {
    pub trip_id: i64,
    pub seq: i32,
    pub model_id: i64,
    #[sqlx(flatten)]
    #[serde(flatten)]
    pub detection: Detection,
}

/// A trip's detections, in time order.
pub async fn list(
    conn: impl PgExecutor<'_>,
    trip_id: i64,
) -> Result<Vec<DetectionRecord>, DbError> {
    Ok(sqlx::query_as::<_, DetectionRecord>(
        "SELECT trip_id, seq, model_id, channel, t_s, line, track, chainage_m, rail, kind,
                probability, defect_score, peak_aba_m_per_s2, speed_m_s, confirmed, lat_deg,
                lon_deg, depth_m, depth_ln_sd, length_m, length_ln_sd, site_id
           FROM trip_detection WHERE trip_id = $1 ORDER BY seq",
    )
    .bind(trip_id)
    .fetch_all(conn)
    .await?)
}
