//! Streamed writes and ranged reads of a local store, past the page cache (`O_DIRECT`)
//! where the file system allows it.
//!
//! A recording is written once, in order, and read back in ranges later. Through the
//! page cache every written byte is first copied into a newly allocated page, and on a
//! virtual machine a page the guest has not touched lately is also faulted in by the
//! host. Measured on the 2-core development VM, 2 GB with `dd`: buffered into fresh
//! pages 3.3–3.6 s, all of it CPU; direct in 1 MiB blocks 1.9 s with the CPU idle; a
//! direct read 0.9 s. An ingest writes about 2.5 bytes per uploaded byte (the upload,
//! the samples, the pyramid), so the copies were half of its CPU (`docs/upload.md`).
//! The cache would only be filled with blobs that are read again, if at all, in
//! windows the server renders once and keeps (its tile cache), evicting the pages of
//! Postgres. Reads of a recording go past it too: a tile's rows read into the page
//! cache cost the same fresh pages (tiles uncached p95 22 ms at 2 GB through it, 11 ms
//! direct; `docs/upload.md`). Small whole blobs (`put`, `get`) keep `object_store`.
//!
//! A writer fills an aligned buffer while the previous one is written on a blocking
//! thread, into a staging file `<name>#<digits>` beside the key (the `object_store`
//! convention: its listing hides such files, and [`crate::BlobStore::folders`] and
//! [`crate::BlobStore::delete_prefix`] see them); `finish` writes the padded last
//! block, truncates to the true length and renames the file into place.

use std::fs::{File, OpenOptions};
use std::io;
use std::ops::Range;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use bytes::Bytes;
use tokio::task::JoinHandle;

/// Alignment of direct I/O: of file offsets, lengths and buffer addresses (the
/// largest logical block size of common devices).
const ALIGN: usize = 4096;
/// Bytes a writer collects per write. A writer holds two such buffers (one filling,
/// one being written); an ingest holds about 18 writers.
const WRITE_BUF_BYTES: usize = 1 << 20;

/// A zero-filled buffer whose bytes start at an [`ALIGN`]ed address: a `Vec` with
/// `ALIGN` bytes of slack, used from its first aligned byte. It is never resized, so
/// the address stays aligned.
struct AlignedBuf {
    raw: Vec<u8>,
    start: usize,
    cap: usize,
    len: usize,
}

impl AlignedBuf {
    fn new(cap: usize) -> Self {
        Self::reusing(Vec::new(), cap)
    }

    /// A buffer of `cap` aligned bytes in `raw` when it has the room (only what it
    /// lacks of `cap` is written), else in a fresh zeroed allocation.
    fn reusing(mut raw: Vec<u8>, cap: usize) -> Self {
        if raw.capacity() >= cap + ALIGN {
            raw.resize(cap + ALIGN, 0);
        } else {
            raw = vec![0u8; cap + ALIGN];
        }
        let start = (ALIGN - raw.as_ptr() as usize % ALIGN) % ALIGN;
        Self {
            raw,
            start,
            cap,
            len: 0,
        }
    }

    /// Appends as much of `bytes` as fits; returns how much.
    fn push(&mut self, bytes: &[u8]) -> usize {
        let n = bytes.len().min(self.cap - self.len);
        let at = self.start + self.len;
        self.raw[at..at + n].copy_from_slice(&bytes[..n]);
        self.len += n;
        n
    }

    fn is_full(&self) -> bool {
        self.len == self.cap
    }

    /// The filled bytes, zero-padded to a multiple of [`ALIGN`] (a direct write's
    /// length must be one; the file is truncated to the true length afterwards).
    fn padded(&mut self) -> &[u8] {
        let end = self.start + self.len.next_multiple_of(ALIGN);
        self.raw[self.start + self.len..end].fill(0);
        &self.raw[self.start..end]
    }

    fn filled(&self) -> &[u8] {
        &self.raw[self.start..self.start + self.len]
    }
}

fn is_einval(e: &io::Error) -> bool {
    e.raw_os_error() == Some(rustix::io::Errno::INVAL.raw_os_error())
}

/// Turns `O_DIRECT` on or off for an open file. Turning it on where the file system
/// refuses it (`EINVAL`, e.g. tmpfs on older kernels) leaves the file buffered.
/// Returns whether the file is now direct.
#[cfg(target_os = "linux")]
fn set_direct(file: &File, on: bool) -> io::Result<bool> {
    use rustix::fs::{OFlags, fcntl_getfl, fcntl_setfl};
    let flags = fcntl_getfl(file)?;
    let want = if on {
        flags | OFlags::DIRECT
    } else {
        flags - OFlags::DIRECT
    };
    match fcntl_setfl(file, want) {
        Ok(()) => Ok(on),
        Err(e) if on && e == rustix::io::Errno::INVAL => Ok(false),
        Err(e) => Err(e.into()),
    }
}

/// Elsewhere files stay buffered.
#[cfg(not(target_os = "linux"))]
fn set_direct(_file: &File, _on: bool) -> io::Result<bool> {
    Ok(false)
}

/// The staging file of a write and where it stands.
struct Sink {
    file: File,
    direct: bool,
    offset: u64,
}

impl Sink {
    /// Writes `data` at the end of what is written. A direct write that the file
    /// system refuses (`EINVAL`: an alignment it does not accept) turns direct I/O off
    /// for the rest of the file and is done again buffered, from the same offset.
    fn append(&mut self, data: &[u8]) -> io::Result<()> {
        match self.file.write_all_at(data, self.offset) {
            Err(e) if self.direct && is_einval(&e) => {
                self.direct = set_direct(&self.file, false)?;
                self.file.write_all_at(data, self.offset)?;
            }
            r => r?,
        }
        self.offset += data.len() as u64;
        Ok(())
    }

    /// Writes the last, partial buffer and cuts the padding off.
    fn append_last(&mut self, buf: &mut AlignedBuf) -> io::Result<()> {
        if buf.len == 0 {
            return Ok(());
        }
        if !self.direct {
            return self.append(buf.filled());
        }
        let len = self.offset + buf.len as u64;
        self.append(buf.padded())?;
        self.file.set_len(len)?;
        self.offset = len;
        Ok(())
    }
}

/// A unique staging-file suffix of digits only (process id, then a counter); the
/// file is created exclusively, so a clash (two processes with one pid sharing a
/// folder, e.g. containers) takes the next number.
fn staging_suffix() -> String {
    static NEXT: AtomicU64 = AtomicU64::new(0);
    format!(
        "{:010}{:010}",
        std::process::id(),
        NEXT.fetch_add(1, Ordering::Relaxed)
    )
}

/// Creates the staging file for `path` exclusively: `<path>#<digits>`.
fn create_staging(path: &Path) -> io::Result<(File, PathBuf)> {
    loop {
        let mut name = path.as_os_str().to_owned();
        name.push("#");
        name.push(staging_suffix());
        let staging = PathBuf::from(name);
        match OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&staging)
        {
            Ok(f) => return Ok((f, staging)),
            Err(e) if e.kind() == io::ErrorKind::AlreadyExists => {}
            Err(e) => return Err(e),
        }
    }
}

/// Removes a staging file when dropped unless disarmed: whatever stops a write
/// (an error, a cancelled task, a dropped writer, a cancelled `create`) leaves no
/// file; only a killed process does, for the workers' sweep.
struct StagingGuard {
    path: Option<PathBuf>,
}

impl StagingGuard {
    fn path(&self) -> &Path {
        self.path.as_deref().unwrap_or(Path::new(""))
    }
    fn disarm(&mut self) {
        self.path = None;
    }
}

impl Drop for StagingGuard {
    fn drop(&mut self) {
        let Some(path) = self.path.take() else {
            return;
        };
        // Freeing a large file's blocks may take a while: off the async workers.
        let remove = move || {
            let _ = std::fs::remove_file(path);
        };
        match tokio::runtime::Handle::try_current() {
            Ok(rt) => drop(rt.spawn_blocking(remove)),
            Err(_) => remove(),
        }
    }
}

fn join_error(e: tokio::task::JoinError) -> io::Error {
    io::Error::other(format!("blob write thread: {e}"))
}

/// A streamed write into a local folder; see the module documentation.
pub(crate) struct LocalWriter {
    path: PathBuf,
    staging: StagingGuard,
    /// Exactly one of `sink` and `in_flight` holds the file, except after a failed or
    /// cancelled write, when neither does and every further call fails.
    sink: Option<Sink>,
    in_flight: Option<JoinHandle<io::Result<(Sink, AlignedBuf)>>>,
    buf: AlignedBuf,
    spare: Option<AlignedBuf>,
}

impl std::fmt::Debug for LocalWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LocalWriter")
            .field("path", &self.path)
            .field("direct", &self.sink.as_ref().map(|s| s.direct))
            .finish_non_exhaustive()
    }
}

impl LocalWriter {
    /// Starts a write of `path`, direct if `try_direct` and the file system allows it.
    pub(crate) async fn create(path: PathBuf, try_direct: bool) -> io::Result<Self> {
        let p = path.clone();
        let (sink, staging) = tokio::task::spawn_blocking(move || -> io::Result<_> {
            if let Some(dir) = p.parent() {
                std::fs::create_dir_all(dir)?;
            }
            let (file, staging) = create_staging(&p)?;
            // Guarded from here: if `create` is cancelled, dropping the result removes it.
            let staging = StagingGuard {
                path: Some(staging),
            };
            let direct = try_direct && set_direct(&file, true)?;
            let sink = Sink {
                file,
                direct,
                offset: 0,
            };
            Ok((sink, staging))
        })
        .await
        .map_err(join_error)??;
        Ok(Self {
            path,
            staging,
            sink: Some(sink),
            in_flight: None,
            buf: AlignedBuf::new(WRITE_BUF_BYTES),
            spare: None,
        })
    }

    /// The file, once the write in flight (if any) has finished.
    async fn take_sink(&mut self) -> io::Result<Sink> {
        if let Some(h) = self.in_flight.take() {
            let (sink, buf) = h.await.map_err(join_error)??;
            self.spare = Some(buf);
            return Ok(sink);
        }
        self.sink
            .take()
            .ok_or_else(|| io::Error::other("an earlier write failed or was cancelled"))
    }

    pub(crate) async fn write(&mut self, mut bytes: &[u8]) -> io::Result<()> {
        while !bytes.is_empty() {
            let n = self.buf.push(bytes);
            bytes = &bytes[n..];
            if self.buf.is_full() {
                let mut sink = self.take_sink().await?;
                let next = self
                    .spare
                    .take()
                    .unwrap_or_else(|| AlignedBuf::new(WRITE_BUF_BYTES));
                let mut full = std::mem::replace(&mut self.buf, next);
                self.in_flight = Some(tokio::task::spawn_blocking(move || {
                    sink.append(full.filled())?;
                    full.len = 0;
                    Ok((sink, full))
                }));
            }
        }
        Ok(())
    }

    /// Writes what is left and renames the staging file into place. Like
    /// `object_store`'s default, without an fsync.
    pub(crate) async fn finish(mut self) -> io::Result<()> {
        let mut sink = self.take_sink().await?;
        let mut last = std::mem::replace(&mut self.buf, AlignedBuf::new(0));
        let (staging, path) = (self.staging.path().to_owned(), self.path.clone());
        tokio::task::spawn_blocking(move || {
            sink.append_last(&mut last)?;
            drop(sink);
            std::fs::rename(&staging, &path)
        })
        .await
        .map_err(join_error)??;
        self.staging.disarm();
        Ok(())
    }

    /// Removes the staging file (on a blocking thread: a large file's blocks are freed
    /// there), after the write in flight, so that nothing writes after the removal.
    pub(crate) async fn abort(mut self) -> io::Result<()> {
        let _ = self.take_sink().await;
        let staging = self.staging.path().to_owned();
        self.staging.disarm();
        tokio::task::spawn_blocking(move || match std::fs::remove_file(&staging) {
            Err(e) if e.kind() != io::ErrorKind::NotFound => Err(e),
            _ => Ok(()),
        })
        .await
        .map_err(join_error)?
    }
}

/// Bytes `range` of the file at `path`, read with `O_DIRECT` where possible. As in
/// `object_store`, the end is clipped at the end of the file and a non-empty range
/// starting at or past it is an error; an empty range reads nothing.
pub(crate) async fn read_range(
    path: PathBuf,
    range: Range<u64>,
    try_direct: bool,
) -> io::Result<Bytes> {
    let (raw, at) = read_range_into(path, range, try_direct, Vec::new()).await?;
    Ok(Bytes::from(raw).slice(at))
}

/// [`read_range`] into `raw`, reused when it has the room: a scan that alternates two
/// buffers touches no fresh pages (a fresh 8 MiB buffer is 2048 page faults and their
/// zeroing). Returns the buffer and where in it the bytes are.
pub(crate) async fn read_range_into(
    path: PathBuf,
    range: Range<u64>,
    try_direct: bool,
    raw: Vec<u8>,
) -> io::Result<(Vec<u8>, Range<usize>)> {
    if range.is_empty() {
        return Ok((raw, 0..0));
    }
    tokio::task::spawn_blocking(move || {
        let file = File::open(&path)?;
        let mut direct = try_direct && set_direct(&file, true)?;
        let size = file.metadata()?.len();
        if range.start >= size {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                format!(
                    "range {}..{} outside the {size} bytes of {}",
                    range.start,
                    range.end,
                    path.display()
                ),
            ));
        }
        let end = range.end.min(size);
        let first = range.start / ALIGN as u64 * ALIGN as u64;
        let want = usize::try_from(end.next_multiple_of(ALIGN as u64) - first)
            .map_err(io::Error::other)?;
        let mut buf = AlignedBuf::reusing(raw, want);
        let mut got = 0;
        while first + (got as u64) < end {
            let at = buf.start + got;
            match file.read_at(&mut buf.raw[at..buf.start + want], first + got as u64) {
                Ok(0) => break,
                Ok(n) => got += n,
                Err(e) if direct && is_einval(&e) => direct = set_direct(&file, false)?,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => return Err(e),
            }
        }
        let skip = (range.start - first) as usize;
        let len = (end - range.start) as usize;
        if got < skip + len {
            return Err(io::Error::new(
                io::ErrorKind::UnexpectedEof,
                format!("{} shrank while being read", path.display()),
            ));
        }
        let from = buf.start + skip;
        Ok((buf.raw, from..from + len))
    })
    .await
    .map_err(join_error)?
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Bytes that differ at every offset (a pattern with period 251 would hide a
    /// misplaced block of 4096).
    fn data(n: usize) -> Vec<u8> {
        (0..n as u64)
            .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
            .collect()
    }

    /// Truth: the bytes written. Lengths around the alignment and the buffer size, fed
    /// in pieces smaller and larger than both, direct and buffered, read back whole
    /// (buffered) and in unaligned ranges (direct), with a range past the end clipped and
    /// one starting at or past it refused, as `object_store` does.
    #[tokio::test]
    async fn writes_and_reads_back_every_length_direct_and_buffered() {
        let dir = tempfile::tempdir().expect("tempdir");
        let b = WRITE_BUF_BYTES;
        let lengths = [0, 1, 4095, 4096, 4097, b - 1, b, b + 1, 3 * b + 12_345];
        for try_direct in [true, false] {
            for (i, &n) in lengths.iter().enumerate() {
                let bytes = data(n);
                let path = dir.path().join(format!("d{try_direct}/f{i}.bin"));
                let mut w = LocalWriter::create(path.clone(), try_direct)
                    .await
                    .expect("create");
                let piece = [1, 7_777, b + 3][i % 3];
                for chunk in bytes.chunks(piece) {
                    w.write(chunk).await.expect("write");
                }
                w.finish().await.expect("finish");
                assert_eq!(std::fs::read(&path).expect("read"), bytes, "length {n}");
                let n = n as u64;
                for r in [
                    0..n,
                    n / 3..n / 2 + 1,
                    4095.min(n)..n,
                    n / 2..n + 10_000,
                    n..n,
                ] {
                    let got = read_range(path.clone(), r.clone(), try_direct).await;
                    if !r.is_empty() && r.start >= n {
                        assert!(got.is_err(), "length {n}, range {r:?} starts past the end");
                        continue;
                    }
                    let end = r.end.min(n) as usize;
                    let want = &bytes[(r.start as usize).min(end)..end];
                    assert_eq!(
                        got.expect("range").as_ref(),
                        want,
                        "length {n}, range {r:?}"
                    );
                }
                let past = read_range(path.clone(), n + 1..n + 2, try_direct).await;
                assert!(past.is_err(), "a range starting past the end");
            }
            let left: Vec<_> = std::fs::read_dir(dir.path().join(format!("d{try_direct}")))
                .expect("dir")
                .flatten()
                .filter(|e| e.file_name().to_string_lossy().contains('#'))
                .collect();
            assert!(left.is_empty(), "staging files left: {left:?}");
        }
    }

    /// Truth: the file system's own answer to an `O_DIRECT` open (a probe file opened
    /// with the flag, not through this module): where it accepts one, writers are direct.
    #[cfg(target_os = "linux")]
    #[tokio::test]
    async fn writers_are_direct_where_the_file_system_allows_it() {
        use std::os::unix::fs::OpenOptionsExt;
        let dir = tempfile::tempdir().expect("tempdir");
        let supported = OpenOptions::new()
            .write(true)
            .create(true)
            .custom_flags(rustix::fs::OFlags::DIRECT.bits() as i32)
            .open(dir.path().join("probe"))
            .is_ok();
        let w = LocalWriter::create(dir.path().join("x.bin"), true)
            .await
            .expect("create");
        assert_eq!(w.sink.as_ref().map(|s| s.direct), Some(supported));
    }

    /// Truth: the bytes written. A direct write the file system refuses (here: from an
    /// unaligned slice, at an unaligned length) is done again buffered from the same
    /// offset, and the file stays buffered.
    #[tokio::test]
    async fn a_refused_direct_write_is_done_buffered() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("x.bin");
        let file = File::create(&path).expect("create");
        let direct = set_direct(&file, true).expect("fcntl");
        let mut sink = Sink {
            file,
            direct,
            offset: 0,
        };
        let bytes = data(10_001);
        sink.append(&bytes[1..]).expect("append");
        sink.append(&bytes[..1]).expect("append");
        assert!(!sink.direct);
        let mut want = bytes[1..].to_vec();
        want.push(bytes[0]);
        assert_eq!(std::fs::read(&path).expect("read"), want);
    }

    /// Truth: a `create` cancelled before its blocking task has opened the file leaves no
    /// staging file once that task has run (its result, dropped, removes it).
    #[tokio::test]
    async fn a_cancelled_create_leaves_nothing() {
        let dir = tempfile::tempdir().expect("tempdir");
        for i in 0..20 {
            let f = LocalWriter::create(dir.path().join(format!("c/{i}.bin")), true);
            let _ = tokio::time::timeout(std::time::Duration::ZERO, f).await;
        }
        assert_eq!(
            files_left(&dir.path().join("c")).await,
            Vec::<String>::new()
        );
    }

    /// The names in `dir` once the removals on the blocking pool (a dropped writer's, a
    /// cancelled `create`'s) have run: waits up to 2 s for the folder to empty.
    async fn files_left(dir: &Path) -> Vec<String> {
        let names = || -> Vec<String> {
            std::fs::read_dir(dir).map_or(Vec::new(), |r| {
                r.flatten()
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .collect()
            })
        };
        for _ in 0..200 {
            if names().is_empty() {
                break;
            }
            tokio::time::sleep(std::time::Duration::from_millis(10)).await;
        }
        names()
    }

    /// Truth: an aborted or dropped write leaves no file; a finished one replaces an
    /// older blob of the same key whole.
    #[tokio::test]
    async fn aborted_and_dropped_writes_leave_nothing() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("a/b.bin");
        let mut w = LocalWriter::create(path.clone(), true)
            .await
            .expect("create");
        w.write(&data(3 * WRITE_BUF_BYTES)).await.expect("write");
        w.abort().await.expect("abort");
        let mut w = LocalWriter::create(path.clone(), true)
            .await
            .expect("create");
        w.write(&data(100)).await.expect("write");
        drop(w);
        assert_eq!(
            files_left(&dir.path().join("a")).await,
            Vec::<String>::new()
        );
        for n in [5 * WRITE_BUF_BYTES, 10] {
            let mut w = LocalWriter::create(path.clone(), true)
                .await
                .expect("create");
            w.write(&data(n)).await.expect("write");
            w.finish().await.expect("finish");
            assert_eq!(std::fs::read(&path).expect("read").len(), n);
        }
    }
}
