//! `/api/v1/jobs`: a job's state, progress and errors; cancellation.

use axum::Json;
use axum::extract::{Path, State};
use chrono::{DateTime, Utc};
use db::queue::{self, CancelOutcome, JobState};
use serde::Serialize;
use utoipa::ToSchema;

use crate::{ApiError, AppState};

/// A job as clients see it (no lease tokens).
#[derive(Debug, Serialize, ToSchema)]
pub struct JobView {
    pub id: i64,
    pub kind: String,
    pub queue: String,
    /// available, running, completed, discarded, cancelled or blocked.
    pub state: String,
    pub attempt: i32,
    pub max_attempts: i32,
    pub created_at: DateTime<Utc>,
    pub scheduled_at: DateTime<Utc>,
    pub attempted_at: Option<DateTime<Utc>>,
    pub finalized_at: Option<DateTime<Utc>>,
    #[schema(value_type = Option<Object>)]
    pub progress: Option<serde_json::Value>,
    #[schema(value_type = Option<Object>)]
    pub result: Option<serde_json::Value>,
    /// Error history: `[{attempt, at, error}]`.
    #[schema(value_type = Vec<Object>)]
    pub errors: serde_json::Value,
    pub cancel_requested: bool,
    pub batch_id: Option<i64>,
}

fn state_name(s: JobState) -> &'static str {
    match s {
        JobState::Available => "available",
        JobState::Running => "running",
        JobState::Completed => "completed",
        JobState::Discarded => "discarded",
        JobState::Cancelled => "cancelled",
        JobState::Blocked => "blocked",
    }
}

/// A job's state, progress and error history.
#[utoipa::path(get, path = "/api/v1/jobs/{id}",
    params(("id" = i64, Path, description = "job id", minimum = 1, maximum = 9.0e18)),
    responses(
        (status = 200, body = JobView),
        (status = 404, body = crate::Problem, content_type = "application/problem+json"),
        (status = 422, body = crate::Problem, content_type = "application/problem+json"),
    ))]
pub async fn get_job(
    State(state): State<AppState>,
    Path(raw): Path<String>,
) -> Result<Json<JobView>, ApiError> {
    let id = crate::error::positive_id(&raw, "job")?;
    let job = queue::get(&state.pool, id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("job {id}")))?;
    Ok(Json(JobView {
        id: job.id,
        kind: job.kind,
        queue: job.queue,
        state: state_name(job.state).into(),
        attempt: job.attempt,
        max_attempts: job.max_attempts,
        created_at: job.created_at,
        scheduled_at: job.scheduled_at,
        attempted_at: job.attempted_at,
        finalized_at: job.finalized_at,
        progress: job.progress,
        result: job.result,
        errors: job.errors,
        cancel_requested: job.cancel_requested,
        batch_id: job.batch_id,
    }))
}

/// What a cancellation did.
#[derive(Debug, Serialize, ToSchema)]
pub struct CancelView {
    pub id: i64,
    /// `cancelled` (had not started), `requested` (running: stops at its next
    /// heartbeat) or `already_final`.
    pub outcome: String,
}

/// Cancels a queued job at once, or asks a running one to stop.
#[utoipa::path(post, path = "/api/v1/jobs/{id}/cancel",
    params(("id" = i64, Path, description = "job id", minimum = 1, maximum = 9.0e18)),
    responses(
        (status = 202, body = CancelView),
        (status = 404, body = crate::Problem, content_type = "application/problem+json"),
        (status = 409, body = crate::Problem, content_type = "application/problem+json"),
    ))]
pub async fn cancel_job(
    State(state): State<AppState>,
    Path(raw): Path<String>,
) -> Result<(axum::http::StatusCode, Json<CancelView>), ApiError> {
    let id = crate::error::positive_id(&raw, "job")?;
    let outcome = match queue::cancel(&state.pool, id).await? {
        CancelOutcome::NotFound => return Err(ApiError::not_found(format!("job {id}"))),
        CancelOutcome::AlreadyFinal => {
            return Err(ApiError::Conflict(format!("job {id} has already finished")));
        }
        CancelOutcome::Cancelled => "cancelled",
        CancelOutcome::Requested => "requested",
    };
    Ok((
        axum::http::StatusCode::ACCEPTED,
        Json(CancelView {
            id,
            outcome: outcome.into(),
        }),
    ))
}
