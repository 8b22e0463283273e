//! What the end-to-end tests share: the real `squatwatch` binary run as processes, a
//! data folder that cleans up its cluster, and a minimal HTTP client.
// Each test binary compiles its own copy and uses part of it.
#![allow(dead_code)]

use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

pub const BIN: &str = env!("CARGO_BIN_EXE_squatwatch");

/// Kills the child when the test ends, however it ends.
pub struct Proc(pub Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A temporary folder for `squatwatch --data-dir` (itself or its `data` subfolder).
/// When the postgres user cannot reach it, the embedded cluster lives outside it
/// (`db::embedded::CLUSTER_LOCATION_FILE` says where): dropping this also stops that
/// cluster, should a killed `up` have left it running, and removes it.
pub struct DataDir(tempfile::TempDir);

impl DataDir {
    pub fn new() -> Self {
        Self(tempfile::tempdir().expect("tmp"))
    }
    pub fn path(&self) -> &Path {
        self.0.path()
    }
}

impl Drop for DataDir {
    fn drop(&mut self) {
        for data in [self.path().to_path_buf(), self.path().join("data")] {
            let note = data.join("pg").join(db::embedded::CLUSTER_LOCATION_FILE);
            let Ok(location) = std::fs::read_to_string(note) else {
                continue;
            };
            let cluster = Path::new(location.trim());
            let pgdata = cluster.join("pgdata");
            if pgdata.join("postmaster.pid").exists()
                && let Ok(bin) = db::embedded::locate_binaries()
            {
                let _ = Command::new("runuser")
                    .args(["-u", "postgres", "--"])
                    .arg(bin.join("pg_ctl"))
                    .args(["stop", "-m", "immediate", "-D"])
                    .arg(&pgdata)
                    .output();
            }
            let _ = std::fs::remove_dir_all(cluster);
        }
    }
}

pub fn worker_process(url: &str, data_dir: &Path, extra: &[&str]) -> Proc {
    let child = Command::new(BIN)
        .arg("work")
        .arg("--data-dir")
        .arg(data_dir)
        .args([
            "--lease-s",
            "1.5",
            "--rescue-s",
            "0.3",
            "--poll-ms",
            "200",
            "--concurrency",
            "2",
        ])
        .args(extra)
        .env("DATABASE_URL", url)
        .env("SQUATWATCH_LOG", "warn")
        .stdin(Stdio::null())
        .spawn()
        .expect("spawn worker");
    Proc(child)
}

pub async fn wait_until<F, Fut>(what: &str, timeout: Duration, mut f: F)
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = bool>,
{
    let deadline = Instant::now() + timeout;
    while !f().await {
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// The API token the HTTP helpers send (`Authorization: Bearer`), once set.
static TOKEN: std::sync::Mutex<Option<String>> = std::sync::Mutex::new(None);

/// Once `up` on `data` has written its local admin token, the helpers send it; the
/// token.
pub async fn use_admin_token_of(data: &Path) -> String {
    let file = data.join("admin-token");
    let f = file.clone();
    wait_until("the admin token file", Duration::from_secs(120), || {
        let f = f.clone();
        async move { f.is_file() }
    })
    .await;
    let t = std::fs::read_to_string(&file).expect("the admin token file");
    let t = t.trim().to_owned();
    *TOKEN.lock().expect("lock") = Some(t.clone());
    t
}

/// A minimal HTTP/1.1 GET (the tests need no client library): status and body.
pub fn http_get(addr: &str, path: &str) -> std::io::Result<(u16, String)> {
    http(addr, "GET", path)
}

/// One request on a fresh connection: (status, body). tus requests carry
/// `Tus-Resumable`; for `HEAD` the body is the response's header block.
pub fn http(addr: &str, method: &str, path: &str) -> std::io::Result<(u16, String)> {
    http_with(addr, method, path, "", "")
}

/// A request with extra header lines (each ending in CRLF) and a body.
pub fn http_with(
    addr: &str,
    method: &str,
    path: &str,
    headers: &str,
    body: &str,
) -> std::io::Result<(u16, String)> {
    let token = TOKEN.lock().expect("lock").clone();
    let auth = match token {
        Some(t) if !headers.to_ascii_lowercase().contains("authorization:") => {
            format!("Authorization: Bearer {t}\r\n")
        }
        _ => String::new(),
    };
    let headers = format!("{auth}{headers}");
    let mut s = TcpStream::connect(addr)?;
    s.set_read_timeout(Some(Duration::from_secs(10)))?;
    write!(
        s,
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nTus-Resumable: 1.0.0\r\nConnection: close\r\n{headers}Content-Length: {}\r\n\r\n{body}",
        body.len()
    )?;
    let mut bytes = Vec::new();
    s.read_to_end(&mut bytes)?;
    let split = bytes
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .unwrap_or(bytes.len());
    let head = String::from_utf8_lossy(&bytes[..split]).into_owned();
    let raw_body = bytes.get(split + 4..).unwrap_or(&[]);
    let status = head
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    let chunked = head
        .to_ascii_lowercase()
        .contains("transfer-encoding: chunked");
    // Binary bodies (PNG tiles) are returned lossily; tests check their magic bytes.
    let body = if chunked {
        String::from_utf8_lossy(&dechunk(raw_body)).into_owned()
    } else {
        String::from_utf8_lossy(raw_body).into_owned()
    };
    Ok((status, if method == "HEAD" { head } else { body }))
}

/// The payload of a chunked HTTP/1.1 body (RFC 9112 §7.1: hex size, CRLF, data, CRLF).
pub fn dechunk(mut body: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    while let Some(eol) = body.windows(2).position(|w| w == b"\r\n") {
        let size = String::from_utf8_lossy(&body[..eol]);
        let n = usize::from_str_radix(size.split(';').next().unwrap_or("").trim(), 16).unwrap_or(0);
        let rest = &body[eol + 2..];
        if n == 0 || rest.len() < n {
            break;
        }
        out.extend_from_slice(&rest[..n]);
        body = rest[n..].strip_prefix(b"\r\n").unwrap_or(&rest[n..]);
    }
    out
}

pub fn free_port() -> u16 {
    std::net::TcpListener::bind(("127.0.0.1", 0))
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("free port")
}

/// `squatwatch up` on `data` at `addr` with these arguments, on its embedded defaults,
/// quiet.
pub fn up_command(data: &Path, addr: &str, args: &[&str]) -> Command {
    let mut c = Command::new(BIN);
    c.arg("up")
        .arg("--data-dir")
        .arg(data)
        .args(["--bind", addr])
        .args(args)
        .env_remove("DATABASE_URL")
        .env("SQUATWATCH_LOG", "warn")
        .stdout(Stdio::null())
        .stdin(Stdio::null());
    c
}

pub fn start_up(data: &Path, addr: &str) -> Proc {
    Proc(
        up_command(data, addr, &["--workers", "2"])
            .spawn()
            .expect("spawn up"),
    )
}

pub async fn stop(up: Proc) {
    let pid = nix::unistd::Pid::from_raw(i32::try_from(up.0.id()).expect("pid"));
    nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM).expect("sigterm");
    let status = tokio::task::spawn_blocking(move || {
        let mut up = up;
        (up.0.wait(), up)
    })
    .await
    .expect("join")
    .0
    .expect("wait");
    assert!(status.success(), "up exit status {status}");
}

pub fn trips(addr: &str) -> Vec<serde_json::Value> {
    http_get(addr, "/api/v1/trips")
        .ok()
        .filter(|(s, _)| *s == 200)
        .and_then(|(_, b)| serde_json::from_str::<serde_json::Value>(&b).ok())
        .and_then(|v| v["trips"].as_array().cloned())
        .unwrap_or_default()
}

pub fn json_of(
    addr: &str,
    method: &str,
    path: &str,
    body: &serde_json::Value,
) -> (u16, serde_json::Value) {
    let text = body.to_string();
    let (status, out) = http_with(
        addr,
        method,
        path,
        "Content-Type: application/json\r\n",
        if body.is_null() { "" } else { &text },
    )
    .expect("request");
    (
        status,
        serde_json::from_str(&out).unwrap_or(serde_json::Value::String(out)),
    )
}

pub fn get_json(addr: &str, path: &str) -> serde_json::Value {
    json_of(addr, "GET", path, &serde_json::Value::Null).1
}
