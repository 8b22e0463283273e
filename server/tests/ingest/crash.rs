//! A worker process killed (SIGKILL) in the middle of an ingest: the staging files of
//! its unfinished writes are removed by the sweep of orphaned prefixes, or by the
//! re-run of the ingest, which then leaves exactly the recording store of the trip.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use bundle::fixture::FixtureSpec;
use bundle::layout;

use crate::support::{App, Kill, blob_store, squatwatch};

/// Every file below `dir`, relative to it.
fn files(dir: &Path) -> Vec<String> {
    fn walk(base: &Path, d: &Path, out: &mut Vec<String>) {
        for e in std::fs::read_dir(d).into_iter().flatten().flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(base, &p, out);
            } else if let Ok(r) = p.strip_prefix(base) {
                out.push(r.display().to_string());
            }
        }
    }
    let mut v = Vec::new();
    walk(dir, dir, &mut v);
    v.sort();
    v
}

/// Starts a `squatwatch work` process on the app, waits until it has an unfinished
/// write under `prefix` (a staging file `<key>#<n>`), then kills it.
fn kill_mid_ingest(bin: &PathBuf, app: &App, prefix: &Path) {
    let mut child = Kill(
        Command::new(bin)
            .arg("work")
            .arg("--database-url")
            .arg(&app.db.url)
            .arg("--blob-dir")
            .arg(app.dir.path())
            .arg("--data-dir")
            .arg(app.dir.path().join("worker-data"))
            .args(["--lease-s", "2", "--rescue-s", "0.2"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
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
    let n = spec.n_frames() as u64;
    let n_stft = (n - 1024) / 256 + 1;
    let mut want = Vec::new();
    for ch in 0..spec.channels {
        want.push(layout::sample_key(&key, ch));
        want.extend((1..=bundle::store::n_levels(n)).map(|l| layout::envelope_key(&key, ch, l)));
        want.extend(
            (0..layout::n_levels(n_stft, layout::BASE_FRAMES))
                .map(|k| layout::spectro_key(&key, ch, k)),
        );
    }
    let mut want: Vec<String> = want
        .into_iter()
        .map(|k| k.trim_start_matches(&format!("{key}/")).to_owned())
        .collect();
    want.sort();
    assert_eq!(files(&prefix), want);
    // A committed prefix is never an orphan.
    let none = worker::ingest::sweep_orphans(&app.db.pool, &blobs, Duration::ZERO)
        .await
        .expect("sweep");
    assert!(none.is_empty());
    app.stop().await;
}
