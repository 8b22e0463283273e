//! A bundle's life: its states and every transition between them, the one place the
//! server (create, seal, reject an open bundle) and the ingest job (validating,
//! defer, accept, duplicate, reject) change a bundle. Protocol: `docs/upload.md`.
//!
//! ```text
//!  create ─┬─► queued ──(ingest runs)──► validating ─┬─► accepted
//!          │     ▲                                   ├─► duplicate
//!          │     └──── defer (an open bundle's ──────┤
//!          │            uploads stalled)             ├─► rejected
//!          └─► duplicate (the files of a trip)       └─► failed (ingest discarded or cancelled)
//! ```
//!
//! * A bundle is *open* until [`seal`] (`sealed_at` NULL): its uploads still take
//!   bytes, its ingest follows them, and nothing of it is decided before the seal but
//!   a rejection that the seal could not undo ([`reject_open`]: a digest mismatch, an
//!   expired upload).
//! * Every transition into a final state (accepted, duplicate, rejected, failed)
//!   queues [`CleanupJob`], which deletes the bundle's uploads: afterwards only the
//!   record remains (and the trip, if accepted).
//! * `fail` is the trigger `bundle_ingest_ended` (`migrations/0007_…`): the one
//!   transition of the bundle's ingest job into a final state (discarded after its
//!   attempts, cancelled, or completed without a verdict) while the bundle has none
//!   leaves it `failed` with the reason, whichever process ended the job (a worker, the
//!   rescue sweep, a cancellation through the API).
//! * The verdict, the seal and a deferral take the bundle's row lock, so a bundle
//!   decided at its seal keeps that verdict.

use std::collections::BTreeMap;

use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use sqlx::{PgConnection, PgExecutor, PgPool};
use uuid::Uuid;

use crate::DbError;
use crate::detections;
use crate::queue::{self, NewJob};
use crate::trips::{self, NewTrip};

/// A bundle's state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, sqlx::Type, Serialize)]
#[sqlx(type_name = "bundle_state", rename_all = "lowercase")]
#[serde(rename_all = "lowercase")]
pub enum BundleState {
    /// Waiting for its ingest.
    Queued,
    /// Its ingest runs.
    Validating,
    /// A trip was created.
    Accepted,
    /// The files of an existing trip: no second trip.
    Duplicate,
    /// Invalid: every finding is recorded.
    Rejected,
    /// The ingest ended without a verdict (discarded after its attempts, or
    /// cancelled): the reason is recorded; nothing was kept.
    Failed,
}

impl BundleState {
    pub fn is_final(self) -> bool {
        !matches!(self, BundleState::Queued | BundleState::Validating)
    }

    /// The state's wire name.
    pub fn as_str(self) -> &'static str {
        match self {
            BundleState::Queued => "queued",
            BundleState::Validating => "validating",
            BundleState::Accepted => "accepted",
            BundleState::Duplicate => "duplicate",
            BundleState::Rejected => "rejected",
            BundleState::Failed => "failed",
        }
    }
}

/// What a bundle file is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FileRole {
    Trip,
    Position,
    Defects,
    Wav,
    /// A whole bundle folder as an uncompressed tar.
    Tar,
}

impl FileRole {
    pub const ALL: [FileRole; 5] = [
        FileRole::Trip,
        FileRole::Position,
        FileRole::Defects,
        FileRole::Wav,
        FileRole::Tar,
    ];

    /// The role's wire name (as stored in `upload.role`).
    pub fn as_str(self) -> &'static str {
        match self {
            FileRole::Trip => "trip",
            FileRole::Position => "position",
            FileRole::Defects => "defects",
            FileRole::Wav => "wav",
            FileRole::Tar => "tar",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|r| r.as_str() == s)
    }
}

/// One file of a bundle, as named in `bundle.parts`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct BundlePart {
    pub upload_id: Uuid,
    pub filename: String,
    pub role: FileRole,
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
    /// Why a `failed` bundle failed.
    pub failure: Option<String>,
    pub created_at: DateTime<Utc>,
    pub finished_at: Option<DateTime<Utc>>,
    /// `None` while the bundle is open (its uploads may still grow).
    pub sealed_at: Option<DateTime<Utc>>,
    /// The token that created it (`None` for bundles older than access control).
    pub owner_token_id: Option<i64>,
}

impl BundleRecord {
    /// Whether the client has not sealed the bundle yet.
    pub fn is_open(&self) -> bool {
        self.sealed_at.is_none()
    }

    /// Whether its uploads may still take bytes: open and not decided.
    pub fn takes_bytes(&self) -> bool {
        self.is_open() && !self.state.is_final()
    }

    /// The parts, decoded.
    pub fn part_list(&self) -> Result<Vec<BundlePart>, DbError> {
        serde_json::from_value(self.parts.clone())
            .map_err(|e| DbError::Invalid(format!("bundle {}: parts: {e}", self.id)))
    }
}

/// Job kind of a bundle's validation and conversion.
pub const INGEST_KIND: &str = "ingest";
/// Job kind that deletes a finished bundle's uploads (and blobs of a conversion not
/// kept).
pub const CLEANUP_KIND: &str = "ingest_cleanup";
/// Attempts of an ingest before it is discarded (and its bundle fails): with the
/// queue's backoff (2 s doubling) they span ~17 minutes, so an outage of the blob
/// store or the database shorter than that costs retries, not the bundle.
pub const INGEST_MAX_ATTEMPTS: i32 = 10;

/// The arguments of an `ingest` job.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IngestJob {
    pub bundle_id: i64,
}

impl IngestJob {
    /// The job, unique per `key`: the one queued at creation, and the one queued at
    /// or after the seal when none follows the bundle.
    fn new_job(self, key: String) -> NewJob {
        NewJob::new(INGEST_KIND, json!(self))
            .unique_key(key)
            .max_attempts(INGEST_MAX_ATTEMPTS)
    }
}

/// The arguments of an `ingest_cleanup` job, which deletes a decided bundle's uploads
/// and, unless a trip refers to it, its recording prefix (a conversion not kept). (The
/// trigger of the `fail` transition writes the same JSON.)
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CleanupJob {
    pub bundle_id: i64,
}

/// Parses a job's arguments.
pub fn job_args<T: serde::de::DeserializeOwned>(kind: &str, args: &Value) -> Result<T, DbError> {
    serde_json::from_value(args.clone())
        .map_err(|e| DbError::Invalid(format!("{kind}: bad args: {e}")))
}

const BUNDLE_COLUMNS: &str = "id, state, parts, job_id, digest, trip_id, errors, failure, \
                              created_at, finished_at, sealed_at, owner_token_id";

pub async fn get(conn: impl PgExecutor<'_>, id: i64) -> Result<Option<BundleRecord>, DbError> {
    let sql = format!("SELECT {BUNDLE_COLUMNS} FROM bundle WHERE id = $1");
    Ok(sqlx::query_as::<_, BundleRecord>(sqlx::AssertSqlSafe(sql))
        .bind(id)
        .fetch_optional(conn)
        .await?)
}

/// The bundle, its row locked until the transaction ends.
async fn lock(tx: &mut PgConnection, id: i64) -> Result<Option<BundleRecord>, DbError> {
    let sql = format!("SELECT {BUNDLE_COLUMNS} FROM bundle WHERE id = $1 FOR UPDATE");
    Ok(sqlx::query_as::<_, BundleRecord>(sqlx::AssertSqlSafe(sql))
        .bind(id)
        .fetch_optional(&mut *tx)
        .await?)
}

/// Queues the bundle's ingest and records it as the bundle's job.
async fn enqueue_ingest(
    tx: &mut PgConnection,
    bundle_id: i64,
    key: String,
) -> Result<i64, DbError> {
    let job_id = queue::enqueue(tx, &IngestJob { bundle_id }.new_job(key)).await?;
    sqlx::query("UPDATE bundle SET job_id = $2 WHERE id = $1")
        .bind(bundle_id)
        .bind(job_id)
        .execute(&mut *tx)
        .await?;
    Ok(job_id)
}

/// A verdict as recorded.
enum Final<'a> {
    Accepted {
        digest: &'a str,
        trip_id: i64,
    },
    Duplicate {
        digest: &'a str,
        trip_id: Option<i64>,
    },
    Rejected {
        issues: &'a [bundle::Issue],
    },
}

/// Records a verdict (the bundle's row locked or just created) and queues the
/// deletion of its uploads and of a conversion not kept.
async fn finish(tx: &mut PgConnection, bundle_id: i64, verdict: Final<'_>) -> Result<(), DbError> {
    let (state, digest, trip_id, errors) = match verdict {
        Final::Accepted { digest, trip_id } => (
            BundleState::Accepted,
            Some(digest),
            Some(trip_id),
            json!([]),
        ),
        Final::Duplicate { digest, trip_id } => {
            (BundleState::Duplicate, Some(digest), trip_id, json!([]))
        }
        Final::Rejected { issues } => (
            BundleState::Rejected,
            None,
            None,
            serde_json::to_value(issues).map_err(|e| DbError::Invalid(format!("issues: {e}")))?,
        ),
    };
    sqlx::query(
        "UPDATE bundle SET state = $2, digest = $3, trip_id = $4, errors = $5,
                           finished_at = now()
          WHERE id = $1",
    )
    .bind(bundle_id)
    .bind(state)
    .bind(digest)
    .bind(trip_id)
    .bind(&*crate::storable_json(&errors))
    .execute(&mut *tx)
    .await?;
    let cleanup = NewJob::new(CLEANUP_KIND, json!(CleanupJob { bundle_id }))
        .unique_key(format!("{CLEANUP_KIND}:{bundle_id}"));
    queue::enqueue(tx, &cleanup).await?;
    Ok(())
}

/// What [`create`] did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Created {
    /// The bundle and its ingest job.
    Queued { bundle_id: i64, job_id: i64 },
    /// Its files (by the uploads' digests) are those of this trip: decided at once.
    Duplicate { bundle_id: i64, trip_id: i64 },
    /// These uploads are absent, incomplete (for a sealed bundle), expired or already
    /// in a bundle: nothing was created (the caller rolls back).
    Unavailable { upload_ids: Vec<Uuid> },
}

/// Creates a bundle of `parts` (checked by the caller: names, roles, one tar alone)
/// and binds the uploads to it, in the caller's transaction. A sealed bundle takes
/// complete uploads only; an `open` one also incomplete ones, which go on taking parts
/// until [`seal`]. Once bound, an upload only grows: its parts are never reset or
/// replaced until the bundle's cleanup, so an ingest that follows it reads a prefix of
/// the final file. A bundle of separate files whose content digest, from the uploads'
/// verified digests, is a trip's is a duplicate at once; otherwise its ingest is queued
/// (an open bundle's starts now and follows the uploads).
pub async fn create(
    tx: &mut PgConnection,
    parts: &[BundlePart],
    open: bool,
    owner_token_id: i64,
) -> Result<Created, DbError> {
    let ids: Vec<Uuid> = parts.iter().map(|p| p.upload_id).collect();
    let parts_json =
        serde_json::to_value(parts).map_err(|e| DbError::Invalid(format!("parts: {e}")))?;
    let (bundle_id,): (i64,) = sqlx::query_as(
        "INSERT INTO bundle (parts, sealed_at, owner_token_id)
         VALUES ($1, CASE WHEN $2 THEN NULL ELSE now() END, $3) RETURNING id",
    )
    .bind(&*crate::storable_json(&parts_json))
    .bind(open)
    .bind(owner_token_id)
    .fetch_one(&mut *tx)
    .await?;
    let bound: Vec<(Uuid, Option<String>)> = sqlx::query_as(
        r#"UPDATE upload SET bundle_id = $2
            WHERE id = ANY($1) AND bundle_id IS NULL AND expires_at > now()
              AND (completed_at IS NOT NULL OR $3)
           RETURNING id, CASE WHEN completed_at IS NOT NULL THEN sha256 END"#,
    )
    .bind(&ids)
    .bind(bundle_id)
    .bind(open)
    .fetch_all(&mut *tx)
    .await?;
    if bound.len() != ids.len() {
        return Ok(Created::Unavailable {
            upload_ids: ids
                .into_iter()
                .filter(|i| !bound.iter().any(|(b, _)| b == i))
                .collect(),
        });
    }
    let shas: BTreeMap<Uuid, Option<String>> = bound.into_iter().collect();
    if let Some(trip_id) = finish_if_known(tx, bundle_id, parts, &shas).await? {
        return Ok(Created::Duplicate { bundle_id, trip_id });
    }
    let job_id = enqueue_ingest(tx, bundle_id, format!("{INGEST_KIND}:{bundle_id}")).await?;
    Ok(Created::Queued { bundle_id, job_id })
}

/// The content digest of a bundle of separate, complete files from their uploads'
/// digests (verified against the bytes as each upload completed). `None` for a tar
/// (its members' digests are known only once it is read) or an upload still arriving.
fn early_digest(parts: &[BundlePart], shas: &BTreeMap<Uuid, Option<String>>) -> Option<String> {
    let mut files = Vec::with_capacity(parts.len());
    for p in parts {
        if p.role == FileRole::Tar {
            return None;
        }
        let digest = shas.get(&p.upload_id)?.as_deref()?;
        let raw: [u8; 32] = hex::decode(digest).ok()?.try_into().ok()?;
        files.push((p.filename.as_str(), raw));
    }
    Some(bundle::content_digest(files))
}

/// Decides the bundle a duplicate when its early digest is a trip's: only a valid
/// bundle's digest can belong to a trip, so a match means the same files. The trip.
async fn finish_if_known(
    tx: &mut PgConnection,
    bundle_id: i64,
    parts: &[BundlePart],
    shas: &BTreeMap<Uuid, Option<String>>,
) -> Result<Option<i64>, DbError> {
    let Some(digest) = early_digest(parts, shas) else {
        return Ok(None);
    };
    let Some(trip_id) = trips::trip_by_digest(&mut *tx, &digest).await? else {
        return Ok(None);
    };
    let dup = Final::Duplicate {
        digest: &digest,
        trip_id: Some(trip_id),
    };
    finish(tx, bundle_id, dup).await?;
    Ok(Some(trip_id))
}

/// What [`seal`] did.
#[derive(Debug, Clone, PartialEq)]
pub enum Sealed {
    /// No such bundle.
    NotFound,
    /// It was sealed or decided already: nothing changed (a retry after a lost
    /// answer).
    AlreadyClosed,
    /// These digests name uploads that are not the bundle's: nothing changed.
    UnknownUploads(Vec<Uuid>),
    /// These files are not complete yet (`name (offset of length bytes)`): the bundle
    /// stays open.
    Incomplete(Vec<String>),
    /// A client digest differs from the stored bytes': the bundle is rejected with
    /// these findings; its ingest, if one follows it, is to be stopped.
    Rejected {
        issues: Vec<bundle::Issue>,
        stop_job: Option<i64>,
    },
    /// The files of an existing trip: a duplicate at once; the following ingest is to
    /// be stopped.
    Duplicate { trip_id: i64, stop_job: Option<i64> },
    /// Sealed: the ingest that followed commits the verdict, or `requeued` is the one
    /// queued now that none follows (the first stopped when the uploads stalled).
    Sealed { requeued: Option<i64> },
}

/// Seals an open bundle once every byte of its uploads is in, checking the client's
/// whole-file digests (`claims`, by upload) against the stored bytes'.
pub async fn seal(
    tx: &mut PgConnection,
    bundle_id: i64,
    claims: &BTreeMap<Uuid, String>,
) -> Result<Sealed, DbError> {
    let Some(b) = lock(tx, bundle_id).await? else {
        return Ok(Sealed::NotFound);
    };
    if !b.takes_bytes() {
        return Ok(Sealed::AlreadyClosed);
    }
    let parts = b.part_list()?;
    let unknown: Vec<Uuid> = claims
        .keys()
        .filter(|k| !parts.iter().any(|p| p.upload_id == **k))
        .copied()
        .collect();
    if !unknown.is_empty() {
        return Ok(Sealed::UnknownUploads(unknown));
    }
    let (mut incomplete, mut mismatches, mut shas) = (Vec::new(), Vec::new(), BTreeMap::new());
    for p in &parts {
        // Bound uploads are not swept, so each row is there.
        let u = crate::uploads::get_upload(&mut *tx, p.upload_id)
            .await?
            .ok_or_else(|| {
                DbError::Invalid(format!("upload {} of bundle {bundle_id}", p.upload_id))
            })?;
        if u.completed_at.is_none() {
            incomplete.push(format!(
                "{} ({} of {} bytes)",
                u.filename, u.offset, u.length
            ));
            continue;
        }
        if let Some(claimed) = claims.get(&p.upload_id) {
            let claimed = claimed.to_ascii_lowercase();
            if u.sha256.as_deref() != Some(claimed.as_str()) {
                mismatches.push(digest_mismatch(&u.filename, u.sha256.clone(), claimed));
            }
        }
        shas.insert(p.upload_id, u.sha256);
    }
    if !incomplete.is_empty() {
        return Ok(Sealed::Incomplete(incomplete));
    }
    if !mismatches.is_empty() {
        finish(
            tx,
            bundle_id,
            Final::Rejected {
                issues: &mismatches,
            },
        )
        .await?;
        return Ok(Sealed::Rejected {
            issues: mismatches,
            stop_job: b.job_id,
        });
    }
    sqlx::query("UPDATE bundle SET sealed_at = now() WHERE id = $1")
        .bind(bundle_id)
        .execute(&mut *tx)
        .await?;
    if let Some(trip_id) = finish_if_known(tx, bundle_id, &parts, &shas).await? {
        return Ok(Sealed::Duplicate {
            trip_id,
            stop_job: b.job_id,
        });
    }
    let requeued = match b.job_id {
        Some(_) => None,
        None => {
            Some(enqueue_ingest(tx, bundle_id, format!("{INGEST_KIND}:{bundle_id}:sealed")).await?)
        }
    };
    Ok(Sealed::Sealed { requeued })
}

/// The finding for a file whose stored bytes have another digest than the client's.
pub fn digest_mismatch(filename: &str, received: Option<String>, claimed: String) -> bundle::Issue {
    bundle::Issue::new(
        filename,
        bundle::Location::File,
        bundle::Reason::DigestMismatch {
            received: received.unwrap_or_default(),
            claimed,
        },
    )
}

/// Rejects an open bundle that can no longer be sealed as sent (a file's bytes differ
/// from its declared digest; an upload expired). `Ok(None)` when it was sealed or
/// decided meanwhile (nothing changed); otherwise its ingest job, to be stopped.
pub async fn reject_open(
    pool: &PgPool,
    bundle_id: i64,
    issues: &[bundle::Issue],
) -> Result<Option<Option<i64>>, DbError> {
    let mut tx = pool.begin().await?;
    let Some(b) = lock(&mut tx, bundle_id).await? else {
        return Ok(None);
    };
    if !b.takes_bytes() {
        return Ok(None);
    }
    finish(&mut tx, bundle_id, Final::Rejected { issues }).await?;
    tx.commit().await?;
    Ok(Some(b.job_id))
}

/// Open bundles with an upload past its expiry, up to `limit`: never sealed, they now
/// never will be (an expired upload takes no parts). (bundle id, the expired upload's
/// file name, when it expired.)
pub async fn expired_open(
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

/// Marks a queued bundle as being validated by its job `job_id` (no-op once final, or
/// when another job is the bundle's).
pub async fn validating(pool: &PgPool, id: i64, job_id: i64) -> Result<(), DbError> {
    sqlx::query(
        "UPDATE bundle SET state = 'validating' WHERE id = $1 AND state = 'queued' AND job_id = $2",
    )
    .bind(id)
    .bind(job_id)
    .execute(pool)
    .await?;
    Ok(())
}

/// Bytes received so far by the bundle's uploads.
pub async fn received_bytes(conn: impl PgExecutor<'_>, id: i64) -> Result<i64, DbError> {
    let (n,): (i64,) = sqlx::query_as(
        r#"SELECT COALESCE(sum("offset"), 0)::bigint FROM upload WHERE bundle_id = $1"#,
    )
    .bind(id)
    .fetch_one(conn)
    .await?;
    Ok(n)
}

/// What an ingest found, to be recorded with its job's completion.
#[derive(Debug)]
pub enum Verdict {
    /// Valid: this trip, whose recording is under its `blob_prefix`.
    Trip(Box<NewTrip>),
    /// Valid, and the files of this trip (the cleanup deletes the recording written).
    Duplicate { digest: String, trip_id: i64 },
    /// Invalid, with every finding.
    Rejected { issues: Vec<bundle::Issue> },
    /// The ingest stopped following an open bundle (its uploads stalled, or its seal
    /// did not come): nothing was kept; the seal queues the next one, or, if it came
    /// meanwhile, one is queued now.
    Deferred,
}

/// Records the verdict of the ingest `job_id` of the bundle, in the job's completion
/// transaction; returns the job's result summary. A bundle decided meanwhile (at its
/// seal) keeps that verdict: a recording this ingest wrote is deleted then.
pub async fn record_verdict(
    tx: &mut PgConnection,
    bundle_id: i64,
    job_id: i64,
    verdict: Verdict,
) -> Result<Value, DbError> {
    let Some(bundle) = lock(tx, bundle_id).await? else {
        return Ok(json!({ "state": "gone" }));
    };
    if bundle.state.is_final() || bundle.job_id != Some(job_id) {
        let wrote = matches!(verdict, Verdict::Trip(_) | Verdict::Duplicate { .. });
        if bundle.state.is_final() && wrote {
            // A cleanup of its own: the bundle's may have run before this recording
            // was written.
            let cleanup = NewJob::new(CLEANUP_KIND, json!(CleanupJob { bundle_id }));
            queue::enqueue(tx, &cleanup).await?;
        }
        return Ok(json!({ "state": "superseded" }));
    }
    Ok(match verdict {
        Verdict::Deferred if bundle.is_open() => {
            sqlx::query("UPDATE bundle SET job_id = NULL, state = 'queued' WHERE id = $1")
                .bind(bundle_id)
                .execute(&mut *tx)
                .await?;
            json!({ "state": "waiting for the seal" })
        }
        Verdict::Deferred => {
            let key = format!("{INGEST_KIND}:{bundle_id}:sealed");
            sqlx::query("UPDATE bundle SET state = 'queued' WHERE id = $1")
                .bind(bundle_id)
                .execute(&mut *tx)
                .await?;
            let next = enqueue_ingest(tx, bundle_id, key).await?;
            json!({ "state": "requeued", "job_id": next })
        }
        Verdict::Trip(trip) => match trips::insert_trip(tx, &trip).await? {
            Some(trip_id) => {
                let accepted = Final::Accepted {
                    digest: &trip.digest,
                    trip_id,
                };
                finish(tx, bundle_id, accepted).await?;
                // Trip processing hooks in here: the new trip is queued with the
                // active model in the transaction that accepts it.
                let process_job = detections::request_with_active(tx, trip_id).await?;
                json!({ "state": "accepted", "trip_id": trip_id, "process_job_id": process_job })
            }
            None => {
                // A concurrent identical bundle committed first.
                let trip_id = trips::trip_by_digest(&mut *tx, &trip.digest).await?;
                let dup = Final::Duplicate {
                    digest: &trip.digest,
                    trip_id,
                };
                finish(tx, bundle_id, dup).await?;
                json!({ "state": "duplicate", "trip_id": trip_id })
            }
        },
        Verdict::Duplicate { digest, trip_id } => {
            let dup = Final::Duplicate {
                digest: &digest,
                trip_id: Some(trip_id),
            };
            finish(tx, bundle_id, dup).await?;
            json!({ "state": "duplicate", "trip_id": trip_id })
        }
        Verdict::Rejected { issues } => {
            finish(tx, bundle_id, Final::Rejected { issues: &issues }).await?;
            json!({ "state": "rejected", "errors": issues.len() })
        }
    })
}

/// The uploads of a bundle (for its cleanup).
pub async fn upload_ids(conn: impl PgExecutor<'_>, bundle_id: i64) -> Result<Vec<Uuid>, DbError> {
    let rows: Vec<(Uuid,)> = sqlx::query_as("SELECT id FROM upload WHERE bundle_id = $1")
        .bind(bundle_id)
        .fetch_all(conn)
        .await?;
    Ok(rows.into_iter().map(|(i,)| i).collect())
}

/// Deletes the upload rows (and parts) of a finished bundle; their blob folders are
/// deleted first by the cleanup job.
pub async fn delete_uploads(pool: &PgPool, bundle_id: i64) -> Result<u64, DbError> {
    let r = sqlx::query(
        "DELETE FROM upload WHERE bundle_id = $1
            AND bundle_id IN (SELECT id FROM bundle WHERE id = $1
                                 AND state NOT IN ('queued', 'validating'))",
    )
    .bind(bundle_id)
    .execute(pool)
    .await?;
    Ok(r.rows_affected())
}
