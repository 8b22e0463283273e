//! `/api/v1/tokens`: API tokens for admins, as `squatwatch token` makes them on the
//! database directly. A new token's secret is in the creation's answer only.

use axum::Json;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use chrono::{DateTime, Utc};
use db::tokens::{self, Role, TokenRecord};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::access::Caller;
use crate::error::positive_id;
use crate::{ApiError, AppState, auth};

/// A token as listed: everything but its secret (which is not stored).
#[derive(Debug, Serialize, ToSchema)]
pub struct TokenView {
    pub id: i64,
    pub label: String,
    /// viewer, uploader, engineer or admin.
    #[schema(value_type = String)]
    pub role: Role,
    pub created_at: DateTime<Utc>,
    pub created_by: String,
    pub expires_at: Option<DateTime<Utc>>,
    pub last_used_at: Option<DateTime<Utc>>,
    pub revoked_at: Option<DateTime<Utc>>,
}

impl From<TokenRecord> for TokenView {
    fn from(t: TokenRecord) -> Self {
        TokenView {
            id: t.id,
            label: t.label,
            role: t.role,
            created_at: t.created_at,
            created_by: t.created_by,
            expires_at: t.expires_at,
            last_used_at: t.last_used_at,
            revoked_at: t.revoked_at,
        }
    }
}

#[derive(Debug, Serialize, ToSchema)]
pub struct TokenList {
    /// Newest first.
    pub tokens: Vec<TokenView>,
}

/// A token to make.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewTokenRequest {
    /// What it is for, e.g. "depot Frankfurt" (1 to 100 characters).
    pub label: String,
    /// viewer, uploader, engineer or admin.
    #[schema(pattern = "^(viewer|uploader|engineer|admin)$")]
    pub role: String,
    /// Days until it expires (never, if absent).
    #[schema(minimum = 0.001, maximum = 36500.0)]
    pub expires_in_days: Option<f64>,
}

/// A token made: its secret, shown this once.
#[derive(Debug, Serialize, ToSchema)]
pub struct CreatedToken {
    pub token: TokenView,
    /// `swt_…`: send it as `Authorization: Bearer`; it cannot be shown again.
    pub secret: String,
}

/// Every token, without secrets.
#[utoipa::path(get, path = "/api/v1/tokens", responses((status = 200, body = TokenList)))]
pub async fn list_tokens(State(state): State<AppState>) -> Result<Json<TokenList>, ApiError> {
    let tokens = tokens::list(&state.pool).await?;
    Ok(Json(TokenList {
        tokens: tokens.into_iter().map(TokenView::from).collect(),
    }))
}

/// Makes a token; its secret is in this answer only.
#[utoipa::path(post, path = "/api/v1/tokens", request_body = NewTokenRequest, responses(
    (status = 201, body = CreatedToken),
))]
pub async fn create_token(
    State(state): State<AppState>,
    caller: Caller,
    body: Result<Json<NewTokenRequest>, axum::extract::rejection::JsonRejection>,
) -> Result<(StatusCode, Json<CreatedToken>), ApiError> {
    let Json(req) = body.map_err(|e| ApiError::invalid_at("body", e.body_text()))?;
    let mut errors = Vec::new();
    let label = tokens::check_label(&req.label)
        .map_err(|e| errors.push(("body.label", e)))
        .ok();
    let role = Role::parse(&req.role)
        .ok_or_else(|| errors.push(("body.role", "viewer, uploader, engineer or admin".into())))
        .ok();
    let expires_at = req
        .expires_in_days
        .map(tokens::expiry_after_days)
        .transpose()
        .map_err(|e| errors.push(("body.expires_in_days", e)))
        .ok()
        .flatten();
    let (Some(label), Some(role)) = (label, role) else {
        return Err(invalid(errors));
    };
    if !errors.is_empty() {
        return Err(invalid(errors));
    }
    let by = format!("token {} ({})", caller.token_id, caller.label);
    let by: String = by.chars().take(tokens::MAX_LABEL_CHARS).collect();
    let (t, secret) = auth::issue(&state.pool, label, role, &by, expires_at).await?;
    Ok((
        StatusCode::CREATED,
        Json(CreatedToken {
            token: t.into(),
            secret,
        }),
    ))
}

fn invalid(errors: Vec<(&str, String)>) -> ApiError {
    ApiError::invalid(
        errors
            .into_iter()
            .map(|(l, r)| crate::ProblemItem {
                location: l.into(),
                reason: r,
            })
            .collect(),
    )
}

/// Revokes a token: it is refused from then on, and so are its browser sessions.
#[utoipa::path(delete, path = "/api/v1/tokens/{id}", params(("id" = i64, Path, minimum = 1, maximum = 9.0e18)), responses(
    (status = 200, body = TokenView, description = "revoked (or revoked already)"),
    (status = 404, body = crate::Problem, content_type = "application/problem+json"),
))]
pub async fn revoke_token(
    State(state): State<AppState>,
    Path(raw): Path<String>,
) -> Result<Json<TokenView>, ApiError> {
    let id = positive_id(&raw, "token")?;
    let t = tokens::revoke(&state.pool, id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("token {id}")))?;
    state.remembered.forget_token(id);
    Ok(Json(t.into()))
}
