//! The `study_reduce` job: once every case of a study has ended, its table (one row
//! per case: the axes' values, the summary figures, or why the case failed) and the
//! series of its summary plots (`weran::grid`) go to the blob store under the study's
//! prefix, and the study is marked done in the completion transaction.

use std::sync::Arc;

use db::queue::JobState;
use db::studies::{self, PLOTS_JSON, REDUCE_KIND, ReduceJob, TABLE_CSV, TABLE_JSON};
use db::{DbError, PgConnection};
use futures_util::future::BoxFuture;
use serde_json::{Value, json};
use weran::grid::{self, CaseOutcome};

use crate::{CommitResults, Completion, JobContext, JobFailure, JobHandler, Registry};

#[derive(Debug)]
pub struct ReduceStudy;

pub fn register(r: &mut Registry) {
    r.register(REDUCE_KIND, ReduceStudy);
}

struct Built {
    id: i64,
    cases: usize,
    failed: usize,
}

impl CommitResults for Built {
    fn commit<'c>(
        self: Box<Self>,
        tx: &'c mut PgConnection,
    ) -> BoxFuture<'c, Result<Option<Value>, DbError>> {
        Box::pin(async move {
            studies::complete(tx, self.id, &studies::results_prefix(self.id)).await?;
            Ok(Some(json!({
                "study_id": self.id,
                "cases": self.cases,
                "failed": self.failed,
            })))
        })
    }
}

/// The outcome of one case as the table shows it.
fn outcome(row: studies::CaseRow) -> CaseOutcome {
    let coordinates: Vec<f64> = serde_json::from_value(row.coordinates).unwrap_or_default();
    let error = match (&row.summary, row.job_state) {
        (Some(_), _) => None,
        (None, Some(JobState::Cancelled)) => Some("cancelled".to_owned()),
        (None, _) => Some(row.error.unwrap_or_else(|| "did not run".to_owned())),
    };
    CaseOutcome {
        coordinates,
        summary: row.summary,
        error,
    }
}

impl JobHandler for ReduceStudy {
    fn run(&self, ctx: Arc<JobContext>) -> BoxFuture<'static, Result<Completion, JobFailure>> {
        Box::pin(async move {
            let retry = |e: DbError| JobFailure::Retryable(format!("{REDUCE_KIND}: {e}"));
            let args: ReduceJob = db::bundles::job_args(REDUCE_KIND, &ctx.job.args)
                .map_err(|e| JobFailure::Permanent(e.to_string()))?;
            let blobs = ctx.blobs.clone().ok_or_else(|| {
                JobFailure::Permanent(format!("{REDUCE_KIND}: worker has no blob store"))
            })?;
            let Some(study) = studies::get(&ctx.pool, args.study_id)
                .await
                .map_err(retry)?
            else {
                return Ok(Completion::Done);
            };
            let axes = study.axis_names();
            let outcomes: Vec<CaseOutcome> = studies::cases(&ctx.pool, study.id)
                .await
                .map_err(retry)?
                .into_iter()
                .map(outcome)
                .collect();
            let failed = outcomes.iter().filter(|c| c.summary.is_none()).count();
            let table = grid::table_json(&axes, &outcomes);
            let csv = grid::table_csv(&table);
            let plots = grid::plots(&axes, &outcomes);
            let prefix = studies::results_prefix(study.id);
            let json_bytes = |v: &Value| serde_json::to_vec(v).unwrap_or_default();
            for (name, bytes) in [
                (TABLE_JSON, json_bytes(&table)),
                (TABLE_CSV, csv.into_bytes()),
                (PLOTS_JSON, json_bytes(&plots)),
            ] {
                blobs
                    .put(&format!("{prefix}/{name}"), bytes.into())
                    .await
                    .map_err(|e| JobFailure::Retryable(format!("{REDUCE_KIND}: {e}")))?;
            }
            Ok(Completion::Commit(Box::new(Built {
                id: study.id,
                cases: outcomes.len(),
                failed,
            })))
        })
    }
}
