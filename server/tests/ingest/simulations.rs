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
    let column = |v: &Value, name: &str| -> Vec<f64> {
        v[name]
            .as_array()
            .unwrap_or_else(|| panic!("{name}"))
            .iter()
            .map(|x| x.as_f64().unwrap_or(f64::NAN))
            .collect()
    };
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    // Exactly: a JSON number is the shortest text that reads back as the same f64.
    let r = &sim.recorded;
    for (name, truth) in [
        ("t_s", &r.t_s),
        ("x_m", &r.x_m),
        ("contact_force_n", &r.force_n),
        ("wheel_displacement_m", &r.wheel_displacement_m),
        ("rail_displacement_m", &r.rail_displacement_m),
        ("aba_m_per_s2", &r.aba_m_per_s2),
    ] {
        assert!(
            bits(&column(&series, name)) == bits(truth),
            "{name} is not the solver's"
        );
    }
    let aba = column(&series, "aba_m_per_s2");
    let (_, _, b) = fetch(&app, links["spectrum"].as_str().expect("link")).await;
    let spectrum: Value = serde_json::from_slice(&b).expect("json");
    let frequency: Vec<f64> = (0..sim.spectrum.values.len())
        .map(|k| sim.spectrum.bin_hz(k))
        .collect();
    assert!(bits(&column(&spectrum, "frequency_hz")) == bits(&frequency));
    assert!(bits(&column(&spectrum, "psd_m2_per_s4_per_hz")) == bits(&sim.spectrum.values));
    assert_eq!(series["sample_rate_hz"], sim.recorded.sample_rate_hz);
    // A bound above the length gives the whole series.
    let (_, _, b) = fetch(
        &app,
        &format!("/api/v1/simulations/{id}/series?max_points=10000000"),
    )
    .await;
    let whole: Value = serde_json::from_slice(&b).expect("json");
    assert_eq!(whole, series, "max_points above the length");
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

/// A simulation's ABA drawn by the trip viewer's routes, on a 6.6 m passage over a
/// squat in its fifth bay. Truth: the solver's recorded ABA run here (as the recording
/// store's f32), the envelope's definition (min and max over each 16^L samples),
/// x = start + v·t for the fixes, and the passage's peak ABA for the tile.
#[tokio::test]
async fn a_simulations_aba_is_drawn_as_a_trip_channel_is() {
    let app = App::new().await;
    let scenario = json!({
        "run": {"start_m": -0.6, "end_m": 6.0},
        "surface": {"squats": [{"depth_mm": 0.5, "length_mm": 30, "width_mm": 30,
                                 "bay": 4, "position_in_bay": 0.5}]}
    });
    let (s, v) = app.post_json("/api/v1/simulations", &scenario).await;
    assert_eq!(s, StatusCode::ACCEPTED, "{v}");
    let id = v["id"].as_i64().expect("id");
    let done = wait_for(&app, id, "done").await;
    let valid = weran::Scenario::from_json_str(&scenario.to_string())
        .expect("parse")
        .validate(&weran::RunLimits::default())
        .expect("valid");
    let green = weran::GreenFunctions::compute(&valid.green_inputs()).expect("green");
    let sim = weran::simulate(&valid, &green).expect("simulate");
    let want: Vec<f32> = sim
        .recorded
        .aba_m_per_s2
        .iter()
        .map(|&v| v as f32)
        .collect();
    let fs = sim.recorded.sample_rate_hz;
    let n = want.len();
    // More rows than one streamed chunk (4096): the series is whole and exact across
    // the chunks' seams.
    assert!(n > 4096, "{n} samples");
    let mut csv = Vec::new();
    sim.write_series_csv(&mut csv).expect("csv");
    let (_, _, b) = fetch(&app, done["links"]["series_csv"].as_str().expect("link")).await;
    assert!(b == csv, "the series CSV is the solver's");
    let (_, _, b) = fetch(&app, done["links"]["series"].as_str().expect("link")).await;
    let series: Value = serde_json::from_slice(&b).expect("json");
    let x: Vec<u64> = series["x_m"]
        .as_array()
        .expect("x")
        .iter()
        .map(|v| v.as_f64().unwrap_or(f64::NAN).to_bits())
        .collect();
    let truth: Vec<u64> = sim.recorded.x_m.iter().map(|v| v.to_bits()).collect();
    assert!(x == truth, "x_m is the solver's");
    let rec = &done["recording"];
    assert_eq!(rec["n_samples"].as_u64(), Some(n as u64), "{rec}");
    assert_eq!(rec["sample_rate_hz"].as_f64(), Some(fs));
    let duration = n as f64 / fs;
    let trace = done["links"]["trace"].as_str().expect("trace link");
    // Zoomed in: the samples themselves, and the fixes at the window's ends.
    let (s, _, b) = fetch(&app, &format!("{trace}?t0_s=0&t1_s={duration}&px=20000")).await;
    assert_eq!(s, StatusCode::OK);
    let v: Value = serde_json::from_slice(&b).expect("json");
    assert_eq!(v["level"], 0, "{n} samples fit 20000 points");
    let got: Vec<f32> = v["samples"]
        .as_array()
        .expect("samples")
        .iter()
        .map(|x| x.as_f64().expect("number") as f32)
        .collect();
    assert!(got == want, "the trace is the solver's ABA");
    let speed = valid.source.speed_kmh / 3.6;
    let start = valid.source.run.start_m;
    let fixes = v["position"].as_array().expect("fixes");
    assert_eq!(fixes.len(), 2);
    for f in fixes {
        let t = f["t_s"].as_f64().expect("t");
        let km = f["km"].as_f64().expect("km");
        assert!(close(km, (start + speed * t) / 1000.0), "{f}");
        assert_eq!(f["line"], "simulation");
    }
    // Zoomed out: min and max of every 16^L samples.
    let (s, _, b) = fetch(&app, &format!("{trace}?t0_s=0&t1_s={duration}&px=8")).await;
    assert_eq!(s, StatusCode::OK);
    let v: Value = serde_json::from_slice(&b).expect("json");
    let level = v["level"].as_u64().expect("level") as u32;
    assert!(level >= 1, "{v}");
    let per = 16usize.pow(level);
    let (lo, hi) = (
        v["min"].as_array().expect("min"),
        v["max"].as_array().expect("max"),
    );
    assert_eq!(lo.len(), n.div_ceil(per));
    for (e, chunk) in want.chunks(per).enumerate() {
        let mn = chunk.iter().copied().fold(f32::INFINITY, f32::min);
        let mx = chunk.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        assert_eq!(lo[e].as_f64().map(|x| x as f32), Some(mn), "entry {e}");
        assert_eq!(hi[e].as_f64().map(|x| x as f32), Some(mx), "entry {e}");
    }
    // The tile at full zoom: one column per STFT frame, transparent beyond them, and
    // the loudest column holds the passage's peak ABA.
    let g = &rec["tiles"];
    let zmax = g["zmax"].as_u64().expect("zmax");
    let frames = g["stft_frames"].as_u64().expect("frames") as usize;
    let tile = done["links"]["tiles"]
        .as_str()
        .expect("tiles link")
        .replace("{z}", &zmax.to_string())
        .replace("{x}", "0");
    let r = app.get(&tile, None).await;
    assert_eq!(r.status(), StatusCode::OK);
    let etag = r.headers()["etag"].to_str().expect("etag").to_owned();
    let (w, h, px) = crate::tiles::decode(&bytes(r).await);
    assert_eq!((w, h), (256, 256));
    let px = &px;
    let column = |c: usize| (0..h as usize).map(move |r| px[r * w as usize + c]);
    let opaque = (0..w as usize)
        .filter(|&c| column(c).all(|q| q.is_some()))
        .count();
    assert_eq!(opaque, frames.min(256), "one column per frame");
    let loudest = (0..opaque)
        .max_by_key(|&c| column(c).map(|q| u64::from(q.unwrap_or(0))).sum::<u64>())
        .expect("a column");
    let hop = g["hop_s"].as_f64().expect("hop");
    let centre = g["first_frame_centre_s"].as_f64().expect("centre") + loudest as f64 * hop;
    let peak_x = done["summary"]["peak_aba_x_m"].as_f64().expect("peak x");
    let peak_t = (peak_x - start) / speed;
    assert!(
        (centre - peak_t).abs() <= hop,
        "loudest frame at {centre} s, peak ABA at {peak_t} s"
    );
    let r = app.get(&tile, Some(&etag)).await;
    assert_eq!(r.status(), StatusCode::NOT_MODIFIED);
    assert!(frames >= 16, "{frames} frames: the loudest one tells");
    app.stop().await;
}

/// A simulation done before the columns layout (its series and spectrum stored as CSV
/// and JSON files, its recording in `recording/`) is served from those files. Truth:
/// what the same simulation served in the columns layout (which the first test holds to
/// the solver), asked again of a fresh server once its folder is laid out as text and
/// its results blob is gone.
#[tokio::test]
async fn a_simulation_stored_as_text_is_served_from_its_files() {
    let mut app = App::new().await;
    let scenario: Value = serde_json::from_str(SCENARIO).expect("scenario");
    let (s, v) = app.post_json("/api/v1/simulations", &scenario).await;
    assert_eq!(s, StatusCode::ACCEPTED, "{v}");
    let id = v["id"].as_i64().expect("id");
    let done = wait_for(&app, id, "done").await;
    let duration = done["recording"]["duration_s"].as_f64().expect("duration");
    let base = format!("/api/v1/simulations/{id}");
    let uris = [
        format!("{base}/series?format=csv"),
        format!("{base}/series"),
        format!("{base}/spectrum?format=csv"),
        format!("{base}/spectrum"),
        format!("{base}/series?max_points=100"),
        format!("{base}/trace?t0_s=0&t1_s={duration}&px=20000"),
        format!("{base}/trace?t0_s=0&t1_s={duration}&px=8"),
    ];
    let mut before = Vec::new();
    for u in &uris {
        let (s, _, b) = fetch(&app, u).await;
        assert_eq!(s, StatusCode::OK, "{u}");
        before.push(b);
    }

    let folder = app.dir.path().join(format!("simulations/{id}"));
    for (name, body) in [
        ("series.csv", &before[0]),
        ("series.json", &before[1]),
        ("spectrum.csv", &before[2]),
        ("spectrum.json", &before[3]),
    ] {
        std::fs::write(folder.join(name), body).expect("write");
    }
    std::fs::create_dir(folder.join("recording")).expect("mkdir");
    for e in std::fs::read_dir(&folder).expect("folder") {
        let path = e.expect("entry").path();
        let name = path
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("")
            .to_owned();
        if name.starts_with("ch0.") {
            std::fs::rename(&path, folder.join("recording").join(&name)).expect("move");
        }
    }
    std::fs::remove_file(folder.join(db::simulations::RESULTS_COLUMNS)).expect("rm");
    sqlx::query("UPDATE simulation SET results_layout = 'text' WHERE id = $1")
        .bind(id)
        .execute(&app.db.pool)
        .await
        .expect("layout");
    // A fresh server: nothing it read before is cached.
    app.router = server::router(server::AppState::new(
        app.db.pool.clone(),
        crate::support::blob_store(&app.dir),
    ));
    for (u, want) in uris.iter().zip(&before) {
        let (s, _, b) = fetch(&app, u).await;
        assert_eq!(s, StatusCode::OK, "{u}");
        if u.contains("csv") {
            assert!(&b == want, "{u} differs");
        } else {
            let got: Value = serde_json::from_slice(&b).expect("json");
            let want: Value = serde_json::from_slice(want).expect("json");
            assert_eq!(got, want, "{u} differs");
        }
    }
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
    for route in ["tiles/0/0.png", "trace?t0_s=0&t1_s=0.01&px=10"] {
        let r = app
            .get(&format!("/api/v1/simulations/{id}/{route}"), None)
            .await;
        assert_eq!(r.status(), StatusCode::CONFLICT, "{route}");
    }
    let r = app.get("/api/v1/simulations/999999", None).await;
    assert_eq!(r.status(), StatusCode::NOT_FOUND);
}
