//! The database layer: the only crate that writes SQL.
//!
//! - [`connect`] opens a pool and applies the migrations of `migrations/` (embedded at
//!   compile time; applied ones are never edited);
//! - [`queue`] is the job queue;
//! - [`uploads`] holds tus uploads and their parts; [`bundles`] a bundle's states and
//!   transitions; [`trips`] writes trips; [`catalog`] lists them;
//! - [`models`] holds a detector model's states and transitions; [`detections`] a
//!   trip's processing requests and its detections, replaced as a whole; [`sites`]
//!   defect sites, passes over them, verdicts and the squat map;
//! - [`embedded`] starts a private PostgreSQL cluster when no `DATABASE_URL` is given;
//! - [`testing`] gives each test a fresh database on a real server.

pub mod audit;
pub mod bundles;
pub mod catalog;
pub mod detections;
pub mod embedded;
pub mod green_locks;
pub mod models;
pub mod queue;
pub mod sessions;
pub mod simulations;
pub mod sites;
pub mod studies;
pub mod testing;
pub mod tokens;
pub mod track_fits;
pub mod trips;
pub mod uploads;

use std::time::Duration;

use sqlx::postgres::{PgConnectOptions, PgPoolOptions};

pub use sqlx::postgres::PgListener;
pub use sqlx::{PgConnection, PgPool, Postgres, Transaction};

/// The migrations of `migrations/`, embedded in the binary.
pub static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../../migrations");

#[derive(Debug, thiserror::Error)]
pub enum DbError {
    #[error("database: {0}")]
    Sqlx(#[from] sqlx::Error),
    #[error("migrations: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    #[error("job {job_id}: lease lost (another worker holds the job or it was finalised)")]
    LeaseLost { job_id: i64 },
    #[error("{0}")]
    Invalid(String),
    #[error("DATABASE_URL is not a valid PostgreSQL URL: {0}")]
    BadUrl(String),
}

impl DbError {
    /// Whether the error is the database's being out of reach (connection refused or
    /// lost, the pool timed out, the server shutting down), which passes, rather than
    /// anything about the request.
    pub fn is_transient(&self) -> bool {
        let DbError::Sqlx(e) = self else {
            return false;
        };
        match e {
            sqlx::Error::Io(_)
            | sqlx::Error::PoolTimedOut
            | sqlx::Error::PoolClosed
            | sqlx::Error::WorkerCrashed
            | sqlx::Error::Tls(_)
            | sqlx::Error::Protocol(_) => true,
            // 57P01 admin_shutdown, 57P02 crash_shutdown, 57P03 cannot_connect_now,
            // 08xxx connection exceptions, 40001 / 40P01 serialisation and deadlock.
            sqlx::Error::Database(d) => d.code().is_some_and(|c| {
                c.starts_with("08") || c.starts_with("57P") || c == "40001" || c == "40P01"
            }),
            _ => false,
        }
    }
}

/// `v` as PostgreSQL can store it: `jsonb`, like `text`, cannot hold U+0000, so each
/// is written as the six characters `\u0000` (in keys too). Everything else is kept.
/// Validation rejects control characters in what it accepts; this guards the text it
/// quotes back (findings, warnings) and anything else taken from a client.
pub fn storable_json(v: &serde_json::Value) -> std::borrow::Cow<'_, serde_json::Value> {
    use serde_json::Value;
    fn has_nul(v: &Value) -> bool {
        match v {
            Value::String(s) => s.contains('\0'),
            Value::Array(a) => a.iter().any(has_nul),
            Value::Object(o) => o.iter().any(|(k, v)| k.contains('\0') || has_nul(v)),
            _ => false,
        }
    }
    fn clean(v: &Value) -> Value {
        let s = |s: &str| s.replace('\0', "\\u0000");
        match v {
            Value::String(t) => Value::String(s(t)),
            Value::Array(a) => Value::Array(a.iter().map(clean).collect()),
            Value::Object(o) => Value::Object(o.iter().map(|(k, v)| (s(k), clean(v))).collect()),
            other => other.clone(),
        }
    }
    if has_nul(v) {
        std::borrow::Cow::Owned(clean(v))
    } else {
        std::borrow::Cow::Borrowed(v)
    }
}

/// How many connections a pool may open, and how many it keeps open even when idle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PoolSize {
    pub max: u32,
    /// Opened at start and kept: a worker keeps one per job slot, so the first jobs
    /// after a quiet spell do not each wait for a new backend (a few ms of PostgreSQL
    /// start-up and catalogue reads each).
    pub min: u32,
}

impl PoolSize {
    /// Up to `max`, opened as needed.
    pub fn up_to(max: u32) -> Self {
        Self { max, min: 0 }
    }
}

/// Opens a pool on `url` (without applying migrations).
pub async fn open(url: &str, max_connections: u32) -> Result<PgPool, DbError> {
    open_sized(url, PoolSize::up_to(max_connections)).await
}

/// Opens a pool of `size` on `url` (without applying migrations).
pub async fn open_sized(url: &str, size: PoolSize) -> Result<PgPool, DbError> {
    let options: PgConnectOptions = url
        .parse()
        .map_err(|e: sqlx::Error| DbError::BadUrl(e.to_string()))?;
    let pool = PgPoolOptions::new()
        .max_connections(size.max)
        .min_connections(size.min.min(size.max))
        .acquire_timeout(Duration::from_secs(10))
        .connect_with(options)
        .await?;
    Ok(pool)
}

/// Opens a pool on `url` and applies pending migrations.
pub async fn connect(url: &str, max_connections: u32) -> Result<PgPool, DbError> {
    connect_sized(url, PoolSize::up_to(max_connections)).await
}

/// Opens a pool of `size` on `url` and applies pending migrations.
pub async fn connect_sized(url: &str, size: PoolSize) -> Result<PgPool, DbError> {
    let pool = open_sized(url, size).await?;
    MIGRATOR.run(&pool).await?;
    Ok(pool)
}

/// Readiness: the database answers a trivial query.
pub async fn ping(pool: &PgPool) -> Result<(), DbError> {
    sqlx::query("SELECT 1").execute(pool).await?;
    Ok(())
}

/// Creates `database` on the server of `admin_url` unless it exists.
pub async fn ensure_database(admin_url: &str, database: &str) -> Result<(), DbError> {
    if !database
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || c == '_')
    {
        return Err(DbError::Invalid(format!(
            "database name {database:?}: only letters, digits and _"
        )));
    }
    let pool = open(admin_url, 1).await?;
    let exists: Option<(i32,)> = sqlx::query_as("SELECT 1 FROM pg_database WHERE datname = $1")
        .bind(database)
        .fetch_optional(&pool)
        .await?;
    if exists.is_none() {
        // Identifiers cannot be bound; the name is checked above.
        sqlx::query(sqlx::AssertSqlSafe(format!(
            "CREATE DATABASE \"{database}\""
        )))
        .execute(&pool)
        .await?;
    }
    pool.close().await;
    Ok(())
}

/// A listener for queue wake-ups (see [`queue::NOTIFY_CHANNEL`]).
pub async fn listen_for_jobs(pool: &PgPool) -> Result<sqlx::postgres::PgListener, DbError> {
    let mut listener = sqlx::postgres::PgListener::connect_with(pool).await?;
    listener.listen(queue::NOTIFY_CHANNEL).await?;
    Ok(listener)
}
