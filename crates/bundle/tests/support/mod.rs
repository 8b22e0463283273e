//! Helpers shared by the bundle tests.

use bundle::{BundleError, BundleSource, Issue, Location, ValidatedBundle};

/// Validate, collecting the sink's output per channel.
pub fn run<S: BundleSource>(src: &mut S) -> (Result<ValidatedBundle, BundleError>, Vec<Vec<f32>>) {
    let mut out: Vec<Vec<f32>> = Vec::new();
    let r = bundle::validate_bundle(src, |c, s| {
        if out.len() <= c {
            out.resize(c + 1, Vec::new());
        }
        out[c].extend_from_slice(s);
        Ok(())
    });
    (r, out)
}

/// Validate and return the errors; panics if the bundle was accepted.
pub fn errors<S: BundleSource>(src: &mut S) -> Vec<Issue> {
    match run(src).0 {
        Err(BundleError::Invalid(e)) => {
            assert!(!e.errors.is_empty(), "Invalid with no errors");
            e.errors
        }
        Err(e) => panic!("{e}"),
        Ok(_) => panic!("bundle unexpectedly accepted"),
    }
}

/// Validate and return the bundle; panics with the errors otherwise.
pub fn accepted<S: BundleSource>(src: &mut S) -> (ValidatedBundle, Vec<Vec<f32>>) {
    match run(src) {
        (Ok(b), out) => (b, out),
        (Err(BundleError::Invalid(e)), _) => panic!("rejected: {:#?}", e.errors),
        (Err(e), _) => panic!("{e}"),
    }
}

/// The single issue for `file`, asserting there is exactly one.
pub fn only<'a>(errs: &'a [Issue], file: &str) -> &'a Issue {
    let v: Vec<&Issue> = errs.iter().filter(|i| i.file == file).collect();
    assert_eq!(v.len(), 1, "expected one issue for {file}, got {errs:#?}");
    v[0]
}

/// A CSV row location.
pub fn row(line: u64, column: Option<&str>) -> Location {
    Location::Row {
        line,
        column: column.map(str::to_owned),
    }
}

/// A JSON field location.
pub fn field(path: &str) -> Location {
    Location::Field {
        path: path.to_owned(),
    }
}
