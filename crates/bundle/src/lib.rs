//! `bundle`: the `smw-trip/1` trip bundle contract (`shared/spec/trip-bundle.md`),
//! pure — readers in, values out, no file system, no async.
//!
//! Entry point: [`validate_bundle`] takes a [`BundleSource`] (a folder the
//! shell lists and opens, a [`TarSource`], a [`MemorySource`]) and a sink for
//! the decoded channels. In one pass over each file it validates every rule of
//! the spec, hashes the content and streams the WAV samples, converted to
//! m/s², to the sink — nothing is held whole, so multi-GB bundles run in
//! bounded memory. The result is either a [`ValidatedBundle`] or
//! [`BundleError::Invalid`] with *every* error found ([`BundleErrors`], each
//! naming file, row/field/frame and reason; serialisable for problem+json).
//!
//! The sink sees the data before validation has finished (positions are
//! checked after the WAVs, and a NaN may sit in the last block), so the caller
//! writes to provisional storage and keeps it only on `Ok`. After the first
//! error in a WAV the sink is no longer called.
//!
//! # Content digest
//!
//! `digest = SHA-256( for each bundle file in name order: name ‖ 0x00 ‖ SHA-256(content) )`
//! over the files of the format (`trip.json`, the WAV segments,
//! `position.csv`, `defects.csv` if present), names relative to the bundle
//! folder. The folder's own name and any ignored extra files do not enter it,
//! so a folder and a tar of the same bundle have the same digest, and the
//! per-file hashes can be computed while streaming in any order.
//!
//! Other parts: [`trajectory`] (smoothing and position mapping for the
//! detector) and [`store`] (the recording-store byte layout).

// Issues are built on cold error paths only; boxing them would buy nothing.
#![allow(clippy::result_large_err)]
// MSRV 1.85 has no let chains, which the collapsed forms would need.
#![allow(clippy::collapsible_if)]

mod defects;
pub mod fixture;
mod issue;
pub mod layout;
mod position;
mod source;
pub mod store;
mod text;
pub mod trajectory;
mod trip;
mod wav;

use std::cell::Cell;
use std::io::{self, Read};
use std::rc::Rc;

use serde::Serialize;
use sha2::{Digest, Sha256};

pub use defects::{DEFECTS_FILE, Defect, DefectKind, Rail, Severity, parse_defects};
pub use issue::{BundleErrors, Issue, Location, Reason, Warning, WarningKind};
pub use position::{
    CHAINAGE_BREAK_M, COVERAGE_TOLERANCE_S, Fix, ODOMETER_MIN_DURATION_S, ODOMETER_TOLERANCE,
    ODOMETER_WINDOW_S, POSITION_FILE, SLOW_SPEED_M_S, check_coverage, continuous_runs,
    is_discontinuity, parse_positions,
};
pub use source::{
    BundleSource, MAX_TAR_HEADER_BYTES, MemorySource, SourceFault, TAR_FILE, TarSource,
    source_fault,
};
pub use trip::{Axis, Channel, FORMAT, Orientation, Side, TRIP_FILE, TripJson, parse_trip};
pub use wav::{SampleFormat, WavFormat, read_wav_format};

/// Largest `trip.json`: a few channels' descriptions need a few kB.
pub const MAX_TRIP_JSON_BYTES: u64 = 1 << 20;
/// Largest `position.csv`: about a million fixes, 10 Hz for over a day.
pub const MAX_POSITION_CSV_BYTES: u64 = 64 << 20;
/// Largest `defects.csv`: about 200 000 known defects.
pub const MAX_DEFECTS_CSV_BYTES: u64 = 16 << 20;
/// Largest WAV segment: RIFF's 32-bit size field plus its 8-byte header.
pub const MAX_WAV_SEGMENT_BYTES: u64 = u32::MAX as u64 + 8;
/// Most channels a bundle may have (trip.json and every WAV segment): the SMW records
/// a handful; each channel costs the ingest a writer and a thread.
pub const MAX_CHANNELS: usize = 64;

/// The largest size of the text file `name` (trip.json, position.csv, defects.csv),
/// bytes; `None` for other files.
pub fn max_text_file_bytes(name: &str) -> Option<u64> {
    match name {
        TRIP_FILE => Some(MAX_TRIP_JSON_BYTES),
        POSITION_FILE => Some(MAX_POSITION_CSV_BYTES),
        DEFECTS_FILE => Some(MAX_DEFECTS_CSV_BYTES),
        _ => None,
    }
}

/// Why [`validate_bundle`] failed.
#[derive(Debug, thiserror::Error)]
pub enum BundleError {
    /// The bundle breaks the contract; every finding is listed.
    #[error(transparent)]
    Invalid(BundleErrors),
    /// The caller's sink failed; validation was aborted.
    #[error("sample sink failed: {0}")]
    Sink(io::Error),
    /// The source could not deliver a file's bytes for a reason outside the bundle
    /// (a [`SourceFault`]: the store or database behind it failed); validation was
    /// aborted and says nothing about the bundle. Try again later.
    #[error("{file}: the source failed: {detail}")]
    Unavailable {
        /// The file being read.
        file: String,
        /// The source's error.
        detail: String,
    },
}

/// One WAV segment of a validated bundle.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SegmentInfo {
    /// File name.
    pub file: String,
    /// Frames (samples per channel) in the segment.
    pub n_frames: u64,
    /// Index of the segment's first frame in the whole recording.
    pub first_frame: u64,
}

/// A bundle that passed every rule.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ValidatedBundle {
    /// Metadata and channel layout.
    pub trip: TripJson,
    /// Format shared by all segments.
    pub wav_format: WavFormat,
    /// Segments in recording order.
    pub segments: Vec<SegmentInfo>,
    /// Frames in the whole recording.
    pub n_frames: u64,
    /// Recording duration, s (`n_frames / sample_rate_hz`).
    pub duration_s: f64,
    /// Position fixes.
    pub fixes: Vec<Fix>,
    /// Ground truth, if `defects.csv` is present.
    pub defects: Option<Vec<Defect>>,
    /// Findings stored with the trip.
    pub warnings: Vec<Warning>,
    /// Per-file SHA-256, hex, in name order.
    pub file_sha256: Vec<(String, String)>,
    /// Content digest (see crate docs), hex.
    pub digest: String,
}

/// The source as validation reads it: every error of the source is looked at, and a
/// [`SourceFault`] among them is kept, so that validation stops with
/// [`BundleError::Unavailable`] instead of finding the file unreadable.
struct Watched<'s, S: ?Sized> {
    src: &'s mut S,
    fault: Rc<Cell<Option<BundleError>>>,
}

/// A reader of a [`Watched`] source.
struct WatchedRead<'r> {
    inner: Box<dyn Read + 'r>,
    name: String,
    fault: Rc<Cell<Option<BundleError>>>,
}

/// Keeps the first fault among the errors that pass.
fn note_fault(fault: &Cell<Option<BundleError>>, name: &str, e: io::Error) -> io::Error {
    if let Some(f) = source_fault(&e) {
        let first = fault.take().unwrap_or(BundleError::Unavailable {
            file: name.to_owned(),
            detail: f.to_string(),
        });
        fault.set(Some(first));
    }
    e
}

impl Read for WatchedRead<'_> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        self.inner
            .read(buf)
            .map_err(|e| note_fault(&self.fault, &self.name, e))
    }
}

impl<S: BundleSource + ?Sized> Watched<'_, S> {
    /// `Err` once a read of the source failed with a fault.
    fn check(&self) -> Result<(), BundleError> {
        match self.fault.take() {
            Some(f) => Err(f),
            None => Ok(()),
        }
    }
}

impl<S: BundleSource + ?Sized> BundleSource for Watched<'_, S> {
    fn list(&self) -> Vec<String> {
        self.src.list()
    }
    fn open(&mut self, name: &str) -> io::Result<Box<dyn Read + '_>> {
        let fault = self.fault.clone();
        match self.src.open(name) {
            Ok(inner) => Ok(Box::new(WatchedRead {
                inner,
                name: name.to_owned(),
                fault,
            })),
            Err(e) => Err(note_fault(&fault, name, e)),
        }
    }
    fn vouches_sha256(&self, name: &str) -> bool {
        self.src.vouches_sha256(name)
    }
    fn verified_sha256(&self, name: &str) -> io::Result<Option<[u8; 32]>> {
        self.src
            .verified_sha256(name)
            .map_err(|e| note_fault(&self.fault, name, e))
    }
}

/// Segment files named per the spec, in recording order, or naming issues.
fn segment_names(names: &[String]) -> Result<Vec<String>, Vec<Issue>> {
    let single = names.iter().any(|n| n == "aba.wav");
    let mut numbered: Vec<(u32, &String)> = Vec::new();
    let mut issues = Vec::new();
    for n in names
        .iter()
        .filter(|n| n.starts_with("aba-") && n.ends_with(".wav"))
    {
        let digits = &n[4..n.len() - 4];
        match digits.parse::<u32>() {
            Ok(k) if digits.len() == 3 && digits.bytes().all(|b| b.is_ascii_digit()) && k > 0 => {
                numbered.push((k, n))
            }
            _ => issues.push(Issue::new(
                n.as_str(),
                Location::File,
                Reason::SegmentNaming {
                    detail:
                        "segments are named aba-001.wav, aba-002.wav, … (three digits from 001)"
                            .to_owned(),
                },
            )),
        }
    }
    numbered.sort();
    if single && !numbered.is_empty() {
        issues.push(Issue::new(
            "aba.wav",
            Location::File,
            Reason::SegmentNaming {
                detail: "aba.wav cannot be combined with numbered segments".to_owned(),
            },
        ));
    }
    for (i, (k, n)) in numbered.iter().enumerate() {
        let expected = u32::try_from(i + 1).unwrap_or(u32::MAX);
        if *k != expected {
            issues.push(Issue::new(
                n.as_str(),
                Location::File,
                Reason::SegmentNaming {
                    detail: format!(
                        "segment {k:03} follows {} segment(s): aba-{expected:03}.wav is missing",
                        i
                    ),
                },
            ));
            break;
        }
    }
    if !issues.is_empty() {
        return Err(issues);
    }
    if single {
        Ok(vec!["aba.wav".to_owned()])
    } else if numbered.is_empty() {
        Err(vec![Issue::new(
            "aba.wav",
            Location::File,
            Reason::MissingFile,
        )])
    } else {
        Ok(numbered.into_iter().map(|(_, n)| n.clone()).collect())
    }
}

/// Read a text file whole (bounded by [`max_text_file_bytes`]) and hash it.
fn read_text<S: BundleSource + ?Sized>(
    src: &mut S,
    name: &str,
) -> Result<(Vec<u8>, [u8; 32]), Issue> {
    let unreadable = |e: io::Error| {
        Issue::new(
            name,
            Location::File,
            Reason::Unreadable {
                detail: e.to_string(),
            },
        )
    };
    let vouched = src.vouches_sha256(name);
    let limit = max_text_file_bytes(name).unwrap_or(MAX_TRIP_JSON_BYTES);
    let mut buf = Vec::new();
    {
        let mut r = src.open(name).map_err(unreadable)?;
        (&mut r)
            .take(limit + 1)
            .read_to_end(&mut buf)
            .map_err(unreadable)?;
    }
    if buf.len() as u64 > limit {
        return Err(Issue::new(
            name,
            Location::File,
            Reason::Invalid {
                found: "more bytes".to_owned(),
                expected: format!("at most {limit} bytes"),
            },
        ));
    }
    let h = if vouched {
        src.verified_sha256(name)
            .map_err(unreadable)?
            .ok_or_else(|| unvouched(name))?
    } else {
        Sha256::digest(&buf).into()
    };
    Ok((buf, h))
}

/// The finding for a file whose source vouched for its digest but has none after the
/// file was read through.
fn unvouched(name: &str) -> Issue {
    Issue::new(
        name,
        Location::File,
        Reason::Unreadable {
            detail: "the source vouched for the file's SHA-256 but has none after reading it"
                .to_owned(),
        },
    )
}

/// Text files may start with a UTF-8 byte-order mark (spreadsheet exports);
/// it is not part of the first column's name. (The digest covers the bytes as sent.)
fn strip_bom(b: &[u8]) -> &[u8] {
    b.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(b)
}

fn utf8<'a>(name: &str, b: &'a [u8]) -> Result<&'a str, Issue> {
    std::str::from_utf8(b).map_err(|_| Issue::new(name, Location::File, Reason::NotUtf8))
}

/// Validate a whole bundle, streaming the WAV channels into `sink(channel,
/// samples_m_s2)` (channel = WAV channel index; each channel's calls
/// concatenate to the whole recording, segments in order).
pub fn validate_bundle<S, F>(src: &mut S, mut sink: F) -> Result<ValidatedBundle, BundleError>
where
    S: BundleSource + ?Sized,
    F: FnMut(usize, &[f32]) -> io::Result<()>,
{
    let src = &mut Watched {
        src,
        fault: Rc::default(),
    };
    let mut issues: Vec<Issue> = Vec::new();
    let mut warnings: Vec<Warning> = Vec::new();
    let mut hashes: Vec<(String, [u8; 32])> = Vec::new();
    let mut names = src.list();
    names.sort();

    // Segment-like names (`aba-…wav`) are judged by `segment_names`; any other name,
    // `abab.wav` too, is ignored with a warning rather than silently.
    let known = |n: &str| {
        n == TRIP_FILE
            || n == POSITION_FILE
            || n == DEFECTS_FILE
            || n == "aba.wav"
            || (n.starts_with("aba-") && n.ends_with(".wav"))
    };
    for n in names.iter().filter(|n| !known(n)) {
        warnings.push(Warning {
            file: n.clone(),
            at: Location::File,
            kind: WarningKind::IgnoredFile,
            message: format!("{n}: not part of {FORMAT}, ignored"),
        });
    }
    for req in [TRIP_FILE, POSITION_FILE] {
        if !names.iter().any(|n| n == req) {
            issues.push(Issue::new(req, Location::File, Reason::MissingFile));
        }
    }

    // trip.json
    let trip = if names.iter().any(|n| n == TRIP_FILE) {
        match read_text(src, TRIP_FILE).and_then(|(b, h)| {
            hashes.push((TRIP_FILE.to_owned(), h));
            utf8(TRIP_FILE, strip_bom(&b)).map(str::to_owned)
        }) {
            Ok(text) => match parse_trip(&text, &mut warnings) {
                Ok(t) => Some(t),
                Err(mut e) => {
                    issues.append(&mut e);
                    None
                }
            },
            Err(e) => {
                issues.push(e);
                None
            }
        }
    } else {
        None
    };
    src.check()?;
    let scales: Option<Vec<f32>> = trip.as_ref().map(|t| {
        #[allow(clippy::cast_possible_truncation)]
        t.channels.iter().map(|c| c.scale as f32).collect()
    });

    // WAV segments
    let mut first: Option<(String, WavFormat)> = None;
    let mut segments = Vec::new();
    let mut n_frames = 0u64;
    match segment_names(&names) {
        Err(mut e) => issues.append(&mut e),
        Ok(segs) => {
            for seg in segs {
                let mut seg_issues = Vec::new();
                let vouched = src.vouches_sha256(&seg);
                src.check()?;
                let reader = match src.open(&seg) {
                    Ok(r) => r,
                    Err(e) => {
                        issues.push(Issue::new(
                            seg.as_str(),
                            Location::File,
                            Reason::Unreadable {
                                detail: e.to_string(),
                            },
                        ));
                        continue;
                    }
                };
                let check = |f: &WavFormat| -> Vec<Issue> {
                    let mut v = Vec::new();
                    if let Some(t) = &trip {
                        if t.channels.len() != usize::from(f.channels) {
                            v.push(Issue::new(
                                seg.as_str(),
                                Location::Field {
                                    path: "fmt.channels".to_owned(),
                                },
                                Reason::TripMismatch {
                                    what: "channel count".to_owned(),
                                    trip: t.channels.len() as u64,
                                    wav: u64::from(f.channels),
                                },
                            ));
                        }
                        if t.sample_rate_hz != f.sample_rate_hz {
                            v.push(Issue::new(
                                seg.as_str(),
                                Location::Field {
                                    path: "fmt.sample_rate".to_owned(),
                                },
                                Reason::TripMismatch {
                                    what: "sample rate".to_owned(),
                                    trip: u64::from(t.sample_rate_hz),
                                    wav: u64::from(f.sample_rate_hz),
                                },
                            ));
                        }
                    }
                    if let Some((ff, f0)) = &first {
                        let mut diff = |what: &str, a: String, b: String| {
                            if a != b {
                                v.push(Issue::new(
                                    seg.as_str(),
                                    Location::Field {
                                        path: format!("fmt.{what}"),
                                    },
                                    Reason::SegmentMismatch {
                                        what: what.to_owned(),
                                        this: a,
                                        first: b,
                                        first_file: ff.clone(),
                                    },
                                ));
                            }
                        };
                        diff("channels", f.channels.to_string(), f0.channels.to_string());
                        diff(
                            "sample_rate",
                            f.sample_rate_hz.to_string(),
                            f0.sample_rate_hz.to_string(),
                        );
                        diff(
                            "sample_format",
                            format!("{:?}", f.sample_format),
                            format!("{:?}", f0.sample_format),
                        );
                    }
                    v
                };
                let feed = if issues.is_empty() {
                    scales.as_deref()
                } else {
                    None
                };
                let read = wav::read_segment(&seg, reader, !vouched, feed, &check, &mut sink);
                src.check()?;
                match read {
                    Ok((summary, mut fmt_issues)) => {
                        seg_issues.append(&mut fmt_issues);
                        let verified = match summary.sha256 {
                            Some(h) => Ok(Some(h)),
                            None => src.verified_sha256(&seg),
                        };
                        src.check()?;
                        match verified {
                            Ok(Some(h)) => hashes.push((seg.clone(), h)),
                            Ok(None) => seg_issues.push(unvouched(&seg)),
                            Err(e) => seg_issues.push(Issue::new(
                                seg.as_str(),
                                Location::File,
                                Reason::Unreadable {
                                    detail: e.to_string(),
                                },
                            )),
                        }
                        if first.is_none() {
                            first = Some((seg.clone(), summary.format));
                        }
                        segments.push(SegmentInfo {
                            file: seg.clone(),
                            n_frames: summary.n_frames,
                            first_frame: n_frames,
                        });
                        n_frames += summary.n_frames;
                    }
                    Err(wav::SegmentError::Issues(mut e)) => seg_issues.append(&mut e),
                    Err(wav::SegmentError::Sink(e)) => return Err(BundleError::Sink(e)),
                }
                issues.append(&mut seg_issues);
            }
        }
    }
    src.check()?;

    // position.csv
    let mut fixes = None;
    if names.iter().any(|n| n == POSITION_FILE) {
        match read_text(src, POSITION_FILE) {
            Ok((b, h)) => {
                hashes.push((POSITION_FILE.to_owned(), h));
                match parse_positions(strip_bom(&b), &mut warnings) {
                    Ok(f) => fixes = Some(f),
                    Err(mut e) => issues.append(&mut e),
                }
            }
            Err(e) => issues.push(e),
        }
        src.check()?;
    }

    // defects.csv (optional)
    let mut defects = None;
    if names.iter().any(|n| n == DEFECTS_FILE) {
        match read_text(src, DEFECTS_FILE) {
            Ok((b, h)) => {
                hashes.push((DEFECTS_FILE.to_owned(), h));
                match parse_defects(strip_bom(&b), &mut warnings) {
                    Ok(d) => defects = Some(d),
                    Err(mut e) => issues.append(&mut e),
                }
            }
            Err(e) => issues.push(e),
        }
        src.check()?;
    }

    let wav_ok = first.is_some() && !issues.iter().any(|i| i.file.starts_with("aba"));
    let duration_s = trip.as_ref().map_or(0.0, |t| {
        #[allow(clippy::cast_precision_loss)]
        let d = n_frames as f64 / f64::from(t.sample_rate_hz);
        d
    });
    if let (Some(f), true, Some(_)) = (&fixes, wav_ok, &trip) {
        issues.append(&mut check_coverage(f, duration_s));
    }

    match (trip, first, fixes) {
        (Some(trip), Some((_, wav_format)), Some(fixes)) if issues.is_empty() => {
            hashes.sort_by(|a, b| a.0.cmp(&b.0));
            let digest = content_digest(hashes.iter().map(|(n, h)| (n.as_str(), *h)));
            Ok(ValidatedBundle {
                trip,
                wav_format,
                segments,
                n_frames,
                duration_s,
                fixes,
                defects,
                warnings,
                file_sha256: hashes
                    .iter()
                    .map(|(n, h)| (n.clone(), hex::encode(h)))
                    .collect(),
                digest,
            })
        }
        _ => Err(BundleError::Invalid(BundleErrors { errors: issues })),
    }
}

/// The content digest (crate docs) of the bundle files `(name, SHA-256 of content)`,
/// in any order, hex.
pub fn content_digest<'a>(files: impl IntoIterator<Item = (&'a str, [u8; 32])>) -> String {
    let mut files: Vec<(&str, [u8; 32])> = files.into_iter().collect();
    files.sort_by(|a, b| a.0.cmp(b.0));
    let mut d = Sha256::new();
    for (name, h) in files {
        d.update(name.as_bytes());
        d.update([0u8]);
        d.update(h);
    }
    hex::encode(d.finalize())
}

/// [`validate_bundle`] of an uncompressed `.tar` of the bundle folder.
pub fn validate_tar<R, F>(reader: R, sink: F) -> Result<ValidatedBundle, BundleError>
where
    R: Read + io::Seek,
    F: FnMut(usize, &[f32]) -> io::Result<()>,
{
    let mut src = TarSource::new(reader)?;
    validate_bundle(&mut src, sink)
}
