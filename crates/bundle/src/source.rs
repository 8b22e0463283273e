//! Where bundle files come from: a trait the shells implement (a folder on
//! disk, an object store), an in-memory source, and an uncompressed tar.

use std::collections::BTreeMap;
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
    /// from a source that vouched makes the file unreadable.
    fn verified_sha256(&self, _name: &str) -> Option<[u8; 32]> {
        None
    }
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

/// An uncompressed `.tar` of one bundle folder, indexed once (headers only;
/// data is skipped by seeking) and then read file by file.
///
/// Rejected entries: absolute paths, `..` components, non-UTF-8 paths, hard
/// and symbolic links, any type other than regular file or directory,
/// entries outside the single top-level folder, duplicate names.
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
            path: path.to_owned(),
            detail: detail.to_owned(),
        },
    )
}

impl<R: Read + Seek> TarSource<R> {
    /// Index the archive, listing every rejected entry.
    pub fn new(mut reader: R) -> Result<Self, BundleErrors> {
        let mut issues = Vec::new();
        let mut folder: Option<String> = None;
        let mut files: BTreeMap<String, TarFile> = BTreeMap::new();
        let mut dirs: Vec<String> = Vec::new();
        {
            let mut archive = tar::Archive::new(&mut reader);
            let io_err = |e: io::Error| {
                Issue::new(
                    TAR_FILE,
                    Location::File,
                    Reason::Unreadable {
                        detail: e.to_string(),
                    },
                )
            };
            let entries = match archive.entries_with_seek() {
                Ok(e) => e,
                Err(e) => {
                    return Err(BundleErrors {
                        errors: vec![io_err(e)],
                    });
                }
            };
            for entry in entries {
                let entry = match entry {
                    Ok(e) => e,
                    Err(e) => {
                        issues.push(io_err(e));
                        break;
                    }
                };
                let at = entry.raw_header_position();
                let Ok(path) = std::str::from_utf8(&entry.path_bytes()).map(str::to_owned) else {
                    issues.push(tar_issue(
                        at,
                        &String::from_utf8_lossy(&entry.path_bytes()),
                        "path is not UTF-8",
                    ));
                    continue;
                };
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
                    if dirs.contains(&name) {
                        issues.push(Issue::new(
                            TAR_FILE,
                            Location::Offset { offset: at },
                            Reason::Duplicate {
                                what: "tar entry".to_owned(),
                                name: path.clone(),
                            },
                        ));
                    }
                    dirs.push(name);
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
                files.insert(
                    name,
                    TarFile {
                        data_offset: entry.raw_file_position(),
                        size: entry.size(),
                    },
                );
            }
        }
        let Some(folder) = folder else {
            issues.push(Issue::new(TAR_FILE, Location::File, Reason::Empty));
            return Err(BundleErrors { errors: issues });
        };
        if issues.is_empty() {
            Ok(Self {
                reader,
                folder,
                files,
            })
        } else {
            Err(BundleErrors { errors: issues })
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
