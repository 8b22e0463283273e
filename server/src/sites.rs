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
    #[schema(pattern = "^(confirmed|rejected)$")]
    pub verdict: String,
    /// At most 2000 characters; no control characters but line breaks and tabs.
    #[serde(default)]
    #[schema(
        max_length = 2000,
        pattern = r"^[^\u0000-\u0008\u000B-\u001F\u007F-\u009F]*$"
    )]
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

/// A feature of the GeoJSON squat map (RFC 7946: longitude first).
#[derive(Serialize)]
struct Feature<'a> {
    #[serde(rename = "type")]
    kind: &'static str,
    id: i64,
    geometry: Point,
    properties: &'a SiteView,
}

#[derive(Serialize)]
struct Point {
    #[serde(rename = "type")]
    kind: &'static str,
    coordinates: [f64; 2],
}

/// Appends one site in `format` (the separator before all but the first).
fn write_site(out: &mut Vec<u8>, format: Format, s: &SiteView, first: bool) {
    match format {
        Format::Json => {
            if !first {
                out.push(b',');
            }
            let _ = serde_json::to_writer(&mut *out, s);
        }
        Format::GeoJson => {
            let (Some(lat), Some(lon)) = (s.lat, s.lon) else {
                return;
            };
            if !first {
                out.push(b',');
            }
            let f = Feature {
                kind: "Feature",
                id: s.id,
                geometry: Point {
                    kind: "Point",
                    coordinates: [lon, lat],
                },
                properties: s,
            };
            let _ = serde_json::to_writer(&mut *out, &f);
        }
        Format::Csv => {
            let mut line = String::new();
            let _ = writeln!(
                line,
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
            out.extend_from_slice(line.as_bytes());
        }
    }
}

/// Bytes sent per chunk of a streamed map.
const CHUNK_BYTES: usize = 64 * 1024;

/// The squat map of a line section: its defect sites by km (JSON, CSV or GeoJSON),
/// written while the rows arrive.
#[utoipa::path(get, path = "/api/v1/lines/{line}/sites",
    params(("line" = String, Path),
           ("from_km" = Option<f64>, Query, description = "at most to_km"), ("to_km" = Option<f64>, Query),
           ("kind" = Option<String>, Query, pattern = "^(squat|insulated_joint|weld)$"),
           ("severity" = Option<String>, Query, pattern = "^(light|moderate|severe)$"),
           ("since" = Option<String>, Query, format = DateTime, description = "RFC 3339: last seen at or after"),
           ("verdict" = Option<String>, Query, pattern = "^(confirmed|rejected|none)$"),
           ("limit" = Option<i64>, Query, minimum = 1, maximum = 100000, description = "default 10 000"),
           ("format" = Option<String>, Query, pattern = "^(json|csv|geojson)$", description = "else by Accept; default json")),
    responses((status = 200, description = "JSON, CSV or GeoJSON (points where lat/lon are known)",
                content((SiteMap = "application/json"), (String = "text/csv"), (Object = "application/geo+json"))),
              (status = 404, body = crate::Problem, content_type = "application/problem+json"),
              (status = 422, body = crate::Problem, content_type = "application/problem+json")))]
pub async fn line_sites(
    State(state): State<AppState>,
    Path(line): Path<String>,
    RawQuery(raw): RawQuery,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    use futures_util::StreamExt;
    // An unknown line is 404 whatever the query says.
    if !sites::line_known(&state.pool, &line).await? {
        return Err(ApiError::not_found(format!("line {line:?}")));
    }
    let (mut q, format) = map_query(&line, raw.as_deref(), &headers)?;
    let limit = usize::try_from(q.limit).unwrap_or(usize::MAX);
    q.limit += 1;
    let mut head = Vec::new();
    match format {
        Format::Json => {
            let km = |m: Option<f64>| m.map_or("null".to_owned(), |m| (m / 1000.0).to_string());
            let _ = write!(
                head_string(&mut head),
                "{{\"line\":{},\"from_km\":{},\"to_km\":{},\"sites\":[",
                serde_json::to_string(&line).unwrap_or_default(),
                km(q.from_m),
                km(q.to_m)
            );
        }
        Format::GeoJson => {
            head.extend_from_slice(b"{\"type\":\"FeatureCollection\",\"features\":[")
        }
        Format::Csv => head.extend_from_slice(
            b"site_id,line,track,km,rail,kind,severity,depth_mm,length_mm,first_seen,last_seen,\
              passes_detected,passes_over,peak_aba_max_m_per_s2,verdict\n",
        ),
    }
    // The rows are read and written by a task of their own; the answer starts with the
    // first chunk, so a database out of reach is still a 503.
    let (tx, mut rx) = tokio::sync::mpsc::channel::<Result<bytes::Bytes, ApiError>>(4);
    let pool = state.pool.clone();
    tokio::spawn(async move {
        let mut rows = sites::stream(&pool, q);
        let mut buf = head;
        let (mut n, mut written) = (0usize, 0usize);
        let mut truncated = false;
        while let Some(r) = rows.next().await {
            match r {
                Ok(site) => {
                    if n == limit {
                        truncated = true;
                        break;
                    }
                    let before = buf.len();
                    write_site(&mut buf, format, &SiteView::from(site), written == 0);
                    written += usize::from(buf.len() > before);
                    n += 1;
                    if buf.len() >= CHUNK_BYTES
                        && tx.send(Ok(std::mem::take(&mut buf).into())).await.is_err()
                    {
                        return;
                    }
                }
                Err(e) => {
                    let _ = tx.send(Err(e.into())).await;
                    return;
                }
            }
        }
        match format {
            Format::Json => {
                let _ = write!(head_string(&mut buf), "],\"truncated\":{truncated}}}");
            }
            Format::GeoJson => buf.extend_from_slice(b"]}"),
            Format::Csv => {}
        }
        let _ = tx.send(Ok(buf.into())).await;
    });
    let first = match rx.recv().await {
        Some(Ok(b)) => b,
        Some(Err(e)) => return Err(e),
        None => {
            return Err(ApiError::Unavailable(
                "the squat map's query stopped".into(),
            ));
        }
    };
    let rest = futures_util::stream::unfold(rx, |mut rx| async move {
        rx.recv()
            .await
            .map(|chunk| (chunk.map_err(|e| std::io::Error::other(e.to_string())), rx))
    });
    let body = axum::body::Body::from_stream(
        futures_util::stream::once(async move { Ok::<_, std::io::Error>(first) }).chain(rest),
    );
    let content_type = match format {
        Format::Json => "application/json",
        Format::Csv => "text/csv; charset=utf-8",
        Format::GeoJson => "application/geo+json",
    };
    let mut r = body.into_response();
    r.headers_mut()
        .insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
    Ok(r)
}

/// A `fmt::Write` over a byte buffer.
fn head_string(buf: &mut Vec<u8>) -> impl std::fmt::Write + '_ {
    struct W<'a>(&'a mut Vec<u8>);
    impl std::fmt::Write for W<'_> {
        fn write_str(&mut self, s: &str) -> std::fmt::Result {
            self.0.extend_from_slice(s.as_bytes());
            Ok(())
        }
    }
    W(buf)
}

/// A site and its passes.
#[utoipa::path(get, path = "/api/v1/sites/{id}", params(("id" = i64, Path, minimum = 1, maximum = 9.0e18)),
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
#[utoipa::path(put, path = "/api/v1/sites/{id}/verdict", params(("id" = i64, Path, minimum = 1, maximum = 9.0e18)),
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
