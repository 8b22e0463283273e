//! In-memory generator of small, valid `smw-trip/1` bundles, plus the
//! encoders (WAV, ustar) needed to corrupt them on purpose. Used by this
//! crate's tests and available to the server's and worker's tests.

use std::f64::consts::PI;

use crate::source::MemorySource;
use crate::trip::Orientation;
use crate::wav::SampleFormat;

/// The SMW's six channels as in the spec example: (name, axle, side, axis, offset_m).
pub const SMW_CHANNELS: [(&str, u32, &str, &str, f64); 6] = [
    ("ab1l_v", 1, "left", "vertical", 1.25),
    ("ab1r_v", 1, "right", "vertical", 1.25),
    ("ab2l_v", 2, "left", "vertical", -1.25),
    ("ab2r_v", 2, "right", "vertical", -1.25),
    ("ab1l_h", 1, "left", "lateral", 1.25),
    ("ab2r_h", 2, "right", "lateral", -1.25),
];

/// The fields of an SMW `trip.json` with the first `n_channels` of [`SMW_CHANNELS`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SmwTrip<'a> {
    /// Channels (first `n` of [`SMW_CHANNELS`]), 1..=6.
    pub n_channels: usize,
    /// `scale` of every channel, m/s² per WAV unit.
    pub scale: f64,
    /// Sample rate, Hz.
    pub sample_rate_hz: u32,
    /// `recorded_at` (RFC 3339).
    pub recorded_at: &'a str,
    /// Vehicle orientation.
    pub orientation: Orientation,
    /// Free text.
    pub notes: &'a str,
}

/// `trip.json` text of an SMW recording (used by the fixtures and the synthetic
/// campaigns, so both write the layout of the spec's example).
pub fn smw_trip_json(t: &SmwTrip<'_>) -> String {
    let channels: Vec<serde_json::Value> = SMW_CHANNELS[..t.n_channels.min(SMW_CHANNELS.len())]
        .iter()
        .map(|(name, axle, side, axis, offset)| {
            serde_json::json!({"name": name, "axle": axle, "side": side, "axis": axis,
                "offset_m": offset, "unit": "m/s^2", "scale": t.scale})
        })
        .collect();
    let orientation = match t.orientation {
        Orientation::Forward => "forward",
        Orientation::Reverse => "reverse",
    };
    serde_json::to_string_pretty(&serde_json::json!({
        "format": crate::FORMAT,
        "vehicle": "SMW",
        "recorded_at": t.recorded_at,
        "sample_rate_hz": t.sample_rate_hz,
        "orientation": orientation,
        "channels": channels,
        "notes": t.notes,
    }))
    .unwrap_or_default()
}

/// What to generate. `Default` is a 3 s, 4-channel, 2 kHz float bundle at
/// 80 km/h with km increasing and 10 Hz fixes.
#[derive(Debug, Clone, PartialEq)]
pub struct FixtureSpec {
    /// WAV and trip.json sample rate, Hz.
    pub sample_rate_hz: u32,
    /// Recording length, s.
    pub duration_s: f64,
    /// Channels (first `n` of [`SMW_CHANNELS`]), 1..=6.
    pub channels: usize,
    /// WAV sample encoding.
    pub sample_format: SampleFormat,
    /// Write the fmt chunk as WAVE_FORMAT_EXTENSIBLE.
    pub extensible: bool,
    /// 1 → `aba.wav`; more → `aba-001.wav`, … of near-equal length.
    pub segments: usize,
    /// Constant speed, km/h.
    pub speed_kmh: f64,
    /// km of the reference point at t = 0.
    pub km0: f64,
    /// +1: km increases with travel; −1: decreases.
    pub km_sign: f64,
    /// Fix rate, Hz.
    pub fix_rate_hz: f64,
    /// Vehicle orientation.
    pub orientation: Orientation,
    /// Add a `defects.csv`.
    pub with_defects: bool,
}

impl Default for FixtureSpec {
    fn default() -> Self {
        Self {
            sample_rate_hz: 2000,
            duration_s: 3.0,
            channels: 4,
            sample_format: SampleFormat::Float32,
            extensible: false,
            segments: 1,
            speed_kmh: 80.0,
            km0: 12.345,
            km_sign: 1.0,
            fix_rate_hz: 10.0,
            orientation: Orientation::Forward,
            with_defects: true,
        }
    }
}

impl FixtureSpec {
    /// trip.json `scale`: 1 for float, 100 m/s² per full scale for PCM.
    pub fn scale(&self) -> f64 {
        if self.sample_format == SampleFormat::Float32 {
            1.0
        } else {
            100.0
        }
    }

    /// Total frames.
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    pub fn n_frames(&self) -> usize {
        (self.duration_s * f64::from(self.sample_rate_hz)).round() as usize
    }

    /// The WAV value (before `scale`) of `channel` at `frame`: a sine of
    /// amplitude 0.5 at `50 + 10·channel` Hz, so channels are distinguishable.
    #[allow(clippy::cast_precision_loss)]
    pub fn wav_value(&self, channel: usize, frame: usize) -> f64 {
        let t = frame as f64 / f64::from(self.sample_rate_hz);
        0.5 * (2.0 * PI * (50.0 + 10.0 * channel as f64) * t).sin()
    }

    /// trip.json text.
    pub fn trip_json(&self) -> String {
        smw_trip_json(&SmwTrip {
            n_channels: self.channels,
            scale: self.scale(),
            sample_rate_hz: self.sample_rate_hz,
            recorded_at: "2026-03-14T09:12:00Z",
            orientation: self.orientation,
            notes: "fixture",
        })
    }

    /// position.csv text: fixes from t = 0 to the end of the recording.
    #[allow(
        clippy::cast_possible_truncation,
        clippy::cast_sign_loss,
        clippy::cast_precision_loss
    )]
    pub fn position_csv(&self) -> String {
        let mut s = String::from("t_s,line,km,speed_kmh,track,lat,lon\n");
        let n = (self.duration_s * self.fix_rate_hz).ceil() as usize;
        for i in 0..=n {
            let t = i as f64 / self.fix_rate_hz;
            let km = self.km0 + self.km_sign * self.speed_kmh / 3600.0 * t;
            s.push_str(&format!(
                "{t:.3},5510,{km:.6},{:.1},1,48.1612,11.5263\n",
                self.speed_kmh
            ));
        }
        s
    }

    /// defects.csv text (three rows, as in the spec).
    pub fn defects_csv(&self) -> String {
        "id,line,km,rail,kind,severity,depth_mm,length_mm,width_mm\n\
         A,5510,12.3600,right,squat,severe,1.1,48,40\n\
         B,5510,12.3700,left,squat,light,0.3,22,18\n\
         J1,5510,12.3800,left,insulated_joint,,,,\n"
            .to_owned()
    }

    /// WAV segments: (file name, bytes).
    pub fn wav_files(&self) -> Vec<(String, Vec<u8>)> {
        let n = self.n_frames();
        let k = self.segments.max(1);
        (0..k)
            .map(|s| {
                let (a, b) = (n * s / k, n * (s + 1) / k);
                let data: Vec<f64> = (a..b)
                    .flat_map(|f| (0..self.channels).map(move |c| (c, f)))
                    .map(|(c, f)| self.wav_value(c, f))
                    .collect();
                let name = if k == 1 {
                    "aba.wav".to_owned()
                } else {
                    format!("aba-{:03}.wav", s + 1)
                };
                #[allow(clippy::cast_possible_truncation)]
                let bytes = wav_bytes(
                    self.sample_format,
                    self.extensible,
                    self.channels as u16,
                    self.sample_rate_hz,
                    &data,
                );
                (name, bytes)
            })
            .collect()
    }

    /// The whole bundle.
    pub fn build(&self) -> MemorySource {
        let mut m = MemorySource::new();
        m.insert("trip.json", self.trip_json());
        m.insert("position.csv", self.position_csv());
        if self.with_defects {
            m.insert("defects.csv", self.defects_csv());
        }
        for (name, bytes) in self.wav_files() {
            m.insert(name, bytes);
        }
        m
    }
}

/// A RIFF/WAVE file of interleaved `data` (WAV units: PCM full scale = 1).
#[allow(clippy::cast_possible_truncation)]
pub fn wav_bytes(
    format: SampleFormat,
    extensible: bool,
    channels: u16,
    rate: u32,
    data: &[f64],
) -> Vec<u8> {
    let n_frames = data.len() / usize::from(channels.max(1));
    let mut out = Vec::with_capacity(data.len() * format.bytes() + 80);
    let c = usize::from(channels);
    write_wav(
        &mut out,
        format,
        extensible,
        channels,
        rate,
        n_frames,
        |f, ch| data[f * c + ch],
    )
    .unwrap_or_default();
    out
}

/// Streams a RIFF/WAVE file of `n_frames` frames to `w`; `sample(frame, channel)` gives
/// each value in WAV units (PCM full scale = 1; PCM values are rounded and clipped).
#[allow(clippy::cast_possible_truncation)]
pub fn write_wav<W: std::io::Write>(
    w: &mut W,
    format: SampleFormat,
    extensible: bool,
    channels: u16,
    rate: u32,
    n_frames: usize,
    mut sample: impl FnMut(usize, usize) -> f64,
) -> std::io::Result<()> {
    let bps = format.bytes() as u16;
    let align = channels * bps;
    let (code, bits) = match format {
        SampleFormat::Float32 => (3u16, 32u16),
        other => (1, 8 * other.bytes() as u16),
    };
    let mut fmt = Vec::new();
    fmt.extend_from_slice(&(if extensible { 0xFFFEu16 } else { code }).to_le_bytes());
    fmt.extend_from_slice(&channels.to_le_bytes());
    fmt.extend_from_slice(&rate.to_le_bytes());
    fmt.extend_from_slice(&(rate * u32::from(align)).to_le_bytes());
    fmt.extend_from_slice(&align.to_le_bytes());
    fmt.extend_from_slice(&bits.to_le_bytes());
    if extensible {
        fmt.extend_from_slice(&22u16.to_le_bytes());
        fmt.extend_from_slice(&bits.to_le_bytes());
        fmt.extend_from_slice(&0u32.to_le_bytes());
        fmt.extend_from_slice(&code.to_le_bytes());
        fmt.extend_from_slice(&[0, 0, 0, 0, 0x10, 0, 0x80, 0, 0, 0xAA, 0, 0x38, 0x9B, 0x71]);
    }
    let body_len = n_frames as u64 * u64::from(align);
    let body_len = u32::try_from(body_len).map_err(|_| {
        std::io::Error::new(std::io::ErrorKind::InvalidInput, "WAV data beyond 4 GiB")
    })?;
    let mut head = Vec::with_capacity(80);
    head.extend_from_slice(b"RIFF");
    head.extend_from_slice(&((4 + 8 + fmt.len() + 8 + 4 + 8) as u32 + body_len).to_le_bytes());
    head.extend_from_slice(b"WAVE");
    head.extend_from_slice(b"fmt ");
    head.extend_from_slice(&(fmt.len() as u32).to_le_bytes());
    head.extend_from_slice(&fmt);
    // An unknown chunk before the data, which readers must skip.
    head.extend_from_slice(b"LIST");
    head.extend_from_slice(&4u32.to_le_bytes());
    head.extend_from_slice(b"INFO");
    head.extend_from_slice(b"data");
    head.extend_from_slice(&body_len.to_le_bytes());
    w.write_all(&head)?;
    let mut body = Vec::with_capacity(64 * 1024);
    for f in 0..n_frames {
        for ch in 0..usize::from(channels) {
            let v = sample(f, ch);
            match format {
                SampleFormat::Float32 => body.extend_from_slice(&(v as f32).to_le_bytes()),
                SampleFormat::Pcm16 => body.extend_from_slice(
                    &((v * 32_768.0).round().clamp(-32_768.0, 32_767.0) as i16).to_le_bytes(),
                ),
                SampleFormat::Pcm24 => {
                    let q = (v * 8_388_608.0).round().clamp(-8_388_608.0, 8_388_607.0) as i32;
                    body.extend_from_slice(&q.to_le_bytes()[..3]);
                }
                SampleFormat::Pcm32 => body.extend_from_slice(
                    &((v * 2_147_483_648.0)
                        .round()
                        .clamp(-2_147_483_648.0, 2_147_483_647.0) as i32)
                        .to_le_bytes(),
                ),
            }
        }
        if body.len() >= 60 * 1024 {
            w.write_all(&body)?;
            body.clear();
        }
    }
    w.write_all(&body)
}

/// A tar entry for [`ustar`]: path, type flag (`b'0'` file, `b'5'` dir,
/// `b'1'` hard link, `b'2'` symlink), content.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TarEntry {
    /// Path as stored (up to 100 bytes).
    pub path: String,
    /// ustar type flag.
    pub kind: u8,
    /// File content (empty for non-files).
    pub data: Vec<u8>,
}

impl TarEntry {
    /// A regular file.
    pub fn file(path: &str, data: impl Into<Vec<u8>>) -> Self {
        Self {
            path: path.to_owned(),
            kind: b'0',
            data: data.into(),
        }
    }
}

/// A ustar archive written byte by byte (so that unsafe paths and links can
/// be produced for tests; real writers refuse them).
pub fn ustar(entries: &[TarEntry]) -> Vec<u8> {
    let mut out = Vec::new();
    for e in entries {
        let mut h = [0u8; 512];
        let p = e.path.as_bytes();
        h[..p.len().min(100)].copy_from_slice(&p[..p.len().min(100)]);
        h[100..108].copy_from_slice(b"0000644\0");
        h[108..116].copy_from_slice(b"0000000\0");
        h[116..124].copy_from_slice(b"0000000\0");
        h[124..136].copy_from_slice(format!("{:011o}\0", e.data.len()).as_bytes());
        h[136..148].copy_from_slice(b"00000000000\0");
        h[156] = e.kind;
        if matches!(e.kind, b'1' | b'2') {
            h[157..157 + 9].copy_from_slice(b"trip.json");
        }
        h[257..263].copy_from_slice(b"ustar\0");
        h[263..265].copy_from_slice(b"00");
        h[148..156].copy_from_slice(b"        ");
        let sum: u32 = h.iter().map(|&b| u32::from(b)).sum();
        h[148..156].copy_from_slice(format!("{sum:06o}\0 ").as_bytes());
        out.extend_from_slice(&h);
        out.extend_from_slice(&e.data);
        out.resize(out.len().div_ceil(512) * 512, 0);
    }
    out.resize(out.len() + 1024, 0);
    out
}

/// A tar of `source` under `folder/` (with the folder's directory entry).
pub fn tar_of(source: &MemorySource, folder: &str) -> Vec<u8> {
    let mut entries = vec![TarEntry {
        path: format!("{folder}/"),
        kind: b'5',
        data: Vec::new(),
    }];
    entries.extend(
        source
            .files
            .iter()
            .map(|(n, d)| TarEntry::file(&format!("{folder}/{n}"), d.clone())),
    );
    ustar(&entries)
}
