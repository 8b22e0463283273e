//! `cargo run --release -p squatwatch --example map_bench`: the squat map of a 50 km
//! section holding 10,000 defect sites, served by the real router on loopback from a
//! real PostgreSQL (`db::testing`: `DATABASE_URL`'s server, or a throwaway embedded
//! cluster). Prints the latency percentiles of each answer beside the target
//! (p95 ≤ 50 ms for the whole section as JSON).

use std::time::{Duration, Instant};

use db::testing::TestDb;

const SITES: i64 = 10_000;
const SECTION_KM: f64 = 50.0;
const ROUNDS: usize = 200;

fn percentile(sorted: &[Duration], p: f64) -> f64 {
    #[allow(
        clippy::cast_possible_truncation,
        clippy::cast_sign_loss,
        clippy::cast_precision_loss
    )]
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i].as_secs_f64() * 1e3
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> anyhow::Result<()> {
    blob::install_tls_provider();
    let t = TestDb::new().await?;
    // The fixture: 10,000 sites spread over 50 km of line 5510, every field filled as
    // the processing leaves them (a benchmark's setup, like a test's, writes its state
    // directly).
    sqlx::query(
        "INSERT INTO defect_site (line, rail, chainage_m, track, lat_deg, lon_deg, kind, severity,
                                  depth_m, depth_ln_sd, length_m, length_ln_sd, first_seen,
                                  last_seen, passes_detected, passes_over, peak_aba_max_m_per_s2)
         SELECT '5510', CASE WHEN i % 2 = 0 THEN 'left' ELSE 'right' END,
                10000 + i * $2::float8 / $1, '1', 48.1 + i * 1e-5, 11.5 + i * 1e-5,
                (ARRAY['squat', 'squat', 'insulated_joint', 'weld'])[1 + i % 4],
                CASE WHEN i % 4 < 2 THEN (ARRAY['light', 'moderate', 'severe'])[1 + i % 3] END,
                CASE WHEN i % 4 < 2 THEN 4e-4 END, CASE WHEN i % 4 < 2 THEN 0.3 END,
                CASE WHEN i % 4 < 2 THEN 0.04 END, CASE WHEN i % 4 < 2 THEN 0.2 END,
                now() - interval '300 days', now() - (i % 90) * interval '1 day',
                1 + i % 7, 7, 40 + i % 200
           FROM generate_series(0, $1 - 1) AS i",
    )
    .bind(SITES)
    .bind(SECTION_KM * 1000.0)
    .execute(&t.pool)
    .await?;
    // A trip with a position fix on the line, so the line is known.
    sqlx::query(
        "INSERT INTO trip (digest, bundle_id, vehicle, sample_rate_hz, orientation, n_frames,
                           duration_s, blob_prefix, trip_json, file_sha256)
         VALUES ('bench', 1, 'SMW', 20000, 'forward', 1, 1, 'x', '{}', '[]')",
    )
    .execute(&t.pool)
    .await?;
    sqlx::query(
        "INSERT INTO trip_position (trip_id, seq, t_s, line, chainage_m, speed_m_s)
         SELECT id, 0, 0, '5510', 10000, 20 FROM trip",
    )
    .execute(&t.pool)
    .await?;
    let blob_dir = tempfile::tempdir()?;
    let blobs = blob::BlobStore::open(&blob::BlobConfig::Local {
        root: blob_dir.path().to_path_buf(),
        direct_io: false,
    })?;
    // A viewer's token, as a track engineer's browser would hold.
    let (_, token) = server::auth::issue(
        &t.pool,
        "map bench",
        db::tokens::Role::Viewer,
        "bench",
        None,
    )
    .await?;
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let addr = listener.local_addr()?;
    tokio::spawn(server::serve(
        listener,
        server::AppState::new(t.pool.clone(), blobs),
        std::future::pending(),
    ));
    // The database's share: the same query through `db::sites::list`.
    let q = db::sites::SiteQuery {
        line: "5510".into(),
        from_m: Some(10_000.0),
        to_m: Some(10_000.0 + SECTION_KM * 1000.0),
        limit: 10_001,
        ..Default::default()
    };
    let mut db_times = Vec::new();
    for _ in 0..50 {
        let start = Instant::now();
        let rows = db::sites::list(&t.pool, &q).await?;
        anyhow::ensure!(rows.len() as i64 == SITES, "{} sites listed", rows.len());
        db_times.push(start.elapsed());
    }
    db_times.sort();
    println!(
        "  db::sites::list alone            p50 {:6.1} ms, p95 {:6.1} ms",
        percentile(&db_times, 0.5),
        percentile(&db_times, 0.95)
    );
    // The client runs on a thread and runtime of its own, as a browser elsewhere would.
    let report = std::thread::spawn(move || -> anyhow::Result<()> {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()?;
        rt.block_on(client(addr, &token))
    });
    report
        .join()
        .map_err(|_| anyhow::anyhow!("the client thread panicked"))??;
    Ok(())
}

async fn client(addr: std::net::SocketAddr, token: &str) -> anyhow::Result<()> {
    let client = reqwest::Client::builder().build()?;
    let whole = format!("from_km=10&to_km={}", 10.0 + SECTION_KM);
    let cases = [
        (
            "whole section, JSON",
            format!("/api/v1/lines/5510/sites?{whole}"),
            Some(50.0),
        ),
        (
            "whole section, CSV",
            format!("/api/v1/lines/5510/sites?{whole}&format=csv"),
            None,
        ),
        (
            "whole section, GeoJSON",
            format!("/api/v1/lines/5510/sites?{whole}&format=geojson"),
            None,
        ),
        (
            "5 km, severe squats",
            "/api/v1/lines/5510/sites?from_km=20&to_km=25&kind=squat&severity=severe".to_owned(),
            None,
        ),
    ];
    println!("squat map: {SITES} sites over {SECTION_KM} km, {ROUNDS} requests each, one client");
    for (what, path, target) in &cases {
        let url = format!("http://{addr}{path}");
        let mut times = Vec::with_capacity(ROUNDS);
        let mut bytes = 0;
        for _ in 0..ROUNDS + 10 {
            let start = Instant::now();
            let r = client.get(&url).bearer_auth(token).send().await?;
            anyhow::ensure!(r.status().is_success(), "{what}: {}", r.status());
            bytes = r.bytes().await?.len();
            times.push(start.elapsed());
        }
        // The first requests warm the connection and the caches.
        let mut times = times.split_off(10);
        times.sort();
        let p95 = percentile(&times, 0.95);
        let verdict = match target {
            Some(t) if p95 <= *t => format!(" (target p95 ≤ {t} ms: PASS)"),
            Some(t) => format!(" (target p95 ≤ {t} ms: FAIL)"),
            None => String::new(),
        };
        println!(
            "  {what:<24} {bytes:>8} bytes: p50 {:6.1} ms, p90 {:6.1} ms, p95 {:6.1} ms, max {:6.1} ms{verdict}",
            percentile(&times, 0.5),
            percentile(&times, 0.9),
            p95,
            percentile(&times, 1.0)
        );
    }
    Ok(())
}
