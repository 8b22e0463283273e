//! `/metrics` in the Prometheus text format (version 0.0.4): HTTP request counts and
//! latency histograms per route, and job counts per state read from the database at
//! scrape time (so every server reports the same, whatever process ran the jobs).

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::Mutex;
use std::time::Duration;

use axum::extract::State;
use axum::http::header;
use axum::response::IntoResponse;

use crate::{ApiError, AppState};

/// Upper bounds of the latency histogram buckets, in seconds.
const BUCKETS_S: [f64; 10] = [0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 1.0, 5.0];

#[derive(Debug, Default)]
struct Series {
    count: u64,
    sum_s: f64,
    buckets: [u64; BUCKETS_S.len()],
}

#[derive(Debug, Default)]
pub struct HttpMetrics {
    series: Mutex<BTreeMap<(String, String, u16), Series>>,
}

impl HttpMetrics {
    pub fn observe(&self, method: &str, route: &str, status: u16, elapsed: Duration) {
        let s = elapsed.as_secs_f64();
        if let Ok(mut m) = self.series.lock() {
            let e = m
                .entry((method.to_string(), route.to_string(), status))
                .or_default();
            e.count += 1;
            e.sum_s += s;
            for (b, le) in e.buckets.iter_mut().zip(BUCKETS_S) {
                if s <= le {
                    *b += 1;
                }
            }
        }
    }

    fn render_into(&self, out: &mut String) {
        let Ok(m) = self.series.lock() else { return };
        out.push_str("# HELP squatwatch_http_requests_total HTTP requests served.\n# TYPE squatwatch_http_requests_total counter\n");
        for ((method, route, status), s) in m.iter() {
            let _ = writeln!(
                out,
                "squatwatch_http_requests_total{{method=\"{method}\",route=\"{}\",status=\"{status}\"}} {}",
                escape(route),
                s.count
            );
        }
        out.push_str("# HELP squatwatch_http_request_duration_seconds HTTP request latency.\n# TYPE squatwatch_http_request_duration_seconds histogram\n");
        for ((method, route, status), s) in m.iter() {
            let labels = format!(
                "method=\"{method}\",route=\"{}\",status=\"{status}\"",
                escape(route)
            );
            for (b, le) in s.buckets.iter().zip(BUCKETS_S) {
                let _ = writeln!(
                    out,
                    "squatwatch_http_request_duration_seconds_bucket{{{labels},le=\"{le}\"}} {b}"
                );
            }
            let _ = writeln!(
                out,
                "squatwatch_http_request_duration_seconds_bucket{{{labels},le=\"+Inf\"}} {}",
                s.count
            );
            let _ = writeln!(
                out,
                "squatwatch_http_request_duration_seconds_sum{{{labels}}} {}",
                s.sum_s
            );
            let _ = writeln!(
                out,
                "squatwatch_http_request_duration_seconds_count{{{labels}}} {}",
                s.count
            );
        }
    }
}

fn escape(v: &str) -> String {
    v.replace('\\', "\\\\")
        .replace('"', "\\\"")
        .replace('\n', "\\n")
}

pub async fn render(State(state): State<AppState>) -> Result<impl IntoResponse, ApiError> {
    let mut out = String::new();
    out.push_str(
        "# HELP squatwatch_jobs Jobs in the queue by state.\n# TYPE squatwatch_jobs gauge\n",
    );
    for (s, n) in db::queue::state_counts(&state.pool).await? {
        let name = serde_json::to_value(s)
            .ok()
            .and_then(|v| v.as_str().map(str::to_string))
            .unwrap_or_default();
        let _ = writeln!(out, "squatwatch_jobs{{state=\"{name}\"}} {n}");
    }
    out.push_str(
        "# HELP squatwatch_green_functions_total Simulations by where their Green's functions came from: computed, a worker's disk cache (local), the store the workers share (shared).\n# TYPE squatwatch_green_functions_total counter\n",
    );
    for (origin, n) in db::simulations::green_origin_counts(&state.pool).await? {
        let _ = writeln!(
            out,
            "squatwatch_green_functions_total{{origin=\"{}\"}} {n}",
            escape(&origin)
        );
    }
    state.metrics.render_into(&mut out);
    Ok((
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        out,
    ))
}
