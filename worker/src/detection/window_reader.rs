//! One channel's windows from the recording store, in order, each read while the one
//! before it is detected. Two byte buffers alternate between the read in flight and
//! the window being decoded, and the samples reuse one buffer, so a scan of any length
//! allocates its pages once instead of faulting in two fresh buffers per window.

use std::ops::Range;

use blob::{BlobError, BlobStore};
use detect::detector::ChunkWindow;
use tokio::runtime::Handle;
use tokio::task::JoinHandle;

use super::retry;
use crate::JobFailure;

type Read = JoinHandle<Result<(Vec<u8>, Range<usize>), BlobError>>;

/// The windows of one channel's sample blob `key`.
pub(super) struct WindowReader {
    rt: Handle,
    blobs: BlobStore,
    key: String,
    kind: &'static str,
    windows: std::vec::IntoIter<ChunkWindow>,
    /// The next window and its read, started when the window before it arrived.
    ahead: Option<(ChunkWindow, Read)>,
    spare: Vec<u8>,
    samples: Vec<f32>,
}

impl WindowReader {
    /// Starts reading the first of `windows` (in order) on `rt`.
    pub(super) fn new(
        rt: Handle,
        blobs: BlobStore,
        key: String,
        kind: &'static str,
        windows: Vec<ChunkWindow>,
    ) -> Self {
        let mut reader = Self {
            rt,
            blobs,
            key,
            kind,
            windows: windows.into_iter(),
            ahead: None,
            spare: Vec::new(),
            samples: Vec::new(),
        };
        reader.read_ahead();
        reader
    }

    fn read_ahead(&mut self) {
        self.ahead = self.windows.next().map(|w| {
            let (blobs, key, into) = (
                self.blobs.clone(),
                self.key.clone(),
                std::mem::take(&mut self.spare),
            );
            let bytes = w.read.start * 4..w.read.end * 4;
            let read = self
                .rt
                .spawn(async move { blobs.get_range_uncached_into(&key, bytes, into).await });
            (w, read)
        });
    }

    /// The next window and its samples (m/s²); `None` after the last.
    pub(super) fn next_window(&mut self) -> Result<Option<(ChunkWindow, &[f32])>, JobFailure> {
        let Some((w, read)) = self.ahead.take() else {
            return Ok(None);
        };
        let (buf, range) = self
            .rt
            .block_on(read)
            .map_err(|e| retry(self.kind)(&e))?
            .map_err(|e| retry(self.kind)(&e))?;
        self.read_ahead();
        let decoded = bundle::store::read_samples_into(
            &buf[range],
            0,
            w.read.end - w.read.start,
            &mut self.samples,
        );
        self.spare = buf;
        decoded.map_err(|e| {
            JobFailure::Permanent(format!("{}: recording store {}: {e}", self.kind, self.key))
        })?;
        Ok(Some((w, &self.samples)))
    }
}

impl Drop for WindowReader {
    /// A scan stopped early (cancelled, failed) leaves no read running.
    fn drop(&mut self) {
        if let Some((_, read)) = self.ahead.take() {
            read.abort();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use blob::BlobConfig;
    use bytes::Bytes;

    /// Truth: the blob's samples decoded whole. Every window, overlapping its
    /// neighbours by the margin and ending short at the recording's end, has exactly
    /// its slice, in order, with direct I/O on and off.
    #[test]
    fn every_window_holds_its_slice_of_the_recording() {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .expect("runtime");
        for direct_io in [true, false] {
            let dir = tempfile::tempdir().expect("tempdir");
            let blobs = BlobStore::open(&BlobConfig::Local {
                root: dir.path().to_path_buf(),
                direct_io,
            })
            .expect("open");
            #[allow(clippy::cast_precision_loss)]
            let samples: Vec<f32> = (0..250_001u32).map(|i| (i as f32).sin() * 3.0).collect();
            let bytes: Vec<u8> = samples.iter().flat_map(|v| v.to_le_bytes()).collect();
            rt.block_on(blobs.put("t/ch0.f32", Bytes::from(bytes)))
                .expect("put");
            let windows: Vec<ChunkWindow> =
                detect::detector::chunk_windows(250_001, 40_000, 3_001).collect();
            assert!(windows.len() > 3);
            let mut reader = WindowReader::new(
                rt.handle().clone(),
                blobs,
                "t/ch0.f32".into(),
                "test",
                windows.clone(),
            );
            let mut seen = Vec::new();
            while let Some((w, x)) = reader.next_window().expect("window") {
                let (a, b) = (
                    usize::try_from(w.read.start).expect("index"),
                    usize::try_from(w.read.end).expect("index"),
                );
                assert_eq!(x, &samples[a..b], "{w:?}");
                seen.push(w);
            }
            assert_eq!(seen, windows);
        }
    }

    /// A missing blob is a retryable failure naming the job kind, not a panic.
    #[test]
    fn a_missing_blob_fails_the_read() {
        let rt = tokio::runtime::Runtime::new().expect("runtime");
        let dir = tempfile::tempdir().expect("tempdir");
        let blobs = BlobStore::open(&BlobConfig::Local {
            root: dir.path().to_path_buf(),
            direct_io: true,
        })
        .expect("open");
        let windows = detect::detector::chunk_windows(1000, 400, 10).collect();
        let mut reader = WindowReader::new(
            rt.handle().clone(),
            blobs,
            "t/none.f32".into(),
            "test",
            windows,
        );
        match reader.next_window() {
            Err(JobFailure::Retryable(m)) => assert!(m.starts_with("test: "), "{m}"),
            other => panic!("{:?}", other.map(|w| w.map(|(w, _)| w))),
        }
    }
}
