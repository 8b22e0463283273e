//! Browser sessions (`migrations/0011_access.sql`): opened by logging in with a token,
//! found by the SHA-256 of the cookie's secret. A session is usable while it has not
//! ended or expired and its token is neither revoked nor expired; a lookup records
//! that it was seen (at most once a minute).

use chrono::{DateTime, Utc};
use sqlx::PgExecutor;

use crate::DbError;
use crate::tokens::TokenRecord;

/// A session to open: the SHA-256s of its cookie secret and CSRF token.
#[derive(Debug, Clone)]
pub struct NewSession {
    pub token_id: i64,
    pub secret_sha256: [u8; 32],
    pub csrf_sha256: [u8; 32],
    pub expires_at: DateTime<Utc>,
}

/// A usable session and the token it acts as.
#[derive(Debug, Clone)]
pub struct SessionRecord {
    pub id: i64,
    pub expires_at: DateTime<Utc>,
    pub csrf_sha256: [u8; 32],
    pub token: TokenRecord,
}

pub async fn open(db: impl PgExecutor<'_>, s: &NewSession) -> Result<i64, DbError> {
    let (id,): (i64,) = sqlx::query_as(
        "INSERT INTO browser_session (token_id, secret_sha256, csrf_sha256, expires_at) \
         VALUES ($1, $2, $3, $4) RETURNING id",
    )
    .bind(s.token_id)
    .bind(&s.secret_sha256[..])
    .bind(&s.csrf_sha256[..])
    .bind(s.expires_at)
    .fetch_one(db)
    .await?;
    Ok(id)
}

#[derive(sqlx::FromRow)]
struct Row {
    session_id: i64,
    session_expires_at: DateTime<Utc>,
    csrf_sha256: Vec<u8>,
    #[sqlx(flatten)]
    token: TokenRecord,
}

/// The usable session whose cookie secret hashes to `secret_sha256`; its token's use
/// and the session's are recorded.
pub async fn authenticate(
    db: impl PgExecutor<'_>,
    secret_sha256: &[u8; 32],
) -> Result<Option<SessionRecord>, DbError> {
    // Seen and used are recorded at most once a minute (see `tokens::authenticate`).
    let row: Option<Row> = sqlx::query_as(
        "WITH s AS ( \
           SELECT s.id, s.expires_at, s.csrf_sha256, s.token_id, s.last_seen_at \
             FROM browser_session s JOIN api_token t ON t.id = s.token_id \
            WHERE s.secret_sha256 = $1 AND s.ended_at IS NULL AND s.expires_at > now() \
              AND t.revoked_at IS NULL AND (t.expires_at IS NULL OR t.expires_at > now())), \
         seen AS (UPDATE browser_session SET last_seen_at = now() \
            WHERE id = (SELECT id FROM s) AND last_seen_at < now() - interval '1 minute'), \
         used AS (UPDATE api_token SET last_used_at = now() \
            WHERE id = (SELECT token_id FROM s) \
              AND (last_used_at IS NULL OR last_used_at < now() - interval '1 minute')) \
         SELECT s.id AS session_id, s.expires_at AS session_expires_at, s.csrf_sha256, \
           t.id, t.label, t.role, t.created_at, t.created_by, t.expires_at, \
           t.last_used_at, t.revoked_at \
           FROM s JOIN api_token t ON t.id = s.token_id",
    )
    .bind(&secret_sha256[..])
    .fetch_optional(db)
    .await?;
    row.map(|r| {
        Ok(SessionRecord {
            id: r.session_id,
            expires_at: r.session_expires_at,
            csrf_sha256: r.csrf_sha256.try_into().map_err(|_| {
                DbError::Invalid(format!(
                    "session {}: csrf_sha256 is not 32 bytes",
                    r.session_id
                ))
            })?,
            token: r.token,
        })
    })
    .transpose()
}

/// Ends a session (log out); whether it was still open.
pub async fn end(db: impl PgExecutor<'_>, id: i64) -> Result<bool, DbError> {
    let done = sqlx::query(
        "UPDATE browser_session SET ended_at = now() WHERE id = $1 AND ended_at IS NULL",
    )
    .bind(id)
    .execute(db)
    .await?;
    Ok(done.rows_affected() == 1)
}
