//! Fuzzing of the WAV header and segment reader, and bundles with an edited WAV (see `fuzz.rs` for the properties).

use super::*;

/// Starts of a WAV for arbitrary bytes to follow.
const WAV_PREFIXES: [&[u8]; 4] = [
    b"",
    b"RIFF\x00\x00\x00\x00WAVE",
    b"RIFF\xff\xff\xff\xffWAVEfmt ",
    b"RIFF\x00\x00\x00\x00WAVEdata",
];

/// A header field of the fixture WAV set to a word of [`WORDS`].
#[derive(Debug, Clone, Copy)]
struct WavField {
    at: usize,
    width: usize,
    value: u64,
}

impl WavField {
    /// Writes the field into `b`, a WAV from `wav_bytes` (`extensible`: its fmt chunk
    /// is 24 bytes longer, moving the later fields).
    fn write(self, b: &mut [u8], extensible: bool) {
        let at = if extensible && self.at >= 36 {
            self.at + 24
        } else {
            self.at
        };
        b[at..at + self.width].copy_from_slice(&self.value.to_le_bytes()[..self.width]);
    }
}

fn wav_field() -> impl Strategy<Value = WavField> {
    (select(WAV_FIELDS.to_vec()), select(WORDS.to_vec()))
        .prop_map(|((at, width), value)| WavField { at, width, value })
}

/// `read_wav_format` of `b`: never a panic; a refusal is located; an accepted header
/// is within the limits and its frames fit the 32-bit claim.
fn wav_header_checked(b: &[u8]) -> Result<(), TestCaseError> {
    match bundle::read_wav_format("aba.wav", b) {
        Ok((f, frames)) => {
            prop_assert!(f.channels > 0 && usize::from(f.channels) <= bundle::MAX_CHANNELS);
            prop_assert!(f.sample_rate_hz > 0);
            let align = u64::from(f.channels) * f.sample_format.bytes() as u64;
            prop_assert!(frames.saturating_mul(align) <= u64::from(u32::MAX));
        }
        Err(i) => check_rejection(&[i], &Contents::from([("aba.wav".to_owned(), b.to_vec())]))?,
    }
    Ok(())
}

/// A WAV to generate: random samples, unknown chunks before the data, bytes after.
#[derive(Debug, Clone)]
struct GeneratedWav {
    format: SampleFormat,
    extensible: bool,
    channels: u16,
    frames: usize,
    rate: u32,
    /// Sample bits (repeated as needed).
    words: Vec<u32>,
    /// Unknown chunks' contents (odd lengths get their pad byte).
    junk: Vec<Vec<u8>>,
    trailing: Vec<u8>,
    scale: f64,
}

fn generated_wav() -> impl Strategy<Value = GeneratedWav> {
    (
        (sample_format(), any::<bool>(), 1u16..=12, 0usize..300),
        select(vec![1u32, 100, 500, 2000, 48_000]),
        vec(any::<u32>(), 0..3600),
        vec(vec(any::<u8>(), 0..9), 0..3),
        vec(any::<u8>(), 0..9),
        select(vec![1.0f64, 0.5, 100.0, 9.81, 1e-3]),
    )
        .prop_map(
            |((format, extensible, channels, frames), rate, words, junk, trailing, scale)| {
                GeneratedWav {
                    format,
                    extensible,
                    channels,
                    frames,
                    rate,
                    words,
                    junk,
                    trailing,
                    scale,
                }
            },
        )
}

impl GeneratedWav {
    /// The samples in WAV units, interleaved: PCM values exact at their width, floats
    /// from random bits (finite and below 1e30, so that × scale stays finite).
    #[allow(clippy::cast_possible_truncation, clippy::cast_possible_wrap)]
    fn data(&self) -> Vec<f64> {
        (0..self.frames * usize::from(self.channels))
            .map(|k| {
                let w = self.words.get(k).copied().unwrap_or(k as u32);
                match self.format {
                    SampleFormat::Float32 => {
                        let v = f32::from_bits(w);
                        if v.is_finite() && v.abs() < 1e30 {
                            f64::from(v)
                        } else {
                            0.5
                        }
                    }
                    SampleFormat::Pcm16 => f64::from(w as u16 as i16) / 32_768.0,
                    SampleFormat::Pcm24 => f64::from(((w << 8) as i32) >> 8) / 8_388_608.0,
                    SampleFormat::Pcm32 => f64::from(w as i32) / 2_147_483_648.0,
                }
            })
            .collect()
    }

    fn bytes(&self, data: &[f64]) -> Vec<u8> {
        let plain = wav_bytes(self.format, self.extensible, self.channels, self.rate, data);
        let mut b = plain[..12].to_vec();
        for (k, j) in self.junk.iter().enumerate() {
            b.extend_from_slice(format!("jnk{k}").as_bytes());
            b.extend_from_slice(&(j.len() as u32).to_le_bytes());
            b.extend_from_slice(j);
            if j.len() % 2 == 1 {
                b.push(0);
            }
        }
        b.extend_from_slice(&plain[12..]);
        b.extend_from_slice(&self.trailing);
        b
    }
}

/// Truth: the header gives the generated format and frames, and the bundle streams
/// exactly the generated samples × scale.
fn generated_wav_streams_its_samples(w: &GeneratedWav) -> Result<(), TestCaseError> {
    let data = w.data();
    let b = w.bytes(&data);
    let (fmt, frames) = bundle::read_wav_format("aba.wav", b.as_slice())
        .map_err(|i| TestCaseError::fail(format!("{i:?}")))?;
    prop_assert_eq!(
        (fmt.channels, fmt.sample_rate_hz, fmt.sample_format),
        (w.channels, w.rate, w.format)
    );
    prop_assert_eq!(frames as usize, w.frames);

    let ch = usize::from(w.channels);
    let mut m = MemorySource::new();
    m.insert("trip.json", trip_json(ch, w.rate, w.scale));
    let duration = w.frames as f64 / f64::from(w.rate);
    m.insert(
        "position.csv",
        format!(
            "t_s,line,km,speed_kmh\n0,5510,1.0,80\n{},5510,1.5,80\n",
            duration + 0.5
        ),
    );
    m.insert("aba.wav", b);
    let files = m.files.clone();
    let mut out: Vec<Vec<f32>> = vec![Vec::new(); ch];
    let r = bundle::validate_bundle(&mut m, |c, s| {
        out[c].extend_from_slice(s);
        Ok(())
    });
    let v = match r {
        Ok(v) => v,
        Err(BundleError::Invalid(e)) => {
            check_rejection(&e.errors, &files)?;
            return Err(TestCaseError::fail(format!(
                "valid bundle refused: {:#?}",
                e.errors
            )));
        }
        Err(e) => return Err(TestCaseError::fail(e.to_string())),
    };
    check_accepted(&v, &files)?;
    prop_assert_eq!(v.n_frames as usize, w.frames);
    for (c, got) in out.iter().enumerate() {
        prop_assert_eq!(got.len(), w.frames);
        for (f, g) in got.iter().enumerate() {
            let want = data[f * ch + c] * w.scale;
            // f32 rounding of the value and of the scale.
            let tol = 1e-6 * want.abs().max(w.scale * 1e-7) + 1e-37;
            prop_assert!(
                (f64::from(*g) - want).abs() <= tol,
                "channel {} frame {}: {} vs {}",
                c,
                f,
                g,
                want
            );
        }
    }
    Ok(())
}

/// Truth: one NaN or infinity at (frame, channel) of a float WAV is the only finding,
/// at exactly that sample (and the sink sees nothing non-finite: `validate_checked`).
fn planted_non_finite_sample_is_found(
    channels: u16,
    frames: usize,
    frame: usize,
    channel: usize,
    bad: f64,
) -> Result<(), TestCaseError> {
    let ch = usize::from(channels);
    let mut data = vec![0.125; frames * ch];
    data[frame * ch + channel] = bad;
    let mut m = MemorySource::new();
    m.insert("trip.json", trip_json(ch, 500, 1.0));
    m.insert(
        "position.csv",
        "t_s,line,km,speed_kmh\n0,5510,1.0,80\n2,5510,1.5,80\n",
    );
    m.insert(
        "aba.wav",
        wav_bytes(SampleFormat::Float32, false, channels, 500, &data),
    );
    let files = m.files.clone();
    let issues = validate_checked(&mut m, &files)?
        .err()
        .ok_or_else(|| TestCaseError::fail("a non-finite sample was accepted"))?;
    prop_assert_eq!(issues.len(), 1, "{:#?}", issues);
    prop_assert_eq!(
        &issues[0].at,
        &Location::Sample {
            frame: frame as u64,
            channel
        }
    );
    prop_assert_eq!(&issues[0].reason, &Reason::NonFiniteSample { count: 1 });
    Ok(())
}

/// A bundle with one of its WAVs edited: a located refusal or a consistent acceptance.
fn bundle_with_an_edited_wav(
    s: &FixtureSpec,
    segment: &Index,
    field: Option<WavField>,
    edits: &[Edit],
) -> Result<(), TestCaseError> {
    let mut m = s.build();
    let names: Vec<String> = m
        .files
        .keys()
        .filter(|n| n.ends_with(".wav"))
        .cloned()
        .collect();
    let name = names[pos(segment, names.len())].clone();
    let mut b = m.files[&name].clone();
    if let Some(f) = field {
        f.write(&mut b, s.extensible);
    }
    m.insert(name, apply(b, edits));
    let files = m.files.clone();
    if let Ok(v) = validate_checked(&mut m, &files)? {
        check_accepted(&v, &files)?;
    }
    Ok(())
}

proptest! {
    #![proptest_config(config(2048))]

    /// Arbitrary bytes, also behind a RIFF/WAVE (and fmt or data) prefix.
    #[test]
    fn wav_header_of_arbitrary_bytes(prefix in 0usize..4, tail in vec(any::<u8>(), 0..200)) {
        wav_header_checked(&[WAV_PREFIXES[prefix], &tail].concat())?;
    }

    /// Valid headers with a field set to an extreme, then byte edits.
    #[test]
    fn wav_header_of_edited_files(
        format in sample_format(), ext in any::<bool>(), channels in 1u16..=8,
        field in wav_field(), edits in vec(edit(), 0..3),
    ) {
        let mut b = wav_bytes(format, ext, channels, 500, &vec![0.25; usize::from(channels) * 10]);
        field.write(&mut b, ext);
        wav_header_checked(&apply(b, &edits))?;
    }

    #[test]
    fn generated_wavs_stream_their_samples(w in generated_wav()) {
        generated_wav_streams_its_samples(&w)?;
    }

    #[test]
    fn a_planted_non_finite_sample_is_found_where_it_is(
        channels in 1u16..=6, frames in 1usize..400,
        frame in any::<Index>(), channel in any::<Index>(),
        bad in select(vec![f64::NAN, f64::INFINITY, f64::NEG_INFINITY]),
    ) {
        let (f, c) = (pos(&frame, frames), pos(&channel, usize::from(channels)));
        planted_non_finite_sample_is_found(channels, frames, f, c, bad)?;
    }

    #[test]
    fn bundles_with_an_edited_wav(
        s in spec(), segment in any::<Index>(), field in proptest::option::of(wav_field()),
        edits in vec(edit(), 0..4),
    ) {
        bundle_with_an_edited_wav(&s, &segment, field, &edits)?;
    }
}

/// trip.json for `n` channels at `rate` Hz, every scale `scale`.
pub(super) fn trip_json(n: usize, rate: u32, scale: f64) -> String {
    let channels: Vec<Value> = (0..n)
        .map(|i| {
            let side = if i % 2 == 0 { "left" } else { "right" };
            json!({"name": format!("c{i}"), "axle": 1 + i / 2, "side": side,
                   "axis": "vertical", "offset_m": 1.25, "unit": "m/s^2", "scale": scale})
        })
        .collect();
    json!({"format": "smw-trip/1", "vehicle": "SMW", "recorded_at": "2026-03-14T09:12:00Z",
           "sample_rate_hz": rate, "orientation": "forward", "channels": channels})
    .to_string()
}
