//! Property-based fuzzing of the bundle parsers — the WAV header and segment reader,
//! `trip.json`, `position.csv`, `defects.csv`, the tar reader — and of
//! `validate_bundle` on bundles whose files were fuzzed.
//!
//! Inputs are arbitrary bytes and, mostly, structure-aware edits of valid files from
//! [`bundle::fixture`]: bit flips, inserted, deleted and truncated bytes, header fields
//! and CSV/JSON tokens replaced by extreme values (`1e309`, `-0`, `NaN`, 2^64, 65 535
//! channels, a 4 GiB chunk, a negative tar size, …), swapped fields and lines.
//!
//! Properties:
//! - no input panics a parser (proptest reports a panic as a failing case);
//! - a rejection is never empty, and every finding names its file and a place that
//!   exists there: a row within the file's lines whose text holds the value quoted, a
//!   column of its header, a field of the JSON document, a byte offset within the file
//!   (a chunk header of the WAV, a 512-byte header of the tar), a frame and channel the
//!   WAV's header declares. Only findings about a file as a whole (missing, not UTF-8,
//!   too large, truncated, empty) say `Location::File`;
//! - memory and time stay bounded whatever a file claims or holds: tiny inputs claiming
//!   gigabytes finish at once with an error and the process's peak virtual memory stays
//!   far below the claims (`corpus_inputs_are_refused_…`), a 2 GiB GNU long name is not
//!   read into memory, 100 000 tar entries and 200 000 CSV columns take linear time
//!   and yield a capped number of findings and warnings;
//! - generated valid inputs parse to exactly what was generated (samples, fixes,
//!   defects, the trip), a parsed trip serialised again parses to itself, and one planted
//!   fault is reported at its own row and column or field.
//!
//! Runs are deterministic: every property uses proptest's ChaCha RNG with the fixed
//! seed [`SEED`] and keeps no failure file (a failure prints its minimal input: add it to
//! `tests/fuzz-corpus/` to keep it). 2048 cases per property (1024 for the tars) keep
//! the whole file at a few seconds; for a longer run set the environment, which replaces
//! every property's count and the seed:
//!
//! ```text
//! PROPTEST_CASES=20000 PROPTEST_RNG_SEED=7 cargo test -p bundle --test bundle fuzz::
//! ```

use std::collections::{BTreeMap, BTreeSet};
use std::io::{Cursor, Read};
use std::time::{Duration, Instant};

use bundle::fixture::{FixtureSpec, TarEntry, tar_of, ustar, wav_bytes};
use bundle::{
    BundleError, BundleSource, Issue, Location, MemorySource, Reason, SampleFormat, TAR_FILE,
    TarSource, Warning,
};
use proptest::collection::vec;
use proptest::prelude::*;
use proptest::sample::{Index, select};
use proptest::test_runner::{Config as ProptestConfig, RngAlgorithm, RngSeed, TestCaseError};
use serde_json::{Value, json};
use sha2::{Digest, Sha256};

/// The seed of every property here (`PROPTEST_RNG_SEED` overrides it).
const SEED: u64 = 0x5157_6174_6368_2d31;

/// `cases` cases (unless `PROPTEST_CASES` is set), ChaCha seeded with [`SEED`] (unless
/// `PROPTEST_RNG_SEED` is), no failure persistence.
fn config(cases: u32) -> ProptestConfig {
    // `default()` holds the PROPTEST_* environment variables.
    let env = ProptestConfig::default();
    ProptestConfig {
        cases: if std::env::var_os("PROPTEST_CASES").is_some() {
            env.cases
        } else {
            cases
        },
        rng_algorithm: RngAlgorithm::ChaCha,
        rng_seed: match env.rng_seed {
            RngSeed::Random => RngSeed::Fixed(SEED),
            fixed => fixed,
        },
        failure_persistence: None,
        max_shrink_iters: 4096,
        ..env
    }
}

// ================================================================ the location oracle

/// Each file's bytes, to check that the places findings name are inside them.
type Contents = BTreeMap<String, Vec<u8>>;

fn fail(i: &Issue, why: &str) -> TestCaseError {
    TestCaseError::fail(format!("{why}: {i:#?}"))
}

/// Lines of `b` as csv counts them (1-based; `\n` ends a line).
fn line_count(b: &[u8]) -> u64 {
    1 + b.iter().filter(|&&c| c == b'\n').count() as u64
}

/// The text from the start of 1-based line `line` to the end of the file.
fn from_line(b: &[u8], line: u64) -> String {
    let start = b
        .split_inclusive(|&c| c == b'\n')
        .take(usize::try_from(line - 1).unwrap_or(usize::MAX))
        .map(<[u8]>::len)
        .sum::<usize>();
    String::from_utf8_lossy(&b[start.min(b.len())..]).into_owned()
}

/// Findings about the whole file (nothing smaller to point at).
fn whole_file_reason(r: &Reason) -> bool {
    match r {
        Reason::MissingFile
        | Reason::NotUtf8
        | Reason::Empty
        | Reason::SegmentNaming { .. }
        | Reason::WavTruncated { .. } => true,
        // serde_json's message carries "at line L column C".
        Reason::Json { detail } => detail.contains(" line ") && detail.contains(" column "),
        // The size limits, and a JSON document that is no object.
        Reason::Invalid { expected, .. } => {
            (expected.starts_with("at most ") && expected.ends_with(" bytes"))
                || expected == "a JSON object"
        }
        // The cap on findings per file.
        Reason::MalformedRow { detail } => detail.starts_with("more than "),
        _ => false,
    }
}

const TRIP_TOP: [&str; 7] = [
    "format",
    "vehicle",
    "recorded_at",
    "sample_rate_hz",
    "orientation",
    "channels",
    "notes",
];
const TRIP_CHANNEL: [&str; 7] = ["name", "axle", "side", "axis", "offset_m", "unit", "scale"];
const POSITION_COLUMNS: [&str; 7] = ["t_s", "line", "km", "speed_kmh", "track", "lat", "lon"];
const DEFECT_COLUMNS: [&str; 9] = [
    "id",
    "line",
    "km",
    "rail",
    "kind",
    "severity",
    "depth_mm",
    "length_mm",
    "width_mm",
];

/// A trip.json field path names a field of the format whose parent is in the document.
fn trip_path_ok(path: &str, doc: Option<&Value>) -> bool {
    if TRIP_TOP.contains(&path) {
        return true;
    }
    let Some(rest) = path.strip_prefix("channels[") else {
        return false;
    };
    let Some((i, tail)) = rest.split_once(']') else {
        return false;
    };
    let Ok(i) = i.parse::<usize>() else {
        return false;
    };
    let field_ok = tail.is_empty()
        || tail
            .strip_prefix('.')
            .is_some_and(|f| TRIP_CHANNEL.contains(&f));
    // The channel exists in the document (when the document is JSON at all).
    let exists = doc.is_none_or(|d| d["channels"].get(i).is_some());
    field_ok && i < bundle::MAX_CHANNELS && exists
}

/// The places of the files a finding may name: their bytes, the CSV headers (as csv
/// reads them, trimmed, with and without a BOM, and escaped as findings quote them) and
/// the trip.json document, each worked out once.
struct Places<'a> {
    files: &'a Contents,
    headers: BTreeMap<String, BTreeSet<String>>,
    trip: Option<Value>,
}

impl<'a> Places<'a> {
    fn new(files: &'a Contents) -> Self {
        let read = |b: &[u8]| -> Vec<String> {
            let mut r = csv::ReaderBuilder::new()
                .has_headers(true)
                .flexible(true)
                .trim(csv::Trim::All)
                .from_reader(b);
            r.headers()
                .map(|h| h.iter().map(str::to_owned).collect())
                .unwrap_or_default()
        };
        let quoted = |n: &String| -> String {
            n.chars()
                .map(|c| {
                    if c.is_control() {
                        c.escape_unicode().collect()
                    } else {
                        c.to_string()
                    }
                })
                .collect()
        };
        let mut headers = BTreeMap::new();
        for name in ["position.csv", "defects.csv"] {
            if let Some(b) = files.get(name) {
                let mut names = read(b);
                names.extend(read(b.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(b)));
                let escaped: Vec<String> = names.iter().map(quoted).collect();
                headers.insert(name.to_owned(), names.into_iter().chain(escaped).collect());
            }
        }
        let trip = files
            .get("trip.json")
            .and_then(|b| std::str::from_utf8(b).ok())
            .and_then(|t| serde_json::from_str(t.trim_start_matches('\u{feff}')).ok());
        Self {
            files,
            headers,
            trip,
        }
    }

    /// Whether `column` is a header field of `file`, or (an excerpt) the start of one.
    fn in_header(&self, file: &str, column: &str) -> bool {
        self.headers.get(file).is_some_and(|h| {
            h.range(column.to_owned()..)
                .next()
                .is_some_and(|n| n.starts_with(column))
        })
    }
}

/// Checks that `i` names its file and a place in it (see the module docs).
fn check_located(i: &Issue, places: &Places<'_>) -> Result<(), TestCaseError> {
    if i.file.is_empty() || !i.message.starts_with(&i.file) {
        return Err(fail(i, "finding without its file"));
    }
    let content = places.files.get(&i.file).map(Vec::as_slice);
    let is_wav = i.file.starts_with("aba") && i.file.ends_with(".wav");
    let is_csv = i.file == "position.csv" || i.file == "defects.csv";
    if matches!(i.reason, Reason::Unreadable { .. }) && i.file != TAR_FILE {
        // Memory and tar sources never fail to deliver bytes.
        return Err(fail(i, "unreadable file from an infallible source"));
    }
    match &i.at {
        Location::File => {
            let ok = if i.file == TAR_FILE {
                matches!(i.reason, Reason::Empty)
            } else {
                whole_file_reason(&i.reason)
            };
            if !ok {
                return Err(fail(i, "finding without a place in its file"));
            }
            if let (Reason::Json { detail }, Some(b)) = (&i.reason, content) {
                let line: Option<u64> = detail
                    .rsplit_once(" line ")
                    .and_then(|(_, r)| r.split(' ').next())
                    .and_then(|l| l.parse().ok());
                // Past the BOM the JSON's lines are the file's.
                if line.is_none_or(|l| l == 0 || l > line_count(b)) {
                    return Err(fail(i, "JSON error on a line the file does not have"));
                }
            }
        }
        Location::Row { line, column } => {
            if !is_csv {
                return Err(fail(i, "row in a file that is no CSV"));
            }
            let Some(b) = content else {
                return Err(fail(i, "row of a file the bundle does not have"));
            };
            if *line == 0 || *line > line_count(b) {
                return Err(fail(i, "row outside the file"));
            }
            if let Some(c) = column {
                let known: &[&str] = if i.file == "position.csv" {
                    &POSITION_COLUMNS
                } else {
                    &DEFECT_COLUMNS
                };
                if !known.contains(&c.as_str()) && !places.in_header(&i.file, c) {
                    return Err(fail(i, "column not in the header"));
                }
            }
            // The value quoted is on that row (or a later line of a quoted field).
            if let Reason::Invalid { found, .. } = &i.reason {
                let plain = !found.contains('\\') && !found.contains('"');
                if plain && !from_line(b, *line).contains(found.as_str()) {
                    return Err(fail(i, "the value quoted is not on its row"));
                }
            }
        }
        Location::Column { column } => {
            let known: &[&str] = match i.file.as_str() {
                "position.csv" => &POSITION_COLUMNS,
                "defects.csv" => &DEFECT_COLUMNS,
                _ => return Err(fail(i, "column of a file that is no CSV")),
            };
            let in_header = places.in_header(&i.file, column);
            let named = known.contains(&column.as_str())
                && matches!(i.reason, Reason::Missing | Reason::Duplicate { .. });
            if !(in_header || named) {
                return Err(fail(i, "column neither in the header nor required"));
            }
        }
        Location::Field { path } => {
            let ok = match i.file.as_str() {
                "trip.json" => trip_path_ok(path, places.trip.as_ref()),
                "position.csv" => path == "t_s" && matches!(i.reason, Reason::NotCovering { .. }),
                _ if is_wav => {
                    ["fmt.channels", "fmt.sample_rate", "fmt.sample_format"]
                        .contains(&path.as_str())
                        && content.is_some_and(|b| bundle::read_wav_format(&i.file, b).is_ok())
                }
                _ => false,
            };
            if !ok {
                return Err(fail(i, "field not in the file"));
            }
        }
        Location::Offset { offset } => {
            let Some(b) = content else {
                return Err(fail(i, "offset in a file the bundle does not have"));
            };
            let len = b.len() as u64;
            if i.file == TAR_FILE {
                if *offset % 512 != 0 || *offset >= len {
                    return Err(fail(i, "tar offset not at a header inside the archive"));
                }
            } else if is_wav {
                let ends = matches!(&i.reason,
                    Reason::WavMalformed { detail } if detail.contains("ends before"));
                if *offset > len {
                    return Err(fail(i, "WAV offset past the end"));
                }
                // Anything but the RIFF header and a missing chunk points at a chunk
                // header that is there.
                if *offset > 0 && !ends && *offset + 8 > len {
                    return Err(fail(i, "WAV offset not at a chunk header"));
                }
            } else {
                return Err(fail(i, "byte offset in a text file"));
            }
        }
        Location::Sample { frame, channel } => {
            let header = content.and_then(|b| bundle::read_wav_format(&i.file, b).ok());
            let Some((fmt, frames)) = header else {
                return Err(fail(i, "sample of a WAV whose header does not parse"));
            };
            if *channel >= usize::from(fmt.channels) || *frame >= frames {
                return Err(fail(i, "sample outside the WAV"));
            }
        }
        Location::Time { .. } => return Err(fail(i, "an error at a time range")),
    }
    Ok(())
}

/// A rejection lists at least one finding, and each is located.
fn check_rejection(issues: &[Issue], files: &Contents) -> Result<(), TestCaseError> {
    prop_assert!(!issues.is_empty(), "a rejection without findings");
    let places = Places::new(files);
    for i in issues {
        check_located(i, &places)?;
    }
    Ok(())
}

fn warnings_named(warnings: &[Warning]) -> Result<(), TestCaseError> {
    for w in warnings {
        prop_assert!(
            !w.file.is_empty() && w.message.starts_with(&w.file),
            "{w:#?}"
        );
    }
    Ok(())
}

/// `validate_bundle` of `src`: never a sink or source failure (neither fails here); the
/// sink only ever sees finite samples of existing channels; a rejection is located.
fn validate_checked<S: BundleSource>(
    src: &mut S,
    files: &Contents,
) -> Result<Result<bundle::ValidatedBundle, Vec<Issue>>, TestCaseError> {
    let mut bad_sample = None;
    let r = bundle::validate_bundle(src, |c, s| {
        if c >= bundle::MAX_CHANNELS || s.iter().any(|v| !v.is_finite()) {
            bad_sample = Some(c);
        }
        Ok(())
    });
    prop_assert_eq!(bad_sample, None, "the sink got a non-finite sample");
    match r {
        Ok(b) => {
            warnings_named(&b.warnings)?;
            Ok(Ok(b))
        }
        Err(BundleError::Invalid(e)) => {
            check_rejection(&e.errors, files)?;
            Ok(Err(e.errors))
        }
        Err(e) => Err(TestCaseError::fail(format!("not a verdict: {e}"))),
    }
}

/// An accepted bundle is consistent with its files: the digest is the documented one
/// over the files' own SHA-256s, the segment frames add up, the fixes cover it.
fn check_accepted(b: &bundle::ValidatedBundle, files: &Contents) -> Result<(), TestCaseError> {
    // The format's files: a segment is `aba.wav` or `aba-NNN.wav` (any other
    // `aba…` name is refused or ignored).
    let bundle_file = |n: &str| {
        n == "trip.json"
            || n == "position.csv"
            || n == "defects.csv"
            || n == "aba.wav"
            || (n.starts_with("aba-") && n.ends_with(".wav"))
    };
    for n in files.keys().filter(|n| !bundle_file(n)) {
        prop_assert!(
            b.warnings
                .iter()
                .any(|w| w.file == *n && w.kind == bundle::WarningKind::IgnoredFile),
            "{} is neither part of the bundle nor warned about",
            n
        );
    }
    let hashes: Vec<(&str, [u8; 32])> = files
        .iter()
        .filter(|(n, _)| bundle_file(n))
        .map(|(n, d)| (n.as_str(), Sha256::digest(d).into()))
        .collect();
    prop_assert_eq!(&b.digest, &bundle::content_digest(hashes));
    prop_assert_eq!(
        b.n_frames,
        b.segments.iter().map(|s| s.n_frames).sum::<u64>()
    );
    prop_assert_eq!(b.trip.channels.len(), usize::from(b.wav_format.channels));
    prop_assert_eq!(b.trip.sample_rate_hz, b.wav_format.sample_rate_hz);
    prop_assert!(b.fixes.windows(2).all(|w| w[0].t_s < w[1].t_s));
    prop_assert!(
        b.fixes
            .iter()
            .all(|f| f.speed_m_s >= 0.0 && f.t_s.is_finite() && f.chainage_m.is_finite())
    );
    let (first, last) = (&b.fixes[0], &b.fixes[b.fixes.len() - 1]);
    prop_assert!(first.t_s <= bundle::COVERAGE_TOLERANCE_S);
    prop_assert!(last.t_s >= b.duration_s - bundle::COVERAGE_TOLERANCE_S);
    Ok(())
}

// ================================================================ byte edits

/// Values that break sizes and counts: around the bit widths, the limits, zero.
const WORDS: [u64; 30] = [
    0,
    1,
    2,
    3,
    7,
    16,
    22,
    40,
    63,
    64,
    65,
    255,
    256,
    511,
    512,
    1024,
    1025,
    0x7FFF,
    0x8000,
    0xFFFE,
    0xFFFF,
    0x1_0000,
    0x7FFF_FFFF,
    0x8000_0000,
    0xFFFF_FFFE,
    0xFFFF_FFFF,
    1 << 32,
    i64::MAX as u64,
    1 << 63,
    u64::MAX,
];

/// One edit of a byte string; positions are resolved against its length when applied.
#[derive(Debug, Clone)]
enum Edit {
    Flip(Index, u8),
    Set(Index, u8),
    /// A little-endian word (1, 2, 4 or 8 bytes) of [`WORDS`] written over the bytes.
    Word(Index, u64, usize),
    Insert(Index, Vec<u8>),
    Delete(Index, usize),
    Truncate(Index),
    /// A range copied over another place.
    Splice(Index, Index, usize),
}

fn edit() -> impl Strategy<Value = Edit> {
    prop_oneof![
        3 => (any::<Index>(), 0u8..8).prop_map(|(i, b)| Edit::Flip(i, b)),
        2 => (any::<Index>(), select(b"\0\x01\x7f\x80\xff\n,\"09-.e".to_vec()))
            .prop_map(|(i, v)| Edit::Set(i, v)),
        3 => (any::<Index>(), select(WORDS.to_vec()), select(vec![1usize, 2, 4, 8]))
            .prop_map(|(i, w, n)| Edit::Word(i, w, n)),
        2 => (any::<Index>(), vec(any::<u8>(), 1..16)).prop_map(|(i, b)| Edit::Insert(i, b)),
        2 => (any::<Index>(), 1usize..64).prop_map(|(i, n)| Edit::Delete(i, n)),
        1 => any::<Index>().prop_map(Edit::Truncate),
        1 => (any::<Index>(), any::<Index>(), 1usize..64)
            .prop_map(|(a, b, n)| Edit::Splice(a, b, n)),
    ]
}

/// A position in `0..len` (`0` when empty).
fn pos(i: &Index, len: usize) -> usize {
    if len == 0 { 0 } else { i.index(len) }
}

fn apply(mut b: Vec<u8>, edits: &[Edit]) -> Vec<u8> {
    for e in edits {
        let len = b.len();
        match e {
            Edit::Flip(i, bit) if len > 0 => b[pos(i, len)] ^= 1 << bit,
            Edit::Set(i, v) if len > 0 => b[pos(i, len)] = *v,
            Edit::Word(i, w, n) => {
                let at = pos(i, len);
                for (k, byte) in w.to_le_bytes()[..*n].iter().enumerate() {
                    if let Some(x) = b.get_mut(at + k) {
                        *x = *byte;
                    }
                }
            }
            Edit::Insert(i, bytes) => {
                let at = pos(i, len + 1);
                b.splice(at..at, bytes.iter().copied());
            }
            Edit::Delete(i, n) => {
                let at = pos(i, len);
                b.drain(at..(at + n).min(len));
            }
            Edit::Truncate(i) => b.truncate(pos(i, len)),
            Edit::Splice(from, to, n) if len > 0 => {
                let (a, c) = (pos(from, len), pos(to, len));
                let piece: Vec<u8> = b[a..(a + n).min(len)].to_vec();
                let end = (c + piece.len()).min(len);
                b.splice(c..end, piece);
            }
            _ => {}
        }
    }
    b
}

// ================================================================ text edits

/// Tokens that break numbers, names and the CSV/JSON syntax.
const EXTREMES: [&str; 44] = [
    "1e309",
    "-1e309",
    "-0",
    "0",
    "-0.0",
    "NaN",
    "nan",
    "inf",
    "-inf",
    "Infinity",
    "1e-400",
    "5e-324",
    "1.7976931348623157e308",
    "3.5e38",
    "1.1e-38",
    "18446744073709551616",
    "-9223372036854775809",
    "4294967296",
    "4294967295",
    "2147483648",
    "65535",
    "32767",
    "64",
    "65",
    "0x10",
    "1_000",
    "+5",
    ".5",
    "5.",
    "1e",
    "--1",
    "",
    " ",
    "\"",
    "\"\"",
    ",",
    "\n",
    "\r",
    "\u{0}",
    "\u{1b}[31m",
    "\u{85}",
    "\u{feff}",
    "𝄞é",
    "null",
];

#[derive(Debug, Clone)]
enum TextEdit {
    /// The n-th token (a run of bytes between separators) replaced by an extreme.
    Token(Index, &'static str),
    SwapLines(Index, Index),
    DupLine(Index),
    DelLine(Index),
    /// Two comma-separated fields of a line swapped.
    SwapFields(Index, Index, Index),
    /// A run of one byte inserted (long lines and tokens).
    Long(Index, usize, u8),
    Bytes(Edit),
}

fn text_edit() -> impl Strategy<Value = TextEdit> {
    prop_oneof![
        6 => (any::<Index>(), select(EXTREMES.to_vec())).prop_map(|(i, t)| TextEdit::Token(i, t)),
        1 => (any::<Index>(), any::<Index>()).prop_map(|(a, b)| TextEdit::SwapLines(a, b)),
        1 => any::<Index>().prop_map(TextEdit::DupLine),
        1 => any::<Index>().prop_map(TextEdit::DelLine),
        2 => (any::<Index>(), any::<Index>(), any::<Index>())
            .prop_map(|(l, a, b)| TextEdit::SwapFields(l, a, b)),
        1 => (any::<Index>(), 1usize..5000, select(b"9x [{\",".to_vec()))
            .prop_map(|(i, n, c)| TextEdit::Long(i, n, c)),
        2 => edit().prop_map(TextEdit::Bytes),
    ]
}

fn text_edits() -> impl Strategy<Value = Vec<TextEdit>> {
    vec(text_edit(), 1..5)
}

fn is_separator(c: u8) -> bool {
    b",\n\r\t :{}[]\"".contains(&c)
}

fn apply_text(mut b: Vec<u8>, edits: &[TextEdit]) -> Vec<u8> {
    for e in edits {
        match e {
            TextEdit::Token(i, with) => {
                let mut tokens = Vec::new();
                let mut start = None;
                for k in 0..=b.len() {
                    let sep = b.get(k).is_none_or(|&c| is_separator(c));
                    match (sep, start) {
                        (false, None) => start = Some(k),
                        (true, Some(s)) => {
                            tokens.push(s..k);
                            start = None;
                        }
                        _ => {}
                    }
                }
                if !tokens.is_empty() {
                    let r = tokens[pos(i, tokens.len())].clone();
                    b.splice(r, with.bytes());
                }
            }
            TextEdit::SwapLines(x, _) | TextEdit::DupLine(x) | TextEdit::DelLine(x) => {
                let mut lines: Vec<Vec<u8>> = b
                    .split_inclusive(|&c| c == b'\n')
                    .map(<[u8]>::to_vec)
                    .collect();
                if lines.is_empty() {
                    continue;
                }
                let p = pos(x, lines.len());
                match e {
                    TextEdit::SwapLines(_, y) => {
                        let q = pos(y, lines.len());
                        lines.swap(p, q);
                    }
                    TextEdit::DupLine(_) => lines.insert(p, lines[p].clone()),
                    _ => {
                        lines.remove(p);
                    }
                }
                b = lines.concat();
            }
            TextEdit::SwapFields(l, x, y) => {
                let mut lines: Vec<Vec<u8>> = b
                    .split_inclusive(|&c| c == b'\n')
                    .map(<[u8]>::to_vec)
                    .collect();
                if lines.is_empty() {
                    continue;
                }
                let li = pos(l, lines.len());
                let line = &lines[li];
                let (body, nl) = match line.strip_suffix(b"\n") {
                    Some(s) => (s.to_vec(), true),
                    None => (line.clone(), false),
                };
                let mut fields: Vec<Vec<u8>> =
                    body.split(|&c| c == b',').map(<[u8]>::to_vec).collect();
                let (p, q) = (pos(x, fields.len()), pos(y, fields.len()));
                fields.swap(p, q);
                let mut out = fields.join(&b","[..]);
                if nl {
                    out.push(b'\n');
                }
                lines[li] = out;
                b = lines.concat();
            }
            TextEdit::Long(i, n, c) => {
                let at = pos(i, b.len() + 1);
                b.splice(at..at, std::iter::repeat_n(*c, *n));
            }
            TextEdit::Bytes(e) => b = apply(b, std::slice::from_ref(e)),
        }
    }
    b
}

// ================================================================ fixtures

/// A small valid bundle (milliseconds to validate): 2 s at 500 Hz.
fn small_spec(
    sample_format: SampleFormat,
    extensible: bool,
    channels: usize,
    segments: usize,
) -> FixtureSpec {
    FixtureSpec {
        sample_rate_hz: 500,
        duration_s: 2.0,
        channels,
        sample_format,
        extensible,
        segments,
        ..FixtureSpec::default()
    }
}

fn sample_format() -> impl Strategy<Value = SampleFormat> {
    select(vec![
        SampleFormat::Float32,
        SampleFormat::Pcm16,
        SampleFormat::Pcm24,
        SampleFormat::Pcm32,
    ])
}

fn spec() -> impl Strategy<Value = FixtureSpec> {
    (sample_format(), any::<bool>(), 1usize..=6, 1usize..=3)
        .prop_map(|(sf, ext, ch, seg)| small_spec(sf, ext, ch, seg))
}

/// The bytes `read_wav_format` and the bundle agree on for a header field of the plain
/// (non-extensible) fixture WAV: (offset, width).
const WAV_FIELDS: [(usize, usize); 12] = [
    (4, 4),  // RIFF size
    (16, 4), // fmt size
    (20, 2), // format tag
    (22, 2), // channels
    (24, 4), // sample rate
    (28, 4), // byte rate
    (32, 2), // block align
    (34, 2), // bits
    (40, 4), // LIST size
    (52, 4), // data size
    (0, 4),  // "RIFF"
    (48, 4), // "data"
];

#[path = "fuzz/corpus.rs"]
mod corpus;
#[path = "fuzz/csv_files.rs"]
mod csv_files;
#[path = "fuzz/tar.rs"]
mod tar;
#[path = "fuzz/trip.rs"]
mod trip;
#[path = "fuzz/wav.rs"]
mod wav;
