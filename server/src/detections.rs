//! A trip's detections and its processing.
//!
//! * `GET /api/v1/trips/{trip}/detections` — the processing's state (requested model,
//!   progress while it runs, failure, coverage) and the detections, as JSON, or as CSV
//!   (`Accept: text/csv` or `format=csv`) with the columns
//!   `trip_id,channel,t_s,line,track,km,rail,kind,probability,peak_aba_m_per_s2,site_id`.
//!   A line or track holding a comma or quote is quoted (RFC 4180).
//! * `POST /api/v1/trips/{trip}/process` — (re)process a trip, with the active model
//!   or the one named.

use std::fmt::Write as _;

use axum::Json;
use axum::extract::{Path, RawQuery, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use chrono::{DateTime, Utc};
use db::detections::{self, DetectionRecord};
use db::models::{self, ModelState};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use utoipa::ToSchema;

use crate::error::positive_id;
use crate::{ApiError, AppState};

/// One detection, in engineering units at the boundary.
#[derive(Debug, Serialize, ToSchema)]
pub struct DetectionView {
    pub channel: i32,
    /// Time after the first sample, s.
    pub t_s: f64,
    pub line: String,
    pub track: Option<String>,
    pub km: f64,
    /// left or right (seen towards increasing km).
    pub rail: String,
    /// squat, insulated_joint or weld.
    pub kind: String,
    /// P(kind).
    pub probability: f64,
    /// 1 − P(none), the score the threshold applies to.
    pub defect_score: f64,
    /// Peak of the high-passed ABA, m/s².
    pub peak_aba_m_per_s2: f64,
    pub speed_kmh: f64,
    /// Seen by another axle of the same rail too.
    pub confirmed: bool,
    /// The model that made it.
    pub model_id: i64,
    /// The defect site it belongs to.
    pub site_id: Option<i64>,
    pub lat: Option<f64>,
    pub lon: Option<f64>,
    /// A squat's estimated depth and length, mm.
    pub depth_mm: Option<f64>,
    pub length_mm: Option<f64>,
}

impl From<&DetectionRecord> for DetectionView {
    fn from(r: &DetectionRecord) -> Self {
        let d = &r.detection;
        Self {
            channel: d.channel,
            t_s: d.t_s,
            line: d.line.clone(),
            track: d.track.clone(),
            km: d.chainage_m / 1000.0,
            rail: d.rail.clone(),
            kind: d.kind.clone(),
            probability: d.probability,
            defect_score: d.defect_score,
            peak_aba_m_per_s2: d.peak_aba_m_per_s2,
            speed_kmh: d.speed_m_s * 3.6,
            confirmed: d.confirmed,
            model_id: r.model_id,
            site_id: d.site_id,
            lat: d.lat_deg,
            lon: d.lon_deg,
            depth_mm: d.depth_m.map(|v| v * 1e3),
            length_mm: d.length_m.map(|v| v * 1e3),
        }
    }
}

/// A trip's processing.
#[derive(Debug, Serialize, ToSchema)]
pub struct ProcessingView {
    /// not_requested (no active model yet), queued, running, processed or failed.
    pub state: String,
    pub job_id: Option<i64>,
    pub requested_model_id: Option<i64>,
    pub requested_at: Option<DateTime<Utc>>,
    /// While running: the job's phase and fraction done.
    #[schema(value_type = Option<Object>)]
    pub progress: Option<Value>,
    pub failure: Option<String>,
    /// The model of the detections below, and when they were made.
    pub model_id: Option<i64>,
    pub processed_at: Option<DateTime<Utc>>,
    /// Counts by kind, coverage (stretches without positions, not processed), timing.
    #[schema(value_type = Option<Object>)]
    pub summary: Option<Value>,
}

/// `GET /api/v1/trips/{trip}/detections` as JSON.
#[derive(Debug, Serialize, ToSchema)]
pub struct TripDetections {
    pub trip_id: i64,
    pub processing: ProcessingView,
    pub detections: Vec<DetectionView>,
}

/// `POST /api/v1/trips/{trip}/process` body (optional).
#[derive(Debug, Default, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ProcessRequest {
    /// A trained model (default: the active one).
    #[schema(minimum = 1)]
    pub model_id: Option<i64>,
}

/// The processing request queued.
#[derive(Debug, Serialize, ToSchema)]
pub struct ProcessQueued {
    pub trip_id: i64,
    pub model_id: i64,
    pub job_id: i64,
}

async fn trip_or_404(state: &AppState, raw: &str) -> Result<i64, ApiError> {
    let id = positive_id(raw, "trip")?;
    db::trips::get_trip(&state.pool, id)
        .await?
        .map(|t| t.id)
        .ok_or_else(|| ApiError::not_found(format!("trip {id}")))
}

async fn processing_view(state: &AppState, trip_id: i64) -> Result<ProcessingView, ApiError> {
    let Some(p) = detections::processing(&state.pool, trip_id).await? else {
        return Ok(ProcessingView {
            state: "not_requested".into(),
            job_id: None,
            requested_model_id: None,
            requested_at: None,
            progress: None,
            failure: None,
            model_id: None,
            processed_at: None,
            summary: None,
        });
    };
    let job = db::queue::get(&state.pool, p.job_id).await?;
    let current = p.processed_at.is_some_and(|t| t >= p.requested_at);
    let state_name = if p.failure.is_some() {
        "failed"
    } else if current {
        "processed"
    } else if job
        .as_ref()
        .is_some_and(|j| j.state == db::queue::JobState::Running)
    {
        "running"
    } else {
        "queued"
    };
    Ok(ProcessingView {
        state: state_name.into(),
        job_id: Some(p.job_id),
        requested_model_id: Some(p.requested_model_id),
        requested_at: Some(p.requested_at),
        progress: if current {
            None
        } else {
            job.and_then(|j| j.progress)
        },
        failure: p.failure,
        model_id: p.model_id,
        processed_at: p.processed_at,
        summary: p.summary,
    })
}

fn wants_csv(query: Option<&str>, headers: &HeaderMap) -> Result<bool, ApiError> {
    let mut csv = headers
        .get(header::ACCEPT)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|a| a.contains("text/csv"));
    for pair in query.unwrap_or("").split('&').filter(|p| !p.is_empty()) {
        match pair.split_once('=').unwrap_or((pair, "")) {
            ("format", "csv") => csv = true,
            ("format", "json") => csv = false,
            ("format", v) => {
                return Err(ApiError::invalid_at(
                    "query.format",
                    format!("{v:?} is not csv or json"),
                ));
            }
            (k, _) => {
                return Err(ApiError::invalid_at(
                    format!("query.{k}"),
                    "unknown parameter (known: format)",
                ));
            }
        }
    }
    Ok(csv)
}

/// A CSV field: quoted when it holds a comma, quote or line break.
pub(crate) fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_owned()
    }
}

/// A trip's processing state and detections (JSON or CSV).
#[utoipa::path(get, path = "/api/v1/trips/{trip}/detections",
    params(("trip" = i64, Path, minimum = 1, maximum = 9.0e18), ("format" = Option<String>, Query, pattern = "^(csv|json)$", description = "else by Accept; default json")),
    responses((status = 200, description = "JSON, or CSV: trip_id,channel,t_s,line,track,km,rail,kind,probability,peak_aba_m_per_s2,site_id",
                content((TripDetections = "application/json"), (String = "text/csv"))),
              (status = 404, body = crate::Problem, content_type = "application/problem+json"),
              (status = 422, body = crate::Problem, content_type = "application/problem+json")))]
pub async fn trip_detections(
    State(state): State<AppState>,
    Path(raw): Path<String>,
    RawQuery(query): RawQuery,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let csv = wants_csv(query.as_deref(), &headers)?;
    let trip_id = trip_or_404(&state, &raw).await?;
    let rows = detections::list(&state.pool, trip_id).await?;
    if csv {
        let mut out = String::from(
            "trip_id,channel,t_s,line,track,km,rail,kind,probability,peak_aba_m_per_s2,site_id\n",
        );
        for r in &rows {
            let d = &r.detection;
            let _ = writeln!(
                out,
                "{},{},{:.4},{},{},{:.4},{},{},{:.4},{:.1},{}",
                r.trip_id,
                d.channel,
                d.t_s,
                csv_field(&d.line),
                csv_field(d.track.as_deref().unwrap_or("")),
                d.chainage_m / 1000.0,
                d.rail,
                d.kind,
                d.probability,
                d.peak_aba_m_per_s2,
                d.site_id.map(|s| s.to_string()).unwrap_or_default(),
            );
        }
        let mut r = out.into_response();
        r.headers_mut().insert(
            header::CONTENT_TYPE,
            HeaderValue::from_static("text/csv; charset=utf-8"),
        );
        return Ok(r);
    }
    let processing = processing_view(&state, trip_id).await?;
    Ok(Json(TripDetections {
        trip_id,
        processing,
        detections: rows.iter().map(DetectionView::from).collect(),
    })
    .into_response())
}

/// (Re)process a trip: with the model named, or the active one.
#[utoipa::path(post, path = "/api/v1/trips/{trip}/process", params(("trip" = i64, Path, minimum = 1, maximum = 9.0e18)),
    request_body(content = ProcessRequest, description = "optional"),
    responses((status = 202, body = ProcessQueued),
              (status = 404, body = crate::Problem, content_type = "application/problem+json"),
              (status = 409, body = crate::Problem, content_type = "application/problem+json"),
              (status = 422, body = crate::Problem, content_type = "application/problem+json")))]
pub async fn process_trip(
    State(state): State<AppState>,
    Path(raw): Path<String>,
    body: axum::body::Bytes,
) -> Result<(StatusCode, Json<ProcessQueued>), ApiError> {
    let req: ProcessRequest = if body.iter().all(u8::is_ascii_whitespace) {
        ProcessRequest::default()
    } else {
        serde_json::from_slice(&body).map_err(|e| ApiError::invalid_at("body", e.to_string()))?
    };
    let trip_id = trip_or_404(&state, &raw).await?;
    let model_id = match req.model_id {
        Some(m) => {
            let rec = models::get(&state.pool, m).await?.ok_or_else(|| {
                ApiError::invalid_at("body.model_id", format!("model {m} does not exist"))
            })?;
            if !matches!(rec.state, ModelState::Ready | ModelState::Active) {
                return Err(ApiError::Conflict(format!(
                    "model {m} is not trained (ready or active)"
                )));
            }
            m
        }
        None => models::active(&state.pool).await?.ok_or_else(|| {
            ApiError::Conflict(
                "no model is active: train one (POST /api/v1/models) or name one".into(),
            )
        })?,
    };
    let mut tx = state.pool.begin().await.map_err(db::DbError::from)?;
    let job_id = detections::request(&mut tx, trip_id, model_id).await?;
    tx.commit().await.map_err(db::DbError::from)?;
    Ok((
        StatusCode::ACCEPTED,
        Json(ProcessQueued {
            trip_id,
            model_id,
            job_id,
        }),
    ))
}
