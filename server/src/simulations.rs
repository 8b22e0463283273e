//! `/api/v1/simulations`: one WERAN passage of a scenario (`docs/weran-scenario.md`)
//! run by a worker; its state, progress and summary; its series (decimated for plotting
//! on request) and ABA spectrum as JSON or CSV (`docs/simulations.md`); its ABA's
//! spectrogram tiles and trace, drawn as a trip channel's (`tiles`), so one viewer
//! shows simulated and measured signals.

use axum::Json;
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use chrono::{DateTime, Utc};
use db::simulations::{
    self, RESULTS_COLUMNS, ResultsLayout, SERIES_CSV, SERIES_JSON, SPECTRUM_CSV, SPECTRUM_JSON,
    SimulationRecord,
};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use utoipa::{IntoParams, ToSchema};

use crate::access::Caller;
use crate::error::positive_id;
use crate::tiles::{
    RecordedChannel, TileGeometry, TileQuery, TracePositions, TraceQuery, tile_of, trace_of,
};
use crate::{ApiError, AppState, ProblemItem};

mod columns;

/// A simulation as clients see it.
#[derive(Debug, Serialize, ToSchema)]
pub struct SimulationView {
    pub id: i64,
    /// queued, running, done, failed or cancelled.
    pub state: String,
    pub job_id: Option<i64>,
    /// `{phase, fraction}` while running.
    #[schema(value_type = Option<Object>)]
    pub progress: Option<Value>,
    /// The passage's key figures once done (`weran::Summary`: peak force and ABA,
    /// loss of contact, time step, …).
    #[schema(value_type = Option<Object>)]
    pub summary: Option<Value>,
    /// Why it failed.
    pub error: Option<String>,
    pub created_at: DateTime<Utc>,
    pub finished_at: Option<DateTime<Utc>>,
    /// The scenario as submitted.
    #[schema(value_type = Object)]
    pub scenario: Value,
    /// Where its results are, once done.
    pub links: Option<SimulationLinks>,
    /// The ABA as a recording (one channel), once done: what its tiles and trace
    /// draw, in the geometry of a trip's.
    pub recording: Option<SimulationRecordingView>,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct SimulationLinks {
    pub series: String,
    pub series_csv: String,
    pub spectrum: String,
    pub spectrum_csv: String,
    /// Tile URL template: `{z}` and `{x}` replaced (as a trip channel's tiles).
    pub tiles: Option<String>,
    /// Trace URL (`?t0_s=&t1_s=&px=` as a trip channel's).
    pub trace: Option<String>,
}

/// A simulation's ABA as a recording.
#[derive(Debug, Serialize, ToSchema)]
pub struct SimulationRecordingView {
    pub sample_rate_hz: f64,
    pub n_samples: u64,
    pub duration_s: f64,
    pub tiles: TileGeometry,
}

fn state_of(rec: &SimulationRecord, job: Option<&db::queue::JobRecord>) -> &'static str {
    if rec.summary.is_some() {
        return "done";
    }
    crate::error::job_phase(job)
}

async fn view(state: &AppState, rec: SimulationRecord) -> Result<SimulationView, ApiError> {
    let job = match rec.job_id {
        Some(j) => db::queue::get(&state.pool, j).await?,
        None => None,
    };
    let st = state_of(&rec, job.as_ref());
    let error = (st == "failed" || st == "cancelled")
        .then(|| {
            job.as_ref()
                .and_then(|j| j.error_history().last().map(|e| e.error.clone()))
                .or_else(|| (st == "cancelled").then(|| "cancelled".to_owned()))
        })
        .flatten();
    let base = format!("/api/v1/simulations/{}", rec.id);
    let recording = rec.aba.recording();
    Ok(SimulationView {
        id: rec.id,
        state: st.into(),
        job_id: rec.job_id,
        progress: if st == "running" {
            job.as_ref().and_then(|j| j.progress.clone())
        } else {
            None
        },
        links: rec.summary.as_ref().map(|_| SimulationLinks {
            series: format!("{base}/series"),
            series_csv: format!("{base}/series?format=csv"),
            spectrum: format!("{base}/spectrum"),
            spectrum_csv: format!("{base}/spectrum?format=csv"),
            tiles: recording
                .as_ref()
                .map(|_| format!("{base}/tiles/{{z}}/{{x}}.png")),
            trace: recording.as_ref().map(|_| format!("{base}/trace")),
        }),
        recording: recording.map(|r| {
            #[allow(clippy::cast_precision_loss)]
            let duration_s = r.n_samples as f64 / r.sample_rate_hz;
            SimulationRecordingView {
                sample_rate_hz: r.sample_rate_hz,
                n_samples: r.n_samples,
                duration_s,
                tiles: crate::tiles::geometry(r.sample_rate_hz, r.n_samples),
            }
        }),
        summary: rec.summary,
        error,
        created_at: rec.created_at,
        finished_at: rec.finished_at,
        scenario: rec.scenario,
    })
}

/// Every finding of a scenario, located under `body`.
fn scenario_issues(raw: &Value) -> Result<(), ApiError> {
    let scenario: weran::Scenario = crate::error::parse_at(raw, "body")?;
    match scenario.validate(&weran::RunLimits::default()) {
        Ok(_) => Ok(()),
        Err(weran::ScenarioError::Invalid(fields)) => Err(ApiError::invalid(
            fields
                .into_iter()
                .map(|f| ProblemItem {
                    location: format!("body.{}", f.path),
                    reason: f.message,
                })
                .collect(),
        )),
        Err(e) => Err(ApiError::invalid_at("body", e.to_string())),
    }
}

/// Runs one scenario: 202 with the simulation queued. Every finding of the scenario is
/// a 422 naming its field, and nothing is queued.
#[utoipa::path(post, path = "/api/v1/simulations", request_body(content = Object, description = "a WERAN scenario (docs/weran-scenario.md); every field has a default"),
    responses((status = 202, body = SimulationView)))]
pub async fn create_simulation(
    State(state): State<AppState>,
    caller: Caller,
    body: Result<Json<Value>, axum::extract::rejection::JsonRejection>,
) -> Result<(StatusCode, Json<SimulationView>), ApiError> {
    let Json(mut raw) = body.map_err(|e| ApiError::invalid_at("body", e.body_text()))?;
    if !raw.is_object() {
        return Err(ApiError::invalid_at("body", "a scenario is a JSON object"));
    }
    crate::track_fits::resolve_fitted_track(&state, &mut raw, "body").await?;
    scenario_issues(&raw)?;
    let mut tx = state.pool.begin().await.map_err(db::DbError::from)?;
    let (id, _job) = simulations::create(&mut tx, &raw, caller.token_id).await?;
    tx.commit().await.map_err(db::DbError::from)?;
    let rec = find(&state, id).await?;
    Ok((StatusCode::ACCEPTED, Json(view(&state, rec).await?)))
}

async fn find(state: &AppState, id: i64) -> Result<SimulationRecord, ApiError> {
    simulations::get(&state.pool, id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("simulation {id}")))
}

/// A simulation's state, progress, summary and the links to its results.
#[utoipa::path(get, path = "/api/v1/simulations/{id}", params(("id" = i64, Path, minimum = 1, maximum = 9.0e18)),
    responses((status = 200, body = SimulationView),
              (status = 404, body = crate::Problem, content_type = "application/problem+json")))]
pub async fn get_simulation(
    State(state): State<AppState>,
    Path(raw): Path<String>,
) -> Result<Json<SimulationView>, ApiError> {
    let id = positive_id(&raw, "simulation")?;
    let rec = find(&state, id).await?;
    Ok(Json(view(&state, rec).await?))
}

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct SeriesQuery {
    /// `json` (default) or `csv` (the columns of `squatwatch simulate`'s series.csv).
    #[param(pattern = "^(csv|json)$")]
    pub format: Option<String>,
    /// At most this many samples (JSON only): each run of consecutive samples is
    /// represented by its one of largest |ABA|, so the peaks survive.
    #[param(minimum = 2, maximum = 10000000)]
    pub max_points: Option<usize>,
}

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct SpectrumQuery {
    /// `json` (default) or `csv`.
    #[param(pattern = "^(csv|json)$")]
    pub format: Option<String>,
}

/// Whether `format` (a `csv` or `json` query parameter) asks for CSV.
pub(crate) fn wants_csv(format: Option<&str>) -> Result<bool, ApiError> {
    match format {
        None | Some("json") => Ok(false),
        Some("csv") => Ok(true),
        Some(v) => Err(ApiError::invalid_at(
            "query.format",
            format!("{v:?} is not csv or json"),
        )),
    }
}

/// The results folder of a simulation that is done and their layout; 409 while it is
/// not.
async fn results_of(state: &AppState, raw: &str) -> Result<(String, ResultsLayout), ApiError> {
    let id = positive_id(raw, "simulation")?;
    let rec = find(state, id).await?;
    match rec.results.folder() {
        Some((p, layout)) => Ok((p.to_owned(), layout)),
        None => {
            let v = view(state, rec).await?;
            Err(ApiError::Conflict(format!(
                "simulation {id} is {}: no results",
                v.state
            )))
        }
    }
}

/// A stored result as the answer, with its content type.
pub(crate) fn stored(content_type: &'static str, bytes: bytes::Bytes) -> Response {
    let mut r = bytes.into_response();
    r.headers_mut()
        .insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
    r
}

/// The recorded series: time, position, contact force, wheel and rail displacement,
/// ABA at the recording rate, as JSON columns (SI) or CSV.
#[utoipa::path(get, path = "/api/v1/simulations/{id}/series", params(("id" = i64, Path, minimum = 1, maximum = 9.0e18), SeriesQuery),
    responses((status = 200, description = "JSON columns {sample_rate_hz, t_s, x_m, contact_force_n, wheel_displacement_m, rail_displacement_m, aba_m_per_s2}, or CSV: t_s,x_m,contact_force_kn,wheel_displacement_um,rail_displacement_um,aba_m_per_s2",
                content((Object = "application/json"), (String = "text/csv"))),
              (status = 404, body = crate::Problem, content_type = "application/problem+json"),
              (status = 409, body = crate::Problem, content_type = "application/problem+json", description = "not done yet")))]
pub async fn get_series(
    State(state): State<AppState>,
    Path(raw): Path<String>,
    q: Result<Query<SeriesQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Response, ApiError> {
    let Query(q) = q.map_err(|e| ApiError::invalid_at("query", e.body_text()))?;
    let csv = wants_csv(q.format.as_deref())?;
    if let Some(n) = q.max_points
        && !(2..=10_000_000).contains(&n)
    {
        return Err(ApiError::invalid_at("query.max_points", "2 to 10000000"));
    }
    if csv && q.max_points.is_some() {
        return Err(ApiError::invalid_at(
            "query.max_points",
            "the CSV is the whole series; decimate the JSON",
        ));
    }
    let (prefix, layout) = results_of(&state, &raw).await?;
    if layout == ResultsLayout::Columns {
        let results = results_blob(&state, &prefix).await?;
        return match (csv, q.max_points) {
            (true, _) => Ok(results.series_csv()),
            (false, None) => Ok(results.series_json()),
            (false, Some(max)) => results.series_json_decimated(max).await,
        };
    }
    if csv {
        let b = state.blobs.get(&format!("{prefix}/{SERIES_CSV}")).await?;
        return Ok(stored("text/csv; charset=utf-8", b));
    }
    let b = state.blobs.get(&format!("{prefix}/{SERIES_JSON}")).await?;
    let Some(max) = q.max_points else {
        return Ok(stored("application/json", b));
    };
    let mut series: serde_json::Map<String, Value> = serde_json::from_slice(&b)
        .map_err(|e| ApiError::Db(db::DbError::Invalid(format!("{prefix}: series: {e}"))))?;
    let aba: Vec<f64> = series
        .get("aba_m_per_s2")
        .and_then(Value::as_array)
        .map(|a| a.iter().filter_map(Value::as_f64).collect())
        .unwrap_or_default();
    let keep = peak_preserving(&aba, max);
    for v in series.values_mut() {
        if let Value::Array(a) = v {
            let kept: Vec<Value> = keep.iter().filter_map(|&i| a.get(i).cloned()).collect();
            *a = kept;
        }
    }
    Ok(Json(Value::Object(series)).into_response())
}

/// The results blob under `prefix` ([`ResultsLayout::Columns`]), its header checked.
async fn results_blob(state: &AppState, prefix: &str) -> Result<columns::Results, ApiError> {
    columns::Results::open(&state.blobs, format!("{prefix}/{RESULTS_COLUMNS}")).await
}

/// Indices of at most `max` samples of `y`, in order: `y` cut into runs of
/// `ceil(n / max)` consecutive samples, each represented by its sample of largest
/// |y| (so every peak survives a decimation for plotting).
fn peak_preserving(y: &[f64], max: usize) -> Vec<usize> {
    if y.len() <= max {
        return (0..y.len()).collect();
    }
    let run = y.len().div_ceil(max.max(1));
    y.chunks(run)
        .enumerate()
        .map(|(c, chunk)| {
            let best = chunk
                .iter()
                .enumerate()
                .max_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))
                .map_or(0, |(i, _)| i);
            c * run + best
        })
        .collect()
}

/// The ABA spectrum (Welch, one-sided PSD) as JSON columns or CSV.
#[utoipa::path(get, path = "/api/v1/simulations/{id}/spectrum", params(("id" = i64, Path, minimum = 1, maximum = 9.0e18), SpectrumQuery),
    responses((status = 200, description = "JSON columns {frequency_hz, psd_m2_per_s4_per_hz}, or CSV: frequency_hz,psd_m2_per_s4_per_hz",
                content((Object = "application/json"), (String = "text/csv"))),
              (status = 404, body = crate::Problem, content_type = "application/problem+json"),
              (status = 409, body = crate::Problem, content_type = "application/problem+json", description = "not done yet")))]
pub async fn get_spectrum(
    State(state): State<AppState>,
    Path(raw): Path<String>,
    q: Result<Query<SpectrumQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Response, ApiError> {
    let Query(q) = q.map_err(|e| ApiError::invalid_at("query", e.body_text()))?;
    let csv = wants_csv(q.format.as_deref())?;
    let (prefix, layout) = results_of(&state, &raw).await?;
    if layout == ResultsLayout::Columns {
        return results_blob(&state, &prefix).await?.spectrum(csv).await;
    }
    Ok(if csv {
        let b = state.blobs.get(&format!("{prefix}/{SPECTRUM_CSV}")).await?;
        stored("text/csv; charset=utf-8", b)
    } else {
        let b = state
            .blobs
            .get(&format!("{prefix}/{SPECTRUM_JSON}"))
            .await?;
        stored("application/json", b)
    })
}

/// A done simulation's ABA as a recorded channel, and the simulation's id and
/// scenario; 409 while it is not done, or when it was done before its ABA was stored
/// as a recording.
async fn recorded_aba(
    state: &AppState,
    raw: &str,
) -> Result<(RecordedChannel, i64, Value), ApiError> {
    let id = positive_id(raw, "simulation")?;
    let rec = find(state, id).await?;
    let (Some(aba), Some(prefix)) = (rec.aba.recording(), rec.results.recording_prefix()) else {
        let st = view(state, rec).await?.state;
        return Err(ApiError::Conflict(if st == "done" {
            format!(
                "simulation {id} was run before its ABA was stored as a recording: run it again"
            )
        } else {
            format!("simulation {id} is {st}: no recording")
        }));
    };
    let channel = RecordedChannel {
        digest: aba.digest,
        prefix,
        ch: 0,
        sample_rate_hz: aba.sample_rate_hz,
        n_samples: aba.n_samples,
        spectro_levels: 0,
        spectro_base_frames: 0,
        envelope_levels: aba.envelope_levels,
    };
    Ok((channel, id, rec.scenario))
}

/// Where simulation `id`'s passage starts and how fast it goes (its trace's fixes).
fn passage_of(id: i64, scenario: Value) -> Result<TracePositions, ApiError> {
    let scenario: weran::Scenario = serde_json::from_value(scenario).map_err(|e| {
        ApiError::Db(db::DbError::Invalid(format!(
            "simulation {id}: scenario: {e}"
        )))
    })?;
    Ok(TracePositions::Passage {
        line: "simulation",
        start_m: scenario.run.start_m,
        speed_m_s: scenario.speed_kmh / 3.6,
    })
}

/// One spectrogram tile of the ABA, as a trip channel's (`docs/upload.md`).
#[utoipa::path(get, path = "/api/v1/simulations/{id}/tiles/{z}/{x}.png",
    params(("id" = i64, Path, minimum = 1, maximum = 9.0e18), ("z" = u32, Path, minimum = 0, maximum = 63), ("x" = String, Path, description = "tile index then .png", pattern = r"^[0-9]{1,19}\.png$"),
           ("band" = Option<String>, Query, description = "lo-hi Hz, 0 <= lo < hi <= Nyquist", pattern = r"^[0-9]{1,6}(\.[0-9]{1,6})?-[0-9]{1,6}(\.[0-9]{1,6})?$"),
           ("cmap" = Option<String>, Query, description = "viridis or inferno", pattern = "^(viridis|inferno)$")),
    responses((status = 200, content_type = "image/png"), (status = 304),
              (status = 400, body = crate::Problem, content_type = "application/problem+json", description = "the query string does not parse (a `cmap` not in the list, a repeated key)"),
              (status = 404, body = crate::Problem, content_type = "application/problem+json"),
              (status = 409, body = crate::Problem, content_type = "application/problem+json", description = "not done yet"),
              (status = 422, body = crate::Problem, content_type = "application/problem+json")))]
pub async fn get_tile(
    State(state): State<AppState>,
    Path((raw, z_raw, x_raw)): Path<(String, String, String)>,
    Query(q): Query<TileQuery>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    // A tile needs no positions: the scenario is not parsed.
    let (channel, _, _) = recorded_aba(&state, &raw).await?;
    tile_of(&state, &channel, &z_raw, &x_raw, &q, &headers).await
}

/// The ABA trace of a window, as a trip channel's; its position fixes are the
/// window's ends on the scenario's track (line `simulation`).
#[utoipa::path(get, path = "/api/v1/simulations/{id}/trace",
    params(("id" = i64, Path, minimum = 1, maximum = 9.0e18), ("t0_s" = f64, Query, minimum = 0), ("t1_s" = f64, Query, minimum = 0), ("px" = u64, Query, minimum = 1, maximum = 20000)),
    responses((status = 200, body = crate::tiles::TraceView), (status = 304),
              (status = 400, body = crate::Problem, content_type = "application/problem+json", description = "the query string does not parse (a repeated key)"),
              (status = 404, body = crate::Problem, content_type = "application/problem+json"),
              (status = 409, body = crate::Problem, content_type = "application/problem+json", description = "not done yet"),
              (status = 422, body = crate::Problem, content_type = "application/problem+json")))]
pub async fn get_trace(
    State(state): State<AppState>,
    Path(raw): Path<String>,
    Query(q): Query<TraceQuery>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let (channel, id, scenario) = recorded_aba(&state, &raw).await?;
    trace_of(&state, &channel, &q, &headers, passage_of(id, scenario)?).await
}

#[cfg(test)]
mod tests {
    use super::peak_preserving;

    /// At most `max` indices, strictly increasing, and the global peak among them; all
    /// of them when the series is short enough.
    #[test]
    fn decimation_keeps_the_peaks_within_the_bound() {
        let y: Vec<f64> = (0..10_007)
            .map(|i| (f64::from(i) * 0.37).sin() * if i == 7_777 { 50.0 } else { 1.0 })
            .collect();
        for max in [2, 3, 100, 999, 10_006] {
            let k = peak_preserving(&y, max);
            assert!(k.len() <= max && !k.is_empty(), "{max}: {}", k.len());
            assert!(k.windows(2).all(|w| w[0] < w[1]), "{max}: ordered");
            assert!(k.contains(&7_777), "{max}: the peak survives");
        }
        assert_eq!(peak_preserving(&y, 20_000).len(), y.len());
    }
}
