//! SHA-256 of uploads as their bytes arrive: the running whole-file hashers kept
//! between PATCHes, and the batched hashing of a PATCH body.

use std::collections::HashMap;
use std::sync::{LazyLock, Mutex};

use axum::body::Bytes;
use sha2::{Digest, Sha256};
use uuid::Uuid;

/// Running whole-file hashers of uploads between PATCHes: upload → (offset hashed up
/// to, state). At most [`MAX_HASHERS`]; a hasher evicted (or lost with the process)
/// costs a re-read of the stored parts when the upload completes, nothing else.
static HASHERS: LazyLock<Mutex<HashMap<Uuid, (i64, Sha256)>>> =
    LazyLock::new(|| Mutex::new(HashMap::new()));

/// Hashers kept in memory at most (about 200 bytes each).
pub(crate) const MAX_HASHERS: usize = 4096;

/// The hasher of `id` at `offset`; a fresh one at offset 0 (none is kept for an upload
/// that has no byte yet).
pub(crate) fn take_hasher(id: Uuid, offset: i64) -> Option<Sha256> {
    let mut m = HASHERS.lock().ok()?;
    match m.remove(&id) {
        Some((o, h)) if o == offset => Some(h),
        _ if offset == 0 => Some(Sha256::new()),
        _ => None,
    }
}

pub(crate) fn put_hasher(id: Uuid, offset: i64, h: Sha256) {
    if let Ok(mut m) = HASHERS.lock() {
        if m.len() >= MAX_HASHERS && !m.contains_key(&id) {
            // Any one: its upload re-reads its parts at completion.
            if let Some(k) = m.keys().next().copied() {
                m.remove(&k);
            }
        }
        m.insert(id, (offset, h));
    }
}

/// How many hashers are kept (for tests).
#[cfg(test)]
pub(crate) fn hashers_kept() -> usize {
    HASHERS.lock().map_or(0, |m| m.len())
}

pub(crate) fn drop_hasher(id: Uuid) {
    if let Ok(mut m) = HASHERS.lock() {
        m.remove(&id);
    }
}

/// Bytes gathered before a batch goes to the blocking pool (~1 ms of SHA-256).
const HASH_BATCH_BYTES: usize = 1 << 20;

/// A SHA-256 advanced on the blocking pool in batches of [`HASH_BATCH_BYTES`], one
/// batch in flight while the next is gathered: hashing overlaps receiving and writing,
/// and a blocking thread is held only while there are bytes to hash, never while a
/// slow client is sending them. Frames are reference-counted `Bytes`: no copy.
pub(crate) struct BatchedHash {
    /// The state when no batch is in flight.
    idle: Option<Sha256>,
    busy: Option<tokio::task::JoinHandle<Sha256>>,
    pending: Vec<Bytes>,
    pending_bytes: usize,
}

/// The hashing thread panicked or was cancelled.
#[derive(Debug)]
pub(crate) struct HashFailed;

impl BatchedHash {
    pub(crate) fn new(h: Sha256) -> Self {
        Self {
            idle: Some(h),
            busy: None,
            pending: Vec::new(),
            pending_bytes: 0,
        }
    }

    /// Takes `b`; waits for the batch in flight when a new one is full.
    pub(crate) async fn update(&mut self, b: Bytes) -> Result<(), HashFailed> {
        self.pending_bytes += b.len();
        self.pending.push(b);
        if self.pending_bytes >= HASH_BATCH_BYTES {
            self.flush().await?;
        }
        Ok(())
    }

    async fn settled(&mut self) -> Result<Sha256, HashFailed> {
        match self.busy.take() {
            Some(task) => task.await.map_err(|_| HashFailed),
            None => self.idle.take().ok_or(HashFailed),
        }
    }

    async fn flush(&mut self) -> Result<(), HashFailed> {
        let mut h = self.settled().await?;
        let batch = std::mem::take(&mut self.pending);
        self.pending_bytes = 0;
        self.busy = Some(tokio::task::spawn_blocking(move || {
            for b in &batch {
                h.update(b);
            }
            h
        }));
        Ok(())
    }

    /// The state after every byte given.
    pub(crate) async fn finish(mut self) -> Result<Sha256, HashFailed> {
        if !self.pending.is_empty() {
            self.flush().await?;
        }
        self.settled().await
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Batched over frames of every size, the digest is the one-shot digest.
    #[tokio::test]
    async fn batched_hashing_equals_one_shot_hashing() {
        let data: Vec<u8> = (0..3_500_000u32)
            .map(|i| (i.wrapping_mul(2_654_435_761) >> 24) as u8)
            .collect();
        for frame in [1usize, 1000, 65_536, HASH_BATCH_BYTES, 3_000_000] {
            let mut h = BatchedHash::new(Sha256::new());
            // One-byte frames over the first 5000 bytes only (a frame is a task hop).
            let n = if frame == 1 { 5000 } else { data.len() };
            for c in data[..n].chunks(frame) {
                h.update(Bytes::copy_from_slice(c)).await.expect("hash");
            }
            let got: [u8; 32] = h.finish().await.expect("hash").finalize().into();
            let want: [u8; 32] = Sha256::digest(&data[..n]).into();
            assert_eq!(got, want, "frames of {frame} bytes");
        }
    }
}
