//! The body of a tus PATCH (`super::patch` checked its headers and took the claim):
//! streamed to the attempt's own blob with the whole file's and the chunk's hashes
//! beside it, the idle, rate and lease limits kept, then recorded as the upload's next
//! part, or deleted; at the last byte the whole file's SHA-256 is settled.

use std::time::Instant;

use axum::body::Body;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use chrono::{DateTime, Utc};
use db::bundles;
use db::uploads::{self, AppendOutcome, UploadPart, UploadRecord};
use futures_util::StreamExt;
use sha2::{Digest, Sha256};
use uuid::Uuid;

use super::{
    BODY_IDLE, PATCH_LEASE, UploadError, bad, http_date, locked_unless_open, num,
    reject_open_bundle, with_tus,
};
use crate::upload_hash::{BatchedHash, drop_hasher, put_hasher, take_hasher};
use crate::{ApiError, AppState};

/// Ends a PATCH's claim when the PATCH ends, however it ends (a recorded part ended it
/// already; then this changes nothing).
pub(super) struct ClaimGuard {
    pub(super) pool: db::PgPool,
    pub(super) id: Uuid,
    pub(super) attempt: Uuid,
    pub(super) armed: bool,
}

impl ClaimGuard {
    pub(super) async fn release(mut self) {
        self.armed = false;
        release_claim(&self.pool, self.id, self.attempt).await;
    }
}

impl Drop for ClaimGuard {
    fn drop(&mut self) {
        if self.armed
            && let Ok(rt) = tokio::runtime::Handle::try_current()
        {
            let (pool, id, attempt) = (self.pool.clone(), self.id, self.attempt);
            rt.spawn(async move { release_claim(&pool, id, attempt).await });
        }
    }
}

async fn release_claim(pool: &db::PgPool, id: Uuid, attempt: Uuid) {
    if let Err(e) = uploads::release_patch(pool, id, attempt).await {
        tracing::warn!(upload = %id, error = %e, "releasing a PATCH claim (it lapses)");
    }
}

/// One PATCH holding its upload's claim.
pub(super) struct Chunk {
    pub(super) upload: UploadRecord,
    /// The claim's token, also in the part's blob key.
    pub(super) attempt: Uuid,
    /// The chunk's SHA-256 the client sent (`Upload-Checksum`).
    pub(super) checksum: Option<Vec<u8>>,
}

/// Streams the body to the attempt's blob and records it as the upload's next part.
pub(super) async fn receive(
    state: &AppState,
    c: &Chunk,
    body: Body,
) -> Result<Response, UploadError> {
    let (u, id) = (&c.upload, c.upload.id);
    let offset = u.offset;
    let room = u.length - u.offset;
    let key = uploads::part_key(id, offset, c.attempt);
    // The hashes run on their own threads beside the receive loop and the blob writes:
    // the whole file's always, the chunk's only when the client sent one to check.
    let mut whole = take_hasher(id, offset).map(BatchedHash::new);
    let mut part_hash = c
        .checksum
        .is_some()
        .then(|| BatchedHash::new(Sha256::new()));
    let mut writer = state.blobs.writer(&key).await?;
    let mut received: i64 = 0;
    let mut stream = body.into_data_stream();
    let mut interrupted = false;
    let mut renewed = Instant::now();
    let started = Instant::now();
    let limits = &state.limits;
    loop {
        let chunk = match tokio::time::timeout(BODY_IDLE, stream.next()).await {
            Ok(Some(Ok(chunk))) => chunk,
            Ok(None) => break,
            // The connection broke, or went quiet for BODY_IDLE.
            Ok(Some(Err(_))) | Err(_) => {
                interrupted = true;
                break;
            }
        };
        received += chunk.len() as i64;
        // Too slow on average: cut like a broken connection, the bytes so far kept.
        let elapsed = started.elapsed();
        if elapsed > limits.patch_rate_grace
            && (received as f64) < limits.min_patch_rate_bytes_per_s as f64 * elapsed.as_secs_f64()
        {
            interrupted = true;
            tracing::info!(upload = %id, received, ?elapsed, "PATCH body below the minimum rate: cut");
        }
        if received > room {
            let _ = writer.abort().await;
            // The whole-file state has taken bytes that are not kept: recomputed later.
            drop_hasher(id);
            return Err(UploadError::TooLarge(format!(
                "body exceeds the {room} bytes left of Upload-Length"
            )));
        }
        if let Some(h) = &mut part_hash
            && h.update(chunk.clone()).await.is_err()
        {
            let _ = writer.abort().await;
            return Err(hashing_failed(id));
        }
        if let Some(h) = &mut whole
            && h.update(chunk.clone()).await.is_err()
        {
            // Recomputed from the stored parts at completion.
            drop_hasher(id);
            whole = None;
        }
        writer.write(&chunk).await?;
        if interrupted {
            break;
        }
        if renewed.elapsed() >= PATCH_LEASE / 3 {
            renewed = Instant::now();
            if !uploads::renew_patch(&state.pool, id, c.attempt, PATCH_LEASE).await? {
                let _ = writer.abort().await;
                drop_hasher(id);
                return Err(UploadError::Offset(format!(
                    "upload {id}: this PATCH lost its claim (it was held up for longer \
                     than {PATCH_LEASE:?}): ask HEAD for the offset and resume from it"
                )));
            }
        }
    }
    let digest: Option<[u8; 32]> = match part_hash {
        None => None,
        Some(h) => match h.finish().await {
            Ok(h) => Some(h.finalize().into()),
            Err(_) => {
                let _ = writer.abort().await;
                return Err(hashing_failed(id));
            }
        },
    };
    let whole = match whole {
        Some(h) => h.finish().await.ok(),
        None => None,
    };
    let keep = received > 0 && !(interrupted && c.checksum.is_some());
    if let (Some(expected), Some(digest)) = (&c.checksum, &digest)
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
    let completes = offset + received == u.length;
    if keep
        && !interrupted
        && !completes
        && u64::try_from(received).is_ok_and(|n| n < state.limits.min_patch_bytes)
    {
        let _ = writer.abort().await;
        drop_hasher(id);
        return Err(too_small(state.limits.min_patch_bytes, room));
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
    let (file_sha256, running) = if completes {
        match whole_digest(state, c, whole, &part).await {
            Ok(d) => (Some(d), None),
            Err(e) => {
                state.blobs.delete(&key).await?;
                return Err(e);
            }
        }
    } else {
        (None, whole)
    };
    let appended =
        uploads::append_part(&state.pool, id, c.attempt, &part, file_sha256.as_deref()).await;
    let new_offset = match appended {
        Ok(AppendOutcome::Appended { offset }) => offset,
        Ok(AppendOutcome::Conflict) => {
            state.blobs.delete(&key).await?;
            drop_hasher(id);
            // The bundle may have been sealed or decided during the PATCH.
            if let Some(bundle_id) = u.bundle_id {
                locked_unless_open(state, id, bundle_id).await?;
            }
            return Err(UploadError::Offset(format!(
                "upload {id} changed during this PATCH (it expired, was terminated, or \
                 this PATCH lost its claim): ask HEAD for the offset"
            )));
        }
        Err(e) => {
            // Not recorded: the blob is this attempt's alone, so it goes.
            if let Err(d) = state.blobs.delete(&key).await {
                tracing::warn!(key, error = %d, "deleting an unrecorded part");
            }
            drop_hasher(id);
            return Err(e.into());
        }
    };
    if let Some(h) = running {
        put_hasher(id, new_offset, h);
    }
    Ok(patched(new_offset, u.expires_at))
}

/// A PATCH that is neither the upload's last nor interrupted, and too small.
pub(super) fn too_small(min: u64, left: i64) -> UploadError {
    bad(
        "header.Content-Length",
        format!(
            "a PATCH that does not complete the upload carries at least {min} bytes \
             ({left} are left to send)"
        ),
    )
}

fn hashing_failed(id: Uuid) -> UploadError {
    UploadError::Api(ApiError::Unavailable(format!(
        "chunk hashing: the hashing thread of upload {id} failed"
    )))
}

pub(super) fn patched(offset: i64, expires: DateTime<Utc>) -> Response {
    let mut r = StatusCode::NO_CONTENT.into_response();
    r.headers_mut().insert("upload-offset", num(offset));
    r.headers_mut().insert("upload-expires", http_date(expires));
    with_tus(r)
}

/// The SHA-256 of the whole file, whose last part `last` is stored but not yet
/// recorded: from the running hasher, or (after a server restart lost it) re-read
/// from the stored parts. Checked against the client's declared digest; on a mismatch
/// the data is dropped and the offset set back to 0, or, for an upload of an open
/// bundle (never reset: its ingest may be reading it), the bundle is rejected.
async fn whole_digest(
    state: &AppState,
    c: &Chunk,
    cached: Option<Sha256>,
    last: &UploadPart,
) -> Result<String, UploadError> {
    let u = &c.upload;
    let digest: [u8; 32] = match cached {
        Some(h) => h.finalize().into(),
        None => {
            let mut h = Sha256::new();
            let mut parts = uploads::upload_parts(&state.pool, u.id).await?;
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
    let Some(expected) = u.sha256.as_ref().filter(|e| **e != got) else {
        return Ok(got);
    };
    if let Some(bundle_id) = u.bundle_id {
        let issue = bundles::digest_mismatch(&u.filename, Some(got.clone()), expected.clone());
        reject_open_bundle(state, bundle_id, &[issue]).await?;
        return Err(UploadError::Checksum(format!(
            "file SHA-256 {got} does not match metadata sha256 {expected}; bundle {bundle_id} was rejected"
        )));
    }
    for k in uploads::reset_upload(&state.pool, u.id, c.attempt).await? {
        state.blobs.delete(&k).await?;
    }
    drop_hasher(u.id);
    Err(UploadError::Checksum(format!(
        "file SHA-256 {got} does not match metadata sha256 {expected}; the upload was reset to offset 0"
    )))
}
