//! Resumable uploads (tus 1.0: core, creation, checksum, termination, expiration)
//! and bundles assembled from them. Protocol and design: `docs/upload.md`.
//!
//! * `OPTIONS /api/v1/uploads` — capabilities.
//! * `POST /api/v1/uploads` — creation: `Upload-Length`, `Upload-Metadata` with
//!   `filename`, `role` (trip, position, defects, wav, tar) and optionally `sha256`
//!   (hex, whole file; checked when the last byte arrives).
//! * `HEAD|PATCH|DELETE /api/v1/uploads/{id}` — offset, append, terminate. Each PATCH
//!   body is streamed to its own blob (`uploads/<id>/<offset>`);
//!   `Upload-Checksum: sha256 <base64>` verifies the chunk (hashed as it streams). An
//!   interrupted PATCH without a chunk checksum keeps the bytes that arrived (tus core).
//! * `POST /api/v1/bundles`, `GET /api/v1/bundles/{id}` — a bundle from complete
//!   uploads (optionally with the client's whole-file SHA-256s, checked); validated by
//!   the `ingest` job; the verdict as problem+json.
//! * An *open* bundle (`"open": true`) names uploads still arriving: its ingest starts
//!   at once and follows them; `POST /api/v1/bundles/{id}/seal` closes it with the
//!   client's digests once every byte is in (the checks of creation, run then).
//!
//! Whole-file SHA-256: the running hasher of each upload is kept in memory beside its
//! offset; when the last chunk arrives and the cached state matches the stored offset,
//! it is finalised at no cost; otherwise (server restart, another instance took earlier
//! chunks) the parts are read back once from the blob store and hashed. The digest is
//! checked against a declared one and recorded with the upload's completion, so every
//! complete upload carries the server's own digest: bundle creation compares the
//! client's with it, and the ingest takes it instead of hashing the file again.

use std::collections::{BTreeMap, HashMap};
use std::sync::{LazyLock, Mutex};

use axum::Json;
use axum::body::{Body, Bytes};
use axum::extract::{Path, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use base64::Engine;
use base64::engine::general_purpose::STANDARD as B64;
use chrono::{DateTime, Duration as ChronoDuration, Utc};
use db::trips::{self, AppendOutcome, BundleClaim, BundlePart, NewUpload, UploadPart};
use futures_util::StreamExt;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use sha2::{Digest, Sha256};
use utoipa::ToSchema;
use uuid::Uuid;

use crate::error::problem_response;
use crate::{ApiError, AppState, Problem, ProblemItem};

/// tus protocol version spoken.
pub const TUS_VERSION: &str = "1.0.0";
/// Largest upload accepted, bytes (a bundle's segments are at most 4 GiB each; a tar
/// of a long run can be larger).
pub const MAX_UPLOAD_BYTES: u64 = 64 << 30;
/// An incomplete upload expires this long after its creation.
pub const UPLOAD_LIFETIME_H: i64 = 72;

const ROLES: [&str; 5] = ["trip", "position", "defects", "wav", "tar"];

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
        };
        let mut r = problem_response(status, slug, Some(this.to_string()), vec![]);
        if status == StatusCode::PRECONDITION_FAILED {
            r.headers_mut()
                .insert("tus-version", HeaderValue::from_static(TUS_VERSION));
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

fn check_version(h: &HeaderMap) -> Result<(), UploadError> {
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
        if key.is_empty() || !key.is_ascii() || key.contains(' ') {
            return Err(format!("invalid key {key:?}"));
        }
        let value = match it.next() {
            None => String::new(),
            Some(v) => {
                let bytes = B64
                    .decode(v.trim())
                    .map_err(|_| format!("value of {key:?} is not base64"))?;
                String::from_utf8(bytes).map_err(|_| format!("value of {key:?} is not UTF-8"))?
            }
        };
        if out.insert(key.to_owned(), value).is_some() {
            return Err(format!("duplicate key {key:?}"));
        }
    }
    Ok(out)
}

/// The role a file name implies, if it is a bundle file at all.
pub fn role_of(filename: &str) -> Option<&'static str> {
    match filename {
        bundle::TRIP_FILE => Some("trip"),
        bundle::POSITION_FILE => Some("position"),
        bundle::DEFECTS_FILE => Some("defects"),
        f if f.starts_with("aba") && f.ends_with(".wav") => Some("wav"),
        f if f.ends_with(".tar") => Some("tar"),
        _ => None,
    }
}

/// Running whole-file hashers: upload → (offset hashed up to, state).
static HASHERS: LazyLock<Mutex<HashMap<Uuid, (i64, Sha256)>>> =
    LazyLock::new(|| Mutex::new(HashMap::new()));

fn take_hasher(id: Uuid, offset: i64) -> Option<Sha256> {
    let mut m = HASHERS.lock().ok()?;
    match m.remove(&id) {
        Some((o, h)) if o == offset => Some(h),
        _ => None,
    }
}

fn put_hasher(id: Uuid, offset: i64, h: Sha256) {
    if let Ok(mut m) = HASHERS.lock() {
        m.insert(id, (offset, h));
    }
}

fn drop_hasher(id: Uuid) {
    if let Ok(mut m) = HASHERS.lock() {
        m.remove(&id);
    }
}

/// A SHA-256 advanced on a blocking thread: the PATCH loop hands it each body frame
/// (a reference-counted `Bytes`, no copy), so hashing overlaps receiving and writing.
struct BackgroundHash {
    tx: tokio::sync::mpsc::Sender<Bytes>,
    task: tokio::task::JoinHandle<Sha256>,
}

impl BackgroundHash {
    fn start(mut h: Sha256) -> Self {
        let (tx, mut rx) = tokio::sync::mpsc::channel::<Bytes>(64);
        let task = tokio::task::spawn_blocking(move || {
            while let Some(b) = rx.blocking_recv() {
                h.update(&b);
            }
            h
        });
        Self { tx, task }
    }

    async fn update(&self, b: Bytes) {
        // The receiver lives until `finish`; a failed send shows there as a failed join.
        let _ = self.tx.send(b).await;
    }

    /// The state after every frame sent; `None` if the hashing thread failed.
    async fn finish(self) -> Option<Sha256> {
        drop(self.tx);
        self.task.await.ok()
    }
}

fn parse_upload_id(raw: &str) -> Result<Uuid, UploadError> {
    Uuid::parse_str(raw).map_err(|_| bad("path.id", "not an upload id (UUID)"))
}

async fn load(state: &AppState, id: Uuid) -> Result<trips::UploadRecord, UploadError> {
    let u = trips::get_upload(&state.pool, id)
        .await?
        .ok_or_else(|| UploadError::Api(ApiError::not_found(format!("upload {id}"))))?;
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

/// Creates an upload (tus creation).
#[utoipa::path(post, path = "/api/v1/uploads", responses(
    (status = 201, description = "created; Location names the upload"),
    (status = 412, body = Problem, content_type = "application/problem+json"),
    (status = 413, body = Problem, content_type = "application/problem+json"),
    (status = 422, body = Problem, content_type = "application/problem+json"),
))]
pub async fn create(
    State(state): State<AppState>,
    headers: HeaderMap,
) -> Result<Response, UploadError> {
    check_version(&headers)?;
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
        None => {
            errors.push((
                "header.Upload-Length",
                "required (Upload-Defer-Length is not supported)".to_owned(),
            ));
            None
        }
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
    let role = meta
        .get("role")
        .cloned()
        .or_else(|| role_of(&filename).map(str::to_owned))
        .unwrap_or_default();
    if !ROLES.contains(&role.as_str()) {
        errors.push((
            "metadata.role",
            format!("must be one of {} (got {role:?})", ROLES.join(", ")),
        ));
    } else if !filename.is_empty() && role_of(&filename) != Some(role.as_str()) {
        errors.push((
            "metadata.role",
            format!("role {role:?} does not fit file name {filename:?}"),
        ));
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
    let id = Uuid::new_v4();
    let metadata = serde_json::to_value(&meta).unwrap_or(Value::Null);
    let rec = trips::create_upload(
        &state.pool,
        &NewUpload {
            id,
            length: i64::try_from(length).unwrap_or(i64::MAX),
            filename,
            role,
            sha256,
            metadata,
            expires_at: Utc::now() + ChronoDuration::hours(UPLOAD_LIFETIME_H),
        },
    )
    .await?;
    put_hasher(id, 0, Sha256::new());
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
#[utoipa::path(head, path = "/api/v1/uploads/{id}", params(("id" = String, Path)), responses(
    (status = 200, description = "Upload-Offset and Upload-Length in headers"),
    (status = 404), (status = 410)))]
pub async fn head(
    State(state): State<AppState>,
    Path(raw): Path<String>,
    headers: HeaderMap,
) -> Result<Response, UploadError> {
    check_version(&headers)?;
    let u = load(&state, parse_upload_id(&raw)?).await?;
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

fn part_key(id: Uuid, offset: i64) -> String {
    format!("uploads/{id}/{offset:020}")
}

/// Appends a chunk (tus core + checksum).
#[utoipa::path(patch, path = "/api/v1/uploads/{id}", params(("id" = String, Path)), request_body(content = Vec<u8>, content_type = "application/offset+octet-stream"), responses(
    (status = 204, description = "appended; new Upload-Offset in headers"),
    (status = 409, body = Problem, content_type = "application/problem+json"),
    (status = 460, body = Problem, content_type = "application/problem+json"),
))]
pub async fn patch(
    State(state): State<AppState>,
    Path(raw): Path<String>,
    headers: HeaderMap,
    body: Body,
) -> Result<Response, UploadError> {
    check_version(&headers)?;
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
    let u = load(&state, id).await?;
    if let Some(bundle_id) = u.bundle_id {
        locked_unless_open(&state, id, bundle_id).await?;
    }
    if offset != u.offset {
        return Err(UploadError::Offset(format!(
            "Upload-Offset {offset} does not match the upload's offset {}",
            u.offset
        )));
    }
    let room = u.length - u.offset;
    let key = part_key(id, offset);
    // The hashes run on their own threads beside the receive loop and the blob writes:
    // the whole file's always, the chunk's only when the client sent one to check.
    let whole = take_hasher(id, offset).map(BackgroundHash::start);
    let part_hash = checksum
        .is_some()
        .then(|| BackgroundHash::start(Sha256::new()));
    let mut writer = state.blobs.writer(&key).await?;
    let mut received: i64 = 0;
    let mut stream = body.into_data_stream();
    let mut interrupted = false;
    while let Some(chunk) = stream.next().await {
        let Ok(chunk) = chunk else {
            interrupted = true;
            break;
        };
        received += chunk.len() as i64;
        if received > room {
            let _ = writer.abort().await;
            // The whole-file state has taken bytes that are not kept: recomputed later.
            drop_hasher(id);
            return Err(UploadError::TooLarge(format!(
                "body exceeds the {room} bytes left of Upload-Length"
            )));
        }
        if let Some(h) = &part_hash {
            h.update(chunk.clone()).await;
        }
        if let Some(h) = &whole {
            h.update(chunk.clone()).await;
        }
        writer.write(&chunk).await?;
    }
    let digest: Option<[u8; 32]> = match part_hash {
        None => None,
        Some(h) => match h.finish().await {
            Some(h) => Some(h.finalize().into()),
            None => {
                let _ = writer.abort().await;
                return Err(UploadError::Api(ApiError::Unavailable(
                    "hashing the chunk failed".into(),
                )));
            }
        },
    };
    let whole = match whole {
        Some(h) => h.finish().await,
        None => None,
    };
    let keep = received > 0 && !(interrupted && checksum.is_some());
    if let (Some(expected), Some(digest)) = (&checksum, &digest)
        && !interrupted
        && expected.as_slice() != digest
    {
        let _ = writer.abort().await;
        drop_hasher(id);
        return Err(UploadError::Checksum(format!(
            "chunk SHA-256 {} does not match Upload-Checksum",
            hex::encode(digest)
        )));
    }
    if !keep {
        let _ = writer.abort().await;
        drop_hasher(id);
        if interrupted {
            return Err(bad("body", "interrupted before any byte was stored"));
        }
        return Ok(patched(u.offset, u.expires_at));
    }
    writer.finish().await?;
    let part = UploadPart {
        offset,
        length: received,
        blob_key: key.clone(),
        sha256: digest.map(hex::encode),
    };
    let completes = offset + received == u.length;
    let (file_sha256, running) = if completes {
        match whole_digest(&state, &u, whole, &part).await {
            Ok(d) => (Some(d), None),
            Err(e) => {
                state.blobs.delete(&key).await?;
                return Err(e);
            }
        }
    } else {
        (None, whole)
    };
    let new_offset =
        match trips::append_part(&state.pool, id, &part, file_sha256.as_deref()).await? {
            AppendOutcome::Appended { offset } => offset,
            AppendOutcome::Conflict => {
                state.blobs.delete(&key).await?;
                drop_hasher(id);
                // The bundle may have been sealed or decided during the PATCH.
                if let Some(bundle_id) = u.bundle_id {
                    locked_unless_open(&state, id, bundle_id).await?;
                }
                return Err(UploadError::Offset(format!(
                    "upload {id} changed during this PATCH (concurrent request)"
                )));
            }
        };
    if let Some(h) = running {
        put_hasher(id, new_offset, h);
    }
    Ok(patched(new_offset, u.expires_at))
}

/// 423 unless the upload's bundle is open: a sealed or decided bundle's uploads take
/// no more bytes.
async fn locked_unless_open(state: &AppState, id: Uuid, bundle_id: i64) -> Result<(), UploadError> {
    let open = trips::get_bundle(&state.pool, bundle_id)
        .await?
        .is_some_and(|b| b.is_open() && !b.state.is_final());
    if open {
        Ok(())
    } else {
        Err(UploadError::Locked(format!(
            "upload {id} belongs to bundle {bundle_id}, which is sealed or decided"
        )))
    }
}

fn patched(offset: i64, expires: DateTime<Utc>) -> Response {
    let mut r = StatusCode::NO_CONTENT.into_response();
    r.headers_mut().insert("upload-offset", num(offset));
    r.headers_mut().insert("upload-expires", http_date(expires));
    with_tus(r)
}

/// The SHA-256 of the whole file, whose last part `last` is stored but not yet
/// recorded: from the running hasher, or (after a server restart lost it) re-read
/// from the stored parts. Checked against the client's declared digest; on a mismatch
/// the data is dropped and the offset set back to 0.
async fn whole_digest(
    state: &AppState,
    u: &trips::UploadRecord,
    cached: Option<Sha256>,
    last: &UploadPart,
) -> Result<String, UploadError> {
    let digest: [u8; 32] = match cached {
        Some(h) => h.finalize().into(),
        None => {
            let mut h = Sha256::new();
            let mut parts = trips::upload_parts(&state.pool, u.id).await?;
            parts.push(last.clone());
            for p in parts {
                let mut at = 0u64;
                let len = u64::try_from(p.length).unwrap_or(0);
                while at < len {
                    let end = (at + (8 << 20)).min(len);
                    h.update(state.blobs.get_range_uncached(&p.blob_key, at..end).await?);
                    at = end;
                }
            }
            h.finalize().into()
        }
    };
    let got = hex::encode(digest);
    if let Some(expected) = &u.sha256
        && &got != expected
        && let Some(bundle_id) = u.bundle_id
    {
        // A bundled upload is never reset (its ingest may be following it): the file
        // cannot be completed, so its open bundle is rejected.
        let issue = bundle::Issue::new(
            u.filename.as_str(),
            bundle::Location::File,
            bundle::Reason::DigestMismatch {
                received: got.clone(),
                claimed: expected.clone(),
            },
        );
        reject_open_bundle(state, bundle_id, &[issue]).await?;
        return Err(UploadError::Checksum(format!(
            "file SHA-256 {got} does not match metadata sha256 {expected}; bundle {bundle_id} was rejected"
        )));
    }
    if let Some(expected) = &u.sha256
        && &got != expected
    {
        for k in trips::reset_upload(&state.pool, u.id).await? {
            state.blobs.delete(&k).await?;
        }
        put_hasher(u.id, 0, Sha256::new());
        return Err(UploadError::Checksum(format!(
            "file SHA-256 {got} does not match metadata sha256 {expected}; the upload was reset to offset 0"
        )));
    }
    Ok(got)
}

/// Terminates an upload (tus termination).
#[utoipa::path(delete, path = "/api/v1/uploads/{id}", params(("id" = String, Path)), responses(
    (status = 204, description = "deleted"), (status = 404), (status = 423)))]
pub async fn delete(
    State(state): State<AppState>,
    Path(raw): Path<String>,
    headers: HeaderMap,
) -> Result<Response, UploadError> {
    check_version(&headers)?;
    let id = parse_upload_id(&raw)?;
    let u = trips::get_upload(&state.pool, id)
        .await?
        .ok_or_else(|| UploadError::Api(ApiError::not_found(format!("upload {id}"))))?;
    if u.bundle_id.is_some() {
        return Err(UploadError::Locked(format!(
            "upload {id} belongs to a bundle"
        )));
    }
    match trips::delete_upload(&state.pool, id).await? {
        None => {
            return Err(UploadError::Api(ApiError::not_found(format!(
                "upload {id}"
            ))));
        }
        Some(keys) => {
            for k in keys {
                state.blobs.delete(&k).await?;
            }
        }
    }
    drop_hasher(id);
    Ok(with_tus(StatusCode::NO_CONTENT.into_response()))
}

/// Deletes a few expired uploads (tus expiration); run on creation so no extra
/// process is needed.
async fn sweep_expired(state: &AppState) {
    match trips::expired_open_bundles(&state.pool, 16).await {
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
    match trips::take_expired_uploads(&state.pool, 16).await {
        Ok(keys) => {
            for k in keys {
                if let Err(e) = state.blobs.delete(&k).await {
                    tracing::warn!(key = %k, error = %e, "deleting an expired upload part");
                }
            }
        }
        Err(e) => tracing::warn!(error = %e, "sweeping expired uploads"),
    }
}

/// `POST /api/v1/bundles` body.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewBundle {
    /// Upload ids of the bundle's files (trip.json, position.csv, defects.csv,
    /// aba*.wav), or of one `.tar` of the bundle folder.
    pub uploads: Vec<String>,
    /// The client's whole-file SHA-256 (hex) of any of these uploads, by upload id,
    /// for a client that hashed while sending instead of declaring the digest at
    /// creation: each must equal the digest the server computed over the stored bytes.
    /// In an open bundle, only of uploads already complete; the rest go with the seal.
    #[serde(default)]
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
    pub sha256: BTreeMap<String, String>,
}

/// A bundle as clients see it.
#[derive(Debug, Serialize, ToSchema)]
pub struct BundleView {
    pub id: i64,
    /// queued, validating, accepted, duplicate or rejected.
    pub state: String,
    /// Not sealed yet: its uploads still take bytes (an open bundle).
    pub open: bool,
    pub job_id: Option<i64>,
    /// The trip created (accepted) or the existing one (duplicate).
    pub trip_id: Option<i64>,
    /// Content digest (bundle crate docs), once validated.
    pub digest: Option<String>,
    #[schema(value_type = Object)]
    pub progress: Option<Value>,
    /// When rejected: problem+json with every error.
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

fn bundle_state_name(s: trips::BundleState) -> &'static str {
    match s {
        trips::BundleState::Queued => "queued",
        trips::BundleState::Validating => "validating",
        trips::BundleState::Accepted => "accepted",
        trips::BundleState::Duplicate => "duplicate",
        trips::BundleState::Rejected => "rejected",
    }
}

async fn view(state: &AppState, b: trips::BundleRecord) -> Result<BundleView, ApiError> {
    let progress = match b.job_id {
        Some(j) if !b.state.is_final() => db::queue::get(&state.pool, j)
            .await?
            .and_then(|j| j.progress),
        _ => None,
    };
    let problem = (b.state == trips::BundleState::Rejected).then(|| {
        let items: Vec<ProblemItem> = b
            .errors
            .as_array()
            .map(|a| a.iter().map(issue_item).collect())
            .unwrap_or_default();
        Problem {
            kind: "https://squatwatch.invalid/problems/bundle-rejected".into(),
            title: "Unprocessable Entity".into(),
            status: 422,
            detail: Some(format!(
                "bundle {} rejected with {} error(s)",
                b.id,
                items.len()
            )),
            errors: items,
        }
    });
    Ok(BundleView {
        id: b.id,
        state: bundle_state_name(b.state).into(),
        open: b.is_open(),
        job_id: b.job_id,
        trip_id: b.trip_id,
        digest: b.digest,
        progress,
        problem,
        issues: if b.state == trips::BundleState::Rejected {
            b.errors
        } else {
            Value::Array(vec![])
        },
        created_at: b.created_at,
        finished_at: b.finished_at,
    })
}

/// The content digest of a bundle of separate files (the `bundle` crate's definition:
/// SHA-256 over `name ‖ 0x00 ‖ SHA-256(content)` in name order), from the uploads'
/// whole-file SHA-256s — verified against the bytes when each upload completed. `None`
/// for a `.tar` (its members' hashes are known only after reading it) or when an
/// upload came without a SHA-256. Only a valid bundle's digest can match a trip, so a
/// match means the same files as that trip.
fn early_digest(parts: &[BundlePart], shas: &[Option<String>]) -> Option<String> {
    let mut files: Vec<(&str, [u8; 32])> = Vec::with_capacity(parts.len());
    for (p, sha) in parts.iter().zip(shas) {
        if p.role == "tar" {
            return None;
        }
        let raw: [u8; 32] = hex::decode(sha.as_deref()?).ok()?.try_into().ok()?;
        files.push((p.filename.as_str(), raw));
    }
    files.sort_by(|a, b| a.0.cmp(b.0));
    let mut d = Sha256::new();
    for (name, h) in files {
        d.update(name.as_bytes());
        d.update([0u8]);
        d.update(h);
    }
    Some(hex::encode(d.finalize()))
}

/// Creates a bundle from complete uploads and queues its validation; a bundle whose
/// files (by their SHA-256s) are those of an existing trip is answered at once as a
/// duplicate of it (state `duplicate`, `trip_id`), without an ingest.
#[utoipa::path(post, path = "/api/v1/bundles", request_body = NewBundle, responses(
    (status = 202, body = BundleView),
    (status = 409, body = Problem, content_type = "application/problem+json"),
    (status = 422, body = Problem, content_type = "application/problem+json"),
))]
pub async fn create_bundle(
    State(state): State<AppState>,
    body: axum::extract::Json<Value>,
) -> Result<Response, ApiError> {
    let req: NewBundle = parse_body(body.0)?;
    let mut errors = Vec::new();
    let mut parts = Vec::new();
    let mut shas = Vec::new();
    for (i, raw) in req.uploads.iter().enumerate() {
        let loc = format!("uploads[{i}]");
        let Ok(id) = Uuid::parse_str(raw) else {
            errors.push(ProblemItem {
                location: loc,
                reason: "not an upload id (UUID)".into(),
            });
            continue;
        };
        match trips::get_upload(&state.pool, id).await? {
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
                shas.push(u.sha256.clone());
                parts.push(BundlePart {
                    upload_id: u.id,
                    filename: u.filename,
                    role: u.role,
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
    let tars = parts.iter().filter(|p| p.role == "tar").count();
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
    let mut seen = std::collections::HashSet::new();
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
    let bundle_id = match trips::create_bundle(&mut tx, &parts, req.open).await? {
        BundleClaim::Created { bundle_id } => bundle_id,
        BundleClaim::Unavailable { upload_ids } => {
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
    let known = match early_digest(&parts, &shas) {
        Some(d) => trips::trip_by_digest(&mut *tx, &d).await?.map(|t| (d, t)),
        None => None,
    };
    if let Some((digest, trip_id)) = known {
        finish_duplicate(&mut tx, bundle_id, &digest, trip_id).await?;
    } else {
        // An open bundle's ingest starts now and follows its uploads.
        trips::enqueue_ingest(&mut tx, bundle_id, format!("ingest:{bundle_id}")).await?;
    }
    tx.commit().await.map_err(db::DbError::from)?;
    let mut r = accepted_view(&state, bundle_id).await?;
    if let Ok(l) = HeaderValue::from_str(&format!("/api/v1/bundles/{bundle_id}")) {
        r.headers_mut().insert(header::LOCATION, l);
    }
    Ok(r)
}

/// 202 with the bundle as it now stands.
async fn accepted_view(state: &AppState, bundle_id: i64) -> Result<Response, ApiError> {
    let b = trips::get_bundle(&state.pool, bundle_id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("bundle {bundle_id}")))?;
    Ok((StatusCode::ACCEPTED, Json(view(state, b).await?)).into_response())
}

/// The client's claimed SHA-256 of a complete upload, lowercased, when it is not the
/// digest the server computed over the stored bytes.
fn differing_claim(u: &trips::UploadRecord, claimed: &str) -> Option<String> {
    let claimed = claimed.to_ascii_lowercase();
    (u.sha256.as_deref() != Some(claimed.as_str())).then_some(claimed)
}

/// Queues the deletion of the bundle's uploads, as after any verdict.
async fn enqueue_cleanup(tx: &mut db::PgConnection, bundle_id: i64) -> Result<(), db::DbError> {
    let cleanup = db::queue::NewJob::new(
        "ingest_cleanup",
        serde_json::json!({ "bundle_id": bundle_id }),
    )
    .unique_key(format!("ingest_cleanup:{bundle_id}"));
    db::queue::enqueue(tx, &cleanup).await?;
    Ok(())
}

/// The same files as an accepted trip: decided without an ingest.
async fn finish_duplicate(
    tx: &mut db::PgConnection,
    bundle_id: i64,
    digest: &str,
    trip_id: i64,
) -> Result<(), db::DbError> {
    trips::finish_bundle(
        tx,
        bundle_id,
        trips::BundleState::Duplicate,
        Some(digest),
        Some(trip_id),
        &serde_json::json!([]),
    )
    .await?;
    enqueue_cleanup(tx, bundle_id).await
}

/// Rejects a bundle (its row locked) with these findings, in the caller's transaction.
async fn reject_locked(
    tx: &mut db::PgConnection,
    bundle_id: i64,
    issues: &[bundle::Issue],
) -> Result<(), db::DbError> {
    let errors =
        serde_json::to_value(issues).map_err(|e| db::DbError::Invalid(format!("issues: {e}")))?;
    trips::finish_bundle(
        tx,
        bundle_id,
        trips::BundleState::Rejected,
        None,
        None,
        &errors,
    )
    .await?;
    enqueue_cleanup(tx, bundle_id).await
}

/// Rejects an open bundle that can no longer be sealed as sent. The ingest that
/// follows it is asked to stop; the cleanup job deletes the uploads. No-op (`false`)
/// when the bundle was sealed or decided meanwhile.
async fn reject_open_bundle(
    state: &AppState,
    bundle_id: i64,
    issues: &[bundle::Issue],
) -> Result<bool, ApiError> {
    let mut tx = state.pool.begin().await.map_err(db::DbError::from)?;
    let Some(b) = trips::lock_bundle(&mut tx, bundle_id).await? else {
        return Ok(false);
    };
    if !b.is_open() || b.state.is_final() {
        return Ok(false);
    }
    reject_locked(&mut tx, bundle_id, issues).await?;
    tx.commit().await.map_err(db::DbError::from)?;
    stop_ingest(state, b.job_id).await;
    Ok(true)
}

/// Asks a bundle's running ingest to stop (the bundle was decided without it). Best
/// effort: the job also stops when it next looks at the bundle.
async fn stop_ingest(state: &AppState, job_id: Option<i64>) {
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
#[utoipa::path(post, path = "/api/v1/bundles/{id}/seal", params(("id" = i64, Path)), request_body = SealBundle, responses(
    (status = 202, body = BundleView),
    (status = 404, body = Problem, content_type = "application/problem+json"),
    (status = 409, body = Problem, content_type = "application/problem+json", description = "an upload is not complete: the bundle stays open"),
    (status = 422, body = Problem, content_type = "application/problem+json", description = "a bad body, or a digest that differs from the stored bytes' (the bundle is rejected)"),
))]
pub async fn seal_bundle(
    State(state): State<AppState>,
    Path(raw): Path<String>,
    body: axum::extract::Json<Value>,
) -> Result<Response, ApiError> {
    let id = parse_bundle_id(&raw)?;
    let req: SealBundle = parse_body(body.0)?;
    let mut tx = state.pool.begin().await.map_err(db::DbError::from)?;
    let b = trips::lock_bundle(&mut tx, id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("bundle {id}")))?;
    if !b.is_open() || b.state.is_final() {
        drop(tx);
        return accepted_view(&state, id).await;
    }
    let parts = b.part_list()?;
    let unknown: Vec<ProblemItem> = req
        .sha256
        .keys()
        .filter(|k| !parts.iter().any(|p| p.upload_id.to_string() == **k))
        .map(|k| ProblemItem {
            location: format!("sha256.{k}"),
            reason: "not one of the bundle's uploads".into(),
        })
        .collect();
    if !unknown.is_empty() {
        return Err(ApiError::BadRequest {
            detail: format!("{} digest(s) for uploads not in bundle {id}", unknown.len()),
            errors: unknown,
        });
    }
    let (mut incomplete, mut mismatches, mut shas) = (Vec::new(), Vec::new(), Vec::new());
    for p in &parts {
        // Bound uploads are not swept, so each row is there.
        let u = trips::get_upload(&mut *tx, p.upload_id)
            .await?
            .ok_or_else(|| ApiError::not_found(format!("upload {}", p.upload_id)))?;
        if u.completed_at.is_none() {
            incomplete.push(format!(
                "{} ({} of {} bytes)",
                u.filename, u.offset, u.length
            ));
            continue;
        }
        if let Some(claimed) = req.sha256.get(&p.upload_id.to_string())
            && let Some(claimed) = differing_claim(&u, claimed)
        {
            mismatches.push(bundle::Issue::new(
                u.filename.as_str(),
                bundle::Location::File,
                bundle::Reason::DigestMismatch {
                    received: u.sha256.clone().unwrap_or_default(),
                    claimed,
                },
            ));
        }
        shas.push(u.sha256);
    }
    if !incomplete.is_empty() {
        return Err(ApiError::Conflict(format!(
            "bundle {id} stays open: not every upload is complete: {}",
            incomplete.join(", ")
        )));
    }
    if !mismatches.is_empty() {
        reject_locked(&mut tx, id, &mismatches).await?;
        tx.commit().await.map_err(db::DbError::from)?;
        stop_ingest(&state, b.job_id).await;
        let items = mismatches
            .iter()
            .filter_map(|i| serde_json::to_value(i).ok())
            .map(|v| issue_item(&v))
            .collect();
        return Ok(problem_response(
            StatusCode::UNPROCESSABLE_ENTITY,
            "bundle-rejected",
            Some(format!(
                "bundle {id} rejected with {} error(s)",
                mismatches.len()
            )),
            items,
        ));
    }
    trips::seal_bundle(&mut tx, id).await?;
    let known = match early_digest(&parts, &shas) {
        Some(d) => trips::trip_by_digest(&mut *tx, &d).await?.map(|t| (d, t)),
        None => None,
    };
    if let Some((digest, trip_id)) = &known {
        finish_duplicate(&mut tx, id, digest, *trip_id).await?;
    } else if b.job_id.is_none() {
        // The ingest that followed the uploads stopped (they stalled): a fresh one
        // reads them whole.
        trips::enqueue_ingest(&mut tx, id, format!("ingest:{id}:sealed")).await?;
    }
    tx.commit().await.map_err(db::DbError::from)?;
    if known.is_some() {
        stop_ingest(&state, b.job_id).await;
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

fn parse_bundle_id(raw: &str) -> Result<i64, ApiError> {
    raw.parse::<i64>()
        .ok()
        .filter(|i| *i > 0)
        .ok_or_else(|| ApiError::BadRequest {
            detail: format!("bundle id {raw:?} is not a positive integer"),
            errors: vec![ProblemItem {
                location: "path.id".into(),
                reason: "not a positive integer".into(),
            }],
        })
}

/// A bundle's state, progress, trip id or rejection (problem+json).
#[utoipa::path(get, path = "/api/v1/bundles/{id}", params(("id" = i64, Path)), responses(
    (status = 200, body = BundleView),
    (status = 404, body = Problem, content_type = "application/problem+json"),
))]
pub async fn get_bundle(
    State(state): State<AppState>,
    Path(raw): Path<String>,
) -> Result<Json<BundleView>, ApiError> {
    let id = parse_bundle_id(&raw)?;
    let b = trips::get_bundle(&state.pool, id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("bundle {id}")))?;
    Ok(Json(view(&state, b).await?))
}
