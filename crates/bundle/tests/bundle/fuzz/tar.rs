//! Fuzzing of the tar reader (see `fuzz.rs` for the properties).

use super::*;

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
pub(super) fn fix_checksum(tar: &mut [u8], at: usize) {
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
pub(super) fn tar_checked(
    tar: &[u8],
) -> Result<Result<bundle::ValidatedBundle, Vec<Issue>>, TestCaseError> {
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
