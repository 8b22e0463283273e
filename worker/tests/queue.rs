//! The worker runtime against a real PostgreSQL server: concurrency, retries,
//! cancellation and fan-out/reduce, with real `Worker`s running the `sleep` job.

use std::time::{Duration, Instant};

use db::queue::{self, JobState, NewJob};
use db::testing::TestDb;
use serde_json::json;
use worker::{Registry, Worker, WorkerConfig};

fn config(concurrency: usize) -> WorkerConfig {
    WorkerConfig {
        concurrency,
        lease: Duration::from_secs(10),
        poll_interval: Duration::from_millis(200),
        rescue_interval: Duration::from_millis(500),
        retry: queue::RetryPolicy {
            base: Duration::from_millis(150),
            max: Duration::from_secs(10),
            jitter: 0.1,
        },
        shutdown_grace: Duration::from_secs(5),
        ..Default::default()
    }
}

async fn start(t: &TestDb, concurrency: usize) -> Worker {
    let pool = t.another_pool(concurrency as u32 + 4).await.expect("pool");
    Worker::start(pool, None, Registry::standard(), config(concurrency))
        .await
        .expect("worker")
}

async fn wait_for(t: &TestDb, id: i64, state: JobState, timeout: Duration) -> queue::JobRecord {
    let deadline = Instant::now() + timeout;
    loop {
        let job = queue::get(&t.pool, id).await.expect("get").expect("job");
        if job.state == state {
            return job;
        }
        assert!(
            Instant::now() < deadline,
            "job {id} still {:?} (wanted {state:?}) after {timeout:?}: {:?}",
            job.state,
            job.errors
        );
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
}

async fn count_in_state(t: &TestDb, state: JobState) -> i64 {
    queue::state_counts(&t.pool)
        .await
        .expect("counts")
        .into_iter()
        .find(|(s, _)| *s == state)
        .map(|(_, n)| n)
        .unwrap_or(0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn eight_workers_complete_every_job_exactly_once() {
    let t = TestDb::new().await.expect("db");
    const WORKERS: usize = 8;
    const PER_WORKER: usize = 2_000;
    let total = WORKERS * PER_WORKER;
    let args = vec![json!({"effect": true}); total];
    queue::enqueue_many(&t.pool, "sleep", "default", &args)
        .await
        .expect("enqueue");

    let mut workers = Vec::new();
    for _ in 0..WORKERS {
        workers.push(start(&t, 4).await);
    }
    let deadline = Instant::now() + Duration::from_secs(240);
    while count_in_state(&t, JobState::Completed).await < total as i64 {
        assert!(Instant::now() < deadline, "not all jobs completed in time");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    for w in workers {
        w.shutdown().await;
    }
    // Exactly once: one effect per job, written in the completion transaction, and
    // no job ever claimed a second time (attempt stays 1).
    let effects = queue::diagnostic_effect_counts(&t.pool)
        .await
        .expect("effects");
    assert_eq!(effects.len(), total);
    assert!(
        effects.iter().all(|(_, n)| *n == 1),
        "a job's effect was written twice"
    );
    let (max_attempt, distinct_workers): (i32, i64) =
        sqlx::query_as("SELECT max(attempt), count(DISTINCT worker_id) FROM job")
            .fetch_one(&t.pool)
            .await
            .expect("stats");
    assert_eq!(max_attempt, 1, "a job was claimed twice");
    assert!(distinct_workers >= 2, "the load was not shared");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failing_job_is_retried_with_growing_delays_then_discarded_with_its_errors() {
    let t = TestDb::new().await.expect("db");
    let mut conn = t.pool.acquire().await.expect("conn");
    let id = queue::enqueue(
        &mut conn,
        &NewJob::new("sleep", json!({"fail_attempts": 99})).max_attempts(4),
    )
    .await
    .expect("enqueue");
    let w = start(&t, 2).await;
    let job = wait_for(&t, id, JobState::Discarded, Duration::from_secs(30)).await;
    w.shutdown().await;

    assert_eq!(job.attempt, 4);
    let errors = job.error_history();
    assert_eq!(errors.len(), 4, "one error per attempt: {errors:?}");
    for (i, e) in errors.iter().enumerate() {
        assert_eq!(e.attempt, i as i32 + 1);
        assert!(e.error.contains("on purpose"), "{}", e.error);
    }
    // Gaps between failures = backoff (150, 300, 600 ms ±10%) + run time: each gap is
    // longer than the previous one and at least its nominal delay less the jitter.
    let gaps: Vec<f64> = errors
        .windows(2)
        .map(|w| (w[1].at - w[0].at).num_microseconds().unwrap_or(0) as f64 * 1e-6)
        .collect();
    for (k, g) in gaps.iter().enumerate() {
        let nominal = 0.15 * f64::from(1u32 << k);
        assert!(*g >= nominal * 0.9, "gap {k} = {g} s < {nominal} s");
    }
    assert!(
        gaps.windows(2).all(|w| w[1] > w[0]),
        "delays must grow: {gaps:?}"
    );
    assert!(job.finalized_at.is_some());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancelling_a_queued_and_a_running_job() {
    let t = TestDb::new().await.expect("db");
    let mut conn = t.pool.acquire().await.expect("conn");
    // Queued: cancelled at once, never runs.
    let future = chrono::Utc::now() + chrono::Duration::seconds(2);
    let queued = queue::enqueue(
        &mut conn,
        &NewJob::new("sleep", json!({"effect": true})).scheduled_at(future),
    )
    .await
    .expect("enqueue");
    assert_eq!(
        queue::cancel(&t.pool, queued).await.expect("cancel"),
        queue::CancelOutcome::Cancelled
    );

    // Running (both an async body and a CPU body in spawn_blocking): the worker sees
    // the flag at its next heartbeat and stops well before the body would end.
    let running_async = queue::enqueue(
        &mut conn,
        &NewJob::new("sleep", json!({"ms": 60_000, "effect": true})),
    )
    .await
    .expect("enqueue");
    let running_cpu = queue::enqueue(
        &mut conn,
        &NewJob::new("sleep", json!({"ms": 60_000, "cpu": true, "effect": true})),
    )
    .await
    .expect("enqueue");
    let pool = t.another_pool(8).await.expect("pool");
    let mut cfg = config(2);
    cfg.lease = Duration::from_millis(900); // heartbeat every 300 ms
    let w = Worker::start(pool, None, Registry::standard(), cfg)
        .await
        .expect("worker");
    for id in [running_async, running_cpu] {
        wait_for(&t, id, JobState::Running, Duration::from_secs(10)).await;
    }
    let asked = Instant::now();
    for id in [running_async, running_cpu] {
        assert_eq!(
            queue::cancel(&t.pool, id).await.expect("cancel"),
            queue::CancelOutcome::Requested
        );
    }
    for id in [running_async, running_cpu] {
        let job = wait_for(&t, id, JobState::Cancelled, Duration::from_secs(10)).await;
        assert!(job.cancel_requested);
    }
    assert!(
        asked.elapsed() < Duration::from_secs(5),
        "cancellation took {:?}",
        asked.elapsed()
    );
    // The queued job never ran, even after its schedule passed.
    tokio::time::sleep(Duration::from_millis(2500)).await;
    let q = queue::get(&t.pool, queued)
        .await
        .expect("get")
        .expect("job");
    assert_eq!((q.state, q.attempt), (JobState::Cancelled, 0));
    assert!(
        queue::diagnostic_effect_counts(&t.pool)
            .await
            .expect("effects")
            .is_empty()
    );
    assert_eq!(
        queue::cancel(&t.pool, queued).await.expect("cancel"),
        queue::CancelOutcome::AlreadyFinal
    );
    w.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_batch_of_fifty_releases_its_reduce_job_exactly_once_despite_retries() {
    let t = TestDb::new().await.expect("db");
    // Every third member fails its first attempt and is retried.
    let members: Vec<NewJob> = (0..50)
        .map(|i| {
            NewJob::new(
                "sleep",
                json!({"ms": 5, "fail_attempts": i32::from(i % 3 == 0)}),
            )
        })
        .collect();
    let reduce = NewJob::new("sleep", json!({"effect": true}));
    let mut tx = t.pool.begin().await.expect("begin");
    let ids = queue::enqueue_batch(&mut tx, &members, &reduce)
        .await
        .expect("batch");
    tx.commit().await.expect("commit");
    // The members are inserted in one statement: each id is its own member's.
    for (id, m) in ids.member_ids.iter().zip(&members) {
        let job = queue::get(&t.pool, *id)
            .await
            .expect("get")
            .expect("member");
        assert_eq!(job.args, m.args, "job {id}");
    }
    let r = queue::get(&t.pool, ids.reduce_job_id)
        .await
        .expect("get")
        .expect("job");
    assert_eq!(r.state, JobState::Blocked);

    let workers = vec![start(&t, 4).await, start(&t, 4).await, start(&t, 4).await];
    let reduce_job = wait_for(
        &t,
        ids.reduce_job_id,
        JobState::Completed,
        Duration::from_secs(60),
    )
    .await;
    for w in workers {
        w.shutdown().await;
    }
    // Released only after the last member finished.
    let last_member: (chrono::DateTime<chrono::Utc>,) =
        sqlx::query_as("SELECT max(finalized_at) FROM job WHERE batch_id = $1")
            .bind(ids.batch_id)
            .fetch_one(&t.pool)
            .await
            .expect("max");
    assert!(reduce_job.attempted_at.expect("attempted") >= last_member.0);
    assert_eq!(reduce_job.attempt, 1);
    let effects = queue::diagnostic_effect_counts(&t.pool)
        .await
        .expect("effects");
    assert_eq!(
        effects,
        vec![(ids.reduce_job_id, 1)],
        "the reduce ran exactly once"
    );
    let batch = queue::get_batch(&t.pool, ids.batch_id)
        .await
        .expect("get")
        .expect("batch");
    assert_eq!(
        (batch.total, batch.remaining, batch.completed, batch.failed),
        (50, 0, 50, 0)
    );
    let retried: (i64,) =
        sqlx::query_as("SELECT count(*) FROM job WHERE batch_id = $1 AND attempt = 2")
            .bind(ids.batch_id)
            .fetch_one(&t.pool)
            .await
            .expect("retried");
    assert_eq!(retried.0, 17, "members 0, 3, …, 48 were retried once");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_idle_worker_wakes_on_notify_not_on_its_poll() {
    let t = TestDb::new().await.expect("db");
    let pool = t.another_pool(6).await.expect("pool");
    let mut cfg = config(2);
    cfg.poll_interval = Duration::from_secs(30); // a poll could not explain a fast start
    let w = Worker::start(pool, None, Registry::standard(), cfg)
        .await
        .expect("worker");
    tokio::time::sleep(Duration::from_millis(300)).await;
    let mut conn = t.pool.acquire().await.expect("conn");
    let id = queue::enqueue(&mut conn, &NewJob::new("noop", json!({})))
        .await
        .expect("enqueue");
    let job = wait_for(&t, id, JobState::Completed, Duration::from_secs(5)).await;
    let latency = job.attempted_at.expect("attempted") - job.created_at;
    assert!(
        latency < chrono::Duration::seconds(2),
        "woke after {latency:?}"
    );
    w.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_hands_back_the_lease_of_a_job_that_outlives_the_grace_period() {
    let t = TestDb::new().await.expect("db");
    let mut conn = t.pool.acquire().await.expect("conn");
    let id = queue::enqueue(&mut conn, &NewJob::new("sleep", json!({"ms": 60_000})))
        .await
        .expect("e");
    let pool = t.another_pool(6).await.expect("pool");
    let mut cfg = config(1);
    cfg.shutdown_grace = Duration::from_millis(300);
    let w = Worker::start(pool, None, Registry::standard(), cfg)
        .await
        .expect("worker");
    wait_for(&t, id, JobState::Running, Duration::from_secs(10)).await;
    w.shutdown().await;
    let job = queue::get(&t.pool, id).await.expect("get").expect("job");
    // Handed back: runnable at once, and the interrupted attempt is not counted.
    assert_eq!(job.state, JobState::Available);
    assert_eq!(job.attempt, 0);
    assert!(job.lease_token.is_none());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unknown_kinds_and_bad_arguments_are_discarded_without_retry() {
    let t = TestDb::new().await.expect("db");
    let mut conn = t.pool.acquire().await.expect("conn");
    let unknown = queue::enqueue(&mut conn, &NewJob::new("no-such-kind", json!({})))
        .await
        .expect("e");
    let bad = queue::enqueue(&mut conn, &NewJob::new("sleep", json!({"ms": "soon"})))
        .await
        .expect("e");
    let w = start(&t, 2).await;
    for id in [unknown, bad] {
        let job = wait_for(&t, id, JobState::Discarded, Duration::from_secs(10)).await;
        assert_eq!(job.attempt, 1);
        assert_eq!(job.error_history().len(), 1);
    }
    let u = queue::get(&t.pool, unknown)
        .await
        .expect("get")
        .expect("job");
    assert!(u.error_history()[0].error.contains("unknown job kind"));
    w.shutdown().await;
}
