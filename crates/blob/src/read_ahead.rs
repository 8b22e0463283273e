//! Ranged reads of the blob store in a known order, one read ahead: the next range is
//! fetched while the current one is used. Two buffers alternate between the read in
//! flight and the bytes current, so a scan of any length allocates its pages once
//! instead of faulting in a fresh buffer per range.
//!
//! The caller names each range with a tag of its own (a file offset, a window) and
//! decides what comes next; this type only keeps the buffers and the read in flight.

use std::ops::Range;

use tokio::runtime::Handle;
use tokio::task::JoinHandle;

use crate::{BlobError, BlobStore};

type Read = JoinHandle<Result<(Vec<u8>, Range<usize>), BlobError>>;

/// One read ahead over a blob store, driven from a synchronous thread through `rt`.
#[derive(Debug)]
pub struct ReadAhead<T> {
    rt: Handle,
    blobs: BlobStore,
    /// The bytes made current last, at `current[current_range]`.
    current: Vec<u8>,
    current_range: Range<usize>,
    /// The other buffer, while no read ahead holds it.
    spare: Vec<u8>,
    /// The read ahead in flight, and the tag of its range.
    ahead: Option<(T, String, Read)>,
}

impl<T: PartialEq> ReadAhead<T> {
    #[must_use]
    pub fn new(rt: Handle, blobs: BlobStore) -> Self {
        Self {
            rt,
            blobs,
            current: Vec::new(),
            current_range: 0..0,
            spare: Vec::new(),
            ahead: None,
        }
    }

    /// Makes the range tagged `at` current: the read ahead's bytes when it is that
    /// range, else `range` of `key` read now (a read ahead of another range is
    /// dropped). The buffer current before becomes free for the next read ahead.
    ///
    /// # Errors
    /// The store's error for the read, or an [`BlobError::Io`] when the read's task
    /// failed.
    pub fn advance(&mut self, at: &T, key: &str, range: Range<u64>) -> Result<(), BlobError> {
        let done = std::mem::take(&mut self.current);
        self.current_range = 0..0;
        let (key, read) = match self.ahead.take() {
            Some((tag, key, read)) if tag == *at => {
                self.spare = done;
                (key, read)
            }
            other => {
                if let Some((_, _, read)) = other {
                    read.abort();
                }
                let key = key.to_owned();
                (key.clone(), self.spawn(key, range, done))
            }
        };
        let (buf, range) = self.rt.block_on(read).map_err(|e| BlobError::Io {
            key,
            source: std::io::Error::other(e),
        })??;
        (self.current, self.current_range) = (buf, range);
        Ok(())
    }

    /// Starts reading `range` of `key` as the range tagged `at`, into the free buffer;
    /// a read ahead already in flight is dropped.
    pub fn prefetch(&mut self, at: T, key: String, range: Range<u64>) {
        if let Some((_, _, read)) = self.ahead.take() {
            read.abort();
        }
        let into = std::mem::take(&mut self.spare);
        let read = self.spawn(key.clone(), range, into);
        self.ahead = Some((at, key, read));
    }

    /// The current range's bytes (empty before the first [`Self::advance`]).
    #[must_use]
    pub fn current(&self) -> &[u8] {
        &self.current[self.current_range.clone()]
    }

    fn spawn(&self, key: String, range: Range<u64>, into: Vec<u8>) -> Read {
        let blobs = self.blobs.clone();
        self.rt
            .spawn(async move { blobs.get_range_uncached_into(&key, range, into).await })
    }
}

impl<T> Drop for ReadAhead<T> {
    /// A scan stopped early (cancelled, failed) leaves no read running.
    fn drop(&mut self) {
        if let Some((_, _, read)) = self.ahead.take() {
            read.abort();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::BlobConfig;
    use bytes::Bytes;

    fn store(
        rt: &tokio::runtime::Runtime,
        dir: &std::path::Path,
        len: usize,
    ) -> (BlobStore, Vec<u8>) {
        let blobs = BlobStore::open(&BlobConfig::Local {
            root: dir.to_path_buf(),
            direct_io: false,
        })
        .expect("open");
        #[allow(clippy::cast_possible_truncation)]
        let bytes: Vec<u8> = (0..len).map(|i| (i * 7 % 251) as u8).collect();
        rt.block_on(blobs.put("a/b.bin", Bytes::from(bytes.clone())))
            .expect("put");
        (blobs, bytes)
    }

    /// Truth: the blob's bytes. Each range is current with exactly its bytes, whether
    /// it was read ahead, read ahead under another tag (then read again), or not read
    /// ahead at all; a range past the blob's end is the store's error, not bytes.
    #[test]
    fn each_range_made_current_holds_its_bytes() {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .expect("runtime");
        let dir = tempfile::tempdir().expect("tempdir");
        let (blobs, bytes) = store(&rt, dir.path(), 100_000);
        let mut r = ReadAhead::new(rt.handle().clone(), blobs);
        assert!(r.current().is_empty());
        let ranges: Vec<Range<u64>> = (0..10u64).map(|k| k * 9_000..k * 9_000 + 12_000).collect();
        for (k, range) in ranges.iter().enumerate() {
            r.advance(&k, "a/b.bin", range.clone()).expect("advance");
            // Every third range is read ahead under a wrong tag, every fifth not at all.
            if let Some(next) = ranges.get(k + 1).filter(|_| k % 5 != 4) {
                let tag = if k % 3 == 2 { usize::MAX } else { k + 1 };
                r.prefetch(tag, "a/b.bin".into(), next.clone());
            }
            let (a, b) = (
                usize::try_from(range.start).expect("index"),
                usize::try_from(range.end).expect("index"),
            );
            assert_eq!(r.current(), &bytes[a..b], "range {k}");
        }
        r.prefetch(99, "a/b.bin".into(), 200_000..200_010);
        assert!(r.advance(&99, "a/b.bin", 200_000..200_010).is_err());
        assert!(r.advance(&100, "a/missing.bin", 0..10).is_err());
    }
}
