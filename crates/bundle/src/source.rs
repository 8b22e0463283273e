//! Where bundle files come from: a trait the shells implement (a folder on
//! disk, an object store), an in-memory source, and an uncompressed tar.

use std::collections::{BTreeMap, BTreeSet};
use std::io::{self, Cursor, Read, Seek, SeekFrom};

use crate::issue::{BundleErrors, Issue, Location, Reason};

/// Name used for findings about the tar container itself.
pub const TAR_FILE: &str = "bundle.tar";

/// A bundle folder's files, by name relative to the folder (`trip.json`,
/// `aba-001.wav`, …). `open` may be called once per file, in any order.
pub trait BundleSource {
    /// All file names in the folder (any order).
    fn list(&self) -> Vec<String>;
    /// A reader positioned at the start of the file's content.
    fn open(&mut self, name: &str) -> io::Result<Box<dyn Read + '_>>;
    /// Whether the source vouches for the file's SHA-256 over the very bytes `open`
    /// returns (an upload's whole-file digest, verified by the server as it arrived):
    /// validation then does not hash the file a second time, and asks
    /// [`verified_sha256`](Self::verified_sha256) once it has read the file to its end.
    /// Asked before `open`.
    fn vouches_sha256(&self, _name: &str) -> bool {
        false
    }
    /// The SHA-256 the source vouches for, asked after the file was read to its end:
    /// an upload still arriving when it was opened has its digest only then. `None`
    /// from a source that vouched makes the file unreadable; an error wrapping a
    /// [`SourceFault`] stops the validation as any read of the source would.
    fn verified_sha256(&self, _name: &str) -> io::Result<Option<[u8; 32]>> {
        Ok(None)
    }
}

/// A failure of the source itself, not of the bundle: the store or the database
/// behind it is unreachable, timed out or restarted, so the bytes could not be had
/// *now*. A source returns such errors as [`SourceFault::io`]; validation then stops
/// with [`crate::BundleError::Unavailable`] instead of finding the file unreadable,
/// and the caller tries again later. Any other read error is about the file.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct SourceFault(pub Box<dyn std::error::Error + Send + Sync>);

impl SourceFault {
    /// `e` as the I/O error a source's reader returns.
    pub fn io(e: impl Into<Box<dyn std::error::Error + Send + Sync>>) -> io::Error {
        io::Error::other(SourceFault(e.into()))
    }
}

/// The [`SourceFault`] behind `e`, however deeply wrapped (the tar reader, for one,
/// wraps the errors of the reader under it).
pub fn source_fault(e: &io::Error) -> Option<&SourceFault> {
    let mut at: Option<&(dyn std::error::Error + 'static)> = e.get_ref().map(|e| e as _);
    while let Some(err) = at {
        if let Some(f) = err.downcast_ref::<SourceFault>() {
            return Some(f);
        }
        // `io::Error::source` skips the error it wraps: step into it instead.
        at = match err.downcast_ref::<io::Error>() {
            Some(io) => io.get_ref().map(|e| e as _),
            None => err.source(),
        };
    }
    None
}

/// Files held in memory (tests, small uploads).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MemorySource {
    /// File name → content.
    pub files: BTreeMap<String, Vec<u8>>,
}

impl MemorySource {
    /// Empty source.
    pub fn new() -> Self {
        Self::default()
    }

    /// Add or replace a file.
    pub fn insert(&mut self, name: impl Into<String>, content: impl Into<Vec<u8>>) {
        self.files.insert(name.into(), content.into());
    }
}

impl BundleSource for MemorySource {
    fn list(&self) -> Vec<String> {
        self.files.keys().cloned().collect()
    }

    fn open(&mut self, name: &str) -> io::Result<Box<dyn Read + '_>> {
        self.files
            .get(name)
            .map(|b| Box::new(Cursor::new(b.as_slice())) as Box<dyn Read>)
            .ok_or_else(|| io::Error::new(io::ErrorKind::NotFound, format!("{name} not in bundle")))
    }
}

#[derive(Debug, Clone)]
struct TarFile {
    data_offset: u64,
    size: u64,
}

/// Most bytes indexing a tar may read, headers and the GNU long names/links and pax
/// records before them (the tar reader holds each record whole; file data is seeked
/// over, not read). A bundle of a thousand segments needs about 1 MB; the limit also
/// bounds the number of entries, and so the index, to 32 768.
pub const MAX_TAR_HEADER_BYTES: u64 = 16 << 20;

/// The archive as indexing reads it: reads beyond [`MAX_TAR_HEADER_BYTES`] in all fail,
/// so that no header can make the index hold more than that.
struct Budgeted<'r, R> {
    inner: &'r mut R,
    left: u64,
}

impl<R: Read> Read for Budgeted<'_, R> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        if self.left == 0 && !buf.is_empty() {
            return Err(io::Error::other(format!(
                "the archive's headers (names, links, pax records) exceed {MAX_TAR_HEADER_BYTES} bytes"
            )));
        }
        let cap = buf
            .len()
            .min(usize::try_from(self.left).unwrap_or(usize::MAX));
        let n = self.inner.read(&mut buf[..cap])?;
        self.left -= n as u64;
        Ok(n)
    }
}

impl<R: Seek> Seek for Budgeted<'_, R> {
    fn seek(&mut self, to: SeekFrom) -> io::Result<u64> {
        self.inner.seek(to)
    }
}

/// An uncompressed `.tar` of one bundle folder, indexed once (headers only;
/// data is skipped by seeking) and then read file by file.
///
/// Rejected entries: absolute paths, `..` components, non-UTF-8 paths, hard
/// and symbolic links, any type other than regular file or directory,
/// entries outside the single top-level folder, duplicate names, files whose data
/// runs past the end of the archive (a cut tar). An archive whose headers cannot be
/// read, or exceed [`MAX_TAR_HEADER_BYTES`], is refused at the header where reading
/// stopped.
#[derive(Debug)]
pub struct TarSource<R> {
    reader: R,
    folder: String,
    files: BTreeMap<String, TarFile>,
}

fn tar_issue(offset: u64, path: &str, detail: &str) -> Issue {
    Issue::new(
        TAR_FILE,
        Location::Offset { offset },
        Reason::TarEntry {
            path: crate::text::excerpt(path),
            detail: detail.to_owned(),
        },
    )
}

impl<R: Read + Seek> TarSource<R> {
    /// Index the archive, listing every rejected entry; a [`SourceFault`] of `reader`
    /// stops it with [`crate::BundleError::Unavailable`].
    pub fn new(mut reader: R) -> Result<Self, crate::BundleError> {
        let mut issues = Vec::new();
        let mut folder: Option<String> = None;
        let mut files: BTreeMap<String, TarFile> = BTreeMap::new();
        let mut dirs: BTreeSet<String> = BTreeSet::new();
        let unavailable = |e: &io::Error| {
            source_fault(e).map(|f| crate::BundleError::Unavailable {
                file: TAR_FILE.to_owned(),
                detail: f.to_string(),
            })
        };
        // Where an unreadable entry is: the header after the last entry read (or that
        // entry's own, when its size points past any archive).
        let io_err = |offset: u64, e: io::Error| {
            Issue::new(
                TAR_FILE,
                Location::Offset { offset },
                Reason::Unreadable {
                    detail: e.to_string(),
                },
            )
        };
        let len = match reader
            .seek(SeekFrom::End(0))
            .and_then(|n| reader.seek(SeekFrom::Start(0)).map(|_| n))
        {
            Ok(n) => n,
            Err(e) => {
                return Err(unavailable(&e).unwrap_or_else(|| {
                    crate::BundleError::Invalid(BundleErrors {
                        errors: vec![io_err(0, e)],
                    })
                }));
            }
        };
        {
            let mut archive = tar::Archive::new(Budgeted {
                inner: &mut reader,
                left: MAX_TAR_HEADER_BYTES,
            });
            let entries = match archive.entries_with_seek() {
                Ok(e) => e,
                Err(e) => {
                    return Err(unavailable(&e).unwrap_or_else(|| {
                        crate::BundleError::Invalid(BundleErrors {
                            errors: vec![io_err(0, e)],
                        })
                    }));
                }
            };
            let (mut last_header, mut next_header) = (0u64, 0u64);
            for entry in entries {
                let entry = match entry {
                    Ok(e) => e,
                    Err(e) => {
                        if let Some(fault) = unavailable(&e) {
                            return Err(fault);
                        }
                        let at = if next_header < len {
                            next_header
                        } else {
                            last_header
                        };
                        issues.push(io_err(at, e));
                        break;
                    }
                };
                let at = entry.raw_header_position();
                last_header = at;
                next_header = entry
                    .raw_file_position()
                    .saturating_add(entry.size().div_ceil(512).saturating_mul(512));
                let Ok(path) = std::str::from_utf8(&entry.path_bytes()).map(str::to_owned) else {
                    issues.push(tar_issue(
                        at,
                        &String::from_utf8_lossy(&entry.path_bytes()),
                        "path is not UTF-8",
                    ));
                    continue;
                };
                if crate::text::control_char(&path, false).is_some() {
                    issues.push(tar_issue(at, &path, "the path holds a control character"));
                    continue;
                }
                let kind = entry.header().entry_type();
                if kind.is_symlink() || kind.is_hard_link() {
                    issues.push(tar_issue(at, &path, "links are not allowed"));
                    continue;
                }
                let is_dir = kind.is_dir();
                if !(is_dir || kind.is_file()) {
                    issues.push(tar_issue(
                        at,
                        &path,
                        "only regular files and directories are allowed",
                    ));
                    continue;
                }
                if path.starts_with('/')
                    || path.starts_with('\\')
                    || path.as_bytes().get(1) == Some(&b':')
                {
                    issues.push(tar_issue(at, &path, "absolute paths are not allowed"));
                    continue;
                }
                if path.contains('\\') {
                    issues.push(tar_issue(at, &path, "backslashes are not allowed in paths"));
                    continue;
                }
                let parts: Vec<&str> = path
                    .split('/')
                    .filter(|p| !p.is_empty() && *p != ".")
                    .collect();
                if parts.contains(&"..") {
                    issues.push(tar_issue(at, &path, "`..` components are not allowed"));
                    continue;
                }
                let Some((&top, rest)) = parts.split_first() else {
                    issues.push(tar_issue(at, &path, "empty path"));
                    continue;
                };
                if rest.is_empty() && !is_dir {
                    issues.push(tar_issue(at, &path, "file outside the bundle folder"));
                    continue;
                }
                match &folder {
                    None => folder = Some(top.to_owned()),
                    Some(f) if f != top => {
                        issues.push(tar_issue(
                            at,
                            &path,
                            &format!("outside the bundle folder `{f}/`"),
                        ));
                        continue;
                    }
                    Some(_) => {}
                }
                let name = rest.join("/");
                if is_dir {
                    if !dirs.insert(name) {
                        issues.push(Issue::new(
                            TAR_FILE,
                            Location::Offset { offset: at },
                            Reason::Duplicate {
                                what: "tar entry".to_owned(),
                                name: crate::text::excerpt(&path),
                            },
                        ));
                    }
                    continue;
                }
                if files.contains_key(&name) {
                    issues.push(Issue::new(
                        TAR_FILE,
                        Location::Offset { offset: at },
                        Reason::Duplicate {
                            what: "tar entry".to_owned(),
                            name: path.clone(),
                        },
                    ));
                    continue;
                }
                let (data_offset, size) = (entry.raw_file_position(), entry.size());
                if data_offset.saturating_add(size) > len {
                    // A cut archive: the file would be short (a CSV cut at a row
                    // boundary would even pass).
                    issues.push(tar_issue(
                        at,
                        &path,
                        &format!(
                            "the archive ends inside the entry's {size} bytes of data (truncated tar)"
                        ),
                    ));
                    continue;
                }
                files.insert(name, TarFile { data_offset, size });
            }
        }
        let Some(folder) = folder else {
            issues.push(Issue::new(TAR_FILE, Location::File, Reason::Empty));
            return Err(crate::BundleError::Invalid(BundleErrors { errors: issues }));
        };
        if issues.is_empty() {
            Ok(Self {
                reader,
                folder,
                files,
            })
        } else {
            Err(crate::BundleError::Invalid(BundleErrors { errors: issues }))
        }
    }

    /// The bundle folder's name inside the archive.
    pub fn folder(&self) -> &str {
        &self.folder
    }

    /// Give back the underlying reader.
    pub fn into_inner(self) -> R {
        self.reader
    }
}

impl<R: Read + Seek> BundleSource for TarSource<R> {
    fn list(&self) -> Vec<String> {
        self.files.keys().cloned().collect()
    }

    fn open(&mut self, name: &str) -> io::Result<Box<dyn Read + '_>> {
        let f =
            self.files.get(name).cloned().ok_or_else(|| {
                io::Error::new(io::ErrorKind::NotFound, format!("{name} not in tar"))
            })?;
        self.reader.seek(SeekFrom::Start(f.data_offset))?;
        Ok(Box::new((&mut self.reader).take(f.size)))
    }
}
