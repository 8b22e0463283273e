//! A worker process killed (SIGKILL) in the middle of an ingest: the staging files of
//! its unfinished writes are removed by the sweep of orphaned prefixes, or by the
//! re-run of the ingest, which then leaves exactly the recording store of the trip.

use std::path::Path;
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};

use bundle::fixture::FixtureSpec;
use bundle::layout;

use crate::support::{App, Kill, blob_store, files, recording_keys, squatwatch, work};

/// Starts a `squatwatch work` process on the app, waits until it has an unfinished
/// write under `prefix` (a staging file `<key>#<n>`), then kills it.
fn kill_mid_ingest(bin: &Path, app: &App, prefix: &Path) {
    let log = app.dir.path().with_extension("killed.log");
    let mut child = Kill(
        crate::support::work_command(bin, &app.db.url, app.dir.path(), &log)
            .args(["--lease-s", "2", "--rescue-s", "0.2"])
            .spawn()
            .expect("squatwatch work"),
    );
    let start = Instant::now();
    while !files(prefix).iter().any(|f| f.contains('#')) {
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "the worker wrote nothing under {}",
            prefix.display()
        );
        assert!(child.0.try_wait().expect("wait").is_none(), "worker exited");
        std::thread::sleep(Duration::from_millis(10));
    }
    child.0.kill().expect("SIGKILL");
    child.0.wait().expect("reap");
}

#[tokio::test]
async fn a_killed_ingest_leaves_nothing_behind() {
    let bin = squatwatch();
    let mut app = App::without_worker().await;
    // 30 s of 6 channels at 20 kHz (14 MB): long enough to be caught mid-way.
    let spec = FixtureSpec {
        sample_rate_hz: 20_000,
        duration_s: 30.0,
        channels: 6,
        ..Default::default()
    };
    let b = app.submit(&spec.build()).await;
    let key = layout::prefix(b);
    let prefix = app.dir.path().join(&key);
    let blobs = blob_store(&app.dir);

    kill_mid_ingest(&bin, &app, &prefix);
    assert!(files(&prefix).iter().any(|f| f.contains('#')), "no debris");
    // Fresh output is kept (a live ingest looks the same); once old enough it goes.
    let kept = worker::ingest::sweep_orphans(&app.db.pool, &blobs, worker::ingest::ORPHAN_AGE)
        .await
        .expect("sweep");
    assert!(kept.is_empty() && !files(&prefix).is_empty());
    let gone = worker::ingest::sweep_orphans(&app.db.pool, &blobs, Duration::ZERO)
        .await
        .expect("sweep");
    assert_eq!(gone, std::slice::from_ref(&key));
    assert!(!prefix.exists(), "left: {:?}", files(&prefix));

    // Killed again in the retried ingest (the lease expired, the job was rescued), then
    // run to its end by another worker: the re-run starts from an empty prefix.
    kill_mid_ingest(&bin, &app, &prefix);
    app.start_worker().await;
    let v = app.verdict(b).await;
    assert_eq!(v["state"], "accepted", "{v}");
    // Truth: the keys the store layout defines for this recording, nothing else.
    let want: Vec<String> = recording_keys(&key, spec.channels, spec.n_frames() as u64)
        .into_iter()
        .map(|k| k.trim_start_matches(&format!("{key}/")).to_owned())
        .collect();
    assert_eq!(files(&prefix), want);
    // A committed prefix is never an orphan.
    let none = worker::ingest::sweep_orphans(&app.db.pool, &blobs, Duration::ZERO)
        .await
        .expect("sweep");
    assert!(none.is_empty());
    app.stop().await;
}

/// A worker process SIGKILLed at twenty seeded points while it works through seventeen
/// bundles (sixteen valid, one invalid; one more valid bundle whenever the work runs
/// out before the twentieth kill): on restart each bundle ends exactly once,
/// accepted with one trip or rejected with its reason, and the blob store holds the
/// trips' recordings and nothing else (counted: no upload part, no staging file, no
/// recording of a bundle without a trip).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_killed_at_twenty_seeded_points_leaves_each_bundle_decided_once() {
    let bin = squatwatch();
    let app = App::without_worker().await;
    // 20 s of 6 channels (9.6 MB each): enough work for twenty kills.
    let specs: Vec<FixtureSpec> = (0..16)
        .map(|k| FixtureSpec {
            sample_rate_hz: 20_000,
            duration_s: 20.0,
            channels: 6,
            km0: 20.0 + f64::from(k),
            ..Default::default()
        })
        .collect();
    let mut valid = Vec::new();
    for spec in &specs {
        valid.push((app.submit(&spec.build()).await, spec.clone()));
    }
    let mut bad = specs[0].build();
    let pos = String::from_utf8(bad.files["position.csv"].clone()).expect("utf8");
    bad.insert("position.csv", pos.replacen(",80.0,", ",-80.0,", 1));
    let invalid = app.submit(&bad).await;

    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(20_261_218);
    let args = [
        "--lease-s",
        "1",
        "--rescue-s",
        "0.2",
        "--retry-base-ms",
        "100",
        "--concurrency",
        "1",
    ];
    let log = app.dir.path().with_extension("work.log");
    // Twenty kills, each a seeded moment after this worker claimed an ingest. The
    // moments scale with how long an ingest takes on this host now (the first one runs
    // uninterrupted and is timed), so most kills land in a conversion and the later ones
    // in its commit, its cleanup or the next claim, however fast or loaded the host is.
    // A job killed three times is let run, so that no bundle runs out of attempts: the
    // kills spread over the bundles.
    let mut kills = 0;
    let mut spawned = chrono::Utc::now();
    let mut w = work(&bin, &app.db.url, app.dir.path(), &log, &args);
    let t0 = Instant::now();
    let ingest_s: f64 = loop {
        let first: Option<f64> = sqlx::query_scalar(
            "SELECT extract(epoch FROM finalized_at - attempted_at)::float8 FROM job
              WHERE kind = 'ingest' AND state = 'completed' ORDER BY finalized_at LIMIT 1",
        )
        .fetch_optional(&app.db.pool)
        .await
        .expect("first ingest");
        if let Some(s) = first {
            break s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "no ingest finished"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    let kill_window_ms = (1300.0 * ingest_s).clamp(50.0, 10_000.0) as u64;
    eprintln!("an ingest took {ingest_s:.2} s: kills within {kill_window_ms} ms of a claim");
    let mut since = Instant::now();
    while kills < 20 {
        let running: Option<i32> = sqlx::query_scalar(
            "SELECT attempt FROM job WHERE kind = 'ingest' AND state = 'running'
                AND attempted_at > $1 ORDER BY attempted_at DESC LIMIT 1",
        )
        .bind(spawned)
        .fetch_optional(&app.db.pool)
        .await
        .expect("running");
        assert!(
            w.0.try_wait().expect("wait").is_none(),
            "kill {kills}: the worker exited"
        );
        assert!(
            since.elapsed() < Duration::from_secs(60),
            "kill {kills}: no ingest to kill for a minute (the work ran out?)"
        );
        if running.is_none_or(|attempt| attempt > 3) {
            // Kills that land after a conversion use bundles up; a loaded host can
            // run out of them before the twentieth kill. Then one more valid bundle.
            let waiting: i64 = sqlx::query_scalar(
                "SELECT count(*) FROM job WHERE kind = 'ingest'
                    AND state IN ('available', 'running')",
            )
            .fetch_one(&app.db.pool)
            .await
            .expect("ingests left");
            if waiting == 0 {
                let spec = FixtureSpec {
                    km0: 20.0 + valid.len() as f64,
                    ..specs[0].clone()
                };
                valid.push((app.submit(&spec.build()).await, spec));
            }
            tokio::time::sleep(Duration::from_millis(5)).await;
            continue;
        }
        tokio::time::sleep(Duration::from_millis(rng.random_range(0..kill_window_ms))).await;
        w.0.kill().expect("SIGKILL");
        w.0.wait().expect("reap");
        kills += 1;
        since = Instant::now();
        spawned = chrono::Utc::now();
        w = work(&bin, &app.db.url, app.dir.path(), &log, &args);
    }
    drop(w);
    let _last = work(&bin, &app.db.url, app.dir.path(), &log, &args);
    let t0 = Instant::now();
    loop {
        let pending: i64 = sqlx::query_scalar(
            "SELECT (SELECT count(*) FROM bundle WHERE state IN ('queued', 'validating'))
                  + (SELECT count(*) FROM job WHERE state IN ('available', 'running'))
                  + (SELECT count(*) FROM upload)",
        )
        .fetch_one(&app.db.pool)
        .await
        .expect("count");
        if pending == 0 {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(180),
            "{pending} bundles, jobs or uploads left"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }

    let mut want = Vec::new();
    for (id, spec) in &valid {
        let v = app.bundle(*id).await;
        assert_eq!(v["state"], "accepted", "bundle {id}: {v}");
        app.only_trip(&v).await;
        want.extend(recording_keys(
            &bundle::layout::prefix(*id),
            spec.channels,
            spec.n_frames() as u64,
        ));
    }
    assert_eq!(
        db::trips::count_trips(&app.db.pool).await.expect("db"),
        valid.len() as i64
    );
    let v = app.bundle(invalid).await;
    assert_eq!(v["state"], "rejected", "{v}");
    assert!(v["issues"].to_string().contains("speed_kmh"), "{v}");
    want.sort();
    assert_eq!(
        files(app.dir.path()),
        want,
        "the blob store holds the trips' recordings only"
    );
    // The kills really landed in ingests (each left a lease to rescue).
    let rescued: i64 = sqlx::query_scalar(
        "SELECT count(*) FROM job, jsonb_array_elements(errors) e
          WHERE kind = 'ingest' AND e->>'error' LIKE 'lease expired%'",
    )
    .fetch_one(&app.db.pool)
    .await
    .expect("count");
    eprintln!("ingests interrupted by the 20 kills: {rescued}");
    assert!(rescued >= 12, "only {rescued} kills landed in an ingest");
}
