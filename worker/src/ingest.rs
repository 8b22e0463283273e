//! The `ingest` job: validates an uploaded bundle and converts it to the recording
//! store, and the `ingest_cleanup` job that removes what the bundle no longer needs.
//! The bundle's states and transitions are `db::bundles`; this module reads, converts
//! and reports a verdict to it.
//!
//! `ingest {bundle_id}` streams the bundle's uploaded parts (read back from the blob
//! store, range by range: [`source`]) through [`bundle::validate_bundle`] on a
//! blocking thread. The sink ([`convert`]) writes, per channel `i`, under the prefix
//! `recordings/<bundle_id>/`:
//!
//! * `ch<i>.f32` and `ch<i>.env<L>` — the recording store (`docs/recording-store.md`);
//! * `ch<i>.spec<k>` — the spectrogram pyramid for tiles ([`layout`], `docs/upload.md`).
//!
//! The prefix belongs to the bundle and is referenced only once the trip row commits,
//! so it is provisional until then: on rejection every open writer is aborted (nothing
//! is committed in the store), on a duplicate digest the written blobs are deleted.
//! The verdict is written in the job's completion transaction
//! ([`bundles::record_verdict`]), which also queues `ingest_cleanup`. A fault of the
//! blob store or the database while the bundle is read ([`bundle::SourceFault`]) is
//! not a verdict: the job fails and is retried with backoff. Both jobs are idempotent:
//! a retried ingest starts from an empty prefix; cleanup tolerates missing blobs.

use std::collections::BTreeMap;
use std::io::Read;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use blob::BlobStore;
use bundle::{BundleError, BundleSource, ValidatedBundle, layout};
use db::bundles::{self, CleanupJob, FileRole, IngestJob, Verdict};
use db::uploads::{self, UploadPart};
use db::{DbError, PgConnection, trips};
use futures_util::future::BoxFuture;
use serde_json::{Value, json};
use tokio::runtime::Handle;

mod convert;
mod pace;
mod source;
mod spectro;

use convert::Converter;
pub use pace::FollowPolicy;
use source::{Follow, PartsReader, SealWait, UploadSource, UploadedFile};

use crate::{CommitResults, Completion, JobContext, JobFailure, JobHandler, Registry};

/// Registers `ingest` and `ingest_cleanup`.
pub fn register(r: &mut Registry) {
    r.register(INGEST_KIND, Ingest::default())
        .register(CLEANUP_KIND, IngestCleanup);
}

/// Job kind that validates and converts a bundle.
pub const INGEST_KIND: &str = bundles::INGEST_KIND;
/// Job kind that deletes a finished bundle's uploads (and a conversion not kept).
pub const CLEANUP_KIND: &str = bundles::CLEANUP_KIND;

/// Validates and converts one bundle.
#[derive(Debug, Clone, Default)]
pub struct Ingest {
    /// An open bundle's ingest follows its uploads while bytes keep arriving at the
    /// policy's pace (or waits for the seal, once every byte was read); past it, it
    /// stops and leaves the bundle to the ingest its seal queues.
    pub follow: FollowPolicy,
}

/// Deletes a decided bundle's uploads and a conversion not kept.
#[derive(Debug)]
pub struct IngestCleanup;

/// What the blocking validation produced.
enum Outcome {
    Accepted {
        bundle: Box<ValidatedBundle>,
        levels: Vec<(u32, u32)>,
    },
    Rejected {
        issues: Vec<bundle::Issue>,
    },
    /// An open bundle's uploads stalled, or its seal did not come: nothing was kept, and
    /// the ingest its seal queues reads the uploads whole.
    Deferred,
    /// The open bundle was decided without this ingest (rejected or a duplicate at its
    /// seal): nothing was kept.
    Superseded,
}

/// Where the bundle's bytes are: separate files, or one tar.
enum Files {
    Separate(BTreeMap<String, UploadedFile>),
    Tar(Vec<UploadPart>),
}

/// The sample rate trip.json declares, to set up the conversion before validation has
/// finished (validation itself reports a bad one).
fn declared_rate(src: &mut dyn BundleSource) -> Option<f64> {
    let r = src.open(bundle::TRIP_FILE).ok()?;
    let mut s = String::new();
    // Bounded: validation reports a larger one.
    r.take(bundle::MAX_TRIP_JSON_BYTES)
        .read_to_string(&mut s)
        .ok()?;
    let v: Value = serde_json::from_str(s.trim_start_matches('\u{feff}')).ok()?;
    v.get("sample_rate_hz")?.as_f64().filter(|f| *f > 0.0)
}

fn validate_and_convert(
    rt: Handle,
    blobs: BlobStore,
    files: Files,
    prefix: String,
    cancel: crate::CancelFlag,
    follow: Option<(Follow, i64)>,
) -> Result<Outcome, JobFailure> {
    let mut conv: Option<Converter> = None;
    let mut sink_error: Option<String> = None;
    let sample_rate: std::cell::Cell<Option<f64>> = std::cell::Cell::new(None);
    let mut sink = |ch: usize, x: &[f32]| -> std::io::Result<()> {
        if cancel.is_set() {
            return Err(std::io::Error::other("cancelled"));
        }
        let c = match &mut conv {
            Some(c) => c,
            None => {
                let fs = sample_rate
                    .get()
                    .ok_or_else(|| std::io::Error::other("no sample rate"))?;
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
    let result = match files {
        Files::Tar(parts) => {
            let reader = PartsReader::new(rt.clone(), blobs.clone(), parts, cancel.clone());
            bundle::TarSource::new(reader).and_then(|mut src| {
                sample_rate.set(declared_rate(&mut src));
                bundle::validate_bundle(&mut src, &mut sink)
            })
        }
        Files::Separate(files) => {
            let mut src = UploadSource {
                rt: rt.clone(),
                blobs: blobs.clone(),
                files,
                follow: follow.as_ref().map(|(f, _)| f.clone()),
                cancel: cancel.clone(),
            };
            sample_rate.set(declared_rate(&mut src));
            bundle::validate_bundle(&mut src, &mut sink)
        }
    };
    // Nothing of a stopped, faulted or deferred reading is a verdict. Joined before
    // the job ends, so the writers are aborted by then.
    let unkept = |conv: Option<Converter>| conv.and_then(Converter::abort);
    if cancel.is_set() {
        unkept(conv);
        return Err(JobFailure::Stopped);
    }
    if let Err(BundleError::Unavailable { file, detail }) = &result {
        unkept(conv);
        return Err(JobFailure::Retryable(format!(
            "ingest: reading {file}: {detail}"
        )));
    }
    // An open bundle's verdict waits for the seal: only then are its bytes the
    // client's (digests checked) and every one of them in.
    if let Some((f, bundle_id)) = &follow
        && !matches!(result, Err(BundleError::Sink(_)))
    {
        let wait = if f.gave_up.load(Ordering::Relaxed) {
            Ok(SealWait::Stalled)
        } else {
            source::wait_for_seal(&rt, f, *bundle_id)
        };
        let done = match wait {
            Ok(SealWait::Sealed) => None,
            Ok(SealWait::Decided) => Some(Ok(Outcome::Superseded)),
            Ok(SealWait::Stalled) => Some(Ok(Outcome::Deferred)),
            Err(e) => Some(Err(e)),
        };
        if let Some(v) = done {
            unkept(conv);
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
            Ok(Outcome::Accepted {
                bundle: Box::new(b),
                levels,
            })
        }
        Err(BundleError::Invalid(errs)) => {
            unkept(conv);
            Ok(Outcome::Rejected {
                issues: errs.errors,
            })
        }
        Err(BundleError::Sink(e)) => {
            let cause = unkept(conv);
            Err(JobFailure::Retryable(format!(
                "ingest: {}",
                cause.or(sink_error).unwrap_or_else(|| e.to_string())
            )))
        }
        Err(e @ BundleError::Unavailable { .. }) => Err(retry(e)),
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
struct IngestRecord {
    bundle_id: i64,
    job_id: i64,
    verdict: Verdict,
}

impl CommitResults for IngestRecord {
    fn commit<'c>(
        self: Box<Self>,
        tx: &'c mut PgConnection,
    ) -> BoxFuture<'c, Result<Option<Value>, DbError>> {
        Box::pin(async move {
            let summary =
                bundles::record_verdict(tx, self.bundle_id, self.job_id, self.verdict).await?;
            Ok(Some(summary))
        })
    }
}

/// A failure to retry: the database or the blob store, out of reach for now.
fn retry(e: impl std::fmt::Display) -> JobFailure {
    JobFailure::Retryable(format!("ingest: {e}"))
}

impl JobHandler for Ingest {
    fn run(&self, ctx: Arc<JobContext>) -> BoxFuture<'static, Result<Completion, JobFailure>> {
        let policy = self.follow;
        Box::pin(async move {
            let args: IngestJob = bundles::job_args(INGEST_KIND, &ctx.job.args)
                .map_err(|e| JobFailure::Permanent(e.to_string()))?;
            let blobs = ctx
                .blobs
                .clone()
                .ok_or_else(|| JobFailure::Permanent("ingest: worker has no blob store".into()))?;
            let b = bundles::get(&ctx.pool, args.bundle_id)
                .await
                .map_err(retry)?
                .ok_or_else(|| {
                    JobFailure::Permanent(format!("ingest: bundle {} not found", args.bundle_id))
                })?;
            // Decided, or another job's (this one was superseded): nothing to do.
            if b.state.is_final() || b.job_id != Some(ctx.job.id) {
                return Ok(Completion::Done);
            }
            bundles::validating(&ctx.pool, b.id, ctx.job.id)
                .await
                .map_err(retry)?;
            let parts = b
                .part_list()
                .map_err(|e| JobFailure::Permanent(e.to_string()))?;
            let mut separate = BTreeMap::new();
            let mut tar = None;
            for p in &parts {
                let stored = uploads::upload_parts(&ctx.pool, p.upload_id)
                    .await
                    .map_err(retry)?;
                if p.role == FileRole::Tar {
                    tar = Some(stored);
                } else {
                    let upload = uploads::get_upload(&ctx.pool, p.upload_id)
                        .await
                        .map_err(retry)?;
                    separate.insert(
                        p.filename.clone(),
                        UploadedFile {
                            upload_id: p.upload_id,
                            length: u64::try_from(p.length).unwrap_or(0),
                            parts: stored,
                            sha256: upload.as_ref().and_then(source::sha256_of),
                        },
                    );
                }
            }
            // An open bundle (never a tar): read its uploads as they arrive.
            let follow = if b.is_open() && tar.is_none() {
                let received = bundles::received_bytes(&ctx.pool, b.id)
                    .await
                    .map_err(retry)?;
                let f = Follow {
                    pool: ctx.pool.clone(),
                    bundle_id: b.id,
                    pace: Arc::new(pace::Pace::new(policy, received)),
                    gave_up: Arc::new(AtomicBool::new(false)),
                    cancel: ctx.cancel.clone(),
                };
                Some((f, b.id))
            } else {
                None
            };
            let files = match tar {
                Some(parts) => Files::Tar(parts),
                None => Files::Separate(separate),
            };
            ctx.set_progress(json!({ "phase": "validating" }));
            let prefix = layout::prefix(b.id);
            // The bundle is not final, so its prefix is provisional: whatever an earlier,
            // crashed attempt left there (staging files of unfinished writes) goes first.
            blobs.delete_prefix(&prefix).await.map_err(retry)?;
            let rt = Handle::current();
            let cancel = ctx.cancel.clone();
            let (blobs2, prefix2) = (blobs.clone(), prefix.clone());
            let started = std::time::Instant::now();
            let outcome = tokio::task::spawn_blocking(move || {
                validate_and_convert(rt, blobs2, files, prefix2, cancel, follow)
            })
            .await
            .map_err(retry)??;
            let bytes: i64 = parts.iter().map(|p| p.length).sum();
            tracing::info!(
                bundle = b.id,
                bytes,
                seconds = started.elapsed().as_secs_f64(),
                accepted = matches!(outcome, Outcome::Accepted { .. }),
                deferred = matches!(outcome, Outcome::Deferred),
                "bundle validated and converted"
            );
            let verdict = match outcome {
                Outcome::Superseded => return Ok(Completion::Done),
                Outcome::Deferred => Verdict::Deferred,
                Outcome::Rejected { issues } => Verdict::Rejected { issues },
                Outcome::Accepted { bundle, levels } => {
                    match trips::trip_by_digest(&ctx.pool, &bundle.digest)
                        .await
                        .map_err(retry)?
                    {
                        // The cleanup deletes this conversion.
                        Some(trip_id) => Verdict::Duplicate {
                            digest: bundle.digest.clone(),
                            trip_id,
                        },
                        None => Verdict::Trip(Box::new(new_trip(b.id, &prefix, &bundle, &levels))),
                    }
                }
            };
            Ok(Completion::Commit(Box::new(IngestRecord {
                bundle_id: b.id,
                job_id: ctx.job.id,
                verdict,
            })))
        })
    }
}

/// The folder of every bundle's prefix ([`layout::prefix`]).
const RECORDINGS: &str = "recordings";
/// The folder of every upload's parts ([`uploads::upload_folder`]).
const UPLOADS: &str = "uploads";

/// Blob folders untouched this long that nothing refers to are orphans: a recording
/// prefix no trip refers to (an ingest that crashed and was not retried), an upload
/// folder without its upload (a server that died while deleting one). A live
/// conversion or PATCH writes continuously, so its folder is always younger.
pub const ORPHAN_AGE: std::time::Duration = std::time::Duration::from_secs(3600);

/// Deletes every `recordings/<bundle>` prefix that no trip refers to and every
/// `uploads/<id>` folder whose upload is gone, when nothing was written to it for
/// `older_than`, staging files included. Returns the folders deleted.
pub async fn sweep_orphans(
    pool: &db::PgPool,
    blobs: &BlobStore,
    older_than: std::time::Duration,
) -> Result<Vec<String>, Box<dyn std::error::Error + Send + Sync>> {
    let now = std::time::SystemTime::now();
    let mut deleted = Vec::new();
    for root in [RECORDINGS, UPLOADS] {
        for (folder, newest) in blobs.folders(root).await? {
            let age = now.duration_since(newest).unwrap_or_default();
            if age < older_than {
                continue;
            }
            let in_use = match root {
                RECORDINGS => trips::prefix_in_use(pool, &folder).await?,
                _ => match folder.rsplit('/').next().map(uuid::Uuid::parse_str) {
                    Some(Ok(id)) => uploads::get_upload(pool, id).await?.is_some(),
                    // Not an upload's folder: not ours to judge.
                    _ => true,
                },
            };
            if !in_use {
                blobs.delete_prefix(&folder).await?;
                deleted.push(folder);
            }
        }
    }
    Ok(deleted)
}

impl JobHandler for IngestCleanup {
    fn run(&self, ctx: Arc<JobContext>) -> BoxFuture<'static, Result<Completion, JobFailure>> {
        Box::pin(async move {
            let args: CleanupJob = bundles::job_args(CLEANUP_KIND, &ctx.job.args)
                .map_err(|e| JobFailure::Permanent(e.to_string()))?;
            let blobs = ctx.blobs.clone().ok_or_else(|| {
                JobFailure::Permanent("ingest_cleanup: worker has no blob store".into())
            })?;
            let b = bundles::get(&ctx.pool, args.bundle_id)
                .await
                .map_err(retry)?;
            if b.as_ref().is_some_and(|b| !b.state.is_final()) {
                return Err(JobFailure::Permanent(format!(
                    "ingest_cleanup: bundle {} has no verdict yet; its uploads stay",
                    args.bundle_id
                )));
            }
            // Whole folders: they also hold the blobs of PATCH attempts never recorded.
            for id in bundles::upload_ids(&ctx.pool, args.bundle_id)
                .await
                .map_err(retry)?
            {
                blobs
                    .delete_prefix(&uploads::upload_folder(id))
                    .await
                    .map_err(retry)?;
            }
            // A conversion not kept (rejected, duplicate, failed, superseded): no trip
            // refers to the bundle's prefix.
            let prefix = layout::prefix(args.bundle_id);
            if !trips::prefix_in_use(&ctx.pool, &prefix)
                .await
                .map_err(retry)?
            {
                blobs.delete_prefix(&prefix).await.map_err(retry)?;
            }
            bundles::delete_uploads(&ctx.pool, args.bundle_id)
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
    fn the_sweep_looks_where_bundles_and_uploads_write() {
        let p = layout::prefix(42);
        assert_eq!(p.rsplit_once('/'), Some((RECORDINGS, "42")));
        let id = uuid::Uuid::new_v4();
        let f = uploads::upload_folder(id);
        assert_eq!(f.rsplit_once('/'), Some((UPLOADS, id.to_string().as_str())));
        assert!(uploads::part_key(id, 0, uuid::Uuid::new_v4()).starts_with(&format!("{f}/")));
    }
}
