//! Bundles assembled from complete (or, open, still arriving) uploads: creation, the
//! seal of an open bundle, and the verdict as clients see it. The states and
//! transitions are `db::bundles`; this module checks requests and answers HTTP.
//!
//! * `POST /api/v1/bundles` — a bundle from uploads (optionally with the client's
//!   whole-file SHA-256s, checked); validated by the `ingest` job.
//! * `POST /api/v1/bundles/{id}/seal` — closes an open bundle with the client's digests
//!   once every byte is in (the checks of creation, run then).
//! * `GET /api/v1/bundles/{id}` — state, progress, and the verdict (the trip, or every
//!   finding as problem+json, or why it failed).

use std::collections::{BTreeMap, HashSet};

use axum::Json;
use axum::extract::{Path, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use chrono::{DateTime, Utc};
use db::bundles::{self, BundlePart, BundleRecord, BundleState, Created, FileRole, Sealed};
use db::uploads;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use utoipa::ToSchema;
use uuid::Uuid;

use crate::access::Caller;
use crate::error::problem_response;
use crate::{ApiError, AppState, Problem, ProblemItem};

/// An upload's id (in the document's schemas only).
#[derive(Debug, ToSchema)]
#[schema(pattern = "^[0-9a-fA-F]{8}-[0-9a-fA-F]{4}-[0-9a-fA-F]{4}-[0-9a-fA-F]{4}-[0-9a-fA-F]{12}$")]
#[allow(dead_code)]
pub struct UploadId(String);

/// A SHA-256 in hex (in the document's schemas only).
#[derive(Debug, ToSchema)]
#[schema(pattern = "^[0-9a-fA-F]{64}$")]
#[allow(dead_code)]
pub struct Sha256Hex(String);

/// `POST /api/v1/bundles` body.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewBundle {
    /// Upload ids of the bundle's files (trip.json, position.csv, defects.csv,
    /// aba*.wav), or of one `.tar` of the bundle folder.
    #[schema(value_type = Vec<UploadId>, min_items = 1)]
    pub uploads: Vec<String>,
    /// The client's whole-file SHA-256 (hex) of any of these uploads, by upload id,
    /// for a client that hashed while sending instead of declaring the digest at
    /// creation: each must equal the digest the server computed over the stored bytes.
    /// In an open bundle, only of uploads already complete; the rest go with the seal.
    #[serde(default)]
    #[schema(value_type = BTreeMap<String, Sha256Hex>)]
    pub sha256: BTreeMap<String, String>,
    /// Create the bundle before its uploads are complete (separate files only, not a
    /// `.tar`): the ingest starts at once and follows the files as they arrive; the
    /// client seals the bundle (`POST /api/v1/bundles/{id}/seal`) after the last byte.
    #[serde(default)]
    pub open: bool,
}

/// `POST /api/v1/bundles/{id}/seal` body.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SealBundle {
    /// The client's whole-file SHA-256 (hex) of any of the bundle's uploads, by upload
    /// id: each must equal the digest the server computed over the stored bytes, or the
    /// bundle is rejected.
    #[serde(default)]
    #[schema(value_type = BTreeMap<String, Sha256Hex>)]
    pub sha256: BTreeMap<String, String>,
}

/// A bundle as clients see it.
#[derive(Debug, Serialize, ToSchema)]
pub struct BundleView {
    pub id: i64,
    /// queued, validating (not final), or accepted, duplicate, rejected, failed.
    pub state: String,
    /// Not sealed yet: its uploads still take bytes (an open bundle).
    pub open: bool,
    pub job_id: Option<i64>,
    /// The trip created (accepted) or the existing one (duplicate).
    pub trip_id: Option<i64>,
    /// Content digest (bundle crate docs), once validated.
    pub digest: Option<String>,
    #[schema(value_type = Option<Object>)]
    pub progress: Option<Value>,
    /// When rejected: problem+json with every error; when failed: why (a fault of
    /// the server's, not of the bundle: nothing was kept, upload it again).
    pub problem: Option<Problem>,
    /// When rejected: the validator's findings as structured JSON (file, at, reason).
    #[schema(value_type = Vec<Object>)]
    pub issues: Value,
    pub created_at: DateTime<Utc>,
    pub finished_at: Option<DateTime<Utc>>,
}

/// Maps one validator finding (`bundle::Issue` as JSON) to a problem item.
fn issue_item(v: &Value) -> ProblemItem {
    let file = v.get("file").and_then(Value::as_str).unwrap_or("bundle");
    let at = v.get("at").cloned().unwrap_or(Value::Null);
    let place = match at.get("kind").and_then(Value::as_str) {
        Some("field") => format!(":{}", at.get("path").and_then(Value::as_str).unwrap_or("")),
        Some("row") => {
            let line = at.get("line").and_then(Value::as_u64).unwrap_or(0);
            match at.get("column").and_then(Value::as_str) {
                Some(c) => format!(":{line}:{c}"),
                None => format!(":{line}"),
            }
        }
        Some("column") => format!(
            ":{}",
            at.get("column").and_then(Value::as_str).unwrap_or("")
        ),
        Some("sample") => format!(
            ":frame {} channel {}",
            at.get("frame").and_then(Value::as_u64).unwrap_or(0),
            at.get("channel").and_then(Value::as_u64).unwrap_or(0)
        ),
        Some("offset") => format!(
            ":byte {}",
            at.get("offset").and_then(Value::as_u64).unwrap_or(0)
        ),
        Some("time") => format!(
            ":t {:.3}..{:.3} s",
            at.get("start_s").and_then(Value::as_f64).unwrap_or(0.0),
            at.get("end_s").and_then(Value::as_f64).unwrap_or(0.0)
        ),
        _ => String::new(),
    };
    let message = v.get("message").and_then(Value::as_str).unwrap_or("");
    let code = v
        .get("reason")
        .and_then(|r| r.get("code"))
        .and_then(Value::as_str)
        .unwrap_or("invalid");
    ProblemItem {
        location: format!("{file}{place}"),
        reason: format!("{code}: {message}"),
    }
}

async fn view(state: &AppState, b: bundles::BundleRecord) -> Result<BundleView, ApiError> {
    let progress = match b.job_id {
        Some(j) if !b.state.is_final() => db::queue::get(&state.pool, j)
            .await?
            .and_then(|j| j.progress),
        _ => None,
    };
    let problem = match b.state {
        BundleState::Rejected => {
            let items: Vec<ProblemItem> = b
                .errors
                .as_array()
                .map(|a| a.iter().map(issue_item).collect())
                .unwrap_or_default();
            Some(Problem {
                kind: "https://squatwatch.invalid/problems/bundle-rejected".into(),
                title: "Unprocessable Entity".into(),
                status: 422,
                detail: Some(format!(
                    "bundle {} rejected with {} error(s)",
                    b.id,
                    items.len()
                )),
                errors: items,
            })
        }
        BundleState::Failed => Some(Problem {
            kind: "https://squatwatch.invalid/problems/bundle-failed".into(),
            title: "Internal Server Error".into(),
            status: 500,
            detail: Some(format!(
                "bundle {} could not be processed: {}; nothing was kept, upload it again",
                b.id,
                b.failure.as_deref().unwrap_or("no reason recorded")
            )),
            errors: vec![],
        }),
        _ => None,
    };
    Ok(BundleView {
        id: b.id,
        state: b.state.as_str().into(),
        open: b.is_open(),
        job_id: b.job_id,
        trip_id: b.trip_id,
        digest: b.digest,
        progress,
        problem,
        issues: if b.state == BundleState::Rejected {
            b.errors
        } else {
            Value::Array(vec![])
        },
        created_at: b.created_at,
        finished_at: b.finished_at,
    })
}

/// Creates a bundle from complete uploads (or, open, from uploads still arriving) and
/// queues its validation; a bundle whose files (by their SHA-256s) are those of an
/// existing trip is answered at once as a duplicate of it (state `duplicate`,
/// `trip_id`), without an ingest.
#[utoipa::path(post, path = "/api/v1/bundles", request_body = NewBundle, responses(
    (status = 202, body = BundleView),
    (status = 409, body = Problem, content_type = "application/problem+json"),
    (status = 422, body = Problem, content_type = "application/problem+json"),
))]
pub async fn create_bundle(
    State(state): State<AppState>,
    caller: Caller,
    body: axum::extract::Json<Value>,
) -> Result<Response, ApiError> {
    let req: NewBundle = parse_body(body.0)?;
    let mut errors = Vec::new();
    let mut parts = Vec::new();
    for (i, raw) in req.uploads.iter().enumerate() {
        let loc = format!("uploads[{i}]");
        let Ok(id) = Uuid::parse_str(raw) else {
            errors.push(ProblemItem {
                location: loc,
                reason: "not an upload id (UUID)".into(),
            });
            continue;
        };
        let upload = uploads::get_upload(&state.pool, id).await?;
        // Someone else's upload is not found, like an id that does not exist.
        match upload.filter(|u| caller.may_touch(u.owner_token_id)) {
            None => errors.push(ProblemItem {
                location: loc,
                reason: format!("upload {id} not found"),
            }),
            Some(u) if u.completed_at.is_none() && !req.open => errors.push(ProblemItem {
                location: loc,
                reason: format!(
                    "upload {id} is incomplete ({} of {} bytes)",
                    u.offset, u.length
                ),
            }),
            Some(u) if u.bundle_id.is_some() => errors.push(ProblemItem {
                location: loc,
                reason: format!("upload {id} already belongs to a bundle"),
            }),
            Some(u) => {
                if let Some(claimed) = req.sha256.get(raw) {
                    if u.completed_at.is_none() {
                        errors.push(ProblemItem {
                            location: format!("sha256.{raw}"),
                            reason: format!(
                                "{}: the upload is incomplete; give its SHA-256 with the seal",
                                u.filename
                            ),
                        });
                    } else if let Some(claimed) = differing_claim(&u, claimed) {
                        errors.push(ProblemItem {
                            location: format!("sha256.{raw}"),
                            reason: format!(
                                "{}: the server received bytes with SHA-256 {}, not {claimed}: \
                                 the file changed or was damaged in transit; upload it again",
                                u.filename,
                                u.sha256.as_deref().unwrap_or("(none)")
                            ),
                        });
                    }
                }
                let role = FileRole::parse(&u.role).ok_or_else(|| {
                    ApiError::Db(db::DbError::Invalid(format!(
                        "upload {id}: unknown role {:?}",
                        u.role
                    )))
                })?;
                parts.push(BundlePart {
                    upload_id: u.id,
                    filename: u.filename,
                    role,
                    length: u.length,
                });
            }
        }
    }
    for raw in req.sha256.keys().filter(|k| !req.uploads.contains(k)) {
        errors.push(ProblemItem {
            location: format!("sha256.{raw}"),
            reason: "not one of the bundle's uploads".into(),
        });
    }
    let tars = parts.iter().filter(|p| p.role == FileRole::Tar).count();
    if req.uploads.is_empty() {
        errors.push(ProblemItem {
            location: "uploads".into(),
            reason: "name the bundle's files, or one .tar".into(),
        });
    } else if tars > 0 && parts.len() > 1 {
        errors.push(ProblemItem {
            location: "uploads".into(),
            reason: "a .tar upload is the whole bundle: name it alone".into(),
        });
    } else if tars > 0 && req.open {
        errors.push(ProblemItem {
            location: "open".into(),
            reason: "an open bundle is of separate files: a .tar is indexed whole before \
                     any file in it can be read, so create its bundle once it is complete"
                .into(),
        });
    }
    let mut seen = HashSet::new();
    for p in &parts {
        if !seen.insert(p.filename.clone()) {
            errors.push(ProblemItem {
                location: format!("uploads.{}", p.filename),
                reason: "two uploads have the same file name".into(),
            });
        }
    }
    if !errors.is_empty() {
        return Err(ApiError::BadRequest {
            detail: format!("{} problem(s) with the bundle's uploads", errors.len()),
            errors,
        });
    }
    let mut tx = state.pool.begin().await.map_err(db::DbError::from)?;
    let bundle_id = match bundles::create(&mut tx, &parts, req.open, caller.token_id).await? {
        Created::Queued { bundle_id, .. } | Created::Duplicate { bundle_id, .. } => bundle_id,
        Created::Unavailable { upload_ids } => {
            return Err(ApiError::Conflict(format!(
                "uploads no longer available (taken by another bundle or expired): {}",
                upload_ids
                    .iter()
                    .map(Uuid::to_string)
                    .collect::<Vec<_>>()
                    .join(", ")
            )));
        }
    };
    tx.commit().await.map_err(db::DbError::from)?;
    let mut r = accepted_view(&state, bundle_id).await?;
    if let Ok(l) = HeaderValue::from_str(&format!("/api/v1/bundles/{bundle_id}")) {
        r.headers_mut().insert(header::LOCATION, l);
    }
    Ok(r)
}

/// 202 with the bundle as it now stands.
async fn accepted_view(state: &AppState, bundle_id: i64) -> Result<Response, ApiError> {
    let b = bundles::get(&state.pool, bundle_id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("bundle {bundle_id}")))?;
    Ok((StatusCode::ACCEPTED, Json(view(state, b).await?)).into_response())
}

/// The client's claimed SHA-256 of a complete upload, lowercased, when it is not the
/// digest the server computed over the stored bytes.
fn differing_claim(u: &uploads::UploadRecord, claimed: &str) -> Option<String> {
    let claimed = claimed.to_ascii_lowercase();
    (u.sha256.as_deref() != Some(claimed.as_str())).then_some(claimed)
}

/// Asks a bundle's running ingest to stop (the bundle was decided without it). Best
/// effort: the job also stops when it next looks at the bundle.
pub(crate) async fn stop_ingest(state: &AppState, job_id: Option<i64>) {
    if let Some(j) = job_id
        && let Err(e) = db::queue::cancel(&state.pool, j).await
    {
        tracing::warn!(job_id = j, error = %e, "cancelling a decided bundle's ingest");
    }
}

/// Seals an open bundle once every byte of its uploads is in: the client's digests
/// are checked (a mismatch rejects the bundle: 422 with every finding), a bundle with
/// the files of an existing trip is a duplicate at once, and otherwise the ingest that
/// followed the uploads commits its verdict, or one is queued if none follows. Sealing
/// a sealed or decided bundle again answers its state (a retry after a lost answer).
#[utoipa::path(post, path = "/api/v1/bundles/{id}/seal", params(("id" = i64, Path, minimum = 1, maximum = 9.0e18)), request_body = SealBundle, responses(
    (status = 202, body = BundleView),
    (status = 404, body = Problem, content_type = "application/problem+json"),
    (status = 409, body = Problem, content_type = "application/problem+json", description = "an upload is not complete: the bundle stays open"),
    (status = 422, body = Problem, content_type = "application/problem+json", description = "a bad body, or a digest that differs from the stored bytes' (the bundle is rejected)"),
))]
pub async fn seal_bundle(
    State(state): State<AppState>,
    caller: Caller,
    Path(raw): Path<String>,
    body: axum::extract::Json<Value>,
) -> Result<Response, ApiError> {
    let id = crate::error::positive_id(&raw, "bundle")?;
    // An unknown bundle (or someone else's) is 404 whatever the body says.
    find(&state, &caller, id).await?;
    let req: SealBundle = parse_body(body.0)?;
    let mut claims = BTreeMap::new();
    let mut bad = Vec::new();
    for (k, v) in &req.sha256 {
        match Uuid::parse_str(k) {
            Ok(u) => {
                claims.insert(u, v.clone());
            }
            Err(_) => bad.push(ProblemItem {
                location: format!("sha256.{k}"),
                reason: "not an upload id (UUID)".into(),
            }),
        }
    }
    if !bad.is_empty() {
        return Err(ApiError::BadRequest {
            detail: format!("{} bad key(s) in sha256", bad.len()),
            errors: bad,
        });
    }
    let mut tx = state.pool.begin().await.map_err(db::DbError::from)?;
    let sealed = bundles::seal(&mut tx, id, &claims).await?;
    let stop = match &sealed {
        Sealed::NotFound => return Err(ApiError::not_found(format!("bundle {id}"))),
        Sealed::AlreadyClosed => None,
        Sealed::UnknownUploads(ids) => {
            return Err(ApiError::BadRequest {
                detail: format!("{} digest(s) for uploads not in bundle {id}", ids.len()),
                errors: ids
                    .iter()
                    .map(|k| ProblemItem {
                        location: format!("sha256.{k}"),
                        reason: "not one of the bundle's uploads".into(),
                    })
                    .collect(),
            });
        }
        Sealed::Incomplete(files) => {
            return Err(ApiError::Conflict(format!(
                "bundle {id} stays open: not every upload is complete: {}",
                files.join(", ")
            )));
        }
        Sealed::Rejected { stop_job, .. } | Sealed::Duplicate { stop_job, .. } => *stop_job,
        Sealed::Sealed { .. } => None,
    };
    tx.commit().await.map_err(db::DbError::from)?;
    stop_ingest(&state, stop).await;
    if let Sealed::Rejected { issues, .. } = &sealed {
        let items = issues
            .iter()
            .filter_map(|i| serde_json::to_value(i).ok())
            .map(|v| issue_item(&v))
            .collect();
        return Ok(problem_response(
            StatusCode::UNPROCESSABLE_ENTITY,
            "bundle-rejected",
            Some(format!(
                "bundle {id} rejected with {} error(s)",
                issues.len()
            )),
            items,
        ));
    }
    accepted_view(&state, id).await
}

/// A JSON body as `T`, or a problem naming what is wrong with it.
fn parse_body<T: serde::de::DeserializeOwned>(body: Value) -> Result<T, ApiError> {
    serde_json::from_value(body).map_err(|e| ApiError::BadRequest {
        detail: format!("body: {e}"),
        errors: vec![ProblemItem {
            location: "body".into(),
            reason: e.to_string(),
        }],
    })
}

/// A bundle's state, progress, trip id or rejection (problem+json).
#[utoipa::path(get, path = "/api/v1/bundles/{id}", params(("id" = i64, Path, minimum = 1, maximum = 9.0e18)), responses(
    (status = 200, body = BundleView),
    (status = 404, body = Problem, content_type = "application/problem+json"),
))]
pub async fn get_bundle(
    State(state): State<AppState>,
    caller: Caller,
    Path(raw): Path<String>,
) -> Result<Json<BundleView>, ApiError> {
    let id = crate::error::positive_id(&raw, "bundle")?;
    let b = find(&state, &caller, id).await?;
    Ok(Json(view(&state, b).await?))
}

/// The bundle, if `caller` may touch it: someone else's is not found.
async fn find(state: &AppState, caller: &Caller, id: i64) -> Result<BundleRecord, ApiError> {
    bundles::get(&state.pool, id)
        .await?
        .filter(|b| caller.may_touch(b.owner_token_id))
        .ok_or_else(|| ApiError::not_found(format!("bundle {id}")))
}
