//! WERAN simulations through the API with a real worker: the results against the
//! solver run directly on the same scenario, decimation, bad scenarios, cancellation.

use std::time::{Duration, Instant};

use axum::http::StatusCode;
use serde_json::{Value, json};

use crate::support::{App, bytes};

const SCENARIO: &str = include_str!("../../../docs/examples/squat.json");

/// Equal to within an ulp or two: JSON numbers (through serde_json's parser and
/// PostgreSQL's jsonb) round-trip that closely, not always exactly.
fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-14 * b.abs().max(1.0)
}

/// `a` and `b` the same JSON but for numbers [`close`] to each other.
fn same_json(a: &Value, b: &Value) -> bool {
    match (a, b) {
        (Value::Number(x), Value::Number(y)) => match (x.as_f64(), y.as_f64()) {
            (Some(x), Some(y)) => close(x, y),
            _ => x == y,
        },
        (Value::Object(x), Value::Object(y)) => {
            x.len() == y.len()
                && x.iter()
                    .all(|(k, v)| y.get(k).is_some_and(|w| same_json(v, w)))
        }
        (Value::Array(x), Value::Array(y)) => {
            x.len() == y.len() && x.iter().zip(y).all(|(v, w)| same_json(v, w))
        }
        _ => a == b,
    }
}

/// GET `uri`: status, content type, body.
async fn fetch(app: &App, uri: &str) -> (StatusCode, String, Vec<u8>) {
    let r = app.get(uri, None).await;
    let status = r.status();
    let ct = r.headers()["content-type"]
        .to_str()
        .unwrap_or("")
        .to_owned();
    (status, ct, bytes(r).await)
}

async fn wait_for(app: &App, id: i64, state: &str) -> Value {
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let r = app.get(&format!("/api/v1/simulations/{id}"), None).await;
        assert_eq!(r.status(), StatusCode::OK);
        let v: Value = serde_json::from_slice(&bytes(r).await).expect("json");
        if v["state"] == state {
            return v;
        }
        assert!(
            !["done", "failed", "cancelled"].contains(&v["state"].as_str().unwrap_or("")),
            "ended {}, not {state}: {v}",
            v["state"]
        );
        assert!(Instant::now() < deadline, "not {state} in time: {v}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Truth: `weran::simulate` run here on the same scenario with Green's functions
/// computed here. The API's summary, series CSV and spectrum CSV are the solver's, byte
/// for byte (the solver is deterministic); the JSON series are the same numbers; a
/// decimated series keeps at most the points asked for and the peak ABA.
#[tokio::test]
async fn a_scenario_runs_on_a_worker_and_its_results_are_the_solvers() {
    let app = App::new().await;
    let scenario: Value = serde_json::from_str(SCENARIO).expect("scenario");
    let (s, v) = app.post_json("/api/v1/simulations", &scenario).await;
    assert_eq!(s, StatusCode::ACCEPTED, "{v}");
    let id = v["id"].as_i64().expect("id");
    assert!(["queued", "running", "done"].contains(&v["state"].as_str().unwrap_or("")));
    let done = wait_for(&app, id, "done").await;

    let valid = weran::Scenario::from_json_str(SCENARIO)
        .expect("parse")
        .validate(&weran::RunLimits::default())
        .expect("valid");
    let green = weran::GreenFunctions::compute(&valid.green_inputs()).expect("green");
    let sim = weran::simulate(&valid, &green).expect("simulate");
    let want = serde_json::to_value(sim.summary()).expect("summary");
    assert!(
        same_json(&done["summary"], &want),
        "{} vs {want}",
        done["summary"]
    );
    let mut series_csv = Vec::new();
    sim.write_series_csv(&mut series_csv).expect("csv");
    let mut spectrum_csv = Vec::new();
    sim.write_spectrum_csv(&mut spectrum_csv).expect("csv");
    let links = &done["links"];
    let (s, ct, b) = fetch(&app, links["series_csv"].as_str().expect("link")).await;
    assert_eq!((s, ct.starts_with("text/csv")), (StatusCode::OK, true));
    assert!(b == series_csv, "the series CSV is the solver's");
    let (_, _, b) = fetch(&app, links["spectrum_csv"].as_str().expect("link")).await;
    assert!(b == spectrum_csv, "the spectrum CSV is the solver's");
    let (_, ct, b) = fetch(&app, links["series"].as_str().expect("link")).await;
    assert!(ct.starts_with("application/json"));
    let series: Value = serde_json::from_slice(&b).expect("json");
    let aba: Vec<f64> = series["aba_m_per_s2"]
        .as_array()
        .expect("aba")
        .iter()
        .filter_map(Value::as_f64)
        .collect();
    assert_eq!(aba.len(), sim.recorded.aba_m_per_s2.len());
    let off = aba
        .iter()
        .zip(&sim.recorded.aba_m_per_s2)
        .position(|(a, b)| !close(*a, *b));
    assert!(
        off.is_none(),
        "ABA differs from the solver's at sample {off:?}"
    );
    assert_eq!(series["sample_rate_hz"], sim.recorded.sample_rate_hz);
    let peak = aba.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    // Decimated: at most 100 samples in every column, time ascending, the peak kept.
    let (_, _, b) = fetch(
        &app,
        &format!("/api/v1/simulations/{id}/series?max_points=100"),
    )
    .await;
    let small: Value = serde_json::from_slice(&b).expect("json");
    for (k, col) in small.as_object().expect("object") {
        if let Some(a) = col.as_array() {
            assert!(a.len() <= 100 && a.len() >= 50, "{k}: {}", a.len());
        }
    }
    let t: Vec<f64> = small["t_s"]
        .as_array()
        .expect("t")
        .iter()
        .filter_map(Value::as_f64)
        .collect();
    assert!(t.windows(2).all(|w| w[0] < w[1]));
    let small_peak = small["aba_m_per_s2"]
        .as_array()
        .expect("aba")
        .iter()
        .filter_map(Value::as_f64)
        .fold(0.0f64, |m, v| m.max(v.abs()));
    // Exactly: the decimation keeps samples, it does not average them.
    assert_eq!(
        small_peak.to_bits(),
        peak.to_bits(),
        "the peak survives the decimation"
    );
    let summary_peak = done["summary"]["peak_aba_m_per_s2"].as_f64().expect("peak");
    assert!(close(summary_peak, peak), "{summary_peak} vs {peak}");
    // Bad query parameters are named.
    let r = app
        .get(&format!("/api/v1/simulations/{id}/series?format=xml"), None)
        .await;
    assert_eq!(r.status(), StatusCode::UNPROCESSABLE_ENTITY);
    app.stop().await;
}

/// Every finding of a bad scenario is a 422 naming its field, and nothing is queued;
/// a simulation without results answers 409 for them; cancelling its job cancels it.
#[tokio::test]
async fn bad_scenarios_are_refused_and_a_queued_simulation_can_be_cancelled() {
    let app = App::without_worker().await;
    let jobs = || async {
        sqlx::query_scalar::<_, i64>("SELECT count(*) FROM job WHERE kind = 'simulate'")
            .fetch_one(&app.db.pool)
            .await
            .expect("count")
    };
    for (body, location) in [
        (json!({"speed_kmh": "fast"}), "body.speed_kmh"),
        (json!({"speed_kmh": -5.0}), "body.speed_kmh"),
        (json!({"no_such_field": 1}), "body"),
        (json!([1, 2]), "body"),
    ] {
        let (s, p) = app.post_json("/api/v1/simulations", &body).await;
        assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{body}: {p}");
        let locations = crate::support::error_locations(&p);
        assert!(
            locations.iter().any(|l| l.starts_with(location)),
            "{body}: {p}"
        );
    }
    assert_eq!(jobs().await, 0, "nothing queued");
    let scenario: Value = serde_json::from_str(SCENARIO).expect("scenario");
    let (s, v) = app.post_json("/api/v1/simulations", &scenario).await;
    assert_eq!(s, StatusCode::ACCEPTED);
    assert_eq!(v["state"], "queued");
    let id = v["id"].as_i64().expect("id");
    let r = app
        .get(&format!("/api/v1/simulations/{id}/series"), None)
        .await;
    assert_eq!(r.status(), StatusCode::CONFLICT);
    let job = v["job_id"].as_i64().expect("job");
    let (s, _) = app
        .post_json(&format!("/api/v1/jobs/{job}/cancel"), &json!({}))
        .await;
    assert!(s.is_success(), "{s}");
    let v = wait_for(&app, id, "cancelled").await;
    assert!(v["links"].is_null() && v["summary"].is_null(), "{v}");
    let r = app.get("/api/v1/simulations/999999", None).await;
    assert_eq!(r.status(), StatusCode::NOT_FOUND);
}
