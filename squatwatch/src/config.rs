//! Command line and environment: one typed configuration, clap derive with `env`
//! fallbacks (the same variables as docker-compose). Secrets are never logged.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use clap::{Args, Parser, Subcommand, ValueEnum};

#[derive(Debug, Parser)]
#[command(
    name = "squatwatch",
    version,
    about = "Rail squat detection from SMW axle box accelerations, and the WERAN wheel/rail model"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
    /// Log filter (tracing `EnvFilter` syntax).
    #[arg(
        long,
        env = "SQUATWATCH_LOG",
        default_value = "info,sqlx=warn",
        global = true
    )]
    pub log: String,
    #[arg(long, env = "SQUATWATCH_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text, global = true)]
    pub log_format: LogFormat,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum LogFormat {
    Text,
    Json,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Start everything on this machine: database, blob folder, server and workers.
    Up(UpArgs),
    /// Run the HTTP server only.
    Serve(ServeArgs),
    /// Run a worker only.
    Work(WorkArgs),
    /// Manage the embedded PostgreSQL cluster.
    Db(DbArgs),
    /// Enqueue jobs (operations and benchmarks).
    Enqueue(EnqueueArgs),
    /// Create, list and revoke API tokens on the database directly (`docs/access.md`).
    Token(TokenArgs),
    /// Run a WERAN scenario and write its outputs.
    Simulate(SimulateArgs),
    /// Run a parameter study (docs/simulations.md) on a server, or here with --local,
    /// and write its table as CSV.
    Study(StudyArgs),
    /// Solve one static 3D contact case and print the result as JSON.
    Contact(ContactArgs),
    /// Upload a trip bundle (folder or .tar) with resumable tus uploads.
    Upload(UploadArgs),
    /// Generate synthetic trip bundles from a campaign file (docs/synthetic-campaigns.md).
    Synth(SynthArgs),
    /// Train a detector offline from a dataset definition of campaigns (docs/detection.md).
    Train(TrainArgs),
    /// Detect defects in a trip bundle offline (folder or .tar): detections as CSV.
    Detect(DetectArgs),
    /// The evaluation protocol of a detections CSV against a ground truth (defects.csv).
    Evaluate(EvaluateArgs),
}

#[derive(Debug, Clone, Args)]
pub struct EvaluateArgs {
    /// Detections CSV (`squatwatch detect`, or a trip's `.../detections?format=csv`).
    #[arg(long)]
    pub detections: PathBuf,
    /// The ground truth, in the bundle's `defects.csv` format.
    #[arg(long)]
    pub truth: PathBuf,
    /// Defect-free track for the false-alarm rate, `FROM:TO` in km (repeatable; default:
    /// the whole span of the detections).
    #[arg(long)]
    pub free_km: Vec<String>,
}

/// The on-disk cache of Green's functions, shared by `simulate`, `synth` and `train`.
#[derive(Debug, Clone, Args)]
pub struct GreenCache {
    /// Green's function cache folder.
    #[arg(
        long,
        env = "SQUATWATCH_GREEN_CACHE",
        default_value = "data/green-cache"
    )]
    pub cache_dir: PathBuf,
}

#[derive(Debug, Clone, Args)]
pub struct TrainArgs {
    /// Dataset definition (JSON, `squatwatch-dataset/1`; offline, campaigns only: trips
    /// live on a server, train those through `POST /api/v1/models`).
    pub dataset: PathBuf,
    /// Where the trained detector goes (JSON), with its report beside it
    /// (`<out>.report.json`).
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub green: GreenCache,
}

#[derive(Debug, Clone, Args)]
pub struct DetectArgs {
    /// A trip bundle: a folder or a `.tar`.
    pub bundle: PathBuf,
    /// A trained detector (`squatwatch train --out`, or a server's
    /// `GET /api/v1/models/{id}/artefact`).
    #[arg(long)]
    pub model: PathBuf,
    /// Write the CSV here instead of standard output.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

#[derive(Debug, Clone, Args)]
pub struct SynthArgs {
    /// Campaign file (JSON; see docs/synthetic-campaigns.md).
    pub campaign: PathBuf,
    /// Output folder (created); one bundle per run.
    #[arg(long)]
    pub out: PathBuf,
    /// Write each bundle as one uncompressed .tar instead of a folder.
    #[arg(long)]
    pub tar: bool,
    /// Only these runs (1-based; repeatable). Default: all.
    #[arg(long)]
    pub run: Vec<usize>,
    #[command(flatten)]
    pub green: GreenCache,
}

/// Which server a client command talks to, and with which token.
#[derive(Debug, Clone, Args)]
pub struct ServerArgs {
    /// Server base URL.
    #[arg(
        long,
        env = "SQUATWATCH_SERVER",
        default_value = "http://127.0.0.1:8080"
    )]
    pub server: String,
    /// API token. Absent: the one in --token-file.
    #[arg(long, env = "SQUATWATCH_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// File holding the API token when --token is not given: by default the local
    /// admin token that `squatwatch up` made on its first start.
    #[arg(
        long,
        env = "SQUATWATCH_TOKEN_FILE",
        default_value = "data/admin-token"
    )]
    pub token_file: PathBuf,
}

impl ServerArgs {
    /// The token to send: `--token`, else the first line of `--token-file` if it exists.
    pub fn token(&self) -> anyhow::Result<Option<String>> {
        if let Some(t) = &self.token {
            return Ok(Some(t.trim().to_owned()));
        }
        match std::fs::read_to_string(&self.token_file) {
            Ok(s) => Ok(s
                .lines()
                .next()
                .map(|l| l.trim().to_owned())
                .filter(|l| !l.is_empty())),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(e).with_context(|| format!("--token-file {}", self.token_file.display())),
        }
    }

    /// The base URL without a trailing slash.
    pub fn base(&self) -> String {
        self.server.trim_end_matches('/').to_owned()
    }
}

#[derive(Debug, Clone, Args)]
pub struct UploadArgs {
    /// Bundle folder, or an uncompressed .tar of one.
    pub bundle: PathBuf,
    #[command(flatten)]
    pub client: ServerArgs,
    /// PATCH size, MiB.
    #[arg(long, default_value_t = 16)]
    pub chunk_mb: u64,
    /// Send every chunk with a tus `Upload-Checksum` (SHA-256): a chunk damaged in
    /// transit is refused and sent again, instead of failing the whole file's digest
    /// check at the end. Costs a second hash of every byte on both sides.
    #[arg(long)]
    pub chunk_checksum: bool,
    /// Where resumable upload state is kept (default `$XDG_STATE_HOME/squatwatch/uploads`).
    #[arg(long)]
    pub state_dir: Option<PathBuf>,
    /// Give up this many minutes after the start if there is no verdict by then (exit
    /// code 5); the upload's state is kept, so a rerun resumes.
    #[arg(long, env = "SQUATWATCH_UPLOAD_DEADLINE_MIN", default_value_t = 1440.0)]
    pub deadline_min: f64,
}

/// Where the system keeps its state.
#[derive(Debug, Clone, Args)]
pub struct StoreArgs {
    /// PostgreSQL URL. Unset: a private cluster in `<data-dir>/pg` is started.
    #[arg(long, env = "DATABASE_URL", hide_env_values = true)]
    pub database_url: Option<String>,
    /// Folder for the embedded cluster, the local blob store and caches.
    #[arg(long, env = "SQUATWATCH_DATA_DIR", default_value = "data")]
    pub data_dir: PathBuf,
    /// Local blob folder (default `<data-dir>/blobs`); ignored when S3_BUCKET is set.
    #[arg(long, env = "BLOB_DIR")]
    pub blob_dir: Option<PathBuf>,
    /// Write and read recordings in the local blob folder past the page cache
    /// (`O_DIRECT`, where the file system allows it); `false` buffers everything.
    #[arg(long, env = "BLOB_DIRECT_IO", default_value_t = true, action = clap::ArgAction::Set)]
    pub blob_direct_io: bool,
    /// S3-compatible bucket for blobs (MinIO, AWS, …).
    #[arg(long, env = "S3_BUCKET")]
    pub s3_bucket: Option<String>,
    /// S3 endpoint URL, for non-AWS stores such as MinIO.
    #[arg(long, env = "S3_ENDPOINT")]
    pub s3_endpoint: Option<String>,
    #[arg(long, env = "S3_REGION", default_value = "us-east-1")]
    pub s3_region: String,
    /// Allow plain HTTP to the S3 endpoint (MinIO inside docker-compose).
    #[arg(long, env = "S3_ALLOW_HTTP", default_value_t = false)]
    pub s3_allow_http: bool,
}

impl StoreArgs {
    pub fn blob_config(&self) -> blob::BlobConfig {
        match &self.s3_bucket {
            Some(bucket) => blob::BlobConfig::S3 {
                bucket: bucket.clone(),
                endpoint: self.s3_endpoint.clone(),
                region: self.s3_region.clone(),
                access_key_id: std::env::var("AWS_ACCESS_KEY_ID").ok(),
                secret_access_key: std::env::var("AWS_SECRET_ACCESS_KEY").ok(),
                allow_http: self.s3_allow_http,
            },
            None => blob::BlobConfig::Local {
                root: self
                    .blob_dir
                    .clone()
                    .unwrap_or_else(|| self.data_dir.join("blobs")),
                direct_io: self.blob_direct_io,
            },
        }
    }

    pub fn cluster_dir(&self) -> PathBuf {
        self.data_dir.join("pg")
    }
}

/// Who may read `/metrics`.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum MetricsArg {
    /// Anyone who reaches the port.
    Open,
    /// Any valid API token (Authorization: Bearer) or browser session.
    Token,
    /// Not served.
    Off,
}

/// How the server authenticates requests (`docs/access.md`).
#[derive(Debug, Clone, Args)]
pub struct AccessArgs {
    /// Who may read /metrics.
    #[arg(long, env = "SQUATWATCH_METRICS", value_enum, default_value = "token")]
    pub metrics: MetricsArg,
    /// Behind a reverse proxy that sets X-Forwarded-For and X-Forwarded-Proto: take
    /// the client's address from the first and, when it says https, mark cookies
    /// Secure. Never without such a proxy: clients could name any address.
    #[arg(long, env = "SQUATWATCH_TRUST_PROXY")]
    pub trust_proxy: bool,
    /// Mark cookies Secure whatever the request says (the server is reached over TLS
    /// only).
    #[arg(long, env = "SQUATWATCH_SECURE_COOKIES")]
    pub secure_cookies: bool,
    /// A browser session lasts this many hours from its login.
    #[arg(long, env = "SQUATWATCH_SESSION_HOURS", default_value_t = 12.0)]
    pub session_hours: f64,
    /// Failed authentications a client address may have at once; past them its
    /// requests with credentials are answered 429.
    #[arg(long, env = "SQUATWATCH_FAILED_AUTH_BURST", default_value_t = 10)]
    pub failed_auth_burst: u32,
    /// One failed authentication is forgiven per this many seconds.
    #[arg(long, env = "SQUATWATCH_FAILED_AUTH_REFILL_S", default_value_t = 6.0)]
    pub failed_auth_refill_s: f64,
}

impl AccessArgs {
    pub fn policy(&self) -> anyhow::Result<server::access::AccessPolicy> {
        anyhow::ensure!(
            self.session_hours.is_finite()
                && self.session_hours > 0.0
                && self.session_hours <= 24.0 * 30.0,
            "--session-hours must be a number of hours in (0, 720], got {}",
            self.session_hours
        );
        anyhow::ensure!(
            self.failed_auth_burst >= 1,
            "--failed-auth-burst must be at least 1"
        );
        anyhow::ensure!(
            self.failed_auth_refill_s.is_finite()
                && (0.001..=86_400.0).contains(&self.failed_auth_refill_s),
            "--failed-auth-refill-s must be a number of seconds in [0.001, 86400], got {}",
            self.failed_auth_refill_s
        );
        use server::access::MetricsAccess;
        Ok(server::access::AccessPolicy {
            metrics: match self.metrics {
                MetricsArg::Open => MetricsAccess::Open,
                MetricsArg::Token => MetricsAccess::Token,
                MetricsArg::Off => MetricsAccess::Off,
            },
            trust_proxy: self.trust_proxy,
            secure_cookies: self.secure_cookies,
            session_lifetime: Duration::from_secs_f64(self.session_hours * 3600.0),
            failed_auth: server::access::ThrottlePolicy {
                burst: self.failed_auth_burst,
                refill: Duration::from_secs_f64(self.failed_auth_refill_s),
            },
        })
    }
}

#[derive(Debug, Clone, Args)]
pub struct UpArgs {
    #[command(flatten)]
    pub store: StoreArgs,
    #[command(flatten)]
    pub access: AccessArgs,
    /// Address of the HTTP server.
    #[arg(long, env = "SQUATWATCH_BIND", default_value = "127.0.0.1:8080")]
    pub bind: String,
    /// Number of worker processes.
    #[arg(long, env = "SQUATWATCH_WORKERS", default_value_t = 2)]
    pub workers: usize,
    /// Do not load the demo campaign (loaded by default on the first start).
    #[arg(long, env = "SQUATWATCH_NO_DEMO")]
    pub no_demo: bool,
    /// Do not train the default detector model (`docs/examples/default-model.json`,
    /// trained in the background on the first start when no model exists).
    #[arg(long, env = "SQUATWATCH_NO_DEFAULT_MODEL")]
    pub no_default_model: bool,
    #[command(flatten)]
    pub work: WorkerTuning,
}

#[derive(Debug, Clone, Args)]
pub struct ServeArgs {
    #[command(flatten)]
    pub store: StoreArgs,
    #[command(flatten)]
    pub access: AccessArgs,
    #[arg(long, env = "SQUATWATCH_BIND", default_value = "127.0.0.1:8080")]
    pub bind: String,
    /// Bytes all uploads not yet ingested may declare together, GiB (default: no quota);
    /// past it, creation answers 507.
    #[arg(long, env = "SQUATWATCH_UPLOAD_QUOTA_GIB")]
    pub upload_quota_gib: Option<f64>,
    /// A local blob folder keeps this much free beside what the uploads are owed, GiB;
    /// an upload that would leave less is refused with 507.
    #[arg(long, env = "SQUATWATCH_MIN_FREE_GIB", default_value_t = 1.0)]
    pub min_free_gib: f64,
    /// Upload PATCH bodies received at once (each holds up to ~6 MiB of memory); past
    /// it a PATCH is answered 429.
    #[arg(long, env = "SQUATWATCH_MAX_PATCHES_IN_FLIGHT", default_value_t = 64)]
    pub max_patches_in_flight: usize,
    /// Upload PATCH bodies received at once with one API token.
    #[arg(long, env = "SQUATWATCH_MAX_PATCHES_PER_TOKEN", default_value_t = 16)]
    pub max_patches_per_token: usize,
    /// Cases a parameter study may have; a larger one is refused with 422.
    #[arg(long, env = "SQUATWATCH_MAX_STUDY_CASES", default_value_t = 10_000)]
    pub max_study_cases: usize,
}

impl ServeArgs {
    /// The upload limits these settings give; an error names a bad one.
    pub fn upload_limits(&self) -> anyhow::Result<server::Limits> {
        let bytes = |name: &str, gib: f64| -> anyhow::Result<u64> {
            anyhow::ensure!(
                (0.0..1e9).contains(&gib),
                "--{name} must be a finite number of GiB from 0 to 1e9, got {gib}"
            );
            #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
            Ok((gib * f64::from(1u32 << 30)) as u64)
        };
        Ok(server::Limits {
            quota_bytes: self
                .upload_quota_gib
                .map(|g| bytes("upload-quota-gib", g))
                .transpose()?,
            min_free_bytes: bytes("min-free-gib", self.min_free_gib)?,
            max_patches_in_flight: self.max_patches_in_flight,
            max_patches_per_token: self.max_patches_per_token,
            max_study_cases: self.max_study_cases,
            ..server::Limits::default()
        })
    }
}

#[derive(Debug, Clone, Args)]
pub struct WorkArgs {
    #[command(flatten)]
    pub store: StoreArgs,
    /// Green's function cache folder of the training jobs' campaigns (default:
    /// `<data-dir>/green-cache`).
    #[arg(long, env = "SQUATWATCH_GREEN_CACHE")]
    pub green_cache: Option<PathBuf>,
    /// Detections within ± this many metres of a defect site are that site.
    #[arg(long, env = "SQUATWATCH_SITE_TOLERANCE_M", default_value_t = 1.0)]
    pub site_tolerance_m: f64,
    #[command(flatten)]
    pub work: WorkerTuning,
    /// Stop when this process is no longer the parent (set by `up` for its workers).
    #[arg(long, env = "SQUATWATCH_PARENT_PID", hide = true)]
    pub parent_pid: Option<i32>,
}

#[derive(Debug, Clone, Args)]
pub struct WorkerTuning {
    /// Jobs run at once by one worker process.
    #[arg(long, env = "SQUATWATCH_WORKER_CONCURRENCY", default_value_t = 4)]
    pub concurrency: usize,
    /// Queues to take jobs from, comma-separated.
    #[arg(
        long,
        env = "SQUATWATCH_QUEUES",
        default_value = "default",
        value_delimiter = ','
    )]
    pub queues: Vec<String>,
    /// Lease of a claimed job; heartbeats renew it every third of it.
    #[arg(long, env = "SQUATWATCH_LEASE_S", default_value_t = 30.0)]
    pub lease_s: f64,
    /// Polling fallback when no notification arrives.
    #[arg(long, env = "SQUATWATCH_POLL_MS", default_value_t = 1000)]
    pub poll_ms: u64,
    /// Period of the sweep that rescues jobs with expired leases.
    #[arg(long, env = "SQUATWATCH_RESCUE_S", default_value_t = 5.0)]
    pub rescue_s: f64,
    /// First retry delay; doubled on each further attempt (with ±10% jitter).
    #[arg(long, env = "SQUATWATCH_RETRY_BASE_MS", default_value_t = 2000)]
    pub retry_base_ms: u64,
    /// On SIGTERM, how long running jobs may take before their leases are handed back.
    #[arg(long, env = "SQUATWATCH_SHUTDOWN_GRACE_S", default_value_t = 20.0)]
    pub shutdown_grace_s: f64,
}

fn seconds(name: &str, v: f64) -> anyhow::Result<Duration> {
    anyhow::ensure!(
        v.is_finite() && v > 0.0,
        "{name} must be a positive number of seconds, got {v}"
    );
    Ok(Duration::from_secs_f64(v))
}

impl WorkerTuning {
    pub fn to_config(&self) -> anyhow::Result<worker::WorkerConfig> {
        anyhow::ensure!(self.concurrency > 0, "--concurrency must be at least 1");
        anyhow::ensure!(
            self.queues.iter().all(|q| !q.is_empty()),
            "--queues: empty queue name"
        );
        Ok(worker::WorkerConfig {
            queues: self.queues.clone(),
            concurrency: self.concurrency,
            lease: seconds("--lease-s", self.lease_s)?,
            poll_interval: Duration::from_millis(self.poll_ms.max(1)),
            rescue_interval: seconds("--rescue-s", self.rescue_s)?,
            retry: db::queue::RetryPolicy {
                base: Duration::from_millis(self.retry_base_ms),
                ..Default::default()
            },
            shutdown_grace: seconds("--shutdown-grace-s", self.shutdown_grace_s)?,
            ..Default::default()
        })
    }

    /// The same settings as command-line arguments, for child worker processes.
    pub fn to_args(&self) -> Vec<String> {
        vec![
            format!("--concurrency={}", self.concurrency),
            format!("--queues={}", self.queues.join(",")),
            format!("--lease-s={}", self.lease_s),
            format!("--poll-ms={}", self.poll_ms),
            format!("--rescue-s={}", self.rescue_s),
            format!("--retry-base-ms={}", self.retry_base_ms),
            format!("--shutdown-grace-s={}", self.shutdown_grace_s),
        ]
    }
}

#[derive(Debug, Clone, Args)]
pub struct DbArgs {
    #[command(subcommand)]
    pub action: DbAction,
}

#[derive(Debug, Clone, Subcommand)]
pub enum DbAction {
    /// Start (or attach to) the embedded cluster and print its URL.
    Start(StoreArgs),
    /// Stop the embedded cluster.
    Stop(StoreArgs),
}

#[derive(Debug, Clone, Args)]
pub struct TokenArgs {
    #[command(flatten)]
    pub store: StoreArgs,
    #[command(subcommand)]
    pub action: TokenAction,
}

#[derive(Debug, Clone, Subcommand)]
pub enum TokenAction {
    /// Creates a token and prints its secret once (standard output).
    Create {
        /// viewer, uploader, engineer or admin (each includes the ones before it).
        #[arg(long, value_parser = parse_role)]
        role: db::tokens::Role,
        /// What the token is for, e.g. "depot Frankfurt" (1 to 100 characters).
        #[arg(long)]
        label: String,
        /// Expires this many days after its creation (default: never).
        #[arg(long)]
        expires_days: Option<f64>,
    },
    /// Lists every token without its secret (which is not stored).
    List,
    /// Revokes a token: it is refused from then on.
    Revoke { id: i64 },
}

fn parse_role(s: &str) -> Result<db::tokens::Role, String> {
    db::tokens::Role::parse(s).ok_or_else(|| {
        let names: Vec<&str> = db::tokens::Role::ALL.iter().map(|r| r.as_str()).collect();
        format!("must be one of {}", names.join(", "))
    })
}

#[derive(Debug, Clone, Args)]
pub struct EnqueueArgs {
    #[command(flatten)]
    pub store: StoreArgs,
    /// Job kind (`noop`, `sleep`, …).
    pub kind: String,
    /// Job arguments as JSON.
    #[arg(long, default_value = "{}")]
    pub args: String,
    /// How many identical jobs.
    #[arg(long, default_value_t = 1)]
    pub count: usize,
    #[arg(long, default_value = "default")]
    pub queue: String,
}

#[derive(Debug, Clone, Args)]
pub struct SimulateArgs {
    /// Scenario file (JSON; see docs/weran-scenario.md).
    pub scenario: PathBuf,
    /// Output folder (created).
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub green: GreenCache,
}

#[derive(Debug, Clone, Args)]
pub struct StudyArgs {
    /// Study file (JSON: `{base, axes}` or `{cases}`; see docs/simulations.md).
    pub study: PathBuf,
    /// Run it on this machine's cores instead of a server's workers.
    #[arg(long)]
    pub local: bool,
    /// Where the table goes (CSV; default: the study file's name with `.table.csv`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    #[command(flatten)]
    pub client: ServerArgs,
    /// With --local: this machine's Green's function cache.
    #[command(flatten)]
    pub green: GreenCache,
}

#[derive(Debug, Clone, Args)]
pub struct ContactArgs {
    /// Contact case file (JSON; see docs/contact-case.md).
    pub case: PathBuf,
}

pub fn init_logging(filter: &str, format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_new(filter)
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    match format {
        LogFormat::Text => builder.init(),
        LogFormat::Json => builder.json().init(),
    }
}

/// Reads a whole text file, naming it in the error.
pub fn read_text(path: &std::path::Path) -> anyhow::Result<String> {
    std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, Parser)]
    struct Store {
        #[command(flatten)]
        store: StoreArgs,
    }

    fn direct_io(args: &[&str]) -> Option<bool> {
        let parsed =
            Store::try_parse_from(std::iter::once("squatwatch").chain(args.iter().copied()))
                .ok()?;
        match parsed.store.blob_config() {
            blob::BlobConfig::Local { direct_io, .. } => Some(direct_io),
            blob::BlobConfig::S3 { .. } => None,
        }
    }

    /// Truth: the documented default (README, `BLOB_DIRECT_IO`) and the flag's values;
    /// the environment is not touched (the test process shares it). Assumes the test
    /// runner does not set `BLOB_DIRECT_IO` or `S3_BUCKET` itself.
    #[test]
    fn local_blobs_are_direct_by_default_and_can_be_buffered() {
        assert_eq!(direct_io(&[]), Some(true));
        assert_eq!(direct_io(&["--blob-direct-io=false"]), Some(false));
        assert_eq!(direct_io(&["--blob-direct-io", "true"]), Some(true));
        assert_eq!(direct_io(&["--blob-direct-io=maybe"]), None);
    }
}
