//! Track fitting through the API with a real worker, and a fitted track named in a
//! scenario by its id.

use std::time::{Duration, Instant};

use axum::http::StatusCode;
use serde_json::{Value, json};

use crate::support::{App, bytes, error_locations};

/// The receptance of `truth` at midspan, computed by the model, as the API's CSV.
fn receptance_csv(truth: &weran::track::TrackParams) -> String {
    let f: Vec<f64> = (0..40)
        .map(|k| 50.0 * 40f64.powf(f64::from(k) / 39.0))
        .collect();
    let a =
        weran::fit::model_receptance(truth, weran::fit::Excitation::Midspan, &f).expect("regular");
    let mut csv = String::from("frequency_hz,real_m_per_n,imag_m_per_n\n");
    for (f, z) in f.iter().zip(a) {
        csv.push_str(&format!("{f},{:e},{:e}\n", z.re, z.im));
    }
    csv
}

async fn wait_done(app: &App, id: i64) -> Value {
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let r = app.get(&format!("/api/v1/tracks/fits/{id}"), None).await;
        assert_eq!(r.status(), StatusCode::OK);
        let v: Value = serde_json::from_slice(&bytes(r).await).expect("json");
        match v["state"].as_str() {
            Some("done") => return v,
            Some("failed" | "cancelled") => panic!("{v}"),
            _ => {}
        }
        assert!(Instant::now() < deadline, "not done in time: {v}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Truth: the parameters the receptance was computed with. A worker fits pad and
/// ballast stiffness and damping from the default track to within 2 %; a scenario
/// naming the fit by id runs on the fitted track.
#[tokio::test]
async fn a_fitted_track_recovers_the_receptances_track_and_serves_a_scenario() {
    let app = App::new().await;
    let truth = weran::track::TrackParams {
        pad_stiffness_n_per_m: 250e6,
        pad_damping_ns_per_m: 40e3,
        ballast_stiffness_n_per_m: 120e6,
        ballast_damping_ns_per_m: 70e3,
        ..Default::default()
    };
    let body = json!({"receptance_csv": receptance_csv(&truth), "excitation": "midspan"});
    let (s, v) = app.post_json("/api/v1/tracks/fits", &body).await;
    assert_eq!(s, StatusCode::ACCEPTED, "{v}");
    let id = v["id"].as_i64().expect("id");
    let done = wait_done(&app, id).await;
    let want = [
        ("pad_stiffness_n_per_m", truth.pad_stiffness_n_per_m),
        ("pad_damping_ns_per_m", truth.pad_damping_ns_per_m),
        ("ballast_stiffness_n_per_m", truth.ballast_stiffness_n_per_m),
        ("ballast_damping_ns_per_m", truth.ballast_damping_ns_per_m),
    ];
    for (name, value) in want {
        let got = done["result"]["fitted"]
            .as_array()
            .expect("fitted")
            .iter()
            .find(|f| f["name"] == name)
            .and_then(|f| f["value"].as_f64())
            .unwrap_or_else(|| panic!("{name}: {done}"));
        assert!(
            (got / value - 1.0).abs() <= 0.02,
            "{name}: {got} vs {value}"
        );
    }
    assert!(
        done["result"]["bands"]
            .as_array()
            .is_some_and(|b| !b.is_empty())
    );
    assert_eq!(
        done["result"]["curves"]["frequency_hz"]
            .as_array()
            .map(Vec::len),
        Some(40)
    );
    let track = done["track"].clone();
    assert!((track["pad_stiffness_mn_per_m"].as_f64().expect("k_p") / 250.0 - 1.0).abs() < 0.02);

    let (s, sim) = app
        .post_json(
            "/api/v1/simulations",
            &json!({"track": {"fitted_track_id": id}}),
        )
        .await;
    assert_eq!(s, StatusCode::ACCEPTED, "{sim}");
    assert_eq!(
        sim["scenario"]["track"], track,
        "the scenario runs on the fitted track"
    );
    let (s, p) = app
        .post_json(
            "/api/v1/simulations",
            &json!({"track": {"fitted_track_id": 999}}),
        )
        .await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY);
    assert_eq!(error_locations(&p), ["body.track.fitted_track_id"]);
    app.stop().await;
}

/// A receptance file with a frequency that does not increase, a non-finite value or
/// too few rows, an unknown excitation or parameter: 422 naming each, nothing queued.
#[tokio::test]
async fn bad_receptances_and_requests_are_refused_and_queue_nothing() {
    let app = App::without_worker().await;
    let mut csv = String::from("frequency_hz,magnitude_m_per_n,phase_deg\n");
    for k in 1..=25 {
        csv.push_str(&format!("{},{}e-9,-30\n", 10 * k, k));
    }
    let bad = csv
        .replace("30,3e-9", "5,3e-9")
        .replace("70,7e-9", "70,inf");
    for (body, location) in [
        (
            json!({"receptance_csv": bad, "excitation": "midspan"}),
            "body.receptance_csv row 3.frequency_hz",
        ),
        (
            json!({"receptance_csv": "frequency_hz,magnitude_m_per_n\n10,1e-9\n", "excitation": "midspan"}),
            "body.receptance_csv rows",
        ),
        (
            json!({"receptance_csv": csv, "excitation": "nowhere"}),
            "body.excitation",
        ),
        (
            json!({"receptance_csv": csv, "excitation": "sleeper", "fit": ["rail_mass"]}),
            "body.fit[0]",
        ),
        (
            json!({"receptance_csv": csv, "excitation": "sleeper", "track": {"pad_stiffness_mn_per_m": -1}}),
            "body.track.pad_stiffness_mn_per_m",
        ),
        (json!({"excitation": "midspan"}), "body.receptance_csv"),
    ] {
        let (s, p) = app.post_json("/api/v1/tracks/fits", &body).await;
        assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{p}");
        assert!(
            error_locations(&p).iter().any(|l| l.starts_with(location)),
            "{location}: {p}"
        );
    }
    let n: i64 = sqlx::query_scalar("SELECT count(*) FROM job")
        .fetch_one(&app.db.pool)
        .await
        .expect("count");
    assert_eq!(n, 0);
}
