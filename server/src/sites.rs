//! Defect sites: the squat map of a line section, a site with its pass history, and
//! engineers' verdicts. The sites are `db::sites`; this module checks requests and
//! answers HTTP.
//!
//! * `GET /api/v1/lines/{line}/sites?from_km=&to_km=&kind=&severity=&since=&verdict=&limit=`
//!   — JSON, CSV (`Accept: text/csv` or `format=csv`) or GeoJSON
//!   (`Accept: application/geo+json` or `format=geojson`: the sites whose position is
//!   known, as points).
//! * `GET /api/v1/sites/{id}` — a site and its passes (the growth trend).
//! * `PUT /api/v1/sites/{id}/verdict` — `{verdict: confirmed | rejected, comment}`.

use std::fmt::Write as _;

use axum::Json;
use axum::extract::{Path, RawQuery, State};
use axum::http::{HeaderMap, HeaderValue, header};
use axum::response::{IntoResponse, Response};
use chrono::{DateTime, Utc};
use db::sites::{self, PassRecord, SiteQuery, SiteRecord, Verdict};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::detections::csv_field;
use crate::error::positive_id;
use crate::{ApiError, AppState, ProblemItem};

/// Default and largest number of sites in one answer.
const DEFAULT_LIMIT: i64 = 10_000;
const MAX_LIMIT: i64 = 100_000;
/// Longest verdict comment, characters.
const MAX_COMMENT: usize = 2000;

/// A site, in engineering units.
#[derive(Debug, Serialize, ToSchema)]
pub struct SiteView {
    pub id: i64,
    pub line: String,
    pub track: Option<String>,
    pub km: f64,
    /// left or right (towards increasing km).
    pub rail: String,
    pub lat: Option<f64>,
    pub lon: Option<f64>,
    /// squat, insulated_joint or weld: what most detections called it.
    pub kind: String,
    /// light, moderate or severe (squats with an estimated size).
    pub severity: Option<String>,
    /// Estimated depth of a squat, mm, with its one-σ range.
    pub depth_mm: Option<f64>,
    pub depth_mm_1sigma: Option<[f64; 2]>,
    /// Estimated length along the rail, mm, with its one-σ range.
    pub length_mm: Option<f64>,
    pub length_mm_1sigma: Option<[f64; 2]>,
    pub first_seen: Option<DateTime<Utc>>,
    pub last_seen: Option<DateTime<Utc>>,
    /// Processed trips that detected it / that ran over it.
    pub passes_detected: i32,
    pub passes_over: i32,
    pub peak_aba_max_m_per_s2: Option<f64>,
    /// confirmed or rejected, by an engineer.
    pub verdict: Option<String>,
    pub verdict_comment: Option<String>,
    pub verdict_at: Option<DateTime<Utc>>,
}

fn range(v: Option<f64>, ln_sd: Option<f64>) -> Option<[f64; 2]> {
    let (v, s) = (v?, ln_sd?);
    Some([v * (-s).exp(), v * s.exp()])
}

impl From<SiteRecord> for SiteView {
    fn from(s: SiteRecord) -> Self {
        let mm = |m: Option<f64>| m.map(|v| v * 1e3);
        Self {
            id: s.id,
            line: s.line,
            track: s.track,
            km: s.chainage_m / 1000.0,
            rail: s.rail,
            lat: s.lat_deg,
            lon: s.lon_deg,
            kind: s.kind,
            severity: s.severity,
            depth_mm: mm(s.depth_m),
            depth_mm_1sigma: range(mm(s.depth_m), s.depth_ln_sd),
            length_mm: mm(s.length_m),
            length_mm_1sigma: range(mm(s.length_m), s.length_ln_sd),
            first_seen: s.first_seen,
            last_seen: s.last_seen,
            passes_detected: s.passes_detected,
            passes_over: s.passes_over,
            peak_aba_max_m_per_s2: s.peak_aba_max_m_per_s2,
            verdict: s.verdict,
            verdict_comment: s.verdict_comment,
            verdict_at: s.verdict_at,
        }
    }
}

/// The squat map of a line section.
#[derive(Debug, Serialize, ToSchema)]
pub struct SiteMap {
    pub line: String,
    pub from_km: Option<f64>,
    pub to_km: Option<f64>,
    pub sites: Vec<SiteView>,
    /// More sites match than `limit`: narrow the section.
    pub truncated: bool,
}

/// A site with its passes.
#[derive(Debug, Serialize, ToSchema)]
pub struct SiteDetail {
    pub site: SiteView,
    /// Every processed trip over the site, oldest first.
    pub passes: Vec<PassView>,
}

/// One processed trip over a site.
#[derive(Debug, Serialize, ToSchema)]
pub struct PassView {
    pub trip_id: i64,
    pub seen_at: DateTime<Utc>,
    /// Detections of the trip at the site (0: passed, not detected).
    pub detections: i32,
    pub peak_aba_m_per_s2: Option<f64>,
}

impl From<PassRecord> for PassView {
    fn from(p: PassRecord) -> Self {
        Self {
            trip_id: p.trip_id,
            seen_at: p.seen_at,
            detections: p.detections,
            peak_aba_m_per_s2: p.peak_aba_m_per_s2,
        }
    }
}

/// `PUT /api/v1/sites/{id}/verdict` body.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct VerdictRequest {
    /// confirmed or rejected.
    pub verdict: String,
    #[serde(default)]
    pub comment: Option<String>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Format {
    Json,
    Csv,
    GeoJson,
}

/// The query of the squat map, checked whole.
fn map_query(
    line: &str,
    raw: Option<&str>,
    headers: &HeaderMap,
) -> Result<(SiteQuery, Format), ApiError> {
    let accept = headers
        .get(header::ACCEPT)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    let mut format = if accept.contains("text/csv") {
        Format::Csv
    } else if accept.contains("application/geo+json") {
        Format::GeoJson
    } else {
        Format::Json
    };
    let mut q = SiteQuery {
        line: line.to_owned(),
        limit: DEFAULT_LIMIT,
        ..SiteQuery::default()
    };
    let mut errors = Vec::new();
    let mut bad = |key: &str, reason: String| {
        errors.push(ProblemItem {
            location: format!("query.{key}"),
            reason,
        });
    };
    for (key, value) in form_urlencoded::parse(raw.unwrap_or("").as_bytes()) {
        let (key, value) = (key.as_ref(), value.as_ref());
        let km = |v: &str| v.parse::<f64>().ok().filter(|k| k.is_finite());
        match key {
            "from_km" => match km(value) {
                Some(k) => q.from_m = Some(k * 1000.0),
                None => bad(key, format!("{value:?} is not a number of km")),
            },
            "to_km" => match km(value) {
                Some(k) => q.to_m = Some(k * 1000.0),
                None => bad(key, format!("{value:?} is not a number of km")),
            },
            "kind" => match value {
                "squat" | "insulated_joint" | "weld" => q.kind = Some(value.to_owned()),
                _ => bad(key, format!("{value:?} is not squat, insulated_joint or weld")),
            },
            "severity" => match value {
                "light" | "moderate" | "severe" => q.severity = Some(value.to_owned()),
                _ => bad(key, format!("{value:?} is not light, moderate or severe")),
            },
            "verdict" => match value {
                "confirmed" | "rejected" | "none" => q.verdict = Some(value.to_owned()),
                _ => bad(key, format!("{value:?} is not confirmed, rejected or none")),
            },
            "since" => match DateTime::parse_from_rfc3339(value) {
                Ok(t) => q.since = Some(t.with_timezone(&Utc)),
                Err(_) => bad(key, format!("{value:?} is not an RFC 3339 time")),
            },
            "limit" => match value.parse::<i64>() {
                Ok(v) if (1..=MAX_LIMIT).contains(&v) => q.limit = v,
                _ => bad(key, format!("{value:?} is not a whole number in 1..={MAX_LIMIT}")),
            },
            "format" => match value {
                "json" => format = Format::Json,
                "csv" => format = Format::Csv,
                "geojson" => format = Format::GeoJson,
                _ => bad(key, format!("{value:?} is not json, csv or geojson")),
            },
            _ => bad(
                key,
                "unknown parameter (known: from_km, to_km, kind, severity, since, verdict, limit, format)"
                    .into(),
            ),
        }
    }
    if let (Some(a), Some(b)) = (q.from_m, q.to_m)
        && a > b
    {
        bad(
            "from_km",
            format!("{} km is beyond to_km {} km", a / 1000.0, b / 1000.0),
        );
    }
    if errors.is_empty() {
        Ok((q, format))
    } else {
        Err(ApiError::invalid(errors))
    }
}

fn opt<T: std::fmt::Display>(v: Option<T>) -> String {
    v.map(|v| v.to_string()).unwrap_or_default()
}

/// The squat map of a line section: its defect sites by km (JSON, CSV or GeoJSON).
#[utoipa::path(get, path = "/api/v1/lines/{line}/sites",
    params(("line" = String, Path),
           ("from_km" = Option<f64>, Query), ("to_km" = Option<f64>, Query),
           ("kind" = Option<String>, Query, description = "squat, insulated_joint or weld"),
           ("severity" = Option<String>, Query, description = "light, moderate or severe"),
           ("since" = Option<String>, Query, description = "RFC 3339: last seen at or after"),
           ("verdict" = Option<String>, Query, description = "confirmed, rejected or none"),
           ("limit" = Option<i64>, Query), ("format" = Option<String>, Query, description = "json, csv or geojson")),
    responses((status = 200, body = SiteMap),
              (status = 200, content_type = "text/csv"),
              (status = 200, content_type = "application/geo+json"),
              (status = 404, body = crate::Problem, content_type = "application/problem+json"),
              (status = 422, body = crate::Problem, content_type = "application/problem+json")))]
pub async fn line_sites(
    State(state): State<AppState>,
    Path(line): Path<String>,
    RawQuery(raw): RawQuery,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let (mut q, format) = map_query(&line, raw.as_deref(), &headers)?;
    if !sites::line_known(&state.pool, &line).await? {
        return Err(ApiError::not_found(format!("line {line:?}")));
    }
    let limit = q.limit;
    q.limit = limit + 1;
    let mut rows = sites::list(&state.pool, &q).await?;
    let truncated = rows.len() as i64 > limit;
    rows.truncate(usize::try_from(limit).unwrap_or(usize::MAX));
    let views: Vec<SiteView> = rows.into_iter().map(SiteView::from).collect();
    match format {
        Format::Json => Ok(Json(SiteMap {
            line,
            from_km: q.from_m.map(|m| m / 1000.0),
            to_km: q.to_m.map(|m| m / 1000.0),
            sites: views,
            truncated,
        })
        .into_response()),
        Format::Csv => {
            let mut out = String::from(
                "site_id,line,track,km,rail,kind,severity,depth_mm,length_mm,first_seen,last_seen,\
                 passes_detected,passes_over,peak_aba_max_m_per_s2,verdict\n",
            );
            for s in &views {
                let _ = writeln!(
                    out,
                    "{},{},{},{:.4},{},{},{},{},{},{},{},{},{},{},{}",
                    s.id,
                    csv_field(&s.line),
                    csv_field(s.track.as_deref().unwrap_or("")),
                    s.km,
                    s.rail,
                    s.kind,
                    opt(s.severity.as_deref()),
                    opt(s.depth_mm.map(|v| format!("{v:.2}"))),
                    opt(s.length_mm.map(|v| format!("{v:.1}"))),
                    opt(s.first_seen.map(|t| t.to_rfc3339())),
                    opt(s.last_seen.map(|t| t.to_rfc3339())),
                    s.passes_detected,
                    s.passes_over,
                    opt(s.peak_aba_max_m_per_s2.map(|v| format!("{v:.1}"))),
                    opt(s.verdict.as_deref()),
                );
            }
            let mut r = out.into_response();
            r.headers_mut().insert(
                header::CONTENT_TYPE,
                HeaderValue::from_static("text/csv; charset=utf-8"),
            );
            Ok(r)
        }
        Format::GeoJson => {
            let features: Vec<serde_json::Value> = views
                .iter()
                .filter_map(|s| {
                    let (lat, lon) = (s.lat?, s.lon?);
                    let props = serde_json::to_value(s).ok()?;
                    Some(serde_json::json!({
                        "type": "Feature",
                        "id": s.id,
                        // RFC 7946: longitude first.
                        "geometry": {"type": "Point", "coordinates": [lon, lat]},
                        "properties": props,
                    }))
                })
                .collect();
            let body = serde_json::json!({"type": "FeatureCollection", "features": features});
            let mut r = Json(body).into_response();
            r.headers_mut().insert(
                header::CONTENT_TYPE,
                HeaderValue::from_static("application/geo+json"),
            );
            Ok(r)
        }
    }
}

/// A site and its passes.
#[utoipa::path(get, path = "/api/v1/sites/{id}", params(("id" = i64, Path)),
    responses((status = 200, body = SiteDetail),
              (status = 404, body = crate::Problem, content_type = "application/problem+json")))]
pub async fn get_site(
    State(state): State<AppState>,
    Path(raw): Path<String>,
) -> Result<Json<SiteDetail>, ApiError> {
    let id = positive_id(&raw, "site")?;
    let s = sites::get(&state.pool, id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("site {id}")))?;
    let passes = sites::passes(&state.pool, id).await?;
    Ok(Json(SiteDetail {
        site: s.into(),
        passes: passes.into_iter().map(PassView::from).collect(),
    }))
}

/// An engineer's verdict on a site; confirmed and rejected sites label training data.
#[utoipa::path(put, path = "/api/v1/sites/{id}/verdict", params(("id" = i64, Path)),
    request_body = VerdictRequest,
    responses((status = 200, body = SiteView),
              (status = 404, body = crate::Problem, content_type = "application/problem+json"),
              (status = 422, body = crate::Problem, content_type = "application/problem+json")))]
pub async fn put_verdict(
    State(state): State<AppState>,
    Path(raw): Path<String>,
    body: Result<Json<VerdictRequest>, axum::extract::rejection::JsonRejection>,
) -> Result<Json<SiteView>, ApiError> {
    let id = positive_id(&raw, "site")?;
    let Json(req) = body.map_err(|e| ApiError::invalid_at("body", e.body_text()))?;
    let verdict = match req.verdict.as_str() {
        "confirmed" => Verdict::Confirmed,
        "rejected" => Verdict::Rejected,
        v => {
            return Err(ApiError::invalid_at(
                "body.verdict",
                format!("{v:?} is not confirmed or rejected"),
            ));
        }
    };
    if let Some(c) = &req.comment {
        if c.chars().count() > MAX_COMMENT {
            return Err(ApiError::invalid_at(
                "body.comment",
                format!("longer than {MAX_COMMENT} characters"),
            ));
        }
        if c.chars()
            .any(|ch| ch.is_control() && ch != '\n' && ch != '\t')
        {
            return Err(ApiError::invalid_at(
                "body.comment",
                "control characters other than line breaks and tabs",
            ));
        }
    }
    let s = sites::set_verdict(&state.pool, id, verdict, req.comment.as_deref())
        .await?
        .ok_or_else(|| ApiError::not_found(format!("site {id}")))?;
    Ok(Json(s.into()))
}
