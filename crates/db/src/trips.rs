//! Trip ingest rows: tus uploads and their parts, bundles, and accepted trips with
//! their channels, position fixes and ground-truth defects (`migrations/0002_trips.sql`).
//!
//! Quantities are SI (m, m/s); the HTTP layer converts to km and km/h at its boundary.

use chrono::{DateTime, Utc};
use serde_json::Value;
use sqlx::{PgConnection, PgExecutor, PgPool};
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

const UPLOAD_COLUMNS: &str = r#"id, length, "offset", filename, role, sha256, metadata,
    created_at, expires_at, completed_at, bundle_id"#;

pub async fn create_upload(pool: &PgPool, u: &NewUpload) -> Result<UploadRecord, DbError> {
    let sql = format!(
        "INSERT INTO upload (id, length, filename, role, sha256, metadata, expires_at,
                             completed_at)
         VALUES ($1, $2, $3, $4, $5, $6, $7, CASE WHEN $2 = 0 THEN now() END)
         RETURNING {UPLOAD_COLUMNS}"
    );
    let rec = sqlx::query_as::<_, UploadRecord>(sqlx::AssertSqlSafe(sql))
        .bind(u.id)
        .bind(u.length)
        .bind(&u.filename)
        .bind(&u.role)
        .bind(&u.sha256)
        .bind(&u.metadata)
        .bind(u.expires_at)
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

/// Why a part could not be appended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum AppendOutcome {
    /// Appended; the upload's new offset.
    Appended { offset: i64 },
    /// The upload is gone, expired, already bundled, or its offset moved meanwhile
    /// (a concurrent PATCH): the part was not recorded.
    Conflict,
}

/// Records `part` at `part.offset`, which must be the upload's current offset
/// (optimistic concurrency: a concurrent PATCH that got there first wins), on an
/// unbundled upload or one of an open bundle. When the
/// part completes the upload, `file_sha256` (the server's digest of the whole file,
/// already checked against a declared one) becomes the upload's `sha256` in the same
/// statement, so a complete upload always carries a verified digest; a completing part
/// without one is not recorded (`Conflict`).
pub async fn append_part(
    pool: &PgPool,
    id: Uuid,
    part: &UploadPart,
    file_sha256: Option<&str>,
) -> Result<AppendOutcome, DbError> {
    let mut tx = pool.begin().await?;
    let row: Option<(i64,)> = sqlx::query_as(
        r#"UPDATE upload SET "offset" = "offset" + $3,
                  completed_at = CASE WHEN "offset" + $3 = length THEN now() END,
                  sha256 = CASE WHEN "offset" + $3 = length THEN $4 ELSE sha256 END
            WHERE id = $1 AND "offset" = $2 AND "offset" + $3 <= length
              AND expires_at > now()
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
/// whole-file checksum did not match). Returns the blob keys to delete; none for a
/// bundled upload, whose parts are never dropped ([`create_bundle`]).
pub async fn reset_upload(pool: &PgPool, id: Uuid) -> Result<Vec<String>, DbError> {
    let mut tx = pool.begin().await?;
    let keys: Vec<(String,)> = sqlx::query_as(
        "DELETE FROM upload_part
          WHERE upload_id = (SELECT id FROM upload WHERE id = $1 AND bundle_id IS NULL)
         RETURNING blob_key",
    )
    .bind(id)
    .fetch_all(&mut *tx)
    .await?;
    sqlx::query(
        r#"UPDATE upload SET "offset" = 0, completed_at = NULL
            WHERE id = $1 AND bundle_id IS NULL"#,
    )
    .bind(id)
    .execute(&mut *tx)
    .await?;
    tx.commit().await?;
    Ok(keys.into_iter().map(|(k,)| k).collect())
}

/// Deletes an upload that no bundle names. `None` when absent or bundled;
/// otherwise the blob keys of its parts, to delete from the store.
pub async fn delete_upload(pool: &PgPool, id: Uuid) -> Result<Option<Vec<String>>, DbError> {
    let mut tx = pool.begin().await?;
    let gone: Option<(Uuid,)> =
        sqlx::query_as("SELECT id FROM upload WHERE id = $1 AND bundle_id IS NULL FOR UPDATE")
            .bind(id)
            .fetch_optional(&mut *tx)
            .await?;
    if gone.is_none() {
        return Ok(None);
    }
    let keys: Vec<(String,)> =
        sqlx::query_as("DELETE FROM upload_part WHERE upload_id = $1 RETURNING blob_key")
            .bind(id)
            .fetch_all(&mut *tx)
            .await?;
    sqlx::query("DELETE FROM upload WHERE id = $1")
        .bind(id)
        .execute(&mut *tx)
        .await?;
    tx.commit().await?;
    Ok(Some(keys.into_iter().map(|(k,)| k).collect()))
}

/// Deletes up to `limit` expired, unbundled uploads; returns their parts' blob keys.
pub async fn take_expired_uploads(pool: &PgPool, limit: i64) -> Result<Vec<String>, DbError> {
    let mut tx = pool.begin().await?;
    let ids: Vec<(Uuid,)> = sqlx::query_as(
        "SELECT id FROM upload WHERE bundle_id IS NULL AND expires_at <= now()
          ORDER BY expires_at LIMIT $1 FOR UPDATE SKIP LOCKED",
    )
    .bind(limit)
    .fetch_all(&mut *tx)
    .await?;
    let ids: Vec<Uuid> = ids.into_iter().map(|(i,)| i).collect();
    let keys: Vec<(String,)> =
        sqlx::query_as("DELETE FROM upload_part WHERE upload_id = ANY($1) RETURNING blob_key")
            .bind(&ids)
            .fetch_all(&mut *tx)
            .await?;
    sqlx::query("DELETE FROM upload WHERE id = ANY($1)")
        .bind(&ids)
        .execute(&mut *tx)
        .await?;
    tx.commit().await?;
    Ok(keys.into_iter().map(|(k,)| k).collect())
}

/// Blob keys of every part of `id` (before deleting it).
pub async fn upload_part_keys(conn: impl PgExecutor<'_>, id: Uuid) -> Result<Vec<String>, DbError> {
    let rows: Vec<(String,)> = sqlx::query_as(
        r#"SELECT blob_key FROM upload_part WHERE upload_id = $1 ORDER BY "offset""#,
    )
    .bind(id)
    .fetch_all(conn)
    .await?;
    Ok(rows.into_iter().map(|(k,)| k).collect())
}

/// A bundle's state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, sqlx::Type, serde::Serialize)]
#[sqlx(type_name = "bundle_state", rename_all = "lowercase")]
#[serde(rename_all = "lowercase")]
pub enum BundleState {
    Queued,
    Validating,
    Accepted,
    Duplicate,
    Rejected,
}

impl BundleState {
    pub fn is_final(self) -> bool {
        matches!(
            self,
            BundleState::Accepted | BundleState::Duplicate | BundleState::Rejected
        )
    }
}

/// One file of a bundle, as named in `bundle.parts`.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct BundlePart {
    pub upload_id: Uuid,
    pub filename: String,
    pub role: String,
    pub length: i64,
}

#[derive(Debug, Clone, sqlx::FromRow)]
pub struct BundleRecord {
    pub id: i64,
    pub state: BundleState,
    pub parts: Value,
    pub job_id: Option<i64>,
    pub digest: Option<String>,
    pub trip_id: Option<i64>,
    pub errors: Value,
    pub created_at: DateTime<Utc>,
    pub finished_at: Option<DateTime<Utc>>,
    /// `None` while the bundle is open (its uploads may still grow).
    pub sealed_at: Option<DateTime<Utc>>,
}

impl BundleRecord {
    /// Whether the client has not sealed the bundle yet.
    pub fn is_open(&self) -> bool {
        self.sealed_at.is_none()
    }

    /// The parts, decoded.
    pub fn part_list(&self) -> Result<Vec<BundlePart>, DbError> {
        serde_json::from_value(self.parts.clone())
            .map_err(|e| DbError::Invalid(format!("bundle {}: parts: {e}", self.id)))
    }
}

/// Why a bundle could not be created from uploads.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum BundleClaim {
    Created {
        bundle_id: i64,
    },
    /// These uploads are absent, incomplete, expired or already in a bundle.
    Unavailable {
        upload_ids: Vec<Uuid>,
    },
}

/// Creates a bundle from unbundled uploads and binds them to it, in the caller's
/// transaction (which also enqueues the ingest job). A sealed bundle takes complete
/// uploads only; an `open` one also incomplete ones, which go on taking parts until
/// [`seal_bundle`]. Once bound, an upload only grows: its parts are never reset or
/// replaced until the bundle's cleanup, so an ingest that follows it reads a prefix
/// of the final file.
pub async fn create_bundle(
    tx: &mut PgConnection,
    parts: &[BundlePart],
    open: bool,
) -> Result<BundleClaim, DbError> {
    let ids: Vec<Uuid> = parts.iter().map(|p| p.upload_id).collect();
    let parts_json =
        serde_json::to_value(parts).map_err(|e| DbError::Invalid(format!("parts: {e}")))?;
    let (bundle_id,): (i64,) = sqlx::query_as(
        "INSERT INTO bundle (parts, sealed_at) VALUES ($1, CASE WHEN $2 THEN NULL ELSE now() END)
         RETURNING id",
    )
    .bind(parts_json)
    .bind(open)
    .fetch_one(&mut *tx)
    .await?;
    let bound: Vec<(Uuid,)> = sqlx::query_as(
        r#"UPDATE upload SET bundle_id = $2
            WHERE id = ANY($1) AND bundle_id IS NULL AND expires_at > now()
              AND (completed_at IS NOT NULL OR $3)
           RETURNING id"#,
    )
    .bind(&ids)
    .bind(bundle_id)
    .bind(open)
    .fetch_all(&mut *tx)
    .await?;
    if bound.len() != ids.len() {
        let got: Vec<Uuid> = bound.into_iter().map(|(i,)| i).collect();
        return Ok(BundleClaim::Unavailable {
            upload_ids: ids.into_iter().filter(|i| !got.contains(i)).collect(),
        });
    }
    Ok(BundleClaim::Created { bundle_id })
}

pub async fn set_bundle_job(
    tx: &mut PgConnection,
    bundle_id: i64,
    job_id: i64,
) -> Result<(), DbError> {
    sqlx::query("UPDATE bundle SET job_id = $2 WHERE id = $1")
        .bind(bundle_id)
        .bind(job_id)
        .execute(&mut *tx)
        .await?;
    Ok(())
}

pub async fn get_bundle(
    conn: impl PgExecutor<'_>,
    id: i64,
) -> Result<Option<BundleRecord>, DbError> {
    let sql = format!("SELECT {BUNDLE_COLUMNS} FROM bundle WHERE id = $1");
    Ok(sqlx::query_as::<_, BundleRecord>(sqlx::AssertSqlSafe(sql))
        .bind(id)
        .fetch_optional(conn)
        .await?)
}

const BUNDLE_COLUMNS: &str =
    "id, state, parts, job_id, digest, trip_id, errors, created_at, finished_at, sealed_at";

/// The bundle, its row locked until the transaction ends: sealing, deferring and
/// recording a verdict serialise on it.
pub async fn lock_bundle(tx: &mut PgConnection, id: i64) -> Result<Option<BundleRecord>, DbError> {
    let sql = format!("SELECT {BUNDLE_COLUMNS} FROM bundle WHERE id = $1 FOR UPDATE");
    Ok(sqlx::query_as::<_, BundleRecord>(sqlx::AssertSqlSafe(sql))
        .bind(id)
        .fetch_optional(&mut *tx)
        .await?)
}

/// Seals an open bundle (its row locked by [`lock_bundle`]): its uploads take no more
/// parts.
pub async fn seal_bundle(tx: &mut PgConnection, id: i64) -> Result<(), DbError> {
    sqlx::query("UPDATE bundle SET sealed_at = now() WHERE id = $1 AND sealed_at IS NULL")
        .bind(id)
        .execute(&mut *tx)
        .await?;
    Ok(())
}

/// Bytes received so far by the bundle's uploads.
pub async fn bundle_received_bytes(conn: impl PgExecutor<'_>, id: i64) -> Result<i64, DbError> {
    let (n,): (i64,) = sqlx::query_as(
        r#"SELECT COALESCE(sum("offset"), 0)::bigint FROM upload WHERE bundle_id = $1"#,
    )
    .bind(id)
    .fetch_one(conn)
    .await?;
    Ok(n)
}

/// Job kind of a bundle's validation and conversion (the worker's `ingest`).
pub const INGEST_JOB_KIND: &str = "ingest";

/// Queues the bundle's ingest and records it as the bundle's job. `unique_key` keeps
/// one live job per key: the one queued at creation, and the one queued at or after the
/// seal when none follows the bundle.
pub async fn enqueue_ingest(
    tx: &mut PgConnection,
    bundle_id: i64,
    unique_key: String,
) -> Result<i64, DbError> {
    let job = crate::queue::NewJob::new(
        INGEST_JOB_KIND,
        serde_json::json!({ "bundle_id": bundle_id }),
    )
    .unique_key(unique_key)
    .max_attempts(3);
    let job_id = crate::queue::enqueue(tx, &job).await?;
    set_bundle_job(tx, bundle_id, job_id).await?;
    Ok(job_id)
}

/// Clears the bundle's job (its row locked): an ingest that stopped following an open
/// bundle leaves the next one to the seal.
pub async fn clear_bundle_job(tx: &mut PgConnection, id: i64) -> Result<(), DbError> {
    sqlx::query("UPDATE bundle SET job_id = NULL, state = 'queued' WHERE id = $1")
        .bind(id)
        .execute(&mut *tx)
        .await?;
    Ok(())
}

/// Open bundles with an upload past its expiry, up to `limit`: never sealed, they now
/// never will be (an expired upload takes no parts). (bundle id, the expired upload's
/// file name, when it expired.)
pub async fn expired_open_bundles(
    pool: &PgPool,
    limit: i64,
) -> Result<Vec<(i64, String, DateTime<Utc>)>, DbError> {
    Ok(sqlx::query_as(
        "SELECT DISTINCT ON (b.id) b.id, u.filename, u.expires_at
           FROM bundle b JOIN upload u ON u.bundle_id = b.id
          WHERE b.sealed_at IS NULL AND b.state IN ('queued', 'validating')
            AND u.expires_at <= now()
          ORDER BY b.id, u.filename LIMIT $1",
    )
    .bind(limit)
    .fetch_all(pool)
    .await?)
}

/// Marks a queued bundle as being validated (no-op once final).
pub async fn bundle_validating(pool: &PgPool, id: i64) -> Result<(), DbError> {
    sqlx::query("UPDATE bundle SET state = 'validating' WHERE id = $1 AND state = 'queued'")
        .bind(id)
        .execute(pool)
        .await?;
    Ok(())
}

/// The trip with this content digest, if any.
pub async fn trip_by_digest(
    conn: impl PgExecutor<'_>,
    digest: &str,
) -> Result<Option<i64>, DbError> {
    let row: Option<(i64,)> = sqlx::query_as("SELECT id FROM trip WHERE digest = $1")
        .bind(digest)
        .fetch_optional(conn)
        .await?;
    Ok(row.map(|(i,)| i))
}

/// Whether a trip's recording lives under `prefix` (its provisional prefix committed).
pub async fn prefix_in_use(conn: impl PgExecutor<'_>, prefix: &str) -> Result<bool, DbError> {
    let (used,): (bool,) =
        sqlx::query_as("SELECT EXISTS (SELECT 1 FROM trip WHERE blob_prefix = $1)")
            .bind(prefix)
            .fetch_one(conn)
            .await?;
    Ok(used)
}

/// A channel row of a new trip.
#[derive(Debug, Clone)]
pub struct NewChannel {
    pub name: String,
    pub axle: i32,
    pub side: String,
    pub axis: String,
    pub offset_m: f64,
    pub scale: f64,
    pub envelope_levels: i32,
    pub spectro_levels: i32,
    /// Frames per row of spectrogram level 0 (`bundle::layout`).
    pub spectro_base_frames: i32,
}

/// A position fix, SI.
#[derive(Debug, Clone, PartialEq, sqlx::FromRow, serde::Serialize)]
pub struct PositionRow {
    pub t_s: f64,
    pub line: String,
    pub chainage_m: f64,
    pub speed_m_s: f64,
    pub track: Option<String>,
    pub lat_deg: Option<f64>,
    pub lon_deg: Option<f64>,
}

/// A ground-truth defect, SI.
#[derive(Debug, Clone, PartialEq, sqlx::FromRow, serde::Serialize)]
pub struct DefectRow {
    pub defect_id: String,
    pub line: String,
    pub chainage_m: f64,
    pub rail: String,
    pub kind: String,
    pub severity: Option<String>,
    pub depth_m: Option<f64>,
    pub length_m: Option<f64>,
    pub width_m: Option<f64>,
}

/// The wire name of a `bundle` enum (its serde name, e.g. `insulated_joint`), as stored.
pub fn wire_name<T: serde::Serialize>(v: &T) -> String {
    serde_json::to_value(v)
        .ok()
        .and_then(|v| v.as_str().map(str::to_owned))
        .unwrap_or_default()
}

impl From<&bundle::Fix> for PositionRow {
    fn from(f: &bundle::Fix) -> Self {
        Self {
            t_s: f.t_s,
            line: f.line.clone(),
            chainage_m: f.chainage_m,
            speed_m_s: f.speed_m_s,
            track: f.track.clone(),
            lat_deg: f.lat_deg,
            lon_deg: f.lon_deg,
        }
    }
}

impl From<&bundle::Defect> for DefectRow {
    fn from(d: &bundle::Defect) -> Self {
        Self {
            defect_id: d.id.clone(),
            line: d.line.clone(),
            chainage_m: d.chainage_m,
            rail: wire_name(&d.rail),
            kind: wire_name(&d.kind),
            severity: d.severity.as_ref().map(wire_name),
            depth_m: d.depth_m,
            length_m: d.length_m,
            width_m: d.width_m,
        }
    }
}

/// Everything a new trip is made of.
#[derive(Debug, Clone)]
pub struct NewTrip {
    pub digest: String,
    pub bundle_id: i64,
    pub vehicle: String,
    pub recorded_at: Option<DateTime<Utc>>,
    pub sample_rate_hz: i32,
    pub orientation: String,
    pub n_frames: i64,
    pub duration_s: f64,
    pub blob_prefix: String,
    pub trip_json: Value,
    pub warnings: Value,
    pub file_sha256: Value,
    pub channels: Vec<NewChannel>,
    pub positions: Vec<PositionRow>,
    pub defects: Vec<DefectRow>,
}

/// Inserts a trip with its channels, fixes and defects. `None` when a trip with
/// the same digest exists (nothing is written then).
pub async fn insert_trip(tx: &mut PgConnection, t: &NewTrip) -> Result<Option<i64>, DbError> {
    let row: Option<(i64,)> = sqlx::query_as(
        "INSERT INTO trip (digest, bundle_id, vehicle, recorded_at, sample_rate_hz, orientation,
                           n_frames, duration_s, blob_prefix, trip_json, warnings, file_sha256)
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12)
         ON CONFLICT (digest) DO NOTHING
         RETURNING id",
    )
    .bind(&t.digest)
    .bind(t.bundle_id)
    .bind(&t.vehicle)
    .bind(t.recorded_at)
    .bind(t.sample_rate_hz)
    .bind(&t.orientation)
    .bind(t.n_frames)
    .bind(t.duration_s)
    .bind(&t.blob_prefix)
    .bind(&t.trip_json)
    .bind(&t.warnings)
    .bind(&t.file_sha256)
    .fetch_optional(&mut *tx)
    .await?;
    let Some((trip_id,)) = row else {
        return Ok(None);
    };
    for (i, c) in t.channels.iter().enumerate() {
        sqlx::query(
            "INSERT INTO trip_channel (trip_id, idx, name, axle, side, axis, offset_m, scale,
                                       envelope_levels, spectro_levels, spectro_base_frames)
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11)",
        )
        .bind(trip_id)
        .bind(i32::try_from(i).unwrap_or(i32::MAX))
        .bind(&c.name)
        .bind(c.axle)
        .bind(&c.side)
        .bind(&c.axis)
        .bind(c.offset_m)
        .bind(c.scale)
        .bind(c.envelope_levels)
        .bind(c.spectro_levels)
        .bind(c.spectro_base_frames)
        .execute(&mut *tx)
        .await?;
    }
    // Fixes in bulk: one UNNEST per 10 000 rows keeps statements small.
    for (chunk_no, chunk) in t.positions.chunks(10_000).enumerate() {
        let base = chunk_no * 10_000;
        let seq: Vec<i32> = (0..chunk.len())
            .map(|i| i32::try_from(base + i).unwrap_or(i32::MAX))
            .collect();
        let col = |f: fn(&PositionRow) -> f64| chunk.iter().map(f).collect::<Vec<f64>>();
        sqlx::query(
            "INSERT INTO trip_position (trip_id, seq, t_s, line, chainage_m, speed_m_s, track,
                                        lat_deg, lon_deg)
             SELECT $1, * FROM unnest($2::int[], $3::float8[], $4::text[], $5::float8[],
                                      $6::float8[], $7::text[], $8::float8[], $9::float8[])",
        )
        .bind(trip_id)
        .bind(&seq)
        .bind(col(|p| p.t_s))
        .bind(chunk.iter().map(|p| p.line.clone()).collect::<Vec<_>>())
        .bind(col(|p| p.chainage_m))
        .bind(col(|p| p.speed_m_s))
        .bind(chunk.iter().map(|p| p.track.clone()).collect::<Vec<_>>())
        .bind(chunk.iter().map(|p| p.lat_deg).collect::<Vec<_>>())
        .bind(chunk.iter().map(|p| p.lon_deg).collect::<Vec<_>>())
        .execute(&mut *tx)
        .await?;
    }
    for d in &t.defects {
        sqlx::query(
            "INSERT INTO trip_defect (trip_id, defect_id, line, chainage_m, rail, kind, severity,
                                      depth_m, length_m, width_m)
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10)",
        )
        .bind(trip_id)
        .bind(&d.defect_id)
        .bind(&d.line)
        .bind(d.chainage_m)
        .bind(&d.rail)
        .bind(&d.kind)
        .bind(&d.severity)
        .bind(d.depth_m)
        .bind(d.length_m)
        .bind(d.width_m)
        .execute(&mut *tx)
        .await?;
    }
    Ok(Some(trip_id))
}

/// Records a bundle's verdict (in the ingest job's completion transaction).
pub async fn finish_bundle(
    tx: &mut PgConnection,
    bundle_id: i64,
    state: BundleState,
    digest: Option<&str>,
    trip_id: Option<i64>,
    errors: &Value,
) -> Result<(), DbError> {
    sqlx::query(
        "UPDATE bundle SET state = $2, digest = $3, trip_id = $4, errors = $5,
                           finished_at = now()
          WHERE id = $1",
    )
    .bind(bundle_id)
    .bind(state)
    .bind(digest)
    .bind(trip_id)
    .bind(errors)
    .execute(&mut *tx)
    .await?;
    Ok(())
}

/// Blob keys of every part of every upload of a bundle.
pub async fn bundle_part_keys(
    conn: impl PgExecutor<'_>,
    bundle_id: i64,
) -> Result<Vec<String>, DbError> {
    let rows: Vec<(String,)> = sqlx::query_as(
        "SELECT p.blob_key FROM upload_part p JOIN upload u ON u.id = p.upload_id
          WHERE u.bundle_id = $1",
    )
    .bind(bundle_id)
    .fetch_all(conn)
    .await?;
    Ok(rows.into_iter().map(|(k,)| k).collect())
}

/// Deletes the upload rows (and parts) of a finished bundle.
pub async fn delete_bundle_uploads(pool: &PgPool, bundle_id: i64) -> Result<u64, DbError> {
    let r = sqlx::query("DELETE FROM upload WHERE bundle_id = $1")
        .bind(bundle_id)
        .execute(pool)
        .await?;
    Ok(r.rows_affected())
}

/// A trip as stored.
#[derive(Debug, Clone, sqlx::FromRow)]
pub struct TripRecord {
    pub id: i64,
    pub digest: String,
    pub bundle_id: i64,
    pub vehicle: String,
    pub recorded_at: Option<DateTime<Utc>>,
    pub sample_rate_hz: i32,
    pub orientation: String,
    pub n_frames: i64,
    pub duration_s: f64,
    pub blob_prefix: String,
    pub trip_json: Value,
    pub warnings: Value,
    pub created_at: DateTime<Utc>,
}

#[derive(Debug, Clone, sqlx::FromRow, serde::Serialize)]
pub struct ChannelRecord {
    pub idx: i32,
    pub name: String,
    pub axle: i32,
    pub side: String,
    pub axis: String,
    pub offset_m: f64,
    pub scale: f64,
    pub envelope_levels: i32,
    pub spectro_levels: i32,
    /// Frames per row of spectrogram level 0 (`bundle::layout`).
    pub spectro_base_frames: i32,
}

pub async fn get_trip(conn: impl PgExecutor<'_>, id: i64) -> Result<Option<TripRecord>, DbError> {
    Ok(sqlx::query_as::<_, TripRecord>(
        "SELECT id, digest, bundle_id, vehicle, recorded_at, sample_rate_hz, orientation,
                n_frames, duration_s, blob_prefix, trip_json, warnings, created_at
           FROM trip WHERE id = $1",
    )
    .bind(id)
    .fetch_optional(conn)
    .await?)
}

pub async fn trip_channels(
    conn: impl PgExecutor<'_>,
    trip_id: i64,
) -> Result<Vec<ChannelRecord>, DbError> {
    Ok(sqlx::query_as::<_, ChannelRecord>(
        "SELECT idx, name, axle, side, axis, offset_m, scale, envelope_levels, spectro_levels,
                spectro_base_frames
           FROM trip_channel WHERE trip_id = $1 ORDER BY idx",
    )
    .bind(trip_id)
    .fetch_all(conn)
    .await?)
}

/// Fixes with `t0_s <= t_s <= t1_s`, plus the nearest one on each side (so a
/// window between two fixes can still be interpolated).
pub async fn trip_positions(
    conn: impl PgExecutor<'_>,
    trip_id: i64,
    t0_s: f64,
    t1_s: f64,
) -> Result<Vec<PositionRow>, DbError> {
    Ok(sqlx::query_as::<_, PositionRow>(
        "WITH w AS (
            SELECT coalesce((SELECT max(seq) FROM trip_position
                              WHERE trip_id = $1 AND t_s < $2), 0) AS lo,
                   coalesce((SELECT min(seq) FROM trip_position
                              WHERE trip_id = $1 AND t_s > $3), 2147483647) AS hi)
         SELECT t_s, line, chainage_m, speed_m_s, track, lat_deg, lon_deg
           FROM trip_position, w
          WHERE trip_id = $1 AND seq BETWEEN w.lo AND w.hi
          ORDER BY seq",
    )
    .bind(trip_id)
    .bind(t0_s)
    .bind(t1_s)
    .fetch_all(conn)
    .await?)
}

pub async fn trip_defects(
    conn: impl PgExecutor<'_>,
    trip_id: i64,
) -> Result<Vec<DefectRow>, DbError> {
    Ok(sqlx::query_as::<_, DefectRow>(
        "SELECT defect_id, line, chainage_m, rail, kind, severity, depth_m, length_m, width_m
           FROM trip_defect WHERE trip_id = $1 ORDER BY defect_id",
    )
    .bind(trip_id)
    .fetch_all(conn)
    .await?)
}

/// Number of trips (tests and metrics).
pub async fn count_trips(conn: impl PgExecutor<'_>) -> Result<i64, DbError> {
    let (n,): (i64,) = sqlx::query_as("SELECT count(*) FROM trip")
        .fetch_one(conn)
        .await?;
    Ok(n)
}

/// Number of upload rows (tests).
pub async fn count_uploads(conn: impl PgExecutor<'_>) -> Result<i64, DbError> {
    let (n,): (i64,) = sqlx::query_as("SELECT count(*) FROM upload")
        .fetch_one(conn)
        .await?;
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The rows carry the values of the CSV text (the spec's example rows), in SI.
    #[test]
    fn rows_from_parsed_bundle_files() {
        let mut w = Vec::new();
        let csv = "id,line,km,rail,kind,severity,depth_mm,length_mm,width_mm\n\
                   A,5510,12.8031,right,squat,severe,1.1,48,40\n\
                   J1,5510,13.5000,left,insulated_joint,,,,\n";
        let d: Vec<DefectRow> = bundle::parse_defects(csv.as_bytes(), &mut w)
            .expect("spec example parses")
            .iter()
            .map(DefectRow::from)
            .collect();
        let close = |a: Option<f64>, b: f64| a.is_some_and(|a| (a - b).abs() < 1e-9);
        assert_eq!(d.len(), 2);
        assert_eq!((d[0].defect_id.as_str(), d[0].line.as_str()), ("A", "5510"));
        assert!((d[0].chainage_m - 12_803.1).abs() < 1e-6);
        assert_eq!((d[0].rail.as_str(), d[0].kind.as_str()), ("right", "squat"));
        assert_eq!(d[0].severity.as_deref(), Some("severe"));
        assert!(close(d[0].depth_m, 0.0011) && close(d[0].length_m, 0.048));
        assert!(close(d[0].width_m, 0.040));
        assert_eq!(
            (d[1].rail.as_str(), d[1].kind.as_str()),
            ("left", "insulated_joint")
        );
        assert_eq!((d[1].severity.clone(), d[1].depth_m), (None, None));

        let pos = "t_s,line,km,speed_kmh,track,lat,lon\n0.000,5510,12.3450,79.2,1,48.1612,11.5263\n\
                   0.100,5510,12.3472,79.2,,,\n";
        let p: Vec<PositionRow> = bundle::parse_positions(pos.as_bytes(), &mut w)
            .expect("spec example parses")
            .iter()
            .map(PositionRow::from)
            .collect();
        assert_eq!(p.len(), 2);
        assert!((p[0].chainage_m - 12_345.0).abs() < 1e-6 && (p[1].t_s - 0.1).abs() < 1e-12);
        assert!((p[0].speed_m_s - 22.0).abs() < 1e-9, "79.2 km/h = 22 m/s");
        assert_eq!(
            (p[0].track.as_deref(), p[1].track.as_deref()),
            (Some("1"), None)
        );
        assert!(close(p[0].lat_deg, 48.1612) && close(p[0].lon_deg, 11.5263));
        assert_eq!((p[1].lat_deg, p[1].line.as_str()), (None, "5510"));
    }
}
