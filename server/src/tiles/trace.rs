//! ABA traces of a [`RecordedChannel`]: raw samples zoomed in, min/max envelope entries
//! zoomed out, with the position fixes of the same window.

use axum::Json;
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use bundle::layout;
use db::trips;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::{MAX_TRACE_PX, RecordedChannel, bad, etag_of, immutable, not_modified};
use crate::{ApiError, AppState, ProblemItem};

/// Trace query.
#[derive(Debug, Deserialize)]
pub struct TraceQuery {
    pub t0_s: Option<String>,
    pub t1_s: Option<String>,
    pub px: Option<String>,
}

/// A position fix at the JSON boundary.
#[derive(Debug, Serialize, ToSchema)]
pub struct FixView {
    pub t_s: f64,
    pub line: String,
    pub km: f64,
    pub speed_kmh: f64,
}

/// An ABA trace window.
#[derive(Debug, Serialize, ToSchema)]
pub struct TraceView {
    pub t0_s: f64,
    pub t1_s: f64,
    /// First sample index of the window.
    pub first_sample: u64,
    /// 0: `samples` holds raw samples; L >= 1: `min`/`max` per envelope entry of 16^L samples.
    pub level: u32,
    /// Time of the first point (sample or entry start), s.
    pub first_t_s: f64,
    /// Time between points, s.
    pub step_s: f64,
    /// Raw samples, m/s² (level 0).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub samples: Vec<f32>,
    /// Envelope minima, m/s² (level >= 1).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub min: Vec<f32>,
    /// Envelope maxima, m/s² (level >= 1).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub max: Vec<f32>,
    /// Position fixes covering the window (one either side included).
    pub position: Vec<FixView>,
}

/// Where a trace's position fixes come from.
#[derive(Debug, Clone)]
pub(crate) enum TracePositions {
    /// A trip's position fixes.
    Trip(i64),
    /// A simulated passage: at `start_m` on the track at t = 0, at `speed_m_s`; its
    /// fixes are the window's ends, on the line `line`.
    Passage {
        line: &'static str,
        start_m: f64,
        speed_m_s: f64,
    },
}

/// The trace of a window of `rec`, with the position fixes `positions` gives.
pub(crate) async fn trace_of(
    state: &AppState,
    rec: &RecordedChannel,
    q: &TraceQuery,
    headers: &HeaderMap,
    positions: TracePositions,
) -> Result<Response, ApiError> {
    let mut errors = Vec::new();
    let mut num = |raw: &Option<String>, loc: &str| -> Option<f64> {
        match raw.as_deref().map(str::parse::<f64>) {
            Some(Ok(v)) if v.is_finite() => Some(v),
            _ => {
                errors.push(ProblemItem {
                    location: format!("query.{loc}"),
                    reason: "required finite number".into(),
                });
                None
            }
        }
    };
    let t0 = num(&q.t0_s, "t0_s");
    let t1 = num(&q.t1_s, "t1_s");
    let px = num(&q.px, "px");
    let (Some(t0), Some(t1), Some(px)) = (t0, t1, px) else {
        return Err(ApiError::BadRequest {
            detail: "invalid trace parameters".into(),
            errors,
        });
    };
    #[allow(clippy::cast_precision_loss)]
    let max_px = MAX_TRACE_PX as f64;
    let duration_s = rec.duration_s();
    if !(t1 > t0 && t0 >= 0.0 && t0 < duration_s) {
        return Err(bad(
            "query.t1_s",
            format!("need 0 <= t0_s < duration {duration_s} s and t1_s > t0_s"),
        ));
    }
    if !(1.0..=max_px).contains(&px) || px.fract() != 0.0 {
        return Err(bad("query.px", format!("an integer in 1..={MAX_TRACE_PX}")));
    }
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let px = px as u64;
    let etag = etag_of(&rec.digest, &format!("c{}-trace-{t0}-{t1}-{px}", rec.ch));
    if not_modified(headers, &etag) {
        return Ok(immutable(StatusCode::NOT_MODIFIED.into_response(), &etag));
    }
    let fs = rec.sample_rate_hz;
    let n = rec.n_samples;
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let a = ((t0 * fs).floor() as u64).min(n);
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let b = ((t1 * fs).ceil() as u64).min(n).max(a + 1).min(n);
    let count = b - a;
    let level = bundle::store::level_for_window(count, px).min(rec.envelope_levels);
    let ch = rec.ch;
    let mut view = TraceView {
        t0_s: t0,
        t1_s: t1,
        first_sample: a,
        level,
        first_t_s: 0.0,
        step_s: 0.0,
        samples: vec![],
        min: vec![],
        max: vec![],
        position: vec![],
    };
    let store_err =
        |e: bundle::store::StoreError| ApiError::Unavailable(format!("recording store: {e}"));
    if level == 0 {
        let raw = state
            .blobs
            .get_range_uncached(&layout::sample_key(&rec.prefix, ch), a * 4..b * 4)
            .await?;
        view.samples = bundle::store::read_samples(&raw, 0, count).map_err(store_err)?;
        #[allow(clippy::cast_precision_loss)]
        {
            view.first_t_s = a as f64 / fs;
        }
        view.step_s = 1.0 / fs;
    } else {
        let (e0, ne) = bundle::store::entries_covering(a, count, level);
        let len = bundle::store::level_len(n, level);
        let ne = ne.min(len - e0);
        let raw = state
            .blobs
            .get_range_uncached(
                &layout::envelope_key(&rec.prefix, ch, level),
                e0 * 8..(e0 + ne) * 8,
            )
            .await?;
        let entries = bundle::store::read_envelope(&raw, 0, ne).map_err(store_err)?;
        let per = bundle::store::samples_per_entry(level);
        #[allow(clippy::cast_precision_loss)]
        {
            view.first_t_s = (e0 * per) as f64 / fs;
            view.step_s = per as f64 / fs;
        }
        view.min = entries.iter().map(|m| m.min).collect();
        view.max = entries.iter().map(|m| m.max).collect();
    }
    view.position = match positions {
        TracePositions::Trip(trip_id) => trips::trip_positions(&state.pool, trip_id, t0, t1)
            .await?
            .into_iter()
            .map(|p| FixView {
                t_s: p.t_s,
                line: p.line,
                km: p.chainage_m / 1000.0,
                speed_kmh: p.speed_m_s * 3.6,
            })
            .collect(),
        TracePositions::Passage {
            line,
            start_m,
            speed_m_s,
        } => [t0, t1.min(duration_s)]
            .into_iter()
            .map(|t_s| FixView {
                t_s,
                line: line.into(),
                km: (start_m + speed_m_s * t_s) / 1000.0,
                speed_kmh: speed_m_s * 3.6,
            })
            .collect(),
    };
    Ok(immutable(Json(view).into_response(), &etag))
}
