//! API tokens (`migrations/0010_api_tokens.sql`): created with a role and a label,
//! looked up by the SHA-256 of their secret (the secret itself is never stored),
//! revoked, or past their expiry. A lookup that finds a usable token records its use
//! (at most once a minute).

use chrono::{DateTime, Utc};
use serde::Serialize;
use sqlx::PgExecutor;

use crate::DbError;

/// What a token may do; each role includes the ones before it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, sqlx::Type, Serialize)]
#[sqlx(type_name = "api_role", rename_all = "lowercase")]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// Reads everything.
    Viewer,
    /// Uploads trips (a depot's token).
    Uploader,
    /// Simulations, studies, training, the defect registry, verdicts.
    Engineer,
    /// Tokens.
    Admin,
}

impl Role {
    pub const ALL: [Role; 4] = [Role::Viewer, Role::Uploader, Role::Engineer, Role::Admin];

    pub fn as_str(self) -> &'static str {
        match self {
            Role::Viewer => "viewer",
            Role::Uploader => "uploader",
            Role::Engineer => "engineer",
            Role::Admin => "admin",
        }
    }

    pub fn parse(s: &str) -> Option<Role> {
        Role::ALL.into_iter().find(|r| r.as_str() == s)
    }

    /// Whether this role may do what `needed` may.
    pub fn includes(self, needed: Role) -> bool {
        self >= needed
    }
}

/// Longest label, characters (the schema's bound).
pub const MAX_LABEL_CHARS: usize = 100;
/// Longest lifetime a token may be given, days (a hundred years).
pub const MAX_LIFETIME_DAYS: f64 = 36_500.0;

/// The label to store (trimmed), or why it cannot be one.
pub fn check_label(label: &str) -> Result<&str, String> {
    let t = label.trim();
    let n = t.chars().count();
    if n == 0 || n > MAX_LABEL_CHARS || t.chars().any(char::is_control) {
        return Err(format!(
            "a label is 1 to {MAX_LABEL_CHARS} characters without control characters"
        ));
    }
    Ok(t)
}

/// The expiry `days` from now, or why it cannot be one.
pub fn expiry_after_days(days: f64) -> Result<DateTime<Utc>, String> {
    if !(days.is_finite() && days > 0.0 && days <= MAX_LIFETIME_DAYS) {
        return Err(format!(
            "a lifetime is a number of days in (0, {MAX_LIFETIME_DAYS}], got {days}"
        ));
    }
    #[allow(clippy::cast_possible_truncation)]
    let ms = (days * 86_400_000.0).round() as i64;
    Ok(Utc::now() + chrono::Duration::milliseconds(ms))
}

/// A token to create: its secret's SHA-256 (the caller mints the secret).
#[derive(Debug, Clone)]
pub struct NewToken<'a> {
    pub label: &'a str,
    pub role: Role,
    pub secret_sha256: [u8; 32],
    /// Who made it: an admin token's label, or `cli` for the database's own user.
    pub created_by: &'a str,
    pub expires_at: Option<DateTime<Utc>>,
}

/// A token as listed: everything but its secret (which is not stored).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, sqlx::FromRow)]
pub struct TokenRecord {
    pub id: i64,
    pub label: String,
    pub role: Role,
    pub created_at: DateTime<Utc>,
    pub created_by: String,
    pub expires_at: Option<DateTime<Utc>>,
    pub last_used_at: Option<DateTime<Utc>>,
    pub revoked_at: Option<DateTime<Utc>>,
}

/// The columns of a [`TokenRecord`] (a macro: sqlx takes only literal SQL).
macro_rules! columns {
    () => {
        "id, label, role, created_at, created_by, expires_at, last_used_at, revoked_at"
    };
}

pub async fn create(db: impl PgExecutor<'_>, t: &NewToken<'_>) -> Result<TokenRecord, DbError> {
    Ok(sqlx::query_as::<_, TokenRecord>(concat!(
        "INSERT INTO api_token (label, role, secret_sha256, created_by, expires_at) \
         VALUES ($1, $2, $3, $4, $5) RETURNING ",
        columns!()
    ))
    .bind(t.label)
    .bind(t.role)
    .bind(&t.secret_sha256[..])
    .bind(t.created_by)
    .bind(t.expires_at)
    .fetch_one(db)
    .await?)
}

/// Every token, newest first.
pub async fn list(db: impl PgExecutor<'_>) -> Result<Vec<TokenRecord>, DbError> {
    Ok(sqlx::query_as::<_, TokenRecord>(concat!(
        "SELECT ",
        columns!(),
        " FROM api_token ORDER BY id DESC"
    ))
    .fetch_all(db)
    .await?)
}

/// Revokes a token (a second revocation keeps the first time); `None` if there is no
/// such token.
pub async fn revoke(db: impl PgExecutor<'_>, id: i64) -> Result<Option<TokenRecord>, DbError> {
    Ok(sqlx::query_as::<_, TokenRecord>(concat!(
        "UPDATE api_token SET revoked_at = coalesce(revoked_at, now()) WHERE id = $1 \
         RETURNING ",
        columns!()
    ))
    .bind(id)
    .fetch_optional(db)
    .await?)
}

/// The token whose secret hashes to `secret_sha256`, if it is neither revoked nor
/// expired. Its use is recorded at most once a minute: a write per request would
/// serialise every request of a token (a page's tile requests) on its row.
pub async fn authenticate(
    db: impl PgExecutor<'_>,
    secret_sha256: &[u8; 32],
) -> Result<Option<TokenRecord>, DbError> {
    Ok(sqlx::query_as::<_, TokenRecord>(concat!(
        "WITH t AS (SELECT ",
        columns!(),
        " FROM api_token WHERE secret_sha256 = $1 AND revoked_at IS NULL \
           AND (expires_at IS NULL OR expires_at > now())), \
         used AS (UPDATE api_token SET last_used_at = now() \
           WHERE id = (SELECT id FROM t) \
             AND (last_used_at IS NULL OR last_used_at < now() - interval '1 minute') \
           RETURNING last_used_at) \
         SELECT id, label, role, created_at, created_by, expires_at, \
                coalesce((SELECT last_used_at FROM used), t.last_used_at) AS last_used_at, \
                revoked_at FROM t"
    ))
    .bind(&secret_sha256[..])
    .fetch_optional(db)
    .await?)
}
