//! A parameter study end to end: `squatwatch study` against `squatwatch up` with two
//! worker processes, and the same study run `--local`.

mod common;

use std::process::Command;
use std::time::Duration;

use common::*;

/// Truth: the same 12 cases run on this machine (`--local`: the solver called here,
/// case by case). Submitted to the server, run by two worker processes and fetched by
/// the CLI (which finds `data/admin-token` on its own), the study's table is the same,
/// byte for byte; its cases ran on both workers' Green's functions store, computed once.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_study_run_by_two_workers_gives_the_table_of_a_local_run() {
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
