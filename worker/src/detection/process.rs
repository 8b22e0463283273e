//! `process_trip`: a trip's detections with one model, in bounded memory.
//!
//! Each vertical channel is read from the recording store one window at a time
//! (`detect::detector::chunk_windows`: [`WINDOW_S`] owned plus the screen's context)
//! on a blocking thread of its own, the next window's read in flight while one is
//! detected (`window_reader`); memory is a few windows whatever the recording's length. The
//! detections of all channels are fused across axles and replace the trip's previous
//! ones in the job's completion transaction (`db::detections::commit`).

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use bundle::Rail;
use db::detections::{self, Detection as StoredDetection, ProcessJob, Processed};
use db::sites;
use db::trips::wire_name;
use detect::Class;
use detect::channel::Detection;
use detect::detector::{Coverage, Detector, WINDOW_S, chunk_windows};
use detect::sites::{KnownSite, Located, SiteOf, SiteParams, assign, site_kind};
use futures_util::future::BoxFuture;
use serde_json::{Value, json};
use tokio::runtime::Handle;

use super::window_reader::WindowReader;
use super::{load_trip, retry, sample_key};
use crate::{CommitResults, Completion, JobContext, JobFailure, JobHandler};

const KIND: &str = detections::PROCESS_KIND;

/// Processes one trip with one model.
#[derive(Debug)]
pub struct ProcessTrip {
    /// How detections cluster into sites.
    pub sites: SiteParams,
}

struct ProcessRecord {
    trip_id: i64,
    job_id: i64,
    processed: Processed,
    sites: SiteParams,
}

impl CommitResults for ProcessRecord {
    fn commit<'c>(
        self: Box<Self>,
        tx: &'c mut db::PgConnection,
    ) -> BoxFuture<'c, Result<Option<Value>, db::DbError>> {
        Box::pin(async move {
            let mut me = *self;
            if !detections::is_current(tx, me.trip_id, me.job_id).await? {
                return Ok(Some(json!({ "state": "superseded" })));
            }
            let (before, created) =
                assign_sites(tx, me.trip_id, &mut me.processed, me.sites).await?;
            let mut summary = detections::replace(tx, me.trip_id, &me.processed).await?;
            sites::refresh(tx, me.trip_id, &before, &created).await?;
            summary["sites_created"] = json!(created.len());
            Ok(Some(summary))
        })
    }
}

/// Assigns the detections of `p` to sites (`detect::sites`) under the lines' locks,
/// creating the new ones; returns the sites the trip touched before and those created
/// (for `sites::refresh` once the detections are replaced).
async fn assign_sites(
    tx: &mut db::PgConnection,
    trip_id: i64,
    p: &mut Processed,
    params: SiteParams,
) -> Result<(Vec<i64>, Vec<i64>), db::DbError> {
    let before = sites::touched_by(&mut *tx, trip_id).await?;
    let mut lines: Vec<String> = p.detections.iter().map(|d| d.line.clone()).collect();
    lines.extend(sites::lines_of(&mut *tx, trip_id, &before).await?);
    sites::lock_lines(tx, &lines).await?;
    lines.sort();
    lines.dedup();
    let mut known = Vec::new();
    for line in &lines {
        let on_line = p.detections.iter().filter(|d| &d.line == line);
        let (lo, hi) = on_line.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), d| {
            (lo.min(d.chainage_m), hi.max(d.chainage_m))
        });
        if lo > hi {
            continue;
        }
        let tol = params.tolerance_m;
        for s in sites::near(&mut *tx, line, lo - tol, hi + tol).await? {
            if let Some(rail) = rail_of(&s.rail) {
                known.push(KnownSite {
                    id: s.id,
                    line: s.line,
                    rail,
                    chainage_m: s.chainage_m,
                });
            }
        }
    }
    let located: Vec<Located<'_>> = p
        .detections
        .iter()
        .map(|d| Located {
            line: &d.line,
            rail: rail_of(&d.rail).unwrap_or(Rail::Left),
            chainage_m: d.chainage_m,
        })
        .collect();
    let (of, new) = assign(&known, &located, params);
    let kinds: Vec<String> = (0..new.len())
        .map(|k| {
            let calls = p
                .detections
                .iter()
                .zip(&of)
                .filter(|(_, o)| **o == SiteOf::New(k))
                .filter_map(|(d, _)| class_named(&d.kind));
            site_kind(calls).map_or("squat", Class::name).to_owned()
        })
        .collect();
    let rows: Vec<sites::NewSite> = new
        .iter()
        .zip(kinds)
        .map(|(s, kind)| sites::NewSite {
            line: s.line.clone(),
            rail: wire_name(&s.rail),
            chainage_m: s.chainage_m,
            kind,
        })
        .collect();
    let ids = sites::create(tx, &rows).await?;
    for (d, o) in p.detections.iter_mut().zip(&of) {
        d.site_id = match *o {
            SiteOf::Known(id) => Some(id),
            SiteOf::New(k) => ids.get(k).copied(),
        };
    }
    Ok((before, ids))
}

fn rail_of(s: &str) -> Option<Rail> {
    serde_json::from_value(json!(s)).ok()
}

fn class_named(s: &str) -> Option<Class> {
    Class::ALL.into_iter().find(|c| c.name() == s)
}

/// Latitude and longitude at `t_s`, linear between the two fixes around it that carry
/// coordinates (`fixes` in time order).
fn lat_lon_at(fixes: &[bundle::Fix], t_s: f64) -> Option<(f64, f64)> {
    let k = fixes.partition_point(|f| f.t_s <= t_s);
    let (a, b) = (
        fixes.get(k.checked_sub(1)?)?,
        fixes.get(k).or(fixes.get(k - 1))?,
    );
    let (la, oa, lb, ob) = (a.lat_deg?, a.lon_deg?, b.lat_deg?, b.lon_deg?);
    let u = if b.t_s > a.t_s {
        ((t_s - a.t_s) / (b.t_s - a.t_s)).clamp(0.0, 1.0)
    } else {
        0.0
    };
    Some((la + u * (lb - la), oa + u * (ob - oa)))
}

fn stored(d: &Detection, fixes: &[bundle::Fix]) -> StoredDetection {
    let at = lat_lon_at(fixes, d.t_s);
    StoredDetection {
        channel: i32::try_from(d.channel).unwrap_or(i32::MAX),
        t_s: d.t_s,
        line: d.place.line.clone(),
        track: d.place.track.clone(),
        chainage_m: d.place.chainage_m,
        rail: wire_name(&d.place.rail),
        kind: d.class.name().to_owned(),
        probability: d.probability,
        defect_score: d.defect_score,
        peak_aba_m_per_s2: f64::from(d.peak_m_per_s2),
        speed_m_s: d.speed_m_per_s,
        confirmed: d.confirmed,
        lat_deg: at.map(|p| p.0),
        lon_deg: at.map(|p| p.1),
        depth_m: d.size.map(|s| s.depth_m),
        depth_ln_sd: d.size.map(|s| s.depth_ln_sd),
        length_m: d.size.map(|s| s.length_m),
        length_ln_sd: d.size.map(|s| s.length_ln_sd),
        site_id: None,
    }
}

impl JobHandler for ProcessTrip {
    fn run(&self, ctx: Arc<JobContext>) -> BoxFuture<'static, Result<Completion, JobFailure>> {
        let sites_params = self.sites;
        Box::pin(async move {
            let started = Instant::now();
            let args: ProcessJob = db::bundles::job_args(KIND, &ctx.job.args)
                .map_err(|e| JobFailure::Permanent(e.to_string()))?;
            let blobs = ctx.blobs.clone().ok_or_else(|| {
                JobFailure::Permanent(format!("{KIND}: worker has no blob store"))
            })?;
            let current = detections::processing(&ctx.pool, args.trip_id)
                .await
                .map_err(|e| retry(KIND)(&e))?;
            // Superseded by a newer request, or the trip is gone: nothing to do.
            if current.is_none_or(|p| p.job_id != ctx.job.id) {
                return Ok(Completion::Done);
            }
            let Some(trip) = load_trip(&ctx.pool, args.trip_id).await? else {
                return Ok(Completion::Done);
            };
            let detector: Detector = db::models::detector(&ctx.pool, args.model_id)
                .await
                .map_err(|e| retry(KIND)(&e))?
                .ok_or_else(|| {
                    JobFailure::Permanent(format!("model {} is not trained", args.model_id))
                })
                .and_then(|v| {
                    serde_json::from_value(v).map_err(|e| {
                        JobFailure::Permanent(format!("model {}: artefact: {e}", args.model_id))
                    })
                })?;
            detector.validate().map_err(|e| {
                JobFailure::Permanent(format!("model {} cannot run here: {e}", args.model_id))
            })?;
            let loaded_s = started.elapsed().as_secs_f64();
            let fixes = trip.fixes;
            let layout = Arc::new(trip.labelled.layout);
            let fs = trip.labelled.sample_rate_hz;
            let n_samples = u64::try_from(trip.record.n_frames).unwrap_or(0);
            let channels = layout.vertical_channels();
            let detector = Arc::new(detector);
            let done = Arc::new(AtomicU64::new(0));
            let total = n_samples * channels.len() as u64;
            let mut tasks = Vec::new();
            for &ch in &channels {
                let (layout, detector, done, ctx2) =
                    (layout.clone(), detector.clone(), done.clone(), ctx.clone());
                let (blobs, key, rt) = (
                    blobs.clone(),
                    sample_key(&trip.record, ch),
                    Handle::current(),
                );
                tasks.push(tokio::task::spawn_blocking(move || {
                    let prepared = detector
                        .prepare(fs)
                        .map_err(|e| JobFailure::Permanent(format!("{KIND}: {e}")))?;
                    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
                    let window = (WINDOW_S * fs) as u64;
                    let mut found = Vec::new();
                    let windows = chunk_windows(n_samples, window, prepared.margin()).collect();
                    let mut reader = WindowReader::new(rt, blobs, key, KIND, windows);
                    while let Some((w, x)) = reader.next_window()? {
                        if ctx2.cancel.is_set() {
                            return Err(JobFailure::Stopped);
                        }
                        found.extend(
                            prepared
                                .detect(&layout, ch, &w, x)
                                .map_err(|e| JobFailure::Permanent(format!("{KIND}: {e}")))?,
                        );
                        let d = done.fetch_add(w.own.end - w.own.start, Ordering::Relaxed);
                        #[allow(clippy::cast_precision_loss)]
                        ctx2.set_progress(json!({
                            "phase": "detecting",
                            "fraction": (d + w.own.end - w.own.start) as f64 / total.max(1) as f64,
                        }));
                    }
                    Ok::<_, JobFailure>(found)
                }));
            }
            let mut all = Vec::new();
            for t in tasks {
                all.extend(t.await.map_err(|e| retry(KIND)(&e))??);
            }
            let detected_s = started.elapsed().as_secs_f64();
            let all = detector.finish(&layout, all);
            let mut by_kind = std::collections::BTreeMap::<&str, usize>::new();
            for d in &all {
                *by_kind.entry(d.class.name()).or_default() += 1;
            }
            let seconds = started.elapsed().as_secs_f64();
            let coverage = Coverage::of(&layout);
            let summary = json!({
                "model_id": args.model_id,
                "channels": channels,
                "detections": all.len(),
                "by_kind": by_kind,
                "confirmed": all.iter().filter(|d| d.confirmed).count(),
                "coverage": coverage,
                "seconds": seconds,
                // Where the time went: loading the trip and the model, reading the
                // store and detecting, fusing.
                "phases_s": {
                    "loading": loaded_s,
                    "detecting": detected_s - loaded_s,
                    "fusing": seconds - detected_s,
                },
                "real_time_factor": layout.duration_s() / seconds.max(1e-9),
            });
            Ok(Completion::Commit(Box::new(ProcessRecord {
                trip_id: args.trip_id,
                job_id: ctx.job.id,
                sites: sites_params,
                processed: Processed {
                    model_id: args.model_id,
                    summary,
                    detections: all.iter().map(|d| stored(d, &fixes)).collect(),
                },
            })))
        })
    }
}
