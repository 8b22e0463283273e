//! The conversion of a bundle's channels while it is validated: per channel the sample
//! blob, the envelope pyramid and the spectrogram pyramid (`docs/recording-store.md`),
//! each channel on its own thread, its writers aborted unless the bundle is valid.

use std::io;
use std::sync::{Arc, mpsc};

use blob::{BlobStore, BlobWriter};
use bundle::layout;
use bundle::store::{EnvelopeBuilder, MinMax};
use signal::{Stft, StftParams};
use tokio::runtime::Handle;

use super::spectro::SpectroStream;

/// Bytes buffered per output blob before a write.
pub(super) const WRITE_CHUNK: usize = 1 << 20;

/// An output blob written in pieces of `chunk` bytes.
pub(super) struct Out {
    writer: Option<BlobWriter>,
    buf: Vec<u8>,
    chunk: usize,
}

impl Out {
    pub(super) fn flush(&mut self, rt: &Handle) -> io::Result<()> {
        if let Some(w) = &mut self.writer
            && !self.buf.is_empty()
        {
            rt.block_on(w.write(&self.buf)).map_err(io::Error::other)?;
            self.buf.clear();
        }
        Ok(())
    }
    pub(super) fn push(&mut self, rt: &Handle, bytes: &[u8]) -> io::Result<()> {
        self.buf.extend_from_slice(bytes);
        if self.buf.len() >= self.chunk {
            self.flush(rt)?;
        }
        Ok(())
    }
}

/// Samples handed to a channel thread per message.
const BATCH_SAMPLES: usize = 1 << 16;

/// One channel's conversion: sample blob, envelope pyramid and spectrogram pyramid.
/// Channels are independent, so each runs on its own thread ([`ChannelConv::run`])
/// while the validating thread decodes and hashes the WAV: the STFT, by far the
/// largest cost, spreads over the cores.
struct ChannelConv {
    at: ChannelBlobs,
    samples: Out,
    env1: Out,
    /// Levels >= 2 are small (1/256 of the samples and less): kept in memory.
    env_high: Vec<Vec<u8>>,
    envelope: EnvelopeBuilder,
    spectro: SpectroStream,
}

/// What the validating thread tells a channel thread. A channel closed without
/// `Finish` (rejection, failure, cancellation) aborts the channel's writers.
enum ChannelMsg {
    Samples(Vec<f32>),
    /// The bundle is valid: commit every blob.
    Finish,
}

fn open_out(rt: &Handle, blobs: &BlobStore, key: &str, chunk: usize) -> io::Result<Out> {
    let w = rt.block_on(blobs.writer(key)).map_err(io::Error::other)?;
    Ok(Out {
        writer: Some(w),
        buf: Vec::with_capacity(chunk),
        chunk,
    })
}

impl Out {
    /// Like `push`, but a piece of at least a quarter chunk with nothing buffered
    /// before it goes to the writer without being copied into the buffer first.
    pub(super) fn write_through(&mut self, rt: &Handle, bytes: &[u8]) -> io::Result<()> {
        match &mut self.writer {
            Some(w) if self.buf.is_empty() && bytes.len() >= self.chunk / 4 => {
                rt.block_on(w.write(bytes)).map_err(io::Error::other)
            }
            _ => self.push(rt, bytes),
        }
    }
    pub(super) fn commit(&mut self, rt: &Handle) -> io::Result<()> {
        self.flush(rt)?;
        if let Some(w) = self.writer.take() {
            rt.block_on(w.finish()).map_err(io::Error::other)?;
        }
        Ok(())
    }
    pub(super) fn abort(self, rt: &Handle) {
        if let Some(w) = self.writer {
            let _ = rt.block_on(w.abort());
        }
    }
}

/// Where one channel's blobs go: the store, the bundle's prefix, the channel.
#[derive(Clone)]
pub(super) struct ChannelBlobs {
    pub(super) rt: Handle,
    pub(super) blobs: BlobStore,
    pub(super) prefix: String,
    pub(super) ch: usize,
}

impl ChannelBlobs {
    pub(super) fn open(&self, key: &str, chunk: usize) -> io::Result<Out> {
        open_out(&self.rt, &self.blobs, key, chunk)
    }
}

/// Stores one envelope entry: level 1 streams to its blob, higher levels (small)
/// accumulate in memory until the channel is finished.
fn emit_envelope(
    rt: &Handle,
    env1: &mut Out,
    env_high: &mut Vec<Vec<u8>>,
    level: u32,
    mm: MinMax,
) -> io::Result<()> {
    if level == 1 {
        return env1.push(rt, &mm.to_le_bytes());
    }
    let i = (level - 2) as usize;
    while env_high.len() <= i {
        env_high.push(Vec::new());
    }
    env_high[i].extend_from_slice(&mm.to_le_bytes());
    Ok(())
}

impl ChannelConv {
    fn new(at: ChannelBlobs, stft: Arc<Stft<f32>>) -> io::Result<Self> {
        Ok(Self {
            samples: at.open(&layout::sample_key(&at.prefix, at.ch), WRITE_CHUNK)?,
            env1: at.open(&layout::envelope_key(&at.prefix, at.ch, 1), WRITE_CHUNK)?,
            env_high: Vec::new(),
            envelope: EnvelopeBuilder::new(),
            spectro: SpectroStream::new(at.clone(), stft)?,
            at,
        })
    }

    /// The thread body: converts batches until `Finish` (then commits) or until the
    /// sender goes away (then aborts). Returns (envelope levels, spectrogram levels).
    fn run(mut self, rx: mpsc::Receiver<ChannelMsg>) -> io::Result<(u32, u32)> {
        loop {
            match rx.recv() {
                Ok(ChannelMsg::Samples(x)) => {
                    if let Err(e) = self.push(&x) {
                        self.abort();
                        return Err(e);
                    }
                }
                Ok(ChannelMsg::Finish) => return self.finish(),
                Err(mpsc::RecvError) => {
                    self.abort();
                    return Err(io::Error::other("conversion abandoned"));
                }
            }
        }
    }

    fn push(&mut self, samples: &[f32]) -> io::Result<()> {
        let rt = &self.at.rt;
        let out = &mut self.samples;
        // The blob is little-endian f32: on a little-endian machine the samples' own
        // bytes, handed straight to the writer (a batch is a whole write); elsewhere
        // converted one by one.
        #[cfg(target_endian = "little")]
        out.write_through(rt, bytemuck::cast_slice(samples))?;
        #[cfg(not(target_endian = "little"))]
        {
            for s in samples {
                out.buf.extend_from_slice(&s.to_le_bytes());
            }
            if out.buf.len() >= out.chunk {
                out.flush(rt)?;
            }
        }
        let (env1, env_high) = (&mut self.env1, &mut self.env_high);
        let mut emit = |level: u32, mm: MinMax| emit_envelope(rt, env1, env_high, level, mm);
        self.envelope.push(samples, &mut emit)?;
        self.spectro.push(samples)
    }

    /// Commits every blob of the channel.
    fn finish(mut self) -> io::Result<(u32, u32)> {
        let rt = self.at.rt.clone();
        let (env1, env_high) = (&mut self.env1, &mut self.env_high);
        let mut emit = |level: u32, mm: MinMax| emit_envelope(&rt, env1, env_high, level, mm);
        let n = std::mem::take(&mut self.envelope).finish(&mut emit)?;
        for out in [&mut self.samples, &mut self.env1] {
            out.commit(&rt)?;
        }
        for (j, blob) in std::mem::take(&mut self.env_high).into_iter().enumerate() {
            let key = layout::envelope_key(&self.at.prefix, self.at.ch, j as u32 + 2);
            rt.block_on(self.at.blobs.put(&key, bytes::Bytes::from(blob)))
                .map_err(io::Error::other)?;
        }
        let spec_levels = self.spectro.finish()?;
        Ok((bundle::store::n_levels(n), spec_levels))
    }

    /// Leaves nothing of the open writers in the store.
    fn abort(self) {
        for out in [self.samples, self.env1] {
            out.abort(&self.at.rt);
        }
        self.spectro.abort();
    }
}

/// A channel thread as the validating thread sees it.
struct Lane {
    tx: mpsc::SyncSender<ChannelMsg>,
    batch: Vec<f32>,
    thread: std::thread::JoinHandle<io::Result<(u32, u32)>>,
}

fn join(thread: std::thread::JoinHandle<io::Result<(u32, u32)>>) -> io::Result<(u32, u32)> {
    thread
        .join()
        .unwrap_or_else(|_| Err(io::Error::other("channel conversion thread panicked")))
}

/// The validation sink's side of the conversion: batches each channel's samples
/// and hands them to the channel's thread.
pub(super) struct Converter {
    rt: Handle,
    blobs: BlobStore,
    prefix: String,
    stft: Arc<Stft<f32>>,
    lanes: Vec<Lane>,
}

impl Converter {
    pub(super) fn new(
        rt: Handle,
        blobs: BlobStore,
        prefix: String,
        sample_rate_hz: f64,
    ) -> io::Result<Self> {
        let stft = Stft::new(StftParams::tiles(sample_rate_hz))
            .map_err(|e| io::Error::new(io::ErrorKind::InvalidInput, e.to_string()))?;
        Ok(Self {
            rt,
            blobs,
            prefix,
            stft: Arc::new(stft),
            lanes: Vec::new(),
        })
    }

    fn lane(&mut self, ch: usize) -> io::Result<&mut Lane> {
        while self.lanes.len() <= ch {
            let i = self.lanes.len();
            let at = ChannelBlobs {
                rt: self.rt.clone(),
                blobs: self.blobs.clone(),
                prefix: self.prefix.clone(),
                ch: i,
            };
            let conv = ChannelConv::new(at, self.stft.clone())?;
            // Two batches in flight per channel bound the memory.
            let (tx, rx) = mpsc::sync_channel(2);
            let thread = std::thread::Builder::new()
                .name(format!("ingest-ch{i}"))
                .spawn(move || conv.run(rx))?;
            self.lanes.push(Lane {
                tx,
                batch: Vec::with_capacity(BATCH_SAMPLES),
                thread,
            });
        }
        Ok(&mut self.lanes[ch])
    }

    pub(super) fn push(&mut self, ch: usize, samples: &[f32]) -> io::Result<()> {
        let lane = self.lane(ch)?;
        lane.batch.extend_from_slice(samples);
        if lane.batch.len() >= BATCH_SAMPLES {
            let full = std::mem::replace(&mut lane.batch, Vec::with_capacity(BATCH_SAMPLES));
            // A closed channel means the thread stopped on an error; `abort` reports it.
            lane.tx
                .send(ChannelMsg::Samples(full))
                .map_err(|_| io::Error::other(format!("channel {ch}: conversion stopped")))?;
        }
        Ok(())
    }

    /// Commits every blob; returns (envelope levels, spectrogram levels) per channel.
    pub(super) fn finish(self) -> io::Result<Vec<(u32, u32)>> {
        let mut sent = Ok(());
        for lane in &self.lanes {
            let rest = ChannelMsg::Samples(lane.batch.clone());
            if lane
                .tx
                .send(rest)
                .and(lane.tx.send(ChannelMsg::Finish))
                .is_err()
            {
                sent = Err(io::Error::other("a channel conversion stopped"));
            }
        }
        let results: Vec<io::Result<(u32, u32)>> =
            self.lanes.into_iter().map(|l| join(l.thread)).collect();
        sent?;
        results.into_iter().collect()
    }

    /// Stops every channel thread, which aborts its writers; returns the first
    /// error a thread stopped with (the cause of a failed sink), if any.
    pub(super) fn abort(self) -> Option<String> {
        let threads: Vec<_> = self.lanes.into_iter().map(|l| l.thread).collect();
        threads
            .into_iter()
            .filter_map(|t| join(t).err())
            .map(|e| e.to_string())
            .find(|e| e != "conversion abandoned")
    }
}
