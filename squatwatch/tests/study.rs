//! A parameter study end to end: `squatwatch study` against `squatwatch up` with two
//! worker processes, and the same study run `--local`.

mod common;

use std::process::Command;
use std::time::Duration;

use common::*;
use serde_json::json;

/// `squatwatch up` with two worker processes, no demo and no default model, ready and
/// its admin token in use: its data folder, address and process.
async fn up_with_two_workers() -> (DataDir, String, Proc) {
    let dir = DataDir::new();
    let addr = format!("127.0.0.1:{}", free_port());
    let up = Proc(
        up_command(
            &dir.path().join("data"),
            &addr,
            &["--workers", "2", "--no-demo", "--no-default-model"],
        )
        .spawn()
        .expect("spawn up"),
    );
    let a = addr.clone();
    wait_until("readyz", Duration::from_secs(120), || {
        let a = a.clone();
        async move { http_get(&a, "/readyz").is_ok_and(|(s, _)| s == 200) }
    })
    .await;
    use_admin_token_of(&dir.path().join("data")).await;
    (dir, addr, up)
}

/// Truth: the same 12 cases run on this machine (`--local`: the solver called here,
/// case by case). Submitted to the server, run by two worker processes and fetched by
/// the CLI (which finds `data/admin-token` on its own), the study's table is the same,
/// byte for byte; its cases ran on both workers' Green's functions store, computed once.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_study_run_by_two_workers_gives_the_table_of_a_local_run() {
    let (dir, addr, up) = up_with_two_workers().await;
    let study = dir.path().join("study.json");
    std::fs::write(
        &study,
        r#"{"axes": [
            {"path": "surface.squats[0].depth_mm", "values": [0.2, 0.5, 1.0]},
            {"path": "track.pad_stiffness_mn_per_m", "values": [100, 400]},
            {"path": "speed_kmh", "values": [60, 100]}
        ]}"#,
    )
    .expect("study");
    let cli = |extra: &[&str], out: &str| {
        Command::new(BIN)
            .current_dir(dir.path())
            .env_remove("SQUATWATCH_TOKEN")
            .env_remove("SQUATWATCH_TOKEN_FILE")
            .env("SQUATWATCH_LOG", "warn")
            .arg("study")
            .arg(&study)
            .args(["--server", &format!("http://{addr}")])
            .args(["--out", out])
            .args(["--cache-dir", "local-green"])
            .args(extra)
            .output()
            .expect("study")
    };
    // Blocks this runtime thread only: nothing of the test runs meanwhile.
    let remote = cli(&[], "remote.csv");
    assert!(
        remote.status.success(),
        "{}",
        String::from_utf8_lossy(&remote.stderr)
    );
    let local = cli(&["--local"], "local.csv");
    assert!(
        local.status.success(),
        "{}",
        String::from_utf8_lossy(&local.stderr)
    );
    let remote = std::fs::read_to_string(dir.path().join("remote.csv")).expect("remote table");
    let local = std::fs::read_to_string(dir.path().join("local.csv")).expect("local table");
    assert_eq!(remote.lines().count(), 13, "{remote}");
    assert_eq!(remote, local, "the server's table is the local one");
    // Two speeds: two sets of Green's functions computed for the whole study, the other
    // ten cases read them from the shared store.
    let (_, metrics) = http_get(&addr, "/metrics").expect("metrics");
    let count = |origin: &str| {
        metrics
            .lines()
            .find(|l| {
                l.starts_with(&format!(
                    "squatwatch_green_functions_total{{origin=\"{origin}\"}}"
                ))
            })
            .and_then(|l| l.rsplit(' ').next())
            .and_then(|n| n.parse::<u64>().ok())
            .unwrap_or(0)
    };
    assert_eq!(
        count("computed"),
        4,
        "2 speeds x 2 pad stiffnesses: {metrics}"
    );
    assert_eq!(
        count("computed") + count("shared") + count("local"),
        12,
        "{metrics}"
    );
    stop(up).await;
}

/// A study's ended passage as training data. Truths: each case that ran is one
/// labelled passage of its scenario's defect (two squats, a weld and a joint: that
/// many defect patches of those classes), a case that failed in the solver is left out,
/// and a dataset naming a study that is missing or whose run is too short for a patch
/// is refused naming the study and the case, with no model created.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_studys_passages_are_labelled_training_patches() {
    let (_dir, addr, up) = up_with_two_workers().await;
    // 80 km/h: a patch needs 23.5 m of run on each side of its defect.
    let run = json!({"start_m": -24.5, "end_m": 25.5});
    let rough = json!({"seed": 5, "offset_db": 0});
    let surface = |squats: serde_json::Value,
                   welds: serde_json::Value,
                   joints: serde_json::Value| {
        json!({"squats": squats, "welds": welds, "joints": joints, "random_roughness": rough})
    };
    let squat = |depth: f64| json!([{"depth_mm": depth, "length_mm": 40, "width_mm": 30, "bay": 1, "position_in_bay": 0.5}]);
    let none = json!([]);
    let cases = json!([
        {"run": run, "surface": surface(squat(0.9), none.clone(), none.clone())},
        {"run": run, "surface": surface(squat(0.4), none.clone(), none.clone())},
        {"run": run, "surface": surface(none.clone(), json!([{"height_mm": 0.3, "length_mm": 40, "position_m": 0.9}]), none.clone())},
        {"run": run, "surface": surface(none.clone(), none.clone(), json!([{"position_m": 0.9}]))},
        // Loses contact for longer than it may: the solver refuses it.
        {"run": {"start_m": -24.5, "end_m": 25.5, "max_loss_of_contact_ms": 0.001},
         "surface": surface(squat(1.4), none.clone(), none.clone())}
    ]);
    let ended = |a: String, id: i64| async move {
        let v = get_json(&a, &format!("/api/v1/studies/{id}"));
        v["state"] == "done"
    };
    let (s, v) = json_of(&addr, "POST", "/api/v1/studies", &json!({"cases": cases}));
    assert_eq!(s, 202, "{v}");
    let study = v["id"].as_i64().expect("study id");
    let (s, v) = json_of(&addr, "POST", "/api/v1/studies", &json!({"cases": [{}]}));
    assert_eq!(s, 202, "{v}");
    let short = v["id"].as_i64().expect("study id");
    for id in [study, short] {
        wait_until("the study ended", Duration::from_secs(300), || {
            ended(addr.clone(), id)
        })
        .await;
    }
    let v = get_json(&addr, &format!("/api/v1/studies/{study}"));
    assert_eq!(v["cases"]["failed"], 1, "{v}");
    let models = || {
        get_json(&addr, "/api/v1/models")["models"]
            .as_array()
            .map(Vec::len)
    };
    let dataset = |studies: serde_json::Value| json!({"dataset": {"format": "squatwatch-dataset/1", "name": "study", "studies": studies}});
    for (studies, location, says) in [
        (
            json!([{"study_id": 999_999}]),
            "body.dataset.studies[0].study_id",
            "does not exist".to_owned(),
        ),
        (
            json!([{"study_id": study}, {"study_id": short}]),
            "body.dataset.studies[1].study_id",
            "case 0: the squat".to_owned(),
        ),
        (
            json!([{"study_id": study, "noise_rms_m_per_s2": -1}]),
            "body.dataset.studies[0].noise_rms_m_per_s2",
            "must be in".to_owned(),
        ),
    ] {
        let (s, p) = json_of(&addr, "POST", "/api/v1/models", &dataset(studies));
        assert_eq!(s, 422, "{p}");
        let named = p["errors"].as_array().into_iter().flatten().any(|e| {
            e["location"] == location && e["reason"].as_str().is_some_and(|r| r.contains(&says))
        });
        assert!(named, "{location}: {p}");
    }
    assert_eq!(models(), Some(0), "nothing created");
    // The study alongside a small campaign, for the plain track and more defects.
    let campaign = json!({
        "format": "squatwatch-campaign/1", "name": "study-e2e", "seed": 77,
        "line": "7002", "start_km": 3.0, "length_m": 500,
        "contact": "hertz", "lateral_channels": false,
        "squats": [
            {"id": "S1", "position_m": 120.0, "rail": "right", "depth_mm": 1.0, "length_mm": 50, "width_mm": 40},
            {"id": "S2", "position_m": 330.0, "rail": "left", "depth_mm": 0.6, "length_mm": 40, "width_mm": 30}
        ],
        "joints": [{"id": "J1", "position_m": 250.0}],
        "welds": [{"id": "W1", "position_m": 400.0, "rail": "left", "height_mm": 0.25, "length_mm": 40}],
        "runs": [{"recorded_at": "2026-05-01T08:00:00Z", "travel": "increasing", "orientation": "forward", "cruise_speed_kmh": 80}]
    });
    let mut body = dataset(json!([{"study_id": study, "seed": 3}]));
    body["dataset"]["campaigns"] = json!([campaign]);
    let (s, m) = json_of(&addr, "POST", "/api/v1/models", &body);
    assert_eq!(s, 202, "{m}");
    let model = m["id"].as_i64().expect("model id");
    let a = addr.clone();
    wait_until("the model trained", Duration::from_secs(600), || {
        let a = a.clone();
        async move {
            let m = get_json(&a, &format!("/api/v1/models/{model}"));
            assert_ne!(m["state"], "failed", "training failed: {m}");
            m["state"] == "ready"
        }
    })
    .await;
    let m = get_json(&addr, &format!("/api/v1/models/{model}"));
    let read = &m["provenance"]["studies"][0];
    assert_eq!(read["study_id"], study, "{m}");
    assert_eq!(
        (read["cases"].as_u64(), read["cases_used"].as_u64()),
        (Some(5), Some(4)),
        "{read}"
    );
    assert_eq!(
        read["defect_patches"],
        json!({"squat": 2, "weld": 1, "insulated_joint": 1}),
        "{read}"
    );
    let per_class = &m["provenance"]["patches_per_class"];
    assert!(
        per_class["squat"].as_u64() > Some(2),
        "the campaign's too: {per_class}"
    );
    stop(up).await;
}
