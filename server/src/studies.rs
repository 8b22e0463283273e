//! `/api/v1/studies`: parameter studies. A base scenario and axes (or the cases
//! themselves) become one simulation per case, run by the workers in one fan-out batch,
//! and a table built when the last case ends (`docs/simulations.md`).

use axum::Json;
use axum::extract::{Path, Query, State};
use axum::http::StatusCode;
use axum::response::Response;
use chrono::{DateTime, Utc};
use db::queue::JobState;
use db::studies::{self, CaseCounts, NewCase, PLOTS_JSON, StudyRecord, TABLE_CSV, TABLE_JSON};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use utoipa::{IntoParams, ToSchema};

use crate::access::Caller;
use crate::error::positive_id;
use crate::simulations::{stored, wants_csv};
use crate::{ApiError, AppState, ProblemItem};

/// A study as clients see it.
#[derive(Debug, Serialize, ToSchema)]
pub struct StudyView {
    pub id: i64,
    /// running (cases or the table still to do), done, or cancelled.
    pub state: String,
    /// The axes' paths, in the order of the table's columns.
    pub axes: Vec<String>,
    pub n_cases: i32,
    /// The job that builds the table once every case ended.
    pub reduce_job_id: Option<i64>,
    /// Cases by state: total, done, failed, cancelled, running, queued.
    #[schema(value_type = Object)]
    pub cases: CaseCounts,
    /// Cases ended (done, failed or cancelled) / total.
    pub fraction: f64,
    pub created_at: DateTime<Utc>,
    pub finished_at: Option<DateTime<Utc>>,
    /// The table and the plots' series, once done.
    pub links: Option<StudyLinks>,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct StudyLinks {
    pub table: String,
    pub table_csv: String,
    pub plots: String,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct CancelledStudy {
    pub id: i64,
    /// Cases cancelled, or asked to stop if running.
    pub cases_stopped: u64,
}

async fn view(state: &AppState, s: StudyRecord) -> Result<StudyView, ApiError> {
    let cases = studies::case_counts(&state.pool, s.id).await?;
    let reduce = match s.reduce_job_id {
        Some(j) => db::queue::get(&state.pool, j).await?,
        None => None,
    };
    let st = if s.finished_at.is_some() {
        "done"
    } else if reduce.is_some_and(|j| j.state == JobState::Cancelled) {
        "cancelled"
    } else {
        "running"
    };
    let ended = cases.done + cases.failed + cases.cancelled;
    #[allow(clippy::cast_precision_loss)]
    let fraction = if cases.total > 0 {
        ended as f64 / cases.total as f64
    } else {
        0.0
    };
    let base = format!("/api/v1/studies/{}", s.id);
    Ok(StudyView {
        id: s.id,
        state: st.into(),
        axes: s.axis_names(),
        n_cases: s.n_cases,
        reduce_job_id: s.reduce_job_id,
        cases,
        fraction,
        created_at: s.created_at,
        links: s.finished_at.map(|_| StudyLinks {
            table: format!("{base}/table"),
            table_csv: format!("{base}/table?format=csv"),
            plots: format!("{base}/plots"),
        }),
        finished_at: s.finished_at,
    })
}

/// Queues a study: 202 with it running. Every finding of the definition and of every
/// case's scenario is a 422 naming it (`body.axes[1].path`, `body.case[7] (speed_kmh
/// = 500).speed_kmh`), and nothing is queued.
#[utoipa::path(post, path = "/api/v1/studies",
    request_body(content = Object, description = "{base: scenario, axes: [{path, values | from, to, steps}]} or {cases: [scenario, …]}"),
    responses((status = 202, body = StudyView)))]
pub async fn create_study(
    State(state): State<AppState>,
    caller: Caller,
    body: Result<Json<Value>, axum::extract::rejection::JsonRejection>,
) -> Result<(StatusCode, Json<StudyView>), ApiError> {
    let Json(raw) = body.map_err(|e| ApiError::invalid_at("body", e.body_text()))?;
    let mut resolved = raw.clone();
    if let Some(base) = resolved.get_mut("base") {
        crate::track_fits::resolve_fitted_track(&state, base, "body.base").await?;
    }
    if let Some(cases) = resolved.get_mut("cases").and_then(Value::as_array_mut) {
        for (i, c) in cases.iter_mut().enumerate() {
            crate::track_fits::resolve_fitted_track(&state, c, &format!("body.cases[{i}]")).await?;
        }
    }
    let raw = resolved;
    let spec: weran::grid::GridSpec = crate::error::parse_at(&raw, "body")?;
    let cases = weran::grid::expand(
        &spec,
        &weran::RunLimits::default(),
        state.limits.max_study_cases,
    )
    .map_err(|errors| {
        ApiError::invalid(
            errors
                .into_iter()
                .map(|f| ProblemItem {
                    location: format!("body.{}", f.path),
                    reason: f.message,
                })
                .collect(),
        )
    })?;
    let axes: Vec<String> = spec.axes.iter().map(|a| a.path.clone()).collect();
    let cases: Vec<NewCase> = cases
        .into_iter()
        .map(|c| NewCase {
            coordinates: c.coordinates,
            scenario: c.scenario,
        })
        .collect();
    let mut tx = state.pool.begin().await.map_err(db::DbError::from)?;
    let id = studies::create(&mut tx, &raw, &axes, &cases, caller.token_id).await?;
    tx.commit().await.map_err(db::DbError::from)?;
    let s = find(&state, id).await?;
    Ok((StatusCode::ACCEPTED, Json(view(&state, s).await?)))
}

async fn find(state: &AppState, id: i64) -> Result<StudyRecord, ApiError> {
    studies::get(&state.pool, id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("study {id}")))
}

/// A study's state and progress (cases ended / total) and, once done, its links.
#[utoipa::path(get, path = "/api/v1/studies/{id}", params(("id" = i64, Path, minimum = 1, maximum = 9.0e18)),
    responses((status = 200, body = StudyView),
              (status = 404, body = crate::Problem, content_type = "application/problem+json")))]
pub async fn get_study(
    State(state): State<AppState>,
    Path(raw): Path<String>,
) -> Result<Json<StudyView>, ApiError> {
    let s = find(&state, positive_id(&raw, "study")?).await?;
    Ok(Json(view(&state, s).await?))
}

/// Cancels a study: its cases not ended yet and its table.
#[utoipa::path(post, path = "/api/v1/studies/{id}/cancel", params(("id" = i64, Path, minimum = 1, maximum = 9.0e18)),
    responses((status = 202, body = CancelledStudy),
              (status = 404, body = crate::Problem, content_type = "application/problem+json"),
              (status = 409, body = crate::Problem, content_type = "application/problem+json", description = "the study is done")))]
pub async fn cancel_study(
    State(state): State<AppState>,
    Path(raw): Path<String>,
) -> Result<(StatusCode, Json<CancelledStudy>), ApiError> {
    let s = find(&state, positive_id(&raw, "study")?).await?;
    if s.finished_at.is_some() {
        return Err(ApiError::Conflict(format!("study {} is done", s.id)));
    }
    let cases_stopped = studies::cancel(&state.pool, &s).await?;
    Ok((
        StatusCode::ACCEPTED,
        Json(CancelledStudy {
            id: s.id,
            cases_stopped,
        }),
    ))
}

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct TableQuery {
    /// `json` (default: `{columns, rows}`) or `csv`.
    #[param(pattern = "^(csv|json)$")]
    pub format: Option<String>,
}

/// The results folder of a done study; 409 while it is not.
async fn results_of(state: &AppState, raw: &str) -> Result<String, ApiError> {
    let s = find(state, positive_id(raw, "study")?).await?;
    match s.results_prefix.clone() {
        Some(p) => Ok(p),
        None => {
            let v = view(state, s).await?;
            Err(ApiError::Conflict(format!(
                "study {} is {} ({:.0} % of its cases ended): no table yet",
                v.id,
                v.state,
                v.fraction * 100.0
            )))
        }
    }
}

/// The study table: one row per case: its index, its value on every axis, whether it
/// ran, the summary figures, its error.
#[utoipa::path(get, path = "/api/v1/studies/{id}/table", params(("id" = i64, Path, minimum = 1, maximum = 9.0e18), TableQuery),
    responses((status = 200, description = "JSON {columns, rows}, or CSV with the same columns",
                content((Object = "application/json"), (String = "text/csv"))),
              (status = 404, body = crate::Problem, content_type = "application/problem+json"),
              (status = 409, body = crate::Problem, content_type = "application/problem+json", description = "not done yet")))]
pub async fn get_table(
    State(state): State<AppState>,
    Path(raw): Path<String>,
    q: Result<Query<TableQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Response, ApiError> {
    let Query(q) = q.map_err(|e| ApiError::invalid_at("query", e.body_text()))?;
    let csv = wants_csv(q.format.as_deref())?;
    let prefix = results_of(&state, &raw).await?;
    Ok(if csv {
        stored(
            "text/csv; charset=utf-8",
            state.blobs.get(&format!("{prefix}/{TABLE_CSV}")).await?,
        )
    } else {
        stored(
            "application/json",
            state.blobs.get(&format!("{prefix}/{TABLE_JSON}")).await?,
        )
    })
}

/// The series of the summary plots: peak ABA and peak contact force against every
/// axis, one line per combination of the other axes' values.
#[utoipa::path(get, path = "/api/v1/studies/{id}/plots", params(("id" = i64, Path, minimum = 1, maximum = 9.0e18)),
    responses((status = 200, body = [Object], description = "[{axis, figure, lines: [{others, x, y}]}]"),
              (status = 404, body = crate::Problem, content_type = "application/problem+json"),
              (status = 409, body = crate::Problem, content_type = "application/problem+json", description = "not done yet")))]
pub async fn get_plots(
    State(state): State<AppState>,
    Path(raw): Path<String>,
) -> Result<Response, ApiError> {
    let prefix = results_of(&state, &raw).await?;
    Ok(stored(
        "application/json",
        state.blobs.get(&format!("{prefix}/{PLOTS_JSON}")).await?,
    ))
}
