//! The trip catalogue: `GET /api/v1/trips`.

use axum::Json;
use axum::extract::{RawQuery, State};
use chrono::{DateTime, Utc};
use serde::Serialize;
use utoipa::ToSchema;

use crate::AppState;
use crate::error::{ApiError, ProblemItem};

/// Default and largest page size.
const DEFAULT_LIMIT: i64 = 100;
const MAX_LIMIT: i64 = 500;

/// One trip of the catalogue.
#[derive(Debug, Serialize, ToSchema)]
pub struct TripListItem {
    pub id: i64,
    pub vehicle: String,
    pub recorded_at: Option<DateTime<Utc>>,
    /// `forward` or `reverse`.
    pub orientation: String,
    pub duration_s: f64,
    pub n_channels: i64,
    /// Line of the first position fix.
    pub line: Option<String>,
    /// km of the first and the last position fix.
    pub start_km: Option<f64>,
    pub end_km: Option<f64>,
    /// Ground-truth defects registered with the trip (labelled campaigns).
    pub n_defects: i64,
    pub n_warnings: i64,
}

/// A page of the catalogue.
#[derive(Debug, Serialize, ToSchema)]
pub struct TripList {
    pub trips: Vec<TripListItem>,
    /// Pass as `before` for the next page; absent on the last page.
    pub next_before: Option<i64>,
}

/// Trips, newest first, `limit` per page (1–500, default 100), keyset-paginated by `before`.
#[utoipa::path(get, path = "/api/v1/trips",
    params(("limit" = Option<i64>, Query, minimum = 1, maximum = 500, description = "default 100"),
           ("before" = Option<i64>, Query, minimum = 1, maximum = 9.0e18, description = "list ids below this")),
    responses((status = 200, body = TripList),
              (status = 422, body = crate::Problem, content_type = "application/problem+json")))]
pub async fn list_trips(
    State(state): State<AppState>,
    RawQuery(query): RawQuery,
) -> Result<Json<TripList>, ApiError> {
    let mut limit = DEFAULT_LIMIT;
    let mut before = None;
    let mut errors = Vec::new();
    for pair in query
        .as_deref()
        .unwrap_or("")
        .split('&')
        .filter(|p| !p.is_empty())
    {
        let (key, value) = pair.split_once('=').unwrap_or((pair, ""));
        let loc = format!("query.{key}");
        match key {
            "limit" => match value.parse::<i64>() {
                Ok(v) if (1..=MAX_LIMIT).contains(&v) => limit = v,
                _ => errors.push(ProblemItem {
                    location: loc,
                    reason: format!("{value:?} is not a whole number in 1..={MAX_LIMIT}"),
                }),
            },
            "before" => match value.parse::<i64>() {
                Ok(v) if (1..=crate::error::MAX_ID).contains(&v) => before = Some(v),
                _ => errors.push(ProblemItem {
                    location: loc,
                    reason: format!("{value:?} is not a positive trip id"),
                }),
            },
            _ => errors.push(ProblemItem {
                location: loc,
                reason: "unknown parameter (known: limit, before)".into(),
            }),
        }
    }
    if !errors.is_empty() {
        let detail = errors
            .iter()
            .map(|e| format!("{}: {}", e.location, e.reason))
            .collect::<Vec<_>>()
            .join("; ");
        return Err(ApiError::BadRequest { detail, errors });
    }
    let rows = db::catalog::list_trips(&state.pool, limit + 1, before).await?;
    let more = rows.len() as i64 > limit;
    let trips: Vec<TripListItem> = rows
        .into_iter()
        .take(limit as usize)
        .map(|r| TripListItem {
            id: r.id,
            vehicle: r.vehicle,
            recorded_at: r.recorded_at,
            orientation: r.orientation,
            duration_s: r.duration_s,
            n_channels: r.n_channels,
            line: r.line,
            start_km: r.first_chainage_m.map(|m| m / 1000.0),
            end_km: r.last_chainage_m.map(|m| m / 1000.0),
            n_defects: r.n_defects,
            n_warnings: r.n_warnings,
        })
        .collect();
    let next_before = if more {
        trips.last().map(|t| t.id)
    } else {
        None
    };
    Ok(Json(TripList { trips, next_before }))
}
