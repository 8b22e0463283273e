//! The `fit_track` job: a track fitted to a measured receptance (`weran::fit`), its
//! result and the fitted track written in the completion transaction.

use std::sync::Arc;

use db::track_fits::{self, FIT_KIND, FitJob};
use db::{DbError, PgConnection};
use futures_util::future::BoxFuture;
use serde_json::{Value, json};
use weran::fit::{self, FitError, FitRequest, Measured};

use crate::{CommitResults, Completion, JobContext, JobFailure, JobHandler, Registry};

#[derive(Debug)]
pub struct FitTrack;

pub fn register(r: &mut Registry) {
    r.register(FIT_KIND, FitTrack);
}

struct Fitted {
    id: i64,
    result: Value,
    track: Value,
}

impl CommitResults for Fitted {
    fn commit<'c>(
        self: Box<Self>,
        tx: &'c mut PgConnection,
    ) -> BoxFuture<'c, Result<Option<Value>, DbError>> {
        Box::pin(async move {
            track_fits::complete(tx, self.id, &self.result, &self.track).await?;
            Ok(Some(json!({ "fit_id": self.id })))
        })
    }
}

fn permanent(e: impl std::fmt::Display) -> JobFailure {
    JobFailure::Permanent(format!("{FIT_KIND}: {e}"))
}

impl JobHandler for FitTrack {
    fn run(&self, ctx: Arc<JobContext>) -> BoxFuture<'static, Result<Completion, JobFailure>> {
        Box::pin(async move {
            let args: FitJob = db::bundles::job_args(FIT_KIND, &ctx.job.args).map_err(permanent)?;
            let Some(rec) = track_fits::get(&ctx.pool, args.fit_id)
                .await
                .map_err(|e| JobFailure::Retryable(format!("{FIT_KIND}: {e}")))?
            else {
                return Ok(Completion::Done);
            };
            let req: FitRequest = serde_json::from_value(rec.request).map_err(permanent)?;
            let data: Vec<Measured> = serde_json::from_value(rec.measured).map_err(permanent)?;
            let ctx2 = ctx.clone();
            let (result, track) = tokio::task::spawn_blocking(move || {
                let start = req.start().map_err(|e| {
                    permanent(
                        e.iter()
                            .map(ToString::to_string)
                            .collect::<Vec<_>>()
                            .join("; "),
                    )
                })?;
                ctx2.set_progress(json!({ "phase": "fitting" }));
                let fit = fit::fit_track(&start, req.excitation, &data, &req.fit, &|| {
                    ctx2.cancel.is_set()
                })
                .map_err(|e| match e {
                    FitError::Cancelled => JobFailure::Stopped,
                    other => permanent(other),
                })?;
                let track = fit::fitted_spec(&req.track, &fit.params);
                Ok::<_, JobFailure>((
                    serde_json::to_value(&fit).map_err(permanent)?,
                    serde_json::to_value(&track).map_err(permanent)?,
                ))
            })
            .await
            .map_err(|e| JobFailure::Retryable(format!("{FIT_KIND}: {e}")))??;
            Ok(Completion::Commit(Box::new(Fitted {
                id: args.fit_id,
                result,
                track,
            })))
        })
    }
}
