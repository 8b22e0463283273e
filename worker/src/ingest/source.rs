//! Where an ingest reads a bundle from: the uploads' stored parts, read back range by
//! range from the blob store, and followed as they arrive while the bundle is open.
//!
//! Every error of the store or the database behind a read is a [`SourceFault`]: it says
//! nothing about the bundle, so validation stops and the job retries later instead of
//! rejecting the file as unreadable. A reader that gives up following (no new byte for
//! the stall time, or parts that do not extend those read) or sees its job's cancel
//! flag says so in [`Follow`], and the ingest defers or stops.

use std::collections::BTreeMap;
use std::io::{self, Read, Seek, SeekFrom};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use blob::{BlobStore, ReadAhead};
use bundle::{BundleSource, SourceFault};
use db::uploads::{self, UploadPart, UploadRecord};
use db::{PgPool, bundles};
use tokio::runtime::Handle;
use uuid::Uuid;

use super::pace::Pace;
use crate::JobFailure;

/// The pauses between looks at an upload still arriving: doubling from the first to
/// the second (a 16 MiB part arrives every ~30 ms on loopback).
const FOLLOW_POLL: (Duration, Duration) = (Duration::from_millis(2), Duration::from_millis(50));

/// Bytes fetched from the blob store per ranged read.
const READ_CHUNK: u64 = 8 << 20;

/// How a reader follows an upload still arriving (an open bundle's).
#[derive(Clone)]
pub(super) struct Follow {
    pub pool: PgPool,
    pub bundle_id: i64,
    /// When the reader gives up: no new part for the stall time, the bundle taking
    /// bytes too slowly, or following for too long.
    pub pace: Arc<Pace>,
    /// Set when a reader gave up (stall, or parts that do not extend those read): the
    /// ingest then leaves the bundle to its seal, whatever the validation found.
    pub gave_up: Arc<AtomicBool>,
    pub cancel: crate::CancelFlag,
}

/// One uploaded file, readable and seekable across its stored parts. Sequential
/// reads are served one ranged read ahead ([`ReadAhead`]): the next range is fetched
/// while the current one is decoded, so the conversion threads do not wait on I/O.
/// Following an upload still arriving, a read at the end of the stored parts waits
/// for the next one; a bundled upload only grows, so what was read stays true.
pub(super) struct PartsReader {
    rt: Handle,
    parts: Vec<UploadPart>,
    /// Bytes in `parts`.
    stored: u64,
    /// The file's length (all of it stored unless following).
    len: u64,
    /// The upload followed, and how.
    follow: Option<(Uuid, Follow)>,
    /// The job's: every ranged read checks it, so a validation that reads through a
    /// long file (a tar's ignored entry, a WAV's unknown chunk) stops when cancelled.
    cancel: crate::CancelFlag,
    pos: u64,
    /// The ranged reads, each tagged with its file offset; the current one starts at
    /// `buf_start`.
    reads: ReadAhead<u64>,
    buf_start: u64,
}

impl PartsReader {
    pub(super) fn new(
        rt: Handle,
        blobs: BlobStore,
        parts: Vec<UploadPart>,
        cancel: crate::CancelFlag,
    ) -> Self {
        let len = stored_bytes(&parts);
        Self::following(rt, blobs, parts, len, None, cancel)
    }

    fn following(
        rt: Handle,
        blobs: BlobStore,
        parts: Vec<UploadPart>,
        len: u64,
        follow: Option<(Uuid, Follow)>,
        cancel: crate::CancelFlag,
    ) -> Self {
        Self {
            reads: ReadAhead::new(rt.clone(), blobs),
            rt,
            stored: stored_bytes(&parts),
            parts,
            len,
            follow,
            cancel,
            pos: 0,
            buf_start: 0,
        }
    }

    /// The ranged read that starts at file offset `at`: (blob key, byte range in it).
    /// The parts are contiguous in offset order, so a binary search finds it.
    fn range_at(&self, at: u64) -> io::Result<(String, std::ops::Range<u64>)> {
        let i = self
            .parts
            .partition_point(|p| p.offset as u64 + p.length as u64 <= at);
        let part = self
            .parts
            .get(i)
            .filter(|p| at >= p.offset as u64)
            .ok_or_else(|| SourceFault::io(format!("no stored part holds offset {at}")))?;
        let within = at - part.offset as u64;
        let end = (within + READ_CHUNK).min(part.length as u64);
        Ok((part.blob_key.clone(), within..end))
    }

    fn fill(&mut self) -> io::Result<()> {
        if self.cancel.is_set() {
            return Err(io::Error::other("cancelled"));
        }
        let (key, range) = self.range_at(self.pos)?;
        self.reads
            .advance(&self.pos, &key, range)
            .map_err(SourceFault::io)?;
        self.buf_start = self.pos;
        let read = self.reads.current().len() as u64;
        let next = self.pos + read;
        if next < self.stored && read > 0 {
            let (key, range) = self.range_at(next)?;
            self.reads.prefetch(next, key, range);
        }
        Ok(())
    }

    /// Waits until a part beyond the stored ones arrives; an error when the reader
    /// does not follow, is cancelled, or gives up.
    fn wait_for_part(&mut self) -> io::Result<()> {
        let Some((id, f)) = &self.follow else {
            return Err(SourceFault::io(format!(
                "the stored parts end at {} of {} bytes",
                self.stored, self.len
            )));
        };
        let since = Instant::now();
        let mut pause = FOLLOW_POLL.0;
        loop {
            if f.cancel.is_set() {
                return Err(io::Error::other("cancelled"));
            }
            let parts = self
                .rt
                .block_on(uploads::upload_parts(&f.pool, *id))
                .map_err(SourceFault::io)?;
            if !parts.starts_with(&self.parts) {
                f.gave_up.store(true, Ordering::Relaxed);
                return Err(io::Error::other(format!(
                    "upload {id}: its stored parts changed while being read"
                )));
            }
            if parts.len() > self.parts.len() {
                self.stored = stored_bytes(&parts);
                self.parts = parts;
                return Ok(());
            }
            let stalled = if since.elapsed() >= f.pace.stall() {
                Some(format!(
                    "upload {id}: no new bytes for {:?}",
                    f.pace.stall()
                ))
            } else if f.pace.due() {
                let received = self
                    .rt
                    .block_on(bundles::received_bytes(&f.pool, f.bundle_id))
                    .map_err(SourceFault::io)?;
                f.pace.check(received).err()
            } else {
                None
            };
            if let Some(why) = stalled {
                f.gave_up.store(true, Ordering::Relaxed);
                return Err(io::Error::new(io::ErrorKind::TimedOut, why));
            }
            std::thread::sleep(pause);
            pause = (pause * 2).min(FOLLOW_POLL.1);
        }
    }
}

fn stored_bytes(parts: &[UploadPart]) -> u64 {
    parts.iter().map(|p| p.length.max(0) as u64).sum()
}

impl Read for PartsReader {
    fn read(&mut self, out: &mut [u8]) -> io::Result<usize> {
        if self.pos >= self.len || out.is_empty() {
            return Ok(0);
        }
        while self.pos >= self.stored {
            self.wait_for_part()?;
        }
        let buf_end = self.buf_start + self.reads.current().len() as u64;
        if self.pos < self.buf_start || self.pos >= buf_end {
            self.fill()?;
        }
        let data = self.reads.current();
        let at = (self.pos - self.buf_start) as usize;
        let n = out.len().min(data.len() - at);
        out[..n].copy_from_slice(&data[at..at + n]);
        self.pos += n as u64;
        Ok(n)
    }
}

impl Seek for PartsReader {
    fn seek(&mut self, to: SeekFrom) -> io::Result<u64> {
        let target = match to {
            SeekFrom::Start(p) => i128::from(p),
            SeekFrom::End(d) => i128::from(self.len) + i128::from(d),
            SeekFrom::Current(d) => i128::from(self.pos) + i128::from(d),
        };
        if target < 0 {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                "seek before start",
            ));
        }
        self.pos = u64::try_from(target).unwrap_or(u64::MAX);
        Ok(self.pos)
    }
}

/// A bundle file: its upload, and the whole-file SHA-256 the server verified when the
/// upload completed (`None` while it is still arriving).
pub(super) struct UploadedFile {
    pub upload_id: Uuid,
    /// Upload-Length.
    pub length: u64,
    pub parts: Vec<UploadPart>,
    pub sha256: Option<[u8; 32]>,
}

/// The bundle's files, each read from its upload's parts; following them as they
/// arrive when the bundle is open.
pub(super) struct UploadSource {
    pub rt: Handle,
    pub blobs: BlobStore,
    pub files: BTreeMap<String, UploadedFile>,
    pub follow: Option<Follow>,
    pub cancel: crate::CancelFlag,
}

/// The server's verified digest of a complete upload.
pub(super) fn sha256_of(u: &UploadRecord) -> Option<[u8; 32]> {
    let hex = u.sha256.as_deref().filter(|_| u.completed_at.is_some())?;
    hex::decode(hex).ok()?.try_into().ok()
}

impl BundleSource for UploadSource {
    fn list(&self) -> Vec<String> {
        self.files.keys().cloned().collect()
    }
    fn open(&mut self, name: &str) -> io::Result<Box<dyn Read + '_>> {
        let f = self
            .files
            .get(name)
            .ok_or_else(|| io::Error::new(io::ErrorKind::NotFound, format!("{name}: no upload")))?;
        let (rt, blobs) = (self.rt.clone(), self.blobs.clone());
        Ok(Box::new(match &self.follow {
            None => PartsReader::new(rt, blobs, f.parts.clone(), self.cancel.clone()),
            Some(follow) => {
                let parts = rt
                    .block_on(uploads::upload_parts(&follow.pool, f.upload_id))
                    .map_err(SourceFault::io)?;
                let follow = Some((f.upload_id, follow.clone()));
                PartsReader::following(rt, blobs, parts, f.length, follow, self.cancel.clone())
            }
        }))
    }
    /// Every upload of a sealed bundle is complete and carries the server's digest, and
    /// an open bundle's verdict waits for its seal.
    fn vouches_sha256(&self, name: &str) -> bool {
        self.follow.is_some() || self.files.get(name).is_some_and(|f| f.sha256.is_some())
    }
    fn verified_sha256(&self, name: &str) -> io::Result<Option<[u8; 32]>> {
        let Some(f) = self.files.get(name) else {
            return Ok(None);
        };
        match &self.follow {
            None => Ok(f.sha256),
            Some(follow) => {
                let u = self
                    .rt
                    .block_on(uploads::get_upload(&follow.pool, f.upload_id))
                    .map_err(SourceFault::io)?;
                Ok(u.as_ref().and_then(sha256_of))
            }
        }
    }
}

/// How the wait for an open bundle's seal ended.
pub(super) enum SealWait {
    Sealed,
    Decided,
    Stalled,
}

/// Waits until the client seals the bundle (or it is decided otherwise), while its
/// uploads keep growing; [`SealWait::Stalled`] after the stall time without a new
/// byte, or when the bundle's pace fails ([`Pace::check`]).
pub(super) fn wait_for_seal(
    rt: &Handle,
    follow: &Follow,
    bundle_id: i64,
) -> Result<SealWait, JobFailure> {
    let (mut received, mut since) = (-1, Instant::now());
    let mut pause = FOLLOW_POLL.0;
    loop {
        if follow.cancel.is_set() {
            return Err(JobFailure::Stopped);
        }
        let b = rt
            .block_on(bundles::get(&follow.pool, bundle_id))
            .map_err(super::retry)?
            .ok_or_else(|| JobFailure::Permanent(format!("ingest: bundle {bundle_id} gone")))?;
        if b.state.is_final() {
            return Ok(SealWait::Decided);
        }
        if !b.is_open() {
            return Ok(SealWait::Sealed);
        }
        let now = rt
            .block_on(bundles::received_bytes(&follow.pool, bundle_id))
            .map_err(super::retry)?;
        if now > received {
            (received, since, pause) = (now, Instant::now(), FOLLOW_POLL.0);
        } else if since.elapsed() >= follow.pace.stall() {
            return Ok(SealWait::Stalled);
        }
        if follow.pace.due()
            && let Err(why) = follow.pace.check(now)
        {
            tracing::info!(
                bundle = bundle_id,
                why,
                "no longer following the open bundle"
            );
            return Ok(SealWait::Stalled);
        }
        std::thread::sleep(pause);
        pause = (pause * 2).min(FOLLOW_POLL.1);
    }
}
