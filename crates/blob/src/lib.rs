//! The blob store: recordings, converted channels, tiles and large results.
//!
//! One interface over `object_store`: a local folder by default
//! (`BLOB_DIR`, default `./data/blobs`), or any S3-compatible store (MinIO in
//! docker-compose) when `S3_BUCKET` is configured. Keys are `/`-separated relative
//! paths such as `trips/<id>/ch0.f32`.

use std::collections::HashMap;
use std::ops::Range;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::SystemTime;

use bytes::Bytes;
use futures_util::StreamExt;
use object_store::aws::AmazonS3Builder;
use object_store::local::LocalFileSystem;
use object_store::path::Path as ObjectPath;
use object_store::{ObjectStore, ObjectStoreExt, PutPayload, WriteMultipart};

mod local;
mod read_ahead;

pub use read_ahead::ReadAhead;

#[derive(Debug, thiserror::Error)]
pub enum BlobError {
    #[error("blob {key}: not found")]
    NotFound { key: String },
    #[error("blob key {key:?} is not a valid relative path")]
    BadKey { key: String },
    #[error("blob store configuration: {0}")]
    Config(String),
    #[error("blob store: {0}")]
    Store(#[from] object_store::Error),
    #[error("blob {key}: {source}")]
    Io { key: String, source: std::io::Error },
}

/// Where blobs live.
#[derive(Debug, Clone)]
pub enum BlobConfig {
    /// A local folder (created if missing). `direct_io`: streamed writes and recording
    /// reads go past the page cache where the file system allows it ([`local`]); off,
    /// everything is buffered (e.g. on a disk that gains from write-back merging).
    Local { root: PathBuf, direct_io: bool },
    /// An S3-compatible bucket. `endpoint` set for MinIO and other non-AWS stores.
    S3 {
        bucket: String,
        endpoint: Option<String>,
        region: String,
        access_key_id: Option<String>,
        secret_access_key: Option<String>,
        allow_http: bool,
    },
}

/// The blob store handle (cheap to clone).
#[derive(Debug, Clone)]
pub struct BlobStore {
    inner: Arc<dyn ObjectStore>,
    description: String,
    /// Set for a local folder, which some operations handle past `object_store`.
    local: Option<LocalFolder>,
}

/// What a local store needs beside its `object_store` handle.
#[derive(Debug, Clone)]
struct LocalFolder {
    /// Unfinished writes leave staging files here (`<key>#<n>`) that the object-store
    /// listing does not show.
    root: PathBuf,
    /// The same store, for the paths of its keys (streamed writes and recording reads
    /// go past `object_store`: [`local`]).
    fs: Arc<LocalFileSystem>,
    /// Whether those try `O_DIRECT`.
    direct_io: bool,
}

fn path(key: &str) -> Result<ObjectPath, BlobError> {
    if key.is_empty() || key.starts_with('/') || key.split('/').any(|s| s.is_empty() || s == "..") {
        return Err(BlobError::BadKey { key: key.into() });
    }
    ObjectPath::parse(key).map_err(|_| BlobError::BadKey { key: key.into() })
}

fn not_found(key: &str, e: object_store::Error) -> BlobError {
    match e {
        object_store::Error::NotFound { .. } => BlobError::NotFound { key: key.into() },
        other => BlobError::Store(other),
    }
}

/// Installs ring as the process's TLS crypto provider (rustls), once; the S3 client and
/// any other reqwest client of the process need one. Opening an S3 store calls it.
///
/// rustls deprecates ring's provider for lacking post-quantum key exchange, which only
/// aws-lc-rs has; its C build was 90 s of the 8 min a release build took here. The
/// S3 store and the depot link use TLS 1.3 with X25519 key exchange from ring.
#[allow(deprecated)]
pub fn install_tls_provider() {
    // An error means a provider is installed already, which is all that is needed.
    let _ = rustls::crypto::ring::default_provider().install_default();
}

impl BlobStore {
    pub fn open(config: &BlobConfig) -> Result<Self, BlobError> {
        match config {
            BlobConfig::Local { root, direct_io } => {
                std::fs::create_dir_all(root).map_err(|e| {
                    BlobError::Config(format!("cannot create blob folder {}: {e}", root.display()))
                })?;
                let store = Arc::new(LocalFileSystem::new_with_prefix(root)?);
                Ok(BlobStore {
                    inner: store.clone(),
                    description: format!("local folder {}", root.display()),
                    local: Some(LocalFolder {
                        root: root.clone(),
                        fs: store,
                        direct_io: *direct_io,
                    }),
                })
            }
            BlobConfig::S3 {
                bucket,
                endpoint,
                region,
                access_key_id,
                secret_access_key,
                allow_http,
            } => {
                install_tls_provider();
                let mut b = AmazonS3Builder::new()
                    .with_bucket_name(bucket)
                    .with_region(region)
                    .with_allow_http(*allow_http);
                if let Some(ep) = endpoint {
                    b = b.with_endpoint(ep).with_virtual_hosted_style_request(false);
                }
                if let Some(k) = access_key_id {
                    b = b.with_access_key_id(k);
                }
                if let Some(s) = secret_access_key {
                    b = b.with_secret_access_key(s);
                }
                Ok(BlobStore {
                    inner: Arc::new(b.build()?),
                    description: format!("s3 bucket {bucket}"),
                    local: None,
                })
            }
        }
    }

    pub fn describe(&self) -> &str {
        &self.description
    }

    /// Bytes an unprivileged writer can still store in a local folder (`statvfs`:
    /// available blocks × fragment size); `None` for a bucket, which does not say.
    pub fn available_bytes(&self) -> Result<Option<u64>, BlobError> {
        let Some(local) = &self.local else {
            return Ok(None);
        };
        let s = rustix::fs::statvfs(&local.root).map_err(|e| BlobError::Io {
            key: String::new(),
            source: std::io::Error::from(e),
        })?;
        Ok(Some(s.f_bavail.saturating_mul(s.f_frsize)))
    }

    pub async fn put(&self, key: &str, bytes: Bytes) -> Result<(), BlobError> {
        self.inner.put(&path(key)?, PutPayload::from(bytes)).await?;
        Ok(())
    }

    /// Starts a streamed upload of a large blob: parts are sent as they fill, so memory
    /// stays bounded by the part size and the number of parts in flight. On S3 parts
    /// are 5 MiB (its minimum), at most [`MAX_PARTS_IN_FLIGHT`] at a time. A local
    /// folder writes past the page cache, 1 MiB at a time with one write in flight
    /// ([`local`]).
    pub async fn writer(&self, key: &str) -> Result<BlobWriter, BlobError> {
        let location = path(key)?;
        let inner = match &self.local {
            Some(l) => {
                let file = l.fs.path_to_filesystem(&location)?;
                let w = local::LocalWriter::create(file, l.direct_io)
                    .await
                    .map_err(|e| io_error(key, e))?;
                WriterKind::Local(w)
            }
            None => {
                let upload = self.inner.put_multipart(&location).await?;
                WriterKind::Multipart(WriteMultipart::new_with_chunk_size(upload, S3_PART_BYTES))
            }
        };
        Ok(BlobWriter {
            key: key.to_owned(),
            inner,
        })
    }

    pub async fn get(&self, key: &str) -> Result<Bytes, BlobError> {
        let r = self
            .inner
            .get(&path(key)?)
            .await
            .map_err(|e| not_found(key, e))?;
        Ok(r.bytes().await?)
    }

    pub async fn get_range(&self, key: &str, range: Range<u64>) -> Result<Bytes, BlobError> {
        self.inner
            .get_range(&path(key)?, range)
            .await
            .map_err(|e| not_found(key, e))
    }

    /// A range of a recording's blob (a conversion's or the detector's scan, a tile's
    /// rows, a trace's window): in a local folder read past the page cache, as the
    /// blob's writer wrote it ([`local`]); the server caches what it renders. Elsewhere,
    /// [`get_range`](Self::get_range). On both, an empty range reads nothing, an end past
    /// the blob is clipped, and a non-empty range starting at or past it is an error.
    pub async fn get_range_uncached(
        &self,
        key: &str,
        range: Range<u64>,
    ) -> Result<Bytes, BlobError> {
        if range.is_empty() {
            path(key)?;
            return Ok(Bytes::new());
        }
        match &self.local {
            Some(l) => {
                let file = l.fs.path_to_filesystem(&path(key)?)?;
                local::read_range(file, range, l.direct_io)
                    .await
                    .map_err(|e| io_error(key, e))
            }
            None => self.get_range(key, range).await,
        }
    }

    /// [`get_range_uncached`](Self::get_range_uncached) into `buf`, reused when it has
    /// the room: a sequential scan that alternates two buffers allocates no fresh pages
    /// per read. Returns the buffer and where in it the bytes are.
    pub async fn get_range_uncached_into(
        &self,
        key: &str,
        range: Range<u64>,
        buf: Vec<u8>,
    ) -> Result<(Vec<u8>, Range<usize>), BlobError> {
        if range.is_empty() {
            path(key)?;
            return Ok((buf, 0..0));
        }
        match &self.local {
            Some(l) => {
                let file = l.fs.path_to_filesystem(&path(key)?)?;
                local::read_range_into(file, range, l.direct_io, buf)
                    .await
                    .map_err(|e| io_error(key, e))
            }
            None => {
                let bytes = self.get_range(key, range).await?;
                let mut buf = buf;
                buf.clear();
                buf.extend_from_slice(&bytes);
                let n = buf.len();
                Ok((buf, 0..n))
            }
        }
    }

    /// Size in bytes, or `None` when absent.
    pub async fn size(&self, key: &str) -> Result<Option<u64>, BlobError> {
        match self.inner.head(&path(key)?).await {
            Ok(meta) => Ok(Some(meta.size)),
            Err(object_store::Error::NotFound { .. }) => Ok(None),
            Err(e) => Err(e.into()),
        }
    }

    pub async fn delete(&self, key: &str) -> Result<(), BlobError> {
        match self.inner.delete(&path(key)?).await {
            Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
            Err(e) => Err(e.into()),
        }
    }

    /// Every key below `prefix`, sorted (finished blobs only: a local store's staging
    /// files of unfinished writes are not listed).
    pub async fn keys(&self, prefix: &str) -> Result<Vec<String>, BlobError> {
        let base = path(prefix)?;
        let mut keys = Vec::new();
        let mut list = self.inner.list(Some(&base));
        while let Some(meta) = list.next().await {
            keys.push(meta?.location.to_string());
        }
        keys.sort();
        Ok(keys)
    }

    /// The folders directly below `prefix` (`recordings/12` below `recordings`), each with
    /// the newest modification time of anything in it — in a local store including the
    /// staging files of writes that never finished (a crashed process).
    pub async fn folders(&self, prefix: &str) -> Result<Vec<(String, SystemTime)>, BlobError> {
        let base = path(prefix)?;
        if let Some(LocalFolder { root, .. }) = &self.local {
            let dir = root.join(prefix);
            let prefix = prefix.to_owned();
            return tokio::task::spawn_blocking(move || {
                let mut out = Vec::new();
                let Ok(rd) = std::fs::read_dir(&dir) else {
                    return Ok(out);
                };
                for e in rd.flatten() {
                    if let (true, Some(name)) = (e.path().is_dir(), e.file_name().to_str()) {
                        let newest = newest_in(&e.path())?;
                        out.push((format!("{prefix}/{name}"), newest));
                    }
                }
                Ok(out)
            })
            .await
            .map_err(|e| BlobError::Config(format!("listing {}: {e}", dir_name(&base))))?;
        }
        let mut newest: HashMap<String, SystemTime> = HashMap::new();
        let mut list = self.inner.list(Some(&base));
        while let Some(meta) = list.next().await {
            let meta = meta?;
            let Some(child) = meta.location.prefix_match(&base).and_then(|mut p| p.next()) else {
                continue;
            };
            let key = format!("{prefix}/{}", child.as_ref());
            let t = SystemTime::from(meta.last_modified);
            let e = newest.entry(key).or_insert(t);
            *e = (*e).max(t);
        }
        Ok(newest.into_iter().collect())
    }

    /// Deletes everything under `prefix`, in a local store also unfinished writes'
    /// staging files. (S3 keeps unfinished multipart uploads out of listings; a bucket
    /// lifecycle rule aborting incomplete multipart uploads removes those.)
    pub async fn delete_prefix(&self, prefix: &str) -> Result<(), BlobError> {
        let base = path(prefix)?;
        if let Some(LocalFolder { root, .. }) = &self.local {
            let dir = root.join(prefix);
            return tokio::task::spawn_blocking(move || match std::fs::remove_dir_all(&dir) {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(BlobError::Config(
                    format!("deleting {}: {e}", dir.display()),
                )),
                _ => Ok(()),
            })
            .await
            .map_err(|e| BlobError::Config(format!("deleting {}: {e}", dir_name(&base))))?;
        }
        let keys: Vec<ObjectPath> = self
            .inner
            .list(Some(&base))
            .map(|m| m.map(|m| m.location))
            .collect::<Vec<_>>()
            .await
            .into_iter()
            .collect::<Result<_, _>>()?;
        for k in keys {
            match self.inner.delete(&k).await {
                Ok(()) | Err(object_store::Error::NotFound { .. }) => {}
                Err(e) => return Err(e.into()),
            }
        }
        Ok(())
    }

    /// Readiness: a small probe object can be written, read back and deleted.
    pub async fn ping(&self) -> Result<(), BlobError> {
        let key = ".squatwatch-readyz";
        self.put(key, Bytes::from_static(b"ok")).await?;
        let back = self.get(key).await?;
        self.delete(key).await?;
        if back.as_ref() == b"ok" {
            Ok(())
        } else {
            Err(BlobError::Config(
                "blob store returned different bytes".into(),
            ))
        }
    }
}

fn dir_name(p: &ObjectPath) -> String {
    p.as_ref().to_owned()
}

/// The newest modification time of the files below `dir` (its own if it has none).
fn newest_in(dir: &std::path::Path) -> Result<SystemTime, BlobError> {
    let io = |e: std::io::Error| BlobError::Config(format!("reading {}: {e}", dir.display()));
    let mut newest = std::fs::metadata(dir)
        .and_then(|m| m.modified())
        .map_err(io)?;
    for e in std::fs::read_dir(dir).map_err(io)?.flatten() {
        let t = if e.path().is_dir() {
            newest_in(&e.path())?
        } else {
            match e.metadata().and_then(|m| m.modified()) {
                Ok(t) => t,
                // Deleted meanwhile.
                Err(_) => continue,
            }
        };
        newest = newest.max(t);
    }
    Ok(newest)
}

fn io_error(key: &str, e: std::io::Error) -> BlobError {
    if e.kind() == std::io::ErrorKind::NotFound {
        BlobError::NotFound { key: key.into() }
    } else {
        BlobError::Io {
            key: key.into(),
            source: e,
        }
    }
}

/// Part size of a streamed write to S3: its minimum for all but the last part.
const S3_PART_BYTES: usize = 5 << 20;
/// Parts a streamed write to S3 keeps in flight before `write` waits (backpressure).
pub const MAX_PARTS_IN_FLIGHT: usize = 4;

/// A streamed upload; call [`finish`](BlobWriter::finish) to commit it, or
/// [`abort`](BlobWriter::abort) to leave nothing behind.
#[derive(Debug)]
pub struct BlobWriter {
    key: String,
    inner: WriterKind,
}

#[derive(Debug)]
enum WriterKind {
    Multipart(WriteMultipart),
    Local(local::LocalWriter),
}

impl BlobWriter {
    pub async fn write(&mut self, bytes: &[u8]) -> Result<(), BlobError> {
        match &mut self.inner {
            WriterKind::Multipart(m) => {
                m.wait_for_capacity(MAX_PARTS_IN_FLIGHT).await?;
                m.write(bytes);
                Ok(())
            }
            WriterKind::Local(w) => w.write(bytes).await.map_err(|e| io_error(&self.key, e)),
        }
    }
    pub async fn finish(self) -> Result<(), BlobError> {
        match self.inner {
            WriterKind::Multipart(m) => {
                m.finish().await?;
                Ok(())
            }
            WriterKind::Local(w) => w.finish().await.map_err(|e| io_error(&self.key, e)),
        }
    }
    pub async fn abort(self) -> Result<(), BlobError> {
        match self.inner {
            WriterKind::Multipart(m) => Ok(m.abort().await?),
            WriterKind::Local(w) => w.abort().await.map_err(|e| io_error(&self.key, e)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Truth: the bytes put or written, with direct I/O on and off.
    #[tokio::test]
    async fn local_store_round_trips_whole_ranged_and_streamed_blobs() {
        for direct_io in [true, false] {
            local_round_trip(direct_io).await;
        }
    }

    async fn local_round_trip(direct_io: bool) {
        let dir = tempfile::tempdir().expect("tempdir");
        let store = BlobStore::open(&BlobConfig::Local {
            root: dir.path().to_path_buf(),
            direct_io,
        })
        .expect("open");
        store.ping().await.expect("ping");

        let data: Vec<u8> = (0..100_000u32).map(|i| (i % 251) as u8).collect();
        store
            .put("a/b.bin", Bytes::from(data.clone()))
            .await
            .expect("put");
        assert_eq!(store.get("a/b.bin").await.expect("get").as_ref(), &data[..]);
        assert_eq!(
            store
                .get_range("a/b.bin", 1000..1010)
                .await
                .expect("range")
                .as_ref(),
            &data[1000..1010]
        );
        assert_eq!(store.size("a/b.bin").await.expect("size"), Some(100_000));

        let mut w = store.writer("c/big.bin").await.expect("writer");
        for chunk in data.chunks(7_777) {
            w.write(chunk).await.expect("write");
        }
        w.finish().await.expect("finish");
        assert_eq!(
            store.get("c/big.bin").await.expect("get").as_ref(),
            &data[..]
        );
        // A scan's read: the same bytes as through object_store; missing is NotFound.
        for r in [0..100_000, 4095..4097, 99_000..200_000, 7..7] {
            let end = r.end.min(100_000) as usize;
            assert_eq!(
                store
                    .get_range_uncached("c/big.bin", r.clone())
                    .await
                    .expect("uncached range")
                    .as_ref(),
                &data[(r.start as usize).min(end)..end],
                "{r:?}"
            );
        }
        assert!(matches!(
            store.get_range_uncached("c/absent.bin", 0..10).await,
            Err(BlobError::NotFound { .. })
        ));
        // Ranges into one buffer passed from read to read: some fit in what it holds,
        // some make it grow.
        let mut buf = Vec::new();
        for r in [
            4095..4097,
            0..90_000,
            99_000..200_000,
            7..7,
            50_000..99_999,
            0..100_000,
        ] {
            let end = r.end.min(100_000) as usize;
            let (b, at) = store
                .get_range_uncached_into("c/big.bin", r.clone(), buf)
                .await
                .expect("uncached range into");
            assert_eq!(&b[at], &data[(r.start as usize).min(end)..end], "{r:?}");
            buf = b;
        }

        store.delete("a/b.bin").await.expect("delete");
        assert!(matches!(
            store.get("a/b.bin").await,
            Err(BlobError::NotFound { .. })
        ));
        assert_eq!(store.size("a/b.bin").await.expect("size"), None);
    }

    /// A writer that never finishes (its process killed: no destructor runs) leaves a
    /// staging file the listing does not show; `folders` sees it, `delete_prefix`
    /// removes it.
    /// TLS clients build once the provider is installed (without one, rustls'
    /// no-provider mode fails to build them), and installing twice is harmless.
    #[test]
    fn tls_clients_build_with_the_installed_provider() {
        install_tls_provider();
        install_tls_provider();
        reqwest::Client::builder()
            .build()
            .expect("a TLS client with the ring provider");
        BlobStore::open(&BlobConfig::S3 {
            bucket: "b".into(),
            endpoint: Some("https://127.0.0.1:9".into()),
            region: "us-east-1".into(),
            access_key_id: Some("k".into()),
            secret_access_key: Some("s".into()),
            allow_http: false,
        })
        .expect("an https store");
    }

    #[tokio::test]
    async fn unfinished_writes_are_found_and_deleted_by_prefix() {
        let dir = tempfile::tempdir().expect("tempdir");
        let store = BlobStore::open(&BlobConfig::Local {
            root: dir.path().to_path_buf(),
            direct_io: true,
        })
        .expect("open");
        store
            .put("rec/1/done.bin", Bytes::from_static(b"x"))
            .await
            .expect("put");
        let mut w = store.writer("rec/2/part.bin").await.expect("writer");
        w.write(&[7u8; 10_000_000]).await.expect("write");
        std::mem::forget(w);
        let files = |d: &std::path::Path| std::fs::read_dir(d).map_or(0, |r| r.count());
        assert_eq!(files(&dir.path().join("rec/2")), 1, "a staging file");
        let mut f = store.folders("rec").await.expect("folders");
        f.sort();
        let names: Vec<&str> = f.iter().map(|(k, _)| k.as_str()).collect();
        assert_eq!(names, ["rec/1", "rec/2"]);
        assert!(
            f.iter()
                .all(|(_, t)| t.elapsed().expect("past").as_secs() < 60)
        );
        store.delete_prefix("rec/2").await.expect("delete");
        assert!(!dir.path().join("rec/2").exists());
        assert_eq!(
            store.get("rec/1/done.bin").await.expect("kept").as_ref(),
            b"x"
        );
        store.delete_prefix("rec/3").await.expect("absent is fine");
    }

    /// The S3-compatible test server that `scripts/test` starts (moto's server mode).
    fn s3_test_store() -> BlobStore {
        let endpoint = std::env::var("SQUATWATCH_TEST_S3_ENDPOINT")
            .expect("SQUATWATCH_TEST_S3_ENDPOINT (scripts/test sets it)");
        let bucket =
            std::env::var("SQUATWATCH_TEST_S3_BUCKET").unwrap_or_else(|_| "squatwatch-test".into());
        BlobStore::open(&BlobConfig::S3 {
            bucket,
            endpoint: Some(endpoint),
            region: "us-east-1".into(),
            access_key_id: Some("test".into()),
            secret_access_key: Some("test".into()),
            allow_http: true,
        })
        .expect("open")
    }

    /// The S3 code path against a real S3-compatible HTTP server. `scripts/test` starts
    /// one (moto's server mode) and sets `SQUATWATCH_TEST_S3_ENDPOINT`; the test is
    /// ignored by a plain `cargo test`, which has no such server.
    #[tokio::test]
    #[ignore = "needs an S3-compatible server: run through scripts/test"]
    async fn s3_store_round_trips_whole_ranged_and_multipart_blobs() {
        let store = s3_test_store();
        store.ping().await.expect("ping");
        let data: Vec<u8> = (0..12_000_000u32)
            .map(|i| (i.wrapping_mul(2_654_435_761) >> 24) as u8)
            .collect();
        // Streamed: more than two 5 MiB multipart parts.
        let mut w = store.writer("trips/t1/ch0.f32").await.expect("writer");
        for chunk in data.chunks(1 << 20) {
            w.write(chunk).await.expect("write");
        }
        w.finish().await.expect("finish");
        assert_eq!(
            store.size("trips/t1/ch0.f32").await.expect("size"),
            Some(data.len() as u64)
        );
        let range = store
            .get_range("trips/t1/ch0.f32", 10_485_750..10_485_790)
            .await
            .expect("range");
        assert_eq!(range.as_ref(), &data[10_485_750..10_485_790]);
        assert_eq!(
            store.get("trips/t1/ch0.f32").await.expect("get").as_ref(),
            &data[..]
        );
        // An aborted upload leaves nothing behind.
        let mut w = store.writer("trips/t1/partial").await.expect("writer");
        w.write(&data[..1000]).await.expect("write");
        w.abort().await.expect("abort");
        assert_eq!(store.size("trips/t1/partial").await.expect("size"), None);
        store.delete("trips/t1/ch0.f32").await.expect("delete");
        assert!(matches!(
            store.get("trips/t1/ch0.f32").await,
            Err(BlobError::NotFound { .. })
        ));
    }

    /// `folders` below `prefix`, sorted: (names, newest modification times).
    async fn folders_sorted(store: &BlobStore, prefix: &str) -> (Vec<String>, Vec<SystemTime>) {
        let mut f = store.folders(prefix).await.expect("folders");
        f.sort();
        f.into_iter().unzip()
    }

    /// The S3 listing code of `folders` and `delete_prefix` (the local store walks the
    /// folder instead): folders one level down with their newest modification time,
    /// and a prefix deleted whole (across more than one listing page of keys) while its
    /// neighbours, including one whose name extends the prefix, stay.
    #[tokio::test]
    #[ignore = "needs an S3-compatible server: run through scripts/test"]
    async fn s3_store_lists_folders_and_deletes_by_prefix() {
        let store = s3_test_store();
        // A namespace of this run's own, so earlier runs' keys do not interfere.
        let root = format!("prefix-test-{}", std::process::id());
        let before = SystemTime::now() - std::time::Duration::from_secs(5);
        for k in 0..1005 {
            store
                .put(&format!("{root}/rec/7/ch{k}.bin"), Bytes::from_static(b"x"))
                .await
                .expect("put");
        }
        store
            .put(&format!("{root}/rec/70/a.bin"), Bytes::from_static(b"y"))
            .await
            .expect("put");
        store
            .put(
                &format!("{root}/rec/8/deep/b.bin"),
                Bytes::from_static(b"z"),
            )
            .await
            .expect("put");
        let (names, times) = folders_sorted(&store, &format!("{root}/rec")).await;
        assert_eq!(
            names,
            [
                format!("{root}/rec/7"),
                format!("{root}/rec/70"),
                format!("{root}/rec/8")
            ]
        );
        for (k, t) in names.iter().zip(&times) {
            assert!(*t >= before, "{k}: modified {t:?}, before the writes");
        }
        store
            .delete_prefix(&format!("{root}/rec/7"))
            .await
            .expect("delete");
        let (names, _) = folders_sorted(&store, &format!("{root}/rec")).await;
        assert_eq!(names, [format!("{root}/rec/70"), format!("{root}/rec/8")]);
        assert_eq!(
            store
                .size(&format!("{root}/rec/7/ch0.bin"))
                .await
                .expect("size"),
            None
        );
        store
            .delete_prefix(&format!("{root}/rec"))
            .await
            .expect("delete");
        assert!(store.folders(&root).await.expect("folders").is_empty());
        store
            .delete_prefix(&format!("{root}/absent"))
            .await
            .expect("absent is fine");
    }

    #[test]
    fn keys_escaping_the_store_are_rejected() {
        for bad in ["", "/abs", "a/../b", "a//b", ".."] {
            assert!(
                matches!(path(bad), Err(BlobError::BadKey { .. })),
                "{bad:?}"
            );
        }
    }
}
