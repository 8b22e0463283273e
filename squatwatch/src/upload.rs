//! `squatwatch upload <bundle-folder|bundle.tar> --server URL --token T`: a tus 1.0
//! client for the depot link (protocol: `docs/upload.md`).
//!
//! Each file's upload URL is saved in a state file keyed by the bundle's absolute path
//! (with the file's length and modification time) before any byte is sent, so a rerun
//! after an interruption — also after the CLI was killed — asks the server for the
//! offset (`HEAD`) and continues from there. A reader thread reads ahead of the
//! sender and computes the file's SHA-256 as the bytes go (re-reading the part already
//! sent when resuming), so no pass over the file precedes the upload. A folder's small
//! files go first; then the bundle is opened, so the server converts the WAVs while
//! they are sent, and sealed with the digests, which the server compares with its own
//! (a `.tar` is created as a bundle once it is complete). With `--chunk-checksum`
//! every PATCH carries `Upload-Checksum: sha256` as well. Failures are retried with
//! exponential backoff (1 s doubling to 60 s, 10 tries; each wait drawn from 50–100 %
//! of that, so clients that lost the server together do not return in step), re-reading the server's
//! offset before each retry. At the end the bundle is polled until its verdict: the
//! trip id, or the server's list of errors, or why the server could not process it.
//! The whole run has a deadline (`--deadline-min`).
//!
//! Exit codes: 0 accepted (or a duplicate of a trip), 1 an error of the run itself (a
//! file, the connection after its retries), 2 bad arguments, 3 rejected (the bundle
//! breaks the format: fix it), 4 failed (the server could not process it and kept
//! nothing: run again to upload it afresh), 5 the deadline passed (the state is kept:
//! run again to resume).

use std::collections::BTreeMap;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, UNIX_EPOCH};

use anyhow::{Context, bail};
use base64::Engine;
use base64::engine::general_purpose::STANDARD as B64;
use bytes::Bytes;
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::config::UploadArgs;

const TUS: &str = "1.0.0";
const MAX_TRIES: u32 = 10;

/// How the run ended when it did not end in a trip: the exit code tells a depot's
/// script what to do next.
#[derive(Debug)]
pub enum Verdict {
    /// The bundle breaks the format; every finding.
    Rejected(String),
    /// The server could not process it and kept nothing; why.
    Failed(String),
    /// No verdict before the deadline.
    Deadline(String),
}

impl Verdict {
    pub fn exit_code(&self) -> std::process::ExitCode {
        std::process::ExitCode::from(match self {
            Verdict::Rejected(_) => 3,
            Verdict::Failed(_) => 4,
            Verdict::Deadline(_) => 5,
        })
    }
}

impl std::fmt::Display for Verdict {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Verdict::Rejected(m) | Verdict::Failed(m) | Verdict::Deadline(m) => f.write_str(m),
        }
    }
}

impl std::error::Error for Verdict {}

#[derive(Debug, Default, Serialize, Deserialize)]
struct State {
    /// file name → (stamp, upload URL); see [`stamp`].
    uploads: BTreeMap<String, (String, String)>,
    bundle_id: Option<i64>,
}

/// What tells, without reading it, that a file is still the one being uploaded: its
/// length and modification time. (A file rewritten in place under the same stamp
/// is caught by the server's digest check at bundle creation.)
fn stamp(path: &Path) -> anyhow::Result<String> {
    let m = std::fs::metadata(path).with_context(|| format!("cannot stat {}", path.display()))?;
    let mtime_ns = m
        .modified()
        .ok()
        .and_then(|t| t.duration_since(UNIX_EPOCH).ok())
        .map_or(0, |d| d.as_nanos());
    Ok(format!("{}:{mtime_ns}", m.len()))
}

/// The files to send: (name in the bundle, path).
fn files_of(path: &Path) -> anyhow::Result<Vec<(String, PathBuf)>> {
    if path.is_file() {
        let name = path
            .file_name()
            .and_then(|n| n.to_str())
            .context("file name is not UTF-8")?;
        if !name.ends_with(".tar") {
            bail!(
                "{}: expected a bundle folder or a .tar of one",
                path.display()
            );
        }
        return Ok(vec![(name.to_owned(), path.to_path_buf())]);
    }
    let mut out = Vec::new();
    for e in std::fs::read_dir(path).with_context(|| format!("cannot list {}", path.display()))? {
        let e = e?;
        let Some(name) = e.file_name().to_str().map(str::to_owned) else {
            continue;
        };
        let bundle_file = matches!(name.as_str(), "trip.json" | "position.csv" | "defects.csv")
            || (name.starts_with("aba") && name.ends_with(".wav"));
        if bundle_file && e.file_type()?.is_file() {
            out.push((name, e.path()));
        }
    }
    // The small files first: an open bundle's ingest reads trip.json before the WAVs.
    out.sort_by_key(|(name, _)| (name.ends_with(".wav"), name.clone()));
    if out.is_empty() {
        bail!(
            "{}: no bundle files (trip.json, position.csv, aba*.wav)",
            path.display()
        );
    }
    Ok(out)
}

/// A chunk read ahead of the sender.
struct Chunk {
    offset: u64,
    bytes: Bytes,
    /// Its SHA-256, base64, when chunks are sent with `Upload-Checksum`.
    sha256_b64: Option<String>,
}

enum ReadAhead {
    Chunk(Chunk),
    /// Every byte read: the whole file's SHA-256, hex.
    Done(String),
}

/// The reader hashes what it reads in pieces of this size: a piece is hashed while
/// it is still in the CPU's cache (SHA-256 ran ~15 % faster here than over a whole
/// 16 MiB chunk read first).
const HASH_PIECE_BYTES: u64 = 1 << 20;

/// Reads `path` from `from` in chunks of `chunk_bytes` on its own thread, two chunks
/// ahead of the sender, hashing the whole file as it goes (the bytes before `from`
/// are read and hashed first, not sent).
fn read_ahead(
    path: &Path,
    from: u64,
    len: u64,
    chunk_bytes: u64,
    chunk_checksum: bool,
) -> tokio::sync::mpsc::Receiver<anyhow::Result<ReadAhead>> {
    let (tx, rx) = tokio::sync::mpsc::channel(2);
    let path = path.to_path_buf();
    std::thread::spawn(move || {
        let run = || -> anyhow::Result<()> {
            let mut f = std::fs::File::open(&path)
                .with_context(|| format!("cannot open {}", path.display()))?;
            let mut whole = Sha256::new();
            let mut buf = vec![0u8; 1 << 20];
            let mut at = 0u64;
            while at < from {
                let n = usize::try_from((from - at).min(buf.len() as u64))?;
                f.read_exact(&mut buf[..n])
                    .with_context(|| format!("reading {}", path.display()))?;
                whole.update(&buf[..n]);
                at += n as u64;
            }
            f.seek(SeekFrom::Start(from))?;
            while at < len {
                let n = chunk_bytes.min(len - at);
                // Read into spare capacity (no zeroing of 16 MiB per chunk on the thread
                // that also hashes every byte, the upload's critical path), a piece at
                // a time, each hashed while it is still in the cache.
                let mut chunk = Vec::with_capacity(usize::try_from(n)?);
                let mut part = chunk_checksum.then(Sha256::new);
                while (chunk.len() as u64) < n {
                    let before = chunk.len();
                    let got = (&mut f)
                        .take(HASH_PIECE_BYTES.min(n - before as u64))
                        .read_to_end(&mut chunk)
                        .with_context(|| format!("reading {} at {at}", path.display()))?;
                    if got == 0 {
                        break;
                    }
                    whole.update(&chunk[before..]);
                    if let Some(h) = &mut part {
                        h.update(&chunk[before..]);
                    }
                }
                if chunk.len() as u64 != n {
                    anyhow::bail!(
                        "{} ended at {} while being read (expected {len} bytes)",
                        path.display(),
                        at + chunk.len() as u64
                    );
                }
                let sha256_b64 = part.map(|h| B64.encode(h.finalize()));
                let c = Chunk {
                    offset: at,
                    bytes: Bytes::from(chunk),
                    sha256_b64,
                };
                if tx.blocking_send(Ok(ReadAhead::Chunk(c))).is_err() {
                    return Ok(()); // the sender stopped
                }
                at += n;
            }
            let _ = tx.blocking_send(Ok(ReadAhead::Done(hex::encode(whole.finalize()))));
            Ok(())
        };
        if let Err(e) = run() {
            let _ = tx.blocking_send(Err(e));
        }
    });
    rx
}

fn state_path(args: &UploadArgs, bundle: &Path) -> anyhow::Result<PathBuf> {
    let dir = match &args.state_dir {
        Some(d) => d.clone(),
        None => std::env::var_os("XDG_STATE_HOME")
            .map(PathBuf::from)
            .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".local/state")))
            .unwrap_or_else(|| PathBuf::from("."))
            .join("squatwatch/uploads"),
    };
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let abs = std::fs::canonicalize(bundle)?;
    let key = hex::encode(Sha256::digest(abs.to_string_lossy().as_bytes()));
    Ok(dir.join(format!("{}.json", &key[..16])))
}

fn save(path: &Path, s: &State) -> anyhow::Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, serde_json::to_vec_pretty(s)?)?;
    std::fs::rename(&tmp, path)?;
    Ok(())
}

struct Client {
    http: reqwest::Client,
    base: String,
    token: Option<String>,
}

/// Scheme, host and port of `url` (the port made explicit).
fn origin(url: &str) -> Option<(String, String, u16)> {
    let u = reqwest::Url::parse(url).ok()?;
    Some((
        u.scheme().to_owned(),
        u.host_str()?.to_owned(),
        u.port_or_known_default()?,
    ))
}

impl Client {
    /// A request to `url`; the token goes only to the server's own origin.
    fn req(&self, m: reqwest::Method, url: &str) -> reqwest::RequestBuilder {
        let r = self.http.request(m, url).header("tus-resumable", TUS);
        match &self.token {
            Some(t) if origin(url).is_some_and(|o| origin(&self.base) == Some(o)) => {
                r.bearer_auth(t)
            }
            _ => r,
        }
    }

    /// A `Location` the server answered, resolved against its URL; one at another
    /// origin is refused, so a hostile or misconfigured server cannot send the client's
    /// token and data elsewhere.
    fn abs(&self, location: &str) -> anyhow::Result<String> {
        let base = reqwest::Url::parse(&self.base).context("the server URL")?;
        let url = base
            .join(location)
            .with_context(|| format!("Location {location:?} is not a URL"))?;
        if origin(url.as_str()) != origin(base.as_str()) {
            bail!(
                "the server named an upload at another origin ({url}); refusing to send the \
                 bundle there"
            );
        }
        Ok(url.into())
    }

    async fn create(&self, name: &str, len: u64) -> anyhow::Result<String> {
        let meta = format!("filename {}", B64.encode(name));
        let r = self
            .req(
                reqwest::Method::POST,
                &format!("{}/api/v1/uploads", self.base),
            )
            .header("upload-length", len.to_string())
            .header("upload-metadata", meta)
            .send()
            .await?;
        if r.status() != reqwest::StatusCode::CREATED {
            bail!("creating the upload of {name}: {}", problem_text(r).await);
        }
        let loc = r
            .headers()
            .get("location")
            .and_then(|v| v.to_str().ok())
            .context("no Location in the creation response")?;
        self.abs(loc)
    }

    /// The server's offset, or `None` when the upload is gone (expired, deleted).
    async fn offset(&self, url: &str) -> anyhow::Result<Option<u64>> {
        let r = self.req(reqwest::Method::HEAD, url).send().await?;
        if matches!(r.status().as_u16(), 404 | 410) {
            return Ok(None);
        }
        if !r.status().is_success() {
            bail!("HEAD {url}: {}", r.status());
        }
        Ok(r.headers()
            .get("upload-offset")
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.parse().ok()))
    }

    async fn patch(&self, url: &str, c: &Chunk) -> anyhow::Result<u64> {
        let mut r = self
            .req(reqwest::Method::PATCH, url)
            .header("upload-offset", c.offset.to_string())
            .header("content-type", "application/offset+octet-stream");
        if let Some(sum) = &c.sha256_b64 {
            r = r.header("upload-checksum", format!("sha256 {sum}"));
        }
        let r = r.body(c.bytes.clone()).send().await?;
        if r.status() == reqwest::StatusCode::LOCKED {
            return Err(anyhow::Error::new(Locked(problem_text(r).await)));
        }
        if r.status() != reqwest::StatusCode::NO_CONTENT {
            bail!("PATCH at {}: {}", c.offset, problem_text(r).await);
        }
        r.headers()
            .get("upload-offset")
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.parse().ok())
            .context("no Upload-Offset in the PATCH response")
    }

    /// Terminates an upload (best effort: it expires anyway).
    async fn terminate(&self, url: &str) {
        let _ = self.req(reqwest::Method::DELETE, url).send().await;
    }
}

/// The server takes no more bytes for this upload: its bundle was sealed or decided
/// (e.g. rejected) meanwhile. Not retried; the bundle's state tells the rest.
#[derive(Debug)]
struct Locked(String);

impl std::fmt::Display for Locked {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "the upload is locked: {}", self.0)
    }
}

impl std::error::Error for Locked {}

/// A problem answer as text: status, detail, every located error.
pub(crate) async fn problem_text(r: reqwest::Response) -> String {
    let status = r.status();
    let body: serde_json::Value = r.json().await.unwrap_or_default();
    let mut s = format!("{status}: {}", body["detail"].as_str().unwrap_or(""));
    for e in body["errors"].as_array().into_iter().flatten() {
        s.push_str(&format!(
            "\n  {}: {}",
            e["location"].as_str().unwrap_or(""),
            e["reason"].as_str().unwrap_or("")
        ));
    }
    if status == reqwest::StatusCode::UNAUTHORIZED {
        s.push_str(
            "\n  give an API token of role uploader or above: --token, SQUATWATCH_TOKEN, or \
             --token-file (by default data/admin-token, made by `squatwatch up`)",
        );
    }
    s
}

/// The wait before retry `attempt`: 2^attempt s up to 60 s, times a random factor in
/// [0.5, 1) (jitter: depot clients cut off together do not retry in step).
fn backoff(attempt: u32) -> Duration {
    #[allow(clippy::cast_precision_loss)]
    let cap_s = (1u64 << attempt.min(6)).min(60) as f64;
    Duration::from_secs_f64(cap_s * rand::random_range(0.5..1.0))
}

/// Sends the file from the server's offset to its end; returns the file's SHA-256.
async fn send_file(
    c: &Client,
    url: &str,
    path: &Path,
    len: u64,
    chunk_bytes: u64,
    chunk_checksum: bool,
    bar: &ProgressBar,
) -> anyhow::Result<String> {
    let mut tries = 0;
    let mut offset = c.offset(url).await?.context("upload vanished")?;
    bar.inc(offset);
    'restart: loop {
        let mut chunks = read_ahead(path, offset, len, chunk_bytes, chunk_checksum);
        while let Some(next) = chunks.recv().await {
            let chunk = match next? {
                ReadAhead::Done(sha256) => return Ok(sha256),
                ReadAhead::Chunk(chunk) => chunk,
            };
            loop {
                match c.patch(url, &chunk).await {
                    Ok(new) => {
                        bar.inc(new.saturating_sub(offset));
                        offset = new;
                        tries = 0;
                        if offset != chunk.offset + chunk.bytes.len() as u64 {
                            // The server kept another amount: read on from its offset.
                            continue 'restart;
                        }
                        break;
                    }
                    Err(e) if e.is::<Locked>() => return Err(e),
                    Err(e) => {
                        tries += 1;
                        if tries > MAX_TRIES {
                            return Err(e.context(format!("giving up after {MAX_TRIES} retries")));
                        }
                        let wait = backoff(tries);
                        bar.println(format!("{}: {e:#}; retrying in {wait:?}", path.display()));
                        tokio::time::sleep(wait).await;
                        if let Ok(Some(o)) = c.offset(url).await
                            && o != offset
                        {
                            bar.set_position(bar.position() + o - offset.min(o));
                            offset = o;
                            continue 'restart;
                        }
                    }
                }
            }
        }
        bail!("{}: the reader stopped early", path.display());
    }
}

/// The wait before asking for the verdict again: a hundredth of the time waited so
/// far, between 10 ms and 1 s, so the polling delays a verdict by at most ~1 % (or
/// 10 ms), at one cheap GET per interval.
fn poll_interval(waited: Duration) -> Duration {
    (waited / 100).clamp(Duration::from_millis(10), Duration::from_secs(1))
}

/// A client error from bundle creation or sealing: the bundle as sent is refused
/// (a digest mismatch, an expired upload), so the next run starts afresh.
async fn refused(
    c: &Client,
    r: reqwest::Response,
    urls: &[String],
    state_file: &Path,
    what: &str,
) -> anyhow::Error {
    let status = r.status();
    let msg = problem_text(r).await;
    // Not allowed is not a bad bundle: the uploads and their state stay, and a rerun
    // with the right token resumes them.
    if status == reqwest::StatusCode::UNAUTHORIZED || status == reqwest::StatusCode::FORBIDDEN {
        return anyhow::anyhow!("{what}: {msg}");
    }
    for u in urls {
        c.terminate(u).await;
    }
    let _ = std::fs::remove_file(state_file);
    anyhow::anyhow!("{what}: {msg}")
}

/// Creates the bundle (`POST /api/v1/bundles` with `body`); returns its id.
async fn post_bundle(
    c: &Client,
    urls: &[String],
    state_file: &Path,
    body: &serde_json::Value,
) -> anyhow::Result<i64> {
    let mut r = c.http.post(format!("{}/api/v1/bundles", c.base)).json(body);
    if let Some(t) = &c.token {
        r = r.bearer_auth(t);
    }
    let r = r.send().await?;
    if r.status().is_client_error() {
        return Err(refused(c, r, urls, state_file, "creating the bundle").await);
    }
    if r.status() != reqwest::StatusCode::ACCEPTED {
        bail!("creating the bundle: {}", problem_text(r).await);
    }
    let v: serde_json::Value = r.json().await?;
    v["id"].as_i64().context("no bundle id")
}

/// Seals an open bundle with the files' digests (again, harmlessly, after a rerun).
async fn seal(
    c: &Client,
    bundle_id: i64,
    digests: &serde_json::Map<String, serde_json::Value>,
    urls: &[String],
    state_file: &Path,
) -> anyhow::Result<()> {
    let url = format!("{}/api/v1/bundles/{bundle_id}/seal", c.base);
    let mut tries = 0;
    loop {
        let mut r = c
            .http
            .post(&url)
            .json(&serde_json::json!({ "sha256": digests }));
        if let Some(t) = &c.token {
            r = r.bearer_auth(t);
        }
        let e = match r.send().await {
            Ok(r) if r.status() == reqwest::StatusCode::ACCEPTED => return Ok(()),
            Ok(r) if r.status().is_client_error() => {
                return Err(refused(c, r, urls, state_file, "sealing the bundle").await);
            }
            Ok(r) => anyhow::anyhow!("sealing the bundle: {}", problem_text(r).await),
            Err(e) => e.into(),
        };
        tries += 1;
        if tries > MAX_TRIES {
            return Err(e.context(format!("giving up after {MAX_TRIES} retries")));
        }
        tokio::time::sleep(backoff(tries)).await;
    }
}

/// Runs the upload until the verdict, or until the deadline.
pub async fn run(args: UploadArgs) -> anyhow::Result<()> {
    let minutes = args.deadline_min;
    let deadline = Duration::try_from_secs_f64(minutes * 60.0)
        .ok()
        .filter(|d| !d.is_zero())
        .context("--deadline-min must be a positive number of minutes")?;
    match tokio::time::timeout(deadline, upload(&args)).await {
        Ok(done) => done,
        Err(_) => {
            let bundle = state_path(&args, &args.bundle)
                .ok()
                .and_then(|p| std::fs::read(p).ok())
                .and_then(|b| serde_json::from_slice::<State>(&b).ok())
                .and_then(|s| s.bundle_id)
                .map_or_else(|| "the upload".to_owned(), |b| format!("bundle {b}"));
            Err(Verdict::Deadline(format!(
                "no verdict within the deadline of {minutes} min: {bundle} is not decided yet; \
                 its state is kept, run the command again to resume"
            ))
            .into())
        }
    }
}

/// Uploads the bundle and waits for its verdict.
async fn upload(args: &UploadArgs) -> anyhow::Result<()> {
    let files = files_of(&args.bundle)?;
    let sizes: Vec<u64> = files
        .iter()
        .map(|(_, p)| std::fs::metadata(p).map(|m| m.len()))
        .collect::<Result<_, _>>()?;
    let total: u64 = sizes.iter().sum();
    let c = Client {
        http: reqwest::Client::new(),
        base: args.client.base(),
        token: args.client.token()?,
    };
    let state_file = state_path(args, &args.bundle)?;
    let mut state: State = std::fs::read(&state_file)
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok())
        .unwrap_or_default();
    // A bundle an earlier run opened may have been decided since (rejected when its
    // uploads expired, say): then there is nothing to send, only its verdict to report.
    if let Some(b) = state.bundle_id {
        match get_bundle(&c, b).await? {
            None => state.bundle_id = None,
            Some(v)
                if matches!(
                    v["state"].as_str(),
                    Some("accepted" | "duplicate" | "rejected" | "failed")
                ) =>
            {
                return poll_verdict(&c, b, &state_file, None).await;
            }
            Some(_) => {}
        }
    }

    let style = ProgressStyle::with_template(
        "{msg:10} [{bar:40}] {bytes}/{total_bytes} {binary_bytes_per_sec} ETA {eta}",
    )
    .unwrap_or_else(|_| ProgressStyle::default_bar());
    let bar = ProgressBar::new(total)
        .with_style(style)
        .with_message("uploading");
    // Every upload is created first, so the bundle can name them all.
    let mut urls = Vec::new();
    for ((name, path), len) in files.iter().zip(&sizes) {
        let st = stamp(path)?;
        let known = state
            .uploads
            .get(name)
            .filter(|(s, _)| *s == st)
            .map(|(_, u)| u.clone());
        let url = match known {
            Some(u) if c.offset(&u).await.ok().flatten().is_some() => u,
            _ => {
                let u = c.create(name, *len).await?;
                state.uploads.insert(name.clone(), (st, u.clone()));
                state.bundle_id = None;
                save(&state_file, &state)?;
                u
            }
        };
        urls.push(url);
    }
    let ids: Vec<String> = urls
        .iter()
        .filter_map(|u| u.rsplit('/').next().map(str::to_owned))
        .collect();
    let chunk_bytes = args.chunk_mb.max(1) << 20;
    let mut digests = serde_json::Map::new();
    // A folder's bundle is opened once its small files are in, and the server converts
    // the WAVs as they arrive; a .tar is indexed whole before it can be read, so its
    // bundle is created once it is complete.
    let open = !files.iter().any(|(n, _)| n.ends_with(".tar"));
    let mut bundle_id = state.bundle_id;
    for (((name, path), len), (url, id)) in files.iter().zip(&sizes).zip(urls.iter().zip(&ids)) {
        if open && bundle_id.is_none() && name.ends_with(".wav") {
            let body = serde_json::json!({ "uploads": ids, "sha256": digests, "open": true });
            let b = post_bundle(&c, &urls, &state_file, &body).await?;
            state.bundle_id = Some(b);
            save(&state_file, &state)?;
            bundle_id = Some(b);
        }
        match send_file(&c, url, path, *len, chunk_bytes, args.chunk_checksum, &bar).await {
            Ok(sha256) => digests.insert(id.clone(), sha256.into()),
            // The open bundle was decided without the rest of the bytes (rejected, or
            // expired): its state says how.
            Err(e) => match bundle_id {
                Some(b) if open && e.is::<Locked>() => {
                    bar.abandon_with_message("stopped");
                    return poll_verdict(&c, b, &state_file, None).await;
                }
                _ => return Err(e),
            },
        };
    }
    bar.finish_with_message("uploaded");
    let last_byte = Instant::now();

    let bundle_id = match bundle_id {
        Some(b) if open => {
            seal(&c, b, &digests, &urls, &state_file).await?;
            b
        }
        Some(b) => b,
        None => {
            let body = serde_json::json!({ "uploads": ids, "sha256": digests, "open": open });
            let b = post_bundle(&c, &urls, &state_file, &body).await?;
            state.bundle_id = Some(b);
            save(&state_file, &state)?;
            if open {
                seal(&c, b, &digests, &urls, &state_file).await?;
            }
            b
        }
    };
    eprintln!("bundle {bundle_id}: validating");
    poll_verdict(&c, bundle_id, &state_file, Some(last_byte)).await
}

/// The bundle as the server shows it, or `None` when it does not know it. A request
/// that fails in transit, or that the server answers 5xx (its database restarting,
/// say), is sent again (10 tries, with backoff from the second): a connection the
/// server closed (after it refused a PATCH body, say) may still be in the client's
/// pool.
async fn get_bundle(c: &Client, bundle_id: i64) -> anyhow::Result<Option<serde_json::Value>> {
    let mut tries = 0;
    loop {
        let mut r = c.http.get(format!("{}/api/v1/bundles/{bundle_id}", c.base));
        if let Some(t) = &c.token {
            r = r.bearer_auth(t);
        }
        let r = match r.send().await {
            Ok(r) if r.status().is_server_error() && tries < MAX_TRIES => {
                tokio::time::sleep(backoff(tries)).await;
                tries += 1;
                continue;
            }
            Ok(r) => r,
            Err(_) if tries < MAX_TRIES => {
                if tries > 0 {
                    tokio::time::sleep(backoff(tries)).await;
                }
                tries += 1;
                continue;
            }
            Err(e) => {
                return Err(
                    anyhow::Error::new(e).context(format!("giving up after {MAX_TRIES} retries"))
                );
            }
        };
        if r.status() == reqwest::StatusCode::NOT_FOUND {
            return Ok(None);
        }
        if !r.status().is_success() {
            bail!("bundle {bundle_id}: {}", problem_text(r).await);
        }
        return Ok(Some(r.json().await?));
    }
}

/// Polls the bundle until its verdict; prints the trip id (and how long after
/// `last_byte` the verdict came) or the server's list of errors.
async fn poll_verdict(
    c: &Client,
    bundle_id: i64,
    state_file: &Path,
    last_byte: Option<Instant>,
) -> anyhow::Result<()> {
    let asked = Instant::now();
    loop {
        let v = get_bundle(c, bundle_id)
            .await?
            .with_context(|| format!("bundle {bundle_id} is unknown to the server"))?;
        match v["state"].as_str().unwrap_or("") {
            "accepted" | "duplicate" => {
                let _ = std::fs::remove_file(state_file);
                let dup = if v["state"] == "duplicate" {
                    " (already uploaded: same content digest)"
                } else {
                    ""
                };
                println!("trip {}{dup}", v["trip_id"]);
                if let Some(t) = last_byte {
                    eprintln!(
                        "verdict {:.2} s after the last byte",
                        t.elapsed().as_secs_f64()
                    );
                }
                return Ok(());
            }
            "rejected" => {
                let _ = std::fs::remove_file(state_file);
                let mut msg = format!("bundle {bundle_id} rejected:");
                for e in v["problem"]["errors"].as_array().into_iter().flatten() {
                    msg.push_str(&format!(
                        "\n  {}: {}",
                        e["location"].as_str().unwrap_or(""),
                        e["reason"].as_str().unwrap_or("")
                    ));
                }
                return Err(Verdict::Rejected(msg).into());
            }
            "failed" => {
                // Nothing was kept: the next run uploads afresh.
                let _ = std::fs::remove_file(state_file);
                let why = v["problem"]["detail"].as_str().unwrap_or("no reason given");
                return Err(Verdict::Failed(format!("bundle {bundle_id} failed: {why}")).into());
            }
            _ => tokio::time::sleep(poll_interval(asked.elapsed())).await,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn client(token: Option<&str>) -> Client {
        blob::install_tls_provider();
        Client {
            http: reqwest::Client::new(),
            base: "http://depot.example:8080".into(),
            token: token.map(str::to_owned),
        }
    }

    #[test]
    fn locations_resolve_against_the_server_and_other_origins_are_refused() {
        let c = client(Some("secret"));
        assert_eq!(
            c.abs("/api/v1/uploads/7").expect("relative"),
            "http://depot.example:8080/api/v1/uploads/7"
        );
        assert_eq!(
            c.abs("http://depot.example:8080/api/v1/uploads/7")
                .expect("same origin"),
            "http://depot.example:8080/api/v1/uploads/7"
        );
        for foreign in [
            "http://evil.example:8080/api/v1/uploads/7",
            "https://depot.example:8080/api/v1/uploads/7",
            "http://depot.example:9090/api/v1/uploads/7",
            "//evil.example/x",
        ] {
            let e = c.abs(foreign).expect_err(foreign);
            assert!(
                format!("{e:#}").contains("another origin"),
                "{foreign}: {e:#}"
            );
        }
    }

    #[test]
    fn the_token_goes_to_the_servers_origin_only() {
        let c = client(Some("secret"));
        let auth = |url: &str| {
            c.req(reqwest::Method::HEAD, url)
                .build()
                .expect("request")
                .headers()
                .get("authorization")
                .map(|v| v.to_str().expect("ascii").to_owned())
        };
        assert_eq!(
            auth("http://depot.example:8080/api/v1/uploads/7").as_deref(),
            Some("Bearer secret")
        );
        assert_eq!(auth("http://evil.example:8080/api/v1/uploads/7"), None);
        assert_eq!(auth("http://depot.example/api/v1/uploads/7"), None);
    }

    #[test]
    fn retry_waits_double_to_a_minute_with_jitter() {
        for attempt in 0..12u32 {
            let cap = ((1u64 << attempt.min(6)).min(60)) as f64;
            let waits: Vec<f64> = (0..64).map(|_| backoff(attempt).as_secs_f64()).collect();
            assert!(
                waits.iter().all(|w| *w >= 0.5 * cap && *w < cap),
                "attempt {attempt}: {waits:?}"
            );
            // 64 draws from a continuous interval are not all equal.
            assert!(
                waits.iter().any(|w| (w - waits[0]).abs() > 1e-9),
                "{waits:?}"
            );
        }
    }
}
