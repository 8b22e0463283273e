//! One channel's spectrogram pyramid, built as the samples stream in.
//!
//! - Frames of [`signal::StftParams::tiles`] are transformed two per FFT, always in the
//!   pairs (2m, 2m + 1) of the recording's frame index (the last frame of an odd count
//!   alone), as the tile renderer pairs them: a stored level and a tile computed on
//!   demand from the samples agree bit for bit.
//! - Level 0: the bin-wise maximum over [`layout::BASE_FRAMES`] frames, quantised.
//! - Level k ≥ 1: row j is the maximum of rows 2j and 2j + 1 of level k − 1 (the last
//!   alone when unpaired). Levels up to [`STREAMED_LEVELS`] − 1 are built as those rows
//!   arrive; the ones above (together 1/8 of level 0) from the level below, read back
//!   at the end. So the levels that hold nearly all the bytes are never read back, and
//!   a channel keeps a fixed number of writers open (each holds a write buffer, 20 MiB
//!   on S3) whatever the recording's length.
//! - A streamed level's rows wait in memory until the frames seen so far show the
//!   recording needs the level (`layout::n_levels` only grows with the frame count;
//!   until then a level has at most a tile's width of rows) and they fill a write chunk;
//!   from then on the level streams to its blob. Smaller levels are stored whole at the
//!   end.

use std::io;
use std::sync::Arc;

use bundle::layout;
use signal::{SignalError, Stft, StftScratch};
use tokio::runtime::Handle;

use super::convert::{ChannelBlobs, Out, WRITE_CHUNK};

/// Bytes of rows handed to a level's writer at a time: the writer buffers a whole
/// write itself, so a small chunk spares a second megabyte per level.
const ROWS_CHUNK: usize = 64 << 10;

/// Levels built as their rows arrive (0 .. this − 1).
const STREAMED_LEVELS: usize = 4;

/// Bytes of a level read per ranged GET while building the next one from it.
const LEVEL_READ_CHUNK: usize = 4 << 20;

/// A level of the pyramid.
#[derive(Default)]
struct Level {
    /// Its blob, once the level is known to be needed and has filled a write chunk.
    out: Option<Out>,
    /// Its rows until then.
    held: Vec<u8>,
    /// A row of the level below waiting for its partner.
    unpaired: Option<Vec<u8>>,
}

pub(super) struct SpectroStream {
    at: ChannelBlobs,
    stft: Arc<Stft<f32>>,
    scratch: StftScratch<f32>,
    /// The samples from the start of the next frame not yet transformed.
    pending: Vec<f32>,
    /// Frames that straddle `pending` and a new batch, copied together.
    straddle: Vec<f32>,
    /// Powers of the frames being transformed, row after row.
    power: Vec<f32>,
    /// The bin-wise maximum of the frames of the level-0 row being built, and how many.
    group_max: Vec<f32>,
    in_group: u64,
    /// Frames transformed.
    frames: u64,
    levels: Vec<Level>,
}

fn stft_error(e: SignalError) -> io::Error {
    io::Error::other(e.to_string())
}

fn quantize_row(power: &[f32]) -> Vec<u8> {
    let q = layout::quantizer();
    power.iter().map(|&p| q.level(p)).collect()
}

/// Adds a row to level `k` and, pairwise, to the streamed levels above.
fn add_row(levels: &mut Vec<Level>, rt: &Handle, k: usize, row: Vec<u8>) -> io::Result<()> {
    let level = &mut levels[k];
    match &mut level.out {
        Some(out) => out.push(rt, &row)?,
        None => level.held.extend_from_slice(&row),
    }
    if k + 1 == STREAMED_LEVELS {
        return Ok(());
    }
    if levels.len() == k + 1 {
        levels.push(Level::default());
    }
    match levels[k + 1].unpaired.take() {
        None => levels[k + 1].unpaired = Some(row),
        Some(mut first) => {
            for (a, b) in first.iter_mut().zip(&row) {
                *a = (*a).max(*b);
            }
            add_row(levels, rt, k + 1, first)?;
        }
    }
    Ok(())
}

impl SpectroStream {
    pub(super) fn new(at: ChannelBlobs, stft: Arc<Stft<f32>>) -> io::Result<Self> {
        Ok(Self {
            group_max: vec![0.0; stft.n_bins()],
            scratch: stft.make_scratch(),
            at,
            stft,
            pending: Vec::new(),
            straddle: Vec::new(),
            power: Vec::new(),
            in_group: 0,
            frames: 0,
            levels: vec![Level::default()],
        })
    }

    /// Transforms the whole frames of `x` (its start is a frame of even index) and
    /// folds them into level-0 rows. The samples' finiteness is the validating thread's
    /// to judge, so it is not checked here.
    fn transform(&mut self, x: &[f32]) -> io::Result<()> {
        let (nb, rt) = (self.stft.n_bins(), &self.at.rt);
        let n = self.stft.n_frames(x.len());
        self.power.resize(n * nb, 0.0);
        self.stft
            .frames_power_into(x, &mut self.power, &mut self.scratch)
            .map_err(stft_error)?;
        self.frames += n as u64;
        for row in self.power.chunks_exact(nb) {
            if self.in_group == 0 {
                self.group_max.copy_from_slice(row);
            } else {
                for (m, &p) in self.group_max.iter_mut().zip(row) {
                    *m = m.max(p);
                }
            }
            self.in_group += 1;
            if self.in_group == layout::BASE_FRAMES {
                add_row(&mut self.levels, rt, 0, quantize_row(&self.group_max))?;
                self.in_group = 0;
            }
        }
        Ok(())
    }

    /// Opens the blob of every level the frames seen so far show to be needed and
    /// whose held rows fill a write chunk, with those rows.
    fn open_needed(&mut self) -> io::Result<()> {
        let want = layout::n_levels(self.frames, layout::BASE_FRAMES) as usize;
        for (k, level) in self.levels.iter_mut().enumerate().take(want) {
            if level.out.is_none() && level.held.len() >= WRITE_CHUNK {
                let key = layout::spectro_key(&self.at.prefix, self.at.ch, k as u32);
                let mut out = self.at.open(&key, ROWS_CHUNK)?;
                out.push(&self.at.rt, &std::mem::take(&mut level.held))?;
                level.out = Some(out);
            }
        }
        Ok(())
    }

    /// Adds a batch of samples: every whole pair of frames now complete.
    pub(super) fn push(&mut self, samples: &[f32]) -> io::Result<()> {
        let p = *self.stft.params();
        let (w, hop) = (p.window_len, p.hop);
        let held = self.pending.len();
        let total = held + samples.len();
        let complete = if total >= w { (total - w) / hop + 1 } else { 0 };
        // Whole pairs only: an odd last frame waits for its partner (or for `finish`).
        let take = complete & !1;
        if take > 0 {
            // The pairs of frames that start in `pending`, from a copy of both.
            let straddling = held.div_ceil(hop).next_multiple_of(2).min(take);
            if straddling > 0 {
                let end = (straddling - 1) * hop + w;
                let mut x = std::mem::take(&mut self.straddle);
                x.clear();
                x.extend_from_slice(&self.pending[..held.min(end)]);
                x.extend_from_slice(&samples[..end.saturating_sub(held)]);
                let done = self.transform(&x);
                self.straddle = x;
                done?;
            }
            if take > straddling {
                let from = straddling * hop - held;
                self.transform(&samples[from..from + (take - straddling - 1) * hop + w])?;
            }
            self.open_needed()?;
        }
        let cut = take * hop;
        if cut >= held {
            self.pending.clear();
            self.pending.extend_from_slice(&samples[cut - held..]);
        } else {
            self.pending.drain(..cut);
            self.pending.extend_from_slice(samples);
        }
        Ok(())
    }

    /// Transforms what is left, completes every level and commits their blobs.
    /// Returns the number of levels stored.
    pub(super) fn finish(mut self) -> io::Result<u32> {
        if self.pending.len() >= self.stft.params().window_len {
            let last = std::mem::take(&mut self.pending);
            self.transform(&last)?;
        }
        if self.in_group > 0 {
            add_row(
                &mut self.levels,
                &self.at.rt,
                0,
                quantize_row(&self.group_max),
            )?;
        }
        let want = layout::n_levels(self.frames, layout::BASE_FRAMES).max(1) as usize;
        let streamed = want.min(STREAMED_LEVELS);
        // Each level's unpaired last row is its own row alone (rising through the
        // levels above it in turn); then every streamed level the recording needs is
        // stored, and the levels above are built from it.
        for k in 1..streamed {
            if let Some(row) = self.levels.get_mut(k).and_then(|l| l.unpaired.take()) {
                add_row(&mut self.levels, &self.at.rt, k, row)?;
            }
        }
        for (k, level) in self.levels.iter_mut().enumerate().take(streamed) {
            match &mut level.out {
                Some(out) => out.commit(&self.at.rt)?,
                None => {
                    let key = layout::spectro_key(&self.at.prefix, self.at.ch, k as u32);
                    let rows = bytes::Bytes::from(std::mem::take(&mut level.held));
                    self.at
                        .rt
                        .block_on(self.at.blobs.put(&key, rows))
                        .map_err(io::Error::other)?;
                }
            }
        }
        for k in streamed..want {
            self.build_from_below(k as u32)?;
        }
        Ok(u32::try_from(want).unwrap_or(u32::MAX))
    }

    /// Builds level `k` from the stored level `k − 1`, read in ranges and written
    /// through one writer.
    fn build_from_below(&self, k: u32) -> io::Result<()> {
        let row = self.stft.n_bins();
        let pair = 2 * row;
        let step = (LEVEL_READ_CHUNK / pair).max(1) * pair;
        let below = layout::spectro_key(&self.at.prefix, self.at.ch, k - 1);
        let len = layout::rows(self.frames, layout::BASE_FRAMES, k - 1) * row as u64;
        let key = layout::spectro_key(&self.at.prefix, self.at.ch, k);
        let mut out = self.at.open(&key, ROWS_CHUNK)?;
        let built = (|| -> io::Result<()> {
            let mut at = 0u64;
            while at < len {
                let end = (at + step as u64).min(len);
                let bytes = self
                    .at
                    .rt
                    .block_on(self.at.blobs.get_range_uncached(&below, at..end))
                    .map_err(io::Error::other)?;
                let mut next = Vec::with_capacity(bytes.len().div_ceil(2));
                for rows in bytes.chunks(pair) {
                    let (a, b) = rows.split_at(row.min(rows.len()));
                    if b.is_empty() {
                        next.extend_from_slice(a); // the unpaired last row
                    } else {
                        next.extend(a.iter().zip(b).map(|(x, y)| *x.max(y)));
                    }
                }
                out.push(&self.at.rt, &next)?;
                at = end;
            }
            out.commit(&self.at.rt)
        })();
        if let Err(e) = built {
            out.abort(&self.at.rt);
            return Err(e);
        }
        Ok(())
    }

    /// Leaves nothing of the open writers in the store.
    pub(super) fn abort(self) {
        for level in self.levels {
            if let Some(out) = level.out {
                out.abort(&self.at.rt);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use signal::StftParams;

    /// A seeded test signal: noise, a tone and sparse impulses (a wide dynamic range).
    fn test_signal(n: usize) -> Vec<f32> {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        (0..n)
            .map(|i| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                let noise = (state >> 40) as f32 / (1u64 << 24) as f32 - 0.5;
                let tone = (i as f32 * 0.3).sin();
                let impulse = if i % 7919 == 0 { 500.0 } else { 0.0 };
                1e-3 * noise + tone + impulse
            })
            .collect()
    }

    /// Independent of the streaming: the whole signal's spectrogram in one call; level 0
    /// the maximum over each `BASE_FRAMES` frames, quantised; each level above the
    /// pairwise maximum of the rows below (the last alone), up to `layout::n_levels`.
    fn whole_signal_pyramid(x: &[f32], stft: &Stft<f32>) -> Vec<Vec<u8>> {
        let nb = stft.n_bins();
        let frames = if x.len() >= stft.params().window_len {
            stft.spectrogram(x).expect("finite").values
        } else {
            Vec::new()
        };
        let group = nb * layout::BASE_FRAMES as usize;
        let mut level: Vec<u8> = frames
            .chunks(group)
            .flat_map(|g| {
                let mut max = g[..nb].to_vec();
                for f in g.chunks_exact(nb).skip(1) {
                    for (m, &p) in max.iter_mut().zip(f) {
                        *m = m.max(p);
                    }
                }
                quantize_row(&max)
            })
            .collect();
        let want = layout::n_levels((frames.len() / nb) as u64, layout::BASE_FRAMES).max(1);
        let mut levels = Vec::new();
        for _ in 0..want {
            let next = level
                .chunks(2 * nb)
                .flat_map(|pair| {
                    let (a, b) = pair.split_at(nb.min(pair.len()));
                    if b.is_empty() {
                        a.to_vec()
                    } else {
                        a.iter().zip(b).map(|(x, y)| *x.max(y)).collect()
                    }
                })
                .collect();
            levels.push(std::mem::replace(&mut level, next));
        }
        levels
    }

    /// Truth: [`whole_signal_pyramid`]. Fed in batches of every kind (single samples,
    /// pieces shorter than a hop or a window, large batches), for recordings shorter
    /// than a window, of one, two and odd or even numbers of frames, and long enough
    /// for five and seven levels (levels above the streamed ones built from a stored
    /// one), the stored levels are those bytes exactly, and no other blob is left
    /// under the prefix.
    #[test]
    fn the_streamed_pyramid_is_the_whole_signals() {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .expect("runtime");
        let dir = tempfile::tempdir().expect("temp dir");
        let blobs = blob::BlobStore::open(&blob::BlobConfig::Local {
            root: dir.path().to_path_buf(),
            direct_io: true,
        })
        .expect("blob store");
        let stft = Arc::new(Stft::new(StftParams::tiles(20_000.0)).expect("plan"));
        let (w, hop) = (1024, 256);
        let batchings: [&[usize]; 3] = [&[65_536], &[1, 255, 1023, 7, 4096, 300], &[100_003]];
        for len in [
            500,
            w,
            w + hop,
            w + 2 * hop,
            w + 511 * hop + 17,
            w + 1100 * hop,
            w + 5000 * hop + 3,
            w + 20_001 * hop,
        ] {
            let x = test_signal(len);
            let want = whole_signal_pyramid(&x, &stft);
            for (b, sizes) in batchings.iter().enumerate() {
                let prefix = format!("len{len}/b{b}");
                let stored = std::thread::scope(|s| {
                    s.spawn(|| {
                        let at = ChannelBlobs {
                            rt: rt.handle().clone(),
                            blobs: blobs.clone(),
                            prefix: prefix.clone(),
                            ch: 0,
                        };
                        let mut st = SpectroStream::new(at, stft.clone())?;
                        let (mut at, mut i) = (0, 0);
                        while at < x.len() {
                            let n = sizes[i % sizes.len()].min(x.len() - at);
                            st.push(&x[at..at + n])?;
                            (at, i) = (at + n, i + 1);
                        }
                        st.finish()
                    })
                    .join()
                    .expect("thread")
                })
                .expect("stream");
                assert_eq!(stored as usize, want.len(), "{prefix}: levels");
                for (k, rows) in want.iter().enumerate() {
                    let key = layout::spectro_key(&prefix, 0, k as u32);
                    let got = rt.block_on(blobs.get(&key)).expect("level blob");
                    assert!(got[..] == rows[..], "{prefix}: level {k} differs");
                }
                let mut files: Vec<_> = std::fs::read_dir(dir.path().join(&prefix))
                    .expect("prefix folder")
                    .map(|e| e.expect("entry").file_name())
                    .collect();
                files.sort();
                assert_eq!(files.len(), want.len(), "{prefix}: {files:?}");
            }
        }
    }
}
