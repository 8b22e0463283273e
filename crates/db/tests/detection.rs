//! Detector models and trip processing against a real PostgreSQL server: the state
//! machines of `db::models` and `db::detections` and their trigger.

use std::time::Duration;

use db::detections::{self, Detection, Processed};
use db::models::{self, ModelState, NewModel, NotActivated, Trained};
use db::queue::{self, JobState};
use db::testing::TestDb;
use db::trips::{self, NewTrip};
use serde_json::json;

async fn fresh() -> TestDb {
    TestDb::new().await.expect("test database")
}

async fn a_trip(t: &TestDb, digest: &str) -> i64 {
    let trip = NewTrip {
        digest: digest.into(),
        bundle_id: 1,
        vehicle: "SMW".into(),
        recorded_at: None,
        sample_rate_hz: 20_000,
        orientation: "forward".into(),
        n_frames: 20_000,
        duration_s: 1.0,
        blob_prefix: format!("recordings/{digest}"),
        trip_json: json!({}),
        warnings: json!([]),
        file_sha256: json!({}),
        channels: vec![],
        positions: vec![],
        defects: vec![],
    };
    let mut tx = t.pool.begin().await.expect("tx");
    let id = trips::insert_trip(&mut tx, &trip)
        .await
        .expect("insert")
        .expect("new");
    tx.commit().await.expect("commit");
    id
}

async fn a_model(t: &TestDb, name: &str, activate_when_ready: bool) -> models::ModelRecord {
    let mut tx = t.pool.begin().await.expect("tx");
    let new = NewModel {
        name: name.into(),
        feature_version: 1,
        dataset: json!({"name": name}),
        activate_when_ready,
    };
    let id = models::create(&mut tx, &new).await.expect("create");
    tx.commit().await.expect("commit");
    models::get(&t.pool, id).await.expect("get").expect("model")
}

fn trained() -> Trained {
    Trained {
        detector: json!({"model": "stand-in"}),
        provenance: json!({"trips": []}),
        report: json!({"threshold": 0.5}),
    }
}

async fn finish(t: &TestDb, m: &models::ModelRecord, job_id: i64) -> serde_json::Value {
    let mut tx = t.pool.begin().await.expect("tx");
    let v = models::finish_trained(&mut tx, m.id, job_id, &trained())
        .await
        .expect("finish");
    tx.commit().await.expect("commit");
    v
}

fn detection(channel: i32, chainage_m: f64) -> Detection {
    Detection {
        channel,
        t_s: chainage_m / 20.0,
        line: "5510".into(),
        track: Some("1".into()),
        chainage_m,
        rail: "left".into(),
        kind: "squat".into(),
        probability: 0.9,
        defect_score: 0.95,
        peak_aba_m_per_s2: 80.0,
        speed_m_s: 20.0,
        confirmed: true,
        lat_deg: None,
        lon_deg: None,
        depth_m: None,
        depth_ln_sd: None,
        length_m: None,
        length_ln_sd: None,
        site_id: None,
    }
}

async fn commit(t: &TestDb, trip: i64, job: i64, model: i64, n: usize) -> serde_json::Value {
    let p = Processed {
        model_id: model,
        summary: json!({"detections": n}),
        detections: (0..n).map(|i| detection(0, 100.0 + i as f64)).collect(),
    };
    let mut tx = t.pool.begin().await.expect("tx");
    if !detections::is_current(&mut tx, trip, job)
        .await
        .expect("current")
    {
        return json!({"state": "superseded"});
    }
    let v = detections::replace(&mut tx, trip, &p)
        .await
        .expect("replace");
    tx.commit().await.expect("commit");
    v
}

async fn request(t: &TestDb, trip: i64, model: i64) -> i64 {
    let mut tx = t.pool.begin().await.expect("tx");
    let j = detections::request(&mut tx, trip, model)
        .await
        .expect("request");
    tx.commit().await.expect("commit");
    j
}

/// Claims every available job, as a worker would.
async fn claim_all(t: &TestDb) -> Vec<queue::ClaimedJob> {
    queue::claim(
        &t.pool,
        &["default".into()],
        100,
        Duration::from_secs(30),
        "w",
    )
    .await
    .expect("claim")
}

/// Fails a claimed job for good with `error`.
async fn discard(t: &TestDb, c: &queue::ClaimedJob, error: &str) {
    queue::fail(
        &t.pool,
        c.lease(),
        1,
        error,
        true,
        &queue::RetryPolicy::default(),
    )
    .await
    .expect("fail");
}

/// Truth: the lifecycle's diagram (`db::models`). A training model has its job and
/// cannot be activated; only its own job's result makes it ready; activating makes it
/// the one active model (the previous one ready again) and queues every trip.
#[tokio::test]
async fn a_model_trains_becomes_ready_and_one_model_at_a_time_is_active() {
    let t = fresh().await;
    let trips = [a_trip(&t, "a").await, a_trip(&t, "b").await];
    let m1 = a_model(&t, "first", false).await;
    assert_eq!(m1.state, ModelState::Training);
    let job = m1.job_id.expect("a training job");
    let j = queue::get(&t.pool, job).await.expect("job").expect("job");
    assert_eq!(
        (j.kind.as_str(), j.state),
        (models::TRAIN_KIND, JobState::Available)
    );
    let mut tx = t.pool.begin().await.expect("tx");
    let refused = models::try_activate(&mut tx, m1.id).await.expect("try");
    assert_eq!(refused, Err(NotActivated::NotReady(ModelState::Training)));
    assert_eq!(
        models::try_activate(&mut tx, 9_999).await.expect("try"),
        Err(NotActivated::Missing)
    );
    tx.rollback().await.expect("rollback");

    // Another job's result changes nothing.
    assert_eq!(finish(&t, &m1, job + 1000).await["state"], "superseded");
    assert_eq!(
        models::get(&t.pool, m1.id)
            .await
            .expect("get")
            .expect("m")
            .state,
        ModelState::Training
    );
    assert_eq!(finish(&t, &m1, job).await["state"], "ready");
    assert!(
        models::detector(&t.pool, m1.id)
            .await
            .expect("artefact")
            .is_some()
    );

    let mut tx = t.pool.begin().await.expect("tx");
    let a = models::activate(&mut tx, m1.id).await.expect("activate");
    tx.commit().await.expect("commit");
    assert_eq!(a.trips_queued, trips.len() as u64);
    assert_eq!(models::active(&t.pool).await.expect("active"), Some(m1.id));
    for &trip in &trips {
        let p = detections::processing(&t.pool, trip)
            .await
            .expect("p")
            .expect("requested");
        assert_eq!(p.requested_model_id, m1.id);
    }

    // A model created to activate itself does so with its result.
    let m2 = a_model(&t, "second", true).await;
    assert_eq!(
        finish(&t, &m2, m2.job_id.expect("job")).await["state"],
        "active"
    );
    assert_eq!(models::active(&t.pool).await.expect("active"), Some(m2.id));
    assert_eq!(
        models::get(&t.pool, m1.id)
            .await
            .expect("get")
            .expect("m")
            .state,
        ModelState::Ready
    );
    for &trip in &trips {
        let p = detections::processing(&t.pool, trip)
            .await
            .expect("p")
            .expect("requested");
        assert_eq!(
            p.requested_model_id, m2.id,
            "every trip requeued with the new model"
        );
    }
}

/// Truth: the trigger's contract. A training job discarded after a permanent failure
/// leaves its model `failed` with the job's error, in the transaction that ends it.
#[tokio::test]
async fn a_discarded_training_job_fails_its_model_with_the_error() {
    let t = fresh().await;
    let m = a_model(&t, "doomed", false).await;
    let claimed = claim_all(&t).await;
    assert_eq!(claimed.len(), 1);
    discard(&t, &claimed[0], "training data: no squat patch").await;
    let after = models::get(&t.pool, m.id).await.expect("get").expect("m");
    assert_eq!(after.state, ModelState::Failed);
    let why = after.failure.expect("a reason");
    assert!(why.contains("no squat patch"), "{why}");
}

/// Truths: the replacement is whole (the rows after a commit are exactly the commit's),
/// a superseded job's commit changes nothing, and a processing job that fails leaves
/// the previous detections and records why.
#[tokio::test]
async fn detections_are_replaced_whole_and_only_by_the_current_request() {
    let t = fresh().await;
    let trip = a_trip(&t, "c").await;
    let m = a_model(&t, "m", false).await;
    finish(&t, &m, m.job_id.expect("job")).await;
    let n_rows = |t: &TestDb| {
        let pool = t.pool.clone();
        async move { detections::list(&pool, trip).await.expect("list").len() }
    };
    let job_a = request(&t, trip, m.id).await;
    assert_eq!(commit(&t, trip, job_a, m.id, 3).await["state"], "processed");
    assert_eq!(n_rows(&t).await, 3);
    let rows = detections::list(&t.pool, trip).await.expect("list");
    assert_eq!(rows.iter().map(|r| r.seq).collect::<Vec<_>>(), [0, 1, 2]);
    assert_eq!(rows[1].detection, detection(0, 101.0));

    // The same model again dedupes to the job queued; once that one is done, a new job.
    queue::cancel(&t.pool, job_a).await.expect("finish a");
    let job_b = request(&t, trip, m.id).await;
    assert_ne!(job_b, job_a);
    assert_eq!(
        commit(&t, trip, job_a, m.id, 7).await["state"],
        "superseded"
    );
    assert_eq!(n_rows(&t).await, 3, "a superseded job wrote");
    assert_eq!(commit(&t, trip, job_b, m.id, 1).await["state"], "processed");
    assert_eq!(n_rows(&t).await, 1);

    // A request whose job is discarded: the old detections stay, the failure is told.
    for c in claim_all(&t).await {
        discard(&t, &c, "done").await;
    }
    let job_c = request(&t, trip, m.id).await;
    let claimed = claim_all(&t).await;
    let c = claimed
        .iter()
        .find(|c| c.id == job_c)
        .expect("the processing job");
    discard(&t, c, "recording store: gone").await;
    let p = detections::processing(&t.pool, trip)
        .await
        .expect("p")
        .expect("row");
    assert!(
        p.failure
            .as_deref()
            .is_some_and(|f| f.contains("recording store: gone")),
        "{p:?}"
    );
    assert_eq!(n_rows(&t).await, 1, "the previous detections stay");
}

async fn trip_on(t: &TestDb, digest: &str, from_m: f64, to_m: f64) -> i64 {
    let id = a_trip(t, digest).await;
    for (seq, (ts, m)) in [(0.0, from_m), (10.0, to_m)].into_iter().enumerate() {
        // Positions of the fixture trip (a test writes its state directly).
        sqlx::query(
            "INSERT INTO trip_position (trip_id, seq, t_s, line, chainage_m, speed_m_s)
             VALUES ($1, $2, $3, '5510', $4, 20)",
        )
        .bind(id)
        .bind(seq as i32)
        .bind(ts)
        .bind(m)
        .execute(&t.pool)
        .await
        .expect("fix");
    }
    id
}

/// Commits `n` detections at `chainage_m` for the trip, assigned to `site` (or to a new
/// site there), as the processing commit does; returns the site id, if any.
async fn process_at(t: &TestDb, trip: i64, model: i64, at: Option<f64>) -> Option<i64> {
    let job = request(t, trip, model).await;
    let mut tx = t.pool.begin().await.expect("tx");
    assert!(
        detections::is_current(&mut tx, trip, job)
            .await
            .expect("current")
    );
    let before = db::sites::touched_by(&mut *tx, trip)
        .await
        .expect("touched");
    db::sites::lock_lines(&mut tx, &["5510".into()])
        .await
        .expect("lock");
    let mut created = Vec::new();
    let mut dets = Vec::new();
    if let Some(c) = at {
        let known = db::sites::near(&mut *tx, "5510", c - 1.0, c + 1.0)
            .await
            .expect("near");
        let site = match known.first() {
            Some(s) => s.id,
            None => {
                let new = db::sites::NewSite {
                    line: "5510".into(),
                    rail: "left".into(),
                    chainage_m: c,
                    kind: "squat".into(),
                };
                created = db::sites::create(&mut tx, &[new]).await.expect("create");
                created[0]
            }
        };
        dets = (0..2)
            .map(|ch| Detection {
                site_id: Some(site),
                ..detection(ch, c)
            })
            .collect();
    }
    let p = Processed {
        model_id: model,
        summary: json!({}),
        detections: dets,
    };
    detections::replace(&mut tx, trip, &p)
        .await
        .expect("replace");
    db::sites::refresh(&mut tx, trip, &before, &created)
        .await
        .expect("refresh");
    tx.commit().await.expect("commit");
    p.detections.first().and_then(|d| d.site_id)
}

/// Truths from the definition of a pass: every processed trip whose extent covers a
/// site passed it, detected or not, including trips processed before the site existed;
/// a site without detections goes unless an engineer's verdict keeps it.
#[tokio::test]
async fn sites_count_passes_without_detections_and_go_when_nothing_sees_them() {
    let t = fresh().await;
    let m = a_model(&t, "m", false).await;
    finish(&t, &m, m.job_id.expect("job")).await;
    let early = trip_on(&t, "early", 0.0, 1000.0).await;
    let a = trip_on(&t, "a", 0.0, 1000.0).await;
    let b = trip_on(&t, "b", 1000.0, 0.0).await;
    let elsewhere = trip_on(&t, "far", 5000.0, 6000.0).await;
    assert_eq!(process_at(&t, early, m.id, None).await, None);
    let site = process_at(&t, a, m.id, Some(200.0)).await.expect("a site");
    assert_eq!(process_at(&t, b, m.id, None).await, None);
    assert_eq!(process_at(&t, elsewhere, m.id, None).await, None);
    let s = db::sites::get(&t.pool, site)
        .await
        .expect("get")
        .expect("site");
    assert_eq!(
        (s.passes_detected, s.passes_over),
        (1, 3),
        "early, a and b passed it: {s:?}"
    );
    assert_eq!(s.peak_aba_max_m_per_s2, Some(80.0));
    let passes = db::sites::passes(&t.pool, site).await.expect("passes");
    let detected: Vec<(i64, i32)> = passes.iter().map(|p| (p.trip_id, p.detections)).collect();
    assert_eq!(detected.len(), 3);
    assert!(
        detected.contains(&(a, 2)) && detected.contains(&(b, 0)) && detected.contains(&(early, 0))
    );

    // b now sees it too (the same site, within the tolerance).
    assert_eq!(process_at(&t, b, m.id, Some(200.4)).await, Some(site));
    let s = db::sites::get(&t.pool, site)
        .await
        .expect("get")
        .expect("site");
    assert_eq!((s.passes_detected, s.passes_over), (2, 3));
    assert!(
        (s.chainage_m - 200.2).abs() < 1e-9,
        "mean of its detections: {}",
        s.chainage_m
    );

    // Nobody sees it any more: gone, unless it has a verdict.
    process_at(&t, a, m.id, None).await;
    process_at(&t, b, m.id, None).await;
    assert!(db::sites::get(&t.pool, site).await.expect("get").is_none());
    let kept = process_at(&t, a, m.id, Some(700.0)).await.expect("a site");
    db::sites::set_verdict(
        &t.pool,
        kept,
        db::sites::Verdict::Confirmed,
        Some("seen on site"),
    )
    .await
    .expect("verdict")
    .expect("site");
    process_at(&t, a, m.id, None).await;
    let s = db::sites::get(&t.pool, kept)
        .await
        .expect("get")
        .expect("kept by its verdict");
    assert_eq!(
        (s.passes_detected, s.verdict.as_deref()),
        (0, Some("confirmed"))
    );
}

/// Truth: a crash mid-commit is a transaction never committed. A replacement abandoned
/// after its delete and inserts (its connection dropped, as when the worker dies) leaves
/// the previous detections and their processing row as they were.
#[tokio::test]
async fn a_replacement_abandoned_mid_way_leaves_the_old_detections() {
    let t = fresh().await;
    let trip = a_trip(&t, "crash").await;
    let m = a_model(&t, "m", false).await;
    finish(&t, &m, m.job_id.expect("job")).await;
    let job = request(&t, trip, m.id).await;
    commit(&t, trip, job, m.id, 3).await;
    let before = detections::list(&t.pool, trip).await.expect("list");
    let processed_before = detections::processing(&t.pool, trip)
        .await
        .expect("p")
        .expect("row");
    {
        let mut tx = t.pool.begin().await.expect("tx");
        assert!(
            detections::is_current(&mut tx, trip, job)
                .await
                .expect("current")
        );
        let p = Processed {
            model_id: m.id,
            summary: json!({"detections": 9}),
            detections: (0..9).map(|i| detection(1, 300.0 + f64::from(i))).collect(),
        };
        detections::replace(&mut tx, trip, &p)
            .await
            .expect("replace");
        // Dropped here without a commit.
    }
    assert_eq!(detections::list(&t.pool, trip).await.expect("list"), before);
    let after = detections::processing(&t.pool, trip)
        .await
        .expect("p")
        .expect("row");
    assert_eq!(after, processed_before);
}
