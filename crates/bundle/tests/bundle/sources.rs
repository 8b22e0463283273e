//! What sources tell the validation beyond the bytes: digests they vouch for, faults
//! of their own (not findings about the bundle), and the text a bundle may hold.

use std::io::Cursor;

use bundle::fixture::{FixtureSpec, tar_of};
use bundle::{BundleError, Location, MemorySource, Reason};

use crate::support::{self, accepted, errors, field, only, row};

// ---------------------------------------------------------------- verified digests

/// A source that vouches for its files' SHA-256s (as an upload store does).
struct Vouching {
    inner: MemorySource,
    sha256: std::collections::BTreeMap<String, [u8; 32]>,
}

impl bundle::BundleSource for Vouching {
    fn list(&self) -> Vec<String> {
        self.inner.list()
    }
    fn open(&mut self, name: &str) -> std::io::Result<Box<dyn std::io::Read + '_>> {
        self.inner.open(name)
    }
    fn vouches_sha256(&self, name: &str) -> bool {
        self.sha256.contains_key(name)
    }
    fn verified_sha256(&self, name: &str) -> std::io::Result<Option<[u8; 32]>> {
        Ok(self.sha256.get(name).copied())
    }
}

/// A source like an upload still arriving: it vouches for every file, but a file's
/// digest exists only once its reader has reached the end (or never, for `lost`).
struct Arriving {
    inner: MemorySource,
    read_through: std::rc::Rc<std::cell::RefCell<std::collections::BTreeSet<String>>>,
    lost: Option<String>,
}

/// Marks its file as read through when it returns end of file.
struct MarkAtEnd<R> {
    inner: R,
    name: String,
    read_through: std::rc::Rc<std::cell::RefCell<std::collections::BTreeSet<String>>>,
}

impl<R: std::io::Read> std::io::Read for MarkAtEnd<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(buf)?;
        if n == 0 && !buf.is_empty() {
            self.read_through.borrow_mut().insert(self.name.clone());
        }
        Ok(n)
    }
}

impl bundle::BundleSource for Arriving {
    fn list(&self) -> Vec<String> {
        self.inner.list()
    }
    fn open(&mut self, name: &str) -> std::io::Result<Box<dyn std::io::Read + '_>> {
        let read_through = self.read_through.clone();
        Ok(Box::new(MarkAtEnd {
            inner: self.inner.open(name)?,
            name: name.to_owned(),
            read_through,
        }))
    }
    fn vouches_sha256(&self, _name: &str) -> bool {
        true
    }
    fn verified_sha256(&self, name: &str) -> std::io::Result<Option<[u8; 32]>> {
        use sha2::{Digest, Sha256};
        if self.lost.as_deref() == Some(name) || !self.read_through.borrow().contains(name) {
            return Ok(None);
        }
        Ok(Some(Sha256::digest(&self.inner.files[name]).into()))
    }
}

/// The vouched-for digest is asked only after the file was read to its end: a source
/// that has it only then gives the same bundle as hashing (truth: validation of the
/// plain source), and one that never has it makes exactly that file unreadable.
#[test]
fn a_vouched_digest_is_asked_after_the_file_is_read() {
    let src = FixtureSpec {
        segments: 2,
        ..Default::default()
    }
    .build();
    let (hashed, _) = accepted(&mut src.clone());
    let mut arriving = Arriving {
        inner: src.clone(),
        read_through: Default::default(),
        lost: None,
    };
    let (taken, _) = accepted(&mut arriving);
    assert_eq!(taken, hashed);
    for name in src.files.keys() {
        let mut lossy = Arriving {
            inner: src.clone(),
            read_through: Default::default(),
            lost: Some(name.clone()),
        };
        let errs = errors(&mut lossy);
        let e = only(&errs, name);
        assert!(
            matches!(e.reason, Reason::Unreadable { .. }),
            "{name}: {e:?}"
        );
    }
}

/// A source's verified digests are taken instead of hashing: the true ones give the
/// same validated bundle as hashing the bytes (independent: `sha2` over each file),
/// and a different one shows up in the digest, so it really was not recomputed.
#[test]
fn verified_digests_replace_hashing_and_give_the_same_bundle() {
    use sha2::{Digest, Sha256};
    let src = FixtureSpec {
        segments: 2,
        ..Default::default()
    }
    .build();
    let (hashed, _) = accepted(&mut src.clone());
    let truth: std::collections::BTreeMap<String, [u8; 32]> = src
        .files
        .iter()
        .map(|(n, b)| (n.clone(), Sha256::digest(b).into()))
        .collect();
    for (name, sha) in &hashed.file_sha256 {
        assert_eq!(sha, &hex::encode(truth[name]), "{name}");
    }
    let mut vouched = Vouching {
        inner: src.clone(),
        sha256: truth.clone(),
    };
    let (taken, _) = accepted(&mut vouched);
    assert_eq!(taken, hashed);
    // Every file's digest, text or WAV, comes from the source when it has one.
    for name in truth.keys() {
        let mut other = truth.clone();
        other.insert(name.clone(), [7; 32]);
        let mut src2 = Vouching {
            inner: src.clone(),
            sha256: other,
        };
        let (b, _) = accepted(&mut src2);
        let got = b
            .file_sha256
            .iter()
            .find(|(n, _)| n == name)
            .expect("listed");
        assert_eq!(got.1, hex::encode([7u8; 32]), "{name}");
        assert_ne!(b.digest, hashed.digest, "{name}");
    }
}

// ---------------------------------------------------------------- control characters

/// A control character in any name, id or text of the bundle is rejected where it
/// is (a NUL cannot be stored as text at all): in a trip.json string, in notes
/// (where line breaks and tabs are allowed), in a CSV header and in a CSV field.
/// Every finding's JSON, as stored, holds no NUL either.
#[test]
fn control_characters_are_rejected_where_they_are() {
    let spec = FixtureSpec {
        with_defects: true,
        ..Default::default()
    };
    let mut v: serde_json::Value = serde_json::from_str(&spec.trip_json()).expect("json");
    v["vehicle"] = serde_json::json!("SMW\u{0}");
    v["channels"][1]["name"] = serde_json::json!("ab\u{1b}[31m");
    v["notes"] = serde_json::json!("first line\nsecond\tline\u{7}");
    let mut m = spec.build();
    m.insert("trip.json", v.to_string());
    let pos = spec.position_csv().replacen(",5510,", ",55\u{0}10,", 3);
    m.insert("position.csv", pos);
    let defects = spec.defects_csv().replacen("severity", "sever\u{1}ity", 1);
    m.insert("defects.csv", defects);
    let e = errors(&mut m);
    let control = |file: &str, at: Location, index: u64| {
        e.iter().any(|i| {
            i.file == file
                && i.at == at
                && matches!(&i.reason, Reason::ControlCharacter { at_char, .. } if *at_char == index)
        })
    };
    assert!(control("trip.json", field("vehicle"), 3), "{e:#?}");
    assert!(control("trip.json", field("channels[1].name"), 2), "{e:#?}");
    assert!(control("trip.json", field("notes"), 22), "{e:#?}");
    // Rows 2, 3 and 4 (the header is line 1), column `line`.
    for line in 2..=4 {
        assert!(
            control("position.csv", row(line, Some("line")), 2),
            "{e:#?}"
        );
    }
    assert!(
        e.iter().any(|i| i.file == "defects.csv"
            && matches!(i.reason, Reason::ControlCharacter { at_char: 5, .. })),
        "{e:#?}"
    );
    let stored = serde_json::to_string(&e).expect("json");
    assert!(!stored.contains("\\u0000"), "{stored}");
    // Without them the same bundle is valid (line breaks in notes are text).
    let mut v: serde_json::Value = serde_json::from_str(&spec.trip_json()).expect("json");
    v["notes"] = serde_json::json!("first line\nsecond\tline");
    let mut m = spec.build();
    m.insert("trip.json", v.to_string());
    let (b, _) = accepted(&mut m);
    assert_eq!(b.trip.notes.as_deref(), Some("first line\nsecond\tline"));
}

/// Found text quoted by a finding is cut at a character boundary: a long value of
/// multi-byte characters is reported, not a panic.
#[test]
fn long_multibyte_values_are_quoted_not_cut_mid_character() {
    let spec = FixtureSpec::default();
    let mut m = spec.build();
    let bad = "ä".repeat(100);
    let pos =
        spec.position_csv()
            .replacen(&format!(",{:.1},", spec.speed_kmh), &format!(",{bad},"), 1);
    m.insert("position.csv", pos);
    let e = errors(&mut m);
    let found = e
        .iter()
        .find_map(|i| match &i.reason {
            Reason::Invalid { found, .. } if i.file == "position.csv" => Some(found.clone()),
            _ => None,
        })
        .unwrap_or_else(|| panic!("{e:#?}"));
    assert!(
        found.chars().all(|c| c == 'ä') && found.len() <= 80,
        "{found}"
    );
}

// ---------------------------------------------------------------- source faults

/// A source whose store fails (a [`bundle::SourceFault`]) on one file after `after`
/// bytes; `plain` makes it an ordinary I/O error instead.
struct Failing {
    inner: MemorySource,
    file: String,
    after: usize,
    plain: bool,
}

struct FailAfter<R> {
    inner: R,
    left: usize,
    plain: bool,
}

impl<R: std::io::Read> std::io::Read for FailAfter<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        if self.left == 0 {
            let e = std::io::Error::other("503 Slow Down");
            return Err(if self.plain {
                e
            } else {
                bundle::SourceFault::io(e)
            });
        }
        let n = buf.len().min(self.left);
        let got = self.inner.read(&mut buf[..n])?;
        self.left -= got;
        Ok(got)
    }
}

impl bundle::BundleSource for Failing {
    fn list(&self) -> Vec<String> {
        self.inner.list()
    }
    fn open(&mut self, name: &str) -> std::io::Result<Box<dyn std::io::Read + '_>> {
        let r = self.inner.open(name)?;
        if name != self.file {
            return Ok(r);
        }
        Ok(Box::new(FailAfter {
            inner: r,
            left: self.after,
            plain: self.plain,
        }))
    }
}

/// A fault of the source, in any file and at any point of it, stops the validation
/// as `Unavailable` naming that file: it says nothing about the bundle. An ordinary
/// read error of the same file is a finding about it (unreadable).
#[test]
fn a_source_fault_is_not_a_finding_about_the_bundle() {
    let src = FixtureSpec {
        segments: 2,
        with_defects: true,
        ..Default::default()
    }
    .build();
    for (name, bytes) in &src.files {
        for after in [0, bytes.len() / 2] {
            let mut failing = Failing {
                inner: src.clone(),
                file: name.clone(),
                after,
                plain: false,
            };
            match support::run(&mut failing).0 {
                Err(BundleError::Unavailable { file, detail }) => {
                    assert_eq!((&file, detail.as_str()), (name, "503 Slow Down"));
                }
                other => panic!("{name} after {after}: {:?}", other.map(|b| b.digest)),
            }
            failing.plain = true;
            let e = errors(&mut failing);
            assert!(
                e.iter()
                    .any(|i| &i.file == name && matches!(i.reason, Reason::Unreadable { .. })),
                "{name}: {e:#?}"
            );
        }
    }
}

/// The same through a tar: the fault reaches the validation under the tar reader's
/// own error, while the archive is indexed and while a member is read.
#[test]
fn a_source_fault_under_a_tar_is_not_a_finding() {
    let tar = tar_of(&FixtureSpec::default().build(), "b");
    let mid = tar.len() as u64 / 2;
    // A header (read while indexing), and the middle of the WAV's data, which the
    // index seeks over (the WAV is most of the archive).
    for (fail, file) in [(100..101, bundle::TAR_FILE), (mid..mid + 1, "aba.wav")] {
        let seekable = FaultyCursor {
            inner: Cursor::new(tar.clone()),
            fail: fail.clone(),
        };
        match bundle::validate_tar(seekable, |_, _| Ok(())) {
            Err(BundleError::Unavailable { file: f, .. }) => assert_eq!(f, file),
            Err(e) => panic!("{fail:?}: {e}"),
            Ok(_) => panic!("{fail:?}: accepted"),
        }
    }
}

/// A cursor whose reads that touch `fail` fail with a source fault.
struct FaultyCursor {
    inner: Cursor<Vec<u8>>,
    fail: std::ops::Range<u64>,
}

impl std::io::Read for FaultyCursor {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let pos = self.inner.position();
        if pos < self.fail.end && pos + buf.len() as u64 > self.fail.start {
            return Err(bundle::SourceFault::io("connection reset"));
        }
        self.inner.read(buf)
    }
}

impl std::io::Seek for FaultyCursor {
    fn seek(&mut self, to: std::io::SeekFrom) -> std::io::Result<u64> {
        self.inner.seek(to)
    }
}
