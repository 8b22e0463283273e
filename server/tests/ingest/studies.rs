//! Parameter studies through the API with a real worker: the table against the solver
//! run directly on every case, a failing case that does not block the table,
//! cancellation, bad definitions.

use std::time::{Duration, Instant};

use axum::http::StatusCode;
use serde_json::{Value, json};

use crate::support::{App, bytes};

async fn study(app: &App, id: i64) -> Value {
    let r = app.get(&format!("/api/v1/studies/{id}"), None).await;
    assert_eq!(r.status(), StatusCode::OK);
    serde_json::from_slice(&bytes(r).await).expect("json")
}

async fn wait_for(app: &App, id: i64, state: &str) -> Value {
    let deadline = Instant::now() + Duration::from_secs(180);
    loop {
        let v = study(app, id).await;
        if v["state"] == state {
            return v;
        }
        assert!(Instant::now() < deadline, "not {state} in time: {v}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

async fn get_json(app: &App, uri: &str) -> Value {
    let r = app.get(uri, None).await;
    assert_eq!(r.status(), StatusCode::OK, "{uri}");
    serde_json::from_slice(&bytes(r).await).expect("json")
}

/// The same figure to within JSON's round trip.
fn close(a: &Value, b: &Value) -> bool {
    match (a.as_f64(), b.as_f64()) {
        (Some(x), Some(y)) => (x - y).abs() <= 1e-12 * y.abs().max(1.0),
        _ => a == b,
    }
}

/// Truth: every case's scenario run here through `weran::simulate`. A 12-case grid
/// (3 squat depths × 2 pad stiffnesses × 2 speeds) runs on the worker; its table has a
/// row per case in grid order whose figures are the solver's, its CSV the same rows,
/// and its plots a line per combination of the other axes.
#[tokio::test]
async fn a_twelve_case_study_runs_and_its_table_is_the_solvers() {
    let app = App::new().await;
    let def = json!({
        "base": {},
        "axes": [
            {"path": "surface.squats[0].depth_mm", "values": [0.2, 0.5, 1.0]},
            {"path": "track.pad_stiffness_mn_per_m", "values": [100.0, 400.0]},
            {"path": "speed_kmh", "from": 60.0, "to": 100.0, "steps": 2}
        ]
    });
    let (s, v) = app.post_json("/api/v1/studies", &def).await;
    assert_eq!(s, StatusCode::ACCEPTED, "{v}");
    assert_eq!(v["n_cases"], 12);
    assert_eq!(v["cases"]["total"], 12);
    let id = v["id"].as_i64().expect("id");
    let done = wait_for(&app, id, "done").await;
    assert_eq!(done["cases"]["done"], 12, "{done}");
    assert_eq!(done["fraction"], 1.0);
    let table = get_json(&app, done["links"]["table"].as_str().expect("link")).await;
    let columns: Vec<&str> = table["columns"]
        .as_array()
        .expect("columns")
        .iter()
        .filter_map(Value::as_str)
        .collect();
    assert_eq!(
        &columns[..5],
        [
            "case",
            "surface.squats[0].depth_mm",
            "track.pad_stiffness_mn_per_m",
            "speed_kmh",
            "ok"
        ]
    );
    let rows = table["rows"].as_array().expect("rows");
    assert_eq!(rows.len(), 12);
    let mut k = 0;
    for depth in [0.2, 0.5, 1.0] {
        for pads in [100.0, 400.0] {
            for speed in [60.0, 100.0] {
                let row = &rows[k];
                assert_eq!(row[0], k);
                assert_eq!(
                    (row[1].as_f64(), row[2].as_f64(), row[3].as_f64()),
                    (Some(depth), Some(pads), Some(speed))
                );
                assert_eq!(row[4], true);
                let scenario = json!({
                    "speed_kmh": speed,
                    "track": {"pad_stiffness_mn_per_m": pads},
                    "surface": {"squats": [{"depth_mm": depth}]},
                });
                let mut s: weran::Scenario = serde_json::from_value(json!({})).expect("default");
                s.speed_kmh = speed;
                s.track.pad_stiffness_mn_per_m = pads;
                s.surface.squats[0].depth_mm = depth;
                let valid = s.validate(&weran::RunLimits::default()).expect("valid");
                let green = weran::GreenFunctions::compute(&valid.green_inputs()).expect("green");
                let want =
                    serde_json::to_value(weran::simulate(&valid, &green).expect("run").summary())
                        .expect("summary");
                for (c, name) in columns.iter().enumerate().skip(5) {
                    if *name == "error" {
                        assert!(row[c].is_null());
                        continue;
                    }
                    assert!(
                        close(&row[c], &want[*name]),
                        "case {k} ({scenario}) {name}: {} vs {}",
                        row[c],
                        want[*name]
                    );
                }
                k += 1;
            }
        }
    }
    let r = app
        .get(done["links"]["table_csv"].as_str().expect("link"), None)
        .await;
    assert!(
        r.headers()["content-type"]
            .to_str()
            .unwrap_or("")
            .starts_with("text/csv")
    );
    let csv = String::from_utf8(bytes(r).await).expect("utf-8");
    assert_eq!(csv.lines().count(), 13);
    assert_eq!(csv.lines().next(), Some(columns.join(",").as_str()));
    let plots = get_json(&app, done["links"]["plots"].as_str().expect("link")).await;
    let plots = plots.as_array().expect("plots");
    assert_eq!(plots.len(), 3 * 2, "3 axes x 2 figures");
    // Against depth: one line per (pads, speed), each with the three depths.
    let depth_aba = &plots[0];
    assert_eq!(depth_aba["axis"], "surface.squats[0].depth_mm");
    let lines = depth_aba["lines"].as_array().expect("lines");
    assert_eq!(lines.len(), 4);
    assert!(lines.iter().all(|l| l["x"] == json!([0.2, 0.5, 1.0])));
    app.stop().await;
}

/// A case whose scenario fails on the worker (corrupted here after it was checked)
/// is listed with its error and the table is still built; cancelling a study stops
/// its cases and its table.
#[tokio::test]
async fn a_failed_case_does_not_block_the_table_and_a_study_can_be_cancelled() {
    let mut app = App::without_worker().await;
    let def = json!({"axes": [{"path": "speed_kmh", "values": [60.0, 80.0, 100.0]}]});
    let (s, v) = app.post_json("/api/v1/studies", &def).await;
    assert_eq!(s, StatusCode::ACCEPTED, "{v}");
    let failing = v["id"].as_i64().expect("id");
    sqlx::query(
        "UPDATE simulation SET scenario = '{\"speed_kmh\": -1}' WHERE study_id = $1 AND case_index = 1",
    )
    .bind(failing)
    .execute(&app.db.pool)
    .await
    .expect("corrupt");
    // A second study, cancelled before any worker runs.
    let (_, v) = app.post_json("/api/v1/studies", &def).await;
    let cancelled = v["id"].as_i64().expect("id");
    let (s, c) = app
        .post_json(&format!("/api/v1/studies/{cancelled}/cancel"), &json!({}))
        .await;
    assert_eq!(s, StatusCode::ACCEPTED, "{c}");
    assert_eq!(c["cases_stopped"], 3);
    let v = study(&app, cancelled).await;
    assert_eq!(v["state"], "cancelled");
    assert_eq!(v["cases"]["cancelled"], 3);
    let r = app
        .get(&format!("/api/v1/studies/{cancelled}/table"), None)
        .await;
    assert_eq!(r.status(), StatusCode::CONFLICT);

    app.start_worker().await;
    let done = wait_for(&app, failing, "done").await;
    assert_eq!(
        (
            done["cases"]["done"].as_i64(),
            done["cases"]["failed"].as_i64()
        ),
        (Some(2), Some(1)),
        "{done}"
    );
    let table = get_json(&app, &format!("/api/v1/studies/{failing}/table")).await;
    let rows = table["rows"].as_array().expect("rows");
    let ok: Vec<bool> = rows.iter().map(|r| r[2] == true).collect();
    assert_eq!(ok, [true, false, true]);
    let error = rows[1]
        .as_array()
        .and_then(|r| r.last())
        .and_then(Value::as_str)
        .unwrap_or("");
    assert!(error.contains("speed_kmh"), "{error}");
    // The cancelled study stays cancelled: its table never runs.
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert_eq!(study(&app, cancelled).await["state"], "cancelled");
    let (s, _) = app
        .post_json(&format!("/api/v1/studies/{failing}/cancel"), &json!({}))
        .await;
    assert_eq!(s, StatusCode::CONFLICT, "a done study");
    app.stop().await;
}

/// Every finding of a bad definition is a 422 naming it, and nothing is queued.
#[tokio::test]
async fn bad_study_definitions_are_refused_and_queue_nothing() {
    let app = App::without_worker().await;
    for (body, location) in [
        (
            json!({"axes": [{"path": "nope", "values": [1.0]}]}),
            "body.axes[0].path",
        ),
        (
            json!({"axes": [{"path": "speed_kmh", "values": [80.0, 900.0]}]}),
            "body.case[1] (speed_kmh = 900).speed_kmh",
        ),
        (
            json!({"axes": [{"path": "speed_kmh", "from": 40.0, "to": 160.0, "steps": 101},
                         {"path": "static_load_kn", "from": 50.0, "to": 100.0, "steps": 100}]}),
            "body.axes",
        ),
        (
            json!({"cases": [{}, {"speed_kmh": "x"}]}),
            "body.cases[1].speed_kmh",
        ),
        (json!({"axis": []}), "body"),
        (json!({}), "body.axes"),
    ] {
        let (s, p) = app.post_json("/api/v1/studies", &body).await;
        assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{body}: {p}");
        let locations = crate::support::error_locations(&p);
        assert!(
            locations.iter().any(|l| l.starts_with(location)),
            "{body}: {p}"
        );
    }
    let n: i64 = sqlx::query_scalar("SELECT count(*) FROM job")
        .fetch_one(&app.db.pool)
        .await
        .expect("count");
    assert_eq!(n, 0, "nothing queued");
}

/// The Green's functions of a track are computed once for every worker: a 4-case
/// study on one track (the cases differ only in the squat) computes them for one case
/// and the other three read them from the shared store; a second study on another
/// worker, with no disk cache of its own, reads them all from there. /metrics counts
/// both.
#[tokio::test]
async fn green_functions_are_computed_once_and_shared_by_every_worker() {
    use std::sync::Arc;
    let app = App::without_worker().await;
    let worker_with_shared_store = || async {
        let green = worker::green::GreenStore::shared(
            None,
            crate::support::blob_store(&app.dir),
            app.db.pool.clone(),
            tokio::runtime::Handle::current(),
        );
        let registry = worker::Registry::standard_with(worker::detection::Settings {
            green: Arc::new(green),
            ..Default::default()
        });
        worker::Worker::start(
            app.db.pool.clone(),
            Some(crate::support::blob_store(&app.dir)),
            registry,
            App::worker_config(),
        )
        .await
        .expect("worker")
    };
    let def =
        json!({"axes": [{"path": "surface.squats[0].depth_mm", "values": [0.2, 0.4, 0.6, 0.8]}]});
    let origins = |study: i64| {
        let pool = app.db.pool.clone();
        async move {
            sqlx::query_as::<_, (String, i64)>(
                "SELECT green_origin, count(*) FROM simulation WHERE study_id = $1
                  GROUP BY green_origin ORDER BY green_origin",
            )
            .bind(study)
            .fetch_all(&pool)
            .await
            .expect("origins")
        }
    };
    let first = worker_with_shared_store().await;
    let (_, v) = app.post_json("/api/v1/studies", &def).await;
    let a = v["id"].as_i64().expect("id");
    wait_for(&app, a, "done").await;
    assert_eq!(
        origins(a).await,
        [("computed".to_owned(), 1), ("shared".to_owned(), 3)]
    );
    first.shutdown().await;

    let second = worker_with_shared_store().await;
    let (_, v) = app.post_json("/api/v1/studies", &def).await;
    let b = v["id"].as_i64().expect("id");
    wait_for(&app, b, "done").await;
    assert_eq!(origins(b).await, [("shared".to_owned(), 4)]);
    second.shutdown().await;
    let r = app.get("/metrics", None).await;
    let text = String::from_utf8(bytes(r).await).expect("utf-8");
    assert!(
        text.contains("squatwatch_green_functions_total{origin=\"computed\"} 1"),
        "{text}"
    );
    assert!(
        text.contains("squatwatch_green_functions_total{origin=\"shared\"} 7"),
        "{text}"
    );
}
