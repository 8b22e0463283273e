//! A private PostgreSQL cluster started from the system's PostgreSQL binaries: the
//! embedded default when no `DATABASE_URL` is given.
//!
//! Layout of a cluster folder `DIR`:
//! - `DIR/pgdata/` — the data directory (owned by the `postgres` system user when we
//!   run as root, because PostgreSQL refuses to run as root);
//! - `DIR/postgres.log` — the server log;
//! - `DIR/lock` — serialises concurrent starts of the same cluster;
//! - `DIR/port` — the port of the last start.
//!
//! The server listens on 127.0.0.1 only, on a port chosen free at first start and kept
//! in `DIR/port`, so a restart reuses the same URL while that port stays free; Unix sockets are off
//! (their path length limit breaks deep folders). Authentication is `trust`, which is
//! safe only because the listener is loopback-only on a single-user machine.

use std::fs::{self, File};
use std::net::TcpListener;
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

/// Name of the database superuser created by `initdb`.
pub const SUPERUSER: &str = "squatwatch";

#[derive(Debug, thiserror::Error)]
pub enum EmbeddedError {
    #[error(
        "no PostgreSQL server binaries (initdb, pg_ctl) found on PATH or in /usr/lib/postgresql/*/bin. \
         Install them (Debian/Ubuntu: `apt-get install postgresql`) or set DATABASE_URL to an existing database"
    )]
    BinariesNotFound,
    #[error(
        "running as root, but there is no `postgres` system user to run the cluster as; create it (it comes with Debian's postgresql package) or set DATABASE_URL"
    )]
    NoPostgresUser,
    #[error("{what} failed ({status}); see {log}:\n{output}")]
    Command {
        what: String,
        status: String,
        output: String,
        log: String,
    },
    #[error("cluster folder {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("cluster in {path} is running but its postmaster.pid names no port")]
    NoPort { path: String },
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> EmbeddedError + '_ {
    move |source| EmbeddedError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// How durable the cluster is. `Throwaway` turns off fsync: for test clusters only,
/// whose contents are deleted after the run anyway.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Durability {
    Full,
    Throwaway,
}

/// A running private cluster. Dropping it does not stop the server; call [`stop`].
///
/// [`stop`]: EmbeddedPostgres::stop
#[derive(Debug)]
pub struct EmbeddedPostgres {
    bin_dir: PathBuf,
    data_dir: PathBuf,
    log_file: PathBuf,
    port: u16,
    run_as_postgres: bool,
    /// True when this call started the server (false when it was already running).
    pub started_here: bool,
}

impl EmbeddedPostgres {
    /// Starts the cluster in `dir`, creating it on first use and reusing it (data kept)
    /// afterwards; if it is already running, attaches to it.
    pub fn start(dir: &Path, durability: Durability) -> Result<Self, EmbeddedError> {
        let bin_dir = locate_binaries()?;
        let run_as_postgres = running_as_root();
        if run_as_postgres && !postgres_user_exists() {
            return Err(EmbeddedError::NoPostgresUser);
        }
        let dir = if run_as_postgres {
            reachable_by_postgres(dir)?
        } else {
            dir.to_path_buf()
        };
        fs::create_dir_all(&dir).map_err(io_err(&dir))?;
        let lock_path = dir.join("lock");
        let lock = File::create(&lock_path).map_err(io_err(&lock_path))?;
        lock.lock().map_err(io_err(&lock_path))?;

        let data_dir = dir.join("pgdata");
        let log_file = dir.join("postgres.log");
        let mut pg = EmbeddedPostgres {
            bin_dir,
            data_dir,
            log_file,
            port: 0,
            run_as_postgres,
            started_here: false,
        };
        if run_as_postgres {
            chown_to_postgres(&dir)?;
        }
        if !pg.data_dir.join("PG_VERSION").exists() {
            pg.initdb(durability)?;
        }
        if let Some(port) = pg.running_port()? {
            pg.port = port;
        } else {
            pg.port = pick_port(&pg.data_dir)?;
            pg.pg_ctl_start()?;
            pg.started_here = true;
        }
        drop(lock);
        Ok(pg)
    }

    /// Connection URL for `database` as the cluster's superuser.
    pub fn url(&self, database: &str) -> String {
        format!("postgres://{SUPERUSER}@127.0.0.1:{}/{database}", self.port)
    }

    pub fn port(&self) -> u16 {
        self.port
    }

    pub fn data_dir(&self) -> &Path {
        &self.data_dir
    }

    /// Stops the server cleanly (`pg_ctl stop -m fast`: rolls back open transactions,
    /// checkpoints, keeps all committed data).
    pub fn stop(&self) -> Result<(), EmbeddedError> {
        let data = self.data_dir.display().to_string();
        self.run(
            "pg_ctl stop",
            "pg_ctl",
            &["stop", "-D", &data, "-m", "fast", "-w", "-t", "60"],
        )
        .map(|_| ())
    }

    fn initdb(&self, durability: Durability) -> Result<(), EmbeddedError> {
        fs::create_dir_all(&self.data_dir).map_err(io_err(&self.data_dir))?;
        if self.run_as_postgres {
            chown_to_postgres(&self.data_dir)?;
        }
        let data = self.data_dir.display().to_string();
        self.run(
            "initdb",
            "initdb",
            &[
                "-D",
                &data,
                "-A",
                "trust",
                "-U",
                SUPERUSER,
                "-E",
                "UTF8",
                "--locale=C",
            ],
        )?;
        let mut conf = String::from(
            "\n# squatwatch embedded cluster\nlisten_addresses = '127.0.0.1'\nunix_socket_directories = ''\nmax_connections = 300\nshared_buffers = '128MB'\n",
        );
        if durability == Durability::Throwaway {
            conf.push_str("fsync = off\nsynchronous_commit = off\nfull_page_writes = off\n");
        }
        let conf_path = self.data_dir.join("postgresql.conf");
        let mut existing = fs::read_to_string(&conf_path).map_err(io_err(&conf_path))?;
        existing.push_str(&conf);
        fs::write(&conf_path, existing).map_err(io_err(&conf_path))
    }

    fn pg_ctl_start(&self) -> Result<(), EmbeddedError> {
        let data = self.data_dir.display().to_string();
        let log = self.log_file.display().to_string();
        if self.run_as_postgres {
            // The log file is written by the server process.
            File::create(&self.log_file).map_err(io_err(&self.log_file))?;
            chown_to_postgres(&self.log_file)?;
        }
        let port_opt = format!("-p {}", self.port);
        self.run(
            "pg_ctl start",
            "pg_ctl",
            &[
                "start", "-D", &data, "-l", &log, "-w", "-t", "60", "-o", &port_opt,
            ],
        )
        .map(|_| ())
    }

    /// The port of a server already running on this data directory, if any.
    fn running_port(&self) -> Result<Option<u16>, EmbeddedError> {
        let data = self.data_dir.display().to_string();
        let status = self.command("pg_ctl", &["status", "-D", &data]).output();
        let running = matches!(status, Ok(out) if out.status.success());
        if !running {
            return Ok(None);
        }
        let pid_file = self.data_dir.join("postmaster.pid");
        let text = fs::read_to_string(&pid_file).map_err(io_err(&pid_file))?;
        // postmaster.pid line 4 is the port (PostgreSQL's documented layout).
        text.lines()
            .nth(3)
            .and_then(|l| l.trim().parse().ok())
            .map(Some)
            .ok_or_else(|| EmbeddedError::NoPort {
                path: self.data_dir.display().to_string(),
            })
    }

    fn command(&self, program: &str, args: &[&str]) -> Command {
        let exe = self.bin_dir.join(program);
        if self.run_as_postgres {
            let mut c = Command::new("runuser");
            c.arg("-u").arg("postgres").arg("--").arg(exe).args(args);
            c
        } else {
            let mut c = Command::new(exe);
            c.args(args);
            c
        }
    }

    fn run(&self, what: &str, program: &str, args: &[&str]) -> Result<String, EmbeddedError> {
        let out = self
            .command(program, args)
            // The server must not inherit our stdout: `up` may be piped.
            .stdin(std::process::Stdio::null())
            .output()
            .map_err(io_err(&self.bin_dir))?;
        let text = format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        if out.status.success() {
            Ok(text)
        } else {
            Err(EmbeddedError::Command {
                what: what.to_string(),
                status: out.status.to_string(),
                output: text,
                log: self.log_file.display().to_string(),
            })
        }
    }
}

/// Finds `initdb` and `pg_ctl`: on PATH first, else the highest version in Debian's
/// `/usr/lib/postgresql/<major>/bin`.
pub fn locate_binaries() -> Result<PathBuf, EmbeddedError> {
    locate_binaries_in(
        std::env::var_os("PATH").as_deref(),
        Path::new("/usr/lib/postgresql"),
    )
}

/// [`locate_binaries`] over an explicit `PATH` value and versioned folder.
pub fn locate_binaries_in(
    path_var: Option<&std::ffi::OsStr>,
    versioned_root: &Path,
) -> Result<PathBuf, EmbeddedError> {
    let has_both = |dir: &Path| dir.join("initdb").is_file() && dir.join("pg_ctl").is_file();
    if let Some(path) = path_var
        && let Some(dir) = std::env::split_paths(path).find(|d| has_both(d))
    {
        return Ok(dir);
    }
    let mut versions: Vec<(u32, PathBuf)> = fs::read_dir(versioned_root)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let major = e.file_name().to_str()?.parse().ok()?;
            let bin = e.path().join("bin");
            has_both(&bin).then_some((major, bin))
        })
        .collect();
    versions.sort();
    versions
        .pop()
        .map(|(_, bin)| bin)
        .ok_or(EmbeddedError::BinariesNotFound)
}

fn running_as_root() -> bool {
    fs::metadata("/proc/self")
        .map(|m| m.uid() == 0)
        .unwrap_or(false)
}

fn postgres_user_exists() -> bool {
    Command::new("id")
        .arg("-u")
        .arg("postgres")
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false)
}

fn chown_to_postgres(path: &Path) -> Result<(), EmbeddedError> {
    let out = Command::new("chown")
        .arg("postgres:")
        .arg(path)
        .output()
        .map_err(io_err(path))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(EmbeddedError::Command {
            what: format!("chown postgres {}", path.display()),
            status: out.status.to_string(),
            output: String::from_utf8_lossy(&out.stderr).into_owned(),
            log: String::new(),
        })
    }
}

/// Written into the requested cluster folder when the cluster lives elsewhere: the
/// folder it lives in, so that a user (or a test cleaning up) can find it.
pub const CLUSTER_LOCATION_FILE: &str = "LOCATION";

/// The `postgres` user must be able to reach the data directory. A checkout under
/// `/root` (mode 700) is not reachable; then the cluster lives in
/// `/var/tmp/squatwatch-pg/<hash of the requested path>` instead, which is stable, so
/// the next start finds the same data, and [`CLUSTER_LOCATION_FILE`] says where.
fn reachable_by_postgres(dir: &Path) -> Result<PathBuf, EmbeddedError> {
    fs::create_dir_all(dir).map_err(io_err(dir))?;
    let canonical = fs::canonicalize(dir).map_err(io_err(dir))?;
    let ok = Command::new("runuser")
        .args(["-u", "postgres", "--", "test", "-x"])
        .arg(&canonical)
        .status()
        .map(|s| s.success())
        .unwrap_or(false);
    if ok {
        return Ok(canonical);
    }
    let hash = canonical
        .to_string_lossy()
        .bytes()
        .fold(0xcbf2_9ce4_8422_2325_u64, |h, b| {
            (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
        });
    let fallback = PathBuf::from(format!("/var/tmp/squatwatch-pg/{hash:016x}"));
    tracing::warn!(
        requested = %canonical.display(),
        used = %fallback.display(),
        "the postgres user cannot reach the requested cluster folder; using a folder it can reach"
    );
    fs::create_dir_all(&fallback).map_err(io_err(&fallback))?;
    let location = canonical.join(CLUSTER_LOCATION_FILE);
    fs::write(&location, format!("{}\n", fallback.display())).map_err(io_err(&location))?;
    // The parent must be traversable by postgres.
    let _ = Command::new("chmod")
        .arg("755")
        .arg("/var/tmp/squatwatch-pg")
        .status();
    Ok(fallback)
}

/// The port to start on: the one of the previous start if it is still free, else a
/// fresh free one. Kept in `DIR/port`.
fn pick_port(data_dir: &Path) -> Result<u16, EmbeddedError> {
    let port_file = data_dir.with_file_name("port");
    if let Some(previous) = fs::read_to_string(&port_file)
        .ok()
        .and_then(|s| s.trim().parse::<u16>().ok())
        && TcpListener::bind(("127.0.0.1", previous)).is_ok()
    {
        return Ok(previous);
    }
    let listener = TcpListener::bind(("127.0.0.1", 0)).map_err(io_err(data_dir))?;
    let port = listener.local_addr().map_err(io_err(data_dir))?.port();
    drop(listener);
    fs::write(&port_file, port.to_string()).map_err(io_err(&port_file))?;
    Ok(port)
}

/// Waits until the server accepts TCP connections (pg_ctl -w already waits for
/// readiness; this covers attaching to a server that is still starting).
pub fn wait_until_accepting(port: u16, timeout: Duration) -> bool {
    let deadline = std::time::Instant::now() + timeout;
    while std::time::Instant::now() < deadline {
        if std::net::TcpStream::connect(("127.0.0.1", port)).is_ok() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    false
}
