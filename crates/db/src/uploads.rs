//! tus uploads and their stored parts (`migrations/0002_trips.sql`, `0007_…`).
//!
//! An upload's bytes live in blobs under its own folder, [`upload_folder`]; a PATCH
//! writes one blob per attempt ([`part_key`]) and records it as a part only if it
//! still holds the upload's claim and the offset it started from. So the blob store
//! may hold attempts that were never recorded (a refused PATCH, a server that died),
//! and whoever deletes an upload deletes its whole folder.
//!
//! One PATCH at a time per upload: [`claim_patch`] takes the upload for a PATCH with a
//! token and a lease, [`renew_patch`] extends the lease while the body streams, and
//! [`append_part`] records the part and ends the claim; a claim whose server died
//! lapses with its lease.

use std::time::Duration;

use chrono::{DateTime, Utc};
use serde_json::Value;
use sqlx::{PgExecutor, PgPool};
use uuid::Uuid;

use crate::DbError;

/// A tus upload.
#[derive(Debug, Clone, sqlx::FromRow)]
pub struct UploadRecord {
    pub id: Uuid,
    pub length: i64,
    pub offset: i64,
    pub filename: String,
    pub role: String,
    pub sha256: Option<String>,
    pub metadata: Value,
    pub created_at: DateTime<Utc>,
    pub expires_at: DateTime<Utc>,
    pub completed_at: Option<DateTime<Utc>>,
    pub bundle_id: Option<i64>,
    /// The token that created it (`None` for uploads older than access control).
    pub owner_token_id: Option<i64>,
}

/// What creating an upload needs.
#[derive(Debug, Clone)]
pub struct NewUpload {
    pub id: Uuid,
    pub length: i64,
    pub filename: String,
    pub role: String,
    pub sha256: Option<String>,
    pub metadata: Value,
    pub expires_at: DateTime<Utc>,
    /// The token that creates it.
    pub owner_token_id: i64,
}

/// One stored chunk of an upload: bytes `[offset, offset + length)` in blob `blob_key`.
#[derive(Debug, Clone, PartialEq, Eq, sqlx::FromRow)]
pub struct UploadPart {
    pub offset: i64,
    pub length: i64,
    pub blob_key: String,
    /// SHA-256 of the part, hex: computed when the PATCH carried `Upload-Checksum`.
    pub sha256: Option<String>,
}

/// The blob folder of an upload's parts.
pub fn upload_folder(id: Uuid) -> String {
    format!("uploads/{id}")
}

/// The blob of one PATCH `attempt` at `offset`: its own key, so two PATCHes at one
/// offset never write, or delete, each other's bytes.
pub fn part_key(id: Uuid, offset: i64, attempt: Uuid) -> String {
    format!("{}/{offset:020}.{}", upload_folder(id), attempt.simple())
}

const UPLOAD_COLUMNS: &str = r#"id, length, "offset", filename, role, sha256, metadata,
    created_at, expires_at, completed_at, bundle_id, owner_token_id"#;

pub async fn create_upload(pool: &PgPool, u: &NewUpload) -> Result<UploadRecord, DbError> {
    let sql = format!(
        "INSERT INTO upload (id, length, filename, role, sha256, metadata, expires_at,
                             completed_at, owner_token_id)
         VALUES ($1, $2, $3, $4, $5, $6, $7, CASE WHEN $2 = 0 THEN now() END, $8)
         RETURNING {UPLOAD_COLUMNS}"
    );
    let rec = sqlx::query_as::<_, UploadRecord>(sqlx::AssertSqlSafe(sql))
        .bind(u.id)
        .bind(u.length)
        .bind(&u.filename)
        .bind(&u.role)
        .bind(&u.sha256)
        .bind(&*crate::storable_json(&u.metadata))
        .bind(u.expires_at)
        .bind(u.owner_token_id)
        .fetch_one(pool)
        .await?;
    Ok(rec)
}

pub async fn get_upload(
    conn: impl PgExecutor<'_>,
    id: Uuid,
) -> Result<Option<UploadRecord>, DbError> {
    let sql = format!("SELECT {UPLOAD_COLUMNS} FROM upload WHERE id = $1");
    Ok(sqlx::query_as::<_, UploadRecord>(sqlx::AssertSqlSafe(sql))
        .bind(id)
        .fetch_optional(conn)
        .await?)
}

/// The bytes the uploads not yet cleaned up hold or are owed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StagedBytes {
    /// Sum of the uploads' declared lengths.
    pub declared: i64,
    /// Of those, the bytes not yet received.
    pub outstanding: i64,
}

/// What the uploads hold and are owed ([`StagedBytes`]).
pub async fn staged_bytes(conn: impl PgExecutor<'_>) -> Result<StagedBytes, DbError> {
    let (declared, outstanding): (i64, i64) = sqlx::query_as(
        r#"SELECT coalesce(sum(length), 0)::bigint, coalesce(sum(length - "offset"), 0)::bigint
             FROM upload"#,
    )
    .fetch_one(conn)
    .await?;
    Ok(StagedBytes {
        declared,
        outstanding,
    })
}

/// How many parts the upload has.
pub async fn part_count(conn: impl PgExecutor<'_>, id: Uuid) -> Result<i64, DbError> {
    Ok(
        sqlx::query_scalar("SELECT count(*) FROM upload_part WHERE upload_id = $1")
            .bind(id)
            .fetch_one(conn)
            .await?,
    )
}

/// The upload's parts in offset order.
pub async fn upload_parts(conn: impl PgExecutor<'_>, id: Uuid) -> Result<Vec<UploadPart>, DbError> {
    Ok(sqlx::query_as::<_, UploadPart>(
        r#"SELECT "offset", length, blob_key, sha256 FROM upload_part
            WHERE upload_id = $1 ORDER BY "offset""#,
    )
    .bind(id)
    .fetch_all(conn)
    .await?)
}

fn interval(d: Duration) -> sqlx::postgres::types::PgInterval {
    sqlx::postgres::types::PgInterval {
        months: 0,
        days: 0,
        microseconds: i64::try_from(d.as_micros()).unwrap_or(i64::MAX),
    }
}

/// Whether a PATCH got the upload.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PatchClaim {
    /// The upload is this PATCH's until [`append_part`] or [`release_patch`], while
    /// [`renew_patch`] keeps the lease.
    Claimed,
    /// Another PATCH holds the upload, or its offset is no longer the one the PATCH
    /// starts from, or the upload takes no bytes (gone, expired, its bundle sealed).
    Refused,
}

/// Claims the upload for one PATCH starting at `offset`, for `lease`: refused while
/// another PATCH holds an unexpired claim.
///
/// Claims, renewals and releases commit with `synchronous_commit = off` (for their own
/// statement's transaction only), as the queue's claims do: they are visible at once
/// but do not wait for a WAL flush, which would add an fsync to every PATCH. A claim
/// lost in a database crash is one whose PATCH cannot record its part either (its
/// append checks the claim); a lost release lapses with the lease.
pub async fn claim_patch(
    pool: &PgPool,
    id: Uuid,
    offset: i64,
    token: Uuid,
    lease: Duration,
) -> Result<PatchClaim, DbError> {
    let done = sqlx::query(
        r#"UPDATE upload SET patch_token = $3, patch_expires_at = now() + $4
            WHERE id = $1 AND "offset" = $2 AND expires_at > now()
              AND (patch_token IS NULL OR patch_expires_at <= now())
              AND set_config('synchronous_commit', 'off', true) IS NOT NULL"#,
    )
    .bind(id)
    .bind(offset)
    .bind(token)
    .bind(interval(lease))
    .execute(pool)
    .await?;
    Ok(if done.rows_affected() == 1 {
        PatchClaim::Claimed
    } else {
        PatchClaim::Refused
    })
}

/// Extends this PATCH's claim by `lease`; `false` when it no longer holds it (its
/// lease lapsed and another PATCH took the upload, or the upload is gone).
pub async fn renew_patch(
    pool: &PgPool,
    id: Uuid,
    token: Uuid,
    lease: Duration,
) -> Result<bool, DbError> {
    let done = sqlx::query(
        "UPDATE upload SET patch_expires_at = now() + $3
          WHERE id = $1 AND patch_token = $2
            AND set_config('synchronous_commit', 'off', true) IS NOT NULL",
    )
    .bind(id)
    .bind(token)
    .bind(interval(lease))
    .execute(pool)
    .await?;
    Ok(done.rows_affected() == 1)
}

/// Ends this PATCH's claim without a part (nothing was kept). No-op when it holds
/// none any more.
pub async fn release_patch(pool: &PgPool, id: Uuid, token: Uuid) -> Result<(), DbError> {
    sqlx::query(
        "UPDATE upload SET patch_token = NULL, patch_expires_at = NULL
          WHERE id = $1 AND patch_token = $2
            AND set_config('synchronous_commit', 'off', true) IS NOT NULL",
    )
    .bind(id)
    .bind(token)
    .execute(pool)
    .await?;
    Ok(())
}

/// Why a part could not be appended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum AppendOutcome {
    /// Appended; the upload's new offset.
    Appended { offset: i64 },
    /// The PATCH lost its claim, or the upload is gone, expired, or its bundle sealed
    /// or decided: the part was not recorded.
    Conflict,
}

/// Records `part` at `part.offset` for the PATCH holding claim `token`, and ends the
/// claim. The upload must be unbundled or in an open bundle. When the part completes
/// the upload, `file_sha256` (the server's digest of the whole file, already checked
/// against a declared one) becomes the upload's `sha256` in the same statement, so a
/// complete upload always carries a verified digest; a completing part without one is
/// not recorded (`Conflict`).
pub async fn append_part(
    pool: &PgPool,
    id: Uuid,
    token: Uuid,
    part: &UploadPart,
    file_sha256: Option<&str>,
) -> Result<AppendOutcome, DbError> {
    let mut tx = pool.begin().await?;
    let row: Option<(i64,)> = sqlx::query_as(
        r#"UPDATE upload SET "offset" = "offset" + $3,
                  completed_at = CASE WHEN "offset" + $3 = length THEN now() END,
                  sha256 = CASE WHEN "offset" + $3 = length THEN $4 ELSE sha256 END,
                  patch_token = NULL, patch_expires_at = NULL
            WHERE id = $1 AND "offset" = $2 AND "offset" + $3 <= length
              AND patch_token = $5 AND expires_at > now()
              AND (bundle_id IS NULL OR bundle_id IN (
                    SELECT b.id FROM bundle b
                     WHERE b.sealed_at IS NULL AND b.state IN ('queued', 'validating')))
              AND ("offset" + $3 < length OR $4 IS NOT NULL)
           RETURNING "offset""#,
    )
    .bind(id)
    .bind(part.offset)
    .bind(part.length)
    .bind(file_sha256)
    .bind(token)
    .fetch_optional(&mut *tx)
    .await?;
    let Some((offset,)) = row else {
        return Ok(AppendOutcome::Conflict);
    };
    sqlx::query(
        r#"INSERT INTO upload_part (upload_id, "offset", length, blob_key, sha256)
           VALUES ($1, $2, $3, $4, $5)"#,
    )
    .bind(id)
    .bind(part.offset)
    .bind(part.length)
    .bind(&part.blob_key)
    .bind(&part.sha256)
    .execute(&mut *tx)
    .await?;
    tx.commit().await?;
    Ok(AppendOutcome::Appended { offset })
}

/// Drops every part of an unbundled upload and sets its offset back to 0 (the
/// whole-file checksum did not match), for the PATCH holding claim `token`, whose
/// claim ends. Returns the blob keys to delete; none for a bundled upload, whose
/// parts are never dropped ([`crate::bundles::create`]).
pub async fn reset_upload(pool: &PgPool, id: Uuid, token: Uuid) -> Result<Vec<String>, DbError> {
    let mut tx = pool.begin().await?;
    let reset = sqlx::query(
        r#"UPDATE upload SET "offset" = 0, completed_at = NULL, patch_token = NULL,
                  patch_expires_at = NULL
            WHERE id = $1 AND bundle_id IS NULL AND patch_token = $2"#,
    )
    .bind(id)
    .bind(token)
    .execute(&mut *tx)
    .await?;
    if reset.rows_affected() == 0 {
        return Ok(Vec::new());
    }
    let keys: Vec<(String,)> =
        sqlx::query_as("DELETE FROM upload_part WHERE upload_id = $1 RETURNING blob_key")
            .bind(id)
            .fetch_all(&mut *tx)
            .await?;
    tx.commit().await?;
    Ok(keys.into_iter().map(|(k,)| k).collect())
}

/// Deletes an upload that no bundle names; `false` when absent or bundled. Its blob
/// folder ([`upload_folder`]) is the caller's to delete.
pub async fn delete_upload(pool: &PgPool, id: Uuid) -> Result<bool, DbError> {
    let done = sqlx::query("DELETE FROM upload WHERE id = $1 AND bundle_id IS NULL")
        .bind(id)
        .execute(pool)
        .await?;
    Ok(done.rows_affected() == 1)
}

/// Deletes up to `limit` expired, unbundled uploads; returns their ids (whose blob
/// folders are the caller's to delete).
pub async fn take_expired_uploads(pool: &PgPool, limit: i64) -> Result<Vec<Uuid>, DbError> {
    let ids: Vec<(Uuid,)> = sqlx::query_as(
        "DELETE FROM upload WHERE id IN (
             SELECT id FROM upload WHERE bundle_id IS NULL AND expires_at <= now()
              ORDER BY expires_at LIMIT $1 FOR UPDATE SKIP LOCKED)
         RETURNING id",
    )
    .bind(limit)
    .fetch_all(pool)
    .await?;
    Ok(ids.into_iter().map(|(i,)| i).collect())
}

/// Number of upload rows (tests).
pub async fn count_uploads(conn: impl PgExecutor<'_>) -> Result<i64, DbError> {
    let (n,): (i64,) = sqlx::query_as("SELECT count(*) FROM upload")
        .fetch_one(conn)
        .await?;
    Ok(n)
}
