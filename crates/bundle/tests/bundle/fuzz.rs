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

// ================================================================ WAV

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
fn trip_json(n: usize, rate: u32, scale: f64) -> String {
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

// ================================================================ trip.json

/// A step into a JSON value.
#[derive(Debug, Clone, PartialEq)]
enum Step {
    Key(String),
    At(usize),
}

/// Every path of `v` in pre-order (the root is the empty path).
fn paths(v: &Value, here: &mut Vec<Step>, out: &mut Vec<Vec<Step>>) {
    out.push(here.clone());
    match v {
        Value::Object(o) => {
            for (k, x) in o {
                here.push(Step::Key(k.clone()));
                paths(x, here, out);
                here.pop();
            }
        }
        Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                here.push(Step::At(i));
                paths(x, here, out);
                here.pop();
            }
        }
        _ => {}
    }
}

fn get_mut<'v>(v: &'v mut Value, path: &[Step]) -> Option<&'v mut Value> {
    path.iter().try_fold(v, |v, s| match s {
        Step::Key(k) => v.get_mut(k),
        Step::At(i) => v.get_mut(*i),
    })
}

/// JSON values that break the trip's fields.
fn json_extreme() -> impl Strategy<Value = Value> {
    select(vec![
        Value::Null,
        json!(true),
        json!(0),
        json!(-0.0),
        json!(1),
        json!(-1),
        json!(0.5),
        json!(2000.0),
        json!(2000.5),
        json!(1e308),
        json!(-1e308),
        json!(5e-324),
        json!(1.1e-38),
        json!(3.5e38),
        json!(u64::MAX),
        json!(i64::MIN),
        json!(4_294_967_296u64),
        json!(4_294_967_295u64),
        json!(""),
        json!(" "),
        json!("\u{0}"),
        json!("a\u{1b}b"),
        json!("m/s^2"),
        json!("left"),
        json!("lateral"),
        json!("forward"),
        json!("smw-trip/1"),
        json!("2026-03-14T09:12:00Z"),
        json!("2026-02-30T25:61:61Z"),
        json!("2026-03-14T09:12:00.Z"),
        json!("9999-12-31T23:59:60.999999999+23:59"),
        json!([]),
        json!({}),
        json!([{}]),
        json!("x".repeat(300)),
        json!("𝄞".repeat(30)),
    ])
}

#[derive(Debug, Clone)]
enum JsonEdit {
    Set(Index, Value),
    Remove(Index),
    Rename(Index, &'static str),
    /// The channel list repeated up to `n` entries (past the 64-channel limit, too).
    Channels(usize),
    /// A value wrapped in `depth` arrays.
    Nest(Index, usize),
}

fn json_edit() -> impl Strategy<Value = JsonEdit> {
    prop_oneof![
        6 => (any::<Index>(), json_extreme()).prop_map(|(i, v)| JsonEdit::Set(i, v)),
        2 => any::<Index>().prop_map(JsonEdit::Remove),
        1 => (any::<Index>(), select(vec!["name", "scale", "channels", "format", "x", "", "\u{0}"]))
            .prop_map(|(i, k)| JsonEdit::Rename(i, k)),
        1 => select(vec![0usize, 1, 2, 63, 64, 65, 200]).prop_map(JsonEdit::Channels),
        1 => (any::<Index>(), select(vec![1usize, 5, 127, 200]))
            .prop_map(|(i, d)| JsonEdit::Nest(i, d)),
    ]
}

fn apply_json(mut v: Value, edits: &[JsonEdit]) -> Value {
    for e in edits {
        let mut all = Vec::new();
        paths(&v, &mut Vec::new(), &mut all);
        match e {
            JsonEdit::Set(i, x) => {
                if let Some(t) = get_mut(&mut v, &all[pos(i, all.len())]) {
                    *t = x.clone();
                }
            }
            JsonEdit::Remove(i) | JsonEdit::Rename(i, _) => {
                let p = &all[pos(i, all.len())];
                let Some((last, parent)) = p.split_last() else {
                    continue;
                };
                let Some(parent) = get_mut(&mut v, parent) else {
                    continue;
                };
                match (parent, last) {
                    (Value::Object(o), Step::Key(k)) => {
                        if let Some(x) = o.remove(k)
                            && let JsonEdit::Rename(_, to) = e
                        {
                            o.insert((*to).to_owned(), x);
                        }
                    }
                    (Value::Array(a), Step::At(k)) if *k < a.len() => {
                        a.remove(*k);
                    }
                    _ => {}
                }
            }
            JsonEdit::Channels(n) => {
                if let Some(Value::Array(a)) = v.get_mut("channels") {
                    let one = a.first().cloned().unwrap_or(Value::Null);
                    let mut list: Vec<Value> = a.iter().cloned().cycle().take(*n).collect();
                    if list.is_empty() && *n > 0 {
                        list = vec![one; *n];
                    }
                    for (k, c) in list.iter_mut().enumerate() {
                        if let Some(o) = c.as_object_mut() {
                            o.insert("name".into(), json!(format!("c{k}")));
                        }
                    }
                    *a = list;
                }
            }
            JsonEdit::Nest(i, depth) => {
                if let Some(t) = get_mut(&mut v, &all[pos(i, all.len())]) {
                    for _ in 0..*depth {
                        *t = Value::Array(vec![t.take()]);
                    }
                }
            }
        }
    }
    v
}

/// `parse_trip` of `text` checked: a rejection is located; an accepted trip keeps the
/// format's rules and parses to itself once serialised.
fn trip_checked(text: &str) -> Result<Option<bundle::TripJson>, TestCaseError> {
    let files = Contents::from([("trip.json".to_owned(), text.as_bytes().to_vec())]);
    let mut w = Vec::new();
    match bundle::parse_trip(text, &mut w) {
        Ok(t) => {
            warnings_named(&w)?;
            prop_assert_eq!(t.format.as_str(), bundle::FORMAT);
            prop_assert!(!t.channels.is_empty() && t.channels.len() <= bundle::MAX_CHANNELS);
            prop_assert!(t.sample_rate_hz > 0);
            let mut names: Vec<&str> = t.channels.iter().map(|c| c.name.as_str()).collect();
            names.sort_unstable();
            names.dedup();
            prop_assert_eq!(names.len(), t.channels.len(), "duplicate channel names");
            #[allow(clippy::cast_possible_truncation)]
            let scales_ok = t.channels.iter().all(|c| {
                (c.scale as f32).is_normal()
                    && c.offset_m.is_finite()
                    && c.unit == "m/s^2"
                    && c.axle > 0
            });
            prop_assert!(scales_ok);
            // Valid stays valid: the parsed trip written out parses to itself.
            let again =
                serde_json::to_string(&t).map_err(|e| TestCaseError::fail(e.to_string()))?;
            let back = bundle::parse_trip(&again, &mut Vec::new());
            prop_assert_eq!(back.as_ref(), Ok(&t));
            Ok(Some(t))
        }
        Err(issues) => {
            check_rejection(&issues, &files)?;
            prop_assert!(issues.iter().all(|i| i.file == "trip.json"));
            Ok(None)
        }
    }
}

fn base_trip() -> Value {
    serde_json::from_str(&FixtureSpec::default().trip_json()).unwrap_or(Value::Null)
}

/// Bad values for each channel field, each certain to be refused.
fn bad_channel_value(field: &str) -> Vec<Value> {
    match field {
        "name" => vec![
            json!(""),
            json!("  "),
            json!(7),
            json!("a\u{0}b"),
            Value::Null,
        ],
        "axle" => vec![
            json!(0),
            json!(-1),
            json!(1.5),
            json!(4_294_967_296u64),
            json!("1"),
        ],
        "side" => vec![json!("Left"), json!(""), json!(1), json!("centre")],
        "axis" => vec![json!("longitudinal"), json!(null), json!([])],
        "offset_m" => vec![json!("1.25"), json!(null), json!({})],
        "unit" => vec![json!("g"), json!("m/s²"), json!("")],
        "scale" => vec![
            json!(0),
            json!(-0.0),
            json!(1e39),
            json!(-1e39),
            json!(1e-50),
            json!("1"),
        ],
        _ => vec![],
    }
}

/// A trip.json with JSON edits, written compact or pretty, then text edits: never a
/// panic, a located refusal or a valid trip (the unedited one is valid).
fn trip_edited(je: &[JsonEdit], te: &[TextEdit], pretty: bool) -> Result<(), TestCaseError> {
    let v = apply_json(base_trip(), je);
    let s = if pretty {
        serde_json::to_string_pretty(&v)
    } else {
        serde_json::to_string(&v)
    }
    .map_err(|e| TestCaseError::fail(e.to_string()))?;
    let b = apply_text(s.into_bytes(), te);
    let accepted = trip_checked(&String::from_utf8_lossy(&b))?;
    if je.is_empty() && te.is_empty() {
        prop_assert!(accepted.is_some(), "the unedited trip was refused");
    }
    Ok(())
}

/// A certainly bad value in field `field` of channel `i` of `n` is refused at that path.
fn bad_channel_field_is_named(
    n: usize,
    i: usize,
    field: &str,
    which: &Index,
) -> Result<(), TestCaseError> {
    let mut v: Value = serde_json::from_str(&trip_json(n, 500, 1.0))
        .map_err(|e| TestCaseError::fail(e.to_string()))?;
    let bad = bad_channel_value(field);
    v["channels"][i][field] = bad[pos(which, bad.len())].clone();
    let text = v.to_string();
    prop_assert!(trip_checked(&text)?.is_none(), "accepted: {}", text);
    let issues = bundle::parse_trip(&text, &mut Vec::new())
        .err()
        .unwrap_or_default();
    let path = format!("channels[{i}].{field}");
    prop_assert!(
        issues
            .iter()
            .any(|x| x.at == Location::Field { path: path.clone() }),
        "{} not named: {:#?}",
        path,
        issues
    );
    Ok(())
}

proptest! {
    #![proptest_config(config(2048))]

    #[test]
    fn trip_of_arbitrary_text(text in any::<String>()) {
        let _verdict = trip_checked(&text)?;
    }

    /// Fields set to extremes, removed, renamed, nested 200 deep, the channel list grown
    /// past the limit; then text edits (`1e309`, …).
    #[test]
    fn trip_of_edited_documents(
        je in vec(json_edit(), 0..4), te in vec(text_edit(), 0..3), pretty in any::<bool>(),
    ) {
        trip_edited(&je, &te, pretty)?;
    }

    #[test]
    fn a_bad_channel_field_is_refused_at_its_path(
        n in 1usize..=6, at in any::<Index>(), field in select(TRIP_CHANNEL.to_vec()),
        which in any::<Index>(),
    ) {
        bad_channel_field_is_named(n, pos(&at, n), field, &which)?;
    }
}

// ================================================================ position.csv and defects.csv

fn positions_checked(b: &[u8]) -> Result<Option<Vec<bundle::Fix>>, TestCaseError> {
    let files = Contents::from([("position.csv".to_owned(), b.to_vec())]);
    let mut w = Vec::new();
    match bundle::parse_positions(b, &mut w) {
        Ok(f) => {
            warnings_named(&w)?;
            prop_assert!(!f.is_empty());
            prop_assert!(f.windows(2).all(|p| p[0].t_s < p[1].t_s));
            prop_assert!(f.iter().all(|x| x.t_s.is_finite()
                && x.chainage_m.is_finite()
                && x.speed_m_s >= 0.0
                && !x.line.is_empty()
                && x.lat_deg.is_none_or(|l| l.abs() <= 90.0)
                && x.lon_deg.is_none_or(|l| l.abs() <= 180.0)));
            Ok(Some(f))
        }
        Err(issues) => {
            check_rejection(&issues, &files)?;
            prop_assert!(
                issues.len() <= 1001,
                "{} findings: the cap is 1000",
                issues.len()
            );
            Ok(None)
        }
    }
}

fn defects_checked(b: &[u8]) -> Result<Option<Vec<bundle::Defect>>, TestCaseError> {
    let files = Contents::from([("defects.csv".to_owned(), b.to_vec())]);
    let mut w = Vec::new();
    match bundle::parse_defects(b, &mut w) {
        Ok(d) => {
            warnings_named(&w)?;
            let mut ids: Vec<&str> = d.iter().map(|x| x.id.as_str()).collect();
            ids.sort_unstable();
            ids.dedup();
            prop_assert_eq!(ids.len(), d.len(), "duplicate ids accepted");
            // Geometry is positive millimetres (5e-324 mm is 0 m once divided).
            let geometry_ok = |x: &bundle::Defect| {
                [x.depth_m, x.length_m, x.width_m]
                    .iter()
                    .all(|g| g.is_none_or(|g| g >= 0.0 && g.is_finite()))
            };
            prop_assert!(d.iter().all(|x| x.chainage_m.is_finite()
                && (x.severity.is_some() == (x.kind == bundle::DefectKind::Squat))
                && geometry_ok(x)));
            Ok(Some(d))
        }
        Err(issues) => {
            check_rejection(&issues, &files)?;
            prop_assert!(
                issues.len() <= 1001,
                "{} findings: the cap is 1000",
                issues.len()
            );
            Ok(None)
        }
    }
}

/// One generated position row: t step, line, km, speed, track, lat, lon.
type Row = (
    f64,
    &'static str,
    f64,
    f64,
    Option<u8>,
    Option<f64>,
    Option<f64>,
);

fn position_row() -> impl Strategy<Value = Row> {
    (
        select(vec![0.001, 0.1, 0.25, 1.0, 7.5]),
        select(vec!["5510", "5510", "1", "A-7"]),
        -1000.0f64..1000.0,
        0.0f64..400.0,
        proptest::option::of(0u8..9),
        proptest::option::of(-90.0f64..=90.0),
        proptest::option::of(-180.0f64..=180.0),
    )
}

/// A fault planted in one row, with the column it must be reported at.
#[derive(Debug, Clone, Copy)]
enum RowFault {
    NotIncreasing,
    NegativeSpeed,
    BadNumber(usize, &'static str),
    EmptyLine,
    BadLat,
    FieldCount(bool),
    Control,
    /// A finite km whose metres are not (f64::MAX km).
    HugeKm,
}

fn row_fault() -> impl Strategy<Value = RowFault> {
    prop_oneof![
        Just(RowFault::NotIncreasing),
        Just(RowFault::NegativeSpeed),
        (
            select(vec![0usize, 2, 3]),
            select(vec![
                "NaN", "inf", "-inf", "1e309", "-1e309", "1e999", "abc", "", "0x10", "1_0"
            ])
        )
            .prop_map(|(c, t)| RowFault::BadNumber(c, t)),
        Just(RowFault::EmptyLine),
        Just(RowFault::BadLat),
        any::<bool>().prop_map(RowFault::FieldCount),
        Just(RowFault::Control),
        Just(RowFault::HugeKm),
    ]
}

/// A generated position log: rows, the columns in file order (indices into
/// [`POSITION_COLUMNS`]), and at most one planted fault `(row, fault)`.
#[derive(Debug, Clone)]
struct PositionLog {
    rows: Vec<Row>,
    columns: Vec<usize>,
    fault: Option<(usize, RowFault)>,
}

fn position_log() -> impl Strategy<Value = PositionLog> {
    (
        vec(position_row(), 1..40),
        Just((0..7).collect::<Vec<usize>>()).prop_shuffle(),
        any::<bool>(),
        proptest::option::of((any::<Index>(), row_fault())),
    )
        .prop_map(|(rows, order, optional, fault)| {
            let fault = fault.and_then(|(i, f)| {
                let k = pos(&i, rows.len());
                match f {
                    // A repeated t needs a previous row.
                    RowFault::NotIncreasing if k == 0 => (rows.len() > 1).then_some((1, f)),
                    // Without the optional columns there is no latitude to break.
                    RowFault::BadLat if !optional => Some((k, RowFault::EmptyLine)),
                    _ => Some((k, f)),
                }
            });
            PositionLog {
                columns: order.into_iter().filter(|&c| optional || c < 4).collect(),
                rows,
                fault,
            }
        })
}

impl PositionLog {
    /// The CSV text, each valid row's t, and the column the fault must be named at.
    fn csv(&self) -> (String, Vec<f64>, Option<&'static str>) {
        let head: Vec<&str> = self.columns.iter().map(|&c| POSITION_COLUMNS[c]).collect();
        let mut csv = head.join(",") + "\n";
        let (mut t, mut ts, mut column) = (0.0, Vec::new(), None);
        for (k, r) in self.rows.iter().enumerate() {
            let prev = t;
            t += r.0;
            let text = |x: Option<String>| x.unwrap_or_default();
            let mut v: Vec<String> = vec![
                format!("{t}"),
                r.1.to_owned(),
                format!("{}", r.2),
                format!("{}", r.3),
                text(r.4.map(|x| x.to_string())),
                text(r.5.map(|x| x.to_string())),
                text(r.6.map(|x| x.to_string())),
            ];
            let mut count: Option<bool> = None;
            match self.fault {
                Some((fk, f)) if fk == k => {
                    let (i, value, col): (usize, String, Option<&'static str>) = match f {
                        RowFault::NotIncreasing => (0, format!("{prev}"), Some("t_s")),
                        RowFault::NegativeSpeed => {
                            (3, format!("-{}", r.3 + 0.5), Some("speed_kmh"))
                        }
                        RowFault::BadNumber(c, tok) => {
                            (c, tok.to_owned(), Some(POSITION_COLUMNS[c]))
                        }
                        RowFault::EmptyLine => (1, String::new(), Some("line")),
                        RowFault::BadLat => (5, "90.5".to_owned(), Some("lat")),
                        RowFault::Control => (1, "55\u{1}10".to_owned(), Some("line")),
                        RowFault::HugeKm => (2, "-1.7976931348623157e308".to_owned(), Some("km")),
                        RowFault::FieldCount(more) => {
                            count = Some(more);
                            (0, v[0].clone(), None)
                        }
                    };
                    v[i] = value;
                    column = col;
                }
                _ => ts.push(t),
            }
            let mut fields: Vec<String> = self.columns.iter().map(|&c| v[c].clone()).collect();
            match count {
                Some(true) => fields.push("x".into()),
                Some(false) => {
                    fields.pop();
                }
                None => {}
            }
            csv.push_str(&fields.join(","));
            csv.push('\n');
        }
        (csv, ts, column)
    }
}

/// Truth: without a fault the log parses to exactly its rows (SI units); with one, it
/// is refused with findings on the fault's line only, one at its column.
fn generated_positions_checked(log: &PositionLog) -> Result<(), TestCaseError> {
    let (csv, ts, column) = log.csv();
    match (log.fault, positions_checked(csv.as_bytes())?) {
        (None, Some(fixes)) => {
            prop_assert_eq!(fixes.len(), log.rows.len());
            let optional = log.columns.len() == 7;
            for ((f, r), t) in fixes.iter().zip(&log.rows).zip(&ts) {
                prop_assert!((f.t_s - t).abs() <= 1e-12 * t.abs().max(1.0));
                let m = r.2 * 1000.0;
                prop_assert!((f.chainage_m - m).abs() <= 1e-9 * m.abs().max(1.0));
                prop_assert!((f.speed_m_s - r.3 / 3.6).abs() <= 1e-12 * r.3.max(1.0));
                prop_assert_eq!(f.line.as_str(), r.1);
                if optional {
                    prop_assert_eq!(f.track.clone(), r.4.map(|x| x.to_string()));
                    prop_assert_eq!(f.lat_deg, r.5);
                    prop_assert_eq!(f.lon_deg, r.6);
                }
            }
        }
        (None, None) => return Err(TestCaseError::fail(format!("valid log refused:\n{csv}"))),
        (Some(_), Some(_)) => {
            return Err(TestCaseError::fail(format!(
                "a planted fault was accepted:\n{csv}"
            )));
        }
        (Some((k, f)), None) => {
            let issues = bundle::parse_positions(csv.as_bytes(), &mut Vec::new())
                .err()
                .unwrap_or_default();
            let line = k as u64 + 2;
            let at = Location::Row {
                line,
                column: column.map(str::to_owned),
            };
            prop_assert!(
                issues
                    .iter()
                    .all(|i| matches!(i.at, Location::Row { line: l, .. } if l == line)),
                "{:?} on line {}: {:#?}",
                f,
                line,
                issues
            );
            prop_assert!(
                issues.iter().any(|i| i.at == at),
                "{:?} not at {:?}: {:#?}",
                f,
                at,
                issues
            );
        }
    }
    Ok(())
}

/// One generated defect row: kind, severity (for squats), rail, km, depth.
type DefectRow = (&'static str, &'static str, &'static str, f64, Option<f64>);

/// Generated defects, with at most one planted fault `(row, which)`.
#[derive(Debug, Clone)]
struct DefectList {
    rows: Vec<DefectRow>,
    fault: Option<(usize, usize)>,
}

fn defect_list() -> impl Strategy<Value = DefectList> {
    let row = (
        select(vec!["squat", "weld", "insulated_joint", "other"]),
        select(vec!["light", "moderate", "severe"]),
        select(vec!["left", "right"]),
        -100.0f64..100.0,
        proptest::option::of(0.01f64..50.0),
    );
    (
        vec(row, 1..30),
        proptest::option::of((any::<Index>(), 0usize..7)),
    )
        .prop_map(|(rows, fault)| DefectList {
            fault: fault.map(|(i, f)| (pos(&i, rows.len()), f)),
            rows,
        })
}

impl DefectList {
    /// The CSV text and the column the fault must be named at.
    fn csv(&self) -> (String, &'static str) {
        let mut csv = String::from("id,line,km,rail,kind,severity,depth_mm,length_mm,width_mm\n");
        let mut column = "";
        for (k, (kind, sev, rail, km, depth)) in self.rows.iter().enumerate() {
            let severity = if *kind == "squat" { *sev } else { "" };
            let mut v: Vec<String> = vec![
                format!("D{k}"),
                "5510".into(),
                format!("{km}"),
                (*rail).into(),
                (*kind).into(),
                severity.into(),
                depth.map(|x| x.to_string()).unwrap_or_default(),
                String::new(),
                String::new(),
            ];
            if let Some((_, f)) = self.fault.filter(|(fk, _)| *fk == k) {
                let (i, value, col) = match f {
                    0 if k > 0 => (0, "D0".to_owned(), "id"),
                    0 => (0, String::new(), "id"),
                    1 if *kind == "squat" => (5, String::new(), "severity"),
                    1 => (5, "light".to_owned(), "severity"),
                    2 => (3, "middle".to_owned(), "rail"),
                    3 => (4, "crack".to_owned(), "kind"),
                    4 => (
                        7,
                        ["0", "-1", "NaN", "inf", "x", "1e309"][k % 6].to_owned(),
                        "length_mm",
                    ),
                    5 => (
                        2,
                        ["1e309", "1.7976931348623157e308"][k % 2].to_owned(),
                        "km",
                    ),
                    _ => (0, format!("D\u{7f}{k}"), "id"),
                };
                v[i] = value;
                column = col;
            }
            csv.push_str(&v.join(","));
            csv.push('\n');
        }
        (csv, column)
    }
}

/// Truth: without a fault the defects parse to exactly their rows; with one, the
/// refusal names the fault's row and column.
fn generated_defects_checked(list: &DefectList) -> Result<(), TestCaseError> {
    let (csv, column) = list.csv();
    match (list.fault, defects_checked(csv.as_bytes())?) {
        (None, Some(d)) => {
            prop_assert_eq!(d.len(), list.rows.len());
            for (x, (kind, _, rail, km, depth)) in d.iter().zip(&list.rows) {
                let m = km * 1000.0;
                prop_assert!((x.chainage_m - m).abs() <= 1e-9 * m.abs().max(1.0));
                prop_assert_eq!(serde_json::to_value(x.kind).ok(), Some(json!(kind)));
                prop_assert_eq!(serde_json::to_value(x.rail).ok(), Some(json!(rail)));
                prop_assert_eq!(x.depth_m.is_some(), depth.is_some());
                if let (Some(d), Some(mm)) = (x.depth_m, depth) {
                    prop_assert!((d - mm / 1000.0).abs() <= 1e-15 * mm);
                }
            }
        }
        (None, None) => {
            return Err(TestCaseError::fail(format!(
                "valid defects refused:\n{csv}"
            )));
        }
        (Some(_), Some(_)) => {
            return Err(TestCaseError::fail(format!(
                "a planted fault was accepted:\n{csv}"
            )));
        }
        (Some((k, _)), None) => {
            let issues = bundle::parse_defects(csv.as_bytes(), &mut Vec::new())
                .err()
                .unwrap_or_default();
            let at = Location::Row {
                line: k as u64 + 2,
                column: Some(column.to_owned()),
            };
            prop_assert!(
                issues.iter().any(|i| i.at == at),
                "not at {:?}: {:#?}\n{}",
                at,
                issues,
                csv
            );
        }
    }
    Ok(())
}

const POSITION_HEADER: &[u8] = b"t_s,line,km,speed_kmh,track,lat,lon\n";
const DEFECTS_HEADER: &[u8] = b"id,line,km,rail,kind,severity,depth_mm,length_mm,width_mm\n";

proptest! {
    #![proptest_config(config(2048))]

    /// Arbitrary bytes, also under a valid header.
    #[test]
    fn positions_of_arbitrary_bytes(header in any::<bool>(), b in vec(any::<u8>(), 0..400)) {
        let head = if header { POSITION_HEADER } else { b"" };
        let _verdict = positions_checked(&[head, &b].concat())?;
    }

    #[test]
    fn defects_of_arbitrary_bytes(header in any::<bool>(), b in vec(any::<u8>(), 0..400)) {
        let head = if header { DEFECTS_HEADER } else { b"" };
        let _verdict = defects_checked(&[head, &b].concat())?;
    }

    /// The fixture's files with extremes in place of numbers and names, swapped fields
    /// and lines, long runs, byte edits.
    #[test]
    fn positions_of_edited_files(te in text_edits()) {
        let csv = small_spec(SampleFormat::Float32, false, 2, 1).position_csv();
        let _verdict = positions_checked(&apply_text(csv.into_bytes(), &te))?;
    }

    #[test]
    fn defects_of_edited_files(te in text_edits()) {
        let csv = FixtureSpec::default().defects_csv();
        let _verdict = defects_checked(&apply_text(csv.into_bytes(), &te))?;
    }

    /// Columns in any order, the optional ones present or not.
    #[test]
    fn generated_positions_parse_and_a_planted_fault_is_found_at_its_row(log in position_log()) {
        generated_positions_checked(&log)?;
    }

    /// Faults: a duplicate or empty id, severity on a weld or none on a squat, a bad
    /// rail, kind, length or km, a control character in an id.
    #[test]
    fn generated_defects_parse_and_a_planted_fault_is_found_at_its_row(list in defect_list()) {
        generated_defects_checked(&list)?;
    }
}

// ================================================================ tar

/// A field of a ustar header: (offset, width).
const TAR_FIELDS: [(usize, usize); 9] = [
    (0, 100),   // name
    (100, 8),   // mode
    (124, 12),  // size
    (136, 12),  // mtime
    (156, 1),   // type flag
    (157, 100), // link name
    (257, 8),   // magic + version
    (345, 155), // prefix
    (108, 8),   // uid
];

/// Values for tar header fields: octal numbers of every size, base-256 (positive and
/// negative), garbage, paths that escape.
fn tar_value() -> impl Strategy<Value = Vec<u8>> {
    select(vec![
        b"77777777777\0".to_vec(),
        b"00000000000\0".to_vec(),
        b"00000000001\0".to_vec(),
        b"-0000000001\0".to_vec(),
        b"99999999999\0".to_vec(),
        b"           \0".to_vec(),
        b"\0".to_vec(),
        b"0".to_vec(),
        b"x".to_vec(),
        b"2".to_vec(),
        b"5".to_vec(),
        b"L".to_vec(),
        b"K".to_vec(),
        b"x".to_vec(),
        b"g".to_vec(),
        b"S".to_vec(),
        b"7".to_vec(),
        b"ustar\x0000".to_vec(),
        b"ustar  \0".to_vec(),
        [
            &[0x80u8][..],
            &[0; 3],
            &[0x7F, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF],
        ]
        .concat(),
        [&[0x80u8][..], &[0; 7], &[0x10, 0, 0, 0]].concat(),
        [0xFFu8; 12].to_vec(),
        [&[0x80u8][..], &[0xFF; 11]].concat(),
        b"b/../../etc/passwd\0".to_vec(),
        b"/abs\0".to_vec(),
        b"b/aba.wav\0".to_vec(),
        b"b/trip.json\0".to_vec(),
        b"b\\x\0".to_vec(),
        b"b/\x01\0".to_vec(),
        b"\xff\xfe/x\0".to_vec(),
        vec![b'a'; 100],
        b"b\0".to_vec(),
        b"\0".to_vec(),
    ])
}

/// Offsets of the headers of `ustar`'s output (walking sizes as written).
fn header_offsets(tar: &[u8]) -> Vec<usize> {
    let mut out = Vec::new();
    let mut at = 0;
    while at + 512 <= tar.len() && tar[at..at + 512].iter().any(|&b| b != 0) {
        out.push(at);
        let size = std::str::from_utf8(&tar[at + 124..at + 135])
            .ok()
            .and_then(|s| usize::from_str_radix(s, 8).ok())
            .unwrap_or(0);
        at += 512 + size.div_ceil(512) * 512;
    }
    out
}

/// Rewrites the checksum of the header at `at` (so that edits reach past it).
fn fix_checksum(tar: &mut [u8], at: usize) {
    let h = &mut tar[at..at + 512];
    h[148..156].copy_from_slice(b"        ");
    let sum: u32 = h.iter().map(|&b| u32::from(b)).sum();
    h[148..156].copy_from_slice(format!("{sum:06o}\0 ").as_bytes());
}

/// Each file of a tar as the tar source reads it (for the location oracle), plus the
/// tar itself.
fn tar_contents(tar: &[u8]) -> Contents {
    let mut files = Contents::from([(TAR_FILE.to_owned(), tar.to_vec())]);
    if let Ok(mut src) = TarSource::new(Cursor::new(tar)) {
        for n in src.list() {
            let mut b = Vec::new();
            if let Ok(mut r) = src.open(&n) {
                let _ = r.read_to_end(&mut b);
            }
            files.insert(n, b);
        }
    }
    files
}

/// `validate_tar` checked like `validate_checked`.
fn tar_checked(tar: &[u8]) -> Result<Result<bundle::ValidatedBundle, Vec<Issue>>, TestCaseError> {
    let files = tar_contents(tar);
    match TarSource::new(Cursor::new(tar)) {
        Ok(mut src) => validate_checked(&mut src, &files),
        Err(BundleError::Invalid(e)) => {
            check_rejection(&e.errors, &files)?;
            prop_assert!(e.errors.iter().all(|i| i.file == TAR_FILE));
            Ok(Err(e.errors))
        }
        Err(e) => Err(TestCaseError::fail(format!("not a verdict: {e}"))),
    }
}

/// A header field of one entry of a tar set to a value (the checksum fixed, or not).
#[derive(Debug, Clone)]
struct TarFieldEdit {
    entry: Index,
    field: (usize, usize),
    value: Vec<u8>,
    fix_checksum: bool,
}

fn tar_field_edit() -> impl Strategy<Value = TarFieldEdit> {
    (
        any::<Index>(),
        select(TAR_FIELDS.to_vec()),
        tar_value(),
        proptest::bool::weighted(0.9),
    )
        .prop_map(|(entry, field, value, fix_checksum)| TarFieldEdit {
            entry,
            field,
            value,
            fix_checksum,
        })
}

impl TarFieldEdit {
    fn apply(&self, tar: &mut [u8]) {
        let heads = header_offsets(tar);
        let at = heads[pos(&self.entry, heads.len())];
        let (off, width) = self.field;
        let n = self.value.len().min(width);
        tar[at + off..at + off + n].copy_from_slice(&self.value[..n]);
        if self.fix_checksum {
            fix_checksum(tar, at);
        }
    }
}

/// Valid stays valid: a field that does not matter (mode, owner, mtime) set to another
/// valid octal value, the checksum fixed, and the tar still validates to the folder's
/// digest.
fn tar_with_an_irrelevant_field_changed(
    entry: &Index,
    (off, width): (usize, usize),
    value: u32,
) -> Result<(), TestCaseError> {
    let m = small_spec(SampleFormat::Pcm16, false, 2, 2).build();
    let digest = bundle::validate_bundle(&mut m.clone(), |_, _| Ok(()))
        .map(|b| b.digest)
        .map_err(|e| TestCaseError::fail(e.to_string()))?;
    let mut tar = tar_of(&m, "b");
    let heads = header_offsets(&tar);
    let at = heads[pos(entry, heads.len())];
    let octal = format!("{:0w$o}\0", value & 0o777_7777, w = width - 1);
    tar[at + off..at + off + width].copy_from_slice(octal.as_bytes());
    fix_checksum(&mut tar, at);
    let v = tar_checked(&tar)?.map_err(|e| TestCaseError::fail(format!("refused: {e:#?}")))?;
    prop_assert_eq!(v.digest, digest);
    Ok(())
}

/// A tar cut inside the data of its last entry (whichever file that is) is refused at
/// that entry: the file would be short, and a CSV cut at a row boundary would pass
/// with rows missing.
fn tar_cut_inside_an_entry(last: &str, cut: &Index) -> Result<(), TestCaseError> {
    let m = small_spec(SampleFormat::Pcm16, false, 2, 1).build();
    let mut entries = vec![TarEntry {
        path: "b/".into(),
        kind: b'5',
        data: vec![],
    }];
    entries.extend(
        m.files
            .iter()
            .filter(|(n, _)| *n != last)
            .map(|(n, d)| TarEntry::file(&format!("b/{n}"), d.clone())),
    );
    entries.push(TarEntry::file(&format!("b/{last}"), m.files[last].clone()));
    let tar = ustar(&entries);
    let head = *header_offsets(&tar)
        .last()
        .ok_or_else(|| TestCaseError::fail("no headers"))?;
    let tar = tar[..head + 512 + pos(cut, m.files[last].len())].to_vec();
    let issues = tar_checked(&tar)?
        .err()
        .ok_or_else(|| TestCaseError::fail(format!("{last} cut, accepted")))?;
    let at = Location::Offset {
        offset: head as u64,
    };
    prop_assert!(
        issues.iter().any(|i| i.file == TAR_FILE && i.at == at),
        "the cut entry at {} not named: {:#?}",
        head,
        issues
    );
    Ok(())
}

/// Names a file may be renamed to: segments right and wrong, the other files, extras.
const RENAMES: [&str; 14] = [
    "aba.wav",
    "aba-001.wav",
    "aba-000.wav",
    "aba-1.wav",
    "aba-0001.wav",
    "aba-002.wav",
    "aba-004.wav",
    "trip.json",
    "position.csv",
    "defects.csv",
    "aba-.wav",
    "abab.wav",
    "sub/trip.json",
    "x.txt",
];

/// A bundle with one file text-edited and one (maybe another) renamed or copied: a
/// located refusal or a consistent acceptance, and the same verdict and digest as a
/// tar when `as_tar`.
fn bundle_with_edited_files(
    s: &FixtureSpec,
    which: &Index,
    te: &[TextEdit],
    rename: Option<&(Index, &str, bool)>,
    as_tar: bool,
) -> Result<(), TestCaseError> {
    let mut m = s.build();
    let names: Vec<String> = m.files.keys().cloned().collect();
    let name = names[pos(which, names.len())].clone();
    let b = m.files[&name].clone();
    m.insert(name, apply_text(b, te));
    if let Some((i, to, copy)) = rename {
        let from = &names[pos(i, names.len())];
        let data = if *copy {
            m.files[from].clone()
        } else {
            m.files.remove(from).unwrap_or_default()
        };
        m.insert(*to, data);
    }
    let files = m.files.clone();
    let folder = validate_checked(&mut m.clone(), &files)?;
    if let Ok(v) = &folder {
        check_accepted(v, &files)?;
    }
    if as_tar {
        let via_tar = tar_checked(&tar_of(&m, "b"))?.ok().map(|b| b.digest);
        let folder = folder.ok().map(|b| b.digest);
        prop_assert_eq!(folder, via_tar, "the tar and the folder disagree");
    }
    Ok(())
}

proptest! {
    #![proptest_config(config(1024))]

    /// Arbitrary bytes, also after a valid first header.
    #[test]
    fn tar_of_arbitrary_bytes(first in any::<bool>(), b in vec(any::<u8>(), 0..1600)) {
        let dir = TarEntry { path: "b/".into(), kind: b'5', data: vec![] };
        let head = if first { ustar(&[dir])[..512].to_vec() } else { Vec::new() };
        let _verdict = tar_checked(&[&head[..], &b].concat())?;
    }

    /// A valid bundle's tar with header fields set to extremes (the checksum fixed,
    /// mostly, so that the edit gets past it), then byte edits.
    #[test]
    fn tar_of_edited_headers(s in spec(), field in tar_field_edit(), edits in vec(edit(), 0..2)) {
        let mut tar = tar_of(&s.build(), "b");
        field.apply(&mut tar);
        let _verdict = tar_checked(&apply(tar, &edits))?;
    }

    #[test]
    fn tar_with_irrelevant_fields_changed_validates_like_the_folder(
        entry in any::<Index>(),
        field in select(vec![(100usize, 8usize), (108, 8), (116, 8), (136, 12)]),
        value in any::<u32>(),
    ) {
        tar_with_an_irrelevant_field_changed(&entry, field, value)?;
    }

    #[test]
    fn a_tar_cut_inside_an_entry_is_refused_at_it(
        last in select(vec!["defects.csv", "position.csv", "trip.json", "aba.wav"]),
        cut in any::<Index>(),
    ) {
        tar_cut_inside_an_entry(last, &cut)?;
    }

    #[test]
    fn bundles_with_edited_files(
        s in spec(), which in any::<Index>(), te in text_edits(),
        rename in proptest::option::of((any::<Index>(), select(RENAMES.to_vec()), any::<bool>())),
        as_tar in proptest::bool::weighted(0.25),
    ) {
        bundle_with_edited_files(&s, &which, &te, rename.as_ref(), as_tar)?;
    }
}

// ================================================================ the corpus

/// Peak virtual memory of this process, bytes (Linux; `None` elsewhere).
fn vm_peak() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let kb: u64 = s
        .lines()
        .find_map(|l| l.strip_prefix("VmPeak:"))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    Some(kb * 1024)
}

fn corpus_dir() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fuzz-corpus")
}

/// Runs `input` as the file `name` (which selects the parser): directly through its
/// parser, and inside an otherwise valid bundle. Returns the bundle's findings.
fn run_corpus_input(name: &str, input: &[u8]) -> Result<Vec<Issue>, TestCaseError> {
    let spec = small_spec(SampleFormat::Float32, false, 2, 1);
    let (role, mut m) = match name.split('-').next() {
        Some("wav") => {
            let files = Contents::from([("aba.wav".to_owned(), input.to_vec())]);
            if let Err(i) = bundle::read_wav_format("aba.wav", input) {
                check_rejection(&[i], &files)?;
            }
            let mut m = spec.build();
            m.insert("aba.wav", input.to_vec());
            ("aba.wav", m)
        }
        Some("trip") => {
            if let Ok(t) = std::str::from_utf8(input) {
                prop_assert!(trip_checked(t)?.is_none(), "{} accepted", name);
            }
            let mut m = spec.build();
            m.insert("trip.json", input.to_vec());
            ("trip.json", m)
        }
        Some("position") => {
            prop_assert!(positions_checked(input)?.is_none(), "{} accepted", name);
            let mut m = spec.build();
            m.insert("position.csv", input.to_vec());
            ("position.csv", m)
        }
        Some("defects") => {
            prop_assert!(defects_checked(input)?.is_none(), "{} accepted", name);
            let mut m = spec.build();
            m.insert("defects.csv", input.to_vec());
            ("defects.csv", m)
        }
        Some("tar") => {
            return tar_checked(input)?
                .err()
                .ok_or_else(|| TestCaseError::fail(format!("{name} accepted")));
        }
        _ => {
            return Err(TestCaseError::fail(format!(
                "{name}: no parser for this name"
            )));
        }
    };
    let files = m.files.clone();
    let issues = validate_checked(&mut m, &files)?
        .err()
        .ok_or_else(|| TestCaseError::fail(format!("{name} accepted in a bundle")))?;
    prop_assert!(
        issues.iter().any(|i| i.file == role),
        "{}: nothing about {}: {:#?}",
        name,
        role,
        issues
    );
    Ok(issues)
}

/// Inputs too large to commit, made here: a 1 MB CSV line, a trip.json nested 10 000
/// deep, a tar whose GNU long name is larger than any header needs.
fn generated_corpus() -> Vec<(String, Vec<u8>)> {
    let mut v = Vec::new();
    let mut csv = b"t_s,line,km,speed_kmh\n0,5510,1.0,80\n1,5510,".to_vec();
    csv.extend(std::iter::repeat_n(b'9', 1 << 20));
    csv.extend_from_slice(b",80\n2,5510,1.0,80\n");
    v.push(("position-1mb-line.csv".to_owned(), csv));
    let deep = format!("{}{}", "[".repeat(10_000), "]".repeat(10_000));
    v.push(("trip-nested-10000.json".to_owned(), deep.into_bytes()));
    let deep_obj = format!(
        "{{\"format\":\"smw-trip/1\",\"notes\":{}0{}}}",
        "{\"a\":".repeat(10_000),
        "}".repeat(10_000)
    );
    v.push((
        "trip-nested-10000-objects.json".to_owned(),
        deep_obj.into_bytes(),
    ));
    v
}

/// Every file of `tests/fuzz-corpus/` (named `<parser>-<what>.<ext>`) and the generated
/// inputs are refused quickly with located findings, without a panic, and without the
/// process's memory growing anywhere near what their headers claim (4 GiB and more).
#[test]
fn corpus_inputs_are_refused_with_located_errors_quickly() {
    let mut inputs: Vec<(String, Vec<u8>)> = std::fs::read_dir(corpus_dir())
        .expect("tests/fuzz-corpus")
        .map(|e| {
            let p = e.expect("corpus entry").path();
            let name = p
                .file_name()
                .and_then(|n| n.to_str())
                .unwrap_or("")
                .to_owned();
            (name, std::fs::read(&p).expect("corpus file"))
        })
        .filter(|(n, _)| !n.ends_with(".md"))
        .collect();
    inputs.sort();
    let committed = inputs.len();
    assert!(committed >= 10, "the corpus has {committed} files");
    let total: usize = inputs.iter().map(|(_, b)| b.len()).sum();
    assert!(
        total < 200_000,
        "the corpus is {total} bytes: keep it small"
    );
    inputs.extend(generated_corpus());
    let before = vm_peak();
    for (name, input) in &inputs {
        let t0 = Instant::now();
        let issues = run_corpus_input(name, input).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert!(!issues.is_empty(), "{name}");
        let took = t0.elapsed();
        assert!(took < Duration::from_secs(5), "{name} took {took:?}");
    }
    if let (Some(a), Some(b)) = (before, vm_peak()) {
        // The claims are 4 GiB and more; the inputs a few MB.
        assert!(
            b.saturating_sub(a) < 1 << 30,
            "peak virtual memory grew by {} MB",
            (b - a) >> 20
        );
    }
}

/// A tar generated as it is read, holding nothing: a GNU long-name entry whose name is
/// `name_len` bytes of `a`, then the header of the file it names and the end blocks.
#[derive(Debug)]
struct LongNameTar {
    head: Vec<u8>,
    name_len: u64,
    tail: Vec<u8>,
    pos: u64,
}

impl LongNameTar {
    fn new(name_len: u64) -> Self {
        let mut head = ustar(&[TarEntry {
            path: "././@LongLink".into(),
            kind: b'L',
            data: vec![],
        }])[..512]
            .to_vec();
        head[124..136].copy_from_slice(format!("{name_len:011o}\0").as_bytes());
        fix_checksum(&mut head, 0);
        let tail = ustar(&[TarEntry::file("b/trip.json", "{}")]);
        Self {
            head,
            name_len,
            tail,
            pos: 0,
        }
    }

    fn len(&self) -> u64 {
        512 + self.name_len.div_ceil(512) * 512 + self.tail.len() as u64
    }
}

impl Read for LongNameTar {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let data_end = 512 + self.name_len;
        let tail_at = 512 + self.name_len.div_ceil(512) * 512;
        let p = self.pos;
        let n = if p < 512 {
            let k = buf.len().min(usize::try_from(512 - p).unwrap_or(0));
            buf[..k].copy_from_slice(&self.head[usize::try_from(p).unwrap_or(0)..][..k]);
            k
        } else if p < data_end {
            let k = buf
                .len()
                .min(usize::try_from(data_end - p).unwrap_or(usize::MAX));
            buf[..k].fill(b'a');
            k
        } else if p < tail_at {
            let k = buf.len().min(usize::try_from(tail_at - p).unwrap_or(0));
            buf[..k].fill(0);
            k
        } else if p < self.len() {
            let at = usize::try_from(p - tail_at).unwrap_or(usize::MAX);
            let k = buf.len().min(self.tail.len() - at);
            buf[..k].copy_from_slice(&self.tail[at..at + k]);
            k
        } else {
            0
        };
        self.pos += n as u64;
        Ok(n)
    }
}

impl std::io::Seek for LongNameTar {
    fn seek(&mut self, to: std::io::SeekFrom) -> std::io::Result<u64> {
        let target = match to {
            std::io::SeekFrom::Start(p) => i128::from(p),
            std::io::SeekFrom::End(d) => i128::from(self.len()) + i128::from(d),
            std::io::SeekFrom::Current(d) => i128::from(self.pos) + i128::from(d),
        };
        self.pos = u64::try_from(target).map_err(|_| std::io::Error::other("seek before start"))?;
        Ok(self.pos)
    }
}

/// Memory stays bounded whatever the archive holds: a GNU long name of 2 GiB (an
/// archive generated as it is read, so the test holds nothing) is refused at its
/// header, quickly, without the tar reader reading the name into memory.
#[test]
fn a_huge_gnu_long_name_is_refused_without_reading_it() {
    let src = LongNameTar::new(2 << 30);
    let before = vm_peak();
    let t0 = Instant::now();
    let r = TarSource::new(src);
    let took = t0.elapsed();
    let grown = before.zip(vm_peak()).map(|(a, b)| b.saturating_sub(a));
    assert!(
        grown.is_none_or(|g| g < 256 << 20),
        "peak virtual memory grew by {} MB",
        grown.unwrap_or(0) >> 20
    );
    assert!(took < Duration::from_secs(2), "took {took:?}");
    let Err(BundleError::Invalid(e)) = r else {
        panic!("not refused: {r:?}");
    };
    // Refused at the long name's header (and, as no entry could be read, empty).
    let first = &e.errors[0];
    assert_eq!(
        (first.file.as_str(), &first.at),
        (TAR_FILE, &Location::Offset { offset: 0 })
    );
    assert!(
        matches!(&first.reason, Reason::Unreadable { detail } if detail.contains("headers")),
        "{first:#?}"
    );
}

/// Time and memory stay bounded in the number of entries: 100 000 directory entries
/// (51 MB) are refused quickly (the folder's listing once took quadratic time).
#[test]
fn a_tar_of_very_many_entries_is_refused_quickly() {
    let mut entries = vec![TarEntry {
        path: "b/".into(),
        kind: b'5',
        data: vec![],
    }];
    entries.extend((0..100_000).map(|k| TarEntry {
        path: format!("b/d{k}/"),
        kind: b'5',
        data: vec![],
    }));
    let tar = ustar(&entries);
    let t0 = Instant::now();
    let r = TarSource::new(Cursor::new(&tar));
    let took = t0.elapsed();
    assert!(took < Duration::from_secs(3), "took {took:?}");
    let Err(BundleError::Invalid(e)) = r else {
        panic!("not refused");
    };
    let files = Contents::from([(TAR_FILE.to_owned(), tar.clone())]);
    check_rejection(&e.errors, &files).unwrap_or_else(|err| panic!("{err}"));
    assert!(
        e.errors.iter().any(
            |i| matches!(&i.reason, Reason::Unreadable { detail } if detail.contains("headers"))
        ),
        "{:#?}",
        e.errors
    );
}

/// Cost stays linear in a CSV header's columns, and the findings and warnings bounded:
/// 200 000 empty (so duplicate) columns, and 200 000 distinct unknown ones.
#[test]
fn csv_headers_of_very_many_columns_are_judged_in_linear_time_with_bounded_findings() {
    let n = 200_000;
    let extra: String = (0..n).map(|k| format!(",x{k}")).collect();
    let wide = format!("{}\n", ",".repeat(n));
    let position = (
        "t_s,line,km,speed_kmh",
        ["0,5510,1.0,80", "1,5510,1.0222,80"],
    );
    let defects = (
        "id,line,km,rail,kind",
        ["A,5510,1.0,left,weld", "B,5510,1.1,left,weld"],
    );
    for (file, (head, [r1, r2])) in [("position.csv", position), ("defects.csv", defects)] {
        let dup = format!("{head}{}\n{r1}\n", ",".repeat(n));
        let unknown = format!("{head}{extra}\n{r1}{wide}{r2}{wide}");
        for (what, csv, refused) in [("duplicate", dup, true), ("unknown", unknown, false)] {
            let t0 = Instant::now();
            let mut w = Vec::new();
            let r = if file == "position.csv" {
                bundle::parse_positions(csv.as_bytes(), &mut w).map(|_| ())
            } else {
                bundle::parse_defects(csv.as_bytes(), &mut w).map(|_| ())
            };
            let took = t0.elapsed();
            assert!(
                took < Duration::from_secs(3),
                "{what} {file}: took {took:?}"
            );
            let ignored = w
                .iter()
                .filter(|x| matches!(x.kind, bundle::WarningKind::IgnoredField { .. }))
                .count();
            assert!(ignored <= 21, "{what} {file}: {ignored} warnings");
            match r {
                Err(issues) => {
                    assert!(
                        refused,
                        "{what} {file}: {:#?}",
                        &issues[..3.min(issues.len())]
                    );
                    assert!(
                        issues.len() <= 1001,
                        "{what} {file}: {} findings",
                        issues.len()
                    );
                    let files = Contents::from([(file.to_owned(), csv.into_bytes())]);
                    check_rejection(&issues, &files)
                        .unwrap_or_else(|e| panic!("{what} {file}: {e}"));
                }
                Ok(()) => assert!(!refused, "{what} {file} accepted"),
            }
        }
    }
}
