//! `train_model`: a model from its dataset definition (`detect::dataset::DatasetDef`).
//!
//! The uploaded trips it names are read back from the recording store one channel at
//! a time; its campaigns are generated with `synth` here, run by run, so a model is
//! reproducible from its definition (`synth` is byte-reproducible from the seed and
//! the training deterministic). The artefact, its provenance and the training report
//! are written in the job's completion transaction (`db::models::finish_trained`).
//! The report holds leave-one-defect-out for the trips' measured defects (the seed's
//! test, at most [`MAX_LEFT_OUT`] of them).

use std::borrow::Cow;
use std::collections::HashMap;
use std::collections::hash_map::Entry;
use std::sync::Arc;
use std::time::Instant;

use db::models::{self, TrainJob, Trained};
use detect::candidates::ScreenParams;
use detect::dataset::{DatasetDef, SiteVerdict, TrainingSet};
use detect::detector::Detector;
use detect::sites::SiteParams;
use detect::{Class, DetectError};
use futures_util::future::BoxFuture;
use serde_json::{Value, json};

use super::{load_trip, retry, sample_key};
use crate::{CommitResults, Completion, JobContext, JobFailure, JobHandler};

const KIND: &str = models::TRAIN_KIND;

/// Measured defects held out one at a time after training (each costs a refit: about
/// 4 s on 18 000 rows on a 2-core machine); beyond it, the first in group order.
pub const MAX_LEFT_OUT: usize = 100;

/// A measured defect of the dataset's trips: its group and how it is named.
struct Measured {
    group: u64,
    id: String,
    kind: &'static str,
    trips: Vec<i64>,
}

/// Trains one model.
pub struct TrainModel {
    /// Green's functions for the dataset's campaigns.
    pub green: Arc<dyn synth::GreenSource + Send + Sync>,
    /// Verdicts apply within a site's tolerance.
    pub sites: SiteParams,
}

impl std::fmt::Debug for TrainModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("TrainModel")
    }
}

struct TrainRecord {
    model_id: i64,
    job_id: i64,
    trained: Trained,
}

impl CommitResults for TrainRecord {
    fn commit<'c>(
        self: Box<Self>,
        tx: &'c mut db::PgConnection,
    ) -> BoxFuture<'c, Result<Option<Value>, db::DbError>> {
        Box::pin(async move {
            let s = models::finish_trained(tx, self.model_id, self.job_id, &self.trained).await?;
            Ok(Some(s))
        })
    }
}

/// The engineers' verdicts on the sites of the lines trip `trip_id` ran on.
async fn verdicts_on(pool: &db::PgPool, trip_id: i64) -> Result<Vec<SiteVerdict>, JobFailure> {
    let kind = "reading verdicts";
    let lines = db::sites::lines_of(pool, trip_id, &[])
        .await
        .map_err(|e| retry(kind)(&e))?;
    let mut out = Vec::new();
    for line in lines {
        for s in db::sites::with_verdicts(pool, &line)
            .await
            .map_err(|e| retry(kind)(&e))?
        {
            let (Ok(rail), Some(class)) = (
                serde_json::from_value::<bundle::Rail>(json!(s.rail)),
                Class::ALL.into_iter().find(|c| c.name() == s.kind),
            ) else {
                continue;
            };
            out.push(SiteVerdict {
                site_id: s.id,
                line: s.line,
                rail,
                chainage_m: s.chainage_m,
                kind: class,
                confirmed: s.verdict.as_deref() == Some("confirmed"),
            });
        }
    }
    Ok(out)
}

/// A refusal of the data themselves: retrying cannot help.
fn refused(e: &DetectError) -> JobFailure {
    match e {
        DetectError::Cancelled => JobFailure::Stopped,
        e => JobFailure::Permanent(format!("{KIND}: {e}")),
    }
}

impl JobHandler for TrainModel {
    fn run(&self, ctx: Arc<JobContext>) -> BoxFuture<'static, Result<Completion, JobFailure>> {
        let green = self.green.clone();
        let site_params = self.sites;
        Box::pin(async move {
            let started = Instant::now();
            let args: TrainJob = db::bundles::job_args(KIND, &ctx.job.args)
                .map_err(|e| JobFailure::Permanent(e.to_string()))?;
            let Some(model) = models::get(&ctx.pool, args.model_id)
                .await
                .map_err(|e| retry(KIND)(&e))?
            else {
                return Ok(Completion::Done);
            };
            if model.state != models::ModelState::Training || model.job_id != Some(ctx.job.id) {
                return Ok(Completion::Done);
            }
            let def: DatasetDef = serde_json::from_value(model.dataset.clone())
                .map_err(|e| JobFailure::Permanent(format!("{KIND}: dataset definition: {e}")))?;
            if let Some(i) = def.issues().first() {
                return Err(JobFailure::Permanent(format!(
                    "{KIND}: dataset `{}`: {}",
                    i.field, i.reason
                )));
            }
            let screen = ScreenParams::default();
            let channel_params = def.channel_params();
            let params = def.train_params();
            // Only the `none` rows training uses are kept (`TrainingSet`'s docs).
            let mut set = TrainingSet::with_none_cap(params.max_none_patches);
            let mut trips_read = Vec::new();
            // The same defect in several trips is one group: one entry, its trips listed.
            let mut measured: Vec<Measured> = Vec::new();
            let mut measured_at: HashMap<u64, usize> = HashMap::new();
            // Uploaded trips, one channel at a time from the recording store.
            for (k, &trip_id) in def.trips.iter().enumerate() {
                ctx.set_progress(json!({
                    "phase": "reading trips", "done": k, "total": def.trips.len()
                }));
                let Some(trip) = load_trip(&ctx.pool, trip_id).await? else {
                    return Err(JobFailure::Permanent(format!(
                        "{KIND}: dataset `trips[{k}]`: trip {trip_id} does not exist"
                    )));
                };
                let blobs = ctx.blobs.clone().ok_or_else(|| {
                    JobFailure::Permanent(format!("{KIND}: worker has no blob store"))
                })?;
                let keys: Vec<(usize, String)> = trip
                    .labelled
                    .layout
                    .vertical_channels()
                    .into_iter()
                    .map(|ch| (ch, sample_key(&trip.record, ch)))
                    .collect();
                let n = u64::try_from(trip.record.n_frames).unwrap_or(0);
                let mut labelled = trip.labelled;
                let verdicts = verdicts_on(&ctx.pool, trip_id).await?;
                let applied = labelled.apply_verdicts(&verdicts, site_params.tolerance_m);
                let n_defects = labelled.defects.len();
                for d in &labelled.defects {
                    let group = detect::dataset::defect_group(d);
                    match measured_at.entry(group) {
                        Entry::Occupied(at) => measured[*at.get()].trips.push(trip_id),
                        Entry::Vacant(at) => {
                            at.insert(measured.len());
                            measured.push(Measured {
                                group,
                                id: d.id.clone(),
                                kind: d.kind.name(),
                                trips: vec![trip_id],
                            });
                        }
                    }
                }
                let rt = tokio::runtime::Handle::current();
                set = tokio::task::spawn_blocking(move || {
                    // One channel in memory at a time, read when the set asks for it.
                    // A fault of the store is retried; the set's own errors are not.
                    let mut store_fault: Option<JobFailure> = None;
                    let added = {
                        let mut next = |ch: usize| -> Result<Cow<'static, [f32]>, DetectError> {
                            let read = keys
                                .iter()
                                .find(|(c, _)| *c == ch)
                                .ok_or_else(|| {
                                    JobFailure::Permanent(format!(
                                        "{KIND}: channel {ch} not stored"
                                    ))
                                })
                                .and_then(|(_, key)| {
                                    let bytes =
                                        rt.block_on(blobs.get(key)).map_err(|e| retry(KIND)(&e))?;
                                    bundle::store::read_samples(&bytes, 0, n).map_err(|e| {
                                        JobFailure::Permanent(format!(
                                            "{KIND}: recording store {key}: {e}"
                                        ))
                                    })
                                });
                            read.map(Cow::Owned).map_err(|f| {
                                let message = format!("{f:?}");
                                store_fault = Some(f);
                                DetectError::Dataset(message)
                            })
                        };
                        set.add_trip(&labelled, screen, &channel_params, &mut next)
                    };
                    match (added, store_fault) {
                        (Ok(()), _) => Ok(set),
                        (Err(_), Some(fault)) => Err(fault),
                        (Err(e), None) => Err(refused(&e)),
                    }
                })
                .await
                .map_err(|e| retry(KIND)(&e))??;
                trips_read.push(json!({
                    "trip_id": trip_id,
                    "digest": trip.record.digest,
                    "defects": n_defects,
                    "verdicts": applied,
                }));
            }
            // Campaigns, generated run by run.
            let mut campaigns_read = Vec::new();
            let runs_total: usize = def.campaigns.iter().map(|c| c.runs.len()).sum();
            let mut runs_done = 0;
            for (ci, campaign) in def.campaigns.iter().enumerate() {
                let g = synth::Generator::new(campaign.clone()).map_err(|e| {
                    JobFailure::Permanent(format!("{KIND}: dataset `campaigns[{ci}]`: {e}"))
                })?;
                let g = Arc::new(g);
                for r in 0..campaign.runs.len() {
                    ctx.set_progress(json!({
                        "phase": "generating campaigns", "done": runs_done, "total": runs_total
                    }));
                    let (g2, green2, ctx2) = (g.clone(), green.clone(), ctx.clone());
                    set = tokio::task::spawn_blocking(move || {
                        let cancel = || ctx2.cancel.is_set();
                        let green: &dyn synth::GreenSource = green2.as_ref();
                        set.add_campaign_run(&g2, ci, r, green, &cancel, screen, &channel_params)
                            .map(|()| set)
                    })
                    .await
                    .map_err(|e| retry(KIND)(&e))?
                    .map_err(|e| refused(&e))?;
                    runs_done += 1;
                }
                campaigns_read.push(json!({
                    "index": ci, "name": campaign.name, "seed": campaign.seed,
                    "runs": campaign.runs.len(),
                }));
            }
            let mut studies_read = Vec::new();
            for (si, st) in def.studies.iter().enumerate() {
                let (next, read) = add_study(&ctx, set, si, *st, screen, &channel_params).await?;
                set = next;
                studies_read.push(read);
            }
            let rows = set.rows_per_class();
            let none_channel_km = set.none_channel_km();
            let none_screened = set.none_rows_screened();
            let ctx2 = ctx.clone();
            let (detector, report, left_out) = tokio::task::spawn_blocking(move || {
                let hook = |p: detect::train::Progress| {
                    ctx2.set_progress(json!({
                        "phase": "training", "fits_done": p.fits_done,
                        "fits_total": p.fits_total, "iteration": p.iteration,
                    }));
                    !ctx2.cancel.is_set()
                };
                let (detector, report) =
                    Detector::train(&set, screen, channel_params, &params, &hook)?;
                measured.sort_by_key(|m| m.group);
                let groups: Vec<u64> = measured
                    .iter()
                    .take(MAX_LEFT_OUT)
                    .map(|m| m.group)
                    .collect();
                let held = detector.leave_one_defect_out(&set, &params, &groups, &|done| {
                    ctx2.set_progress(json!({
                        "phase": "leave-one-defect-out", "done": done, "total": groups.len(),
                    }));
                    !ctx2.cancel.is_set()
                })?;
                Ok::<_, DetectError>((detector, report, leave_out_report(&measured, &held)))
            })
            .await
            .map_err(|e| retry(KIND)(&e))?
            .map_err(|e| refused(&e))?;
            let per_class: serde_json::Map<String, Value> = Class::ALL
                .iter()
                .map(|c| (c.name().to_owned(), json!(rows[c.index()])))
                .collect();
            let provenance = json!({
                "feature": detector.model.feature,
                "trips": trips_read,
                "campaigns": campaigns_read,
                "studies": studies_read,
                "patches_per_class": per_class,
                "none_channel_km": none_channel_km,
                "none_patches_screened": none_screened,
                "seconds": started.elapsed().as_secs_f64(),
            });
            let trained = Trained {
                detector: serde_json::to_value(&detector)
                    .map_err(|e| JobFailure::Permanent(format!("{KIND}: {e}")))?,
                provenance,
                report: {
                    let mut r = serde_json::to_value(&report)
                        .map_err(|e| JobFailure::Permanent(format!("{KIND}: {e}")))?;
                    r["leave_one_defect_out"] = left_out;
                    r
                },
            };
            Ok(Completion::Commit(Box::new(TrainRecord {
                model_id: args.model_id,
                job_id: ctx.job.id,
                trained,
            })))
        })
    }
}

/// Adds the cases of study `st` (number `index` in its dataset) that ran, each read
/// from the recording store and labelled by its scenario (`detect::simulated`); the
/// set, and the study's provenance: cases used and left out, and the rows they gave.
async fn add_study(
    ctx: &Arc<JobContext>,
    mut set: TrainingSet,
    index: usize,
    st: detect::dataset::DatasetStudy,
    screen: ScreenParams,
    params: &detect::channel::ChannelParams,
) -> Result<(TrainingSet, Value), JobFailure> {
    let field = format!("{KIND}: dataset `studies[{index}]`");
    let blobs = ctx
        .blobs
        .clone()
        .ok_or_else(|| JobFailure::Permanent(format!("{KIND}: worker has no blob store")))?;
    let cases = db::studies::training_cases(&ctx.pool, st.study_id)
        .await
        .map_err(|e| retry(KIND)(&e))?;
    if cases.is_empty() {
        return Err(JobFailure::Permanent(format!(
            "{field}: study {} has no cases",
            st.study_id
        )));
    }
    let before = set.rows_per_class();
    let total = cases.len();
    let mut used = 0usize;
    for (k, case) in cases.into_iter().enumerate() {
        ctx.set_progress(json!({
            "phase": "reading studies", "study": index, "done": k, "total": total
        }));
        if ctx.cancel.is_set() {
            return Err(JobFailure::Stopped);
        }
        if !case.done {
            continue;
        }
        let (Some(rec), Some(prefix)) = (case.aba.recording(), case.results.recording_prefix())
        else {
            return Err(JobFailure::Permanent(format!(
                "{field}: case {} has no stored ABA",
                case.case_index
            )));
        };
        let scenario: weran::Scenario = serde_json::from_value(case.scenario).map_err(|e| {
            JobFailure::Permanent(format!("{field}: case {}: scenario: {e}", case.case_index))
        })?;
        let key = bundle::layout::sample_key(&prefix, 0);
        let bytes = blobs.get(&key).await.map_err(|e| retry(KIND)(&e))?;
        let aba = bundle::store::read_samples(&bytes, 0, rec.n_samples)
            .map_err(|e| JobFailure::Permanent(format!("{KIND}: recording store {key}: {e}")))?;
        let case_index = u32::try_from(case.case_index).unwrap_or(0);
        let params = *params;
        set = tokio::task::spawn_blocking(move || {
            let p = detect::simulated::SimulatedPassage {
                study_id: st.study_id,
                case_index,
                scenario: &scenario,
                sample_rate_hz: rec.sample_rate_hz,
                aba_m_per_s2: &aba,
            };
            set.add_simulated_passage(&p, st.noise(), screen, &params)
                .map(|()| set)
        })
        .await
        .map_err(|e| retry(KIND)(&e))?
        .map_err(|e| refused(&e))?;
        used += 1;
    }
    let after = set.rows_per_class();
    // Defect rows are all kept; `none` rows may be displaced by later ones (the cap).
    let rows: serde_json::Map<String, Value> = Class::ALL
        .iter()
        .filter(|c| **c != Class::None)
        .map(|c| {
            (
                c.name().to_owned(),
                json!(after[c.index()].saturating_sub(before[c.index()])),
            )
        })
        .collect();
    Ok((
        set,
        json!({
            "study_id": st.study_id, "cases": total, "cases_used": used,
            "cases_left_out": total - used,
            "noise_rms_m_per_s2": st.noise_rms_m_per_s2, "seed": st.seed,
            "defect_patches": rows,
        }),
    ))
}

/// The report's leave-one-defect-out: each held-out measured defect with its passages'
/// calls, and how many of the measured defects were held out.
fn leave_out_report(measured: &[Measured], held: &[detect::leave_out::HeldOut]) -> Value {
    let by_group: HashMap<u64, &Measured> = measured.iter().map(|m| (m.group, m)).collect();
    let defects: Vec<Value> = held
        .iter()
        .filter_map(|h| {
            let m = by_group.get(&h.group)?;
            let called: serde_json::Map<String, Value> = Class::ALL
                .iter()
                .map(|c| (c.name().to_owned(), json!(h.called[c.index()])))
                .collect();
            let (hits, passages) = h.hits();
            Some(json!({
                "id": m.id, "kind": m.kind, "trips": m.trips,
                "passages": passages, "hits": hits, "called": called,
            }))
        })
        .collect();
    json!({
        "measured_defects": measured.len(),
        "held_out": defects.len(),
        "limit": MAX_LEFT_OUT,
        "defects": defects,
    })
}
