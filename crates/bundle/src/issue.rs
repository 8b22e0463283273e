//! Validation findings: errors (the bundle is rejected) and warnings (stored
//! with the trip). Both serialise to JSON for RFC 9457 problem+json bodies.

use serde::Serialize;

/// Where in a file a finding is.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Location {
    /// The file as a whole.
    File,
    /// A JSON field, as a path such as `channels[2].side`.
    Field {
        /// JSON path of the field.
        path: String,
    },
    /// A CSV row: `line` is the 1-based line number in the file (the header
    /// is line 1); `column` names the offending column when there is one.
    Row {
        /// 1-based line number.
        line: u64,
        /// Column name, if the finding concerns one field.
        column: Option<String>,
    },
    /// A CSV header column.
    Column {
        /// Column name.
        column: String,
    },
    /// A sample of a WAV segment: `frame` counts from 0 within that segment.
    Sample {
        /// 0-based frame within the segment.
        frame: u64,
        /// 0-based WAV channel.
        channel: usize,
    },
    /// A byte offset in the file (WAV/tar structure).
    Offset {
        /// Byte offset from the start of the file.
        offset: u64,
    },
    /// A time range in seconds since the first WAV sample.
    Time {
        /// Start, s.
        start_s: f64,
        /// End, s.
        end_s: f64,
    },
}

/// Why a bundle is rejected.
#[derive(Debug, Clone, PartialEq, Serialize, thiserror::Error)]
#[serde(tag = "code", rename_all = "snake_case")]
pub enum Reason {
    /// A required file is absent.
    #[error("required file is missing")]
    MissingFile,
    /// The file could not be read from the source.
    #[error("file could not be read: {detail}")]
    Unreadable {
        /// The I/O error text.
        detail: String,
    },
    /// The file is not valid UTF-8 (JSON/CSV).
    #[error("file is not valid UTF-8")]
    NotUtf8,
    /// The file is not valid JSON.
    #[error("invalid JSON: {detail}")]
    Json {
        /// Parser message with line/column.
        detail: String,
    },
    /// A required field/column/value is absent or empty.
    #[error("required value is missing")]
    Missing,
    /// A value has the wrong type or is out of range.
    #[error("invalid value {found:?}: expected {expected}")]
    Invalid {
        /// The value as found (truncated).
        found: String,
        /// What is allowed.
        expected: String,
    },
    /// A name, id or text field holds a control character (NUL, ESC, …).
    #[error(
        "holds the control character {character} at character {at_char}: only printable text is allowed"
    )]
    ControlCharacter {
        /// The character, `U+XXXX`.
        character: String,
        /// Its 0-based character index in the value.
        at_char: u64,
    },
    /// `format` is not `smw-trip/1`.
    #[error("unknown format {found:?}, expected \"smw-trip/1\"")]
    UnknownFormat {
        /// The format found.
        found: String,
    },
    /// Two channels, defects or columns share a name.
    #[error("duplicate {what} {name:?}")]
    Duplicate {
        /// What is duplicated (channel name, defect id, column, tar entry).
        what: String,
        /// The duplicated name.
        name: String,
    },
    /// trip.json and a WAV segment disagree.
    #[error("{what} is {wav} in the WAV but {trip} in trip.json")]
    TripMismatch {
        /// `channel count` or `sample rate`.
        what: String,
        /// Value in trip.json.
        trip: u64,
        /// Value in the WAV.
        wav: u64,
    },
    /// A WAV segment's format differs from the first segment's.
    #[error("segment {what} is {this} but {first} in {first_file}")]
    SegmentMismatch {
        /// Which property differs.
        what: String,
        /// Value in this segment.
        this: String,
        /// Value in the first segment.
        first: String,
        /// The first segment's file name.
        first_file: String,
    },
    /// Segment files are inconsistently named (e.g. `aba.wav` next to
    /// `aba-001.wav`, or a gap in the numbering).
    #[error("segment naming: {detail}")]
    SegmentNaming {
        /// What is wrong.
        detail: String,
    },
    /// The WAV structure is invalid.
    #[error("malformed WAV: {detail}")]
    WavMalformed {
        /// What is wrong.
        detail: String,
    },
    /// The WAV sample format is not one of float32 or PCM 16/24/32.
    #[error("unsupported WAV sample format: {detail}")]
    WavUnsupported {
        /// Format tag / bits found.
        detail: String,
    },
    /// The data chunk is shorter than declared.
    #[error("truncated WAV: data chunk declares {declared} bytes, {actual} present")]
    WavTruncated {
        /// Declared data bytes.
        declared: u64,
        /// Bytes actually present.
        actual: u64,
    },
    /// NaN or infinite samples; the location names the first, `count` all.
    #[error(
        "{count} non-finite sample(s) (NaN or infinite, in m/s² after the scale) in this channel"
    )]
    NonFiniteSample {
        /// Number of non-finite samples in this channel of this segment.
        count: u64,
    },
    /// A CSV row is malformed (wrong field count, bad encoding).
    #[error("malformed CSV row: {detail}")]
    MalformedRow {
        /// What is wrong.
        detail: String,
    },
    /// `t_s` does not increase strictly.
    #[error("t_s {this} does not increase on the previous fix's {previous}")]
    NotIncreasing {
        /// Previous row's t_s.
        previous: f64,
        /// This row's t_s.
        this: f64,
    },
    /// `speed_kmh` is negative.
    #[error("speed_kmh {speed_kmh} is negative")]
    NegativeSpeed {
        /// The value.
        speed_kmh: f64,
    },
    /// The position log does not cover the recording.
    #[error("position log does not cover the recording: {detail}")]
    NotCovering {
        /// Which end, with times.
        detail: String,
    },
    /// The file has a header but no data rows.
    #[error("no data rows")]
    Empty,
    /// The bytes the server received are not the ones the client hashed (an open
    /// bundle's file, found at the seal or when its last byte arrived).
    #[error(
        "the server received bytes with SHA-256 {received}, not {claimed}: the file changed or was damaged in transit"
    )]
    DigestMismatch {
        /// SHA-256 (hex) of the bytes received.
        received: String,
        /// The client's SHA-256 (hex).
        claimed: String,
    },
    /// An open bundle was not sealed before this upload of it expired.
    #[error("the bundle was not sealed before this upload expired at {expired_at}")]
    NotSealed {
        /// When the upload expired (RFC 3339).
        expired_at: String,
    },
    /// A tar entry is unsafe or outside the bundle folder.
    #[error("tar entry {path:?} rejected: {detail}")]
    TarEntry {
        /// The entry's path as stored.
        path: String,
        /// Why.
        detail: String,
    },
}

/// One reason a bundle is rejected, with the file and place.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Issue {
    /// File name within the bundle (or the tar itself: `bundle.tar`).
    pub file: String,
    /// Where in the file.
    pub at: Location,
    /// Why.
    pub reason: Reason,
    /// Human-readable summary (`file`, place, reason).
    pub message: String,
}

impl Issue {
    /// Build an issue; `message` is derived.
    pub fn new(file: impl Into<String>, at: Location, reason: Reason) -> Self {
        let file = file.into();
        let place = match &at {
            Location::File => String::new(),
            Location::Field { path } => format!(" field `{path}`"),
            Location::Row {
                line,
                column: Some(c),
            } => format!(" line {line} column `{c}`"),
            Location::Row { line, column: None } => format!(" line {line}"),
            Location::Column { column } => format!(" column `{column}`"),
            Location::Sample { frame, channel } => format!(" frame {frame} channel {channel}"),
            Location::Offset { offset } => format!(" byte {offset}"),
            Location::Time { start_s, end_s } => format!(" t {start_s:.3}..{end_s:.3} s"),
        };
        let message = format!("{file}{place}: {reason}");
        Self {
            file,
            at,
            reason,
            message,
        }
    }
}

/// Every error found in a bundle (never empty when returned as an error).
#[derive(Debug, Clone, PartialEq, Serialize, thiserror::Error)]
#[error("bundle rejected with {} error(s); first: {}", .errors.len(), .errors.first().map_or("", |e| e.message.as_str()))]
pub struct BundleErrors {
    /// All errors, in file order.
    pub errors: Vec<Issue>,
}

/// What a warning is about.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "code", rename_all = "snake_case")]
pub enum WarningKind {
    /// Speed implied by `km` differs from `speed_kmh` by more than 20% for
    /// more than 10 s (outside chainage breaks and line changes).
    SuspectOdometer {
        /// Largest relative difference seen in the stretch.
        max_relative_difference: f64,
    },
    /// The vehicle is slower than 10 km/h: no detection there.
    SlowStretch,
    /// A file in the bundle that is not part of smw-trip/1 was ignored.
    IgnoredFile,
    /// A CSV column or JSON field that is not part of smw-trip/1 was ignored.
    IgnoredField {
        /// Its name.
        name: String,
    },
}

/// A finding that does not reject the bundle; stored with the trip.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Warning {
    /// File concerned.
    pub file: String,
    /// Where.
    pub at: Location,
    /// What.
    pub kind: WarningKind,
    /// Human-readable summary.
    pub message: String,
}
