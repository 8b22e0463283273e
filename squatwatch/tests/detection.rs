//! Detection end to end: a campaign uploaded, trained on, processed and mapped by the
//! real `squatwatch` binary as separate processes, on its embedded Postgres.

mod common;

use std::process::Command;
use std::time::Duration;

use common::*;
use serde_json::json;

/// A small labelled campaign for the detection tests: three deep squats placed by hand,
/// random ones, a joint and welds, run twice (both directions, both orientations).
fn detection_campaign() -> serde_json::Value {
    json!({
        "format": "squatwatch-campaign/1", "name": "e2e-detect", "seed": 4242,
        "line": "7001", "start_km": 20.0, "length_m": 900,
        "contact": "hertz", "lateral_channels": false,
        "track_sections": [{"start_m": 0, "pad_stiffness_mn_per_m": 400, "sleeper_spacing_m": 0.6}],
        "geometry": {"start_lat_deg": 50.1, "start_lon_deg": 8.6, "heading_deg": 45},
        "squats": [
            {"id": "S1", "position_m": 150.0, "rail": "right", "depth_mm": 1.3, "length_mm": 50, "width_mm": 40},
            {"id": "S2", "position_m": 420.0, "rail": "left", "depth_mm": 1.2, "length_mm": 45, "width_mm": 35},
            {"id": "S3", "position_m": 700.0, "rail": "right", "depth_mm": 1.4, "length_mm": 55, "width_mm": 45}
        ],
        "random_squats": {"count": 10, "depth_mm": [0.3, 1.2], "length_mm": [20, 60], "min_spacing_m": 30},
        "joints": [{"id": "J1", "position_m": 560.0}],
        "welds": [
            {"id": "W1", "position_m": 300.0, "rail": "left", "height_mm": 0.2, "length_mm": 40},
            {"id": "W2", "position_m": 800.0, "rail": "right", "height_mm": 0.25, "length_mm": 50}
        ],
        "runs": [
            {"recorded_at": "2026-05-01T08:00:00Z", "travel": "increasing", "orientation": "forward", "cruise_speed_kmh": 80},
            {"recorded_at": "2026-05-02T08:00:00Z", "travel": "decreasing", "orientation": "reverse", "cruise_speed_kmh": 110}
        ]
    })
}

/// Truths: the campaign's ground truth (where its deep squats are), the API's own
/// contract (CSV rows = JSON detections, problem+json naming the field), and
/// determinism (the same model on the same trip gives the same detections). A campaign
/// is uploaded, trained on, processed and mapped end to end by real worker processes;
/// reprocessing keeps the old detections until the new ones replace them whole.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_campaign_is_uploaded_trained_on_processed_and_its_detections_served() {
    let data = DataDir::new();
    let addr = format!("127.0.0.1:{}", free_port());
    let up = Proc(
        up_command(
            &data.path().join("data"),
            &addr,
            &["--workers", "2", "--no-demo", "--no-default-model"],
        )
        .spawn()
        .expect("spawn up"),
    );
    let campaign = detection_campaign();
    let cfile = data.path().join("campaign.json");
    std::fs::write(&cfile, campaign.to_string()).expect("campaign");
    let bundles = data.path().join("bundles");
    let status = Command::new(BIN)
        .arg("synth")
        .arg(&cfile)
        .arg("--out")
        .arg(&bundles)
        .arg("--cache-dir")
        .arg(data.path().join("green"))
        .env("SQUATWATCH_LOG", "warn")
        .status()
        .expect("synth");
    assert!(status.success());
    let a = addr.clone();
    wait_until("readyz", Duration::from_secs(120), || {
        let a = a.clone();
        async move { http_get(&a, "/readyz").is_ok_and(|(s, _)| s == 200) }
    })
    .await;
    use_admin_token_of(&data.path().join("data")).await;
    // Before any model: nothing requested, and processing on demand needs a model.
    let mut dirs: Vec<_> = std::fs::read_dir(&bundles)
        .expect("bundles")
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| p.is_dir())
        .collect();
    dirs.sort();
    assert_eq!(dirs.len(), 2);
    for d in &dirs {
        let st = Command::new(BIN)
            .arg("upload")
            .arg(d)
            .args(["--server", &format!("http://{addr}")])
            .arg("--token-file")
            .arg(data.path().join("data/admin-token"))
            .arg("--state-dir")
            .arg(data.path().join("upload-state"))
            .env("SQUATWATCH_LOG", "warn")
            .status()
            .expect("upload");
        assert!(st.success(), "upload {}", d.display());
    }
    let list = trips(&addr);
    assert_eq!(list.len(), 2);
    let ids: Vec<i64> = list.iter().map(|t| t["id"].as_i64().expect("id")).collect();
    let t0 = ids[0];
    let v = get_json(&addr, &format!("/api/v1/trips/{t0}/detections"));
    assert_eq!(v["processing"]["state"], "not_requested", "{v}");
    let (s, v) = json_of(
        &addr,
        "POST",
        &format!("/api/v1/trips/{t0}/process"),
        &json!({}),
    );
    assert_eq!(s, 409, "{v}");

    // Bad datasets: 422 naming the field, nothing created.
    let bad = [
        (
            json!({"format": "squatwatch-dataset/1", "name": "x"}),
            "body.dataset.trips",
        ),
        (
            json!({"format": "squatwatch-dataset/1", "name": "x", "trips": [t0, 999_999]}),
            "body.dataset.trips[1]",
        ),
        (
            json!({"format": "squatwatch-dataset/1", "name": "x", "campaigns": [{"format": "squatwatch-campaign/1", "length_m": -5}]}),
            "body.dataset.campaigns[0]",
        ),
        (
            json!({"format": "squatwatch-dataset/2", "name": "x", "trips": [t0]}),
            "body.dataset.format",
        ),
    ];
    for (dataset, field) in bad {
        let (s, v) = json_of(
            &addr,
            "POST",
            "/api/v1/models",
            &json!({"dataset": dataset}),
        );
        assert_eq!(s, 422, "{v}");
        let named = v["errors"]
            .as_array()
            .is_some_and(|e| e.iter().any(|i| i["location"] == field));
        assert!(named, "{field} not named: {v}");
    }
    assert_eq!(get_json(&addr, "/api/v1/models")["models"], json!([]));
    let (s, v) = json_of(
        &addr,
        "POST",
        "/api/v1/models/77/activate",
        &serde_json::Value::Null,
    );
    assert_eq!(s, 404, "{v}");

    // Train on both trips.
    let (s, m) = json_of(
        &addr,
        "POST",
        "/api/v1/models",
        &json!({"dataset": {"format": "squatwatch-dataset/1", "name": "e2e", "trips": ids}}),
    );
    assert_eq!(s, 202, "{m}");
    let model = m["id"].as_i64().expect("model id");
    let (s, v) = json_of(
        &addr,
        "POST",
        &format!("/api/v1/models/{model}/activate"),
        &serde_json::Value::Null,
    );
    let state = get_json(&addr, &format!("/api/v1/models/{model}"))["state"].clone();
    if state == "training" {
        assert_eq!(s, 409, "activating a model in training: {v}");
    }
    let a = addr.clone();
    wait_until("the model trained", Duration::from_secs(600), || {
        let a = a.clone();
        async move {
            let st = get_json(&a, &format!("/api/v1/models/{model}"))["state"].clone();
            assert_ne!(st, "failed", "training failed");
            st == "ready" || st == "active"
        }
    })
    .await;
    let m = get_json(&addr, &format!("/api/v1/models/{model}"));
    assert!(
        m["provenance"]["patches_per_class"]["squat"].as_u64() > Some(0),
        "{m}"
    );
    assert!(m["report"]["threshold"].as_f64().is_some(), "{m}");
    // Leave-one-defect-out over the trips' measured defects: every defect of the ground
    // truth (the same in both runs' defects.csv), each passage called once, and the
    // deep squats, left out, still called squats in most of their passages.
    let truth = std::fs::read_to_string(dirs[0].join("defects.csv")).expect("defects.csv");
    let truth_ids: Vec<&str> = truth
        .lines()
        .skip(1)
        .filter_map(|l| l.split(',').next())
        .collect();
    let loo = &m["report"]["leave_one_defect_out"];
    assert_eq!(loo["measured_defects"], truth_ids.len(), "{loo}");
    assert_eq!(loo["held_out"], truth_ids.len(), "{loo}");
    for d in loo["defects"].as_array().expect("defects") {
        assert!(truth_ids.contains(&d["id"].as_str().expect("id")), "{d}");
        assert_eq!(d["trips"].as_array().map(Vec::len), Some(2), "{d}");
        let called: u64 = d["called"]
            .as_object()
            .expect("called")
            .values()
            .filter_map(serde_json::Value::as_u64)
            .sum();
        assert_eq!(Some(called), d["passages"].as_u64(), "{d}");
        if ["S1", "S2", "S3"].contains(&d["id"].as_str().unwrap_or("")) {
            let (hits, passages) = (d["hits"].as_u64(), d["passages"].as_u64());
            assert!(hits.zip(passages).is_some_and(|(h, p)| 2 * h > p), "{d}");
        }
    }
    eprintln!("model {model}: provenance {}", m["provenance"]);
    let (s, v) = json_of(
        &addr,
        "POST",
        &format!("/api/v1/models/{model}/activate"),
        &serde_json::Value::Null,
    );
    assert_eq!(s, 200, "{v}");
    assert_eq!(v["trips_queued"], 2, "{v}");
    let processed = |a: String, t: i64| async move {
        let v = get_json(&a, &format!("/api/v1/trips/{t}/detections"));
        assert_ne!(v["processing"]["state"], "failed", "{v}");
        v["processing"]["state"] == "processed"
    };
    for &t in &ids {
        wait_until("the trip processed", Duration::from_secs(300), || {
            processed(addr.clone(), t)
        })
        .await;
    }

    // Every deep squat placed by hand is found on its rail, on every trip.
    let start_km = campaign["start_km"].as_f64().expect("km");
    for &t in &ids {
        let v = get_json(&addr, &format!("/api/v1/trips/{t}/detections"));
        let dets = v["detections"].as_array().expect("detections");
        eprintln!(
            "trip {t}: {} detections, {}",
            dets.len(),
            v["processing"]["summary"]
        );
        for sq in campaign["squats"].as_array().expect("squats") {
            let km = start_km + sq["position_m"].as_f64().expect("pos") / 1000.0;
            let found = dets.iter().any(|d| {
                d["kind"] == "squat"
                    && d["rail"] == sq["rail"]
                    && (d["km"].as_f64().unwrap_or(0.0) - km).abs() <= 0.0005
                    && d["model_id"] == model
            });
            assert!(found, "trip {t}: squat {} not detected: {dets:?}", sq["id"]);
        }
        let (s, csv) = http_with(
            &addr,
            "GET",
            &format!("/api/v1/trips/{t}/detections"),
            "Accept: text/csv\r\n",
            "",
        )
        .expect("csv");
        assert_eq!(s, 200);
        let mut lines = csv.lines();
        assert_eq!(
            lines.next(),
            Some(
                "trip_id,channel,t_s,line,track,km,rail,kind,probability,peak_aba_m_per_s2,site_id"
            )
        );
        assert_eq!(lines.count(), dets.len());
    }

    // The squat map: each deep squat is one site of its rail, detected by both trips
    // (opposite directions and orientations), with a size estimate.
    let map = get_json(&addr, "/api/v1/lines/7001/sites");
    let site_list = map["sites"].as_array().expect("sites").clone();
    let mut s1_site = 0;
    for sq in campaign["squats"].as_array().expect("squats") {
        let km = start_km + sq["position_m"].as_f64().expect("pos") / 1000.0;
        let here: Vec<_> = site_list
            .iter()
            .filter(|s| {
                s["rail"] == sq["rail"] && (s["km"].as_f64().unwrap_or(0.0) - km).abs() <= 0.001
            })
            .collect();
        assert_eq!(here.len(), 1, "squat {}: sites {here:?}", sq["id"]);
        let s = here[0];
        assert_eq!(
            (
                s["kind"].as_str(),
                s["passes_over"].as_i64(),
                s["passes_detected"].as_i64()
            ),
            (Some("squat"), Some(2), Some(2)),
            "{s}"
        );
        assert!(s["depth_mm"].as_f64().is_some_and(|d| d > 0.0), "{s}");
        assert!(s["lat"].as_f64().is_some(), "{s}");
        if sq["id"] == "S1" {
            s1_site = s["id"].as_i64().expect("id");
        }
    }
    for t in &ids {
        let v = get_json(&addr, &format!("/api/v1/trips/{t}/detections"));
        for d in v["detections"].as_array().expect("detections") {
            assert!(
                d["site_id"].as_i64().is_some(),
                "a detection without its site: {d}"
            );
        }
    }
    let (s, csv) =
        http_with(&addr, "GET", "/api/v1/lines/7001/sites?format=csv", "", "").expect("csv");
    assert_eq!(s, 200);
    assert_eq!(csv.lines().count(), site_list.len() + 1);
    let geo = get_json(&addr, "/api/v1/lines/7001/sites?format=geojson");
    assert_eq!(
        geo["features"].as_array().map(Vec::len),
        Some(site_list.len()),
        "{geo}"
    );
    let section = get_json(
        &addr,
        "/api/v1/lines/7001/sites?from_km=20.1&to_km=20.5&kind=squat",
    );
    for s in section["sites"].as_array().expect("sites") {
        let km = s["km"].as_f64().expect("km");
        assert!((20.1..=20.5).contains(&km) && s["kind"] == "squat", "{s}");
    }
    for (path, status, field) in [
        (
            "/api/v1/lines/7001/sites?from_km=21&to_km=20",
            422,
            "query.from_km",
        ),
        ("/api/v1/lines/7001/sites?kind=crack", 422, "query.kind"),
        (
            "/api/v1/lines/7001/sites?since=yesterday",
            422,
            "query.since",
        ),
        ("/api/v1/lines/9999/sites", 404, ""),
    ] {
        let (s, v) = json_of(&addr, "GET", path, &serde_json::Value::Null);
        assert_eq!(s, status, "{path}: {v}");
        if !field.is_empty() {
            assert_eq!(v["errors"][0]["location"], field, "{v}");
        }
    }
    // The offline protocol on the first trip's CSV against its bundle's ground truth:
    // every deep squat was found above, so the severe ones' row counts all passages.
    let first = *ids.iter().min().expect("a trip");
    let (_, csv) = http_with(
        &addr,
        "GET",
        &format!("/api/v1/trips/{first}/detections?format=csv"),
        "",
        "",
    )
    .expect("csv");
    let csv_path = data.path().join("detections.csv");
    std::fs::write(&csv_path, csv).expect("write");
    let evaluate = |extra: &[&str]| {
        Command::new(BIN)
            .arg("evaluate")
            .arg("--detections")
            .arg(&csv_path)
            .arg("--truth")
            .arg(dirs[0].join("defects.csv"))
            .args(extra)
            .env("SQUATWATCH_LOG", "warn")
            .output()
            .expect("evaluate")
    };
    let out = evaluate(&[]);
    let report = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{report} {}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        report.contains("squat severe") && report.contains("false alarms"),
        "{report}"
    );
    let out = evaluate(&["--free-km", "20.5:20.1"]);
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("--free-km"),
        "names the option"
    );

    // Verdicts: bad ones refused; a rejection changes the next training set.
    let (s, v) = json_of(
        &addr,
        "PUT",
        "/api/v1/sites/999999/verdict",
        &json!({"verdict": "confirmed"}),
    );
    assert_eq!(s, 404, "{v}");
    let verdict_path = format!("/api/v1/sites/{s1_site}/verdict");
    let (s, v) = json_of(&addr, "PUT", &verdict_path, &json!({"verdict": "maybe"}));
    assert_eq!(
        (s, v["errors"][0]["location"].as_str()),
        (422, Some("body.verdict")),
        "{v}"
    );
    let (s, v) = json_of(
        &addr,
        "PUT",
        &verdict_path,
        &json!({"verdict": "rejected", "comment": "a weld repair"}),
    );
    assert_eq!((s, v["verdict"].as_str()), (200, Some("rejected")), "{v}");
    let detail = get_json(&addr, &format!("/api/v1/sites/{s1_site}"));
    assert_eq!(
        detail["passes"].as_array().map(Vec::len),
        Some(2),
        "{detail}"
    );
    let (s, m2) = json_of(
        &addr,
        "POST",
        "/api/v1/models",
        &json!({"dataset": {"format": "squatwatch-dataset/1", "name": "e2e-verdicts", "trips": ids}}),
    );
    assert_eq!(s, 202, "{m2}");
    let model2 = m2["id"].as_i64().expect("id");
    let a = addr.clone();
    wait_until("the second model trained", Duration::from_secs(600), || {
        let a = a.clone();
        async move {
            let st = get_json(&a, &format!("/api/v1/models/{model2}"))["state"].clone();
            assert_ne!(st, "failed");
            st == "ready"
        }
    })
    .await;
    let p2 = get_json(&addr, &format!("/api/v1/models/{model2}"))["provenance"].clone();
    let squats = |p: &serde_json::Value| p["patches_per_class"]["squat"].as_i64().unwrap_or(0);
    // S1 is on the right rail: two axles per trip passed it.
    assert_eq!(squats(&m["provenance"]) - squats(&p2), 4, "{p2}");
    for t in p2["trips"].as_array().expect("trips") {
        assert_eq!(t["verdicts"]["defects_rejected"], 1, "{t}");
    }

    // Reprocessing: the old detections stay until the new ones replace them whole.
    let before = get_json(&addr, &format!("/api/v1/trips/{t0}/detections"))["detections"].clone();
    let (s, v) = json_of(
        &addr,
        "POST",
        &format!("/api/v1/trips/{t0}/process"),
        &json!({"model_id": model}),
    );
    assert_eq!(s, 202, "{v}");
    let mid = get_json(&addr, &format!("/api/v1/trips/{t0}/detections"));
    if mid["processing"]["state"] != "processed" {
        assert_eq!(
            mid["detections"], before,
            "detections changed before the commit"
        );
    }
    wait_until("the trip reprocessed", Duration::from_secs(300), || {
        processed(addr.clone(), t0)
    })
    .await;
    let after = get_json(&addr, &format!("/api/v1/trips/{t0}/detections"))["detections"].clone();
    assert_eq!(after, before, "the same model on the same trip");
    stop(up).await;
}
