//! Resumable uploads, tus 1.0 (core, creation, checksum, termination, expiration).
//! Protocol and design: `docs/upload.md`.
//!
//! * `OPTIONS /api/v1/uploads` — capabilities.
//! * `POST /api/v1/uploads` — creation: `Upload-Length`, `Upload-Metadata` with
//!   `filename`, `role` (trip, position, defects, wav, tar) and optionally `sha256`
//!   (hex, whole file; checked when the last byte arrives).
//! * `HEAD|PATCH|DELETE /api/v1/uploads/{id}` — offset, append, terminate.
//!
//! This module holds the protocol (headers, creation, offsets, termination, expiry);
//! [`receive`] the PATCH body's streaming, recording and whole-file digest.
//!
//! A PATCH claims its upload for as long as it runs (`db::uploads::claim_patch`): a
//! second PATCH meanwhile is answered 409, and the client asks `HEAD` again. Its body
//! streams to a blob of its own (`db::uploads::part_key`), which it records as a part,
//! or deletes; nothing it does touches another PATCH's bytes. A client that goes away
//! mid-body leaves the bytes that arrived kept (without a chunk checksum: tus core) or
//! deleted, and the claim released.
//! `Upload-Checksum: sha256 <base64>` verifies the chunk (hashed as it streams).
//!
//! Whole-file SHA-256: the running hasher of each upload is kept in memory beside its
//! offset; when the last chunk arrives and the cached state matches the stored offset,
//! it is finalised at no cost; otherwise (server restart, another instance took earlier
//! chunks) the parts are read back once from the blob store and hashed. The digest is
//! checked against a declared one and recorded with the upload's completion, so every
//! complete upload carries the server's own digest: bundle creation compares the
//! client's with it, and the ingest takes it instead of hashing the file again.

use std::collections::HashMap;
use std::time::Duration;

use axum::body::Body;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use base64::Engine;
use base64::engine::general_purpose::STANDARD as B64;
use chrono::{DateTime, Duration as ChronoDuration, Utc};
use db::bundles::{self, FileRole};
use db::uploads::{self, NewUpload, PatchClaim, UploadRecord};
use serde_json::Value;
use sha2::{Digest, Sha256};
use uuid::Uuid;

mod receive;

use receive::{Chunk, ClaimGuard, receive, too_small};

use crate::access::Caller;
use crate::error::problem_response;
use crate::upload_admission::Refusal;
use crate::upload_hash::drop_hasher;
use crate::{ApiError, AppState, Problem, ProblemItem};

/// tus protocol version spoken.
pub const TUS_VERSION: &str = "1.0.0";
/// Largest upload accepted, bytes (a bundle's segments are at most 4 GiB each; a tar
/// of a long run can be larger).
pub const MAX_UPLOAD_BYTES: u64 = 64 << 30;
/// The largest file of a role, bytes: the bundle format's limits, so that a file
/// validation would refuse for its size is refused before any byte is stored.
fn max_bytes(role: FileRole) -> u64 {
    match role {
        FileRole::Trip => bundle::MAX_TRIP_JSON_BYTES,
        FileRole::Position => bundle::MAX_POSITION_CSV_BYTES,
        FileRole::Defects => bundle::MAX_DEFECTS_CSV_BYTES,
        FileRole::Wav => bundle::MAX_WAV_SEGMENT_BYTES,
        FileRole::Tar => MAX_UPLOAD_BYTES,
    }
}
/// An incomplete upload expires this long after its creation.
pub const UPLOAD_LIFETIME_H: i64 = 72;
/// Longest file name, bytes.
const MAX_FILENAME_BYTES: usize = 255;
/// A PATCH's claim on its upload lasts this long unless renewed; it is renewed every
/// third of it while the body streams. A claim whose server died lapses after it.
const PATCH_LEASE: Duration = Duration::from_secs(30);
/// A PATCH body that sends no byte for this long is taken as interrupted: the bytes
/// that arrived are kept (without a chunk checksum), and the claim ends.
const BODY_IDLE: Duration = Duration::from_secs(60);

/// Errors of the upload endpoints; all answered as problem+json.
#[derive(Debug, thiserror::Error)]
pub enum UploadError {
    #[error(transparent)]
    Api(#[from] ApiError),
    #[error("Tus-Resumable must be {TUS_VERSION}")]
    Version,
    #[error("{0}")]
    Offset(String),
    #[error("{0}")]
    Gone(String),
    #[error("{0}")]
    TooLarge(String),
    #[error("Content-Type must be application/offset+octet-stream")]
    MediaType,
    #[error("{0}")]
    Checksum(String),
    #[error("{0}")]
    Locked(String),
    #[error("{0}")]
    Storage(String),
    #[error("{0}")]
    Busy(String),
}

impl From<db::DbError> for UploadError {
    fn from(e: db::DbError) -> Self {
        UploadError::Api(e.into())
    }
}
impl From<blob::BlobError> for UploadError {
    fn from(e: blob::BlobError) -> Self {
        UploadError::Api(e.into())
    }
}

impl IntoResponse for UploadError {
    fn into_response(self) -> Response {
        let this = match self {
            UploadError::Api(e) => return with_tus(e.into_response()),
            other => other,
        };
        let (status, slug) = match &this {
            UploadError::Api(_) => (StatusCode::INTERNAL_SERVER_ERROR, "internal"),
            UploadError::Version => (StatusCode::PRECONDITION_FAILED, "tus-version"),
            UploadError::Offset(_) => (StatusCode::CONFLICT, "upload-offset"),
            UploadError::Gone(_) => (StatusCode::GONE, "upload-expired"),
            UploadError::TooLarge(_) => (StatusCode::PAYLOAD_TOO_LARGE, "upload-too-large"),
            UploadError::MediaType => (StatusCode::UNSUPPORTED_MEDIA_TYPE, "media-type"),
            // tus checksum extension: 460 Checksum Mismatch.
            UploadError::Checksum(_) => (
                StatusCode::from_u16(460).unwrap_or(StatusCode::BAD_REQUEST),
                "checksum-mismatch",
            ),
            UploadError::Locked(_) => (StatusCode::LOCKED, "upload-locked"),
            UploadError::Storage(_) => (StatusCode::INSUFFICIENT_STORAGE, "insufficient-storage"),
            UploadError::Busy(_) => (StatusCode::TOO_MANY_REQUESTS, "uploads-busy"),
        };
        let mut r = problem_response(status, slug, Some(this.to_string()), vec![]);
        if status == StatusCode::PRECONDITION_FAILED {
            r.headers_mut()
                .insert("tus-version", HeaderValue::from_static(TUS_VERSION));
        }
        if status == StatusCode::TOO_MANY_REQUESTS {
            r.headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from_static("5"));
        }
        with_tus(r)
    }
}

fn with_tus(mut r: Response) -> Response {
    r.headers_mut()
        .insert("tus-resumable", HeaderValue::from_static(TUS_VERSION));
    r
}

fn bad(location: &str, reason: impl Into<String>) -> UploadError {
    let reason = reason.into();
    UploadError::Api(ApiError::BadRequest {
        detail: format!("{location}: {reason}"),
        errors: vec![ProblemItem {
            location: location.into(),
            reason,
        }],
    })
}

fn header_str<'a>(h: &'a HeaderMap, name: &str) -> Option<&'a str> {
    h.get(name).and_then(|v| v.to_str().ok())
}

/// 422 naming every one of `required` (besides `Tus-Resumable`; name, why) that is
/// missing, then
/// 412 when `Tus-Resumable` is not the version spoken (tus 1.0).
fn check_tus(h: &HeaderMap, required: &[(&str, &str)]) -> Result<(), UploadError> {
    let missing: Vec<ProblemItem> = std::iter::once(("Tus-Resumable", "required: 1.0.0"))
        .chain(required.iter().copied())
        .filter(|(name, _)| !h.contains_key(*name))
        .map(|(name, reason)| ProblemItem {
            location: format!("header.{name}"),
            reason: reason.into(),
        })
        .collect();
    if !missing.is_empty() {
        return Err(UploadError::Api(ApiError::BadRequest {
            detail: format!("{} required header(s) missing", missing.len()),
            errors: missing,
        }));
    }
    match header_str(h, "tus-resumable") {
        Some(TUS_VERSION) => Ok(()),
        _ => Err(UploadError::Version),
    }
}

fn http_date(t: DateTime<Utc>) -> HeaderValue {
    HeaderValue::from_str(&t.format("%a, %d %b %Y %H:%M:%S GMT").to_string())
        .unwrap_or_else(|_| HeaderValue::from_static("Thu, 01 Jan 1970 00:00:00 GMT"))
}

fn num(v: i64) -> HeaderValue {
    HeaderValue::from(v)
}

/// Parses `Upload-Metadata`: `key base64value,key2 base64value2` (value optional).
pub fn parse_metadata(raw: &str) -> Result<HashMap<String, String>, String> {
    let mut out = HashMap::new();
    for pair in raw.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let mut it = pair.splitn(2, ' ');
        let key = it.next().unwrap_or_default();
        if key.is_empty() || !key.bytes().all(|b| b.is_ascii_graphic()) {
            return Err(format!("invalid key {key:?}"));
        }
        let value = match it.next() {
            None => String::new(),
            Some(v) => {
                let bytes = B64
                    .decode(v.trim())
                    .map_err(|_| format!("value of {key:?} is not base64"))?;
                let v = String::from_utf8(bytes)
                    .map_err(|_| format!("value of {key:?} is not UTF-8"))?;
                // Shown and stored as text (PostgreSQL cannot hold U+0000 at all).
                if let Some(c) = v.chars().find(|c| c.is_control()) {
                    return Err(format!(
                        "value of {key:?} holds the control character U+{:04X}",
                        u32::from(c)
                    ));
                }
                v
            }
        };
        if out.insert(key.to_owned(), value).is_some() {
            return Err(format!("duplicate key {key:?}"));
        }
    }
    Ok(out)
}

/// The role a file name implies, if it is a bundle file at all.
pub fn role_of(filename: &str) -> Option<FileRole> {
    match filename {
        bundle::TRIP_FILE => Some(FileRole::Trip),
        bundle::POSITION_FILE => Some(FileRole::Position),
        bundle::DEFECTS_FILE => Some(FileRole::Defects),
        f if f.starts_with("aba") && f.ends_with(".wav") => Some(FileRole::Wav),
        f if f.ends_with(".tar") => Some(FileRole::Tar),
        _ => None,
    }
}

fn parse_upload_id(raw: &str) -> Result<Uuid, UploadError> {
    Uuid::parse_str(raw).map_err(|_| bad("path.id", "not an upload id (UUID)"))
}

/// The upload, if `caller` may touch it: someone else's is not found, like an id that
/// does not exist (no one learns which ids are taken).
async fn find(state: &AppState, caller: &Caller, id: Uuid) -> Result<UploadRecord, UploadError> {
    uploads::get_upload(&state.pool, id)
        .await?
        .filter(|u| caller.may_touch(u.owner_token_id))
        .ok_or_else(|| UploadError::Api(ApiError::not_found(format!("upload {id}"))))
}

/// The upload, if `caller` may touch it and it has not expired.
async fn load(state: &AppState, caller: &Caller, id: Uuid) -> Result<UploadRecord, UploadError> {
    let u = find(state, caller, id).await?;
    if u.completed_at.is_none() && u.expires_at <= Utc::now() {
        return Err(UploadError::Gone(format!("upload {id} expired")));
    }
    Ok(u)
}

/// tus capabilities.
#[utoipa::path(options, path = "/api/v1/uploads", responses((status = 204, description = "tus capabilities in headers")))]
pub async fn options() -> Response {
    let mut r = StatusCode::NO_CONTENT.into_response();
    let h = r.headers_mut();
    h.insert("tus-version", HeaderValue::from_static(TUS_VERSION));
    h.insert(
        "tus-extension",
        HeaderValue::from_static("creation,checksum,termination,expiration"),
    );
    h.insert("tus-max-size", HeaderValue::from(MAX_UPLOAD_BYTES));
    h.insert("tus-checksum-algorithm", HeaderValue::from_static("sha256"));
    with_tus(r)
}

/// 507 unless the store can take `new_bytes` more: within the quota (at creation,
/// `quota`), and with the free-space floor left on a local folder after every byte the
/// uploads are owed. Checked before a row or byte is stored.
async fn check_storage(state: &AppState, new_bytes: u64, quota: bool) -> Result<(), UploadError> {
    let staged = uploads::staged_bytes(&state.pool).await?;
    let (declared, outstanding) = (
        u64::try_from(staged.declared).unwrap_or(0),
        u64::try_from(staged.outstanding).unwrap_or(0),
    );
    if quota
        && let Some(q) = state.limits.quota_bytes
        && declared.saturating_add(new_bytes) > q
    {
        return Err(UploadError::Storage(format!(
            "the upload quota is {q} bytes; uploads not yet ingested hold or are owed \
             {declared}, so {new_bytes} more do not fit"
        )));
    }
    if let Some(free) = state.blobs.available_bytes()? {
        let needed = outstanding
            .saturating_add(new_bytes)
            .saturating_add(state.limits.min_free_bytes);
        if free < needed {
            return Err(UploadError::Storage(format!(
                "the blob store has {free} bytes free; the uploads are owed {outstanding}, \
                 this one {new_bytes}, and {} must stay free",
                state.limits.min_free_bytes
            )));
        }
    }
    Ok(())
}

/// Creates an upload (tus creation).
#[utoipa::path(post, path = "/api/v1/uploads",
    params(("Tus-Resumable" = String, Header, pattern = r"^1\.0\.0$", description = "the tus version: 1.0.0 (else 412)"),
           ("Upload-Length" = u64, Header, minimum = 0, maximum = 68719476736.0, description = "the file's bytes; at most the role's limit (413)"),
           ("Upload-Metadata" = String, Header, description = "tus metadata: `filename` (required; base64 of the file's name in the bundle), `role`, `sha256` (hex), each value base64")),
    responses(
    (status = 201, description = "created; Location names the upload"),
    (status = 412, body = Problem, content_type = "application/problem+json"),
    (status = 413, body = Problem, content_type = "application/problem+json"),
    (status = 422, body = Problem, content_type = "application/problem+json"),
    (status = 507, body = Problem, content_type = "application/problem+json", description = "past the upload quota, or the blob store would keep less than its free-space floor"),
))]
pub async fn create(
    State(state): State<AppState>,
    caller: Caller,
    headers: HeaderMap,
) -> Result<Response, UploadError> {
    check_tus(
        &headers,
        &[
            (
                "Upload-Length",
                "required (Upload-Defer-Length is not supported)",
            ),
            ("Upload-Metadata", "required: `filename` at least"),
        ],
    )?;
    sweep_expired(&state).await;
    let mut errors = Vec::new();
    let length = match header_str(&headers, "upload-length").map(str::parse::<u64>) {
        Some(Ok(n)) => Some(n),
        Some(Err(_)) => {
            errors.push((
                "header.Upload-Length",
                "not a non-negative integer".to_owned(),
            ));
            None
        }
        // Present: `check_tus` requires it.
        None => None,
    };
    if let Some(n) = length
        && n > MAX_UPLOAD_BYTES
    {
        return Err(UploadError::TooLarge(format!(
            "Upload-Length {n} exceeds Tus-Max-Size {MAX_UPLOAD_BYTES}"
        )));
    }
    let meta = match parse_metadata(header_str(&headers, "upload-metadata").unwrap_or("")) {
        Ok(m) => m,
        Err(e) => {
            errors.push(("header.Upload-Metadata", e));
            HashMap::new()
        }
    };
    let filename = meta.get("filename").cloned().unwrap_or_default();
    if filename.is_empty() || filename.contains('/') || filename.contains('\\') {
        errors.push((
            "metadata.filename",
            "required: the file's name within the bundle (no folders)".to_owned(),
        ));
    }
    if filename.len() > MAX_FILENAME_BYTES {
        errors.push((
            "metadata.filename",
            format!("at most {MAX_FILENAME_BYTES} bytes"),
        ));
    }
    let role = match meta.get("role") {
        Some(r) => FileRole::parse(r).ok_or_else(|| r.clone()),
        None => role_of(&filename).ok_or_else(String::new),
    };
    match &role {
        Err(r) => {
            let names: Vec<&str> = FileRole::ALL.iter().map(|r| r.as_str()).collect();
            errors.push((
                "metadata.role",
                format!("must be one of {} (got {r:?})", names.join(", ")),
            ));
        }
        Ok(role) if !filename.is_empty() && role_of(&filename) != Some(*role) => {
            errors.push((
                "metadata.role",
                format!(
                    "role {:?} does not fit file name {filename:?}",
                    role.as_str()
                ),
            ));
        }
        Ok(_) => {}
    }
    if let (Ok(role), Some(n)) = (&role, length)
        && n > max_bytes(*role)
    {
        return Err(UploadError::TooLarge(format!(
            "Upload-Length {n} exceeds the {} bytes a {} file may have",
            max_bytes(*role),
            role.as_str()
        )));
    }
    let mut sha256 = meta.get("sha256").map(|s| s.to_ascii_lowercase());
    if let Some(s) = &sha256
        && (s.len() != 64 || !s.bytes().all(|b| b.is_ascii_hexdigit()))
    {
        errors.push(("metadata.sha256", "must be 64 hex digits".to_owned()));
    }
    if length == Some(0) {
        // Complete at creation: the digest is known, and a declared one must be it.
        let empty = hex::encode(Sha256::digest(b""));
        if sha256.as_ref().is_some_and(|s| *s != empty) {
            errors.push((
                "metadata.sha256",
                format!("an empty file's SHA-256 is {empty}"),
            ));
        }
        sha256 = Some(empty);
    }
    if !errors.is_empty() {
        return Err(UploadError::Api(ApiError::BadRequest {
            detail: format!("{} invalid upload parameter(s)", errors.len()),
            errors: errors
                .into_iter()
                .map(|(l, r)| ProblemItem {
                    location: l.into(),
                    reason: r,
                })
                .collect(),
        }));
    }
    let length = length.unwrap_or(0);
    check_storage(&state, length, true).await?;
    let id = Uuid::new_v4();
    let metadata = serde_json::to_value(&meta).unwrap_or(Value::Null);
    let rec = uploads::create_upload(
        &state.pool,
        &NewUpload {
            id,
            length: i64::try_from(length).unwrap_or(i64::MAX),
            filename,
            role: role.map_or_else(|_| String::new(), |r| r.as_str().to_owned()),
            sha256,
            metadata,
            expires_at: Utc::now() + ChronoDuration::hours(UPLOAD_LIFETIME_H),
            owner_token_id: caller.token_id,
        },
    )
    .await?;
    let mut r = StatusCode::CREATED.into_response();
    let h = r.headers_mut();
    if let Ok(v) = HeaderValue::from_str(&format!("/api/v1/uploads/{id}")) {
        h.insert(header::LOCATION, v);
    }
    h.insert("upload-expires", http_date(rec.expires_at));
    h.insert("upload-offset", num(0));
    Ok(with_tus(r))
}

/// The upload's offset (tus core).
#[utoipa::path(head, path = "/api/v1/uploads/{id}", params(("id" = String, Path, pattern = r"^[0-9a-fA-F]{8}-[0-9a-fA-F]{4}-[0-9a-fA-F]{4}-[0-9a-fA-F]{4}-[0-9a-fA-F]{12}$"), ("Tus-Resumable" = String, Header, pattern = r"^1\.0\.0$", description = "the tus version: 1.0.0 (else 412)")), responses(
    (status = 200, description = "Upload-Offset and Upload-Length in headers"),
    (status = 404), (status = 410), (status = 412), (status = 422, description = "the id is not a UUID")))]
pub async fn head(
    State(state): State<AppState>,
    caller: Caller,
    Path(raw): Path<String>,
    headers: HeaderMap,
) -> Result<Response, UploadError> {
    check_tus(&headers, &[])?;
    let u = load(&state, &caller, parse_upload_id(&raw)?).await?;
    let mut r = StatusCode::OK.into_response();
    let h = r.headers_mut();
    h.insert("upload-offset", num(u.offset));
    h.insert("upload-length", num(u.length));
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    if u.completed_at.is_none() {
        h.insert("upload-expires", http_date(u.expires_at));
    }
    if let Some(m) = u.metadata.as_object() {
        let enc: Vec<String> = m
            .iter()
            .filter_map(|(k, v)| v.as_str().map(|v| format!("{k} {}", B64.encode(v))))
            .collect();
        if let Ok(v) = HeaderValue::from_str(&enc.join(",")) {
            h.insert("upload-metadata", v);
        }
    }
    Ok(with_tus(r))
}

/// Appends a chunk (tus core + checksum). One PATCH at a time per upload: a second
/// one while the first runs is answered 409.
#[utoipa::path(patch, path = "/api/v1/uploads/{id}",
    params(("id" = String, Path, pattern = r"^[0-9a-fA-F]{8}-[0-9a-fA-F]{4}-[0-9a-fA-F]{4}-[0-9a-fA-F]{4}-[0-9a-fA-F]{12}$"), ("Tus-Resumable" = String, Header, pattern = r"^1\.0\.0$", description = "the tus version: 1.0.0 (else 412)"),
           ("Upload-Offset" = u64, Header, minimum = 0, maximum = 68719476736.0, description = "the upload's offset, as HEAD says (else 409)"),
           ("Upload-Checksum" = Option<String>, Header, nullable = false, pattern = r"^sha256 [A-Za-z0-9+/]{42}[AEIMQUYcgkosw048]=$", description = "the chunk's SHA-256, base64 (canonical: 44 characters), 460 on a mismatch")),
    request_body(content = Vec<u8>, content_type = "application/offset+octet-stream"), responses(
    (status = 204, description = "appended; new Upload-Offset in headers"),
    (status = 404, body = Problem, content_type = "application/problem+json"),
    (status = 410, body = Problem, content_type = "application/problem+json", description = "the upload expired"),
    (status = 412, body = Problem, content_type = "application/problem+json"),
    (status = 415, body = Problem, content_type = "application/problem+json", description = "Content-Type is not application/offset+octet-stream"),
    (status = 409, body = Problem, content_type = "application/problem+json", description = "Upload-Offset is not the upload's, or another PATCH of it is in flight: ask HEAD and resume"),
    (status = 413, body = Problem, content_type = "application/problem+json", description = "the body exceeds the bytes left, or the upload has the most parts an upload may have and this PATCH does not complete it"),
    (status = 422, body = Problem, content_type = "application/problem+json", description = "a bad header, or a PATCH that does not complete the upload and is smaller than the minimum (1 MiB by default)"),
    (status = 423, body = Problem, content_type = "application/problem+json", description = "its bundle was sealed or decided"),
    (status = 429, body = Problem, content_type = "application/problem+json", description = "the server, or this token, receives its most PATCH bodies at once; Retry-After says when to try again"),
    (status = 460, body = Problem, content_type = "application/problem+json"),
    (status = 507, body = Problem, content_type = "application/problem+json", description = "the blob store would keep less than its free-space floor"),
))]
pub async fn patch(
    State(state): State<AppState>,
    caller: Caller,
    Path(raw): Path<String>,
    headers: HeaderMap,
    body: Body,
) -> Result<Response, UploadError> {
    check_tus(
        &headers,
        &[("Upload-Offset", "required: the offset HEAD gives")],
    )?;
    if header_str(&headers, "content-type") != Some("application/offset+octet-stream") {
        return Err(UploadError::MediaType);
    }
    let id = parse_upload_id(&raw)?;
    let offset: i64 = header_str(&headers, "upload-offset")
        .and_then(|v| v.parse().ok())
        .filter(|o| *o >= 0)
        .ok_or_else(|| bad("header.Upload-Offset", "required non-negative integer"))?;
    let checksum = match header_str(&headers, "upload-checksum") {
        None => None,
        Some(v) => {
            let (alg, b64) = v.split_once(' ').unwrap_or((v, ""));
            if !alg.eq_ignore_ascii_case("sha256") {
                return Err(bad(
                    "header.Upload-Checksum",
                    format!("algorithm {alg:?} unsupported; use sha256"),
                ));
            }
            Some(
                B64.decode(b64.trim())
                    .map_err(|_| bad("header.Upload-Checksum", "digest is not base64"))?,
            )
        }
    };
    let u = load(&state, &caller, id).await?;
    if let Some(bundle_id) = u.bundle_id {
        locked_unless_open(&state, id, bundle_id).await?;
    }
    if offset != u.offset {
        return Err(UploadError::Offset(format!(
            "Upload-Offset {offset} does not match the upload's offset {}",
            u.offset
        )));
    }
    // Every PATCH body is a blob and a row: past the part limit, only a PATCH declared
    // to complete the upload is taken (tiny PATCHes would otherwise cost a file and a
    // row per byte).
    let content_length = header_str(&headers, "content-length").and_then(|v| v.parse::<i64>().ok());
    let completes = content_length.is_some_and(|n| offset.checked_add(n) == Some(u.length));
    if let Some(n) = content_length
        && !completes
        && u64::try_from(n).is_ok_and(|n| n < state.limits.min_patch_bytes)
    {
        return Err(too_small(state.limits.min_patch_bytes, u.length - offset));
    }
    if !completes {
        let parts = uploads::part_count(&state.pool, id).await?;
        if parts >= state.limits.max_parts_per_upload {
            return Err(UploadError::TooLarge(format!(
                "upload {id} has {parts} parts, the most an upload may have: only a PATCH \
                 whose Content-Length completes it ({} bytes) is taken",
                u.length - offset
            )));
        }
    }
    // The bytes this upload is owed are counted among the outstanding ones already.
    check_storage(&state, 0, false).await?;
    let _permit = state
        .patches
        .admit(
            caller.token_id,
            state.limits.max_patches_in_flight,
            state.limits.max_patches_per_token,
        )
        .map_err(|r| {
            UploadError::Busy(match r {
                Refusal::Server { max } => {
                    format!("the server receives {max} PATCH bodies at once; retry shortly")
                }
                Refusal::Token { max } => format!(
                    "this token sends {max} PATCH bodies at once already; send the next \
                     when one ends"
                ),
            })
        })?;
    let attempt = Uuid::new_v4();
    if uploads::claim_patch(&state.pool, id, offset, attempt, PATCH_LEASE).await?
        == PatchClaim::Refused
    {
        return Err(UploadError::Offset(format!(
            "upload {id}: another PATCH is in flight, or the offset moved: ask HEAD for \
             the offset and resume from it"
        )));
    }
    let chunk = Chunk {
        upload: u,
        attempt,
        checksum,
    };
    // Read inline, in the connection's task (a task of its own cost a wake-up per body
    // frame both ways). Should the connection drop this future mid-body, the guard
    // still ends the claim.
    let claim = ClaimGuard {
        pool: state.pool.clone(),
        id,
        attempt,
        armed: true,
    };
    let r = receive(&state, &chunk, body).await;
    claim.release().await;
    r
}

/// 423 unless the upload's bundle is open: a sealed or decided bundle's uploads take
/// no more bytes.
async fn locked_unless_open(state: &AppState, id: Uuid, bundle_id: i64) -> Result<(), UploadError> {
    let open = bundles::get(&state.pool, bundle_id)
        .await?
        .is_some_and(|b| b.takes_bytes());
    if open {
        Ok(())
    } else {
        Err(UploadError::Locked(format!(
            "upload {id} belongs to bundle {bundle_id}, which is sealed or decided"
        )))
    }
}

/// Rejects an open bundle that can no longer be sealed as sent, and stops the ingest
/// that follows it. No-op when the bundle was sealed or decided meanwhile.
pub(crate) async fn reject_open_bundle(
    state: &AppState,
    bundle_id: i64,
    issues: &[bundle::Issue],
) -> Result<(), ApiError> {
    if let Some(job) = bundles::reject_open(&state.pool, bundle_id, issues).await? {
        crate::bundles::stop_ingest(state, job).await;
    }
    Ok(())
}

/// Terminates an upload (tus termination).
#[utoipa::path(delete, path = "/api/v1/uploads/{id}", params(("id" = String, Path, pattern = r"^[0-9a-fA-F]{8}-[0-9a-fA-F]{4}-[0-9a-fA-F]{4}-[0-9a-fA-F]{4}-[0-9a-fA-F]{12}$"), ("Tus-Resumable" = String, Header, pattern = r"^1\.0\.0$", description = "the tus version: 1.0.0 (else 412)")), responses(
    (status = 204, description = "deleted"),
    (status = 404, body = Problem, content_type = "application/problem+json"), (status = 410, body = Problem, content_type = "application/problem+json"), (status = 412, body = Problem, content_type = "application/problem+json"),
    (status = 422, body = Problem, content_type = "application/problem+json", description = "the id is not a UUID"),
    (status = 423, body = Problem, content_type = "application/problem+json")))]
pub async fn delete(
    State(state): State<AppState>,
    caller: Caller,
    Path(raw): Path<String>,
    headers: HeaderMap,
) -> Result<Response, UploadError> {
    check_tus(&headers, &[])?;
    let id = parse_upload_id(&raw)?;
    let u = find(&state, &caller, id).await?;
    if u.bundle_id.is_some() {
        return Err(UploadError::Locked(format!(
            "upload {id} belongs to a bundle"
        )));
    }
    if !uploads::delete_upload(&state.pool, id).await? {
        return Err(UploadError::Api(ApiError::not_found(format!(
            "upload {id}"
        ))));
    }
    // A PATCH still in flight fails to record its part and deletes its own blob.
    state
        .blobs
        .delete_prefix(&uploads::upload_folder(id))
        .await?;
    drop_hasher(id);
    Ok(with_tus(StatusCode::NO_CONTENT.into_response()))
}

/// Deletes a few expired uploads (tus expiration), and rejects the open bundles one of
/// whose uploads expired; run on creation so no extra process is needed.
async fn sweep_expired(state: &AppState) {
    match bundles::expired_open(&state.pool, 16).await {
        Ok(expired) => {
            for (bundle_id, filename, expired_at) in expired {
                let issue = bundle::Issue::new(
                    filename,
                    bundle::Location::File,
                    bundle::Reason::NotSealed {
                        expired_at: expired_at.to_rfc3339(),
                    },
                );
                if let Err(e) = reject_open_bundle(state, bundle_id, &[issue]).await {
                    tracing::warn!(bundle_id, error = %e, "rejecting an expired open bundle");
                }
            }
        }
        Err(e) => tracing::warn!(error = %e, "sweeping expired open bundles"),
    }
    match uploads::take_expired_uploads(&state.pool, 16).await {
        Ok(ids) => {
            for id in ids {
                drop_hasher(id);
                // A folder left by a failure here is swept as an orphan later.
                if let Err(e) = state.blobs.delete_prefix(&uploads::upload_folder(id)).await {
                    tracing::warn!(upload = %id, error = %e, "deleting an expired upload's parts");
                }
            }
        }
        Err(e) => tracing::warn!(error = %e, "sweeping expired uploads"),
    }
}
