//! The audit log (`migrations/0011_access.sql`): every state-changing request of a known
//! caller and every login attempt, appended by the server and read by admins.

use chrono::{DateTime, Utc};
use serde::Serialize;
use sqlx::PgExecutor;

use crate::DbError;

/// One request to record.
#[derive(Debug, Clone)]
pub struct NewEvent<'a> {
    pub actor_token_id: Option<i64>,
    pub actor_label: Option<&'a str>,
    pub client_addr: Option<String>,
    pub method: &'a str,
    pub route: &'a str,
    pub target: &'a str,
    pub status: u16,
    pub request_id: Option<&'a str>,
}

/// A recorded request.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, sqlx::FromRow)]
pub struct Event {
    pub id: i64,
    pub at: DateTime<Utc>,
    pub actor_token_id: Option<i64>,
    pub actor_label: Option<String>,
    pub client_addr: Option<String>,
    pub method: String,
    pub route: String,
    pub target: String,
    pub status: i16,
    pub request_id: Option<String>,
}

/// Which events to read: newest first, below `before_id`, of one actor.
#[derive(Debug, Clone, Copy)]
pub struct Query {
    pub actor_token_id: Option<i64>,
    pub before_id: Option<i64>,
    pub limit: i64,
}

pub async fn append(db: impl PgExecutor<'_>, e: &NewEvent<'_>) -> Result<(), DbError> {
    sqlx::query(
        "INSERT INTO audit_event (actor_token_id, actor_label, client_addr, method, route, \
         target, status, request_id) VALUES ($1, $2, $3, $4, $5, $6, $7, $8)",
    )
    .bind(e.actor_token_id)
    .bind(e.actor_label)
    .bind(&e.client_addr)
    .bind(e.method)
    .bind(e.route)
    .bind(e.target)
    .bind(i16::try_from(e.status).unwrap_or(i16::MAX))
    .bind(e.request_id)
    .execute(db)
    .await?;
    Ok(())
}

pub async fn list(db: impl PgExecutor<'_>, q: Query) -> Result<Vec<Event>, DbError> {
    Ok(sqlx::query_as::<_, Event>(
        "SELECT id, at, actor_token_id, actor_label, client_addr, method, route, target, \
                status, request_id \
           FROM audit_event \
          WHERE ($1::bigint IS NULL OR actor_token_id = $1) \
            AND ($2::bigint IS NULL OR id < $2) \
          ORDER BY id DESC LIMIT $3",
    )
    .bind(q.actor_token_id)
    .bind(q.before_id)
    .bind(q.limit)
    .fetch_all(db)
    .await?)
}
