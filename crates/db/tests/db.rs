//! The database layer against a real PostgreSQL server (see `db::testing`).

use std::time::Duration;

use db::embedded::{Durability, EmbeddedPostgres};
use db::queue::{self, JobState, NewJob};
use db::testing::TestDb;
use serde_json::json;

async fn fresh() -> TestDb {
    TestDb::new().await.expect("test database")
}

const LEASE: Duration = Duration::from_secs(30);

/// A rescued job waits the retry policy's delay for its attempt, as after a failure
/// (truth: base · 2^(attempt−1) · (1 ± jitter), capped at max), so a job that kills
/// its worker does not run again at once; with attempts used up it is discarded.
#[tokio::test]
async fn a_rescued_job_backs_off_like_a_failed_one() {
    let t = fresh().await;
    let policy = queue::RetryPolicy {
        base: Duration::from_secs(3),
        max: Duration::from_secs(20),
        jitter: 0.1,
    };
    let mut conn = t.pool.acquire().await.expect("conn");
    let mut ids = Vec::new();
    for _ in 0..4 {
        let job = NewJob::new("sleep", json!({})).max_attempts(4);
        ids.push(queue::enqueue(&mut conn, &job).await.expect("enqueue"));
    }
    // Attempts 1..4 used, as by earlier claims; every lease expired.
    for (i, id) in ids.iter().enumerate() {
        sqlx::query(
            "UPDATE job SET state = 'running', attempt = $2, lease_token = gen_random_uuid(),
                            lease_expires_at = now() - interval '1 s' WHERE id = $1",
        )
        .bind(id)
        .bind(i as i32 + 1)
        .execute(&t.pool)
        .await
        .expect("expire");
    }
    assert_eq!(
        queue::rescue_expired(&t.pool, &policy)
            .await
            .expect("rescue"),
        4
    );
    for (i, id) in ids.iter().enumerate() {
        let row: (JobState, f64) = sqlx::query_as(
            "SELECT state, extract(epoch FROM scheduled_at - now())::float8 FROM job WHERE id = $1",
        )
        .bind(id)
        .fetch_one(&t.pool)
        .await
        .expect("row");
        if i == 3 {
            assert_eq!(row.0, JobState::Discarded);
            continue;
        }
        let nominal = (3.0 * 2f64.powi(i as i32)).min(20.0);
        assert_eq!(row.0, JobState::Available);
        assert!(
            row.1 >= nominal * 0.9 - 0.5 && row.1 <= nominal * 1.1,
            "attempt {}: delay {} s, nominal {nominal} s",
            i + 1,
            row.1
        );
    }
}

#[tokio::test]
async fn completion_with_a_stale_lease_token_is_rejected_and_changes_nothing() {
    let t = fresh().await;
    let mut conn = t.pool.acquire().await.expect("conn");
    let id = queue::enqueue(&mut conn, &NewJob::new("sleep", json!({})))
        .await
        .expect("enqueue");
    let first = queue::claim(&t.pool, &["default".into()], 1, LEASE, "w1")
        .await
        .expect("claim");
    assert_eq!(first.len(), 1);
    let stale = first[0].lease();
    // The lease is lost (as after a crash) and the job is claimed again: a new token.
    sqlx::query("UPDATE job SET lease_expires_at = now() - interval '1 s' WHERE id = $1")
        .bind(id)
        .execute(&t.pool)
        .await
        .expect("expire");
    let at_once = queue::RetryPolicy {
        base: Duration::ZERO,
        ..Default::default()
    };
    assert_eq!(
        queue::rescue_expired(&t.pool, &at_once)
            .await
            .expect("rescue"),
        1
    );
    let second = queue::claim(&t.pool, &["default".into()], 1, LEASE, "w2")
        .await
        .expect("claim");
    assert_eq!(second[0].id, id);
    assert_ne!(second[0].lease_token, stale.token);

    // The stale holder writes its results and tries to complete in one transaction.
    let mut tx = t.pool.begin().await.expect("begin");
    queue::record_diagnostic_effect(&mut tx, id, 1, "w1")
        .await
        .expect("effect");
    let err = queue::complete(&mut tx, stale, Some(&json!({"from": "stale"}))).await;
    assert!(matches!(err, Err(db::DbError::LeaseLost { job_id }) if job_id == id));
    drop(tx); // rolls back, taking the effect with it

    let job = queue::get(&t.pool, id).await.expect("get").expect("row");
    assert_eq!(job.state, JobState::Running);
    assert_eq!(job.worker_id.as_deref(), Some("w2"));
    assert_eq!(job.result, None);
    assert!(
        queue::diagnostic_effect_counts(&t.pool)
            .await
            .expect("counts")
            .is_empty()
    );
    // Stale heartbeats, failures and releases match no row either.
    assert_eq!(
        queue::heartbeat(&t.pool, stale, LEASE, None)
            .await
            .expect("hb"),
        queue::Heartbeat::LeaseLost
    );
    assert!(!queue::release(&t.pool, stale).await.expect("release"));
    let current = second[0].lease();
    let mut tx = t.pool.begin().await.expect("begin");
    queue::complete(&mut tx, current, None)
        .await
        .expect("current token completes");
    tx.commit().await.expect("commit");
}

#[tokio::test]
async fn an_enqueue_inside_a_rolled_back_transaction_never_becomes_visible() {
    let t = fresh().await;
    let mut listener = db::listen_for_jobs(&t.pool).await.expect("listen");
    let mut tx = t.pool.begin().await.expect("begin");
    let id = queue::enqueue(&mut tx, &NewJob::new("noop", json!({})))
        .await
        .expect("enqueue");
    tx.rollback().await.expect("rollback");
    assert!(queue::get(&t.pool, id).await.expect("get").is_none());
    let claimed = queue::claim(&t.pool, &["default".into()], 10, LEASE, "w")
        .await
        .expect("claim");
    assert!(claimed.is_empty());
    // NOTIFY is transactional too: no wake-up was delivered.
    let note = tokio::time::timeout(Duration::from_millis(300), listener.recv()).await;
    assert!(note.is_err(), "a rolled-back enqueue must not notify");

    // Control: a committed enqueue is visible and notifies with the queue name.
    let mut tx = t.pool.begin().await.expect("begin");
    queue::enqueue(&mut tx, &NewJob::new("noop", json!({})).queue("q2"))
        .await
        .expect("enqueue");
    tx.commit().await.expect("commit");
    let note = tokio::time::timeout(Duration::from_secs(5), listener.recv())
        .await
        .expect("notified")
        .expect("notification");
    assert_eq!(note.payload(), "q2");
}

#[tokio::test]
async fn unique_keys_deduplicate_unfinished_jobs_only() {
    let t = fresh().await;
    let mut conn = t.pool.acquire().await.expect("conn");
    let job = NewJob::new("noop", json!({})).unique_key("trip-7");
    let a = queue::enqueue(&mut conn, &job).await.expect("a");
    let b = queue::enqueue(&mut conn, &job).await.expect("b");
    assert_eq!(a, b);
    let c = queue::claim(&t.pool, &["default".into()], 1, LEASE, "w")
        .await
        .expect("claim");
    let mut tx = t.pool.begin().await.expect("begin");
    queue::complete(&mut tx, c[0].lease(), None)
        .await
        .expect("complete");
    tx.commit().await.expect("commit");
    let d = queue::enqueue(&mut conn, &job).await.expect("d");
    assert_ne!(a, d, "a finished job does not block a new one with its key");
}

/// Truth: `enqueue` one job at a time. The batch gives a queued key's existing id,
/// a new job for a key whose job has finished, one job for a key given twice, its
/// fields as given, and ids in the input's order; a job without a key is refused
/// with nothing queued.
#[tokio::test]
async fn a_batch_of_unique_jobs_enqueues_as_one_at_a_time_would() {
    let t = fresh().await;
    let mut conn = t.pool.acquire().await.expect("conn");
    let job = |key: &str| NewJob::new("noop", json!({ "key": key })).unique_key(key);
    let queued = queue::enqueue(&mut conn, &job("queued"))
        .await
        .expect("queued");
    let finished = queue::enqueue(&mut conn, &job("finished"))
        .await
        .expect("e");
    let c = queue::claim(&t.pool, &["default".into()], 2, LEASE, "w")
        .await
        .expect("claim");
    let mut tx = t.pool.begin().await.expect("begin");
    for j in c.iter().filter(|j| j.id == finished) {
        queue::complete(&mut tx, j.lease(), None)
            .await
            .expect("complete");
    }
    tx.commit().await.expect("commit");
    let running = c.iter().any(|j| j.id == queued);

    let batch = [
        job("new-b"),
        job("queued"),
        job("finished").priority(3).max_attempts(2),
        job("new-b"),
        job("new-a"),
    ];
    let ids = queue::enqueue_unique_many(&mut conn, &batch)
        .await
        .expect("batch");
    assert_eq!(ids.len(), 5);
    assert_eq!(ids[1], queued, "running: {running}");
    assert_ne!(ids[2], finished);
    assert_eq!(ids[0], ids[3]);
    assert!(ids[0] < ids[4], "inserted in the input's order: {ids:?}");
    let again = queue::enqueue_unique_many(&mut conn, &batch)
        .await
        .expect("again");
    assert_eq!(again, ids, "nothing new while they are queued");
    for (j, &id) in batch.iter().zip(&ids) {
        let one = queue::enqueue(&mut conn, j).await.expect("one");
        assert_eq!(one, id, "{:?}", j.unique_key);
        let stored = queue::get(&t.pool, id).await.expect("get").expect("job");
        assert_eq!(stored.args, j.args);
    }
    let redo = queue::get(&t.pool, ids[2])
        .await
        .expect("get")
        .expect("job");
    assert_eq!((redo.priority, redo.max_attempts), (3, 2));

    let before = queue::enqueue_unique_many(&mut conn, &[job("x")])
        .await
        .expect("x");
    let refused =
        queue::enqueue_unique_many(&mut conn, &[job("y"), NewJob::new("noop", json!({}))]).await;
    assert!(
        matches!(refused, Err(db::DbError::Invalid(_))),
        "{refused:?}"
    );
    let after = queue::enqueue_unique_many(&mut conn, &[job("z")])
        .await
        .expect("z");
    assert_eq!(after[0], before[0] + 1, "the refused batch queued nothing");
}

#[tokio::test]
async fn claims_follow_priority_then_schedule_and_skip_future_jobs() {
    let t = fresh().await;
    let mut conn = t.pool.acquire().await.expect("conn");
    let late = queue::enqueue(&mut conn, &NewJob::new("noop", json!({"n": 1})).priority(5))
        .await
        .expect("e");
    let urgent = queue::enqueue(&mut conn, &NewJob::new("noop", json!({"n": 2})).priority(0))
        .await
        .expect("e");
    let future = chrono::Utc::now() + chrono::Duration::hours(1);
    queue::enqueue(
        &mut conn,
        &NewJob::new("noop", json!({})).scheduled_at(future),
    )
    .await
    .expect("e");
    // One at a time: the order of claims is the claim order (within one claim the rows
    // come back in no particular order, and they run concurrently anyway).
    let mut ids = Vec::new();
    for _ in 0..3 {
        let got = queue::claim(&t.pool, &["default".into()], 1, LEASE, "w")
            .await
            .expect("claim");
        ids.extend(got.iter().map(|j| j.id));
    }
    assert_eq!(ids, vec![urgent, late]);
}

#[tokio::test]
async fn retry_delays_grow_exponentially_within_their_jitter() {
    // Property of the policy: delay(n) = base·2^(n−1)·(1±jitter), capped.
    let p = queue::RetryPolicy {
        base: Duration::from_millis(100),
        max: Duration::from_secs(10),
        jitter: 0.1,
    };
    for _ in 0..200 {
        let mut prev = Duration::ZERO;
        for attempt in 1..=6 {
            let d = p.delay(attempt);
            let nominal = 0.1 * f64::from(1u32 << (attempt - 1));
            assert!((d.as_secs_f64() - nominal).abs() <= nominal * 0.1 + 1e-9);
            assert!(d > prev);
            prev = d;
        }
        assert!(p.delay(40) <= Duration::from_secs_f64(11.0));
    }
}

#[tokio::test]
async fn housekeeping_deletes_only_old_finished_jobs() {
    let t = fresh().await;
    let mut conn = t.pool.acquire().await.expect("conn");
    let old = queue::enqueue(&mut conn, &NewJob::new("noop", json!({})))
        .await
        .expect("e");
    let fresh_done = queue::enqueue(&mut conn, &NewJob::new("noop", json!({})))
        .await
        .expect("e");
    let waiting = queue::enqueue(&mut conn, &NewJob::new("noop", json!({})))
        .await
        .expect("e");
    let claimed = queue::claim(&t.pool, &["default".into()], 2, LEASE, "w")
        .await
        .expect("claim");
    assert_eq!(claimed.len(), 2);
    queue::complete_many(
        &t.pool,
        &claimed.iter().map(|c| c.lease()).collect::<Vec<_>>(),
    )
    .await
    .expect("complete");
    sqlx::query("UPDATE job SET finalized_at = now() - interval '2 days' WHERE id = $1")
        .bind(old)
        .execute(&t.pool)
        .await
        .expect("age");
    let n = queue::prune_finished(
        &t.pool,
        Duration::from_secs(86_400),
        Duration::from_secs(86_400),
    )
    .await
    .expect("prune");
    assert_eq!(n, 1);
    assert!(queue::get(&t.pool, old).await.expect("get").is_none());
    assert!(
        queue::get(&t.pool, fresh_done)
            .await
            .expect("get")
            .is_some()
    );
    assert!(queue::get(&t.pool, waiting).await.expect("get").is_some());
}

#[tokio::test]
async fn embedded_cluster_starts_stops_and_restarts_with_its_data() {
    let dir = std::env::temp_dir().join(format!("squatwatch-embedded-{}", uuid::Uuid::new_v4()));
    let d = dir.clone();
    let pg =
        tokio::task::spawn_blocking(move || EmbeddedPostgres::start(&d, Durability::Throwaway))
            .await
            .expect("join")
            .expect("first start");
    assert!(pg.started_here);
    db::ensure_database(&pg.url("postgres"), "keep")
        .await
        .expect("create db");
    let pool = db::connect(&pg.url("keep"), 2)
        .await
        .expect("connect + migrate");
    let mut conn = pool.acquire().await.expect("conn");
    let id = queue::enqueue(&mut conn, &NewJob::new("noop", json!({"kept": true})))
        .await
        .expect("e");
    drop(conn);
    pool.close().await;

    // A second start while it runs attaches instead of starting another server.
    let d = dir.clone();
    let attached =
        tokio::task::spawn_blocking(move || EmbeddedPostgres::start(&d, Durability::Throwaway))
            .await
            .expect("join")
            .expect("attach");
    assert!(!attached.started_here);
    assert_eq!(attached.port(), pg.port());

    let port = pg.port();
    tokio::task::spawn_blocking(move || pg.stop())
        .await
        .expect("join")
        .expect("stop");
    assert!(
        std::net::TcpStream::connect(("127.0.0.1", port)).is_err(),
        "server must be down"
    );

    let d = dir.clone();
    let again =
        tokio::task::spawn_blocking(move || EmbeddedPostgres::start(&d, Durability::Throwaway))
            .await
            .expect("join")
            .expect("restart");
    assert!(again.started_here);
    let pool = db::connect(&again.url("keep"), 2).await.expect("reconnect");
    let job = queue::get(&pool, id)
        .await
        .expect("get")
        .expect("data kept across restart");
    assert_eq!(job.args, json!({"kept": true}));
    pool.close().await;
    tokio::task::spawn_blocking(move || again.stop())
        .await
        .expect("join")
        .expect("stop");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn missing_postgres_binaries_give_an_actionable_message() {
    let empty = std::env::temp_dir().join(format!("squatwatch-nopg-{}", uuid::Uuid::new_v4()));
    std::fs::create_dir_all(&empty).expect("mkdir");
    let err = db::embedded::locate_binaries_in(Some(empty.as_os_str()), &empty)
        .expect_err("nothing to find");
    let msg = err.to_string();
    assert!(msg.contains("apt-get install postgresql"), "{msg}");
    assert!(msg.contains("DATABASE_URL"), "{msg}");
    // Control: a versioned folder with both binaries is found, the highest version first.
    for v in ["13", "15"] {
        let bin = empty.join(v).join("bin");
        std::fs::create_dir_all(&bin).expect("mkdir");
        std::fs::write(bin.join("initdb"), "").expect("w");
        std::fs::write(bin.join("pg_ctl"), "").expect("w");
    }
    let found = db::embedded::locate_binaries_in(None, &empty).expect("found");
    assert_eq!(found, empty.join("15").join("bin"));
    let _ = std::fs::remove_dir_all(&empty);
}

#[tokio::test]
async fn a_claim_over_several_queues_takes_them_in_one_claim_order() {
    let t = fresh().await;
    let mut conn = t.pool.acquire().await.expect("conn");
    let mut expected = Vec::new();
    // Interleaved priorities across three queues; "other" is not asked for.
    for (queue, priority) in [
        ("a", 3),
        ("b", 1),
        ("a", 0),
        ("other", 0),
        ("b", 2),
        ("a", 1),
    ] {
        let id = queue::enqueue(
            &mut conn,
            &NewJob::new("noop", json!({}))
                .queue(queue)
                .priority(priority),
        )
        .await
        .expect("enqueue");
        if queue != "other" {
            expected.push((priority, id));
        }
    }
    // Truth: the global (priority, schedule, id) order over the requested queues.
    expected.sort();
    let want: Vec<i64> = expected.iter().map(|(_, id)| *id).collect();
    let queues = vec!["a".to_string(), "b".to_string()];
    // A claim of 3 takes the first three of that order (as a set), the next one the rest.
    let sorted = |v: &[queue::ClaimedJob]| {
        let mut ids: Vec<i64> = v.iter().map(|j| j.id).collect();
        ids.sort();
        ids
    };
    let first = queue::claim(&t.pool, &queues, 3, LEASE, "w")
        .await
        .expect("claim");
    let rest = queue::claim(&t.pool, &queues, 10, LEASE, "w")
        .await
        .expect("claim");
    let mut want_first = want[..3].to_vec();
    want_first.sort();
    let mut want_rest = want[3..].to_vec();
    want_rest.sort();
    assert_eq!(sorted(&first), want_first);
    assert_eq!(sorted(&rest), want_rest);
    // The unrequested queue's job is untouched.
    let left = queue::claim(&t.pool, &["other".to_string()], 10, LEASE, "w")
        .await
        .expect("claim");
    assert_eq!(left.len(), 1);
}
