//! WERAN simulations run as jobs (`migrations/0012_simulations.sql`): created with
//! their job in one transaction, completed with their summary and results prefix in
//! the job's completion transaction. Their state is their job's.

use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use sqlx::{PgConnection, PgExecutor};

use crate::DbError;
use crate::queue::{self, NewJob};

/// Job kind of a simulation.
pub const SIMULATE_KIND: &str = "simulate";
/// Attempts of a simulation's job: a solver failure is permanent (the job fails at
/// once); these are for a blob store or database out of reach.
pub const SIMULATE_MAX_ATTEMPTS: i32 = 5;

/// The arguments of a `simulate` job.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimulateJob {
    pub simulation_id: i64,
}

#[derive(Debug, Clone, sqlx::FromRow)]
pub struct SimulationRecord {
    pub id: i64,
    /// The scenario as submitted (checked before it was stored).
    pub scenario: Value,
    pub job_id: Option<i64>,
    pub owner_token_id: Option<i64>,
    pub created_at: DateTime<Utc>,
    pub finished_at: Option<DateTime<Utc>>,
    /// `weran::Summary` once done.
    pub summary: Option<Value>,
    /// Where its results are once done.
    #[sqlx(flatten)]
    pub results: ResultsAt,
    /// Its ABA in the recording-store layout, once done (`None` for simulations
    /// completed before it was stored).
    #[sqlx(flatten)]
    pub aba: AbaColumns,
}

/// The columns of [`SimulationRecording`], NULL together.
#[derive(Debug, Clone, Default, sqlx::FromRow)]
pub struct AbaColumns {
    aba_digest: Option<String>,
    aba_sample_rate_hz: Option<f64>,
    aba_samples: Option<i64>,
    aba_envelope_levels: Option<i32>,
}

/// A simulation's ABA stored as one recording-store channel (channel 0 under
/// [`ResultsAt::recording_prefix`]): its samples and envelope pyramid, no spectrogram
/// pyramid.
#[derive(Debug, Clone, PartialEq)]
pub struct SimulationRecording {
    /// SHA-256 of the sample blob, hex: the recording's content identity.
    pub digest: String,
    pub sample_rate_hz: f64,
    pub n_samples: u64,
    pub envelope_levels: u32,
}

impl AbaColumns {
    /// The recording, when stored.
    pub fn recording(&self) -> Option<SimulationRecording> {
        Some(SimulationRecording {
            digest: self.aba_digest.clone()?,
            sample_rate_hz: self.aba_sample_rate_hz?,
            n_samples: u64::try_from(self.aba_samples?).ok()?,
            envelope_levels: u32::try_from(self.aba_envelope_levels?).ok()?,
        })
    }
}

/// How a done simulation's results are laid out under its results prefix.
#[derive(Debug, Clone, Copy, PartialEq, Eq, sqlx::Type)]
#[sqlx(type_name = "results_layout", rename_all = "lowercase")]
pub enum ResultsLayout {
    /// [`RESULTS_COLUMNS`] (`weran::stored`: the series and spectrum as f64 columns,
    /// rendered as CSV or JSON when asked), and the ABA recording beside it.
    Columns,
    /// Simulations done before [`ResultsLayout::Columns`]: [`SERIES_CSV`],
    /// [`SERIES_JSON`], [`SPECTRUM_CSV`] and [`SPECTRUM_JSON`], and the ABA recording in
    /// `recording/`.
    Text,
}

/// The results blob of [`ResultsLayout::Columns`].
pub const RESULTS_COLUMNS: &str = "results.f64";
/// The result files of [`ResultsLayout::Text`]: the CSVs as `squatwatch simulate`
/// writes them, and the same series and spectrum as JSON columns.
pub const SERIES_CSV: &str = "series.csv";
pub const SERIES_JSON: &str = "series.json";
pub const SPECTRUM_CSV: &str = "spectrum.csv";
pub const SPECTRUM_JSON: &str = "spectrum.json";

/// Where a simulation's results are: NULL together until it is done.
#[derive(Debug, Clone, Default, sqlx::FromRow)]
pub struct ResultsAt {
    results_prefix: Option<String>,
    results_layout: Option<ResultsLayout>,
}

impl ResultsAt {
    /// The blob folder of its results and their layout, once done.
    pub fn folder(&self) -> Option<(&str, ResultsLayout)> {
        Some((self.results_prefix.as_deref()?, self.results_layout?))
    }

    /// The recording-store prefix of its ABA (channel 0), once done.
    pub fn recording_prefix(&self) -> Option<String> {
        let (folder, layout) = self.folder()?;
        Some(match layout {
            ResultsLayout::Columns => folder.to_owned(),
            ResultsLayout::Text => format!("{folder}/recording"),
        })
    }
}

/// The blob folder of simulation `id`'s results.
pub fn results_prefix(id: i64) -> String {
    format!("simulations/{id}")
}

/// Stores a simulation and queues its job, in the caller's transaction; its id and
/// the job's.
pub async fn create(
    tx: &mut PgConnection,
    scenario: &Value,
    owner_token_id: i64,
) -> Result<(i64, i64), DbError> {
    let (id,): (i64,) = sqlx::query_as(
        "INSERT INTO simulation (scenario, owner_token_id) VALUES ($1, $2) RETURNING id",
    )
    .bind(crate::storable_json(scenario).as_ref())
    .bind(owner_token_id)
    .fetch_one(&mut *tx)
    .await?;
    let job = NewJob::new(SIMULATE_KIND, json!(SimulateJob { simulation_id: id }))
        .unique_key(format!("{SIMULATE_KIND}:{id}"))
        .max_attempts(SIMULATE_MAX_ATTEMPTS);
    let job_id = queue::enqueue(tx, &job).await?;
    sqlx::query("UPDATE simulation SET job_id = $2 WHERE id = $1")
        .bind(id)
        .bind(job_id)
        .execute(&mut *tx)
        .await?;
    Ok((id, job_id))
}

pub async fn get(db: impl PgExecutor<'_>, id: i64) -> Result<Option<SimulationRecord>, DbError> {
    Ok(sqlx::query_as::<_, SimulationRecord>(
        "SELECT id, scenario, job_id, owner_token_id, created_at, finished_at, summary, \
                results_prefix, results_layout, aba_digest, aba_sample_rate_hz, aba_samples, \
                aba_envelope_levels FROM simulation WHERE id = $1",
    )
    .bind(id)
    .fetch_optional(db)
    .await?)
}

/// How many simulations had their Green's functions from each origin.
pub async fn green_origin_counts(db: impl PgExecutor<'_>) -> Result<Vec<(String, i64)>, DbError> {
    Ok(sqlx::query_as(
        "SELECT green_origin, count(*) FROM simulation WHERE green_origin IS NOT NULL \
          GROUP BY green_origin ORDER BY green_origin",
    )
    .fetch_all(db)
    .await?)
}

/// Records a simulation's results, laid out as [`ResultsLayout::Columns`] under
/// `prefix`, in its job's completion transaction (a re-run after a crash writes the
/// same, once).
pub async fn complete(
    tx: &mut PgConnection,
    id: i64,
    summary: &Value,
    prefix: &str,
    green_origin: &str,
    aba: &SimulationRecording,
) -> Result<(), DbError> {
    let n = i64::try_from(aba.n_samples)
        .map_err(|_| DbError::Invalid(format!("simulation {id}: too many ABA samples")))?;
    sqlx::query(
        "UPDATE simulation SET summary = $2, results_prefix = $3, results_layout = $9, \
                finished_at = now(), green_origin = $4, aba_digest = $5, aba_sample_rate_hz = $6, \
                aba_samples = $7, aba_envelope_levels = $8 WHERE id = $1",
    )
    .bind(id)
    .bind(crate::storable_json(summary).as_ref())
    .bind(prefix)
    .bind(green_origin)
    .bind(&aba.digest)
    .bind(aba.sample_rate_hz)
    .bind(n)
    .bind(i32::try_from(aba.envelope_levels).unwrap_or(i32::MAX))
    .bind(ResultsLayout::Columns)
    .execute(&mut *tx)
    .await?;
    Ok(())
}
