//! One channel's windows from the recording store, in order, each read while the one
//! before it is detected ([`blob::ReadAhead`]); the samples reuse one buffer, so a scan
//! of any length allocates its pages once.

use blob::{BlobStore, ReadAhead};
use detect::detector::ChunkWindow;
use tokio::runtime::Handle;

use super::retry;
use crate::JobFailure;

/// The windows of one channel's sample blob `key`.
pub(super) struct WindowReader {
    key: String,
    kind: &'static str,
    windows: std::vec::IntoIter<ChunkWindow>,
    /// The next window, read ahead since the window before it arrived.
    next: Option<ChunkWindow>,
    reads: ReadAhead<ChunkWindow>,
    samples: Vec<f32>,
}

/// A window's bytes in the channel's blob of little-endian `f32`s.
fn bytes_of(w: &ChunkWindow) -> std::ops::Range<u64> {
    w.read.start * 4..w.read.end * 4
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
            key,
            kind,
            windows: windows.into_iter(),
            next: None,
            reads: ReadAhead::new(rt, blobs),
            samples: Vec::new(),
        };
        reader.read_ahead();
        reader
    }

    fn read_ahead(&mut self) {
        self.next = self.windows.next();
        if let Some(w) = &self.next {
            self.reads
                .prefetch(w.clone(), self.key.clone(), bytes_of(w));
        }
    }

    /// The next window and its samples (m/s²); `None` after the last.
    pub(super) fn next_window(&mut self) -> Result<Option<(ChunkWindow, &[f32])>, JobFailure> {
        let Some(w) = self.next.take() else {
            return Ok(None);
        };
        self.reads
            .advance(&w, &self.key, bytes_of(&w))
            .map_err(|e| retry(self.kind)(&e))?;
        self.read_ahead();
        bundle::store::read_samples_into(
            self.reads.current(),
            0,
            w.read.end - w.read.start,
            &mut self.samples,
        )
        .map_err(|e| {
            JobFailure::Permanent(format!("{}: recording store {}: {e}", self.kind, self.key))
        })?;
        Ok(Some((w, &self.samples)))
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
