//! Streaming RIFF/WAVE reading: header, then sample blocks decoded into
//! per-channel f32 in m/s² without holding the file in memory.
//!
//! The data chunk's declared size is authoritative: fewer bytes => truncated.
//! The RIFF size field is not checked (streaming writers often leave it
//! stale), chunks before `data` other than `fmt ` are skipped with their pad
//! byte, and anything after the data chunk is hashed but not interpreted.

use std::io::{self, Read};

use serde::Serialize;
use sha2::{Digest, Sha256};

use crate::issue::{Issue, Location, Reason};

/// Frames decoded per block (per sink call): 4096 frames × 6 channels × 4 B
/// keeps the working set around 100 kB.
const BLOCK_FRAMES: usize = 4096;

/// Encoding of one sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SampleFormat {
    /// IEEE 754 binary32.
    Float32,
    /// Signed 16-bit PCM, value / 2^15.
    Pcm16,
    /// Signed 24-bit PCM, value / 2^23.
    Pcm24,
    /// Signed 32-bit PCM, value / 2^31.
    Pcm32,
}

impl SampleFormat {
    /// Bytes per sample.
    pub fn bytes(self) -> usize {
        match self {
            Self::Pcm16 => 2,
            Self::Pcm24 => 3,
            Self::Float32 | Self::Pcm32 => 4,
        }
    }
}

/// What the `fmt ` chunk says (the tag-3 and extensible spellings of float32
/// are the same format).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct WavFormat {
    /// Interleaved channels.
    pub channels: u16,
    /// Frames per second.
    pub sample_rate_hz: u32,
    /// Sample encoding.
    pub sample_format: SampleFormat,
}

/// A reader that counts, and when asked hashes, every byte passing through it.
#[derive(Debug)]
pub(crate) struct HashingReader<R> {
    inner: R,
    /// `None` when the source vouches for the digest itself.
    digest: Option<Sha256>,
    pos: u64,
}

impl<R: Read> HashingReader<R> {
    /// Hashes the bytes when `hash` (the source does not vouch for their digest).
    pub(crate) fn new(inner: R, hash: bool) -> Self {
        Self {
            inner,
            digest: hash.then(Sha256::new),
            pos: 0,
        }
    }

    /// Read to the end; the SHA-256 of all bytes when hashing.
    pub(crate) fn finish(mut self) -> io::Result<Option<[u8; 32]>> {
        io::copy(&mut self, &mut io::sink())?;
        Ok(self.digest.map(|h| h.finalize().into()))
    }

    pub(crate) fn pos(&self) -> u64 {
        self.pos
    }
}

impl<R: Read> Read for HashingReader<R> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let n = self.inner.read(buf)?;
        if let Some(h) = &mut self.digest {
            h.update(&buf[..n]);
        }
        self.pos += n as u64;
        Ok(n)
    }
}

/// Fill `buf` as far as the stream allows; returns bytes read (< len at EOF).
fn read_full(r: &mut impl Read, buf: &mut [u8]) -> io::Result<usize> {
    let mut got = 0;
    while got < buf.len() {
        match r.read(&mut buf[got..]) {
            Ok(0) => break,
            Ok(n) => got += n,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(got)
}

fn u16le(b: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([b[at], b[at + 1]])
}
fn u32le(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

/// The tail shared by the KSDATAFORMAT_SUBTYPE_PCM / _IEEE_FLOAT GUIDs
/// (`0000xxxx-0000-0010-8000-00aa00389b71`) after the 2-byte format code.
const GUID_TAIL: [u8; 14] = [0, 0, 0, 0, 0x10, 0, 0x80, 0, 0, 0xAA, 0, 0x38, 0x9B, 0x71];

fn parse_fmt(b: &[u8]) -> Result<WavFormat, Reason> {
    let malformed = |d: String| Reason::WavMalformed { detail: d };
    if b.len() < 16 {
        return Err(malformed(format!(
            "fmt chunk of {} bytes, at least 16 needed",
            b.len()
        )));
    }
    let tag = u16le(b, 0);
    let channels = u16le(b, 2);
    let rate = u32le(b, 4);
    let byte_rate = u32le(b, 8);
    let block_align = u16le(b, 12);
    let bits = u16le(b, 14);
    let code = match tag {
        1 | 3 => tag,
        0xFFFE => {
            if b.len() < 40 || u16le(b, 16) < 22 {
                return Err(malformed(
                    "WAVE_FORMAT_EXTENSIBLE fmt chunk shorter than 40 bytes".to_owned(),
                ));
            }
            let valid_bits = u16le(b, 18);
            if valid_bits > bits || valid_bits == 0 {
                return Err(malformed(format!(
                    "{valid_bits} valid bits in a {bits}-bit container"
                )));
            }
            if b[26..40] != GUID_TAIL {
                return Err(Reason::WavUnsupported {
                    detail: "extensible sub-format is neither PCM nor IEEE float".to_owned(),
                });
            }
            u16le(b, 24)
        }
        other => {
            return Err(Reason::WavUnsupported {
                detail: format!("format tag {other:#06x}"),
            });
        }
    };
    let sample_format = match (code, bits) {
        (3, 32) => SampleFormat::Float32,
        (1, 16) => SampleFormat::Pcm16,
        (1, 24) => SampleFormat::Pcm24,
        (1, 32) => SampleFormat::Pcm32,
        (c, b) => {
            let kind = if c == 3 { "IEEE float" } else { "PCM" };
            return Err(Reason::WavUnsupported {
                detail: format!("{kind} with {b} bits (float 32 or PCM 16/24/32 expected)"),
            });
        }
    };
    if channels == 0 {
        return Err(malformed("0 channels".to_owned()));
    }
    if usize::from(channels) > crate::MAX_CHANNELS {
        return Err(Reason::WavUnsupported {
            detail: format!(
                "{channels} channels (at most {} are accepted)",
                crate::MAX_CHANNELS
            ),
        });
    }
    if rate == 0 {
        return Err(malformed("sample rate 0".to_owned()));
    }
    let align = u32::from(channels) * u32::from(bits / 8);
    if u32::from(block_align) != align {
        return Err(malformed(format!(
            "block align {block_align}, expected {align}"
        )));
    }
    if u64::from(byte_rate) != u64::from(rate) * u64::from(align) {
        return Err(malformed(format!(
            "byte rate {byte_rate}, expected {}",
            u64::from(rate) * u64::from(align)
        )));
    }
    Ok(WavFormat {
        channels,
        sample_rate_hz: rate,
        sample_format,
    })
}

/// Result of streaming one WAV segment.
#[derive(Debug, Clone, PartialEq)]
pub struct SegmentSummary {
    /// Header format.
    pub format: WavFormat,
    /// Complete frames in the data chunk.
    pub n_frames: u64,
    /// SHA-256 of the file's bytes; `None` when the source vouches for it
    /// ([`crate::BundleSource::vouches_sha256`]).
    pub sha256: Option<[u8; 32]>,
}

/// Per-channel receiver of decoded samples; see [`crate::validate_bundle`].
pub type SinkResult = io::Result<()>;

/// Outcome of [`read_segment`]: findings, and a sink failure that aborts.
#[derive(Debug)]
pub(crate) enum SegmentError {
    Issues(Vec<Issue>),
    Sink(io::Error),
}

/// Read the RIFF header up to the data chunk. Returns the format and the
/// declared data length.
fn read_header(file: &str, r: &mut HashingReader<impl Read>) -> Result<(WavFormat, u64), Issue> {
    let at = |o: u64| Location::Offset { offset: o };
    let malformed = |o: u64, d: &str| {
        Issue::new(
            file,
            at(o),
            Reason::WavMalformed {
                detail: d.to_owned(),
            },
        )
    };
    let io_issue = |e: io::Error| {
        Issue::new(
            file,
            Location::File,
            Reason::Unreadable {
                detail: e.to_string(),
            },
        )
    };
    let mut head = [0u8; 12];
    if read_full(r, &mut head).map_err(io_issue)? < 12
        || &head[0..4] != b"RIFF"
        || &head[8..12] != b"WAVE"
    {
        return Err(malformed(0, "not a RIFF/WAVE file"));
    }
    let mut format = None;
    loop {
        let chunk_at = r.pos();
        let mut ch = [0u8; 8];
        let got = read_full(r, &mut ch).map_err(io_issue)?;
        if got < 8 {
            let what = if format.is_none() {
                "file ends before the fmt chunk"
            } else {
                "file ends before the data chunk"
            };
            return Err(malformed(chunk_at, what));
        }
        let size = u64::from(u32le(&ch, 4));
        match &ch[0..4] {
            b"fmt " => {
                if format.is_some() {
                    return Err(malformed(chunk_at, "second fmt chunk"));
                }
                if size > 1024 {
                    return Err(malformed(chunk_at, "fmt chunk larger than 1 kB"));
                }
                let mut b = vec![0u8; usize::try_from(size + (size & 1)).unwrap_or(0)];
                let got = read_full(r, &mut b).map_err(io_issue)?;
                if (got as u64) < size {
                    return Err(malformed(chunk_at, "fmt chunk truncated"));
                }
                b.truncate(usize::try_from(size).unwrap_or(0));
                format =
                    Some(parse_fmt(&b).map_err(|reason| Issue::new(file, at(chunk_at), reason))?);
            }
            b"data" => {
                let Some(f) = format else {
                    return Err(malformed(chunk_at, "data chunk before fmt chunk"));
                };
                return Ok((f, size));
            }
            _ => {
                let skip = size + (size & 1);
                let got =
                    io::copy(&mut r.by_ref().take(skip), &mut io::sink()).map_err(io_issue)?;
                if got < skip {
                    return Err(malformed(
                        chunk_at,
                        "chunk extends past the end of the file",
                    ));
                }
            }
        }
    }
}

/// Split interleaved frames into per-channel WAV values (PCM scaled to
/// [-1, 1)); one monomorphised loop per encoding and channel.
fn deinterleave(sf: SampleFormat, raw: &[u8], bufs: &mut [Vec<f32>]) {
    match sf {
        SampleFormat::Float32 => split::<4>(raw, bufs, f32::from_le_bytes),
        SampleFormat::Pcm16 => split::<2>(raw, bufs, |b| {
            f32::from(i16::from_le_bytes(b)) * (1.0 / 32_768.0)
        }),
        SampleFormat::Pcm24 => split::<3>(raw, bufs, |b| {
            // Sign-extend by placing the 3 bytes in the top of an i32.
            let v = i32::from_le_bytes([0, b[0], b[1], b[2]]) >> 8;
            #[allow(clippy::cast_precision_loss)]
            let f = v as f32 * (1.0 / 8_388_608.0);
            f
        }),
        SampleFormat::Pcm32 => split::<4>(raw, bufs, |b| {
            // f64 keeps all 32 bits before rounding to f32.
            #[allow(clippy::cast_possible_truncation)]
            let f = (f64::from(i32::from_le_bytes(b)) * (1.0 / 2_147_483_648.0)) as f32;
            f
        }),
    }
}

fn split<const B: usize>(raw: &[u8], bufs: &mut [Vec<f32>], decode: impl Fn([u8; B]) -> f32) {
    let frame = bufs.len() * B;
    for (c, buf) in bufs.iter_mut().enumerate() {
        buf.clear();
        buf.extend(raw.chunks_exact(frame).map(|fr| {
            let mut b = [0u8; B];
            b.copy_from_slice(&fr[c * B..(c + 1) * B]);
            decode(b)
        }));
    }
}

/// Stream one WAV segment: header (checked by `check`), data decoded to m/s² (`sample × scale[ch]`)
/// and handed to `sink(channel, samples)` block by block, non-finite samples
/// counted per channel. After the first finding the sink is no longer called.
pub(crate) fn read_segment<R: Read>(
    file: &str,
    reader: R,
    hash: bool,
    scales: Option<&[f32]>,
    check: &dyn Fn(&WavFormat) -> Vec<Issue>,
    sink: &mut dyn FnMut(usize, &[f32]) -> SinkResult,
) -> Result<(SegmentSummary, Vec<Issue>), SegmentError> {
    let mut r = HashingReader::new(reader, hash);
    let (format, declared) =
        read_header(file, &mut r).map_err(|i| SegmentError::Issues(vec![i]))?;
    // Findings against trip.json / the first segment; decoding still runs to
    // find truncation and non-finite samples.
    let mut issues = check(&format);
    let nch = usize::from(format.channels);
    let bps = format.sample_format.bytes();
    let align = (nch * bps) as u64;
    if declared % align != 0 {
        issues.push(Issue::new(
            file,
            Location::Offset {
                offset: r.pos() - 8,
            },
            Reason::WavMalformed {
                detail: format!(
                    "data chunk of {declared} bytes is not a whole number of {align}-byte frames"
                ),
            },
        ));
    }
    // Without usable scales (trip.json invalid or channel count differs) the
    // segment is still validated, but nothing is fed to the sink.
    let feed = scales.is_some_and(|s| s.len() == nch) && issues.is_empty();
    let scales: Vec<f32> = (0..nch)
        .map(|c| scales.and_then(|s| s.get(c)).copied().unwrap_or(1.0))
        .collect();
    let mut bufs: Vec<Vec<f32>> = vec![Vec::with_capacity(BLOCK_FRAMES); nch];
    let mut raw = vec![0u8; BLOCK_FRAMES * nch * bps];
    let mut nonfinite: Vec<(u64, u64)> = vec![(0, 0); nch]; // (first frame, count)
    let mut remaining = declared;
    let mut frame0 = 0u64;
    let mut sink_ok = feed;
    while remaining > 0 {
        let want = usize::try_from(remaining.min(raw.len() as u64)).unwrap_or(raw.len());
        let got = read_full(&mut r, &mut raw[..want]).map_err(|e| {
            SegmentError::Issues(vec![Issue::new(
                file,
                Location::File,
                Reason::Unreadable {
                    detail: e.to_string(),
                },
            )])
        })?;
        let whole = got / (nch * bps);
        deinterleave(format.sample_format, &raw[..whole * nch * bps], &mut bufs);
        for (c, b) in bufs.iter_mut().enumerate() {
            let k = scales[c];
            for v in b.iter_mut() {
                *v *= k;
            }
            // Checked in m/s², after scaling: a finite WAV value times a finite scale
            // can still overflow f32.
            let bad = b.iter().filter(|v| !v.is_finite()).count() as u64;
            if bad > 0 {
                let nf = &mut nonfinite[c];
                if nf.1 == 0 {
                    let p = b.iter().position(|v| !v.is_finite()).unwrap_or(0);
                    nf.0 = frame0 + p as u64;
                }
                nf.1 += bad;
            }
        }
        if sink_ok && nonfinite.iter().all(|n| n.1 == 0) {
            for (c, b) in bufs.iter().enumerate() {
                sink(c, b).map_err(SegmentError::Sink)?;
            }
        } else {
            sink_ok = false;
        }
        frame0 += whole as u64;
        remaining -= got as u64;
        if got < want {
            issues.push(Issue::new(
                file,
                Location::File,
                Reason::WavTruncated {
                    declared,
                    actual: declared - remaining,
                },
            ));
            break;
        }
    }
    for (c, (first, count)) in nonfinite.into_iter().enumerate() {
        if count > 0 {
            issues.push(Issue::new(
                file,
                Location::Sample {
                    frame: first,
                    channel: c,
                },
                Reason::NonFiniteSample { count },
            ));
        }
    }
    let sha256 = r.finish().map_err(|e| {
        SegmentError::Issues(vec![Issue::new(
            file,
            Location::File,
            Reason::Unreadable {
                detail: e.to_string(),
            },
        )])
    })?;
    Ok((
        SegmentSummary {
            format,
            n_frames: frame0,
            sha256,
        },
        issues,
    ))
}

/// Read just the header of a WAV (format and frame count from the declared
/// data length), e.g. to plan storage before streaming.
pub fn read_wav_format(file: &str, reader: impl Read) -> Result<(WavFormat, u64), Issue> {
    // The header only: nothing to hash.
    let mut r = HashingReader::new(reader, false);
    let (f, declared) = read_header(file, &mut r)?;
    Ok((
        f,
        declared / (u64::from(f.channels) * f.sample_format.bytes() as u64),
    ))
}
