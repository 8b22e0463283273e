//! `/api/v1/audit`: the audit log for admins, newest first, in pages.

use axum::Json;
use axum::extract::{Query, State};
use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use crate::error::MAX_ID;
use crate::{ApiError, AppState};

/// Largest page.
const MAX_LIMIT: i64 = 1000;

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct AuditQuery {
    /// Only the requests of this token.
    #[param(minimum = 1, maximum = 9.0e18)]
    pub actor_token_id: Option<i64>,
    /// Only events older than this one (the previous page's `next_before_id`).
    #[param(minimum = 1, maximum = 9.0e18)]
    pub before_id: Option<i64>,
    /// Events per page, 1 to 1000 (100 if absent).
    #[param(minimum = 1, maximum = 1000)]
    pub limit: Option<i64>,
}

/// One recorded request.
#[derive(Debug, Serialize, ToSchema)]
pub struct AuditEvent {
    pub id: i64,
    pub at: DateTime<Utc>,
    /// The caller's token (absent: an unknown token, or a failed login).
    pub actor_token_id: Option<i64>,
    pub actor_label: Option<String>,
    pub client_addr: Option<String>,
    pub method: String,
    /// The route's template, e.g. `/api/v1/uploads/{id}`.
    pub route: String,
    /// The path asked for.
    pub target: String,
    /// The answer's HTTP status.
    pub status: i16,
    pub request_id: Option<String>,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct AuditPage {
    pub events: Vec<AuditEvent>,
    /// `before_id` of the next page (absent: this is the last).
    pub next_before_id: Option<i64>,
}

/// State-changing requests and logins, newest first.
#[utoipa::path(get, path = "/api/v1/audit", params(AuditQuery), responses((status = 200, body = AuditPage)))]
pub async fn list_events(
    State(state): State<AppState>,
    q: Result<Query<AuditQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Json<AuditPage>, ApiError> {
    let Query(q) = q.map_err(|e| ApiError::invalid_at("query", e.body_text()))?;
    let mut errors = Vec::new();
    for (name, v) in [
        ("actor_token_id", q.actor_token_id),
        ("before_id", q.before_id),
    ] {
        if v.is_some_and(|v| !(1..=MAX_ID).contains(&v)) {
            errors.push((name, format!("an id in 1..={MAX_ID}")));
        }
    }
    let limit = q.limit.unwrap_or(100);
    if !(1..=MAX_LIMIT).contains(&limit) {
        errors.push(("limit", format!("1 to {MAX_LIMIT}")));
    }
    if !errors.is_empty() {
        return Err(ApiError::invalid(
            errors
                .into_iter()
                .map(|(l, r)| crate::ProblemItem {
                    location: format!("query.{l}"),
                    reason: r,
                })
                .collect(),
        ));
    }
    let rows = db::audit::list(
        &state.pool,
        db::audit::Query {
            actor_token_id: q.actor_token_id,
            before_id: q.before_id,
            limit,
        },
    )
    .await?;
    let next_before_id = (rows.len() as i64 == limit)
        .then(|| rows.last().map(|e| e.id))
        .flatten();
    Ok(Json(AuditPage {
        events: rows
            .into_iter()
            .map(|e| AuditEvent {
                id: e.id,
                at: e.at,
                actor_token_id: e.actor_token_id,
                actor_label: e.actor_label,
                client_addr: e.client_addr,
                method: e.method,
                route: e.route,
                target: e.target,
                status: e.status,
                request_id: e.request_id,
            })
            .collect(),
        next_before_id,
    }))
}
