//! The `ingest` job: validates an uploaded bundle and converts it to the recording
//! store, and the `ingest_cleanup` job that removes what the bundle no longer needs.
//!
//! `ingest {bundle_id}` streams the bundle's uploaded parts (read back from the blob
//! store, range by range) through [`bundle::validate_bundle`] on a blocking thread.
//! The sink writes, per channel `i`, under the prefix `recordings/<bundle_id>/`:
//!
//! * `ch<i>.f32` and `ch<i>.env<L>` — the recording store (`docs/recording-store.md`);
//! * `ch<i>.spec<k>` — the spectrogram pyramid for tiles ([`layout`], `docs/upload.md`).
//!
//! The prefix belongs to the bundle and is referenced only once the trip row commits,
//! so it is provisional until then: on rejection every open writer is aborted (nothing
//! is committed in the store), on a duplicate digest the written blobs are deleted.
//! The verdict (trip rows, or the rejection with every error) is written in the job's
//! completion transaction, which also enqueues `ingest_cleanup`; that job deletes the
//! uploaded parts and their rows, so afterwards only the record remains. Both jobs are
//! idempotent: a retried ingest rewrites the same keys; cleanup tolerates missing blobs.

use std::collections::BTreeMap;
use std::io::{self, Read, Seek, SeekFrom};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, mpsc};
use std::time::{Duration, Instant};

use blob::{BlobStore, BlobWriter};
use bundle::store::{EnvelopeBuilder, MinMax};
use bundle::{BundleError, BundleSource, ValidatedBundle};
use db::trips::{self, BundlePart, BundleState, UploadPart};
use db::{DbError, PgConnection, PgPool};
use futures_util::future::BoxFuture;
use serde::Deserialize;
use serde_json::{Value, json};
use signal::{Stft, StftParams};
use tokio::runtime::Handle;
use uuid::Uuid;

mod spectro;
use spectro::SpectroStream;

use crate::{CommitResults, Completion, JobContext, JobFailure, JobHandler, Registry};

/// Registers `ingest` and `ingest_cleanup`.
pub fn register(r: &mut Registry) {
    r.register(INGEST_KIND, Ingest::default())
        .register(CLEANUP_KIND, IngestCleanup);
}

/// Job kind that validates and converts a bundle.
pub const INGEST_KIND: &str = trips::INGEST_JOB_KIND;
/// Job kind that deletes a finished bundle's uploads (and a duplicate's recording).
pub const CLEANUP_KIND: &str = "ingest_cleanup";

use bundle::layout;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct IngestArgs {
    bundle_id: i64,
}

/// Validates and converts one bundle.
#[derive(Debug, Clone)]
pub struct Ingest {
    /// An open bundle's ingest follows its uploads while bytes keep arriving; after this
    /// long without a new byte (or without the seal, once every byte was read) it stops
    /// and leaves the bundle to the ingest its seal queues.
    pub follow_stall: Duration,
}

impl Default for Ingest {
    fn default() -> Self {
        Self {
            follow_stall: FOLLOW_STALL,
        }
    }
}

/// [`Ingest::follow_stall`] by default: longer than the depot CLI's first four retries
/// (2, 4, 8 and 16 s apart), so a dropped connection that comes back soon is still
/// followed.
pub const FOLLOW_STALL: Duration = Duration::from_secs(40);
/// The pauses between looks at an upload still arriving: doubling from the first to
/// the second (a 16 MiB part arrives every ~30 ms on loopback).
const FOLLOW_POLL: (Duration, Duration) = (Duration::from_millis(2), Duration::from_millis(50));

/// Deletes a finished bundle's uploads and, for a duplicate, its recording.
#[derive(Debug)]
pub struct IngestCleanup;

/// Bytes fetched from the blob store per ranged read.
const READ_CHUNK: u64 = 8 << 20;
/// Bytes buffered per output blob before a write.
const WRITE_CHUNK: usize = 1 << 20;

/// How a reader follows an upload still arriving (an open bundle's).
#[derive(Clone)]
struct Follow {
    pool: PgPool,
    /// No new part for this long: the reader gives up.
    stall: Duration,
    /// Set when a reader gave up (stall, or parts that do not extend those read): the
    /// ingest then leaves the bundle to its seal, whatever the validation found.
    gave_up: Arc<AtomicBool>,
    cancel: crate::CancelFlag,
}

/// One uploaded file, readable and seekable across its stored parts. Sequential
/// reads are served one ranged read ahead: the next range is already being fetched
/// while the current one is decoded, so the conversion threads do not wait on I/O.
/// Following an upload still arriving, a read at the end of the stored parts waits
/// for the next one; a bundled upload only grows, so what was read stays true.
struct PartsReader {
    rt: Handle,
    blobs: BlobStore,
    parts: Vec<UploadPart>,
    /// Bytes in `parts`.
    stored: u64,
    /// The file's length (all of it stored unless following).
    len: u64,
    /// The upload followed, and how.
    follow: Option<(Uuid, Follow)>,
    pos: u64,
    /// The range read last, at `buf[buf_range]`, file offset `buf_start`. Two buffers
    /// alternate (this one, and the one the fetch ahead fills), so the reads touch no
    /// fresh pages.
    buf: Vec<u8>,
    buf_range: std::ops::Range<usize>,
    buf_start: u64,
    /// The other buffer, while no fetch ahead holds it.
    spare: Vec<u8>,
    /// The fetch of the range starting at `.0`, in flight.
    ahead: Option<(u64, Fetch)>,
}

/// A ranged read in flight: the buffer it fills and where in it the bytes are.
type Fetch = tokio::task::JoinHandle<Result<(Vec<u8>, std::ops::Range<usize>), blob::BlobError>>;

impl PartsReader {
    fn new(rt: Handle, blobs: BlobStore, parts: Vec<UploadPart>) -> Self {
        let len = stored_bytes(&parts);
        Self::following(rt, blobs, parts, len, None)
    }

    fn following(
        rt: Handle,
        blobs: BlobStore,
        parts: Vec<UploadPart>,
        len: u64,
        follow: Option<(Uuid, Follow)>,
    ) -> Self {
        Self {
            rt,
            blobs,
            stored: stored_bytes(&parts),
            parts,
            len,
            follow,
            pos: 0,
            buf: Vec::new(),
            buf_range: 0..0,
            buf_start: 0,
            spare: Vec::new(),
            ahead: None,
        }
    }

    /// The ranged read that starts at file offset `at`: (blob key, byte range in it).
    fn range_at(&self, at: u64) -> io::Result<(String, std::ops::Range<u64>)> {
        let part = self
            .parts
            .iter()
            .find(|p| {
                let a = p.offset as u64;
                at >= a && at < a + p.length as u64
            })
            .ok_or_else(|| io::Error::new(io::ErrorKind::UnexpectedEof, "no part at offset"))?;
        let within = at - part.offset as u64;
        let end = (within + READ_CHUNK).min(part.length as u64);
        Ok((part.blob_key.clone(), within..end))
    }

    /// Starts the ranged read at file offset `at`, into `into`.
    fn fetch(&self, at: u64, into: Vec<u8>) -> io::Result<Fetch> {
        let (key, range) = self.range_at(at)?;
        let blobs = self.blobs.clone();
        Ok(self
            .rt
            .spawn(async move { blobs.get_range_uncached_into(&key, range, into).await }))
    }

    fn fill(&mut self) -> io::Result<()> {
        // The current buffer is done with: it takes this read, or the next one.
        let done = std::mem::take(&mut self.buf);
        let pending = match self.ahead.take() {
            Some((at, h)) if at == self.pos => {
                self.spare = done;
                h
            }
            Some((_, h)) => {
                h.abort();
                self.fetch(self.pos, done)?
            }
            None => self.fetch(self.pos, done)?,
        };
        let (buf, range) = self
            .rt
            .block_on(pending)
            .map_err(io::Error::other)?
            .map_err(io::Error::other)?;
        let next = self.pos + range.len() as u64;
        (self.buf, self.buf_range, self.buf_start) = (buf, range, self.pos);
        if next < self.stored && !self.buf_range.is_empty() {
            let spare = std::mem::take(&mut self.spare);
            self.ahead = Some((next, self.fetch(next, spare)?));
        }
        Ok(())
    }

    /// Waits until a part beyond the stored ones arrives; an error when the reader
    /// does not follow, is cancelled, or gives up.
    fn wait_for_part(&mut self) -> io::Result<()> {
        let Some((id, f)) = &self.follow else {
            return Err(io::Error::new(
                io::ErrorKind::UnexpectedEof,
                "no part at offset",
            ));
        };
        let since = Instant::now();
        let mut pause = FOLLOW_POLL.0;
        loop {
            if f.cancel.is_set() {
                return Err(io::Error::other("cancelled"));
            }
            let parts = self
                .rt
                .block_on(trips::upload_parts(&f.pool, *id))
                .map_err(io::Error::other)?;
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
            if since.elapsed() >= f.stall {
                f.gave_up.store(true, Ordering::Relaxed);
                return Err(io::Error::new(
                    io::ErrorKind::TimedOut,
                    format!("upload {id}: no new bytes for {:?}", f.stall),
                ));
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
        let buf_end = self.buf_start + self.buf_range.len() as u64;
        if self.pos < self.buf_start || self.pos >= buf_end {
            self.fill()?;
        }
        let data = &self.buf[self.buf_range.clone()];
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
struct UploadedFile {
    upload_id: Uuid,
    /// Upload-Length.
    length: u64,
    parts: Vec<UploadPart>,
    sha256: Option<[u8; 32]>,
}

/// The bundle's files, each read from its upload's parts; following them as they
/// arrive when the bundle is open.
struct UploadSource {
    rt: Handle,
    blobs: BlobStore,
    files: BTreeMap<String, UploadedFile>,
    follow: Option<Follow>,
}

fn sha256_of(u: &trips::UploadRecord) -> Option<[u8; 32]> {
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
            None => PartsReader::new(rt, blobs, f.parts.clone()),
            Some(follow) => {
                let parts = rt
                    .block_on(trips::upload_parts(&follow.pool, f.upload_id))
                    .map_err(io::Error::other)?;
                let follow = Some((f.upload_id, follow.clone()));
                PartsReader::following(rt, blobs, parts, f.length, follow)
            }
        }))
    }
    /// Every upload of a sealed bundle is complete and carries the server's digest, and
    /// an open bundle's verdict waits for its seal.
    fn vouches_sha256(&self, name: &str) -> bool {
        self.follow.is_some() || self.files.get(name).is_some_and(|f| f.sha256.is_some())
    }
    fn verified_sha256(&self, name: &str) -> Option<[u8; 32]> {
        let f = self.files.get(name)?;
        match &self.follow {
            None => f.sha256,
            Some(follow) => {
                let u = self
                    .rt
                    .block_on(trips::get_upload(&follow.pool, f.upload_id))
                    .ok()??;
                sha256_of(&u)
            }
        }
    }
}

/// An output blob written in pieces of `chunk` bytes.
struct Out {
    writer: Option<BlobWriter>,
    buf: Vec<u8>,
    chunk: usize,
}

impl Out {
    fn flush(&mut self, rt: &Handle) -> io::Result<()> {
        if let Some(w) = &mut self.writer
            && !self.buf.is_empty()
        {
            rt.block_on(w.write(&self.buf)).map_err(io::Error::other)?;
            self.buf.clear();
        }
        Ok(())
    }
    fn push(&mut self, rt: &Handle, bytes: &[u8]) -> io::Result<()> {
        self.buf.extend_from_slice(bytes);
        if self.buf.len() >= self.chunk {
            self.flush(rt)?;
        }
        Ok(())
    }
}

/// Samples handed to a channel thread per message.
const BATCH_SAMPLES: usize = 1 << 16;

/// One channel's conversion: sample blob, envelope pyramid and spectrogram pyramid.
/// Channels are independent, so each runs on its own thread ([`ChannelConv::run`])
/// while the validating thread decodes and hashes the WAV: the STFT, by far the
/// largest cost, spreads over the cores.
struct ChannelConv {
    at: ChannelBlobs,
    samples: Out,
    env1: Out,
    /// Levels >= 2 are small (1/256 of the samples and less): kept in memory.
    env_high: Vec<Vec<u8>>,
    envelope: EnvelopeBuilder,
    spectro: SpectroStream,
}

/// What the validating thread tells a channel thread. A channel closed without
/// `Finish` (rejection, failure, cancellation) aborts the channel's writers.
enum ChannelMsg {
    Samples(Vec<f32>),
    /// The bundle is valid: commit every blob.
    Finish,
}

fn open_out(rt: &Handle, blobs: &BlobStore, key: &str, chunk: usize) -> io::Result<Out> {
    let w = rt.block_on(blobs.writer(key)).map_err(io::Error::other)?;
    Ok(Out {
        writer: Some(w),
        buf: Vec::with_capacity(chunk),
        chunk,
    })
}

impl Out {
    /// Like `push`, but a piece of at least a quarter chunk with nothing buffered
    /// before it goes to the writer without being copied into the buffer first.
    fn write_through(&mut self, rt: &Handle, bytes: &[u8]) -> io::Result<()> {
        match &mut self.writer {
            Some(w) if self.buf.is_empty() && bytes.len() >= self.chunk / 4 => {
                rt.block_on(w.write(bytes)).map_err(io::Error::other)
            }
            _ => self.push(rt, bytes),
        }
    }
    fn commit(&mut self, rt: &Handle) -> io::Result<()> {
        self.flush(rt)?;
        if let Some(w) = self.writer.take() {
            rt.block_on(w.finish()).map_err(io::Error::other)?;
        }
        Ok(())
    }
    fn abort(self, rt: &Handle) {
        if let Some(w) = self.writer {
            let _ = rt.block_on(w.abort());
        }
    }
}

/// Where one channel's blobs go: the store, the bundle's prefix, the channel.
#[derive(Clone)]
struct ChannelBlobs {
    rt: Handle,
    blobs: BlobStore,
    prefix: String,
    ch: usize,
}

impl ChannelBlobs {
    fn open(&self, key: &str, chunk: usize) -> io::Result<Out> {
        open_out(&self.rt, &self.blobs, key, chunk)
    }
}

/// Stores one envelope entry: level 1 streams to its blob, higher levels (small)
/// accumulate in memory until the channel is finished.
fn emit_envelope(
    rt: &Handle,
    env1: &mut Out,
    env_high: &mut Vec<Vec<u8>>,
    level: u32,
    mm: MinMax,
) -> io::Result<()> {
    if level == 1 {
        return env1.push(rt, &mm.to_le_bytes());
    }
    let i = (level - 2) as usize;
    while env_high.len() <= i {
        env_high.push(Vec::new());
    }
    env_high[i].extend_from_slice(&mm.to_le_bytes());
    Ok(())
}

impl ChannelConv {
    fn new(at: ChannelBlobs, stft: Arc<Stft<f32>>) -> io::Result<Self> {
        Ok(Self {
            samples: at.open(&layout::sample_key(&at.prefix, at.ch), WRITE_CHUNK)?,
            env1: at.open(&layout::envelope_key(&at.prefix, at.ch, 1), WRITE_CHUNK)?,
            env_high: Vec::new(),
            envelope: EnvelopeBuilder::new(),
            spectro: SpectroStream::new(at.clone(), stft)?,
            at,
        })
    }

    /// The thread body: converts batches until `Finish` (then commits) or until the
    /// sender goes away (then aborts). Returns (envelope levels, spectrogram levels).
    fn run(mut self, rx: mpsc::Receiver<ChannelMsg>) -> io::Result<(u32, u32)> {
        loop {
            match rx.recv() {
                Ok(ChannelMsg::Samples(x)) => {
                    if let Err(e) = self.push(&x) {
                        self.abort();
                        return Err(e);
                    }
                }
                Ok(ChannelMsg::Finish) => return self.finish(),
                Err(mpsc::RecvError) => {
                    self.abort();
                    return Err(io::Error::other("conversion abandoned"));
                }
            }
        }
    }

    fn push(&mut self, samples: &[f32]) -> io::Result<()> {
        let rt = &self.at.rt;
        let out = &mut self.samples;
        // The blob is little-endian f32: on a little-endian machine the samples' own
        // bytes, handed straight to the writer (a batch is a whole write); elsewhere
        // converted one by one.
        #[cfg(target_endian = "little")]
        out.write_through(rt, bytemuck::cast_slice(samples))?;
        #[cfg(not(target_endian = "little"))]
        {
            for s in samples {
                out.buf.extend_from_slice(&s.to_le_bytes());
            }
            if out.buf.len() >= out.chunk {
                out.flush(rt)?;
            }
        }
        let (env1, env_high) = (&mut self.env1, &mut self.env_high);
        let mut emit = |level: u32, mm: MinMax| emit_envelope(rt, env1, env_high, level, mm);
        self.envelope.push(samples, &mut emit)?;
        self.spectro.push(samples)
    }

    /// Commits every blob of the channel.
    fn finish(mut self) -> io::Result<(u32, u32)> {
        let rt = self.at.rt.clone();
        let (env1, env_high) = (&mut self.env1, &mut self.env_high);
        let mut emit = |level: u32, mm: MinMax| emit_envelope(&rt, env1, env_high, level, mm);
        let n = std::mem::take(&mut self.envelope).finish(&mut emit)?;
        for out in [&mut self.samples, &mut self.env1] {
            out.commit(&rt)?;
        }
        for (j, blob) in std::mem::take(&mut self.env_high).into_iter().enumerate() {
            let key = layout::envelope_key(&self.at.prefix, self.at.ch, j as u32 + 2);
            rt.block_on(self.at.blobs.put(&key, bytes::Bytes::from(blob)))
                .map_err(io::Error::other)?;
        }
        let spec_levels = self.spectro.finish()?;
        Ok((bundle::store::n_levels(n), spec_levels))
    }

    /// Leaves nothing of the open writers in the store.
    fn abort(self) {
        for out in [self.samples, self.env1] {
            out.abort(&self.at.rt);
        }
        self.spectro.abort();
    }
}

/// A channel thread as the validating thread sees it.
struct Lane {
    tx: mpsc::SyncSender<ChannelMsg>,
    batch: Vec<f32>,
    thread: std::thread::JoinHandle<io::Result<(u32, u32)>>,
}

fn join(thread: std::thread::JoinHandle<io::Result<(u32, u32)>>) -> io::Result<(u32, u32)> {
    thread
        .join()
        .unwrap_or_else(|_| Err(io::Error::other("channel conversion thread panicked")))
}

/// The validation sink's side of the conversion: batches each channel's samples
/// and hands them to the channel's thread.
struct Converter {
    rt: Handle,
    blobs: BlobStore,
    prefix: String,
    stft: Arc<Stft<f32>>,
    lanes: Vec<Lane>,
}

impl Converter {
    fn new(rt: Handle, blobs: BlobStore, prefix: String, sample_rate_hz: f64) -> io::Result<Self> {
        let stft = Stft::new(StftParams::tiles(sample_rate_hz))
            .map_err(|e| io::Error::new(io::ErrorKind::InvalidInput, e.to_string()))?;
        Ok(Self {
            rt,
            blobs,
            prefix,
            stft: Arc::new(stft),
            lanes: Vec::new(),
        })
    }

    fn lane(&mut self, ch: usize) -> io::Result<&mut Lane> {
        while self.lanes.len() <= ch {
            let i = self.lanes.len();
            let at = ChannelBlobs {
                rt: self.rt.clone(),
                blobs: self.blobs.clone(),
                prefix: self.prefix.clone(),
                ch: i,
            };
            let conv = ChannelConv::new(at, self.stft.clone())?;
            // Two batches in flight per channel bound the memory.
            let (tx, rx) = mpsc::sync_channel(2);
            let thread = std::thread::Builder::new()
                .name(format!("ingest-ch{i}"))
                .spawn(move || conv.run(rx))?;
            self.lanes.push(Lane {
                tx,
                batch: Vec::with_capacity(BATCH_SAMPLES),
                thread,
            });
        }
        Ok(&mut self.lanes[ch])
    }

    fn push(&mut self, ch: usize, samples: &[f32]) -> io::Result<()> {
        let lane = self.lane(ch)?;
        lane.batch.extend_from_slice(samples);
        if lane.batch.len() >= BATCH_SAMPLES {
            let full = std::mem::replace(&mut lane.batch, Vec::with_capacity(BATCH_SAMPLES));
            // A closed channel means the thread stopped on an error; `abort` reports it.
            lane.tx
                .send(ChannelMsg::Samples(full))
                .map_err(|_| io::Error::other(format!("channel {ch}: conversion stopped")))?;
        }
        Ok(())
    }

    /// Commits every blob; returns (envelope levels, spectrogram levels) per channel.
    fn finish(self) -> io::Result<Vec<(u32, u32)>> {
        let mut sent = Ok(());
        for lane in &self.lanes {
            let rest = ChannelMsg::Samples(lane.batch.clone());
            if lane
                .tx
                .send(rest)
                .and(lane.tx.send(ChannelMsg::Finish))
                .is_err()
            {
                sent = Err(io::Error::other("a channel conversion stopped"));
            }
        }
        let results: Vec<io::Result<(u32, u32)>> =
            self.lanes.into_iter().map(|l| join(l.thread)).collect();
        sent?;
        results.into_iter().collect()
    }

    /// Stops every channel thread, which aborts its writers; returns the first
    /// error a thread stopped with (the cause of a failed sink), if any.
    fn abort(self) -> Option<String> {
        let threads: Vec<_> = self.lanes.into_iter().map(|l| l.thread).collect();
        threads
            .into_iter()
            .filter_map(|t| join(t).err())
            .map(|e| e.to_string())
            .find(|e| e != "conversion abandoned")
    }

    /// Every key this conversion may have written (for deletion of a duplicate).
    fn keys(prefix: &str, levels: &[(u32, u32)]) -> Vec<String> {
        let mut keys = Vec::new();
        for (i, (env, spec)) in levels.iter().enumerate() {
            keys.push(layout::sample_key(prefix, i));
            keys.extend((1..=*env).map(|l| layout::envelope_key(prefix, i, l)));
            keys.extend((0..*spec).map(|k| layout::spectro_key(prefix, i, k)));
        }
        keys
    }
}

/// What the blocking validation produced.
enum Verdict {
    Accepted {
        bundle: Box<ValidatedBundle>,
        levels: Vec<(u32, u32)>,
    },
    Rejected {
        errors: Value,
    },
    /// An open bundle's uploads stalled, or its seal did not come: nothing was kept, and
    /// the ingest its seal queues reads the uploads whole.
    Deferred,
    /// The open bundle was decided without this ingest (rejected or a duplicate at its
    /// seal): nothing was kept.
    Superseded,
}

/// How the wait for an open bundle's seal ended.
enum SealWait {
    Sealed,
    Decided,
    Stalled,
}

/// Waits until the client seals the bundle (or it is decided otherwise), while its
/// uploads keep growing; [`SealWait::Stalled`] after `follow.stall` without a new byte.
fn wait_for_seal(rt: &Handle, follow: &Follow, bundle_id: i64) -> Result<SealWait, JobFailure> {
    let (mut received, mut since) = (-1, Instant::now());
    let mut pause = FOLLOW_POLL.0;
    loop {
        if follow.cancel.is_set() {
            return Err(JobFailure::Stopped);
        }
        let b = rt
            .block_on(trips::get_bundle(&follow.pool, bundle_id))
            .map_err(retry)?
            .ok_or_else(|| JobFailure::Permanent(format!("ingest: bundle {bundle_id} gone")))?;
        if b.state.is_final() {
            return Ok(SealWait::Decided);
        }
        if !b.is_open() {
            return Ok(SealWait::Sealed);
        }
        let now = rt
            .block_on(trips::bundle_received_bytes(&follow.pool, bundle_id))
            .map_err(retry)?;
        if now > received {
            (received, since, pause) = (now, Instant::now(), FOLLOW_POLL.0);
        } else if since.elapsed() >= follow.stall {
            return Ok(SealWait::Stalled);
        }
        std::thread::sleep(pause);
        pause = (pause * 2).min(FOLLOW_POLL.1);
    }
}

fn validate_and_convert(
    rt: Handle,
    blobs: BlobStore,
    files: BTreeMap<String, UploadedFile>,
    tar: Option<Vec<UploadPart>>,
    prefix: String,
    cancel: crate::CancelFlag,
    follow: Option<(Follow, i64)>,
) -> Result<Verdict, JobFailure> {
    let mut conv: Option<Converter> = None;
    let mut sink_error: Option<String> = None;
    let sample_rate: std::cell::Cell<Option<f64>> = std::cell::Cell::new(None);
    let rate_from = |src: &mut dyn BundleSource| -> Option<f64> {
        let mut r = src.open(bundle::TRIP_FILE).ok()?;
        let mut s = String::new();
        r.read_to_string(&mut s).ok()?;
        let v: Value = serde_json::from_str(s.trim_start_matches('\u{feff}')).ok()?;
        v.get("sample_rate_hz")?.as_f64().filter(|f| *f > 0.0)
    };
    let mut sink = |ch: usize, x: &[f32]| -> io::Result<()> {
        if cancel.is_set() {
            return Err(io::Error::other("cancelled"));
        }
        let c = match &mut conv {
            Some(c) => c,
            None => {
                let fs = sample_rate
                    .get()
                    .ok_or_else(|| io::Error::other("no sample rate"))?;
                conv.insert(Converter::new(
                    rt.clone(),
                    blobs.clone(),
                    prefix.clone(),
                    fs,
                )?)
            }
        };
        c.push(ch, x)
            .inspect_err(|e| sink_error = Some(e.to_string()))
    };
    let result = match tar {
        Some(parts) => {
            let reader = PartsReader::new(rt.clone(), blobs.clone(), parts);
            match bundle::TarSource::new(reader) {
                Ok(mut src) => {
                    sample_rate.set(rate_from(&mut src));
                    bundle::validate_bundle(&mut src, &mut sink)
                }
                Err(e) => Err(BundleError::Invalid(e)),
            }
        }
        None => {
            let mut src = UploadSource {
                rt: rt.clone(),
                blobs: blobs.clone(),
                files,
                follow: follow.as_ref().map(|(f, _)| f.clone()),
            };
            sample_rate.set(rate_from(&mut src));
            bundle::validate_bundle(&mut src, &mut sink)
        }
    };
    // An open bundle's verdict waits for the seal: only then are its bytes the
    // client's (digests checked) and every one of them in.
    if let Some((f, bundle_id)) = &follow
        && !matches!(result, Err(BundleError::Sink(_)))
    {
        let wait = if f.gave_up.load(Ordering::Relaxed) {
            Ok(SealWait::Stalled)
        } else {
            wait_for_seal(&rt, f, *bundle_id)
        };
        let unkept = match wait {
            Ok(SealWait::Sealed) => None,
            Ok(SealWait::Decided) => Some(Ok(Verdict::Superseded)),
            Ok(SealWait::Stalled) => Some(Ok(Verdict::Deferred)),
            Err(e) => Some(Err(e)),
        };
        if let Some(v) = unkept {
            // Joined before the job ends: its writers are aborted by then.
            if let Some(c) = conv {
                c.abort();
            }
            return v;
        }
    }
    match result {
        Ok(b) => {
            let levels = match conv {
                Some(c) => c
                    .finish()
                    .map_err(|e| JobFailure::Retryable(format!("ingest: writing blobs: {e}")))?,
                None => Vec::new(),
            };
            Ok(Verdict::Accepted {
                bundle: Box::new(b),
                levels,
            })
        }
        Err(BundleError::Invalid(errs)) => {
            if let Some(c) = conv {
                c.abort();
            }
            let errors = serde_json::to_value(&errs.errors)
                .map_err(|e| JobFailure::Permanent(format!("ingest: {e}")))?;
            Ok(Verdict::Rejected { errors })
        }
        Err(BundleError::Sink(e)) => {
            let cause = conv.and_then(Converter::abort);
            if cancel.is_set() {
                Err(JobFailure::Stopped)
            } else {
                Err(JobFailure::Retryable(format!(
                    "ingest: {}",
                    cause.or(sink_error).unwrap_or_else(|| e.to_string())
                )))
            }
        }
    }
}

fn new_trip(
    bundle_id: i64,
    prefix: &str,
    b: &ValidatedBundle,
    levels: &[(u32, u32)],
) -> trips::NewTrip {
    let recorded_at = chrono::DateTime::parse_from_rfc3339(&b.trip.recorded_at)
        .ok()
        .map(|d| d.with_timezone(&chrono::Utc));
    trips::NewTrip {
        digest: b.digest.clone(),
        bundle_id,
        vehicle: b.trip.vehicle.clone(),
        recorded_at,
        sample_rate_hz: i32::try_from(b.trip.sample_rate_hz).unwrap_or(i32::MAX),
        orientation: trips::wire_name(&b.trip.orientation),
        n_frames: i64::try_from(b.n_frames).unwrap_or(i64::MAX),
        duration_s: b.duration_s,
        blob_prefix: prefix.to_owned(),
        trip_json: serde_json::to_value(&b.trip).unwrap_or(Value::Null),
        warnings: serde_json::to_value(&b.warnings).unwrap_or(Value::Null),
        file_sha256: serde_json::to_value(&b.file_sha256).unwrap_or(Value::Null),
        channels: b
            .trip
            .channels
            .iter()
            .enumerate()
            .map(|(i, c)| {
                let (env, spec) = levels.get(i).copied().unwrap_or((0, 0));
                trips::NewChannel {
                    name: c.name.clone(),
                    axle: i32::try_from(c.axle).unwrap_or(i32::MAX),
                    side: trips::wire_name(&c.side),
                    axis: trips::wire_name(&c.axis),
                    offset_m: c.offset_m,
                    scale: c.scale,
                    envelope_levels: i32::try_from(env).unwrap_or(0),
                    spectro_levels: i32::try_from(spec).unwrap_or(0),
                    spectro_base_frames: i32::try_from(layout::BASE_FRAMES).unwrap_or(i32::MAX),
                }
            })
            .collect(),
        positions: b.fixes.iter().map(trips::PositionRow::from).collect(),
        defects: b
            .defects
            .iter()
            .flatten()
            .map(trips::DefectRow::from)
            .collect(),
    }
}

/// The verdict, written with the job's completion.
enum Record {
    Trip {
        trip: Box<trips::NewTrip>,
        keys: Vec<String>,
    },
    Duplicate {
        bundle_id: i64,
        digest: String,
        trip_id: i64,
    },
    Rejected {
        bundle_id: i64,
        errors: Value,
    },
    /// This ingest stopped following the open bundle: the seal queues the next one, or,
    /// if it came meanwhile, one is queued now.
    Deferred {
        bundle_id: i64,
        job_id: i64,
    },
}

impl Record {
    fn bundle_id(&self) -> i64 {
        match self {
            Record::Trip { trip, .. } => trip.bundle_id,
            Record::Duplicate { bundle_id, .. }
            | Record::Rejected { bundle_id, .. }
            | Record::Deferred { bundle_id, .. } => *bundle_id,
        }
    }
}

async fn enqueue_cleanup(
    tx: &mut PgConnection,
    bundle_id: i64,
    delete_keys: &[String],
) -> Result<(), DbError> {
    let job = db::queue::NewJob::new(
        CLEANUP_KIND,
        json!({ "bundle_id": bundle_id, "delete_keys": delete_keys }),
    )
    .unique_key(format!("{CLEANUP_KIND}:{bundle_id}"));
    db::queue::enqueue(tx, &job).await?;
    Ok(())
}

impl CommitResults for Record {
    fn commit<'c>(
        self: Box<Self>,
        tx: &'c mut PgConnection,
    ) -> BoxFuture<'c, Result<Option<Value>, DbError>> {
        Box::pin(async move {
            // The verdict and the seal serialise on the bundle's row: a bundle decided
            // at its seal (rejected, duplicate) keeps that verdict.
            let Some(bundle) = trips::lock_bundle(tx, self.bundle_id()).await? else {
                return Ok(None);
            };
            if bundle.state.is_final() {
                if let Record::Trip { keys, .. } = *self {
                    // Delete what this ingest wrote (a job of its own: the bundle's
                    // cleanup may be queued already).
                    let job = db::queue::NewJob::new(
                        CLEANUP_KIND,
                        json!({ "bundle_id": bundle.id, "delete_keys": keys }),
                    );
                    db::queue::enqueue(tx, &job).await?;
                }
                return Ok(Some(json!({ "state": "superseded" })));
            }
            match *self {
                Record::Deferred { bundle_id, job_id } => {
                    if bundle.job_id != Some(job_id) {
                        Ok(Some(json!({ "state": "superseded" })))
                    } else if bundle.is_open() {
                        trips::clear_bundle_job(tx, bundle_id).await?;
                        Ok(Some(json!({ "state": "waiting for the seal" })))
                    } else {
                        let next = trips::enqueue_ingest(
                            tx,
                            bundle_id,
                            format!("ingest:{bundle_id}:sealed"),
                        )
                        .await?;
                        Ok(Some(json!({ "state": "requeued", "job_id": next })))
                    }
                }
                Record::Trip { trip, keys } => {
                    let bundle_id = trip.bundle_id;
                    match trips::insert_trip(tx, &trip).await? {
                        Some(trip_id) => {
                            trips::finish_bundle(
                                tx,
                                bundle_id,
                                BundleState::Accepted,
                                Some(&trip.digest),
                                Some(trip_id),
                                &json!([]),
                            )
                            .await?;
                            enqueue_cleanup(tx, bundle_id, &[]).await?;
                            Ok(Some(json!({ "state": "accepted", "trip_id": trip_id })))
                        }
                        None => {
                            // A concurrent identical bundle committed first.
                            let trip_id = trips::trip_by_digest(&mut *tx, &trip.digest).await?;
                            trips::finish_bundle(
                                tx,
                                bundle_id,
                                BundleState::Duplicate,
                                Some(&trip.digest),
                                trip_id,
                                &json!([]),
                            )
                            .await?;
                            enqueue_cleanup(tx, bundle_id, &keys).await?;
                            Ok(Some(json!({ "state": "duplicate", "trip_id": trip_id })))
                        }
                    }
                }
                Record::Duplicate {
                    bundle_id,
                    digest,
                    trip_id,
                } => {
                    trips::finish_bundle(
                        tx,
                        bundle_id,
                        BundleState::Duplicate,
                        Some(&digest),
                        Some(trip_id),
                        &json!([]),
                    )
                    .await?;
                    enqueue_cleanup(tx, bundle_id, &[]).await?;
                    Ok(Some(json!({ "state": "duplicate", "trip_id": trip_id })))
                }
                Record::Rejected { bundle_id, errors } => {
                    let n = errors.as_array().map_or(0, Vec::len);
                    trips::finish_bundle(tx, bundle_id, BundleState::Rejected, None, None, &errors)
                        .await?;
                    enqueue_cleanup(tx, bundle_id, &[]).await?;
                    Ok(Some(json!({ "state": "rejected", "errors": n })))
                }
            }
        })
    }
}

fn retry(e: impl std::fmt::Display) -> JobFailure {
    JobFailure::Retryable(format!("ingest: {e}"))
}

impl JobHandler for Ingest {
    fn run(&self, ctx: Arc<JobContext>) -> BoxFuture<'static, Result<Completion, JobFailure>> {
        let follow_stall = self.follow_stall;
        Box::pin(async move {
            let args: IngestArgs = serde_json::from_value(ctx.job.args.clone())
                .map_err(|e| JobFailure::Permanent(format!("ingest: bad args: {e}")))?;
            let blobs = ctx
                .blobs
                .clone()
                .ok_or_else(|| JobFailure::Permanent("ingest: worker has no blob store".into()))?;
            let b = trips::get_bundle(&ctx.pool, args.bundle_id)
                .await
                .map_err(retry)?
                .ok_or_else(|| {
                    JobFailure::Permanent(format!("ingest: bundle {} not found", args.bundle_id))
                })?;
            if b.state.is_final() {
                return Ok(Completion::Done);
            }
            trips::bundle_validating(&ctx.pool, b.id)
                .await
                .map_err(retry)?;
            let parts: Vec<BundlePart> = b
                .part_list()
                .map_err(|e| JobFailure::Permanent(e.to_string()))?;
            let mut files = BTreeMap::new();
            let mut tar = None;
            for p in &parts {
                let stored = trips::upload_parts(&ctx.pool, p.upload_id)
                    .await
                    .map_err(retry)?;
                if p.role == "tar" {
                    tar = Some(stored);
                } else {
                    let upload = trips::get_upload(&ctx.pool, p.upload_id)
                        .await
                        .map_err(retry)?;
                    files.insert(
                        p.filename.clone(),
                        UploadedFile {
                            upload_id: p.upload_id,
                            length: u64::try_from(p.length).unwrap_or(0),
                            parts: stored,
                            sha256: upload.as_ref().and_then(sha256_of),
                        },
                    );
                }
            }
            // An open bundle (never a tar): read its uploads as they arrive.
            let follow = (b.is_open() && tar.is_none()).then(|| {
                let f = Follow {
                    pool: ctx.pool.clone(),
                    stall: follow_stall,
                    gave_up: Arc::new(AtomicBool::new(false)),
                    cancel: ctx.cancel.clone(),
                };
                (f, b.id)
            });
            ctx.set_progress(json!({ "phase": "validating" }));
            let prefix = layout::prefix(b.id);
            // The bundle is not final, so its prefix is provisional: whatever an earlier,
            // crashed attempt left there (staging files of unfinished writes) goes first.
            blobs.delete_prefix(&prefix).await.map_err(retry)?;
            let rt = Handle::current();
            let cancel = ctx.cancel.clone();
            let (blobs2, prefix2) = (blobs.clone(), prefix.clone());
            let started = std::time::Instant::now();
            let verdict = tokio::task::spawn_blocking(move || {
                validate_and_convert(rt, blobs2, files, tar, prefix2, cancel, follow)
            })
            .await
            .map_err(retry)??;
            let bytes: i64 = parts.iter().map(|p| p.length).sum();
            tracing::info!(
                bundle = b.id,
                bytes,
                seconds = started.elapsed().as_secs_f64(),
                accepted = matches!(verdict, Verdict::Accepted { .. }),
                deferred = matches!(verdict, Verdict::Deferred),
                "bundle validated and converted"
            );
            let record = match verdict {
                Verdict::Superseded => return Ok(Completion::Done),
                Verdict::Deferred => Record::Deferred {
                    bundle_id: b.id,
                    job_id: ctx.job.id,
                },
                Verdict::Rejected { errors } => Record::Rejected {
                    bundle_id: b.id,
                    errors,
                },
                Verdict::Accepted { bundle, levels } => {
                    let keys = Converter::keys(&prefix, &levels);
                    if let Some(trip_id) = trips::trip_by_digest(&ctx.pool, &bundle.digest)
                        .await
                        .map_err(retry)?
                    {
                        for k in &keys {
                            blobs.delete(k).await.map_err(retry)?;
                        }
                        Record::Duplicate {
                            bundle_id: b.id,
                            digest: bundle.digest.clone(),
                            trip_id,
                        }
                    } else {
                        Record::Trip {
                            trip: Box::new(new_trip(b.id, &prefix, &bundle, &levels)),
                            keys,
                        }
                    }
                }
            };
            Ok(Completion::Commit(Box::new(record)))
        })
    }
}

/// The folder of every bundle's prefix ([`layout::prefix`]).
const RECORDINGS: &str = "recordings";

/// Provisional recording prefixes untouched this long, with no trip referring to them,
/// are orphans (an ingest that crashed and was not retried); a live conversion writes
/// continuously, so its prefix is always younger.
pub const ORPHAN_AGE: std::time::Duration = std::time::Duration::from_secs(3600);

/// Deletes every `recordings/<bundle>` prefix that no trip refers to and that nothing
/// was written to for `older_than`, staging files included. Returns the prefixes deleted.
pub async fn sweep_orphans(
    pool: &db::PgPool,
    blobs: &BlobStore,
    older_than: std::time::Duration,
) -> Result<Vec<String>, Box<dyn std::error::Error + Send + Sync>> {
    let now = std::time::SystemTime::now();
    let mut deleted = Vec::new();
    for (prefix, newest) in blobs.folders(RECORDINGS).await? {
        let age = now.duration_since(newest).unwrap_or_default();
        if age < older_than || trips::prefix_in_use(pool, &prefix).await? {
            continue;
        }
        blobs.delete_prefix(&prefix).await?;
        deleted.push(prefix);
    }
    Ok(deleted)
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CleanupArgs {
    bundle_id: i64,
    #[serde(default)]
    delete_keys: Vec<String>,
}

impl JobHandler for IngestCleanup {
    fn run(&self, ctx: Arc<JobContext>) -> BoxFuture<'static, Result<Completion, JobFailure>> {
        Box::pin(async move {
            let args: CleanupArgs = serde_json::from_value(ctx.job.args.clone())
                .map_err(|e| JobFailure::Permanent(format!("ingest_cleanup: bad args: {e}")))?;
            let blobs = ctx.blobs.clone().ok_or_else(|| {
                JobFailure::Permanent("ingest_cleanup: worker has no blob store".into())
            })?;
            let mut keys = trips::bundle_part_keys(&ctx.pool, args.bundle_id)
                .await
                .map_err(retry)?;
            keys.extend(args.delete_keys);
            for k in &keys {
                blobs.delete(k).await.map_err(retry)?;
            }
            trips::delete_bundle_uploads(&ctx.pool, args.bundle_id)
                .await
                .map_err(retry)?;
            Ok(Completion::Done)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sweep_looks_where_bundles_write() {
        let p = layout::prefix(42);
        assert_eq!(p.rsplit_once('/'), Some((RECORDINGS, "42")));
    }
}
