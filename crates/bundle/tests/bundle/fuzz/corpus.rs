//! Fuzzing of the committed corpus of hostile files (see `fuzz.rs` for the properties).

use super::csv_files::{defects_checked, positions_checked};
use super::tar::{fix_checksum, tar_checked};
use super::trip::trip_checked;
use super::*;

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
