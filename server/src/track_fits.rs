//! `/api/v1/tracks/fits`: a track fitted to a measured point receptance by a worker
//! (`weran::fit`), and fitted tracks named in scenarios by id
//! (`"track": {"fitted_track_id": N}`).

use axum::Json;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use chrono::{DateTime, Utc};
use db::track_fits::{self, TrackFitRecord};
use serde::Serialize;
use serde_json::Value;
use utoipa::ToSchema;

use crate::access::Caller;
use crate::error::positive_id;
use crate::{ApiError, AppState, ProblemItem};

/// A fit as clients see it.
#[derive(Debug, Serialize, ToSchema)]
pub struct TrackFitView {
    pub id: i64,
    /// queued, running, done, failed or cancelled.
    pub state: String,
    pub job_id: Option<i64>,
    /// `{excitation, fit, track}` as submitted.
    #[schema(value_type = Object)]
    pub request: Value,
    /// Once done: `fitted` (each parameter: value SI, relative_sd, start, at_bound),
    /// `iterations`, `rms_residual`, `bands` (rms error per octave band), `curves`
    /// (measured and fitted magnitude and phase per frequency).
    #[schema(value_type = Option<Object>)]
    pub result: Option<Value>,
    /// Once done: the fitted track as a scenario's `track`; or name it
    /// `{"fitted_track_id": id}`.
    #[schema(value_type = Option<Object>)]
    pub track: Option<Value>,
    pub error: Option<String>,
    pub created_at: DateTime<Utc>,
    pub finished_at: Option<DateTime<Utc>>,
}

async fn view(state: &AppState, f: TrackFitRecord) -> Result<TrackFitView, ApiError> {
    let job = match f.job_id {
        Some(j) => db::queue::get(&state.pool, j).await?,
        None => None,
    };
    let st = if f.result.is_some() {
        "done"
    } else {
        crate::error::job_phase(job.as_ref())
    };
    let error = (st == "failed")
        .then(|| job.and_then(|j| j.error_history().last().map(|e| e.error.clone())))
        .flatten();
    Ok(TrackFitView {
        id: f.id,
        state: st.into(),
        job_id: f.job_id,
        request: f.request,
        result: f.result,
        track: f.track,
        error,
        created_at: f.created_at,
        finished_at: f.finished_at,
    })
}

fn located(at: &str, errors: Vec<weran::FieldError>) -> ApiError {
    ApiError::invalid(
        errors
            .into_iter()
            .map(|f| ProblemItem {
                location: format!("{at}{}", f.path),
                reason: f.message,
            })
            .collect(),
    )
}

/// Fits a track to a measured point receptance: 202 with the fit queued. The body:
/// `receptance_csv` (`frequency_hz` and `real_m_per_n,imag_m_per_n` or
/// `magnitude_m_per_n[,phase_deg]`, frequencies increasing, at least 20 rows),
/// `excitation` (`midspan` or `sleeper`), `fit` (default `pad_stiffness, pad_damping,
/// ballast_stiffness, ballast_damping`; `sleeper_mass` too if asked) and the start
/// `track`. Every finding is a 422 naming its row or field; nothing is queued.
#[utoipa::path(post, path = "/api/v1/tracks/fits",
    request_body(content = Object, description = "{receptance_csv, excitation, fit?, track?}"),
    responses((status = 202, body = TrackFitView)))]
pub async fn create_fit(
    State(state): State<AppState>,
    caller: Caller,
    body: Result<Json<Value>, axum::extract::rejection::JsonRejection>,
) -> Result<(StatusCode, Json<TrackFitView>), ApiError> {
    let Json(mut raw) = body.map_err(|e| ApiError::invalid_at("body", e.body_text()))?;
    let Some(obj) = raw.as_object_mut() else {
        return Err(ApiError::invalid_at("body", "a JSON object"));
    };
    let csv = match obj.remove("receptance_csv") {
        Some(Value::String(s)) => s,
        _ => {
            return Err(ApiError::invalid_at(
                "body.receptance_csv",
                "required: the measured receptance as CSV text",
            ));
        }
    };
    let req: weran::fit::FitRequest = crate::error::parse_at(&raw, "body")?;
    let measured =
        weran::fit::parse_receptance_csv(&csv).map_err(|e| located("body.receptance_csv ", e))?;
    req.start().map_err(|e| located("body.", e))?;
    let request =
        serde_json::to_value(&req).map_err(|e| ApiError::invalid_at("body", e.to_string()))?;
    let measured =
        serde_json::to_value(&measured).map_err(|e| ApiError::invalid_at("body", e.to_string()))?;
    let mut tx = state.pool.begin().await.map_err(db::DbError::from)?;
    let id = track_fits::create(&mut tx, &request, &measured, caller.token_id).await?;
    tx.commit().await.map_err(db::DbError::from)?;
    let f = find(&state, id).await?;
    Ok((StatusCode::ACCEPTED, Json(view(&state, f).await?)))
}

async fn find(state: &AppState, id: i64) -> Result<TrackFitRecord, ApiError> {
    track_fits::get(&state.pool, id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("track fit {id}")))
}

/// A fit's state and, once done, its result and fitted track.
#[utoipa::path(get, path = "/api/v1/tracks/fits/{id}", params(("id" = i64, Path, minimum = 1, maximum = 9.0e18)),
    responses((status = 200, body = TrackFitView),
              (status = 404, body = crate::Problem, content_type = "application/problem+json")))]
pub async fn get_fit(
    State(state): State<AppState>,
    Path(raw): Path<String>,
) -> Result<Json<TrackFitView>, ApiError> {
    let f = find(&state, positive_id(&raw, "track fit")?).await?;
    Ok(Json(view(&state, f).await?))
}

/// Replaces a scenario's `"track": {"fitted_track_id": N}` (at `at`, e.g. `body` or
/// `body.base`) by the fitted track of fit N; 422 when there is no such finished fit.
pub(crate) async fn resolve_fitted_track(
    state: &AppState,
    scenario: &mut Value,
    at: &str,
) -> Result<(), ApiError> {
    let Some(track) = scenario.get_mut("track") else {
        return Ok(());
    };
    let Some(id) = track.get("fitted_track_id") else {
        return Ok(());
    };
    let location = format!("{at}.track.fitted_track_id");
    if track.as_object().is_some_and(|o| o.len() > 1) {
        return Err(ApiError::invalid_at(
            location,
            "a fitted track is the whole track: name it alone",
        ));
    }
    let Some(id) = id
        .as_i64()
        .filter(|i| (1..=crate::error::MAX_ID).contains(i))
    else {
        return Err(ApiError::invalid_at(location, "a track fit's id"));
    };
    match track_fits::get(&state.pool, id)
        .await?
        .and_then(|f| f.track)
    {
        Some(t) => {
            *track = t;
            Ok(())
        }
        None => Err(ApiError::invalid_at(
            location,
            format!("track fit {id} does not exist or is not done"),
        )),
    }
}
