//! Recording-store encoding (pure): per-channel sample blobs and a min/max
//! envelope pyramid. Layout and reasoning: `docs/recording-store.md`.
//!
//! * Sample blob: the channel's samples in m/s², little-endian IEEE f32, no
//!   header. Sample `i` is at byte `4·i`.
//! * Envelope level `L >= 1` (one blob per level): entry `j` is the pair
//!   `(min, max)` (two LE f32, 8 bytes) of samples `[j·F^L, (j+1)·F^L)`
//!   clipped to the recording, `F` = [`ENVELOPE_FACTOR`]. Entry `j` is at byte
//!   `8·j`; level `L` has `ceil(n / F^L)` entries. Levels run from 1 to
//!   [`n_levels`]`(n)`, the first level with a single entry.
//!
//! Lengths and offsets follow from the sample count alone, so a window read is
//! one byte range (an HTTP range request, a slice of a memory map).

use std::io::{self, Write};

/// Samples (or entries) combined per envelope entry of the next level.
pub const ENVELOPE_FACTOR: u64 = 16;
/// Bytes per sample in a sample blob.
pub const SAMPLE_BYTES: usize = 4;
/// Bytes per envelope entry.
pub const ENTRY_BYTES: usize = 8;

/// Errors reading the store encoding.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum StoreError {
    /// The requested window exceeds the blob.
    #[error("window {first}+{count} exceeds {len} items")]
    OutOfRange {
        /// First item requested.
        first: u64,
        /// Items requested.
        count: u64,
        /// Items in the blob.
        len: u64,
    },
    /// The blob length is not a whole number of items.
    #[error("blob of {bytes} bytes is not a whole number of {item}-byte items")]
    Misaligned {
        /// Blob length.
        bytes: usize,
        /// Item size.
        item: usize,
    },
    /// Level 0 is the sample blob, not an envelope level; or above the top.
    #[error("envelope level {level} does not exist (1..={top})")]
    NoSuchLevel {
        /// Requested level.
        level: u32,
        /// Highest level.
        top: u32,
    },
}

/// Minimum and maximum of a block of samples, m/s².
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MinMax {
    /// Smallest sample.
    pub min: f32,
    /// Largest sample.
    pub max: f32,
}

impl MinMax {
    const EMPTY: Self = Self {
        min: f32::INFINITY,
        max: f32::NEG_INFINITY,
    };

    fn merge(&mut self, o: Self) {
        self.min = self.min.min(o.min);
        self.max = self.max.max(o.max);
    }

    /// The 8-byte encoding.
    pub fn to_le_bytes(self) -> [u8; ENTRY_BYTES] {
        let mut b = [0u8; ENTRY_BYTES];
        b[..4].copy_from_slice(&self.min.to_le_bytes());
        b[4..].copy_from_slice(&self.max.to_le_bytes());
        b
    }
}

/// Samples per entry at `level` (`F^level`), saturating.
pub fn samples_per_entry(level: u32) -> u64 {
    ENVELOPE_FACTOR.saturating_pow(level)
}

/// Entries of `level` for `n_samples` samples: `ceil(n / F^level)`.
pub fn level_len(n_samples: u64, level: u32) -> u64 {
    n_samples.div_ceil(samples_per_entry(level))
}

/// Number of envelope levels for `n_samples`: the smallest `L >= 1` with at
/// most one entry (0 for an empty recording).
pub fn n_levels(n_samples: u64) -> u32 {
    if n_samples == 0 {
        return 0;
    }
    let mut l = 1;
    while level_len(n_samples, l) > 1 {
        l += 1;
    }
    l
}

/// The coarsest level (0 = raw samples) at which a window of `window_samples`
/// is drawn with at most `max_points` values (entries), for a zoomed-out trace.
pub fn level_for_window(window_samples: u64, max_points: u64) -> u32 {
    let mut l = 0;
    while window_samples.div_ceil(samples_per_entry(l)) > max_points.max(1) {
        l += 1;
    }
    l
}

/// Append samples to a sample blob.
pub fn write_samples(samples: &[f32], out: &mut impl Write) -> io::Result<()> {
    let mut buf = Vec::with_capacity(samples.len() * SAMPLE_BYTES);
    for s in samples {
        buf.extend_from_slice(&s.to_le_bytes());
    }
    out.write_all(&buf)
}

fn window(bytes: &[u8], item: usize, first: u64, count: u64) -> Result<&[u8], StoreError> {
    if bytes.len() / item * item != bytes.len() {
        return Err(StoreError::Misaligned {
            bytes: bytes.len(),
            item,
        });
    }
    let len = (bytes.len() / item) as u64;
    if first.checked_add(count).is_none_or(|end| end > len) {
        return Err(StoreError::OutOfRange { first, count, len });
    }
    // In range of a slice length, so the conversions cannot truncate.
    let (a, n) = (
        usize::try_from(first).unwrap_or(0),
        usize::try_from(count).unwrap_or(0),
    );
    Ok(&bytes[a * item..(a + n) * item])
}

/// Samples `first .. first + count` of a sample blob.
pub fn read_samples(blob: &[u8], first: u64, count: u64) -> Result<Vec<f32>, StoreError> {
    let mut out = Vec::new();
    read_samples_into(blob, first, count, &mut out)?;
    Ok(out)
}

/// [`read_samples`] into `out` (cleared first), so a scan reuses one buffer's pages.
pub fn read_samples_into(
    blob: &[u8],
    first: u64,
    count: u64,
    out: &mut Vec<f32>,
) -> Result<(), StoreError> {
    let bytes = window(blob, SAMPLE_BYTES, first, count)?;
    out.clear();
    out.extend(
        bytes
            .chunks_exact(SAMPLE_BYTES)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
    );
    Ok(())
}

/// Entries `first .. first + count` of one envelope level's blob.
pub fn read_envelope(level_blob: &[u8], first: u64, count: u64) -> Result<Vec<MinMax>, StoreError> {
    Ok(window(level_blob, ENTRY_BYTES, first, count)?
        .chunks_exact(ENTRY_BYTES)
        .map(|b| MinMax {
            min: f32::from_le_bytes([b[0], b[1], b[2], b[3]]),
            max: f32::from_le_bytes([b[4], b[5], b[6], b[7]]),
        })
        .collect())
}

/// The entry range of `level` that covers samples `[first, first + count)`.
pub fn entries_covering(first: u64, count: u64, level: u32) -> (u64, u64) {
    let per = samples_per_entry(level);
    let a = first / per;
    let b = (first + count).div_ceil(per);
    (a, b - a)
}

/// Builds the pyramid while the samples stream past: O(levels) memory.
/// Completed entries are handed to `emit(level, entry)` in order within each
/// level (levels interleave), so each level can be appended to its own blob.
#[derive(Debug, Clone, Default)]
pub struct EnvelopeBuilder {
    /// Accumulator and fill count per level (index 0 = level 1).
    acc: Vec<(MinMax, u64)>,
    n_samples: u64,
}

/// Minimum and maximum of one level-1 block, by a tree of pairwise comparisons so
/// that it compiles to a few vector min/max (`f32::min` is NaN-aware and would make a
/// serial chain of 16). Plain loops of constant length over arrays, which the compiler
/// unrolls and vectorises wherever the function lands (a closure through a function
/// pointer was inlined or not depending on how the crate's code was split for codegen,
/// and cost a call per element when not). A NaN sample gives an arbitrary result
/// here; a recording with one is rejected by validation anyway.
fn block_min_max(block: &[f32; ENVELOPE_FACTOR as usize]) -> MinMax {
    let (mut lo, mut hi) = (*block, *block);
    let mut half = lo.len() / 2;
    while half > 0 {
        for i in 0..half {
            let (a, b) = (lo[i], lo[i + half]);
            lo[i] = if b < a { b } else { a };
            let (a, b) = (hi[i], hi[i + half]);
            hi[i] = if b > a { b } else { a };
        }
        half /= 2;
    }
    MinMax {
        min: lo[0],
        max: hi[0],
    }
}

impl EnvelopeBuilder {
    /// An empty builder.
    pub fn new() -> Self {
        Self::default()
    }

    /// Samples seen so far.
    pub fn n_samples(&self) -> u64 {
        self.n_samples
    }

    /// Fold one entry into `level` (1-based), cascading full entries upwards.
    fn fold<E: FnMut(u32, MinMax) -> io::Result<()>>(
        &mut self,
        level: u32,
        mm: MinMax,
        emit: &mut E,
    ) -> io::Result<()> {
        let i = (level - 1) as usize;
        if self.acc.len() <= i {
            self.acc.push((MinMax::EMPTY, 0));
        }
        let a = &mut self.acc[i];
        a.0.merge(mm);
        a.1 += 1;
        if a.1 == ENVELOPE_FACTOR {
            let full = a.0;
            *a = (MinMax::EMPTY, 0);
            emit(level, full)?;
            self.fold(level + 1, full, emit)?;
        }
        Ok(())
    }

    /// Add samples.
    pub fn push<E: FnMut(u32, MinMax) -> io::Result<()>>(
        &mut self,
        samples: &[f32],
        emit: &mut E,
    ) -> io::Result<()> {
        let per = ENVELOPE_FACTOR as usize;
        let mut rest = samples;
        while !rest.is_empty() {
            let partial = self.acc.first().map_or(0, |a| a.1);
            if partial == 0 && rest.len() >= per {
                // Fast path: a whole level-1 entry at once.
                let (block, tail) = rest.split_at(per);
                let mm = block_min_max(block.try_into().map_err(io::Error::other)?);
                if self.acc.is_empty() {
                    self.acc.push((MinMax::EMPTY, 0));
                }
                emit(1, mm)?;
                self.fold(2, mm, emit)?;
                rest = tail;
            } else {
                self.fold(
                    1,
                    MinMax {
                        min: rest[0],
                        max: rest[0],
                    },
                    emit,
                )?;
                rest = &rest[1..];
            }
        }
        self.n_samples += samples.len() as u64;
        Ok(())
    }

    /// Emit the partial last entry of every level up to [`n_levels`].
    pub fn finish<E: FnMut(u32, MinMax) -> io::Result<()>>(
        mut self,
        emit: &mut E,
    ) -> io::Result<u64> {
        let top = n_levels(self.n_samples);
        for level in 1..=top {
            let i = (level - 1) as usize;
            if self.acc.len() <= i {
                self.acc.push((MinMax::EMPTY, 0));
            }
            let (mm, count) = self.acc[i];
            if count > 0 {
                emit(level, mm)?;
                if level < top {
                    // The partial entry belongs in the next level's partial one.
                    let j = level as usize;
                    if self.acc.len() <= j {
                        self.acc.push((MinMax::EMPTY, 0));
                    }
                    self.acc[j].0.merge(mm);
                    self.acc[j].1 += 1;
                }
            }
        }
        Ok(self.n_samples)
    }
}

/// Whole pyramid of `samples` in memory: `blobs[L-1]` is level `L`.
pub fn build_envelope(samples: &[f32]) -> Vec<Vec<u8>> {
    let mut blobs: Vec<Vec<u8>> = vec![Vec::new(); n_levels(samples.len() as u64) as usize];
    let mut emit = |level: u32, mm: MinMax| -> io::Result<()> {
        blobs[(level - 1) as usize].extend_from_slice(&mm.to_le_bytes());
        Ok(())
    };
    let mut b = EnvelopeBuilder::new();
    // Writing into Vecs cannot fail.
    let _ = b.push(samples, &mut emit);
    let _ = b.finish(&mut emit);
    blobs
}
