//! A detector model's life (`migrations/0008_detection.sql`): its states and every
//! transition.
//!
//! ```text
//!  create ──► training ──(train_model commits)──► ready ◄──► active
//!                 └──(job discarded / cancelled)──► failed
//! ```
//!
//! * [`create`] stores the dataset definition and queues the `train_model` job in one
//!   transaction.
//! * [`finish_trained`] runs in the job's completion transaction: the artefact, its
//!   provenance and report; a model created with `activate_when_ready` is activated
//!   there too.
//! * `fail` is the trigger `detection_job_ended`: the job's end without its commit.
//! * [`activate`] makes a ready model the one active model (the previous one becomes
//!   ready) and queues the processing of every trip with it.

use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use sqlx::{PgConnection, PgExecutor};

use crate::DbError;
use crate::detections;
use crate::queue::{self, NewJob};

/// Job kind that trains a model.
pub const TRAIN_KIND: &str = "train_model";
/// Attempts of a training job: a fault of the stores retries; a dataset the trainer
/// refuses fails the model at once (a permanent failure).
pub const TRAIN_MAX_ATTEMPTS: i32 = 3;

/// The advisory lock key of activations (an arbitrary constant of this schema).
pub const ACTIVATION_LOCK: i64 = 0x5357_4d4f_4445_4c31;

/// A model's state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, sqlx::Type, Serialize, Deserialize)]
#[sqlx(type_name = "model_state", rename_all = "lowercase")]
#[serde(rename_all = "lowercase")]
pub enum ModelState {
    /// Its training job runs or waits.
    Training,
    /// Trained; can be activated.
    Ready,
    /// Training failed (`failure` says why).
    Failed,
    /// The model trips are processed with.
    Active,
}

/// The arguments of a `train_model` job.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainJob {
    pub model_id: i64,
}

/// A model as stored, without its artefact.
#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct ModelRecord {
    pub id: i64,
    pub name: String,
    pub state: ModelState,
    pub feature_version: i32,
    pub dataset: Value,
    pub activate_when_ready: bool,
    pub job_id: Option<i64>,
    pub provenance: Option<Value>,
    pub report: Option<Value>,
    pub failure: Option<String>,
    pub created_at: DateTime<Utc>,
    pub finished_at: Option<DateTime<Utc>>,
    pub activated_at: Option<DateTime<Utc>>,
    /// The training job's progress while the model trains (read in the same query).
    pub progress: Option<Value>,
}

/// A model's columns and, while it trains, its job's progress: one query for a list.
const COLUMNS: &str = "m.id, m.name, m.state, m.feature_version, m.dataset, \
                       m.activate_when_ready, m.job_id, m.provenance, m.report, m.failure, \
                       m.created_at, m.finished_at, m.activated_at, \
                       CASE WHEN m.state = 'training' THEN j.progress END AS progress";
const FROM: &str = "detector_model m LEFT JOIN job j ON j.id = m.job_id";

/// A model to create.
#[derive(Debug, Clone)]
pub struct NewModel {
    pub name: String,
    pub feature_version: i32,
    /// The dataset definition (`detect::dataset::DatasetDef` as JSON).
    pub dataset: Value,
    pub activate_when_ready: bool,
}

/// Creates a model in `training` with its job; returns the model id.
pub async fn create(tx: &mut PgConnection, m: &NewModel) -> Result<i64, DbError> {
    let (id,): (i64,) = sqlx::query_as(
        "INSERT INTO detector_model (name, feature_version, dataset, activate_when_ready)
         VALUES ($1, $2, $3, $4) RETURNING id",
    )
    .bind(&m.name)
    .bind(m.feature_version)
    .bind(crate::storable_json(&m.dataset).as_ref())
    .bind(m.activate_when_ready)
    .fetch_one(&mut *tx)
    .await?;
    let job = NewJob::new(TRAIN_KIND, json!(TrainJob { model_id: id }))
        .unique_key(format!("{TRAIN_KIND}:{id}"))
        .max_attempts(TRAIN_MAX_ATTEMPTS);
    let job_id = queue::enqueue(tx, &job).await?;
    sqlx::query("UPDATE detector_model SET job_id = $2 WHERE id = $1")
        .bind(id)
        .bind(job_id)
        .execute(&mut *tx)
        .await?;
    Ok(id)
}

pub async fn get(conn: impl PgExecutor<'_>, id: i64) -> Result<Option<ModelRecord>, DbError> {
    let sql = format!("SELECT {COLUMNS} FROM {FROM} WHERE m.id = $1");
    Ok(sqlx::query_as::<_, ModelRecord>(sqlx::AssertSqlSafe(sql))
        .bind(id)
        .fetch_optional(conn)
        .await?)
}

/// Models, newest first.
pub async fn list(conn: impl PgExecutor<'_>) -> Result<Vec<ModelRecord>, DbError> {
    let sql = format!("SELECT {COLUMNS} FROM {FROM} ORDER BY m.id DESC");
    Ok(sqlx::query_as::<_, ModelRecord>(sqlx::AssertSqlSafe(sql))
        .fetch_all(conn)
        .await?)
}

/// Whether any model reads feature version `feature_version` (a first start, or the
/// first after the features changed, trains the default one).
pub async fn any_of_feature_version(
    conn: impl PgExecutor<'_>,
    feature_version: i32,
) -> Result<bool, DbError> {
    let (b,): (bool,) =
        sqlx::query_as("SELECT EXISTS (SELECT 1 FROM detector_model WHERE feature_version = $1)")
            .bind(feature_version)
            .fetch_one(conn)
            .await?;
    Ok(b)
}

/// The artefact (`detect::detector::Detector` as JSON) of a ready or active model.
pub async fn detector(conn: impl PgExecutor<'_>, id: i64) -> Result<Option<Value>, DbError> {
    let row: Option<(Option<Value>,)> =
        sqlx::query_as("SELECT detector FROM detector_model WHERE id = $1")
            .bind(id)
            .fetch_optional(conn)
            .await?;
    Ok(row.and_then(|(d,)| d))
}

/// The active model's id.
pub async fn active(conn: impl PgExecutor<'_>) -> Result<Option<i64>, DbError> {
    let row: Option<(i64,)> =
        sqlx::query_as("SELECT id FROM detector_model WHERE state = 'active'")
            .fetch_optional(conn)
            .await?;
    Ok(row.map(|(i,)| i))
}

/// A trained model's artefact and what it was trained on.
#[derive(Debug, Clone)]
pub struct Trained {
    pub detector: Value,
    pub provenance: Value,
    pub report: Value,
}

/// Records a training's result in its job's completion transaction; returns the
/// job's result summary. A model no longer training under this job (cancelled
/// meanwhile) is left as it is.
pub async fn finish_trained(
    tx: &mut PgConnection,
    model_id: i64,
    job_id: i64,
    t: &Trained,
) -> Result<Value, DbError> {
    let row: Option<(bool,)> = sqlx::query_as(
        "UPDATE detector_model
            SET state = 'ready', detector = $3, provenance = $4, report = $5,
                finished_at = now()
          WHERE id = $1 AND job_id = $2 AND state = 'training'
          RETURNING activate_when_ready",
    )
    .bind(model_id)
    .bind(job_id)
    .bind(&t.detector)
    .bind(crate::storable_json(&t.provenance).as_ref())
    .bind(&t.report)
    .fetch_optional(&mut *tx)
    .await?;
    let Some((activate_now,)) = row else {
        return Ok(json!({ "state": "superseded" }));
    };
    if activate_now {
        let a = activate(tx, model_id).await?;
        return Ok(json!({ "state": "active", "trips_queued": a.trips_queued }));
    }
    Ok(json!({ "state": "ready" }))
}

/// Why a model cannot be activated.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum NotActivated {
    Missing,
    NotReady(ModelState),
}

/// What an activation did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Activated {
    /// Trips queued for processing with the model.
    pub trips_queued: u64,
}

/// Makes a ready model the active one and queues every trip's processing with it.
/// Activating the active model again re-queues the processing (reprocess all).
pub async fn activate(tx: &mut PgConnection, model_id: i64) -> Result<Activated, DbError> {
    match try_activate(tx, model_id).await? {
        Ok(a) => Ok(a),
        Err(e) => Err(DbError::Invalid(format!(
            "model {model_id} cannot be activated: {e:?}"
        ))),
    }
}

/// [`activate`], with the reason when the model is missing or not trained.
pub async fn try_activate(
    tx: &mut PgConnection,
    model_id: i64,
) -> Result<Result<Activated, NotActivated>, DbError> {
    // Activations serialise on the active model's slot, and exclude new trips'
    // processing requests (`detections::request_with_active`) meanwhile.
    sqlx::query("SELECT pg_advisory_xact_lock($1)")
        .bind(ACTIVATION_LOCK)
        .execute(&mut *tx)
        .await?;
    let row: Option<(ModelState,)> =
        sqlx::query_as("SELECT state FROM detector_model WHERE id = $1 FOR UPDATE")
            .bind(model_id)
            .fetch_optional(&mut *tx)
            .await?;
    match row {
        None => return Ok(Err(NotActivated::Missing)),
        Some((ModelState::Ready | ModelState::Active,)) => {}
        Some((s,)) => return Ok(Err(NotActivated::NotReady(s))),
    }
    sqlx::query("UPDATE detector_model SET state = 'ready' WHERE state = 'active' AND id <> $1")
        .bind(model_id)
        .execute(&mut *tx)
        .await?;
    sqlx::query(
        "UPDATE detector_model SET state = 'active', activated_at = now()
          WHERE id = $1",
    )
    .bind(model_id)
    .execute(&mut *tx)
    .await?;
    let trips_queued = detections::request_all(tx, model_id).await?;
    Ok(Ok(Activated { trips_queued }))
}
