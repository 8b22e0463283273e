//! The `simulate` job: one WERAN passage of a scenario submitted through the API. Its
//! results go to the blob store in one folder, laid out as
//! [`db::simulations::ResultsLayout::Columns`]: the series and spectrum as one blob of f64 columns
//! (`weran::stored`; the server writes the CSV and JSON from it), and its ABA as a
//! channel of the recording store beside it (samples and envelope pyramid, so tiles
//! and traces are drawn as a trip's). The summary goes to the database in the
//! completion transaction.

use std::ops::ControlFlow;
use std::sync::Arc;

use bundle::layout;
use db::simulations::{self, RESULTS_COLUMNS, SIMULATE_KIND, SimulateJob, SimulationRecording};
use db::{DbError, PgConnection};
use futures_util::future::BoxFuture;
use serde_json::{Value, json};

use crate::{CommitResults, Completion, JobContext, JobFailure, JobHandler, Registry};

/// Runs simulations with Green's functions from `green`.
#[derive(Clone)]
pub struct Simulate {
    pub green: Arc<dyn synth::GreenSource + Send + Sync>,
}

impl std::fmt::Debug for Simulate {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Simulate").finish_non_exhaustive()
    }
}

pub fn register(r: &mut Registry, green: Arc<dyn synth::GreenSource + Send + Sync>) {
    r.register(SIMULATE_KIND, Simulate { green });
}

struct Done {
    id: i64,
    summary: Value,
    green_origin: synth::GreenOrigin,
    aba: SimulationRecording,
}

impl CommitResults for Done {
    fn commit<'c>(
        self: Box<Self>,
        tx: &'c mut PgConnection,
    ) -> BoxFuture<'c, Result<Option<Value>, DbError>> {
        Box::pin(async move {
            let prefix = simulations::results_prefix(self.id);
            let origin = self.green_origin.as_str();
            simulations::complete(tx, self.id, &self.summary, &prefix, origin, &self.aba).await?;
            Ok(Some(
                json!({ "simulation_id": self.id, "green_origin": origin }),
            ))
        })
    }
}

/// A store out of reach is retried; anything else about this simulation is final.
fn transient(e: impl std::fmt::Display) -> JobFailure {
    JobFailure::Retryable(format!("{SIMULATE_KIND}: {e}"))
}

fn permanent(e: impl std::fmt::Display) -> JobFailure {
    JobFailure::Permanent(format!("{SIMULATE_KIND}: {e}"))
}

impl JobHandler for Simulate {
    fn run(&self, ctx: Arc<JobContext>) -> BoxFuture<'static, Result<Completion, JobFailure>> {
        let green_source = self.green.clone();
        Box::pin(async move {
            let args: SimulateJob =
                db::bundles::job_args(SIMULATE_KIND, &ctx.job.args).map_err(permanent)?;
            let blobs = ctx
                .blobs
                .clone()
                .ok_or_else(|| permanent("worker has no blob store"))?;
            let Some(rec) = simulations::get(&ctx.pool, args.simulation_id)
                .await
                .map_err(transient)?
            else {
                return Ok(Completion::Done);
            };
            // Checked when it was submitted; checked again, as the solver may have
            // changed since.
            let scenario: weran::Scenario =
                serde_json::from_value(rec.scenario).map_err(permanent)?;
            let valid = scenario
                .validate(&weran::RunLimits::default())
                .map_err(permanent)?;
            let ctx2 = ctx.clone();
            let (outputs, green_origin) =
                tokio::task::spawn_blocking(move || -> Result<_, JobFailure> {
                    ctx2.set_progress(json!({ "phase": "green_functions", "fraction": 0.0 }));
                    // A store out of reach is retried; a solver failure is the scenario's.
                    let (green, origin) = green_source
                        .green_from(&valid.green_inputs())
                        .map_err(transient)?;
                    let progress = |f: f64| {
                        if ctx2.cancel.is_set() {
                            return ControlFlow::Break(());
                        }
                        ctx2.set_progress(json!({ "phase": "simulating", "fraction": f }));
                        ControlFlow::Continue(())
                    };
                    let sim = weran::simulate_with(&valid, &green, &progress).map_err(|e| {
                        if ctx2.cancel.is_set() {
                            JobFailure::Stopped
                        } else {
                            permanent(e)
                        }
                    })?;
                    Ok((Outputs::of(&sim).map_err(permanent)?, origin))
                })
                .await
                .map_err(transient)??;
            let prefix = simulations::results_prefix(args.simulation_id);
            // One folder: the recording store's names (`ch0.f32`, `ch0.envN`) are not
            // the results blob's.
            let mut blobs_out = vec![
                (format!("{prefix}/{RESULTS_COLUMNS}"), outputs.results),
                (layout::sample_key(&prefix, 0), outputs.aba.samples),
            ];
            for (level, b) in (1u32..).zip(outputs.aba.envelope) {
                blobs_out.push((layout::envelope_key(&prefix, 0, level), b));
            }
            for (key, bytes) in blobs_out {
                blobs.put(&key, bytes.into()).await.map_err(transient)?;
            }
            Ok(Completion::Commit(Box::new(Done {
                id: args.simulation_id,
                summary: outputs.summary,
                green_origin,
                aba: outputs.aba.recording,
            })))
        })
    }
}

/// What a simulation stores.
struct Outputs {
    summary: Value,
    /// `weran::stored::encode`.
    results: Vec<u8>,
    aba: AbaChannel,
}

/// The ABA as one recording-store channel.
struct AbaChannel {
    /// The sample blob (f32 little-endian).
    samples: Vec<u8>,
    /// Envelope levels 1, 2, … (`bundle::store::build_envelope`).
    envelope: Vec<Vec<u8>>,
    recording: SimulationRecording,
}

impl AbaChannel {
    fn of(sample_rate_hz: f64, aba_m_per_s2: &[f64]) -> Result<Self, String> {
        use sha2::Digest;
        // The recording store holds f32, as a trip's channels (docs/recording-store.md).
        #[allow(clippy::cast_possible_truncation)]
        let x: Vec<f32> = aba_m_per_s2.iter().map(|&v| v as f32).collect();
        let mut samples = Vec::with_capacity(x.len() * bundle::store::SAMPLE_BYTES);
        bundle::store::write_samples(&x, &mut samples).map_err(|e| e.to_string())?;
        let envelope = bundle::store::build_envelope(&x);
        let recording = SimulationRecording {
            digest: hex::encode(sha2::Sha256::digest(&samples)),
            sample_rate_hz,
            n_samples: x.len() as u64,
            envelope_levels: u32::try_from(envelope.len()).map_err(|e| e.to_string())?,
        };
        Ok(Self {
            samples,
            envelope,
            recording,
        })
    }
}

impl Outputs {
    fn of(sim: &weran::Simulation) -> Result<Self, String> {
        let r = &sim.recorded;
        Ok(Outputs {
            aba: AbaChannel::of(r.sample_rate_hz, &r.aba_m_per_s2)?,
            summary: serde_json::to_value(sim.summary()).map_err(|e| e.to_string())?,
            results: weran::stored::encode(sim),
        })
    }
}
